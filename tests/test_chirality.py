"""Training's left-right term (matching/loss.chirality_loss, learning/twins.py): the twin map of a body onto its own
mirror image found without labels, features that learn to tell a body's sides apart (and keep it on a pose they have
not seen), the term's bad settings refused."""

import dataclasses

import numpy as np
import pytest
import torch

from ds_registration import preprocess
from ds_registration.assets.template import load_human_template, pose_template, random_pose
from ds_registration.config import load_config
from ds_registration.learning.training import TrainSettings, train
from ds_registration.geometry.shape import mirror_image
from ds_registration.learning.twins import left_right_twins, load_or_find_twins, mirrored_shapes
from ds_registration.matching.features import SpectralConvFeatures
from ds_registration.matching.loss import chirality_loss, lowpass_principal_directions


@pytest.fixture(scope="module")
def posed_bodies():
    """The CC0 body in two poses (vertex order kept), prepared, with their prepared mirror images."""
    template = load_human_template()
    f = np.asarray(template.faces)
    shapes = [preprocess((pose_template(template, random_pose(template, seed)), f)) for seed in (3, 4)]
    for p in shapes:
        assert np.array_equal(np.asarray(p.report.vertex_map), np.arange(p.n_vertices))
    return shapes, mirrored_shapes(shapes)


def test_a_mirror_image_keeps_its_normals_outward(symmetric_body):
    v, f, _, _ = symmetric_body

    def volume(vertices, faces):
        a, b, c = (vertices[faces[:, k]] for k in range(3))
        return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0

    vm, fm = mirror_image(v, f)
    np.testing.assert_allclose(vm[:, 0], -v[:, 0])
    assert volume(v, f) > 0 and volume(vm, fm) == pytest.approx(volume(v, f), rel=1e-9)


def test_the_twin_map_sends_each_point_to_its_place_on_the_mirror_image(posed_bodies, symmetric_body):
    shapes, mirrors = posed_bodies
    _, _, mirror, _ = symmetric_body  # vertex v's left-right twin: the posed bodies keep the template's vertex order
    for p, twin in zip(shapes, left_right_twins(shapes, mirrors, ["a", "b"], progress=False)):
        scale = np.sqrt(p.mass.sum())
        error = np.linalg.norm(p.vertices[twin] - p.vertices[mirror], axis=1) / scale
        lateral = np.linalg.norm(p.vertices - p.vertices[mirror], axis=1) / scale > 0.1
        assert lateral.mean() > 0.5  # most of a body is off its midline: the identity would be wrong there
        assert np.median(error) < 0.03 and np.mean(error[lateral] < 0.1) > 0.9


def test_the_twins_are_kept_with_the_run_and_read_back(posed_bodies, tmp_path, monkeypatch):
    from ds_registration.learning import twins as twins_module

    shapes, mirrors = posed_bodies
    path = tmp_path / "twins.npz"
    first = load_or_find_twins(path, shapes[:1], mirrors[:1], ["a"], progress=False)

    def no_registration(*args, **kwargs):
        raise AssertionError("the twins of these shapes are in the run folder: nothing to register")

    monkeypatch.setattr(twins_module, "left_right_twins", no_registration)
    np.testing.assert_array_equal(load_or_find_twins(path, shapes[:1], mirrors[:1], ["a"], progress=False)[0], first[0])
    with pytest.raises(AssertionError, match="nothing to register"):  # another shape: found again
        load_or_find_twins(path, shapes[:1], mirrors[:1], ["x"], progress=False)


def test_features_learn_the_sides_of_a_body_and_keep_them_on_an_unseen_pose(posed_bodies, symmetric_body):
    shapes, mirrors = posed_bodies
    _, _, mirror, _ = symmetric_body
    cfg = load_config(None)
    fc = cfg.features
    torch.manual_seed(0)
    model = SpectralConvFeatures(352, fc.out_channels, fc.num_cosines, fc.frequency_range)
    model.init_lowpass(lowpass_principal_directions(shapes, fc.out_channels, fc.num_eigenpairs))

    def loss(i, seed):
        return chirality_loss(model, shapes[i], mirrors[i], mirror, cfg, np.random.default_rng(seed), 1500)

    with torch.no_grad():
        before = [float(loss(i, 9)) for i in (0, 1)]
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)
    for step in range(40):  # the first pose only
        optimiser.zero_grad()
        loss(0, step).backward()
        optimiser.step()
    with torch.no_grad():
        after = [float(loss(i, 9)) for i in (0, 1)]
    assert after[0] < 0.5 * before[0]
    assert after[1] < 0.7 * before[1]  # the pose it never saw


def test_training_with_the_term_finds_the_twins_once_and_logs_the_term(posed_bodies, tmp_path, monkeypatch):
    import json

    from ds_registration.learning import twins as twins_module

    shapes, _ = posed_bodies
    settings = TrainSettings(steps=2, pairs_per_step=2, samples=400, chirality=1.0, chirality_shapes=2, checkpoint_every=1)
    train(shapes, tmp_path, settings, progress=False)
    assert (tmp_path / "twins.npz").is_file()
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(0.0 < r["chirality"] < 50.0 for r in rows)

    def no_registration(*args, **kwargs):
        raise AssertionError("the twins are in the run folder: nothing to register on resume")

    monkeypatch.setattr(twins_module, "left_right_twins", no_registration)
    train(shapes, tmp_path, dataclasses.replace(settings, steps=3), progress=False)  # resumes at step 2
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 3


def test_the_chirality_term_refuses_bad_settings(posed_bodies, tmp_path):
    shapes, mirrors = posed_bodies
    with pytest.raises(ValueError, match="train.chirality is a weight"):
        TrainSettings(chirality=-1.0)
    with pytest.raises(ValueError, match="train.chirality_shapes must be at least 1"):
        TrainSettings(chirality=1.0, chirality_shapes=0)
    with pytest.raises(ValueError, match="1 twin maps for 2 shapes"):
        train(shapes, tmp_path, TrainSettings(steps=1, chirality=1.0), progress=False, twins=[(mirrors[0], np.arange(3))])
    with pytest.raises(ValueError, match="one vertex of the"):
        chirality_loss(SpectralConvFeatures(), shapes[0], mirrors[0], np.arange(3), load_config(None), np.random.default_rng(0), 100)
