"""Trained feature weights on disk: saved with their architecture and format, loaded safely.

Loading uses ``torch.load(..., weights_only=True)``: a weights file can hold tensors and plain values
only, never code.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ds_registration.matching.features import SpectralConvFeatures

__all__ = ["WeightsError", "WEIGHTS_FORMAT", "SHIPPED_WEIGHTS", "SHIPPED", "SECOND_FEATURE_SETS", "shipped_set_of", "save_weights", "load_weights", "shipped_weights",
           "resolve_weights", "is_auto", "weights_option", "weights_fingerprint", "DEFAULT_WEIGHTS"]

WEIGHTS_FORMAT = 1
SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "assets" / "weights" / "faust_r.pt"  # model card beside it


class WeightsError(ValueError):
    """Weights that are missing, of another format version, or of another architecture."""


def save_weights(model: SpectralConvFeatures, path: str | os.PathLike, **metadata) -> None:
    """Save weights with their architecture and format version (atomic write)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(
        {"format": WEIGHTS_FORMAT, "hyperparameters": model.hyperparameters(), "state_dict": model.state_dict(), "metadata": metadata},
        tmp,
    )
    os.replace(tmp, path)


def load_weights(path: str | os.PathLike, expected: dict | None = None) -> SpectralConvFeatures:
    """Load a :class:`SpectralConvFeatures` saved by :func:`save_weights` (``weights_only=True``).

    ``expected`` (e.g. ``{"in_channels": 352}``) names hyperparameters that must match; a mismatch,
    a missing file, another format version or a malformed file raises :class:`WeightsError`.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(f"{path}: not a readable weights file ({_load_failure(exc)}); nothing in it was run") from exc
    if not isinstance(blob, dict) or "state_dict" not in blob or "hyperparameters" not in blob:
        raise WeightsError(f"{path}: not a ds_registration weights file (no state_dict/hyperparameters)")
    if blob.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: weights format {blob.get('format')!r}, this version reads {WEIGHTS_FORMAT}")
    hyper = dict(blob["hyperparameters"])
    for name, value in (expected or {}).items():
        if hyper.get(name) != value:
            raise WeightsError(f"{path}: weights were trained with {name}={hyper.get(name)!r}, the config asks for {value!r}")
    model = SpectralConvFeatures(**hyper)
    try:
        model.load_state_dict(blob["state_dict"])
    except RuntimeError as exc:
        raise WeightsError(f"{path}: weights do not fit the architecture: {exc}") from exc
    model.eval()
    return model


# torch's own text around the reason, which also suggests loading with weights_only=False: not advice to pass on.
_TORCH_BOILERPLATE = ("Weights only load failed", "Please file an issue", "Check the documentation", "In PyTorch 2.6")


def _load_failure(exc: Exception) -> str:
    """The reason ``torch.load`` gave, without its boilerplate: what is wrong with the file."""
    import pickle

    text = str(exc).replace("WeightsUnpickler error:", "\n")
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith(_TORCH_BOILERPLATE)]
    reason = lines[0] if lines else type(exc).__name__
    if isinstance(exc, pickle.UnpicklingError):
        return f"damaged, or holds more than tensors and plain values: {reason}"
    return f"damaged or not a torch file: {reason.split('. ')[0]}"


#: The weights shipped with the package, by name (each with its model card beside it). ``human`` is the default.
SHIPPED = {
    "human": SHIPPED_WEIGHTS,  # FAUST_r train (MODEL_CARD.md)
    "animals": SHIPPED_WEIGHTS.with_name("animals.pt"),  # SMAL_r train (MODEL_CARD_animals.md)
}
#: Second feature files of a shipped set, trained on the same shapes another way: the animal set's with every shape first
#: turned into one pose (:mod:`ds_registration.learning.poses`). The registration runs each file of the set and keeps
#: the least distorted map (``matching.second_feature_set``; docs/global_matching.md, "Session 29").
SECOND_FEATURE_SETS = {"animals": SHIPPED_WEIGHTS.with_name("animals_aligned.pt")}
_ALIASES = {"faust_r": "human", "humans": "human", "animal": "animals", "smal_r": "animals"}


def shipped_weights(name: str | None = None) -> Path:
    """Path of a weights file shipped with the package: ``None``/``"human"`` the set trained on FAUST_r
    (human bodies), ``"animals"`` the set trained on SMAL_r animals (see the model cards beside them).
    An unknown name is a :class:`WeightsError` that lists the known ones."""
    key = "human" if name is None else _ALIASES.get(str(name).strip().lower(), str(name).strip().lower())
    if key not in SHIPPED:
        raise WeightsError(f"no shipped weights called {name!r}; shipped: {', '.join(SHIPPED)}")
    path = SHIPPED[key]
    if not path.is_file():
        raise WeightsError(f"{path}: the shipped weights {key!r} are missing from this installation")
    return path


def shipped_set_of(path: "str | os.PathLike") -> "str | None":
    """The name of the shipped set a weights file belongs to (its main or its second feature file), else ``None``."""
    path = Path(path).resolve()
    for name, file in list(SHIPPED.items()) + list(SECOND_FEATURE_SETS.items()):
        if file.resolve() == path:
            return name
    return None


DEFAULT_WEIGHTS = "auto"


def resolve_weights(value: "str | os.PathLike | None", base: "str | os.PathLike | None" = None) -> "Path | None":
    """A weights option as users write it: ``"auto"`` (the default) and ``"shipped"`` = the package's trained
    (human) weights, the name of another shipped set (``"animals"``, see :data:`SHIPPED`), ``None``/``"none"`` = the
    untrained features, anything else a file (relative to ``base`` if given).
    A missing file is a :class:`WeightsError`.

    Here ``auto`` is the human set, the default without inputs to look at; the registration's ``weights="auto"`` picks
    by its inputs (:func:`weights_option` keeps it for the registration, :mod:`ds_registration.matching.domains`).
    """
    if value is None or str(value).strip().lower() in ("", "none"):
        return None
    if str(value).strip().lower() == "shipped" or is_auto(value):
        return shipped_weights()
    if str(value).strip().lower() in SHIPPED or str(value).strip().lower() in _ALIASES:
        return shipped_weights(str(value))
    path = Path(value).expanduser()
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    return path.resolve()


def is_auto(value) -> bool:
    """Whether a weights option is ``"auto"`` (any case and surrounding spaces)."""
    return isinstance(value, str) and value.strip().lower() == "auto"


def weights_option(value: "str | os.PathLike | None", base: "str | os.PathLike | None" = None) -> "str | Path | None":
    """A weights option checked now and passed to the registration: ``"auto"`` stays ``"auto"`` (chosen per pair by
    the inputs' spectra, :mod:`ds_registration.matching.domains`), anything else as :func:`resolve_weights` (a missing
    file fails here, before any work)."""
    return "auto" if is_auto(value) else resolve_weights(value, base)


def weights_fingerprint(value: "str | os.PathLike | None") -> "str | None":
    """SHA-256 of what a weights option reads: the file, or for ``"auto"`` every shipped set and the domains file."""
    import hashlib

    if value is None:
        return None
    if is_auto(value):
        from ds_registration.matching.domains import DOMAINS_FILE

        files = [DOMAINS_FILE] + [SHIPPED[name] for name in sorted(SHIPPED)] + [SECOND_FEATURE_SETS[name] for name in sorted(SECOND_FEATURE_SETS)]
    else:
        files = [Path(value)]
        named = shipped_set_of(value) if Path(value).is_file() else None
        if named in SECOND_FEATURE_SETS:  # the registration reads the set's second file too
            files.append(SECOND_FEATURE_SETS[named])
    digest = hashlib.sha256()
    for path in files:
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()
