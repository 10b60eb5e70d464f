"""Frame sources: a folder of point-cloud files, or a recorded ROS 1 / ROS 2 bag (no ROS needed).

Both yield :class:`~ros_free_nodes.messages.PointCloudMsg` in frame order, frame ``i`` being the
``i``-th file (natural sort) or the ``i``-th message of the topic. Frames the run already finished
(``context.completed``) are read past, not emitted. Ground truth, when a recording has it, is an
``.npy`` per frame in a ``ground_truth`` folder (``<stem>.npy`` or ``frame_<i:06d>.npy``); a folder
``cameras.npy`` (sensor centres) is passed on to help the meshing orient normals.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Iterator

import numpy as np

from ds_registration.geometry.io import CLOUD_SUFFIXES, read_point_cloud

from .messages import Header, PointCloudMsg
from .node import Source, register

logger = logging.getLogger(__name__)


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _ground_truth(folder: Path | None, frame: int, stem: str) -> np.ndarray | None:
    if folder is None:
        return None
    for name in (f"{stem}.npy", f"frame_{frame:06d}.npy"):
        if (folder / name).is_file():
            return np.load(folder / name)
    return None


class _RecordingSource(Source):
    def _optional_dir(self, key: str) -> Path | None:
        value = self.params.get(key) or ""
        if not value:
            return None
        path = self.context.path(value)
        if not path.is_dir():
            raise self.error(f"{key} folder {path} does not exist")
        return path

    def _cameras(self, path: str) -> np.ndarray | None:
        if not path:
            return None
        p = self.context.path(path)
        if not p.is_file():
            raise self.error(f"cameras file {p} does not exist")
        cams = np.load(p)
        if cams.ndim != 2 or cams.shape[1] != 3:
            raise self.error(f"{p}: camera locations must be (c, 3), got {cams.shape}")
        return cams


@register("folder_source")
class FolderSource(_RecordingSource):
    """Frames from a folder of ``.ply`` / ``.pcd`` / ``.npy`` (``(n, 3)`` or ``(n, 6)`` with normals) files."""

    PARAMS = {"path": "", "pattern": "*", "ground_truth": "", "cameras": "", "limit": 0}

    def setup(self, context):
        super().setup(context)
        folder = context.path(self.params["path"])
        if not self.params["path"] or not folder.is_dir():
            raise self.error(f"frame folder {folder} does not exist")
        files = [p for p in folder.glob(self.params["pattern"]) if p.is_file() and p.suffix.lower() in CLOUD_SUFFIXES]
        if not files:
            raise self.error(f"no point-cloud files ({', '.join(CLOUD_SUFFIXES)}) matching {self.params['pattern']!r} in {folder}")
        self.files = sorted(files, key=_natural_key)
        if self.params["limit"] > 0:
            self.files = self.files[: self.params["limit"]]
        self.truth = self._optional_dir("ground_truth")
        default = folder / "cameras.npy"
        self.camera_locations = self._cameras(self.params["cameras"] or (str(default) if default.is_file() else ""))

    def messages(self) -> Iterator[PointCloudMsg]:
        for i, path in enumerate(self.files):
            if i in self.context.completed:
                continue
            points, normals = read_point_cloud(path)
            yield PointCloudMsg(Header(i, 0, str(path)), points, normals, self.camera_locations,
                                _ground_truth(self.truth, i, path.stem))


@register("bag_source")
class BagSource(_RecordingSource):
    """Frames from ``sensor_msgs/PointCloud2`` messages of a ROS 1 ``.bag`` or a ROS 2 bag folder
    (sqlite3 or MCAP), read with the pure-Python ``rosbags`` library; ``topic: ""`` takes the only
    PointCloud2 topic."""

    PARAMS = {"path": "", "topic": "", "ground_truth": "", "cameras": "", "limit": 0}

    def setup(self, context):
        super().setup(context)
        from .bags import bag_topics

        self.path = context.path(self.params["path"])
        if not self.params["path"] or not self.path.exists():
            raise self.error(f"bag {self.path} does not exist")
        bag_topics(self.path)  # fails early, naming the problem, on a file that is not a bag
        self.truth = self._optional_dir("ground_truth")
        self.camera_locations = self._cameras(self.params["cameras"])

    def messages(self) -> Iterator[PointCloudMsg]:
        from .bags import read_bag_clouds

        for cloud in read_bag_clouds(self.path, self.params["topic"] or None):
            i = cloud.index
            if self.params["limit"] > 0 and i >= self.params["limit"]:
                break
            if i in self.context.completed:
                continue
            yield PointCloudMsg(Header(i, cloud.stamp_ns, f"{self.path}#{i}"), cloud.points, cloud.normals,
                                self.camera_locations, _ground_truth(self.truth, i, f"frame_{i:06d}"))


@register("iterable_source")
class IterableSource(Source):
    """Frames from a Python iterable — a list, a generator, a live sensor loop — given in ``params``
    (``{"frames": iterable}``, graphs built with :func:`ros_free_nodes.graph.graph_from_dict`). Each item
    is an (n, 3) / (n, 6) array, an ``open3d.geometry.PointCloud``, or an object with ``points`` and
    optionally ``normals``, ``camera_locations``, ``truth`` / ``ground_truth`` and ``stamp_ns``
    (e.g. :class:`ds_registration.evaluation.sequence.RecordedFrame`). Frame ``i`` is the ``i``-th item;
    on a resumed run the finished ones are read past (a live source is consumed, not replayed)."""

    PARAMS = {"frames": None, "limit": 0}

    def setup(self, context):
        super().setup(context)
        if self.params["frames"] is None or not hasattr(self.params["frames"], "__iter__"):
            raise self.error("needs an iterable of frames in params['frames']")

    def messages(self) -> Iterator[PointCloudMsg]:
        from ds_registration.tracking.frames import as_cloud

        for i, item in enumerate(self.params["frames"]):
            if self.params["limit"] > 0 and i >= self.params["limit"]:
                break
            if i in self.context.completed:
                continue
            cloud = as_cloud(item)
            truth = getattr(item, "truth", getattr(item, "ground_truth", None))
            stamp = int(getattr(item, "stamp_ns", 0) or 0)
            yield PointCloudMsg(Header(i, stamp, f"iterable#{i}"), cloud.points, cloud.normals, cloud.camera_locations,
                                None if truth is None else np.asarray(truth, dtype=np.float64))
