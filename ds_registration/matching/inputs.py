"""What the matcher works on: prepared shapes, their torch views with an OT subsample, and their features."""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.spatial
import torch

from ds_registration.config import Config
from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.geometry.sampling import farthest_point_sampling
from ds_registration.matching import features
from ds_registration.matching.shells import SpectralShape


__all__ = ['prepared_input', 'spectral_shape', 'resampled_shape', 'shape_features', 'eigenpairs_needed']


def prepared_input(obj, config: Config) -> PreparedShape:
    if isinstance(obj, PreparedShape):
        return obj
    return preprocess(obj, config, cache=config.cache.enabled)


def spectral_shape(prepared: PreparedShape, k: int, max_points: int, seed: int) -> SpectralShape:
    dtype = torch.float32
    shape = SpectralShape(
        vertices=torch.tensor(prepared.vertices, dtype=dtype),
        evecs=torch.as_tensor(prepared.evecs[:, :k], dtype=dtype),
        evals=torch.as_tensor(prepared.evals[:k], dtype=dtype),
        mass=torch.as_tensor(prepared.mass, dtype=dtype),
        faces=torch.tensor(prepared.shape.faces, dtype=torch.long),
    )
    _set_ot_sample(shape, prepared, max_points, seed)
    return shape


def resampled_shape(shape: SpectralShape, prepared: PreparedShape, max_points: int, seed: int) -> SpectralShape:
    """``shape`` with another OT subsample: the same tensors, and the same cache of derived values (what the
    refinement computes on the target once serves every race, whatever its OT sample)."""
    other = dataclasses.replace(shape, sample=None, sample_weights=None)
    other._derived = shape._derived
    _set_ot_sample(other, prepared, max_points, seed)
    return other


def _set_ot_sample(shape: SpectralShape, prepared: PreparedShape, max_points: int, seed: int) -> None:
    if prepared.n_vertices > max_points:
        sample = farthest_point_sampling(prepared.vertices, max_points, seed)
        # Each sample carries the area of the vertices nearest to it, so marginals stay area-true.
        _, owner = scipy.spatial.cKDTree(prepared.vertices[sample]).query(prepared.vertices)
        weights = np.bincount(owner, weights=prepared.mass, minlength=max_points)
        shape.sample = torch.as_tensor(sample, dtype=torch.long)
        shape.sample_weights = torch.as_tensor(weights, dtype=shape.vertices.dtype)


def shape_features(prepared: PreparedShape, config: Config, model) -> np.ndarray:
    fc = config.features
    k = fc.num_eigenpairs
    if model is not None:
        with torch.no_grad():
            out = model(
                torch.as_tensor(prepared.shot, dtype=torch.float32),
                torch.as_tensor(prepared.evals[:k], dtype=torch.float32),
                torch.as_tensor(prepared.evecs[:, :k], dtype=torch.float32),
                torch.as_tensor(prepared.mass, dtype=torch.float32),
            )
        return out.numpy()
    if fc.untrained == "shot":
        return prepared.shot
    if fc.untrained == "wks":
        return features.wave_kernel_signature(prepared.evals[:k], prepared.evecs[:, :k])
    return features.spectral_lowpass(prepared.shot, prepared.evecs[:, :k], prepared.mass)


def eigenpairs_needed(config: Config) -> int:
    """Eigenpairs a prepared shape must carry for ``config``: refinement.k_max + 8, the OT levels + 8, the features."""
    mc, rc = config.matching, config.refinement
    return max(rc.k_max + 8 if rc.enabled else 0, max(mc.test_schedule) + 8, config.features.num_eigenpairs)
