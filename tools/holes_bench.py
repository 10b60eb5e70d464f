"""Meshes with holes: an evaluation dataset's test pairs with holes punched in each target (what a scanner's own
meshing leaves where it saw nothing: armpits, soles, the top of the head), registered as a mesh scan with
``register_scan_to_template`` (``--path scan``, the template = the pair's source) or with the plain API call
``registration_deep_shells`` (``--path mesh``).

    python tools/holes_bench.py [--dataset scape_rotated] [--pairs 20] [--first 0] [--holes 8] [--radius 0.08] [--path scan|mesh]
                                [--out rows.json]

Holes: the target's faces whose centroid lies within ``radius`` × √area of one of ``holes`` random target vertices
(seeded by the pair) are removed; the largest remaining component is the target. Per pair: the mean distance ×100
(over √area of the complete target) between where each ground-truth point of the source was matched — the target
vertex nearest to it — and its true vertex, over the points whose true vertex survives; the removed area fraction;
the verdict (``ok``, reasons) and the seconds. Research data (``$DS_REGISTRATION_DATA`` or ../shared/data) is read,
never written.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np
import scipy.spatial

import ds_registration as dsr
from ds_registration.evaluation.datasets import evaluation_dataset
from ds_registration.evaluation.metrics import mesh_area
from ds_registration.scan.pipeline import register_scan_to_template


def punch_holes(vertices: np.ndarray, faces: np.ndarray, holes: int, radius: float, seed: int):
    """(V', F', index of each original vertex in V' or -1): ``holes`` discs of ``radius`` × √area removed."""
    rng = np.random.default_rng(seed)
    centres = vertices[rng.choice(len(vertices), holes, replace=False)]
    centroids = vertices[faces].mean(axis=1)
    distance = scipy.spatial.cKDTree(centres).query(centroids)[0]
    kept = faces[distance > radius * np.sqrt(mesh_area(vertices, faces))]
    used = np.unique(kept)
    index = np.full(len(vertices), -1, dtype=np.int64)
    index[used] = np.arange(len(used))
    return vertices[used], index[kept], index


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", default="scape_rotated")
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--first", type=int, default=0, help="skip this many of the dataset's test pairs")
    p.add_argument("--holes", type=int, default=8)
    p.add_argument("--radius", type=float, default=0.08, help="hole radius / sqrt(target area)")
    p.add_argument("--path", choices=("scan", "mesh"), default="scan")
    p.add_argument("--config", default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    ds = evaluation_dataset(args.dataset)
    cfg = dsr.load_config(args.config)
    rows = []
    for s, t in ds.test_pairs(args.first + args.pairs)[args.first:]:
        vs, fs = ds.source_shape(s)
        vt, ft = ds.shape(t)
        holed_v, holed_f, index = punch_holes(vt, ft, args.holes, args.radius, 1000 * s + t)
        clock = time.perf_counter()
        if args.path == "scan":
            result = register_scan_to_template((holed_v, holed_f), (vs, fs), config=cfg)
            matched, ok, reasons = result.deformed_template_vertices, result.quality["ok"], result.quality["warnings"]
        else:
            result = dsr.registration_deep_shells((vs, fs), (holed_v, holed_f), config=cfg)
            matched, ok, reasons = holed_v[result.correspondence_set[:, 1]], result.quality.ok, result.quality.reasons
        seconds = time.perf_counter() - clock
        nearest = scipy.spatial.cKDTree(holed_v).query(matched)[1]
        gs, gt = ds.gt(s), ds.gt(t)
        seen = index[gt] >= 0
        error = np.linalg.norm(holed_v[nearest[gs[seen]]] - vt[gt[seen]], axis=1).mean() / np.sqrt(mesh_area(vt, ft))
        row = {"pair": [int(s), int(t)], "error_x100": round(100 * float(error), 2), "ok": bool(ok), "reasons": list(reasons),
               "removed_fraction": round(1 - len(holed_v) / len(vt), 3), "seconds": round(seconds, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    errors = np.array([r["error_x100"] for r in rows])
    print(f"mean {errors.mean():.2f} median {np.median(errors):.2f} above 10: {(errors > 10).sum()} "
          f"(unflagged {sum(r['ok'] and r['error_x100'] > 10 for r in rows)}), flagged {sum(not r['ok'] for r in rows)}, "
          f"flagged at or below 5: {sum(not r['ok'] and r['error_x100'] <= 5 for r in rows)}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
