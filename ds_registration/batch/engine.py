"""Many registrations on Dask: a local cluster on this machine, or an existing scheduler and its workers.

Why Dask (``dask.distributed``): a well-kept engine does what a home-made pool would have to grow — worker
processes, scheduling, retrying the tasks of a lost worker, a memory limit per worker, a dashboard — and the
same code runs on one machine (:class:`distributed.LocalCluster`) or on many (``dask scheduler`` and
``dask worker`` started by the user, ``scheduler="tcp://host:8786"``).

:func:`run_batch` registers one template onto every scan of a folder: the template is prepared once
(:func:`~ds_registration.batch.task.prepare_template`) and scattered to every worker once; two tasks per scan —
its meshing (:func:`~ds_registration.batch.task.mesh_job`, which needs no template, so the workers mesh the
first scans while the client prepares the template) and its registration
(:func:`~ds_registration.batch.task.register_job`, preferred over meshing the next scan as soon as it can run) — write ``OUT/<stem>/`` atomically with the same files as
``ds-registration register``; scans already there are skipped (resume); a failing scan is recorded and the
batch goes on. ``OUT/summary.json`` holds, per scan, its status, reason, timings and quality verdict; it is
rewritten (atomically) after every scan, so it can be watched while the batch runs.

:func:`map_unordered` is the same executor for other work (``ds-registration evaluate --workers``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import logging
import os
import shutil
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from ds_registration.batch.jobs import ScanJob, find_scans, is_finished
from ds_registration.batch.task import STAGING, finished_record, mesh_job, prepare_template, register_job, set_threads
from ds_registration.config import load_config

logger = logging.getLogger(__name__)

__all__ = ["ExecutorSettings", "dask_client", "map_unordered", "run_batch", "SUMMARY_FORMAT", "batch_exit_status"]

SUMMARY_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class ExecutorSettings:
    """Where the tasks run.

    workers : worker processes of the local cluster (ignored with ``scheduler``).
    threads_per_worker : compute threads (torch, BLAS) of each task; each worker runs one task at a time.
    scheduler : address of a running ``dask scheduler`` (``tcp://host:8786``); None = a local cluster.
    memory_limit : per local worker (``"4GB"``, bytes, or ``"auto"`` = this machine's memory / workers);
        a worker above it is restarted by its nanny and its task retried elsewhere.
    """

    workers: int = 1
    threads_per_worker: int = 1
    scheduler: "str | None" = None
    memory_limit: "str | int" = "auto"

    def __post_init__(self):
        if self.workers < 1 or self.threads_per_worker < 1:
            raise ValueError(f"workers and threads per worker must be >= 1, got {self.workers} and {self.threads_per_worker}")

    def describe(self) -> dict:
        return {"scheduler": self.scheduler or "local", "workers": None if self.scheduler else self.workers,
                "threads_per_worker": self.threads_per_worker, "memory_limit": None if self.scheduler else self.memory_limit}


@contextlib.contextmanager
def dask_client(settings: ExecutorSettings) -> Iterator[Any]:
    """A :class:`distributed.Client` on a local cluster, or connected to ``settings.scheduler``; closed after."""
    import dask
    from distributed import Client, LocalCluster

    if settings.scheduler:
        try:
            client = Client(settings.scheduler, timeout="20s")
        except OSError as exc:
            raise OSError(f"cannot reach the Dask scheduler at {settings.scheduler}: {exc}") from exc
        workers = client.scheduler_info().get("workers", {})
        logger.info("connected to %s: %d workers", settings.scheduler, len(workers))
        if not workers:
            logger.warning("the scheduler at %s has no workers yet: the tasks wait for one (dask worker %s)",
                           settings.scheduler, settings.scheduler)
        with client:
            yield client
        return
    dashboard = ":8787" if importlib.util.find_spec("bokeh") else None  # the dashboard needs bokeh
    # One Dask thread per worker: a worker registers one scan at a time, with threads_per_worker compute threads.
    # Dask's statistical profiler samples every worker thread's stack every 10 ms: measured, it is most of the
    # CPU a 1 x 1 batch spends beyond the registrations themselves; the batch does not read its profiles.
    with dask.config.set({"distributed.worker.profile.enabled": False}), LocalCluster(n_workers=settings.workers, threads_per_worker=1, processes=True, memory_limit=settings.memory_limit,
                      dashboard_address=dashboard, silence_logs=logging.WARNING) as cluster, Client(cluster) as client:
        if dashboard:
            logger.info("Dask dashboard: %s", client.dashboard_link)
        yield client


def _with_threads(fn: Callable, args: tuple, threads: int):
    """Run ``fn(*args)`` with ``threads`` compute threads, in this process and in subprocesses it starts."""
    set_threads(threads)
    return fn(*args)


def map_unordered(fn: Callable, tasks: Iterable[tuple], settings: ExecutorSettings) -> Iterator[tuple[int, Any]]:
    """``fn(*task)`` for every task on the Dask executor of ``settings``; yields ``(index, result)`` as they
    finish. An exception of a task (or the loss of its workers beyond Dask's retries) is re-raised."""
    from distributed import as_completed

    tasks = list(tasks)
    with dask_client(settings) as client:
        futures = {client.submit(_with_threads, fn, task, settings.threads_per_worker, pure=False): i for i, task in enumerate(tasks)}
        for future in as_completed(futures):
            yield futures[future], future.result()


def _held(value: Any) -> Any:
    return value


def _recoverable(client, value: Any, key: str):
    """``value`` as a future the scheduler can recompute: a task holding the value in its own spec.

    Scattered data has no recipe: when every worker holding it is lost, Dask forgets it and cancels every
    task that needs it. A broadcast does not prevent that, because the active memory manager (on by default)
    drops replicas no queued task on that worker needs yet; a killed worker then took the template's only
    copy and the scans waiting for it failed "already forgotten". The scheduler keeps this task's spec (the
    pickled template, tens of MB, once) and recomputes it on a surviving worker."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sending large graph", category=UserWarning)  # the point here
        return client.submit(_held, value, key=key, pure=False, priority=20)


def _clean_staging(out: Path) -> None:
    """Staging folders left by a killed run or a lost worker: never a finished scan, safe to remove."""
    shutil.rmtree(out / STAGING, ignore_errors=True)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str), encoding="utf-8")
    os.replace(tmp, path)


def _counts(records: dict) -> dict:
    counts = {"ok": 0, "not_ok": 0, "failed": 0, "resumed": 0}
    for record in records.values():
        counts[record["status"]] = counts.get(record["status"], 0) + 1
        counts["resumed"] += bool(record.get("resumed"))
    return counts


def _lost_record(job: ScanJob, exc: BaseException) -> dict:
    return {"scan": job.path, "output": None, "status": "failed", "worker": None,
            "reason": f"the task was lost with its workers ({type(exc).__name__}: {exc}); out of memory?"}


def batch_exit_status(summary: dict) -> int:
    """0: every scan ok; 3: all written but some verdicts failed (like ``register``); 1: some scans failed."""
    counts = summary["counts"]
    return 1 if counts["failed"] else 3 if counts["not_ok"] else 0


def run_batch(
    scans: "str | os.PathLike | Iterable",
    template: "str | os.PathLike",
    out: "str | os.PathLike",
    *,
    config: Any = None,
    weights: Any = "auto",
    executor: ExecutorSettings = ExecutorSettings(),
    progress: bool = True,
    command: str = "",
) -> dict:
    """Register ``template`` onto every scan of ``scans`` (see :func:`~ds_registration.batch.jobs.find_scans`);
    returns the summary also written to ``OUT/summary.json``.

    The batch adds no variation (workers, scheduler, order): every task uses the same prepared template,
    config and seed. Outputs depend on ``threads_per_worker`` at rounding level (torch's reductions split work
    by thread), not on how many workers run them or where (docs/batch.md).
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    jobs = find_scans(scans)
    jobs = [ScanJob(j.stem, str(Path(j.path).resolve())) for j in jobs]  # workers may run elsewhere
    out = Path(out).resolve()
    todo = [j for j in jobs if not is_finished(out, j.stem)]
    records = {j.stem: finished_record(j, out, resumed=True) for j in jobs if j not in todo}
    summary = {"format": SUMMARY_FORMAT, "command": command, "template": str(template), "out": str(out),
               "config": None if config is None or not isinstance(config, (str, os.PathLike)) else str(config),
               "executor": executor.describe(), "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
               "scans_total": len(jobs), "finished": False}

    def save(done: bool = False) -> None:
        summary.update(counts=_counts(records), seconds=round(time.perf_counter() - t0, 3), finished=done,
                       scans={j.stem: records[j.stem] for j in jobs if j.stem in records})
        _write_json(out / "summary.json", summary)

    logger.info("%d scans, %d already done, %d to register", len(jobs), len(records), len(todo))
    if todo:
        cfg = load_config(config)
        with dask_client(executor) as client:  # first: an unreachable scheduler fails before any work
            from distributed import as_completed

            from concurrent.futures import ThreadPoolExecutor

            from ds_registration.batch.worker_setup import BatchWorkerSetup

            threads = executor.threads_per_worker
            tag = os.urandom(4).hex()  # keys unique to this run: a shared scheduler may hold an earlier batch's
            # The template is prepared here while the workers import their libraries and then mesh the first
            # scans (no template needed); a registration that can run is preferred over meshing the next scan.
            flat = _template_flat_area(template, cfg)
            with ThreadPoolExecutor(1) as pool:
                preparing = pool.submit(prepare_template, template, cfg, weights)
                client.register_plugin(BatchWorkerSetup(threads))  # every worker imports before its first task
                meshed = {job.stem: client.submit(mesh_job, job, cfg, threads, flat, key=f"mesh-{job.stem}-{tag}", pure=False)
                          for job in todo}
                prepared = preparing.result()
            summary.update(weights=prepared.weights, template_seconds=round(prepared.seconds, 3))
            logger.info("template prepared in %.1f s", prepared.seconds)
            out.mkdir(parents=True, exist_ok=True)
            _clean_staging(out)  # before any registration can stage its folder there
            save()
            shared = _recoverable(client, prepared, key=f"template-{tag}")
            futures = {client.submit(register_job, meshed[job.stem], shared, str(out), threads,
                                     key=f"register-{job.stem}-{tag}", pure=False, priority=10): job for job in todo}
            bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="scans", unit="scan", disable=not progress)
            for future in as_completed(futures):
                job = futures[future]
                try:
                    record = future.result()
                except Exception as exc:  # KilledWorker: the task outlived Dask's retries
                    record = _lost_record(job, exc)
                future.release()  # a result held by a worker lost later is then not recomputed
                meshed.pop(job.stem).release()
                records[job.stem] = record
                if record["status"] != "ok":
                    logger.warning("%s: %s: %s", job.stem, record["status"], record.get("reason"))
                save()
                bar.update(1)
                bar.set_postfix({k: v for k, v in _counts(records).items() if v}, refresh=False)
            bar.close()
    _clean_staging(out)
    save(done=True)
    return summary


def _template_flat_area(template, cfg):
    """The template's flattest part, which the meshing tasks need to tell support planes from the object (None when
    ``scan.support_planes`` keeps them)."""
    if cfg.scan.support_planes != "remove":
        return None
    from ds_registration.geometry.io import read_mesh
    from ds_registration.scan.background import largest_flat_area

    return largest_flat_area(*read_mesh(template), seed=cfg.seed)
