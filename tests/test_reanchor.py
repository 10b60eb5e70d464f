"""Re-anchoring a map on its consistent geodesic landmarks (matching/reanchor.py) and its use in the registration."""

import numpy as np
import pytest

from ds_registration.matching.reanchor import edge_graph, landmark_geodesics, landmark_signatures, reanchored_map


def test_a_limb_matched_to_its_mirror_image_is_put_back(symmetric_body):
    """The identity map with one arm sent onto the other arm (the swap the refinement makes when the target's nearest
    arm is the wrong one): the landmarks on that arm are inconsistent with the rest, the anchors put it back."""
    v, f, mirror, scale = symmetric_body
    arm = v[:, 0] > 0.22 * np.ptp(v[:, 0])  # 17 % of the body: one arm
    swapped = np.arange(len(v))
    swapped[arm] = mirror[arm]
    assert (np.linalg.norm(v[swapped] - v, axis=1) / scale)[arm].mean() > 0.3
    repaired, figures = reanchored_map(landmark_signatures(v, f, v, f, swapped))
    error = np.linalg.norm(v[repaired] - v, axis=1) / scale
    assert error[arm].mean() < 0.01 and error[~arm].mean() < 0.01, (error[arm].mean(), error[~arm].mean())
    assert figures["anchors"] >= 32  # at least the most consistent half (ties kept)


def test_a_consistent_map_is_kept(symmetric_body):
    v, f, mirror, scale = symmetric_body
    repaired, figures = reanchored_map(landmark_signatures(v, f, v, f, mirror))  # the whole mirror: intrinsically an isometry
    assert (np.linalg.norm(v[repaired] - v[mirror], axis=1) / scale).mean() < 0.01
    assert figures["landmark_inconsistency"] < 0.01


def test_edge_path_distances_bound_the_straight_line():
    """On a flat grid the edge-path distance is at least the Euclidean distance and at most √2 times it."""
    n = 20
    xy = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2).astype(float)
    v = np.c_[xy, np.zeros(len(xy))]
    idx = np.arange(n * n).reshape(n, n)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    f = np.r_[quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]
    d = landmark_geodesics(edge_graph(v, f), np.array([0]), 1.0)[:, 0]
    euclid = np.linalg.norm(v - v[0], axis=1)
    assert np.all(d >= euclid - 1e-9) and np.all(d <= np.sqrt(2) * euclid + 1e-9)


def test_a_map_of_the_wrong_length_is_refused(symmetric_body):
    v, f, _, _ = symmetric_body
    with pytest.raises(ValueError, match="one target vertex for every source vertex"):
        landmark_signatures(v, f, v, f, np.arange(len(v) - 1))
    with pytest.raises(ValueError, match="outside"):
        landmark_signatures(v, f, v, f, np.full(len(v), len(v)))


def _smal_pair(shared_data, source, target):
    from ds_registration.evaluation.datasets import evaluation_dataset

    ds = evaluation_dataset("folder", shared_data / "SMAL_r_train" / "off_gz")
    i, j = ds.base.index(source), ds.base.index(target)
    return ds, i, j


def test_reanchoring_repairs_swapped_forelegs_on_an_animal_pair(shared_data):
    """SMAL_r lion3 -> lion6 with the animal weights: without re-anchoring both forelegs land on each other (Euclidean
    error x100 7.9, flagged ambiguous); re-anchored 2.2, and the verdict passes (measured, session 9). The limb swaps
    (matching/limb_swap.py, session 28) repair it as well, so both are off for the map before."""
    import ds_registration as dsr

    ds, i, j = _smal_pair(shared_data, "lion3", "lion6")
    (va, fa), (vb, fb) = ds.source_shape(i), ds.shape(j)
    scale = np.sqrt(dsr.Shape(np.asarray(vb), np.asarray(fb)).area)
    errors = {}
    for keep in ((), (0.5, 0.7)):
        config = dsr.load_config(None).replace(matching={"reanchor_keep": keep, "second_feature_set": False,
                                                         **({} if keep else {"limb_swaps": 0})})
        result = dsr.registration_deep_shells((va, fa), (vb, fb), config=config, weights="animals")
        errors[keep] = 100 * np.linalg.norm(vb[result.source_to_target[ds.gt(i)]] - vb[ds.gt(j)], axis=1).mean() / scale
    assert errors[(0.5, 0.7)] < 4.0 and errors[()] > 6.0, errors
    assert result.quality.figures["reanchor"]["taken"] and result.quality.ok


def test_reanchoring_settings_out_of_range_are_refused():
    import ds_registration as dsr
    from ds_registration.config import ConfigError

    with pytest.raises(ConfigError, match="reanchor_points must be at least 100"):
        dsr.load_config({"matching": {"reanchor_points": 10}})
    with pytest.raises(ConfigError, match="reanchor_keep must list fractions"):
        dsr.load_config({"matching": {"reanchor_keep": [1.5]}})
