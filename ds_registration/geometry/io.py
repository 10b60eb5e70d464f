"""Mesh and point-cloud files: .off (and .off.gz), .ply, .obj, .stl for meshes; .ply, .pcd, .xyz, .npy for clouds.

Readers return plain arrays; :func:`ds_registration.geometry.shape.as_shape` validates them. Every failure names
the file and the problem (missing, wrong kind, unreadable, empty).
"""

from __future__ import annotations

import gzip
import io
import logging
import os
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["MeshFileError", "MESH_SUFFIXES", "CLOUD_SUFFIXES", "read_mesh", "write_mesh", "read_point_cloud", "mesh_suffix"]

MESH_SUFFIXES = (".off", ".off.gz", ".ply", ".obj", ".stl")
CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".pts", ".npy")


class MeshFileError(ValueError):
    """A file that is missing, of an unsupported kind, or does not hold what it should."""


def mesh_suffix(path: str | os.PathLike) -> str:
    name = Path(path).name.lower()
    return ".off.gz" if name.endswith(".off.gz") else Path(name).suffix


def _existing(path: str | os.PathLike) -> Path:
    path = Path(path)
    if not path.exists():
        raise MeshFileError(f"{path}: no such file")
    if not path.is_file():
        raise MeshFileError(f"{path}: not a regular file")
    return path


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh; returns ``(vertices (n, 3) float64, faces (m, 3) int64)`` in file order.

    Polygons are fan-triangulated (by trimesh); vertex order is preserved (``process=False``) so
    ground-truth correspondence files that index vertices stay valid.
    """
    import trimesh

    path = _existing(path)
    suffix = mesh_suffix(path)
    if suffix not in MESH_SUFFIXES:
        raise MeshFileError(f"{path}: unsupported mesh file type {suffix!r}; expected one of {', '.join(MESH_SUFFIXES)}")
    try:
        if suffix == ".off.gz":
            with gzip.open(path, "rb") as fh:
                data = io.BytesIO(fh.read())
            mesh = trimesh.load(data, file_type="off", process=False, force="mesh")
        else:
            mesh = trimesh.load(str(path), file_type=suffix[1:], process=False, force="mesh")
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise MeshFileError(f"{path}: cannot read: {exc}") from exc
    except Exception as exc:  # trimesh raises many types for malformed content
        raise MeshFileError(f"{path}: not a valid {suffix} mesh: {exc}") from exc
    vertices = np.asarray(getattr(mesh, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.empty((0, 3))), dtype=np.int64)
    if vertices.shape[0] == 0:
        raise MeshFileError(f"{path}: the file holds no vertices")
    if faces.shape[0] == 0:
        raise MeshFileError(f"{path}: the file holds no faces (is it a point cloud? use read_point_cloud)")
    return vertices, faces


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, *, vertex_colors: np.ndarray | None = None) -> None:
    """Write a triangle mesh atomically (a temporary file renamed into place); type from the suffix."""
    import trimesh

    path = Path(path)
    suffix = mesh_suffix(path)
    if suffix not in (".off", ".ply", ".obj", ".stl"):
        raise MeshFileError(f"{path}: cannot write mesh file type {suffix!r}")
    mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False)
    if vertex_colors is not None:
        mesh.visual.vertex_colors = np.asarray(vertex_colors)
    tmp = path.with_name(f".{path.name}.tmp")
    mesh.export(str(tmp), file_type=suffix[1:])
    os.replace(tmp, path)


def read_point_cloud(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a point cloud; returns ``(points (n, 3) float64, normals (n, 3) or None)``.

    ``.npy`` holds an (n, 3) or (n, 6) array (xyz, or xyz + normals); other types go through Open3D.
    A mesh file (.ply with faces) is read as its vertices.
    """
    path = _existing(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise MeshFileError(f"{path}: unsupported point-cloud file type {suffix!r}; expected one of {', '.join(CLOUD_SUFFIXES)}")
    if suffix == ".npy":
        try:
            array = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise MeshFileError(f"{path}: not a plain numpy array file: {exc}") from exc
        if array.ndim != 2 or array.shape[1] not in (3, 6):
            raise MeshFileError(f"{path}: expected an (n, 3) or (n, 6) array, got shape {array.shape}")
        array = array.astype(np.float64)
        return array[:, :3], (array[:, 3:] if array.shape[1] == 6 else None)
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path), format="auto")
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise MeshFileError(f"{path}: no points could be read (empty or not a {suffix} point cloud)")
    normals = np.asarray(cloud.normals, dtype=np.float64) if cloud.has_normals() else None
    return points, normals
