"""A generated recording: the shipped CC0 human walking, captured frame by frame by virtual depth cameras.

Each frame poses the template on its walk cycle (linear blend skinning, so template vertex ``i`` is
known to be at ``truth[i]`` in every frame), captures it with :func:`~ds_registration.evaluation.scan_simulation.simulate_scan`
(noise, outliers, self-occlusion) from a rig that follows the subject, and keeps the ground truth.
Everything is deterministic given ``seed``. Writing it as files or a ROS bag is
:mod:`ros_free_nodes.recording`'s job.
"""

from __future__ import annotations

import dataclasses
from typing import Iterator

import numpy as np

from ds_registration.display import CompactRepr

__all__ = ["RecordedFrame", "walk_sequence"]


@dataclasses.dataclass(frozen=True, repr=False)
class RecordedFrame(CompactRepr):
    """``points``/``normals`` as a scanner reports them; ``truth`` (n_template, 3): where each template
    vertex really is; ``stamp_ns``: capture time."""

    index: int
    stamp_ns: int
    points: np.ndarray
    normals: np.ndarray
    truth: np.ndarray
    camera_locations: np.ndarray


def walk_sequence(n_frames: int = 30, *, seed: int = 0, target_points: int = 40_000, n_cameras: int = 4,
                  cycles: float = 1.0, heading_deg: float = 30.0) -> Iterator[RecordedFrame]:
    """Yield ``n_frames`` frames spanning ``cycles`` walk cycles of the embedded template.

    The subject walks along a heading of ``heading_deg`` about the vertical axis (so nothing is
    axis-aligned); the capture rate follows from the template's walk-cycle frame rate.
    """
    from ds_registration.evaluation.scan_simulation import simulate_scan
    from ds_registration.assets.template import load_human_template, pose_template

    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    template = load_human_template()
    faces = np.asarray(template.faces, dtype=np.int64)
    step = cycles * template.n_walk_frames / n_frames
    a = np.deg2rad(heading_deg)
    rotation = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    for i in range(n_frames):
        posed = pose_template(template, frame=i * step) @ rotation.T
        scan = simulate_scan(posed, faces, n_cameras=n_cameras, target_points=target_points, seed=seed * 100_003 + i)
        stamp = int(round(i * step / template.walk_fps * 1e9))
        yield RecordedFrame(i, stamp, scan.points, scan.normals, posed, scan.camera_locations)
