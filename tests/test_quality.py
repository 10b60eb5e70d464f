"""The quality verdict: deliberately wrong maps are flagged, right ones pass."""

import numpy as np
import pytest
import scipy.spatial

from conftest import SMALL, mean_euclidean_error
from ds_registration import load_config
from ds_registration.evaluation import synthetic
from ds_registration.geometry.shape import vertex_normals
from ds_registration.matching.quality import assess_map, map_chirality, stretched_edge_fraction
from ds_registration.matching.registration import registration_deep_shells

CONFIG = {**SMALL, "cache": {"enabled": False}}


@pytest.fixture(scope="module")
def blob():
    return synthetic.blob(4, seed=0)


def _chirality(v, f, v2, f2, mapping):
    return map_chirality(v, vertex_normals(v, f), v2[mapping], vertex_normals(v2, f2)[mapping], np.ones(len(v)))


def test_chirality_tells_a_map_from_its_mirror_image(blob):
    v, f = blob
    identity = np.arange(len(v))
    assert _chirality(v, f, v, f, identity) > 0.95
    # A rigidly moved and bent copy keeps orientation; the mirror image (faces re-wound so normals stay
    # outward) is reached by the same vertex ids only through a reflection.
    moved = synthetic.rigid_motion(synthetic.bend(v, 0.6), seed=2)
    assert _chirality(v, f, moved, f, identity) > 0.95
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    assert _chirality(v, f, mirrored, f[:, ::-1], identity) < -0.95
    # Half the surface mirrored: in between.
    half = np.where(v[:, 0] > 0, identity, scipy.spatial.cKDTree(v).query(mirrored)[1])
    assert -0.6 < _chirality(v, f, v, f, half) < 0.6


def test_stretched_edges_detect_a_torn_deformation(blob):
    v, f = blob
    assert stretched_edge_fraction(v, 1.5 * v, f) == 0.0
    torn = v.copy()
    torn[v[:, 0] > 0.3] += np.array([2.0, 0.0, 0.0])
    assert stretched_edge_fraction(v, torn, f) > 0.01


def test_verdict_flags_a_mirrored_map_and_passes_the_right_one(blob):
    v, f = blob
    cfg = load_config(CONFIG)
    identity = np.arange(len(v))
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    right = assess_map(v, f, np.ones(len(v)), v, f, identity, identity, v, cfg)
    assert right.ok and not right.reasons
    wrong = assess_map(v, f, np.ones(len(v)), mirrored, f[:, ::-1], identity, identity, mirrored, cfg)
    assert not wrong.ok and "reverses orientation" in wrong.reasons[0]


def test_registration_onto_a_mirror_image_is_flagged(blob):
    """An asymmetric shape and its mirror image have no orientation-preserving isometry: whatever the
    matcher returns, the verdict must not call it ok."""
    v, f = blob
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    result = registration_deep_shells((v, f), (mirrored, f[:, ::-1]), config=CONFIG, weights=None)
    assert not result.quality.ok, result.quality
    assert "NOT ok" in repr(result)


def test_registration_of_a_posed_copy_passes_and_reports_its_figures(blob):
    v, f = blob
    moved = synthetic.rigid_motion(synthetic.bend(v, 0.5), seed=4, max_angle_deg=170)
    result = registration_deep_shells((v, f), (moved, f), config=CONFIG, weights=None)
    assert result.quality.ok, result.quality
    figures = result.quality.figures
    assert figures["chirality"] > 0.9 and figures["global_start"]
    assert mean_euclidean_error((moved, f), result.source_to_target, np.arange(len(v))) < 0.06


@pytest.mark.data
def test_faust_maps_composed_with_the_symmetry_are_flagged(shared_data):
    """FAUST_r's left-right symmetric ground truth: the true map passes, the true map composed with the
    symmetry (a whole-body flip) and with the symmetry on one half (swapped limbs) are flagged."""
    from ds_registration.evaluation.datasets import FaustR

    faust = FaustR(shared_data / "FAUST_r")
    cfg = load_config(None)
    for i, j in ((80, 84), (90, 96), (81, 98)):
        (va, fa), (vb, fb) = faust.shape(i), faust.shape(j)
        va, vb = np.asarray(va, float), np.asarray(vb, float)
        gi, gj, gs = faust.gt(i), faust.gt(j), faust.gt_sym(j)
        nearest = scipy.spatial.cKDTree(va[gi]).query(va)[1]
        truth, flipped = gj[nearest], gs[nearest]
        back = scipy.spatial.cKDTree(vb[gj]).query(vb)[1]
        truth_back = gi[back]
        half = np.where(va[:, 0] > np.median(va[:, 0]), flipped, truth)
        for name, mapping, expect_ok in (("truth", truth, True), ("flipped", flipped, False), ("half flipped", half, False)):
            verdict = assess_map(va, np.asarray(fa), np.ones(len(va)), vb, np.asarray(fb), mapping, truth_back, va, cfg)
            assert verdict.ok == expect_ok, (i, j, name, verdict)
