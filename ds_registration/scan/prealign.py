"""Rigid pre-alignment of a template to a scan, as a starting pose for non-rigid registration.

FPFH features (Rusu et al. 2009) matched by RANSAC or Fast Global Registration (Zhou et al. 2016),
then point-to-plane ICP (Chen & Medioni 1992), all from Open3D.

References
----------
R. B. Rusu, N. Blodow, M. Beetz, "Fast point feature histograms (FPFH) for 3D registration", ICRA 2009.
Q.-Y. Zhou, J. Park, V. Koltun, "Fast global registration", ECCV 2016.
Y. Chen, G. Medioni, "Object modelling by registration of multiple range images", IVC 10(3), 1992.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ds_registration.geometry.rigid import check_rigid_transform
from ds_registration.scan.meshing import ScanError, as_points, open3d_cloud

logger = logging.getLogger(__name__)

__all__ = ["rigid_prealign"]


def rigid_prealign(
    source_points: Any,
    target_points: Any,
    *,
    voxel: float | None = None,
    known_pose: np.ndarray | None = None,
    method: str = "ransac",
    refine: bool = True,
    seed: int = 0,
    max_iterations: int = 100_000,
) -> tuple[np.ndarray, dict]:
    """Rigid motion that moves ``source_points`` onto ``target_points``.

    Global step (skipped when ``known_pose`` is given): both clouds are voxel-downsampled, normals
    estimated (radius 2 voxels) and FPFH features computed (radius 5 voxels); correspondences between
    features are then fitted by RANSAC (``method="ransac"``: 3-point samples, edge-length and distance
    checks, inlier distance 1.5 voxels) or by Fast Global Registration (``method="fgr"``). Refinement
    (``refine=True``): point-to-plane ICP on clouds downsampled at half the voxel, correspondence
    distance 1.5 voxels, from the global (or known) pose.

    Parameters
    ----------
    source_points, target_points : (n, 3), (m, 3) array_like or open3d.geometry.PointCloud
        In the same units (a scale difference is not a rigid motion).
    voxel : float, optional
        Feature scale; default 1/40 of the larger bounding-box diagonal.
    known_pose : (4, 4) array_like, optional
        A pose known from the set-up (turntable, calibrated rig): the global step is skipped and this
        is refined (or returned as it is with ``refine=False``).
    method : {"ransac", "fgr"}
    refine : bool
        Run ICP after the global step.
    seed : int
        Seeds Open3D's random generator for RANSAC.
    max_iterations : int
        RANSAC iterations (confidence 0.999 may stop it earlier).

    Returns
    -------
    transform : (4, 4) float64
        Homogeneous matrix :math:`T` with :math:`T [x; 1]` the source point :math:`x` in target
        coordinates.
    info : dict
        ``method``, ``voxel``, ``global_fitness`` / ``global_rmse`` (inlier fraction and RMS inlier
        distance of the global step), ``fitness`` / ``inlier_rmse`` (after ICP), ``seconds``.

    Raises
    ------
    ScanError
        Invalid clouds (see :func:`mesh_point_cloud`), a non-rigid ``known_pose``, a bad ``method``.

    Notes
    -----
    Open3D's RANSAC runs in parallel threads, so with several threads two runs with the same seed may
    pick different (equally good) hypotheses; ICP then usually lands on the same pose.
    Symmetric objects have several equally good poses; features cannot tell them apart.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    start = time.perf_counter()
    if method not in ("ransac", "fgr"):
        raise ScanError(f"method must be 'ransac' or 'fgr', got {method!r}")
    src = as_points(source_points, "source cloud")
    tgt = as_points(target_points, "target cloud")
    if voxel is None:
        voxel = max(np.linalg.norm(np.ptp(src, axis=0)), np.linalg.norm(np.ptp(tgt, axis=0))) / 40.0
    if not voxel > 0:
        raise ScanError(f"voxel must be positive, got {voxel}")
    voxel = float(voxel)
    info: dict[str, Any] = {"voxel": voxel}

    def prepared(points: np.ndarray, size: float):
        pcd = open3d_cloud(points).voxel_down_sample(size)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
        return pcd

    if known_pose is not None:
        transform = check_rigid_transform(known_pose, "known_pose", ScanError)
        info["method"] = "known pose"
    else:
        o3d.utility.random.seed(int(seed))
        s_down, t_down = prepared(src, voxel), prepared(tgt, voxel)
        if len(s_down.points) < 10 or len(t_down.points) < 10:
            raise ScanError(f"voxel {voxel:.4g} leaves fewer than 10 points in a cloud; pass a smaller voxel")
        feature = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
        s_fpfh = reg.compute_fpfh_feature(s_down, feature)
        t_fpfh = reg.compute_fpfh_feature(t_down, feature)
        distance = 1.5 * voxel
        if method == "ransac":
            result = reg.registration_ransac_based_on_feature_matching(
                s_down, t_down, s_fpfh, t_fpfh, True, distance,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
                reg.RANSACConvergenceCriteria(int(max_iterations), 0.999),
            )
        else:
            result = reg.registration_fgr_based_on_feature_matching(
                s_down, t_down, s_fpfh, t_fpfh,
                reg.FastGlobalRegistrationOption(maximum_correspondence_distance=distance),
            )
        transform = np.asarray(result.transformation, dtype=np.float64)
        info.update(method=method, global_fitness=float(result.fitness), global_rmse=float(result.inlier_rmse))
        if result.fitness == 0:
            logger.warning("global registration found no inlier correspondences; the pose is unreliable")

    if refine:
        fine = 0.5 * voxel
        s_fine, t_fine = prepared(src, fine), prepared(tgt, fine)
        icp = reg.registration_icp(
            s_fine, t_fine, 1.5 * voxel, transform, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=60),
        )
        transform = np.asarray(icp.transformation, dtype=np.float64)
        info.update(fitness=float(icp.fitness), inlier_rmse=float(icp.inlier_rmse))
    info["seconds"] = round(time.perf_counter() - start, 4)
    logger.info("rigid pre-alignment (%s): %s", info["method"], {k: v for k, v in info.items() if k != "method"})
    return transform, info
