r"""Support planes in a scan: the floor a body stands on, a wall behind it, a table under an object.

A depth camera sees what is around the object as well, and a scanning booth or a robot's camera looking at a person
sees the floor. Poisson meshing then joins the body to the floor into one surface, and nothing downstream can tell the
template where the body ends (measured: four FAUST_r scans with a floor disc of 30 % more points, 11–66 ×100, all
flagged). The template says how flat the object can be, so a plane is background when it is much larger than any
flat part of the template.

**Which planes.** Repeatedly, the plane with most points within :math:`\delta = 0.008\sqrt{\mathrm{area}(T)}` (RANSAC,
Open3D's ``segment_plane`` on a seeded subsample, then refitted to all its points by least squares) is measured by its
*flat area*: its points projected into the plane and counted on a grid of cells of :math:`0.02\sqrt{\mathrm{area}(T)}`,

.. math::
    A_\pi = c^2\,\#\{\text{occupied cells}\}.

The template's own largest flat area :math:`A_T` is measured the same way on points drawn uniformly on its surface. A
scan plane is removed when

.. math::
    A_\pi > \kappa\,A_T \quad (\kappa = 2), \qquad
    \frac{\max(|\{p : s(p) > 0\}|, |\{p : s(p) < 0\}|)}{|\{p : s(p) \neq 0\}|} \ge 0.95,

with :math:`s(p)` the side of the plane of each point off it: a floor or a wall has the object on one side, a slab
through the object has it on both. At most :data:`MAX_PLANES` planes go, and only planes holding at least
:data:`MIN_PLANE_FRACTION` of the points are considered. The points are removed (and the plane's far side with
them); the indices of what is kept map every later correspondence back to the points as given.

References
----------
M. A. Fischler, R. C. Bolles, "Random sample consensus", CACM 24(6), 1981.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import open3d as o3d
import trimesh

from ds_registration.display import CompactRepr
from ds_registration.scan.meshing import ScanError

logger = logging.getLogger(__name__)

__all__ = ["SupportPlanes", "find_support_planes", "without_support_planes", "rows_kept", "planes_still_support", "largest_flat_area", "flat_area"]

#: Slab half-thickness of a plane's points, × √(template area): noise of a structured-light scanner is ~0.1 %.
PLANE_DISTANCE = 0.008
#: Grid cell of the flat-area measure, × √(template area).
FLAT_CELL = 0.02
#: A plane this many times flatter (in area) than the template's flattest part is not the object.
AREA_FACTOR = 2.0
#: Share of the off-plane points that must lie on one side of a support plane.
ONE_SIDED = 0.95
MAX_PLANES = 3
MIN_PLANE_FRACTION = 0.01
_RANSAC_POINTS = 20_000
_TEMPLATE_SAMPLES = 20_000


@dataclasses.dataclass(repr=False)
class SupportPlanes(CompactRepr):
    """What :func:`find_support_planes` found. ``keep`` (n,) bool: the scan points that are not background;
    ``planes``: per removed plane, its unit normal (pointing to the object), offset, points and flat area over the
    template's largest flat area; ``template_flat_area``: that area over the template's area."""

    keep: np.ndarray
    planes: list
    template_flat_area: float


def _plane(points: np.ndarray, distance: float, seed: int) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    sub = points[rng.choice(len(points), size=min(_RANSAC_POINTS, len(points)), replace=False)]
    o3d.utility.random.seed(int(seed))
    model, _ = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub)).segment_plane(distance, 3, 500)
    normal, offset = np.asarray(model[:3], dtype=np.float64), float(model[3])
    scale = np.linalg.norm(normal)
    normal, offset = normal / scale, offset / scale
    # Refit to every point of the slab: the subsample's three points set only where it is.
    inliers = points[np.abs(points @ normal + offset) < distance]
    if len(inliers) >= 3:
        centre = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
        offset = -float(normal @ centre)
    return normal, offset


def flat_area(points: np.ndarray, normal: np.ndarray, cell: float) -> float:
    """Area covered by ``points`` (on a plane with unit ``normal``) on a grid of ``cell``-sized squares in the plane."""
    if len(points) == 0:
        return 0.0
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    cells = np.floor(np.stack([points @ u, points @ v], axis=1) / cell).astype(np.int64)
    return float(len(np.unique(cells, axis=0))) * cell * cell


def largest_flat_area(vertices: np.ndarray, faces: np.ndarray, *, seed: int = 0) -> tuple[float, float]:
    """The template's flattest part: the flat area of the plane holding most of ``_TEMPLATE_SAMPLES`` points drawn
    uniformly on its surface. Returns ``(area, sqrt(surface area))``."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False)
    sqrt_area = float(np.sqrt(mesh.area))
    samples, _ = trimesh.sample.sample_surface(mesh, _TEMPLATE_SAMPLES, seed=seed)
    distance = PLANE_DISTANCE * sqrt_area
    normal, offset = _plane(samples, distance, seed)
    return flat_area(samples[np.abs(samples @ normal + offset) < distance], normal, FLAT_CELL * sqrt_area), sqrt_area


def find_support_planes(points: np.ndarray, template_vertices: np.ndarray, template_faces: np.ndarray, *,
                        seed: int = 0, template_flat: tuple[float, float] | None = None) -> SupportPlanes:
    """Planes of ``points`` (n, 3) far flatter than the template and with the rest of the scan on one side (see the
    module docstring): the floor, walls, a table. Scan and template in the same units. ``template_flat``: the
    template's :func:`largest_flat_area`, when already measured (a sequence of frames onto one template)."""
    pts = np.asarray(points, dtype=np.float64)
    template_area, sqrt_area = template_flat or largest_flat_area(template_vertices, template_faces, seed=seed)
    distance, cell = PLANE_DISTANCE * sqrt_area, FLAT_CELL * sqrt_area
    keep = np.ones(len(pts), dtype=bool)
    planes = []
    for attempt in range(MAX_PLANES):
        rest = np.flatnonzero(keep)
        if len(rest) < 100:
            break
        left = pts[rest]
        normal, offset = _plane(left, distance, seed + attempt)
        signed = left @ normal + offset
        on = np.abs(signed) < distance
        if on.sum() < MIN_PLANE_FRACTION * len(pts):
            break
        area = flat_area(left[on], normal, cell)
        above, below = int((signed >= distance).sum()), int((signed <= -distance).sum())
        one_sided = max(above, below) / max(above + below, 1)
        if area <= AREA_FACTOR * template_area or one_sided < ONE_SIDED:
            break
        if below > above:
            normal, offset, signed = -normal, -offset, -signed
        keep[rest[signed < distance]] = False  # the slab and whatever lies behind it
        planes.append({"normal": normal.tolist(), "offset": offset, "distance": distance, "points": int((signed < distance).sum()),
                       "area_over_template_flat_area": area / template_area})
        logger.info("removed a support plane (floor, wall or table): %d points, %.0f× the template's flattest part",
                    planes[-1]["points"], planes[-1]["area_over_template_flat_area"])
    return SupportPlanes(keep, planes, template_area / sqrt_area**2)


def without_support_planes(points: np.ndarray, normals: np.ndarray | None, camera_locations: np.ndarray | None,
                           template_vertices: np.ndarray | None, template_faces: np.ndarray | None, *, seed: int = 0,
                           template_flat: tuple[float, float] | None = None):
    """The cloud without its support planes (:func:`find_support_planes`): ``(points, normals, camera_locations, indices
    of the kept points as given, planes)``; normals and per-point camera rows follow the points.

    Raises :class:`~ds_registration.scan.meshing.ScanError` when the planes hold more than 95 % of the points (a flat
    object is better served by ``scan.support_planes: keep``)."""
    points = np.asarray(points, dtype=np.float64)
    found = find_support_planes(points, template_vertices, template_faces, seed=seed, template_flat=template_flat)
    kept = np.flatnonzero(found.keep)
    if not found.planes:
        return points, normals, camera_locations, kept, []
    if len(kept) < 0.05 * len(points):
        raise ScanError(f"the scan is almost all plane: {len(found.planes)} plane(s) far flatter than the template hold "
                        f"{len(points) - len(kept)} of its {len(points)} points; if the object is flat, set scan.support_planes: keep")
    normals, camera_locations = rows_kept(kept, len(points), normals, camera_locations)
    return points[kept], normals, camera_locations, kept, found.planes


def rows_kept(kept: np.ndarray, n: int, normals: np.ndarray | None, camera_locations: np.ndarray | None):
    """``(normals, camera_locations)`` of the ``kept`` points of a cloud of ``n``: normals per point, camera rows only
    when there is one per point (a few rows are the sensors themselves and stay)."""
    if normals is not None and len(normals) == n:
        normals = np.asarray(normals)[kept]
    if camera_locations is not None and np.ndim(camera_locations) == 2 and len(camera_locations) == n > 3:
        camera_locations = np.asarray(camera_locations)[kept]
    return normals, camera_locations


def planes_still_support(points: np.ndarray, planes: list) -> np.ndarray | None:
    """The points that ``planes`` (from :func:`find_support_planes` on an earlier frame) leave, when each still holds at
    least :data:`MIN_PLANE_FRACTION` of ``points`` in its slab with the rest on its object side; None when one does not
    (the camera or the floor moved: detect again). A tracker checks a static floor this way for the cost of a dot
    product per plane instead of a RANSAC per frame."""
    pts = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(pts), dtype=bool)
    for plane in planes:
        signed = pts @ np.asarray(plane["normal"]) + plane["offset"]
        slab = np.abs(signed) < plane["distance"]
        off = ~slab & keep
        if slab.sum() < MIN_PLANE_FRACTION * len(pts) or (signed[off] > 0).mean() < ONE_SIDED:
            return None
        keep &= signed >= plane["distance"]
    return keep
