"""The articulated fit: the CC0 body's limbs turned about their joints onto what one camera sees of it in another pose
(known ground truth: vertex i is vertex i)."""

import numpy as np
import pytest

from ds_registration.assets.template import load_human_template, pose_template
from ds_registration.geometry.shape import Shape, vertex_normals
from ds_registration.scan.articulated import LIMBS, articulated_fit, human_rig, pose_vertices, transfer_rig


@pytest.fixture(scope="module")
def body():
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    # The left arm raised above the shoulder, the right leg lifted forwards, both a little bent: far from the rest
    # pose's nearest points.
    posed = pose_template(template, {"upperarm01.L": [0.0, 0.0, 1.9], "lowerarm01.L": [0.4, 0.0, 0.0],
                                     "upperleg01.R": [-1.2, 0.0, 0.0], "lowerleg01.R": [0.4, 0.0, 0.0]})
    return template, v, f, posed


def test_the_rig_sums_the_skinning_into_parts_whose_joints_are_the_bones_heads(body):
    template, v, f, _ = body
    rig = human_rig()
    assert rig.weights.shape == (len(v), len(rig.names)) and np.allclose(rig.weights.sum(axis=1), 1.0)
    assert set(LIMBS) <= set(rig.names) and rig.parents[0] == -1 and (rig.parents[1:] < np.arange(1, len(rig.names))).all()
    elbow = rig.part("lowerarm.L")
    assert np.allclose(rig.joints[elbow], template.bone_heads[template.bone_index("lowerarm01.L")])
    # Carried onto the same body by the identity, the joints land at the seams: within 6 cm of the bones' heads (the
    # waist's and the hips' seams are oblique: 4-5 cm), the limbs' within 2 cm.
    carried = transfer_rig(rig, np.arange(len(v)), v, f)
    offset = np.linalg.norm(carried.joints - rig.joints, axis=1)
    assert offset[1:].max() < 0.06 and max(offset[rig.part(name)] for name in LIMBS if "arm" in name) < 0.02, offset
    # Posing with every part's transform the identity is the rest pose.
    assert np.allclose(pose_vertices(rig, v, np.tile(np.eye(4), (len(rig.names), 1, 1))), v)


def test_a_raised_arm_and_a_lifted_knee_are_reached_from_the_rest_pose(body):
    _, v, f, posed = body
    rig = human_rig()
    normals = vertex_normals(posed, f)
    # What a camera in front (+z) sees: the vertices facing it, with their normals.
    front = np.flatnonzero(normals[:, 2] > 0.2)
    scale = np.sqrt(Shape(v, f).area)
    fit = articulated_fit(rig, v, f, posed[front], normals[front], np.eye(3), np.zeros(3), sqrt_area=scale)
    error = np.linalg.norm(fit.vertices - posed, axis=1) / scale
    arm = rig.weights[:, [rig.part("upperarm.L"), rig.part("lowerarm.L")]].sum(axis=1) > 0.5
    leg = rig.weights[:, [rig.part("upperleg.R"), rig.part("lowerleg.R")]].sum(axis=1) > 0.5
    # The rest pose leaves them 20-60 % of sqrt(area) away; the fit within 7 % (measured 5.6 %: the turn about a limb's
    # own axis is not seen from one side, and the hand and foot have no part of their own), the body within 1 %.
    rest = np.linalg.norm(v - posed, axis=1) / scale
    assert np.median(rest[arm]) > 0.2 and np.median(rest[leg]) > 0.2
    assert np.median(error[arm]) < 0.07 and np.median(error[leg]) < 0.07, (np.median(error[arm]), np.median(error[leg]))
    assert np.median(error) < 0.01 and fit.cost < 0.05, (np.median(error), fit.cost)


def test_a_template_is_rigged_once_then_read_from_the_cache(body, tmp_path, monkeypatch):
    from ds_registration.config import load_config
    from ds_registration.matching.inputs import prepared_input
    import ds_registration.scan.articulated as articulated

    _, v, f, _ = body
    cfg = load_config({"cache": {"directory": str(tmp_path)}})
    template = prepared_input((v, f), cfg)
    monkeypatch.setattr(articulated, "_RIGS", {})
    rig = articulated.template_rig(template, cfg)
    # The CC0 body rigged through its own registration: its parts are the CC0 rig's, up to the map's stray vertices.
    assert rig is not None and np.mean(rig.weights.argmax(axis=1) == human_rig().weights.argmax(axis=1)) > 0.95
    monkeypatch.setattr(articulated, "_RIGS", {})  # a new process: only the cache remembers

    def no_registration(*args, **kwargs):
        raise AssertionError("rigged again instead of read from the cache")

    monkeypatch.setattr(articulated, "_rig_template", no_registration)
    again = articulated.template_rig(template, cfg)
    assert again.names == rig.names and np.allclose(again.weights, rig.weights) and np.allclose(again.joints, rig.joints)


@pytest.mark.parametrize("pose, limb, limit", [
    # The forearm folded up against the raised upper arm: turning the upper arm with the forearm as it hangs at rest
    # leaves the hand pointing away (measured 12.5 % of sqrt(area) off before the lower parts were aimed, 0.2 % after).
    ({"upperarm01.L": [0.0, 0.0, 1.2], "lowerarm01.L": [0.0, 0.0, 2.0]}, ("upperarm.L", "lowerarm.L"), 0.03),
    # The knee lifted and the shin folded back under it (30.6 % -> 9.0 %: the shin is half hidden behind the thigh).
    ({"upperleg01.R": [-1.6, 0.0, 0.0], "lowerleg01.R": [1.9, 0.0, 0.0]}, ("upperleg.R", "lowerleg.R"), 0.15),
], ids=["elbow folded", "knee folded"])
def test_a_folded_elbow_or_knee_is_reached_by_aiming_the_lower_part_too(pose, limb, limit):
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    posed = pose_template(template, pose)
    rig = human_rig()
    normals = vertex_normals(posed, f)
    front = np.flatnonzero(normals[:, 2] > 0.2)
    scale = np.sqrt(Shape(v, f).area)
    fit = articulated_fit(rig, v, f, posed[front], normals[front], np.eye(3), np.zeros(3), sqrt_area=scale)
    moved = rig.weights[:, [rig.part(name) for name in limb]].sum(axis=1) > 0.5
    rest = np.linalg.norm(v - posed, axis=1)[moved] / scale
    error = np.linalg.norm(fit.vertices - posed, axis=1)[moved] / scale
    assert np.median(rest) > 0.25 and np.median(error) < limit, (np.median(rest), np.median(error))


@pytest.mark.parametrize("offset", [0.15, 0.2])
def test_a_torso_slid_along_the_body_by_the_rigid_start_is_put_back(offset):
    # Arms raised above the head, the rigid start slid towards them along the body's long axis (as the rigid ICP does
    # when the template's head and hands explain the raised arms): measured 11-19 % of sqrt(area) off (median) without
    # the root's shifts, 0.2 % with them.
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    posed = pose_template(template, {"upperarm01.L": [0.0, 0.0, 2.6], "upperarm01.R": [0.0, 0.0, -2.6]})
    normals = vertex_normals(posed, f)
    front = np.flatnonzero(normals[:, 2] > 0.2)
    scale = np.sqrt(Shape(v, f).area)
    axis = np.linalg.svd(v - v.mean(axis=0), full_matrices=False)[2][0]
    fit = articulated_fit(human_rig(), v, f, posed[front], normals[front], np.eye(3), offset * scale * axis, sqrt_area=scale)
    error = np.linalg.norm(fit.vertices - posed, axis=1) / scale
    assert np.median(error) < 0.02 and fit.figures["root_shift"] != 0.0, (np.median(error), fit.figures["root_shift"])
