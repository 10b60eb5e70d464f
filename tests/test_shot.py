"""Tests for ds_registration.geometry.shot (SHOT descriptors) on generated meshes."""

import logging
import os
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ds_registration.geometry import shot
from ds_registration.geometry.shot import SHOT_DIM, shot_descriptors

log = logging.getLogger(__name__)

DATA_DIR = Path(
    os.environ.get(
        "DS_REGISTRATION_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"
    )
)


# --------------------------------------------------------------------------
# generated surfaces
# --------------------------------------------------------------------------
def _surface(directions, faces, seed=0, amplitude=0.3, n_waves=8):
    """Smooth, non-symmetric closed surface: a radially displaced ellipsoid.

    ``directions`` (k, 3) are projected to the unit sphere, pushed out by a
    fixed random sum of plane waves and scaled anisotropically, so the same
    analytic surface can be sampled by different triangulations.
    """
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    freq = rng.normal(size=(n_waves, 3)) * 3.0
    phase = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    f = 1.0 + amplitude * np.sin(u @ freq.T + phase).sum(axis=1) / np.sqrt(n_waves)
    V = u * f[:, None] * np.array([1.0, 0.7, 0.45])
    return trimesh.Trimesh(V, faces, process=False)


@pytest.fixture(scope="module")
def ico():
    return trimesh.creation.icosphere(subdivisions=4)


@pytest.fixture(scope="module")
def bumpy(ico):
    return _surface(np.asarray(ico.vertices), np.asarray(ico.faces))


@pytest.fixture(scope="module")
def bumpy_desc(bumpy):
    radius = 0.1 * np.sqrt(bumpy.area)
    V, N = np.asarray(bumpy.vertices), np.asarray(bumpy.vertex_normals)
    return V, N, radius, shot_descriptors(V, N, radius)


def _row_diff(a, b):
    return np.abs(a - b).max(axis=1)


# --------------------------------------------------------------------------
# shape / normalisation
# --------------------------------------------------------------------------
def test_shape_and_unit_norm(bumpy_desc):
    V, _, _, d = bumpy_desc
    assert d.shape == (V.shape[0], SHOT_DIM) == (2562, 352)
    assert d.dtype == np.float64
    assert np.isfinite(d).all()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert (d >= 0).all()


def test_isolated_point_gives_zero_row(bumpy_desc):
    V, N, radius, d = bumpy_desc
    V2 = np.vstack([V, [[50.0, 50.0, 50.0]]])
    N2 = np.vstack([N, [[0.0, 0.0, 1.0]]])
    d2 = shot_descriptors(V2, N2, radius)
    assert d2.shape == (V.shape[0] + 1, SHOT_DIM)
    assert not d2[-1].any()
    np.testing.assert_allclose(np.linalg.norm(d2[:-1], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d2[:-1], d, atol=1e-12)


def test_min_neighbours_threshold(bumpy_desc):
    V, N, radius, _ = bumpy_desc
    counts = cKDTree(V).query_ball_point(V, radius, return_length=True) - 1
    k = int(np.median(counts))
    d = shot_descriptors(V, N, radius, min_neighbours=k)
    zero = np.linalg.norm(d, axis=1) == 0
    np.testing.assert_array_equal(zero, counts < k)
    assert 0 < zero.sum() < len(V)
    assert not shot_descriptors(V, N, radius, min_neighbours=10**6).any()


def test_keypoints_match_full_rows(bumpy_desc):
    V, N, radius, d = bumpy_desc
    kp = np.array([5, 0, 2561, 77, 5])
    dk = shot_descriptors(V, N, radius, keypoints=kp)
    assert dk.shape == (5, SHOT_DIM)
    np.testing.assert_allclose(dk, d[kp], atol=1e-12)
    assert shot_descriptors(V, N, radius, keypoints=np.array([], int)).shape == (0, SHOT_DIM)


def test_chunking_does_not_change_result(bumpy_desc, monkeypatch):
    V, N, radius, d = bumpy_desc
    monkeypatch.setattr(shot, "_PAIR_BUDGET", 500)  # ~10 points per chunk
    np.testing.assert_allclose(shot_descriptors(V, N, radius), d, atol=1e-12)


def test_dense_chunks_are_split(bumpy_desc, monkeypatch):
    V, N, radius, d = bumpy_desc
    monkeypatch.setattr(shot, "_chunk_size", lambda tree, points, r: len(points))
    monkeypatch.setattr(shot, "_PAIR_BUDGET", 2000)  # forces recursive splits
    np.testing.assert_allclose(shot_descriptors(V, N, radius), d, atol=1e-12)


def test_determinism(bumpy_desc):
    V, N, radius, d = bumpy_desc
    np.testing.assert_array_equal(shot_descriptors(V, N, radius), d)


# --------------------------------------------------------------------------
# invariances
# --------------------------------------------------------------------------
def test_rigid_motion_invariance(bumpy_desc):
    V, N, radius, d = bumpy_desc
    R = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.3, -2.0, 5.0])
    d2 = shot_descriptors(V @ R.T + t, N @ R.T, radius)
    same = _row_diff(d, d2) < 1e-6
    assert same.mean() >= 0.95, same.mean()


def test_scale_invariance_linear_weights(bumpy_desc):
    V, N, radius, d = bumpy_desc
    d2 = shot_descriptors(3.7 * V, N, 3.7 * radius)
    assert (_row_diff(d, d2) < 1e-6).mean() >= 0.95


def test_stability_across_triangulations(ico, bumpy_desc):
    """Same analytic surface, differently sampled: nearest point beats random."""
    V1, _, radius, d1 = bumpy_desc
    rng = np.random.default_rng(7)
    # Rotated icosphere, jittered by 0.1 edge length, then re-projected onto
    # the same analytic surface: a different sampling of the same shape.
    u = np.asarray(ico.vertices) @ Rotation.random(random_state=11).as_matrix().T
    u = u + rng.normal(scale=0.1 * ico.edges_unique_length.mean(), size=u.shape)
    mesh2 = _surface(u, np.asarray(ico.faces))
    V2, N2 = np.asarray(mesh2.vertices), np.asarray(mesh2.vertex_normals)
    d2 = shot_descriptors(V2, N2, radius)
    _, nearest = cKDTree(V2).query(V1)
    rand = rng.integers(0, len(V2), size=len(V1))
    near_dist = np.linalg.norm(d1 - d2[nearest], axis=1)
    rand_dist = np.linalg.norm(d1 - d2[rand], axis=1)
    frac = (near_dist < rand_dist).mean()
    log.info("triangulation stability: %.3f", frac)
    assert frac >= 0.90, frac


def test_planar_patch_analytic():
    """Flat grid, normals +z: all mass in the cos=+1 bin, hemispheres equal."""
    g = np.linspace(-1.0, 1.0, 21)
    X, Y = np.meshgrid(g, g)
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    N = np.tile([0.0, 0.0, 1.0], (len(V), 1))
    d = shot_descriptors(V, N, 0.35).reshape(len(V), 8, 2, 2, 11)
    assert np.allclose(d[..., :10], 0.0)
    np.testing.assert_allclose(d[:, :, 0], d[:, :, 1], atol=1e-12)  # lower == upper
    np.testing.assert_allclose(np.linalg.norm(d.reshape(len(V), -1), axis=1), 1.0)


# --------------------------------------------------------------------------
# options and validation
# --------------------------------------------------------------------------
def test_lrf_weight_options_differ(bumpy_desc):
    V, N, radius, d = bumpy_desc
    dq = shot_descriptors(V, N, radius, lrf_weight="reference_quirk")
    assert dq.shape == d.shape
    np.testing.assert_allclose(np.linalg.norm(dq, axis=1), 1.0, atol=1e-12)
    assert not np.allclose(dq, d, atol=1e-6)


def test_unknown_lrf_weight_raises(bumpy_desc):
    V, N, radius, _ = bumpy_desc
    with pytest.raises(ValueError, match="quadratic_bogus"):
        shot_descriptors(V, N, radius, lrf_weight="quadratic_bogus")


@pytest.mark.parametrize("which", ["vertices", "normals"])
def test_nan_input_raises(bumpy_desc, which):
    V, N, radius, _ = bumpy_desc
    V, N = V.copy(), N.copy()
    (V if which == "vertices" else N)[10, 1] = np.nan
    with pytest.raises(ValueError, match=which):
        shot_descriptors(V, N, radius)


@pytest.mark.parametrize("radius", [0.0, -0.1, np.nan, np.inf])
def test_bad_radius_raises(bumpy_desc, radius):
    V, N, _, _ = bumpy_desc
    with pytest.raises(ValueError, match="radius"):
        shot_descriptors(V, N, radius)


def test_bad_shapes_and_keypoints_raise(bumpy_desc):
    V, N, radius, _ = bumpy_desc
    with pytest.raises(ValueError):
        shot_descriptors(V[:, :2], N[:, :2], radius)
    with pytest.raises(ValueError):
        shot_descriptors(V, N[:-1], radius)
    with pytest.raises(ValueError):
        shot_descriptors(V, N, radius, keypoints=[len(V)])
    with pytest.raises(ValueError):
        shot_descriptors(V, N, radius, min_neighbours=-1)


# --------------------------------------------------------------------------
# real shape (skipped when the research data is absent)
# --------------------------------------------------------------------------
def _faust(name):
    root = DATA_DIR / "FAUST_r"
    path = root / "off" / f"{name}.off"
    if not path.is_file():
        pytest.skip(f"FAUST_r data not found at {path}")
    mesh = trimesh.load(path, process=False)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces)
    V = V * np.sqrt(0.44 / mesh.area)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # 2*area*normal
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], fn)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    vts_path = root / "corres" / f"{name}.vts"
    vts = np.loadtxt(vts_path, dtype=np.int64) - 1 if vts_path.is_file() else None
    return V, N, vts


@pytest.mark.data
def test_faust_real_shape():
    V, N, vts = _faust("tr_reg_080")
    radius = 0.05 * np.sqrt(0.44)
    t = time.perf_counter()
    d = shot_descriptors(V, N, radius)
    elapsed = time.perf_counter() - t
    log.info("SHOT on tr_reg_080 (%d vertices): %.3f s", len(V), elapsed)
    assert d.shape == (len(V), SHOT_DIM)
    norms = np.linalg.norm(d, axis=1)
    assert np.all((np.abs(norms - 1.0) < 1e-12) | (norms == 0.0))
    assert (norms > 0).mean() > 0.99
    assert elapsed < 10.0  # ~0.3 s unloaded; generous for shared CI machines

    # Another pose of the same subject, ground truth from the .vts files:
    # the true correspondent must usually be nearer than a random vertex.
    V2, N2, vts2 = _faust("tr_reg_081")
    if vts is None or vts2 is None:
        pytest.skip("FAUST_r .vts correspondences not found")
    d2 = shot_descriptors(V2, N2, radius)
    a, b = d[vts], d2[vts2]
    rand = np.random.default_rng(0).integers(0, len(V2), size=len(vts))
    frac = (np.linalg.norm(a - b, axis=1) < np.linalg.norm(a - d2[rand], axis=1)).mean()
    log.info("FAUST_r 080 vs 081, true correspondent beats random: %.3f", frac)
    assert frac > 0.8, frac


def test_area_weights_make_shot_robust_to_sampling_density():
    from ds_registration.evaluation import synthetic
    from ds_registration.geometry.shape import Shape

    v, f = synthetic.blob(4, seed=1)
    dense_v, dense_f = synthetic.refine_region(v, f, rounds=1)
    diffs = {}
    for weighted in (False, True):
        out = []
        for vv, ff in ((v, f), (dense_v, dense_f)):
            sh = Shape(vv, ff)
            weights = sh.vertex_areas if weighted else None
            out.append(shot_descriptors(vv, sh.normals, 0.08 * np.sqrt(sh.area), point_weights=weights)[: len(v)])
        diffs[weighted] = np.linalg.norm(out[0] - out[1], axis=1).mean()
    assert diffs[True] < 0.75 * diffs[False]
    with pytest.raises(ValueError, match="point_weights"):
        shot_descriptors(v, Shape(v, f).normals, 0.1, point_weights=np.ones(3))
