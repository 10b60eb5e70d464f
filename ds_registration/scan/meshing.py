r"""From a 3D-scanner point cloud to a clean registration-ready mesh.

:func:`mesh_point_cloud` turns an (optionally oriented) point cloud into one connected,
edge-manifold triangle mesh at the library's unified resolution:

1. *validate*: an (n, 3) finite array of at least :data:`MIN_POINTS` points (:class:`ScanError` names
   what is wrong);
2. *downsample*: a voxel grid, only when there are more than ``max_points`` points, with the voxel
   size chosen so that about ``max_points`` survive (so every later stage is bounded: a 5M-point
   cloud costs about as much as a 300k one);
3. *outliers*: statistical outlier removal (a point whose mean distance to its 20 nearest
   neighbours exceeds the cloud's mean by ``outlier_std_ratio`` standard deviations is dropped);
4. *normals*: estimated when missing, by PCA over neighbours within ``normal_radius_factor`` times the
   median point spacing (Open3D ``KDTreeSearchParamHybrid``, at most 30), then oriented. With
   ``camera_locations``: towards a camera that sees the point (a coarse z-buffer per camera decides
   visibility; one location per point is used as is), then a vote of the 10 nearest neighbours
   fixes stragglers. Without: propagation over a k-NN graph of a subsample of at most 20,000 points
   (Hoppe et al. 1992, ``orient_normals_consistent_tangent_plane``), turned as a whole to point away
   from the centroid, copied in sign to every point from its nearest subsample point, and voted; if
   propagation fails, every normal points away from the centroid;
5. *poisson*: screened Poisson reconstruction (Kazhdan & Hoppe 2013) at octree ``depth``, single
   threaded by default so that the result is reproducible;
6. *trim*: vertices whose Poisson density (how many input points support them: low where the
   surface was extrapolated over a hole) is below its ``density_quantile`` quantile are removed;
7. *repair*: :func:`ds_registration.geometry.remesh.repair_mesh` (largest component, no non-manifold edge, no
   degenerate or duplicated face);
8. *remesh*: :func:`ds_registration.geometry.remesh.remesh` to ``target_vertices``.

The rigid step that follows is :func:`ds_registration.scan.prealign.rigid_prealign`.

References
----------
M. Kazhdan, H. Hoppe, "Screened Poisson surface reconstruction", ACM TOG 32(3), 2013.
H. Hoppe et al., "Surface reconstruction from unorganized points", SIGGRAPH 1992.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import scipy.spatial

from ds_registration.display import CompactRepr
from ds_registration.geometry.remesh import RemeshError, remesh, repair_mesh

logger = logging.getLogger(__name__)

__all__ = ["ScanError", "ScanMesh", "MIN_POINTS", "mesh_point_cloud", "point_spacing", "as_points", "open3d_cloud"]

#: Fewer points than this cannot describe a surface worth meshing.
MIN_POINTS = 100


class ScanError(ValueError):
    """Raised for a point cloud that cannot be meshed or aligned (empty, too small, non-finite, ...)."""


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class ScanMesh(CompactRepr):
    """The mesh made from a scan.

    Attributes
    ----------
    vertices : (k, 3) float64
        In the cloud's units.
    faces : (l, 3) int64
        One connected, edge-manifold component, outward wound when closed.
    densities : (k,) float64
        Poisson density at each vertex (that of the nearest vertex of the trimmed Poisson mesh):
        low values mark surface that was filled in rather than measured.
    report : dict
        ``counts`` (points and mesh sizes after every stage), ``seconds`` (per stage and ``total``),
        ``parameters`` (the voxel size, normal radius, orientation method, density threshold, ...
        actually used).
    """

    vertices: np.ndarray
    faces: np.ndarray
    densities: np.ndarray
    report: dict

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])


def as_points(points: Any, what: str = "point cloud") -> np.ndarray:
    if hasattr(points, "points") and hasattr(points, "has_normals"):  # open3d PointCloud
        points = np.asarray(points.points)
    p = np.asarray(points)
    if p.size == 0:
        raise ScanError(f"the {what} is empty")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ScanError(f"the {what} must be an (n, 3) array, got shape {p.shape}")
    if not np.issubdtype(p.dtype, np.number):
        raise ScanError(f"the {what} must be numeric, got dtype {p.dtype}")
    p = p.astype(np.float64)
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise ScanError(
            f"the {what} has {int(bad.sum())} points with NaN or inf coordinates (first at index "
            f"{int(np.flatnonzero(bad)[0])}); drop them first, e.g. points[np.isfinite(points).all(axis=1)]"
        )
    if p.shape[0] < MIN_POINTS:
        raise ScanError(f"the {what} has only {p.shape[0]} points; at least {MIN_POINTS} are needed")
    if not np.ptp(p, axis=0).max() > 0:
        raise ScanError(f"all points of the {what} coincide")
    return p


def point_spacing(points: np.ndarray, *, sample: int = 10_000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on a seeded subsample of ``sample``)."""
    p = np.asarray(points, dtype=np.float64)
    tree = scipy.spatial.cKDTree(p)
    query = p if p.shape[0] <= sample else p[np.random.default_rng(seed).choice(p.shape[0], sample, replace=False)]
    distance, _ = tree.query(query, k=2)
    spacing = float(np.median(distance[:, 1]))
    if not spacing > 0:  # many duplicates: fall back to a mean over non-zero distances
        nonzero = distance[:, 1][distance[:, 1] > 0]
        spacing = float(nonzero.mean()) if nonzero.size else 0.0
    if not spacing > 0:
        raise ScanError("cannot measure the point spacing: the points are all duplicates")
    return spacing


def open3d_cloud(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    return pcd


def _vote(points: np.ndarray, normals: np.ndarray, k: int = 10, rounds: int = 3) -> np.ndarray:
    """Flip normals that disagree with most of their ``k`` nearest neighbours (weighted by |cos|)."""
    _, nbr = scipy.spatial.cKDTree(points).query(points, k=k + 1)
    nbr = nbr[:, 1:]
    for _ in range(rounds):
        agreement = np.einsum("ij,ikj->ik", normals, normals[nbr]).sum(axis=1)
        flip = agreement < 0
        if not flip.any():
            break
        normals[flip] *= -1
    return normals


def _seeing_camera(points: np.ndarray, normals: np.ndarray, cameras: np.ndarray, spacing: float) -> np.ndarray:
    """(n, 3) for each point, the location of a camera that sees it.

    Visibility by a coarse z-buffer: each camera's view is binned in cells of about three point
    spacings (at the cloud's distance), and a point is visible if it lies within four spacings of
    the nearest point of its cell. Of the cameras that see a point, the one facing its (unsigned)
    normal most squarely is chosen; a point no camera sees gets the nearest camera.
    """
    centre = points.mean(axis=0)
    best = np.full(points.shape[0], -1.0)
    choice = scipy.spatial.cKDTree(cameras).query(points)[1]
    for c, cam in enumerate(cameras):
        forward = centre - cam
        distance_to_centre = np.linalg.norm(forward)
        if not distance_to_centre > 0:
            continue
        forward /= distance_to_centre
        helper = np.eye(3)[np.argmin(np.abs(forward))]
        right = np.cross(forward, helper)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        d = points - cam
        depth = np.linalg.norm(d, axis=1)
        ahead = d @ forward
        front = ahead > 1e-9 * distance_to_centre
        cell = 3.0 * spacing / distance_to_centre
        x = np.floor((d @ right) / np.where(front, ahead, 1.0) / cell).astype(np.int64)
        y = np.floor((d @ up) / np.where(front, ahead, 1.0) / cell).astype(np.int64)
        x, y = np.where(front, x, 0), np.where(front, y, 0)
        x -= x.min()
        y -= y.min()
        _, cell_id = np.unique(x * (int(y.max()) + 1) + y, return_inverse=True)
        nearest = np.full(cell_id.max() + 1, np.inf)
        np.minimum.at(nearest, cell_id[front], depth[front])
        visible = front & (depth <= nearest[cell_id] + 4.0 * spacing)
        facing = np.abs(np.einsum("ij,ij->i", normals, d)) / np.maximum(depth, 1e-300)
        better = visible & (facing > best)
        best[better] = facing[better]
        choice[better] = c
    return cameras[choice]


def _orient(pcd, points: np.ndarray, camera_locations: np.ndarray | None, k: int, seed: int, max_graph: int = 20_000) -> str:
    """Orient ``pcd``'s (estimated) normals in place; returns the method that was used.

    With cameras, each normal is turned towards the nearest camera (or its own sensor, given one per
    point), then a neighbour vote fixes the points a farther camera saw. Without, the normals of at
    most ``max_graph`` points (a seeded subsample) are oriented by propagation over a k-NN graph,
    made to point away from the centroid on the whole, and copied in sign to every point from its
    nearest subsample point, then voted.
    """
    import open3d as o3d

    normals = np.array(pcd.normals)
    centroid = points.mean(axis=0)
    if camera_locations is not None:
        cams = np.asarray(camera_locations, dtype=np.float64)
        if cams.shape == points.shape:
            to_camera = cams - points
            method = "towards each point's sensor"
        else:
            to_camera = _seeing_camera(points, normals, cams, point_spacing(points, seed=seed)) - points
            method = "towards a camera that sees the point (z-buffer), voted"
        normals[np.einsum("ij,ij->i", normals, to_camera) < 0] *= -1
        if cams.shape != points.shape:
            normals = _vote(points, normals)
        pcd.normals = o3d.utility.Vector3dVector(normals)
        return method
    n = points.shape[0]
    sub = np.arange(n) if n <= max_graph else np.sort(np.random.default_rng(seed).choice(n, max_graph, replace=False))
    graph = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[sub]))
    graph.normals = o3d.utility.Vector3dVector(normals[sub])
    try:
        graph.orient_normals_consistent_tangent_plane(k)
        reference = np.asarray(graph.normals)
        # Propagation fixes the relative signs; a closed scan's normals point away from its centroid.
        if np.einsum("ij,ij->i", reference, points[sub] - centroid).mean() < 0:
            reference = -reference
        _, nearest = scipy.spatial.cKDTree(points[sub]).query(points)
        normals[np.einsum("ij,ij->i", normals, reference[nearest]) < 0] *= -1
        method = "consistent tangent planes"
    except RuntimeError as exc:  # Open3D raises when the k-NN graph is degenerate
        logger.warning("consistent normal orientation failed (%s); orienting away from the centroid", exc)
        normals[np.einsum("ij,ij->i", normals, points - centroid) < 0] *= -1
        method = "away from the centroid"
    pcd.normals = o3d.utility.Vector3dVector(_vote(points, normals))
    return method


def mesh_point_cloud(
    points: Any,
    normals: np.ndarray | None = None,
    *,
    depth: int = 8,
    density_quantile: float = 0.02,
    camera_locations: np.ndarray | None = None,
    target_vertices: int | None = 5000,
    max_points: int = 300_000,
    outlier_std_ratio: float | None = 2.0,
    normal_radius_factor: float = 4.0,
    orient_k: int = 15,
    poisson_threads: int = 1,
    seed: int = 0,
) -> ScanMesh:
    """Mesh a scanned point cloud into one clean surface at the unified resolution.

    Parameters
    ----------
    points : (n, 3) array_like or open3d.geometry.PointCloud
        Scanned points, any units. An Open3D cloud's normals are used when ``normals`` is None.
    normals : (n, 3) array_like, optional
        Oriented normals (outward, or towards the sensor). Estimated and oriented when missing.
    depth : int
        Poisson octree depth (6–11): the finest grid has :math:`2^{depth}` cells per side of the
        cloud's bounding cube; 8 resolves about 1/256 of the object's size. 7 is about 4× faster and
        still finer than a 5,000-vertex result needs (on a 100k-point scan: 2.4 s against 9.5 s).
    density_quantile : float in [0, 1)
        Fraction of the lowest-density Poisson vertices removed (0: keep the closed surface).
    camera_locations : (c, 3) or (n, 3) array_like, optional
        Sensor centres: each estimated normal is turned towards a camera that sees its point (a coarse
        z-buffer per camera), or towards the point's own sensor when one row per point is given (such
        rows are dropped, with a log line, if the cloud has to be voxel-downsampled). Not used when
        ``normals`` is given.
    target_vertices : int or None
        Vertex count of the result (:func:`ds_registration.geometry.remesh.remesh`); None keeps the repaired
        Poisson mesh.
    max_points : int
        Clouds larger than this are voxel-downsampled to about this many points first.
    outlier_std_ratio : float or None
        Statistical outlier removal threshold (20 neighbours); None disables it.
    normal_radius_factor : float
        Normal-estimation radius in units of the median point spacing (at most 30 neighbours).
    orient_k : int
        Neighbours of the graph that propagates the normal orientation.
    poisson_threads : int
        Threads for the Poisson solver. 1 (default) makes the result reproducible bit for bit;
        -1 uses all cores (faster, but the summation order, hence the last digits, vary by run).
    seed : int
        Seeds the subsamples used for the point spacing and the orientation graph.

    Returns
    -------
    ScanMesh

    Raises
    ------
    ScanError
        Empty cloud, fewer than :data:`MIN_POINTS` points, NaN/inf coordinates or normals, bad shapes
        or parameters, or a reconstruction that leaves no usable surface.
    """
    import open3d as o3d

    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    counts: dict[str, int] = {}
    params: dict[str, Any] = {"depth": int(depth), "density_quantile": float(density_quantile)}

    def lap(stage: str, since: float) -> float:
        now = time.perf_counter()
        seconds[stage] = round(now - since, 4)
        return now

    if normals is None and hasattr(points, "has_normals") and points.has_normals():
        normals = np.asarray(points.normals)
    p = as_points(points)
    counts["input_points"] = int(p.shape[0])
    if not 1 <= int(depth) <= 16:
        raise ScanError(f"depth must be between 1 and 16, got {depth}")
    if not 0.0 <= density_quantile < 1.0:
        raise ScanError(f"density_quantile must be in [0, 1), got {density_quantile}")
    if max_points < MIN_POINTS:
        raise ScanError(f"max_points must be at least {MIN_POINTS}, got {max_points}")
    if target_vertices is not None and target_vertices < 4:
        raise ScanError(f"target_vertices must be at least 4 (or None), got {target_vertices}")
    n = None
    if normals is not None:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != p.shape:
            raise ScanError(f"normals must have the points' shape {p.shape}, got {n.shape}")
        if not np.isfinite(n).all():
            raise ScanError(f"{int((~np.isfinite(n).all(axis=1)).sum())} normals are NaN or inf")
        length = np.linalg.norm(n, axis=1)
        if (length == 0).any():
            raise ScanError(f"{int((length == 0).sum())} normals have zero length; pass normals=None to estimate them")
        n = n / length[:, None]
    cams = None
    if camera_locations is not None:
        cams = np.asarray(camera_locations, dtype=np.float64).reshape(-1, 3)
        if cams.shape[0] == 0 or not np.isfinite(cams).all():
            raise ScanError("camera_locations must be a non-empty, finite (c, 3) array")
    t = lap("validate", t_start)

    pcd = open3d_cloud(p, n)
    if len(pcd.points) > max_points:
        logger.info("%d points: voxel-downsampling to about max_points = %d", len(pcd.points), max_points)
        q = np.asarray(pcd.points)
        # Occupied voxels of a surface grow like 1 / voxel²: two corrections reach ~max_points.
        voxel = point_spacing(q, seed=seed) * np.sqrt(len(pcd.points) / max_points)
        for _ in range(3):
            down = pcd.voxel_down_sample(voxel)
            ratio = len(down.points) / max_points
            if 0.8 <= ratio <= 1.0:
                break
            voxel *= np.sqrt(ratio / 0.9)
        pcd = down
        if cams is not None and cams.shape[0] == p.shape[0]:
            cams = None  # per-point sensors are lost in the voxel average; normals come averaged too
            logger.info("per-point camera locations are dropped by downsampling; orienting without them")
        params["voxel_size"] = float(voxel)
    counts["after_downsampling"] = len(pcd.points)
    t = lap("downsample", t)

    # After the voxel grid: the 20-neighbour statistic costs ~70 s on 5M points, ~4 s on 300k; an
    # isolated outlier stays an isolated voxel, so it is still found.
    if outlier_std_ratio is not None:
        pcd, kept = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=float(outlier_std_ratio))
        if cams is not None and cams.shape[0] == p.shape[0]:
            cams = cams[np.asarray(kept)]
    counts["after_outlier_removal"] = len(pcd.points)
    t = lap("outliers", t)
    q = np.asarray(pcd.points)
    if q.shape[0] < MIN_POINTS:
        raise ScanError(f"only {q.shape[0]} points are left after outlier removal; at least {MIN_POINTS} are needed")

    spacing = point_spacing(q, seed=seed)
    params["point_spacing"] = spacing
    if not pcd.has_normals():
        radius = normal_radius_factor * spacing
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
        params["normal_radius"] = float(radius)
        params["orientation"] = _orient(pcd, q, cams, orient_k, seed)
    else:
        params["orientation"] = "given"
    t = lap("normals", t)

    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=int(depth), n_threads=int(poisson_threads)
    )
    density = np.asarray(density)
    counts["poisson_vertices"] = len(mesh.vertices)
    counts["poisson_faces"] = len(mesh.triangles)
    if len(mesh.triangles) == 0:
        raise ScanError("Poisson reconstruction produced no surface (are the normals consistent?)")
    t = lap("poisson", t)

    if density_quantile > 0:
        threshold = float(np.quantile(density, density_quantile))
        mesh.remove_vertices_by_mask(density < threshold)
        density = density[density >= threshold]
        params["density_threshold"] = threshold
    counts["trimmed_vertices"] = len(mesh.vertices)
    pv, pf = np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)
    if pf.shape[0] == 0:
        raise ScanError("no surface is left after density trimming; lower density_quantile")
    t = lap("trim", t)

    try:
        rv, rf = repair_mesh(pv, pf, what="Poisson mesh")
    except RemeshError as exc:
        raise ScanError(f"the reconstructed surface cannot be repaired: {exc}") from exc
    counts["repaired_vertices"] = int(rv.shape[0])
    counts["repaired_faces"] = int(rf.shape[0])
    t = lap("repair", t)

    if target_vertices is not None:
        try:
            rv, rf = remesh(rv, rf, int(target_vertices), seed=seed)
        except RemeshError as exc:
            raise ScanError(f"remeshing the reconstructed surface failed: {exc}") from exc
    t = lap("remesh", t)

    _, nearest = scipy.spatial.cKDTree(pv).query(rv)
    vertex_density = density[nearest].astype(np.float64)
    edges = np.sort(np.concatenate([rf[:, [0, 1]], rf[:, [1, 2]], rf[:, [2, 0]]]), axis=1)
    _, edge_counts = np.unique(edges[:, 0] * rv.shape[0] + edges[:, 1], return_counts=True)
    counts["vertices"] = int(rv.shape[0])
    counts["faces"] = int(rf.shape[0])
    counts["boundary_edges"] = int((edge_counts == 1).sum())
    seconds["total"] = round(time.perf_counter() - t_start, 4)
    report = {"counts": counts, "seconds": seconds, "parameters": params}
    logger.info(
        "meshed %d points → %d vertices (%d boundary edges) in %.2f s: %s",
        counts["input_points"], counts["vertices"], counts["boundary_edges"], seconds["total"],
        ", ".join(f"{k} {v:.2f}" for k, v in seconds.items() if k != "total"),
    )
    return ScanMesh(vertices=rv, faces=rf, densities=vertex_density, report=report)


