"""Non-rigid registration with Deep Shells, shaped like ``open3d.pipelines.registration.registration_icp``.

    import open3d as o3d, ds_registration as dsr
    result = dsr.registration_deep_shells(source_mesh, target_mesh)
    result.correspondence_set      # (n_source, 2) int64 [source vertex, target vertex]
    result.deformed_source_mesh()  # the source deformed onto the target, in the target's units

This module strings the stages together; each lives in its own module: :mod:`.inputs` (prepared
shapes, features), :mod:`.global_stage` (pose and initial correspondence), :mod:`.warm` (tracking's
warm start), :mod:`.shells` (OT shells and the hard refinement), :mod:`.result` (the result in the
caller's vertices), :mod:`.remeshed_inputs` (irregular inputs through a remeshed stand-in).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ds_registration.config import Config, load_config
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.geometry.rigid import check_rigid_transform, weighted_kabsch
from ds_registration.geometry.shape import mesh_arrays
from ds_registration.matching.adaptation import adapt_features
from ds_registration.matching.features import SpectralConvFeatures, spectral_lowpass
from ds_registration.matching.global_stage import Start, choose_start, initial_cost, posed_shape
from ds_registration.matching.inputs import eigenpairs_needed, prepared_input, resampled_shape, shape_features, spectral_shape
from ds_registration.matching.remeshed_inputs import carry_back, regularise_input
from ds_registration.geometry.shape import vertex_normals
from ds_registration.matching.quality import (assess_figures, assess_map, feature_cost_ratio_exceeded, map_chirality,
                                              map_feature_cost, torn_seam_length)
from ds_registration.matching.domains import choose_weights, spectral_signature
from ds_registration.matching.limb_swap import swapped_limb_maps
from ds_registration.matching.reanchor import landmark_signatures, reanchored_map
from ds_registration.matching.result import DeepShellsResult, assemble_result
from ds_registration.matching.fusion import AGREEMENT_TOLERANCE, fuse_halves, map_agreement, turned_half_maps
from ds_registration.matching.shells import (SpectralShape, hard_maps_from_ot, ot_shells, refine_hard, refinement_schedule,
                                             shape_neighbours)
from ds_registration.matching.sinkhorn import flush_denormals, sinkhorn
from ds_registration.matching.warm import prior_plan, warm_start_plan
from ds_registration.matching.weights import (DEFAULT_WEIGHTS, SECOND_FEATURE_SETS, SHIPPED, is_auto, load_weights, resolve_weights,
                                              shipped_set_of)

logger = logging.getLogger(__name__)

__all__ = ["DeepShellsResult", "registration_deep_shells", "feature_model"]

# The run-off's finalists are compared at k = runoff_k, where right maps keep orientation on 0.77-0.93 of the
# surface (rotated SCAPE) and mirrored ones reverse it; the verdict's stricter limit applies to the final map.
UPRIGHT_CHIRALITY = 0.5
# The turned-half repair's candidates refined on to k_max: how they rank at the run-off's k is not how they end.
TURNED_HALF_LEADERS = 6
# Completed repairs within this fraction of the cheapest tie by the features; the most orientation-preserving of them is
# taken (graded SCAPE 69->56: right 0.1515 at chirality 1.000 against wrong 0.1512 at 0.991).
TURNED_HALF_TIE = 0.01
# A completed repair may not turn more of the surface inside out than the map it replaces by more than this (rotated
# SCAPE 69->56: the right map at 0.999, wrong completions 3-10 % cheaper at 0.892 and 0.983).
TURNED_HALF_CHIRALITY_DROP = 0.02
# A limb-swapped map replaces the (re-anchored) winner only if it keeps orientation on as much of the surface, to this
# much (random SMAL_r pairs: the swaps that put twin legs right raised the chirality on five of six pairs, +0.05 to
# +0.18; those the features preferred wrongly lowered it on four of six, -0.03 to -0.09; docs/global_matching.md,
# session 28).
LIMB_SWAP_CHIRALITY_DROP = 0.02
# A map that jumps along a seam (quality.max_torn_seam) may be replaced by a completed repair without one that agrees
# this much worse with the features at most (full-resolution SCAPE 69->56, rotated: the turned upper body 0.132 with a
# seam, the right map 0.147, 11 % more, without; the ground truth itself scores 0.131).
SEAMLESS_ALLOWANCE = 0.15


def _admissible(chirality: float, reference_upright: bool) -> bool:
    """A repair or rival may replace (or rival) a map that keeps orientation only if it keeps orientation too."""
    return chirality >= UPRIGHT_CHIRALITY or not reference_upright


def registration_deep_shells(
    source: Any,
    target: Any,
    max_correspondence_distance: float | None = None,
    config: Any = None,
    weights: Any = DEFAULT_WEIGHTS,
    init: np.ndarray | None = None,
    init_correspondence: np.ndarray | None = None,
) -> DeepShellsResult:
    r"""Register ``source`` onto ``target`` non-rigidly with Deep Shells (Eisenberger et al., NeurIPS 2020).

    Pipeline (METHOD.md §2–5): per-shape preprocessing (cached); features — the learned spectral
    convolution (the shipped weights by default), else the axiomatic features of ``config.features.untrained``;
    the global stage (:func:`~ds_registration.matching.global_stage.choose_start`: candidate poses of the
    source — as given, feature-guided, turned about the target's principal axes — scored on a subsample;
    nothing is assumed about the relative pose); for the best ``config.matching.finalists`` starts of
    different basins, an initial soft correspondence by Sinkhorn on feature (+ coarse geometry) distances,
    the OT smooth-shells levels of ``config.matching.test_schedule``, nearest-neighbour hand-over to full
    resolution and hard-assignment smooth shells up to ``config.refinement.k_max``; the finalist whose map
    agrees best with the features wins. Every result carries a verdict, ``result.quality``
    (:mod:`~ds_registration.matching.quality`). With ``config.remesh.irregular_inputs``, an
    irregularly sampled input is remeshed internally and the result carried back to its vertices.

    Parameters
    ----------
    source, target : open3d.geometry.TriangleMesh, trimesh.Trimesh, (V, F) pair, Shape or PreparedShape
    max_correspondence_distance : float, optional
        Inlier threshold for ``fitness``/``inlier_rmse``, in the target's units; default 2 % of
        :math:`\sqrt{\mathrm{area}(Y)}`.
    config : Config, mapping, YAML path or None
    weights : "auto", "shipped", "animals", path, SpectralConvFeatures or None
        Feature weights (files are read with ``torch.load(..., weights_only=True)``). ``"auto"`` (default): the
        shipped set whose training shapes the two inputs resemble, by their Laplacian spectra
        (:mod:`~ds_registration.matching.domains`: quadrupeds, and shapes just outside the animal domain and far from the
        human one → the animal set; people and anything else → the human set; ``result.quality.figures["weights"]``
        says which); ``"shipped"``: the trained human weights; ``"animals"``: the shipped animal set — two feature files,
        each registered, the map that stretches fewer edges kept (``config.matching.second_feature_set``); ``None`` (or
        ``"none"``): the untrained features.
    init : (4, 4) array, optional
        Rigid pose of the source relative to the target (source units → target units), as Open3D's
        ``init``: the matching sees the source in this pose. Because preprocessing is invariant to rigid
        motions, a source given as a :class:`PreparedShape` is not prepared again for a new pose.
    init_correspondence : (n_source,) int array, optional
        A warm start: a target vertex for every source vertex (input indices), e.g. the previous
        frame's result in tracking. The feature matching and OT stages are skipped; the source is
        placed by the weighted Procrustes fit of these pairs and the hard refinement starts from them.

    Returns
    -------
    DeepShellsResult
    """
    cfg = load_config(config)
    with flush_denormals():
        return _register_regularised(source, target, max_correspondence_distance, cfg, weights, init, init_correspondence)


def _register_regularised(source, target, max_correspondence_distance, cfg: Config, weights, init=None, init_correspondence=None) -> DeepShellsResult:
    t = time.perf_counter()
    warm = init_correspondence is not None
    src, tgt = regularise_input(source, cfg, close_holes=not warm), regularise_input(target, cfg, close_holes=not warm)
    remesh_seconds = time.perf_counter() - t
    if warm and (src[2] is not None or tgt[2] is not None):
        raise ValueError("init_correspondence cannot be combined with remesh.irregular_inputs on irregular inputs")
    t = time.perf_counter()
    px, py = prepared_input(src[0], cfg), prepared_input(tgt[0], cfg)  # once, for each feature file of the set
    preprocess_seconds = time.perf_counter() - t
    named = None if warm or not cfg.matching.second_feature_set else feature_model(weights, cfg, px, py)[1].get("weights")
    if named in SECOND_FEATURE_SETS and not _names_second_file(weights):
        # The two files' registrations are independent: side by side they use two cores better than one after the other
        # (1.26x at two threads on four SMAL_r pairs, `tools/compare_speed.py --smal`; the same maps).
        t = time.perf_counter()
        result, other = _side_by_side([
            lambda: _register(px, py, max_correspondence_distance, cfg, weights, init),
            lambda: _register(px, py, max_correspondence_distance, cfg, SECOND_FEATURE_SETS[named], init)])
        if "weights_domain" in result.quality.figures:  # how "auto" chose the set holds for both files
            other.quality.figures.setdefault("weights_domain", result.quality.figures["weights_domain"])
        result = _least_stretched(result, other, (SHIPPED[named].name, SECOND_FEATURE_SETS[named].name), py,
                                  time.perf_counter() - t)
    else:
        result = _register(px, py, max_correspondence_distance, cfg, weights, init, init_correspondence)
    result.timings["preprocess"] = result.timings.get("preprocess", 0.0) + preprocess_seconds
    if src[2] is None and tgt[2] is None:
        return result
    matched = tgt[0].input_vertices if isinstance(tgt[0], PreparedShape) else mesh_arrays(tgt[0])[0]
    result = carry_back(result, matched, src[1], src[2], tgt[1], tgt[2], max_correspondence_distance)
    result.timings["remesh_irregular"] = remesh_seconds
    return result


def _names_second_file(weights: Any) -> bool:
    """Whether ``weights`` is a set's second feature file given by its path: that file alone was asked for."""
    if not isinstance(weights, (str, os.PathLike)) or is_auto(weights):
        return False
    path = resolve_weights(weights)
    return path is not None and any(path.resolve() == file.resolve() for file in SECOND_FEATURE_SETS.values())


def _least_stretched(first: DeepShellsResult, second: DeepShellsResult, files: tuple[str, str], target: PreparedShape,
                     seconds: float) -> DeepShellsResult:
    r"""Of the maps of a set's two feature files, the one whose deformation stretches fewer edges (over 2x).

    Two feature sets trained on the same shapes fail on different pairs: the animal set's two files, on 76 SMAL_r pairs,
    each put a limb pair or a half of the body elsewhere on about a quarter of them, but rarely on the same ones. Their
    feature costs are not comparable (each measures agreement with its own features), the geometry is: a wrong basin
    stretches the surface where the right one bends it (docs/global_matching.md, "Session 29"). ``figures["feature_sets"]``
    lists both files' fractions and verdicts, ``figures["feature_set"]`` names the file kept,
    ``figures["feature_sets_agreement"]`` is the share of the source's vertices that the two maps send within
    :data:`~ds_registration.matching.fusion.AGREEMENT_TOLERANCE` :math:`\cdot\sqrt{\mathrm{area}}` of each other on the
    ``target`` (reported, not a reason: where the files agree, they can agree on the same wrong legs; docs/global_matching.md,
    "Session 30"); ``timings["feature_sets"]`` is the two registrations' time, side by side."""
    entries = [{"file": name, "stretched_edge_fraction": r.quality.figures["stretched_edge_fraction"], "ok": r.quality.ok}
               for name, r in zip(files, (first, second))]
    keep_second = entries[1]["stretched_edge_fraction"] < entries[0]["stretched_edge_fraction"]
    chosen = second if keep_second else first
    chosen.quality.figures["feature_sets"] = entries
    chosen.quality.figures["feature_set"] = files[1 if keep_second else 0]
    images = target.transform.apply(target.input_vertices)  # the maps' indices are the target's input vertices
    chosen.quality.figures["feature_sets_agreement"] = map_agreement(
        np.asarray(first.source_to_target), np.asarray(second.source_to_target), images,
        np.ones(len(first.source_to_target)), AGREEMENT_TOLERANCE * float(np.sqrt(target.mass.sum())))
    chosen.timings["feature_sets"] = seconds
    return chosen


def feature_model(weights: Any, cfg: Config, px: PreparedShape, py: PreparedShape) -> tuple[SpectralConvFeatures | None, dict]:
    """The feature model ``weights`` names (``None`` for the untrained features) and the figures of the choice: the
    shipped set's name as ``weights``, and for ``"auto"`` the domains (:mod:`.domains`: by the shapes' spectra)."""
    if weights is None or isinstance(weights, SpectralConvFeatures):
        return weights, {}
    figures = {}
    if is_auto(weights):
        choice = choose_weights(spectral_signature(px.evals, px.mass.sum()), spectral_signature(py.evals, py.mass.sum()))
        weights, figures = choice.weights, choice.figures()
    if isinstance(weights, str):  # "shipped", a shipped set's name ("animals"), "none" or a file
        weights = resolve_weights(weights)
        if weights is None:
            return None, figures
    path = Path(weights).resolve()
    # A shipped set named by its file: the verdict's limits measured on that set apply (quality.max_feature_cost_ratio).
    shipped = shipped_set_of(path)
    if shipped is not None:
        figures.setdefault("weights", shipped)
    stamp = path.stat().st_mtime_ns if path.is_file() else -1  # a missing file: load_weights names it (not cached)
    return _loaded_weights(str(path), stamp, cfg.features.out_channels), figures


@functools.lru_cache(maxsize=4)
def _loaded_weights(path: str, mtime_ns: int, out_channels: int) -> SpectralConvFeatures:
    """A weights file read once per process (a rewritten file, with a new mtime, is read again): a batch, a tracker or
    ``auto`` names the same file for every registration. Shared read-only: nothing here trains it, and the test-time
    adaptation trains a copy."""
    return load_weights(path, expected={"in_channels": 352, "out_channels": out_channels})


def _check_eigenpairs(px: PreparedShape, py: PreparedShape, cfg: Config) -> int:
    k_needed = eigenpairs_needed(cfg)
    for name, prepared in (("source", px), ("target", py)):
        if prepared.evecs.shape[1] < k_needed:
            raise ValueError(
                f"the {name} was prepared with {prepared.evecs.shape[1]} eigenpairs; this configuration needs "
                f"{k_needed} (refinement.k_max + 8, features.num_eigenpairs): prepare it with the same config"
            )
    return k_needed


def _rotate(shapes, rotation: np.ndarray, translation: np.ndarray | None = None) -> None:
    for shape in shapes:
        moved = shape.vertices.double().numpy() @ rotation.T
        if translation is not None:
            moved = moved + translation
        shape.vertices = torch.as_tensor(moved, dtype=shape.vertices.dtype)


def _register(source: Any, target: Any, max_correspondence_distance: float | None, cfg: Config, weights: Any,
              init=None, init_correspondence=None) -> DeepShellsResult:
    """The pipeline on inputs used as they are (see :func:`registration_deep_shells`)."""
    timings: dict[str, float] = {}
    torch.manual_seed(cfg.seed)
    t = time.perf_counter()
    px, py = prepared_input(source, cfg), prepared_input(target, cfg)
    timings["preprocess"] = time.perf_counter() - t

    model, weights_figures = feature_model(weights, cfg, px, py)
    if cfg.adaptation.steps > 0:
        t = time.perf_counter()
        model = adapt_features(model, px, py, cfg)
        timings["adaptation"] = time.perf_counter() - t
    k_needed = _check_eigenpairs(px, py, cfg)
    if init_correspondence is not None:
        t = time.perf_counter()
        x, y, plan, rotation, translation = warm_start_plan(px, py, init_correspondence, cfg, model)
        timings["warm_start"] = time.perf_counter() - t
        run = _Run(None, x, y, _refine_from_plan(x, y, plan, cfg, _refinement_schedule(cfg), timings), timings, {})
        run.start = Start("warm", rotation, translation, 0.0)
        return _finish(px, py, run, [], cfg, np.eye(3), max_correspondence_distance, extra_figures=weights_figures)
    t = time.perf_counter()
    fx, fy = shape_features(px, cfg, model), shape_features(py, cfg, model)
    timings["features"] = time.perf_counter() - t

    mc = cfg.matching
    x = spectral_shape(px, k_needed, mc.max_points, cfg.seed)
    y = spectral_shape(py, k_needed, mc.max_points, cfg.seed + 1)

    # Global decisions (rigid pose, which initialisation) are taken on a farthest-point subsample.
    t = time.perf_counter()
    k_select = max(mc.schedule) + 8
    xs = spectral_shape(px, k_select, mc.selection_points, cfg.seed)
    ys = spectral_shape(py, k_select, mc.selection_points, cfg.seed + 1)
    rotation = np.eye(3)
    if init is not None:
        # Both shapes are centred on their vertex mean before scaling, so a rigid pose of the input is
        # the same rotation of the normalised source, with no translation.
        rotation = check_rigid_transform(init, "init")[:3, :3]
        _rotate((x, xs), rotation)
    with torch.no_grad():
        choice = choose_start(fx, fy, xs, ys, cfg)
    timings["global_stage"] = time.perf_counter() - t
    # The run-off: the best starts of different basins race through the OT stage and the refinement up to
    # matching.runoff_k; the maps' agreement with the features decides (measured: it separates a body turned
    # around from the right match where the subsample's figures cannot); only the winner goes on to k_max.
    finalists = [choice.start] if mc.rigid_alignment == "none" else choice.finalists(mc.finalists)
    schedule = _refinement_schedule(cfg)
    low = [k for k in schedule if k <= mc.runoff_k] if len(finalists) > 1 else schedule
    if len(finalists) > 1 and mc.runoff_points < mc.max_points:
        # The race's dense OT steps run on a coarser farthest-point sample (its refinement is at full resolution).
        x = spectral_shape(px, k_needed, mc.runoff_points, cfg.seed)
        y = spectral_shape(py, k_needed, mc.runoff_points, cfg.seed + 1)
        _rotate((x,), rotation)
    normals = (vertex_normals(px.vertices, px.shape.faces), vertex_normals(py.vertices, py.shape.faces))

    @functools.cache
    def reanchor_shapes():
        # The re-anchored races' plan and OT level on a coarser sample than the run-off's (measured: the same repairs,
        # 0.3 s less a pair); their refinement is at full resolution, with the run-off's surface neighbourhoods.
        xr = spectral_shape(px, k_needed, mc.reanchor_points, cfg.seed)
        yr = resampled_shape(y, py, mc.reanchor_points, cfg.seed + 1)
        _rotate((xr,), rotation)
        xr._derived.update(x.rigid_derived())
        return xr, yr

    runs = _races(px, py, x, y, finalists, cfg, fx, fy, normals, low, timings)
    rescue = _upright_rescue(choice, runs, cfg)
    if rescue is not None:
        runs += _races(px, py, x, y, [rescue], cfg, fx, fy, normals, low, timings)
    winner, figures = _run_off(runs, cfg)
    figures["upright_rescue"] = rescue is not None
    # Near-tied basins may each hold half of the truth (measured: the three repaired pairs led by 0.4 %, 1.1 % and 3.6 %);
    # a limb may sit on the target's nearest limb instead of its own (the re-anchoring). The two repairs start from
    # the run-off's winner and run side by side.
    fuse = len(runs) > 1 and mc.half_fusion and figures["runoff_margin"] < mc.fusion_runoff_margin
    repairs = [lambda: _fuse(px, py, runs, winner, cfg, fx, fy, normals, low)] if fuse else []
    # Twin limbs exchanged with a turn keep orientation and geodesic distances; the features tell them apart by a few
    # per cent, so they are raced exchanged (measured with the animal set: docs/global_matching.md, session 28).
    swaps = mc.limb_swaps if mc.limb_swap_weights == "any" or weights_figures.get("weights") == "animals" else 0
    if mc.reanchor_keep or swaps:
        t = time.perf_counter()
        signatures = landmark_signatures(px.vertices, px.shape.faces, py.vertices, py.shape.faces, winner.refined.map_xy,
                                         mc.reanchor_landmarks, cfg.seed)
        swapped = (swapped_limb_maps(signatures, px.vertices, px.shape.faces, py.vertices, py.shape.faces,
                                     winner.refined.map_xy, candidates=swaps) if swaps else [])
        landmark_seconds = time.perf_counter() - t
        xr, yr = reanchor_shapes()
        repairs += [lambda keep=keep: _reanchored_race(px, py, xr, yr, signatures, keep, cfg, fx, fy, normals, low)
                    for keep in mc.reanchor_keep]
        repairs += [lambda coarse=coarse, found=found: _anchored_race(px, py, xr, yr, coarse, "limb_swap({},{})".format(*found["swap"]),
                                                                      found, cfg, fx, fy, normals, low)
                    for coarse, found in swapped]
    repaired = _side_by_side(repairs)
    if fuse:
        winner, fusion_figures = repaired.pop(0)
        figures.update(fusion_figures)
    if repaired:
        winner = _prefer_reanchored(winner, repaired, cfg, figures, _repair_judge(px, py, cfg), runs)
        winner.timings["reanchor"] += landmark_seconds
    if len(runs) > 1:
        figures.update(_basin_figures(runs, winner, py.vertices, float(np.sqrt(py.mass.sum())), cfg))
    def repair(run: _Run, refined, figures: dict) -> tuple[_Run, Any, dict]:
        return _turned_half_repair(px, py, run, refined, figures, cfg, fx, fy, normals, low, schedule[len(low):],
                                   reanchor_shapes)

    return _finish(px, py, winner, schedule[len(low):], cfg, rotation, max_correspondence_distance, choice, (fx, fy),
                   figures | weights_figures, repair if mc.turned_half_repair and len(runs) > 1 else None)


def _refinement_schedule(cfg: Config) -> list[int]:
    rc, mc = cfg.refinement, cfg.matching
    return refinement_schedule(rc.k_min, rc.k_max, rc.levels) if rc.enabled else [max(mc.test_schedule)]


def _initial_plan(x: SpectralShape, y: SpectralShape, fx, fy, xyz_weight: float, cfg: Config):
    mc = cfg.matching
    area = mc.marginals == "area"
    cost = initial_cost(fx, fy, x, y, xyz_weight, mc.schedule[0])
    plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, x.weights(area), y.weights(area))
    del cost
    return plan


@dataclasses.dataclass
class _Run:
    """One start taken through the OT stage and (part of) the refinement."""

    start: Any
    x: SpectralShape
    y: SpectralShape
    refined: Any
    timings: dict
    figures: dict


def _race(px, py, x: SpectralShape, y: SpectralShape, start, cfg: Config, fx, fy, normals, schedule: list[int], timings: dict) -> _Run:
    run_timings = dict(timings)
    t = time.perf_counter()
    with torch.no_grad():
        plan = _initial_plan(x, y, fx, fy, start.xyz_weight, cfg)
    run_timings["initial_plan"] = time.perf_counter() - t
    refined = _refine_from_plan(x, y, plan, cfg, schedule, run_timings)
    return _Run(start, x, y, refined, run_timings, _map_figures(px, py, fx, fy, normals, refined.map_xy))


def _races(px, py, x, y, finalists, cfg: Config, fx, fy, normals, schedule: list[int], timings: dict) -> list[_Run]:
    """The finalists' races, side by side on the CPU's threads."""
    shape_neighbours(x, cfg.refinement.local_candidates)  # once, before the posed copies (they keep it)
    return _side_by_side([lambda start=start: _race(px, py, posed_shape(x, start), y, start, cfg, fx, fy, normals, schedule, timings)
                          for start in finalists])


def _side_by_side(tasks: list) -> list:
    """``[task() for task in tasks]`` on the CPU's threads: the tasks are independent, and their many small tensor
    operations use two cores better as two streams than split within each operation."""
    grad = torch.is_grad_enabled()

    def on_worker(task):
        # Grad mode and the subnormal flushing are per thread.
        with torch.set_grad_enabled(grad), flush_denormals():
            return task()

    workers = min(len(tasks), torch.get_num_threads())
    if workers < 2:
        return [task() for task in tasks]
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        return list(pool.map(on_worker, tasks))


def _map_figures(px, py, fx, fy, normals, map_xy) -> dict:
    """What the run-off compares: the map's agreement with the features and its orientation."""
    return {"feature_cost": map_feature_cost(fx, fy, map_xy, px.mass),
            "chirality": map_chirality(px.vertices, normals[0], py.vertices[map_xy], normals[1][map_xy], px.mass)}


def _upright_rescue(choice, runs: list[_Run], cfg: Config):
    """When every finalist ended mirrored (chirality below :data:`UPRIGHT_CHIRALITY`), the feature-guided pose once
    more, with the coarse geometry dominating its initial plan (``matching.upright_rescue_weight``); else None.

    Features that confuse left and right (measured: the animal set across species) can pull every start into a
    mirrored map, even from the right pose; a rigid pose cannot mirror, so a plan led by the posed geometry keeps
    orientation, and the run-off (upright maps first) takes it. The verdict flags a rescued map that does not agree
    clearly better with the features than the mirrored runner-up (``quality.min_rescue_margin``; measured on SMAL_r,
    docs/global_matching.md, "Session 12")."""
    weight = cfg.matching.upright_rescue_weight
    if weight <= 0 or len(runs) < 2 or any(r.figures["chirality"] >= UPRIGHT_CHIRALITY for r in runs):
        return None
    posed = next((c for c in choice.candidates if c.name == "features"), None)
    if posed is None:
        return None
    return Start("features+geometry", posed.rotation, posed.translation, weight)


def _run_off(runs: list[_Run], cfg: Config) -> tuple[_Run, dict]:
    """The run whose map agrees best with the features, among those that keep orientation (if any)."""
    if len(runs) == 1:
        return runs[0], {}
    upright = [r for r in runs if r.figures["chirality"] >= UPRIGHT_CHIRALITY] or runs
    best = min(upright, key=lambda r: r.figures["feature_cost"])
    second = min((r for r in runs if r is not best), key=lambda r: r.figures["feature_cost"])
    cost = best.figures["feature_cost"]
    for key in ("initial_plan", "ot_shells", "refinement"):
        best.timings[f"runoff.{key}"] = sum(r.timings.get(key, 0.0) for r in runs if r is not best)
    return best, {"runoff_margin": float((second.figures["feature_cost"] - cost) / max(cost, 1e-30)),
                  "runoff_runner_up": second.start.name if second.start is not None else None,
                  "runoff_candidates": [{"start": r.start.name, **r.figures} for r in runs if r.start is not None],
                  **_pose_margin(best, [r for r in runs if r is not best], lambda r: r.figures["feature_cost"])}


def _pose_margin(chosen: _Run, rivals: list[_Run], cost) -> dict:
    """How much better ``chosen`` agrees with the descriptors (``cost``, lower is better) than the best rival start that
    keeps orientation when it does: ``pose_margin`` (None without such a rival), the verdict's "ambiguous global pose".
    A mirrored rival is no other pose (a rigid start cannot mirror); side-blind features often prefer one (measured
    with the animal set: 7 of the 15 false alarms on 76 SMAL_r pairs, docs/global_matching.md, "Session 32")."""
    upright = chosen.figures["chirality"] >= UPRIGHT_CHIRALITY
    allowed = [r for r in rivals if r.start is not None and _admissible(r.figures["chirality"], upright)]
    rival = min(allowed, key=cost, default=None)
    if rival is None:
        return {"pose_margin": None, "pose_runner_up": None}
    return {"pose_margin": float((cost(rival) - cost(chosen)) / max(cost(chosen), 1e-30)), "pose_runner_up": rival.start.name}


def _basin_figures(runs: list[_Run], winner: _Run, target_vertices: np.ndarray, scale: float, cfg: Config) -> dict:
    """How close the best run of *another basin* came: the run-off's margin counts runners-up that end on the
    winner's own map (most near-ties are two starts converging to one basin), this one only runs whose map agrees
    with the (repaired) winner's on less than ``matching.fusion_agreement`` of the area, among those that keep
    orientation when the winner does. ``basin_margin`` is None when every run ended in the winner's basin."""
    upright = winner.figures["chirality"] >= UPRIGHT_CHIRALITY
    weights = winner.x.mass.double().numpy()
    cost = winner.figures["feature_cost"]
    agreement = {r.start.name: map_agreement(r.refined.map_xy, winner.refined.map_xy, target_vertices, weights,
                                               AGREEMENT_TOLERANCE * scale)
                 for r in runs if r.start is not None}
    rivals = [r for r in runs if r.start is not None and r.start.name != winner.start.name
              and agreement[r.start.name] < cfg.matching.fusion_agreement
              and _admissible(r.figures["chirality"], upright)]
    rival = min(rivals, key=lambda r: r.figures["feature_cost"], default=None)
    return {"runoff_agreement": {name: round(a, 4) for name, a in agreement.items()},
            "basin_margin": None if rival is None else float((rival.figures["feature_cost"] - cost) / max(cost, 1e-30)),
            "basin_runner_up": None if rival is None else rival.start.name}


def _fuse(px, py, runs: list[_Run], winner: _Run, cfg: Config, fx, fy, normals, schedule: list[int]) -> tuple[_Run, dict]:
    """The winner, or a map with half of it from a runner-up that agrees better with the features (:mod:`.fusion`)."""
    t = time.perf_counter()
    mc = cfg.matching

    def refine(map_xy, map_yx):
        return _refine_from_plan(winner.x, winner.y, None, cfg, schedule, {}, (map_xy, map_yx))

    def score(map_xy):
        figures = _map_figures(px, py, fx, fy, normals, map_xy)
        return figures["feature_cost"], figures["chirality"]

    fusion = fuse_halves(winner, runs, (fx, fy), refine, score, mc.fusion_agreement, mc.fusion_margin, UPRIGHT_CHIRALITY)
    winner.timings["half_fusion"] = time.perf_counter() - t
    figures = {"half_fusion_tried": fusion.tried, "half_fusion": fusion.partner}
    if fusion.refined is None:
        return winner, figures
    fused = _Run(winner.start, winner.x, winner.y, fusion.refined, winner.timings,
                 {"feature_cost": fusion.feature_cost, "chirality": fusion.chirality})
    return fused, figures


def _reanchored_race(px, py, x, y, signatures, keep: float, cfg: Config, fx, fy, normals, schedule: list[int]) -> tuple[_Run, dict]:
    """The winner's map re-anchored on the most consistent ``keep`` of its geodesic landmarks (:mod:`.reanchor`),
    raced through the same levels from a plan that follows the re-anchored pairs where the features allow."""
    reanchored, found = reanchored_map(signatures, keep)
    return _anchored_race(px, py, x, y, reanchored, f"reanchored({keep:g})", found, cfg, fx, fy, normals, schedule)


def _anchored_race(px, py, x, y, coarse: np.ndarray, name: str, found: dict, cfg: Config, fx, fy, normals,
                   schedule: list[int]) -> tuple[_Run, dict]:
    """A race from the coarse map ``coarse`` (a target vertex for every source vertex: re-anchored, or with two limbs
    exchanged), through the same levels from a plan that follows it where the features allow."""
    t = time.perf_counter()
    # The source as the races see it (the caller's ``init`` applied), placed on the coarse map's partners.
    rotation, translation = weighted_kabsch(x.vertices.double().numpy(), py.vertices[coarse], px.mass)
    start = Start(name, rotation, translation, 0.0)
    posed = posed_shape(x, start)
    with torch.no_grad():
        plan = prior_plan(posed, y, fx, fy, py.vertices[coarse], cfg)
    refined = _refine_from_plan(posed, y, plan, cfg, schedule, {})
    found = dict(found, seconds=time.perf_counter() - t)
    return _Run(start, posed, y, refined, {}, _map_figures(px, py, fx, fy, normals, refined.map_xy)), found


def _repair_judge(px, py, cfg: Config):
    """How the repairs' maps are compared (``matching.reanchor_judge``): by their agreement with the learned features
    (the run's ``feature_cost``), or with the low-passed SHOT, which keeps the side of the body that the trained
    features lose (docs/training.md, "Session 31")."""
    if cfg.matching.reanchor_judge == "features":
        return lambda run: run.figures["feature_cost"]
    k = cfg.features.num_eigenpairs
    dx, dy = (spectral_lowpass(p.shot, p.evecs[:, :k], p.mass) for p in (px, py))
    costs: dict = {}

    def cost(run: _Run) -> float:
        if id(run) not in costs:
            costs[id(run)] = map_feature_cost(dx, dy, run.refined.map_xy, px.mass)
        return costs[id(run)]

    return cost


def _prefer_reanchored(winner: _Run, reanchored: list[tuple[_Run, dict]], cfg: Config, figures: dict,
                       judge=lambda run: run.figures["feature_cost"], runs: "list[_Run] | None" = None) -> _Run:
    """The re-anchored run that agrees best with the features (``judge``: the run's cost, lower is better; see
    :func:`_repair_judge`), when it beats the winner (and keeps orientation, if the winner does); then the limb-swapped
    run that agrees best, when it beats that map and turns no more of the surface
    inside out (:data:`LIMB_SWAP_CHIRALITY_DROP`). Measured: the re-anchoring repairs limbs paired with the target's
    nearest limb instead of their own (docs/global_matching.md, "Session 9: re-anchoring"), the swaps twin legs
    exchanged (session 28)."""
    cost = judge(winner)
    upright = winner.figures["chirality"] >= UPRIGHT_CHIRALITY
    factor = 1.0 - cfg.matching.reanchor_margin
    chosen = winner
    for swapped in (False, True):
        allowed = [run for run, found in reanchored if ("swap" in found) == swapped
                   and _admissible(run.figures["chirality"], upright)
                   and (not swapped or run.figures["chirality"] >= chosen.figures["chirality"] - LIMB_SWAP_CHIRALITY_DROP)]
        best = min(allowed, key=judge, default=None)
        if best is not None and judge(best) < factor * judge(chosen):
            chosen = best
    taken = chosen is not winner
    # How close the other reading of the twin limbs came: the cheapest map that assigns them the other way (admissible).
    chosen_swapped = "swap" in next((found for run, found in reanchored if run is chosen), {})
    others = [judge(run) for run, found in reanchored
              if ("swap" in found) != chosen_swapped and _admissible(run.figures["chirality"], upright)]
    if chosen_swapped:
        others.append(cost)
    if any("swap" in found for _, found in reanchored) and others:
        figures["limb_swap_margin"] = float((min(others) - judge(chosen)) / max(judge(chosen), 1e-30))
    figures["reanchor"] = {"taken": chosen.start.name if taken else None, "winner_feature_cost": cost, "judge": cfg.matching.reanchor_judge,
                           "candidates": [{**{k: found[k] for k in ("keep", "swap") if k in found},
                                           "feature_cost": run.figures["feature_cost"],
                                           "chirality": run.figures["chirality"], "anchors": found["anchors"]}
                                          for run, found in reanchored],
                           "landmark_inconsistency": next((found["landmark_inconsistency"] for _, found in reanchored
                                                           if "landmark_inconsistency" in found), None)}
    winner.timings["reanchor"] = max(found["seconds"] for _, found in reanchored)
    if not taken:
        return winner
    chosen.timings = winner.timings
    if "runoff_margin" in figures:
        # The run-off's margin, taken again against the new map (all costs at the same level).
        other_cost = chosen.figures["feature_cost"]
        rivals = [(c["feature_cost"], c["start"]) for c in figures.get("runoff_candidates", []) if c["start"] != winner.start.name]
        rival_cost, rival = min(rivals + [(cost, winner.start.name)])
        figures["runoff_margin"] = float((rival_cost - other_cost) / max(other_cost, 1e-30))
        figures["runoff_runner_up"] = rival
    if runs:
        # The repair's own origin is the same pose; the other starts are weighed in the cost that chose the repair.
        figures.update(_pose_margin(chosen, [r for r in runs if r is not winner and r.start.name != winner.start.name], judge))
    return chosen


def _refine_from_plan(x: SpectralShape, y: SpectralShape, plan, cfg: Config, schedule: list[int], timings: dict, maps=None):
    """The OT shells from ``plan`` (skipped when ``maps`` are given), the hand-over, the hard refinement."""
    mc, rc = cfg.matching, cfg.refinement
    area = mc.marginals == "area"
    if maps is None:
        t = time.perf_counter()
        with torch.no_grad():
            ot = ot_shells(
                x, y, plan, mc.test_schedule, sigma=mc.sigma, iterations=mc.sinkhorn_iterations, area_marginals=area,
                fac_spec=mc.fac_spec, fac_norm=mc.fac_norm, ridge=mc.ridge,
            )
            maps = hard_maps_from_ot(x, y, ot, mc.fac_spec, mc.fac_norm)
        timings["ot_shells"] = time.perf_counter() - t
    t = time.perf_counter()
    refined = refine_hard(
        x, y, maps[0], maps[1], schedule, fac_spec=rc.fac_spec, fac_norm=rc.fac_norm, ridge=mc.ridge,
        area_weights=area, exact_search_max_k=rc.exact_search_max_k, local_candidates=rc.local_candidates,
        # Only the map that is returned spreads by area; the run-off's races compare nearest-neighbour maps.
        final_transport=rc.final_transport if rc.final_transport > 0 and schedule[-1] >= rc.k_max else None,
    )
    timings["refinement"] = timings.get("refinement", 0.0) + time.perf_counter() - t
    return refined


def _finish(px, py, run: _Run, rest: list[int], cfg: Config, rotation, max_distance, choice=None, features=None,
            extra_figures=None, repair=None) -> DeepShellsResult:
    """The run's remaining refinement levels, its verdict, the result in the caller's vertices. ``rotation`` is the
    caller's ``init`` (the run's start poses the source on top of it); ``repair(run, refined, figures)`` gives another
    ``(run, refined, figures)`` for a map whose feature-cost ratio exceeds ``matching.turned_half_ratio`` or (human set)
    that jumps along a seam (``quality.max_torn_seam``)."""
    timings = run.timings
    refined = run.refined
    if rest:
        maps = (torch.as_tensor(refined.map_xy), torch.as_tensor(refined.map_yx))
        refined = _refine_from_plan(run.x, run.y, None, cfg, rest, timings, maps)

    def verdict(run, refined, figures):
        pose = run.start.rotation @ rotation
        deformed = px.vertices @ pose.T + run.start.translation + px.evecs[:, : refined.tau.shape[0]] @ refined.tau
        quality = assess_map(px.vertices, px.shape.faces, px.mass, py.vertices, py.shape.faces, refined.map_xy,
                             refined.map_yx, deformed, cfg, choice, features, run.start)
        extra = (extra_figures or {}) | figures
        return assess_figures(quality.figures | extra, cfg) if extra else quality

    t = time.perf_counter()
    quality = verdict(run, refined, {})
    timings["quality"] = time.perf_counter() - t
    if repair is not None and (feature_cost_ratio_exceeded(quality.figures, cfg.matching.turned_half_ratio)
                               or _seamed(quality.figures, cfg)):
        t = time.perf_counter()
        repaired, refined, repair_figures = repair(run, refined, quality.figures)
        # The map is judged again only when it changed; else the figures of the repair are added to the verdict.
        quality = (verdict(repaired, refined, repair_figures) if repaired is not run
                   else assess_figures(quality.figures | repair_figures, cfg))
        run = repaired
        timings["turned_half_repair"] = time.perf_counter() - t
    t = time.perf_counter()
    result = assemble_result(px, py, refined, max_distance, timings, run.start.rotation @ rotation, run.start.translation)
    timings["assemble"] = time.perf_counter() - t
    result.quality = quality
    if result.quality.ok:
        logger.info("%r", result)
    else:
        logger.warning("registration result flagged: %s", "; ".join(result.quality.reasons))
    return result


def _seamed(figures: dict, cfg: Config) -> bool:
    """Whether a map of the human set jumps along a seam longer than ``quality.max_torn_seam`` (a half turned round)."""
    return figures.get("weights") == "human" and figures.get("torn_seam_length", 0.0) > cfg.quality.max_torn_seam


def _only_the_seam(figures: dict, cfg: Config) -> bool:
    """Whether the seam is the only reason the verdict gives against the map."""
    relaxed = dataclasses.replace(cfg, quality=dataclasses.replace(cfg.quality, max_torn_seam=float("inf")))
    return assess_figures(figures, relaxed).ok


def _turned_half_repair(px, py, run: _Run, refined, figures: dict, cfg: Config, fx, fy, normals, low: list[int],
                        rest: list[int], reanchor_shapes) -> tuple[_Run, Any, dict]:
    """The final map, or one from a start with a principal half of the source turned round when that agrees better
    with the features; for a map whose feature-cost ratio exceeds ``matching.turned_half_ratio`` (1.4, below the
    verdict's limit: a part turned round that no run-off start held the other way; decimated meshings: 1.46-1.48).

    Each of the six turned starts (:func:`.fusion.turned_half_maps`) is refined to the run-off's k and re-anchored on its
    own landmarks (the first fraction of ``matching.reanchor_keep``: turning a half puts the arms on the wrong side,
    measured on rotated SCAPE 63→70); the :data:`TURNED_HALF_LEADERS` of the twelve that agree best with the features
    (upright if the map was) go on to ``refinement.k_max`` (at the run-off's k the right one can rank fourth: graded
    SCAPE 69→56); of those no more than :data:`TURNED_HALF_CHIRALITY_DROP` less orientation-preserving than the map and
    within :data:`TURNED_HALF_TIE` of the cheapest, the most orientation-preserving replaces the map when its feature
    cost is lower — by ``matching.turned_half_margin`` when the verdict does not flag the map. Measured: rotated
    SCAPE 63→70 17.7 → 2.3, graded 69→56 20.1 → 2.7, anisotropic 70→57 15.5 (ratio 1.61, unflagged) → 1.7 ×100; right
    maps above the trigger come back to their own map (docs/global_matching.md, "Session 15"); decimated SCAPE 63→70
    21.0 → 2.3 and 70→57 20.7 → 1.6 (ratios 1.48 and 1.46, "Session 18"). A map the verdict flags for its seam alone
    (:func:`_seamed`, :func:`_only_the_seam`) takes, when no completion is cheaper, the cheapest completion without a
    seam within :data:`SEAMLESS_ALLOWANCE`: SCAPE as published 69→56 19.7 → 2.3 ("Session 21")."""
    starts = turned_half_maps(run.x.vertices.double().numpy(), np.asarray(px.mass, dtype=np.float64),
                              run.y.vertices.double().numpy(), np.asarray(refined.map_xy), np.asarray(refined.map_yx))
    mc = cfg.matching
    keep = mc.reanchor_keep[0] if mc.reanchor_keep else None
    xr, yr = reanchor_shapes() if keep is not None else (None, None)

    def candidates(name, map_xy, map_yx) -> list[_Run]:
        start = Start(name, run.start.rotation, run.start.translation, 0.0)
        turned = _refine_from_plan(run.x, run.y, None, cfg, low, {}, (torch.as_tensor(map_xy), torch.as_tensor(map_yx)))
        found = [_Run(start, run.x, run.y, turned, {}, _map_figures(px, py, fx, fy, normals, turned.map_xy))]
        if keep is not None:
            signatures = landmark_signatures(px.vertices, px.shape.faces, py.vertices, py.shape.faces, turned.map_xy,
                                             mc.reanchor_landmarks, cfg.seed)
            reanchored, _ = _reanchored_race(px, py, xr, yr, signatures, keep, cfg, fx, fy, normals, low)
            reanchored.start = dataclasses.replace(reanchored.start, name=f"{name}+reanchored({keep:g})")
            found.append(reanchored)
        return found

    tried = [c for found in _side_by_side([lambda s=s: candidates(*s) for s in starts]) for c in found]
    upright = figures["chirality"] >= UPRIGHT_CHIRALITY
    allowed = [c for c in tried if _admissible(c.figures["chirality"], upright)]
    leaders = sorted(allowed, key=lambda c: c.figures["feature_cost"])[:TURNED_HALF_LEADERS]

    def complete(candidate: _Run):
        maps = (torch.as_tensor(candidate.refined.map_xy), torch.as_tensor(candidate.refined.map_yx))
        completed = _refine_from_plan(candidate.x, candidate.y, None, cfg, rest, {}, maps) if rest else candidate.refined
        return candidate, completed, _map_figures(px, py, fx, fy, normals, completed.map_xy)

    finished = [f for f in _side_by_side([lambda c=c: complete(c) for c in leaders])
                if _admissible(f[2]["chirality"], upright)
                and f[2]["chirality"] >= figures["chirality"] - TURNED_HALF_CHIRALITY_DROP]
    cheapest = min((f[2]["feature_cost"] for f in finished), default=None)
    tied = [f for f in finished if f[2]["feature_cost"] <= cheapest * (1.0 + TURNED_HALF_TIE)] if finished else []
    best = max(tied, key=lambda f: (f[2]["chirality"], -f[2]["feature_cost"]), default=None)
    # Below the verdict's limit the map may be right, and a wider search finds cheaper wrong maps too (rotated SCAPE 69→56:
    # right at ratio 1.61, an orientation-keeping turned start ends 2 % cheaper and wrong): there a margin is asked for.
    margin = 0.0 if feature_cost_ratio_exceeded(figures, cfg.quality.max_feature_cost_ratio) else mc.turned_half_margin
    taken = best is not None and best[2]["feature_cost"] < figures["feature_cost"] * (1.0 - margin)
    if not taken and _seamed(figures, cfg) and _only_the_seam(figures, cfg):
        # A seam says the map is wrong somewhere even where the descriptors cannot tell (a turned upper body scoring as
        # well as the truth): the cheapest completion without one is taken if it agrees nearly as well. Not for a map
        # that other checks flag as well (a SCAPE scan with part of the body mirrored: its seamless completion, 12 % more
        # expensive, is wrong too, 14.5 -> 26.9).
        seamless = [f for f in finished if torn_seam_length(px.vertices, px.shape.faces, py.vertices, py.shape.faces,
                                                            f[1].map_xy) <= cfg.quality.max_torn_seam]
        best = min(seamless, key=lambda f: f[2]["feature_cost"], default=None)
        taken = best is not None and best[2]["feature_cost"] <= figures["feature_cost"] * (1.0 + SEAMLESS_ALLOWANCE)
    summary = {"turned_half": {
        "taken": best[0].start.name if taken else None, "map_feature_cost": figures["feature_cost"],
        "completed": [{"start": c.start.name, **found} for c, _, found in finished],
        "candidates": [{"start": c.start.name, **c.figures} for c in tried]}}
    if not taken:
        return run, refined, summary
    candidate, completed, found = best
    logger.info("turned-half repair (%s): feature cost %.3f against %.3f", candidate.start.name, found["feature_cost"],
                figures["feature_cost"])
    candidate.timings = run.timings
    return candidate, completed, summary
