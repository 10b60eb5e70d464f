"""Tracking benchmark: the warm path on points against today's warm path on meshed frames, same frames, one process.

::

    python -m ros_free_nodes.bench_tracking [--kind hard|walk] [--cameras 4] [--frames 25] [--old-frames 6]
                                            [--recording DIR] [--out results/tracking] [--skip-end-to-end]
                                            [--weights auto|none|PATH]

1. A recording is generated into ``<out>/recording_<kind>_<cameras>cam`` unless ``--recording`` names one:
   ``hard`` (default) is :func:`~ds_registration.evaluation.sequence.hard_sequence` — a subject of another body
   shape than the template, fast motion, 1 or 4 cameras; ``walk`` the 30-frame walk of the template itself.
2. Frame 0 is registered once from scratch (Poisson meshing + Deep Shells, then polished on the points); both
   trackers start from that result. For frames 1..``old_frames``, interleaved so that both see the same
   machine load: **old** = Poisson meshing + remeshing of the frame, then the Deep Shells warm start
   (:class:`~ds_registration.tracking.tracker.DeformableTracker` on a ``ScanMesh``); **new** = the warm path
   on the bare points (``DeformableTracker.track(points)``). The remaining frames run the new path only.
   Recorded per frame: seconds per stage, mode, gate figures, and the error of the deformed template against
   the ground truth, mean distance / sqrt(true area) × 100.
3. End to end: ``configs/pipeline_tracking.yaml``'s wiring (folder source → tracking → frame sink + summary)
   on the recording in a fresh run folder: wall time, frames per second overall and after frame 0.

Writes ``<out>/tracking.json`` (machine, load averages before and after, every figure) and prints a summary.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)


def _recording(args, out: Path) -> Path:
    from .recording import write_hard_recording, write_walk_recording

    if args.recording:
        return Path(args.recording)
    path = out / f"recording_{args.kind}_{args.cameras}cam"
    if not path.exists():
        if args.kind == "hard":
            write_hard_recording(path, args.frames, n_cameras=args.cameras, seed=args.seed)
        else:
            write_walk_recording(path, args.frames, seed=args.seed, bags=())
    return path


def _frame(recording: Path, i: int):
    from ds_registration.geometry.io import read_point_cloud

    points, normals = read_point_cloud(recording / "frames" / f"frame_{i:06d}.ply")
    truth = np.load(recording / "ground_truth" / f"frame_{i:06d}.npy")
    return points, normals, truth


def per_frame(recording: Path, frames: int, old_frames: int, config=None, weights: str = "auto") -> list[dict]:
    """Rows of per-frame figures (see the module docstring)."""
    from tqdm.auto import tqdm

    from ds_registration.assets.template import load_human_template
    from ds_registration.config import load_config
    from ds_registration.evaluation.sequence import surface_error
    from ds_registration.scan.meshing import mesh_point_cloud
    from ds_registration.tracking.tracker import DeformableTracker

    cfg = load_config(config)
    t = load_human_template()
    faces = np.asarray(t.faces, dtype=np.int64)
    new = DeformableTracker((np.asarray(t.vertices, dtype=np.float64), faces), cfg, weights=weights)
    old = DeformableTracker(new.template, cfg, weights=weights)
    rows = []
    for i in tqdm(range(frames), desc="frames", unit="frame"):
        points, normals, truth = _frame(recording, i)
        row = {"frame": i}
        t0 = time.perf_counter()
        tracked = new.track(points, index=i, normals=normals)
        row["new"] = {"mode": tracked.mode, "seconds": time.perf_counter() - t0, "quality_ok": tracked.quality_ok,
                      "stages": {k: v for k, v in tracked.timings.items() if isinstance(v, float)},
                      "error_x100": surface_error(tracked.deformed_template_vertices, truth, faces),
                      "gates": {k: tracked.quality[k] for k in ("explained_fraction", "point_residual_median_over_sqrt_area",
                                                                 "stretched_edge_fraction", "folded_face_fraction", "fitness")}}
        if i == 0:
            old.restore(0, tracked.deformed_template_vertices)  # the same start for both
        elif i <= old_frames:
            t0 = time.perf_counter()
            mesh = mesh_point_cloud(points, normals, depth=cfg.scan.poisson_depth, density_quantile=cfg.scan.density_quantile,
                                    target_vertices=cfg.remesh.target_vertices, seed=cfg.seed)
            meshing = time.perf_counter() - t0
            tracked_old = old.track(mesh, points, i)
            row["old"] = {"mode": tracked_old.mode, "seconds": time.perf_counter() - t0, "quality_ok": tracked_old.quality_ok,
                          "stages": {"meshing": meshing, "registration": tracked_old.seconds},
                          "error_x100": surface_error(tracked_old.deformed_template_vertices, truth, faces)}
        rows.append(row)
        logger.info("frame %d: %s", i, json.dumps({k: (v["seconds"], v["error_x100"], v["mode"]) for k, v in row.items() if k != "frame"}))
    return rows


def end_to_end(recording: Path, out: Path, weights: str = "auto") -> dict:
    """The tracking graph (points in, no meshing node) on the recording's folder, fresh run folder."""
    from .graph import Pipeline, graph_from_dict
    from .store import FrameStore

    run = out / "run_folder"
    if run.exists():
        import shutil

        shutil.rmtree(run)
    graph = graph_from_dict({"output": str(run), "queue_size": 2, "nodes": [
        {"name": "frames", "type": "folder_source", "output": "clouds",
         "params": {"path": str(recording / "frames"), "ground_truth": str(recording / "ground_truth")}},
        {"name": "track", "type": "tracking", "input": "clouds", "output": "results", "params": {"weights": weights}},
        {"name": "save", "type": "frame_sink", "input": "results"},
        {"name": "summary", "type": "summary_sink", "input": "results"},
    ]})
    report = Pipeline(graph).run(fresh=True, progress=False)
    summary = json.loads((run / "summary.json").read_text())
    first = FrameStore(run).record(0)["timings"].get("tracking", 0.0)
    n = summary["frames"]
    return {"seconds": report.seconds, "frames": n, "frames_per_second": n / report.seconds,
            "frame_0_seconds": first, "frames_per_second_after_frame_0": (n - 1) / max(report.seconds - first, 1e-9),
            "mean_error_x100": summary["mean_error_over_sqrt_area_x100"], "max_error_x100": summary["max_error_over_sqrt_area_x100"],
            "modes": summary["modes"], "quality_ok": summary["quality_ok"]}


def summarise(rows: list[dict]) -> dict:
    later = [r for r in rows if r["frame"] > 0]
    both = [r for r in later if "old" in r]
    new_err = [r["new"]["error_x100"] for r in rows]
    stages = sorted({k for r in later for k in r["new"]["stages"]})
    out = {
        "new": {"mean_seconds_after_frame_0": float(np.mean([r["new"]["seconds"] for r in later])) if later else None,
                "mean_stage_seconds_after_frame_0": {k: float(np.mean([r["new"]["stages"].get(k, 0.0) for r in later])) for k in stages},
                "frame_0_seconds": rows[0]["new"]["seconds"], "mean_error_x100": float(np.mean(new_err)),
                "max_error_x100": float(np.max(new_err)), "frames_above_5": int(sum(e > 5 for e in new_err)),
                "quality_ok": int(sum(r["new"]["quality_ok"] for r in rows)),
                "modes": {m: sum(r["new"]["mode"] == m for r in rows) for m in sorted({r["new"]["mode"] for r in rows})}},
    }
    if both:
        old_s = float(np.mean([r["old"]["seconds"] for r in both]))
        new_s = float(np.mean([r["new"]["seconds"] for r in both]))
        out["old"] = {"frames": [r["frame"] for r in both], "mean_seconds": old_s,
                      "mean_stage_seconds": {k: float(np.mean([r["old"]["stages"][k] for r in both])) for k in ("meshing", "registration")},
                      "mean_error_x100": float(np.mean([r["old"]["error_x100"] for r in both])),
                      "max_error_x100": float(np.max([r["old"]["error_x100"] for r in both])),
                      "modes": {m: sum(r["old"]["mode"] == m for r in both) for m in sorted({r["old"]["mode"] for r in both})}}
        out["same_frames"] = {"new_mean_seconds": new_s, "speedup_old_over_new": old_s / new_s,
                              "new_mean_error_x100": float(np.mean([r["new"]["error_x100"] for r in both]))}
    return out


def main(argv=None) -> int:
    from ds_registration.evaluation.benchmark import machine_info

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kind", choices=("hard", "walk"), default="hard")
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--frames", type=int, default=25)
    p.add_argument("--old-frames", type=int, default=6, help="frames 1..N also run today's meshed warm path")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recording", help="an existing recording folder (frames/, ground_truth/)")
    p.add_argument("--out", default="results/tracking")
    p.add_argument("--skip-end-to-end", action="store_true")
    p.add_argument("--weights", default="auto", help="features for frame 0 and re-initialisations: auto (by the shapes), shipped, animals, none, a file")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    recording = _recording(args, out)
    rows = per_frame(recording, args.frames, args.old_frames, weights=args.weights)
    result = {"machine": machine_info(), "load_average_before": load_before,
              "command": " ".join(["python -m ros_free_nodes.bench_tracking", *(argv if argv is not None else sys.argv[1:])]),
              "recording": str(recording), "summary": summarise(rows), "per_frame": rows}
    (out / "tracking.json").write_text(json.dumps(result, indent=1))  # kept if the end-to-end part fails
    if not args.skip_end_to_end:
        result["end_to_end"] = end_to_end(recording, out, args.weights)
    result["load_average_after"] = os.getloadavg()
    (out / "tracking.json").write_text(json.dumps(result, indent=1))
    s = result["summary"]
    n = s["new"]
    print(f"recording {recording} ({args.frames} frames); load average before {load_before[0]:.1f}, after {result['load_average_after'][0]:.1f}")
    print(f"new warm path: {n['mean_seconds_after_frame_0']:.3f} s/frame after frame 0 (stages: "
          + ", ".join(f"{k} {v:.3f}" for k, v in n["mean_stage_seconds_after_frame_0"].items())
          + f"); frame 0 {n['frame_0_seconds']:.1f} s; error x100 mean {n['mean_error_x100']:.2f}, max {n['max_error_x100']:.2f}, "
          f"above 5: {n['frames_above_5']}; quality ok {n['quality_ok']}/{len(rows)}; modes {n['modes']}")
    if "old" in s:
        o, same = s["old"], s["same_frames"]
        print(f"old warm path (frames {o['frames'][0]}..{o['frames'][-1]}): {o['mean_seconds']:.2f} s/frame (meshing "
              f"{o['mean_stage_seconds']['meshing']:.2f}, registration {o['mean_stage_seconds']['registration']:.2f}); error x100 mean "
              f"{o['mean_error_x100']:.2f}, max {o['max_error_x100']:.2f}; modes {o['modes']}")
        print(f"same frames: new {same['new_mean_seconds']:.3f} s/frame -> {same['speedup_old_over_new']:.1f}x faster "
              f"(new error there {same['new_mean_error_x100']:.2f})")
    e = result.get("end_to_end")
    if e:
        print(f"end to end (pipeline, folder): {e['frames']} frames in {e['seconds']:.1f} s = {e['frames_per_second']:.2f} frames/s, "
              f"{e['frames_per_second_after_frame_0']:.2f} frames/s after frame 0 ({e['frame_0_seconds']:.1f} s); error x100 mean "
              f"{e['mean_error_x100']:.2f}, max {e['max_error_x100']:.2f}; modes {e['modes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
