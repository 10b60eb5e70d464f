r"""Unsupervised training of the spectral-convolution features (Deep Shells, METHOD.md §4).

For a pair (X, Y) of prepared shapes the features :math:`G_x, G_y` give an initial plan by Sinkhorn on
:math:`\lVert G_x(i) - G_y(j)\rVert^2`; the differentiable OT shells run the schedule
:math:`k \in [6, 7, 8, 10, 12, 14, 17, 21]` on ``samples`` vertices drawn per shape, and the loss is the mean
level energy :math:`\frac1L\sum_k E_k`. No labels are used. Gradients flow through every Sinkhorn
iteration and least-squares solve; geometry, eigenpairs and SHOT are constants.

The loop is resumable: a checkpoint (model, optimiser, step) is written atomically every
``checkpoint_every`` steps, and the pairs and samples of step ``s`` depend only on ``(seed, s)``, so a
killed run restarted with the same arguments continues exactly where its last checkpoint left it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ds_registration.config import load_config
from ds_registration.matching.features import SpectralConvFeatures
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.matching.loss import lowpass_principal_directions, pair_loss
from ds_registration.matching.sinkhorn import flush_denormals

logger = logging.getLogger(__name__)

__all__ = ["TrainSettings", "load_train_settings", "pair_loss", "train", "plot_loss_curve", "lowpass_principal_directions",
           "model_from_checkpoint"]

CHECKPOINT_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    steps: int = 2000  # optimiser steps
    pairs_per_step: int = 8  # gradients summed over this many pairs per step (reference: 53)
    samples: int = 2000  # vertices drawn per shape per pair (reference)
    learning_rate: float = 1e-4  # Adam (reference)
    checkpoint_every: int = 20  # steps between atomic checkpoints
    seed: int = 0
    init: str = "lowpass"  # "lowpass": start as the untrained matcher (principal directions of low-passed SHOT); "random"

    def __post_init__(self):
        if self.init not in ("lowpass", "random"):
            raise ValueError(f"train.init must be 'lowpass' or 'random', got {self.init!r}")


def load_train_settings(path: str | os.PathLike) -> tuple[TrainSettings, dict, dict]:
    """Read a training YAML (``configs/train_faust_r.yaml``): ``train`` (TrainSettings fields),
    ``data`` (``dataset``, ``root``, ``shapes``) and ``method`` (overrides of the method config).
    Unknown keys and wrong types are a :class:`~ds_registration.config.ConfigError` naming the key."""
    import yaml

    from ds_registration.config import ConfigError, coerce_value

    with open(path, encoding="utf-8") as fh:
        data = yaml.safe_load(fh) or {}
    unknown = sorted(set(data) - {"train", "data", "method"})
    if unknown:
        raise ConfigError(f"{path}: unknown section {unknown[0]!r}; known: train, data, method")
    fields = {f.name: f.type for f in dataclasses.fields(TrainSettings)}
    values = {}
    for key, value in (data.get("train") or {}).items():
        if key not in fields:
            raise ConfigError(f"{path}: unknown key 'train.{key}'; known: {sorted(fields)}")
        values[key] = coerce_value(value, {"int": int, "float": float, "str": str}[fields[key]], f"train.{key}")
    data_section = dict(data.get("data") or {})
    for key in data_section:
        if key not in ("dataset", "root", "shapes"):
            raise ConfigError(f"{path}: unknown key 'data.{key}'; known: dataset, root, shapes")
    return TrainSettings(**values), data_section, dict(data.get("method") or {})


def plot_loss_curve(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> None:
    """Loss per step from ``metrics.jsonl`` as a PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in Path(metrics_path).read_text(encoding="utf-8").splitlines() if line.strip()]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("mean OT-shells energy")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = Path(png_path).with_name(f".{Path(png_path).stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, png_path)


def _save_checkpoint(path: Path, step: int, model, optimiser, metrics_offset: int) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(
        {"format": CHECKPOINT_FORMAT, "step": step, "model": model.state_dict(), "optimiser": optimiser.state_dict(),
         "hyperparameters": model.hyperparameters(), "metrics_lines": metrics_offset},
        tmp,
    )
    os.replace(tmp, path)


def train(
    shapes: Sequence[PreparedShape],
    out_dir: str | os.PathLike,
    settings: TrainSettings = TrainSettings(),
    config=None,
    progress: bool = True,
    stop_after: int | None = None,
) -> SpectralConvFeatures:
    """Train on all ordered pairs of ``shapes`` (self-pairs included, as the reference); resumable.

    Writes ``out_dir/checkpoint.pt`` (every ``checkpoint_every`` steps and at the end) and
    ``out_dir/metrics.jsonl`` (one line per step: step, loss, seconds). ``stop_after`` ends the call
    after that many steps of this call (for tests and time-boxed bursts); calling again resumes.
    """
    from tqdm import tqdm

    cfg = load_config(config)
    if len(shapes) < 1:
        raise ValueError("training needs at least one prepared shape")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, metrics_path = out / "checkpoint.pt", out / "metrics.jsonl"
    fc = cfg.features
    torch.manual_seed(settings.seed)
    model = SpectralConvFeatures(352, fc.out_channels, fc.num_cosines, fc.frequency_range, fc.nonlinearity)
    if settings.init == "lowpass":
        model.init_lowpass(lowpass_principal_directions(shapes, fc.out_channels, fc.num_eigenpairs))
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.learning_rate)
    start = 0
    if ckpt_path.is_file():
        blob = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if blob.get("format") != CHECKPOINT_FORMAT or blob.get("hyperparameters") != model.hyperparameters():
            raise ValueError(f"{ckpt_path}: checkpoint of another format or architecture; move it away to start afresh")
        model.load_state_dict(blob["model"])
        optimiser.load_state_dict(blob["optimiser"])
        start = int(blob["step"])
        _truncate_lines(metrics_path, int(blob["metrics_lines"]))  # steps after the checkpoint are redone
        logger.info("resuming from step %d", start)
    pairs = [(i, j) for i in range(len(shapes)) for j in range(len(shapes))]
    end = settings.steps if stop_after is None else min(settings.steps, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=settings.steps, desc="training", unit="step", disable=not progress)
    with flush_denormals(), open(metrics_path, "a", encoding="utf-8") as log:
        for step in bar:
            rng = np.random.default_rng([settings.seed, step])
            t = time.perf_counter()
            optimiser.zero_grad()
            total = 0.0
            for p in rng.choice(len(pairs), size=min(settings.pairs_per_step, len(pairs)), replace=False):
                i, j = pairs[p]
                loss = pair_loss(model, shapes[i], shapes[j], cfg, rng, settings.samples)
                loss.backward()  # summed over the pairs of the step, as the reference
                total += float(loss.detach())
            optimiser.step()
            log.write(json.dumps({"step": step + 1, "loss": total / settings.pairs_per_step, "seconds": time.perf_counter() - t}) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{total / settings.pairs_per_step:.4g}")
            if (step + 1) % settings.checkpoint_every == 0 or step + 1 == end:
                _save_checkpoint(ckpt_path, step + 1, model, optimiser, _count_lines(metrics_path))
    return model


def model_from_checkpoint(path: str | os.PathLike) -> tuple[SpectralConvFeatures, int]:
    """The model of a training checkpoint (``weights_only=True``) and its step, e.g. to export
    intermediate weights with :func:`ds_registration.matching.weights.save_weights`."""
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a training checkpoint of format {CHECKPOINT_FORMAT}")
    model = SpectralConvFeatures(**blob["hyperparameters"])
    model.load_state_dict(blob["model"])
    return model.eval(), int(blob["step"])


def _count_lines(path: Path) -> int:
    with open(path, encoding="utf-8") as fh:
        return sum(1 for _ in fh)


def _truncate_lines(path: Path, keep: int) -> None:
    if not path.is_file():
        return
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)[:keep]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(lines), encoding="utf-8")
    os.replace(tmp, path)
