"""Deformable tracking: one template followed through the frames of a recording.

Frame 0 is registered from scratch (:func:`~ds_registration.scan.pipeline.register_scan_mesh`: rigid
pre-alignment, feature matching, OT shells, refinement). Every later frame starts from the previous
result: each template vertex is paired with the scan vertex nearest to where it was last seen, and
only the hard refinement runs (the feature matching, the OT stage and the rigid search are skipped).

Drift control: the shape is never chained — every frame deforms the *rest* template anew, so the
geometry cannot accumulate error; only the starting pairs come from the past. A frame whose result
fails the quality gates (``tracking.min_fitness``, ``max_residual``, ``max_cycle_error``,
``max_stretched_edges``; the cycle error measures how far template → scan → template moves a vertex,
which grows when the map slides, and the stretched-edge fraction catches a limb matched to the wrong
part of the scan, which tears the template while its residuals stay small)
is registered again from scratch, and the better of the two results is kept; ``reinit_every`` forces
a from-scratch frame periodically. Every frame carries its mode and a quality flag.

    tracker = DeformableTracker(template_mesh, config=cfg)
    for points in frames:
        scan_mesh = mesh_point_cloud(points, ...)
        frame = tracker.track(scan_mesh, points)
        frame.result.deformed_template_vertices, frame.mode, frame.quality_ok
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import scipy.spatial

from ds_registration.display import CompactRepr
from ds_registration.matching.weights import DEFAULT_WEIGHTS
from ds_registration.config import Config, load_config
from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.scan.meshing import ScanMesh
from ds_registration.scan.pipeline import ScanRegistrationResult, register_scan_mesh

logger = logging.getLogger(__name__)

__all__ = ["TrackedFrame", "DeformableTracker", "passes_gates"]


@dataclasses.dataclass(repr=False)
class TrackedFrame(CompactRepr):
    """One tracked frame.

    Attributes
    ----------
    index : int
        Frame index.
    result : ScanRegistrationResult
        The kept registration (template deformed onto this frame's scan).
    mode : str
        ``"scratch"`` (first frame, or warm start off), ``"warm"`` (from the previous result),
        ``"reinit"`` (the warm result failed a gate and was registered again from scratch), or
        ``"periodic"`` (a forced from-scratch frame, ``tracking.reinit_every``).
    quality_ok : bool
        The kept result passes every gate.
    seconds : float
        Wall time of the registration (meshing excluded), all attempts included.
    attempts : list of dict
        Mode, seconds and quality of each attempt (a re-initialised frame has two).
    """

    index: int
    result: ScanRegistrationResult
    mode: str
    quality_ok: bool
    seconds: float
    attempts: list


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
        self.previous: np.ndarray | None = None  # deformed template vertices of the last frame
        self.previous_index: int | None = None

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

    def reset(self) -> None:
        """Forget the previous frame: the next one is registered from scratch."""
        self.previous = self.previous_index = None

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

    def track(self, scan_mesh: ScanMesh, scan_points: np.ndarray, index: int | None = None) -> TrackedFrame:
        """Register the template onto one frame's scan mesh (``scan_points``: the raw points)."""
        tc = self.config.tracking
        index = (0 if self.previous_index is None else self.previous_index + 1) if index is None else int(index)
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
        return TrackedFrame(index, result, mode, ok, float(sum(a["seconds"] for a in attempts)), attempts)


def _gate_summary(record: dict) -> str:
    verdict = "" if record.get("verdict_ok", True) else "verdict not ok, "
    return (f"{verdict}fitness {record['fitness']:.2f}, residual {record['residual_median_over_sqrt_area']:.4f}, "
            f"cycle {record['cycle_error_mean_over_sqrt_area']:.4f}, stretched edges {record['stretched_edge_fraction']:.3f}")
