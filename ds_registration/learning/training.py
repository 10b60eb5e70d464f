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

import concurrent.futures
import dataclasses
import json
import logging
import os
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ds_registration.config import load_config
from ds_registration.matching.features import SpectralConvFeatures
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.matching.loss import lowpass_principal_directions, pair_loss
from ds_registration.matching.sinkhorn import flush_denormals
from ds_registration.learning.folder import random_rotations

logger = logging.getLogger(__name__)

__all__ = ["TrainSettings", "load_train_settings", "pair_loss", "train", "plot_loss_curve", "lowpass_principal_directions",
           "model_from_checkpoint", "PairJob", "step_gradients", "train_folder", "prepare_folder", "euclidean_validation", "FolderRun"]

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
    augment_rotation_deg: float = 0.0  # each shape of a pair turned by its own random rotation up to this angle (0: off)
    augment_anisotropic: float = 0.0  # probability that a shape of a pair is its anisotropically re-sampled copy (0: off)
    validate_every: int = 0  # steps between validations on the labelled pairs, if any (0: at the end only)
    snapshot_every: int = 0  # steps between exported weight snapshots (snapshots/weights_step_N.pt; 0: none)
    align_poses: bool = False  # train_folder: every shape first turned onto the first shape's pose by the matcher (learning/poses.py)
    chirality: float = 0.0  # weight of the left-right term (matching/loss.chirality_loss) against the pair energy (0: off)
    chirality_shapes: int = 2  # shapes per step whose mirror images the chirality term sees

    def __post_init__(self):
        if self.init not in ("lowpass", "random"):
            raise ValueError(f"train.init must be 'lowpass' or 'random', got {self.init!r}")
        if not 0.0 <= self.augment_anisotropic <= 1.0:
            raise ValueError(f"train.augment_anisotropic is a probability, got {self.augment_anisotropic!r}")
        if not 0.0 <= self.augment_rotation_deg <= 180.0:
            raise ValueError(f"train.augment_rotation_deg must be in [0, 180], got {self.augment_rotation_deg!r}")
        if self.chirality < 0:
            raise ValueError(f"train.chirality is a weight, at least 0, got {self.chirality!r}")
        for name in ("steps", "pairs_per_step", "samples", "checkpoint_every", "chirality_shapes"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be at least 1, got {getattr(self, name)!r}")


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
        values[key] = coerce_value(value, {"int": int, "float": float, "str": str, "bool": bool}[fields[key]], f"train.{key}")
    data_section = dict(data.get("data") or {})
    known = ("dataset", "root", "shapes", "folder", "val_pairs", "gt", "licence")
    for key in data_section:
        if key not in known:
            raise ConfigError(f"{path}: unknown key 'data.{key}'; known: {', '.join(known)}")
    base = Path(path).resolve().parent.parent  # paths in a config are relative to the repository (configs/..)
    for key in ("folder", "val_pairs", "gt"):
        if data_section.get(key):
            value = Path(str(data_section[key])).expanduser()
            data_section[key] = str(value if value.is_absolute() else (base / value))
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


def _to_cpu(value):
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_cpu(v) for v in value)
    return value


def _save_checkpoint(path: Path, step: int, model, optimiser, metrics_offset: int, validation_offset: int = 0) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(
        {"format": CHECKPOINT_FORMAT, "step": step, "model": _to_cpu(model.state_dict()), "optimiser": _to_cpu(optimiser.state_dict()),
         "hyperparameters": model.hyperparameters(), "metrics_lines": metrics_offset, "validation_lines": validation_offset},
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
    *,
    device: "str | torch.device | None" = None,
    variants: "Sequence[PreparedShape | None] | None" = None,
    validate: "Callable[[SpectralConvFeatures, int], dict] | None" = None,
    poses: "Sequence[np.ndarray] | None" = None,
    twins: "Sequence[tuple[PreparedShape, np.ndarray]] | None" = None,
) -> SpectralConvFeatures:
    """Train on all ordered pairs of ``shapes`` (self-pairs included, as the reference); resumable.

    Writes ``out_dir/checkpoint.pt`` (every ``checkpoint_every`` steps and at the end) and
    ``out_dir/metrics.jsonl`` (one line per step: step, loss, seconds). ``stop_after`` ends the call
    after that many steps of this call (for tests and time-boxed bursts); calling again resumes.

    ``device`` (e.g. ``"cuda"``; default CPU) is where the loss is computed; checkpoints are stored on the CPU,
    so a run may resume on another device. ``variants[i]`` is the anisotropic copy of ``shapes[i]`` that
    ``settings.augment_anisotropic`` draws from. ``validate(model, step)`` (e.g. errors on labelled pairs) is
    called every ``settings.validate_every`` steps and at the end; its dict goes to ``validation.jsonl``.
    Weight snapshots (``snapshots/weights_step_N.pt``) are exported every ``settings.snapshot_every`` steps.
    ``poses[i]`` (3 × 3) turns shape i (and its anisotropic copy) into a common pose before any augmentation
    (:mod:`ds_registration.learning.poses`). ``twins[i]`` is shape i's mirror image and its left-right twin map
    (:mod:`ds_registration.learning.twins`; found and kept in ``out_dir/twins.npz`` when not given), which
    ``settings.chirality`` needs: each step then adds that weight times
    the mean :func:`~ds_registration.matching.loss.chirality_loss` of ``settings.chirality_shapes`` shapes to the
    loss (logged as ``chirality``; ``loss`` stays the pairs' OT-shells energy).
    The draws of step ``s`` (pairs, samples, augmentation) depend only on ``(seed, s)``.
    """
    from tqdm import tqdm

    from ds_registration.matching.weights import save_weights

    cfg = load_config(config)
    if len(shapes) < 1:
        raise ValueError("training needs at least one prepared shape")
    if settings.augment_anisotropic > 0 and (variants is None or len(variants) != len(shapes)):
        raise ValueError("train.augment_anisotropic needs an anisotropic copy of every shape (variants=...)")
    if poses is not None and len(poses) != len(shapes):
        raise ValueError(f"{len(poses)} poses for {len(shapes)} shapes")
    if twins is not None and len(twins) != len(shapes):
        raise ValueError(f"{len(twins)} twin maps for {len(shapes)} shapes")
    device = torch.device(device or "cpu")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, metrics_path, val_path = out / "checkpoint.pt", out / "metrics.jsonl", out / "validation.jsonl"
    if settings.chirality > 0 and twins is None:
        twins = _find_twins(shapes, out / "twins.npz", cfg, progress)
    fc = cfg.features
    torch.manual_seed(settings.seed)
    model = SpectralConvFeatures(352, fc.out_channels, fc.num_cosines, fc.frequency_range, fc.nonlinearity)
    if settings.init == "lowpass":
        model.init_lowpass(lowpass_principal_directions(shapes, fc.out_channels, fc.num_eigenpairs))
    model.to(device)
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
        _truncate_lines(val_path, int(blob.get("validation_lines", 0)))
        logger.info("resuming from step %d", start)
    pairs = [(i, j) for i in range(len(shapes)) for j in range(len(shapes))]
    end = settings.steps if stop_after is None else min(settings.steps, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=settings.steps, desc="training", unit="step", disable=not progress)
    with flush_denormals(), open(metrics_path, "a", encoding="utf-8") as log:
        for step in bar:
            rng = np.random.default_rng([settings.seed, step])
            augment_rng = np.random.default_rng([settings.seed, step, 1])  # separate: no augmentation = the old draws
            t = time.perf_counter()
            chosen = rng.choice(len(pairs), size=min(settings.pairs_per_step, len(pairs)), replace=False)
            jobs = []
            for slot, p in enumerate(chosen):
                i, j = pairs[p]
                x, y = shapes[i], shapes[j]
                if settings.augment_anisotropic > 0:
                    use = augment_rng.random(2) < settings.augment_anisotropic
                    x, y = (variants[i] if use[0] else x), (variants[j] if use[1] else y)
                rotations = None
                if settings.augment_rotation_deg > 0:
                    rotations = tuple(random_rotations(augment_rng, 2, settings.augment_rotation_deg))
                if poses is not None:
                    turn = rotations or (np.eye(3), np.eye(3))
                    rotations = (turn[0] @ poses[i], turn[1] @ poses[j])
                jobs.append(PairJob(x, y, np.random.default_rng([settings.seed, step, 2, slot]), rotations))
            losses, grads = step_gradients(model, jobs, cfg, settings.samples, device)
            extra = {}
            if settings.chirality > 0:
                extra["chirality"] = _add_chirality(model, grads, shapes, twins, settings, cfg, step, device)
            optimiser.zero_grad()
            for param, grad in zip(model.parameters(), grads):
                param.grad = grad
            total = float(sum(losses))
            optimiser.step()
            log.write(json.dumps({"step": step + 1, "loss": total / len(chosen), **extra,
                                  "seconds": time.perf_counter() - t}) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{total / len(chosen):.4g}")
            done = step + 1
            if settings.snapshot_every and done % settings.snapshot_every == 0:
                (out / "snapshots").mkdir(exist_ok=True)
                save_weights(_cpu_copy(model), out / "snapshots" / f"weights_step_{done:06d}.pt", step=done)
            if validate is not None and ((settings.validate_every and done % settings.validate_every == 0) or done == settings.steps):
                _validate(validate, model, done, val_path)
            if done % settings.checkpoint_every == 0 or done == end:
                _save_checkpoint(ckpt_path, done, model, optimiser, _count_lines(metrics_path), _count_lines(val_path))
    return _cpu_copy(model).eval()


def _find_twins(shapes, path: Path, cfg, progress: bool):
    """Each shape's mirror image and left-right twin map (learning/twins.py), kept in ``path`` for a resumed run."""
    import hashlib

    from ds_registration.learning.twins import load_or_find_twins, mirrored_shapes

    keys = [hashlib.sha1(np.ascontiguousarray(p.vertices).tobytes()).hexdigest()[:16] for p in shapes]  # which shapes
    mirrors = mirrored_shapes(shapes, cfg)
    return list(zip(mirrors, load_or_find_twins(path, shapes, mirrors, keys, cfg, progress=progress)))


def _add_chirality(model, grads, shapes, twins, settings: TrainSettings, cfg, step: int, device) -> float:
    """Adds ``settings.chirality`` × the gradient of the mean chirality loss of the step's shapes to ``grads``."""
    from ds_registration.matching.loss import chirality_loss

    rng = np.random.default_rng([settings.seed, step, 3])
    chosen = rng.choice(len(shapes), size=min(settings.chirality_shapes, len(shapes)), replace=False)
    with torch.enable_grad():
        loss = sum(chirality_loss(model, shapes[i], twins[i][0], twins[i][1], cfg, np.random.default_rng([settings.seed, step, 4, int(i)]),
                                  settings.samples, device=device) for i in chosen) / len(chosen)
        for total, g in zip(grads, torch.autograd.grad(settings.chirality * loss, list(model.parameters()))):
            total += g
    return float(loss.detach())


@dataclasses.dataclass(frozen=True)
class PairJob:
    """One training pair of a step: the shapes, the generator of its vertex samples, its rotations (or None)."""

    x: PreparedShape
    y: PreparedShape
    rng: np.random.Generator
    rotations: "tuple[np.ndarray, np.ndarray] | None" = None


def step_gradients(model: SpectralConvFeatures, jobs: Sequence[PairJob], config, samples: int,
                   device: "str | torch.device | None" = None, workers: int | None = None) -> tuple[list[float], list[torch.Tensor]]:
    r"""The losses of a step's pairs and the gradient of their sum, :math:`\nabla_w \sum_p L_p` (as the reference).

    On the CPU the pairs run side by side on ``workers`` threads (default: torch's thread count), each operation
    on one thread: a pair is a long chain of small operations that two cores run better as two streams than
    split within each operation (measured: 0.97 s a pair on one thread; docs/training.md). Each pair's gradient
    is taken apart (``torch.autograd.grad``) and the sum is formed in the jobs' order, so the result does not
    depend on which thread finished first. Elsewhere (a GPU) the pairs run one after the other.
    """
    params = list(model.parameters())
    device = torch.device(device) if device is not None else params[0].device
    if workers is None:
        workers = torch.get_num_threads() if device.type == "cpu" else 1
    workers = max(1, min(int(workers), len(jobs)))

    def one(job: PairJob):
        with torch.enable_grad():
            loss = pair_loss(model, job.x, job.y, config, job.rng, samples, device=device, rotations=job.rotations)
            return float(loss.detach()), torch.autograd.grad(loss, params)

    def one_on_worker(job: PairJob):
        with flush_denormals():  # per thread
            return one(job)

    if workers == 1:
        results = [one(job) for job in jobs]
    else:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with concurrent.futures.ThreadPoolExecutor(workers) as pool:
                results = list(pool.map(one_on_worker, jobs))
        finally:
            torch.set_num_threads(threads)
    grads = [g.clone() for g in results[0][1]]
    for _, pair_grads in results[1:]:
        for total, g in zip(grads, pair_grads):
            total += g
    return [loss for loss, _ in results], grads


def _cpu_copy(model: SpectralConvFeatures) -> SpectralConvFeatures:
    copy = SpectralConvFeatures(**model.hyperparameters())
    copy.load_state_dict(_to_cpu(model.state_dict()))
    return copy


def _validate(validate, model, step: int, path: Path) -> None:
    was_training = model.training
    figures = validate(_cpu_copy(model).eval(), step)
    model.train(was_training)
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps({"step": step, **figures}) + "\n")
    logger.info("validation at step %d: %s", step, {k: v for k, v in figures.items() if not isinstance(v, (list, dict))})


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
    if not path.is_file():
        return 0
    with open(path, encoding="utf-8") as fh:
        return sum(1 for _ in fh)


def _truncate_lines(path: Path, keep: int) -> None:
    if not path.is_file():
        return
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)[:keep]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(lines), encoding="utf-8")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# training on a folder of shapes: one call from files to exported weights and a model card
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class FolderRun:
    """What :func:`train_folder` produced: the run folder, the exported weights and model card, the names."""

    out_dir: Path
    weights: Path
    model_card: Path
    names: list
    steps: int


def prepare_folder(folder, config=None, progress: bool = True, anisotropic: bool = False, seed: int = 0):
    """Read and prepare (cached) every shape in ``folder``: ``(names, prepared, variants, raw)`` where
    ``variants[i]`` is the prepared anisotropic copy of shape i (``None`` unless ``anisotropic``) and ``raw[i]``
    its (V, F) as read (for validation)."""
    from tqdm import tqdm

    from ds_registration.geometry.preprocess import preprocess
    from ds_registration.learning.folder import anisotropic_copy, find_shapes, read_training_shape, shape_name

    cfg = load_config(config)
    files = find_shapes(folder)
    names, prepared, variants, raw = [], [], [], []
    for path in tqdm(files, desc="preparing shapes", unit="shape", disable=not progress):
        v, f = read_training_shape(path, cfg.remesh.target_vertices)
        names.append(shape_name(path))
        raw.append((v, f))
        prepared.append(preprocess((v, f), cfg))
        if anisotropic:
            rng = np.random.default_rng([seed, len(names), 2])
            variants.append(preprocess(anisotropic_copy(v, f, rng), cfg))
        else:
            variants.append(None)
    return names, prepared, variants, raw


def euclidean_validation(pairs, names, raw, gt, config=None):
    """A ``validate`` callback for :func:`train`: registers each labelled pair with the model (the full default
    call) and returns the mean, median and count above 10 of the per-pair mean error ×100, the error being the
    Euclidean distance between the predicted and the true target point over √(target area) (a proxy of the
    geodesic error that ``ds-registration evaluate --dataset folder`` reports)."""
    from ds_registration.matching.registration import registration_deep_shells

    index = {n: i for i, n in enumerate(names)}

    def validate(model, step):
        errors = {}
        for pair in pairs:
            (va, fa), (vb, fb) = raw[index[pair.source]], raw[index[pair.target]]
            result = registration_deep_shells((va, fa), (vb, fb), weights=model, config=config)
            predicted = result.source_to_target[gt[pair.source]]
            tri = vb[fb]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
            err = np.linalg.norm(vb[predicted] - vb[gt[pair.target]], axis=1) / np.sqrt(area)
            errors[f"{pair.source}->{pair.target}"] = float(100 * err.mean())
        values = np.array(list(errors.values()))
        return {"metric": "euclidean_x100", "mean": float(values.mean()), "median": float(np.median(values)),
                "above_10": int((values > 10).sum()), "pairs": errors}

    return validate


def train_folder(
    shapes_dir: "str | os.PathLike",
    out_dir: "str | os.PathLike",
    settings: TrainSettings = TrainSettings(),
    config=None,
    *,
    val_pairs: "str | os.PathLike | None" = None,
    gt_dir: "str | os.PathLike | None" = None,
    device: "str | None" = None,
    progress: bool = True,
    stop_after: "int | None" = None,
    licence: str = "",
    name: str = "",
) -> FolderRun:
    """Unsupervised training on every shape in ``shapes_dir`` (no labels), resumable, then export.

    Writes into ``out_dir``: ``checkpoint.pt`` (resume state), ``metrics.jsonl``, ``validation.jsonl`` (when
    ``val_pairs`` is given: a text file of ``SOURCE TARGET`` names, ground truth from ``.vts`` files in
    ``gt_dir``, default ``corres/`` in or beside the folder), ``weights.pt`` (load it with
    ``weights=...``/``--weights``), ``loss_curve.png`` and ``MODEL_CARD.md`` (data, settings, steps, loss,
    validation figures; ``licence`` is written into it — state the training data's terms there).
    """
    from ds_registration.learning.folder import find_gt_folder, read_val_pairs, read_vts
    from ds_registration.learning.model_card import write_model_card
    from ds_registration.learning.poses import load_or_align_poses
    from ds_registration.matching.weights import save_weights

    cfg = load_config(config)
    out = Path(out_dir)
    names, prepared, variants, raw = prepare_folder(shapes_dir, cfg, progress, settings.augment_anisotropic > 0, settings.seed)
    validate = pairs = None
    if val_pairs is not None:
        pairs = read_val_pairs(val_pairs, names)
        gt_folder = find_gt_folder(shapes_dir, gt_dir)
        index = {n: i for i, n in enumerate(names)}
        wanted = sorted({p.source for p in pairs} | {p.target for p in pairs})
        gt = {n: read_vts(gt_folder / f"{n}.vts", len(raw[index[n]][0])) for n in wanted}
        validate = euclidean_validation(pairs, names, raw, gt, cfg)
    started = time.time()
    poses = None
    if settings.align_poses and len(prepared) > 1:
        out.mkdir(parents=True, exist_ok=True)
        poses = load_or_align_poses(out / "poses.json", prepared, names, cfg, progress=progress).rotations
    model = train(prepared, out, settings, cfg, progress=progress, stop_after=stop_after, device=device,
                  variants=variants, validate=validate, poses=poses)
    steps = _count_lines(out / "metrics.jsonl")
    weights = out / "weights.pt"
    save_weights(model, weights, step=steps, data=str(shapes_dir), shapes=len(names))
    plot_loss_curve(out / "metrics.jsonl", out / "loss_curve.png")
    card = write_model_card(out / "MODEL_CARD.md", name=name or Path(shapes_dir).name, shapes_dir=shapes_dir, names=names,
                            settings=settings, method=cfg, metrics_path=out / "metrics.jsonl",
                            validation_path=out / "validation.jsonl", val_pairs=pairs, device=str(device or "cpu"),
                            licence=licence, wall_seconds_this_call=time.time() - started)
    return FolderRun(out_dir=out, weights=weights, model_card=card, names=names, steps=steps)
