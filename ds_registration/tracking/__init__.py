"""Tracking: a template followed through frames, warm starts and quality gates. Builds on :mod:`ds_registration.scan`."""

from ds_registration.tracking.tracker import DeformableTracker, TrackedFrame, passes_gates

__all__ = ["DeformableTracker", "TrackedFrame", "passes_gates"]
