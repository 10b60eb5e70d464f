"""Tests of the shipped rigged body template and its linear-blend-skinning poses (fast, numpy only)."""

from importlib import resources

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ds_registration.assets.template import (
    HumanTemplate,
    forward_kinematics,
    load_human_template,
    pose_template,
    random_pose,
    rotation_matrix,
    walk_cycle_pose,
)


@pytest.fixture(scope="module")
def tpl() -> HumanTemplate:
    return load_human_template()


def _edges(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _edge_lengths(vertices, edges):
    return np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)


def _joint(tpl, g, name):
    return g[tpl.bone_index(name), :3, 3]


# ----------------------------------------------------------------------------------------------
# Shipped data
# ----------------------------------------------------------------------------------------------
def test_package_data_small_and_licensed():
    data = resources.files("ds_registration.assets")
    npz = data.joinpath("human_template.npz").read_bytes()
    assert len(npz) < 2 * 1024 * 1024
    lic = data.joinpath("LICENSE_CC0.txt").read_text(encoding="utf-8")
    assert "CC0 1.0" in lic and "anny 0.6.2" in lic and "MakeHuman" in lic
    assert "build_template.py" in data.joinpath("README.md").read_text(encoding="utf-8")


def test_loads_and_is_cached_and_read_only(tpl):
    assert load_human_template() is tpl
    n = tpl.n_vertices
    assert 4000 <= n <= 6000
    assert tpl.vertices.shape == (n, 3) and tpl.faces.shape[1] == 3
    assert tpl.skin_indices.shape == tpl.skin_weights.shape == (n, 4)
    assert tpl.bone_rest.shape == (tpl.n_bones, 4, 4) and len(tpl.bone_parents) == tpl.n_bones
    assert tpl.walk_rotations.shape == (tpl.n_walk_frames, len(tpl.walk_bones), 4)
    assert tpl.n_walk_frames >= 10
    with pytest.raises(ValueError):
        tpl.vertices[0, 0] = 1.0
    # a human in metres, standing along +Y
    height = np.ptp(tpl.vertices[:, 1])
    assert 1.5 < height < 1.9
    assert np.ptp(tpl.vertices[:, 1]) > np.ptp(tpl.vertices[:, 2])


def test_skeleton_is_a_tree_in_order(tpl):
    parents = tpl.bone_parents
    assert (parents == -1).sum() == 1
    assert all(p < b for b, p in enumerate(parents) if p >= 0)  # parents before children
    r = tpl.bone_rest[:, :3, :3]
    assert np.allclose(np.einsum("bji,bjk->bik", r, r), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-5)
    assert np.allclose(tpl.bone_rest[:, :3, 3], tpl.bone_heads, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Mesh quality
# ----------------------------------------------------------------------------------------------
def test_one_connected_component(tpl):
    edges, _ = _edges(tpl.faces)
    n = tpl.n_vertices
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    n_comp, _ = connected_components(adj, directed=False)
    assert n_comp == 1
    assert np.array_equal(np.unique(tpl.faces), np.arange(n))  # no unreferenced vertex


def test_edge_manifold_closed_oriented(tpl):
    f = tpl.faces
    edges, counts = _edges(f)
    assert counts.max() <= 2  # edge-manifold
    assert (counts == 1).sum() == 0  # closed (no boundary loop)
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(half, axis=0)) == len(half)  # consistent orientation
    euler = tpl.n_vertices - len(edges) + len(f)
    assert euler == 2  # genus 0
    # outward normals: positive enclosed volume
    v = tpl.vertices[f]
    volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
    assert 0.03 < volume < 0.12  # m^3, a human body


def test_no_degenerate_faces(tpl):
    f = tpl.faces
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    p = tpl.vertices[f]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    assert area.min() > 1e-7
    angles = []
    for k in range(3):
        u = p[:, (k + 1) % 3] - p[:, k]
        w = p[:, (k + 2) % 3] - p[:, k]
        c = (u * w).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(w, axis=1)
        angles.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    angles = np.concatenate(angles)
    assert angles.min() > 8.0
    assert (angles < 20.0).mean() < 0.01


def test_skin_weights(tpl):
    w = tpl.skin_weights
    assert np.all(w >= 0)
    assert np.allclose(w.sum(1), 1.0, atol=1e-5)
    assert tpl.skin_indices.min() >= 0 and tpl.skin_indices.max() < tpl.n_bones
    assert np.all(np.diff(w, axis=1) <= 1e-7)  # sorted by decreasing weight


# ----------------------------------------------------------------------------------------------
# Posing
# ----------------------------------------------------------------------------------------------
def test_rest_pose_is_exact(tpl):
    for x in (pose_template(tpl), pose_template(tpl, {}),
              pose_template(tpl, {n: np.zeros(3) for n in tpl.bone_names}),
              pose_template(tpl, {n: np.eye(3) for n in tpl.bone_names}),
              pose_template(tpl, seed=None)):
        assert x.shape == tpl.vertices.shape
        assert np.abs(x - tpl.vertices).max() < 1e-6
    g = forward_kinematics(tpl)
    assert np.allclose(g, tpl.bone_rest, atol=1e-12)


def test_random_pose_is_noticeable_and_near_isometric(tpl):
    edges, _ = _edges(tpl.faces)
    l0 = _edge_lengths(tpl.vertices, edges)
    for seed in range(5):
        x = pose_template(tpl, seed=seed)
        assert np.all(np.isfinite(x))
        assert np.linalg.norm(x - tpl.vertices, axis=1).mean() > 0.01
        rel = np.abs(_edge_lengths(x, edges) / l0 - 1.0)
        assert np.median(rel) < 0.10
        assert np.percentile(rel, 90) < 0.10


def test_random_pose_deterministic(tpl):
    a = pose_template(tpl, seed=7)
    assert np.array_equal(a, pose_template(tpl, seed=7))
    assert np.array_equal(a, pose_template(tpl, seed=np.random.default_rng(7)))
    assert np.abs(a - pose_template(tpl, seed=8)).max() > 0.01
    ra, rb = random_pose(tpl, 3), random_pose(tpl, 3)
    assert ra.keys() == rb.keys() and all(np.array_equal(ra[k], rb[k]) for k in ra)
    assert not np.any(np.abs(pose_template(tpl, random_pose(tpl, 3, scale=0.0)) - tpl.vertices) > 1e-9)


def test_random_pose_limits(tpl):
    for seed in range(20):
        for name, r in random_pose(tpl, seed).items():
            angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
            assert angle <= 45.0, (name, angle)


def test_flexion_directions(tpl):
    """Positive local X bends the knee backwards and the elbow forwards (+Z is the front)."""
    g0 = forward_kinematics(tpl)
    for side in "LR":
        g = forward_kinematics(tpl, {f"lowerleg01.{side}": [0.5, 0.0, 0.0]})
        ankle0, ankle = _joint(tpl, g0, f"foot.{side}"), _joint(tpl, g, f"foot.{side}")
        assert ankle[2] - ankle0[2] < -0.05
        g = forward_kinematics(tpl, {f"lowerarm01.{side}": [0.5, 0.0, 0.0]})
        wrist0, wrist = _joint(tpl, g0, f"wrist.{side}"), _joint(tpl, g, f"wrist.{side}")
        assert wrist[2] - wrist0[2] > 0.03
    # random poses only flex knees and elbows (never hyperextend them)
    for seed in range(10):
        pose = random_pose(tpl, seed)
        for name in ("lowerleg01.L", "lowerleg01.R", "lowerarm01.L", "lowerarm01.R"):
            r = pose[name]
            assert r[2, 1] - r[1, 2] >= -1e-12  # rotation-vector x component >= 0


def test_random_hips_do_not_cross(tpl):
    """Hip adduction is limited (3 degrees): knees never move much towards the midline."""
    rest = forward_kinematics(tpl)
    for seed in range(20):
        g = forward_kinematics(tpl, random_pose(tpl, seed))
        for side in "LR":
            k0, k = _joint(tpl, rest, f"lowerleg01.{side}"), _joint(tpl, g, f"lowerleg01.{side}")
            assert abs(k[0]) > abs(k0[0]) - 0.03


def test_explicit_pose_forms_agree(tpl):
    rv = np.array([0.3, -0.2, 0.1])
    r = rotation_matrix(rv)
    angle = np.linalg.norm(rv)
    q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * rv / angle])
    a = pose_template(tpl, {"upperarm01.L": rv})
    assert np.allclose(a, pose_template(tpl, {"upperarm01.L": r}), atol=1e-12)
    assert np.allclose(a, pose_template(tpl, {"upperarm01.L": q}), atol=1e-12)
    moved = np.linalg.norm(a - tpl.vertices, axis=1) > 1e-6
    assert 0 < moved.sum() < tpl.n_vertices // 2  # only the arm (and its neighbourhood) moves
    shift = pose_template(tpl, translation=[0.1, 0.0, 0.0]) - tpl.vertices
    assert np.allclose(shift, [0.1, 0.0, 0.0], atol=1e-12)


def test_bad_arguments(tpl):
    with pytest.raises(ValueError):
        pose_template(tpl, frame=1.0, seed=1)
    with pytest.raises(ValueError):
        pose_template(tpl, {"head": [0.1, 0, 0]}, frame=2.0)
    with pytest.raises(KeyError):
        pose_template(tpl, {"no_such_bone": [0.1, 0, 0]})
    with pytest.raises(ValueError):
        pose_template(tpl, {"head": [1.0, 2.0]})
    with pytest.raises(ValueError):
        pose_template(tpl, frame=float("nan"))


# ----------------------------------------------------------------------------------------------
# Walk cycle
# ----------------------------------------------------------------------------------------------
def test_walk_frames_differ_and_are_smooth(tpl):
    t = tpl.n_walk_frames
    frames = {f: pose_template(tpl, frame=f) for f in np.arange(0.0, t + 6.0, 0.5)}
    for x in frames.values():
        assert np.all(np.isfinite(x))

    def dist(a, b):
        return np.linalg.norm(frames[a] - frames[b], axis=1).mean()

    assert dist(0.0, t / 4) > 0.05
    for f in np.arange(0.0, t, 2.5):
        assert dist(f, f + 0.5) < dist(f, f + 5.0)
        assert dist(f, f + 0.5) < 0.03  # under 3 cm of mean motion per half frame
    # the pose itself (without the root's travel) changes too
    g0, tau0 = walk_cycle_pose(tpl, 0.0)
    g1, tau1 = walk_cycle_pose(tpl, t / 2)
    still0 = pose_template(tpl, g0)
    still1 = pose_template(tpl, g1)
    assert np.linalg.norm(still0 - still1, axis=1).mean() > 0.02


def test_walk_cycle_loops_and_advances(tpl):
    t = tpl.n_walk_frames
    offset = tpl.walk_cycle_offset
    assert 0.3 < np.linalg.norm(offset) < 1.5 and offset[2] > 0.3  # walks forwards (+Z), level
    assert abs(offset[1]) < 1e-6
    for f in (0.0, 3.25, 17.5):
        a = pose_template(tpl, frame=f)
        assert np.allclose(pose_template(tpl, frame=f + t), a + offset, atol=1e-6)
        assert np.allclose(pose_template(tpl, frame=f - t), a - offset, atol=1e-6)
    # continuous across the wrap
    assert np.abs(pose_template(tpl, frame=t - 1e-4) - pose_template(tpl, frame=t)).max() < 1e-3


def test_walk_feet_on_the_ground(tpl):
    floor = tpl.vertices[:, 1].min()
    lows = np.array([pose_template(tpl, frame=f)[:, 1].min() for f in range(tpl.n_walk_frames)])
    assert np.abs(lows - floor).max() < 0.03  # one foot always (nearly) on the floor
    heights = np.array([np.ptp(pose_template(tpl, frame=f)[:, 1]) for f in range(0, tpl.n_walk_frames, 5)])
    assert np.all(heights > 1.4)  # upright
