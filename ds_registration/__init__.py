"""ds_registration — Deep Shells non-rigid shape registration for Open3D and 3D-scanning workflows.

Public API::

    import ds_registration as dsr
    prepared = dsr.preprocess(mesh)                      # eigenpairs, SHOT, normalisation (cached)
    result = dsr.registration_deep_shells(source, target) # dense maps, deformed source, fitness
"""

import logging

from .config import Config, ConfigError, load_config
from .io import MeshFileError, read_mesh, read_point_cloud, write_mesh
from .preprocess import PreparedShape, preprocess
from .registration import DeepShellsResult, registration_deep_shells
from .shape import CleanupReport, Shape, ShapeError, SimilarityTransform, as_shape, normalise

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
    "PreparedShape",
    "preprocess",
    "CleanupReport",
    "Shape",
    "ShapeError",
    "SimilarityTransform",
    "as_shape",
    "normalise",
]
