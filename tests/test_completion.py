"""Completing a partial scan by the fitted template: only what no camera could have seen is added; a surface where the
camera saw nothing is measured."""

import numpy as np
import pytest
import trimesh

from ds_registration.scan.completion import SAMPLES, completed_cloud
from ds_registration.scan.visibility import free_space_fraction, silhouette, viewpoint_from_normals


@pytest.fixture(scope="module")
def half_seen_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    camera = np.array([0.3, 0.2, 4.0])
    points, face = trimesh.sample.sample_surface(sphere, 30_000, seed=1)
    normals = sphere.face_normals[face]
    seen = np.einsum("ij,ij->i", normals, camera - points) > 0  # facing the camera (a convex body hides nothing else)
    return sphere, camera, points[seen], normals[seen]


@pytest.mark.parametrize("known_camera", [True, False])
def test_the_far_side_is_added_and_the_seen_side_is_not_doubled(half_seen_sphere, known_camera):
    sphere, camera, points, normals = half_seen_sphere
    cloud, cloud_normals, n_scan = completed_cloud(points, normals, sphere.vertices, sphere.faces,
                                                   camera[None] if known_camera else None)
    assert n_scan == len(points) and np.array_equal(cloud[:n_scan], points)
    added = cloud[n_scan:]
    facing = np.einsum("ij,ij->i", cloud_normals[n_scan:], camera - added)
    assert 0.3 * SAMPLES < len(added) < 0.55 * SAMPLES  # about the hidden half of the template's surface
    assert (facing < 0).mean() > 0.97  # the far side: turned away from the camera
    # Nothing added on the seen side: the margin keeps the template off the scan where it runs along it.
    assert (np.linalg.norm(added - camera, axis=1) > np.linalg.norm(points - camera, axis=1).min()).all()


def test_without_cameras_the_view_comes_from_the_normals(half_seen_sphere):
    _, camera, points, normals = half_seen_sphere
    viewpoint = viewpoint_from_normals(points, normals)
    direction = (camera - points.mean(0)) / np.linalg.norm(camera - points.mean(0))
    assert np.dot((viewpoint - points.mean(0)) / np.linalg.norm(viewpoint - points.mean(0)), direction) > 0.99


@pytest.mark.parametrize("known_camera", [True, False])
def test_a_surface_held_out_of_the_silhouette_is_in_free_space(half_seen_sphere, known_camera):
    sphere, camera, points, normals = half_seen_sphere
    cameras = camera[None] if known_camera else viewpoint_from_normals(points, normals)[None]
    # The whole sphere behind its seen half: inside the silhouette everywhere, whatever the camera cannot see.
    outside = silhouette(points, cameras)
    assert free_space_fraction(sphere.vertices, sphere.faces, outside, 0.05) < 0.005
    # Moved sideways by half its radius: the part beyond the seen disc lies where the camera saw nothing.
    across = np.cross(camera - points.mean(0), [0.0, 1.0, 0.0])
    moved = sphere.vertices + 0.5 * across / np.linalg.norm(across)
    assert 0.15 < free_space_fraction(moved, sphere.faces, outside, 0.05) < 0.5
    # The distance is lateral, at the sample's depth: a point 0.3 beside the sphere's rim, at its centre's depth.
    rim = np.array([[0.0, 1.3, 0.0]])
    np.testing.assert_allclose(silhouette(points, camera[None])(rim), 0.3, atol=0.03)
