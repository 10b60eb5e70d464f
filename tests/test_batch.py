"""Batch registration on Dask: a local cluster, a real scheduler with two worker processes, a killed worker.

Small generated scans (a bumpy sphere, bent and moved; two point clouds and one mesh) and a small
configuration keep each registration at a few seconds.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SMALL
from ds_registration.batch.engine import batch_exit_status
from ds_registration.batch.jobs import BatchInputError, find_scans
from ds_registration.batch.task import STAGING
from ds_registration.cli import main
from ds_registration.evaluation import synthetic
from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.geometry.io import read_mesh, write_mesh

REGISTER_FILES = {"deformed_template.ply", "scan_mesh.ply", "correspondences.npz", "residuals.npy", "result.json", "registration.png"}
SCANS = ("scan0", "scan1", "scan2")


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """template.ply, scans/{scan0,scan1}.npy (clouds with normals), scans/scan2.ply (a mesh), broken.xyz, small.yaml."""
    import yaml

    root = tmp_path_factory.mktemp("batch")
    (root / "scans").mkdir()
    v, f = synthetic.blob(4, seed=0)
    write_mesh(root / "template.ply", v, f)
    for s in range(3):
        moved = synthetic.rigid_motion(synthetic.bend(v, 0.3 + 0.1 * s), seed=s, max_angle_deg=30)
        if s < 2:
            scan = simulate_scan(moved, f, target_points=6000, seed=s)
            np.save(root / "scans" / f"scan{s}.npy", np.hstack([scan.points, scan.normals]))
        else:
            write_mesh(root / "scans" / f"scan{s}.ply", moved, f)
    (root / "broken.xyz").write_text("not a point cloud\n")
    config = {**SMALL, "refinement": {"k_max": 100, "levels": 12}, "remesh": {"target_vertices": 1500}, "scan": {"poisson_depth": 6}}
    (root / "small.yaml").write_text(yaml.safe_dump(config))
    return root


def _batch_argv(case, out, *extra):
    return ["-q", "batch", str(case / "scans"), str(case / "template.ply"), "-o", str(out), "--config", str(case / "small.yaml"), *extra]


@pytest.fixture(scope="module")
def local_run(case, tmp_path_factory):
    """The scans and a broken file through a local cluster of 2 workers x 1 thread."""
    out = tmp_path_factory.mktemp("local") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DS_REGISTRATION_CACHE", str(out.parent / "cache"))
        argv = _batch_argv(case, out, "--workers", "2")
        code = main(argv[:3] + [str(case / "broken.xyz")] + argv[3:])
    return out, code


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _same_outputs(a: Path, b: Path) -> None:
    """The same registration: equal maps and verdict, the same positions (to rounding)."""
    ca, cb = np.load(a / "correspondences.npz"), np.load(b / "correspondences.npz")
    for key in ("template_to_scan_point", "template_to_scan_vertex", "scan_vertex_to_template"):
        np.testing.assert_array_equal(ca[key], cb[key], err_msg=key)
    np.testing.assert_allclose(ca["confidence"], cb["confidence"], atol=1e-9)
    np.testing.assert_allclose(read_mesh(a / "deformed_template.ply")[0], read_mesh(b / "deformed_template.ply")[0], atol=1e-9)
    np.testing.assert_array_equal(read_mesh(a / "scan_mesh.ply")[1], read_mesh(b / "scan_mesh.ply")[1])
    qa, qb = (json.loads((p / "result.json").read_text())["quality"] for p in (a, b))
    assert (qa["ok"], qa["warnings"]) == (qb["ok"], qb["warnings"])
    assert json.loads((a / "result.json").read_text())["parameters"] == json.loads((b / "result.json").read_text())["parameters"]


def test_find_scans(tmp_path):
    (tmp_path / "s").mkdir()
    for name in ("b10.npy", "b2.ply", "b1.pcd", "notes.txt", ".hidden.ply"):
        (tmp_path / "s" / name).write_text("")
    assert [j.stem for j in find_scans(tmp_path / "s")] == ["b1", "b2", "b10"]
    assert [j.stem for j in find_scans(str(tmp_path / "s" / "b*.p*"))] == ["b1", "b2"]
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "b2.npy").write_text("")
    with pytest.raises(BatchInputError, match="both write the output folder b2/"):
        find_scans([tmp_path / "s", tmp_path / "t"])
    with pytest.raises(BatchInputError, match="no scans found"):
        find_scans(str(tmp_path / "s" / "*.obj"))
    with pytest.raises(BatchInputError, match="no such file"):
        find_scans(tmp_path / "missing")


def test_local_cluster_writes_every_scan_and_records_the_failure(local_run, case):
    out, code = local_run
    summary = _summary(out)
    assert code == 1 and summary["finished"] and summary["executor"]["workers"] == 2
    assert {p.name for p in out.iterdir()} == {*SCANS, "summary.json"}  # no staging left, nothing for the broken file
    for stem in SCANS:
        assert {p.name for p in (out / stem).iterdir()} == REGISTER_FILES
        record = summary["scans"][stem]
        assert record["status"] in ("ok", "not_ok") and record["output"] == str(out / stem)
        assert {"read", "scan_meshing", "deep_shells", "write"} <= set(record["timings"])
        assert record["quality"]["ok"] == (record["status"] == "ok") and "fitness" in record["quality"]
        assert record["write_id"] == json.loads((out / stem / "result.json").read_text())["batch"]["write_id"]
    broken = summary["scans"]["broken"]
    assert broken["status"] == "failed" and "broken.xyz" in broken["reason"] and broken["output"] is None
    assert summary["counts"]["failed"] == 1 and summary["counts"]["ok"] + summary["counts"]["not_ok"] == 3
    assert summary["template_seconds"] > 0 and summary["weights"] == "auto"  # each registration picks by the shapes
    assert {summary["scans"][stem]["quality"]["weights"] for stem in SCANS} == {"animals"}  # blobs lean to the animal domain


def test_batch_outputs_equal_register(local_run, case, tmp_path):
    """The batch (prepared template, scattered weights, 1 thread) gives what `register` gives with 1 thread."""
    import torch
    from threadpoolctl import threadpool_limits

    out, _ = local_run
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            for stem, suffix in (("scan0", ".npy"),):
                code = main(["-q", "register", str(case / "scans" / f"{stem}{suffix}"), str(case / "template.ply"), "-o", str(tmp_path / stem),
                             "--config", str(case / "small.yaml")])
                assert code == (0 if _summary(out)["scans"][stem]["status"] == "ok" else 3)
                _same_outputs(out / stem, tmp_path / stem)
    finally:
        torch.set_num_threads(threads)


def test_rerun_skips_finished_scans(local_run, case, capsys):
    out, _ = local_run
    before = {stem: (out / stem / "result.json").stat() for stem in SCANS}
    argv = _batch_argv(case, out, "--workers", "1")
    assert main(argv[:3] + [str(case / "broken.xyz")] + argv[3:]) == 1  # the broken file is retried, and fails again
    assert "1 scans failed" in capsys.readouterr().err
    summary = _summary(out)
    assert summary["counts"]["resumed"] == 3 and summary["counts"]["failed"] == 1
    for stem in SCANS:
        after = (out / stem / "result.json").stat()
        assert (after.st_ino, after.st_mtime_ns) == (before[stem].st_ino, before[stem].st_mtime_ns)  # not rewritten
        assert summary["scans"][stem]["resumed"]


def _wait(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
def test_scheduler_and_two_worker_processes_survive_a_killed_worker(local_run, case, tmp_path):
    """`dask scheduler` + 2 `dask worker` processes on 127.0.0.1; mid-batch, a worker holding an unwritten scan
    is killed: its scan is retried on the other, every scan is written exactly once, the outputs equal the
    local cluster's."""
    from distributed import Client

    out, logs = tmp_path / "out", tmp_path / "logs"
    logs.mkdir()
    scheduler_file = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen] = []

    def start(name: str, *argv: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-m", *argv], stdout=open(logs / f"{name}.log", "wb"), stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        procs.append(proc)
        return proc

    try:
        start("scheduler", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
              "--scheduler-file", str(scheduler_file))
        _wait(scheduler_file.is_file, 60, "the scheduler")
        address = json.loads(scheduler_file.read_text())["address"]
        for i in range(2):
            start(f"worker{i}", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                  "--host", "127.0.0.1", "--name", f"w{i}")
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=90)
            pids = client.run(os.getpid)
            batch = start("batch", "ds_registration.cli", *_batch_argv(case, out, "--scheduler", address))
            # Mid-batch (one scan done), kill a worker that holds a scan not yet written.
            _wait(lambda: (out / "summary.json").is_file() and any(r.get("worker") for r in _summary(out)["scans"].values()),
                  400, "the first scan")

            def holder():
                for worker, keys in client.processing().items():
                    held = [stem for stem in SCANS for key in keys if f"register-{stem}-" in str(key) and not (out / stem).exists()]
                    if held:
                        return worker, held

            victim, lost = _wait(holder, 120, "a worker holding an unwritten scan")
            os.kill(pids[victim], signal.SIGKILL)
            code = batch.wait(timeout=600)
        summary = _summary(out)
        assert code == batch_exit_status(summary) and summary["counts"]["failed"] == 0, (logs / "batch.log").read_text()
        assert summary["executor"]["scheduler"] == address
        assert {p.name for p in out.iterdir()} == {*SCANS, "summary.json"}  # staging cleaned
        for stem in lost:
            assert summary["scans"][stem]["worker"] != victim  # lost with the worker, done by the other
        for stem in SCANS:
            record = summary["scans"][stem]
            assert {p.name for p in (out / stem).iterdir()} == REGISTER_FILES
            assert record["write_id"] == json.loads((out / stem / "result.json").read_text())["batch"]["write_id"]  # one write
            _same_outputs(out / stem, local_run[0] / stem)
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_evaluate_runs_its_pairs_on_the_dask_executor(tmp_path, capsys):
    """`evaluate --workers 2`: the pairs go to a local cluster; the same records as one by one."""
    from test_datasets import _fake_faust

    _fake_faust(tmp_path / "data", ids=(80, 84, 90, 94))
    common = ["-q", "evaluate", "--dataset", "faust_r", "--pairs", "2", "--method", "xyz_nn", "--weights", "none",
              "--data-root", str(tmp_path / "data"), "--allow-code-change"]
    assert main([*common, "--out", str(tmp_path / "serial")]) == 0
    assert main([*common, "--out", str(tmp_path / "dask"), "--workers", "2"]) == 0
    serial, dask = (json.loads((tmp_path / name / "results.json").read_text()) for name in ("serial", "dask"))
    assert sorted(dask["pairs"]) == sorted(serial["pairs"]) == ["080-084", "090-094"]
    for key, record in serial["pairs"].items():
        assert dask["pairs"][key]["mean_error_x100"] == record["mean_error_x100"]
    assert "--workers 2" in dask["command"] and not dask["failed"]


async def _lose_worker(dask_scheduler, address):
    await dask_scheduler.remove_worker(address, stimulus_id="test-lost", expected=False, close=True)


def test_the_shared_template_survives_the_loss_of_every_worker_holding_it():
    """The template every registration needs is recomputed when the only worker holding it is lost
    (scattered data would be forgotten, and every scan waiting for it cancelled)."""
    from distributed import Client, LocalCluster, wait

    from ds_registration.batch.engine import _recoverable

    template = np.arange(12.0).reshape(4, 3)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        shared = _recoverable(client, template, key="template-test")
        wait(shared)
        (holder,) = client.who_has(shared)[shared.key]
        assert client.submit(lambda t: float(t.sum()), shared, workers=[holder], pure=False).result() == 66.0
        client.run_on_scheduler(_lose_worker, address=holder)  # abrupt: its data goes with it, nothing handed over
        (survivor,) = [w for w in client.scheduler_info()["workers"] if w != holder]
        again = client.submit(lambda t: float(t.sum()), shared, workers=[survivor], pure=False)
        assert again.result(timeout=60) == 66.0
