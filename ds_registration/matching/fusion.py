r"""Half fusion of the run-off's maps: one part of the body from the winner, the other from a runner-up.

The run-off (:mod:`.registration`) races whole-body starts; on strongly bent pose pairs every start can end
half right: the legs right and the upper body matched turned by 180° about the spine, or the other way round
(measured on rotated SCAPE 59→66 and 70→57: the winner's lower half within 4–6 ×100 of the truth and its upper
half at 20–27, a runner-up's exactly the reverse). No whole-body start reaches the right map, but the
refinement does from a start whose halves come from the two runs — and the learned features tell which:
the fused map's feature cost is 20–40 % below the winner's (0.116 against 0.187 on 59→66), while the wrong
fusion (each half from the wrong run) is costlier than either.

For the winner :math:`W` and every run :math:`Q` whose map disagrees with it (less than ``agreement`` of the
source area mapped within 0.1 :math:`\sqrt{\mathrm{area}}` of :math:`W`'s images, and of every run tried before),
the source is cut at the area median along its principal axis into halves; the half :math:`H` where :math:`Q`'s
descriptor distances :math:`\lVert f_x(i) - f_y(\pi_Q(i))\rVert^2` sum lower than :math:`W`'s is taken from
:math:`Q`:

.. math::
    \pi(i) = \begin{cases} \pi_Q(i) & i \in H \\ \pi_W(i) & \text{otherwise,} \end{cases} \qquad
    \pi'(j) = \begin{cases} \pi'_Q(j) & \pi'_W(j) \in H \\ \pi'_W(j) & \text{otherwise} \end{cases}

(the target side takes its labels through :math:`W`'s reverse map) starts the hard refinement up to the run-off's
:math:`k`. A fused map replaces :math:`W` when it keeps orientation and its feature cost is below :math:`W`'s by
more than ``margin``; only the winner of that comparison goes on to ``refinement.k_max``. The registration tries it
only when the run-off was close (``matching.fusion_runoff_margin``, 6 %): each half-right run then scores about as
well as the other (the three repaired pairs led by 0.4 %, 1.1 % and 3.6 %), and a clear winner is left alone.

The principal axis is the body's length for people and animals; the cut is where the run-off's whole-body starts
disagree about a twist between the two ends. Where no runner-up holds the other half (SCAPE 63→70), the fusion has
nothing to take; the turned halves below start from the winner alone.

**Turned halves** (:func:`turned_half_maps`, the registration's repair of a map whose feature-cost ratio is high):
when no run holds the other half, the winner's own half is turned. Each half :math:`H` is placed on its images by the
weighted Kabsch fit :math:`(R, t)` of :math:`x_i \mapsto y_{\pi(i)}`, turned by 180° about each principal axis
:math:`a` of those images (:math:`T = 2aa^\top - I` about their centre :math:`c`), and sent to the nearest target points:

.. math::
    \pi(i) = \arg\min_j \lVert c + T(R x_i + t - c) - y_j \rVert \quad (i \in H),

the other half keeping the winner's pairs (the target side takes, for each :math:`j` with :math:`\pi'_W(j) \in H`, the
nearest turned source point of :math:`H`). Six starts (two halves, three axes); the registration refines and
re-anchors each, and the features decide (``registration._turned_half_repair``). Measured on the turned-upper-body pairs
of SCAPE (63→70 in three meshings, graded 69→56, anisotropic 70→57): one of the starts, once re-anchored, ends right
(1.7–2.9 ×100) and cheaper by the features than the map it repairs (docs/global_matching.md, "Session 15").
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import scipy.spatial
import torch

from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.matching.global_stage import half_turns

logger = logging.getLogger(__name__)

__all__ = ["principal_halves", "map_agreement", "fuse_halves", "turned_half_maps"]


def principal_halves(vertices: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(n,) bool: the vertices above the area-weighted median along the principal axis of the point set."""
    w = np.asarray(weights, dtype=np.float64)
    p = np.asarray(vertices, dtype=np.float64)
    centred = p - (w[:, None] * p).sum(axis=0) / w.sum()
    axis = np.linalg.eigh((w[:, None] * centred).T @ centred)[1][:, -1]
    height = centred @ axis
    order = np.argsort(height)
    cumulative = np.cumsum(w[order])
    median = height[order][min(np.searchsorted(cumulative, cumulative[-1] / 2), len(order) - 1)]
    return height >= median


#: Images of one source point under two maps closer than this (× √target area) are one place: the maps agree there.
AGREEMENT_TOLERANCE = 0.1


def map_agreement(map_a: np.ndarray, map_b: np.ndarray, target_vertices: np.ndarray, weights: np.ndarray,
                  tolerance: float) -> float:
    """Share of the source's weight whose images under the two maps lie within ``tolerance`` of each other."""
    close = np.linalg.norm(target_vertices[map_a] - target_vertices[map_b], axis=1) < tolerance
    return float((weights * close).sum() / weights.sum())


@dataclasses.dataclass
class Fusion:
    """The outcome: ``refined``, the best fused start refined to the run-off's k (None when the winner stays);
    ``feature_cost``, ``chirality`` of its map; ``tried`` fused starts; ``partner`` the run it took half from."""

    refined: object | None
    feature_cost: float
    chirality: float
    tried: int
    partner: str | None


def fuse_halves(winner, runs, features, refine, score, agreement: float, margin: float, upright: float) -> Fusion:
    """Try the half fusion of ``winner`` with each disagreeing run of ``runs`` (see the module docstring).

    Runs that agree with one already tried (``agreement``) are one basin and tried once; of a run's two halves the
    one where its descriptor distances are lower than the winner's is taken, so a partner costs one refinement.
    ``features`` = (F_x, F_y) per vertex; ``refine(map_xy, map_yx)`` runs the hard refinement up to the run-off's k
    from the given maps (on the winner's shapes) and returns its result; ``score(map_xy)`` gives (feature cost,
    chirality) as the run-off measures them.
    """
    x, y = winner.x, winner.y
    fx, fy = features
    weights = x.mass.double().numpy()
    target = y.vertices.double().numpy()
    tolerance = AGREEMENT_TOLERANCE * np.sqrt(float(y.mass.double().sum()))
    halves = principal_halves(x.vertices.double().numpy(), weights)
    w_xy, w_yx = winner.refined.map_xy, winner.refined.map_yx
    w_cost = np.sum((fx - fy[w_xy]) ** 2, axis=1)
    best = Fusion(None, winner.figures["feature_cost"], winner.figures["chirality"], 0, None)
    bar = winner.figures["feature_cost"] * (1.0 - margin)
    seen = [w_xy]
    for run in sorted((r for r in runs if r is not winner), key=lambda r: r.figures["feature_cost"]):
        r_xy = run.refined.map_xy
        if any(map_agreement(r_xy, m, target, weights, tolerance) > agreement for m in seen):
            continue
        seen.append(r_xy)
        gain = weights * (w_cost - np.sum((fx - fy[r_xy]) ** 2, axis=1))  # > 0 where the run's pairs are closer
        half = halves if gain[halves].sum() >= gain[~halves].sum() else ~halves
        refined = refine(torch.as_tensor(np.where(half, r_xy, w_xy)),
                         torch.as_tensor(np.where(half[w_yx], run.refined.map_yx, w_yx)))
        cost, chirality = score(refined.map_xy)
        best.tried += 1
        if chirality >= upright and cost < bar and cost < best.feature_cost:
            best = Fusion(refined, cost, chirality, best.tried, run.start.name if run.start is not None else None)
    if best.refined is not None:
        logger.info("half fusion with the %s run: feature cost %.3f against the winner's %.3f", best.partner,
                    best.feature_cost, winner.figures["feature_cost"])
    return best


def turned_half_maps(source_vertices: np.ndarray, weights: np.ndarray, target_vertices: np.ndarray, map_xy: np.ndarray,
                     map_yx: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(name, map_xy, map_yx)`` for each principal half of the source turned by 180° about each principal axis of its
    images under ``map_xy`` (six starts; see the module notes). Positions in one frame (the source as posed)."""
    halves = principal_halves(source_vertices, weights)
    target_tree = scipy.spatial.cKDTree(target_vertices)
    starts = []
    for half_name, half in (("upper", halves), ("lower", ~halves)):
        images = target_vertices[map_xy[half]]
        rotation, translation = weighted_kabsch(source_vertices[half], images, weights[half])
        placed = source_vertices[half] @ rotation.T + translation
        members = np.flatnonzero(half)
        from_half = half[map_yx]
        for turn_name, turn, centre in half_turns(images, weights[half]):
            turned = (placed - centre) @ turn.T + centre
            new_xy, new_yx = map_xy.copy(), map_yx.copy()
            new_xy[half] = target_tree.query(turned)[1]
            new_yx[from_half] = members[scipy.spatial.cKDTree(turned).query(target_vertices[from_half])[1]]
            starts.append((f"{half_name}+{turn_name}", new_xy, new_yx))
    return starts
