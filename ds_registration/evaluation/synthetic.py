"""Generated shapes with exact ground truth: for tests, benchmarks and demos (no data files needed).

* :func:`blob` — a smooth, asymmetric closed surface (an ellipsoid with bumps), any tessellation.
  The surface is a function of the direction on the unit sphere, so two tessellations of the same
  blob are the same surface with different vertices.
* :func:`bend` — a smooth, nearly isometric non-rigid deformation (bending about an axis).
* :func:`random_rotation`, :func:`rigid_motion` — seeded rigid motions.
* :func:`refine_region` — a non-uniform (density-varying) remesh of a mesh: the faces on one side are
  subdivided, so SHOT and uniform marginals see a different sampling of the same surface.
"""

from __future__ import annotations

import numpy as np
import scipy.spatial

__all__ = ["blob", "bend", "random_rotation", "rigid_motion", "refine_region", "nearest_vertex_map"]


def _sphere(subdivisions: int, rotation: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    directions = np.asarray(sphere.vertices, dtype=np.float64)
    if rotation is not None:
        directions = directions @ rotation.T
    return directions, np.asarray(sphere.faces, dtype=np.int64)


def blob(subdivisions: int = 4, *, seed: int = 0, tessellation_seed: int | None = None, bumps: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A bumpy, asymmetric ellipsoid ``(V, F)``: icosphere directions mapped by a smooth radius function.

    ``seed`` fixes the surface; ``tessellation_seed`` rotates the icosphere before mapping, which
    gives a different triangulation of the same surface (``None``: the plain icosphere).
    ``subdivisions`` 3, 4, 5 give 642, 2562, 10242 vertices.
    """
    rotation = None if tessellation_seed is None else random_rotation(tessellation_seed)
    d, faces = _sphere(subdivisions, rotation)
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(bumps, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    heights = rng.uniform(0.15, 0.35, size=bumps)
    widths = rng.uniform(0.25, 0.45, size=bumps)
    radius = 1.0 + (heights[None, :] * np.exp(-(1.0 - d @ centres.T) / widths[None, :] ** 2)).sum(axis=1)
    vertices = d * radius[:, None] * np.array([1.6, 1.0, 0.7])  # elongated: no rotational symmetry
    return vertices, faces


def bend(vertices: np.ndarray, angle: float = 0.6, axis: int = 0) -> np.ndarray:
    """Bend about the z axis: a point at coordinate ``t`` along ``axis`` turns by ``angle·t/extent``.

    Nearly isometric for moderate angles; vertex ``i`` stays vertex ``i`` (identity ground truth).
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = v[:, axis] - v[:, axis].mean()
    theta = angle * t / (np.abs(t).max() + 1e-12)
    radius = np.abs(t).max() / max(angle, 1e-6)
    other = (axis + 1) % 3
    out = v.copy()
    # Map the straight axis onto an arc of the given radius, carrying the orthogonal offset along.
    offset = v[:, other] - v[:, other].mean()
    out[:, axis] = v[:, axis].mean() + (radius + offset) * np.sin(theta) - 0.0
    out[:, other] = v[:, other].mean() + (radius + offset) * np.cos(theta) - radius
    return out


def random_rotation(seed: int) -> np.ndarray:
    """A uniformly random 3×3 rotation matrix (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def rigid_motion(vertices: np.ndarray, seed: int, max_angle_deg: float = 180.0, translation: float = 1.0) -> np.ndarray:
    """Rotate about the centroid by a random axis and an angle up to ``max_angle_deg``, then translate."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(0.5, 1.0) * max_angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    centre = vertices.mean(axis=0)
    return (vertices - centre) @ rot.T + centre + rng.normal(size=3) * translation


def refine_region(vertices: np.ndarray, faces: np.ndarray, *, axis: int = 0, rounds: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Subdivide (1→4, midpoints) the faces on the positive side of ``axis``, ``rounds`` times.

    The surface is unchanged (midpoints lie on the flat triangles) but the vertex density on one side
    grows 4× per round. The original vertices keep their indices; new ones are appended. Faces on the
    seam are split to stay conforming (no T-junctions): a face with one or two split edges is fanned.
    Meant for test-sized meshes (a Python loop over faces).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    for _ in range(rounds):
        v, f = _refine_once(v, f, v[f].mean(axis=1)[:, axis] > np.median(v[:, axis]))
    return v, f


def _refine_once(v: np.ndarray, f: np.ndarray, selected: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    edges = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1), axis=2)  # (m, 3, 2)
    split_edges = np.unique(edges[selected].reshape(-1, 2), axis=0)
    lookup = {tuple(e): v.shape[0] + i for i, e in enumerate(split_edges)}
    midpoints = 0.5 * (v[split_edges[:, 0]] + v[split_edges[:, 1]])
    new_faces = []
    for fi, face in enumerate(f):
        mids = [lookup.get(tuple(edges[fi, j])) for j in range(3)]  # mid of edge (i, i+1)
        a, b, c = face
        m_ab, m_bc, m_ca = mids
        count = sum(m is not None for m in mids)
        if count == 0:
            new_faces.append((a, b, c))
        elif count == 3:
            new_faces += [(a, m_ab, m_ca), (b, m_bc, m_ab), (c, m_ca, m_bc), (m_ab, m_bc, m_ca)]
        else:
            # Fan the polygon from the midpoint of a split edge: no fan triangle then has all three
            # corners on one original edge, so none is degenerate.
            ring = [a, m_ab, b, m_bc, c, m_ca]
            ring = [r for r in ring if r is not None]
            first = next(i for i, r in enumerate(ring) if r in mids)
            ring = ring[first:] + ring[:first]
            new_faces += [(ring[0], ring[i], ring[i + 1]) for i in range(1, len(ring) - 1)]
    return np.vstack([v, midpoints]), np.asarray(new_faces, dtype=np.int64)


def graded_remesh(vertices: np.ndarray, faces: np.ndarray, *, seed: int, ratio: float = 4.0,
                  vertex_range: tuple[int, int] = (5000, 7000)) -> tuple[np.ndarray, np.ndarray]:
    r"""Another triangulation of the same surface whose density varies smoothly across it: ``(V, F)``.

    The project's own remesher (:func:`ds_registration.geometry.remesh.remesh`) makes even triangles; this one makes
    them on a copy stretched along a random direction :math:`d` (seeded) and moves the vertices back. With
    :math:`t = (x - c)\cdot d` over :math:`[-T, T]` and :math:`g(t) = (e^{\beta t} - 1)/\beta`,
    :math:`\beta = \ln(\mathrm{ratio}) / 2T`, the copy is :math:`x + (g(t) - t)\,d`: it is stretched by
    :math:`g'(t) = e^{\beta t}`, from :math:`1/\sqrt{\mathrm{ratio}}` to :math:`\sqrt{\mathrm{ratio}}`, so back on the
    surface the triangles' extent along :math:`d` varies ``ratio``-fold from one end to the other — dense and
    elongated across :math:`d` at one end, coarse at the other, graded in between (an anisotropic remeshing that is
    neither the uniform remesh nor a 1→4 refinement of the original). The vertex count is drawn from ``vertex_range``.
    Carry ground truth with :func:`ds_registration.geometry.remesh.transfer_map`.
    """
    from ds_registration.geometry.remesh import remesh

    v = np.asarray(vertices, dtype=np.float64)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    centre = v.mean(axis=0)
    t = (v - centre) @ d
    beta = np.log(ratio) / (2.0 * np.abs(t).max())
    warped = v + ((np.expm1(beta * t) / beta) - t)[:, None] * d
    rv, rf = remesh(warped, faces, int(rng.integers(vertex_range[0], vertex_range[1] + 1)), seed=seed)
    s = (rv - centre) @ d
    back = rv + ((np.log1p(np.clip(beta * s, -1 + 1e-9, None)) / beta) - s)[:, None] * d
    return back, rf


def decimated_remesh(vertices: np.ndarray, faces: np.ndarray, *, vertices_out: int = 5000) -> tuple[np.ndarray, np.ndarray]:
    r"""Another triangulation of the same surface by another family of remeshers: ``(V, F)``.

    One step of Loop subdivision (smooth, so that no vertex of the input survives unmoved and the simplifier cannot
    undo the refinement by collapsing midpoints), then quadric edge-collapse decimation (Garland & Heckbert 1997 [1]_,
    Open3D's ``simplify_quadric_decimation``) down to ``vertices_out`` vertices (for a closed genus-0 surface). An
    edge collapser keeps vertices where the surface bends and removes them where it is flat: density follows
    curvature (hands, face, feet dense; back and thighs sparse) and triangles are far less regular than a
    uniform remesher's — what meshes from decimating scanning software look like. Deterministic. Carry ground truth
    with :func:`ds_registration.geometry.remesh.transfer_map`.

    References
    ----------
    .. [1] M. Garland, P. S. Heckbert. Surface simplification using quadric error metrics. SIGGRAPH 1997.
    """
    import open3d as o3d

    # Copies: Open3D refuses read-only arrays (the datasets' shapes are).
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(vertices, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.array(faces, dtype=np.int32)))
    coarse = mesh.subdivide_loop(1).simplify_quadric_decimation(target_number_of_triangles=2 * int(vertices_out) - 4)
    coarse.remove_unreferenced_vertices()
    return np.asarray(coarse.vertices, dtype=np.float64), np.asarray(coarse.triangles, dtype=np.int64)


def nearest_vertex_map(from_vertices: np.ndarray, to_vertices: np.ndarray) -> np.ndarray:
    """For each vertex of ``from_vertices``, the index of the nearest vertex of ``to_vertices``."""
    return scipy.spatial.cKDTree(to_vertices).query(from_vertices)[1].astype(np.int64)
