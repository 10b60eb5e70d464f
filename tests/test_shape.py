import numpy as np
import pytest

from ds_registration.geometry.shape import Shape, ShapeError, as_shape, normalise


def tetra():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def test_empty_and_nan_inputs_are_named():
    with pytest.raises(ShapeError, match="no vertices"):
        as_shape((np.zeros((0, 3)), np.zeros((0, 3), int)))
    with pytest.raises(ShapeError, match="no faces"):
        as_shape((np.zeros((4, 3)), np.zeros((0, 3), int)))
    v, f = tetra()
    v[2, 1] = np.nan
    with pytest.raises(ShapeError, match="non-finite.*vertex 2"):
        as_shape((v, f))


def test_face_index_out_of_range():
    v, f = tetra()
    f[0, 0] = 7
    with pytest.raises(ShapeError, match="out of range"):
        as_shape((v, f))


def test_point_cloud_is_refused_with_advice():
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(10, 3)))
    with pytest.raises(ShapeError, match="PointCloud"):
        as_shape(cloud)


def test_degenerate_and_duplicate_faces_removed_and_counted():
    v, f = tetra()
    f2 = np.vstack([f, [[0, 0, 1]], [[1, 0, 3]]])  # repeated index; duplicate with flipped order
    shape, report = as_shape((v, f2))
    assert shape.n_faces == 4
    assert report.degenerate_faces_removed == 1
    assert report.duplicate_faces_removed == 1


def test_components_largest_or_fail(blob_mesh):
    v, f = blob_mesh
    tv, tf = tetra()
    vv = np.vstack([v, tv + 10.0])
    ff = np.vstack([f, tf + len(v)])
    shape, report = as_shape((vv, ff))
    assert shape.n_vertices == len(v) and report.components_removed == 1
    np.testing.assert_array_equal(report.vertex_map, np.arange(len(v)))
    with pytest.raises(ShapeError, match="2 connected components"):
        as_shape((vv, ff), on_components="fail")
    kept, _ = as_shape((vv, ff), on_components="keep")
    assert kept.n_vertices == len(vv)


def test_non_manifold_edge_reported_or_fails():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge (0,1) shared by three faces
    _, report = as_shape((v, f))
    assert report.non_manifold_edges == 1
    with pytest.raises(ShapeError, match="non-manifold"):
        as_shape((v, f), on_non_manifold="fail")


def test_inconsistent_winding_is_repaired_outward(blob_mesh):
    v, f = blob_mesh
    f = f.copy()
    f[::3] = f[::3, ::-1]
    shape, report = as_shape((v, f))
    assert report.faces_reoriented > 0
    # Outward normals on a star-shaped blob point away from the centre.
    assert np.mean(np.einsum("ij,ij->i", shape.normals, shape.vertices - shape.vertices.mean(0)) > 0) > 0.99


def test_converters_round_trip(blob_mesh):
    v, f = blob_mesh
    shape, _ = as_shape((v, f))
    for other in (shape.to_open3d(), shape.to_trimesh()):
        again, report = as_shape(other)
        np.testing.assert_allclose(again.vertices, shape.vertices)
        np.testing.assert_array_equal(again.faces, shape.faces)
        assert not report.changed


def test_normalisation_is_recorded_and_invertible(blob_mesh):
    v, f = blob_mesh
    shape, _ = as_shape((v * 37.0 + 5.0, f))
    norm, transform = normalise(shape, 0.44)
    assert norm.area == pytest.approx(0.44, rel=1e-12)
    np.testing.assert_allclose(norm.vertices.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(transform.inverse(norm.vertices), shape.vertices, atol=1e-9)
    homogeneous = np.c_[shape.vertices, np.ones(len(v))] @ transform.matrix().T
    np.testing.assert_allclose(homogeneous[:, :3], norm.vertices, atol=1e-12)


def test_vertex_areas_sum_to_area(blob_mesh):
    shape = Shape(*blob_mesh)
    assert shape.vertex_areas.sum() == pytest.approx(shape.area)
    assert np.allclose(np.linalg.norm(shape.normals, axis=1), 1)


def test_coincident_vertices_are_merged_not_split_into_components(blob_mesh):
    v, f = blob_mesh
    # Split the mesh along a seam: faces on the +x side get their own copies of their vertices.
    right = v[f].mean(axis=1)[:, 0] > 0
    copies = np.unique(f[right])
    new_index = np.arange(len(v))
    new_index[copies] = len(v) + np.arange(len(copies))
    f2 = f.copy()
    f2[right] = new_index[f[right]]
    v2 = np.vstack([v, v[copies]])
    shape, report = as_shape((v2, f2))
    assert report.components_removed == 0 and report.duplicate_vertices_merged == len(copies)
    assert shape.n_vertices == len(v) and shape.n_faces == len(f)
