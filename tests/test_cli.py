"""The command line and the scan-to-template pipeline: end to end, and every bad input."""

import json
import os

import numpy as np
import pytest

from ds_registration.evaluation import synthetic
from ds_registration.cli import main
from ds_registration.geometry.io import write_mesh


@pytest.fixture(scope="module")
def scan_case(tmp_path_factory):
    """The demo's generated human scan (20k points), written as files."""
    from ds_registration.demo import generate_demo_scan

    root = tmp_path_factory.mktemp("case")
    demo = generate_demo_scan(seed=1, target_points=20_000)
    np.save(root / "scan.npy", np.hstack([demo.points, demo.normals]))
    write_mesh(root / "template.ply", demo.template_vertices, demo.template_faces)
    return root, demo


def test_register_end_to_end(scan_case, tmp_path, capsys):
    root, demo = scan_case
    out = tmp_path / "out"
    assert main(["-q", "register", str(root / "scan.npy"), str(root / "template.ply"), "-o", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"deformed_template.ply", "scan_mesh.ply", "correspondences.npz", "residuals.npy", "result.json", "registration.png"} <= names
    summary = json.loads((out / "result.json").read_text())
    assert {"scan_meshing", "rigid_alignment", "deep_shells"} <= set(summary["timings"])
    corr = np.load(out / "correspondences.npz")
    assert corr["template_to_scan_point"].shape == (len(demo.template_vertices),)
    # Against the generator's ground truth: most template vertices land within 3 cm of where they are.
    from ds_registration.geometry.io import read_mesh

    deformed, _ = read_mesh(out / "deformed_template.ply")
    error = np.linalg.norm(deformed - demo.truth, axis=1)
    assert np.mean(error < 0.03) > 0.8
    assert "stage" not in capsys.readouterr().err


def _fails(argv, capsys, message):
    code = main(["-q", *argv])
    err = capsys.readouterr().err
    assert code != 0 and message in err, err


def test_bad_scans_fail_clearly_without_output(scan_case, tmp_path, capsys):
    root, demo = scan_case
    template = str(root / "template.ply")
    out = tmp_path / "out"
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    _fails([ "register", str(tmp_path / "empty.npy"), template, "-o", str(out)], capsys, "error")
    np.save(tmp_path / "tiny.npy", np.random.default_rng(0).normal(size=(10, 3)))
    _fails(["register", str(tmp_path / "tiny.npy"), template, "-o", str(out)], capsys, "points")
    nan = demo.points[:5000].copy()
    nan[3] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    _fails(["register", str(tmp_path / "nan.npy"), template, "-o", str(out)], capsys, "finite")
    (tmp_path / "scan.txt").write_text("not a scan")
    _fails(["register", str(tmp_path / "scan.txt"), template, "-o", str(out)], capsys, "unsupported")
    _fails(["register", str(root / "scan.npy"), str(tmp_path / "missing.ply"), "-o", str(out)], capsys, "no such file")
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_scan_that_does_not_overlap_the_template(scan_case, tmp_path, capsys):
    root, _ = scan_case
    v, f = synthetic.blob(5, seed=3)  # a 10k-vertex potato, not a human
    pts = v[np.random.default_rng(0).choice(len(v), 8000)]
    np.save(tmp_path / "potato.npy", pts * 0.05)  # and at the wrong scale
    code = main(["-q", "register", str(tmp_path / "potato.npy"), str(root / "template.ply"), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code != 0 and "overlap" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_output_folder(scan_case, tmp_path, capsys):
    root, _ = scan_case
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    _fails(["register", str(root / "scan.npy"), str(root / "template.ply"), "-o", str(locked / "out")], capsys, "cannot write")


def test_output_folder_is_all_or_nothing(tmp_path):
    from ds_registration.scan.outputs import OutputFolder

    target = tmp_path / "result"
    with pytest.raises(RuntimeError):
        with OutputFolder(target) as out:
            (out / "half.txt").write_text("x")
            raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("x")
    with pytest.raises(PermissionError, match="cannot write"):
        with OutputFolder(tmp_path / "file" / "out"):
            pass
    target.mkdir()
    (target / "old").write_text("x")
    with pytest.raises(FileExistsError):
        with OutputFolder(target):
            pass


def test_preprocess_command(tmp_path, capsys):
    v, f = synthetic.blob(4)
    write_mesh(tmp_path / "m.off", v, f)
    assert main(["-q", "preprocess", str(tmp_path / "m.off"), "--cache-dir", str(tmp_path / "c")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["vertices"] == len(v) and summary["eigenpairs"] == 510
