import numpy as np
import pytest

from ds_registration.geometry.remesh import (
    RemeshError,
    mesh_quality,
    remesh,
    repair_mesh,
    sampling_irregularity,
    transfer_map,
    triangle_angles,
)
from ds_registration.evaluation.synthetic import blob, refine_region


def sliver_mesh(subdivisions=3):
    """A blob whose every face is split at a point next to its first edge: mostly slivers."""
    v, f = blob(subdivisions)
    p = 0.49 * v[f[:, 0]] + 0.49 * v[f[:, 1]] + 0.02 * v[f[:, 2]]
    c = v.shape[0] + np.arange(f.shape[0])
    faces = np.vstack([np.c_[f[:, 0], f[:, 1], c], np.c_[f[:, 1], f[:, 2], c], np.c_[f[:, 2], f[:, 0], c]])
    return np.vstack([v, p]), faces


def surface_distance(points, vertices, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def remeshed_blob():
    v, f = blob(5)
    return v, f, remesh(v, f, 2000)


def test_hits_target_single_closed_manifold_component(remeshed_blob):
    v, f, (rv, rf) = remeshed_blob
    q = mesh_quality(rv, rf)
    assert abs(q["n_vertices"] - 2000) <= 200
    assert q["n_vertices"] == rv.shape[0]  # no unreferenced vertex
    assert q["components"] == 1
    assert q["non_manifold_edges"] == 0
    assert q["watertight"]  # a closed input stays closed
    assert q["n_vertices"] - (q["n_faces"] * 3 // 2) + q["n_faces"] == 2  # still a sphere
    assert q["min_angle"] > 20 and q["pct_angles_below_20"] == 0
    assert rv.dtype == np.float64 and rf.dtype == np.int64


def test_stays_on_the_input_surface(remeshed_blob):
    v, f, (rv, rf) = remeshed_blob
    size = np.linalg.norm(np.ptp(v, axis=0))
    assert surface_distance(rv, v, f).max() < 2e-3 * size
    assert surface_distance(v, rv, rf).max() < 1e-2 * size  # and covers all of it


def test_output_is_evenly_sampled(remeshed_blob):
    _, _, (rv, rf) = remeshed_blob
    assert sampling_irregularity(rv, rf) < 2.0


def test_default_target_is_5000():
    v, f = blob(5)
    rv, rf = remesh(v, f)
    assert abs(rv.shape[0] - 5000) <= 500
    assert mesh_quality(rv, rf)["watertight"]


def test_improves_a_sliver_rich_mesh():
    v, f = sliver_mesh(3)
    before = mesh_quality(v, f)
    rv, rf = remesh(v, f, 1000)
    after = mesh_quality(rv, rf)
    assert before["pct_angles_below_20"] > 20
    assert after["min_angle"] > 5 * before["min_angle"]
    assert after["pct_angles_below_20"] < 0.1 * before["pct_angles_below_20"]
    assert after["components"] == 1 and after["non_manifold_edges"] == 0
    assert abs(after["n_vertices"] - 1000) <= 100


def test_coarse_input_is_refined_to_the_target():
    v, f = blob(2)  # 162 vertices
    rv, rf = remesh(v, f, 1000)
    assert abs(rv.shape[0] - 1000) <= 100
    assert mesh_quality(rv, rf)["watertight"]


def test_open_surface_keeps_a_boundary():
    v, f = blob(4)
    half = f[v[f].mean(axis=1)[:, 0] > 0]
    rv, rf = remesh(v, half, 800)
    q = mesh_quality(rv, rf)
    assert abs(q["n_vertices"] - 800) <= 80
    assert q["boundary_edges"] > 0 and q["non_manifold_edges"] == 0 and q["components"] == 1
    assert q["min_angle"] > 5


def test_deterministic_and_seed_independent():
    v, f = blob(4)
    a = remesh(v, f, 600, seed=0)
    b = remesh(v, f, 600, seed=5)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_open3d_decimator():
    v, f = blob(4)
    rv, rf = remesh(v, f, 600, decimator="open3d")
    q = mesh_quality(rv, rf)
    assert abs(q["n_vertices"] - 600) <= 60 and q["watertight"] and q["min_angle"] > 10


def test_largest_component_is_kept():
    v1, f1 = blob(4)
    v2, f2 = blob(2, seed=3)
    v = np.vstack([v1, 0.2 * v2 + 10.0])
    f = np.vstack([f1, f2 + v1.shape[0]])
    rv, rf = remesh(v, f, 500)
    assert mesh_quality(rv, rf)["components"] == 1
    assert rv[:, 0].max() < 5.0


def test_translated_far_from_origin():
    v, f = blob(4)
    rv, rf = remesh(v + 1e4, f, 500)
    assert surface_distance(rv - 1e4, v, f).max() < 1e-2


def test_errors_are_named():
    v, f = blob(2)
    with pytest.raises(RemeshError, match="non-empty"):
        remesh(np.zeros((0, 3)), f)
    bad = v.copy()
    bad[3] = np.nan
    with pytest.raises(RemeshError, match="NaN"):
        remesh(bad, f)
    with pytest.raises(RemeshError, match="out of range"):
        remesh(v, f + 1000)
    with pytest.raises(RemeshError, match="target_vertices"):
        remesh(v, f, 2)
    with pytest.raises(RemeshError, match="decimator"):
        remesh(v, f, 100, decimator="magic")
    assert issubclass(RemeshError, ValueError)


def test_repair_removes_non_manifold_edges():
    v, f = blob(2)
    # A fin: an extra triangle on edge (f[0, 0], f[0, 1]) makes it non-manifold.
    fin_tip = v[f[0, :2]].mean(axis=0) * 1.5
    v2 = np.vstack([v, fin_tip])
    f2 = np.vstack([f, [[f[0, 0], f[0, 1], v.shape[0]]]])
    assert mesh_quality(v2, f2)["non_manifold_edges"] == 1
    rv, rf = repair_mesh(v2, f2)
    q = mesh_quality(rv, rf)
    assert q["non_manifold_edges"] == 0 and q["components"] == 1


def test_transfer_map_identity_and_closeness(remeshed_blob):
    v, f, (rv, rf) = remeshed_blob
    assert np.array_equal(transfer_map(v, v, f), np.arange(v.shape[0]))
    mapping = transfer_map(v, rv, rf)
    assert mapping.shape == (v.shape[0],) and mapping.dtype == np.int64
    edge = np.linalg.norm(rv[rf[:, 0]] - rv[rf[:, 1]], axis=1).mean()
    assert np.linalg.norm(rv[mapping] - v, axis=1).max() < edge
    assert np.unique(mapping).size > 0.95 * rv.shape[0]  # nearly every remeshed vertex is used


def test_transfer_map_errors():
    v, f = blob(2)
    with pytest.raises(RemeshError, match="out of range"):
        transfer_map(v, v, f + 500)
    with pytest.raises(RemeshError, match="non-empty"):
        transfer_map(np.zeros((0, 3)), v, f)


def test_sampling_irregularity():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4)
    assert sampling_irregularity(sphere.vertices, sphere.faces) < 1.5
    assert sampling_irregularity(*refine_region(*blob(3), rounds=1)) > 3.0
    with pytest.raises(RemeshError):
        sampling_irregularity(np.zeros((0, 3)), np.zeros((0, 3), int))


def test_triangle_angles_sum_to_180():
    v, f = blob(2)
    assert np.allclose(triangle_angles(v, f).sum(axis=1), 180.0)
