"""Scans in random poses: a FAUST_r subject, turned and moved at random, captured by the virtual depth scanner
(8 views, depth noise, 1 % outliers, ~100k points), registered with ``register_scan_to_template`` onto another
FAUST_r shape as the template.

    python tools/scan_bench.py [--scans 4] [--views 8] [--weights auto|none|PATH] [--config YAML] [--out rows.json]
    python tools/scan_bench.py --data-root ../shared/data/SMAL_r_train/off_gz --pairs configs/smal_r_val_pairs.txt
    python tools/scan_bench.py --dataset scape [--scans 8]
    python tools/scan_bench.py --floor 1.0   # a floor under each subject (side 1 × its height), seen by the cameras

With ``--pairs`` the subjects and templates are the pairs of a folder with ``.vts`` ground truth (the evaluation's
``--dataset folder``): each pair's source, turned and moved as the FAUST_r subjects are, is scanned and registered
onto the pair's target as the template. With ``--dataset`` (an evaluation dataset, e.g. ``scape``: another body) the
subjects and templates are that dataset's test pairs, posed and scanned the same way.

Per scan: the mean distance ×100 (over sqrt(subject area)) between the scan point each template ground-truth
vertex was matched to and where that vertex's counterpart really lies on the posed subject, the seconds, and
the quality verdict (``ok`` and its reasons). Research data (``$DS_REGISTRATION_DATA`` or ../shared/data) is
read, never written.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np

import ds_registration as dsr
from ds_registration.evaluation.datasets import evaluation_dataset, posed_scan_pairs
from ds_registration.evaluation.scan_simulation import simulate_scan



def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--scans", type=int, default=4)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--weights", default="auto")
    p.add_argument("--points", type=int, default=100_000, help="points per scan (the floor's included)")
    p.add_argument("--floor", type=float, default=0.0, help="a floor under the subject, side × its height (0: none), seen by the cameras")
    p.add_argument("--data-root", default=None, help="with --pairs: the folder of shapes with .vts ground truth")
    p.add_argument("--pairs", default=None, help="a pairs file of that folder (SOURCE TARGET per line) instead of FAUST_r")
    p.add_argument("--dataset", default=None, help="an evaluation dataset's test pairs (e.g. scape) instead of FAUST_r's scan pairs")
    p.add_argument("--config", default=None, help="a configuration file (default: the shipped defaults)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.pairs:
        ds = evaluation_dataset("folder", args.data_root)
        scans = posed_scan_pairs(args.first, args.scans, dataset=ds, pairs=ds.test_pairs(args.pairs))
    elif args.dataset:
        ds = evaluation_dataset(args.dataset)
        scans = posed_scan_pairs(args.first, args.scans, dataset=ds, pairs=ds.test_pairs(args.first + args.scans))
    else:
        ds = evaluation_dataset("faust_r")
        scans = posed_scan_pairs(args.first, args.scans)
    rows = []
    for n, subject, template, posed, fs, (vt, ft), rotation in scans:
        scan = simulate_scan(posed, fs, n_cameras=args.views, seed=n, up=tuple(rotation[:, 1]), floor=args.floor,
                             target_points=args.points)
        t = time.perf_counter()
        result = dsr.register_scan_to_template(scan.points, (vt, ft), config=args.config, weights=None if args.weights == "none" else args.weights)
        seconds = time.perf_counter() - t
        matched = scan.points[result.template_to_scan_point[ds.gt(template)]]
        truth = posed[ds.gt(subject)]
        error = 100 * np.linalg.norm(matched - truth, axis=1).mean() / np.sqrt(dsr.Shape(posed, fs).area)
        name = ds.shape_name if args.pairs else (lambda i: i)
        row = {"subject": name(subject), "template": name(template), "error_x100": round(float(error), 2), "seconds": round(seconds, 1),
               "ok": bool(result.quality["ok"]), "reasons": result.quality["warnings"],
               "floor_points": int(scan.is_background.sum()), "support_plane_points": result.quality.get("support_plane_points"),
               "figures": {k: round(v, 4) for k, v in result.quality.items() if isinstance(v, float)},
               "global_start": result.quality.get("global_start")}
        rows.append(row)
        print(json.dumps(row), flush=True)
    errors = np.array([r["error_x100"] for r in rows])
    print(f"mean {errors.mean():.2f} median {np.median(errors):.2f} above 10: {(errors > 10).sum()}/{len(errors)} "
          f"(unflagged {sum(r['error_x100'] > 10 and r['ok'] for r in rows)}), flagged {sum(not r['ok'] for r in rows)}")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
