"""ds_registration — Deep Shells non-rigid shape registration for Open3D and 3D-scanning workflows.

Public API::

    import ds_registration as dsr
    prepared = dsr.preprocess(mesh)                       # eigenpairs, SHOT, normalisation (cached)
    result = dsr.registration_deep_shells(source, target)  # dense maps, deformed source, fitness, quality
    scan_result = dsr.register_scan_to_template(points, template_mesh)

Layers, each importing only from those before it: ``config`` and ``assets`` → ``geometry`` →
``matching`` → ``scan`` → ``tracking`` → ``learning`` → ``evaluation`` → ``batch`` → ``cli`` / ``demo``.
"""

import logging

from ds_registration.config import Config, ConfigError, load_config
from ds_registration.geometry import (
    CleanupReport,
    MeshFileError,
    PreparedShape,
    Shape,
    ShapeError,
    SimilarityTransform,
    as_shape,
    normalise,
    preprocess,
    read_mesh,
    read_point_cloud,
    remesh,
    write_mesh,
)
from ds_registration.matching import DeepShellsResult, WeightsError, registration_deep_shells, shipped_weights
from ds_registration.scan import ScanError, ScanRegistrationResult, mesh_point_cloud, register_scan_to_template, rigid_prealign
from ds_registration.tracking import DeformableTracker

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "MeshFileError",
    "read_mesh",
    "read_point_cloud",
    "write_mesh",
    "DeepShellsResult",
    "registration_deep_shells",
    "WeightsError",
    "shipped_weights",
    "PreparedShape",
    "preprocess",
    "remesh",
    "CleanupReport",
    "Shape",
    "ShapeError",
    "SimilarityTransform",
    "as_shape",
    "normalise",
    "ScanError",
    "ScanRegistrationResult",
    "mesh_point_cloud",
    "register_scan_to_template",
    "rigid_prealign",
    "DeformableTracker",
]
