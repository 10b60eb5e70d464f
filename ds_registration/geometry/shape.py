"""The triangle-mesh type every stage works on, its validation, and its normalisation.

A :class:`Shape` is an immutable pair ``(vertices, faces)`` in float64 / int64 with derived per-vertex
areas and normals. :func:`as_shape` turns whatever a user holds (an ``open3d.geometry.TriangleMesh``, a
``trimesh.Trimesh``, a ``(V, F)`` pair or a :class:`Shape`) into a validated, cleaned shape and says
what it changed in a :class:`CleanupReport`; ``report.vertex_map`` maps the cleaned vertices back to the
caller's indices, so no result is ever silently re-indexed.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from ds_registration.display import CompactRepr

logger = logging.getLogger(__name__)

__all__ = [
    "Shape",
    "ShapeError",
    "CleanupReport",
    "SimilarityTransform",
    "as_shape",
    "check_mesh_arrays",
    "normalise",
    "face_normals",
    "vertex_normals",
    "mirror_image",
]


class ShapeError(ValueError):
    """Raised for input that cannot be made into a valid triangle mesh."""


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Shape(CompactRepr):
    """A triangle mesh: ``vertices`` (n, 3) float64 and ``faces`` (m, 3) int64.

    Build it with :func:`as_shape` (validates and cleans); the constructor only checks dtypes and
    shapes, so code that already holds clean arrays pays nothing. Arrays are made read-only.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ShapeError(f"vertices must have shape (n, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ShapeError(f"faces must have shape (m, 3) (triangles), got {f.shape}")
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @functools.cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) triangle areas."""
        return 0.5 * np.linalg.norm(_face_cross(self.vertices, self.faces), axis=1)

    @functools.cached_property
    def vertex_areas(self) -> np.ndarray:
        """(n,) barycentric lumped area: one third of the incident triangle areas."""
        return np.bincount(
            self.faces.ravel(), weights=np.repeat(self.face_areas / 3.0, 3), minlength=self.n_vertices
        )

    @property
    def area(self) -> float:
        return float(self.face_areas.sum())

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """(n, 3) unit vertex normals: area-weighted face normals averaged at the vertices."""
        return vertex_normals(self.vertices, self.faces)

    def with_vertices(self, vertices: np.ndarray) -> "Shape":
        """The same connectivity with new vertex positions (e.g. a deformed copy)."""
        return Shape(vertices, self.faces)

    def to_open3d(self):
        """An ``open3d.geometry.TriangleMesh`` with these vertices, faces and vertex normals."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.array(self.vertices)), o3d.utility.Vector3iVector(self.faces.astype(np.int32))
        )
        mesh.vertex_normals = o3d.utility.Vector3dVector(np.array(self.normals))
        return mesh

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` (``process=False``: vertex order is kept)."""
        import trimesh

        return trimesh.Trimesh(np.array(self.vertices), np.array(self.faces), process=False)


@dataclasses.dataclass(frozen=True, repr=False)
class CleanupReport(CompactRepr):
    """What :func:`as_shape` changed. ``vertex_map[i]`` is the input index of cleaned vertex ``i``."""

    n_input_vertices: int
    n_input_faces: int
    vertex_map: np.ndarray
    duplicate_vertices_merged: int = 0
    degenerate_faces_removed: int = 0
    duplicate_faces_removed: int = 0
    unreferenced_vertices_removed: int = 0
    components_found: int = 1
    components_removed: int = 0
    non_manifold_edges: int = 0
    boundary_edges: int = 0
    faces_reoriented: int = 0

    @property
    def changed(self) -> bool:
        return bool(
            self.duplicate_vertices_merged
            or self.degenerate_faces_removed
            or self.duplicate_faces_removed
            or self.unreferenced_vertices_removed
            or self.components_removed
            or self.faces_reoriented
        )

    def summary(self) -> str:
        parts = [
            f"{name.replace('_', ' ')}: {value}"
            for name, value in dataclasses.asdict(self).items()
            if name not in ("vertex_map", "n_input_vertices", "n_input_faces", "components_found") and value
        ]
        return "; ".join(parts) if parts else "clean"


@dataclasses.dataclass(frozen=True, repr=False)
class SimilarityTransform(CompactRepr):
    r"""A uniform scale about a centre: :math:`x' = s\,(x - c)`. Maps input units to normalised units."""

    scale: float
    centre: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(points, dtype=np.float64) - self.centre)

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """Normalised units back to the input's units."""
        return np.asarray(points, dtype=np.float64) / self.scale + self.centre

    def matrix(self) -> np.ndarray:
        """The 4×4 homogeneous matrix of :meth:`apply`."""
        m = np.eye(4) * self.scale
        m[3, 3] = 1.0
        m[:3, 3] = -self.scale * self.centre
        return m


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    return np.cross(v1 - v0, v2 - v0)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) unit face normals (right-hand rule on the face's vertex order); zero for zero-area faces."""
    cross = _face_cross(vertices, faces)
    norm = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, norm, out=np.zeros_like(cross), where=norm > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit vertex normals: the sum of incident face normals weighted by face area.

    The cross product's norm is twice the face area, so summing raw cross products is the
    area-weighted average. An isolated vertex gets a zero normal.
    """
    cross = _face_cross(vertices, faces)
    n = vertices.shape[0]
    acc = np.zeros((n, 3))
    idx = faces.ravel()
    for c in range(3):
        acc[:, c] = np.bincount(idx, weights=np.repeat(cross[:, c], 3), minlength=n)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)


def mirror_image(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh reflected in the plane :math:`x_1 = 0`, faces rewound (outward normals stay outward)."""
    return np.asarray(vertices, dtype=np.float64) * np.array([-1.0, 1.0, 1.0]), np.ascontiguousarray(np.asarray(faces)[:, ::-1])


def mesh_arrays(obj: Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(obj, Shape):
        return np.asarray(obj.vertices), np.asarray(obj.faces)
    if isinstance(obj, (tuple, list)) and len(obj) == 2:
        return np.asarray(obj[0]), np.asarray(obj[1])
    # Duck-typed so that neither Open3D nor trimesh has to be imported for array input.
    if hasattr(obj, "triangles") and hasattr(obj, "vertices") and hasattr(obj, "has_triangle_normals"):
        return np.asarray(obj.vertices), np.asarray(obj.triangles)
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):
        return np.asarray(obj.vertices), np.asarray(obj.faces)
    if hasattr(obj, "points") and hasattr(obj, "has_normals"):
        raise ShapeError("got an open3d PointCloud: mesh it first (ds_registration.scan.meshing) or pass a TriangleMesh")
    raise ShapeError(
        f"cannot make a mesh from {type(obj).__name__}: expected open3d.geometry.TriangleMesh, "
        "trimesh.Trimesh, a (vertices, faces) pair or ds_registration.Shape"
    )


def as_shape(
    obj: Any,
    *,
    on_components: str = "largest",
    on_non_manifold: str = "warn",
    area_epsilon: float = 1e-12,
) -> tuple[Shape, CleanupReport]:
    """Validate and clean a mesh given in any supported form.

    Parameters
    ----------
    obj : open3d.geometry.TriangleMesh, trimesh.Trimesh, (V, F) pair or Shape
    on_components : {"largest", "fail", "keep"}
        What to do when the mesh has several connected components.
    on_non_manifold : {"warn", "fail"}
        What to do when an edge is shared by more than two faces.
    area_epsilon : float
        Faces with area below ``area_epsilon * mean face area`` are degenerate and removed.

    Returns
    -------
    shape : Shape
    report : CleanupReport
        Counts of what was removed, and ``vertex_map`` from cleaned to input vertex indices.

    Raises
    ------
    ShapeError
        Empty input, non-finite coordinates, non-integer or out-of-range face indices, no face left
        after cleaning, several components with ``on_components="fail"``, non-manifold edges with
        ``on_non_manifold="fail"``.
    """
    if on_components not in ("largest", "fail", "keep"):
        raise ShapeError(f"on_components must be 'largest', 'fail' or 'keep', got {on_components!r}")
    if on_non_manifold not in ("warn", "fail"):
        raise ShapeError(f"on_non_manifold must be 'warn' or 'fail', got {on_non_manifold!r}")
    vertices, faces = check_mesh_arrays(*mesh_arrays(obj))
    n_in, m_in = vertices.shape[0], faces.shape[0]

    # Coincident vertices (UV seams, per-face vertex lists in OBJ/STL) are one surface point: faces are
    # rewired to the first copy, so the surface is not split into components; the other copies become
    # unreferenced and follow their twin (at distance 0) in every result.
    _, first_copy, which = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    n_merged = n_in - first_copy.size
    if n_merged:
        faces = first_copy[which.reshape(-1)][faces]
    # Degenerate faces: repeated indices or (near) zero area.
    area = 0.5 * np.linalg.norm(_face_cross(vertices, faces), axis=1)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    mean_area = area[~repeated].mean() if (~repeated).any() else 0.0
    degenerate = repeated | (area <= area_epsilon * mean_area)
    faces = faces[~degenerate]
    # Duplicate faces: the same vertex set, whatever the order or orientation. (Integer keys: np.unique
    # over rows is ~50x slower.)
    _, first = np.unique(_row_keys(np.sort(faces, axis=1), n_in), return_index=True)
    n_dup = faces.shape[0] - first.size
    faces = faces[np.sort(first)]
    if faces.shape[0] == 0:
        raise ShapeError("no valid face left: every face is degenerate (zero area or repeated vertices)")

    # Connected components over the face graph.
    n_comp, labels = _components(faces, n_in)
    used = np.zeros(n_in, dtype=bool)
    used[faces.ravel()] = True
    comp_of_face = labels[faces[:, 0]]
    comp_sizes = np.bincount(comp_of_face, minlength=n_comp)
    real_components = int((comp_sizes > 0).sum())
    removed_components = 0
    if real_components > 1:
        if on_components == "fail":
            raise ShapeError(
                f"the mesh has {real_components} connected components (face counts, largest first: "
                f"{sorted(comp_sizes[comp_sizes > 0].tolist(), reverse=True)[:5]}); "
                "pass on_components='largest' to keep the largest"
            )
        if on_components == "largest":
            keep = int(np.argmax(comp_sizes))
            faces = faces[comp_of_face == keep]
            removed_components = real_components - 1
    keep_vertices = np.zeros(n_in, dtype=bool)
    keep_vertices[faces.ravel()] = True
    n_unreferenced = int((~used).sum())
    vertex_map = np.flatnonzero(keep_vertices)
    new_index = np.full(n_in, -1, dtype=np.int64)
    new_index[vertex_map] = np.arange(vertex_map.size)
    faces = new_index[faces]
    vertices = vertices[vertex_map]

    faces, n_flipped = _orient_outward(vertices, faces)
    n_non_manifold, n_boundary = _edge_counts(faces)
    if n_non_manifold:
        message = f"the mesh has {n_non_manifold} non-manifold edges (shared by more than two faces)"
        if on_non_manifold == "fail":
            raise ShapeError(message)
        logger.warning("%s; the Laplacian is still defined but may be less accurate", message)
    report = CleanupReport(
        n_input_vertices=n_in,
        n_input_faces=m_in,
        vertex_map=vertex_map,
        duplicate_vertices_merged=int(n_merged),
        degenerate_faces_removed=int(degenerate.sum()),
        duplicate_faces_removed=int(n_dup),
        unreferenced_vertices_removed=n_unreferenced,
        components_found=real_components,
        components_removed=removed_components,
        non_manifold_edges=n_non_manifold,
        boundary_edges=n_boundary,
        faces_reoriented=n_flipped,
    )
    if report.changed:
        logger.info("mesh cleanup: %s", report.summary())
    return Shape(vertices, faces), report


def check_mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Check raw ``(vertices, faces)`` arrays and return them as float64 / int64, or raise ShapeError
    naming the problem: empty, wrong shape, non-numeric, non-finite, non-integer or out-of-range."""
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    if vertices.size == 0:
        raise ShapeError("the mesh has no vertices (a non-empty (n, 3) array is needed)")
    if faces.size == 0:
        raise ShapeError("the mesh has no faces (a non-empty (m, 3) triangle array is needed; a point cloud must be meshed first)")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"vertices must have shape (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ShapeError(f"faces must have shape (m, 3) (triangles), got {faces.shape}")
    if not np.issubdtype(vertices.dtype, np.number):
        raise ShapeError(f"vertices must be numeric, got dtype {vertices.dtype}")
    vertices = vertices.astype(np.float64)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise ShapeError(f"{int(bad.sum())} vertices have non-finite (NaN or inf) coordinates, e.g. vertex {int(np.flatnonzero(bad)[0])}")
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.all(np.mod(faces, 1) == 0):
            raise ShapeError("face indices must be integers")
    faces = faces.astype(np.int64)
    n = vertices.shape[0]
    if faces.min() < 0 or faces.max() >= n:
        raise ShapeError(f"face indices out of range [0, {n - 1}]: found {int(faces.min())}..{int(faces.max())}")
    return vertices, faces


def _components(faces: np.ndarray, n: int) -> tuple[int, np.ndarray]:
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = scipy.sparse.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
    return scipy.sparse.csgraph.connected_components(graph, directed=False)


def _orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Make the face winding consistent and, for a closed surface, outward; return (faces, n flipped).

    Consistent winding is what makes vertex normals meaningful (SHOT and the shells' normal channel
    depend on it). The check is cheap; trimesh's repair runs only when needed.
    """
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, counts = np.unique(_row_keys(directed, int(faces.max()) + 1), return_counts=True)
    consistent = not (counts > 1).any()
    fixed = faces if consistent else _consistent_winding(faces)
    n_boundary = _edge_counts(fixed)[1]
    if n_boundary == 0:
        # Divergence theorem: the signed volume of a closed, outward-wound surface is positive.
        v0, v1, v2 = (vertices[fixed[:, i]] for i in range(3))
        if np.einsum("ij,ij->i", v0, np.cross(v1, v2)).sum() < 0:
            fixed = fixed[:, [0, 2, 1]]
    # A face keeps its winding if its new index triple is a cyclic rotation of the old one (the repair
    # may rotate indices without turning the face).
    same = np.zeros(len(faces), dtype=bool)
    for shift in range(3):
        same |= (np.roll(fixed, shift, axis=1) == faces).all(axis=1)
    return np.ascontiguousarray(fixed), int((~same).sum())


def _consistent_winding(faces: np.ndarray) -> np.ndarray:
    """``faces`` with each face flipped or not so that neighbours across a manifold edge traverse it in opposite
    directions, each connected piece keeping the winding most of its faces have: a breadth-first walk over the face
    graph from one face per piece. trimesh's
    ``repair.fix_winding`` does the same through networkx and took 1.7 s on a 10k-face mesh (a completed partial scan);
    this takes milliseconds."""
    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    owner = np.tile(np.arange(m), 3)
    forward = directed[:, 0] < directed[:, 1]
    keys = _row_keys(np.sort(directed, axis=1), int(f.max()) + 1)
    order = np.argsort(keys, kind="stable")
    keys, owner, forward = keys[order], owner[order], forward[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    sizes = np.diff(np.r_[starts, len(keys)])
    pair = starts[sizes == 2]  # manifold interior edges: exactly two faces
    a, b = owner[pair], owner[pair + 1]
    # Two faces agree when they traverse their shared edge in opposite directions.
    disagree = (forward[pair] == forward[pair + 1]).astype(np.int8)
    graph = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m)).tocsr()
    graph = graph + graph.T
    lookup = {}
    for x, y, d in zip(a.tolist(), b.tolist(), disagree.tolist()):
        lookup[(x, y)] = lookup[(y, x)] = d
    flip = np.zeros(m, dtype=bool)
    seen = np.zeros(m, dtype=bool)
    for root in range(m):
        if seen[root]:
            continue
        walk, parent = scipy.sparse.csgraph.breadth_first_order(graph, root, directed=False, return_predecessors=True)
        seen[walk] = True
        for face in walk[1:].tolist():
            up = int(parent[face])
            flip[face] = flip[up] ^ bool(lookup[(face, up)])
        if 2 * flip[walk].sum() > len(walk):  # keep the winding most of the piece has (an open piece has no outside)
            flip[walk] = ~flip[walk]
    out = f.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def _edge_counts(faces: np.ndarray) -> tuple[int, int]:
    """(number of edges with more than two faces, number of boundary edges)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(_row_keys(edges, int(faces.max()) + 1), return_counts=True)
    return int((counts > 2).sum()), int((counts == 1).sum())


def _row_keys(rows: np.ndarray, n: int) -> np.ndarray:
    """One key per row of small non-negative ints (< n), equal iff the rows are equal."""
    if float(n) ** rows.shape[1] >= 2.0**63:  # too many vertices for an int64 key: structured rows
        return np.ascontiguousarray(rows).view([("", rows.dtype)] * rows.shape[1]).ravel()
    keys = np.zeros(rows.shape[0], dtype=np.int64)
    for c in range(rows.shape[1]):
        keys = keys * n + rows[:, c]
    return keys


def normalise(shape: Shape, target_area: float = 0.44) -> tuple[Shape, SimilarityTransform]:
    r"""Centre on the vertex mean and scale uniformly to a total surface area of ``target_area``.

    .. math:: x' = s\,(x - \bar x), \qquad s = \sqrt{a^\star / \mathrm{area}(X)}

    Deep Shells (Eisenberger et al. 2020) uses :math:`a^\star = 0.44` in its reference code; the paper
    states :math:`\sqrt{a^\star} = 2/3`. The returned transform maps results back to input units.
    """
    if target_area <= 0:
        raise ShapeError(f"target_area must be positive, got {target_area}")
    area = shape.area
    if not area > 0:
        raise ShapeError("the mesh has zero surface area")
    centre = shape.vertices.mean(axis=0)
    transform = SimilarityTransform(scale=float(np.sqrt(target_area / area)), centre=centre)
    return shape.with_vertices(transform.apply(shape.vertices)), transform
