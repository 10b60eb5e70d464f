"""Irregularly sampled inputs: matched through a remeshed stand-in, the result carried back to their vertices."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import scipy.spatial

from ds_registration.display import CompactRepr
from ds_registration.config import Config
from ds_registration.geometry.preprocess import PreparedShape, check_size
from ds_registration.geometry.holes import fill_holes
from ds_registration.geometry.remesh import remesh, sampling_irregularity, surface_barycentric, transfer_map
from ds_registration.geometry.shape import as_shape, mesh_arrays
from ds_registration.matching.result import DeepShellsResult

logger = logging.getLogger(__name__)


__all__ = ['StandIn', 'regularise_input', 'carry_back']


@dataclasses.dataclass(repr=False)
class StandIn(CompactRepr):
    """How a remeshed stand-in speaks for the caller's vertices: nearest stand-in vertex, the
    barycentric position on the stand-in surface, and which input vertices cleaning kept."""

    nearest: np.ndarray  # (n_input,)
    corners: np.ndarray  # (n_input, 3)
    weights: np.ndarray  # (n_input, 3)
    kept: np.ndarray  # (n_input,) bool


def regularise_input(obj: Any, config: Config, close_holes: bool = True):
    """An input with holes is matched closed (:func:`~ds_registration.geometry.holes.fill_holes`: the holes move the
    spectrum and the descriptors), an irregularly sampled one remeshed to the unified resolution (SHOT and the marginals
    depend on vertex density; ``remesh.irregular_inputs``); returns (what to match, input (V, F), map input vertex ->
    stand-in vertex) — the last two None when the input is used as it is. ``close_holes=False``: holes are kept (a warm
    start's correspondence refers to the input's own vertices)."""
    rc = config.remesh
    min_hole_edges = rc.min_hole_edges if close_holes else 0
    if isinstance(obj, PreparedShape) or not (rc.irregular_inputs or min_hole_edges):
        return obj, None, None

    vertices, faces = (np.asarray(a) for a in mesh_arrays(obj))
    shape, report = as_shape((vertices, faces), on_components=config.preprocess.on_components)
    check_size(shape.n_vertices, config.preprocess.num_eigenpairs)  # before a stand-in is built from it
    rv, rf, holes = shape.vertices, shape.faces, 0
    if min_hole_edges and report.boundary_edges >= min_hole_edges:
        rv, rf, holes = fill_holes(shape.vertices, shape.faces, min_hole_edges)
    irregularity = sampling_irregularity(shape.vertices, shape.faces) if rc.irregular_inputs else 0.0
    if not holes and irregularity <= rc.anisotropy_threshold:
        return obj, None, None
    if holes:
        logger.info("the input has %d holes of at least %d edges: matched closed, maps carried back", holes, min_hole_edges)
    if irregularity > rc.anisotropy_threshold:
        logger.info("input sampling is irregular (area ratio %.1f > %.1f): remeshing to %d vertices", irregularity, rc.anisotropy_threshold, rc.target_vertices)
        rv, rf = remesh(rv, rf, rc.target_vertices, seed=config.seed)
    vertices = np.asarray(vertices, dtype=np.float64)
    kept = np.zeros(len(vertices), dtype=bool)
    kept[report.vertex_map] = True
    carry = StandIn(transfer_map(vertices, rv, rf), *surface_barycentric(vertices, rv, rf), kept)
    return (rv, rf), (vertices, np.asarray(faces, dtype=np.int64)), carry


def carry_back(result: DeepShellsResult, matched_target_vertices, source_input, source_carry, target_input, target_carry, max_distance) -> DeepShellsResult:
    """Express a result computed on remeshed stand-ins in the caller's original vertices.

    ``*_input`` is the caller's (V, F) and ``*_carry`` how the stand-in represents it (None when that
    side was matched as given). Deformed positions are interpolated barycentrically over the stand-in
    surface (so the deformed mesh keeps its shape); matches and confidence come from the nearest
    stand-in vertex (confidence 0 for vertices cleaning dropped); each original target vertex takes
    the source vertex whose deformed position is nearest.
    """
    s2t, deformed, confidence, faces = result.source_to_target, result.deformed_source_vertices, result.confidence, result.source_faces
    if source_carry is not None:
        sc = source_carry
        s2t = s2t[sc.nearest]
        deformed = np.einsum("nj,njk->nk", sc.weights, deformed[sc.corners])
        confidence = np.where(sc.kept, confidence[sc.nearest], 0.0)
        faces = source_input[1]
    target_vertices = np.asarray(matched_target_vertices, dtype=np.float64)
    if target_carry is not None:
        # Matches go to the nearest original target vertex that cleaning kept (never a stray one).
        kept_idx = np.flatnonzero(target_carry.kept)
        s2t = kept_idx[scipy.spatial.cKDTree(target_input[0][kept_idx]).query(target_vertices)[1]][s2t]
        target_vertices = target_input[0]
    t2s = scipy.spatial.cKDTree(deformed).query(target_vertices)[1]
    residuals = np.linalg.norm(deformed - target_vertices[s2t], axis=1)
    threshold = result.max_correspondence_distance if max_distance is None else max_distance
    inliers = residuals <= threshold
    return dataclasses.replace(
        result,
        correspondence_set=np.stack([np.arange(len(s2t)), s2t], axis=1).astype(np.int64),
        inverse_correspondence_set=np.stack([np.arange(len(t2s)), t2s], axis=1).astype(np.int64),
        deformed_source_vertices=deformed,
        source_faces=faces,
        residuals=residuals,
        confidence=confidence,
        fitness=float(inliers.mean()),
        inlier_rmse=float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else 0.0,
    )
