"""The ground-truth consistency check (``tools/gt_consistency.py``): a point whose ground truth jumps to a far part
of the target is contested; a consistent ground truth, whatever the map, is not."""

import sys
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import gt_consistency  # noqa: E402


def test_a_ground_truth_point_snapped_to_the_far_side_is_contested_and_no_other():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    n = len(v)
    identity = np.arange(n)
    clean = gt_consistency.contested_points(f, n, f, n, identity, identity.copy(), rings=4)
    assert not clean.any()
    jumped = identity.copy()
    k = 0
    jumped[k] = int(np.argmin(v @ v[k]))  # the antipode: as far as the surface allows
    contested = gt_consistency.contested_points(f, n, f, n, identity, jumped, rings=4)
    assert contested[k]
    # Its neighbours keep a majority of consistent neighbours, so only the jumped point is contested.
    assert contested.sum() == 1
