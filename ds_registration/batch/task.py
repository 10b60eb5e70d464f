"""The template prepared once for a whole batch, and the task that registers one scan with it.

Why a prepared template: preprocessing (eigenpairs, SHOT) is invariant to rigid motions, so one
:class:`~ds_registration.geometry.preprocess.PreparedShape` serves every scan; with the feature network
loaded once as well, the workers receive everything once (Dask scatters it) and no task repeats it.

:func:`mesh_job` and :func:`register_job` are what runs on a worker, ``threads`` compute threads (torch and
BLAS) each. :func:`mesh_job` reads the scan and meshes it (:func:`~ds_registration.scan.pipeline.mesh_scan`),
the stage that needs no template, so that the first scans are meshed while the template is prepared;
:func:`register_job` runs the rest of :func:`~ds_registration.scan.pipeline.register_scan_to_template`
(:func:`~ds_registration.scan.pipeline.register_scan_mesh`) and writes the same files as ``ds-registration register``
(:func:`~ds_registration.scan.outputs.write_scan_registration`) — exactly once: into a staging folder, then
renamed onto ``OUT/<stem>/`` with a rename that fails if another attempt got there first (a retry after a
lost worker, say). Errors of the scan are returned as a record, not raised, so the batch goes on.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import shutil
import socket
import time
import traceback
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from ds_registration.config import Config, load_config
from ds_registration.display import CompactRepr
from ds_registration.geometry.io import read_mesh
from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.matching.remeshed_inputs import regularise_input
from ds_registration.matching.weights import load_weights, weights_option
from ds_registration.batch.jobs import ScanJob, is_finished, read_scan

logger = logging.getLogger(__name__)

__all__ = ["BatchTemplate", "MeshedScan", "prepare_template", "mesh_job", "register_job", "STAGING", "quality_summary", "finished_record", "set_threads", "warm_up"]

#: Hidden folder inside OUT where scans are written before they are renamed into place.
STAGING = ".batch-staging"
# The verdict's headline figures copied into summary.json (the full verdict is in each result.json).
_QUALITY_KEYS = ("ok", "verdict_ok", "warnings", "fitness", "inlier_rmse", "residual_median", "residual_p95",
                 "stretched_edge_fraction", "cycle_error_mean_over_sqrt_area", "partial", "observed_fraction", "weights")


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class BatchTemplate(CompactRepr):
    """Everything a task needs besides its scan, built once on the client and sent to every worker once.

    Attributes
    ----------
    path : the template file, for the records.
    vertices, faces : the template mesh as read (template units), for the pictures.
    matched : what the matcher takes — the :class:`PreparedShape` (normalised, eigenpairs, SHOT), or the
        raw ``(V, F)`` when the config remeshes irregular inputs and the template is one (the matcher then
        works on a remeshed stand-in, which a prepared shape would skip).
    model : the loaded feature network, None (untrained features) or ``"auto"`` (each scan's registration picks a
        shipped set by the shapes' spectra, ``matching.domains``).
    weights : the weights file used, ``"auto"`` or None, for the records.
    config : the effective configuration.
    seconds : how long the preparation took.
    """

    path: str
    vertices: np.ndarray
    faces: np.ndarray
    matched: Any
    model: Any
    weights: "str | None"
    config: Config
    seconds: float


def prepare_template(path: "str | os.PathLike", config: Any = None, weights: Any = "auto") -> BatchTemplate:
    """Read and prepare the template (cached on disk like every preprocessing) and load the weights once."""
    t = time.perf_counter()
    cfg = load_config(config)
    vertices, faces = read_mesh(path)
    matched: Any = (vertices, faces)
    if regularise_input(matched, cfg)[2] is None:  # used as it is: prepare it here, once
        matched = preprocess(matched, cfg, cache=cfg.cache.enabled)
    else:
        logger.info("%s is irregularly sampled or has holes: each worker matches through a stand-in (prepared there)", path)
    weights_path = weights_option(weights)
    model = weights_path
    if weights_path not in (None, "auto"):
        model = load_weights(weights_path, expected={"in_channels": 352, "out_channels": cfg.features.out_channels})
    return BatchTemplate(str(path), vertices, faces, matched, model, None if weights_path is None else str(weights_path), cfg,
                         time.perf_counter() - t)


def quality_summary(quality: dict) -> dict:
    """The headline of a scan's quality verdict (``result.json`` has all of it)."""
    return {k: quality[k] for k in _QUALITY_KEYS if k in quality}


def finished_record(job: ScanJob, out: Path, **extra) -> dict:
    """The record of a scan whose folder is already there, read from its ``result.json``."""
    summary = json.loads((out / job.stem / "result.json").read_text(encoding="utf-8"))
    quality = summary.get("quality", {})
    return {"scan": job.path, "output": str(out / job.stem), "status": "ok" if quality.get("ok") else "not_ok",
            "reason": None if quality.get("ok") else "; ".join(quality.get("warnings", [])) or "quality verdict failed",
            "timings": summary.get("timings", {}), "quality": quality_summary(quality),
            "write_id": summary.get("batch", {}).get("write_id"), **extra}


# Environment variables read by thread pools when their library loads: those loaded later in the task
# (fast_simplification bundles its own OpenMP, imported lazily by the remesher) start with the same limit.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def set_threads(threads: int) -> None:
    """Compute threads of this task: torch's intra-op pool and the BLAS/OpenMP pools (process-wide), those
    already loaded and those loaded later."""
    import torch
    from threadpoolctl import threadpool_limits

    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    threadpool_limits(limits=threads)


def warm_up(threads: int) -> None:
    """Import the registration's libraries in a worker, with its thread limit, before its first task
    (:class:`~ds_registration.batch.worker_setup.BatchWorkerSetup`)."""
    set_threads(threads)
    import ds_registration.scan.pipeline  # noqa: F401  (torch, open3d, scipy, the matching modules)
    import ds_registration.scan.outputs  # noqa: F401  (the writers)

    try:
        import fast_simplification  # noqa: F401  (the remesher's, with its own OpenMP)
    except ImportError:
        pass


def _write_once(out: Path, job: ScanJob, result, points: np.ndarray, template: BatchTemplate, extra: dict, write_id: str) -> bool:
    """Write the scan's folder exactly once; False when another attempt already wrote it."""
    from ds_registration.scan.outputs import OutputFolder, write_scan_registration

    staged = out / STAGING / f"{job.stem}.{write_id}"
    with OutputFolder(staged) as folder:  # complete or absent, full-disk errors named
        write_scan_registration(folder, result, points, template.vertices, config=template.config, extra=extra)
    try:
        os.rename(staged, out / job.stem)  # atomic; fails when a non-empty folder is already there
    except OSError as exc:
        shutil.rmtree(staged, ignore_errors=True)
        if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
            return False
        raise
    return True


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class MeshedScan(CompactRepr):
    """A scan read and meshed on a worker (:func:`mesh_job`), waiting for its registration.

    Attributes
    ----------
    job : the scan.
    mesh : the :class:`~ds_registration.scan.meshing.ScanMesh` the template is registered onto.
    points : the scan's points as given (a mesh scan: its vertices), for the outputs.
    normals : the points' normals when the file had them (the partial path uses them), else None.
    kept : indices of the points left after the support planes were removed (``scan.support_planes``), or None: the
        registration sees ``points[kept]``, the outputs index ``points``.
    timings : ``read`` and ``scan_meshing`` seconds.
    seconds, cpu_seconds : wall and worker-process CPU time of the stage.
    started : when the stage began (Unix time), for the batch's timeline.
    """

    job: ScanJob
    mesh: Any
    points: np.ndarray
    normals: "np.ndarray | None"
    timings: dict
    seconds: float
    cpu_seconds: float
    started: float
    kept: "np.ndarray | None" = None


def _failed_record(job: ScanJob, exc: BaseException, seconds: float) -> dict:
    logger.warning("scan %s failed: %s", job.path, exc)
    return {"scan": job.path, "output": None, "status": "failed", "reason": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=6), "worker": _worker_name(), "seconds": seconds}


def mesh_job(job: ScanJob, config: Config, threads: int = 1, template_flat: "tuple[float, float] | None" = None) -> "MeshedScan | dict":
    """Read one scan and mesh it (the template only through ``template_flat``, its
    :func:`~ds_registration.scan.background.largest_flat_area`: a point cloud loses its support planes first when it is
    given); a scan that cannot be read or meshed gives its ``"failed"`` record instead, which :func:`register_job`
    passes on."""
    from ds_registration.scan.background import without_support_planes
    from ds_registration.scan.meshing import as_points
    from ds_registration.scan.pipeline import mesh_scan

    t0, cpu0, started = time.perf_counter(), time.process_time(), time.time()
    set_threads(threads)
    try:
        scan, normals = read_scan(job.path)
        read_seconds = time.perf_counter() - t0
        timings = {"read": read_seconds}
        kept = None
        given, given_normals = scan, normals
        if template_flat is not None and not isinstance(scan, tuple):
            t = time.perf_counter()
            scan, normals, _, kept, planes = without_support_planes(as_points(scan), normals, None, None, None,
                                                                    seed=config.seed, template_flat=template_flat)
            kept = kept if planes else None
            timings["support_planes"] = time.perf_counter() - t
        t = time.perf_counter()
        mesh, points = mesh_scan(scan, normals=normals, config=config)
        timings["scan_meshing"] = time.perf_counter() - t
    except Exception as exc:  # this scan's record; the batch goes on
        return _failed_record(job, exc, time.perf_counter() - t0)
    if kept is not None:
        points, normals = np.asarray(given, dtype=np.float64), given_normals
    return MeshedScan(job, mesh, points, normals, timings, time.perf_counter() - t0, time.process_time() - cpu0, started, kept)


def register_job(meshed: "MeshedScan | dict", template: BatchTemplate, out: "str | os.PathLike", threads: int = 1) -> dict:
    """Register ``template`` onto one meshed scan and write ``OUT/<stem>/``; returns the scan's record.

    The record: ``status`` ``"ok"`` (written, verdict ok), ``"not_ok"`` (written, the verdict failed:
    ``reason`` says why) or ``"failed"`` (nothing written: ``reason`` is the error); ``timings`` (seconds
    per stage, with ``read`` and ``scan_meshing`` from :func:`mesh_job` and ``write``), ``quality`` (the
    verdict's headline), ``worker``, ``seconds`` and ``cpu_seconds`` (both stages; CPU of the worker process
    meanwhile: how much of a core the scan really had), ``timeline`` (Unix times the stages began and ended).
    """
    from ds_registration.scan.pipeline import register_scan_mesh

    if isinstance(meshed, dict):  # reading or meshing failed: its record
        return meshed
    job = meshed.job
    out = Path(out)
    t0, cpu0, registration_started = time.perf_counter(), time.process_time(), time.time()
    worker = _worker_name()
    if is_finished(out, job.stem):  # a retry after the worker that wrote it was lost
        return finished_record(job, out, worker=worker, seconds=0.0, note="written by an earlier attempt")
    set_threads(threads)
    write_id = uuid.uuid4().hex[:12]
    try:
        kept = meshed.kept
        points = meshed.points if kept is None else meshed.points[kept]
        normals = meshed.normals if kept is None or meshed.normals is None else meshed.normals[kept]
        result = register_scan_mesh(meshed.mesh, points, template.matched, normals=normals, config=template.config,
                                    weights=template.model)
        if kept is not None:  # the outputs index the points as given
            result.template_to_scan_point = kept[result.template_to_scan_point]
            result.quality["support_plane_points"] = len(meshed.points) - len(kept)
        t = time.perf_counter()
        extra = {"scan": job.path, "template": template.path, "batch": {"write_id": write_id, "worker": worker, "threads": threads}}
        result.timings = {**meshed.timings, **result.timings}
        written = _write_once(out, job, result, meshed.points, template, extra, write_id)
        timings = {**result.timings, "write": time.perf_counter() - t}
    except Exception as exc:  # any failure of this scan is its record; the batch goes on
        return _failed_record(job, exc, meshed.seconds + time.perf_counter() - t0)
    seconds = meshed.seconds + time.perf_counter() - t0
    if not written:
        return finished_record(job, out, worker=worker, seconds=seconds, note="written by another attempt")
    quality = result.quality
    return {"scan": job.path, "output": str(out / job.stem), "status": "ok" if quality["ok"] else "not_ok",
            "reason": None if quality["ok"] else "; ".join(quality["warnings"]), "timings": timings,
            "quality": quality_summary(quality), "write_id": write_id, "worker": worker, "seconds": seconds,
            "cpu_seconds": meshed.cpu_seconds + time.process_time() - cpu0,  # below seconds x threads when cores are short
            "timeline": {"meshing_started": meshed.started, "registration_started": registration_started, "finished": time.time()}}


def _worker_name() -> str:
    """The Dask worker's address when running on one, else host and process id."""
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"
