"""Per-shape data for Deep Shells: normalisation, cotangent Laplacian eigenpairs, SHOT; cached on disk.

:func:`preprocess` is the public entry point. A template used against many scans is prepared once: the
result is stored under a content hash of the cleaned geometry and of every parameter that affects it,
written atomically, and checked when read back (a corrupt or stale file is recomputed, never a crash).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ds_registration.display import CompactRepr
from ds_registration.geometry import shot as _shot
from ds_registration.geometry import spectral
from ds_registration.config import CacheConfig, PreprocessConfig, config_to_dict, load_config
from ds_registration.geometry.shape import CleanupReport, Shape, ShapeError, SimilarityTransform, as_shape, normalise

logger = logging.getLogger(__name__)

__all__ = ["PreparedShape", "preprocess", "cache_key", "check_size", "prune_cache", "resolve_cache", "read_cache_entry",
           "write_cache_entry", "MAX_VERTICES"]

# Bump when the stored arrays or their meaning change: old cache files then read as stale.
CACHE_FORMAT = 2
_CACHED_ARRAYS = ("evals", "evecs", "mass", "shot")
MASS_FLOOR = 1e-3  # relative to the mean vertex area
#: Largest mesh preprocess accepts. At 100k vertices the 510 eigenpairs take ~2 min and ~4.6 GB here; the
#: eigen-solve grows faster than linearly, so a 1M-vertex mesh would take tens of minutes and more memory
#: than a workstation has. Larger meshes are refused with a message (remesh them to the unified resolution).
MAX_VERTICES = 100_000


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class PreparedShape(CompactRepr):
    """Everything the matcher needs about one shape, in normalised units.

    Attributes
    ----------
    shape : Shape
        The cleaned mesh, centred and scaled to ``config.target_area``.
    transform : SimilarityTransform
        Input units → normalised units (``transform.inverse`` maps results back).
    report : CleanupReport
        What cleaning changed; ``report.vertex_map[i]`` is the input index of vertex ``i``.
    evals : (K,) ascending eigenvalues of :math:`W\\phi = \\lambda A \\phi` (textbook convention).
    evecs : (n, K) eigenvectors, :math:`\\Phi^\\top A \\Phi = I`.
    mass : (n,) lumped (barycentric) vertex areas, the diagonal of A.
    shot : (n, 352) SHOT descriptors, unit norm (zero rows: too few neighbours).
    timings : seconds per stage (empty stages were read from the cache).
    input_vertices, input_faces : the caller's mesh before cleaning, in input units (results are
        reported for every input vertex).
    cache_hit : whether the arrays came from the on-disk cache.
    """

    shape: Shape
    transform: SimilarityTransform
    report: CleanupReport
    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray
    shot: np.ndarray
    timings: dict
    input_vertices: np.ndarray
    input_faces: np.ndarray
    cache_hit: bool = False
    key: str = ""

    @property
    def vertices(self) -> np.ndarray:
        return self.shape.vertices

    @property
    def normals(self) -> np.ndarray:
        return self.shape.normals

    @property
    def n_vertices(self) -> int:
        return self.shape.n_vertices


def cache_key(shape: Shape, config: PreprocessConfig) -> str:
    """SHA-256 of the cleaned geometry (exact bytes) and every parameter that changes the result."""
    h = hashlib.sha256()
    h.update(f"ds_registration-preprocess-v{CACHE_FORMAT}".encode())
    h.update(np.ascontiguousarray(shape.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(shape.faces, dtype="<i8").tobytes())
    h.update(json.dumps(config_to_dict(config), sort_keys=True).encode())
    return h.hexdigest()


def _resolve_config(config: Any) -> tuple[PreprocessConfig, CacheConfig]:
    """The preprocessing and cache sections of ``config``, read once (a bare PreprocessConfig: the default cache)."""
    if isinstance(config, PreprocessConfig):
        config.validate()
        return config, CacheConfig()
    full = load_config(config)
    return full.preprocess, full.cache


def resolve_cache(cache: Any, cache_config: CacheConfig) -> tuple[Path | None, float]:
    """(the cache directory or None, its size limit in bytes: ``cache.max_gigabytes``, inf for no limit)."""
    limit = cache_config.max_gigabytes * 1e9 if cache_config.max_gigabytes > 0 else float("inf")
    if cache is False or cache is None:
        return None, limit
    if isinstance(cache, (str, os.PathLike)):
        return Path(cache), limit
    return (cache_config.resolved_directory() if cache_config.enabled else None), limit


def preprocess(mesh: Any, config: Any = None, cache: "bool | str | os.PathLike" = True) -> PreparedShape:
    r"""Prepare one shape for matching (Deep Shells, Eisenberger et al. 2020, §1 of METHOD.md).

    Steps: validate and clean the mesh (:func:`ds_registration.geometry.shape.as_shape`); centre and scale to total
    area :math:`a^\star` (0.44); cotangent stiffness :math:`W` and lumped mass :math:`A`; the
    :math:`K` smallest eigenpairs of :math:`W\phi = \lambda A\phi`, A-orthonormal; SHOT descriptors with
    support radius ``shot_radius`` × :math:`\sqrt{a^\star}`.

    Parameters
    ----------
    mesh : open3d.geometry.TriangleMesh, trimesh.Trimesh, (V, F) pair or Shape
    config : Config, PreprocessConfig, mapping, YAML path or None
        ``None`` takes the defaults (``configs/default.yaml``).
    cache : bool or path
        ``True``: use the cache directory of the config (``$DS_REGISTRATION_CACHE`` or
        ``~/.cache/ds_registration``); a path: use that directory; ``False``: compute, store nothing.

    Returns
    -------
    PreparedShape
        With ``evals`` (K,), ``evecs`` (n, K), ``mass`` (n,), ``shot`` (n, 352) and ``transform``.
    """
    pconfig, cache_config = _resolve_config(config)
    cache_dir, cache_limit = resolve_cache(cache, cache_config)
    t0 = time.perf_counter()
    cleaned, report = as_shape(mesh, on_components=pconfig.on_components, on_non_manifold=pconfig.on_non_manifold)
    check_size(cleaned.n_vertices, pconfig.num_eigenpairs)
    if cleaned.n_vertices <= pconfig.num_eigenpairs:
        raise ValueError(
            f"the mesh has {cleaned.n_vertices} vertices after cleaning, not more than "
            f"preprocess.num_eigenpairs = {pconfig.num_eigenpairs}; remesh it finer or lower num_eigenpairs"
        )
    shape, transform = normalise(cleaned, pconfig.target_area)
    timings = {"validate": time.perf_counter() - t0}
    key = cache_key(cleaned, pconfig)

    arrays = _read_cache(cache_dir, key, shape.n_vertices, pconfig) if cache_dir is not None else None
    hit = arrays is not None
    if arrays is None:
        arrays = _compute(shape, pconfig, timings)
        if cache_dir is not None:
            write_cache_entry(cache_dir, key, CACHE_FORMAT, arrays, cache_limit)
    input_vertices, input_faces = _input_arrays(mesh, cleaned, report)
    return PreparedShape(
        shape=shape, transform=transform, report=report, timings=timings, cache_hit=hit, key=key,
        input_vertices=input_vertices, input_faces=input_faces, **arrays,
    )


def check_size(n_vertices: int, num_eigenpairs: int = 510) -> None:
    """Refuse, naming the remedy, a mesh too large to preprocess in bounded time and memory (:data:`MAX_VERTICES`)."""
    if n_vertices > MAX_VERTICES:
        gigabytes = n_vertices * num_eigenpairs * 8 / 1e9
        raise ShapeError(
            f"the mesh has {n_vertices:,} vertices, more than preprocessing takes ({MAX_VERTICES:,}; its {num_eigenpairs} "
            f"eigenvectors alone would need {gigabytes:.1f} GB): remesh it first, e.g. "
            "ds_registration.remesh(vertices, faces, 5000) (about 10 s for 1M vertices)"
        )


def _input_arrays(mesh: Any, cleaned: Shape, report: CleanupReport) -> tuple[np.ndarray, np.ndarray]:
    if not report.changed and report.n_input_vertices == cleaned.n_vertices:
        return cleaned.vertices, cleaned.faces
    from ds_registration.geometry.shape import mesh_arrays

    vertices, faces = mesh_arrays(mesh)
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _compute(shape: Shape, config: PreprocessConfig, timings: dict) -> dict[str, np.ndarray]:
    t = time.perf_counter()
    stiffness = spectral.cotangent_stiffness(shape.vertices, shape.faces)
    mass = spectral.lumped_mass(shape.vertices, shape.faces)
    # A vertex surrounded by slivers has almost no area; such a row makes W - sigma A nearly singular
    # for every shift and costs the eigen-solve its accuracy (seen on Poisson scan meshes). A floor
    # far below any real vertex's share leaves well-shaped meshes untouched.
    mass = np.maximum(mass, MASS_FLOOR * mass.mean())
    timings["laplacian"] = time.perf_counter() - t
    t = time.perf_counter()
    evals, evecs = spectral.laplacian_eigenpairs(stiffness, mass, config.num_eigenpairs, method=config.eigensolver)
    timings["eigenpairs"] = time.perf_counter() - t
    t = time.perf_counter()
    radius = config.shot_radius * np.sqrt(shape.area)
    shot = _shot.shot_descriptors(
        shape.vertices, shape.normals, radius, min_neighbours=config.shot_min_neighbours, lrf_weight=config.shot_lrf_weight,
        point_weights=shape.vertex_areas if config.shot_area_weighted else None,
    )
    timings["shot"] = time.perf_counter() - t
    logger.info(
        "preprocessed %d vertices: laplacian %.2fs, eigenpairs %.2fs, shot %.2fs",
        shape.n_vertices, timings["laplacian"], timings["eigenpairs"], timings["shot"],
    )
    return {"evals": evals, "evecs": evecs, "mass": mass, "shot": shot}


def _cache_path(cache_dir: Path, key: str) -> Path:
    return cache_dir / f"{key[:2]}" / f"{key}.npz"


def _read_cache(cache_dir: Path, key: str, n: int, config: PreprocessConfig) -> dict[str, np.ndarray] | None:
    arrays = read_cache_entry(cache_dir, key, CACHE_FORMAT)
    if arrays is None:
        return None
    k = config.num_eigenpairs
    expected = {"evals": (k,), "evecs": (n, k), "mass": (n,), "shot": (n, 352)}
    problem = next((f"{name} is missing" if name not in arrays else f"{name} has shape {arrays[name].shape}, expected {shape}"
                    for name, shape in expected.items() if name not in arrays or arrays[name].shape != shape), None)
    if problem is None:
        problem = next((f"{name} holds non-finite values" for name in expected if not np.isfinite(arrays[name]).all()), None)
    if problem is not None:
        logger.warning("cache file %s unusable (%s); recomputing", _cache_path(cache_dir, key), problem)
        return None
    return {name: arrays[name] for name in _CACHED_ARRAYS}


def read_cache_entry(cache_dir: Path, key: str, version: int) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key`` in the cache (``<2 hex>/<key>.npz``; written by :func:`write_cache_entry` with
    the same ``version``), or None when absent, stale or damaged (then with a warning). A hit renews the entry's time of
    last use, by which :func:`prune_cache` evicts."""
    path = _cache_path(Path(cache_dir), key)
    try:
        if not path.is_file():
            return None
    except OSError:  # e.g. a file where a cache folder should be
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or int(data["format"]) != version:
                raise ValueError("stale entry (key or format differs)")
            arrays = {name: np.array(data[name]) for name in data.files if name not in ("key", "format")}
    except Exception as exc:  # any damage to the file means: recompute
        logger.warning("cache file %s unusable (%s); recomputing", path, exc)
        return None
    logger.debug("cache hit %s", path)
    try:
        os.utime(path)
    except OSError:
        pass
    return arrays


def prune_cache(cache_dir: Path, max_bytes: float, keep: Path | None = None) -> int:
    """Delete the least recently used preprocessing entries (``<2 hex>/<key>.npz``, by modification time, which a cache
    hit renews) until those left take at most ``max_bytes``; ``keep`` is never deleted. Other files in the directory
    are not touched. Returns the number of entries deleted."""
    if not np.isfinite(max_bytes):
        return 0
    entries = []
    try:
        for folder in os.scandir(cache_dir):
            if not (folder.is_dir() and len(folder.name) == 2):
                continue
            for entry in os.scandir(folder.path):
                if entry.name.endswith(".npz") and not entry.name.startswith("."):
                    info = entry.stat()
                    entries.append((info.st_mtime, info.st_size, entry.path))
    except OSError as exc:
        logger.warning("could not list cache directory %s: %s", cache_dir, exc)
        return 0
    total = sum(size for _, size, _ in entries)
    deleted = 0
    for _, size, path in sorted(entries):
        if total <= max_bytes:
            break
        if keep is not None and Path(path) == Path(keep):
            continue
        try:
            os.remove(path)
        except OSError:
            continue
        total -= size
        deleted += 1
    if deleted:
        logger.info("cache %s: %d least recently used entries deleted (limit %.1f GB, cache.max_gigabytes)",
                    cache_dir, deleted, max_bytes / 1e9)
    return deleted


def write_cache_entry(cache_dir: Path, key: str, version: int, arrays: dict[str, np.ndarray],
                      max_bytes: float = float("inf")) -> None:
    """Store ``arrays`` under ``key`` (``<2 hex>/<key>.npz``, written whole or not at all), then keep the cache within
    ``max_bytes`` (:func:`prune_cache`, never deleting this entry). A read-only or full cache logs a warning: a
    registration must not fail for it."""
    path = _cache_path(Path(cache_dir), key)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            np.savez(fh, key=np.array(key), format=np.array(version), **arrays)
        os.replace(tmp, path)
    except OSError as exc:
        logger.warning("could not write cache file %s: %s", path, exc)
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        return
    prune_cache(Path(cache_dir), max_bytes, keep=path)