"""The global stage's choice of finalists: different basins race, one basin races once."""

import numpy as np
import pytest

from ds_registration.geometry.rigid import rotation_angle_deg
from ds_registration.matching.global_stage import GlobalChoice, Start, half_turns


def _start(name, angle_deg, xyz_weight, cost, sample_map):
    a = np.radians(angle_deg)
    rotation = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return Start(name, rotation, np.zeros(3), xyz_weight, initial_feature_cost=cost, feature_cost=cost, sample_map=sample_map)


def test_agreeing_maps_from_different_poses_both_race():
    """Subsample maps follow the descriptors more than the pose (measured: 71 % agreement between starts 75°
    apart that ended at 18.0 and 1.9): only starts of one kind, one pose and one map are one basin."""
    base = np.arange(100)
    mostly = base.copy()
    mostly[:20] = 0  # agrees on 80 %
    intrinsic = _start("intrinsic", 0, 0.0, 0.10, base)
    given = _start("as_given", 0, 0.5, 0.11, base)
    near = _start("features", 10, 0.5, 0.12, mostly)  # 10° from as_given, same map: same basin
    far = _start("features+turn", 75, 0.5, 0.13, mostly)  # 75° away: its own basin
    pruned = _start("upside_down", 180, 0.5, 0.5, None)
    choice = GlobalChoice(intrinsic, [given, near, far, intrinsic, pruned])
    assert [s.name for s in choice.finalists(4)] == ["intrinsic", "as_given", "features+turn"]
    assert [s.name for s in choice.finalists(2)] == ["intrinsic", "as_given"]
    assert [s.name for s in choice.finalists(4, same_pose_deg=5.0)] == ["intrinsic", "as_given", "features", "features+turn"]


def test_half_turns_are_half_turns_about_the_principal_axes():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 3)) * np.array([3.0, 2.0, 1.0])
    turns = half_turns(points, np.ones(len(points)))
    assert [name for name, _, _ in turns] == ["turn_minor", "turn_middle", "turn_major"]
    for _, rotation, _ in turns:
        assert np.allclose(rotation @ rotation.T, np.eye(3)) and np.isclose(np.linalg.det(rotation), 1.0)
        assert np.isclose(rotation_angle_deg(rotation), 180.0)
    major = turns[2][1]
    assert np.allclose(np.abs(major @ np.array([1.0, 0, 0])), [1.0, 0, 0], atol=0.1)  # the long axis stays put


def test_a_shape_in_another_meshing_and_pose_is_matched_across_triangulations(shared_data):
    # FAUST test shape 080 in the original 6890-vertex SMPL mesh, turned at random, onto FAUST_r 084 (5k vertices,
    # another triangulation): measured 0.98 (tools/meshing_bench.py); a wrong basin gives 10 and more.
    from ds_registration.evaluation import metrics
    from ds_registration.evaluation.datasets import FaustR
    from ds_registration.evaluation.synthetic import random_rotation
    from ds_registration.geometry.io import read_mesh
    from ds_registration.matching.registration import registration_deep_shells

    original = shared_data / "FAUST_original_sample" / "off_gz" / "tr_reg_080.off.gz"
    if not original.is_file():
        pytest.skip("FAUST_original_sample not available")
    va, fa = read_mesh(original)
    faust_r = FaustR(shared_data)
    vb, fb = faust_r.shape(84)
    result = registration_deep_shells((va @ random_rotation(80084).T, fa), (vb, fb))
    error = 100 * metrics.geodesic_error(vb, fb, result.source_to_target[faust_r.template_points()], faust_r.gt(84)).mean()
    assert error < 2.0, error
    assert result.quality.ok, result.quality.reasons
