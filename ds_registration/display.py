"""One-line summaries of result objects: ``print(result)`` in a script shows shapes and figures, not arrays."""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["CompactRepr", "summarise"]


def summarise(value, depth: int = 0) -> str:
    """A short text for one field: arrays as shape and dtype, numbers rounded, containers by size."""
    if isinstance(value, np.ndarray) or type(value).__name__ == "Tensor":
        return f"<{'×'.join(str(s) for s in value.shape) or 'scalar'} {str(value.dtype).replace('torch.', '')}>"
    if isinstance(value, (bool, np.bool_)) or value is None:
        return repr(value)
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.4g}"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, str):
        return repr(value) if len(value) <= 40 else repr(value[:37] + "...")
    if isinstance(value, dict):
        if depth == 0 and len(value) <= 4 and all(isinstance(v, (int, float, bool, str, type(None))) for v in value.values()):
            return "{" + ", ".join(f"{k}: {summarise(v, 1)}" for k, v in value.items()) + "}"
        return f"<dict of {len(value)}>"
    if isinstance(value, (list, tuple)):
        return f"<{type(value).__name__} of {len(value)}>"
    return f"<{type(value).__name__}>"


class CompactRepr:
    """Mixin for dataclasses: ``repr`` lists the fields in one line, each through :func:`summarise`.

    A class may name the fields worth showing in ``_repr_fields`` (default: all)."""

    _repr_fields: tuple[str, ...] = ()

    def __repr__(self) -> str:
        names = self._repr_fields or tuple(f.name for f in dataclasses.fields(self))
        return f"{type(self).__name__}(" + ", ".join(f"{n}={summarise(getattr(self, n))}" for n in names) + ")"
