"""Unsupervised training: the loss is differentiable, and a killed run resumes exactly."""

import json
from pathlib import Path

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


def test_a_step_on_two_threads_gives_the_gradient_of_the_summed_losses(shapes):
    from ds_registration.config import load_config
    from ds_registration.matching.features import SpectralConvFeatures

    cfg = load_config(CONFIG)
    torch.manual_seed(0)
    model = SpectralConvFeatures(352, 16, 16, 2.5e4)
    pairs = [(0, 1), (2, 0), (1, 2)]

    def jobs():
        return [training.PairJob(shapes[i], shapes[j], np.random.default_rng([7, n])) for n, (i, j) in enumerate(pairs)]

    model.zero_grad()
    losses = [pair_loss(model, shapes[i], shapes[j], cfg, np.random.default_rng([7, n]), 300) for n, (i, j) in enumerate(pairs)]
    torch.stack(losses).sum().backward()
    expected = [p.grad.clone() for p in model.parameters()]
    threaded, grads = training.step_gradients(model, jobs(), cfg, 300, workers=2)
    again, grads_again = training.step_gradients(model, jobs(), cfg, 300, workers=2)
    np.testing.assert_allclose(threaded, [float(v.detach()) for v in losses], rtol=1e-5)
    for g, e, g2 in zip(grads, expected, grads_again):
        assert float((g - e).norm() / e.norm()) < 1e-4, float((g - e).norm() / e.norm())  # float32 sums in another order
        assert torch.equal(g, g2)  # the same sum whichever thread finishes first
    assert threaded == again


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
    (tmp_path / "bad4.yaml").write_text("train:\n  align_poses: 1\n")
    with pytest.raises(ConfigError, match="train.align_poses must be true or false"):
        load_train_settings(tmp_path / "bad4.yaml")
    (tmp_path / "good.yaml").write_text("train:\n  align_poses: false\n")
    assert load_train_settings(tmp_path / "good.yaml")[0].align_poses is False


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
        losses = [float(pair_loss(m, shapes[0], shapes[2], cfg, np.random.default_rng(s), 300).detach()) for s in range(4)]
        return np.mean(losses)

    assert loss(adapted) < loss(model)
    untrained = adapt_features(None, shapes[0], shapes[2], cfg)  # no weights: starts from the low-pass features
    assert isinstance(untrained, SpectralConvFeatures)


def test_shipped_weights_beat_the_untrained_mode_on_a_hard_faust_pair(shared_data):
    """FAUST_r 081 -> 098 (inter-subject). With aligned poses assumed and one run (no pose search, no re-anchoring),
    the untrained mode lands at ~7.6 and the shipped weights at ~2.5; the default pose search and run-off rescue the
    untrained mode, and so does the re-anchoring alone (1.4, session 9)."""
    from ds_registration.evaluation.datasets import FaustR
    from ds_registration.evaluation.metrics import geodesic_error
    from ds_registration.matching.registration import registration_deep_shells
    from ds_registration.matching.weights import load_weights, shipped_weights

    model = load_weights(shipped_weights(), expected={"in_channels": 352, "out_channels": 120})
    ds = FaustR(shared_data)
    (va, fa), (vb, fb) = ds.shape(81), ds.shape(98)
    aligned = {"matching": {"rigid_alignment": "none", "reanchor_keep": []}}
    reanchored = {"matching": {"rigid_alignment": "none"}}
    errors = {}
    for name, weights, config in (("trained", model, aligned), ("untrained", None, aligned), ("untrained, searched", None, None),
                                  ("untrained, re-anchored", None, reanchored)):
        result = registration_deep_shells((va, fa), (vb, fb), weights=weights, config=config)
        errors[name] = 100 * geodesic_error(vb, fb, result.source_to_target[ds.gt(81)], ds.gt(98)).mean()
    assert errors["trained"] < 3.5 and errors["trained"] < 0.6 * errors["untrained"], errors
    assert errors["untrained, searched"] < 3.5 and errors["untrained, re-anchored"] < 3.5, errors


def test_shipped_animal_weights_beat_the_untrained_features_on_an_animal_pair(shared_data):
    """SMAL_r Hippo_for_Nat -> lion3 (cross-species; transductive: both are training shapes, the training read no
    labels). Default call, geodesic error x100: animal weights 19.9, untrained features 95.3 (a whole-body mismatch)."""
    from ds_registration.evaluation.datasets import evaluation_dataset
    from ds_registration.evaluation.metrics import geodesic_error
    from ds_registration.matching.registration import registration_deep_shells

    ds = evaluation_dataset("folder", shared_data / "SMAL_r_train" / "off_gz")
    names = list(ds.base.names)
    i, j = names.index("Hippo_for_Nat"), names.index("lion3")
    (va, fa), (vb, fb) = ds.source_shape(i), ds.shape(j)
    errors = {}
    for weights in ("animals", None):
        result = registration_deep_shells((va, fa), (vb, fb), weights=weights)
        errors[weights] = 100 * geodesic_error(vb, fb, result.source_to_target[ds.gt(i)], ds.gt(j)).mean()
    assert errors["animals"] < 30 and errors["animals"] < 0.5 * errors[None], errors


# ------------------------------------------------------------------------------------------------
# the fused loss (hand-written Sinkhorn backward) against the plain autograd reference
# ------------------------------------------------------------------------------------------------
def test_fused_sinkhorn_readouts_match_autograd_through_sinkhorn():
    from ds_registration.matching.sinkhorn import sinkhorn, sinkhorn_readouts, squared_distances

    g = torch.Generator().manual_seed(0)
    n, m = 70, 90
    f64 = dict(generator=g, dtype=torch.float64)  # in double precision the two must agree to rounding, not to float32
    leaves = [torch.randn(n, 5, **f64), torch.randn(m, 5, **f64), torch.randn(m, 4, **f64), torch.randn(n, 3, **f64)]
    a = torch.rand(n, **f64) + 0.5
    b = torch.rand(m, **f64) + 0.5
    a, b = a / a.sum(), b / b.sum()
    w_rows, w_cols = torch.randn(n, 4, **f64), torch.randn(m, 3, **f64)

    def run(fused):
        x, y, s1, s2 = (t.clone().requires_grad_(True) for t in leaves)
        if fused:
            rows, cols = sinkhorn_readouts(x, y, 0.02, 3, a, b, s1, s2)
        else:
            cost = squared_distances(x, y)
            plan = sinkhorn(cost / cost.mean().detach(), 0.02, 3, a, b)
            rows, cols = plan.rows(s1), plan.cols(s2)
        loss = (rows * w_rows).sum() + ((cols * w_cols) ** 2).sum()
        loss.backward()
        return rows.detach(), cols.detach(), [t.grad for t in (x, y, s1, s2)]

    reference, fused = run(False), run(True)
    for r, f in zip(reference[:2], fused[:2]):
        torch.testing.assert_close(f, r, rtol=1e-10, atol=1e-12)
    for r, f in zip(reference[2], fused[2]):
        torch.testing.assert_close(f, r, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("rotated", [False, True])
def test_fast_pair_loss_matches_the_reference_loss_and_gradients(shapes, rotated):
    """The same random draws, the same loss and the same weight gradients (float tolerance) as the plain
    autograd code it replaces, with and without the rotation augmentation."""
    from ds_registration.config import load_config
    from ds_registration.learning.folder import random_rotations
    from ds_registration.matching.features import SpectralConvFeatures
    from ds_registration.matching.loss import pair_loss_reference

    cfg = load_config({**CONFIG, "features": {"num_eigenpairs": 50, "out_channels": 16}})
    torch.manual_seed(0)
    model = SpectralConvFeatures(352, 16, 16, 2.5e4).init_lowpass(training.lowpass_principal_directions(shapes, 16, 50))
    with torch.no_grad():
        model.filter.weight.normal_(0, 0.02)
    rotations = tuple(random_rotations(np.random.default_rng(5), 2, 40.0)) if rotated else None
    results = []
    for fn in (pair_loss_reference, pair_loss):
        model.zero_grad()
        loss = fn(model, shapes[0], shapes[2], cfg, np.random.default_rng(11), 400, rotations=rotations)
        loss.backward()
        results.append((float(loss.detach()), model.filter.weight.grad.clone(), model.filter.bias.grad.clone()))
    (l_ref, w_ref, b_ref), (l_fast, w_fast, b_fast) = results
    assert abs(l_fast - l_ref) <= 1e-5 * abs(l_ref)
    assert float((w_fast - w_ref).norm() / w_ref.norm()) < 1e-3
    assert float((b_fast - b_ref).norm() / b_ref.norm()) < 1e-3


def test_features_at_the_samples_equal_the_model_output(shapes):
    from ds_registration.matching import loss as loss_module
    from ds_registration.matching.features import SpectralConvFeatures

    torch.manual_seed(1)
    model = SpectralConvFeatures(352, 16, 16, 2.5e4)
    p = shapes[1]
    full = model(torch.tensor(p.shot, dtype=torch.float32), torch.tensor(p.evals[:50], dtype=torch.float32),
                 torch.tensor(p.evecs[:, :50], dtype=torch.float32), torch.tensor(p.mass, dtype=torch.float32))
    sample = torch.arange(0, p.n_vertices, 7)
    at = loss_module._features_at(model, loss_module._constants(p, 50, 50, torch.device("cpu")), sample, 50)
    torch.testing.assert_close(at, full[sample], rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# training on a folder of shapes
# ------------------------------------------------------------------------------------------------
FOLDER_CONFIG = {**CONFIG, "features": {"num_eigenpairs": 50, "out_channels": 16}, "cache": {"enabled": False},
                 "matching": {"rigid_alignment": "none"}}


@pytest.fixture(scope="module")
def shape_folder(tmp_path_factory):
    from ds_registration.geometry.io import write_mesh

    root = tmp_path_factory.mktemp("category")
    folder = root / "shapes"
    folder.mkdir()
    (root / "corres").mkdir()
    for name, seed, angle in (("a", 0, 0.0), ("b", 0, 0.5), ("c", 1, 0.3)):
        v, f = synthetic.blob(3, seed=seed)
        write_mesh(folder / (f"{name}.off" if name != "c" else "c.ply"), synthetic.bend(v, angle) if angle else v, f)
        np.savetxt(root / "corres" / f"{name}.vts", np.arange(1, len(v) + 1), fmt="%d")
    (root / "pairs.txt").write_text("# source target\na b\nb c\n")
    return folder


def _folder_settings(**kw):
    return TrainSettings(**{"steps": 4, "pairs_per_step": 2, "samples": 300, "checkpoint_every": 2, "seed": 3,
                            "augment_rotation_deg": 30.0, "augment_anisotropic": 0.5, **kw})


def test_folder_training_resumes_after_a_kill_to_the_same_weights(shape_folder, tmp_path, monkeypatch):
    from ds_registration.learning import train_folder

    settings = _folder_settings(align_poses=True)
    straight = train_folder(shape_folder, tmp_path / "straight", settings, FOLDER_CONFIG, progress=False)
    real = training.pair_loss
    calls = {"n": 0}

    def dying(*args, **kwargs):  # the process dies in the middle of step 3 (after the checkpoint of step 2)
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(training, "pair_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        train_folder(shape_folder, tmp_path / "killed", settings, FOLDER_CONFIG, progress=False)
    monkeypatch.setattr(training, "pair_loss", real)
    resumed = train_folder(shape_folder, tmp_path / "killed", settings, FOLDER_CONFIG, progress=False)

    from ds_registration.matching.weights import load_weights

    a, b = load_weights(straight.weights).state_dict(), load_weights(resumed.weights).state_dict()
    for name, value in a.items():
        torch.testing.assert_close(b[name], value, rtol=1e-5, atol=1e-7)
    assert [json.loads(r)["step"] for r in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3, 4]
    card = resumed.model_card.read_text()
    assert "4 of 4 steps" in card and "a, b, c" in card and "anisotropic copies with probability 0.5" in card
    assert "turned onto the pose of `a`" in card  # the shapes were brought into one pose, kept with the run
    assert json.loads((tmp_path / "killed" / "poses.json").read_text())["names"] == ["a", "b", "c"]


def test_folder_training_validates_on_labelled_pairs_and_writes_the_card(shape_folder, tmp_path):
    from ds_registration.cli import main

    out = tmp_path / "run"
    cfg = tmp_path / "t.yaml"
    cfg.write_text("train:\n  steps: 2\n  pairs_per_step: 1\n  samples: 300\n  validate_every: 1\n  snapshot_every: 1\n"
                   "method:\n  preprocess: {num_eigenpairs: 60}\n  features: {num_eigenpairs: 50, out_channels: 16}\n"
                   "  refinement: {k_max: 50}\n  cache: {enabled: false}\n  matching: {rigid_alignment: none}\n")
    assert main(["-q", "train", "--shapes", str(shape_folder), "--val-pairs", str(shape_folder.parent / "pairs.txt"),
                 "--config", str(cfg), "-o", str(out), "--licence", "CC0 test shapes"]) == 0
    rows = [json.loads(r) for r in (out / "validation.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and set(rows[0]["pairs"]) == {"a->b", "b->c"}
    assert all(np.isfinite(r["mean"]) for r in rows)
    assert sorted(p.name for p in (out / "snapshots").iterdir()) == ["weights_step_000001.pt", "weights_step_000002.pt"]
    card = (out / "MODEL_CARD.md").read_text()
    assert "CC0 test shapes" in card and "| 2 |" in card
    from ds_registration.matching.weights import load_weights

    assert load_weights(out / "weights.pt").out_channels == 16


def test_a_wrong_or_empty_shape_folder_is_a_clear_error(tmp_path, capsys):
    from ds_registration.cli import main

    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("x")
    for folder, message in ((tmp_path / "missing", "no such folder"), (tmp_path / "empty", "no shape files in it"),
                            (tmp_path / "notes.txt", "not a folder")):
        assert main(["-q", "train", "--shapes", str(folder), "-o", str(tmp_path / "run")]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_anisotropic_copy_is_a_valid_mesh_of_the_same_surface():
    from ds_registration.learning.folder import anisotropic_copy

    v, f = synthetic.blob(3, seed=2)
    v2, f2 = anisotropic_copy(v, f, np.random.default_rng(0))
    np.testing.assert_array_equal(v2[: len(v)], v)  # original vertices keep their indices
    assert 1.5 * len(v) < len(v2) < 3.5 * len(v)
    edges = np.sort(np.concatenate([f2[:, [0, 1]], f2[:, [1, 2]], f2[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # closed and conforming: every edge has exactly two faces (no T-junctions)

    def areas(vv, ff):
        t = vv[ff]
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    assert areas(v2, f2).min() > 1e-6 * areas(v, f).mean()  # no degenerate triangles
    np.testing.assert_allclose(areas(v2, f2).sum(), areas(v, f).sum(), rtol=1e-10)  # the same surface
    # and the orientation is kept: the signed volume is unchanged
    vol = lambda vv, ff: np.einsum("ij,ij->i", vv[ff[:, 0]], np.cross(vv[ff[:, 1]], vv[ff[:, 2]])).sum() / 6
    np.testing.assert_allclose(vol(v2, f2), vol(v, f), rtol=1e-10)


def test_evaluate_folder_dataset_reports_every_checkpoint_of_a_run(shape_folder, tmp_path):
    """``evaluate --dataset folder`` on any folder with .vts ground truth, over the checkpoints of a training run
    (the stand-in xyz_nn map keeps it fast; registering with weights is covered by the validation test above)."""
    from ds_registration.cli import main
    from ds_registration.learning import train_folder

    run = train_folder(shape_folder, tmp_path / "run", _folder_settings(steps=1, snapshot_every=1, augment_anisotropic=0.0),
                       FOLDER_CONFIG, progress=False)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a b within\nc a across\n")
    cfg = tmp_path / "method.yaml"
    import yaml

    cfg.write_text(yaml.safe_dump({k: v for k, v in FOLDER_CONFIG.items() if k != "cache"}))
    out = tmp_path / "eval"
    assert main(["-q", "evaluate", "--dataset", "folder", "--data-root", str(shape_folder), "--pairs", str(pairs),
                 "--weights", str(run.out_dir), "--config", str(cfg), "--out", str(out), "--method", "xyz_nn"]) == 0
    rows = json.loads((out / "checkpoints.json").read_text())
    assert [Path(r["weights"]).name for r in rows] == ["weights_step_000001.pt", "weights.pt"]
    for r in rows:
        assert r["pairs_done"] == 2 and set(r["mean_error_x100_by_kind"]) == {"within", "across"}
        assert np.isfinite(r["mean_error_x100"])
    record = json.loads((out / "weights" / "results.json").read_text())["pairs"]
    assert sorted(tuple(p["names"]) for p in record.values()) == [("a", "b"), ("c", "a")]


def test_evaluate_folder_errors_name_the_problem(shape_folder, tmp_path, capsys):
    from ds_registration.cli import main

    bad = tmp_path / "bad.txt"
    bad.write_text("a zebra\n")
    assert main(["-q", "evaluate", "--dataset", "folder", "--data-root", str(shape_folder), "--pairs", str(bad),
                 "--method", "xyz_nn", "--out", str(tmp_path / "e")]) == 2
    assert "no shape 'zebra'" in capsys.readouterr().err
    assert main(["-q", "evaluate", "--dataset", "folder", "--method", "xyz_nn", "--out", str(tmp_path / "e")]) == 2
    assert "--data-root" in capsys.readouterr().err


def test_shipped_weights_by_name():
    from ds_registration.matching.weights import WeightsError, load_weights, resolve_weights, shipped_weights

    assert shipped_weights() == shipped_weights("human") == resolve_weights("auto") == resolve_weights("shipped")
    assert shipped_weights("animals").name == "animals.pt" and resolve_weights("animals") == shipped_weights("animals")
    assert load_weights(shipped_weights("animals"), expected={"in_channels": 352, "out_channels": 120}).out_channels == 120
    with pytest.raises(WeightsError, match="no shipped weights called 'zebras'; shipped: human, animals"):
        shipped_weights("zebras")
