"""Every node type a graph file can name: the built-in ones (which register themselves on import) and any
registered by user code before the graph is loaded."""

from __future__ import annotations

from . import sinks, sources, stages  # noqa: F401  (registration happens on import)
from .node import registered_types

__all__ = ["node_types"]


def node_types() -> dict[str, type]:
    """Every registered node type, by the ``type:`` name graphs use."""
    return registered_types()
