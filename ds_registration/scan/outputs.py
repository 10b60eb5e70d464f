"""Writing results to disk: an output folder that is complete or absent, never half-written.

Layout of a scan-to-template output folder:

=========================  ==================================================================
``deformed_template.ply``  the template's vertices and faces, deformed onto the scan (scan units)
``scan_mesh.ply``          the scan, meshed and remeshed to the unified resolution
``correspondences.npz``    ``template_to_scan_point`` (index into the original scan points),
                           ``template_to_scan_vertex`` (index into ``scan_mesh.ply``),
                           ``scan_vertex_to_template``, ``confidence``
``residuals.npy``          per template vertex: distance of its deformed position to the scan
``result.json``            timings per stage, quality flags, parameters
``registration.png``       scan, template and colour-coded correspondences
=========================  ==================================================================
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ds_registration.config import config_to_dict, load_config
from ds_registration.geometry.io import write_mesh

__all__ = ["OutputFolder", "write_scan_registration", "write_registration"]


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
            raise PermissionError(f"{self.path}: cannot write the output folder: {exc.strerror or exc}") from exc
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        if self.path.exists():
            shutil.rmtree(self.path)
        os.replace(self.tmp, self.path)
        return False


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
    np.savez(
        out / "correspondences.npz",
        template_to_scan_point=result.template_to_scan_point,
        template_to_scan_vertex=result.template_to_scan_vertex,
        scan_vertex_to_template=result.registration.target_to_source,
        confidence=result.registration.confidence,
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
