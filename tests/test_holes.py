"""Holes: boundary loops found in winding order, the larger ones closed without touching the input's vertices, and
a body with holes matched closed (known ground truth: the CC0 template onto a posed copy of itself)."""

import numpy as np
import pytest
import scipy.spatial
import trimesh

from ds_registration.geometry.holes import boundary_loops, fill_holes


def _holed_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    centroids = v[f].mean(axis=1)
    cut = (centroids[:, 2] > 0.85) | (np.linalg.norm(centroids - [0.0, 0.9, 0.0], axis=1) < 0.2)  # a cap and a small hole
    return v, f[~cut]


def _directed_edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def test_boundary_loops_follow_the_faces_winding_and_closing_them_leaves_a_closed_consistent_surface():
    v, f = _holed_sphere()
    loops = boundary_loops(f)
    assert len(loops) == 2 and boundary_loops(trimesh.creation.icosphere(subdivisions=2).faces) == []
    directed = {tuple(e) for e in _directed_edges(f).tolist()}
    for loop in loops:
        assert all((a, b) in directed for a, b in zip(loop, np.roll(loop, -1)))  # each step is an edge of its face
    filled_v, filled_f, holes = fill_holes(v, f, min_edges=3)
    assert holes == 2 and np.array_equal(filled_v[: len(v)], v) and len(filled_v) == len(v) + 2
    assert boundary_loops(filled_f) == []
    edges = _directed_edges(filled_f)
    assert len({tuple(e) for e in edges.tolist()}) == len(edges)  # no edge twice in one direction: one orientation
    closed = trimesh.Trimesh(filled_v, filled_f, process=False)
    assert closed.is_watertight and closed.is_winding_consistent and closed.volume > 0


def test_loops_shorter_than_the_limit_stay_open():
    v, f = _holed_sphere()
    sizes = sorted(len(loop) for loop in boundary_loops(f))
    _, filled_f, holes = fill_holes(v, f, min_edges=sizes[0] + 1)
    assert holes == 1 and [len(loop) for loop in boundary_loops(filled_f)] == [sizes[0]]
    assert fill_holes(v, f, min_edges=sizes[-1] + 1)[2] == 0


def test_an_opening_that_is_the_shapes_own_stays_open():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    hemisphere = f[v[f].mean(axis=1)[:, 2] > 0]  # its rim's cap would be half its area
    assert len(boundary_loops(hemisphere)) == 1 and fill_holes(v, hemisphere, min_edges=3)[2] == 0
    assert fill_holes(v, hemisphere, min_edges=3, max_area=0.6)[2] == 1


@pytest.mark.parametrize("min_hole_edges", [12, 0])
def test_a_body_with_holes_is_matched_closed_and_its_map_refers_to_its_own_vertices(min_hole_edges):
    import ds_registration as dsr
    from ds_registration.assets.template import load_human_template, pose_template
    from ds_registration.geometry.shape import Shape

    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    posed = pose_template(template, seed=7)
    scale = np.sqrt(Shape(posed, f).area)
    centres = posed[np.random.default_rng(7).choice(len(posed), 6, replace=False)]
    far = scipy.spatial.cKDTree(centres).query(posed[f].mean(axis=1))[0] > 0.06 * scale  # 12 % of the surface
    used = np.unique(f[far])
    index = np.full(len(posed), -1)
    index[used] = np.arange(len(used))
    cfg = dsr.load_config({"remesh": {"min_hole_edges": min_hole_edges}})
    result = dsr.registration_deep_shells((v, f), (posed[used], index[f[far]]), config=cfg)
    matched = result.correspondence_set[:, 1]
    assert result.correspondence_set.shape == (len(v), 2) and matched.max() < len(used)
    error = 100 * np.linalg.norm(posed[used][matched[used]] - posed[used], axis=1).mean() / scale
    if min_hole_edges:
        assert error < HOLED_CLOSED_LIMIT, error
    else:
        assert error > HOLED_CLOSED_LIMIT, error  # the same pair with its holes open: what closing them is for


# Measured (one thread): 2.3 with the holes closed, 3.1 with them open.
HOLED_CLOSED_LIMIT = 2.7
