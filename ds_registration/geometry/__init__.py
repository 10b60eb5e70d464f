"""Geometry: the mesh type and its files, the cotangent Laplacian and its eigenpairs, SHOT, remeshing,
rigid motions, and per-shape preprocessing with its on-disk cache. Imports nothing above it."""

from ds_registration.geometry.io import MeshFileError, read_mesh, read_point_cloud, write_mesh
from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.geometry.remesh import RemeshError, remesh
from ds_registration.geometry.shape import CleanupReport, Shape, ShapeError, SimilarityTransform, as_shape, normalise

__all__ = ["MeshFileError", "read_mesh", "read_point_cloud", "write_mesh", "PreparedShape", "preprocess", "RemeshError", "remesh", "CleanupReport", "Shape", "ShapeError", "SimilarityTransform", "as_shape", "normalise"]
