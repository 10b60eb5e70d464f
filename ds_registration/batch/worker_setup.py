"""What every Dask worker of a batch does once, before its first task: import the registration's libraries
with the batch's thread limit.

Why before: a worker unpickles a task's function in its task thread and the scattered template in its
event-loop thread; when both are the first to import the same modules (``ds_registration.batch``, the matching
modules, torch), Python's per-module import locks can deadlock (measured: ``_DeadlockError ... _ModuleLock
('ds_registration.batch.jobs')`` in a worker, the batch stuck). A worker plugin runs on every worker — those there
when the batch starts and those that join later — before it is given work.
"""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["BatchWorkerSetup"]


class BatchWorkerSetup(WorkerPlugin):
    """Imports the scan chain (:func:`~ds_registration.batch.task.warm_up`) with ``threads`` compute threads."""

    name = "ds-registration-batch-imports"

    def __init__(self, threads: int):
        self.threads = int(threads)

    def setup(self, worker) -> None:
        from ds_registration.batch.task import warm_up

        warm_up(self.threads)
