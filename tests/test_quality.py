"""The quality verdict: deliberately wrong maps are flagged, right ones pass."""

import numpy as np
import pytest
import scipy.spatial

from conftest import SMALL, mean_euclidean_error
from ds_registration import load_config
from ds_registration.evaluation import synthetic
from ds_registration.geometry.sampling import farthest_point_sampling
from ds_registration.geometry.shape import vertex_normals
from ds_registration.matching.quality import (assess_figures, assess_map, largest_stretched_region, map_chirality,
                                              stretched_edge_fraction, torn_seam_length)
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


def test_a_stretched_patch_is_measured_by_its_area_whatever_the_size_and_pose(blob):
    v, f = blob
    rotation = synthetic.random_rotation(3)
    assert largest_stretched_region(v, 2.5 * v @ rotation.T + 1.0, f) == 0.0  # a similar copy: nothing stretched
    centre = v[np.argmax(v[:, 0])]
    cap = np.linalg.norm(v - centre, axis=1) < 0.8  # the end of the blob's long axis, blown up to twice its size
    slid = v.copy()
    slid[cap] = centre + 2.0 * (v[cap] - centre)
    region = largest_stretched_region(v, slid, f)
    assert 0.05 < region < 0.4
    assert largest_stretched_region(v, 2.5 * slid @ rotation.T, f) == pytest.approx(region, abs=1e-9)
    # The same kind of stretch in small pieces far apart is no region (though stretched_edge_fraction counts it).
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    spots = farthest_point_sampling(v, 40, 0)
    speckled = v.copy()
    speckled[spots] += 1.5 * edge * vertex_normals(v, f)[spots]
    assert stretched_edge_fraction(v, speckled, f, factor=1.5) > 0.02
    assert largest_stretched_region(v, speckled, f) < 0.01
    cfg = load_config(CONFIG)
    figures = {"chirality": 1.0, "stretched_edge_fraction": 0.03, "cycle_error": 0.0, "largest_stretched_region": region}
    verdict = assess_figures(figures, cfg)
    assert not verdict.ok and "slid along the target" in verdict.reasons[0]
    assert assess_figures({**figures, "largest_stretched_region": 0.03}, cfg).ok
    # Across species the proportions differ: the animal set's right maps reach 0.16 (76 SMAL_r pairs, session 32).
    across = {**figures, "largest_stretched_region": 0.15}
    assert not assess_figures({**across, "weights": "human"}, cfg).ok and assess_figures({**across, "weights": "animals"}, cfg).ok
    slid = assess_figures({**across, "weights": "animals", "largest_stretched_region": 0.25}, cfg)
    assert not slid.ok and "(limit 20 % with the animal set)" in slid.reasons[0]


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


def _arm_swap(template):
    """The identity map with every arm vertex sent to its mirror partner on the other arm (swapped arms)."""
    v = template.vertices
    dominant = template.skin_indices[np.arange(len(v)), template.skin_weights.argmax(1)]
    names = np.array(template.bone_names)[dominant]
    arm = np.array([any(part in n for part in ("upperarm", "lowerarm", "wrist", "hand", "metacarpal", "finger", "thumb"))
                    for n in names])
    partner = scipy.spatial.cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))[1]
    return np.where(arm, partner, np.arange(len(v))), arm


def test_swapped_arms_are_flagged_where_orientation_and_tearing_pass():
    """Two poses of the CC0 body: the registration passes; the true map with the arms swapped onto their mirror
    partners barely tears, passes the cycle check and keeps orientation on the torso and legs, yet the verdict
    flags it (orientation reversed on the arms)."""
    from ds_registration.assets.template import load_human_template, pose_template

    template = load_human_template()
    source = pose_template(template, seed=3)
    target = pose_template(template, seed=8) @ synthetic.random_rotation(5).T
    f = template.faces
    result = registration_deep_shells((source, f), (target, f))
    assert result.quality.ok, result.quality
    assert mean_euclidean_error((target, f), result.source_to_target, np.arange(len(source))) < 0.05
    swapped, arm = _arm_swap(template)
    assert 0.15 < arm.mean() < 0.3
    truth = _assess(source, target, f, np.arange(len(source)))
    wrong = _assess(source, target, f, swapped)
    assert truth.ok, truth
    assert not wrong.ok and any("mirrored limbs" in r for r in wrong.reasons), wrong
    assert wrong.figures["chirality"] > 0.5  # the whole-body flip's limit would have passed it
    assert wrong.figures["stretched_edge_fraction"] < CONFIG_DEFAULT.quality.max_stretched_edges


CONFIG_DEFAULT = load_config(None)


def _assess(source, target, faces, mapping):
    """:func:`assess_map` of a given map between the normalised shapes."""
    from ds_registration.matching.inputs import prepared_input

    cfg = CONFIG_DEFAULT
    px, py = prepared_input((source, faces), cfg), prepared_input((target, faces), cfg)
    back = scipy.spatial.cKDTree(py.vertices[mapping]).query(py.vertices)[1]
    return assess_map(px.vertices, px.shape.faces, px.mass, py.vertices, py.shape.faces, mapping, back, py.vertices[mapping],
                      cfg)


def test_a_map_that_jumps_along_a_seam_is_flagged():
    """Two poses of the CC0 body: the true map has no seam; the true map with the upper body turned round (each upper
    vertex sent to the vertex at its position turned 180 degrees about the vertical axis) jumps around the waist, the
    swapped arms at the shoulders; single vertices one ring off add nothing; the figure is free of scale and pose."""
    from ds_registration.assets.template import load_human_template, pose_template

    template = load_human_template()
    v, f = template.vertices.astype(np.float64), template.faces
    source = pose_template(template, seed=3)
    target = pose_template(template, seed=8) @ synthetic.random_rotation(5).T
    identity = np.arange(len(v))
    tree = scipy.spatial.cKDTree(v)
    upper = v[:, 1] > np.percentile(v[:, 1], 55)
    centre = v[upper].mean(axis=0)
    turned = identity.copy()
    turned[upper] = tree.query((v[upper] - centre) * np.array([-1.0, 1.0, -1.0]) + centre)[1]
    rng = np.random.default_rng(0)
    speckled = identity.copy()
    spots = rng.choice(len(v), 300, replace=False)
    speckled[spots] = tree.query(v[spots], k=4)[1][:, 3]
    assert torn_seam_length(source, f, target, f, identity) == 0.0
    assert torn_seam_length(source, f, target, f, speckled) == 0.0
    seam = torn_seam_length(source, f, target, f, turned)
    assert seam > 1.0
    assert torn_seam_length(2.0 * source, f, 0.3 * target @ synthetic.random_rotation(1).T, f, turned) == pytest.approx(seam)
    assert torn_seam_length(source, f, target, f, _arm_swap(template)[0]) > 1.0
    wrong, right = _assess(source, target, f, turned), _assess(source, target, f, identity)
    assert right.ok, right
    assert not wrong.ok and any("jumps along a seam" in r for r in wrong.reasons), wrong


@pytest.mark.data
@pytest.mark.slow
def test_a_full_resolution_upper_body_turned_round_is_caught_by_its_seam(shared_data):
    """SCAPE 69 -> 56 as published (12,500 vertices), the source turned at random: the run-off and the re-anchoring end
    with the upper body turned round (19.7 x100), which keeps orientation, hardly stretches the deformation and agrees
    with the descriptors as well as the ground truth does (0.132 against 0.131); only the map's seam around the waist
    gives it away, and the turned-half repair, run for the seam, finds the right map (2.3, 11 % more expensive by the
    descriptors, no seam). Right or flagged must hold on every machine; repaired is what was measured."""
    from ds_registration.evaluation.datasets import evaluation_dataset
    from ds_registration.evaluation.synthetic import random_rotation

    ds = evaluation_dataset("scape_original", shared_data)
    (va, fa), (vb, fb) = ds.shape(69), ds.shape(56)
    result = registration_deep_shells((va @ random_rotation(1000 * 69 + 56).T, fa), (vb, fb))
    error = mean_euclidean_error((vb, fb), result.source_to_target, np.arange(len(va)))
    assert error < 0.05 or not result.quality.ok, (error, result.quality.figures.get("torn_seam_length"))
    assert error < 0.05 and result.quality.figures["turned_half"]["taken"] is not None, error


def test_a_rescued_orientation_must_beat_the_mirrored_map_clearly():
    from ds_registration.matching.quality import assess_figures

    cfg = load_config(None)
    right = {"chirality": 0.9, "stretched_edge_fraction": 0.01, "cycle_error": 0.01, "runoff_runner_up": "as_given"}
    close = assess_figures({**right, "upright_rescue": True, "runoff_margin": 0.01}, cfg)
    assert not close.ok and "orientation rescued" in close.reasons[0] and "'as_given'" in close.reasons[0]
    assert len(close.reasons) == 1  # not reported twice as an ambiguous pose
    assert assess_figures({**right, "upright_rescue": True, "runoff_margin": 0.2}, cfg).ok
    assert assess_figures({**right, "upright_rescue": False, "runoff_margin": 0.01}, cfg).ok
    with pytest.raises(Exception, match="upright_rescue_weight"):
        load_config({"matching": {"upright_rescue_weight": -1.0}})


@pytest.mark.data
@pytest.mark.slow
def test_a_pair_whose_features_mirror_every_start_is_rescued(shared_data):
    """SMAL_r lion6 -> dog_alph with the animal weights: every start ends mirrored (34 ×100 without the rescue); the
    feature-guided pose led by the geometry keeps orientation (3.3)."""
    from ds_registration.evaluation import metrics
    from ds_registration.evaluation.datasets import FolderCollection

    smal = FolderCollection(shared_data / "SMAL_r_train" / "off_gz")
    a, b = smal.index("lion6"), smal.index("dog_alph")
    (va, fa), (vb, fb) = smal.shape(a), smal.shape(b)

    def error(config):
        # the animal set's first feature file alone (the second one maps this pair right without a rescue)
        config = {**(config or {}), "matching": {**(config or {}).get("matching", {}), "second_feature_set": False}}
        result = registration_deep_shells((va, fa), (vb, fb), config=config, weights="animals")
        mapped = np.asarray(result.source_to_target)[smal.gt(a)]
        return 100 * metrics.geodesic_error(vb, fb, mapped, smal.gt(b)).mean(), result.quality

    rescued, quality = error(None)
    assert quality.figures["upright_rescue"] and quality.figures["chirality"] > 0.75 and rescued < 6.0
    without, old = error({"matching": {"upright_rescue_weight": 0.0}})
    assert without > 20.0 and not old.ok and not old.figures["upright_rescue"]


def test_a_map_the_descriptors_cannot_decide_is_flagged():
    from ds_registration.matching.quality import assess_figures

    cfg = load_config(None)
    right = {"chirality": 0.95, "stretched_edge_fraction": 0.01, "cycle_error": 0.01}
    assert assess_figures({**right, "feature_cost": 0.45}, cfg).ok  # right animal maps reach 0.45
    guess = assess_figures({**right, "feature_cost": 0.7}, cfg)
    assert not guess.ok and "descriptors barely tell the parts apart" in guess.reasons[0] and "0.70 of chance" in guess.reasons[0]


def test_a_map_the_human_descriptors_do_not_support_is_flagged():
    from ds_registration.matching.quality import assess_figures

    cfg = load_config(None)
    right = {"chirality": 0.95, "stretched_edge_fraction": 0.01, "cycle_error": 0.01, "weights": "human"}
    assert assess_figures({**right, "feature_cost_ratio": 1.55}, cfg).ok  # right maps of people reach 1.61
    turned = assess_figures({**right, "feature_cost_ratio": 1.78}, cfg)  # SCAPE 63 -> 70, upper body turned round
    assert not turned.ok and "1.78x worse than the global stage's best initial plan" in turned.reasons[0]
    # Measured with the human set only: the animal set's right maps reach 2.4, and a weights file is not judged.
    assert assess_figures({**right, "feature_cost_ratio": 2.4, "weights": "animals"}, cfg).ok
    assert assess_figures({k: v for k, v in right.items() if k != "weights"} | {"feature_cost_ratio": 2.4}, cfg).ok


def test_two_readings_of_the_pose_are_flagged():
    from ds_registration.matching.quality import assess_figures

    cfg = load_config({"quality": {"min_basin_margin": 0.15}})
    assert load_config(None).quality.min_basin_margin == 0.0  # off by default: a reported figure
    right = {"chirality": 0.95, "stretched_edge_fraction": 0.01, "cycle_error": 0.01, "basin_runner_up": "features+turn_major",
             "runoff_agreement": {"features": 1.0, "features+turn_major": 0.42}}
    assert assess_figures({**right, "basin_margin": 0.2}, cfg).ok  # right maps of people lead other basins by 13 % and more
    assert assess_figures({**right, "basin_margin": None}, cfg).ok  # every start ended in the winner's basin
    tie = assess_figures({**right, "basin_margin": 0.12}, cfg)
    assert not tie.ok and "two readings of the pose" in tie.reasons[0] and "'features+turn_major'" in tie.reasons[0]
    assert "sends 58 % of the surface elsewhere" in tie.reasons[0] and "12.0 % worse" in tie.reasons[0]


def _registered_pair(data_root, dataset: str, pair: tuple[int, int], rotate: bool = False):
    """The default call on a pair of an evaluation dataset: (mean Euclidean error x100 at the ground truth, result)."""
    from ds_registration.evaluation import metrics
    from ds_registration.evaluation.datasets import evaluation_dataset
    from ds_registration.evaluation.synthetic import random_rotation

    ds = evaluation_dataset(dataset, data_root)
    (va, fa), (vb, fb) = ds.source_shape(pair[0]), ds.shape(pair[1])
    if rotate:  # as tools/global_matching_bench.py --rotate
        va = np.asarray(va) @ random_rotation(1000 * pair[0] + pair[1]).T
    result = registration_deep_shells((va, fa), (vb, fb))
    vb = np.asarray(vb)
    mapped = vb[np.asarray(result.source_to_target)[ds.gt(pair[0])]]
    error = 100 * np.linalg.norm(mapped - vb[ds.gt(pair[1])], axis=1).mean() / np.sqrt(metrics.mesh_area(vb, fb))
    return error, result


@pytest.mark.data
@pytest.mark.slow
def test_an_upper_body_matched_turned_round_is_turned_back(shared_data):
    """SCAPE 69 -> 56 on graded meshings, source rotated: the features prefer a map with the upper body turned round
    (20 ×100) by 4 % over the right map's basin, but it agrees with them 1.67x worse than the best initial plan; the
    verdict flags it, and the turned-half repair (its upper half turned round, re-anchored, refined) brings it back to
    2.7. Whatever else changes, the result must be right or flagged.

    On the 2026-12-23 session machine the three leaders the repair then completed were all wrong (20.0–20.1, feature
    costs 0.151–0.153) and the right starts ranked below them at the run-off's k: with six leaders the right ones complete
    at 0.1515 (2.76, chirality 1.000) against the wrong 0.1512 (0.991), and the tie rule (within 1 %, the most
    orientation-preserving) takes the right one. Right or flagged must hold on every machine."""
    error, result = _registered_pair(shared_data, "scape_graded_rotated", (69, 56))  # sources come rotated
    assert error < 4.0 or not result.quality.ok, (error, result.quality.figures.get("feature_cost_ratio"))
    assert error < 4.0 and result.quality.figures["turned_half"]["taken"] is not None, error


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("dataset, pair, rotate, repaired", [
    # Anisotropic meshing, rotated: the upper body matched turned round (15.5), ratio 1.61, under the verdict's limit;
    # the turned-half repair finds a map 26 % cheaper by the features, and right.
    ("scape_anisotropic_rotated", (70, 57), False, True),
    # Rotated: the right map (2.6) has ratio 1.61 too, and turned starts end 2-10 % cheaper and wrong (20 x100), each
    # turning more of the surface inside out (chirality 0.892, 0.983 against 0.999): below the verdict's limit the repair
    # asks for a margin (5 %) and for orientation kept (TURNED_HALF_CHIRALITY_DROP).
    ("scape", (69, 56), True, False),
    # Another remesher (Loop + quadric edge collapse), rotated: the upper body turned round (21.0) at ratio 1.478, under
    # the old trigger (1.5); its repair's completion is 8 % cheaper (the old 20 % margin refused it) and keeps
    # orientation, where 69 -> 56's cheaper wrong completions do not.
    ("scape_decimated_rotated", (63, 70), False, True),
])
def test_the_turned_half_repair_takes_clear_gains_only(shared_data, dataset, pair, rotate, repaired):
    error, result = _registered_pair(shared_data, dataset, pair, rotate)
    turned = result.quality.figures["turned_half"]
    assert error < 4.0 and result.quality.ok, (error, result.quality.reasons)
    assert (turned["taken"] is not None) == repaired, turned["completed"]


@pytest.mark.slow
def test_a_bent_near_symmetric_blob_is_matched_right_or_flagged():
    """A bumpy near-ellipsoid bent and remeshed onto itself: the descriptors give the global stage almost nothing, and
    before the feature-cost limit this pair ended turned by 180 degrees (30.8 x100) with the verdict ok."""
    from ds_registration.evaluation.synthetic import bend, random_rotation
    from ds_registration.geometry.remesh import remesh, transfer_map
    from ds_registration.geometry.shape import Shape

    v, f = synthetic.blob(5, seed=3)
    sv, sf = remesh(v, f, 5000, seed=3)
    bent = bend(v, 0.9, 2)
    tv, tf = remesh(bent, f, 5000, seed=103)
    result = registration_deep_shells((sv @ random_rotation(3).T, sf), (tv, tf), weights="shipped")
    truth, found = tv[transfer_map(bent, tv, tf)], tv[np.asarray(result.source_to_target)[transfer_map(v, sv, sf)]]
    error = 100 * np.linalg.norm(found - truth, axis=1).mean() / np.sqrt(Shape(tv, tf).area)
    assert error < 10.0 or not result.quality.ok, (error, result.quality.figures["feature_cost"])


def test_a_shipped_set_named_by_hand_is_judged_as_that_set():
    # The ratio limit is measured on the human set: naming it ("shipped", its file) must not switch the check off.
    from ds_registration.matching.registration import feature_model
    from ds_registration.matching.weights import shipped_weights

    cfg = load_config(None)
    assert feature_model("shipped", cfg, None, None)[1] == {"weights": "human"}
    assert feature_model(str(shipped_weights("animals")), cfg, None, None)[1] == {"weights": "animals"}
    assert feature_model(None, cfg, None, None)[1] == {}


def test_an_ambiguous_pose_is_one_that_keeps_orientation():
    """A mirrored rival cheaper by the (side-blind) features is no other pose: the upright winner is not flagged for it
    (7 of the 15 animal false alarms, session 32); an upright rival as cheap is, and so is any rival of a mirrored map."""
    from types import SimpleNamespace

    from ds_registration.matching.quality import assess_figures
    from ds_registration.matching.registration import _pose_margin

    def run(name, cost, chirality):
        return SimpleNamespace(start=SimpleNamespace(name=name), figures={"feature_cost": cost, "chirality": chirality})

    cost = lambda r: r.figures["feature_cost"]  # noqa: E731
    winner = run("features", 0.20, 0.95)
    mirrored, upright = run("features+turn_major", 0.18, -0.6), run("intrinsic", 0.19, 0.8)
    assert _pose_margin(winner, [mirrored], cost) == {"pose_margin": None, "pose_runner_up": None}
    found = _pose_margin(winner, [mirrored, upright], cost)
    assert found["pose_runner_up"] == "intrinsic" and found["pose_margin"] == pytest.approx(-0.05)
    assert _pose_margin(run("intrinsic", 0.20, 0.1), [mirrored], cost)["pose_runner_up"] == "features+turn_major"

    cfg = load_config(None)
    right = {"chirality": 0.95, "stretched_edge_fraction": 0.01, "cycle_error": 0.01, "runoff_margin": -0.1,
             "runoff_runner_up": "features+turn_major"}
    assert assess_figures({**right, "pose_margin": None}, cfg).ok
    flagged = assess_figures({**right, **found}, cfg)
    assert not flagged.ok and flagged.reasons[0].startswith("ambiguous global pose: the start 'intrinsic'")
