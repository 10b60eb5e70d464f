r"""The verdict on a registration: is the map right, or which way is it wrong?

A dense map between two shapes can be wrong in ways that its fit does not show — the refinement can
deform the source onto any assignment, so residuals and fitness stay small. The verdict therefore looks
at the map itself:

* **orientation** (:func:`map_chirality`): a left-right flip is an intrinsic isometry of a bilateral body,
  so descriptors can prefer it, but it reverses orientation — every small triangle is mapped inside out.
  Measured on FAUST_r (ground-truth maps): +0.88…0.92 for the true map, −0.66…−0.71 for the true map
  composed with the left-right symmetry, about +0.1 when half the body is flipped;
* **tearing** (:func:`stretched_edge_fraction`): a limb matched to the wrong limb or a body matched the
  wrong way round has to tear the deformed source; the fraction of edges whose length changes by more
  than 2× jumps (scans, walk recording: about 1 % when right, 3–12 % when wrong);
* **a slid or torn region** (:func:`largest_stretched_region`): where one part of the source slides along the target
  (a tail along a longer tail) the stretch gathers in one connected patch; the largest patch of edges stretched or shrunk
  more than 1.5× measured ≤ 6.5 % of the area on right maps of people and ≤ 5.9 % on right maps of animals, 13 % on an
  animal scan that every other check passed (docs/global_matching.md, "Session 19");
* **a seam** (:func:`torn_seam_length`): a map can jump where the smooth deformation cannot tear — around the waist of
  an upper body matched turned round, at the root of a limb on another limb; right maps measured 0 (above a jump of
  0.15 × √area), a turned upper body that every other check passed 0.21 (docs/global_matching.md, "Session 21"); with
  the animal set also at a shorter jump (``short_seam_length``, :data:`SHORT_SEAM_JUMP`): a leg on its twin, turned so
  that orientation holds, jumps by the girdle's width around its root (docs/global_matching.md, "Session 30");
* **consistency** (:func:`cycle_error`): source → target → source should come back near where it started;
* **descriptor agreement** (``feature_cost``, ``feature_cost_ratio``: the map's over the expected one of the best
  initial transport plan of the global stage): a cost above 0.6 of chance means the descriptors cannot decide;
  with the human set (``auto``'s choice or the shipped file named) a ratio above 1.65 means the refinement left what they support (right maps
  of people measured ≤ 1.61 in 224, turned upper bodies 1.61–1.78; docs/global_matching.md, "Session 14");
* **global ambiguity**: how close the runner-up start of the global stage came (reported, see
  :mod:`ds_registration.matching.global_stage`), and how close the best start that ended in *another basin*
  came (``basin_margin``: its map agrees with the winner's on less than 80 % of the area) — reported;
  ``quality.min_basin_margin`` can make it a reason (off: at lower resolutions right maps of people come within
  5–15 % of another basin, docs/global_matching.md, "Session 14");
* **twin limbs** (``limb_swap_margin``, with the limb swaps of :mod:`ds_registration.matching.limb_swap`): how much
  worse the cheapest map that assigns a pair of twin limbs the other way agrees with the descriptors; below
  ``quality.min_limb_swap_margin`` (−1 %: such a map, refused for turning more of the surface inside out, agrees better)
  the legs may be on each other's side (random SMAL_r pairs: 2 of 7 such maps wrong and otherwise unflagged, 3 right;
  docs/global_matching.md, "Session 28").

Each figure has a threshold in ``config.quality``; :class:`RegistrationQuality` lists every one that
fails, in words, so a caller (the CLI, the pipeline nodes, the tracker) can refuse or redo the result.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial

from ds_registration.config import Config
from ds_registration.display import CompactRepr
from ds_registration.geometry.shape import Shape

__all__ = ["RegistrationQuality", "map_chirality", "stretched_edge_fraction", "largest_stretched_region", "torn_seam_length",
           "cycle_error", "assess_map"]


@dataclasses.dataclass(repr=False)
class RegistrationQuality(CompactRepr):
    """``ok`` when no check failed; ``reasons`` says which failed and how; ``figures`` holds every measure."""

    ok: bool
    reasons: list
    figures: dict

    def __bool__(self) -> bool:
        return self.ok

    def __repr__(self) -> str:
        if self.ok:
            return "RegistrationQuality(ok)"
        return f"RegistrationQuality(NOT ok: {'; '.join(self.reasons)})"

    def as_dict(self) -> dict:
        return {"ok": self.ok, "reasons": list(self.reasons), **self.figures}


def map_chirality(source_points: np.ndarray, source_normals: np.ndarray, mapped_points: np.ndarray,
                  mapped_normals: np.ndarray, weights: np.ndarray, neighbours: int = 8) -> float:
    r"""Whether a map keeps or reverses orientation, from the map alone (free of pose and deformation).

    For each source point :math:`x` with neighbours :math:`x_j`, the linear map :math:`A` that best carries
    the offsets :math:`x_j - x` to the offsets of their images :math:`m(x_j) - m(x)` (least squares) is
    applied to a tangent frame :math:`(t_1, t_2)` with :math:`t_1 \times t_2 = n_x`; the point votes

    .. math:: s(x) = \operatorname{sign}\,\langle A t_1 \times A t_2,\; n_{m(x)}\rangle .

    Returns the ``weights``-weighted mean vote in [-1, 1]: near +1 for an orientation-preserving map,
    near −1 for a mirrored one (a reflection maps every small triangle inside out), in between for a map
    flipped on part of the surface. Normals must be consistently oriented on both shapes.

    References: orientation-aware correspondence in BCICP (Ren et al., "Continuous and
    orientation-preserving correspondences via functional maps", SIGGRAPH Asia 2018) and DUO-FMNet
    (Donati et al., CVPR 2022).
    """
    n = source_points.shape[0]
    k = min(neighbours + 1, n)
    _, idx = scipy.spatial.cKDTree(source_points).query(source_points, k=k)
    d = source_points[idx[:, 1:]] - source_points[:, None, :]
    e = mapped_points[idx[:, 1:]] - mapped_points[:, None, :]
    dtd = np.einsum("nki,nkj->nij", d, d)
    dte = np.einsum("nki,nkj->nij", d, e)
    ridge = 1e-12 + 1e-6 * np.trace(dtd, axis1=1, axis2=2)[:, None, None]
    a = np.linalg.solve(dtd + ridge * np.eye(3), dte)
    nx = source_normals / np.linalg.norm(source_normals, axis=1, keepdims=True).clip(1e-12)
    helper = np.where(np.abs(nx[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(nx, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True).clip(1e-12)
    t2 = np.cross(nx, t1)
    image = np.cross(np.einsum("ni,nij->nj", t1, a), np.einsum("ni,nij->nj", t2, a))
    vote = np.sign(np.einsum("ni,ni->n", image, mapped_normals))
    return float((weights * vote).sum() / weights.sum())


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """(e, 2) unique undirected edges of a triangle mesh, sorted (smaller vertex first, rows in lexicographic order)."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    pairs = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    # One int64 key per edge: a 1-D unique is 6x faster than np.unique(axis=0) on rows (20 -> 3.5 ms at 10k faces).
    n = int(f.max()) + 1 if f.size else 1
    keys = np.unique(pairs[:, 0] * n + pairs[:, 1])
    return np.stack([keys // n, keys % n], axis=1)


def largest_stretched_region(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray, factor: float = 1.5) -> float:
    r"""Area fraction of the largest connected patch of edges whose length the deformation changes by more than
    ``factor`` (either way), the deformed surface first scaled to the rest surface's area.

    With :math:`\ell_e`, :math:`\ell'_e` an edge's rest and deformed lengths and :math:`s^2` the ratio of the
    deformed to the rest area, an edge is stretched when :math:`|\log(\ell'_e / (s\,\ell_e))| > \log` ``factor``;
    the stretched edges form a graph on the vertices, and the figure is the rest area (lumped vertex areas) of its
    largest component over the total. Shapes of different sizes are compared by their shape alone; the stretch that
    :func:`stretched_edge_fraction` counts anywhere on the surface counts here only where it gathers."""
    rest_shape, deformed_area = Shape(rest, faces), Shape(deformed, faces).area
    if rest_shape.area <= 0 or deformed_area <= 0:
        return 0.0
    edges, ratio = _edge_log_ratios(rest_shape.vertices, np.asarray(deformed, dtype=np.float64), rest_shape.faces)
    # log(l' / (s l)) with s the size ratio: the stretch relative to the shape's own scale.
    stretched = edges[np.abs(ratio - 0.5 * np.log(deformed_area / rest_shape.area)) > np.log(factor)]
    if not len(stretched):
        return 0.0
    n = rest_shape.n_vertices
    graph = scipy.sparse.coo_matrix((np.ones(len(stretched)), (stretched[:, 0], stretched[:, 1])), shape=(n, n))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    touched = np.unique(stretched)
    return float(np.bincount(label[touched], rest_shape.vertex_areas[touched]).max() / rest_shape.area)


def _edge_log_ratios(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's edges of nonzero rest length and the log of each one's deformed over rest length."""
    edges = mesh_edges(faces)
    before = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1)
    after = np.linalg.norm(deformed[edges[:, 0]] - deformed[edges[:, 1]], axis=1)
    ok = before > 0
    return edges[ok], np.log(np.maximum(after[ok], 1e-300) / before[ok])


def stretched_edge_fraction(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray, factor: float = 2.0) -> float:
    """Fraction of edges whose length the deformation changes by more than ``factor`` (either way).

    Articulated motion keeps a body nearly isometric (about 1 % of edges change that much, at joints); a
    limb matched to the wrong part of the target has to tear the surface and shows as a jump (measured on
    the walk recording: 1 % for good frames, 7–12 % for frames with a leg on the wrong leg), while the
    residuals stay small because the torn source still lies on the target."""
    return float(np.mean(stretched_edges(rest, deformed, faces, factor)[1]))


def stretched_edges(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray, factor: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's edges of nonzero rest length (e, 2) and whether the deformation changes each one's length by more
    than ``factor`` (either way), (e,) bool: what :func:`stretched_edge_fraction` averages."""
    edges, ratio = _edge_log_ratios(rest, deformed, faces)
    return edges, np.abs(ratio) > np.log(factor)


#: A map "jumps" across a source edge whose image is this much longer than the edge (over sqrt(area)): the largest jump
#: measured on 139 right maps of people was 0.149 (FAUST_r 80→99, at the neck); a turned upper body's seam jumps 0.15–0.2.
SEAM_JUMP = 0.15
#: Torn edges shorter in all than this many mean edge lengths are no seam: the steps of a nearest-vertex map on a coarse
#: mesh (a right map of the CC0 body at 1500 vertices, untrained features: 4.4 edges; the turned upper body: 21).
SEAM_MIN_EDGES = 5
#: With the animal set, a map also "jumps" across an edge whose image is this much longer: a leg put on its twin (turned
#: about its axis, so orientation and distances hold) jumps by the girdle's width around the leg's root, less than
#: :data:`SEAM_JUMP` (SMAL_r: 0.21-0.56 x sqrt(area) of such seams at this jump; right maps <= 0.23; docs/global_matching.md,
#: "Session 30"). People's right maps jump this far at the hands and the neck (FAUST_r: up to 0.34), so not with them.
SHORT_SEAM_JUMP = 0.10


def torn_seam_length(source_vertices: np.ndarray, source_faces: np.ndarray, target_vertices: np.ndarray,
                     target_faces: np.ndarray, map_xy: np.ndarray, jump: float = SEAM_JUMP,
                     min_edges: float = SEAM_MIN_EDGES) -> float:
    r"""Length of the seams along which a map jumps: the total rest length, over :math:`\sqrt{\mathrm{area}}` of the
    source, of the source edges whose images lie more than ``jump`` × :math:`\sqrt{\mathrm{area}}` of the target
    further apart than the edge is long.

    With :math:`\ell_{ij}` an edge's length and :math:`\ell'_{ij} = \lVert y_{\pi(i)} - y_{\pi(j)}\rVert` that of its
    image, both over their shape's :math:`\sqrt{\mathrm{area}}`, the figure is :math:`\sum \ell_{ij}` over the edges with
    :math:`\ell'_{ij} - \ell_{ij} >` ``jump``, or 0 when that is less than ``min_edges`` mean edge lengths. The map is a nearest-neighbour assignment after a smooth deformation, so it
    can jump where the deformed source cannot tear (:func:`stretched_edge_fraction` sees the deformation, not the
    map): a half of a body matched turned round jumps from front to back around the waist, a limb on another limb
    at its root. Measured (docs/global_matching.md, "Session 21"): 0 on 138 of 139 right maps of people (six meshings)
    and on 8 right maps of animals, 0.33 on the other (a hand mismatched at the seam); 0.21 on the full-resolution SCAPE
    pair 69→56 with its upper body turned round (19.7 ×100, every other check passed), 0.23–0.26 on two animal maps
    with legs on the wrong legs."""
    return seam_lengths(source_vertices, source_faces, target_vertices, target_faces, map_xy, (jump,), min_edges)[0]


def seam_lengths(source_vertices: np.ndarray, source_faces: np.ndarray, target_vertices: np.ndarray,
                 target_faces: np.ndarray, map_xy: np.ndarray, jumps, min_edges: float = SEAM_MIN_EDGES) -> tuple[float, ...]:
    """:func:`torn_seam_length` at each of ``jumps``, the edges and their images measured once."""
    v = np.asarray(source_vertices, dtype=np.float64)
    w = np.asarray(target_vertices, dtype=np.float64)
    source_scale, target_scale = np.sqrt(Shape(v, source_faces).area), np.sqrt(Shape(w, target_faces).area)
    if source_scale <= 0 or target_scale <= 0:
        return tuple(0.0 for _ in jumps)
    edges = mesh_edges(source_faces)
    rest = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1) / source_scale
    image = np.linalg.norm(w[map_xy[edges[:, 0]]] - w[map_xy[edges[:, 1]]], axis=1) / target_scale
    seams = [float(rest[image - rest > jump].sum()) for jump in jumps]
    return tuple(seam if seam >= min_edges * rest.mean() else 0.0 for seam in seams)


def cycle_error(source_vertices: np.ndarray, map_xy: np.ndarray, map_yx: np.ndarray, scale: float) -> float:
    """Mean distance between a source vertex and where source → target → source brings it, over ``scale``
    (e.g. sqrt of the source area): near 0 for a consistent pair of maps, large where they slide or fold."""
    back = map_yx[map_xy]
    return float(np.mean(np.linalg.norm(source_vertices[back] - source_vertices, axis=1)) / scale)


def map_feature_cost(features_x: np.ndarray, features_y: np.ndarray, map_xy: np.ndarray, weights: np.ndarray,
                     sample: int = 2000, seed: int = 0) -> float:
    r"""How well a map agrees with the descriptors: :math:`\sum_i w_i \lVert f_x(i) - f_y(\pi(i))\rVert^2` over the
    mean squared distance between random descriptor pairs (so 1 means "no better than chance")."""
    rng = np.random.default_rng(seed)
    i = rng.integers(0, features_x.shape[0], sample)
    j = rng.integers(0, features_y.shape[0], sample)
    chance = float(np.mean(np.sum((features_x[i] - features_y[j]) ** 2, axis=1)))
    matched = np.sum((features_x - features_y[map_xy]) ** 2, axis=1)
    return float((weights * matched).sum() / weights.sum() / max(chance, 1e-30))


def assess_map(source_vertices: np.ndarray, source_faces: np.ndarray, source_weights: np.ndarray,
               target_vertices: np.ndarray, target_faces: np.ndarray, map_xy: np.ndarray, map_yx: np.ndarray,
               deformed_source: np.ndarray, config: Config, global_choice=None, features=None, start=None) -> RegistrationQuality:
    """The verdict on a dense map X → Y (and back) with the source deformed onto the target.

    All positions in one frame and unit (the normalised shapes). ``features`` = (F_x, F_y) adds the map's
    feature agreement (:func:`map_feature_cost`); ``global_choice`` and ``start`` (from
    :mod:`~ds_registration.matching.global_stage`) add the global stage's figures.
    """
    from ds_registration.geometry.shape import vertex_normals

    normals_x = vertex_normals(source_vertices, source_faces)
    normals_y = vertex_normals(target_vertices, target_faces)
    scale = float(np.sqrt(source_weights.sum())) if source_weights.sum() > 0 else 1.0
    seam, short_seam = seam_lengths(source_vertices, source_faces, target_vertices, target_faces, map_xy,
                                    (SEAM_JUMP, SHORT_SEAM_JUMP))
    figures = {
        "chirality": map_chirality(source_vertices, normals_x, target_vertices[map_xy], normals_y[map_xy], source_weights),
        "stretched_edge_fraction": stretched_edge_fraction(source_vertices, deformed_source, source_faces),
        "largest_stretched_region": largest_stretched_region(source_vertices, deformed_source, source_faces),
        "cycle_error": cycle_error(source_vertices, map_xy, map_yx, scale),
        "torn_seam_length": seam,
        "short_seam_length": short_seam,
    }
    if features is not None:
        figures["feature_cost"] = map_feature_cost(features[0], features[1], map_xy, source_weights)
    if global_choice is not None:
        best_plan = min((c.initial_feature_cost for c in global_choice.candidates if np.isfinite(c.initial_feature_cost)),
                        default=float("nan"))
        if "feature_cost" in figures and best_plan > 0:
            figures["feature_cost_ratio"] = figures["feature_cost"] / best_plan
        start = start or global_choice.start
        figures["global_start"] = start.name
        figures["global_candidates"] = [c.summary() for c in global_choice.candidates]
    return assess_figures(figures, config)


def feature_cost_ratio_exceeded(figures: dict, limit: float) -> bool:
    """Whether the map's feature-cost ratio is above ``limit`` with the human set (e.g. ``quality.max_feature_cost_ratio``)."""
    ratio = figures.get("feature_cost_ratio")
    # Measured with the human set only: the animal set's right maps reach 2.4 (the descriptors differ more across species).
    return ratio is not None and figures.get("weights") == "human" and ratio > limit


def assess_figures(figures: dict, config: Config) -> RegistrationQuality:
    """The verdict from the figures of :func:`assess_map` (plus ``runoff_margin`` and ``pose_margin`` when several starts were
    run to the end): every check of ``config.quality`` that fails becomes a reason in words."""
    qc = config.quality
    reasons = []
    chirality = figures["chirality"]
    if chirality < qc.min_chirality:
        flipped = 100.0 * (1.0 - chirality) / 2.0
        reasons.append(f"the map reverses orientation on about {flipped:.0f} % of the surface (chirality {chirality:+.2f} "
                       f"< {qc.min_chirality:+.2f}): a mirrored body, or mirrored limbs on the wrong side")
    if figures["stretched_edge_fraction"] > qc.max_stretched_edges:
        reasons.append(f"the deformed source is torn: {100 * figures['stretched_edge_fraction']:.1f} % of its edges stretched "
                       f"or shrunk more than 2x (limit {100 * qc.max_stretched_edges:.1f} %): parts matched to the wrong parts")
    region = figures.get("largest_stretched_region")
    animals = figures.get("weights") == "animals"
    region_limit = qc.max_animal_stretched_region if animals else qc.max_stretched_region
    if region is not None and region > region_limit:
        reasons.append(f"one region of {100 * region:.0f} % of the surface is stretched or shrunk more than 1.5x "
                       f"(limit {100 * region_limit:.0f} %{' with the animal set' if animals else ''}): a part slid along the target or was matched onto "
                       "another part")
    seam = figures.get("torn_seam_length")
    if seam is not None and seam > qc.max_torn_seam:
        reasons.append(f"the map jumps along a seam: source edges {seam:.2f} x sqrt(area) long in all land more than "
                       f"{SEAM_JUMP} x sqrt(area) apart on the target (limit {qc.max_torn_seam}): a part matched turned round, "
                       "or onto another part")
    short = figures.get("short_seam_length")
    if short is not None and animals and short > qc.max_short_seam:
        reasons.append(f"a limb may sit on its twin: the map jumps more than {SHORT_SEAM_JUMP} x sqrt(area) across source "
                       f"edges {short:.2f} x sqrt(area) long in all (limit {qc.max_short_seam} with the animal set), as "
                       "around the root of a leg attached on the other side")
    if figures["cycle_error"] > qc.max_cycle_error:
        reasons.append(f"the two directions of the map disagree (cycle error {figures['cycle_error']:.3f} > {qc.max_cycle_error}): "
                       "parts slide or fold")
    feature_cost = figures.get("feature_cost")
    if feature_cost is not None and feature_cost > qc.max_feature_cost:
        reasons.append(f"the descriptors barely tell the parts apart (the map's feature cost is {feature_cost:.2f} of chance, "
                       f"limit {qc.max_feature_cost}): the global pose is a guess among near-symmetric readings of the shape")
    if feature_cost_ratio_exceeded(figures, qc.max_feature_cost_ratio):
        ratio = figures["feature_cost_ratio"]
        reasons.append(f"the map agrees with the descriptors {ratio:.2f}x worse than the global stage's best initial plan "
                       f"(limit {qc.max_feature_cost_ratio} with the human set): the refinement ended in a basin the "
                       "descriptors do not support, such as a part turned round")
    margin = figures.get("runoff_margin")
    if margin is not None and figures.get("upright_rescue") and margin < qc.min_rescue_margin:
        reasons.append(f"orientation rescued: every start ended mirrored (descriptors that confuse left and right), and the "
                       f"upright map agrees only {100 * margin:.1f} % better with them than the mirrored "
                       f"{figures.get('runoff_runner_up')!r} (need {100 * qc.min_rescue_margin:.1f} %)")
    elif figures.get("pose_margin") is not None and figures["pose_margin"] < qc.min_global_margin:
        reasons.append(f"ambiguous global pose: the start {figures.get('pose_runner_up')!r} ends almost as close to the "
                       f"features ({100 * figures['pose_margin']:.1f} % worse, need {100 * qc.min_global_margin:.1f} %)")
    swap = figures.get("limb_swap_margin")
    if swap is not None and swap < qc.min_limb_swap_margin:
        reasons.append(f"two readings of twin limbs: the map with a pair of them exchanged agrees {-100 * swap:.1f} % better with "
                       f"the descriptors (allowed {-100 * qc.min_limb_swap_margin:.0f} %) but turns more of the surface inside "
                       "out: legs may be on each other's side")
    basin = figures.get("basin_margin")
    if basin is not None and basin < qc.min_basin_margin:
        rival = figures.get("basin_runner_up")
        agreement = figures.get("runoff_agreement", {}).get(rival)
        where = f" (its map sends {100 * (1 - agreement):.0f} % of the surface elsewhere)" if agreement is not None else ""
        reasons.append(f"two readings of the pose: the start {rival!r} ends in another basin{where} and agrees with the "
                       f"descriptors only {100 * basin:.1f} % worse (need {100 * qc.min_basin_margin:.0f} %): a part may be "
                       "matched turned round")
    return RegistrationQuality(ok=not reasons, reasons=reasons, figures=figures)
