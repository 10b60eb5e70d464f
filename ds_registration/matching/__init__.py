"""Matching: learned features, entropic OT, the OT smooth shells and the refinement, the global stage,
and ``registration_deep_shells`` with its result. Builds on :mod:`ds_registration.geometry`."""

from ds_registration.matching.features import SpectralConvFeatures
from ds_registration.matching.registration import DeepShellsResult, registration_deep_shells
from ds_registration.matching.weights import WeightsError, load_weights, save_weights, shipped_weights

__all__ = ["SpectralConvFeatures", "DeepShellsResult", "registration_deep_shells", "WeightsError", "load_weights", "save_weights", "shipped_weights"]
