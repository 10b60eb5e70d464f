"""Tests for ds_registration.evaluation.metrics on generated meshes (no benchmark data needed)."""

import json

import numpy as np
import pytest
import trimesh

from ds_registration.evaluation import metrics as ev

pytest.importorskip("potpourri3d")


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)  # 2562 vertices
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def small_sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)  # 162 vertices
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def grid(n=8, size=1.0):
    """Flat n × n vertex grid in the z = 0 plane, two triangles per cell."""
    xs = np.linspace(0.0, size, n)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def test_identity_map_has_zero_error(small_sphere):
    v, f = small_sphere
    gt = np.arange(v.shape[0])
    assert np.abs(ev.geodesic_error(v, f, gt, gt)).max() < 1e-6
    d = ev.geodesic_distances(v, f, gt)
    assert np.abs(ev.geodesic_error(v, f, gt, gt, geodesics=d)).max() < 1e-6


def test_antipodal_geodesic_on_unit_sphere(sphere):
    v, f = sphere
    a = 0
    b = int(np.argmin(v @ v[a]))  # the antipode
    d = ev.geodesic_distances(v, f, [a])
    assert d.shape == (1, v.shape[0])
    assert d[0, a] == pytest.approx(0.0, abs=1e-6)
    assert d[0, b] == pytest.approx(np.pi, rel=0.02)
    err = ev.geodesic_error(v, f, [b], [a])
    assert err.shape == (1,)
    assert err[0] == pytest.approx(np.pi / np.sqrt(4 * np.pi), rel=0.02)
    # order of predicted / ground truth does not matter (up to heat-method asymmetry)
    assert ev.geodesic_error(v, f, [a], [b])[0] == pytest.approx(err[0], rel=0.02)


def test_geodesic_error_sources_rows_match_full_matrix(small_sphere):
    v, f = small_sphere
    rng = np.random.default_rng(0)
    pred, gt = rng.integers(0, v.shape[0], 40), rng.integers(0, v.shape[0], 40)
    full = ev.geodesic_distances(v, f, np.arange(v.shape[0]))
    # rows of the predicted vertices when they are the fewer distinct ones: exactly full[pred, gt]
    np.testing.assert_allclose(ev.geodesic_error(v, f, pred[:5].repeat(8), gt), ev.geodesic_error(v, f, pred[:5].repeat(8), gt, geodesics=full), atol=1e-9)
    # else rows of the ground truth: equal up to the heat method's small asymmetry
    np.testing.assert_allclose(ev.geodesic_error(v, f, pred, gt[:5].repeat(8)), ev.geodesic_error(v, f, pred, gt[:5].repeat(8), geodesics=full), atol=0.01)
    with pytest.raises(IndexError):
        ev.geodesic_error(v, f, [v.shape[0]], [0])
    with pytest.raises(ValueError):
        ev.geodesic_error(v, f, [0, 1], [0])


def test_error_is_scale_invariant(small_sphere):
    v, f = small_sphere
    pred, gt = np.array([0, 5, 9]), np.array([3, 7, 100])
    np.testing.assert_allclose(ev.geodesic_error(v, f, pred, gt), ev.geodesic_error(7.0 * v, f, pred, gt), rtol=1e-6)


def test_cumulative_curve_monotone_between_0_and_1():
    rng = np.random.default_rng(1)
    errors = rng.exponential(0.05, size=2000)
    c = ev.cumulative_curve(errors)
    assert c.shape == ev.DEFAULT_THRESHOLDS.shape
    assert np.all(np.diff(c) >= 0)
    assert c.min() >= 0.0 and c.max() <= 1.0
    assert c[-1] == pytest.approx(np.mean(errors <= 0.25))
    assert ev.cumulative_curve(np.zeros(10))[0] == 1.0
    # pooled lists, NaN counted as failure
    c2 = ev.cumulative_curve([np.array([0.0, 0.5]), np.array([np.nan, 0.1])], thresholds=[0.0, 0.1, 1.0])
    np.testing.assert_allclose(c2, [0.25, 0.5, 0.75])


def test_plot_curves_writes_png(tmp_path):
    rng = np.random.default_rng(2)
    path = ev.plot_curves({"a": rng.uniform(0, 0.1, 100), "b": [rng.uniform(0, 0.3, 50)]}, tmp_path / "sub" / "c.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_mips_similarity_is_one_and_shear_is_more():
    v, f = grid()
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    similar = 2.5 * v @ q.T + np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(ev.mips_distortion(v, f, similar), 1.0, atol=1e-9)
    shear = v.copy()
    shear[:, 0] += 0.7 * v[:, 1]
    m = ev.mips_distortion(v, f, shear)
    assert m.shape == (f.shape[0],)
    # J = [[1, s], [0, 1]]: ||J||_F^2 / (2 det J) = (2 + s^2) / 2
    np.testing.assert_allclose(m, (2 + 0.7**2) / 2, rtol=1e-9)
    stretched = v * np.array([3.0, 1.0, 1.0])
    np.testing.assert_allclose(ev.mips_distortion(v, f, stretched), (3 + 1 / 3) / 2, rtol=1e-9)


def test_mips_degenerate_image_is_inf():
    v, f = grid(3)
    collapsed = v.copy()
    collapsed[:, 1] = 0.0  # every triangle flattened to a segment
    assert np.all(np.isinf(ev.mips_distortion(v, f, collapsed)))
    point = np.zeros_like(v)
    assert np.all(np.isinf(ev.mips_distortion(v, f, point)))


def test_mips_on_curved_surface_identity(small_sphere):
    v, f = small_sphere
    np.testing.assert_allclose(ev.mips_distortion(v, f, v), 1.0, atol=1e-9)


def test_geodesic_cache_roundtrip_and_corruption(tmp_path, small_sphere, caplog):
    v, f = small_sphere
    cache = ev.GeodesicCache(tmp_path / "geo")
    d = cache.matrix(v, f)
    n = v.shape[0]
    assert d.shape == (n, n) and d.dtype == np.float32
    np.testing.assert_allclose(d, d.T)
    np.testing.assert_allclose(np.diag(d), 0.0, atol=1e-6)
    path = cache.path(v, f)
    assert path.is_file() and path.with_suffix(".json").is_file()
    assert not list(path.parent.glob("*.tmp"))

    fresh = ev.GeodesicCache(tmp_path / "geo")
    np.testing.assert_array_equal(fresh.matrix(v, f), d)

    # overwrite some data bytes (file still loads as a valid .npy): the checksum catches it
    raw = bytearray(path.read_bytes())
    raw[-400:-200] = b"\x7f" * 200
    path.write_bytes(bytes(raw))
    with caplog.at_level("WARNING"):
        again = ev.GeodesicCache(tmp_path / "geo").matrix(v, f)
    assert "recomputing" in caplog.text
    np.testing.assert_allclose(again, d, atol=1e-6)
    assert json.loads(path.with_suffix(".json").read_text())["n"] == n

    # truncated file
    path.write_bytes(path.read_bytes()[:100])
    np.testing.assert_allclose(ev.GeodesicCache(tmp_path / "geo").matrix(v, f), d, atol=1e-6)

    # another mesh gets another key
    assert cache.key(v * 2.0, f) != cache.key(v, f)


def test_geodesic_cache_default_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("DS_REGISTRATION_CACHE", str(tmp_path / "c"))
    assert ev.GeodesicCache().directory == tmp_path / "c" / "geodesics"


def test_geodesic_cache_matrix_used_by_geodesic_error(tmp_path, small_sphere):
    v, f = small_sphere
    cache = ev.GeodesicCache(tmp_path / "geo")
    pred, gt = np.array([0, 1, 2]), np.array([10, 20, 30])
    e1 = ev.geodesic_error(v, f, pred, gt, geodesics=cache)
    e2 = ev.geodesic_error(v, f, pred, gt)
    np.testing.assert_allclose(e1, e2, rtol=0.05)
