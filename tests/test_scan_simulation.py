import numpy as np
import pytest

from ds_registration.evaluation.scan_simulation import ScanSimulationError, camera_positions, simulate_scan
from ds_registration.evaluation.synthetic import blob


@pytest.fixture(scope="module")
def mesh():
    return blob(4)


@pytest.fixture(scope="module")
def scan(mesh):
    return simulate_scan(*mesh, target_points=20_000, seed=3)


def diagonal(v):
    return float(np.linalg.norm(np.ptp(v, axis=0)))


def test_point_count_and_outliers(scan):
    assert scan.n_points == 20_000
    assert scan.is_outlier.sum() == 200  # outlier_fraction 0.01
    assert scan.points.shape == scan.normals.shape == (20_000, 3)
    assert scan.camera_locations.shape == (4, 3)
    assert set(np.unique(scan.camera_index[~scan.is_outlier])) == {0, 1, 2, 3}
    assert (scan.camera_index[scan.is_outlier] == -1).all()


def test_points_lie_near_the_surface(mesh, scan):
    v, f = mesh
    truth = scan.surface_points(v, f)
    hit = ~scan.is_outlier
    assert np.isnan(truth[scan.is_outlier]).all()
    error = np.linalg.norm(scan.points[hit] - truth[hit], axis=1)
    assert error.max() < 6 * scan.noise_std  # noise is along the ray only
    assert abs(scan.noise_std - 0.001 * diagonal(v)) < 1e-12
    # Noise-free hits are on the mesh: barycentric coordinates are valid and exact.
    assert np.allclose(scan.barycentric[hit].sum(axis=1), 1.0)
    assert (scan.barycentric[hit] >= -1e-6).all()


def test_noise_free_scan_is_exact(mesh):
    v, f = mesh
    clean = simulate_scan(v, f, noise_std=0.0, outlier_fraction=0.0, target_points=5000, seed=0)
    assert np.abs(clean.points - clean.surface_points(v, f)).max() < 1e-5 * diagonal(v)
    nearest = clean.nearest_vertex(f)
    assert np.linalg.norm(v[nearest] - clean.points, axis=1).max() < 0.2 * diagonal(v)


def test_normals_face_their_camera(scan):
    hit = ~scan.is_outlier
    to_camera = scan.camera_locations[scan.camera_index[hit]] - scan.points[hit]
    assert (np.einsum("ij,ij->i", scan.normals[hit], to_camera) > 0).all()
    assert np.allclose(np.linalg.norm(scan.normals, axis=1), 1.0)


def test_deterministic_given_seed(mesh):
    a = simulate_scan(*mesh, target_points=5000, seed=7)
    b = simulate_scan(*mesh, target_points=5000, seed=7)
    c = simulate_scan(*mesh, target_points=5000, seed=8)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.face_index, b.face_index)
    assert not np.array_equal(a.points, c.points)


def test_fixed_resolution_and_all_hits(mesh):
    s = simulate_scan(*mesh, resolution=(80, 60), target_points=None, outlier_fraction=0.0, n_cameras=2)
    assert 0 < s.n_points <= 2 * 80 * 60
    assert not s.is_outlier.any()


def test_100k_points_fast(mesh):
    s = simulate_scan(*mesh, target_points=100_000, seed=0)
    assert s.n_points == 100_000
    assert s.seconds < 5.0  # about 0.7 s on two shared cores


def test_cameras_look_from_around():
    eyes = camera_positions(np.zeros(3), 5.0, 4, elevation_deg=20.0)
    assert np.allclose(np.linalg.norm(eyes, axis=1), 5.0)
    assert np.allclose(eyes[0, 1], 5.0 * np.sin(np.deg2rad(20.0)))  # +Y up
    assert np.allclose(eyes[1, 1], -5.0 * np.sin(np.deg2rad(10.0)))


def test_errors(mesh):
    v, f = mesh
    with pytest.raises(ScanSimulationError, match="non-empty"):
        simulate_scan(np.zeros((0, 3)), f)
    with pytest.raises(ScanSimulationError, match="out of range"):
        simulate_scan(v, f + v.shape[0])
    with pytest.raises(ScanSimulationError, match="n_cameras"):
        simulate_scan(v, f, n_cameras=0)
    with pytest.raises(ScanSimulationError, match="outlier_fraction"):
        simulate_scan(v, f, outlier_fraction=1.5)
    with pytest.raises(ScanSimulationError, match="no camera"):
        simulate_scan(v, f, max_incidence_deg=0.0)  # every hit is dropped as grazing
