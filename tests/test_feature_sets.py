"""A shipped set with two feature files (the animals): both registered, the less stretched map kept."""

import numpy as np
import pytest

from ds_registration.config import ConfigError, load_config
from ds_registration.matching.weights import SECOND_FEATURE_SETS, SHIPPED, load_weights, shipped_set_of, weights_fingerprint


def test_the_animal_set_has_a_second_feature_file_of_the_same_architecture():
    second = SECOND_FEATURE_SETS["animals"]
    assert second.is_file() and shipped_set_of(second) == "animals" and shipped_set_of(SHIPPED["animals"]) == "animals"
    assert shipped_set_of(SHIPPED["human"]) == "human" and "human" not in SECOND_FEATURE_SETS
    assert load_weights(second).hyperparameters() == load_weights(SHIPPED["animals"]).hyperparameters()
    a, b = load_weights(second).state_dict(), load_weights(SHIPPED["animals"]).state_dict()
    assert any(not np.allclose(a[k].numpy(), b[k].numpy()) for k in a)  # another training, not a copy
    import hashlib

    alone = hashlib.sha256(SHIPPED["animals"].read_bytes()).hexdigest()
    assert weights_fingerprint(str(SHIPPED["animals"])) != alone  # results depend on both files: so does the fingerprint
    assert weights_fingerprint(str(SHIPPED["human"])) == hashlib.sha256(SHIPPED["human"].read_bytes()).hexdigest()


def test_the_second_file_named_by_its_path_runs_alone():
    from ds_registration.matching.registration import _names_second_file

    assert _names_second_file(str(SECOND_FEATURE_SETS["animals"]))  # asked for that file: not registered twice
    assert not any(_names_second_file(w) for w in ("auto", "animals", str(SHIPPED["animals"]), None))


def test_second_feature_set_must_be_a_switch():
    with pytest.raises(ConfigError, match="matching.second_feature_set must be true or false"):
        load_config({"matching": {"second_feature_set": "yes"}})


@pytest.mark.data
@pytest.mark.slow
def test_the_less_stretched_of_the_two_animal_maps_is_kept(shared_data):
    """SMAL_r 00211799_ferrari -> muybridge_030_02: the first file's map is wrong (14.1 x100, and its verdict passed:
    measured session 29, one and two threads); the second file's map is right (4.9) and stretches fewer edges (0.033
    against 0.051), so the default call keeps it."""
    import ds_registration as dsr
    from ds_registration.evaluation import metrics
    from ds_registration.evaluation.datasets import FolderCollection

    root = shared_data / "SMAL_r_train" / "off_gz"
    if not root.is_dir():
        pytest.skip("SMAL_r_train not found under the benchmark data folder")
    smal = FolderCollection(root)
    a, b = smal.index("00211799_ferrari"), smal.index("muybridge_030_02")
    (va, fa), (vb, fb) = smal.shape(a), smal.shape(b)
    results = {}
    for both in (True, False):
        # The repairs judged by the features, as when this was measured: with the low-passed SHOT (the default since
        # session 32) the second file's map ends at 4.9 at one thread but at 14.0 at two, where the race order of two
        # near-tied repairs flips — flagged (checked below).
        config = dsr.load_config(None).replace(matching={"second_feature_set": both, "reanchor_judge": "features"})
        result = dsr.registration_deep_shells((va, fa), (vb, fb), config=config)
        error = 100 * metrics.geodesic_error(vb, fb, np.asarray(result.source_to_target)[smal.gt(a)], smal.gt(b)).mean()
        results[both] = (error, result)
    (error, result), (alone, first) = results[True], results[False]
    figures = result.quality.figures
    assert figures["weights"] == "animals" and figures["feature_set"] == "animals_aligned.pt"
    assert [entry["file"] for entry in figures["feature_sets"]] == ["animals.pt", "animals_aligned.pt"]
    fractions = [entry["stretched_edge_fraction"] for entry in figures["feature_sets"]]
    assert fractions[1] < fractions[0] and fractions[0] == pytest.approx(first.quality.figures["stretched_edge_fraction"])
    assert error < 6.0 and alone > 10.0, (error, alone)
    assert "feature_set" not in first.quality.figures and result.timings["feature_sets"] > 0
    # One map right, the other with a pair of legs elsewhere: the two files disagree on a good share of the body.
    assert 0.3 < figures["feature_sets_agreement"] < 0.9, figures["feature_sets_agreement"]
    default = dsr.registration_deep_shells((va, fa), (vb, fb))
    error = 100 * metrics.geodesic_error(vb, fb, np.asarray(default.source_to_target)[smal.gt(a)], smal.gt(b)).mean()
    assert error < 6.0 or not default.quality.ok, (error, default.quality.reasons)  # right, or flagged
