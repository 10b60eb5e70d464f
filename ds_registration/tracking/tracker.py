"""Deformable tracking: one template followed through the frames of a recording.

Two ways to feed it:

* **A bare point cloud** per frame — ``tracker.track(points)`` with an (n, 3) / (n, 6) array, an
  ``open3d.geometry.PointCloud`` or anything with ``.points`` (and ``.normals``) — or a whole stream,
  ``tracker.track_frames(frames)`` (a list, a generator, a live source). Frame 0 and every
  re-initialisation run the full chain (Poisson meshing, :func:`~ds_registration.scan.pipeline.register_scan_mesh`:
  rigid pre-alignment, Deep Shells); every other frame takes the **warm path**
  (:mod:`ds_registration.matching.basis_icp`): the template deformed in its own spectral basis from the
  previous frame's state straight onto the points — no mesh of the frame, no eigenpairs of it.
* **A meshed frame** — ``tracker.track(scan_mesh, points)`` — the earlier warm start: the hard
  refinement of Deep Shells on the scan mesh, started from the previous frame's pairs.

Drift control: the geometry is never chained — every frame deforms the *rest* template anew; the
previous state is only the start (and a weak prior) of the fit. A warm result that fails the gates
(:func:`passes_warm_gates`: explained points, point residual, stretched edges, folded faces; the
stretched-edge fraction catches a limb matched to the wrong part of the frame, the explained fraction
a pose or object the template no longer covers) is registered again from scratch and the better of the
two is kept; ``tracking.reinit_every`` forces a from-scratch frame periodically. A frame whose kept
result still fails never becomes the next frame's start. Every frame carries its mode and a quality flag.

    tracker = DeformableTracker(template_mesh, config=cfg)
    for frame in tracker.track_frames(clouds):
        frame.deformed_template_vertices, frame.template_to_point, frame.mode, frame.quality_ok
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Iterable, Iterator

import numpy as np
import scipy.spatial

from ds_registration.display import CompactRepr
from ds_registration.matching.weights import DEFAULT_WEIGHTS
from ds_registration.config import Config, load_config
from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.scan.background import find_support_planes, largest_flat_area, planes_still_support, rows_kept
from ds_registration.scan.meshing import ScanMesh, mesh_point_cloud
from ds_registration.scan.pipeline import ScanError, ScanRegistrationResult, register_scan_mesh
from ds_registration.matching.template_basis import TemplateBasis, WarmState, extrapolate, state_from_vertices, template_basis
from ds_registration.tracking.frames import Cloud, as_cloud
from ds_registration.matching.basis_icp import PreparedFrame, WarmFitParams, prepare_frame, warm_fit

logger = logging.getLogger(__name__)

__all__ = ["TrackedFrame", "DeformableTracker", "passes_gates", "passes_warm_gates", "warm_fit_params"]


@dataclasses.dataclass(repr=False)
class TrackedFrame(CompactRepr):
    """One tracked frame.

    Attributes
    ----------
    index : int
        Frame index.
    result : ScanRegistrationResult or None
        The kept from-scratch registration (``None`` for a warm point-cloud frame, which has no mesh).
    mode : str
        ``"scratch"`` (first frame, or warm start off), ``"warm"`` (from the previous result),
        ``"reinit"`` (the warm result failed a gate and was registered again from scratch), or
        ``"periodic"`` (a forced from-scratch frame, ``tracking.reinit_every``).
    quality_ok : bool
        The kept result passes every gate.
    seconds : float
        Wall time of the registration (meshing excluded for meshed frames, included for point
        clouds), all attempts included.
    attempts : list of dict
        Mode, seconds and quality of each attempt (a re-initialised frame has two).
    deformed_template_vertices : (n_template, 3)
        The template deformed onto the frame, in the frame's units.
    template_to_point : (n_template,) int64
        Index of the frame point nearest each deformed template vertex (into the points as given).
    residuals : (n_template,)
        That distance.
    quality : dict
        The kept attempt's figures (JSON-able).
    timings : dict
        Seconds per stage of the kept attempt.
    """

    index: int
    result: ScanRegistrationResult | None
    mode: str
    quality_ok: bool
    seconds: float
    attempts: list
    deformed_template_vertices: np.ndarray | None = None
    template_to_point: np.ndarray | None = None
    residuals: np.ndarray | None = None
    quality: dict = dataclasses.field(default_factory=dict)
    timings: dict = dataclasses.field(default_factory=dict)


def _release_freed_memory() -> None:
    """Hand the heap's free pages back to the system (glibc ``malloc_trim``) after a from-scratch frame, whose
    transient arrays (~1 GB) otherwise stay in the process's resident set, fragmented, over a long run."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


def passes_gates(quality: dict, config: Config) -> bool:
    """Whether a registration's quality figures pass the tracking gates of ``config.tracking`` and the
    matcher's own verdict (``verdict_ok``: no mirrored, torn or inconsistent map)."""
    tc = config.tracking
    return (
        quality.get("verdict_ok", True)
        and quality["fitness"] >= tc.min_fitness
        and quality["residual_median_over_sqrt_area"] <= tc.max_residual
        and quality["cycle_error_mean_over_sqrt_area"] <= tc.max_cycle_error
        and quality["stretched_edge_fraction"] <= tc.max_stretched_edges
    )


def passes_warm_gates(figures: dict, config: Config) -> bool:
    """The gates of a point-cloud frame (:func:`~ds_registration.matching.basis_icp.fit_figures`):
    ``tracking.min_explained`` of the frame's points lie on the deformed template, the median point
    residual is at most ``max_point_residual`` × sqrt(area), at most ``max_torn_edges`` of the
    edges are torn and ``max_folded_faces`` of the faces folded, and the matcher's verdict (from-scratch
    frames) is ok."""
    return _warm_badness(figures, config) == 0.0


def _warm_badness(figures: dict, config: Config) -> float:
    """How far a point-cloud result is past the gates (0 when it passes every one)."""
    tc = config.tracking
    return (
        (0.0 if figures.get("verdict_ok", True) else 1.0)
        + max(0.0, tc.min_explained - figures["explained_fraction"]) / max(tc.min_explained, 1e-9)
        + max(0.0, figures["point_residual_median_over_sqrt_area"] / tc.max_point_residual - 1.0)
        + max(0.0, figures["stretched_edge_fraction"] / tc.max_torn_edges - 1.0)
        + max(0.0, figures["folded_face_fraction"] / tc.max_folded_faces - 1.0)
    )


def _badness(quality: dict, config: Config) -> float:
    """How far a result is past the gates (0 when it passes every one): the larger, the worse."""
    tc = config.tracking
    return (
        (0.0 if quality.get("verdict_ok", True) else 1.0)
        + max(0.0, tc.min_fitness - quality["fitness"]) / max(tc.min_fitness, 1e-9)
        + max(0.0, quality["residual_median_over_sqrt_area"] / tc.max_residual - 1.0)
        + max(0.0, quality["cycle_error_mean_over_sqrt_area"] / tc.max_cycle_error - 1.0)
        + max(0.0, quality["stretched_edge_fraction"] / tc.max_stretched_edges - 1.0)
    )


def warm_fit_params(config: Config) -> WarmFitParams:
    """The warm fit's settings from ``config.tracking`` (the rest keep :class:`WarmFitParams` defaults)."""
    tc = config.tracking
    levels = tuple(k for k in WarmFitParams().levels if k < tc.k_max) + (tc.k_max,)
    base = WarmFitParams()
    iterations = base.iterations[: len(levels) - 1] + (base.iterations[-1],)
    return dataclasses.replace(
        base, levels=levels, iterations=iterations, normal_weight=tc.normal_weight, smoothness=tc.smoothness,
        prior_weight=tc.prior_weight, max_distance_start=tc.max_distance_start, max_distance_end=tc.max_distance_end,
        backward_points=tc.backward_points, query_eps=tc.query_eps, seed=config.seed,
    )


class DeformableTracker:
    """Follow a template through frames with warm starts, quality gates and automatic re-initialisation.

    Parameters
    ----------
    template : mesh in any supported form, or PreparedShape
        Prepared once; every frame reuses it (preprocessing is invariant to rigid motions).
    config : Config, mapping, YAML path or None
        The method configuration; ``config.tracking`` holds the tracking settings.
    weights : path, SpectralConvFeatures or None
        Feature weights for the from-scratch frames (warm frames do not use features).
    known_pose : (4, 4), optional
        Template → scan pose for the from-scratch frames, when the rig knows it.
    """

    def __init__(self, template: Any, config: Any = None, weights: Any = DEFAULT_WEIGHTS, known_pose: np.ndarray | None = None):
        self.config = load_config(config)
        self.template = template if isinstance(template, PreparedShape) else preprocess(template, self.config, cache=self.config.cache.enabled)
        self.weights = weights
        self.known_pose = known_pose
        self.previous: np.ndarray | None = None  # deformed template vertices of the last good frame
        self.previous_index: int | None = None
        self.state: WarmState | None = None  # the warm path's state of the last good frame
        self.state_before: WarmState | None = None  # and of the good frame before it (velocity)
        self._basis: TemplateBasis | None = None
        self.params = warm_fit_params(self.config)
        self._support_planes: list | None = None  # the floor, walls found in an earlier frame (scan.support_planes)
        self._template_flat: tuple[float, float] | None = None

    @property
    def basis(self) -> TemplateBasis:
        """The template's spectral basis for the warm path (built on first use)."""
        if self._basis is None:
            self._basis = template_basis(self.template, self.config.tracking.k_max)
        return self._basis

    @property
    def template_vertices(self) -> np.ndarray:
        return self.template.input_vertices

    @property
    def template_faces(self) -> np.ndarray:
        return self.template.input_faces

    def restore(self, index: int, deformed_template_vertices: np.ndarray) -> None:
        """Resume after frame ``index`` (e.g. from its stored output): the next frame starts from it."""
        deformed = np.asarray(deformed_template_vertices, dtype=np.float64)
        if deformed.shape != self.template_vertices.shape or not np.all(np.isfinite(deformed)):
            raise ValueError(
                f"restored frame {index}: expected finite {self.template_vertices.shape} template vertices, got {deformed.shape}"
            )
        self.previous, self.previous_index = deformed, int(index)
        self.state, self.state_before = None, None

    def reset(self) -> None:
        """Forget the previous frame: the next one is registered from scratch."""
        self.previous = self.previous_index = None
        self.state = self.state_before = None
        self._support_planes = None

    # -- meshed frames (the earlier warm start: Deep Shells refinement on the scan mesh) -----------------
    def _attempt(self, mode: str, scan_mesh: ScanMesh, scan_points: np.ndarray) -> tuple[ScanRegistrationResult, dict]:
        t = time.perf_counter()
        init = None
        if mode == "warm":
            _, init = scipy.spatial.cKDTree(scan_mesh.vertices).query(self.previous)
        result = register_scan_mesh(
            scan_mesh, scan_points, self.template, known_pose=self.known_pose, init_correspondence=init,
            config=self.config, weights=self.weights,
        )
        seconds = time.perf_counter() - t
        record = {"mode": mode, "seconds": seconds, "passes": passes_gates(result.quality, self.config),
                  **{k: v for k, v in result.quality.items() if k != "warnings"}}
        return result, record

    def _next_index(self, index: int | None) -> int:
        return (0 if self.previous_index is None else self.previous_index + 1) if index is None else int(index)

    def track(self, frame: Any, scan_points: np.ndarray | None = None, index: int | None = None, *,
              normals: np.ndarray | None = None, camera_locations: np.ndarray | None = None) -> TrackedFrame:
        """Register the template onto one frame.

        ``frame`` is a bare point cloud — an (n, 3)/(n, 6) array, an ``open3d.geometry.PointCloud`` or an
        object with ``.points`` (see :func:`~ds_registration.tracking.frames.as_cloud`) — and takes the
        warm path after frame 0; or a :class:`~ds_registration.scan.meshing.ScanMesh` with the raw
        ``scan_points``, which takes the meshed warm start."""
        if isinstance(frame, ScanMesh):
            if scan_points is None:
                raise ValueError("a ScanMesh frame needs its raw scan_points")
            return self._track_mesh(frame, np.asarray(scan_points, dtype=np.float64), self._next_index(index))
        return self._track_points(as_cloud(frame, normals, camera_locations), self._next_index(index))

    def track_frames(self, frames: Iterable[Any], start: int = 0) -> Iterator[TrackedFrame]:
        """Track a stream of frames (a list, a generator, a live source), numbered from ``start``;
        yields each :class:`TrackedFrame` as soon as it is done."""
        for i, frame in enumerate(frames, start):
            yield self.track(frame, index=i)

    def _track_mesh(self, scan_mesh: ScanMesh, scan_points: np.ndarray, index: int) -> TrackedFrame:
        tc = self.config.tracking
        warm = tc.warm_start and self.previous is not None
        periodic = warm and tc.reinit_every > 0 and index % tc.reinit_every == 0
        attempts = []
        if warm and not periodic:
            result, record = self._attempt("warm", scan_mesh, scan_points)
            attempts.append(record)
            mode = "warm"
            if not record["passes"]:
                logger.warning("frame %d: the warm start failed the quality gates (%s); registering from scratch",
                               index, _gate_summary(record))
                again, again_record = self._attempt("reinit", scan_mesh, scan_points)
                attempts.append(again_record)
                if _badness(again.quality, self.config) < _badness(result.quality, self.config):
                    result, mode = again, "reinit"
                else:
                    mode = "warm"
        else:
            mode = "periodic" if periodic else "scratch"
            result, record = self._attempt(mode, scan_mesh, scan_points)
            attempts.append(record)
        ok = passes_gates(result.quality, self.config)
        if not ok:
            logger.warning("frame %d: quality below the gates after %d attempt(s) (%s)", index, len(attempts), _gate_summary(attempts[-1]))
        self.previous, self.previous_index = result.deformed_template_vertices, index
        self.state = self.state_before = None
        return TrackedFrame(index, result, mode, ok, float(sum(a["seconds"] for a in attempts)), attempts,
                            result.deformed_template_vertices, result.template_to_scan_point, result.residuals,
                            {k: v for k, v in result.quality.items()}, dict(result.timings))

    # -- bare point clouds: the warm path ---------------------------------------------------------------
    def _scratch(self, cloud, frame: PreparedFrame) -> tuple[dict, ScanRegistrationResult]:
        """Full registration of a point-cloud frame: Poisson meshing, rigid pre-alignment, Deep Shells."""
        try:
            return self._scratch_registration(cloud, frame)
        finally:
            _release_freed_memory()

    def _scratch_registration(self, cloud, frame: PreparedFrame) -> tuple[dict, ScanRegistrationResult]:
        cfg = self.config
        t = time.perf_counter()
        mesh = mesh_point_cloud(cloud.points, cloud.normals, depth=cfg.scan.poisson_depth, density_quantile=cfg.scan.density_quantile,
                                camera_locations=cloud.camera_locations, target_vertices=cfg.remesh.target_vertices, seed=cfg.seed)
        meshing = time.perf_counter() - t
        # Partial views take the partial path, without its completion (scan.partial_completion): as the start of warm frames it
        # cost the one-camera hard recording 5.20 -> 5.89 mean error (worst frame 7.2 -> 9.4) and 6 s a re-initialisation.
        # Nor with the articulated start (scan.partial_articulated): the same recording 5.20 -> 5.49 (worst 7.2 -> 8.4), and
        # the template's rigging (7 s) at frame 0.
        scratch = cfg.replace(scan={"partial_completion": False, "partial_articulated": False})
        result = register_scan_mesh(mesh, cloud.points, self.template, known_pose=self.known_pose, config=scratch, weights=self.weights,
                                    normals=cloud.normals, camera_locations=cloud.camera_locations)
        # Polish the Deep Shells result on the points themselves: the two finest warm levels, a tight cut-off.
        start = state_from_vertices(self.basis, result.deformed_template_vertices)
        polish = dataclasses.replace(self.params, levels=(min(64, self.basis.k_max), self.basis.k_max), iterations=(3, 3),
                                     max_distance_start=self.params.max_distance_start / 4)
        fit = warm_fit(self.basis, frame, start, polish)
        state, deformed, residuals, nearest = fit.state, fit.vertices, fit.residuals, fit.template_to_point
        figures = dict(fit.figures)
        figures["verdict_ok"] = bool(result.quality.get("verdict_ok", True))
        figures["deep_shells"] = {k: v for k, v in result.quality.items() if k != "warnings"}
        timings = {"meshing": meshing, **result.timings, "polish": fit.timings["fit"]}
        return {"state": state, "vertices": deformed, "nearest": nearest, "residuals": residuals,
                "figures": figures, "timings": timings}, result

    def _warm(self, frame: PreparedFrame, prediction: WarmState) -> dict:
        fit = warm_fit(self.basis, frame, prediction, self.params)
        return {"state": fit.state, "vertices": fit.vertices, "nearest": fit.template_to_point, "residuals": fit.residuals,
                "figures": fit.figures, "timings": dict(fit.timings)}

    def _without_support_planes(self, cloud: Cloud) -> Cloud:
        """The frame without the floor and walls (``scan.support_planes``): the planes of an earlier frame while they
        still fit (a static camera: a dot product per plane), else found again (RANSAC, ~0.15 s at 40k points)."""
        if self.config.scan.support_planes != "remove":
            return cloud
        keep = None if self._support_planes is None else planes_still_support(cloud.points, self._support_planes)
        if keep is None:
            if self._template_flat is None:
                self._template_flat = largest_flat_area(self.template_vertices, self.template_faces, seed=self.config.seed)
            found = find_support_planes(cloud.points, None, None, seed=self.config.seed, template_flat=self._template_flat)
            self._support_planes, keep = found.planes, found.keep
        if keep.all():
            return cloud
        if keep.sum() < 10:
            raise ScanError(f"the frame is all floor or wall: {int((~keep).sum())} of its {len(keep)} points lie on support planes")
        kept = np.flatnonzero(keep)
        normals, cameras = rows_kept(kept, len(keep), cloud.normals, cloud.camera_locations)
        return Cloud(cloud.points[kept], normals, cameras, cloud.kept[kept])

    def _track_points(self, cloud, index: int) -> TrackedFrame:
        tc = self.config.tracking
        t0 = time.perf_counter()
        cloud = self._without_support_planes(cloud)
        if self.state is None and self.previous is not None:  # resumed from stored vertices
            self.state = state_from_vertices(self.basis, self.previous)
        warm = tc.warm_start and self.state is not None
        periodic = warm and tc.reinit_every > 0 and index % tc.reinit_every == 0
        prediction = extrapolate(self.basis, self.state, self.state_before, tc.velocity_gain) if warm else None
        reference = self.basis.deform(prediction) if prediction is not None else None
        frame = prepare_frame(self.basis, cloud.points, None if tc.normals == "estimate" else cloud.normals, self.params,
                              reference=reference, camera_locations=cloud.camera_locations)
        attempts, result, kept = [], None, None

        def record(mode: str, attempt: dict, seconds: float) -> dict:
            figures = {k: v for k, v in attempt["figures"].items()}
            return {"mode": mode, "seconds": seconds, "passes": passes_warm_gates(figures, self.config), **figures}

        if warm and not periodic:
            t = time.perf_counter()
            kept = self._warm(frame, prediction)
            attempts.append(record("warm", kept, time.perf_counter() - t + frame.seconds))
            mode = "warm"
            if not attempts[-1]["passes"]:
                logger.warning("frame %d: the warm fit failed the quality gates (%s); registering from scratch",
                               index, _warm_summary(attempts[-1]))
                t = time.perf_counter()
                try:
                    again, again_result = self._scratch(cloud, frame)
                except (ScanError, ValueError) as exc:  # nothing to register (another object, clutter): the frame stays flagged
                    logger.warning("frame %d: the from-scratch registration failed too: %s", index, exc)
                    attempts.append({"mode": "reinit", "seconds": time.perf_counter() - t, "passes": False, "error": str(exc)})
                else:
                    attempts.append(record("reinit", again, time.perf_counter() - t))
                    if _warm_badness(again["figures"], self.config) < _warm_badness(kept["figures"], self.config):
                        kept, result, mode = again, again_result, "reinit"
        else:
            mode = "periodic" if periodic else "scratch"
            t = time.perf_counter()
            kept, result = self._scratch(cloud, frame)
            attempts.append(record(mode, kept, time.perf_counter() - t + frame.seconds))
        ok = passes_warm_gates(kept["figures"], self.config)
        covers = kept["figures"]["explained_fraction"] >= tc.min_explained and kept["figures"].get("verdict_ok", True)
        if ok:
            # The geometry is always the rest template deformed anew; a good frame's state is the next start.
            self.state_before = self.state if mode == "warm" else None
            self.state, self.previous = kept["state"], kept["vertices"]
        elif covers:
            # It covers the frame but fails a shape gate: a better start than an older frame, without its velocity.
            logger.warning("frame %d: quality below the gates after %d attempt(s) (%s); the next frame starts from it, "
                           "without velocity", index, len(attempts), _warm_summary(attempts[-1]))
            self.state, self.state_before, self.previous = kept["state"], None, kept["vertices"]
        else:
            logger.warning("frame %d: quality below the gates after %d attempt(s) (%s); the next frame starts from the last good one",
                           index, len(attempts), _warm_summary(attempts[-1]))
            self.state_before = None
        self.previous_index = index  # the last frame seen; the state is that of the last good one
        seconds = time.perf_counter() - t0
        quality = {**kept["figures"], "ok": ok}
        timings = {**kept["timings"], "tracking": seconds}
        return TrackedFrame(index, result, mode, ok, seconds, attempts, kept["vertices"], cloud.kept[kept["nearest"]],
                            kept["residuals"], quality, timings)


def _gate_summary(record: dict) -> str:
    verdict = "" if record.get("verdict_ok", True) else "verdict not ok, "
    return (f"{verdict}fitness {record['fitness']:.2f}, residual {record['residual_median_over_sqrt_area']:.4f}, "
            f"cycle {record['cycle_error_mean_over_sqrt_area']:.4f}, stretched edges {record['stretched_edge_fraction']:.3f}")


def _warm_summary(record: dict) -> str:
    verdict = "" if record.get("verdict_ok", True) else "verdict not ok, "
    return (f"{verdict}explained {record['explained_fraction']:.2f}, point residual {record['point_residual_median_over_sqrt_area']:.4f}, "
            f"stretched edges {record['stretched_edge_fraction']:.3f}, folded faces {record['folded_face_fraction']:.3f}")
