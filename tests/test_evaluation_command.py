"""``ds-registration evaluate``: the dataset protocol, the per-pair outputs (errors, MIPS) and one real pair."""

import json

import numpy as np
import pytest

from ds_registration.evaluation import datasets as dsets
from ds_registration.evaluation.benchmark import default_out, mips_summary
from ds_registration.cli import main
from ds_registration.evaluation.datasets import EVALUATION_DATASETS, evaluation_dataset, faust_r_available
from test_datasets import _fake_faust


def test_evaluation_datasets_pair_lists_without_data(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing: no such folder"):
        evaluation_dataset("folder", tmp_path / "missing").test_pairs()  # a folder's pairs are its files'
    for name in (n for n in EVALUATION_DATASETS if n != "folder"):
        ds = evaluation_dataset(name, tmp_path / "missing")  # lazy: no data read yet
        assert ds.name == name and ds.anisotropic == ("_anisotropic" in name) and ds.rotated == name.endswith("_rotated")
        assert ds.graded == ("_graded" in name) and ds.decimated == ("_decimated" in name) and ds.mirrored == ("_mirrored" in name)
        pairs = ds.test_pairs()
        assert len(pairs) == 24 == len(set(pairs)) and pairs == ds.test_pairs(24)
        assert all(a in ds.test_ids and b in ds.test_ids and a != b for a, b in pairs)
        everything = ds.test_pairs("all")
        assert len(everything) == 380 == len(set(everything)) and set(pairs) <= set(everything)
        more = ds.test_pairs(30)
        assert more[:24] == pairs and len(set(more)) == 30 and ds.test_pairs(3) == pairs[:3]
        with pytest.raises(FileNotFoundError):
            ds.shape(ds.test_ids[0])
    assert evaluation_dataset("faust_r").test_pairs() == dsets.faust_r_test_pairs()
    assert evaluation_dataset("faust_r").pair_kind(80, 84) == "intra" and evaluation_dataset("faust_r").has_gt_sym
    scape = evaluation_dataset("scape").test_pairs()
    assert scape == dsets.scape_test_pairs() and evaluation_dataset("scape").pair_kind(52, 59) is None
    assert scape[:2] == [(52, 59), (53, 60)] and scape[-1] == (55, 65)
    # Every test shape once as source and once as target in the first 20; no pair and its reverse.
    assert sorted(a for a, _ in scape[:20]) == sorted(b for _, b in scape[:20]) == list(dsets.SCAPE_TEST_IDS)
    assert not {(b, a) for a, b in scape} & set(scape)
    with pytest.raises(ValueError):
        evaluation_dataset("faust")
    with pytest.raises(ValueError):
        evaluation_dataset("scape").test_pairs("some")
    assert default_out("scape") == "results/eval/scape"
    assert default_out("faust_r", "runs/x/checkpoint.pt") == "results/eval/faust_r-checkpoint"


def test_mips_summary():
    s = mips_summary(np.array([1.0, 1.2, np.inf, np.nan, 3.0]))
    assert s["triangles"] == 5 and s["median_finite"] == pytest.approx(1.2)
    assert s["fraction_finite"] == pytest.approx(0.6)
    assert s["fraction_le"]["1.5"] == pytest.approx(0.4) and s["fraction_le"]["4"] == pytest.approx(0.6)
    assert mips_summary(np.array([np.inf]))["median_finite"] is None


def _read_outputs(out, key):
    res = json.loads((out / "results.json").read_text())
    rec = json.loads((out / "pairs" / f"{key}.json").read_text())
    assert rec == res["pairs"][key]
    for name in ("cumulative.png", "mips.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    mips = np.load(out / "mips" / f"{key}.npy")
    errors = np.load(out / "errors" / f"{key}.npy")
    return res, rec, mips, errors


def test_evaluate_command_harness_on_fake_data(tmp_path, capsys):
    """The whole command with the stand-in xyz-NN map on a fake FAUST_r: anisotropic source, outputs, resume."""
    _fake_faust(tmp_path / "data")
    out = tmp_path / "out"
    argv = ["-q", "evaluate", "--dataset", "faust_r_anisotropic", "--pairs", "1", "--method", "xyz_nn",
            "--weights", "none", "--adapt-steps", "3", "--data-root", str(tmp_path / "data"), "--out", str(out),
            "--allow-code-change"]  # others may edit the package while this runs
    assert main(argv) == 0
    res, rec, mips, errors = _read_outputs(out, "080-084")
    assert res["dataset"] == rec["dataset"] == "faust_r_anisotropic" and res["config"]["adaptation"]["steps"] == 3
    assert rec["kind"] == "intra" and rec["source_vertices"] > rec["target_vertices"]
    assert rec["mean_error_x100"] == pytest.approx(rec["nn_xyz_mean_error_x100"])
    src_v, src_f = evaluation_dataset("faust_r_anisotropic", tmp_path / "data").source_shape(80)
    assert mips.shape == (len(src_f),) and errors.shape == (5000,) and len(src_v) == rec["source_vertices"]
    assert rec["mips"]["triangles"] == len(src_f) and 0 <= rec["mips"]["fraction_finite"] <= 1
    assert {"mips_median", "mips_fraction_finite", "median_seconds", "mean_error_x100"} <= set(res["summary"])
    assert "080→084" in (out / "results.md").read_text()
    assert "faust_r_anisotropic: 1 pairs" in capsys.readouterr().out
    finished = rec["finished"]
    assert main(argv) == 0  # resumed: nothing rerun
    assert json.loads((out / "pairs" / "080-084.json").read_text())["finished"] == finished
    assert main(["-q", "evaluate", "--dataset", "scape", "--data-root", str(tmp_path / "none")]) == 2


CHEAP = """\
preprocess: {num_eigenpairs: 70}
features: {num_eigenpairs: 60}
matching: {selection_points: 500, rigid_alignment: none}  # the command, not the global search, is under test
refinement: {k_max: 60, levels: 8}
"""


def test_evaluate_one_real_anisotropic_pair(shared_data, tmp_path):
    """One FAUST_r pair, refined source, cheap config (~40 s): a sane map, far better than nearest neighbours."""
    if not faust_r_available(shared_data):
        pytest.skip("FAUST_r not found under the benchmark data folder")
    (tmp_path / "cheap.yaml").write_text(CHEAP)
    out = tmp_path / "out"
    assert main(["-q", "evaluate", "--dataset", "faust_r_anisotropic", "--pairs", "1", "--config",
                 str(tmp_path / "cheap.yaml"), "--data-root", str(shared_data), "--out", str(out),
                 "--allow-code-change"]) == 0
    res, rec, mips, errors = _read_outputs(out, "080-084")
    assert rec["source_vertices"] > 2 * rec["target_vertices"]  # the refined source
    assert rec["mean_error_x100"] < 5.0 and rec["mean_error_x100"] < 0.5 * rec["nn_xyz_mean_error_x100"]
    assert rec["sym_gt_mean_error_x100"] > rec["mean_error_x100"]  # not a left-right flip
    # The verdict's figures are recorded with it: this right map keeps orientation and is not torn.
    figures = rec["verdict"]["figures"]
    assert figures["chirality"] > 0.75 and figures["stretched_edge_fraction"] < 0.1
    assert errors.shape == (5000,) and np.all(np.isfinite(errors))
    finite = mips[np.isfinite(mips)]
    assert not np.isnan(mips).any() and finite.size > 0.1 * mips.size and np.all(finite >= 1.0)
    assert 1.0 <= rec["mips"]["median_finite"] < 2.0
    assert rec["mips"]["fraction_finite"] > rec["nn_xyz_mips"]["fraction_finite"]
    assert res["summary"]["mips_median"] == pytest.approx(rec["mips"]["median_finite"], rel=1e-6)
    assert res["summary"]["mean_error_x100_by_kind"] == {"intra": pytest.approx(rec["mean_error_x100"])}
