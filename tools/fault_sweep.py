#!/usr/bin/env python3
"""Fault sweep: bad and extreme inputs through the API, the command line and the pipeline nodes.

    python tools/fault_sweep.py                       # every case; prints a markdown table
    python tools/fault_sweep.py --quick               # without the heavy cases (1M vertices, 5M points)
    python tools/fault_sweep.py -k cache -k weights   # the cases whose id contains one of the words
    python tools/fault_sweep.py --write docs/robustness.md   # also put the table into that file

Every case runs in a process of its own, forked from a server that has imported the libraries, so a
crash (a segfault too), a hang (a case past its time limit) and the memory a case takes are measured
rather than taking the sweep down. ``tests/test_fault_sweep.py`` runs the same cases.

Outcomes
--------
clear error    the case was refused: a library error (or, from the CLI, exit code 2 and one error line)
               whose message matches the case's pattern, i.e. names the problem
result         the case finished and its own checks of the result passed (downsampled, cleaned or
               recomputed inputs say so in a log line, quoted in the table)
silent wrong   the case finished although it should have been refused, or a check of its result failed
unclear error  refused, but the message does not name the problem
crash          any other exception, or the process died
hang           still running at the case's time limit
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import io
import logging
import multiprocessing
import os
import re
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GOOD = ("clear error", "result")

# A configuration for the generated shapes here (a few thousand vertices), as in tests/conftest.py.
SMALL = {
    "preprocess": {"num_eigenpairs": 130},
    "features": {"num_eigenpairs": 100},
    "refinement": {"k_max": 120, "levels": 20},
    "remesh": {"target_vertices": 2500},
}


@dataclasses.dataclass(frozen=True)
class Case:
    id: str
    input: str  # what goes in, in words
    entry: str  # the entry point it goes through
    expect: str  # "error" or "result"
    pattern: str  # regex the error message (or the result's note and log lines) must match
    run: Callable[[Path], str]
    slow: bool = False
    timeout: float = 120.0
    in_tests: bool = True  # False: the test suite covers it elsewhere


CASES: list[Case] = []
SELF_CHECKS: list[Case] = []  # cases that misbehave on purpose: the tests check that the sweep sees it


def case(id: str, input: str, entry: str, expect: str, pattern: str, *, slow: bool = False, timeout: float = 120.0,
         in_tests: bool = True, registry: list[Case] = CASES):
    """Register a case: ``run(workdir)`` raises (refused) or returns a note about its checked result."""
    assert expect in ("error", "result")

    def register(run: Callable[[Path], str]) -> Callable[[Path], str]:
        registry.append(Case(id, input, entry, expect, pattern, run, slow, timeout, in_tests))
        return run

    return register


class CliFailure(Exception):
    """The command line exited non-zero; ``lines`` are its stderr lines."""

    def __init__(self, code: int, lines: list[str]):
        super().__init__("\n".join(lines))
        self.code, self.lines = code, lines


# ----------------------------------------------------------------------------------------------
# Shapes and files the cases are made of
# ----------------------------------------------------------------------------------------------
def blob(subdivisions: int = 4):
    from ds_registration.evaluation.synthetic import blob as make

    return make(subdivisions, seed=0)  # closed, asymmetric; 2,562 vertices (642 at subdivisions 3)


def prepare(mesh, workdir: Path | None = None, **overrides):
    import ds_registration as dsr

    config = {**SMALL, "preprocess": {**SMALL["preprocess"], **overrides}}
    return dsr.preprocess(mesh, config, cache=workdir / "cache" if workdir else False)


def same_spectrum(p, q, rtol: float = 1e-6) -> str:
    assert p.n_vertices == q.n_vertices, (p.n_vertices, q.n_vertices)
    assert np.allclose(p.evals, q.evals, rtol=rtol, atol=1e-8), np.abs(p.evals - q.evals).max()
    return f"cleaned to the clean mesh ({q.n_vertices} vertices, same eigenvalues)"


def scan_points(n: int = 20_000, seed: int = 0, scale: float = 1.0):
    """Points and normals on the bent blob's surface, area-uniform."""
    from ds_registration.evaluation.synthetic import bend

    v, f = blob()
    v = bend(v, angle=0.5)
    rng = np.random.default_rng(seed)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    face = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    points = (1 - r1)[:, None] * a[face] + (r1 * (1 - r2))[:, None] * b[face] + (r1 * r2)[:, None] * c[face]
    return points * scale, cross[face] / area[face, None]


def write_cloud(path: Path, points, normals=None, ascii: bool = False) -> Path:
    import open3d as o3d

    from ds_registration.scan.meshing import open3d_cloud

    o3d.io.write_point_cloud(str(path), open3d_cloud(points, normals), write_ascii=ascii)
    return path


def truncate(path: Path, size: int, name: str | None = None) -> Path:
    data = path.read_bytes()[:size]
    out = path.with_name(name or f"cut_{path.name}")
    out.write_bytes(data)
    return out


def template_file(workdir: Path, scale: float = 1.0, subdivisions: int = 4) -> Path:
    from ds_registration.geometry.io import write_mesh

    v, f = blob(subdivisions)
    path = workdir / f"template_{scale:g}_{subdivisions}.ply"
    write_mesh(path, v * scale, f)
    return path


def small_config(workdir: Path, target_vertices: int = 2500) -> Path:
    import yaml

    path = workdir / "small.yaml"
    config = {**SMALL, "remesh": {"target_vertices": target_vertices}, "cache": {"directory": str(workdir / "cache")},
              "matching": {"rigid_alignment": "none"}}  # the scan pipeline's rigid step has aligned the poses
    path.write_text(yaml.safe_dump(config))
    return path


def cli(*argv: str) -> str:
    """``ds-registration -q ARGV`` in this process; raises CliFailure on a non-zero exit."""
    from ds_registration.cli import main

    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(["-q", *argv])
    lines = [line for line in err.getvalue().splitlines() if line.strip()]
    if code != 0:
        raise CliFailure(code, lines)
    said = [line.removeprefix("[ds-registration] ") for line in out.getvalue().splitlines() if line.strip()]
    return "; ".join(said[-1:] + lines[-1:]) or "exit 0"


def register_scan_files(workdir: Path, scan: Path, template: Path | None = None, *extra: str,
                        target_vertices: int = 2500) -> str:
    """``register SCAN TEMPLATE -o workdir/out`` with the small configuration; a failed run must leave no
    output folder (or, when one was there before, leave it alone)."""
    out = workdir / "out"
    existed = out.exists()
    try:
        note = cli("register", str(scan), str(template or template_file(workdir)), "-o", str(out),
                   "--config", str(small_config(workdir, target_vertices)), *extra)
    except CliFailure:
        if not existed:
            no_partial_output(workdir)
        raise
    assert out.is_dir() and (out / "result.json").is_file(), "register exited 0 without its outputs"
    return note


def no_partial_output(workdir: Path, name: str = "out") -> None:
    left = [p.name for p in workdir.iterdir() if p.name == name or p.name.startswith(f".{name}.")]
    assert not left, f"partial output left behind: {left}"


def graph(workdir: Path, source: dict) -> str:
    """A graph of one source node (frames published to no one), run to the end."""
    from ros_free_nodes.graph import Pipeline, graph_from_dict

    spec = graph_from_dict({"output": str(workdir / "run"), "nodes": [{"name": "frames", "output": "clouds", **source}]})
    report = Pipeline(spec).run(progress=False)
    return f"{report.processed['frames']} frames read"


def walk_bag(workdir: Path, fmt: str) -> Path:
    from ros_free_nodes.bags import write_bag_clouds

    clouds = [(i * 100_000_000, scan_points(3000, seed=i)[0], None) for i in range(4)]
    name = "walk.bag" if fmt == "ros1" else "walk_bag"
    return write_bag_clouds(workdir / name, clouds, format=fmt)


# ----------------------------------------------------------------------------------------------
# Meshes through preprocess and registration_deep_shells
# ----------------------------------------------------------------------------------------------
@case("mesh-empty", "mesh with no vertices and no faces", "preprocess", "error", "no vertices")
def _(workdir):
    prepare((np.zeros((0, 3)), np.zeros((0, 3), int)))


@case("mesh-index-out-of-range", "faces that index past the last vertex", "preprocess", "error", "out of range")
def _(workdir):
    v, f = blob()
    prepare((v, np.vstack([f, [[0, 1, len(v) + 5]]])))


@case("mesh-nan", "one vertex with NaN coordinates", "preprocess", "error", "non-finite.*vertex 17")
def _(workdir):
    v, f = blob()
    v = v.copy()
    v[17, 1] = np.nan
    prepare((v, f))


@case("mesh-inf", "a source vertex at infinity", "registration_deep_shells", "error", "non-finite")
def _(workdir):
    import ds_registration as dsr

    v, f = blob()
    bad = v.copy()
    bad[3] = np.inf
    dsr.registration_deep_shells((bad, f), (v, f), config=SMALL)


@case("mesh-duplicate-vertices", "triangle soup: every face with its own three vertices (STL style)", "preprocess",
      "result", "same eigenvalues")
def _(workdir):
    v, f = blob()
    p = prepare((v[f.reshape(-1)], np.arange(3 * len(f)).reshape(-1, 3)))
    assert p.report.duplicate_vertices_merged == 3 * len(f) - len(v)
    return same_spectrum(p, prepare((v, f)))


@case("registration-soup", "triangle-soup source against a bent copy", "registration_deep_shells", "result",
      "every soup vertex")
def _(workdir):
    import ds_registration as dsr
    from ds_registration.evaluation.synthetic import bend

    v, f = blob(3)
    target = bend(v, angle=0.5)
    aligned = {**SMALL, "matching": {"rigid_alignment": "none"}}  # the poses agree: no global search needed
    result = dsr.registration_deep_shells((v[f.reshape(-1)], np.arange(3 * len(f)).reshape(-1, 3)), (target, f), config=aligned)
    assert result.source_to_target.shape == (3 * len(f),)
    error = np.linalg.norm(target[result.source_to_target] - target[f.reshape(-1)], axis=1)
    scale = np.sqrt(dsr.Shape(target, f).area)
    assert error.mean() < 0.06 * scale, error.mean() / scale
    return f"every soup vertex matched; mean error {error.mean() / scale:.3f} of sqrt(area)"


@case("mesh-unreferenced-vertices", "500 vertices no face uses", "preprocess", "result", "same eigenvalues")
def _(workdir):
    v, f = blob()
    extra = np.random.default_rng(0).normal(size=(500, 3))
    p = prepare((np.vstack([v, extra]), f))
    assert p.report.unreferenced_vertices_removed == 500
    return same_spectrum(p, prepare((v, f)))


@case("mesh-zero-area-faces", "200 zero-area faces (collinear corners, repeated corners)", "preprocess", "result",
      "same eigenvalues")
def _(workdir):
    v, f = blob()
    rng = np.random.default_rng(1)
    i, j = rng.integers(0, len(v), (2, 100))
    middle = 0.5 * (v[i] + v[j])
    n = len(v)
    collinear = np.c_[i, j, n + np.arange(100)]
    repeated = np.c_[i, i, j]
    p = prepare((np.vstack([v, middle]), np.vstack([f, collinear, repeated])))
    assert p.report.degenerate_faces_removed == 200
    return same_spectrum(p, prepare((v, f)))


@case("mesh-repeated-faces", "every face twice, the copy wound the other way", "preprocess", "result", "same eigenvalues")
def _(workdir):
    v, f = blob()
    p = prepare((v, np.vstack([f, f[:, ::-1]])))
    assert p.report.duplicate_faces_removed == len(f)
    return same_spectrum(p, prepare((v, f)))


@case("mesh-non-manifold", "3 fins: edges shared by three faces", "preprocess", "result", "non-manifold edges")
def _(workdir):
    v, f = blob()
    u, w = f[:3, 0], f[:3, 1]
    tips = 0.5 * (v[u] + v[w]) + 0.05
    p = prepare((np.vstack([v, tips]), np.vstack([f, np.c_[u, w, len(v) + np.arange(3)]])))
    clean = prepare((v, f))
    assert p.report.non_manifold_edges == 3 and np.isfinite(p.evecs).all()
    assert np.allclose(p.evals[:20], clean.evals[:20], rtol=0.05, atol=1e-6)
    return "kept, warned; low eigenvalues within 5 % of the clean mesh's"


@case("mesh-flipped-winding", "a random half of the faces wound backwards", "preprocess", "result", "same eigenvalues")
def _(workdir):
    v, f = blob()
    flip = np.random.default_rng(2).random(len(f)) < 0.5
    g = f.copy()
    g[flip] = g[flip][:, ::-1]
    p, clean = prepare((v, g)), prepare((v, f))
    assert p.report.faces_reoriented == flip.sum()
    assert np.allclose(p.normals, clean.normals, atol=1e-9), "normals not restored outward"
    return same_spectrum(p, clean) + "; normals outward again"


def _with_islands(count: int):
    v, f = blob()
    rng = np.random.default_rng(3)
    tri = np.array([[0.0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]])
    islands = (tri[None] + rng.uniform(3, 4, (count, 1, 3))).reshape(-1, 3)
    faces = len(v) + np.arange(3 * count).reshape(-1, 3)
    return (np.vstack([v, islands]), np.vstack([f, faces])), (v, f)


@case("mesh-many-components", "the shape plus 300 stray triangles (300 more components)", "preprocess", "result",
      "same eigenvalues")
def _(workdir):
    mesh, clean = _with_islands(300)
    p = prepare(mesh)
    assert p.report.components_removed == 300
    return same_spectrum(p, prepare(clean)) + " (largest component kept)"


@case("mesh-many-components-strict", "300 stray triangles with preprocess.on_components: fail", "preprocess", "error",
      "301 connected components")
def _(workdir):
    prepare(_with_islands(300)[0], on_components="fail")


@case("mesh-all-degenerate", "every face of zero area (all vertices on a line)", "preprocess", "error",
      "every face is degenerate")
def _(workdir):
    t = np.linspace(0, 1, 300)
    prepare((np.c_[t, 2 * t, 0 * t], np.c_[np.arange(298), np.arange(1, 299), np.arange(2, 300)]))


@case("mesh-too-coarse", "a tetrahedron (4 vertices, 130 eigenpairs asked)", "preprocess", "error", "remesh it finer")
def _(workdir):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    prepare((v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])))


def wavy_sheet(n: int = 1000):
    """An n × n grid (n² vertices) on a wavy unit square."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.c_[x.ravel(), y.ravel(), 0.05 * np.sin(6 * x.ravel()) * np.cos(4 * y.ravel())]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.r_[np.c_[a, b, c], np.c_[a, c, d]]


@case("mesh-1M-vertices", "a 1,000,000-vertex source mesh (1000 × 1000 grid)", "registration_deep_shells", "error",
      "1,000,000 vertices.*remesh it first", timeout=180)
def _(workdir):
    import ds_registration as dsr

    dsr.registration_deep_shells(wavy_sheet(), blob(), config=SMALL)


@case("template-1M-vertices", "a 1,000,000-vertex template against a scan of the same sheet",
      "register_scan_to_template", "error", "1,000,000 vertices.*remesh it first", timeout=180)
def _(workdir):
    import ds_registration as dsr

    v, f = wavy_sheet()
    scan = v[np.random.default_rng(0).choice(len(v), 30_000, replace=False)]
    dsr.register_scan_to_template(scan, (v, f), config=SMALL)


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------
@case("ply-truncated-scan", "binary PLY scan (20k points) cut to its first 20 kB", "CLI register", "error",
      "truncated.*20,000 vertices")
def _(workdir):
    points, normals = scan_points()
    scan = truncate(write_cloud(workdir / "scan.ply", points, normals), 20_000)
    register_scan_files(workdir, scan)


@case("ply-truncated-mesh", "binary PLY mesh cut in the middle of its faces", "read_mesh", "error", "truncated")
def _(workdir):
    from ds_registration.geometry.io import read_mesh, write_mesh

    v, f = blob()
    write_mesh(workdir / "m.ply", v, f)
    read_mesh(truncate(workdir / "m.ply", 2562 * 12 + 3000))


@case("ply-truncated-ascii", "ASCII PLY point cloud missing its last third", "read_point_cloud", "error", "truncated")
def _(workdir):
    from ds_registration.geometry.io import read_point_cloud

    path = write_cloud(workdir / "c.ply", scan_points(3000)[0], ascii=True)
    read_point_cloud(truncate(path, path.stat().st_size * 2 // 3))


@case("ply-garbage", "5 kB of random bytes named .ply", "read_point_cloud", "error", "not a valid .ply")
def _(workdir):
    from ds_registration.geometry.io import read_point_cloud

    (workdir / "g.ply").write_bytes(np.random.default_rng(0).bytes(5000))
    read_point_cloud(workdir / "g.ply")


@case("ply-bad-header", "PLY header with a misspelt property type", "CLI register", "error", "unknown property line")
def _(workdir):
    (workdir / "h.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty flot x\n"
                                    b"end_header\n" + bytes(40))
    register_scan_files(workdir, workdir / "h.ply")


@case("ply-nan-points", "binary PLY scan with 10 NaN points", "CLI register", "error", "10 points with NaN")
def _(workdir):
    points, normals = scan_points()
    points[::2000] = np.nan
    register_scan_files(workdir, write_cloud(workdir / "nan.ply", points, normals))


@case("off-truncated", "OFF mesh missing its last faces", "read_mesh", "error", "truncated.*2,562 vertices")
def _(workdir):
    from ds_registration.geometry.io import read_mesh, write_mesh

    v, f = blob()
    write_mesh(workdir / "m.off", v, f)
    read_mesh(truncate(workdir / "m.off", (workdir / "m.off").stat().st_size - 500))


@case("off-bad-index", "OFF mesh whose faces name vertex 99999", "read_mesh", "error", "face index outside the range")
def _(workdir):
    from ds_registration.geometry.io import read_mesh

    (workdir / "b.off").write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 99999\n")
    prepare(read_mesh(workdir / "b.off"))


@case("pcd-truncated", "binary PCD scan cut to 20 kB", "read_point_cloud", "error", "truncated.*20,000 points")
def _(workdir):
    from ds_registration.geometry.io import read_point_cloud

    read_point_cloud(truncate(write_cloud(workdir / "s.pcd", *scan_points()), 20_000))


@case("pcd-compressed-truncated", "binary_compressed PCD cut in half", "CLI register", "error", "truncated")
def _(workdir):
    import open3d as o3d

    from ds_registration.scan.meshing import open3d_cloud

    path = workdir / "s.pcd"
    o3d.io.write_point_cloud(str(path), open3d_cloud(*scan_points()), compressed=True)
    register_scan_files(workdir, truncate(path, path.stat().st_size // 2))


@case("pcd-garbage", "a text file named .pcd", "read_point_cloud", "error", "not a valid .pcd")
def _(workdir):
    from ds_registration.geometry.io import read_point_cloud

    (workdir / "t.pcd").write_text("these are not the points you are looking for\n" * 20)
    read_point_cloud(workdir / "t.pcd")


@case("npy-truncated", ".npy scan cut short", "CLI register", "error", "not a plain numpy array file")
def _(workdir):
    np.save(workdir / "s.npy", np.hstack(scan_points()))
    register_scan_files(workdir, truncate(workdir / "s.npy", 5000))


@case("file-empty", "an empty .ply file", "CLI register", "error", "empty")
def _(workdir):
    (workdir / "e.ply").write_bytes(b"")
    register_scan_files(workdir, workdir / "e.ply")


@case("file-is-folder", "a folder where the scan file should be", "CLI register", "error", "not a regular file")
def _(workdir):
    (workdir / "scan.ply").mkdir()
    register_scan_files(workdir, workdir / "scan.ply")


# ----------------------------------------------------------------------------------------------
# Scans through the scan pipeline
# ----------------------------------------------------------------------------------------------
@case("scan-empty", "an empty point array", "register_scan_to_template", "error", "empty")
def _(workdir):
    import ds_registration as dsr

    dsr.register_scan_to_template(np.zeros((0, 3)), blob(), config=SMALL)


@case("scan-tiny", "a scan of 50 points", "register_scan_to_template", "error", "only 50 points")
def _(workdir):
    import ds_registration as dsr

    dsr.register_scan_to_template(scan_points(50)[0], blob(), config=SMALL)


@case("scan-coincident", "20,000 copies of one point", "register_scan_to_template", "error", "coincide")
def _(workdir):
    import ds_registration as dsr

    dsr.register_scan_to_template(np.ones((20_000, 3)), blob(), config=SMALL)


@case("scan-inf", "a scan with 3 points at infinity", "register_scan_to_template", "error", "NaN or inf")
def _(workdir):
    import ds_registration as dsr

    points = scan_points()[0]
    points[[5, 50, 500]] = np.inf
    dsr.register_scan_to_template(points, blob(), config=SMALL)


@case("units-mm-vs-m", "scan in millimetres, template in metres", "CLI register", "error",
      r"units differ \(scan ~1000× larger than the template: millimetres vs metres\?\)")
def _(workdir):
    np.save(workdir / "scan_mm.npy", np.hstack(scan_points(scale=1000.0)))
    register_scan_files(workdir, workdir / "scan_mm.npy")


@case("units-m-vs-mm", "scan in metres, template in millimetres", "register_scan_to_template", "error",
      r"units differ \(scan ~1000× smaller than the template: metres vs millimetres\?\)")
def _(workdir):
    import ds_registration as dsr

    v, f = blob()
    dsr.register_scan_to_template(scan_points()[0], (v * 1000.0, f), config=SMALL)


@case("scan-5M-points", "a 5,000,000-point scan", "mesh_point_cloud (first stage of register)", "result",
      "voxel-downsampling to about max_points", slow=True, timeout=300)
def _(workdir):
    import ds_registration as dsr

    points, _ = scan_points(5_000_000)
    mesh = dsr.mesh_point_cloud(points, target_vertices=2500)
    counts = mesh.report["counts"]
    assert counts["after_downsampling"] <= 300_000 and abs(mesh.n_vertices - 2500) <= 250, counts
    return f"downsampled to {counts['after_downsampling']:,} points, meshed to {mesh.n_vertices} vertices"


# ----------------------------------------------------------------------------------------------
# The preprocessing cache
# ----------------------------------------------------------------------------------------------
def _cache_files(workdir: Path) -> list[Path]:
    return sorted((workdir / "cache").rglob("*.npz"))


def _damaged_cache(workdir: Path, damage: Callable[[Path], None]) -> str:
    fresh = prepare(blob(), workdir)
    (entry,) = _cache_files(workdir)
    damage(entry)
    again = prepare(blob(), workdir)
    assert not again.cache_hit and np.allclose(again.evals, fresh.evals, rtol=1e-9), "damaged entry was used"
    assert prepare(blob(), workdir).cache_hit, "the entry was not rewritten"
    return "recomputed and rewritten"


@case("cache-corrupt", "cache entry overwritten with random bytes", "preprocess", "result", "unusable.*recomput")
def _(workdir):
    return _damaged_cache(workdir, lambda p: p.write_bytes(np.random.default_rng(0).bytes(4096)))


@case("cache-truncated", "cache entry cut in half (a crash mid-write by an old version)", "preprocess", "result",
      "unusable.*recomput")
def _(workdir):
    return _damaged_cache(workdir, lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]))


@case("cache-foreign", "another mesh's cache entry under this mesh's key", "preprocess", "result",
      "unusable.*(stale|key).*recomput")
def _(workdir):
    from ds_registration.evaluation.synthetic import blob as make

    other = prepare(make(4, seed=7), workdir)
    (entry,) = _cache_files(workdir)
    key = prepare(blob(), False).key
    target = entry.parent.parent / key[:2] / f"{key}.npz"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(entry.read_bytes())
    p = prepare(blob(), workdir)
    assert not p.cache_hit and not np.allclose(p.evals, other.evals), "the foreign entry was used"
    return "key mismatch seen, recomputed"


@case("cache-unwritable", "cache directory path taken by a file", "preprocess", "result", "could not write cache")
def _(workdir):
    (workdir / "cache").write_text("a file, not a folder")
    p = prepare(blob(), workdir)
    assert p.evals.shape == (130,)
    return "computed without the cache"


def _fill_cache(workdir: str, barrier, queue) -> None:
    barrier.wait()
    p = prepare(blob(), Path(workdir))
    queue.put((p.cache_hit, p.evals))


@case("cache-two-processes", "two processes filling the same cache entry at once", "preprocess", "result",
      "both processes")
def _(workdir):
    ctx = multiprocessing.get_context("fork")  # this case's own fresh process: no thread pool started yet
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_fill_cache, args=(str(workdir), barrier, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(10)
        assert p.exitcode == 0, f"a filler exited with {p.exitcode}"
    assert np.array_equal(results[0][1], results[1][1])
    assert len(_cache_files(workdir)) == 1 and not list((workdir / "cache").rglob("*.tmp")), "stray files"
    reread = prepare(blob(), workdir)
    assert reread.cache_hit and np.array_equal(reread.evals, results[0][1])
    return "both processes got the same arrays; one valid entry, no temporary file left"


# ----------------------------------------------------------------------------------------------
# Weights
# ----------------------------------------------------------------------------------------------
def _register_with_weights(path: Path) -> None:
    import ds_registration as dsr

    v, f = blob()
    dsr.registration_deep_shells((v, f), (v, f), config=SMALL, weights=path)


@case("weights-corrupt", "weights file of random bytes", "registration_deep_shells", "error",
      "not a readable weights file")
def _(workdir):
    (workdir / "w.pt").write_bytes(np.random.default_rng(0).bytes(10_000))
    _register_with_weights(workdir / "w.pt")


@case("weights-truncated", "the shipped weights cut in half", "CLI register --weights", "error",
      "not a readable weights file")
def _(workdir):
    from ds_registration.matching.weights import shipped_weights

    shipped = shipped_weights()
    (workdir / "half.pt").write_bytes(shipped.read_bytes()[: shipped.stat().st_size // 2])
    v, f = blob()
    from ds_registration.geometry.io import write_mesh

    write_mesh(workdir / "scan_mesh.ply", v, f)
    register_scan_files(workdir, workdir / "scan_mesh.ply", None, "--weights", str(workdir / "half.pt"))


@case("weights-mismatched", "weights of another architecture (out_channels 64, config 120)", "registration_deep_shells",
      "error", "trained with out_channels=64")
def _(workdir):
    from ds_registration.matching.features import SpectralConvFeatures
    from ds_registration.matching.weights import save_weights

    save_weights(SpectralConvFeatures(out_channels=64), workdir / "w64.pt")
    _register_with_weights(workdir / "w64.pt")


@case("weights-foreign", "a torch file of plain tensors, not ours", "registration_deep_shells", "error",
      "not a ds_registration weights file")
def _(workdir):
    import torch

    torch.save({"weight": torch.zeros(3, 3)}, workdir / "other.pt")
    _register_with_weights(workdir / "other.pt")


class _Exploit:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


@case("weights-code", "a pickle that runs a shell command when loaded", "registration_deep_shells", "error",
      "not a readable weights file.*posix.system.*nothing in it was run")
def _(workdir):
    import torch

    torch.save({"state_dict": _Exploit(), "hyperparameters": {}}, workdir / "evil.pt")
    try:
        with contextlib.chdir(workdir):
            _register_with_weights(workdir / "evil.pt")
    finally:
        assert not (workdir / "PWNED").exists(), "the pickle ran code"


# ----------------------------------------------------------------------------------------------
# Output locations
# ----------------------------------------------------------------------------------------------
def _mesh_scan(workdir: Path, subdivisions: int = 4) -> Path:
    from ds_registration.evaluation.synthetic import bend
    from ds_registration.geometry.io import write_mesh

    v, f = blob(subdivisions)
    write_mesh(workdir / "scan_mesh.ply", bend(v, angle=0.5), f)
    return workdir / "scan_mesh.ply"


@case("output-parent-is-file", "output folder below a regular file", "CLI register", "error",
      "cannot write the output folder: .*file is a file, not a folder")
def _(workdir):
    (workdir / "file").write_text("x")
    cli("register", str(_mesh_scan(workdir)), str(template_file(workdir)), "-o", str(workdir / "file" / "out"))


@case("output-exists", "output folder exists and holds files", "CLI register", "error", "exists and is not empty")
def _(workdir):
    (workdir / "out").mkdir()
    (workdir / "out" / "keep.txt").write_text("mine")
    try:
        register_scan_files(workdir, _mesh_scan(workdir))
    finally:
        assert (workdir / "out" / "keep.txt").read_text() == "mine", "the user's file was touched"


@case("output-disk-full", "disk full while writing the outputs (ENOSPC)", "CLI register", "error",
      "writing the outputs failed \\(No space left on device\\); nothing was written")
def _(workdir):
    import ds_registration.scan.outputs as outputs

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    outputs.np.save = full  # this process only: the first array written after the meshes fails
    try:
        register_scan_files(workdir, _mesh_scan(workdir, 3), template_file(workdir, subdivisions=3), "--weights", "none",
                            target_vertices=642)
    finally:
        no_partial_output(workdir)


@case("output-read-only", "output location on a read-only file system (EROFS)", "CLI register", "error",
      "cannot write the output folder: Read-only file system")
def _(workdir):
    import tempfile as tempfile_module

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    tempfile_module.mkdtemp = read_only  # this process only: creating the hidden output folder fails
    register_scan_files(workdir, _mesh_scan(workdir))


@case("register-human-scan", "the demo's human scan (20k points) and the shipped template (control)", "CLI register",
      "result", "fitness .*wrote", in_tests=False)  # as tests/test_cli.py::test_register_end_to_end
def _(workdir):
    from ds_registration.demo import generate_demo_scan
    from ds_registration.geometry.io import read_mesh, write_mesh

    demo = generate_demo_scan(seed=1, target_points=20_000)
    np.save(workdir / "scan.npy", np.hstack([demo.points, demo.normals]))
    write_mesh(workdir / "template.ply", demo.template_vertices, demo.template_faces)
    note = cli("register", str(workdir / "scan.npy"), str(workdir / "template.ply"), "-o", str(workdir / "out"))
    deformed, _ = read_mesh(workdir / "out" / "deformed_template.ply")
    within = float(np.mean(np.linalg.norm(deformed - demo.truth, axis=1) < 0.03))
    assert within > 0.8, f"only {within:.0%} of the template within 3 cm of the truth"
    assert not [p for p in workdir.iterdir() if p.name.startswith(".out.")], "temporary folder left"
    return f"{note}; {within:.0%} of the template within 3 cm of the truth"


# ----------------------------------------------------------------------------------------------
# Nodes
# ----------------------------------------------------------------------------------------------
def _frames(workdir: Path, n: int = 3) -> Path:
    folder = workdir / "frames"
    folder.mkdir()
    for i in range(n):
        write_cloud(folder / f"frame_{i:03d}.ply", *scan_points(3000, seed=i))
    return folder


@case("node-folder-truncated-frame", "frame folder whose second PLY is cut short", "folder_source node", "error",
      "node 'frames' \\(folder_source\\) failed: .*frame_001.ply: truncated")
def _(workdir):
    folder = _frames(workdir)
    path = folder / "frame_001.ply"
    path.write_bytes(path.read_bytes()[:20_000])
    graph(workdir, {"type": "folder_source", "params": {"path": str(folder)}})


@case("node-folder-empty", "an empty frame folder", "folder_source node", "error", "no point-cloud files")
def _(workdir):
    (workdir / "frames").mkdir()
    graph(workdir, {"type": "folder_source", "params": {"path": str(workdir / "frames")}})


@case("node-folder-ok", "a frame folder of three clouds (control)", "folder_source node", "result", "3 frames read")
def _(workdir):
    return graph(workdir, {"type": "folder_source", "params": {"path": str(_frames(workdir))}})


@case("node-bag-truncated", "ROS 1 bag cut at 60 %", "bag_source node", "error", "walk.bag.*(not a readable|cannot be decoded)")
def _(workdir):
    bag = walk_bag(workdir, "ros1")
    bag.write_bytes(bag.read_bytes()[: bag.stat().st_size * 6 // 10])
    graph(workdir, {"type": "bag_source", "params": {"path": str(bag)}})


@case("node-mcap-corrupt", "ROS 2 MCAP bag with 4 kB of its middle overwritten", "bag_source node", "error",
      "walk_bag.*message \\d.*(damaged|cannot be decoded)")
def _(workdir):
    bag = walk_bag(workdir, "ros2_mcap")
    (storage,) = bag.glob("*.mcap")
    data = bytearray(storage.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 4096] = np.random.default_rng(0).bytes(4096)
    storage.write_bytes(bytes(data))
    graph(workdir, {"type": "bag_source", "params": {"path": str(bag)}})


@case("node-bag-wrong-topic", "bag source asked for a topic the bag lacks", "bag_source node", "error",
      "topic '/lidar' is not in .*topics")
def _(workdir):
    graph(workdir, {"type": "bag_source", "params": {"path": str(walk_bag(workdir, "ros1")), "topic": "/lidar"}})


@case("node-bag-ok", "ROS 1 bag of four clouds (control)", "bag_source node", "result", "4 frames read")
def _(workdir):
    return graph(workdir, {"type": "bag_source", "params": {"path": str(walk_bag(workdir, "ros1"))}})


# ----------------------------------------------------------------------------------------------
# Self-checks: each is one way a case can go wrong, which the sweep must report as such
# ----------------------------------------------------------------------------------------------
@case("selfcheck-silent", "an error that is not raised", "-", "error", "never", registry=SELF_CHECKS)
def _(workdir):
    return "finished anyway"


@case("selfcheck-wrong", "a result that fails its check", "-", "result", "", registry=SELF_CHECKS)
def _(workdir):
    assert 1 + 1 == 3, "arithmetic"


@case("selfcheck-crash", "an unexpected exception type", "-", "error", "", registry=SELF_CHECKS)
def _(workdir):
    return {}["missing"]


@case("selfcheck-abort", "the process dies (SIGABRT)", "-", "error", "", registry=SELF_CHECKS)
def _(workdir):
    os.abort()


@case("selfcheck-hang", "a case that never ends", "-", "error", "", registry=SELF_CHECKS, timeout=3)
def _(workdir):
    time.sleep(60)


@case("selfcheck-unclear", "an error whose message does not name the problem", "-", "error", "units",
      registry=SELF_CHECKS)
def _(workdir):
    raise ValueError("something went wrong")


@case("selfcheck-cli-traceback", "a command that exits 1 with a traceback", "-", "error", "", registry=SELF_CHECKS)
def _(workdir):
    raise CliFailure(1, ["Traceback (most recent call last):", "ZeroDivisionError: division by zero"])


# ----------------------------------------------------------------------------------------------
# Running the cases
# ----------------------------------------------------------------------------------------------
BY_ID = {c.id: c for c in CASES + SELF_CHECKS}
_CLEAR = (ValueError, OSError)  # every library error (ShapeError, MeshFileError, ScanError, ...) is one


class _Log(logging.Handler):
    """The log lines of a case: warnings, and info lines (quoted only when they are what the case expects)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[tuple[int, str]] = []

    def emit(self, record):
        self.records.append((record.levelno, f"{record.levelname} {record.name}: {record.getMessage()}".splitlines()[0]))


def classify(c: Case, error: BaseException | None, note: str, log: list[tuple[int, str]]) -> tuple[str, str]:
    """(outcome, message) of a finished case."""
    if error is None:
        said = [line for level, line in log if level >= logging.WARNING or re.search(c.pattern, line)]
        text = "; ".join([note, *said])
        if c.expect == "error":
            return "silent wrong", f"no error: {text}"
        return ("result" if re.search(c.pattern, text, re.S) else "unclear error"), text
    if isinstance(error, AssertionError):
        return "silent wrong", f"check failed: {error}"
    if isinstance(error, CliFailure):
        errors = [line for line in error.lines if line.startswith("ds-registration: error:")]
        message = errors[-1] if errors else (error.lines[-1] if error.lines else f"exit {error.code}")
        if error.code != 2 or len(errors) != 1 or any("Traceback" in line for line in error.lines):
            return "crash", f"exit {error.code}: {message}"
        return _matched(c, message)
    if isinstance(error, _CLEAR) or type(error).__name__ == "PipelineError":
        return _matched(c, f"{type(error).__name__}: {error}".splitlines()[0])
    return "crash", f"{type(error).__name__}: {error}".splitlines()[0]


def _matched(c: Case, message: str) -> tuple[str, str]:
    if c.expect == "result":
        return "unclear error", message
    return ("clear error" if re.search(c.pattern, message, re.S) else "unclear error"), message


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _child(case_id: str, workdir: str, conn) -> None:
    """Run one case in this (forked) process and send back what happened."""
    import resource

    log = open(Path(workdir) / "console.txt", "wb")
    os.dup2(log.fileno(), 1)  # Open3D and torch print from C++: keep it out of the table
    os.dup2(log.fileno(), 2)
    handler = _Log()
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    os.environ["DS_REGISTRATION_CACHE"] = str(Path(workdir) / "cache")
    c = BY_ID[case_id]
    start_mb, t0 = _rss_mb(), time.perf_counter()
    error, note = None, ""
    try:
        with contextlib.chdir(workdir):
            note = c.run(Path(workdir)) or ""
    except BaseException as exc:  # noqa: BLE001 — the sweep reports every failure
        error = exc
        (Path(workdir) / "traceback.txt").write_text("".join(traceback.format_exception(exc)))
    outcome, message = classify(c, error, note, handler.records)
    conn.send({"outcome": outcome, "message": message, "seconds": time.perf_counter() - t0,
               "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "start_mb": start_mb})
    conn.close()
    log.flush()


_PRELOAD = ["numpy", "scipy.sparse", "scipy.spatial", "torch", "open3d", "trimesh", "yaml", "rosbags.highlevel",
            "ds_registration", "ds_registration.cli", "ds_registration.evaluation.synthetic", "ros_free_nodes",
            "fault_sweep"]


def _context():
    """A forkserver that has imported the libraries: a case's process starts in milliseconds, with no
    thread pool inherited from a process that already computed something."""
    ctx = multiprocessing.get_context("forkserver")
    here = str(Path(__file__).resolve().parent)
    paths = [here, str(REPO)]
    os.environ["PYTHONPATH"] = os.pathsep.join(paths + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p not in paths])
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def run_case(c: Case, workdir: Path) -> dict:
    """Run ``c`` in its own process with ``workdir`` as its folder; returns outcome, message, seconds, memory."""
    if __name__ == "__main__":  # as a script: hand over to the importable module, which the server knows
        import fault_sweep

        return fault_sweep.run_case(fault_sweep.BY_ID[c.id], workdir)
    ctx = _context()
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(c.id, str(workdir), send))
    t0 = time.perf_counter()
    proc.start()
    send.close()
    result = None
    try:
        if receive.poll(c.timeout):
            result = receive.recv()
    except EOFError:  # the process died before it could answer
        pass
    proc.join(timeout=10)
    if proc.is_alive():
        proc.kill()
        proc.join()
    if result is None:
        seconds = time.perf_counter() - t0
        if seconds >= c.timeout:
            result = {"outcome": "hang", "message": f"still running after {c.timeout:.0f} s"}
        else:
            result = {"outcome": "crash", "message": f"the process died (exit code {proc.exitcode})"}
        result.update(seconds=seconds, peak_mb=float("nan"), start_mb=float("nan"))
    return {"case": c, **result}


# ----------------------------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------------------------
def _cell(text: str, limit: int = 220) -> str:
    text = re.sub(r"(?<![\w.])/\S*/(?=[^/\s]+)", "…/", text)  # temporary folders say nothing
    text = text if len(text) <= limit else text[: limit - 1] + "…"
    return text.replace("|", "\\|").replace("\n", " ")


def markdown(results: list[dict]) -> str:
    rows = ["| # | input | entry point | outcome | message or result | s | peak MB |",
            "|---:|---|---|---|---|---:|---:|"]
    for i, r in enumerate(results, 1):
        c = r["case"]
        rows.append(f"| {i} | {_cell(c.input)} | {c.entry} | **{r['outcome']}** | {_cell(r['message'])} | "
                    f"{r['seconds']:.1f} | {r['peak_mb']:.0f} |")
    counts = {o: sum(r["outcome"] == o for r in results) for o in
              ("clear error", "result", "silent wrong", "unclear error", "refused", "crash", "hang")}
    summary = ", ".join(f"{n} {o}" for o, n in counts.items())
    return "\n".join(rows) + f"\n\n{len(results)} inputs: {summary}.\n"


def write_into(path: Path, table: str) -> None:
    """Replace the text between the sweep's markers in ``path`` (the markers stay)."""
    begin, end = "<!-- fault-sweep:begin -->", "<!-- fault-sweep:end -->"
    text = path.read_text()
    if begin not in text or end not in text:
        raise SystemExit(f"{path}: no {begin} ... {end} markers to write the table between")
    head, rest = text.split(begin, 1)
    path.write_text(f"{head}{begin}\n{table}{end}{rest.split(end, 1)[1]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-k", action="append", default=[], help="run only cases whose id contains this word")
    parser.add_argument("--quick", action="store_true", help="leave out the heavy (slow) cases")
    parser.add_argument("--write", type=Path, help="also put the table into this markdown file (between markers)")
    args = parser.parse_args(argv)
    chosen = [c for c in CASES if (not args.k or any(k in c.id for k in args.k)) and not (args.quick and c.slow)]
    results = []
    with tempfile.TemporaryDirectory(prefix="fault_sweep.") as tmp:
        for c in chosen:
            workdir = Path(tmp) / c.id
            workdir.mkdir()
            results.append(run_case(c, workdir))
            r = results[-1]
            print(f"{r['outcome']:>13s}  {c.id}  ({r['seconds']:.1f} s)", file=sys.stderr, flush=True)
    table = markdown(results)
    print(table)
    if args.write:
        write_into(args.write, table)
    return 0 if all(r["outcome"] in GOOD and (r["outcome"] == "clear error") == (r["case"].expect == "error")
                    for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
