"""Holes in a triangle mesh: its boundary loops, and a copy with the larger ones closed.

A hole changes the Laplace–Beltrami spectrum (the boundary condition reaches the whole shape) and the descriptors
around it, so a body with a scanner's holes matches worse than the same body closed. Each loop of at least
``min_edges`` boundary edges is closed by a fan of triangles to one new vertex at the loop's centroid, oriented with
the faces around it; the input's vertices keep their indices (the new ones follow), so maps on the closed copy carry
back to the input by dropping the new vertices. Measured on FAUST_r and SCAPE pairs with holes punched in the target
(``tools/holes_bench.py``): docs/global_matching.md, "Session 20".
"""

from __future__ import annotations

import numpy as np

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


def fill_holes(vertices: np.ndarray, faces: np.ndarray, min_edges: int = 12) -> tuple[np.ndarray, np.ndarray, int]:
    """``(vertices', faces', holes filled)``: each boundary loop of at least ``min_edges`` edges closed by a fan to
    a new vertex at its centroid (appended after the input's vertices, which keep their indices)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    loops = [loop for loop in boundary_loops(faces) if len(loop) >= min_edges]
    if not loops:
        return vertices, faces, 0
    centres = np.array([vertices[loop].mean(axis=0) for loop in loops])
    first = len(vertices)
    # A boundary edge a -> b lies in a face wound a -> b, so the cap's face over it runs b -> a.
    caps = [np.stack([np.roll(loop, -1), loop, np.full(len(loop), first + i)], axis=1) for i, loop in enumerate(loops)]
    return np.vstack([vertices, centres]), np.vstack([faces, *caps]), len(loops)
