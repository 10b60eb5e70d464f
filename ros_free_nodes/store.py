"""The per-frame output folder of a run: written atomically, each frame exactly once, readable back.

Layout under ``<run>/frames/``::

    000012/deformed_template.ply   the template deformed onto frame 12
    000012/scan_mesh.ply           the frame's remeshed scan
    000012/correspondences.npz     template_to_scan_vertex, deformed_template_vertices (float64)
    000012/result.json             header, mode, quality, timings, error vs ground truth, run id
    written.log                    one line per frame written (frame, run id), appended after the rename

A frame is assembled in a hidden temporary folder and renamed into place, so a crash leaves either
the whole frame or nothing; writing a frame that is already there is refused.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ds_registration.geometry.io import write_mesh

from .messages import RegistrationMsg

__all__ = ["FrameStore", "FrameExistsError"]


class FrameExistsError(FileExistsError):
    """A frame was about to be written a second time."""


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class FrameStore:
    def __init__(self, run_dir: str | os.PathLike):
        self.root = Path(run_dir) / "frames"

    def frame_dir(self, frame: int) -> Path:
        return self.root / f"{int(frame):06d}"

    def frames(self) -> list[int]:
        """Frames fully written (a folder with its result.json), ascending."""
        if not self.root.is_dir():
            return []
        return sorted(int(p.name) for p in self.root.iterdir() if p.name.isdigit() and (p / "result.json").is_file())

    def write(self, msg: RegistrationMsg, run_id: int, extra: dict | None = None) -> Path:
        final = self.frame_dir(msg.header.frame)
        if final.exists():
            raise FrameExistsError(f"{final}: frame {msg.header.frame} is already written")
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=self.root))
        try:
            write_mesh(tmp / "deformed_template.ply", msg.deformed_template_vertices, msg.template_faces)
            write_mesh(tmp / "scan_mesh.ply", msg.scan_vertices, msg.scan_faces)
            np.savez(tmp / "correspondences.npz", template_to_scan_vertex=msg.template_to_scan_vertex,
                     deformed_template_vertices=msg.deformed_template_vertices)
            record = {
                "frame": msg.header.frame, "stamp_ns": msg.header.stamp_ns, "source": msg.header.source,
                "mode": msg.mode, "quality": msg.quality, "timings": msg.timings, "error": msg.error,
                "rigid_transform": msg.rigid_transform, "run_id": run_id, **(extra or {}),
            }
            (tmp / "result.json").write_text(json.dumps(record, indent=1, default=_json_default), encoding="utf-8")
            os.chmod(tmp, 0o755)  # mkdtemp makes it private
            os.rename(tmp, final)  # atomic; fails if another writer won the race
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            if final.exists():
                raise FrameExistsError(f"{final}: frame {msg.header.frame} is already written") from exc
            raise
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        with open(self.root / "written.log", "a", encoding="utf-8") as log:
            log.write(f"{msg.header.frame} {run_id}\n")
        return final

    def record(self, frame: int) -> dict:
        return json.loads((self.frame_dir(frame) / "result.json").read_text(encoding="utf-8"))

    def deformed_template(self, frame: int) -> np.ndarray:
        with np.load(self.frame_dir(frame) / "correspondences.npz") as z:
            return z["deformed_template_vertices"]

    def clean_partials(self) -> int:
        """Remove temporary folders a crash left behind; returns how many."""
        if not self.root.is_dir():
            return 0
        stale = [p for p in self.root.glob(".*.partial") if p.is_dir()]
        for p in stale:
            shutil.rmtree(p, ignore_errors=True)
        return len(stale)
