"""What a tracker accepts as a frame: a bare cloud in any common form, turned into numpy arrays.

:func:`as_cloud` takes an (n, 3) array (or (n, 6): xyz + normals), an ``open3d.geometry.PointCloud``
(its normals when it has them), or any object with a ``points`` attribute and optionally ``normals``
and ``camera_locations`` (a generated :class:`~ds_registration.evaluation.sequence.RecordedFrame`, a
pipeline message). Rows with a non-finite coordinate are dropped; ``kept`` gives the original index of
each remaining point, so results can index the caller's array.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ds_registration.display import CompactRepr

__all__ = ["Cloud", "as_cloud"]


@dataclasses.dataclass(frozen=True, repr=False)
class Cloud(CompactRepr):
    """``points`` (n, 3) float64; ``normals`` (n, 3) or None; ``camera_locations`` (c, 3) or None;
    ``kept`` (n,) index of each point in the input (rows with NaN/inf were dropped)."""

    points: np.ndarray
    normals: np.ndarray | None
    camera_locations: np.ndarray | None
    kept: np.ndarray


def as_cloud(frame: Any, normals: Any = None, camera_locations: Any = None) -> Cloud:
    """A frame as arrays (see the module docstring). Raises ``ValueError`` for anything without points."""
    cams = camera_locations
    if hasattr(frame, "points") and not isinstance(frame, np.ndarray):
        pts = np.asarray(frame.points, dtype=np.float64)
        if normals is None:
            has = getattr(frame, "has_normals", None)
            if callable(has):
                normals = np.asarray(frame.normals, dtype=np.float64) if has() else None
            else:
                normals = getattr(frame, "normals", None)
        if cams is None:
            cams = getattr(frame, "camera_locations", None)
    else:
        pts = np.asarray(frame, dtype=np.float64)
        if pts.ndim == 2 and pts.shape[1] == 6:
            pts, normals = pts[:, :3], (pts[:, 3:] if normals is None else normals)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"a frame must be (n, 3) points (or (n, 6) with normals), got shape {pts.shape}")
    nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
    if nrm is not None and nrm.shape != pts.shape:
        raise ValueError(f"{len(nrm)} normals for {len(pts)} points")
    ok = np.isfinite(pts).all(axis=1)
    if nrm is not None:
        nrm_ok = np.isfinite(nrm).all(axis=1) & (np.linalg.norm(np.nan_to_num(nrm), axis=1) > 0)
        if not nrm_ok[ok].all():
            nrm = None  # damaged normals: estimate them all rather than mix
    kept = np.flatnonzero(ok)
    if kept.size < 10:
        raise ValueError(f"a frame needs at least 10 finite points, got {kept.size}")
    cam = None if cams is None else np.asarray(cams, dtype=np.float64).reshape(-1, 3)
    return Cloud(pts[kept], None if nrm is None else nrm[kept], cam, kept)
