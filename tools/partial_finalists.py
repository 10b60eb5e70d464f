"""The partial path's finalists side by side: each finalist's fit compared with the truth, and how each way of
scoring them would have chosen — the measurement behind ``scan/partial.py``'s score (docs/partial.md, session 26).

    python tools/partial_finalists.py [--first 0] [--scans 8] [--views 1 2] [--pairs A-B,...] [--weights 0 2 4 8 16]
                                      [--distances 0.02 0.04] [--truth-start] [--parts] [--ideal-pose]
                                      [--out rows.json]

The scans are ``tools/partial_bench.py``'s (same poses, cameras, points; ``--pairs`` appends pairs as there), registered
by the default ``register_scan_to_template``. Per finalist: the error ×100 (over sqrt(subject area)) of its deformed
template on the seen part (every ground-truth vertex whose true position lies within 1 % of a noise-free scan hit),
its rigid scan fitness :math:`s`, explained fraction :math:`e` and, per distance :math:`t` (× sqrt(area)), the fraction
:math:`v` of its surface more than :math:`t` outside the scan's silhouette. Then, per :math:`t` and weight :math:`w`,
the finalist the score :math:`s\\,e\\,\\max(0, 1 - w v)` picks: the mean of the picked fits' errors, the scans where it
picked one above 10, and the best that any choice could do. Research data is read, never written.

``--truth-start`` adds one more finalist, started from the true rigid pose (template onto subject, Procrustes over the
ground truth; scan fitness 0, so never chosen and left out of the choices above): whether the fit reaches the right
pose when the start is right — a wrong start or a fit that cannot get there (docs/partial.md, session 27).
``--parts``: each finalist's error per part of the template's rig (pelvis, chest, head, upper and lower arms and legs).
``--ideal-pose`` (implies ``--truth-start``): the articulated cost of the pose found from the true rigid pose against the
ideal pose's (:func:`ideal_pose_costs`): whether the search or the cost is at fault.
"""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np
import scipy.spatial

import ds_registration as dsr
import ds_registration.scan.pipeline as pipeline
import ds_registration.scan.articulated as articulated
import ds_registration.scan.partial as partial
from ds_registration.config import load_config
from ds_registration.evaluation.datasets import SCAN_PAIRS, evaluation_dataset, posed_scan_pairs
from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.matching.inputs import prepared_input
from ds_registration.scan.visibility import free_space_fraction, silhouette
from partial_bench import RING, camera_view


def ideal_pose_costs(problem, found, truth: np.ndarray) -> dict:
    """The articulated fit's cost (truncated at 5 % of sqrt(area), over all of ``problem``'s points — the fit itself
    draws 2000 of them, so its own figure differs) of its pose ``found`` (G, 4, 4) against that of the ideal pose: every part placed by Kabsch on its vertices' true positions ``truth`` (n, 3; nan where unknown), as it is
    and refined by the fit's last steps. A lower ideal cost: the search missed the pose; a higher one: the cost prefers
    another."""
    rig, rest = problem.rig, problem.rest
    known = np.isfinite(truth).all(axis=1)
    owner = rig.weights.argmax(axis=1)
    ideal = found.copy()
    for g in range(len(rig.names)):
        core = known & (owner == g) & (rig.weights.max(axis=1) > 0.7)
        if core.sum() >= 10:
            ideal[g, :3, :3], ideal[g, :3, 3] = weighted_kabsch(rest[core], truth[core], np.ones(int(core.sum())))
    truncation = 0.05 * problem.sqrt_area
    refined = ideal
    for distance in (0.04, 0.03, 0.02):
        for _ in range(3):
            refined = problem.step(refined, distance * problem.sqrt_area, np.ones(len(rig.names), dtype=bool), damping=0.02)
    return {name: round(problem.cost(articulated.pose_vertices(rig, rest, t), truncation), 4)
            for name, t in (("found", found), ("ideal", ideal), ("ideal_refined", refined))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--first", type=int, default=0)
    p.add_argument("--scans", type=int, default=8)
    p.add_argument("--views", type=int, nargs="+", default=[1, 2], choices=sorted(RING))
    p.add_argument("--points", type=int, default=40_000)
    p.add_argument("--pairs", default=None, help="subject-template pairs appended to the default eight, 'A-B,C-D'")
    p.add_argument("--weights", type=float, nargs="+", default=[0.0, 2.0, 4.0, 8.0, 16.0])
    p.add_argument("--distances", type=float, nargs="+", default=[0.02, 0.04])
    p.add_argument("--truth-start", action="store_true", help="also fit from the true rigid pose (never chosen)")
    p.add_argument("--parts", action="store_true", help="each finalist's error per part of the template's rig")
    p.add_argument("--ideal-pose", action="store_true",
                   help="the articulated cost of the pose found from the true rigid pose against the ideal pose's (implies --truth-start)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    args.truth_start = args.truth_start or args.ideal_pose
    logging.basicConfig(level=logging.ERROR)
    fits = []
    fit_partial = pipeline.fit_partial

    def kept(*a, **k):  # the pipeline's partial fit, kept for its finalists
        fits.append(fit_partial(*a, **k))
        return fits[-1]

    pipeline.fit_partial = kept
    truth = {}
    if args.truth_start:
        starts = partial.partial_starts

        def with_truth(*a, **k):  # the true pose appended with fitness 0: fitted, never chosen
            return starts(*a, **k) + [partial.PartialStart(*truth["pose"], 0.0, 0.0)]

        partial.partial_starts = with_truth
        posed_fits = articulated.articulated_fit

        def recorded(rig, vertices, faces, points, normals, rotation, translation, **k):  # the true start's inputs kept
            out = posed_fits(rig, vertices, faces, points, normals, rotation, translation, **k)
            if rotation is truth["pose"][0]:  # the very array with_truth passed: the true start
                truth["articulated"] = (articulated._Problem(rig, vertices, faces, points, normals, k["sqrt_area"]), out)
            return out

        partial.articulated_fit = recorded
    cfg = load_config(None)
    ds = evaluation_dataset("faust_r")
    pairs = SCAN_PAIRS + ([tuple(int(i) for i in pair.split("-")) for pair in args.pairs.split(",")] if args.pairs else [])
    rows = []
    for n, subject, template, posed, fs, (vt, ft), rotation in posed_scan_pairs(args.first, args.scans, pairs=pairs):
        ring = simulate_scan(posed, fs, n_cameras=8, seed=n, up=tuple(rotation[:, 1]), target_points=None, outlier_fraction=0.0,
                             resolution=(480, 360))
        scale = np.sqrt(dsr.Shape(posed, fs).area)
        sqrt_area = np.sqrt(dsr.Shape(vt, ft).area)
        gs, gt = ds.gt(subject), ds.gt(template)
        truth["pose"] = weighted_kabsch(vt[gt], posed[gs], np.ones(len(gt)))
        part = articulated.template_rig(prepared_input((vt, ft), cfg), cfg) if args.parts or args.ideal_pose else None
        for views in args.views:
            points, clean = camera_view(ring, posed, fs, n, views, args.points)
            cameras = ring.camera_locations[list(RING[views])]
            fits.clear()
            result = dsr.register_scan_to_template(points, (vt, ft), camera_locations=cameras)
            if not fits:
                continue  # not the partial path
            fit = fits[-1]
            seen = scipy.spatial.cKDTree(clean).query(posed[gs])[0] < 0.01 * scale
            outside = silhouette(points, cameras)
            finalists = []
            for c, v in zip(fit.candidates, fit.finalists):
                error = 100 * np.linalg.norm(v[gt[seen]] - posed[gs[seen]], axis=1) / scale
                finalists.append({"error_seen_x100": round(float(error.mean()), 2), "scan_fitness": c["scan_fitness"],
                                  "explained_fraction": c["explained_fraction"],
                                  "free_space": {str(t): free_space_fraction(v, ft, outside, t * sqrt_area) for t in args.distances}})
                if part is not None:
                    owner = part.weights[gt[seen]].argmax(axis=1)
                    finalists[-1]["parts"] = {name: round(float(error[owner == g].mean()), 1) for g, name in enumerate(part.names) if (owner == g).any()}
            truth_fit = finalists.pop() if args.truth_start else None
            if args.ideal_pose and truth.get("articulated") is not None:
                problem, posed_fit = truth.pop("articulated")
                # problem.rest is the template's input vertices: their true positions through the ground truth
                true_positions = np.full((len(vt), 3), np.nan)
                true_positions[gt] = posed[gs]
                truth_fit["articulated_costs"] = ideal_pose_costs(problem, posed_fit.transforms, true_positions)
            row = {"subject": subject, "template": template, "views": views, "ok": bool(result.quality["ok"]), "finalists": finalists,
                   "from_the_true_pose": truth_fit}
            rows.append(row)
            print(json.dumps(row), flush=True)
    for t in args.distances:
        for w in args.weights:
            picked = []
            for row in rows:
                f = row["finalists"]
                scores = [c["scan_fitness"] * c["explained_fraction"] * max(0.0, 1.0 - w * c["free_space"][str(t)]) for c in f]
                picked.append(f[int(np.argmax(scores))]["error_seen_x100"])
            best = [min(c["error_seen_x100"] for c in row["finalists"]) for row in rows]
            print(f"distance {t} weight {w}: picked fits' error mean {np.mean(picked):.2f}, picked above 10: "
                  f"{sum(e > 10 for e in picked)}/{len(rows)} (best possible: mean {np.mean(best):.2f}, above 10 {sum(e > 10 for e in best)})")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
