r"""The unsupervised Deep Shells loss (METHOD.md §4): the mean OT-shells level energy of a pair.

For a pair (X, Y) of prepared shapes the features :math:`G_x, G_y` give an initial plan by Sinkhorn on
:math:`\lVert G_x(i) - G_y(j)\rVert^2`; the differentiable OT shells run the training schedule on
``samples`` vertices drawn per shape, and the loss is :math:`\frac1L\sum_k E_k`. Used by training, by
test-time adaptation, and nowhere needs labels.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ds_registration.config import Config
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.matching.features import SpectralConvFeatures, spectral_lowpass
from ds_registration.matching.shells import SpectralShape, ot_shells
from ds_registration.matching.sinkhorn import sinkhorn, squared_distances

__all__ = ["pair_loss", "sampled_spectral_shape", "lowpass_principal_directions"]


def lowpass_principal_directions(shapes: Sequence[PreparedShape], out_channels: int, num_eigenpairs: int) -> np.ndarray:
    r"""The ``out_channels`` principal directions (C_in × C_out) of the low-passed SHOT
    :math:`\Phi\Phi^\top A F` over ``shapes``, area-weighted: the projection that keeps most of the
    descriptor's variance, used to start training from the untrained matcher."""
    dim = shapes[0].shot.shape[1]
    second, first, total = np.zeros((dim, dim)), np.zeros(dim), 0.0
    for p in shapes:
        f = spectral_lowpass(p.shot, p.evecs[:, :num_eigenpairs], p.mass)
        w = p.mass / p.mass.sum()
        second += (f * w[:, None]).T @ f
        first += w @ f
        total += 1.0
    cov = second / total - np.outer(first / total, first / total)
    _, vectors = np.linalg.eigh(cov)
    directions = vectors[:, ::-1][:, :out_channels]
    return directions * np.where(directions.sum(axis=0) < 0, -1.0, 1.0)  # a fixed sign per direction


def sampled_spectral_shape(prepared: PreparedShape, k: int, count: int, rng: np.random.Generator) -> SpectralShape:
    """A :class:`SpectralShape` of ``prepared`` with ``count`` vertices drawn uniformly by ``rng`` as its OT sample
    (marginals: their vertex areas)."""
    n = prepared.n_vertices
    sample = np.sort(rng.choice(n, size=min(count, n), replace=False))
    return SpectralShape(
        vertices=torch.tensor(prepared.vertices, dtype=torch.float32),
        evecs=torch.tensor(prepared.evecs[:, :k], dtype=torch.float32),
        evals=torch.tensor(prepared.evals[:k], dtype=torch.float32),
        mass=torch.tensor(prepared.mass, dtype=torch.float32),
        faces=torch.tensor(prepared.shape.faces, dtype=torch.long),
        sample=torch.as_tensor(sample, dtype=torch.long),
        sample_weights=torch.tensor(prepared.mass[sample], dtype=torch.float32),
    )


def pair_loss(model: SpectralConvFeatures, x: PreparedShape, y: PreparedShape, config: Config, rng: np.random.Generator, samples: int) -> torch.Tensor:
    """The unsupervised loss of one pair: mean OT-shells level energy from the learned features."""
    mc, fc = config.matching, config.features
    k = max(max(mc.schedule) + 8, fc.num_eigenpairs)
    xs, ys = sampled_spectral_shape(x, k, samples, rng), sampled_spectral_shape(y, k, samples, rng)
    area = mc.marginals == "area"

    def feats(p: PreparedShape, s: SpectralShape) -> torch.Tensor:
        kf = fc.num_eigenpairs
        g = model(torch.tensor(p.shot, dtype=torch.float32), s.evals[:kf], s.evecs[:, :kf], s.mass)
        return g[s.sample]

    cost = squared_distances(feats(x, xs), feats(y, ys))
    cost = cost / cost.mean().detach().clamp_min(1e-30)
    plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, xs.weights(area), ys.weights(area))
    result = ot_shells(
        xs, ys, plan, mc.schedule, sigma=mc.sigma, iterations=mc.sinkhorn_iterations, area_marginals=area,
        fac_spec=mc.fac_spec, fac_norm=mc.fac_norm, ridge=mc.ridge,
    )
    return torch.stack(result.energies).mean()
