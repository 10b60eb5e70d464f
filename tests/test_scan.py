import numpy as np
import pytest

from ds_registration.geometry.remesh import mesh_quality
from ds_registration.scan.meshing import ScanError, ScanMesh, mesh_point_cloud
from ds_registration.scan.prealign import rigid_prealign
from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.evaluation.synthetic import blob, random_rotation


def surface_distance(points, vertices, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def truth():
    return blob(5)


@pytest.fixture(scope="module")
def scan(truth):
    return simulate_scan(*truth, target_points=40_000, seed=0)


@pytest.fixture(scope="module")
def meshed(scan):
    # Normals estimated and oriented without cameras: the hardest path.
    return mesh_point_cloud(scan.points, depth=7, target_vertices=2000)


def test_mesh_is_one_clean_component_near_target(meshed):
    assert isinstance(meshed, ScanMesh)
    q = mesh_quality(meshed.vertices, meshed.faces)
    assert abs(q["n_vertices"] - 2000) <= 200
    assert q["components"] == 1 and q["non_manifold_edges"] == 0
    # Watertight-ish: only the small holes where the density trim opened the unseen parts.
    assert q["boundary_edges"] < 0.05 * q["n_faces"]
    assert q["min_angle"] > 5 and q["pct_angles_below_20"] < 1.0
    assert meshed.densities.shape == (q["n_vertices"],)


def test_mesh_matches_the_true_surface(truth, meshed):
    v, f = truth
    size = np.linalg.norm(np.ptp(v, axis=0))
    to_truth = surface_distance(meshed.vertices, v, f)
    assert to_truth.mean() < 2e-3 * size and to_truth.max() < 2e-2 * size
    to_mesh = surface_distance(v, meshed.vertices, meshed.faces)
    # Covers the object except where the cameras saw nothing and the density trim opened a hole.
    assert np.percentile(to_mesh, 90) < 5e-3 * size


def test_report_has_counts_and_stage_times(meshed):
    counts, seconds = meshed.report["counts"], meshed.report["seconds"]
    assert counts["input_points"] == 40_000
    assert counts["after_outlier_removal"] < 40_000  # the simulated outliers go
    assert counts["vertices"] == meshed.n_vertices
    for stage in ("validate", "outliers", "downsample", "normals", "poisson", "trim", "repair", "remesh", "total"):
        assert seconds[stage] >= 0
    assert meshed.report["parameters"]["orientation"] == "consistent tangent planes"


def test_camera_oriented_and_given_normals(truth):
    v, f = truth
    s = simulate_scan(v, f, target_points=15_000, seed=1)
    size = np.linalg.norm(np.ptp(v, axis=0))
    for kwargs in ({"camera_locations": s.camera_locations}, {"normals": s.normals, "density_quantile": 0.0}):
        m = mesh_point_cloud(s.points, depth=6, target_vertices=800, **kwargs)
        q = mesh_quality(m.vertices, m.faces)
        assert q["components"] == 1 and abs(q["n_vertices"] - 800) <= 80
        assert surface_distance(m.vertices, v, f).max() < 3e-2 * size
    assert q["watertight"]  # no density trim: Poisson's closed surface survives


def test_large_cloud_is_downsampled(truth):
    s = simulate_scan(*truth, target_points=30_000, seed=2)
    m = mesh_point_cloud(s.points, s.normals, depth=6, target_vertices=None, max_points=10_000, outlier_std_ratio=None)
    assert 8_000 <= m.report["counts"]["after_downsampling"] <= 10_000
    assert m.report["parameters"]["voxel_size"] > 0


def test_deterministic():
    v, f = blob(4)
    s = simulate_scan(v, f, target_points=8000, seed=4)
    a = mesh_point_cloud(s.points, depth=6, target_vertices=500)
    b = mesh_point_cloud(s.points, depth=6, target_vertices=500)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_cloud_errors():
    with pytest.raises(ScanError, match="empty"):
        mesh_point_cloud(np.zeros((0, 3)))
    with pytest.raises(ScanError, match="only 10 points"):
        mesh_point_cloud(np.random.default_rng(0).normal(size=(10, 3)))
    p = np.random.default_rng(0).normal(size=(500, 3))
    p[7, 2] = np.nan
    with pytest.raises(ScanError, match="NaN or inf.*index 7"):
        mesh_point_cloud(p)
    p[7, 2] = np.inf
    with pytest.raises(ScanError, match="NaN or inf"):
        mesh_point_cloud(p)
    good = np.random.default_rng(0).normal(size=(500, 3))
    with pytest.raises(ScanError, match="shape"):
        mesh_point_cloud(good[:, :2])
    with pytest.raises(ScanError, match="normals"):
        mesh_point_cloud(good, normals=np.ones((3, 3)))
    with pytest.raises(ScanError, match="depth"):
        mesh_point_cloud(good, depth=0)
    assert issubclass(ScanError, ValueError)


@pytest.fixture(scope="module")
def clouds():
    v, f = blob(4)
    source = simulate_scan(v, f, target_points=6000, seed=11).points
    target = simulate_scan(v, f, target_points=6000, n_cameras=5, seed=12).points  # other viewpoints
    return source, target


def rotation_error_deg(a, b):
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.mark.parametrize("seed", [0, 1])
def test_rigid_prealign_recovers_a_random_motion(clouds, seed):
    source, target = clouds
    rotation = random_rotation(100 + seed)
    shift = np.random.default_rng(seed).normal(size=3)
    moved = target @ rotation.T + shift
    transform, info = rigid_prealign(source, moved, seed=0)
    assert rotation_error_deg(transform[:3, :3], rotation) < 5.0
    assert np.linalg.norm(transform[:3, 3] - shift) < 0.05
    assert info["method"] == "ransac" and info["fitness"] > 0.8


def test_rigid_prealign_known_pose(clouds):
    source, _ = clouds
    rotation = random_rotation(5)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = [0.1, 0.2, 0.3]
    moved = source @ rotation.T + pose[:3, 3]
    unrefined, info = rigid_prealign(source, moved, known_pose=pose, refine=False)
    assert np.array_equal(unrefined, pose) and info["method"] == "known pose"
    refined, _ = rigid_prealign(source, moved, known_pose=pose)
    assert rotation_error_deg(refined[:3, :3], rotation) < 0.5
    with pytest.raises(ScanError, match="rigid"):
        rigid_prealign(source, moved, known_pose=2 * np.eye(4))
    with pytest.raises(ScanError, match="method"):
        rigid_prealign(source, moved, method="icp-only")


def test_rigid_prealign_is_reproducible_bit_for_bit(clouds):
    """Same inputs and seed: the same pose to the last bit (Open3D's threaded RANSAC and ICP were not)."""
    from threadpoolctl import threadpool_limits

    source, target = clouds
    moved = target @ random_rotation(7).T + np.array([0.2, -0.1, 0.3])
    first, info = rigid_prealign(source, moved, seed=3)
    with threadpool_limits(limits=1):
        again, _ = rigid_prealign(source, moved, seed=3)
    assert np.array_equal(first, again)
    assert info["global_fitness"] > 0.5


def test_point_to_plane_icp_recovers_a_small_motion(clouds):
    from ds_registration.scan.prealign import point_to_plane_icp
    from ds_registration.scan.meshing import open3d_cloud
    import open3d as o3d

    _, target = clouds
    pcd = open3d_cloud(target)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    pose = np.eye(4)
    angle = np.deg2rad(6.0)
    pose[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    pose[:3, 3] = [0.02, -0.01, 0.015]
    source = (target - pose[:3, 3]) @ pose[:3, :3]  # moved by pose it lands on target
    found, fitness, rmse = point_to_plane_icp(source, target, np.asarray(pcd.normals), np.eye(4), 0.1)
    assert rotation_error_deg(found[:3, :3], pose[:3, :3]) < 0.2
    assert np.linalg.norm(found[:3, 3] - pose[:3, 3]) < 1e-3
    assert fitness > 0.99 and rmse < 1e-3


@pytest.mark.slow
def test_the_demo_scan_mesh_reads_back_from_ply_as_written(tmp_path):
    """The scan mesh `register` and the demo write is, read back, the mesh that was registered: at 8000 vertices it
    holds vertices 1e-8 apart, which a float32 PLY merged into non-manifold edges on reading."""
    from ds_registration.config import load_config
    from ds_registration.demo import generate_demo_scan
    from ds_registration.geometry.io import read_mesh, write_mesh
    from ds_registration.geometry.shape import as_shape
    from ds_registration.scan.pipeline import mesh_scan

    demo = generate_demo_scan(0)
    mesh, _ = mesh_scan(demo.points, normals=demo.normals, camera_locations=demo.camera_locations, config=load_config(None))
    write_mesh(tmp_path / "scan_mesh.ply", mesh.vertices, mesh.faces)
    vertices, faces = read_mesh(tmp_path / "scan_mesh.ply")
    assert np.array_equal(vertices, mesh.vertices) and np.array_equal(faces, mesh.faces)
    _, report = as_shape((vertices, faces))
    assert report.duplicate_vertices_merged == 0 and report.non_manifold_edges == 0
