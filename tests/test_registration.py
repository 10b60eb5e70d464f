"""Registration on generated shapes with exact ground truth (no data files needed)."""

import numpy as np
import pytest

from conftest import SMALL, mean_euclidean_error
from ds_registration import ShapeError
from ds_registration.evaluation import synthetic
from ds_registration.matching.features import SpectralConvFeatures
from ds_registration.matching.weights import WeightsError, save_weights
from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.matching.registration import registration_deep_shells

CONFIG = {**SMALL, "cache": {"enabled": False}}


@pytest.fixture(scope="module")
def blob():
    return synthetic.blob(4, seed=0)


def test_identity_pair_gives_identity_map(blob):
    v, f = blob
    result = registration_deep_shells((v, f), (v, f), config=CONFIG)
    np.testing.assert_array_equal(result.source_to_target, np.arange(len(v)))
    np.testing.assert_array_equal(result.target_to_source, np.arange(len(v)))
    assert result.correspondence_set.shape == (len(v), 2) and result.correspondence_set.dtype == np.int64
    np.testing.assert_allclose(result.deformed_source_vertices, v, atol=0.02 * np.sqrt(synthetic_area(v, f)))
    assert result.fitness > 0.99


def test_vertex_permuted_copy_gives_the_permutation(blob):
    v, f = blob
    perm = np.random.default_rng(1).permutation(len(v))
    inverse = np.argsort(perm)
    result = registration_deep_shells((v, f), (v[perm], inverse[f]), config=CONFIG)
    assert np.mean(result.source_to_target == inverse) > 0.999


def test_rigidly_moved_retriangulated_copy(blob):
    v, f = blob
    v2, f2 = synthetic.blob(4, seed=0, tessellation_seed=5)
    moved = synthetic.rigid_motion(v2, seed=3, max_angle_deg=60, translation=2.0)
    truth = synthetic.nearest_vertex_map(v, v2)
    config = {**CONFIG, "matching": {"rigid_alignment": "features"}}
    result = registration_deep_shells((v, f), (moved, f2), config=config)
    # Mean error below one mean edge length (~0.03 of sqrt(area) at this resolution).
    assert mean_euclidean_error((moved, f2), result.source_to_target, truth) < 0.03


def test_non_rigid_bend_with_known_correspondence(blob):
    v, f = blob
    bent = synthetic.bend(v, angle=0.8)
    result = registration_deep_shells((v, f), (bent, f), config=CONFIG)
    assert mean_euclidean_error((bent, f), result.source_to_target, np.arange(len(v))) < 0.06
    # The deformed source lands on the target surface.
    assert np.median(result.residuals) < 0.03 * np.sqrt(synthetic_area(bent, f))


def test_density_varying_remesh_matches_original(blob):
    v, f = blob
    dense_v, dense_f = synthetic.refine_region(v, f, rounds=1)
    # Original vertices keep their indices in the refined mesh. Area-weighted SHOT (the default, with
    # area marginals) makes the density change nearly invisible: measured 0.0025, against 0.017 with
    # the reference's point counts.
    counts = {**CONFIG, "preprocess": {**CONFIG["preprocess"], "shot_area_weighted": False}}
    errors = {}
    for name, config in (("counts", counts), ("area", CONFIG)):
        result = registration_deep_shells((dense_v, dense_f), (v, f), config=config)
        errors[name] = mean_euclidean_error((v, f), result.source_to_target[: len(v)], np.arange(len(v)))
    assert errors["counts"] < 0.03
    assert errors["area"] < 0.01


def test_transfer_helpers(blob):
    v, f = blob
    result = registration_deep_shells((v, f), (v, f), config=CONFIG)
    labels = np.arange(len(v)) % 7
    np.testing.assert_array_equal(result.transfer_to_target(labels), labels)
    np.testing.assert_array_equal(result.transfer_to_source(labels), labels)
    with pytest.raises(ValueError, match="one value per source vertex"):
        result.transfer_to_target(labels[:-1])
    mesh = result.deformed_source_mesh()
    assert len(mesh.vertices) == len(v)


def test_invalid_inputs_give_clear_errors(blob, tmp_path):
    v, f = blob
    bad = v.copy()
    bad[0] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        registration_deep_shells((bad, f), (v, f), config=CONFIG)
    with pytest.raises(ShapeError, match="no faces"):
        registration_deep_shells((v, np.zeros((0, 3), int)), (v, f), config=CONFIG)
    with pytest.raises(WeightsError, match="not found"):
        registration_deep_shells((v, f), (v, f), config=CONFIG, weights=tmp_path / "none.pt")
    small = SpectralConvFeatures(out_channels=8)
    save_weights(small, tmp_path / "small.pt")
    with pytest.raises(WeightsError, match="out_channels"):
        registration_deep_shells((v, f), (v, f), config=CONFIG, weights=tmp_path / "small.pt")
    tiny_v, tiny_f = synthetic.blob(1)
    with pytest.raises(ValueError, match="num_eigenpairs"):
        registration_deep_shells((tiny_v, tiny_f), (v, f), config=CONFIG)


def test_weighted_kabsch_recovers_a_rotation():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    rot = synthetic.random_rotation(4)
    r, t = weighted_kabsch(pts, pts @ rot.T + [1, 2, 3], np.ones(50))
    np.testing.assert_allclose(r, rot, atol=1e-10)
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-10)


def synthetic_area(v, f):
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()


def test_internal_remesh_of_irregular_input_carries_the_map_back(blob):
    v, f = blob
    dense_v, dense_f = synthetic.refine_region(v, f, rounds=1)
    config = {**CONFIG, "remesh": {"irregular_inputs": True, "target_vertices": 2500}}
    result = registration_deep_shells((dense_v, dense_f), (v, f), config=config)
    assert "remesh_irregular" in result.timings
    assert result.correspondence_set.shape == (len(dense_v), 2)
    assert result.inverse_correspondence_set.shape == (len(v), 2)
    assert result.deformed_source_vertices.shape == dense_v.shape
    np.testing.assert_array_equal(result.source_faces, dense_f)
    assert mean_euclidean_error((v, f), result.source_to_target[: len(v)], np.arange(len(v))) < 0.03
    # Deformed positions are interpolated over the stand-in surface: the deformed mesh keeps its shape.
    from ds_registration.geometry.shape import Shape

    areas = Shape(result.deformed_source_vertices, result.source_faces).face_areas
    assert np.mean(areas < 1e-9 * areas.mean()) < 0.01


def test_local_search_equals_brute_force_on_its_candidates():
    import torch

    from ds_registration.matching.shells import _nearest_local

    g = torch.Generator().manual_seed(0)
    e_q, e_db = torch.randn(300, 40, generator=g), torch.randn(200, 40, generator=g)
    neighbours = torch.randint(0, 200, (200, 7), generator=g)
    start = torch.randint(0, 200, (300,), generator=g)
    best, d, cand = _nearest_local(e_q, e_db, start, neighbours)
    brute = ((e_q[:, None, :] - e_db[neighbours[start]]) ** 2).sum(-1)
    torch.testing.assert_close(d, brute, atol=1e-4, rtol=1e-4)
    assert torch.equal(best, neighbours[start].gather(1, brute.argmin(1, keepdim=True))[:, 0])


def test_updated_least_squares_solve_the_levels_as_afresh():
    """The refinement's normal equations, updated level to level for the changed pairs only, give the solution of
    solving each level afresh — through growing bases, repeated levels and 10 % of the pairs changing each time."""
    import torch

    from ds_registration.matching.shells import HardLeastSquares, solve_deformation_hard

    g = torch.Generator().manual_seed(0)
    n, k_max = 2000, 160
    phi_x = torch.linalg.qr(torch.randn(n, k_max, generator=g))[0] * n**0.5
    phi_y = torch.linalg.qr(torch.randn(n, k_max, generator=g))[0] * n**0.5
    weights = (torch.rand(n, generator=g) + 0.5, torch.rand(n, generator=g) + 0.5)
    updated = HardLeastSquares(phi_x, phi_y, 1e-6, weights, k_max=k_max)
    updated.from_k = 0  # every level by updates (the refinement starts them at FROM_K)
    map_xy, map_yx = torch.randint(0, n, (n,), generator=g), torch.randint(0, n, (n,), generator=g)
    for k in [6, 6, 10, 40, 40, 100, 160]:
        map_xy = torch.where(torch.rand(n, generator=g) < 0.1, torch.randint(0, n, (n,), generator=g), map_xy)
        map_yx = torch.where(torch.rand(n, generator=g) < 0.1, torch.randint(0, n, (n,), generator=g), map_yx)
        x_k, y_k = torch.randn(n, 3, generator=g), torch.randn(n, 3, generator=g)
        C, tau = updated.solve(x_k, y_k, map_xy, map_yx, k)
        C0, tau0 = solve_deformation_hard(phi_x[:, :k], phi_y[:, :k], x_k, y_k, map_xy, map_yx, 1e-6, weights)
        assert float((C - C0).abs().max()) < 1e-4 * float(C0.abs().max())
        assert float((tau - tau0).abs().max()) < 1e-4 * float(tau0.abs().max())
    with pytest.raises(ValueError, match="must not decrease"):
        updated.solve(x_k, y_k, map_xy, map_yx, 100)


def test_weights_round_trip_and_version_check(tmp_path):
    import torch

    from ds_registration.matching.weights import WEIGHTS_FORMAT, load_weights

    model = SpectralConvFeatures(352, 8, 4, 2.5e4)
    save_weights(model, tmp_path / "w.pt", note="test")
    again = load_weights(tmp_path / "w.pt", expected={"out_channels": 8})
    for name, value in model.state_dict().items():
        assert torch.equal(again.state_dict()[name], value)
    blob = torch.load(tmp_path / "w.pt", weights_only=True)
    blob["format"] = WEIGHTS_FORMAT + 1
    torch.save(blob, tmp_path / "future.pt")
    with pytest.raises(WeightsError, match="format"):
        load_weights(tmp_path / "future.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="not a readable weights file"):
        load_weights(tmp_path / "junk.pt")


def test_prepared_shapes_with_too_few_eigenpairs_are_refused(blob):
    from ds_registration import preprocess

    v, f = blob
    few = preprocess((v, f), {"preprocess": {"num_eigenpairs": 60}, "features": {"num_eigenpairs": 50}, "refinement": {"k_max": 50}}, cache=False)
    with pytest.raises(ValueError, match="prepared with 60 eigenpairs"):
        registration_deep_shells(few, (v, f), config=CONFIG)


def test_rigid_init_places_the_source(blob):
    v, f = blob
    bent = synthetic.bend(v, angle=0.8)
    pose = np.eye(4)
    from scipy.spatial.transform import Rotation

    pose[:3, :3] = Rotation.from_rotvec([0.3, 1.9, -0.4]).as_matrix()
    moved = v @ pose[:3, :3]  # the source turned away (rows: R^T v); the pose R turns it back
    result = registration_deep_shells((moved, f), (bent, f), config=CONFIG, init=pose)
    assert mean_euclidean_error((bent, f), result.source_to_target, np.arange(len(v))) < 0.06
    # Without it the global stage finds the pose itself (candidate poses, run-off).
    found = registration_deep_shells((moved, f), (bent, f), config=CONFIG)
    assert mean_euclidean_error((bent, f), found.source_to_target, np.arange(len(v))) < 0.06
    aligned_only = {**CONFIG, "matching": {"rigid_alignment": "none"}}  # assuming aligned poses, the turn is not undone
    lost = registration_deep_shells((moved, f), (bent, f), config=aligned_only, weights=None)
    assert mean_euclidean_error((bent, f), lost.source_to_target, np.arange(len(v))) > 0.1
    with pytest.raises(ValueError, match="rigid transform"):
        registration_deep_shells((v, f), (bent, f), config=CONFIG, init=np.diag([2.0, 2.0, 2.0, 1.0]))


def test_warm_start_from_approximate_pairs(blob):
    v, f = blob
    bent = synthetic.bend(v, angle=0.8)
    # A warm start as tracking gives it: pairs from a slightly different (previous) deformation.
    previous = synthetic.bend(v, angle=0.6)
    import scipy.spatial

    _, pairs = scipy.spatial.cKDTree(bent).query(previous)
    result = registration_deep_shells((v, f), (bent, f), config=CONFIG, init_correspondence=pairs)
    assert "init_selection" not in result.timings and "warm_start" in result.timings
    assert mean_euclidean_error((bent, f), result.source_to_target, np.arange(len(v))) < 0.06
    with pytest.raises(ValueError, match="init_correspondence must be"):
        registration_deep_shells((v, f), (bent, f), config=CONFIG, init_correspondence=pairs[:-1])
    with pytest.raises(ValueError, match="target ids outside"):
        registration_deep_shells((v, f), (bent, f), config=CONFIG, init_correspondence=pairs + len(v))


def test_a_target_resampled_for_another_race_refines_as_a_fresh_one(blob):
    # The refinement caches the target's side of every level on the shape; a copy with another OT sample shares
    # it, and a target moved to new vertices must not reuse it.
    import torch

    from ds_registration.config import load_config
    from ds_registration.geometry.preprocess import preprocess
    from ds_registration.matching.inputs import resampled_shape, spectral_shape
    from ds_registration.matching.shells import refine_hard

    v, f = blob
    cfg = load_config(CONFIG)
    moved = v @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T * 1.1
    px, py = preprocess((v, f), cfg), preprocess((moved, f), cfg)
    x, y = spectral_shape(px, 40, 10**6, 0), spectral_shape(py, 40, 10**6, 1)
    rng = np.random.default_rng(0)
    start = torch.as_tensor(rng.integers(0, len(v), len(v))), torch.as_tensor(rng.integers(0, len(v), len(v)))
    schedule = [6, 10, 20, 30]

    def refined(target):
        return refine_hard(x, target, *start, schedule, exact_search_max_k=6, local_candidates=8)

    fresh = refined(spectral_shape(py, 40, 10**6, 1))
    first = refined(y)
    again = refined(resampled_shape(y, py, 50, 1))
    assert any(name.startswith("target_level_") for name in y._derived)
    for other in (first, again):
        np.testing.assert_array_equal(other.map_xy, fresh.map_xy)
        np.testing.assert_array_equal(other.map_yx, fresh.map_yx)
    y.vertices = y.vertices * 2.0  # another tensor: the cached levels are stale
    doubled = spectral_shape(py, 40, 10**6, 1)
    doubled.vertices = doubled.vertices * 2.0
    np.testing.assert_allclose(refined(y).tau, refined(doubled).tau)
