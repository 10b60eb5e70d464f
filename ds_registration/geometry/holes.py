"""Holes in a triangle mesh: its boundary loops, and a copy with the larger ones closed.

A hole changes the Laplace–Beltrami spectrum (the boundary condition reaches the whole shape) and the descriptors
around it, so a body with a scanner's holes matches worse than the same body closed. Each loop of at least
``min_edges`` boundary edges whose cap covers at most ``max_area`` of the surface is closed by a fan of triangles to
one new vertex at the loop's centroid, oriented with the faces around it; the input's vertices keep their indices (the
new ones follow), so maps on the closed copy carry back to the input by dropping the new vertices. Measured on FAUST_r
and SCAPE pairs with holes punched in the target (``tools/holes_bench.py``): docs/global_matching.md, "Session 20".
"""

from __future__ import annotations

import numpy as np

from ds_registration.geometry.shape import Shape

__all__ = ["boundary_loops", "fill_holes"]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The mesh's boundary loops, each as its vertex indices in the order of the faces' winding (a boundary edge runs
    a → b as in its one face). Vertices where several loops touch split them where the walk first returns."""
    faces = np.asarray(faces, dtype=np.int64)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, inverse, counts = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    loops, visited = [], set()
    for start in following:
        loop, vertex = [], start
        while vertex not in visited and vertex in following:
            visited.add(vertex)
            loop.append(vertex)
            vertex = following[vertex]
        if len(loop) >= 3 and vertex == start:
            loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def fill_holes(vertices: np.ndarray, faces: np.ndarray, min_edges: int = 12,
               max_area: float = 0.1) -> tuple[np.ndarray, np.ndarray, int]:
    """``(vertices', faces', holes filled)``: each boundary loop of at least ``min_edges`` edges whose cap would cover
    at most ``max_area`` of the mesh's area closed by a fan to a new vertex at its centroid (appended after the input's
    vertices, which keep their indices). Larger openings are the shape's own (a sheet's rim, a body cut in half) and
    stay open."""
    shape = Shape(vertices, faces)
    vertices, faces = shape.vertices, shape.faces
    centres, caps = [], []
    for loop in boundary_loops(faces):
        if len(loop) < min_edges:
            continue
        centre = vertices[loop].mean(axis=0)
        cap_area = 0.5 * np.linalg.norm(np.cross(vertices[loop] - centre, vertices[np.roll(loop, -1)] - centre), axis=1).sum()
        if cap_area > max_area * shape.area:
            continue
        # A boundary edge a -> b lies in a face wound a -> b, so the cap's face over it runs b -> a.
        caps.append(np.stack([np.roll(loop, -1), loop, np.full(len(loop), len(vertices) + len(centres))], axis=1))
        centres.append(centre)
    if not caps:
        return vertices, faces, 0
    return np.vstack([vertices, *centres]), np.vstack([faces, *caps]), len(caps)
