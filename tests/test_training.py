"""Unsupervised training: the loss is differentiable, and a killed run resumes exactly."""

import json

import numpy as np
import pytest
import torch

from ds_registration import preprocess, synthetic
from ds_registration import training
from ds_registration.training import TrainSettings, pair_loss, train

CONFIG = {"preprocess": {"num_eigenpairs": 60}, "features": {"num_eigenpairs": 50}, "refinement": {"k_max": 50}}


@pytest.fixture(scope="module")
def shapes():
    out = []
    for seed, angle in ((0, 0.0), (0, 0.5), (1, 0.3)):
        v, f = synthetic.blob(3, seed=seed)
        out.append(preprocess((synthetic.bend(v, angle) if angle else v, f), CONFIG, cache=False))
    return out


def test_loss_is_finite_and_reaches_the_weights(shapes):
    from ds_registration.config import load_config
    from ds_registration.features import SpectralConvFeatures

    torch.manual_seed(0)
    model = SpectralConvFeatures(352, 16, 16, 2.5e4)
    loss = pair_loss(model, shapes[0], shapes[1], load_config(CONFIG), np.random.default_rng(0), 300)
    assert torch.isfinite(loss)
    loss.backward()
    assert model.filter.weight.grad.abs().sum() > 0


def _run(out, stop_after=None):
    settings = TrainSettings(steps=4, pairs_per_step=2, samples=300, checkpoint_every=2, seed=3)
    return train(_SHAPES, out, settings, config={**CONFIG, "features": {"num_eigenpairs": 50, "out_channels": 16}},
                 progress=False, stop_after=stop_after)


_SHAPES = None


def test_killed_run_resumes_from_the_last_checkpoint(shapes, tmp_path, monkeypatch):
    global _SHAPES
    _SHAPES = shapes
    reference = _run(tmp_path / "straight")

    # Kill the run in the middle of step 3 (after the checkpoint of step 2).
    real = training.pair_loss
    calls = {"n": 0}

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:  # 2 pairs per step: call 6 is the second pair of step 3
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(training, "pair_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "killed")
    monkeypatch.setattr(training, "pair_loss", real)
    resumed = _run(tmp_path / "killed")

    for name, value in reference.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[name], value, rtol=1e-5, atol=1e-7)
    steps = [json.loads(line)["step"] for line in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]  # every step logged exactly once


def test_training_config_file_is_valid_and_strict(tmp_path):
    from pathlib import Path

    from ds_registration.config import ConfigError
    from ds_registration.training import load_train_settings

    settings, data, method = load_train_settings(Path(__file__).resolve().parents[1] / "configs" / "train_faust_r.yaml")
    assert settings.samples == 2000 and settings.learning_rate == 1e-4 and data["dataset"] == "faust_r"
    (tmp_path / "bad.yaml").write_text("train:\n  stpes: 3\n")
    with pytest.raises(ConfigError, match="train.stpes"):
        load_train_settings(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text("train:\n  steps: many\n")
    with pytest.raises(ConfigError, match="train.steps must be an integer"):
        load_train_settings(tmp_path / "bad2.yaml")


def test_train_command_on_two_faust_shapes(shared_data, tmp_path):
    from ds_registration.cli import main

    cfg = tmp_path / "t.yaml"
    cfg.write_text("train:\n  steps: 1\n  pairs_per_step: 1\n  samples: 500\ndata:\n  shapes: [0, 1]\n")
    out = tmp_path / "run"
    assert main(["-q", "train", "--config", str(cfg), "-o", str(out), "--data-root", str(shared_data)]) == 0
    assert (out / "checkpoint.pt").is_file() and (out / "loss_curve.png").is_file()
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 1
