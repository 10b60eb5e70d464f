"""Training data from a folder of shapes: reading, preparing, augmenting, and labelled validation pairs.

Any folder of meshes (``.off``, ``.off.gz``, ``.ply``, ``.obj``, ``.stl``) or scanned point clouds (``.ply``
without faces, ``.pcd``, ``.xyz``, ``.npy``; meshed by :func:`ds_registration.scan.meshing.mesh_point_cloud`)
is a training set: no labels are needed. Meshes far above the unified resolution are remeshed to it.

Augmentation (:class:`~ds_registration.learning.training.TrainSettings`):

* ``augment_rotation_deg`` — each shape of a training pair is turned by its own random rotation (uniform
  axis, angle uniform up to the limit). The features are rotation-invariant by construction (SHOT and the
  Laplacian), so this exercises the loss, whose geometric channel then has to be explained by the matched
  features rather than by the input poses.
* ``augment_anisotropic`` — the probability that a shape of a pair is replaced by its anisotropic copy
  (:func:`anisotropic_copy`: the faces on one side of a random plane subdivided 1→4, the same surface with
  four times the vertex density there), which trains for scans sampled unevenly.

Validation pairs (optional) are listed in a text file, one ``SOURCE TARGET`` pair of shape names per line
(``#`` starts a comment); their ground truth is read from ``.vts`` files as in FAUST_r / SMAL_r: line
``k`` of ``<name>.vts`` is the 1-based vertex of that shape at template point ``k``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

import numpy as np

from ds_registration.geometry.io import CLOUD_SUFFIXES, MESH_SUFFIXES, MeshFileError, mesh_suffix, read_mesh, read_point_cloud

logger = logging.getLogger(__name__)

__all__ = ["SHAPE_SUFFIXES", "find_shapes", "shape_name", "read_training_shape", "anisotropic_copy", "random_rotations",
           "read_val_pairs", "read_vts", "find_gt_folder", "ValidationPair"]

SHAPE_SUFFIXES = tuple(dict.fromkeys(MESH_SUFFIXES + CLOUD_SUFFIXES))


def shape_name(path: "str | os.PathLike") -> str:
    """The file name without its mesh suffix (``lion3.off.gz`` → ``lion3``)."""
    name = Path(path).name
    suffix = mesh_suffix(name)
    return name[: -len(suffix)] if suffix and name.lower().endswith(suffix) else Path(name).stem


def find_shapes(folder: "str | os.PathLike") -> list[Path]:
    """The shape files directly inside ``folder``, sorted by name; a missing or empty folder is an error."""
    folder = Path(folder).expanduser()
    if not folder.exists():
        raise FileNotFoundError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder}: not a folder (pass the folder that holds the training shapes)")
    files = sorted(p for p in folder.iterdir() if p.is_file() and mesh_suffix(p).lower() in SHAPE_SUFFIXES)
    if not files:
        raise ValueError(f"{folder}: no shape files in it (looked for {' '.join(SHAPE_SUFFIXES)})")
    names = [shape_name(p) for p in files]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"{folder}: several files for the shape name {duplicates[0]!r}; keep one")
    return files


def read_training_shape(path: "str | os.PathLike", target_vertices: int = 5000) -> tuple[np.ndarray, np.ndarray]:
    """A training shape as (V, F): a mesh as it is (remeshed to ``target_vertices`` when it has more than
    twice that), a point cloud meshed by the scan pipeline."""
    path = Path(path)
    suffix = mesh_suffix(path).lower()
    vertices = faces = None
    if suffix in MESH_SUFFIXES:
        try:
            vertices, faces = read_mesh(path)
        except MeshFileError:
            if suffix != ".ply":
                raise
    if faces is None or len(faces) == 0:
        from ds_registration.scan.meshing import mesh_point_cloud

        points, normals = read_point_cloud(path)
        logger.info("%s: a point cloud of %d points; meshing it", path.name, len(points))
        meshed = mesh_point_cloud(points, normals, target_vertices=target_vertices)
        vertices, faces = meshed.vertices, meshed.faces
    elif len(vertices) > 2 * target_vertices:
        from ds_registration.geometry.remesh import remesh

        logger.info("%s: %d vertices; remeshing to %d", path.name, len(vertices), target_vertices)
        vertices, faces = remesh(vertices, faces, target_vertices)
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def anisotropic_copy(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The same surface re-sampled unevenly: the faces whose centroid lies on the positive side of a random
    plane through the median are subdivided 1→4 (midpoints); faces on the seam are fanned so the mesh stays
    conforming (no T-junctions, no degenerate triangles). Original vertices keep their indices."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    height = v[f].mean(axis=1) @ direction
    selected = height > np.median(v @ direction)
    edges = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1), axis=2)  # (m, 3, 2)
    split = np.unique(edges[selected].reshape(-1, 2), axis=0)
    # midpoint index of every edge of every face (-1: not split), by a sorted-key lookup
    key = split[:, 0] * v.shape[0] + split[:, 1]
    face_keys = edges[..., 0] * v.shape[0] + edges[..., 1]
    pos = np.searchsorted(key, face_keys)
    pos = np.minimum(pos, len(key) - 1)
    mids = np.where(key[pos] == face_keys, v.shape[0] + pos, -1)  # (m, 3): mid of edge (i, i+1)
    out = []
    for face, m in zip(f, mids):
        a, b, c = face
        m_ab, m_bc, m_ca = m
        count = int((m >= 0).sum())
        if count == 0:
            out.append((a, b, c))
        elif count == 3:
            out += [(a, m_ab, m_ca), (b, m_bc, m_ab), (c, m_ca, m_bc), (m_ab, m_bc, m_ca)]
        else:
            ring = [r for r in (a, m_ab, b, m_bc, c, m_ca) if r >= 0]
            first = next(i for i, r in enumerate(ring) if r in m[m >= 0])
            ring = ring[first:] + ring[:first]
            out += [(ring[0], ring[i], ring[i + 1]) for i in range(1, len(ring) - 1)]
    midpoints = 0.5 * (v[split[:, 0]] + v[split[:, 1]])
    return np.vstack([v, midpoints]), np.asarray(out, dtype=np.int64)


def random_rotations(rng: np.random.Generator, count: int, max_angle_deg: float) -> list[np.ndarray]:
    """``count`` rotations with uniformly random axes and angles uniform in [0, ``max_angle_deg``]."""
    out = []
    for _ in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(rng.uniform(0.0, max_angle_deg))
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        out.append(np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k)
    return out


@dataclasses.dataclass(frozen=True)
class ValidationPair:
    source: str
    target: str
    kind: "str | None" = None  # optional third column, e.g. "within" / "across" (species)


def read_val_pairs(path: "str | os.PathLike", names: "list[str] | None" = None) -> list[ValidationPair]:
    """Pairs of shape names from a text file (``SOURCE TARGET [KIND]`` per line, ``#`` comments); names that are not
    among ``names`` (when given) are an error that names them."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: validation pairs file not found")
    pairs = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) not in (2, 3):
            raise ValueError(f"{path}:{number}: expected 'SOURCE TARGET [KIND]', got {line!r}")
        parts[:2] = [shape_name(p) for p in parts[:2]]
        for name in parts[:2]:
            if names is not None and name not in names:
                raise ValueError(f"{path}:{number}: no shape {name!r} in the folder")
        pairs.append(ValidationPair(*parts))
    if not pairs:
        raise ValueError(f"{path}: no pairs in it")
    return pairs


def find_gt_folder(shapes_folder: "str | os.PathLike", explicit: "str | os.PathLike | None" = None) -> Path:
    """Where the ``.vts`` ground truth lives: ``explicit``, else ``<folder>/corres`` or ``<folder>/../corres``."""
    if explicit is not None:
        path = Path(explicit).expanduser()
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: ground-truth folder not found")
        return path
    folder = Path(shapes_folder).expanduser()
    for candidate in (folder / "corres", folder.parent / "corres"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"{folder}: no ground truth for the validation pairs (no corres/ inside or beside it; "
                            "pass the folder of .vts files)")


def read_vts(path: "str | os.PathLike", n_vertices: int) -> np.ndarray:
    """0-based vertex indices from a 1-based ``.vts`` file; indices outside the shape are an error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: ground-truth file not found")
    try:
        values = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as exc:
        raise ValueError(f"{path}: not a .vts file (one 1-based vertex index per line): {exc}") from None
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"{path}: not a .vts file (one 1-based vertex index per line)")
    if values.min() < 1 or values.max() > n_vertices:
        raise ValueError(f"{path}: vertex indices {values.min()}..{values.max()} outside 1..{n_vertices}")
    return values - 1
