"""Training shapes turned into one pose first (learning/poses.py): accuracy on a body turned by known rotations,
the poses kept with the run and read back on resume, bad pose files refused."""

import json

import numpy as np
import pytest

from ds_registration import preprocess
from ds_registration.assets.template import load_human_template, pose_template, random_pose, rotation_matrix
from ds_registration.geometry.rigid import rotation_angle_deg, weighted_kabsch
from ds_registration.learning.poses import TrainingPoses, common_poses, load_or_align_poses


@pytest.fixture(scope="module")
def turned_bodies():
    """The CC0 body as it is, and in two other poses turned 150° and 100° about tilted axes (known rotations)."""
    template = load_human_template()
    f = np.asarray(template.faces)
    turns = [np.eye(3), rotation_matrix([0.4, 2.5, 0.9]), rotation_matrix([-1.2, 0.3, 1.1])]
    shapes = [np.asarray(template.vertices)] + [pose_template(template, random_pose(template, seed)) for seed in (1, 2)]
    return [(v @ r.T, f) for v, r in zip(shapes, turns)], turns


def test_every_shape_is_turned_back_onto_the_reference_pose(turned_bodies):
    meshes, turns = turned_bodies
    assert rotation_angle_deg(turns[1]) > 140 and rotation_angle_deg(turns[2]) > 90
    prepared = [preprocess(m) for m in meshes]
    poses = common_poses(prepared, ["a", "b", "c"], progress=False)
    assert poses.reference == 0 and np.allclose(poses.rotations[0], np.eye(3))
    for (v, _), rotation in zip(meshes[1:], poses.rotations[1:]):
        # the best rotation with the true correspondence (posing keeps the vertex order): the turn, less the limbs' pull
        ideal, _ = weighted_kabsch(v, meshes[0][0], np.ones(len(v)))
        assert rotation_angle_deg(ideal) > 90
        assert rotation_angle_deg(rotation @ ideal.T) < 5.0
    assert all(poses.ok)


def test_poses_are_kept_with_the_run_and_read_back(turned_bodies, tmp_path, monkeypatch):
    from ds_registration.learning import poses as poses_module

    meshes, _ = turned_bodies
    prepared = [preprocess(m) for m in meshes[:2]]
    path = tmp_path / "poses.json"
    first = load_or_align_poses(path, prepared, ["a", "b"], progress=False)
    blob = json.loads(path.read_text())
    assert blob["names"] == ["a", "b"] and len(blob["rotations"]) == 2 and blob["angles_deg"][0] == 0.0

    def no_alignment(*args, **kwargs):
        raise AssertionError("the poses of these shapes are in the run folder: nothing to register")

    monkeypatch.setattr(poses_module, "common_poses", no_alignment)
    again = load_or_align_poses(path, prepared, ["a", "b"], progress=False)
    np.testing.assert_allclose(again.rotations[1], first.rotations[1])
    with pytest.raises(AssertionError, match="nothing to register"):  # other shapes: aligned again
        load_or_align_poses(path, prepared, ["a", "x"], progress=False)


def test_a_pose_file_that_is_not_rotations_is_refused():
    good = TrainingPoses(names=["a", "b"], rotations=[np.eye(3), rotation_matrix([0.0, 1.0, 0.0])], reference=0,
                         ok=[True, True]).to_json()
    assert TrainingPoses.from_json(good).names == ["a", "b"]
    with pytest.raises(ValueError, match="orthonormal 3x3"):
        TrainingPoses.from_json({**good, "rotations": [np.eye(3).tolist(), (2 * np.eye(3)).tolist()]})
    with pytest.raises(ValueError, match="another format"):
        TrainingPoses.from_json({**good, "format": 99})
