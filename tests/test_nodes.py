"""The node framework: graph checks, concurrency, back-pressure, failure reports, sources."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ros_free_nodes import GraphError, Header, Node, Pipeline, PipelineError, PointCloudMsg, Sink, Source, register
from ros_free_nodes.graph import graph_from_dict


# Small real nodes for exercising the runner: a counting source, a sleeping stage, a failing stage.
@register("test_counter")
class Counter(Source):
    PARAMS = {"count": 5}
    emitted = 0

    def messages(self):
        for i in range(self.params["count"]):
            type(self).emitted = i + 1
            yield PointCloudMsg(Header(i), np.zeros((1, 3)))


@register("test_sleep")
class Sleep(Node):
    PARAMS = {"seconds": 0.1, "fail_on": -1}

    def process(self, message):
        if message.header.frame == self.params["fail_on"]:
            raise ValueError(f"bad frame {message.header.frame}")
        time.sleep(self.params["seconds"])
        return message


@register("test_collect")
class Collect(Sink):
    PARAMS = {"seconds": 0.0}
    frames: list = []
    lag: list = []
    closed = threading.Event()

    def setup(self, context):
        super().setup(context)
        type(self).frames, type(self).lag = [], []

    def process(self, message):
        time.sleep(self.params["seconds"])
        type(self).frames.append(message.header.frame)
        type(self).lag.append(Counter.emitted - len(type(self).frames))

    def close(self):
        type(self).closed.set()


def _graph(tmp_path, *stages, count=5, sink_seconds=0.0, queue_size=2, sink_on_error="stop"):
    nodes = [{"name": "src", "type": "test_counter", "output": "t0", "params": {"count": count}}]
    for i, params in enumerate(stages):
        nodes.append({"name": f"s{i}", "type": "test_sleep", "input": f"t{i}", "output": f"t{i + 1}", **params})
    nodes.append({"name": "sink", "type": "test_collect", "input": f"t{len(stages)}", "params": {"seconds": sink_seconds},
                  "on_error": sink_on_error})
    return graph_from_dict({"nodes": nodes, "output": str(tmp_path / "run"), "queue_size": queue_size})


def test_stages_run_concurrently(tmp_path):
    spec = _graph(tmp_path, {"params": {"seconds": 0.2}}, {"params": {"seconds": 0.2}}, count=6)
    t = time.perf_counter()
    report = Pipeline(spec).run(progress=False)
    seconds = time.perf_counter() - t
    assert Collect.frames == list(range(6))  # order kept
    assert report.processed == {"src": 6, "s0": 6, "s1": 6, "sink": 6}
    # Sequential would take 6 x 0.4 = 2.4 s; pipelined about (6 + 1) x 0.2 = 1.4 s.
    assert seconds < 2.0, seconds


def test_back_pressure_bounds_frames_in_flight(tmp_path):
    spec = _graph(tmp_path, {"params": {"seconds": 0.0}}, count=30, sink_seconds=0.02, queue_size=2)
    Pipeline(spec).run(progress=False)
    assert Collect.frames == list(range(30))
    # At most queue_size per queue (2 queues), plus one message held by each of the 2 threads upstream of the sink.
    assert max(Collect.lag) <= 2 * 2 + 2, max(Collect.lag)


def test_failing_node_stops_graph_with_report(tmp_path):
    Collect.closed.clear()
    spec = _graph(tmp_path, {"params": {"seconds": 0.05, "fail_on": 3}}, count=1000)
    t = time.perf_counter()
    with pytest.raises(PipelineError, match=r"node 's0' \(test_sleep\) failed on frame 3: ValueError: bad frame 3") as info:
        Pipeline(spec).run(progress=False)
    assert time.perf_counter() - t < 5  # stopped, not drained or hung
    report = info.value.report
    assert report.failure["node"] == "s0" and report.failure["frame"] == 3
    assert "Traceback" in report.failure["traceback"]
    assert Counter.emitted < 1000  # the source was stopped too
    assert Collect.closed.is_set()  # every node is closed


def test_skip_policy_goes_on(tmp_path):
    spec = _graph(tmp_path, {"params": {"seconds": 0.0, "fail_on": 2}, "on_error": "skip"}, count=5)
    report = Pipeline(spec).run(progress=False)
    assert Collect.frames == [0, 1, 3, 4]
    assert report.skipped == [{"node": "s0", "frame": 2, "error": "ValueError: bad frame 2"}]


@pytest.mark.parametrize(
    "nodes, message",
    [
        ([{"name": "a", "type": "nope"}], "unknown type 'nope'"),
        ([{"name": "a", "type": "test_counter", "output": "x"}, {"name": "b", "type": "test_collect", "input": "y"}],
         "topic 'y', which no node publishes"),
        ([{"name": "a", "type": "test_counter", "output": "x"}, {"name": "a", "type": "test_collect", "input": "x"}],
         "node name 'a' used twice"),
        ([{"name": "a", "type": "test_counter", "input": "x", "output": "y"}], "is a source"),
        ([{"name": "a", "type": "test_sleep", "input": "y", "output": "x"}, {"name": "b", "type": "test_sleep", "input": "x", "output": "y"},
          {"name": "c", "type": "test_counter", "output": "z"}], "cycle"),
        ([{"name": "a", "type": "test_counter", "output": "x", "colour": 1}], "unknown key 'colour'"),
        ([{"name": "a", "type": "test_collect", "input": "x"}], "no node publishes"),
    ],
)
def test_graph_errors_name_the_problem(nodes, message):
    with pytest.raises(GraphError, match=message):
        graph_from_dict({"nodes": nodes})


def test_node_parameters_are_checked(tmp_path):
    from ros_free_nodes import NodeError

    spec = graph_from_dict({"nodes": [{"name": "src", "type": "test_counter", "output": "x", "params": {"cuont": 3}},
                                      {"name": "k", "type": "test_collect", "input": "x"}]})
    with pytest.raises(NodeError, match=r"node 'src' \(test_counter\): unknown parameter 'cuont'"):
        Pipeline(spec)
    spec = graph_from_dict({"nodes": [{"name": "src", "type": "test_counter", "output": "x", "params": {"count": "3"}},
                                      {"name": "k", "type": "test_collect", "input": "x"}]})
    with pytest.raises(NodeError, match="parameter 'count' must be int"):
        Pipeline(spec)


def test_load_graph_file_errors(tmp_path):
    from ros_free_nodes import load_graph

    with pytest.raises(GraphError, match="no such graph file"):
        load_graph(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes: [unclosed")
    with pytest.raises(GraphError, match="not valid YAML"):
        load_graph(bad)


def test_shipped_graph_configs_are_valid():
    from pathlib import Path

    from ros_free_nodes import load_graph

    configs = sorted((Path(__file__).parents[1] / "configs").glob("pipeline_*.yaml"))
    assert len(configs) >= 3
    for path in configs:
        spec = load_graph(path)
        Pipeline(spec)  # node parameters checked too


def test_folder_source_reads_formats_in_natural_order(tmp_path):
    import open3d as o3d

    from ros_free_nodes import RunContext
    from ros_free_nodes.sources import FolderSource

    folder, truth = tmp_path / "frames", tmp_path / "gt"
    folder.mkdir()
    truth.mkdir()
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(50, 3)) for _ in range(3)]
    np.save(folder / "f2.npy", np.hstack([clouds[0], np.tile([0, 0, 1.0], (50, 1))]))
    o3d.io.write_point_cloud(str(folder / "f10.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clouds[2])))
    o3d.io.write_point_cloud(str(folder / "f3.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clouds[1])))
    (folder / "notes.txt").write_text("not a frame")
    np.save(truth / "f3.npy", np.ones((4, 3)))
    src = FolderSource("src", {"path": str(folder), "ground_truth": str(truth)})
    src.setup(RunContext(output_dir=tmp_path / "run", completed=frozenset({2})))
    msgs = list(src.messages())
    assert [m.header.frame for m in msgs] == [0, 1]  # frame 2 (f10) was done already
    np.testing.assert_allclose(msgs[0].points, clouds[0])
    np.testing.assert_allclose(msgs[0].normals[:, 2], 1.0)
    np.testing.assert_allclose(msgs[1].points, clouds[1], atol=1e-6)
    assert msgs[0].ground_truth is None and msgs[1].ground_truth.shape == (4, 3)

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no point-cloud files"):
        FolderSource("src", {"path": str(empty)}).setup(RunContext(output_dir=tmp_path))
    with pytest.raises(ValueError, match="does not exist"):
        FolderSource("src", {"path": str(tmp_path / "nowhere")}).setup(RunContext(output_dir=tmp_path))
