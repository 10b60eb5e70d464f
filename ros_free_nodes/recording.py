"""Write a generated recording to disk: a folder of frames with ground truth, and ROS bags.

Layout of ``write_walk_recording(out)``::

    out/frames/frame_000000.ply ...   point clouds with normals (binary PLY)
    out/ground_truth/frame_000000.npy template vertex positions per frame (float64)
    out/walk.bag                      ROS 1 bag, sensor_msgs/PointCloud2 on /points (x, y, z, normals)
    out/walk_mcap/                    ROS 2 bag, MCAP storage, same messages
    out/recording.json                what was generated, how (seed, frames, points), licence

The recording is assembled in a temporary sibling folder and renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["write_walk_recording", "write_hard_recording", "write_recording"]


def _write_cloud(path: Path, points: np.ndarray, normals: np.ndarray) -> None:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"{path}: could not write the point cloud")


def write_walk_recording(out: str | os.PathLike, n_frames: int = 30, *, seed: int = 0, target_points: int = 40_000,
                         cycles: float = 1.0, bags: tuple[str, ...] = ("ros1", "ros2_mcap"), progress: bool = True) -> Path:
    """Generate :func:`ds_registration.evaluation.sequence.walk_sequence` (``n_frames`` over ``cycles`` walk
    cycles) and write it (see the module doc)."""
    from ds_registration.evaluation.sequence import walk_sequence

    meta = {"generator": "ds_registration.evaluation.sequence.walk_sequence", "frames": n_frames, "seed": seed,
            "target_points": target_points, "cycles": cycles}
    return write_recording(out, walk_sequence(n_frames, seed=seed, target_points=target_points, cycles=cycles), n_frames,
                           meta, bags=bags, progress=progress)


def write_hard_recording(out: str | os.PathLike, n_frames: int = 25, *, seed: int = 0, target_points: int = 40_000,
                         n_cameras: int = 4, speed: float = 4.0, bags: tuple[str, ...] = (), progress: bool = True) -> Path:
    """Generate :func:`ds_registration.evaluation.sequence.hard_sequence` — a subject of another body shape
    than the template, fast motion, ``n_cameras`` cameras — and write it like the walk (no bags by default)."""
    from ds_registration.evaluation.sequence import hard_sequence

    meta = {"generator": "ds_registration.evaluation.sequence.hard_sequence", "frames": n_frames, "seed": seed,
            "target_points": target_points, "n_cameras": n_cameras, "speed": speed}
    return write_recording(out, hard_sequence(n_frames, seed=seed, target_points=target_points, n_cameras=n_cameras, speed=speed),
                           n_frames, meta, bags=bags, progress=progress)


def write_recording(out: str | os.PathLike, frames, n_frames: int, meta: dict, *, bags: tuple[str, ...] = ("ros1", "ros2_mcap"),
                    progress: bool = True) -> Path:
    """Write generated frames (:class:`~ds_registration.evaluation.sequence.RecordedFrame`) as a recording folder."""
    from tqdm.auto import tqdm

    from .bags import write_bag_clouds

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: already exists; choose a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        (tmp / "frames").mkdir()
        (tmp / "ground_truth").mkdir()
        clouds = []
        for frame in tqdm(frames, total=n_frames, desc="generating frames", unit="frame", disable=not progress):
            name = f"frame_{frame.index:06d}"
            _write_cloud(tmp / "frames" / f"{name}.ply", frame.points, frame.normals)
            np.save(tmp / "ground_truth" / f"{name}.npy", frame.truth)
            if bags:
                clouds.append((frame.stamp_ns, frame.points, frame.normals))
        names = {"ros1": "walk.bag", "ros2_mcap": "walk_mcap", "ros2_sqlite3": "walk_sqlite3"}
        for fmt in bags:
            if fmt not in names:
                raise ValueError(f"unknown bag format {fmt!r}; known: {sorted(names)}")
            write_bag_clouds(tmp / names[fmt], clouds, topic="/points", frame_id="scanner", format=fmt)
        meta = {**meta, "bags": {fmt: names[fmt] for fmt in bags}, "topic": "/points",
                "licence": "generated from the CC0 MakeHuman template shipped with ds_registration: CC0"}
        (tmp / "recording.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")
        os.chmod(tmp, 0o755)  # mkdtemp makes it private
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
