"""Support planes: the floor under a scanned body is removed before meshing, a flat object keeps its own faces, and
the result's indices still refer to the cloud as given (known ground truth: the CC0 body, vertex i is vertex i)."""

import numpy as np
import pytest
import trimesh

from ds_registration.assets.template import load_human_template, pose_template
from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.evaluation.synthetic import random_rotation
from ds_registration.geometry.shape import Shape
from ds_registration.scan.background import find_support_planes
from ds_registration.scan.meshing import ScanError
from ds_registration.scan.pipeline import register_scan_to_template


@pytest.fixture(scope="module")
def body_on_a_floor():
    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    rotation = random_rotation(5)
    posed = (pose_template(template, seed=1) - v.mean(0)) @ rotation.T + np.array([0.3, 0.2, -0.1])
    scan = simulate_scan(posed, f, n_cameras=8, seed=1, up=tuple(rotation[:, 1]), floor=1.0, target_points=60_000)
    return v, f, posed, scan


def test_the_floor_goes_and_the_body_stays(body_on_a_floor):
    v, f, _, scan = body_on_a_floor
    assert scan.is_background.mean() > 0.4  # the cameras see more floor than body
    found = find_support_planes(scan.points, v, f)
    assert len(found.planes) == 1
    assert (~found.keep[scan.is_background]).mean() > 0.99
    body = scan.face_index >= 0
    assert found.keep[body].mean() > 0.97  # the soles of the feet go with the floor, little else
    alone = find_support_planes(scan.points[~scan.is_background], v, f)
    assert alone.planes == [] and alone.keep.all()  # a body without a floor loses nothing


def test_a_body_scanned_on_a_floor_registers_as_without_it(body_on_a_floor):
    v, f, posed, scan = body_on_a_floor
    result = register_scan_to_template(scan.points, (v, f), camera_locations=scan.camera_locations)
    assert result.quality["support_plane_points"] >= scan.is_background.sum()
    matched = result.template_to_scan_point  # indices into the cloud as given, floor included
    assert matched.max() < scan.n_points
    assert scan.is_background[matched].mean() < 0.01
    error = np.linalg.norm(scan.points[matched] - posed, axis=1).mean() / np.sqrt(Shape(posed, f).area)
    assert result.quality["ok"], result.quality["warnings"]
    assert 100 * error < 4.0


def test_a_flat_object_keeps_its_faces_and_a_scan_of_nothing_but_floor_is_refused():
    box = trimesh.creation.box(extents=(1.0, 0.05, 0.7))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    board = trimesh.remesh.subdivide_to_size(v, f, 0.05)
    scan = simulate_scan(*board, n_cameras=4, seed=0, target_points=20_000)
    found = find_support_planes(scan.points, v, f)
    assert found.planes == []  # its largest face is the template's own flattest part

    blob = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-2, 2, 20_000), np.zeros(20_000), rng.uniform(-2, 2, 20_000)])
    points = np.vstack([floor, blob.vertices[blob.vertices[:, 1] > 0][:200]])
    with pytest.raises(ScanError, match="almost all plane.*support_planes: keep"):
        register_scan_to_template(points, (blob.vertices, blob.faces))


def test_the_node_and_the_batch_meshing_drop_the_floor(body_on_a_floor, tmp_path, monkeypatch):
    import open3d as o3d
    import torch

    from ds_registration.batch.task import THREAD_VARIABLES

    from ds_registration.batch.jobs import ScanJob
    from ds_registration.batch.task import mesh_job
    from ds_registration.config import load_config
    from ds_registration.scan.background import largest_flat_area
    from ros_free_nodes import Header, PointCloudMsg, RunContext
    from ros_free_nodes.stages import SupportPlanes

    v, f, posed, scan = body_on_a_floor
    cfg = load_config(None)
    node = SupportPlanes("planes", {"template": "embedded"}, cfg)
    node.setup(RunContext(output_dir=tmp_path))
    out = node.process(PointCloudMsg(Header(0), scan.points, scan.normals))
    assert len(out.points) < 0.6 * scan.n_points and len(out.normals) == len(out.points)
    assert np.isin(out.points, scan.points[scan.is_background]).all(axis=1).mean() < 0.01

    path = tmp_path / "scan.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points)))
    # A batch task sets its process's thread counts: keep this process's (later tests' numbers depend on them).
    threads = torch.get_num_threads()
    for name in THREAD_VARIABLES:
        monkeypatch.setenv(name, str(threads))
    meshed = mesh_job(ScanJob("scan", str(path)), cfg, threads, largest_flat_area(v, f))
    assert len(meshed.points) == scan.n_points  # the outputs index the cloud as given
    assert scan.is_background[meshed.kept].mean() < 0.01
    body_area = Shape(posed, f).area
    assert Shape(meshed.mesh.vertices, meshed.mesh.faces).area < 1.2 * body_area  # no floor sheet in the mesh
