r"""A partial scan completed by the fitted template, so that the complete matcher sees a whole body.

The partial fit (:mod:`ds_registration.scan.partial`) is geometric: the template slides along the seen surface and
its limbs keep the template's pose where the view says little. The complete path's learned descriptors would pin the
parts, but they need a complete surface (they live in its Laplace–Beltrami basis). The fit provides one: its
deformed template is complete. The completed scan is the scan's points **plus the deformed template's surface where
no camera could have seen it**, meshed and registered by the complete path.

**Carving.** A sample :math:`x` of the deformed template is kept only where every camera's view of it is blocked by
the scan itself. Per camera at :math:`c`, the scan's points are binned by their direction from :math:`c` (pixels of
three times the median angular spacing of the points) with the nearest depth per pixel, :math:`z(\cdot)`; :math:`x` is
kept when

.. math::
    \lVert x - c\rVert > z(\mathrm{pixel}(x)) + \tau, \qquad \tau = 0.02\sqrt{\mathrm{area}},

i.e. it lies behind the seen surface, and when no scan point lies within :math:`\tau` of it. Samples in front of the
seen surface, on it, or where the camera saw nothing (empty pixels: free space) are dropped, so that the completed surface is neither doubled where the fit runs near the scan (a union
without carving doubled 80→84's area and failed on 7 of 8 scans, docs/partial.md, session 10) nor extended where the
subject is not.

**Cameras.** Given (``camera_locations``; a cloud in its sensor's frame has the sensor at the origin), or a stand-in far
along the mean of the scan's sensor-facing normals (the direction of its vector area; nearly orthographic rays, so the
carving is approximate near the silhouette). The cameras' geometry is :mod:`ds_registration.scan.visibility`'s.
"""

from __future__ import annotations

import numpy as np
import scipy.spatial
import trimesh

from ds_registration.scan.visibility import behind_the_scan, viewpoint_from_normals

__all__ = ["completed_cloud"]

#: Depth margin of the carving, × √(deformed template area).
CARVE_MARGIN = 0.02
#: Pixel of the carving's depth buffer, in median angular spacings of the scan's points.
PIXEL_SPACINGS = 3.0
#: Samples drawn on the deformed template (about the scan's own density for a 40k-point view).
SAMPLES = 40_000


def completed_cloud(points: np.ndarray, normals: np.ndarray, deformed_vertices: np.ndarray, faces: np.ndarray,
                    camera_locations: np.ndarray | None = None, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """The scan's ``points`` and ``normals`` (outward: facing the sensor) followed by the samples of the deformed
    template that no camera could have seen, with their face normals: ``(points, normals, number of scan points)``.
    ``camera_locations`` (c, 3): the sensors; None: one far sensor along the normals' mean."""
    points = np.asarray(points, dtype=np.float64)
    mesh = trimesh.Trimesh(np.asarray(deformed_vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False)
    samples, face = trimesh.sample.sample_surface(mesh, SAMPLES, seed=seed)
    cameras = (viewpoint_from_normals(points, normals)[None] if camera_locations is None
               else np.asarray(camera_locations, dtype=np.float64).reshape(-1, 3))
    margin = CARVE_MARGIN * np.sqrt(mesh.area)
    # Near the silhouette a pixel spans a deep slice of a grazing surface, so a sample can sit "behind" the scan's nearest
    # point in its pixel while lying on the seen surface itself: the scan covers whatever lies within the margin of it.
    hidden = ~np.isfinite(scipy.spatial.cKDTree(points).query(samples, distance_upper_bound=margin)[0])
    for camera in cameras:
        hidden &= behind_the_scan(samples, points, camera, margin, PIXEL_SPACINGS)
    return (np.vstack([points, samples[hidden]]), np.vstack([np.asarray(normals, dtype=np.float64), mesh.face_normals[face[hidden]]]),
            len(points))
