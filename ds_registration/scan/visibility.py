r"""What a depth camera's view says about space: where it saw a surface, what lies behind it, and where it saw nothing.

A scan from a known sensor position :math:`c` carries more than its points: along every ray from :math:`c` through a
point the space in front of the point is empty, and every ray that hit nothing (a direction outside the scan's
silhouette) crossed empty space. A fitted surface that lies in such space contradicts the view.

**The camera's picture.** Directions from :math:`c` are taken in the camera's image plane: with the forward axis
:math:`f` from :math:`c` to the scan's centroid and two axes :math:`s, u` across it, a point :math:`x` has image
coordinates :math:`\bigl((x-c)\cdot s, (x-c)\cdot u\bigr) / (x-c)\cdot f` and depth :math:`\lVert x - c\rVert`
(:func:`camera_projection`).

**Outside the silhouette** (:func:`silhouette`): a sample :math:`x` whose image position lies at angular
distance :math:`\alpha` from the nearest scan point's is :math:`\approx \alpha\,(x-c)\cdot f` beside the silhouette at
its depth; over several cameras, the largest of these counts (each camera saw its own empty space).
:func:`free_space_fraction` is the fraction of a surface's area that lies further than a distance outside the silhouette:
0 for a template fitted onto the subject whatever it does behind the seen surface; a limb held out where the camera
saw nothing counts — the partial fit itself only pulls the template onto the scan's points, so such a limb costs it
nothing (docs/partial.md, session 26).

**Behind the scan** (:func:`behind_the_scan`): the scan's points binned by direction (pixels of a few times the points'
median angular spacing) with the nearest depth per pixel; a sample lies behind the seen surface when it is further than
that depth plus a margin (the completion's carving, :mod:`ds_registration.scan.completion`).

**Cameras.** Given, or a stand-in far along the mean of the scan's sensor-facing normals (:func:`viewpoint_from_normals`;
nearly orthographic rays, so approximate near the silhouette).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.spatial
import trimesh

__all__ = ["viewpoint_from_normals", "camera_projection", "behind_the_scan", "silhouette", "free_space_fraction"]

#: Samples drawn on a surface for :func:`free_space_fraction`.
FREE_SPACE_SAMPLES = 20_000


def viewpoint_from_normals(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """A stand-in sensor for a one-sided view whose cameras are not known: far out (ten times the scan's extent) along
    the mean of its sensor-facing normals, so that its rays are nearly parallel (orthographic)."""
    p = np.asarray(points, dtype=np.float64)
    direction = np.asarray(normals, dtype=np.float64).mean(axis=0)
    direction /= max(np.linalg.norm(direction), 1e-12)
    return p.mean(axis=0) + 10.0 * float(np.linalg.norm(np.ptp(p, axis=0))) * direction


def camera_projection(points: np.ndarray, camera: np.ndarray) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The camera at ``camera`` looking at the centroid of ``points``: a function of positions (m, 3) returning their
    image coordinates (m, 2), distances from the camera (m,) and forward depths (m,; positive in front)."""
    camera = np.asarray(camera, dtype=np.float64)
    forward = np.asarray(points, dtype=np.float64).mean(axis=0) - camera
    forward /= np.linalg.norm(forward)
    side = np.cross(forward, [0.0, 1.0, 0.0] if abs(forward[1]) < 0.9 else [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    up = np.cross(forward, side)

    def project(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = np.asarray(x, dtype=np.float64) - camera
        z = d @ forward
        return np.stack([d @ side, d @ up], axis=1) / np.maximum(z, 1e-12)[:, None], np.linalg.norm(d, axis=1), z

    return project


def behind_the_scan(samples: np.ndarray, points: np.ndarray, camera: np.ndarray, margin: float,
                    pixel_spacings: float = 3.0) -> np.ndarray:
    """(m,) bool: ``samples`` that lie more than ``margin`` behind the nearest scan point along the same pixel's ray
    from ``camera`` (pixels of ``pixel_spacings`` median angular spacings of the points); False where the pixel holds no
    scan point (see the module docstring)."""
    project = camera_projection(points, camera)
    angles, depth, _ = project(points)
    probe = angles[:: max(1, len(angles) // 5000)]
    spacing = float(np.median(scipy.spatial.cKDTree(angles).query(probe, k=2)[0][:, 1]))
    pixel = pixel_spacings * max(spacing, 1e-9)
    sample_angles, sample_depth, forward_depth = project(np.asarray(samples, dtype=np.float64))
    # One int64 key per pixel, over the scan's and the samples' pixels together.
    pixels = np.floor(np.vstack([angles, sample_angles]) / pixel).astype(np.int64)
    pixels -= pixels.min(axis=0)
    keys = pixels[:, 0] * (int(pixels[:, 1].max()) + 1) + pixels[:, 1]
    cells, inverse = np.unique(keys[: len(angles)], return_inverse=True)
    nearest = np.full(len(cells), np.inf)
    np.minimum.at(nearest, inverse.ravel(), depth)
    where = np.minimum(np.searchsorted(cells, keys[len(angles):]), len(cells) - 1)
    seen_depth = np.where(cells[where] == keys[len(angles):], nearest[where], np.nan)
    return (forward_depth > 0) & np.isfinite(seen_depth) & (sample_depth > seen_depth + margin)


def silhouette(points: np.ndarray, cameras: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The silhouette of ``points`` (the scan) as seen from ``cameras`` (c, 3), as a function of positions (m, 3)
    returning how far each lies outside it: per camera the angular distance to the nearest scan point's direction times
    the position's forward depth, the largest over the cameras (see the module docstring); near 0 inside every camera's
    silhouette. The cameras' pictures are built once, for many queries."""
    views = []
    for camera in np.asarray(cameras, dtype=np.float64).reshape(-1, 3):
        project = camera_projection(points, camera)
        views.append((project, scipy.spatial.cKDTree(project(points)[0])))

    def outside(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        worst = np.zeros(len(x))
        for project, tree in views:
            angles, _, forward_depth = project(x)
            worst = np.maximum(worst, tree.query(angles)[0] * np.maximum(forward_depth, 0.0))
        return worst

    return outside


def free_space_fraction(vertices: np.ndarray, faces: np.ndarray, outside: Callable[[np.ndarray], np.ndarray],
                        distance: float, *, samples: int = FREE_SPACE_SAMPLES, seed: int = 0) -> float:
    """The fraction of the surface (``vertices``, ``faces``; area-uniform samples) that lies more than ``distance``
    outside a scan's silhouette (``outside``, :func:`silhouette`): surface where the cameras saw nothing."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False)
    drawn, _ = trimesh.sample.sample_surface(mesh, int(samples), seed=seed)
    return float(np.mean(outside(drawn) > distance))
