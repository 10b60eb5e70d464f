"""What a batch works on: the scans found from a folder, a glob or a file list, and which are already done.

One scan is one job, named by its file stem: its outputs go to ``OUT/<stem>/``. A folder that exists there
is complete (it was written to a staging folder and renamed into place), so a rerun skips it (resume).
"""

from __future__ import annotations

import dataclasses
import glob
import os
from pathlib import Path
from typing import Iterable

from ds_registration.geometry.io import CLOUD_SUFFIXES, MESH_SUFFIXES, MeshFileError, mesh_suffix, read_mesh, read_point_cloud

__all__ = ["ScanJob", "find_scans", "read_scan", "is_finished", "SCAN_SUFFIXES", "BatchInputError"]

#: File types a batch picks up in a folder: point clouds and meshes.
SCAN_SUFFIXES = tuple(sorted(set(CLOUD_SUFFIXES) | set(MESH_SUFFIXES)))


class BatchInputError(ValueError):
    """No scans found, two scans that would write the same output folder, or a template that cannot be used."""


@dataclasses.dataclass(frozen=True)
class ScanJob:
    """One scan of a batch: its file and the name of its output folder (``OUT/<stem>/``)."""

    stem: str
    path: str


def _stem(path: Path) -> str:
    suffix = mesh_suffix(path)
    return path.name[: -len(suffix)] if suffix and path.name.lower().endswith(suffix) else path.stem


def _natural_key(path: Path):
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def find_scans(spec: "str | os.PathLike | Iterable[str | os.PathLike]") -> list[ScanJob]:
    """The scans named by ``spec``: a folder (every scan file in it, not recursive), a glob pattern
    (``"scans/*.ply"``), one file, or a list of those. Sorted naturally (``scan2`` before ``scan10``).

    Raises :class:`BatchInputError` when nothing is found or when two files share a stem (``a.ply`` and
    ``a.npy`` would both write ``OUT/a/``).
    """
    specs = [spec] if isinstance(spec, (str, os.PathLike)) else list(spec)
    paths: list[Path] = []
    for item in specs:
        p = Path(item).expanduser()
        if p.is_dir():
            found = [c for c in p.iterdir() if c.is_file() and not c.name.startswith(".") and mesh_suffix(c).lower() in SCAN_SUFFIXES]
            paths += sorted(found, key=_natural_key)
        elif p.is_file():
            paths.append(p)
        elif glob.has_magic(str(item)):
            paths += sorted((Path(m) for m in glob.glob(str(p)) if Path(m).is_file()), key=_natural_key)
        else:
            raise BatchInputError(f"{item}: no such file or folder")
    if not paths:
        raise BatchInputError(f"no scans found in {', '.join(map(str, specs))} (looked for {' '.join(SCAN_SUFFIXES)})")
    jobs: dict[str, ScanJob] = {}
    for path in paths:
        stem = _stem(path)
        if stem in jobs and Path(jobs[stem].path).resolve() != path.resolve():
            raise BatchInputError(f"{jobs[stem].path} and {path} would both write the output folder {stem}/: rename one")
        jobs.setdefault(stem, ScanJob(stem, str(path)))
    return list(jobs.values())


def read_scan(path: "str | os.PathLike"):
    """A scan file as the scan pipeline takes it: ``((V, F), None)`` for a mesh (faces present), else
    ``(points, normals or None)``. A ``.ply`` without faces is a point cloud."""
    suffix = mesh_suffix(path)
    if suffix in MESH_SUFFIXES and suffix != ".ply":
        return read_mesh(path), None
    if suffix == ".ply":
        try:
            return read_mesh(path), None
        except MeshFileError:
            pass  # a .ply without faces is a point cloud
    return read_point_cloud(path)


def is_finished(out: "str | os.PathLike", stem: str) -> bool:
    """Whether ``OUT/<stem>/`` holds a finished registration (folders appear only when complete)."""
    return (Path(out) / stem / "result.json").is_file()
