"""Point subsampling."""

from __future__ import annotations

import numpy as np
import scipy.spatial

__all__ = ["farthest_point_sampling", "surface_samples"]


def farthest_point_sampling(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices of ``count`` points chosen greedily, each the farthest from those already chosen.

    Open3D's C++ implementation (13× faster than a numpy loop at 5k points), started at point
    ``seed mod n``; the chosen points are mapped back to indices exactly (they are input points).
    """
    import open3d as o3d

    n = points.shape[0]
    if count >= n:
        return np.arange(n)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(points, dtype=np.float64)))
    chosen = np.asarray(cloud.farthest_point_down_sample(count, start_index=int(seed) % n).points)
    return scipy.spatial.cKDTree(points).query(chosen)[1].astype(np.int64)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points drawn uniformly by area on the triangle mesh, and their faces' unit normals (the faces'
    winding decides the side): ``(points (count, 3), normals (count, 3))``, reproducible for a ``seed``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    corners = vertices[np.asarray(faces)]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise ValueError("the mesh has no area to sample")
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(faces), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1  # fold the unit square onto the triangle
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    c = corners[chosen]
    points = c[:, 0] + u[:, None] * (c[:, 1] - c[:, 0]) + v[:, None] * (c[:, 2] - c[:, 0])
    return points, cross[chosen] / np.maximum(area[chosen], 1e-300)[:, None]
