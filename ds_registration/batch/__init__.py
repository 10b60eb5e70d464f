"""Batch registration on Dask: one template onto many scans, on this machine or on a cluster.

Builds on :mod:`ds_registration.scan` (the scan-to-template chain and its output folders); the command line
(``ds-registration batch``, ``evaluate --workers``) sits on top. Dask is imported only when a batch runs.
"""

from ds_registration.batch.engine import ExecutorSettings, batch_exit_status, dask_client, map_unordered, run_batch
from ds_registration.batch.jobs import BatchInputError, ScanJob, find_scans, is_finished, read_scan
from ds_registration.batch.task import BatchTemplate, MeshedScan, mesh_job, prepare_template, register_job

__all__ = ["ExecutorSettings", "batch_exit_status", "dask_client", "map_unordered", "run_batch", "BatchInputError", "ScanJob",
           "find_scans", "is_finished", "read_scan", "BatchTemplate", "MeshedScan", "mesh_job", "prepare_template", "register_job"]
