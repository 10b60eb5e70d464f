"""The graph: nodes wired by topics, read from YAML, run concurrently with bounded queues.

A graph file (``configs/pipeline_*.yaml``)::

    output: runs/tracking          # run folder; finished frames there are not redone
    queue_size: 2                  # messages waiting per subscriber (back-pressure, bounded memory)
    method: configs/default.yaml   # method configuration (path or mapping of overrides), optional
    nodes:
      - {name: frames, type: folder_source, output: clouds, params: {path: recordings/walk/frames}}
      - {name: mesh, type: meshing, input: clouds, output: meshes}
      - {name: track, type: tracking, input: meshes, output: results}
      - {name: save, type: frame_sink, input: results}

Every node runs in its own thread, so stage *t+1* of one frame overlaps stage *t* of the next (the
heavy work — Open3D, torch, numpy — releases the GIL). A topic delivers each message to every
subscriber through a queue of ``queue_size``: a fast producer waits for a slow consumer. When a node
raises, the graph stops: every thread leaves its wait within a fraction of a second, ``close()`` runs
everywhere, and :class:`PipelineError` reports the node, the frame and the cause. ``on_error: skip``
on a node logs a failed frame and goes on instead.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import threading
import time
import sys
import traceback
from pathlib import Path
from typing import Any

from .messages import END, EndOfStream, frame_of
from .catalogue import node_types
from .node import Node, NodeError, RunContext, Sink, Source

logger = logging.getLogger(__name__)

__all__ = ["GraphError", "PipelineError", "NodeSpec", "GraphSpec", "Pipeline", "RunReport", "load_graph"]

_POLL = 0.1  # seconds between checks of the stop flag while waiting on a queue
# While a graph runs, threads hand the interpreter lock over after this many seconds (Python's default: 5 ms).
# The tracking node's k-d tree queries start and join threads a few hundred times a frame, each waiting for the
# lock while a source or sink thread holds it; measured on the hard 4-camera recording, interleaved runs:
# 1.45-1.70 frames/s end to end with 0.5 ms against 1.30-1.59 with 5 ms (docs/tracking.md).
_SWITCH_INTERVAL = 0.0005


class GraphError(ValueError):
    """The graph file is wrong (unknown key or node type, dangling topic, cycle...)."""


class PipelineError(RuntimeError):
    """A node failed while the graph ran; ``report`` holds the details."""

    def __init__(self, report: "RunReport"):
        f = report.failure or {}
        frame = f" on frame {f['frame']}" if f.get("frame") is not None else ""
        super().__init__(f"node {f.get('node')!r} ({f.get('type')}) failed{frame}: {f.get('error')}")
        self.report = report


@dataclasses.dataclass(frozen=True)
class NodeSpec:
    name: str
    type: str
    input: str | None = None
    output: str | None = None
    params: dict = dataclasses.field(default_factory=dict)
    on_error: str = "stop"


@dataclasses.dataclass(frozen=True)
class GraphSpec:
    nodes: tuple[NodeSpec, ...]
    output: str = "runs/pipeline"
    queue_size: int = 2
    method: Any = None
    base_dir: str = "."


_GRAPH_KEYS = {"nodes", "output", "queue_size", "method"}
_NODE_KEYS = {"name", "type", "input", "output", "params", "on_error"}


def load_graph(path: str | os.PathLike) -> GraphSpec:
    """Read and check a graph file (``yaml.safe_load``); relative paths in it resolve against the
    current directory, as a command line's would."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise GraphError(f"{path}: no such graph file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise GraphError(f"{path}: not valid YAML: {exc}") from exc
    return graph_from_dict(data, where=str(path))


def graph_from_dict(data: Any, where: str = "graph", base_dir: str = ".") -> GraphSpec:
    if not isinstance(data, dict):
        raise GraphError(f"{where}: expected a mapping with 'nodes'")
    unknown = sorted(set(data) - _GRAPH_KEYS)
    if unknown:
        raise GraphError(f"{where}: unknown key {unknown[0]!r}; known: {sorted(_GRAPH_KEYS)}")
    raw = data.get("nodes")
    if not isinstance(raw, list) or not raw:
        raise GraphError(f"{where}: 'nodes' must be a non-empty list")
    nodes = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise GraphError(f"{where}: nodes[{i}] must be a mapping")
        bad = sorted(set(item) - _NODE_KEYS)
        if bad:
            raise GraphError(f"{where}: nodes[{i}] has unknown key {bad[0]!r}; known: {sorted(_NODE_KEYS)}")
        for key in ("name", "type"):
            if not isinstance(item.get(key), str) or not item[key]:
                raise GraphError(f"{where}: nodes[{i}] needs a string {key!r}")
        if item.get("on_error", "stop") not in ("stop", "skip"):
            raise GraphError(f"{where}: node {item['name']!r}: on_error must be 'stop' or 'skip'")
        nodes.append(NodeSpec(item["name"], item["type"], item.get("input"), item.get("output"),
                              dict(item.get("params") or {}), item.get("on_error", "stop")))
    queue_size = data.get("queue_size", 2)
    if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
        raise GraphError(f"{where}: queue_size must be an integer >= 1, got {queue_size!r}")
    spec = GraphSpec(tuple(nodes), str(data.get("output", "runs/pipeline")), queue_size, data.get("method"), base_dir)
    _check_wiring(spec, where)
    return spec


def _check_wiring(spec: GraphSpec, where: str) -> None:
    types = node_types()
    names = [n.name for n in spec.nodes]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise GraphError(f"{where}: node name {sorted(dup)[0]!r} used twice")
    producers: dict[str, str] = {}
    for n in spec.nodes:
        if n.type not in types:
            raise GraphError(f"{where}: node {n.name!r}: unknown type {n.type!r}; known: {sorted(types)}")
        cls = types[n.type]
        if issubclass(cls, Source) and n.input:
            raise GraphError(f"{where}: node {n.name!r} is a source ({n.type}) and takes no input")
        if not issubclass(cls, Source) and not n.input:
            raise GraphError(f"{where}: node {n.name!r} ({n.type}) needs an 'input' topic")
        if issubclass(cls, Sink) and n.output:
            raise GraphError(f"{where}: node {n.name!r} is a sink ({n.type}) and has no output")
        if n.output:
            if n.output in producers:
                raise GraphError(f"{where}: topic {n.output!r} is published by both {producers[n.output]!r} and {n.name!r}")
            producers[n.output] = n.name
    for n in spec.nodes:
        if n.input and n.input not in producers:
            raise GraphError(f"{where}: node {n.name!r} listens to topic {n.input!r}, which no node publishes")
    # Each node has one input, so a cycle is a walk upstream that comes back to where it started.
    by_output = {n.output: n for n in spec.nodes if n.output}
    for n in spec.nodes:
        seen, cur = {n.name}, n
        while cur.input:
            cur = by_output[cur.input]
            if cur.name in seen:
                raise GraphError(f"{where}: the topics form a cycle through node {cur.name!r}")
            seen.add(cur.name)
    if not any(issubclass(types[n.type], Source) for n in spec.nodes):
        raise GraphError(f"{where}: the graph has no source node")


@dataclasses.dataclass
class RunReport:
    """What a run did: frames per node, skipped frames, the failure (if any), seconds, throughput."""

    output_dir: Path
    run_id: int
    resumed_frames: list
    processed: dict
    skipped: list
    failure: dict | None
    seconds: float

    @property
    def ok(self) -> bool:
        return self.failure is None


class _Stopped(Exception):
    pass


class Pipeline:
    """A runnable graph. ``Pipeline(load_graph("configs/pipeline_tracking.yaml")).run()``.

    ``output`` overrides the graph's run folder. The run resumes by default: frames that every
    resumable sink already holds are skipped by the sources (``fresh=True`` refuses a non-empty run
    folder instead of resuming).
    """

    def __init__(self, spec: GraphSpec, output: str | os.PathLike | None = None):
        from ds_registration.config import load_config

        self.spec = spec
        self.base_dir = Path(spec.base_dir)
        self.output_dir = Path(output) if output is not None else self.base_dir / spec.output
        method = spec.method
        if isinstance(method, str):
            method = str(self.base_dir / method) if not Path(method).is_absolute() else method
        self.method = load_config(method)
        types = node_types()
        self.nodes: list[Node] = [types[n.type](n.name, n.params, self.method) for n in spec.nodes]

    def run(self, fresh: bool = False, progress: bool = True) -> RunReport:
        from tqdm.auto import tqdm

        out = self.output_dir
        if fresh and out.exists() and any(out.iterdir()):
            raise GraphError(f"{out}: the run folder is not empty (without --fresh the run resumes)")
        out.mkdir(parents=True, exist_ok=True)
        run_id = _next_run_id(out)
        context = RunContext(output_dir=out, run_id=run_id, base_dir=self.base_dir)
        sinks = [n for n in self.nodes if isinstance(n, Sink) and n.resumable]
        if sinks:
            done = set.intersection(*(set(s.completed_frames(context)) for s in sinks))
            context.completed = frozenset(done)
        if context.completed:
            logger.info("resuming run %d in %s: %d frames already done", run_id, out, len(context.completed))

        specs = {n.name: s for n, s in zip(self.nodes, self.spec.nodes)}
        subscribers: dict[str, list[queue.Queue]] = {}
        inbox: dict[str, queue.Queue] = {}
        for node in self.nodes:
            s = specs[node.name]
            if s.input:
                q: queue.Queue = queue.Queue(maxsize=self.spec.queue_size)
                inbox[node.name] = q
                subscribers.setdefault(s.input, []).append(q)

        lock = threading.Lock()
        failure: dict = {}
        processed = {n.name: 0 for n in self.nodes}
        skipped: list = []
        bar = tqdm(desc="frames", unit="frame", disable=not progress)

        def put(q: queue.Queue, item) -> None:
            while True:
                if context.stop.is_set():
                    raise _Stopped
                try:
                    q.put(item, timeout=_POLL)
                    return
                except queue.Full:
                    continue

        def publish(node: Node, item) -> None:
            for q in subscribers.get(specs[node.name].output or "", []):
                put(q, item)

        def emit(node: Node, result) -> None:
            if result is None:
                return
            for item in result if isinstance(result, list) else [result]:
                publish(node, item)

        def worker(node: Node) -> None:
            s = specs[node.name]
            frame = None
            try:
                node.setup(context)
                if isinstance(node, Source):
                    for message in node.messages():
                        frame = frame_of(message)
                        if context.stop.is_set():
                            raise _Stopped
                        publish(node, message)
                        processed[node.name] += 1
                        frame = None  # an error while reading the next frame is not this frame's
                else:
                    q = inbox[node.name]
                    while True:
                        try:
                            message = q.get(timeout=_POLL)
                        except queue.Empty:
                            if context.stop.is_set():
                                raise _Stopped
                            continue
                        if isinstance(message, EndOfStream):
                            break
                        frame = frame_of(message)
                        try:
                            emit(node, node.process(message))
                        except _Stopped:
                            raise
                        except Exception as exc:
                            if s.on_error != "skip":
                                raise
                            logger.error("node %r skipped frame %s: %s: %s", node.name, frame, type(exc).__name__, exc)
                            with lock:
                                skipped.append({"node": node.name, "frame": frame, "error": f"{type(exc).__name__}: {exc}"})
                            continue
                        processed[node.name] += 1
                        if isinstance(node, Sink):
                            bar.update(0)
                frame = None
                emit(node, node.finish())
                publish(node, END)
            except _Stopped:
                pass
            except BaseException as exc:  # noqa: BLE001 — any failure must stop the graph, not hang it
                with lock:
                    if not failure:
                        failure.update(node=node.name, type=node.kind, frame=frame, error=f"{type(exc).__name__}: {exc}",
                                       traceback=traceback.format_exc())
                context.stop.set()
            finally:
                try:
                    node.close()
                except Exception as exc:  # noqa: BLE001
                    logger.error("node %r failed to close: %s", node.name, exc)

        t0 = time.perf_counter()
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, _SWITCH_INTERVAL))  # restored below
        threads = [threading.Thread(target=worker, args=(n,), name=f"node-{n.name}", daemon=True) for n in self.nodes]
        for t in threads:
            t.start()
        last_sink_count = 0
        try:
            while any(t.is_alive() for t in threads):
                for t in threads:
                    t.join(timeout=_POLL)
                count = max((processed[n.name] for n in self.nodes if isinstance(n, Sink)), default=0)
                if count != last_sink_count:
                    bar.update(count - last_sink_count)
                    last_sink_count = count
        except KeyboardInterrupt:
            context.stop.set()
            for t in threads:
                t.join()
            raise
        finally:
            bar.close()
            sys.setswitchinterval(switch_interval)
        report = RunReport(out, run_id, sorted(context.completed), dict(processed), skipped, dict(failure) or None,
                           time.perf_counter() - t0)
        if failure:
            logger.error("pipeline stopped: node %r failed on frame %s\n%s", failure["node"], failure["frame"], failure["traceback"])
            raise PipelineError(report)
        return report


def _next_run_id(out: Path) -> int:
    """Runs in one folder are numbered; the counter file is replaced atomically."""
    counter = out / "runs.txt"
    previous = int(counter.read_text().strip() or 0) if counter.is_file() else 0
    tmp = out / ".runs.txt.tmp"
    tmp.write_text(f"{previous + 1}\n")
    os.replace(tmp, counter)
    return previous + 1


def run_graph_file(path: str | os.PathLike, output: str | os.PathLike | None = None, fresh: bool = False,
                   progress: bool = True) -> RunReport:
    """Load a graph file and run it (the ``ds-registration pipeline run`` command)."""
    try:
        return Pipeline(load_graph(path), output).run(fresh=fresh, progress=progress)
    except NodeError as exc:
        raise GraphError(str(exc)) from exc
