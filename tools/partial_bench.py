"""Partial scans: FAUST_r subjects in random poses seen by 1, 2, 4 or 8 cameras of a ring of eight (two adjacent
cameras stand 45° apart), registered with the default ``register_scan_to_template`` (partial path chosen
automatically) onto another FAUST_r shape.

    python tools/partial_bench.py [--scans 5] [--views 1 2 4 8] [--points 40000] [--config YAML] [--cold-cache] [--out rows.json]
    python tools/partial_bench.py --cuts left right front back top [--scans 5] [--out rows.json]
    python tools/partial_bench.py --first 8 --scans 8 --pairs 83-90,86-92,87-94,89-95,91-85,94-80,98-87,96-81

``--pairs`` appends subject-template pairs to the default eight (each scan's pose is seeded by its position, so the
appended ones get poses of their own): a second set, for figures that were not looked at while tuning, and (session 26)
a third, ``--first 16 --scans 8 --pairs 83-90,86-92,87-94,89-95,91-85,94-80,98-87,96-81,84-92,92-97,95-80,97-89,81-86,93-99,86-83,99-94``
(``--scans 24`` from 0: all three).

With ``--cuts`` the "scans" are the posed subjects' own meshes cut by a plane through their median along one of the
body's axes (turned with it: left/right, front/back, top = the upper half), every vertex of the remaining part
having known ground truth; they reach the same default call as a mesh.

Per scan: the error on the seen part — for every ground-truth template vertex whose true position on the posed
subject lies within 1 % of sqrt(area) of a noise-free scan hit, the distance ×100 (over sqrt(subject area)) between
the scan point it was matched to and that true position —, the deformed template's distance to the truth on the rest
(``error_unseen_x100``: where the template's unseen part went), whether the partial path ran, the verdict, the
stretched-edge fraction of the deformed template, the observed fraction, and the seconds (also without the template's
preparation, which a cached template skips). ``--cold-cache`` times every scan as a new one (a rerun would otherwise read
the completed scan's eigenpairs from the preprocessing cache). Research data
(``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import tempfile
import time

import numpy as np
import scipy.spatial

import ds_registration as dsr
from ds_registration.evaluation.datasets import SCAN_PAIRS, evaluation_dataset, posed_scan_pairs
from ds_registration.evaluation.scan_simulation import simulate_scan

RING = {1: (0,), 2: (0, 1), 4: (0, 2, 4, 6), 8: tuple(range(8))}
# FAUST's axes: x across the body (its +x side called "left" here), y up, z to the front; the cut keeps the named side.
CUTS = {"left": (0, 1.0), "right": (0, -1.0), "top": (1, 1.0), "front": (2, 1.0), "back": (2, -1.0)}


@contextlib.contextmanager
def cold_cache(enabled: bool):
    """With ``enabled``: ``DS_REGISTRATION_CACHE`` pointed at a new, empty temporary folder for the block (removed after)."""
    if not enabled:
        yield
        return
    previous = os.environ.get("DS_REGISTRATION_CACHE")
    with tempfile.TemporaryDirectory(prefix="partial_bench_cache_") as folder:
        os.environ["DS_REGISTRATION_CACHE"] = folder
        try:
            yield
        finally:
            if previous is None:
                os.environ.pop("DS_REGISTRATION_CACHE", None)
            else:
                os.environ["DS_REGISTRATION_CACHE"] = previous


def cut_by_plane(vertices: np.ndarray, faces: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The faces whose vertices all lie on the positive side of the plane through the median along ``axis``:
    (kept vertex ids, the part's vertices, its faces)."""
    side = vertices @ axis
    kept_faces = faces[(side > np.median(side))[faces].all(axis=1)]
    used = np.unique(kept_faces)
    index = np.full(len(vertices), -1)
    index[used] = np.arange(len(used))
    return used, vertices[used], index[kept_faces]


def camera_view(ring, posed: np.ndarray, faces: np.ndarray, n: int, views: int, points: int) -> tuple[np.ndarray, np.ndarray]:
    """Scan ``n``'s view by the ``views`` cameras of ``ring`` (:data:`RING`): at most ``points`` of their hits plus 1 %
    outliers, and the noise-free hits on the subject (for the ground truth's "seen")."""
    # A generator per view count, so that a scan's sample does not depend on which other views the command runs.
    rng = np.random.default_rng(n)
    hit = np.flatnonzero(np.isin(ring.camera_index, RING[views]))
    keep = rng.choice(hit, size=min(points, hit.size), replace=False)
    clean = ring.surface_points(posed, faces)[keep]
    clean = clean[np.isfinite(clean).all(axis=1)]  # floor points are not the subject
    outliers = rng.uniform(posed.min(0) - 0.1, posed.max(0) + 0.1, size=(int(0.01 * keep.size), 3))
    return np.vstack([ring.points[keep], outliers]), clean


def summary(rows: list, key: str, value) -> str:
    sel = [r for r in rows if r[key] == value]
    e = np.array([r["error_seen_x100"] for r in sel])
    return (f"{key} {value}: mean {np.nanmean(e):.2f} median {np.nanmedian(e):.2f} above 10: {(e > 10).sum()}/{len(e)} "
            f"(refused {int(np.isnan(e).sum())}) "
            f"(unflagged {sum(r['error_seen_x100'] > 10 and r['ok'] for r in sel)}), flagged {sum(not r['ok'] for r in sel)}, "
            f"ok mean {np.mean([r['error_seen_x100'] for r in sel if r['ok']] or [np.nan]):.2f}, "
            f"partial path {sum(r['partial'] for r in sel)}/{len(sel)}, stretched edges max {max(r['stretched_edge_fraction'] for r in sel):.3f}, "
            f"seconds max {max(r['seconds'] for r in sel):.1f} "
            f"(without the template's preparation {max(r['seconds'] - r.get('template_seconds', 0.0) for r in sel):.1f})")


def row_figures(result, error: np.ndarray, seen: np.ndarray, gt: np.ndarray, seconds: float) -> dict:
    q = result.quality
    return {"error_seen_x100": round(float(error.mean()), 2),
            "partial": bool(q.get("partial", False)), "ok": bool(q["ok"]), "reasons": q["warnings"],
            "stretched_edge_fraction": round(float(q["stretched_edge_fraction"]), 4),
            "observed_fraction": None if result.observed is None else round(float(result.observed.mean()), 3),
            "observed_precision": None if result.observed is None else round(float(np.mean(seen[result.observed[gt]])) if result.observed[gt].any() else 0.0, 3),
            "vector_area_ratio": round(float(q["view_vector_area_ratio"]), 3), "seconds": round(seconds, 1),
            "template_seconds": round(float(result.timings.get("template", 0.0)), 2),
            "figures": {k: round(v, 4) for k, v in q.items() if isinstance(v, float)}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=5)
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--views", type=int, nargs="+", default=[1, 2], choices=sorted(RING))
    p.add_argument("--points", type=int, default=40_000, help="points per scan (hits of the chosen cameras, plus 1 %% outliers)")
    p.add_argument("--no-cameras", action="store_true", help="do not pass the cameras' positions (a cloud without its sensor pose)")
    p.add_argument("--floor", type=float, default=0.0, help="a floor under the subject, side × its height (0: none), seen by the cameras")
    p.add_argument("--cuts", nargs="+", default=None, choices=sorted(CUTS), help="plane-cut meshes instead of camera views")
    p.add_argument("--config", default=None, help="a configuration file (default: the shipped defaults)")
    p.add_argument("--pairs", default=None, help="subject-template pairs appended to the default eight, 'A-B,C-D'")
    p.add_argument("--out", default=None)
    p.add_argument("--cold-cache", action="store_true",
                   help="time every scan as a new one: the preprocessing cache in a fresh temporary folder per scan")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    ds = evaluation_dataset("faust_r")
    rows = []
    pairs = SCAN_PAIRS + ([tuple(int(i) for i in pair.split("-")) for pair in args.pairs.split(",")] if args.pairs else [])
    for n, subject, template, posed, fs, (vt, ft), rotation in posed_scan_pairs(args.first, args.scans, pairs=pairs):
        if args.cuts:
            rows += cut_rows(ds, n, subject, template, posed, fs, (vt, ft), rotation, args.cuts, args.config)
            continue
        ring = simulate_scan(posed, fs, n_cameras=8, seed=n, up=tuple(rotation[:, 1]), target_points=None, outlier_fraction=0.0,
                             resolution=(480, 360), floor=args.floor)
        scale = np.sqrt(dsr.Shape(posed, fs).area)
        gs, gt = ds.gt(subject), ds.gt(template)
        for views in args.views:
            points, clean = camera_view(ring, posed, fs, n, views, args.points)
            with cold_cache(args.cold_cache):
                t = time.perf_counter()
                result = dsr.register_scan_to_template(points, (vt, ft), config=args.config, camera_locations=None if args.no_cameras else ring.camera_locations[list(RING[views])])
                seconds = time.perf_counter() - t
            seen = scipy.spatial.cKDTree(clean).query(posed[gs])[0] < 0.01 * scale
            matched = points[result.template_to_scan_point[gt[seen]]]
            error = 100 * np.linalg.norm(matched - posed[gs[seen]], axis=1) / scale
            unseen = 100 * np.linalg.norm(result.deformed_template_vertices[gt[~seen]] - posed[gs[~seen]], axis=1) / scale
            row = {"subject": subject, "template": template, "views": views, "points": int(points.shape[0]),
                   "seen_fraction": round(float(seen.mean()), 3), **row_figures(result, error, seen, gt, seconds),
                   "error_unseen_x100": round(float(unseen.mean()), 2)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    key, values = ("cut", args.cuts) if args.cuts else ("views", args.views)
    for value in values:
        print(summary(rows, key, value))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(rows, fh)


def cut_rows(ds, n, subject, template, posed, fs, template_mesh, rotation, cuts, config=None) -> list:
    scale = np.sqrt(dsr.Shape(posed, fs).area)
    gs, gt = ds.gt(subject), ds.gt(template)
    rows = []
    for cut in cuts:
        axis, sign = CUTS[cut]
        used, part_v, part_f = cut_by_plane(posed, fs, sign * rotation[:, axis])
        t = time.perf_counter()
        try:
            result = dsr.register_scan_to_template((part_v, part_f), template_mesh, config=config)
        except dsr.ScanError as error:  # refused with a reason: visible, counted as flagged
            row = {"subject": subject, "template": template, "cut": cut, "vertices": int(len(used)), "refused": str(error),
                   "error_seen_x100": float("nan"), "ok": False, "partial": False, "stretched_edge_fraction": 0.0,
                   "seconds": round(time.perf_counter() - t, 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            continue
        seconds = time.perf_counter() - t
        kept = np.zeros(len(posed), dtype=bool)
        kept[used] = True
        seen = kept[gs]
        matched = result.scan_mesh.vertices[result.template_to_scan_vertex[gt[seen]]]
        error = 100 * np.linalg.norm(matched - posed[gs[seen]], axis=1) / scale
        row = {"subject": subject, "template": template, "cut": cut, "vertices": int(len(used)),
               "seen_fraction": round(float(seen.mean()), 3), **row_figures(result, error, seen, gt, seconds)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    main()
