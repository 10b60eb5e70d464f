r"""Re-anchoring a map on its own most consistent landmarks: a second opinion on which limb is which.

The refinement's product embedding pairs points by their smoothed positions as well as their spectral coordinates,
so when two limbs of the same kind are in opposite phases (a walking animal's legs, an arm raised on the other side)
it can pair a limb with the target's *nearest* limb rather than its own — a swap that keeps orientation and fits the
surface closely. Geodesic distances see the difference: the left foreleg is far from the right flank, whatever the
pose. This module builds the intrinsic alternative to a map :math:`m: X \to Y`:

1. :math:`L` farthest-point landmarks :math:`a_1 \dots a_L` on X and their images :math:`b_l = m(a_l)`;
2. geodesic distances on both surfaces (Dijkstra on the edge graphs, in units of :math:`\sqrt{\mathrm{area}}`),
   :math:`D_X(x, a_l)` and :math:`D_Y(y, b_l)`;
3. each landmark's inconsistency, :math:`c_l = \operatorname{median}_{l'} |D_X(a_l, a_{l'}) - D_Y(b_l, b_{l'})|`: a
   landmark on a swapped limb is far from where its partners' distances say it should be; the most consistent
   fraction ``keep`` of the landmarks are the anchors :math:`K`;
4. every point goes to the target point with the nearest geodesic signature,
   :math:`m'(x) = \arg\min_y \lVert D_X(x, a_K) - D_Y(y, b_K)\rVert_2`.

:math:`m'` is coarse (geodesic signatures are blunt on non-isometric pairs: 5–12 ×100 on SMAL_r), but it puts each
limb in the basin its anchors imply; the registration refines it from a plan that follows it where the features
allow (the warm start's plan) and keeps whichever map the features and the orientation prefer.

References: landmark geodesic signatures as in generalised MDS (Bronstein et al., PNAS 2006) and the voting of
consistent correspondences in Blended Intrinsic Maps (Kim et al., SIGGRAPH 2011).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial

from ds_registration.geometry.sampling import farthest_point_sampling
from ds_registration.geometry.shape import Shape
from ds_registration.matching.quality import mesh_edges

__all__ = ["LandmarkSignatures", "edge_graph", "landmark_geodesics", "landmark_signatures", "reanchored_map"]


def edge_graph(vertices: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    """The mesh's edges as a symmetric sparse matrix of edge lengths (for Dijkstra)."""
    edges = mesh_edges(faces)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    n = vertices.shape[0]
    rows, cols = np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]
    return scipy.sparse.coo_matrix((np.r_[length, length], (rows, cols)), shape=(n, n)).tocsr()


def landmark_geodesics(graph: scipy.sparse.csr_matrix, sources: np.ndarray, scale: float) -> np.ndarray:
    """(n, len(sources)) edge-path distances from each source vertex, divided by ``scale``; unreachable
    vertices (another component) get a large finite distance so that they never look close."""
    distances = scipy.sparse.csgraph.dijkstra(graph, indices=np.asarray(sources), directed=False).T / scale
    return np.where(np.isfinite(distances), distances, 1e3)


@dataclasses.dataclass
class LandmarkSignatures:
    r"""Geodesic distances of every vertex to the landmarks (source) and to their images (target), in units of
    :math:`\sqrt{\mathrm{area}}`, and each landmark's inconsistency :math:`c_l` (see the module notes)."""

    source: np.ndarray  # (n_source, L)
    target: np.ndarray  # (n_target, L)
    inconsistency: np.ndarray  # (L,)
    landmarks: np.ndarray | None = None  # (L,) the source vertices


def landmark_signatures(source_vertices: np.ndarray, source_faces: np.ndarray, target_vertices: np.ndarray,
                        target_faces: np.ndarray, map_xy: np.ndarray, landmarks: int = 64, seed: int = 0) -> LandmarkSignatures:
    """Steps 1–3 of the module notes for the map ``map_xy`` (a target vertex for every source vertex): ``landmarks``
    farthest-point landmarks on the source, their images, the distances and the landmarks' inconsistencies."""
    map_xy = np.asarray(map_xy)
    if map_xy.shape != (source_vertices.shape[0],) or not np.issubdtype(map_xy.dtype, np.integer):
        raise ValueError(f"the map must give one target vertex for every source vertex: ({source_vertices.shape[0]},) "
                         f"integers, got {map_xy.shape} {map_xy.dtype}")
    if map_xy.min() < 0 or map_xy.max() >= target_vertices.shape[0]:
        raise ValueError(f"the map has target vertices outside 0..{target_vertices.shape[0] - 1}")
    map_xy = map_xy.astype(np.int64)
    sx = np.sqrt(Shape(source_vertices, source_faces).area)
    sy = np.sqrt(Shape(target_vertices, target_faces).area)
    marks = farthest_point_sampling(source_vertices, min(landmarks, source_vertices.shape[0]), seed)
    dx = landmark_geodesics(edge_graph(source_vertices, source_faces), marks, sx)
    dy = landmark_geodesics(edge_graph(target_vertices, target_faces), map_xy[marks], sy)
    return LandmarkSignatures(dx, dy, np.median(np.abs(dx[marks] - dy[map_xy[marks]]), axis=1), np.asarray(marks))


def reanchored_map(signatures: LandmarkSignatures, keep: float = 0.5) -> tuple[np.ndarray, dict]:
    r"""Step 4: every source vertex to the target vertex with the nearest signature over the anchors, the most
    consistent fraction ``keep`` of the landmarks (ties kept).

    Returns
    -------
    (map, figures) — the re-anchored map (n_source,) and ``{"landmark_inconsistency": median c_l, "anchors": |K|,
    "keep": keep}``.
    """
    c = signatures.inconsistency
    anchors = c <= np.quantile(c, keep)
    _, reanchored = scipy.spatial.cKDTree(signatures.target[:, anchors]).query(signatures.source[:, anchors])
    return reanchored.astype(np.int64), {"landmark_inconsistency": float(np.median(c)), "anchors": int(anchors.sum()),
                                         "keep": float(keep)}
