"""Half fusion of the run-off's maps (matching/fusion.py): the halves, the choice by the features, a real repair."""

import numpy as np
import pytest

import ds_registration as dsr
from ds_registration.matching.fusion import fuse_halves, map_agreement, principal_halves, turned_half_maps


def test_principal_halves_cut_the_area_in_two_along_the_long_axis():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(4000, 3)) * np.array([0.2, 1.0, 0.1])  # long along y
    weights = rng.uniform(0.5, 1.5, 4000)
    upper = principal_halves(points, weights)
    assert abs(weights[upper].sum() / weights.sum() - 0.5) < 0.01
    # The cut is across y: each half holds the points of one sign of y (up to the axis' sign).
    side = np.sign(points[:, 1])
    assert abs(np.corrcoef(upper, side > 0)[0, 1]) > 0.95


def test_map_agreement_counts_the_weight_of_close_images():
    target = np.arange(10, dtype=float)[:, None] * np.array([[1.0, 0.0, 0.0]])
    a = np.arange(10)
    b = a.copy()
    b[:3] = 9  # three images moved far away
    assert map_agreement(a, b, target, np.ones(10), 0.5) == pytest.approx(0.7)


def test_a_half_matched_turned_round_is_turned_back_by_one_of_the_six_starts():
    """An elongated cloud matched to itself, the upper half's images turned by 180 degrees about their middle axis:
    one start (that half turned about that axis) gives the identity back there and keeps the lower half's pairs."""
    from ds_registration.matching.global_stage import half_turns

    rng = np.random.default_rng(1)
    points = rng.normal(size=(3000, 3)) * np.array([0.3, 1.0, 0.15])
    weights = rng.uniform(0.5, 1.5, 3000)
    upper = principal_halves(points, weights)
    _, turn, centre = half_turns(points[upper], weights[upper])[1]
    turned = (points[upper] - centre) @ turn.T + centre
    wrong = np.arange(3000)
    wrong[upper] = np.flatnonzero(upper)[np.argmin(((turned[:, None] - points[upper][None]) ** 2).sum(-1), axis=1)]
    starts = {name: (xy, yx) for name, xy, yx in turned_half_maps(points, weights, points, wrong, wrong)}
    assert len(starts) == 6

    def offset(map_xy):  # how far the upper half's images lie from the truth (the identity), median
        return np.median(np.linalg.norm(points[map_xy[upper]] - points[upper], axis=1))

    map_xy, map_yx = starts["upper+turn_middle"]
    assert offset(wrong) > 0.5 and offset(map_xy) < 0.1
    assert np.array_equal(map_xy[~upper], wrong[~upper])
    assert offset(map_yx) < 0.1  # the target's points on the upper half come back as well
    # The other turns of that half leave it wrong.
    assert offset(starts["upper+turn_major"][0]) > 0.5 and offset(starts["lower+turn_middle"][0]) > 0.5


class _Shape:
    def __init__(self, vertices):
        import torch

        self.vertices = torch.as_tensor(vertices)
        self.mass = torch.ones(len(vertices), dtype=torch.float64)


class _Refined:
    def __init__(self, map_xy, map_yx):
        self.map_xy, self.map_yx = np.asarray(map_xy), np.asarray(map_yx)


class _Run:
    def __init__(self, name, x, y, map_xy, map_yx, cost, chirality=0.95):
        self.start = type("S", (), {"name": name})()
        self.x, self.y, self.refined = x, y, _Refined(map_xy, map_yx)
        self.figures = {"feature_cost": cost, "chirality": chirality}


def test_the_fused_map_is_kept_only_when_the_features_prefer_it_clearly():
    """A bar of 40 points, the truth the identity; the winner is right on one half, the runner-up on the other:
    the refinement (here the identity on the maps) and the score (here the share of wrong points) decide."""
    n = 40
    bar = np.stack([np.zeros(n), np.linspace(0, 1, n), np.zeros(n)], axis=1)
    x, y = _Shape(bar), _Shape(bar)
    truth = np.arange(n)
    upper = principal_halves(bar, np.ones(n))
    wrong = truth[::-1]
    winner = _Run("winner", x, y, np.where(upper, wrong, truth), np.where(upper, wrong, truth), cost=0.5)
    other = _Run("other", x, y, np.where(upper, truth, wrong), np.where(upper, truth, wrong), cost=0.5)

    def refine(map_xy, map_yx):
        return _Refined(map_xy.numpy(), map_yx.numpy())

    def score(map_xy):
        return float(np.mean(map_xy != truth)), 0.95

    features = (bar, bar)  # descriptors: the position along the bar
    fusion = fuse_halves(winner, [winner, other], features, refine, score, agreement=0.8, margin=0.1, upright=0.5)
    assert fusion.partner == "other" and fusion.tried == 1  # the half where the runner-up's pairs are closer
    assert np.array_equal(fusion.refined.map_xy, truth) and fusion.feature_cost == 0.0
    # Not better by the margin, or turned inside out: the winner stays.
    assert fuse_halves(winner, [winner, other], features, refine, lambda m: (0.47, 0.95), 0.8, 0.1, 0.5).refined is None
    assert fuse_halves(winner, [winner, other], features, refine, lambda m: (0.0, 0.2), 0.8, 0.1, 0.5).refined is None
    # A runner-up that agrees with the winner, or with a run already tried, is not tried.
    same = _Run("same", x, y, winner.refined.map_xy, winner.refined.map_yx, cost=0.5)
    twin = _Run("twin", x, y, other.refined.map_xy, other.refined.map_yx, cost=0.6)
    assert fuse_halves(winner, [winner, same], features, refine, score, 0.8, 0.1, 0.5).tried == 0
    assert fuse_halves(winner, [winner, twin, same, other], features, refine, score, 0.8, 0.1, 0.5).tried == 1


def test_a_bent_scape_pair_matched_half_turned_is_repaired(shared_data, tmp_path, monkeypatch):
    """Rotated SCAPE 59→66 (the project's 5k remesh): every whole-body start ends with the upper body turned by
    180° about the spine (13.3 ×100, not flagged); the half fusion finds the right map."""
    from ds_registration.evaluation.datasets import evaluation_dataset
    from ds_registration.evaluation.synthetic import random_rotation

    monkeypatch.setenv("DS_REGISTRATION_DATA", str(shared_data))
    ds = evaluation_dataset("scape", str(shared_data))
    va, fa = ds.source_shape(59)
    vb, fb = ds.shape(66)
    va = np.asarray(va) @ random_rotation(1000 * 59 + 66).T
    vb, fb = np.asarray(vb), np.asarray(fb)
    result = dsr.registration_deep_shells((va, np.asarray(fa)), (vb, fb))
    area = dsr.Shape(vb, fb).area
    error = 100 * np.linalg.norm(vb[result.source_to_target[ds.gt(59)]] - vb[ds.gt(66)], axis=1).mean() / np.sqrt(area)
    assert error < 3.0 and result.quality.ok, (error, result.quality)
    assert result.quality.figures["half_fusion"] is not None
