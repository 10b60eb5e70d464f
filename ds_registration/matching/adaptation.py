"""Test-time adaptation: a few unsupervised steps on the pair being matched (no labels)."""

from __future__ import annotations

import copy
import logging

import numpy as np
import torch

from ds_registration.config import Config
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.matching import features
from ds_registration.matching.loss import lowpass_principal_directions, pair_loss

logger = logging.getLogger(__name__)


__all__ = ['adapt_features']


def adapt_features(model, source: PreparedShape, target: PreparedShape, config: Config):
    r"""Test-time adaptation: ``config.adaptation.steps`` Adam steps of the unsupervised training loss
    (:func:`ds_registration.learning.training.pair_loss`, mean OT-shells energy) on this pair, both directions
    alternating; no labels. Returns an adapted copy; ``model`` is left unchanged. Without a model the
    adaptation starts from the untrained features (:meth:`SpectralConvFeatures.init_lowpass` with the
    pair's own principal directions)."""


    ac, fc = config.adaptation, config.features
    if model is None:
        model = features.SpectralConvFeatures(352, fc.out_channels, fc.num_cosines, fc.frequency_range, fc.nonlinearity)
        model.init_lowpass(lowpass_principal_directions([source, target], fc.out_channels, fc.num_eigenpairs))
    else:
        model = copy.deepcopy(model)
    optimiser = torch.optim.Adam(model.parameters(), lr=ac.learning_rate)
    rng = np.random.default_rng([config.seed, 1])
    losses = []
    with torch.enable_grad():
        for step in range(ac.steps):
            optimiser.zero_grad()
            x, y = (source, target) if step % 2 == 0 else (target, source)
            loss = pair_loss(model, x, y, config, rng, ac.samples)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
    logger.debug("test-time adaptation losses %s", losses)
    return model.eval()
