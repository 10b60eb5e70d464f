"""Tracking: a template followed through frames — warm path on bare point clouds (the template deformed in its
own spectral basis), from-scratch Deep Shells for frame 0 and re-initialisation, quality gates. Builds on
:mod:`ds_registration.scan`."""

from ds_registration.matching.template_basis import TemplateBasis, WarmState, state_from_vertices, template_basis
from ds_registration.tracking.frames import as_cloud
from ds_registration.tracking.tracker import DeformableTracker, TrackedFrame, passes_gates, passes_warm_gates
from ds_registration.matching.basis_icp import WarmFitParams, prepare_frame, warm_fit

__all__ = ["DeformableTracker", "TrackedFrame", "passes_gates", "passes_warm_gates", "TemplateBasis", "WarmState",
           "template_basis", "state_from_vertices", "as_cloud", "WarmFitParams", "prepare_frame", "warm_fit"]
