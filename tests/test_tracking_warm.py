"""The warm path of the tracker: bare point clouds, the template deformed in its own basis, gates, streams, resume.

Real runs, no mocks: a generated hard recording (a subject of another body shape than the template, fast
motion, four cameras); a coarse copy of the shipped template keeps the from-scratch frames (Deep Shells)
short where a test needs them.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ds_registration.assets.template import load_human_template, pose_template
from ds_registration.evaluation.sequence import hard_sequence, surface_error
from ds_registration.tracking.tracker import DeformableTracker

N_FRAMES = 5


@pytest.fixture(scope="module")
def template():
    t = load_human_template()
    return np.asarray(t.vertices, dtype=np.float64), np.asarray(t.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def frames():
    return list(hard_sequence(N_FRAMES, target_points=15_000, n_cameras=4, seed=1))


@pytest.fixture(scope="module")
def small_template(tmp_path_factory, template):
    """The template remeshed to 1500 vertices, written as a file: quick from-scratch frames."""
    from ds_registration.geometry.io import write_mesh
    from ds_registration.geometry.remesh import remesh

    v, f = remesh(*template, 1500, seed=0)
    path = tmp_path_factory.mktemp("tpl") / "small_template.ply"
    write_mesh(path, v, f)
    return path, v, f


SMALL = {"remesh": {"target_vertices": 1500}}


def test_warm_path_tracks_the_hard_recording(template, frames):
    tracker = DeformableTracker(template)
    tracker.restore(0, frames[0].truth)  # start from the truth: this test is about the warm frames
    errors = []
    for frame in frames[1:]:
        tracked = tracker.track(frame.points, normals=frame.normals)
        assert tracked.mode == "warm" and tracked.quality_ok, tracked.quality
        assert tracked.result is None and "fit" in tracked.timings and "prepare" in tracked.timings
        errors.append(surface_error(tracked.deformed_template_vertices, frame.truth, template[1]))
    assert np.mean(errors) < 2.5 and max(errors) < 4.0, errors
    # The geometry is the rest template deformed anew: the state's coefficients live in the template's basis.
    assert tracker.state.coefficients.shape == (tracker.basis.k_max, 3)


def test_bare_array_point_cloud_and_six_columns_are_accepted(template, frames):
    import open3d as o3d

    first, second = frames[0], frames[1]
    points = second.points.copy()
    points[::97] = np.nan  # damaged rows are dropped; the correspondences still index this array
    results = []
    for make in (lambda: points, lambda: np.hstack([points, second.normals]),
                 lambda: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(second.points))):
        tracker = DeformableTracker(template)
        tracker.restore(0, first.truth)
        tracked = tracker.track(make())
        assert tracked.mode == "warm" and tracked.index == 1
        assert tracked.template_to_point.shape == (len(template[0]),)
        assert np.isfinite(second.points[tracked.template_to_point]).all()
        results.append(surface_error(tracked.deformed_template_vertices, second.truth, template[1]))
    assert max(results) < 3.0, results  # normals from the file or estimated by Open3D: both track


def test_a_generator_of_frames_works_like_a_folder(template, small_template, tmp_path):
    from ros_free_nodes import Pipeline
    from ros_free_nodes.graph import graph_from_dict

    def live(n):  # a live source: frames appear one by one
        yield from hard_sequence(n, target_points=12_000, seed=2)

    stream = live(4)
    tracker = DeformableTracker(template)
    tracker.restore(0, next(stream).truth)  # frame 0 is known: the tracker was restored onto it
    tracked = list(tracker.track_frames(stream, start=1))
    assert [t.index for t in tracked] == [1, 2, 3] and all(t.mode == "warm" and t.quality_ok for t in tracked)

    path, _, _ = small_template
    graph = graph_from_dict({"output": str(tmp_path / "run"), "method": SMALL, "nodes": [
        # bare (n, 6) arrays: points and normals, no ground truth (it belongs to the full template)
        {"name": "frames", "type": "iterable_source", "output": "clouds",
         "params": {"frames": (np.hstack([f.points, f.normals]) for f in live(3))}},
        {"name": "track", "type": "tracking", "input": "clouds", "output": "results",
         "params": {"template": str(path), "weights": "none"}},
        {"name": "save", "type": "frame_sink", "input": "results"},
    ]})
    report = Pipeline(graph).run(progress=False)
    assert report.ok and report.processed["save"] == 3
    modes = [json.loads((tmp_path / "run" / "frames" / f"{i:06d}" / "result.json").read_text())["mode"] for i in range(3)]
    assert modes[0] == "scratch" and set(modes[1:]) <= {"warm", "reinit"}


def test_garbage_and_swapped_frames_reinitialise_and_never_become_the_start(small_template, frames):
    path, v, f = small_template
    tracker = DeformableTracker((v, f), SMALL, weights=None)
    first = tracker.track(frames[0].points, normals=frames[0].normals)
    assert first.mode == "scratch" and first.quality_ok, first.quality
    good_state = tracker.state

    rng = np.random.default_rng(0)
    lo, hi = frames[1].points.min(0), frames[1].points.max(0)
    garbage = tracker.track(rng.uniform(lo, hi, size=(5_000, 3)))
    assert not garbage.quality_ok and [a["mode"] for a in garbage.attempts] == ["warm", "reinit"]
    assert tracker.state is good_state  # a failed frame is not chained into the next start

    # Another body in another pose, lying down: the warm fit cannot follow, Deep Shells re-registers it.
    t = load_human_template()
    lying = pose_template(t, seed=5) @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T + frames[1].points.mean(0)
    from ds_registration.evaluation.scan_simulation import simulate_scan

    scan = simulate_scan(lying, t.faces, target_points=12_000, seed=3)
    swapped = tracker.track(scan.points, normals=scan.normals)
    assert swapped.attempts[0]["mode"] == "warm" and not swapped.attempts[0]["passes"]
    assert swapped.mode == "reinit" and swapped.quality_ok, swapped.attempts


def test_folder_run_resumes_each_frame_written_once(small_template, tmp_path):
    from ros_free_nodes import Pipeline
    from ros_free_nodes.graph import graph_from_dict
    from ros_free_nodes.recording import write_hard_recording

    path, _, _ = small_template
    rec = write_hard_recording(tmp_path / "rec", 4, target_points=12_000, seed=4, progress=False)

    def graph(limit):
        return graph_from_dict({"output": str(tmp_path / "run"), "method": SMALL, "nodes": [
            {"name": "frames", "type": "folder_source", "output": "clouds",
             "params": {"path": str(rec / "frames"), "ground_truth": "", "limit": limit}},
            {"name": "track", "type": "tracking", "input": "clouds", "output": "results",
             "params": {"template": str(path), "weights": "none"}},
            {"name": "save", "type": "frame_sink", "input": "results"},
            {"name": "summary", "type": "summary_sink", "input": "results"},
        ]})

    first = Pipeline(graph(3)).run(progress=False)  # stops after frame 2, as an interrupted run would
    assert first.ok and first.processed["save"] == 3
    second = Pipeline(graph(0)).run(progress=False)
    assert second.ok and second.processed["save"] == 1 and second.resumed_frames == [0, 1, 2]
    log = (tmp_path / "run" / "frames" / "written.log").read_text().split("\n")
    frames = [int(line.split()[0]) for line in log if line]
    assert sorted(frames) == list(range(4))  # each frame exactly once
    record = json.loads((tmp_path / "run" / "frames" / "000003" / "result.json").read_text())
    assert record["mode"] in ("warm", "reinit") and record["run_id"] == 2  # resumed from the stored frame 2
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["modes"].get("scratch") == 1


@pytest.fixture(scope="module")
def one_camera_frames():
    return list(hard_sequence(4, target_points=15_000, n_cameras=1, seed=1))


def test_one_sided_views_are_detected_and_back_facing_vertices_get_no_pairs(template, frames, one_camera_frames):
    from ds_registration.matching.basis_icp import WarmFitParams, facing_weights, prepare_frame

    tracker = DeformableTracker(template)
    basis, params = tracker.basis, WarmFitParams()
    one = one_camera_frames[0]
    seen_from_one = prepare_frame(basis, one.points, one.normals, params)
    assert seen_from_one.view_direction is not None  # normals towards one sensor: a one-sided view
    assert prepare_frame(basis, frames[0].points, frames[0].normals, params).view_direction is None  # four cameras
    truth = one.truth
    normals = basis.normals(truth)
    facing = facing_weights(seen_from_one, truth, normals, params)
    towards = normals @ seen_from_one.view_direction
    assert np.all(facing[towards < 0.0] == 0.0) and np.all(facing[towards > 0.2] == 1.0)
    # Known sensor centres take precedence: a vertex facing any of them keeps its pairs.
    with_cameras = prepare_frame(basis, one.points, one.normals, params, camera_locations=one.camera_locations)
    assert with_cameras.cameras is not None
    assert facing_weights(with_cameras, truth, normals, dataclasses.replace(params, visibility=False)) is None


def test_one_camera_warm_frames_are_better_with_visibility(template, one_camera_frames):
    errors = {}
    for visibility in (True, False):
        tracker = DeformableTracker(template)
        tracker.params = dataclasses.replace(tracker.params, visibility=visibility)
        tracker.restore(0, one_camera_frames[0].truth)
        errors[visibility] = [surface_error(tracker.track(f.points, normals=f.normals).deformed_template_vertices, f.truth, template[1])
                              for f in one_camera_frames[1:]]
    assert np.mean(errors[True]) < 0.85 * np.mean(errors[False]), errors
    assert np.mean(errors[True]) < 3.5, errors


def test_a_subject_walking_on_a_floor_is_tracked_as_without_it(template):
    floored = list(hard_sequence(4, target_points=25_000, n_cameras=4, seed=1, floor=1.0))
    tracker = DeformableTracker(template)
    tracker.restore(0, floored[0].truth)
    errors = []
    for frame in floored[1:]:
        tracked = tracker.track(frame.points, normals=frame.normals)
        assert tracked.mode == "warm" and tracked.quality_ok, tracked.quality
        errors.append(surface_error(tracked.deformed_template_vertices, frame.truth, template[1]))
        lowest = frame.truth @ np.array([0.0, 1.0, 0.0])
        matched = frame.points[tracked.template_to_point] @ np.array([0.0, 1.0, 0.0])
        assert (matched < lowest.min() - 0.005).mean() < 0.01  # indices into the frame as given; none on the floor
    assert len(tracker._support_planes) == 1  # found once, then checked per frame
    assert np.mean(errors) < 2.5 and max(errors) < 4.0, errors
