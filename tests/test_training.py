"""Unsupervised training: the loss is differentiable, and a killed run resumes exactly."""

import json

import numpy as np
import pytest
import torch

from ds_registration import preprocess
from ds_registration.evaluation import synthetic
from ds_registration.learning import training
from ds_registration.learning.training import TrainSettings, pair_loss, train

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
    from ds_registration.matching.features import SpectralConvFeatures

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
    from ds_registration.learning.training import load_train_settings

    settings, data, method = load_train_settings(Path(__file__).resolve().parents[1] / "configs" / "train_faust_r.yaml")
    assert settings.samples == 1000 and settings.init == "lowpass" and data["dataset"] == "faust_r"
    (tmp_path / "bad.yaml").write_text("train:\n  stpes: 3\n")
    with pytest.raises(ConfigError, match="train.stpes"):
        load_train_settings(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text("train:\n  steps: many\n")
    with pytest.raises(ConfigError, match="train.steps must be an integer"):
        load_train_settings(tmp_path / "bad2.yaml")
    (tmp_path / "bad3.yaml").write_text("train:\n  init: zeros\n")
    with pytest.raises(ValueError, match="train.init must be 'lowpass' or 'random'"):
        load_train_settings(tmp_path / "bad3.yaml")


def test_train_command_on_two_faust_shapes(shared_data, tmp_path):
    from ds_registration.cli import main

    cfg = tmp_path / "t.yaml"
    cfg.write_text("train:\n  steps: 1\n  pairs_per_step: 1\n  samples: 500\ndata:\n  shapes: [0, 1]\n")
    out = tmp_path / "run"
    assert main(["-q", "train", "--config", str(cfg), "-o", str(out), "--data-root", str(shared_data)]) == 0
    assert (out / "checkpoint.pt").is_file() and (out / "loss_curve.png").is_file()
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 1


def test_lowpass_start_reproduces_the_untrained_features(shapes):
    from ds_registration.config import load_config
    from ds_registration.matching.features import SpectralConvFeatures, spectral_lowpass
    from ds_registration.matching.inputs import shape_features

    cfg = load_config({**CONFIG, "features": {"num_eigenpairs": 50, "out_channels": 16}})
    directions = training.lowpass_principal_directions(shapes, 16, 50)
    np.testing.assert_allclose(directions.T @ directions, np.eye(16), atol=1e-8)
    model = SpectralConvFeatures(352, 16, 16, 2.5e4).init_lowpass(directions)
    learned = shape_features(shapes[0], cfg, model)
    expected = spectral_lowpass(shapes[0].shot, shapes[0].evecs[:, :50], shapes[0].mass) @ directions
    np.testing.assert_allclose(learned, expected, rtol=1e-4, atol=1e-5)


def test_test_time_adaptation_changes_a_copy_and_lowers_the_loss(shapes):
    import copy

    from ds_registration.config import load_config
    from ds_registration.matching.features import SpectralConvFeatures
    from ds_registration.matching.adaptation import adapt_features

    cfg = load_config({**CONFIG, "features": {"num_eigenpairs": 50, "out_channels": 16},
                       "adaptation": {"steps": 12, "learning_rate": 1e-3, "samples": 300}})
    torch.manual_seed(0)
    model = SpectralConvFeatures(352, 16, 16, 2.5e4)
    before = copy.deepcopy(model.state_dict())
    adapted = adapt_features(model, shapes[0], shapes[2], cfg)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key])  # the caller's model is untouched

    def loss(m):
        losses = [float(pair_loss(m, shapes[0], shapes[2], cfg, np.random.default_rng(s), 300)) for s in range(4)]
        return np.mean(losses)

    assert loss(adapted) < loss(model)
    untrained = adapt_features(None, shapes[0], shapes[2], cfg)  # no weights: starts from the low-pass features
    assert isinstance(untrained, SpectralConvFeatures)


def test_shipped_weights_beat_the_untrained_mode_on_a_hard_faust_pair(shared_data):
    """FAUST_r 081 -> 098 (inter-subject). With aligned poses assumed (no pose search), the untrained mode lands
    at ~7.6 and the shipped weights at ~2.5; the default pose search and run-off rescue the untrained mode too."""
    from ds_registration.evaluation.datasets import FaustR
    from ds_registration.evaluation.metrics import geodesic_error
    from ds_registration.matching.registration import registration_deep_shells
    from ds_registration.matching.weights import load_weights, shipped_weights

    model = load_weights(shipped_weights(), expected={"in_channels": 352, "out_channels": 120})
    ds = FaustR(shared_data)
    (va, fa), (vb, fb) = ds.shape(81), ds.shape(98)
    aligned = {"matching": {"rigid_alignment": "none"}}
    errors = {}
    for name, weights, config in (("trained", model, aligned), ("untrained", None, aligned), ("untrained, searched", None, None)):
        result = registration_deep_shells((va, fa), (vb, fb), weights=weights, config=config)
        errors[name] = 100 * geodesic_error(vb, fb, result.source_to_target[ds.gt(81)], ds.gt(98)).mean()
    assert errors["trained"] < 3.5 and errors["trained"] < 0.6 * errors["untrained"], errors
    assert errors["untrained, searched"] < 3.5, errors
