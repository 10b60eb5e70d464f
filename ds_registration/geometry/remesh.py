r"""Remeshing to one resolution with well-shaped triangles, and maps back to the original vertices.

Scans, templates and benchmark shapes arrive at any resolution and triangle quality (a Poisson
reconstruction is dense and full of marching-cubes slivers). Deep Shells wants every shape at one
resolution (``target_vertices``, 5,000 by default) with near-equilateral triangles and an even vertex
density: that keeps the cotangent Laplacian well conditioned and the uniform marginals honest.

:func:`remesh` works on a repaired copy of the input (:func:`repair_mesh`: largest component,
edge-manifold, no degenerate or duplicated faces), centred so that Open3D's float32 ray-casting
scene keeps full relative precision:

1. *Resolution.* Midpoint subdivision (which leaves the surface unchanged) until there are at least
   twice the target vertices, then quadric-error decimation (Garland & Heckbert 1997) to the face
   count Euler's formula gives for the target, :math:`|F| = 2|V| - 2\chi - |B|` (:math:`\chi` the
   Euler characteristic, :math:`|B|` the boundary edges), corrected once or twice until the vertex
   count is within 1 %. Backend: the ``fast-simplification`` package when installed, else Open3D's
   ``simplify_quadric_decimation`` (about 9× slower on large inputs).
2. *Isotropy*, ``iterations`` rounds of the isotropic remeshing loop of Botsch & Kobbelt (2004), with
   a target edge length :math:`L = \sqrt{2A / (\sqrt 3\, n^\star)}` (equilateral triangles of total
   area :math:`A`, :math:`|F| \approx 2 n^\star`) recomputed every round:

   * collapse up to 5 % of :math:`n^\star` interior edges shorter than :math:`\tfrac45 L`, shortest
     first (link condition, no new edge over :math:`\tfrac43 L`, no triangle turning by more than
     60°, independent one-rings);
   * split as many of the longest edges as needed to restore exactly :math:`n^\star` vertices, so
     vertices migrate from dense to sparse regions while the count stays fixed;
   * Delaunay flips (opposite angles summing to more than :math:`\pi`), never across a crease of
     more than ``feature_angle_deg``;
   * area-weighted tangential smoothing, projected back onto the *input* surface (closest point), so
     the shape neither shrinks nor drifts.

   A final round of Delaunay flips and :func:`ds_registration.geometry.shape.as_shape` (single component,
   edge-manifold, consistent outward winding) close it.

Everything is deterministic (no random choice is made). ``docs/remeshing.md`` compares this with
pyacvd, pymeshlab, gpytoolbox and plain decimation on triangle quality, sampling regularity,
topology, vertex-count accuracy, time and install size.

:func:`transfer_map` carries results computed on the remesh back to the original vertices;
:func:`sampling_irregularity` says whether an input's sampling is uneven enough to need remeshing.

References
----------
M. Garland, P. Heckbert, "Surface simplification using quadric error metrics", SIGGRAPH 1997.
M. Botsch, L. Kobbelt, "A remeshing approach to multiresolution modeling", SGP 2004.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse

from ds_registration.geometry.shape import ShapeError, as_shape, check_mesh_arrays, vertex_normals

logger = logging.getLogger(__name__)

__all__ = [
    "RemeshError",
    "remesh",
    "transfer_map",
    "sampling_irregularity",
    "repair_mesh",
    "triangle_angles",
    "mesh_quality",
]


class RemeshError(ValueError):
    """Raised when a mesh cannot be remeshed into a single connected, edge-manifold surface."""


# ---------------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------------


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) interior angles in degrees; column ``k`` is the angle at corner ``faces[:, k]``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    out = np.empty(f.shape, dtype=np.float64)
    for k in range(3):
        p = v[f[:, k]]
        u = v[f[:, (k + 1) % 3]] - p
        w = v[f[:, (k + 2) % 3]] - p
        cos = np.einsum("ij,ij->i", u, w)
        sin = np.linalg.norm(np.cross(u, w), axis=1)
        out[:, k] = np.degrees(np.arctan2(sin, cos))
    return out


def _edge_arrays(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2), sorted, and the number of faces at each.

    Edges are encoded as one int64 key each: ``np.unique`` on keys is ~50× faster than on rows.
    """
    f = np.asarray(faces, dtype=np.int64)
    n = int(f.max()) + 1 if f.size else 1
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    keys, counts = np.unique(np.minimum(a, b) * n + np.maximum(a, b), return_counts=True)
    return np.column_stack([keys // n, keys % n]), counts


def mesh_quality(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Triangle-quality and topology figures used to compare remeshers.

    Returns a dict with ``n_vertices``, ``n_faces``, ``min_angle`` (degrees, worst triangle),
    ``p05_min_angle`` (5th percentile of the per-triangle smallest angle), ``mean_min_angle``,
    ``pct_angles_below_20`` (percentage of all angles under 20°), ``non_manifold_edges``,
    ``boundary_edges``, ``components`` and ``watertight`` (no boundary and no non-manifold edge).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    angles = triangle_angles(v, f)
    smallest = angles.min(axis=1)
    _, counts = _edge_arrays(f)
    n_components = _n_components(f, v.shape[0])
    return {
        "n_vertices": int(np.unique(f).size),
        "n_faces": int(f.shape[0]),
        "min_angle": float(smallest.min()),
        "p05_min_angle": float(np.percentile(smallest, 5)),
        "mean_min_angle": float(smallest.mean()),
        "pct_angles_below_20": float(100.0 * (angles < 20.0).mean()),
        "non_manifold_edges": int((counts > 2).sum()),
        "boundary_edges": int((counts == 1).sum()),
        "components": int(n_components),
        "watertight": bool((counts == 2).all()),
    }


def _n_components(faces: np.ndarray, n: int) -> int:
    used = np.zeros(n, dtype=bool)
    used[faces.ravel()] = True
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = scipy.sparse.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return int(np.unique(labels[used]).size)


def sampling_irregularity(vertices: np.ndarray, faces: np.ndarray) -> float:
    r"""How uneven the sampling is: :math:`q_{90}(a) / q_{10}(a)` of the lumped vertex areas :math:`a`.

    1 for a perfectly uniform sampling; about 1.3 for an icosphere, 4 and more for a mesh refined in
    one region. ``config.remesh.anisotropy_threshold`` (3) is the level above which an input counts as
    irregular. Unreferenced vertices are ignored; raises :class:`RemeshError` for a mesh with no area.
    """
    try:
        shape, _ = as_shape((vertices, faces), on_components="keep")
    except ShapeError as exc:
        raise RemeshError(f"cannot measure the sampling: {exc}") from exc
    areas = shape.vertex_areas
    lo, hi = np.percentile(areas, [10.0, 90.0])
    if not lo > 0:
        raise RemeshError("cannot measure the sampling: the 10th percentile of the vertex areas is zero")
    return float(hi / lo)


# ---------------------------------------------------------------------------------------------------
# Cleaning
# ---------------------------------------------------------------------------------------------------


def _validate_arrays(vertices, faces, what: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        return check_mesh_arrays(vertices, faces)
    except ShapeError as exc:
        raise RemeshError(f"the {what}: {exc}") from exc


def _largest_component(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Keep the component with most faces; drop unreferenced vertices. Returns (v, f, n_components)."""
    n = v.shape[0]
    graph = scipy.sparse.coo_matrix(
        (np.ones(2 * f.shape[0], dtype=np.int8), (np.concatenate([f[:, 0], f[:, 1]]), np.concatenate([f[:, 1], f[:, 2]]))),
        shape=(n, n),
    )
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    face_label = labels[f[:, 0]]
    sizes = np.bincount(face_label)
    n_components = int((sizes > 0).sum())
    if n_components > 1:
        f = f[face_label == np.argmax(sizes)]
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        index = np.cumsum(used) - 1
        v, f = v[used], index[f]
    return v, f, n_components


def repair_mesh(vertices: np.ndarray, faces: np.ndarray, *, what: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Make a mesh safe for a cotangent Laplacian: one component, edge-manifold, no degenerate faces.

    Open3D removes duplicated vertices and faces, degenerate faces and, at every edge shared by more
    than two faces, all but the two largest (``remove_non_manifold_edges``); then every component but
    the largest (by face count) and unreferenced vertices go, and faces are wound consistently if they
    are not. Works on int64 edge keys, so a 200k-face Poisson mesh takes a fraction of a second (the
    final, small result of :func:`remesh` also goes through :func:`ds_registration.geometry.shape.as_shape`).

    Returns
    -------
    vertices : (k, 3) float64
    faces : (l, 3) int64

    Raises
    ------
    RemeshError
        Invalid arrays (empty, NaN/inf, out-of-range indices), nothing left, or still not edge-manifold.
    """
    v, f = _validate_arrays(vertices, faces, what)
    if _already_clean(v, f):
        return v, f
    n_components = 1
    for _ in range(3):
        mesh = _o3d_mesh(v, f)
        mesh.remove_duplicated_vertices()
        mesh.remove_duplicated_triangles()
        mesh.remove_degenerate_triangles()
        mesh.remove_non_manifold_edges()
        mesh.remove_unreferenced_vertices()
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)
        if f.shape[0] == 0:
            raise RemeshError(f"no face of the {what} is left after removing degenerate and non-manifold faces")
        v, f, found = _largest_component(v, f)
        n_components = max(n_components, found)
        _, counts = _edge_arrays(f)
        if not (counts > 2).any():
            break
    else:
        raise RemeshError(f"the {what} still has {int((counts > 2).sum())} non-manifold edges after repair")
    if n_components > 1:
        logger.info("%s: kept the largest of %d components", what, n_components)
    if not _consistently_wound(f):
        mesh = _o3d_mesh(v, f)
        if not mesh.orient_triangles():
            logger.warning("%s: the surface is not orientable; faces are left as they are", what)
        f = np.asarray(mesh.triangles, dtype=np.int64)
    return v, f


def _already_clean(v: np.ndarray, f: np.ndarray) -> bool:
    """Every vertex used, no repeated corner, duplicate or zero-area face, edge-manifold, one
    component, consistently wound: :func:`repair_mesh` then has nothing to do (a cheap test)."""
    n = v.shape[0]
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        return False
    if ((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])).any():
        return False
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if (area <= 1e-12 * area.mean()).any():
        return False
    s = np.sort(f, axis=1)
    keys = np.sort((s[:, 0] * n + s[:, 1]) * n + s[:, 2]) if n < 2_000_000 else None
    if keys is None or (keys[1:] == keys[:-1]).any():
        return False
    _, counts = _edge_arrays(f)
    return not (counts > 2).any() and _n_components(f, n) == 1 and _consistently_wound(f)


def _consistently_wound(f: np.ndarray) -> bool:
    """No directed edge occurs twice (every shared edge is traversed in opposite directions)."""
    n = int(f.max()) + 1
    src = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    dst = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    keys = np.sort(src * n + dst)
    return not (keys[1:] == keys[:-1]).any()


def _is_clean(v: np.ndarray, f: np.ndarray) -> bool:
    """Edge-manifold and a single component (a fast check that skips a full cleaning)."""
    _, counts = _edge_arrays(f)
    return not (counts > 2).any() and _n_components(f, v.shape[0]) == 1


# ---------------------------------------------------------------------------------------------------
# Remeshing
# ---------------------------------------------------------------------------------------------------


def _o3d_mesh(v: np.ndarray, f: np.ndarray):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))


def _euler_target_faces(v: np.ndarray, f: np.ndarray, target_vertices: int) -> int:
    """Face count of a mesh with ``target_vertices`` vertices and the input's topology."""
    edges, counts = _edge_arrays(f)
    n_used = np.unique(f).size
    chi = n_used - edges.shape[0] + f.shape[0]
    boundary = int((counts == 1).sum())
    # A boundary curve keeps its length, so its vertex count scales with the square root of density.
    boundary_out = boundary * np.sqrt(target_vertices / max(n_used, 1))
    return max(4, int(round(2 * target_vertices - 2 * chi - boundary_out)))


DECIMATORS = ("auto", "fast-simplification", "open3d")


def _resolve_decimator(decimator: str) -> str:
    if decimator not in DECIMATORS:
        raise RemeshError(f"decimator must be one of {', '.join(DECIMATORS)}, got {decimator!r}")
    if decimator == "open3d":
        return decimator
    try:
        import fast_simplification  # noqa: F401
    except ImportError:
        if decimator == "fast-simplification":
            raise RemeshError("decimator='fast-simplification' needs the package: pip install fast-simplification") from None
        return "open3d"
    return "fast-simplification"


def _quadric(v: np.ndarray, f: np.ndarray, n_faces: int, decimator: str) -> tuple[np.ndarray, np.ndarray]:
    if decimator == "fast-simplification":
        import fast_simplification

        out_v, out_f = fast_simplification.simplify(
            np.ascontiguousarray(v), np.ascontiguousarray(f, dtype=np.int32), target_reduction=1.0 - n_faces / f.shape[0]
        )
        out_v, out_f = np.asarray(out_v, dtype=np.float64), np.asarray(out_f, dtype=np.int64)
        used = np.zeros(out_v.shape[0], dtype=bool)
        used[out_f.ravel()] = True
        if not used.all():
            out_v, out_f = out_v[used], (np.cumsum(used) - 1)[out_f]
        return out_v, out_f
    mesh = _o3d_mesh(v, f).simplify_quadric_decimation(target_number_of_triangles=int(n_faces))
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)


def _decimate(v: np.ndarray, f: np.ndarray, target_vertices: int, decimator: str) -> tuple[np.ndarray, np.ndarray]:
    """Subdivide (midpoints) until dense enough, then quadric-decimate to ``target_vertices``."""
    while v.shape[0] < 2 * target_vertices:
        mesh = _o3d_mesh(v, f).subdivide_midpoint(number_of_iterations=1)
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)
    n_faces = _euler_target_faces(v, f, target_vertices)
    out_v, out_f = v, f
    for _ in range(3):
        if n_faces >= f.shape[0]:
            break
        out_v, out_f = _quadric(v, f, n_faces, decimator)
        got = out_v.shape[0]
        if abs(got - target_vertices) <= 0.01 * target_vertices or got == 0:
            break
        n_faces = int(round(n_faces * target_vertices / got))
    return out_v, out_f


def _half_edge_table(f: np.ndarray):
    """Every half-edge a→b of every face: (src, dst, opposite corner, face, undirected edge key)."""
    src = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    dst = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    opp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    face = np.tile(np.arange(f.shape[0]), 3)
    n = int(f.max()) + 1
    return src, dst, opp, face, np.minimum(src, dst) * n + np.maximum(src, dst)


def _half_edges(f: np.ndarray):
    """Interior edges as pairs of half-edges: (a, b, c, d, f1, f2, key) arrays.

    Face ``f1`` holds the half-edge a→b with opposite corner c, face ``f2`` the half-edge b→a with
    opposite corner d. Edges whose two faces are wound inconsistently are left out.
    """
    src, dst, opp, face, key = _half_edge_table(f)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = ks[1:] == ks[:-1]
    first = np.flatnonzero(same)
    # Keep exactly-two-face edges only (a run of length 2, not part of a longer run).
    run_ok = np.ones(first.size, dtype=bool)
    if ks.size > 2:
        before = np.concatenate([[False], same])[first]
        after = np.concatenate([same, [False]])[first + 1]
        run_ok = ~before & ~after
    first = first[run_ok]
    h1, h2 = order[first], order[first + 1]
    consistent = (src[h1] == dst[h2]) & (dst[h1] == src[h2])
    h1, h2 = h1[consistent], h2[consistent]
    return src[h1], dst[h1], opp[h1], opp[h2], face[h1], face[h2], key[h1], int(f.max()) + 1


def _shape_quality(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    r"""Triangle shape quality :math:`4\sqrt3\,\mathrm{area} / \sum \ell^2`: 1 equilateral, 0 degenerate."""
    twice_area = np.linalg.norm(np.cross(q - p, r - p), axis=1)
    squares = ((q - p) ** 2).sum(axis=1) + ((r - q) ** 2).sum(axis=1) + ((p - r) ** 2).sum(axis=1)
    return 2.0 * np.sqrt(3.0) * twice_area / np.maximum(squares, 1e-300)


def _flip_pass(v: np.ndarray, f: np.ndarray, cos_feature: float) -> int:
    """One pass of non-conflicting Delaunay flips, in place on ``f``; returns the number flipped.

    An interior edge whose two opposite angles sum to more than pi is flipped (largest excess first,
    each triangle at most once per pass), unless it is a crease or would become one (normals further
    apart than ``arccos(cos_feature)``), the new edge already exists, the pair would fold, or an end
    vertex would drop below valence 3.
    """
    a, b, c, d, f1, f2, key, n = _half_edges(f)
    if a.size == 0:
        return 0

    def angle(p, q, r):  # angle at p in triangle (p, q, r)
        u, w = v[q] - v[p], v[r] - v[p]
        return np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.einsum("ij,ij->i", u, w))

    excess = angle(c, a, b) + angle(d, a, b) - np.pi
    candidate = excess > 1e-9
    if not candidate.any():
        return 0
    a, b, c, d, f1, f2, key, excess = (x[candidate] for x in (a, b, c, d, f1, f2, key, excess))

    def unit_normal(p, q, r):
        cross = np.cross(v[q] - v[p], v[r] - v[p])
        return cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)

    n1, n2 = unit_normal(a, b, c), unit_normal(b, a, d)
    m1, m2 = unit_normal(c, a, d), unit_normal(b, c, d)
    # A sliver's normal means little: a pair holding one is not tested for a crease.
    sliver = np.minimum(_shape_quality(v[a], v[b], v[c]), _shape_quality(v[b], v[a], v[d])) < 0.1
    smooth = sliver | (
        (np.einsum("ij,ij->i", n1, n2) >= cos_feature) & (np.einsum("ij,ij->i", m1, m2) >= cos_feature)
    )
    # Area-weighted mean normal of the pair (a sliver barely counts).
    mean_old = np.cross(v[b] - v[a], v[c] - v[a]) + np.cross(v[a] - v[b], v[d] - v[b])
    no_fold = (np.einsum("ij,ij->i", m1, mean_old) > 0) & (np.einsum("ij,ij->i", m2, mean_old) > 0)
    ok = smooth & no_fold
    if not ok.any():
        return 0
    a, b, c, d, f1, f2, key, excess = (x[ok] for x in (a, b, c, d, f1, f2, key, excess))

    all_edges, _ = _edge_arrays(f)
    edge_set = set((all_edges[:, 0] * n + all_edges[:, 1]).tolist())
    valence = np.bincount(all_edges.ravel(), minlength=n).tolist()
    used = np.zeros(f.shape[0], dtype=bool)
    flipped = 0
    for i in np.argsort(-excess, kind="stable").tolist():
        i1, i2 = int(f1[i]), int(f2[i])
        if used[i1] or used[i2]:
            continue
        ai, bi, ci, di = int(a[i]), int(b[i]), int(c[i]), int(d[i])
        new_key = min(ci, di) * n + max(ci, di)
        if new_key in edge_set or valence[ai] <= 3 or valence[bi] <= 3:
            continue
        f[i1] = (ci, ai, di)
        f[i2] = (bi, ci, di)
        used[i1] = used[i2] = True
        edge_set.discard(int(key[i]))
        edge_set.add(new_key)
        valence[ai] -= 1
        valence[bi] -= 1
        valence[ci] += 1
        valence[di] += 1
        flipped += 1
    return flipped


def _csr(rows: np.ndarray, cols: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Compressed adjacency: ``cols[indptr[i]:indptr[i + 1]]`` are the entries of row ``i``."""
    order = np.argsort(rows, kind="stable")
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr, cols[order]


def _compact(v: np.ndarray, f: np.ndarray, face_alive: np.ndarray, vertex_alive: np.ndarray):
    f = f[face_alive]
    index = np.cumsum(vertex_alive) - 1
    return v[vertex_alive], index[f]


def _gather(ptr: np.ndarray, entries: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated CSR rows ``rows``: (owner position in ``rows``, entry) pairs."""
    counts = ptr[rows + 1] - ptr[rows]
    owner = np.repeat(np.arange(rows.size), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, entries[np.repeat(ptr[rows], counts) + offset]


def _boundary_half_edges(f: np.ndarray):
    """Boundary edges as half-edges a→b of their single face ``f1`` with opposite corner c."""
    src, dst, opp, face, key = _half_edge_table(f)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    single = counts[inverse] == 1
    return src[single], dst[single], opp[single], face[single]


def _collapse_pass(v: np.ndarray, f: np.ndarray, short: float, long: float, budget: int, cos_fold: float):
    """Collapse up to ``budget`` edges shorter than ``short`` to their midpoints.

    Shortest first. An interior edge (a, b) needs interior ends and the link condition (a and b share
    exactly the two opposite vertices, each of valence above 3); a boundary edge needs ends with
    exactly two boundary edges each and an interior opposite vertex of valence above 3, their only
    common neighbour. Either way no edge at the merged vertex may be longer than ``long`` and no
    surrounding triangle may turn by more than ``arccos(cos_fold)``. A collapse locks the one-rings
    of a and b for the rest of the pass; an unlocked edge's neighbourhood is then untouched, so every
    test but the valence one is evaluated up front, vectorised. Returns ``(v, f, n_collapsed)`` with
    the mesh compacted.
    """
    n, m = v.shape[0], f.shape[0]
    if budget <= 0:
        return v, f, 0
    edges, counts = _edge_arrays(f)
    boundary_edges = edges[counts == 1]
    boundary_degree = np.bincount(boundary_edges.ravel(), minlength=n)
    boundary = boundary_degree > 0
    a, b, c, d, f1, f2, _, _ = _half_edges(f)
    keep = (np.linalg.norm(v[a] - v[b], axis=1) < short) & ~boundary[a] & ~boundary[b]
    a, b, c, d, f1, f2 = (x[keep] for x in (a, b, c, d, f1, f2))
    need = np.full(a.size, 2)
    if boundary_edges.size:
        ba, bb, bc, bf = _boundary_half_edges(f)
        keep = (
            (np.linalg.norm(v[ba] - v[bb], axis=1) < short)
            & (boundary_degree[ba] == 2) & (boundary_degree[bb] == 2) & ~boundary[bc]
        )
        ba, bb, bc, bf = (x[keep] for x in (ba, bb, bc, bf))
        # A boundary edge has one opposite vertex: d = c and f2 = f1 make the updates below uniform.
        a, b, c, d = (np.concatenate([x, y]) for x, y in ((a, ba), (b, bb), (c, bc), (d, bc)))
        f1, f2 = np.concatenate([f1, bf]), np.concatenate([f2, bf])
        need = np.concatenate([need, np.ones(ba.size, dtype=np.int64)])
    if a.size == 0:
        return v, f, 0
    length = np.linalg.norm(v[a] - v[b], axis=1)
    k = a.size
    p = 0.5 * (v[a] + v[b])
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    nbr_ptr, nbr = _csr(rows, cols, n)
    valence = np.diff(nbr_ptr)
    adjacency = scipy.sparse.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    common = np.asarray(adjacency[a].multiply(adjacency[b]).sum(axis=1)).ravel()
    ok = common == need
    # Longest edge at the merged vertex.
    owner_a, ring_a = _gather(nbr_ptr, nbr, a)
    owner_b, ring_b = _gather(nbr_ptr, nbr, b)
    owner = np.concatenate([owner_a, owner_b])
    ring = np.concatenate([ring_a, ring_b])
    reach = np.zeros(k)
    np.maximum.at(reach, owner, np.linalg.norm(v[ring] - p[owner], axis=1))
    ok &= reach <= long
    # Faces around a or b (those holding both vanish): none may turn by more than arccos(cos_fold).
    vf_ptr, vf = _csr(f.ravel(), np.repeat(np.arange(m), 3), n)
    owner_a, faces_a = _gather(vf_ptr, vf, a)
    owner_b, faces_b = _gather(vf_ptr, vf, b)
    owner = np.concatenate([owner_a, owner_b])
    tri = f[np.concatenate([faces_a, faces_b])]
    hit = (tri == a[owner][:, None]) | (tri == b[owner][:, None])
    single = hit.sum(axis=1) == 1
    owner, tri, hit = owner[single], tri[single], hit[single]
    corners = v[tri]
    old = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    sliver = _shape_quality(corners[:, 0], corners[:, 1], corners[:, 2]) < 0.1  # normal meaningless
    corners[hit] = p[owner]
    new = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    cos = np.einsum("ij,ij->i", old, new) / np.maximum(np.linalg.norm(old, axis=1) * np.linalg.norm(new, axis=1), 1e-300)
    cos[sliver] = 1.0
    worst = np.ones(k)
    np.minimum.at(worst, owner, cos)
    ok &= worst >= cos_fold
    if not ok.any():
        return v, f, 0
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(length[idx], kind="stable")]

    locked = np.zeros(n, dtype=bool)
    remap = np.arange(n)
    face_alive = np.ones(m, dtype=bool)
    vertex_alive = np.ones(n, dtype=bool)
    v = v.copy()
    done = 0
    for i in idx.tolist():
        ai, bi, ci, di = int(a[i]), int(b[i]), int(c[i]), int(d[i])
        if locked[ai] or locked[bi] or valence[ci] <= 3 or valence[di] <= 3:
            continue
        v[ai] = p[i]
        remap[bi] = ai
        face_alive[f1[i]] = face_alive[f2[i]] = False
        vertex_alive[bi] = False
        locked[nbr[nbr_ptr[ai]:nbr_ptr[ai + 1]]] = True
        locked[nbr[nbr_ptr[bi]:nbr_ptr[bi + 1]]] = True
        valence[ci] -= 1
        if di != ci:
            valence[di] -= 1
        done += 1
        if done >= budget:
            break
    if done:
        v, f = _compact(v, remap[f], face_alive, vertex_alive)
    return v, f, done


def _split_pass(v: np.ndarray, f: np.ndarray, long: float, budget: int, force: bool = False):
    """Split up to ``budget`` edges longer than ``long`` (any length if ``force``) at their midpoints.

    Longest first, at most one split per triangle per pass; boundary edges split their single
    triangle. Returns ``(v, f, n_split)``; new vertices are appended (still on the chord: the
    relaxation projects them onto the surface).
    """
    if budget <= 0:
        return v, f, 0
    m = f.shape[0]
    src = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    dst = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    opp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    face = np.tile(np.arange(m), 3)
    n = v.shape[0]
    key = np.minimum(src, dst) * n + np.maximum(src, dst)
    uniq, first, inverse, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    length = np.linalg.norm(v[src[first]] - v[dst[first]], axis=1)
    ok = counts <= 2
    if not force:
        ok &= length > long
    cand = np.flatnonzero(ok)
    if cand.size == 0:
        return v, f, 0
    cand = cand[np.argsort(-length[cand], kind="stable")]
    # The (up to two) half-edges of every unique edge.
    order = np.argsort(inverse, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)])
    used = np.zeros(m, dtype=bool)
    chosen = []
    for e in cand.tolist():
        hs = order[start[e]:start[e + 1]]
        faces_e = face[hs]
        if used[faces_e].any():
            continue
        used[faces_e] = True
        chosen.append(hs)
        if len(chosen) >= budget:
            break
    if not chosen:
        return v, f, 0
    f = f.copy()
    new_v = []
    new_f = []
    for k, hs in enumerate(chosen):
        mid = n + k
        a0, b0 = int(src[hs[0]]), int(dst[hs[0]])
        new_v.append(0.5 * (v[a0] + v[b0]))
        for h in hs.tolist():
            a, b, c, fi = int(src[h]), int(dst[h]), int(opp[h]), int(face[h])
            f[fi] = (a, mid, c)
            new_f.append((mid, b, c))
    v = np.vstack([v, np.asarray(new_v)])
    f = np.vstack([f, np.asarray(new_f, dtype=np.int64)])
    return v, f, len(chosen)


def _relax(v: np.ndarray, f: np.ndarray, scene, step: float = 0.5) -> np.ndarray:
    r"""One step of area-weighted tangential smoothing, then projection onto the reference ``scene``.

    Interior vertex: :math:`x_i \leftarrow \Pi\big(x_i + s\,(I - n_i n_i^\top)(g_i - x_i)\big)` with
    :math:`g_i = \sum_j A_j x_j / \sum_j A_j` over the neighbours :math:`j` (:math:`A_j` their lumped
    areas: a vertex is drawn towards sparser neighbours, which evens the density out) and
    :math:`\Pi` the closest point on the reference surface. A boundary vertex moves the same way
    towards the midpoint of its two boundary neighbours (so the boundary keeps its place and evens its
    spacing); a vertex on more than two boundary edges stays.
    """
    import open3d as o3d

    n = v.shape[0]
    edges, counts = _edge_arrays(f)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    vertex_area = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
    adjacency = scipy.sparse.coo_matrix(
        (
            np.concatenate([vertex_area[edges[:, 1]], vertex_area[edges[:, 0]]]),
            (np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])),
        ),
        shape=(n, n),
    ).tocsr()
    weight = np.asarray(adjacency.sum(axis=1)).ravel()
    target = (adjacency @ v) / np.maximum(weight, 1e-300)[:, None]
    normal = vertex_normals(v, f)
    move = target - v
    move -= np.einsum("ij,ij->i", move, normal)[:, None] * normal
    boundary_edges = edges[counts == 1]
    fixed = np.zeros(n, dtype=bool)
    if boundary_edges.size:
        degree = np.bincount(boundary_edges.ravel(), minlength=n)
        along = np.zeros((n, 3))
        np.add.at(along, boundary_edges[:, 0], v[boundary_edges[:, 1]])
        np.add.at(along, boundary_edges[:, 1], v[boundary_edges[:, 0]])
        on_curve = degree == 2
        move[on_curve] = 0.5 * along[on_curve] - v[on_curve]
        fixed = degree > 2
    move[fixed] = 0.0
    closest = scene.compute_closest_points(o3d.core.Tensor((v + step * move).astype(np.float32)))["points"].numpy()
    out = closest.astype(np.float64)
    out[fixed] = v[fixed]
    # A projection can land on another sheet of a folded reference (a fin of a Poisson surface at a
    # hole): vertices of any triangle that turns by more than 60° or shrinks below a tenth go back.
    before = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    before_norm = np.linalg.norm(before, axis=1)
    for _ in range(4):
        after = np.cross(out[f[:, 1]] - out[f[:, 0]], out[f[:, 2]] - out[f[:, 0]])
        after_norm = np.linalg.norm(after, axis=1)
        bad = (np.einsum("ij,ij->i", before, after) < 0.5 * before_norm * after_norm) | (after_norm < 0.1 * before_norm)
        if not bad.any():
            break
        back = np.unique(f[bad].ravel())
        out[back] = v[back]
    return out


def remesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_vertices: int = 5000,
    *,
    seed: int = 0,
    iterations: int = 15,
    feature_angle_deg: float = 45.0,
    decimator: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Remesh a surface to ``target_vertices`` vertices with near-equilateral, evenly sized triangles.

    Parameters
    ----------
    vertices : (n, 3) array_like
        Input vertices, any units (the output is in the same units).
    faces : (m, 3) array_like of int
        Triangles. Several components: the largest (by face count) is remeshed. An input coarser
        than the target is first subdivided (the result then lies on its flat triangles).
    target_vertices : int
        Vertex count of the result; met exactly in practice, always within 10 % (else an error).
    seed : int
        Accepted for a uniform API; the method makes no random choice, so the result depends only on
        the input (and is the same for every seed).
    iterations : int
        Rounds of collapse/split/flip/smooth after decimation (0: decimation and Delaunay flips only).
    feature_angle_deg : float
        Edges whose two triangles' normals differ by more than this are never flipped (creases).
    decimator : {"auto", "fast-simplification", "open3d"}
        Quadric decimation backend. ``"auto"``: the ``fast-simplification`` package when installed,
        else Open3D. Both are deterministic; their results differ slightly (``docs/remeshing.md``).

    Returns
    -------
    vertices : (k, 3) float64
        On the input surface (closest points of its triangles), except the midpoints of edges split
        in the last round, which lie one smoothing step off it at most.
    faces : (l, 3) int64
        One connected, edge-manifold, consistently wound component (outward when closed). A closed
        genus-g input gives a closed genus-g output.

    Raises
    ------
    RemeshError
        Invalid input (empty, NaN/inf, out-of-range indices, nothing left after repair),
        ``target_vertices`` < 4, or a result that is not a single edge-manifold component within 10 %
        of the target.

    Notes
    -----
    On two shared CPU cores: about 2 s for 40k → 5k vertices, about 3 s for a 90k-vertex Poisson
    mesh (decimation 0.1–0.4 s with fast-simplification, 1–5 s with Open3D; each round ~0.1 s).
    """
    import open3d as o3d

    del seed  # deterministic: documented above
    if int(target_vertices) != target_vertices or target_vertices < 4:
        raise RemeshError(f"target_vertices must be an integer of at least 4, got {target_vertices}")
    if iterations < 0:
        raise RemeshError(f"iterations must be non-negative, got {iterations}")
    backend = _resolve_decimator(decimator)
    target_vertices = int(target_vertices)
    start = time.perf_counter()
    v, f = repair_mesh(vertices, faces, what="input mesh")
    # Work about the centre: the float32 ray-casting scene then keeps full relative precision.
    centre = v.mean(axis=0)
    v = v - centre

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))

    rv, rf = _decimate(v, f, target_vertices, backend)
    if rf.shape[0] == 0:
        raise RemeshError("quadric decimation returned an empty mesh")
    if not _is_clean(rv, rf):
        rv, rf = repair_mesh(rv, rf, what="decimated mesh")
    cos_feature = float(np.cos(np.deg2rad(feature_angle_deg)))
    n_flips = 0
    n_collapsed = n_split = 0
    for _ in range(iterations):
        area = 0.5 * np.linalg.norm(np.cross(rv[rf[:, 1]] - rv[rf[:, 0]], rv[rf[:, 2]] - rv[rf[:, 0]]), axis=1).sum()
        edge = np.sqrt(2.0 * area / (np.sqrt(3.0) * target_vertices))  # equilateral, |F| = 2|V|
        budget = max(1, int(0.05 * target_vertices)) + max(0, rv.shape[0] - target_vertices)
        rv, rf, done = _collapse_pass(rv, rf, 0.8 * edge, 4.0 / 3.0 * edge, budget, cos_fold=0.5)
        n_collapsed += done
        rv, rf, done = _split_pass(rv, rf, 4.0 / 3.0 * edge, target_vertices - rv.shape[0], force=True)
        n_split += done
        for _ in range(5):
            flipped = _flip_pass(rv, rf, cos_feature)
            n_flips += flipped
            if not flipped:
                break
        rv = _relax(rv, rf, scene)
    for _ in range(5):
        if not _flip_pass(rv, rf, cos_feature):
            break
    rv, rf = repair_mesh(rv + centre, rf, what="remeshed surface")
    try:
        shape, _ = as_shape((rv, rf), on_components="fail", on_non_manifold="fail")
    except ShapeError as exc:
        raise RemeshError(f"the remeshed surface is not a single edge-manifold component: {exc}") from exc
    rv, rf = np.array(shape.vertices), np.array(shape.faces)
    if abs(rv.shape[0] - target_vertices) > 0.1 * target_vertices:
        raise RemeshError(
            f"remeshing reached {rv.shape[0]} vertices, more than 10 % from the target {target_vertices} "
            "(is the input much coarser than the target, or made of many small pieces?)"
        )
    logger.info(
        "remeshed %d → %d vertices (%s decimation; %d rounds: %d collapses, %d splits, %d flips) in %.2f s",
        np.asarray(vertices).shape[0], rv.shape[0], backend, iterations, n_collapsed, n_split, n_flips,
        time.perf_counter() - start,
    )
    return rv, rf


def transfer_map(original_vertices: np.ndarray, remeshed_vertices: np.ndarray, remeshed_faces: np.ndarray) -> np.ndarray:
    """For each original vertex, a remeshed vertex that stands for it: ``(n_original,)`` int64.

    The original vertex is projected to its closest point on the remeshed surface; the nearest corner
    of the triangle that point lies in is its image. This follows the surface better than the nearest
    remeshed vertex in space (which can sit across a thin part). A remesh of a mesh by itself maps
    every vertex to itself. Carry a per-vertex result back with ``result_on_original =
    result_on_remesh[transfer_map(V, RV, RF)]``.
    """

    ov = np.asarray(original_vertices, dtype=np.float64)
    rv = np.asarray(remeshed_vertices, dtype=np.float64)
    rf = np.asarray(remeshed_faces, dtype=np.int64)
    if ov.ndim != 2 or ov.shape[1] != 3 or ov.shape[0] == 0:
        raise RemeshError(f"original_vertices must be a non-empty (n, 3) array, got shape {ov.shape}")
    if rv.ndim != 2 or rv.shape[1] != 3 or rf.ndim != 2 or rf.shape[1] != 3 or rf.shape[0] == 0:
        raise RemeshError(f"the remeshed mesh must be (k, 3) vertices and (l, 3) faces, got {rv.shape} and {rf.shape}")
    if not (np.isfinite(ov).all() and np.isfinite(rv).all()):
        raise RemeshError("vertices contain NaN or inf")
    if rf.min() < 0 or rf.max() >= rv.shape[0]:
        raise RemeshError(f"remeshed face indices out of range [0, {rv.shape[0] - 1}]")
    corners, closest = _closest_on_surface(ov, rv, rf)
    distance = np.linalg.norm(rv[corners] - closest[:, None, :], axis=2)
    return corners[np.arange(corners.shape[0]), np.argmin(distance, axis=1)].astype(np.int64)


def _closest_on_surface(points: np.ndarray, rv: np.ndarray, rf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the corners (n, 3) of the triangle of ``(rv, rf)`` nearest to it and the closest point."""
    import open3d as o3d

    # Work relative to the remesh's centre: float32 ray casting then keeps full relative precision.
    centre = rv.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((rv - centre).astype(np.float32)), o3d.core.Tensor(rf.astype(np.uint32)))
    answer = scene.compute_closest_points(o3d.core.Tensor((np.asarray(points, dtype=np.float64) - centre).astype(np.float32)))
    triangle = answer["primitive_ids"].numpy().astype(np.int64)
    return rf[triangle], answer["points"].numpy().astype(np.float64) + centre


def surface_barycentric(points: np.ndarray, remeshed_vertices: np.ndarray, remeshed_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Express each point by its closest point on the remeshed surface: ``(corners (n, 3), weights (n, 3))``.

    ``weights`` are the barycentric coordinates of the closest point in the triangle ``corners``
    (non-negative, rows sum to one), so a per-vertex field ``u`` of the remesh is carried to the points
    as :math:`\sum_j w_j\, u[c_j]` — smooth, unlike a nearest-vertex lookup.
    """
    rv = np.asarray(remeshed_vertices, dtype=np.float64)
    corners, closest = _closest_on_surface(points, rv, np.asarray(remeshed_faces, dtype=np.int64))
    a, b, c = rv[corners[:, 0]], rv[corners[:, 1]], rv[corners[:, 2]]
    v0, v1, v2 = b - a, c - a, closest - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    denom = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-300, d00 * d11 - d01 * d01, 1.0)
    w1 = (d11 * d20 - d01 * d21) / denom
    w2 = (d00 * d21 - d01 * d20) / denom
    weights = np.clip(np.stack([1.0 - w1 - w2, w1, w2], axis=1), 0.0, None)
    weights /= np.maximum(weights.sum(1, keepdims=True), 1e-300)
    return corners, weights


