"""How much correspondence the learned features carry on partial scans: nearest neighbours in feature space,
template → scan mesh, on the seen part, for 1, 2 and 8 views of the scan benchmark's FAUST_r subjects.

    python tools/partial_features.py [--scans 5]

Per scan and view count: the mean and median distance ×100 (over sqrt(subject area)) between the scan-mesh vertex
a template vertex's features point to and its true position, over the template vertices whose truth lies on the
seen part; and the fraction within 5. The scans are meshed and remeshed as ``register`` does; the features are the
shipped weights'. This is the measurement behind docs/partial.md's "why not partial transport on the features".
"""

from __future__ import annotations

import argparse
import logging

import numpy as np
import scipy.spatial

import ds_registration as dsr
from ds_registration.config import load_config
from ds_registration.evaluation.datasets import evaluation_dataset, posed_scan_pairs
from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.matching.inputs import prepared_input, shape_features
from ds_registration.matching.registration import feature_model
from ds_registration.matching.result import follow_nearest_kept
from ds_registration.scan.meshing import mesh_point_cloud

RING = {1: (0,), 2: (0, 1), 8: tuple(range(8))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=5)
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    cfg = load_config(None)
    model, _ = feature_model("shipped", cfg, None, None)  # the human set: the scans are people
    ds = evaluation_dataset("faust_r")
    for n, subject, template, posed, fs, (vt, ft), rotation in posed_scan_pairs(0, args.scans):
        ring = simulate_scan(posed, fs, n_cameras=8, seed=n, up=tuple(rotation[:, 1]), target_points=None)
        prepared_template = prepared_input((vt, ft), cfg)
        template_features = shape_features(prepared_template, cfg, model)[
            follow_nearest_kept(prepared_template.input_vertices, prepared_template.report.vertex_map)]
        gs, gt = ds.gt(subject), ds.gt(template)
        scale = np.sqrt(dsr.Shape(posed, fs).area)
        for views, cameras in RING.items():
            keep = np.isin(ring.camera_index, cameras)
            points, normals = ring.points[keep], ring.normals[keep]
            mesh = mesh_point_cloud(points, normals, camera_locations=ring.camera_locations[list(cameras)], seed=0)
            prepared_scan = prepared_input((mesh.vertices, mesh.faces), cfg)
            scan_features = shape_features(prepared_scan, cfg, model)
            scan_vertices = prepared_scan.input_vertices[prepared_scan.report.vertex_map]
            seen = scipy.spatial.cKDTree(points).query(posed[gs])[0] < 0.01 * scale
            nearest = scipy.spatial.cKDTree(scan_features).query(template_features[gt[seen]])[1]
            error = 100 * np.linalg.norm(scan_vertices[nearest] - posed[gs[seen]], axis=1) / scale
            print(f"{subject}->{template} {views} view(s): seen {seen.mean():.2f}, feature nearest neighbour error mean "
                  f"{error.mean():.1f} median {np.median(error):.1f}, within 5: {np.mean(error < 5):.2f}", flush=True)


if __name__ == "__main__":
    main()
