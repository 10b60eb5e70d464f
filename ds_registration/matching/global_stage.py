r"""The global step: which rigid pose of the source, and which initial correspondence, the OT shells start from.

Deep Shells assumes roughly aligned inputs (its initial matching and its product embedding contain the
coordinates); real inputs come in any pose, and bodies are bilaterally symmetric, so descriptors alone
confuse left with right and front-and-left with back-and-right. :func:`choose_start` makes that decision
explicit: it builds candidate starts — the purely intrinsic one, the pose as given, the feature-guided
rigid alignment (:func:`feature_rigid_alignment`) and that alignment turned by 180° about each principal
axis of the target (the poses a symmetric body is confused with) — computes each one's initial plan on a
farthest-point subsample, drops those whose expected feature distance
:math:`\sum_{ij} P_{ij} D^F_{ij} / \bar D^F` exceeds the best by ``matching.prune_margin`` (upside-down and
sideways poses), and ranks the rest by it. :meth:`GlobalChoice.finalists` gives the best starts of
different basins, which the registration runs through the pipeline (the run-off). Measured on rotated
SCAPE pairs: neither the subsample's OT-shells energy (Smooth Shells' criterion), nor its feature cost, nor
its chirality (:func:`plan_chirality`) after the training schedule tells the right start from a body
turned around (front and back swapped: orientation-preserving); the final maps' agreement with the
features does.

With ``matching.rigid_alignment: none`` (poses known to agree) the reference behaviour is kept: the
candidates are the weights of the coarse-geometry term, run through the OT shells of the training
schedule; the lowest energy wins and nothing else is run.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import torch

from ds_registration.config import Config
from ds_registration.geometry.rigid import rotation_angle_deg, weighted_kabsch
from ds_registration.display import CompactRepr
from ds_registration.matching.quality import map_chirality
from ds_registration.matching.shells import SpectralShape, ot_shells, smooth_source, smooth_target, vertex_normals_torch
from ds_registration.matching.sinkhorn import sinkhorn, squared_distances

logger = logging.getLogger(__name__)


__all__ = ["initial_cost", "feature_rigid_alignment", "Start", "GlobalChoice", "choose_start",
           "half_turns", "plan_chirality", "posed_shape"]


def initial_cost(fx, fy, x: SpectralShape, y: SpectralShape, xyz_weight: float, k: int) -> torch.Tensor:
    r"""Cost of the initial matching: :math:`D/\bar D` of the features, plus ``xyz_weight`` times the
    same for the coarse (k-smoothed) geometry, which presumes roughly aligned poses and breaks the
    intrinsic symmetries that descriptors alone cannot."""
    ix, iy = x.idx(), y.idx()
    cost = squared_distances(torch.as_tensor(fx, dtype=torch.float32)[ix], torch.as_tensor(fy, dtype=torch.float32)[iy])
    cost.div_(cost.mean().clamp_min(1e-30))  # in place: at 5k × 5k every copy is 100 MB
    if xyz_weight > 0:
        geo = squared_distances(smooth_source(x, k)[ix], smooth_target(y, k)[iy])
        cost.add_(geo.mul_(xyz_weight / geo.mean().clamp_min(1e-30)))
        del geo
    return cost


def feature_rigid_alignment(fx, fy, x: SpectralShape, y: SpectralShape, config: Config, rounds: int = 6):
    """Rigidly align X to Y from the feature soft map, then refine with features plus geometry.

    A weighted Procrustes fit to the soft correspondence (the barycentric targets of every source
    point), repeated with the geometric term switched on: feature-guided ICP. Returns (R, t).
    """
    ix, iy = x.idx(), y.idx()
    mc = config.matching
    area = mc.marginals == "area"
    a, b = x.weights(area), y.weights(area)
    feat = initial_cost(fx, fy, x, y, 0.0, 0)
    src = x.vertices[ix].double().numpy()
    tgt = y.vertices[iy]
    rotation, translation = np.eye(3), np.zeros(3)
    for r in range(rounds):
        cost = feat
        if r > 0:
            moved = torch.as_tensor(src @ rotation.T + translation, dtype=torch.float32)
            geo = squared_distances(moved, tgt)
            cost = feat + max(max(mc.init_xyz_weights), 1.0) * geo / geo.mean().clamp_min(1e-30)
        plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, a, b)
        soft_targets = plan.rows(tgt).double().numpy()
        rotation, translation = weighted_kabsch(src, soft_targets, a.double().numpy())
    return rotation, translation


@dataclasses.dataclass(repr=False)
class Start(CompactRepr):
    """One candidate start: a rigid pose of the normalised source (``rotation``, ``translation``) and the
    weight of the coarse-geometry term in the initial cost; its figures once evaluated (NaN if pruned)."""

    name: str
    rotation: np.ndarray
    translation: np.ndarray
    xyz_weight: float
    initial_feature_cost: float = float("nan")
    feature_cost: float = float("nan")
    chirality: float = float("nan")
    energy: float = float("nan")
    sample_map: np.ndarray | None = None  # its hard map on the subsample, to tell basins apart

    _repr_fields = ("name", "xyz_weight", "initial_feature_cost", "feature_cost", "chirality", "energy")

    def summary(self) -> dict:
        return {"name": self.name, "xyz_weight": self.xyz_weight, "initial_feature_cost": self.initial_feature_cost,
                "feature_cost": self.feature_cost, "chirality": self.chirality, "energy": self.energy}


@dataclasses.dataclass(repr=False)
class GlobalChoice(CompactRepr):
    """The chosen start and every candidate considered (see :func:`choose_start`)."""

    start: Start
    candidates: list

    def finalists(self, count: int, same_basin: float = 0.5, same_pose_deg: float = 30.0) -> list[Start]:
        """Up to ``count`` evaluated candidates, best first, each different: a candidate is skipped when an
        earlier finalist has the same kind (both use the coarse geometry, or neither), a pose within
        ``same_pose_deg`` and a hard map on the subsample that agrees on more than ``same_basin`` of the points.
        Measured: the subsample maps are the descriptors' more than the pose's, and agreeing starts can still
        end apart — FAUST_r 082→097: 24.8 from the intrinsic start, 3.0 from the feature-guided pose; a scan
        of FAUST_r 081 onto 098: 18.0 from the scanner's RANSAC pose, 1.9 from the feature-guided pose 75° away,
        whose subsample maps agreed on 71 % of the points."""
        ranked = sorted((c for c in self.candidates if c.sample_map is not None),
                        key=lambda c: (c is not self.start, c.feature_cost))
        chosen: list[Start] = []

        def same(c: Start, f: Start) -> bool:
            return ((c.xyz_weight > 0) == (f.xyz_weight > 0) and rotation_angle_deg(c.rotation.T @ f.rotation) < same_pose_deg
                    and np.mean(c.sample_map == f.sample_map) > same_basin)

        for c in ranked:
            if not any(same(c, f) for f in chosen):
                chosen.append(c)
            if len(chosen) == count:
                break
        return chosen



def half_turns(points: np.ndarray, weights: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(name, rotation, centre)`` of the three 180° turns about the principal axes of ``points`` (weighted):
    the poses an elongated, bilaterally symmetric body is confused with."""
    w = weights / weights.sum()
    centre = w @ points
    centred = points - centre
    _, axes = np.linalg.eigh((centred * w[:, None]).T @ centred)
    return [(f"turn_{name}", 2.0 * np.outer(axes[:, i], axes[:, i]) - np.eye(3), centre)
            for i, name in enumerate(("minor", "middle", "major"))]


def plan_chirality(plan, x: SpectralShape, y: SpectralShape, weights: np.ndarray) -> float:
    """:func:`map_chirality` of a soft plan on the OT samples; each image is the plan's barycentre on Y."""
    ix, iy = x.idx(), y.idx()
    normals_x = vertex_normals_torch(x.vertices, x.faces)[ix]
    normals_y = vertex_normals_torch(y.vertices, y.faces)[iy]
    return map_chirality(x.vertices[ix].double().numpy(), normals_x.double().numpy(),
                         plan.rows(y.vertices[iy]).double().numpy(), plan.rows(normals_y).double().numpy(), weights)


def posed_shape(shape: SpectralShape, start: Start) -> SpectralShape:
    """A copy of ``shape`` with its vertices in the pose of ``start``."""
    moved = shape.vertices.double().numpy() @ start.rotation.T + start.translation
    posed = dataclasses.replace(shape, vertices=torch.as_tensor(moved, dtype=shape.vertices.dtype))
    posed._derived.update(shape.rigid_derived())  # e.g. the surface neighbourhoods: the same in any pose
    return posed


def _expected(plan, cost: torch.Tensor, a: torch.Tensor) -> float:
    r""":math:`\sum_i a_i \sum_j p_{ij} C_{ij}` with p the row-normalised plan."""
    return float((a * (plan.row_stochastic() * cost).sum(dim=1)).sum())


def candidate_starts(fx, fy, xs: SpectralShape, ys: SpectralShape, config: Config) -> list[Start]:
    """The candidate starts of :func:`choose_start` (see the module notes), before any evaluation."""
    mc = config.matching
    w = max(mc.init_xyz_weights)
    eye, zero = np.eye(3), np.zeros(3)
    starts = [Start("as_given", eye, zero, float(weight)) for weight in sorted(set(mc.init_xyz_weights))]
    starts[0].name = "intrinsic" if starts[0].xyz_weight == 0 else starts[0].name
    if mc.rigid_alignment == "none":
        return starts
    rotation, translation = feature_rigid_alignment(fx, fy, xs, ys, config)
    starts.append(Start("features", rotation, translation, w))
    if mc.rigid_alignment == "search":
        y_points = ys.vertices.double().numpy()
        for name, turn, centre in half_turns(y_points, ys.mass.double().numpy()):
            starts.append(Start(f"features+{name}", turn @ rotation, turn @ (translation - centre) + centre, w))
    return starts


def choose_start(fx, fy, xs: SpectralShape, ys: SpectralShape, config: Config) -> GlobalChoice:
    """Evaluate the candidate starts on the subsamples ``xs``, ``ys`` and keep the best (module notes).

    Candidates whose initial plan's feature cost exceeds the best one's by more than
    ``matching.prune_margin`` (relative) are not run through the OT shells.
    """
    mc = config.matching
    area = mc.marginals == "area"
    a, b = xs.weights(area), ys.weights(area)
    a_np = a.double().numpy()
    feature = squared_distances(torch.as_tensor(fx, dtype=torch.float32)[xs.idx()], torch.as_tensor(fy, dtype=torch.float32)[ys.idx()])
    feature.div_(feature.mean().clamp_min(1e-30))
    starts = candidate_starts(fx, fy, xs, ys, config)
    plans = []
    for start in starts:
        posed = posed_shape(xs, start)
        plan = sinkhorn(initial_cost(fx, fy, posed, ys, start.xyz_weight, mc.schedule[0]), 2.0 * mc.sigma**2,
                        mc.feature_sinkhorn_iterations, a, b)
        start.initial_feature_cost = _expected(plan, feature, a)
        plans.append((posed, plan))
    best_initial = min(s.initial_feature_cost for s in starts)
    for start, (posed, plan) in zip(starts, plans):
        if mc.rigid_alignment == "none":
            # Poses known to agree: the reference behaviour, the lowest OT-shells energy decides.
            ot = ot_shells(posed, ys, plan, mc.schedule, sigma=mc.sigma, iterations=mc.sinkhorn_iterations,
                           area_marginals=area, fac_spec=mc.fac_spec, fac_norm=mc.fac_norm, ridge=mc.ridge)
            start.energy = float(ot.energies[-1])
            start.feature_cost = _expected(ot.plan, feature, a)
            start.chirality = plan_chirality(ot.plan, posed, ys, a_np)
            plan = ot.plan
        elif start.initial_feature_cost <= (1.0 + mc.prune_margin) * best_initial:
            # The run-off decides among the survivors; here the initial plan only ranks them and tells basins apart.
            start.feature_cost = start.initial_feature_cost
        else:
            continue
        start.sample_map = plan.argmax_rows().numpy()
    evaluated = [s for s in starts if np.isfinite(s.feature_cost)]
    if mc.rigid_alignment == "none":
        best = min(evaluated, key=lambda s: s.energy)
    else:
        best = min(evaluated, key=lambda s: s.feature_cost)
    logger.debug("global stage: chose %s among %s", best.name, [s.summary() for s in starts])
    return GlobalChoice(best, starts)
