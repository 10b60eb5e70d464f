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


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _header_lines(path: Path, end: bytes, limit: int = 1 << 16) -> tuple[list[str], int]:
    """The text lines of a file's header up to and including the line starting with ``end``, and the
    header's length in bytes; a MeshFileError when there is no such line in the first ``limit`` bytes."""
    with open(path, "rb") as fh:
        head = fh.read(limit)
    if not head:
        raise MeshFileError(f"{path}: the file is empty (no points, no vertices)")
    lines, offset = [], 0
    for raw in head.splitlines(keepends=True):
        offset += len(raw)
        line = raw.decode("ascii", errors="replace").strip()
        lines.append(line)
        if raw.lstrip().startswith(end):
            return lines, offset
    raise MeshFileError(f"{path}: not a valid {path.suffix.lower()} file: no {end.decode()!r} line in its header")


def _truncated(path: Path, what: str, need: int, have: int, unit: str) -> MeshFileError:
    return MeshFileError(f"{path}: truncated or damaged: the header declares {what}, which needs at least {need:,} {unit} of data; the file holds {have:,} {unit}")


def _plural(name: str, count: int) -> str:
    return name if count == 1 else {"vertex": "vertices"}.get(name, name + "s")


def _check_ply(path: Path) -> None:
    """Compare a PLY file's header with the data it holds: a cut-off file is an error, not a smaller scan.

    Binary files must hold at least the bytes of their fixed-size elements (every vertex), lists counted
    at their minimum (a face at three indices); ASCII files at least one line per element.
    """
    lines, offset = _header_lines(path, b"end_header")
    if not lines or lines[0] != "ply":
        raise MeshFileError(f"{path}: not a valid .ply file: it does not start with 'ply'")
    fmt, elements = "", []
    for line in lines:
        words = line.split()
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and elements and len(words) >= 3:
            if words[1] == "list" and len(words) == 5 and words[2] in _PLY_SIZES and words[3] in _PLY_SIZES:
                entries = 3 if elements[-1][0] == "face" else 0
                elements[-1][2] += _PLY_SIZES[words[2]] + entries * _PLY_SIZES[words[3]]
            elif words[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[words[1]]
            else:
                raise MeshFileError(f"{path}: not a valid .ply file: unknown property line {line!r}")
    declared = " and ".join(f"{count:,} {_plural(name, count)}" for name, count, _ in elements) or "no element"
    data = path.stat().st_size - offset
    if fmt.startswith("binary"):
        need = sum(count * size for _, count, size in elements)
        if data < need:
            raise _truncated(path, declared, need, data, "bytes")
    elif fmt == "ascii":
        need = sum(count for _, count, _ in elements)
        with open(path, "rb") as fh:
            fh.seek(offset)
            have = sum(1 for line in fh if line.strip())
        if have < need:
            raise _truncated(path, declared, need, have, "lines")
    else:
        raise MeshFileError(f"{path}: not a valid .ply file: unknown format {fmt!r}")


def _check_off(path: Path, data: bytes) -> None:
    """Compare an ASCII OFF file's counts line with the lines it holds (one per vertex and per face)."""
    lines = [line.split(b"#", 1)[0].strip() for line in data.splitlines()]
    lines = [line for line in lines if line]
    if not lines or not lines[0].split()[0].endswith(b"OFF") or b"BINARY" in lines[0]:
        return  # not plain ASCII OFF: left to the reader
    words = lines[0].split()[1:] or (lines[1].split() if len(lines) > 1 else [])
    try:
        n_vertices, n_faces = int(words[0]), int(words[1])
    except (IndexError, ValueError):
        raise MeshFileError(f"{path}: not a valid .off file: no vertex and face counts after 'OFF'") from None
    have = len(lines) - (1 if lines[0].split()[1:] else 2)
    if have < n_vertices + n_faces:
        declared = f"{n_vertices:,} {_plural('vertex', n_vertices)} and {n_faces:,} {_plural('face', n_faces)}"
        raise _truncated(path, declared, n_vertices + n_faces, have, "lines")


_PCD_TYPES = {"ascii", "binary", "binary_compressed"}


def _check_pcd(path: Path) -> None:
    """Compare a PCD file's header (POINTS, SIZE, COUNT, DATA) with the data it holds."""
    lines, offset = _header_lines(path, b"DATA")
    fields = {}
    for line in lines:
        words = line.split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
    try:
        points = int(fields["POINTS"][0])
        sizes = [int(v) for v in fields["SIZE"]]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
        kind = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise MeshFileError(f"{path}: not a valid .pcd file: its header lacks or garbles {exc}") from None
    if kind not in _PCD_TYPES:
        raise MeshFileError(f"{path}: not a valid .pcd file: DATA {kind!r}")
    data = path.stat().st_size - offset
    declared = f"{points:,} points"
    if kind == "binary":
        need = points * sum(size * count for size, count in zip(sizes, counts))
        if data < need:
            raise _truncated(path, declared, need, data, "bytes")
    elif kind == "binary_compressed":
        with open(path, "rb") as fh:
            fh.seek(offset)
            sizes_word = fh.read(8)
        compressed = int.from_bytes(sizes_word[:4], "little") if len(sizes_word) == 8 else 0
        if data < 8 + compressed or (points and not compressed):
            raise _truncated(path, declared, 8 + compressed, data, "bytes")
    else:
        with open(path, "rb") as fh:
            fh.seek(offset)
            have = sum(1 for line in fh if line.strip())
        if have < points:
            raise _truncated(path, declared, points, have, "lines")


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
    if suffix == ".ply":
        _check_ply(path)
    try:
        if suffix in (".off", ".off.gz"):
            opener = gzip.open if suffix == ".off.gz" else open
            with opener(path, "rb") as fh:
                data = fh.read()
            _check_off(path, data)
            mesh = trimesh.load(io.BytesIO(data), file_type="off", process=False, force="mesh")
        else:
            mesh = trimesh.load(str(path), file_type=suffix[1:], process=False, force="mesh")
    except MeshFileError:
        raise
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


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh atomically (a temporary file renamed into place); type from the suffix.

    PLY keeps float64 coordinates (Open3D's writer): trimesh's PLY writer rounds them to float32, which makes
    vertices closer than about 1e-7 of the coordinates one on reading (a remeshed Poisson scan can hold three
    vertices 1e-8 apart round a hole too small to see) and the mesh read back then has non-manifold edges that
    the one written did not."""
    import trimesh

    path = Path(path)
    suffix = mesh_suffix(path)
    if suffix not in (".off", ".ply", ".obj", ".stl"):
        raise MeshFileError(f"{path}: cannot write mesh file type {suffix!r}")
    tmp = path.with_name(f".{path.stem}.tmp{suffix}")
    if suffix == ".ply":
        _write_ply(tmp, vertices, faces)
    else:
        trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False).export(str(tmp), file_type=suffix[1:])
    os.replace(tmp, path)


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    import open3d as o3d

    # Copies: Open3D's vectors refuse read-only arrays (the shipped template's are).
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(vertices, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.array(faces, dtype=np.int32)))
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False, write_vertex_normals=False,
                                      write_vertex_colors=False, write_triangle_uvs=False):
        raise MeshFileError(f"{path}: Open3D could not write the mesh")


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

    # Open3D reads a cut-off file into a full-size cloud (the missing rows zero) with only a console
    # message: the header is checked against the file's size first.
    {".ply": _check_ply, ".pcd": _check_pcd}.get(suffix, lambda _: None)(path)
    cloud = o3d.io.read_point_cloud(str(path), format="auto")
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise MeshFileError(f"{path}: no points could be read (empty or not a {suffix} point cloud)")
    normals = np.asarray(cloud.normals, dtype=np.float64) if cloud.has_normals() else None
    return points, normals
