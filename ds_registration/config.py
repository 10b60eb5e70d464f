"""Typed, immutable configuration; every constant of the method with its source.

The defaults live here, in code; ``configs/default.yaml`` writes the same values out with a comment per
key (a test keeps the two equal). :func:`load_config` reads YAML with ``yaml.safe_load`` and rejects an
unknown key or a value of the wrong type with a :class:`ConfigError` naming the dotted key.

Units: "textbook" Laplacian convention, w_ij = ½(cot α + cot β). The Deep Shells reference uses twice
that, so its eigenvalue-valued constants are halved here (see METHOD.md §1–2).
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, Mapping

import yaml

__all__ = [
    "ConfigError",
    "PreprocessConfig",
    "CacheConfig",
    "FeatureConfig",
    "MatchingConfig",
    "RefinementConfig",
    "QualityConfig",
    "AdaptationConfig",
    "TrackingConfig",
    "RemeshConfig",
    "ScanConfig",
    "Config",
    "load_config",
    "config_to_dict",
    "coerce_value",
]


class ConfigError(ValueError):
    """An unknown key, a value of the wrong type, or an out-of-range value in a configuration."""


@dataclasses.dataclass(frozen=True)
class PreprocessConfig:
    target_area: float = 0.44  # reference code; the paper says sqrt(area) = 2/3
    num_eigenpairs: int = 510  # reference: refinement to k = 499 needs k + 8 eigenfunctions
    eigensolver: str = "sliced"  # "sliced" (fast, exact) or "eigsh" (plain scipy shift-invert)
    shot_radius: float = 0.05  # SHOT support radius as a fraction of sqrt(total area) (reference)
    shot_min_neighbours: int = 5  # fewer neighbours: zero descriptor (reference)
    shot_lrf_weight: str = "linear"  # "linear" (r - d, published SHOT) or "reference_quirk" (r - d^2)
    shot_area_weighted: bool = True  # weight neighbours by vertex area (robust to sampling density); reference: counts
    on_components: str = "largest"  # several connected components: "largest", "fail" or "keep"
    on_non_manifold: str = "warn"  # edges shared by > 2 faces: "warn" or "fail"

    def validate(self):
        _positive(self, "target_area", "num_eigenpairs", "shot_radius", "shot_min_neighbours")
        _choice(self, "eigensolver", ("sliced", "eigsh"))
        _choice(self, "shot_lrf_weight", ("linear", "reference_quirk"))
        _choice(self, "on_components", ("largest", "fail", "keep"))
        _choice(self, "on_non_manifold", ("warn", "fail"))


@dataclasses.dataclass(frozen=True)
class CacheConfig:
    enabled: bool = True
    directory: str = ""  # "" = $DS_REGISTRATION_CACHE, else ~/.cache/ds_registration
    # Least recently used entries are deleted once the preprocessing entries pass this size (0: no limit). A scan
    # registration writes one or two entries of ~20 MB (5000 vertices): unbounded, a scanning workflow fills the disk.
    max_gigabytes: float = 10.0

    def validate(self):
        if not (isinstance(self.max_gigabytes, (int, float)) and math.isfinite(self.max_gigabytes) and self.max_gigabytes >= 0):
            raise ConfigError(f"cache.max_gigabytes must be a non-negative number (0: no limit), got {self.max_gigabytes!r}")

    def resolved_directory(self) -> Path:
        if self.directory:
            return Path(self.directory).expanduser()
        env = os.environ.get("DS_REGISTRATION_CACHE")
        if env:
            return Path(env).expanduser()
        return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ds_registration"


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    num_eigenpairs: int = 200  # spectral basis of the feature filter (reference)
    num_cosines: int = 16  # cosine terms j = 0..15 of the spectral filter (reference)
    out_channels: int = 120  # output feature dimension (reference)
    frequency_range: float = 2.5e4  # T in textbook units (reference 5e4 in 2x units; paper 2e4)
    nonlinearity: bool = False  # reference: none; paper: a nonlinearity h
    untrained: str = "shot_spectral"  # features without weights: "shot_spectral", "shot" or "wks"

    def validate(self):
        _positive(self, "num_eigenpairs", "num_cosines", "out_channels", "frequency_range")
        _choice(self, "untrained", ("shot_spectral", "shot", "wks"))


@dataclasses.dataclass(frozen=True)
class MatchingConfig:
    schedule: tuple[int, ...] = (6, 7, 8, 10, 12, 14, 17, 21)  # OT-shell levels k (reference training)
    test_schedule: tuple[int, ...] = (6,)  # OT-shell levels at test time (reference: one level at k = 6)
    init_xyz_weights: tuple[float, ...] = (0.0, 0.5)  # candidate weights of coarse geometry in the initial matching
    warm_prior_weight: float = 2.0  # warm start (tracking): weight of the given pairs' positions in the initial cost
    selection_points: int = 1500  # subsample on which the candidates' OT-shells energies are compared
    rigid_alignment: str = "search"  # "search" (candidate poses, any relative pose), "features" (one feature-guided pose) or "none" (poses aligned)
    prune_margin: float = 0.25  # global search: candidates whose initial feature cost exceeds the best by this (relative) are dropped
    finalists: int = 4  # global search: the best starts of different basins run to the end; the features decide
    runoff_points: int = 2500  # the finalists' initial plan and OT level run on this many farthest points (refinement: all)
    runoff_k: int = 60  # the finalists race through the refinement up to this k; only the winner goes on to refinement.k_max
    half_fusion: bool = True  # try the winner with half of the body from a disagreeing runner-up (matching/fusion.py)
    turned_half_repair: bool = True  # a map whose feature-cost ratio exceeds turned_half_ratio (human set): try each half of the source turned round (matching/fusion.py)
    turned_half_ratio: float = 1.4  # the repair's trigger; right maps of people reach 1.60, turned parts 1.46-1.78 (decimated meshings: 1.46-1.48; the verdict's limit: quality.max_feature_cost_ratio)
    turned_half_margin: float = 0.05  # below the verdict's ratio limit, a repaired map must agree this much better with the features (relative)
    fusion_agreement: float = 0.8  # runners-up whose map agrees with the winner's on more of the area are not tried
    fusion_margin: float = 0.1  # a fused map replaces the winner when its feature cost is lower by this (relative)
    fusion_runoff_margin: float = 0.06  # tried only when the run-off's winner leads by less (near-tied basins); 1 = always
    reanchor_keep: tuple[float, ...] = (0.5, 0.7)  # re-anchoring (matching/reanchor.py): one race per fraction of the most consistent landmarks kept as anchors; () = off
    reanchor_landmarks: int = 64  # farthest-point landmarks of the re-anchoring
    reanchor_points: int = 1000  # the re-anchored races' plan and OT level run on this many farthest points (refinement: all)
    reanchor_margin: float = 0.0  # the re-anchored map replaces the winner when its feature cost is lower by this (relative)
    reanchor_judge: str = "descriptors"  # the repairs' maps compared by the low-passed SHOT (sessions 31-32: it keeps the side the trained features lose), or by the learned features ("features")
    limb_swaps: int = 4  # limb-swap races (matching/limb_swap.py): this many twin pairs of extremities raced exchanged; 0 = off
    limb_swap_weights: str = "animals"  # "animals": with the shipped animal set only (people's limbs: the re-anchoring); "any"
    second_feature_set: bool = True  # a shipped set with a second feature file (animals): register with each, keep the map with fewer stretched edges
    upright_rescue_weight: float = 60.0  # no finalist keeps orientation: the feature-guided pose races again, its coarse geometry weighted this much; 0 = off
    sigma: float = 0.1  # reference: log K = -D / (2 sigma^2) with D normalised by its mean
    sinkhorn_iterations: int = 3  # reference: 3 row/column projections (paper: 10)
    feature_sinkhorn_iterations: int = 10  # initial feature matching
    marginals: str = "area"  # "uniform" (reference) or "area" (paper; robust to vertex density)
    fac_spec: float = 0.30  # spectral channel weight in the OT stage (reference)
    fac_norm: float = 0.025  # normal channel weight in the OT stage (reference)
    ridge: float = 1e-6  # Tikhonov ridge on the stacked least squares (reference: none, float32)
    max_points: int = 6000  # farthest-point subsample above this many vertices (reference)
    memory_budget_mb: float = 512.0  # bound on the dense OT kernel; rows are chunked above it

    def validate(self):
        _positive(self, "sigma", "warm_prior_weight", "selection_points", "sinkhorn_iterations", "feature_sinkhorn_iterations", "max_points", "memory_budget_mb")
        _choice(self, "marginals", ("uniform", "area"))
        _choice(self, "rigid_alignment", ("search", "features", "none"))
        _positive(self, "prune_margin", "finalists", "runoff_k", "runoff_points", "turned_half_ratio")
        if not 0.0 <= self.turned_half_margin < 1.0:
            raise ConfigError(f"matching.turned_half_margin must lie in [0, 1), got {self.turned_half_margin}")
        if not 0.0 <= self.fusion_agreement <= 1.0 or not 0.0 <= self.fusion_margin < 1.0 or self.fusion_runoff_margin < 0.0:
            raise ConfigError(f"matching.fusion_agreement must lie in [0, 1], matching.fusion_margin in [0, 1) and "
                              f"matching.fusion_runoff_margin be >= 0, got {self.fusion_agreement}, {self.fusion_margin} "
                              f"and {self.fusion_runoff_margin}")
        if self.upright_rescue_weight < 0.0:
            raise ConfigError(f"matching.upright_rescue_weight must be >= 0 (0 = off), got {self.upright_rescue_weight}")
        if self.limb_swaps < 0:
            raise ConfigError(f"matching.limb_swaps must be >= 0 (0: off), got {self.limb_swaps}")
        _choice(self, "limb_swap_weights", ("animals", "any"))
        if self.reanchor_points < 100:
            raise ConfigError(f"matching.reanchor_points must be at least 100, got {self.reanchor_points}")
        _choice(self, "reanchor_judge", ("features", "descriptors"))
        if any(not 0.0 < keep <= 1.0 for keep in self.reanchor_keep) or self.reanchor_margin < 0.0 or self.reanchor_landmarks < 4:
            raise ConfigError(f"matching.reanchor_keep must list fractions in (0, 1], matching.reanchor_margin be >= 0 and "
                              f"matching.reanchor_landmarks >= 4, got {list(self.reanchor_keep)}, {self.reanchor_margin} "
                              f"and {self.reanchor_landmarks}")
        for name in ("schedule", "test_schedule"):
            ks = list(getattr(self, name))
            if not ks or any(k < 2 for k in ks) or ks != sorted(ks):
                raise ConfigError(f"matching.{name} must be an ascending list of ints >= 2, got {ks}")
        if not self.init_xyz_weights or min(self.init_xyz_weights) < 0:
            raise ConfigError(f"matching.init_xyz_weights must be a non-empty list of weights >= 0, got {list(self.init_xyz_weights)}")


@dataclasses.dataclass(frozen=True)
class QualityConfig:
    min_chirality: float = 0.75  # below: the map reverses orientation on over 12 % of the surface (mirrored body or limbs)
    max_stretched_edges: float = 0.1  # above this fraction of source edges stretched > 2x: torn (wrong parts matched)
    max_cycle_error: float = 0.1  # above this mean source -> target -> source distance / sqrt(area): inconsistent maps
    max_stretched_region: float = 0.09  # above this area fraction in one connected patch of edges stretched > 1.5x: a part slid or torn (right maps: people <= 0.065, SMAL_r validation pairs <= 0.059)
    max_animal_stretched_region: float = 0.2  # the same with the animal set: species' proportions differ (76 SMAL_r pairs: right maps <= 0.16; no failure above 10 flagged by it alone)
    max_short_seam: float = 0.3  # animal set: above this length (over sqrt(area)) of source edges whose images land > 0.10 sqrt(area) apart: a leg on its twin (SMAL_r right maps <= 0.23, such swaps 0.21-0.56; not for point-cloud scans, whose Poisson meshes join touching parts)
    max_torn_seam: float = 0.05  # above this length (over sqrt(area)) of source edges whose images land > 0.15 sqrt(area) apart: the map jumps along a seam (a half turned round; right maps: 0, one 0.015)
    max_feature_cost: float = 0.6  # above this fraction of chance: the descriptors barely tell the parts apart, the global pose is a guess (right maps: people <= 0.27, animals <= 0.45)
    min_global_margin: float = 0.0  # below this relative feature-cost margin of the map over the best other start that keeps orientation as it does: ambiguous pose
    max_feature_cost_ratio: float = 1.65  # with the shipped human set: above, the map agrees with the features far worse than the best initial plan (right maps <= 1.61)
    min_basin_margin: float = 0.0  # > 0: the best start of another basin must end this much worse by the features (relative; off: 12 % false alarms at 2500 vertices)
    min_rescue_margin: float = 0.05  # a map of the upright rescue (every start mirrored) must beat the mirrored runner-up by this
    min_limb_swap_margin: float = -0.01  # the other reading of twin limbs (matching/limb_swap.py) may agree better with the features by at most this (relative)
    # Partial scans (scan/partial.py): the winning fit's score must beat another basin's by this fraction, the
    # deformed template must explain this fraction of the scan's points, and (human set) its own descriptors must agree
    # with the template's within this fraction of chance.
    min_partial_margin: float = 0.05
    min_explained_fraction: float = 0.84
    max_partial_feature_cost: float = 0.20

    def validate(self):
        _positive(self, "max_stretched_edges", "max_stretched_region", "max_animal_stretched_region", "max_torn_seam", "max_short_seam", "max_cycle_error", "max_feature_cost",
                  "max_feature_cost_ratio")
        if not -1.0 <= self.min_chirality <= 1.0:
            raise ConfigError(f"quality.min_chirality must lie in [-1, 1], got {self.min_chirality}")


@dataclasses.dataclass(frozen=True)
class RefinementConfig:
    enabled: bool = True
    levels: int = 40  # hard-assignment shells levels (reference)
    k_min: int = 6  # first level (reference)
    k_max: int = 499  # last level; needs k_max + 8 eigenpairs (reference; paper: 500)
    fac_spec: float = 0.25  # spectral channel weight in the refinement (reference)
    fac_norm: float = 0.04  # normal channel weight in the refinement (reference)
    exact_search_max_k: int = 6  # exact nearest neighbours up to this k; above, search the partner's neighbourhood
    local_candidates: int = 24  # surface neighbours searched per point above exact_search_max_k
    final_transport: float = 0.25  # the last level's pairs by transport over the candidates at this temperature (0: nearest)

    def validate(self):
        _positive(self, "levels", "k_min", "k_max", "exact_search_max_k", "local_candidates")
        if self.final_transport < 0:
            raise ConfigError(f"refinement.final_transport must be >= 0 (0: nearest neighbours), got {self.final_transport}")
        if self.k_min > self.k_max:
            raise ConfigError(f"refinement.k_min ({self.k_min}) must not exceed refinement.k_max ({self.k_max})")


@dataclasses.dataclass(frozen=True)
class RemeshConfig:
    target_vertices: int = 5000  # one unified resolution for scans and templates
    irregular_inputs: bool = False  # remesh irregularly sampled inputs internally, maps carried back (see README)
    anisotropy_threshold: float = 3.0  # ratio of 90th to 10th percentile vertex area that counts as irregular
    # Holes of at least this many boundary edges are closed (a fan to the centroid) before matching, maps carried back;
    # 0 = never. The benchmark meshes' own loops have at most 4 edges (docs/global_matching.md, session 20).
    min_hole_edges: int = 12

    def validate(self):
        _positive(self, "target_vertices", "anisotropy_threshold")
        if self.min_hole_edges < 0 or self.min_hole_edges in (1, 2):
            raise ConfigError(f"remesh.min_hole_edges must be 0 (never) or at least 3, got {self.min_hole_edges}")


@dataclasses.dataclass(frozen=True)
class ScanConfig:
    poisson_depth: int = 8  # Open3D Poisson octree depth: 2^depth cells across the object
    density_quantile: float = 0.02  # lowest-density Poisson vertices trimmed (open parts of the scan)
    prealign: str = "ransac"  # template-to-scan rigid step: "ransac" (FPFH), "fgr", or "none" (poses known)
    min_overlap: float = 0.5  # fraction of the aligned template that must lie near the scan
    partial: str = "auto"  # "auto": a scan seen from one side (scan mesh vector area / area > 0.15) takes the partial path; "always", "never"
    # Vertices of the mesh a point-cloud scan is Poisson-meshed and remeshed to for registration (register, batch, the
    # meshing node); a mesh given as the scan, the tracker's frames and training shapes use remesh.target_vertices.
    # 8000 against 5000: 16 FAUST_r scans 2.51 -> 2.31 (docs/global_matching.md, sessions 16-17).
    mesh_vertices: int = 8000
    # "remove": a point cloud loses the planes far flatter than the template (floor, walls, a table) before meshing
    # (scan/background.py); "keep": a flat object, or a scan already cropped.
    support_planes: str = "remove"
    # A partial scan seen from one side (or with known cameras) is completed by the partial fit's template where no
    # camera saw it and registered again by the complete path (scan/completion.py); false: the partial fit alone.
    partial_completion: bool = True
    # A partial scan's fit first turns the template's limbs about their joints onto the scan (scan/articulated.py; the
    # template rigged from the shipped CC0 body, with the human weights only); false: from rigid poses alone.
    partial_articulated: bool = True

    def validate(self):
        if self.mesh_vertices < 100:
            raise ConfigError(f"scan.mesh_vertices must be at least 100, got {self.mesh_vertices}")
        if not 5 <= self.poisson_depth <= 12:
            raise ConfigError(f"scan.poisson_depth must be in 5..12, got {self.poisson_depth}")
        if not 0 <= self.density_quantile < 1:
            raise ConfigError(f"scan.density_quantile must be in [0, 1), got {self.density_quantile}")
        if not 0 <= self.min_overlap <= 1:
            raise ConfigError(f"scan.min_overlap must be in [0, 1], got {self.min_overlap}")
        _choice(self, "prealign", ("ransac", "fgr", "none"))
        _choice(self, "partial", ("auto", "always", "never"))
        _choice(self, "support_planes", ("remove", "keep"))


@dataclasses.dataclass(frozen=True)
class AdaptationConfig:
    steps: int = 0  # test-time adaptation: Adam steps of the unsupervised loss on the input pair (0 = off)
    learning_rate: float = 1e-4  # Adam step size of the adaptation
    samples: int = 1000  # vertices drawn per shape per step

    def validate(self):
        if self.steps < 0:
            raise ConfigError(f"adaptation.steps must be >= 0, got {self.steps}")
        _positive(self, "learning_rate", "samples")


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    warm_start: bool = True  # start each frame from the previous result; false: every frame from scratch
    reinit_every: int = 0  # also register from scratch every N frames (0: only when quality drops)
    min_fitness: float = 0.8  # below this fraction of template vertices near the scan, re-initialise
    max_residual: float = 0.02  # above this median residual / sqrt(scan area), re-initialise
    max_cycle_error: float = 0.05  # above this mean template->scan->template error / sqrt(area), re-initialise
    max_stretched_edges: float = 0.03  # above this fraction of template edges stretched > 2x, re-initialise
    # Point-cloud frames: the warm path (matching/basis_icp.py), the template deformed in its own basis
    k_max: int = 500  # finest spectral resolution of the warm fit (template eigenvectors)
    velocity_gain: float = 1.0  # constant-velocity prediction of the next state, damped (0: start from the last state)
    normals: str = "auto"  # "auto": the cloud's own normals when it has them, else Open3D's; "estimate": always Open3D's
    normal_weight: float = 0.1  # weight of the normals in the matching space, x sqrt(template area)
    smoothness: float = 0.05  # damping of the high frequencies of the deformation
    prior_weight: float = 0.0  # pull of the predicted coefficients (0: none)
    max_distance_start: float = 0.2  # robust cut-off of the first iteration, x sqrt(template area)
    max_distance_end: float = 0.02  # robust cut-off of the last iteration, x sqrt(template area)
    backward_points: int = 4000  # frame points voting for template vertices per iteration (more: slower, a little more accurate)
    query_eps: float = 0.5  # warm fit's nearest neighbours within (1 + eps) of the nearest (0: exact; measured: 17 % faster, error +0.03)
    min_explained: float = 0.85  # re-initialise below this fraction of frame points on the deformed template
    max_point_residual: float = 0.005  # re-initialise above this median point-to-template distance / sqrt(area)
    max_folded_faces: float = 0.08  # re-initialise above this fraction of template faces folded over
    max_torn_edges: float = 0.08  # re-initialise above this fraction of template edges stretched > 2x (another body shape stretches some)

    def validate(self):
        if self.reinit_every < 0:
            raise ConfigError(f"tracking.reinit_every must be >= 0, got {self.reinit_every}")
        if not 0 <= self.min_fitness <= 1:
            raise ConfigError(f"tracking.min_fitness must be in [0, 1], got {self.min_fitness}")
        _positive(self, "max_residual", "max_cycle_error", "max_stretched_edges", "k_max", "normal_weight", "max_distance_start",
                  "max_distance_end", "max_point_residual", "max_folded_faces", "max_torn_edges")
        if self.k_max < 8:
            raise ConfigError(f"tracking.k_max must be >= 8, got {self.k_max}")
        if not 0 <= self.velocity_gain <= 1 or not 0 <= self.min_explained <= 1:
            raise ConfigError("tracking.velocity_gain and tracking.min_explained must be in [0, 1]")
        if self.smoothness < 0 or self.prior_weight < 0 or self.query_eps < 0:
            raise ConfigError("tracking.smoothness, tracking.prior_weight and tracking.query_eps must be >= 0")
        if self.backward_points < 1:
            raise ConfigError(f"tracking.backward_points must be >= 1, got {self.backward_points}")
        _choice(self, "normals", ("auto", "estimate"))


@dataclasses.dataclass(frozen=True)
class Config:
    preprocess: PreprocessConfig = PreprocessConfig()
    cache: CacheConfig = CacheConfig()
    features: FeatureConfig = FeatureConfig()
    matching: MatchingConfig = MatchingConfig()
    refinement: RefinementConfig = RefinementConfig()
    quality: QualityConfig = QualityConfig()
    remesh: RemeshConfig = RemeshConfig()
    scan: ScanConfig = ScanConfig()
    adaptation: AdaptationConfig = AdaptationConfig()
    tracking: TrackingConfig = TrackingConfig()
    seed: int = 0  # every random choice (subsampling, ARPACK start vectors) derives from it

    def validate(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if hasattr(value, "validate"):
                value.validate()
        if self.refinement.enabled and self.refinement.k_max + 8 > self.preprocess.num_eigenpairs:
            raise ConfigError(
                f"refinement.k_max + 8 = {self.refinement.k_max + 8} exceeds preprocess.num_eigenpairs = "
                f"{self.preprocess.num_eigenpairs}"
            )
        if self.features.num_eigenpairs > self.preprocess.num_eigenpairs:
            raise ConfigError("features.num_eigenpairs exceeds preprocess.num_eigenpairs")
        return self

    def replace(self, **sections: Mapping[str, Any]) -> "Config":
        """A copy with some values changed: ``cfg.replace(matching={"sigma": 0.2})``."""
        merged = config_to_dict(self)
        for section, values in sections.items():
            if isinstance(values, Mapping):
                if section not in merged or not isinstance(merged[section], dict):
                    raise ConfigError(f"unknown configuration section {section!r}")
                merged[section].update(values)
            else:
                merged[section] = values
        return _build(Config, merged, "")


def _positive(obj, *names):
    for name in names:
        if not getattr(obj, name) > 0:
            raise ConfigError(f"{_section(obj)}.{name} must be positive, got {getattr(obj, name)!r}")


def _choice(obj, name, choices):
    if getattr(obj, name) not in choices:
        raise ConfigError(f"{_section(obj)}.{name} must be one of {list(choices)}, got {getattr(obj, name)!r}")


def _section(obj) -> str:
    for field in dataclasses.fields(Config):
        if field.type in (type(obj).__name__, type(obj)):
            return field.name
    return type(obj).__name__


def coerce_value(value: Any, annotation: Any, key: str) -> Any:
    origin = typing.get_origin(annotation)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if origin is tuple:
        (item_type, _ellipsis) = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        return tuple(coerce_value(v, item_type, f"{key}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} must be a mapping of settings, got {value!r}")
        return _build(annotation, value, key)
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{key}: union types are not supported in configs")
    raise ConfigError(f"{key}: unsupported annotation {annotation!r}")


def _build(cls, values: Mapping[str, Any], prefix: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        where = f" in {prefix}" if prefix else ""
        raise ConfigError(f"unknown configuration key {'.'.join(filter(None, [prefix, unknown[0]]))!r}{where}; known: {sorted(names)}")
    kwargs = {name: coerce_value(value, hints[name], f"{prefix}.{name}" if prefix else name) for name, value in values.items()}
    obj = cls(**kwargs)
    if hasattr(obj, "validate"):
        obj.validate()
    return obj


def load_config(source: "str | os.PathLike | Mapping[str, Any] | Config | None" = None) -> Config:
    """Build a :class:`Config` from a YAML file, a mapping, an existing config, or ``None`` (defaults).

    Keys left out keep their defaults. Raises :class:`ConfigError` naming the first bad key.
    """
    if source is None:
        return Config().validate()
    if isinstance(source, Config):
        return source.validate()
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"{path}: configuration file not found")
        with open(path, encoding="utf-8") as fh:
            try:
                data = yaml.safe_load(fh)
            except yaml.YAMLError as exc:
                raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
        data = {} if data is None else data
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: the top level must be a mapping of sections")
        return _build(Config, data, "")
    if isinstance(source, Mapping):
        return _build(Config, source, "")
    raise ConfigError(f"cannot build a configuration from {type(source).__name__}")


def config_to_dict(config: Any) -> dict:
    """Plain nested dict (lists for tuples), suitable for YAML/JSON and for hashing."""
    out = dataclasses.asdict(config)

    def fix(value):
        if isinstance(value, dict):
            return {k: fix(v) for k, v in value.items()}
        if isinstance(value, tuple):
            return [fix(v) for v in value]
        return value

    return fix(out)
