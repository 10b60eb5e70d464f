r"""Partial scans: a complete template registered onto what one or two depth cameras see.

Deep Shells matches two complete shapes: its features are spectral (the scan's own Laplace–Beltrami
basis) and its transport is balanced. On a partial view both break — measured on FAUST_r subjects seen
by one or two adjacent cameras, the shipped learned features' nearest neighbours land 36–48 ×100 from the
truth on the seen part (15–30 on complete scans of the same subjects), because the eigenfunctions of half
a body are not those of a body. The partial path therefore uses only what a partial view keeps: its
geometry, in the **template's** basis.

**Which part of the body?** The scan is (up to noise and clutter) a subset of the deformed template's
surface, so the direction that is complete is scan → template. Rigid starts: ``rotations`` rotations
(uniform, seeded) about the centroids, each refined by point-to-plane ICP of the downsampled scan onto
the rest template (:func:`ds_registration.scan.prealign.point_to_plane_icp`, correspondence distance
10 % then 3 % of :math:`\sqrt{\mathrm{area}}`), scored by its *scan fitness*

.. math::
    s = \frac{1}{|P|}\,\#\{p \in P : d(p, X) < 0.03\sqrt{\mathrm{area}(X)}\},

the fraction of scan points the rigid template explains. The poses are ranked by it.

**The limbs first.** With a rig (``rig``: the template rigged from the shipped CC0 body, human templates), each
finalist's template is first posed part by part — each upper arm and leg aimed about its joint, and the elbow or knee
below it aimed again, then the whole body refined by articulated ICP
(:func:`ds_registration.scan.articulated.articulated_fit`) — and the spectral
fit below starts from that pose, in a basis re-based on it (its displacements, and their damping, are then relative to
the posed template). A smooth deformation from the rest pose cannot carry an arm across the body, and on the
one-camera benchmark the flagged scans were exactly such poses (docs/partial.md, session 24).

**The deformation.** From each finalist, the template is deformed onto the raw points by the tracking
warm path's spectral non-rigid ICP (:func:`ds_registration.matching.basis_icp.warm_fit`, coarse to fine up
to :math:`k = 500`): forward pairs (vertex → nearest point, product space of positions and normals) and
backward votes (point → nearest vertex), Tukey weights with an annealed cut-off and a normal test, so
the template vertices the cameras do not see get no weight; their displacement is filled with the
current one and damped in the basis, i.e. the unseen part follows the seen part smoothly:
:math:`\min_\tau \sum_i W_i\lVert(\Phi_k\tau)_i - r_i\rVert^2 + \mu\sum_l \tfrac{\lambda_l}{\lambda_k}\lVert\tau_l\rVert^2`
with :math:`W_i = 0` off the observed part.

**The choice.** The best ``finalists`` (3) rigid starts, at least 30° apart, are each deformed — with a rig, where all
of them turn the template's front (across the hips and up the spine) the same way to the camera, also the best start
that turns it the other way: a body seen from one side reads almost as well turned round, and turned readings can take
every finalist's place (docs/partial.md, session 26) —; the winner has the highest score

.. math::
    s \cdot e \cdot \max(0,\ 1 - w\,v),

its rigid scan fitness times its fit's ``explained_fraction`` (scan points within 1.5 % of √area of the deformed
template) times the share of its surface the cameras could have seen and did not: :math:`v` is the fraction of the
deformed template's surface more than :data:`FREE_SPACE_DISTANCE` × √area outside the scan's silhouette
(:func:`~ds_registration.scan.visibility.free_space_fraction`; the cameras given, or one stood in along the scan's
normals), :math:`w` = :data:`FREE_SPACE_WEIGHT`. The fit pulls the template onto the scan's points only, so a limb
held where the cameras saw nothing costs it nothing; the view says it is not there. Measured on 1- and 2-view scans of
eight FAUST_r subjects (16 scans, three finalists each, ``tools/partial_bench.py``'s scans): :math:`s \cdot e` picked
the best of the three fits in 14, the rigid fitness alone in 10, the explained fraction alone in 15 but with near ties
between right and wrong fits; with :math:`v` (session 26, 38 scans of three sets of pairs) a wrong finalist won on 5
scans instead of 8, each of the five with no finalist in the right basin. The posed template's fitness after an
articulated start ranked as well but widened the margins of wrong basins too, and was not kept (docs/partial.md,
session 25). ``partial_margin`` is the relative shortfall of the best finalist that ended in another basin (deformed
templates more than :data:`SAME_BASIN` × √area apart, median); below ``quality.min_partial_margin`` the verdict says
"ambiguous pose" — two readings of the scan that its geometry cannot tell apart.

**Outputs.** ``observed``: template vertices within ``explained_distance`` of a scan point whose normal
agrees (cosine > 0.5) — those that have a partner on the scan; correspondences for them; the complete deformed template.

**Do the descriptors agree?** (:func:`deformed_feature_cost`) The deformed template is a complete surface, so the
learned descriptors — meaningless on the partial scan itself — can be computed on it, in its own basis. Where the fit
put the template's parts on the scan's like parts (a hand on the hand), the deformed template is the template in
another pose and its descriptors are the template's, vertex by vertex; where it put them on the wrong parts (front
on back, an arm on the other arm), the surface around those vertices is another part's and the descriptors disagree:

.. math::
    c = \frac{\sum_i a_i \lVert F_X(i) - F_{X'}(i)\rVert^2}{\mathbb{E}_{i,j}\lVert F_X(i) - F_{X'}(j)\rVert^2}

(:func:`~ds_registration.matching.quality.map_feature_cost` of the identity between the template :math:`X` and
the deformed template :math:`X'`; 1 is chance). Measured with the human set on the 1- and 2-view scans of eight
FAUST_r subjects (``tools/partial_bench.py``): right fits 0.10–0.18, wrong ones 0.23–0.30 (one at 0.14, flagged by its
explained fraction); the CC0 body's views 0.05–0.13, its view fitted from the pose turned round 0.21 while explaining
95 % of the points. Above ``quality.max_partial_feature_cost`` (0.20) the verdict flags the fit — with the human set,
on surfaces seen from one side (vector-area ratio ≥ 0.35, :data:`DESCRIPTOR_CHECK_MIN_RATIO`):
halves cut through the body's left-right axis (0.21–0.32) score up to 0.30 when right, the unseen half's limbs following
no data.

**Detecting a partial scan** (:func:`vector_area_ratio`): the area-weighted normals of a closed surface
cancel, those of a surface seen from one side do not. On the scan meshes (Poisson, density-trimmed,
remeshed) of FAUST_r subjects in random poses the ratio measured 0.02–0.061 at 4 and 8 views and 0.56–0.87 at
1 and 2 views; FAUST_r meshes cut in half by a plane 0.18–0.25 (two-sided, so lower); above :data:`PARTIAL_RATIO`
a scan is taken as partial.

References
----------
B. Amberg, S. Romdhani, T. Vetter, "Optimal step nonrigid ICP algorithms for surface registration", CVPR 2007.
M. Eisenberger, Z. Lähner, D. Cremers, "Smooth Shells: Multi-scale shape registration with functional maps", CVPR 2020.
Y. Chen, G. Medioni, "Object modelling by registration of multiple range images", IVC 10(3), 1992.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import time

import numpy as np
import scipy.spatial
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from ds_registration.config import Config
from ds_registration.display import CompactRepr
from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.geometry.rigid import rotation_angle_deg
from ds_registration.matching.inputs import shape_features
from ds_registration.matching.quality import map_feature_cost
from ds_registration.matching.result import follow_nearest_kept
from ds_registration.scan.prealign import point_to_plane_icp
from ds_registration.matching.template_basis import TemplateBasis, WarmState
from ds_registration.scan.articulated import BodyRig, articulated_fit
from ds_registration.scan.visibility import free_space_fraction, silhouette, viewpoint_from_normals
from ds_registration.matching.basis_icp import WarmFitParams, prepare_frame, warm_fit

logger = logging.getLogger(__name__)

__all__ = ["PartialFit", "PartialStart", "vector_area_ratio", "partial_starts", "fit_partial", "deformed_feature_cost", "input_feature_cost",
           "PARTIAL_RATIO", "DESCRIPTOR_CHECK_MIN_RATIO"]

#: ``vector_area_ratio`` of the scan mesh above this: the scan sees the object from one side.
PARTIAL_RATIO = 0.15

#: Partial scans with a ``vector_area_ratio`` of at least this (seen from one side: camera views measured 0.38–0.87) are
#: judged by the deformed template's descriptors (:func:`deformed_feature_cost`, ``quality.max_partial_feature_cost``).
DESCRIPTOR_CHECK_MIN_RATIO = 0.35

#: The finalists' scores are lowered by ``FREE_SPACE_WEIGHT`` × the fraction of their deformed template's surface more
#: than ``FREE_SPACE_DISTANCE`` × sqrt(area) outside the scan's silhouette (:func:`~ds_registration.scan.visibility.
#: free_space_fraction`). Measured on 38 one- and two-camera scans of three sets of FAUST_r pairs (three finalists each,
#: fitted and compared with the truth, ``tools/partial_finalists.py``, docs/partial.md, session 26): fits in the right
#: basin 0-1.2 %, wrong ones up to 13 %; weights 2, 4, 8, 16 at 2 % picked a wrong finalist on 7, 5, 5, 6 scans (8
#: without).
FREE_SPACE_DISTANCE = 0.02
FREE_SPACE_WEIGHT = 4.0

# Two finalists' fits are one basin when their deformed templates lie this close (median vertex distance / sqrt(area)).
SAME_BASIN = 0.05

# A from-scratch fit: more iterations on the coarse levels than a warm frame needs, a wider first cut-off and a
# tighter last one (measured on 2-view FAUST_r scans, tools/partial_bench.py: the last cut-off 0.02 -> 0.008 cut the
# stretched-edge fraction from 2-6 % to 0-2 % and the seen-part error by 0.4 on average).
# Visibility off: on the partial benchmark's 16 scans it changed which fits won without a gain (mean where the verdict
# passes 5.0 -> 5.1 at two views; docs/partial.md); the tracker's warm frames keep it.
FROM_SCRATCH = WarmFitParams(iterations=(8, 6, 5, 3, 2, 2, 2), max_distance_start=0.3, max_distance_end=0.008, workers=1,
                             visibility=False)


@dataclasses.dataclass(frozen=True, repr=False)
class PartialStart(CompactRepr):
    """A rigid pose of the template (template → scan) and its scan fitness after ICP."""

    rotation: np.ndarray
    translation: np.ndarray
    scan_fitness: float
    rmse: float


@dataclasses.dataclass(repr=False)
class PartialFit(CompactRepr):
    """The template deformed onto a partial scan (:func:`fit_partial`).

    ``vertices`` (n, 3) the complete deformed template; ``observed`` (n,) bool, vertices with a scan point
    within ``explained_distance`` that faces their way; ``template_to_point`` (n,) nearest scan point of each vertex (meaningful
    where observed); ``residuals`` (n,) its distance; ``start`` the chosen rigid start; ``candidates`` every
    finalist's figures; ``figures`` the chosen fit's (with ``scan_fitness``, ``partial_margin``,
    ``observed_fraction``); ``timings``; ``finalists`` every finalist's deformed template (as ``candidates``).
    """

    vertices: np.ndarray
    observed: np.ndarray
    template_to_point: np.ndarray
    residuals: np.ndarray
    state: WarmState
    start: PartialStart
    candidates: list
    figures: dict
    timings: dict
    finalists: list = dataclasses.field(default_factory=list)


def vector_area_ratio(vertices: np.ndarray, faces: np.ndarray) -> float:
    r""":math:`\lVert\sum_f a_f n_f\rVert / \sum_f a_f`: the mesh's vector area over its area.

    0 for a closed surface (its area-weighted normals cancel), up to 1 for a flat patch seen from one side.
    """
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    doubled = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    total = np.linalg.norm(doubled, axis=1).sum()
    return float(np.linalg.norm(doubled.sum(axis=0)) / total) if total > 0 else 0.0


def _observed(basis: TemplateBasis, frame, vertices: np.ndarray, distance: float, min_cos: float = 0.5) -> np.ndarray:
    """Vertices with a scan point within ``distance`` that faces the same way: the back of a thin limb lies
    near the points on its front, but turned away from them."""
    d, j = scipy.spatial.cKDTree(frame.sample_points).query(vertices, distance_upper_bound=distance)
    near = np.isfinite(d)
    facing = np.zeros(len(vertices), dtype=bool)
    facing[near] = np.einsum("ij,ij->i", basis.normals(vertices)[near], frame.sample_normals[j[near]]) > min_cos
    return near & facing


def partial_starts(basis: TemplateBasis, points: np.ndarray, *, rotations: int = 64, finalists: int = 4,
                   sample: int = 1500, seed: int = 0, workers: int = 2, facing=None) -> list[PartialStart]:
    """Rigid starts of the template on a partial scan, best scan fitness first, poses at least 30° apart
    (see the module docstring). ``points``: the scan (downsampled or not; ``sample`` of them are used). ``facing``:
    (the template's forward direction, the direction from the scan towards its camera): where every finalist turns the
    template's front the same way to the camera, the best start turning it the other way is added after them.
    The rotations' ICPs are independent and run on ``workers`` threads (the k-d queries release the GIL);
    the result does not depend on it."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, dtype=np.float64)
    sub = pts[rng.choice(len(pts), size=min(sample, len(pts)), replace=False)]
    normals = basis.normals(basis.vertices)
    centre_scan, centre_template = sub.mean(axis=0), basis.vertices.mean(axis=0)
    wide, narrow = 0.1 * basis.sqrt_area, 0.03 * basis.sqrt_area
    tree = scipy.spatial.cKDTree(basis.vertices)

    def start(rotation: np.ndarray) -> PartialStart:
        # ICP runs scan -> template (the complete direction); poses are kept template -> scan.
        inverse = np.eye(4)
        inverse[:3, :3] = rotation.T
        inverse[:3, 3] = centre_template - rotation.T @ centre_scan
        pose, _, _ = point_to_plane_icp(sub, basis.vertices, normals, inverse, wide, max_iterations=15, tree=tree)
        pose, fitness, rmse = point_to_plane_icp(sub, basis.vertices, normals, pose, narrow, max_iterations=15, tree=tree)
        forward = np.linalg.inv(pose)
        return PartialStart(forward[:3, :3], forward[:3, 3], fitness, rmse)

    poses = Rotation.random(rotations, random_state=seed).as_matrix()
    with concurrent.futures.ThreadPoolExecutor(max(1, int(workers))) as pool:
        scored = list(pool.map(start, poses))
    scored.sort(key=lambda s: (-s.scan_fitness, s.rmse))
    chosen: list[PartialStart] = []
    for start in scored:
        if all(rotation_angle_deg(start.rotation.T @ c.rotation) > 30.0 for c in chosen):
            chosen.append(start)
        if len(chosen) == finalists:
            break
    if facing is not None and chosen:
        # A body seen from one side reads almost as well turned round, and turned readings can take every finalist's place
        # (docs/partial.md, session 26): the best start facing the other way joins them.
        forward, view = (np.asarray(a, dtype=np.float64) for a in facing)

        def side(s: PartialStart) -> float:
            return float(np.sign((s.rotation @ forward) @ view))

        if all(side(c) == side(chosen[0]) for c in chosen):
            other = next((s for s in scored if side(s) == -side(chosen[0])), None)
            if other is not None:
                chosen.append(other)
    return chosen


def fit_partial(basis: TemplateBasis, points: np.ndarray, normals: np.ndarray | None = None,
                camera_locations: np.ndarray | None = None, *, rotations: int = 64, finalists: int = 3,
                params: WarmFitParams = FROM_SCRATCH, seed: int = 0, workers: int = 2, rig: BodyRig | None = None,
                camera_view: bool = True) -> PartialFit:
    """Register the complete template (``basis``) onto a partial scan ``points`` (n, 3), from no pose.

    ``normals`` (n, 3), oriented towards the sensor, are estimated (Open3D) when not given and turned
    towards the nearest of ``camera_locations`` (c, 3) when known. See the module docstring. The rigid starts
    and the finalists' fits are independent and run on ``workers`` threads; the result does not depend on it.
    ``camera_view``: the points are what cameras saw (at ``camera_locations``, or one stood in along the normals), so
    the finalists are judged by the silhouette and read both ways round to the camera; False for a part that no camera
    saw as such (a mesh cut by a plane: its cut is not a silhouette).
    """
    timings = {}
    t = time.perf_counter()
    frame = prepare_frame(basis, points, normals, params, camera_locations=camera_locations)
    timings["prepare"] = time.perf_counter() - t
    outside, facing = None, None
    if camera_view:
        cameras = (np.asarray(camera_locations, dtype=np.float64).reshape(-1, 3) if camera_locations is not None
                   else viewpoint_from_normals(frame.sample_points, frame.sample_normals)[None])
        outside = silhouette(frame.points, cameras)
        if rig is not None:
            facing = (rig.forward(), cameras.mean(axis=0) - frame.sample_points.mean(axis=0))
    t = time.perf_counter()
    starts = partial_starts(basis, frame.sample_points, rotations=rotations, finalists=finalists, seed=seed,
                            workers=workers, facing=facing)
    timings["rigid_starts"] = time.perf_counter() - t
    t = time.perf_counter()
    # One BLAS thread for the whole block: each fit limits BLAS to one thread on entry and restores the setting on
    # exit, a process-wide switch that fits running side by side would otherwise leave in the wrong state.
    with threadpool_limits(limits=1, user_api="blas"), concurrent.futures.ThreadPoolExecutor(max(1, int(workers))) as pool:
        fits = list(pool.map(lambda st: warm_fit(*_posed_start(basis, frame, st, rig, seed), params), starts))
    timings["deformation"] = time.perf_counter() - t
    # Scored with the rigid start's fitness, also after an articulated start: the posed template's fitness ranked the
    # finalists as well on the benchmark's scans but widened the margin of a wrong basin as much as of the right one (a
    # body turned round, 91->85, then passed "ambiguous pose" unflagged at 24 x100; docs/partial.md, session 25).
    # A limb held out where the cameras saw nothing costs the fit nothing (it pulls the template onto the scan's points
    # only), but contradicts the view: a body turned round keeps its limbs where the subject's are not.
    t = time.perf_counter()
    free = [0.0 if outside is None else free_space_fraction(f.vertices, basis.faces, outside, FREE_SPACE_DISTANCE * basis.sqrt_area, seed=seed)
            for f in fits]
    timings["free_space"] = time.perf_counter() - t
    scores = [f.figures["explained_fraction"] * st.scan_fitness * max(0.0, 1.0 - FREE_SPACE_WEIGHT * v)
              for f, st, v in zip(fits, starts, free)]
    best = int(np.argmax(scores))
    chosen, start = fits[best], starts[best]
    # The closest rival that ended in another basin (deformed templates apart): its score's shortfall.
    margin = min((1.0 - score / max(scores[best], 1e-12) for f, score in zip(fits, scores)
                  if np.median(np.linalg.norm(f.vertices - chosen.vertices, axis=1)) > SAME_BASIN * basis.sqrt_area), default=1.0)
    observed = _observed(basis, frame, chosen.vertices, params.explained_distance * basis.sqrt_area)
    figures = {**chosen.figures, "scan_fitness": start.scan_fitness, "free_space_fraction": free[best], "partial_score": float(scores[best]),
               "partial_margin": float(margin), "observed_fraction": float(observed.mean())}
    candidates = [{"scan_fitness": st.scan_fitness, "explained_fraction": f.figures["explained_fraction"], "free_space_fraction": v,
                   "score": score, "angle_to_chosen_deg": rotation_angle_deg(st.rotation.T @ start.rotation)}
                  for st, f, v, score in zip(starts, fits, free, scores)]
    logger.info("partial fit: explains %.0f %% of the scan (closest other basin's score %.1f %% lower), %.0f %% of the template observed",
                100 * chosen.figures["explained_fraction"], 100 * margin, 100 * observed.mean())
    return PartialFit(chosen.vertices, observed, chosen.template_to_point, chosen.residuals, chosen.state, start,
                      candidates, figures, timings, [f.vertices for f in fits])


def _posed_start(basis: TemplateBasis, frame, start: PartialStart, rig: BodyRig | None, seed: int):
    """The spectral fit's ``(basis, frame, start)`` from a rigid start: the rigid pose, or with ``rig`` the template's
    limbs first turned onto the scan
    (:func:`ds_registration.scan.articulated.articulated_fit`) and the basis re-based on that pose — its deformations
    are then displacements from the posed template, whose damping keeps the pose (from the rest template, the damping
    of the high frequencies bent the turned limbs back and stretched their joints: on 88→95 the fits' descriptor cost
    0.14 → 0.27). Rest lengths (the stretch) stay the template's."""
    if rig is None:
        return basis, frame, WarmState(start.rotation, start.translation, np.zeros((8, 3)))
    posed = articulated_fit(rig, basis.vertices, basis.faces, frame.sample_points, frame.sample_normals, start.rotation,
                            start.translation, sqrt_area=basis.sqrt_area, seed=seed)
    root = posed.transforms[0]
    local = (posed.vertices - root[:3, 3]) @ root[:3, :3]
    state = WarmState(root[:3, :3].copy(), root[:3, 3].copy(), np.zeros((8, 3)))
    return dataclasses.replace(basis, vertices=local), frame, state


def deformed_feature_cost(template: PreparedShape, deformed: np.ndarray, model, config: Config) -> float:
    """The descriptors' disagreement between ``template`` and its deformation ``deformed`` (one position per input vertex
    of the template), vertex by vertex, over chance (see the module docstring); ``nan`` when the deformed surface cannot
    be prepared (a degenerate fit). The deformed template is prepared without the cache and with only the eigenpairs
    the features use."""
    k = config.features.num_eigenpairs
    try:
        moved = preprocess((np.asarray(deformed, dtype=np.float64), template.input_faces),
                           dataclasses.replace(config.preprocess, num_eigenpairs=k), cache=False)
    except ValueError as error:  # ShapeError included
        logger.warning("the deformed template could not be prepared for its descriptors: %s", error)
        return float("nan")
    return input_feature_cost(template, moved, np.arange(len(template.input_vertices)), model, config)


def input_feature_cost(template: PreparedShape, other: PreparedShape, template_to_other: np.ndarray, model,
                       config: Config) -> float:
    """The descriptors' disagreement over chance (:func:`~ds_registration.matching.quality.map_feature_cost`) of the
    map ``template_to_other`` from the template's input vertices to ``other``'s, area-weighted on the template — input
    vertex to input vertex, whatever either cleaning kept."""
    of_template = follow_nearest_kept(template.input_vertices, template.report.vertex_map)
    of_other = follow_nearest_kept(other.input_vertices, other.report.vertex_map)
    return map_feature_cost(shape_features(template, config, model)[of_template],
                            shape_features(other, config, model)[of_other[np.asarray(template_to_other)]],
                            np.arange(len(of_template)), template.mass[of_template])
