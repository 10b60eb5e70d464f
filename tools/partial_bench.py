"""Partial scans: FAUST_r subjects in random poses seen by 1, 2, 4 or 8 cameras of a ring of eight (two adjacent
cameras stand 45° apart), registered with the default ``register_scan_to_template`` (partial path chosen
automatically) onto another FAUST_r shape.

    python tools/partial_bench.py [--scans 5] [--views 1 2 4 8] [--points 40000] [--out rows.json]

Per scan: the error on the seen part — for every ground-truth template vertex whose true position on the posed
subject lies within 1 % of sqrt(area) of a noise-free scan hit, the distance ×100 (over sqrt(subject area)) between
the scan point it was matched to and that true position —, whether the partial path ran, the verdict, the
stretched-edge fraction of the deformed template, the observed fraction, and the seconds. Research data
(``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np
import scipy.spatial

import ds_registration as dsr
from ds_registration.evaluation.datasets import evaluation_dataset, posed_scan_pairs
from ds_registration.evaluation.scan_simulation import simulate_scan

RING = {1: (0,), 2: (0, 1), 4: (0, 2, 4, 6), 8: tuple(range(8))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=5)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--views", type=int, nargs="+", default=[1, 2], choices=sorted(RING))
    p.add_argument("--points", type=int, default=40_000, help="points per scan (hits of the chosen cameras, plus 1 %% outliers)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    ds = evaluation_dataset("faust_r")
    rows = []
    for n, subject, template, posed, fs, (vt, ft), rotation in posed_scan_pairs(args.first, args.scans):
        ring = simulate_scan(posed, fs, n_cameras=8, seed=n, up=tuple(rotation[:, 1]), target_points=None, outlier_fraction=0.0,
                             resolution=(480, 360))
        scale = np.sqrt(dsr.Shape(posed, fs).area)
        gs, gt = ds.gt(subject), ds.gt(template)
        rng = np.random.default_rng(n)
        for views in args.views:
            hit = np.flatnonzero(np.isin(ring.camera_index, RING[views]))
            keep = rng.choice(hit, size=min(args.points, hit.size), replace=False)
            clean = ring.surface_points(posed, fs)[keep]
            outliers = rng.uniform(posed.min(0) - 0.1, posed.max(0) + 0.1, size=(int(0.01 * keep.size), 3))
            points = np.vstack([ring.points[keep], outliers])
            t = time.perf_counter()
            result = dsr.register_scan_to_template(points, (vt, ft), camera_locations=ring.camera_locations[list(RING[views])])
            seconds = time.perf_counter() - t
            seen = scipy.spatial.cKDTree(clean).query(posed[gs])[0] < 0.01 * scale
            matched = points[result.template_to_scan_point[gt[seen]]]
            error = 100 * np.linalg.norm(matched - posed[gs[seen]], axis=1) / scale
            q = result.quality
            row = {"subject": subject, "template": template, "views": views, "points": int(points.shape[0]),
                   "seen_fraction": round(float(seen.mean()), 3), "error_seen_x100": round(float(error.mean()), 2),
                   "partial": bool(q.get("partial", False)), "ok": bool(q["ok"]), "reasons": q["warnings"],
                   "stretched_edge_fraction": round(float(q["stretched_edge_fraction"]), 4),
                   "observed_fraction": None if result.observed is None else round(float(result.observed.mean()), 3),
                   "observed_precision": None if result.observed is None else round(float(np.mean(seen[result.observed[gt]])) if result.observed[gt].any() else 0.0, 3),
                   "vector_area_ratio": round(float(q["view_vector_area_ratio"]), 3), "seconds": round(seconds, 1),
                   "figures": {k: round(v, 4) for k, v in q.items() if isinstance(v, float)}}
            rows.append(row)
            print(json.dumps(row), flush=True)
    for views in args.views:
        sel = [r for r in rows if r["views"] == views]
        e = np.array([r["error_seen_x100"] for r in sel])
        print(f"{views} view(s): mean {e.mean():.2f} median {np.median(e):.2f} above 10: {(e > 10).sum()}/{len(e)} "
              f"(unflagged {sum(r['error_seen_x100'] > 10 and r['ok'] for r in sel)}), flagged {sum(not r['ok'] for r in sel)}, "
              f"partial path {sum(r['partial'] for r in sel)}/{len(sel)}, stretched edges max {max(r['stretched_edge_fraction'] for r in sel):.3f}, "
              f"seconds max {max(r['seconds'] for r in sel):.1f}")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
