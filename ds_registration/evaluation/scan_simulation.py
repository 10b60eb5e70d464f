r"""Simulated depth-camera scans of a mesh, with exact ground truth for every point.

:func:`simulate_scan` places ``n_cameras`` virtual pinhole depth cameras around a mesh, all looking at
its centroid from evenly spaced azimuths about an up axis (alternately above and below the equator),
casts one ray per pixel with Open3D's Embree ray caster
(:class:`open3d.t.geometry.RaycastingScene`), and fuses the hits into one cloud. Like a real scanner
it drops grazing hits, perturbs each depth along its ray and sprinkles a few outliers.

Measurement model. Camera :math:`c` at :math:`o_c` sends a ray of unit direction :math:`d` through a
pixel; the first hit at depth :math:`t` on triangle :math:`f` with barycentric coordinates
:math:`(\beta_0, \beta_1, \beta_2)` gives

.. math::
    p = o_c + (t + \varepsilon)\, d, \qquad \varepsilon \sim \mathcal N(0, \sigma^2), \qquad
    \sigma = \texttt{noise\_std} \cdot \operatorname{diag}(\text{bounding box}),

kept only if the incidence angle :math:`\arccos |n_f \cdot d|` is below ``max_incidence_deg``.
Hits are then subsampled uniformly to the requested count. Outliers are uniform in the bounding box
enlarged by 10 % and carry ``face_index = -1``. The noise-free hit is
:math:`\sum_k \beta_k v_{F_{f,k}}` (:meth:`SimulatedScan.surface_points`), so ground truth is exact.

Example
-------
>>> from ds_registration.evaluation.synthetic import blob
>>> V, F = blob(5)
>>> scan = simulate_scan(V, F, n_cameras=4, target_points=50_000, seed=1)
>>> scan.points.shape
(50000, 3)
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from ds_registration.display import CompactRepr

logger = logging.getLogger(__name__)

__all__ = ["ScanSimulationError", "SimulatedScan", "simulate_scan", "camera_positions"]


class ScanSimulationError(ValueError):
    """Invalid mesh or camera parameters for :func:`simulate_scan`, or a scan that sees nothing."""


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class SimulatedScan(CompactRepr):
    """One fused simulated scan.

    Attributes
    ----------
    points : (N, 3) float64
        Measured points (noisy hits, then outliers), in the mesh's units.
    normals : (N, 3) float64
        Unit normals of the hit triangles, turned towards the camera that saw them (what a scanner
        reports); random unit vectors for outliers.
    camera_locations : (C, 3) float64
        Camera centres (pass them to :func:`ds_registration.scan.meshing.mesh_point_cloud` to orient normals).
    camera_index : (N,) int64
        The camera that produced each point; -1 for outliers.
    face_index : (N,) int64
        The mesh triangle each ray hit; -1 for outliers, -2 for points on the floor (``floor``).
    barycentric : (N, 3) float64
        Barycentric coordinates of the noise-free hit in that triangle (rows sum to 1); zeros for
        outliers.
    noise_std : float
        The absolute depth-noise standard deviation :math:`\\sigma` used, in mesh units.
    seconds : float
        Time taken.
    """

    points: np.ndarray
    normals: np.ndarray
    camera_locations: np.ndarray
    camera_index: np.ndarray
    face_index: np.ndarray
    barycentric: np.ndarray
    noise_std: float
    seconds: float

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def is_outlier(self) -> np.ndarray:
        """(N,) bool: points that are simulated outliers, not surface measurements."""
        return self.face_index == -1

    @property
    def is_background(self) -> np.ndarray:
        """(N,) bool: points measured on the floor (``simulate_scan(..., floor=...)``), not on the object."""
        return self.face_index == -2

    def surface_points(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(N, 3) noise-free hit positions on the scanned mesh; NaN rows for outliers and floor points."""
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        out = np.full((self.n_points, 3), np.nan)
        hit = self.face_index >= 0
        out[hit] = np.einsum("nk,nkd->nd", self.barycentric[hit], v[f[self.face_index[hit]]])
        return out

    def nearest_vertex(self, faces: np.ndarray) -> np.ndarray:
        """(N,) index of the hit triangle's corner with the largest barycentric weight; -1 for outliers and floor points.

        A ground-truth point-to-vertex correspondence (exact up to half an edge length).
        """
        f = np.asarray(faces, dtype=np.int64)
        out = np.full(self.n_points, -1, dtype=np.int64)
        hit = self.face_index >= 0
        out[hit] = f[self.face_index[hit], np.argmax(self.barycentric[hit], axis=1)]
        return out


def camera_positions(
    centre: np.ndarray,
    distance: float,
    n_cameras: int,
    *,
    elevation_deg: float = 20.0,
    up: np.ndarray = (0.0, 1.0, 0.0),
    azimuth_offset_deg: float = 0.0,
) -> np.ndarray:
    """(C, 3) camera centres on a sphere of radius ``distance`` about ``centre``.

    Azimuths are evenly spaced about ``up`` (starting at ``azimuth_offset_deg``); elevations alternate
    between ``+elevation_deg`` and ``-elevation_deg / 2`` so that top and underside are both seen.
    """
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    # Any unit vector orthogonal to up is the azimuth origin.
    helper = np.eye(3)[np.argmin(np.abs(up))]
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    azimuth = np.deg2rad(azimuth_offset_deg + 360.0 * np.arange(n_cameras) / n_cameras)
    elevation = np.deg2rad(np.where(np.arange(n_cameras) % 2 == 0, elevation_deg, -0.5 * elevation_deg))
    direction = (
        np.cos(elevation)[:, None] * (np.cos(azimuth)[:, None] * e1 + np.sin(azimuth)[:, None] * e2)
        + np.sin(elevation)[:, None] * up
    )
    return np.asarray(centre, dtype=np.float64) + distance * direction


def _pinhole_rays(eye: np.ndarray, target: np.ndarray, up: np.ndarray, fov_deg: float, width: int, height: int) -> np.ndarray:
    """(height·width, 3) unit ray directions of a pinhole camera at ``eye`` looking at ``target``.

    ``fov_deg`` is the horizontal field of view; pixels are square; rays pass through pixel centres.
    """
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along up: any right vector will do
        right = np.cross(forward, np.eye(3)[np.argmin(np.abs(forward))])
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    half_w = np.tan(np.deg2rad(fov_deg) / 2.0)
    half_h = half_w * height / width
    x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half_w
    y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half_h
    xx, yy = np.meshgrid(x, y)
    d = forward + xx.reshape(-1, 1) * right + yy.reshape(-1, 1) * true_up
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def simulate_scan(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    n_cameras: int = 4,
    resolution: tuple[int, int] | None = None,
    fov_deg: float = 60.0,
    noise_std: float = 0.001,
    outlier_fraction: float = 0.01,
    seed: int = 0,
    target_points: int | None = 100_000,
    elevation_deg: float = 20.0,
    up: tuple[float, float, float] = (0.0, 1.0, 0.0),
    max_incidence_deg: float = 80.0,
    distance_factor: float = 1.1,
    floor: float = 0.0,
) -> SimulatedScan:
    """Simulate a multi-view depth scan of a triangle mesh.

    Parameters
    ----------
    vertices : (n, 3) array_like
        Mesh vertices, any units (the default ``up`` is +Y, the human template's frame).
    faces : (m, 3) array_like of int
    n_cameras : int
        Number of depth cameras, evenly spaced in azimuth about ``up``.
    resolution : (width, height) or None
        Pixels per camera. ``None``: 4:3 images just large enough that the hits reach
        ``target_points`` (found with a 160 × 120 trial pass), or 160 × 120 if ``target_points`` is None.
    fov_deg : float
        Horizontal field of view in degrees. Cameras stand at ``distance_factor`` times the distance at
        which the bounding sphere just fills the vertical field of view.
    noise_std : float
        Depth-noise standard deviation along each ray, as a fraction of the bounding-box diagonal
        (0.001: 1 mm on a 1 m object, a good structured-light scanner).
    outlier_fraction : float
        Fraction of the returned points that are outliers, uniform in the enlarged bounding box.
    seed : int
        Seeds noise, subsampling and outliers; the result is a deterministic function of the inputs.
    target_points : int or None
        Number of points returned (hits subsampled uniformly at random, plus outliers); ``None`` keeps
        every hit. Fewer are returned, with a warning, if the cameras see fewer.
    elevation_deg : float
        Camera elevation; alternate cameras stand at ``+elevation_deg`` and ``-elevation_deg / 2``.
    up : (3,) array_like
        The vertical axis cameras turn about.
    max_incidence_deg : float
        Hits whose angle between ray and surface normal exceeds this are dropped (real sensors lose
        grazing returns); 90 keeps all.
    distance_factor : float
        Extra margin (> 0) on the camera distance.
    floor : float
        0: the mesh alone. Otherwise a square floor under it (at its lowest point along ``up``, centred under its
        centroid, side ``floor`` × its extent along ``up``) is in the scene: seen, occluding and occluded like the
        mesh, but not framed by the cameras (what a scanning booth or a robot's camera sees around a person).

    Returns
    -------
    SimulatedScan

    Raises
    ------
    ScanSimulationError
        Empty or non-finite mesh, out-of-range faces, invalid parameters, or no camera sees the mesh.
    """
    import open3d as o3d

    start = time.perf_counter()
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ScanSimulationError(f"vertices must be a non-empty (n, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ScanSimulationError(f"faces must be a non-empty (m, 3) array, got shape {f.shape}")
    if not np.isfinite(v).all():
        raise ScanSimulationError("vertices contain NaN or inf")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ScanSimulationError(f"face indices out of range [0, {v.shape[0] - 1}]")
    if n_cameras < 1:
        raise ScanSimulationError(f"n_cameras must be at least 1, got {n_cameras}")
    if not 0.0 < fov_deg < 180.0:
        raise ScanSimulationError(f"fov_deg must be in (0, 180), got {fov_deg}")
    if noise_std < 0:
        raise ScanSimulationError(f"noise_std must be non-negative, got {noise_std}")
    if not 0.0 <= outlier_fraction < 1.0:
        raise ScanSimulationError(f"outlier_fraction must be in [0, 1), got {outlier_fraction}")
    if target_points is not None and target_points < 1:
        raise ScanSimulationError(f"target_points must be positive or None, got {target_points}")
    if resolution is not None and (len(resolution) != 2 or min(resolution) < 1):
        raise ScanSimulationError(f"resolution must be (width, height) with positive entries, got {resolution}")
    if distance_factor <= 0:
        raise ScanSimulationError(f"distance_factor must be positive, got {distance_factor}")
    if floor < 0:
        raise ScanSimulationError(f"floor must be non-negative, got {floor}")
    rng = np.random.default_rng(seed)
    up_vec = np.asarray(up, dtype=np.float64)

    lo, hi = v.min(axis=0), v.max(axis=0)
    diagonal = float(np.linalg.norm(hi - lo))
    if not diagonal > 0:
        raise ScanSimulationError("the mesh has zero extent")
    centre = v.mean(axis=0)
    radius = float(np.linalg.norm(v - centre, axis=1).max())
    # The vertical (smaller) field of view of a 4:3 image bounds the distance at which the object fits.
    vertical_half = np.arctan(np.tan(np.deg2rad(fov_deg) / 2.0) * 3.0 / 4.0)
    distance = distance_factor * radius / np.sin(vertical_half)
    eyes = camera_positions(centre, distance, n_cameras, elevation_deg=elevation_deg, up=up_vec)

    scene_v, scene_f = v, f
    if floor > 0:
        axis = up_vec / np.linalg.norm(up_vec)
        height = v @ axis
        side = floor * float(np.ptp(height))
        u = np.linalg.svd(np.eye(3) - np.outer(axis, axis))[0][:, :2].T  # two unit vectors across `up`
        base = centre - (centre @ axis - height.min()) * axis
        corners = np.array([base + 0.5 * side * (a * u[0] + b * u[1]) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        scene_v = np.vstack([v, corners])
        scene_f = np.vstack([f, len(v) + np.array([[0, 1, 2], [0, 2, 3]])])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(scene_v.astype(np.float32)), o3d.core.Tensor(scene_f.astype(np.uint32))
    )
    n_outliers_wanted = 0 if target_points is None else int(round(outlier_fraction * target_points))
    hits_wanted = None if target_points is None else target_points - n_outliers_wanted

    def cast(width: int, height: int):
        per_camera = []
        for c, eye in enumerate(eyes):
            d = _pinhole_rays(eye, centre, up_vec, fov_deg, width, height)
            rays = np.hstack([np.broadcast_to(eye, d.shape), d]).astype(np.float32)
            ans = scene.cast_rays(o3d.core.Tensor(rays))
            t = ans["t_hit"].numpy()
            ok = np.isfinite(t)
            prim = ans["primitive_ids"].numpy()[ok].astype(np.int64)
            uv = ans["primitive_uvs"].numpy()[ok].astype(np.float64)
            normal = ans["primitive_normals"].numpy()[ok].astype(np.float64)
            d_ok = d[ok]
            cos_inc = np.abs(np.einsum("ij,ij->i", normal, d_ok))
            keep = cos_inc >= np.cos(np.deg2rad(max_incidence_deg))
            per_camera.append((c, t[ok][keep].astype(np.float64), d_ok[keep], prim[keep], uv[keep], normal[keep]))
        return per_camera

    if resolution is None:
        width, height = 160, 120
        per_camera = cast(width, height)
        n_hits = sum(item[1].size for item in per_camera)
        if n_hits == 0:
            raise ScanSimulationError("no camera ray hits the mesh")
        if hits_wanted is not None and n_hits < hits_wanted:
            grow = np.sqrt(1.05 * hits_wanted / n_hits)
            width, height = int(np.ceil(width * grow)), int(np.ceil(height * grow))
            per_camera = cast(width, height)
    else:
        width, height = int(resolution[0]), int(resolution[1])
        per_camera = cast(width, height)

    cam = np.concatenate([np.full(item[1].size, item[0], dtype=np.int64) for item in per_camera])
    depth = np.concatenate([item[1] for item in per_camera])
    direction = np.concatenate([item[2] for item in per_camera])
    face_index = np.concatenate([item[3] for item in per_camera])
    uv = np.concatenate([item[4] for item in per_camera])
    normal = np.concatenate([item[5] for item in per_camera])
    if depth.size == 0:
        raise ScanSimulationError("no camera ray hits the mesh (within max_incidence_deg)")

    if hits_wanted is not None:
        if depth.size > hits_wanted:
            choice = np.sort(rng.choice(depth.size, size=hits_wanted, replace=False))
            cam, depth, direction, face_index, uv, normal = (
                a[choice] for a in (cam, depth, direction, face_index, uv, normal)
            )
        elif depth.size < hits_wanted:
            logger.warning("the cameras see only %d surface points of the %d wanted", depth.size, hits_wanted)
    sigma = noise_std * diagonal
    measured_depth = depth + rng.normal(scale=sigma, size=depth.size) if sigma > 0 else depth
    points = eyes[cam] + measured_depth[:, None] * direction
    # Embree's (u, v): hit = (1 - u - v) v0 + u v1 + v v2.
    barycentric = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
    on_floor = face_index >= len(f)
    face_index[on_floor], barycentric[on_floor] = -2, 0.0
    # Normals face the camera that saw them.
    normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    normal *= -np.sign(np.einsum("ij,ij->i", normal, direction))[:, None]

    n_outliers = n_outliers_wanted if target_points is not None else int(round(outlier_fraction * depth.size / (1 - outlier_fraction)))
    if n_outliers:
        pad = 0.05 * (hi - lo)
        out_points = rng.uniform(lo - pad, hi + pad, size=(n_outliers, 3))
        out_normals = rng.normal(size=(n_outliers, 3))
        out_normals /= np.linalg.norm(out_normals, axis=1, keepdims=True)
        points = np.vstack([points, out_points])
        normal = np.vstack([normal, out_normals])
        cam = np.concatenate([cam, np.full(n_outliers, -1, dtype=np.int64)])
        face_index = np.concatenate([face_index, np.full(n_outliers, -1, dtype=np.int64)])
        barycentric = np.vstack([barycentric, np.zeros((n_outliers, 3))])

    seconds = time.perf_counter() - start
    logger.info(
        "simulated scan: %d cameras at %dx%d, %d points (%d outliers), sigma %.3g, %.2f s",
        n_cameras, width, height, points.shape[0], n_outliers, sigma, seconds,
    )
    return SimulatedScan(
        points=points,
        normals=normal,
        camera_locations=eyes,
        camera_index=cam,
        face_index=face_index,
        barycentric=barycentric,
        noise_std=sigma,
        seconds=seconds,
    )
