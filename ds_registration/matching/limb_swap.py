r"""Limb swaps: a second opinion on which of two twin limbs is which, where geodesic consistency cannot tell.

A quadruped's left and right forelegs (or hind legs) are mirror images hanging from the same girdle. A map can send
each onto the other *turned about the leg's axis* — a swap that keeps orientation (the chirality check passes), keeps
the geodesic distances within a few per cent (the legs' distances to the body differ only by the girdle's width, so
the landmarks of :mod:`.reanchor` on a swapped leg look as consistent as any) and fits the surface closely. Measured
on random SMAL_r pairs (docs/global_matching.md, session 28): the map's region above 10 ×100 was one pair of legs
exchanged on all six failures the verdict had passed and on the within-species failure cougar → lions. The
descriptors prefer the right legs by a few per cent (cougar → lions: 0.241 of chance for the ground truth against
0.256 for the map found), so a race started with the legs exchanged can win the feature comparison that the races
from rigid poses never enter.

For a map :math:`m: X \to Y`:

1. **Extremities** :math:`e_1 \dots e_E` of X: farthest-point sampling by edge-path distance from the vertex farthest
   from vertex 0 (tips of the feet, the head, the tail, the ears), with their distances :math:`D_{ab}` (units of
   :math:`\sqrt{\mathrm{area}}`).
2. **Twin pairs**: a bilateral pair :math:`(e_i, e_j)` is one whose exchange :math:`\sigma_{ij}` keeps the
   extremities' distances, :math:`\delta_{ij} = \overline{|D - D_{\sigma\sigma}|} / \bar D` small; the ``candidates``
   pairs with the smallest :math:`\delta` are tried (the head of a crouching animal is as far from its forefeet as
   they are from each other, so the best pair is not always the legs: several are raced, and a wrong exchange ends
   mirrored or costlier).
3. For a pair, the **limbs** are the vertices within ``radius`` :math:`\cdot D_{ij}` of either tip; the anchors are the
   re-anchoring's landmarks off the limbs (their most consistent fraction ``keep``) with their images under
   :math:`m`, plus the two tips with their images exchanged, :math:`e_i \mapsto m(e_j)`, :math:`e_j \mapsto m(e_i)`;
   every vertex goes to the target vertex with the nearest geodesic signature over the anchors (step 4 of
   :mod:`.reanchor`).

The registration races each such coarse map like a re-anchored one and keeps it only where the features prefer it and
it keeps orientation (:func:`~ds_registration.matching.registration.registration_deep_shells`).

References: intrinsic symmetry as a distance-preserving permutation of extremities (Ovsjanikov, Sun, Guibas,
"Global intrinsic symmetries of shapes", SGP 2008; Raviv et al., "Full and partial symmetries of non-rigid shapes",
IJCV 2010); the anchors' signatures as in :mod:`.reanchor`.
"""

from __future__ import annotations

import numpy as np
import scipy.spatial

from ds_registration.geometry.shape import Shape
from ds_registration.matching.reanchor import LandmarkSignatures, edge_graph, landmark_geodesics

__all__ = ["geodesic_extremities", "twin_pairs", "swapped_limb_maps"]


def geodesic_extremities(vertices: np.ndarray, faces: np.ndarray, count: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """``count`` farthest points by edge-path distance (step 1 of the module notes): their indices (count,) and every
    vertex's distance to each (count, n), in units of :math:`\\sqrt{\\mathrm{area}}`."""
    graph = edge_graph(vertices, faces)
    scale = float(np.sqrt(Shape(vertices, faces).area))
    first = landmark_geodesics(graph, np.array([0]), scale)[:, 0]
    chosen = [int(np.argmax(first))]
    rows = [landmark_geodesics(graph, np.array(chosen), scale)[:, 0]]
    nearest = rows[0].copy()
    for _ in range(int(count) - 1):
        chosen.append(int(np.argmax(nearest)))
        rows.append(landmark_geodesics(graph, np.array(chosen[-1:]), scale)[:, 0])
        nearest = np.minimum(nearest, rows[-1])
    return np.asarray(chosen, dtype=np.int64), np.asarray(rows)


def twin_pairs(distances: np.ndarray, candidates: int) -> list[tuple[int, int, float]]:
    """``(i, j, delta)`` for the ``candidates`` exchanges of two extremities that best keep ``distances`` (E, E) among
    the extremities (step 2 of the module notes), best first."""
    e = distances.shape[0]
    upper = np.triu_indices(e, 1)
    scale = max(float(distances[upper].mean()), 1e-12)
    found = []
    for i in range(e):
        for j in range(i + 1, e):
            order = np.arange(e)
            order[i], order[j] = j, i
            found.append((float(np.abs(distances - distances[np.ix_(order, order)])[upper].mean() / scale), i, j))
    found.sort()
    return [(i, j, delta) for delta, i, j in found[: int(candidates)]]


def swapped_limb_maps(signatures: LandmarkSignatures, source_vertices: np.ndarray, source_faces: np.ndarray,
                      target_vertices: np.ndarray, target_faces: np.ndarray, map_xy: np.ndarray, *, candidates: int = 4,
                      keep: float = 0.7, extremities: int = 8, radius: float = 0.45) -> list[tuple[np.ndarray, dict]]:
    """Coarse maps with one pair of twin limbs exchanged (the module notes), one per candidate pair:
    ``[(map (n_source,), {"swap": [tip, tip], "anchors": int})]``.
    ``signatures`` are :func:`~ds_registration.matching.reanchor.landmark_signatures` of ``map_xy``."""
    map_xy = np.asarray(map_xy, dtype=np.int64)
    tips, rows = geodesic_extremities(source_vertices, source_faces, extremities)
    between = rows[:, tips]
    target_graph = edge_graph(target_vertices, target_faces)
    target_scale = float(np.sqrt(Shape(target_vertices, target_faces).area))
    out = []
    for i, j, _ in twin_pairs(between, candidates):
        limbs = (rows[i] < radius * between[i, j]) | (rows[j] < radius * between[i, j])
        body = np.flatnonzero(~limbs[signatures.landmarks])
        if len(body) < 4:
            continue
        consistent = body[signatures.inconsistency[body] <= np.quantile(signatures.inconsistency[body], keep)]
        exchanged = landmark_geodesics(target_graph, map_xy[[tips[j], tips[i]]], target_scale)
        source = np.c_[signatures.source[:, consistent], rows[i], rows[j]]
        target = np.c_[signatures.target[:, consistent], exchanged]
        _, coarse = scipy.spatial.cKDTree(target).query(source)
        out.append((coarse.astype(np.int64), {"swap": [int(tips[i]), int(tips[j])], "anchors": int(len(consistent) + 2)}))
    return out
