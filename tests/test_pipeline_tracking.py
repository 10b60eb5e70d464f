"""End to end: a generated walk recording tracked from a folder and from bags; kill and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from ros_free_nodes import Pipeline, load_graph
from ros_free_nodes.bags import read_bag_clouds
from ros_free_nodes.recording import write_walk_recording

FRAMES = 5


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    # Five frames at the spacing of the 30-frame demo recording (one walk cycle over 30 frames).
    out = tmp_path_factory.mktemp("rec") / "walk"
    return write_walk_recording(out, FRAMES, target_points=20_000, cycles=FRAMES / 30, progress=False)


def _graph(tmp_path, source: dict, output: str) -> str:
    graph = {
        "output": str(tmp_path / output),
        "queue_size": 1,
        "method": {"remesh": {"target_vertices": 2500}},
        "nodes": [
            {"name": "frames", "output": "clouds", **source},
            {"name": "mesh", "type": "meshing", "input": "clouds", "output": "meshes"},
            {"name": "track", "type": "tracking", "input": "meshes", "output": "results"},
            {"name": "save", "type": "frame_sink", "input": "results"},
            {"name": "summary", "type": "summary_sink", "input": "results"},
        ],
    }
    path = tmp_path / f"{output}.yaml"
    path.write_text(yaml.safe_dump(graph))
    return str(path)


def test_recording_folder_and_bags_hold_the_same_frames(recording):
    meta = json.loads((recording / "recording.json").read_text())
    assert meta["frames"] == FRAMES and "CC0" in meta["licence"]
    from ds_registration.geometry.io import read_point_cloud

    folder = [read_point_cloud(recording / "frames" / f"frame_{i:06d}.ply") for i in range(FRAMES)]
    for bag in ("walk.bag", "walk_mcap"):
        clouds = list(read_bag_clouds(recording / bag))
        assert [c.index for c in clouds] == list(range(FRAMES))
        for (points, normals), cloud in zip(folder, clouds):
            np.testing.assert_allclose(cloud.points, points, atol=1e-5)  # float32 in the bag
            np.testing.assert_allclose(cloud.normals, normals, atol=1e-5)
    truth = [np.load(recording / "ground_truth" / f"frame_{i:06d}.npy") for i in range(FRAMES)]
    assert np.linalg.norm(truth[-1] - truth[0], axis=1).max() > 0.05  # the subject moves


def test_tracking_from_bag_warm_starts_and_tracks(recording, tmp_path):
    graph = _graph(tmp_path, {"type": "bag_source", "params": {"path": str(recording / "walk_mcap"),
                                                                "ground_truth": str(recording / "ground_truth")}}, "bag")
    report = Pipeline(load_graph(graph)).run(progress=False)
    assert report.ok and report.processed["save"] == FRAMES
    summary = json.loads((tmp_path / "bag" / "summary.json").read_text())
    modes = [r["mode"] for r in summary["per_frame"]]
    assert modes[0] == "scratch" and set(modes[1:]) <= {"warm", "reinit"} and "warm" in modes
    errors = [r["error_correspondence_mean"] for r in summary["per_frame"]]
    assert max(errors) < 0.04, errors  # metres, on a 1.7 m subject
    # The from-scratch rigid step (Open3D RANSAC) runs in parallel threads and is not bit-reproducible,
    # so one frame may fall just outside a quality gate on some runs; the errors above are the contract.
    assert summary["quality_ok"] >= FRAMES - 1, summary["per_frame"]


def test_killed_run_resumes_each_frame_written_once(recording, tmp_path):
    graph = _graph(tmp_path, {"type": "folder_source", "params": {"path": str(recording / "frames"),
                                                                   "ground_truth": str(recording / "ground_truth")}}, "run")
    log = tmp_path / "run" / "frames" / "written.log"
    cmd = [sys.executable, "-m", "ds_registration.cli", "-q", "pipeline", "run", graph]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if log.is_file() and len(log.read_text().split("\n")) > 2:  # two frames written
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = [int(line.split()[0]) for line in log.read_text().splitlines()]
    assert 2 <= len(first) < FRAMES

    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [line.split() for line in log.read_text().splitlines()]
    frames = [int(f) for f, _ in lines]
    assert sorted(frames) == list(range(FRAMES))  # every frame exactly once
    runs = {int(f): int(r) for f, r in lines}
    assert all(runs[i] == 1 for i in first) and all(runs[i] == 2 for i in set(frames) - set(first))
    resumed = json.loads((tmp_path / "run" / "frames" / f"{len(first):06d}" / "result.json").read_text())
    assert resumed["mode"] in ("warm", "reinit")  # started from the stored previous frame, not from scratch
    assert not list((tmp_path / "run" / "frames").glob(".*.partial"))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == FRAMES and summary["frames_this_run"] == FRAMES - len(first)


def test_scan_folder_graph_registers_each_scan(recording, tmp_path):
    graph = {
        "output": str(tmp_path / "scans"),
        "method": {"remesh": {"target_vertices": 2500}},
        "nodes": [
            {"name": "scans", "type": "folder_source", "output": "clouds",
             "params": {"path": str(recording / "frames"), "ground_truth": str(recording / "ground_truth"), "limit": 2}},
            {"name": "mesh", "type": "meshing", "input": "clouds", "output": "meshes"},
            {"name": "rigid", "type": "rigid_icp", "input": "meshes", "output": "aligned"},
            # As configs/pipeline_scan_folder.yaml: the default weights (the shipped human set). Measured on these
            # 2500-vertex walk frames of the CC0 template: 2.5–2.6 cm (docs/global_matching.md, session 11).
            {"name": "register", "type": "deep_shells", "input": "aligned", "output": "results"},
            {"name": "save", "type": "frame_sink", "input": "results"},
        ],
    }
    from ros_free_nodes.graph import graph_from_dict
    from ros_free_nodes.store import FrameStore

    report = Pipeline(graph_from_dict(graph)).run(progress=False)
    assert report.ok and report.processed["save"] == 2
    store = FrameStore(tmp_path / "scans")
    for i in (0, 1):
        record = store.record(i)
        assert record["mode"] == "scratch" and "rigid_icp" in record["timings"]
        assert record["error"]["correspondence_mean"] < 0.04
