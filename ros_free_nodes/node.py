"""Nodes: the life cycle every stage follows, parameters, and the registry of node types.

Life cycle, driven by :class:`ros_free_nodes.graph.Pipeline`, each node in its own thread:

1. ``__init__(name, params, method)`` checks the parameters (unknown or ill-typed ones are an error
   naming the node and the key) — before anything runs;
2. ``setup(context)`` opens resources (template, files) once the graph is valid;
3. a :class:`Source` yields messages from :meth:`Source.messages`; any other node gets
   :meth:`Node.process` once per message, in arrival order, and returns ``None``, a message, or a list;
4. ``finish()`` once after the last message (it may return final messages);
5. ``close()`` always, also after a failure elsewhere in the graph.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path
from typing import Any, Iterable, Iterator

logger = logging.getLogger(__name__)

__all__ = ["Node", "Source", "Sink", "RunContext", "NodeError", "register", "registered_types"]

_REGISTRY: dict[str, type] = {}


class NodeError(ValueError):
    """A node's parameters or input are wrong; the message names the node."""


def register(kind: str):
    """Class decorator: make a node type available to YAML graphs as ``type: kind``."""

    def wrap(cls):
        if kind in _REGISTRY and _REGISTRY[kind] is not cls:
            raise ValueError(f"node type {kind!r} registered twice")
        cls.kind = kind
        _REGISTRY[kind] = cls
        return cls

    return wrap


def registered_types() -> dict[str, type]:
    """The node types registered so far (:func:`ros_free_nodes.catalogue.node_types` loads the built-in ones first)."""
    return dict(_REGISTRY)


@dataclasses.dataclass
class RunContext:
    """What a running node may know about the run.

    ``output_dir``: the run folder; ``completed``: frames every resumable sink already holds (sources
    skip them); ``stop``: set when the graph is stopping; ``run_id``: 1 for a fresh run, +1 per resume;
    ``base_dir``: where relative paths in the graph file are resolved.
    """

    output_dir: Path
    completed: frozenset = frozenset()
    stop: threading.Event = dataclasses.field(default_factory=threading.Event)
    run_id: int = 1
    base_dir: Path = Path(".")

    def path(self, value: str | Path) -> Path:
        p = Path(value).expanduser()
        return p if p.is_absolute() else self.base_dir / p


class Node:
    """Base of every node. Subclasses declare ``PARAMS = {name: default}`` (the default's type is the
    parameter's type; ``None`` accepts anything) and override the life-cycle methods they need."""

    kind = "node"
    PARAMS: dict[str, Any] = {}

    def __init__(self, name: str, params: dict | None = None, method: Any = None):
        self.name = name
        self.method = method
        self.params = self._checked(params or {})
        self.context: RunContext | None = None

    def _checked(self, params: dict) -> dict:
        unknown = sorted(set(params) - set(self.PARAMS))
        if unknown:
            raise NodeError(f"node {self.name!r} ({self.kind}): unknown parameter {unknown[0]!r}; known: {sorted(self.PARAMS)}")
        out = dict(self.PARAMS)
        for key, value in params.items():
            default = self.PARAMS[key]
            if default is not None and value is not None:
                expected = (int, float) if isinstance(default, float) else type(default)
                if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, expected):
                    raise NodeError(f"node {self.name!r} ({self.kind}): parameter {key!r} must be {type(default).__name__}, got {value!r}")
            out[key] = value
        return out

    def error(self, message: str) -> NodeError:
        return NodeError(f"node {self.name!r} ({self.kind}): {message}")

    def setup(self, context: RunContext) -> None:
        self.context = context

    def process(self, message: Any) -> Any:
        return message

    def finish(self) -> Iterable[Any] | None:
        return None

    def close(self) -> None:
        pass


class Source(Node):
    """A node without input: it yields the recording's messages in frame order."""

    def messages(self) -> Iterator[Any]:
        raise NotImplementedError


class Sink(Node):
    """A node without output. A resumable sink reports which frames it already holds."""

    resumable = False

    def completed_frames(self, context: RunContext) -> set[int]:
        return set()
