"""Writing results to disk: an output folder that is complete or absent, never half-written.

Layout of a scan-to-template output folder:

=========================  ==================================================================
``deformed_template.ply``  the template's vertices and faces, deformed onto the scan (scan units)
``scan_mesh.ply``          the scan, meshed and remeshed to the unified resolution
``correspondences.npz``    ``template_to_scan_point`` (index into the original scan points),
                           ``template_to_scan_vertex`` (index into ``scan_mesh.ply``),
                           ``scan_vertex_to_template``, ``confidence``; partial scans also
                           ``observed`` (template vertices with a partner on the scan)
``residuals.npy``          per template vertex: distance of its deformed position to the scan
``result.json``            timings per stage, quality flags, parameters
``registration.png``       scan, template and colour-coded correspondences
=========================  ==================================================================
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ds_registration.config import config_to_dict, load_config
from ds_registration.geometry.io import write_mesh

__all__ = ["OutputFolder", "OutputError", "write_scan_registration", "write_registration"]


# Errors of writing itself (full disk, quota, read-only or failing file system), as opposed to errors of
# the work done inside the ``with`` block, which pass through unchanged.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO}


class OutputFolder:
    """Write into a hidden sibling folder; rename onto ``path`` only when everything is written."""

    def __init__(self, path: str | os.PathLike, overwrite: bool = False):
        self.path = Path(path)
        self.overwrite = overwrite

    def __enter__(self) -> Path:
        parent = self.path.resolve().parent
        if self.path.exists() and not self.overwrite and any(self.path.iterdir()):
            raise FileExistsError(f"{self.path}: output folder exists and is not empty (use --overwrite)")
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        except OSError as exc:
            blocker = next((p for p in parent.parents if p.exists() and not p.is_dir()), None)
            if parent.exists() and not parent.is_dir():
                blocker = parent
            reason = f"{blocker} is a file, not a folder" if blocker else (exc.strerror or str(exc))
            raise PermissionError(f"{self.path}: cannot write the output folder: {reason}") from exc
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self._move_into_place()
                return False
            except OSError as error:
                exc = error
        shutil.rmtree(self.tmp, ignore_errors=True)
        if isinstance(exc, OSError) and (exc_type is None or exc.errno in _WRITE_ERRNOS):
            # A full disk or a lost mount mid-write: name the folder and say that nothing is left of it.
            raise OutputError(f"{self.path}: writing the outputs failed ({exc.strerror or exc}); nothing was written", exc.errno) from exc
        return False

    def _move_into_place(self) -> None:
        """Rename the finished folder onto ``path``; an old folder there (``overwrite``) is set aside
        first and removed only after the rename, put back if the rename fails."""
        old = None
        if self.path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old.", dir=self.tmp.parent))
            os.replace(self.path, old / "previous")
        try:
            os.replace(self.tmp, self.path)
        except OSError:
            if old is not None:
                os.replace(old / "previous", self.path)
                old.rmdir()
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


class OutputError(OSError):
    """The output folder could not be written; nothing of it is left on disk."""

    def __init__(self, message: str, errno: int | None = None):
        super().__init__(message)
        self.errno = errno


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_registration(out: Path, result, source, target, extra: dict | None = None) -> None:
    """Mesh-to-mesh outputs: ``deformed_source.ply``, ``correspondences.npz``, ``result.json``."""
    write_mesh(out / "deformed_source.ply", result.deformed_source_vertices, result.source_faces)
    np.savez(
        out / "correspondences.npz",
        source_to_target=result.source_to_target,
        target_to_source=result.target_to_source,
        confidence=result.confidence,
        residuals=result.residuals,
    )
    summary = {
        "source": str(source),
        "target": str(target),
        "fitness": result.fitness,
        "inlier_rmse": result.inlier_rmse,
        "max_correspondence_distance": result.max_correspondence_distance,
        "timings": result.timings,
        **(extra or {}),
    }
    (out / "result.json").write_text(json.dumps(summary, indent=2, default=_json_default))


def write_scan_registration(out: Path, result, scan_points: np.ndarray, template_vertices: np.ndarray, *, config=None, extra: dict | None = None, picture: bool = True) -> None:
    """Write every output of :func:`ds_registration.scan.pipeline.register_scan_to_template` into ``out``."""
    from ds_registration.scan.render import render_scan_registration

    write_mesh(out / "deformed_template.ply", result.deformed_template_vertices, result.template_faces)
    write_mesh(out / "scan_mesh.ply", result.scan_mesh.vertices, result.scan_mesh.faces)
    observed = {} if getattr(result, "observed", None) is None else {"observed": result.observed}
    np.savez(
        out / "correspondences.npz",
        template_to_scan_point=result.template_to_scan_point,
        template_to_scan_vertex=result.template_to_scan_vertex,
        scan_vertex_to_template=result.registration.target_to_source,
        confidence=result.registration.confidence,
        **observed,
    )
    np.save(out / "residuals.npy", result.residuals)
    summary = {
        "timings": result.timings,
        "quality": result.quality,
        "rigid_transform": result.rigid_transform,
        "scan_mesh": {"vertices": result.scan_mesh.n_vertices, "report": result.scan_mesh.report},
        "parameters": config_to_dict(load_config(config)),
        **(extra or {}),
    }
    (out / "result.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    if picture:
        render_scan_registration(out / "registration.png", scan_points, template_vertices, result.deformed_template_vertices)
