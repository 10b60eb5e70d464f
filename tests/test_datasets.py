"""Tests for ds_registration.evaluation.datasets: the fixed pair list always; FAUST_r reading when the data is there."""

import json
from pathlib import Path

import numpy as np
import pytest

from ds_registration.evaluation import datasets as dsets
from ds_registration.evaluation.datasets import FaustR, faust_r_available

needs_faust = pytest.mark.skipif(not faust_r_available(), reason="FAUST_r not found (set $DS_REGISTRATION_DATA)")


def test_pair_list_is_fixed_and_valid():
    pairs = dsets.faust_r_test_pairs()
    assert len(pairs) == 24
    assert pairs == FaustR.test_pairs()
    assert pairs[:4] == [(80, 84), (90, 94), (80, 99), (90, 89)]
    assert pairs[-4:] == [(85, 89), (95, 99), (85, 94), (95, 84)]
    assert len(set(pairs)) == 24
    test = set(dsets.FAUST_R_TEST_IDS)
    assert all(a in test and b in test and a != b for a, b in pairs)
    assert {i for p in pairs for i in p} == test
    kinds = [dsets.faust_r_pair_kind(a, b) for a, b in pairs]
    assert kinds.count("intra") == kinds.count("inter") == 12
    assert dsets.faust_r_test_pairs(limit=5) == pairs[:5]
    with pytest.raises(ValueError):
        dsets.faust_r_test_pairs(limit=-1)


def test_all_test_pairs():
    pairs = dsets.faust_r_all_test_pairs()
    assert len(pairs) == 380 == len(set(pairs))
    assert set(dsets.faust_r_test_pairs()) <= set(pairs)
    assert set(dsets.FAUST_R_TRAIN_IDS).isdisjoint({i for p in pairs for i in p})


def test_data_root_explicit_missing_names_places(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match="DS_REGISTRATION_DATA") as info:
        dsets.data_root(missing)
    assert str(missing) in str(info.value)
    assert dsets.data_root(tmp_path) == tmp_path.resolve()
    assert not faust_r_available(tmp_path)
    with pytest.raises(FileNotFoundError):
        FaustR(tmp_path)


def test_data_root_env(monkeypatch, tmp_path):
    monkeypatch.setenv("DS_REGISTRATION_DATA", str(tmp_path))
    assert dsets.data_root() == tmp_path.resolve()


def test_faust_r_layout_on_fake_data(tmp_path):
    """The reader on a tiny fake FAUST_r layout (two tetrahedra), so it is tested without the data."""
    off, corres = tmp_path / "FAUST_r" / "off", tmp_path / "FAUST_r" / "corres"
    off.mkdir(parents=True)
    corres.mkdir()
    tet = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
    for i in (80, 81):
        (off / f"tr_reg_{i:03d}.off").write_text(tet)
        (corres / f"tr_reg_{i:03d}.vts").write_text("".join(f"{1 + k % 4}\n" for k in range(5000)))
    ds = FaustR(tmp_path)
    v, f = ds.shape(80)
    assert v.shape == (4, 3) and f.shape == (4, 3)
    gt = ds.gt(81)
    assert gt.dtype == np.int64 and gt.shape == (5000,) and gt.min() == 0 and gt.max() == 3
    assert not faust_r_available(tmp_path)  # the other 18 test shapes are missing
    (corres / "tr_reg_081.vts").write_text("0\n" * 5000)
    ds2 = FaustR(tmp_path / "FAUST_r")
    with pytest.raises(ValueError, match="1-based"):
        ds2.gt(81)


@needs_faust
def test_gt_indices_in_range():
    ds = FaustR()
    for i in ds.test_ids:
        v, f = ds.shape(i)
        gt = ds.gt(i)
        assert gt.shape == (5000,) and gt.dtype == np.int64
        assert 0 <= gt.min() and gt.max() < v.shape[0]
        assert f.max() < v.shape[0]


@needs_faust
def test_gt_map_same_subject_is_close_after_centring():
    ds = FaustR()
    (va, _), (vb, _) = ds.shape(80), ds.shape(81)
    pa, pb = va[ds.gt(80)], vb[ds.gt(81)]
    pa, pb = pa - pa.mean(0), pb - pb.mean(0)
    matched = np.linalg.norm(pa - pb, axis=1).mean()
    rng = np.random.default_rng(0)
    random = np.linalg.norm(pa - pb[rng.permutation(len(pb))], axis=1).mean()
    assert matched < 0.3 * random


def _fake_faust(root: Path, ids=(80, 84)) -> None:
    import trimesh

    off, corres = root / "FAUST_r" / "off", root / "FAUST_r" / "corres"
    off.mkdir(parents=True)
    corres.mkdir()
    rng = np.random.default_rng(0)
    for i in ids:
        m = trimesh.creation.icosphere(subdivisions=2)
        v = m.vertices * (1.0 + 0.05 * rng.normal(size=(1, 3))) + rng.normal(size=3)
        lines = [f"OFF\n{len(v)} {len(m.faces)} 0\n"] + [f"{x:.9f} {y:.9f} {z:.9f}\n" for x, y, z in v]
        lines += [f"3 {a} {b} {c}\n" for a, b, c in m.faces]
        (off / f"tr_reg_{i:03d}.off").write_text("".join(lines))
        (corres / f"tr_reg_{i:03d}.vts").write_text("".join(f"{1 + k % len(v)}\n" for k in range(5000)))


def test_bench_harness_with_stand_in_map(tmp_path):
    """The benchmark loop end to end (worker subprocess, errors, resume, outputs) with the xyz-NN map."""
    from ds_registration.evaluation import benchmark as bench

    _fake_faust(tmp_path / "data")
    out = tmp_path / "out"
    argv = ["--data-root", str(tmp_path / "data"), "--pairs", "1", "--method", "xyz_nn", "--out", str(out),
            "--allow-code-change"]  # others may edit the package while this runs
    assert bench.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    rec = res["pairs"]["080-084"]
    assert rec["kind"] == "intra" and rec["peak_mb"] > 0 and rec["baseline_mb"] <= rec["peak_mb"]
    assert rec["mean_error_x100"] == pytest.approx(rec["nn_xyz_mean_error_x100"])
    assert res["summary"]["pairs_done"] == 1 and res["machine"]["numpy"] == np.__version__
    assert (out / "results.md").read_text().count("080→084") == 1
    assert (out / "cumulative.png").read_bytes()[:4] == b"\x89PNG"
    finished = rec["finished"]
    assert bench.main(argv) == 0  # resumed: nothing rerun
    assert json.loads((out / "results.json").read_text())["pairs"]["080-084"]["finished"] == finished


def test_scape_remeshed_carries_ground_truth(shared_data, tmp_path):
    from ds_registration.evaluation.datasets import ScapeRemeshed

    ds = ScapeRemeshed(shared_data, cache_dir=tmp_path / "scape")
    v, f = ds.shape(52)
    assert abs(len(v) - 5000) <= 500
    gt = ds.gt(52)
    original = ds.original(52)[0]
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    # Each template point lands on a remeshed vertex within about an edge of where it really is.
    assert np.linalg.norm(v[gt] - original[ds.template_ids], axis=1).mean() < edge
    # Cached: a second instance reads the same remesh back.
    again = ScapeRemeshed(shared_data, cache_dir=tmp_path / "scape")
    np.testing.assert_array_equal(again.shape(52)[0], v)
    with pytest.raises(IndexError):
        ds.original(51)


def test_graded_variant_retriangulates_every_shape_and_carries_the_ground_truth(tmp_path):
    """``*_graded``: each shape re-sampled on its own with a density graded along a seeded direction; ``gt`` follows."""
    from ds_registration.evaluation.datasets import FaustR, evaluation_dataset
    from ds_registration.evaluation.synthetic import graded_remesh
    from ds_registration.geometry.shape import Shape

    _fake_faust(tmp_path / "data")
    plain, graded = FaustR(tmp_path / "data"), evaluation_dataset("faust_r_graded_rotated", tmp_path / "data")
    v, f = (np.asarray(a) for a in plain.shape(80))
    gv, gf = graded.shape(80)
    assert graded.name == "faust_r_graded_rotated" and 5000 <= len(gv) <= 7000 and not np.array_equal(gv, v)
    assert len(graded.shape(84)[0]) != len(gv)  # every shape on its own
    # the carried ground truth lands where the original did (within a few edges of the new mesh)
    assert np.linalg.norm(gv[graded.gt(80)] - v[plain.gt(80)], axis=1).max() < 0.05 * np.sqrt(Shape(v, f).area)
    sv, _ = graded.source_shape(80)  # the graded shape, turned
    assert np.allclose(np.linalg.norm(sv - sv.mean(0), axis=1), np.linalg.norm(gv - gv.mean(0), axis=1))
    again, _ = graded_remesh(v, f, seed=8080)
    assert np.array_equal(again, gv)  # seeded by the shape id
    # density graded along the seeded direction (the stretch changes the area only where the surface runs along it,
    # so on a sphere's end caps the contrast is mild: 1.37 measured)
    d = np.random.default_rng(8080).normal(size=3)
    t = (gv - v.mean(0)) @ (d / np.linalg.norm(d))
    areas = Shape(gv, gf).vertex_areas
    low, high = np.quantile(t, [0.15, 0.85])
    assert areas[t < low].mean() > 1.25 * areas[t > high].mean()
    with pytest.raises(ValueError, match="at most one of anisotropic"):
        type(graded)(tmp_path / "data", anisotropic=True, graded=True)


def test_decimated_variant_retriangulates_every_shape_by_edge_collapse_and_carries_the_ground_truth(tmp_path):
    """``*_decimated``: each shape Loop-subdivided then decimated by quadric edge collapse to 5000 vertices — no input
    vertex kept, a closed manifold of the same surface, density following curvature; ``gt`` follows."""
    import trimesh

    from ds_registration.evaluation.datasets import FaustR, evaluation_dataset
    from ds_registration.geometry.shape import Shape

    _fake_faust(tmp_path / "data")
    plain, dec = FaustR(tmp_path / "data"), evaluation_dataset("faust_r_decimated_rotated", tmp_path / "data")
    v, f = (np.asarray(a) for a in plain.shape(80))
    dv, df = dec.shape(80)
    assert dec.name == "faust_r_decimated_rotated" and dec.decimated and not dec.graded
    assert len(dv) == min(5000, 4 * len(v) - 6) and trimesh.Trimesh(dv, df, process=False).is_watertight  # the test sphere: 642
    assert not np.isin(dv.view([("", dv.dtype)] * 3), v.view([("", v.dtype)] * 3)).any()  # a new set of vertices
    assert np.linalg.norm(dv[dec.gt(80)] - v[plain.gt(80)], axis=1).max() < 0.05 * np.sqrt(Shape(v, f).area)
    assert abs(Shape(dv, df).area / Shape(v, f).area - 1) < 0.05  # the same surface (Loop shrinks a coarse sphere a little)
    assert np.array_equal(dec.shape(80)[0], evaluation_dataset("faust_r_decimated", tmp_path / "data").shape(80)[0])


def test_mirrored_targets_are_scored_against_the_orientation_preserving_truth(shared_data):
    """``faust_r_mirrored``: every target reflected (faces rewound), sources as they are; the right map onto a mirror
    image keeps orientation, so the target's ground truth is the symmetric one (``.sym.vts``) and the map to the plain
    labels turns every triangle inside out."""
    from ds_registration.evaluation.datasets import evaluation_dataset
    from ds_registration.geometry.shape import Shape, vertex_normals
    from ds_registration.matching.quality import map_chirality

    plain, mirrored = (evaluation_dataset(name, shared_data) for name in ("faust_r", "faust_r_mirrored"))
    vs, fs = (np.asarray(a) for a in mirrored.source_shape(80))
    vt, ft = (np.asarray(a) for a in mirrored.shape(84))
    assert mirrored.name == "faust_r_mirrored" and np.array_equal(vs, plain.shape(80)[0])
    assert np.allclose(vt * [-1, 1, 1], plain.shape(84)[0])
    assert np.linalg.det(vt[ft]).sum() > 0  # signed volume: the normals still point out
    source, ns, nt, mass = plain.gt(80), vertex_normals(vs, fs), vertex_normals(vt, ft), Shape(vs, fs).vertex_areas
    for truth, sign in ((mirrored.target_gt(84), 1), (mirrored.target_gt_sym(84), -1)):
        partner = np.full(len(vs), -1)
        partner[source] = truth
        keep = partner >= 0
        chirality = map_chirality(vs[keep], ns[keep], vt[partner[keep]], nt[partner[keep]], mass[keep])
        assert sign * chirality > 0.7, (sign, chirality)
    assert np.array_equal(mirrored.target_gt(84), plain.gt_sym(84)) and np.array_equal(mirrored.target_gt_sym(84), plain.gt(84))
    with pytest.raises(ValueError, match="does not have"):
        evaluation_dataset("scape_rotated").__class__(shared_data, mirrored=True)
