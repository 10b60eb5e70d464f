"""Twin limbs raced exchanged (matching/limb_swap.py) and their use in the registration."""

import gzip

import numpy as np
import pytest

from ds_registration.matching.limb_swap import geodesic_extremities, swapped_limb_maps, twin_pairs
from ds_registration.matching.reanchor import landmark_signatures


def test_the_twin_pairs_of_a_body_are_its_hands_and_its_feet(symmetric_body):
    v, f, _, _ = symmetric_body
    tips, rows = geodesic_extremities(v, f, 8)
    assert rows.shape == (8, len(v)) and np.allclose(rows[np.arange(8), tips], 0.0)
    pairs = twin_pairs(rows[:, tips], 2)
    found = {frozenset((int(tips[i]), int(tips[j]))) for i, j, _ in pairs}
    hands = frozenset(int(k) for k in tips[np.argsort(np.abs(v[tips, 0]))[-2:]])  # the arms are held out sideways
    feet = frozenset(int(k) for k in tips[np.argsort(v[tips, 1])[:2]])
    assert found == {hands, feet}, (found, hands, feet)
    assert all(delta < 0.1 for _, _, delta in pairs)
    # Each is a left-right pair, mirror images of each other.
    for pair in (hands, feet):
        a, b = sorted(pair)
        assert np.linalg.norm(v[a] * [-1.0, 1.0, 1.0] - v[b]) < 0.02


def test_both_arms_exchanged_are_put_back(symmetric_body):
    """The identity with each arm sent onto the other (the swap that keeps the distances to the body nearly as they are):
    the race with the hands exchanged starts from a map that puts both arms back, and the body stays."""
    v, f, mirror, scale = symmetric_body
    arms = np.abs(v[:, 0]) > 0.22 * np.ptp(v[:, 0])
    swapped = np.arange(len(v))
    swapped[arms] = mirror[arms]
    signatures = landmark_signatures(v, f, v, f, swapped)
    maps = swapped_limb_maps(signatures, v, f, v, f, swapped, candidates=2)
    hands = {int(k) for k in np.flatnonzero(arms)} & set(map(int, geodesic_extremities(v, f, 8)[0]))
    by_pair = {frozenset(found["swap"]): coarse for coarse, found in maps}
    coarse = by_pair[frozenset(hands)]
    error = np.linalg.norm(v[coarse] - v, axis=1) / scale
    before = np.linalg.norm(v[swapped] - v, axis=1) / scale
    assert before[arms].mean() > 0.3
    assert error[arms].mean() < 0.03 and error[~arms].mean() < 0.03, (error[arms].mean(), error[~arms].mean())
    # The race with the feet exchanged starts from the legs on each other's place (and loses on the features).
    other = next(c for pair, c in by_pair.items() if pair != frozenset(hands))
    shins = v[:, 1] < 0.5 * v[:, 1].min()
    assert (np.linalg.norm(v[other] - v, axis=1) / scale)[shins].mean() > 0.1


def _smal(root, name):
    lines = [line.strip() for line in gzip.open(root / "off_gz" / f"{name}.off.gz", "rt") if line.strip()]
    nv, nf, _ = map(int, lines[1].split())
    vertices = np.array([[float(x) for x in line.split()] for line in lines[2:2 + nv]])
    faces = np.array([[int(x) for x in line.split()[1:4]] for line in lines[2 + nv:2 + nv + nf]])
    return vertices, faces, np.loadtxt(root / "corres" / f"{name}.vts", dtype=np.int64) - 1


def test_a_cougar_onto_a_lion_gets_its_forelegs_right(shared_data):
    """SMAL_r cougar -> lions (within species): before the limb swaps the default call exchanged the forelegs (16.7
    geodesic x100, flagged); the race with the forefeet exchanged wins the features and the verdict (the animal set's
    first feature file)."""
    root = shared_data / "SMAL_r_train"
    if not (root / "off_gz" / "cougar.off.gz").is_file():
        pytest.skip("SMAL_r_train not found under the benchmark data folder")
    import ds_registration as dsr

    vs, fs, gs = _smal(root, "cougar")
    vt, ft, gt = _smal(root, "450-122410176-lions-natural-habitat")
    one_file = dsr.load_config(None).replace(matching={"second_feature_set": False})  # the race within one feature file
    result = dsr.registration_deep_shells((vs, fs), (vt, ft), config=one_file)
    mapped = result.correspondence_set[:, 1][gs]
    error = 100 * np.linalg.norm(vt[mapped] - vt[gt], axis=1)  # the shapes have unit area
    assert error.mean() < 3.0 and np.mean(error > 10) < 0.02, (error.mean(), np.mean(error > 10))
    assert result.quality.figures["global_start"].startswith("limb_swap")
    assert result.quality.figures["weights"] == "animals"


def test_limb_swap_settings_out_of_range_are_refused():
    import ds_registration as dsr
    from ds_registration.config import ConfigError

    with pytest.raises(ConfigError, match="limb_swaps must be >= 0"):
        dsr.load_config({"matching": {"limb_swaps": -1}})
    with pytest.raises(ConfigError, match="limb_swap_weights"):
        dsr.load_config({"matching": {"limb_swap_weights": "humans"}})
    with pytest.raises(ConfigError, match=r"matching.reanchor_judge must be one of \['features', 'descriptors'\]"):
        dsr.load_config({"matching": {"reanchor_judge": "shot"}})


def test_the_verdict_flags_twin_limbs_that_read_better_exchanged():
    """A map whose limb-swapped rival was refused (it turned more of the surface inside out) but agrees better with the
    descriptors by more than 1 %: flagged; by less, or when the map is the cheaper reading: passed."""
    import ds_registration as dsr
    from ds_registration.matching.quality import assess_figures

    cfg = dsr.load_config(None)
    right = {"chirality": 0.95, "stretched_edge_fraction": 0.02, "cycle_error": 0.01, "largest_stretched_region": 0.02}
    verdict = assess_figures({**right, "limb_swap_margin": -0.042}, cfg)
    assert not verdict.ok and "twin limbs" in verdict.reasons[0] and "4.2 %" in verdict.reasons[0]
    assert assess_figures({**right, "limb_swap_margin": -0.005}, cfg).ok
    assert assess_figures({**right, "limb_swap_margin": 0.03}, cfg).ok
    assert assess_figures(right, cfg).ok


def test_a_leg_on_its_twin_is_flagged_by_its_short_seam_with_the_animal_set():
    """The short-jump seam (``short_seam_length``): above ``quality.max_short_seam`` with the animal set, a reason that
    names the twin limbs; right SMAL_r maps reach 0.23; people's right maps jump as far at the hands and the neck (FAUST_r
    up to 0.34), so the human set and a weights file of one's own are not judged by it."""
    import ds_registration as dsr
    from ds_registration.config import ConfigError
    from ds_registration.matching.quality import assess_figures

    cfg = dsr.load_config(None)
    right = {"chirality": 0.95, "stretched_edge_fraction": 0.02, "cycle_error": 0.01, "weights": "animals"}
    assert assess_figures({**right, "short_seam_length": 0.23}, cfg).ok
    swapped = assess_figures({**right, "short_seam_length": 0.56}, cfg)
    assert not swapped.ok and "a limb may sit on its twin" in swapped.reasons[0] and "0.56 x sqrt(area)" in swapped.reasons[0]
    assert assess_figures({**right, "short_seam_length": 0.56, "weights": "human"}, cfg).ok
    assert assess_figures({k: v for k, v in right.items() if k != "weights"} | {"short_seam_length": 0.56}, cfg).ok
    with pytest.raises(ConfigError, match="max_short_seam"):
        dsr.load_config({"quality": {"max_short_seam": 0.0}})


@pytest.mark.data
@pytest.mark.slow
def test_a_fox_whose_legs_read_the_wrong_way_round_is_flagged(shared_data):
    """SMAL_r fox-05 -> muybridge_030: both feature files exchange one pair of twin legs (the features prefer the
    exchange by 1-4 %; 22-35 geodesic x100 with one thread or two), which orientation, stretching and the long seam all
    passed (session 29's one unflagged animal failure); the jump around the leg's root flags it. A right map of a dog
    onto the same fox has no such seam."""
    root = shared_data / "SMAL_r_train"
    if not (root / "off_gz" / "fox-05.off.gz").is_file():
        pytest.skip("SMAL_r_train not found under the benchmark data folder")
    import ds_registration as dsr

    fox = _smal(root, "fox-05")
    for source, target, wrong in ((fox, _smal(root, "muybridge_030_02"), True), (_smal(root, "dog2"), fox, False)):
        (vs, fs, gs), (vt, ft, gt) = source, target
        result = dsr.registration_deep_shells((vs, fs), (vt, ft))
        error = 100 * np.linalg.norm(vt[result.correspondence_set[:, 1][gs]] - vt[gt], axis=1).mean()  # unit area
        figures = result.quality.figures
        if wrong:
            assert error > 10.0 and not result.quality.ok, (error, result.quality)
            assert any("a limb may sit on its twin" in reason for reason in result.quality.reasons), result.quality.reasons
        else:
            assert error < 5.0 and result.quality.ok and figures["short_seam_length"] < 0.1, (error, result.quality)
