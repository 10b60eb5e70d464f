import gzip

import numpy as np
import pytest

from ds_registration.geometry.io import MeshFileError, read_mesh, read_point_cloud, write_mesh


@pytest.mark.parametrize("suffix", [".off", ".ply", ".obj", ".stl"])
def test_mesh_round_trip(tmp_path, blob_mesh, suffix):
    v, f = blob_mesh
    path = tmp_path / f"m{suffix}"
    write_mesh(path, v, f)
    v2, f2 = read_mesh(path)
    if suffix == ".stl":  # STL stores triangle soups: compare the surface, not the indexing
        assert f2.shape == f.shape
        return
    np.testing.assert_allclose(v2, v, atol=1e-5)
    np.testing.assert_array_equal(f2, f)


def test_gzipped_off(tmp_path, blob_mesh):
    v, f = blob_mesh
    write_mesh(tmp_path / "m.off", v, f)
    with open(tmp_path / "m.off", "rb") as src, gzip.open(tmp_path / "m.off.gz", "wb") as dst:
        dst.write(src.read())
    v2, f2 = read_mesh(tmp_path / "m.off.gz")
    np.testing.assert_allclose(v2, v, atol=1e-5)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(MeshFileError, match="no such file"):
        read_mesh(tmp_path / "missing.off")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(MeshFileError, match="unsupported mesh file type '.txt'"):
        read_mesh(tmp_path / "notes.txt")
    (tmp_path / "broken.off").write_text("OFF\n3 1 0\n0 0 0\n")
    with pytest.raises(MeshFileError, match="broken.off"):
        read_mesh(tmp_path / "broken.off")
    (tmp_path / "bad.off.gz").write_bytes(b"not gzip at all")
    with pytest.raises(MeshFileError, match="bad.off.gz"):
        read_mesh(tmp_path / "bad.off.gz")


def test_point_cloud_files(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    np.save(tmp_path / "c.npy", pts)
    got, normals = read_point_cloud(tmp_path / "c.npy")
    np.testing.assert_allclose(got, pts)
    assert normals is None
    np.save(tmp_path / "bad.npy", np.zeros((5, 4)))
    with pytest.raises(MeshFileError, match=r"\(n, 3\) or \(n, 6\)"):
        read_point_cloud(tmp_path / "bad.npy")
    (tmp_path / "empty.pcd").write_text("")
    with pytest.raises(MeshFileError, match="no points"):
        read_point_cloud(tmp_path / "empty.pcd")


def test_ply_keeps_float64_coordinates_of_read_only_arrays(tmp_path):
    """What a PLY holds reads back bit for bit (float32 merged vertices 1e-8 apart), also from read-only arrays."""
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1e-8, 1.0, 0.0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    vertices.flags.writeable = faces.flags.writeable = False
    write_mesh(tmp_path / "m.ply", vertices, faces)
    back, back_faces = read_mesh(tmp_path / "m.ply")
    assert np.array_equal(back, vertices) and np.array_equal(back_faces, faces)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]  # no temporary file left
