"""Rigid pre-alignment of a template to a scan, as a starting pose for non-rigid registration.

FPFH features (Rusu et al. 2009, from Open3D) matched by RANSAC (Fischler & Bolles 1981) or Fast Global
Registration (Zhou et al. 2016, from Open3D), then point-to-plane ICP (Chen & Medioni 1992).

RANSAC and ICP are this module's own (numpy, a seeded generator, one fixed order of every sum) rather than
Open3D's, because Open3D's run in parallel threads and are not reproducible: two calls with the same seed
returned poses 0.13 apart in rotation, and ICP's result varies in the last bits, which Deep Shells' global
stage can turn into a different map (measured on the batch benchmark, docs/batch.md). Here the same inputs
and seed give the same pose bit for bit, whatever the number of threads or workers.

References
----------
M. A. Fischler, R. C. Bolles, "Random sample consensus", CACM 24(6), 1981.
R. B. Rusu, N. Blodow, M. Beetz, "Fast point feature histograms (FPFH) for 3D registration", ICRA 2009.
Q.-Y. Zhou, J. Park, V. Koltun, "Fast global registration", ECCV 2016.
Y. Chen, G. Medioni, "Object modelling by registration of multiple range images", IVC 10(3), 1992.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import scipy.spatial

from ds_registration.geometry.rigid import check_rigid_transform
from ds_registration.scan.meshing import ScanError, as_points, open3d_cloud

logger = logging.getLogger(__name__)

__all__ = ["rigid_prealign", "ransac_pose", "point_to_plane_icp"]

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
    features are then fitted by RANSAC (``method="ransac"``, :func:`ransac_pose`: 3-point samples of mutual
    feature neighbours, edge-length and distance checks, inlier distance 1.5 voxels) or by Fast Global
    Registration (``method="fgr"``, Open3D's). Refinement (``refine=True``, :func:`point_to_plane_icp`):
    point-to-plane ICP on clouds downsampled at half the voxel, correspondence distance 1.5 voxels, from
    the global (or known) pose.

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
        Seeds RANSAC's sampling: the same inputs and seed give the same pose, bit for bit.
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
    Symmetric objects have several equally good poses; features cannot tell them apart. Deep Shells' global
    stage therefore races this pose against others (:mod:`ds_registration.matching.global_stage`) instead of
    trusting it. ``method="fgr"`` is Open3D's and not guaranteed reproducible.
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
        s_down, t_down = prepared(src, voxel), prepared(tgt, voxel)
        if len(s_down.points) < 10 or len(t_down.points) < 10:
            raise ScanError(f"voxel {voxel:.4g} leaves fewer than 10 points in a cloud; pass a smaller voxel")
        feature = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
        s_fpfh = reg.compute_fpfh_feature(s_down, feature)
        t_fpfh = reg.compute_fpfh_feature(t_down, feature)
        distance = 1.5 * voxel
        if method == "ransac":
            transform, fitness, rmse = ransac_pose(
                np.asarray(s_down.points), np.asarray(t_down.points), np.asarray(s_fpfh.data).T, np.asarray(t_fpfh.data).T,
                distance, seed=seed, max_iterations=max_iterations,
            )
        else:
            result = reg.registration_fgr_based_on_feature_matching(
                s_down, t_down, s_fpfh, t_fpfh,
                reg.FastGlobalRegistrationOption(maximum_correspondence_distance=distance),
            )
            transform, fitness, rmse = np.asarray(result.transformation, dtype=np.float64), result.fitness, result.inlier_rmse
        info.update(method=method, global_fitness=float(fitness), global_rmse=float(rmse))
        if fitness == 0:
            logger.warning("global registration found no inlier correspondences; the pose is unreliable")

    if refine:
        fine = 0.5 * voxel
        s_fine, t_fine = prepared(src, fine), prepared(tgt, fine)
        transform, fitness, rmse = point_to_plane_icp(
            np.asarray(s_fine.points), np.asarray(t_fine.points), np.asarray(t_fine.normals), transform, 1.5 * voxel
        )
        info.update(fitness=fitness, inlier_rmse=rmse)
    info["seconds"] = round(time.perf_counter() - start, 4)
    logger.info("rigid pre-alignment (%s): %s", info["method"], {k: v for k, v in info.items() if k != "method"})
    return transform, info


def _pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


def _fitness(tree: scipy.spatial.cKDTree, moved: np.ndarray, distance: float) -> tuple[float, float]:
    """Open3D's figures: the fraction of ``moved`` within ``distance`` of the tree's cloud, and their RMS distance."""
    d, _ = tree.query(moved, distance_upper_bound=distance)
    inlier = np.isfinite(d)
    return float(inlier.mean()), float(np.sqrt(np.mean(d[inlier] ** 2))) if inlier.any() else 0.0


def ransac_pose(
    source: np.ndarray,
    target: np.ndarray,
    source_features: np.ndarray,
    target_features: np.ndarray,
    distance: float,
    *,
    seed: int = 0,
    max_iterations: int = 100_000,
    confidence: float = 0.999,
    edge_ratio: float = 0.9,
    batch: int = 1000,
) -> tuple[np.ndarray, float, float]:
    r"""RANSAC over feature correspondences: the rigid motion that puts most of ``source`` on ``target``.

    Correspondences are mutual nearest neighbours in feature space (all source points' nearest
    neighbours if fewer than 30 are mutual). Each hypothesis fits a rotation and translation (Kabsch) to
    three correspondences :math:`(s_a, q_a)` drawn at random, and survives if its edges agree,
    :math:`\text{ratio} \le \lVert s_a - s_b\rVert / \lVert q_a - q_b\rVert \le 1/\text{ratio}`, and each of
    its three points lands within ``distance`` of its partner (Open3D's edge-length and distance
    checkers). Survivors are ranked by their correspondence inliers; the best few of every batch are scored
    by their fitness — the fraction of all source points within ``distance`` of the target — and the best
    is kept. Sampling stops after ``max_iterations`` hypotheses, or once the best hypothesis' inlier ratio
    :math:`w` makes :math:`N = \log(1 - \text{confidence}) / \log(1 - w^3)` hypotheses enough.

    Parameters
    ----------
    source, target : (n, 3), (m, 3) float arrays
    source_features, target_features : (n, d), (m, d) float arrays, e.g. FPFH
    distance : float — inlier distance
    seed : int — seeds the sampling (``numpy.random.default_rng``)

    Returns
    -------
    transform : (4, 4) float64 — moves ``source`` onto ``target`` (the identity if no hypothesis survived)
    fitness, rmse : float — inlier fraction of ``source`` and RMS inlier distance under ``transform``
    """
    rng = np.random.default_rng(seed)
    forward = scipy.spatial.cKDTree(target_features).query(source_features)[1]
    backward = scipy.spatial.cKDTree(source_features).query(target_features)[1]
    mutual = np.flatnonzero(backward[forward] == np.arange(len(source)))
    pairs_s = mutual if len(mutual) >= 30 else np.arange(len(source))
    cs, ct = source[pairs_s], target[forward[pairs_s]]
    tree = scipy.spatial.cKDTree(target)
    best, best_fitness, best_rmse, best_inliers = np.eye(4), 0.0, 0.0, 0
    needed, done = max_iterations, 0
    while done < min(needed, max_iterations):
        n = min(batch, max_iterations - done)
        done += n
        pick = rng.integers(0, len(cs), size=(n, 3))
        s3, t3 = cs[pick], ct[pick]  # (n, 3 points, 3)
        ls = np.linalg.norm(s3 - np.roll(s3, 1, axis=1), axis=2)
        lt = np.linalg.norm(t3 - np.roll(t3, 1, axis=1), axis=2)
        keep = np.all((ls >= edge_ratio * lt) & (lt >= edge_ratio * ls) & (ls > 0), axis=1)
        if not keep.any():
            continue
        s3, t3 = s3[keep], t3[keep]
        ms, mt = s3.mean(1, keepdims=True), t3.mean(1, keepdims=True)
        u, _, vt = np.linalg.svd(np.swapaxes(t3 - mt, 1, 2) @ (s3 - ms))
        flip = np.sign(np.linalg.det(u @ vt))
        u[:, :, 2] *= flip[:, None]
        rotation = u @ vt
        translation = mt[:, 0] - np.einsum("bij,bj->bi", rotation, ms[:, 0])
        moved3 = np.einsum("bij,bkj->bki", rotation, s3) + translation[:, None]
        ok = np.all(np.linalg.norm(moved3 - t3, axis=2) < distance, axis=1)
        if not ok.any():
            continue
        rotation, translation = rotation[ok], translation[ok]
        moved = np.einsum("bij,kj->bki", rotation, cs) + translation[:, None]
        inliers = (np.linalg.norm(moved - ct, axis=2) < distance).sum(1)
        for i in np.argsort(-inliers, kind="stable")[:5]:
            fitness, rmse = _fitness(tree, source @ rotation[i].T + translation[i], distance)
            if fitness > best_fitness or (fitness == best_fitness and rmse < best_rmse):
                best, best_fitness, best_rmse = _pose(rotation[i], translation[i]), fitness, rmse
        if inliers.max() > best_inliers:
            best_inliers = int(inliers.max())
            w = best_inliers / len(cs)
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - w**3, 1e-12)))) if w < 1 else 0
    return best, best_fitness, best_rmse


def point_to_plane_icp(
    source: np.ndarray,
    target: np.ndarray,
    target_normals: np.ndarray,
    init: np.ndarray,
    distance: float,
    *,
    max_iterations: int = 60,
    tolerance: float = 1e-7,
    tree: "scipy.spatial.cKDTree | None" = None,
) -> tuple[np.ndarray, float, float]:
    r"""Point-to-plane ICP (Chen & Medioni 1992): refine ``init`` so that ``source`` lies on ``target``'s planes.

    Every iteration pairs each moved source point with its nearest target point within ``distance`` and
    solves the linearised problem :math:`\min_{\omega, t} \sum_i ((p_i \times n_i) \cdot \omega + n_i \cdot t
    + (p_i - q_i) \cdot n_i)^2` for a small rotation :math:`\omega` (applied exactly, by Rodrigues' formula)
    and a translation. Stops when fitness and RMS change by less than ``tolerance`` (relative), as Open3D's.

    Returns
    -------
    transform : (4, 4) float64
    fitness, rmse : float — inlier fraction of ``source`` and RMS inlier distance, at ``transform``

    ``tree``: a k-d tree of ``target``, for callers that run many ICPs onto one target.
    """
    tree = scipy.spatial.cKDTree(target) if tree is None else tree
    pose = np.asarray(init, dtype=np.float64).copy()
    fitness = rmse = 0.0
    for _ in range(max_iterations):
        moved = source @ pose[:3, :3].T + pose[:3, 3]
        d, j = tree.query(moved, distance_upper_bound=distance)
        inlier = np.isfinite(d)
        if inlier.sum() < 6:
            break
        new_fitness, new_rmse = float(inlier.mean()), float(np.sqrt(np.mean(d[inlier] ** 2)))
        converged = abs(new_fitness - fitness) < tolerance * max(new_fitness, 1e-12) and abs(new_rmse - rmse) < tolerance * max(new_rmse, 1e-12)
        fitness, rmse = new_fitness, new_rmse
        if converged:
            break
        p, q, n = moved[inlier], target[j[inlier]], target_normals[j[inlier]]
        a = np.hstack([np.cross(p, n), n])
        b = -np.einsum("ij,ij->i", p - q, n)
        x = np.linalg.lstsq(a.T @ a, a.T @ b, rcond=None)[0]
        omega, angle = x[:3], np.linalg.norm(x[:3])
        step = np.eye(4)
        if angle > 0:
            k = np.cross(np.eye(3), omega / angle)  # the cross-product matrix of the unit axis
            step[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        step[:3, 3] = x[3:]
        pose = step @ pose
    return pose, fitness, rmse
