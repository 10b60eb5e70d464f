"""Point subsampling."""

from __future__ import annotations

import numpy as np
import scipy.spatial

__all__ = ["farthest_point_sampling"]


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
