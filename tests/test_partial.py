"""Partial scans: detection by the scan mesh's vector area, and the complete CC0 template registered onto what
one or two adjacent depth cameras see of the same body in another pose (known ground truth: vertex i is vertex i)."""

import numpy as np
import pytest
import scipy.spatial

from ds_registration.assets.template import load_human_template, pose_template
from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.evaluation.synthetic import random_rotation
from ds_registration.geometry.shape import Shape
from ds_registration.scan.meshing import mesh_point_cloud
from ds_registration.scan.partial import FROM_SCRATCH, PARTIAL_RATIO, deformed_feature_cost, vector_area_ratio
from ds_registration.scan.pipeline import register_scan_to_template


def test_vector_area_ratio_is_zero_for_closed_and_large_for_one_sided_surfaces():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3)
    assert vector_area_ratio(sphere.vertices, sphere.faces) < 1e-9
    front = sphere.faces[sphere.vertices[sphere.faces].mean(axis=1)[:, 2] > 0]
    assert vector_area_ratio(sphere.vertices, front) == pytest.approx(0.5, abs=0.03)  # a hemisphere: pi r^2 / 2 pi r^2
    assert vector_area_ratio(sphere.vertices, front[:0]) == 0.0


def _posed_ring(pose_seed: int):
    """The CC0 body in random pose ``pose_seed``, turned and moved, seen by a ring of eight cameras."""
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    rotation = random_rotation(21)
    posed = (pose_template(template, seed=pose_seed) - v.mean(0)) @ rotation.T + np.array([0.2, -0.1, 0.4])
    ring = simulate_scan(posed, f, n_cameras=8, seed=3, up=tuple(rotation[:, 1]), target_points=None,
                         resolution=(320, 240), outlier_fraction=0.0)
    return v, f, posed, ring


@pytest.fixture(scope="module")
def ring_scan():
    return _posed_ring(3)


def _views(ring, cameras, count, seed=0):
    hit = np.flatnonzero(np.isin(ring.camera_index, cameras))
    keep = np.random.default_rng(seed).choice(hit, size=min(count, hit.size), replace=False)
    return keep


def test_complete_and_partial_scan_meshes_are_told_apart(ring_scan):
    _, _, _, ring = ring_scan
    ratios = {}
    for name, cameras in (("complete", tuple(range(8))), ("two views", (0, 1))):
        keep = _views(ring, cameras, 30_000)
        mesh = mesh_point_cloud(ring.points[keep], ring.normals[keep], seed=0)
        ratios[name] = vector_area_ratio(mesh.vertices, mesh.faces)
    assert ratios["complete"] < 0.1 < PARTIAL_RATIO < 0.4 < ratios["two views"]


@pytest.mark.parametrize("cameras", [(0, 1), (0,), (4,)])
def test_partial_scan_is_right_on_the_seen_part_or_flagged(ring_scan, cameras):
    v, f, posed, ring = ring_scan
    keep = _views(ring, cameras, 30_000)
    points = ring.points[keep]
    clean = ring.surface_points(posed, f)[keep]
    result = register_scan_to_template(points, (v, f), camera_locations=ring.camera_locations[list(cameras)])
    assert result.quality["partial"] and result.observed is not None
    scale = np.sqrt(Shape(posed, f).area)
    seen = scipy.spatial.cKDTree(clean).query(posed)[0] < 0.01 * scale
    error = 100 * np.linalg.norm(points[result.template_to_scan_point[seen]] - posed[seen], axis=1) / scale
    # Trust: a result the verdict passes is in the right basin (measured 2.6-4.9 on these views; a wrong one is > 10);
    # two adjacent views of this body must pass, within the 4.0.
    assert error.mean() < 6.0 or not result.quality["ok"], (error.mean(), result.quality["warnings"])
    if len(cameras) == 2:
        assert result.quality["ok"] and error.mean() < 4.0, (error.mean(), result.quality["warnings"])
    # Observed vertices are mostly really seen, and most seen vertices are observed, where the verdict passes (the one
    # camera in front, 0: flagged "ambiguous pose", its finalists turned round from each other within 2 %, the
    # articulated start taking the wrong one; docs/partial.md, sessions 24-25).
    if result.quality["ok"]:
        assert np.mean(seen[result.observed]) > 0.7 and np.mean(result.observed[seen]) > 0.6
    # The complete deformed template stays whole where no camera looks, near where the body really is (the front
    # camera's view, wrong and flagged, measured 5.4 % before the completion left folded limbs at the fit's place, 0.4 %
    # after; session 25).
    assert result.quality["stretched_edge_fraction"] < 0.03
    if result.quality["ok"]:
        unseen = ~seen
        assert 100 * np.median(np.linalg.norm(result.deformed_template_vertices[unseen] - posed[unseen], axis=1)) / scale < 8.0


def test_a_body_cut_in_half_by_a_plane_takes_the_partial_path_and_is_right_on_its_half():
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    rotation = random_rotation(31)
    posed = (pose_template(template, seed=5) - v.mean(0)) @ rotation.T
    side = posed @ rotation[:, 0]  # the body's left-right axis, turned with it
    kept_faces = f[(side > np.median(side))[f].all(axis=1)]
    used = np.unique(kept_faces)
    index = np.full(len(posed), -1)
    index[used] = np.arange(len(used))
    result = register_scan_to_template((posed[used], index[kept_faces]), (v, f))
    assert result.quality["partial"] and result.quality["view_vector_area_ratio"] > PARTIAL_RATIO
    scale = np.sqrt(Shape(posed, f).area)
    error = 100 * np.linalg.norm(result.scan_mesh.vertices[result.template_to_scan_vertex[used]] - posed[used], axis=1) / scale
    assert result.quality["ok"] and error.mean() < 4.0, (error.mean(), result.quality["warnings"])
    assert result.quality["stretched_edge_fraction"] < 0.03


def test_a_fit_turned_round_is_told_by_the_deformed_templates_descriptors(ring_scan):
    # One camera's view fitted from the body's true pose and from that pose turned by 180 degrees about the vertical
    # (front onto back): the turned fit still lies on the points, but the template's chest now has the shape of a back.
    from ds_registration.config import load_config
    from ds_registration.matching.basis_icp import prepare_frame, warm_fit
    from ds_registration.matching.inputs import prepared_input
    from ds_registration.matching.registration import feature_model
    from ds_registration.matching.template_basis import WarmState, template_basis

    v, f, posed, ring = ring_scan
    cfg = load_config(None)
    prepared = prepared_input((v, f), cfg)
    basis = template_basis(prepared)
    keep = _views(ring, (0,), 20_000)
    frame = prepare_frame(basis, ring.points[keep], None, FROM_SCRATCH, camera_locations=ring.camera_locations[[0]])
    model, _ = feature_model("shipped", cfg, None, None)
    scale = np.sqrt(Shape(posed, f).area)
    costs, errors = [], []
    for turn in (0.0, np.pi):
        c, s = np.cos(turn), np.sin(turn)
        rotation = random_rotation(21) @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # the fixture's pose, turned
        start = WarmState(rotation, posed.mean(0) - rotation @ v.mean(0), np.zeros((8, 3)))
        fit = warm_fit(basis, frame, start, FROM_SCRATCH)
        costs.append(deformed_feature_cost(prepared, fit.vertices, model, cfg))
        errors.append(100 * np.median(np.linalg.norm(fit.vertices - posed, axis=1)) / scale)
    assert errors[0] < 5.0 < 20.0 < errors[1], errors
    # The turned fit explains 95 % of the points and is not torn: only its descriptors tell (measured 0.08 against 0.21).
    assert costs[0] < cfg.quality.max_partial_feature_cost < costs[1] and costs[1] > 2 * costs[0], costs


def test_register_command_writes_the_observed_vertices_of_a_partial_scan(ring_scan, tmp_path):
    import json

    from ds_registration.cli import main
    from ds_registration.geometry.io import write_mesh

    v, f, _, ring = ring_scan
    keep = _views(ring, (0, 1), 20_000)
    np.save(tmp_path / "scan.npy", ring.points[keep])
    write_mesh(tmp_path / "template.ply", v, f)
    cameras = [str(x) for c in ring.camera_locations[[0, 1]] for x in ("--camera", *map(str, c))]
    code = main(["-q", "register", str(tmp_path / "scan.npy"), str(tmp_path / "template.ply"), "-o", str(tmp_path / "out"), *cameras])
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    observed = np.load(tmp_path / "out" / "correspondences.npz")["observed"]
    assert result["quality"]["partial"] and observed.shape == (len(v),) and 0.2 < observed.mean() < 0.7
    assert code == (0 if result["quality"]["ok"] else 3)
    # --partial never: the complete path (written, or refused for too little overlap), no observed set
    code = main(["-q", "register", str(tmp_path / "scan.npy"), str(tmp_path / "template.ply"), "-o", str(tmp_path / "full"),
                 "--partial", "never", *cameras])
    if (tmp_path / "full").exists():
        assert "observed" not in np.load(tmp_path / "full" / "correspondences.npz")
        assert not json.loads((tmp_path / "full" / "result.json").read_text())["quality"].get("partial", False)
    else:
        assert code == 2


def test_an_upper_body_is_told_partial_by_its_coverage_of_the_template():
    # Cut at the waist, a body is two-sided (low vector-area ratio), so only its coverage of the rigidly aligned template
    # says that it is partial; the complete path would refuse it for too little overlap.
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    rotation = random_rotation(32)
    posed = (pose_template(template, seed=6) - v.mean(0)) @ rotation.T
    up = posed @ rotation[:, 1]
    kept_faces = f[(up > np.median(up))[f].all(axis=1)]
    used = np.unique(kept_faces)
    index = np.full(len(posed), -1)
    index[used] = np.arange(len(used))
    result = register_scan_to_template((posed[used], index[kept_faces]), (v, f))
    q = result.quality
    assert q["partial"] and q["view_vector_area_ratio"] < PARTIAL_RATIO and "coverage" in q["partial_reason"], q
    scale = np.sqrt(Shape(posed, f).area)
    error = 100 * np.linalg.norm(result.scan_mesh.vertices[result.template_to_scan_vertex[used]] - posed[used], axis=1) / scale
    # Measured: 19.1, flagged (the arms, in another pose than the template's, are not pulled onto the scan; plane-cut
    # upper bodies are the partial path's hardest case, docs/partial.md). A result that passes must be right.
    assert error.mean() < 6.0 or not q["ok"], (error.mean(), q["warnings"])
    assert result.observed is not None and result.observed.shape == (len(v),)


def test_the_finalists_read_a_one_camera_view_both_ways_round():
    # A body seen from one side reads almost as well turned round. Of this view's 64 rigid starts, the best three at
    # least 30 degrees apart all turn the template's front towards the camera (measured: 12, 32 and 158 degrees from
    # the truth); the finalists must hold the other reading too.
    from ds_registration.config import load_config
    from ds_registration.matching.inputs import prepared_input
    from ds_registration.matching.template_basis import template_basis
    from ds_registration.scan.articulated import human_rig
    from ds_registration.scan.partial import partial_starts

    v, f, _, ring = _posed_ring(11)
    points = ring.points[_views(ring, (4,), 20_000)]
    basis = template_basis(prepared_input((v, f), load_config(None)))
    rig = human_rig()
    forward = rig.forward()
    view = ring.camera_locations[4] - points.mean(0)
    sides = [[bool((s.rotation @ forward) @ view > 0) for s in partial_starts(basis, points, finalists=3, facing=facing)]
             for facing in (None, (forward, view))]
    assert sides[0] == [True, True, True] and sides[1] == [True, True, True, False], sides
