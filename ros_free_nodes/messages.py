"""Typed messages that travel between nodes: a point cloud, a mesh, a registration result.

Every message carries a :class:`Header` (frame index, time stamp, where it came from). Arrays are
numpy, in the recording's units. Messages are immutable by convention: a node makes a new message
rather than editing the one it received (a topic may deliver one message to several subscribers).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["Header", "PointCloudMsg", "MeshMsg", "RegistrationMsg", "EndOfStream", "END"]


@dataclasses.dataclass(frozen=True)
class Header:
    """``frame``: index in the recording (0-based, consecutive); ``stamp_ns``: capture time;
    ``source``: file or bag the frame came from."""

    frame: int
    stamp_ns: int = 0
    source: str = ""


def _array(value, what: str, width: int | None = 3, dtype=np.float64) -> np.ndarray:
    a = np.asarray(value, dtype=dtype)
    if a.ndim != 2 or (width is not None and a.shape[1] != width):
        raise ValueError(f"{what} must be an (n, {width}) array, got shape {a.shape}")
    return a


@dataclasses.dataclass(frozen=True)
class PointCloudMsg:
    """A captured frame. ``normals`` and ``camera_locations`` are optional (they help meshing);
    ``ground_truth`` (template vertex positions), when a generated recording has it, rides along for
    evaluation and is never used by the method."""

    header: Header
    points: np.ndarray
    normals: np.ndarray | None = None
    camera_locations: np.ndarray | None = None
    ground_truth: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "points", _array(self.points, "points"))
        if self.normals is not None:
            object.__setattr__(self, "normals", _array(self.normals, "normals"))
            if len(self.normals) != len(self.points):
                raise ValueError(f"frame {self.header.frame}: {len(self.normals)} normals for {len(self.points)} points")


@dataclasses.dataclass(frozen=True)
class MeshMsg:
    """A frame as a triangle mesh (``points``: the raw cloud it was made from, for residuals)."""

    header: Header
    vertices: np.ndarray
    faces: np.ndarray
    points: np.ndarray
    ground_truth: np.ndarray | None = None
    info: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "vertices", _array(self.vertices, "vertices"))
        object.__setattr__(self, "faces", _array(self.faces, "faces", dtype=np.int64))


@dataclasses.dataclass(frozen=True)
class RegistrationMsg:
    """The template registered onto one frame.

    ``deformed_template_vertices`` (n_template, 3) in the frame's units; ``template_faces``;
    ``template_to_scan_vertex`` indexes ``scan_vertices``; ``quality`` and ``timings`` are plain
    JSON-able dicts; ``mode`` says how the frame was registered (``scratch``, ``warm``, ``reinit``,
    ``periodic``); ``error`` is filled where ground truth came with the frame.
    """

    header: Header
    deformed_template_vertices: np.ndarray
    template_faces: np.ndarray
    template_to_scan_vertex: np.ndarray
    scan_vertices: np.ndarray
    scan_faces: np.ndarray
    quality: dict
    timings: dict
    mode: str = "scratch"
    rigid_transform: np.ndarray | None = None
    error: dict | None = None


@dataclasses.dataclass(frozen=True)
class EndOfStream:
    """Sent once down every topic after the last frame."""


END = EndOfStream()


def frame_of(message: Any) -> int | None:
    header = getattr(message, "header", None)
    return None if header is None else header.frame
