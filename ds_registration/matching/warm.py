"""Warm start (tracking): a given correspondence replaces the global step."""

from __future__ import annotations

import numpy as np
import torch

from ds_registration.config import Config
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.matching.inputs import eigenpairs_needed, shape_features, spectral_shape
from ds_registration.matching.result import follow_nearest_kept
from ds_registration.matching.sinkhorn import sinkhorn, squared_distances

__all__ = ["prior_plan", "warm_start_plan"]


def warm_start_plan(px: PreparedShape, py: PreparedShape, init_correspondence, cfg: Config, model=None):
    """Tracking's warm start: the given pairs replace the rigid search and the choice of initialisation.

    Returns ``(x, y, plan, rotation, translation)``: the torch views (the source placed rigidly), the initial
    transport plan, and the rigid motion applied to the normalised source.

    The source is placed by the Procrustes fit of the pairs; the initial plan is Sinkhorn on the feature
    distances plus ``matching.warm_prior_weight`` times the (mean-normalised) squared distance between
    each source vertex's given partner and every target vertex; the OT shells and the refinement then
    run as in the full pipeline. Measured on the walk recording (frames 3 and 12, correspondence error
    in cm, scratch 1.82 / 2.04): refining straight from the previous frame's hard pairs 1.98 / 2.24 (its
    errors carry over), the positions alone as the cost 2.2, features + positions with weight 2:
    1.73 / 2.06.
    """
    init_map = np.asarray(init_correspondence)
    if init_map.shape != (px.input_vertices.shape[0],) or not np.issubdtype(init_map.dtype, np.integer):
        raise ValueError(f"init_correspondence must be ({px.input_vertices.shape[0]},) integer target vertex ids, got {init_map.shape} {init_map.dtype}")
    if init_map.min() < 0 or init_map.max() >= py.input_vertices.shape[0]:
        raise ValueError(f"init_correspondence has target ids outside 0..{py.input_vertices.shape[0] - 1}")
    mc = cfg.matching
    partner = follow_nearest_kept(py.input_vertices, py.report.vertex_map)[init_map[px.report.vertex_map]]
    rotation, translation = weighted_kabsch(px.vertices, py.vertices[partner], px.mass)
    k_needed = eigenpairs_needed(cfg)
    x = spectral_shape(px, k_needed, mc.max_points, cfg.seed)
    y = spectral_shape(py, k_needed, mc.max_points, cfg.seed + 1)
    x.vertices = torch.as_tensor(px.vertices @ rotation.T + translation, dtype=x.vertices.dtype)
    with torch.no_grad():
        fx, fy = shape_features(px, cfg, model), shape_features(py, cfg, model)
        plan = prior_plan(x, y, fx, fy, py.vertices[partner], cfg)
    return x, y, plan, rotation, translation


def prior_plan(x, y, fx, fy, predicted: np.ndarray, cfg: Config):
    """Sinkhorn on the (mean-normalised) feature distances plus ``matching.warm_prior_weight`` times the
    (mean-normalised) squared distance between each source vertex's predicted position on the target,
    ``predicted`` (n_source, 3), and every target vertex: a plan that follows given pairs where the features allow."""
    mc = cfg.matching
    area = mc.marginals == "area"
    cost = squared_distances(torch.as_tensor(fx, dtype=torch.float32)[x.idx()], torch.as_tensor(fy, dtype=torch.float32)[y.idx()])
    cost.div_(cost.mean().clamp_min(1e-30))
    predicted = torch.as_tensor(predicted, dtype=torch.float32)
    prior = squared_distances(predicted[x.idx()], y.vertices[y.idx()])
    cost.add_(prior.mul_(mc.warm_prior_weight / prior.mean().clamp_min(1e-30)))
    del prior
    plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, x.weights(area), y.weights(area))
    del cost
    return plan
