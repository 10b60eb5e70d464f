"""Tracking benchmark: warm start against registering every frame from scratch, on the generated walk.

::

    python -m ros_free_nodes.bench_tracking [--recording DIR] [--frames 30] [--out results/tracking]

1. The walk recording (:func:`ros_free_nodes.recording.write_walk_recording`, 30 frames, 40k points,
   one walk cycle) is generated into ``<out>/recording`` unless ``--recording`` names one.
2. Per frame, interleaved in one process so both see the same machine load: the frame is meshed once,
   then registered by a warm-starting :class:`~ds_registration.tracking.tracker.DeformableTracker` and by one
   with ``tracking.warm_start: false``. Recorded: registration seconds (meshing excluded, it is the
   same for both), mode, and the errors against ground truth (correspondence: matched scan vertex vs
   the true position of each template vertex; deformed template vs truth), in metres.
3. End to end: the tracking graph (``configs/pipeline_tracking.yaml`` wiring) from the folder and from
   the MCAP bag, wall time and frames per second, each in a fresh run folder.

Writes ``<out>/tracking.json`` and prints a markdown summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _per_frame(recording: Path, frames: int, config=None) -> list[dict]:
    from tqdm.auto import tqdm

    from ds_registration.config import load_config
    from ds_registration.geometry.io import read_point_cloud
    from ds_registration.scan.meshing import mesh_point_cloud
    from ds_registration.assets.template import load_human_template
    from ds_registration.tracking.tracker import DeformableTracker

    cfg = load_config(config)
    t = load_human_template()
    template = (np.asarray(t.vertices, dtype=np.float64), np.asarray(t.faces, dtype=np.int64))
    warm = DeformableTracker(template, cfg)
    scratch = DeformableTracker(warm.template, cfg.replace(tracking={"warm_start": False}))
    rows = []
    for i in tqdm(range(frames), desc="frames", unit="frame"):
        points, normals = read_point_cloud(recording / "frames" / f"frame_{i:06d}.ply")
        truth = np.load(recording / "ground_truth" / f"frame_{i:06d}.npy")
        t0 = time.perf_counter()
        mesh = mesh_point_cloud(points, normals, depth=cfg.scan.poisson_depth, density_quantile=cfg.scan.density_quantile,
                                target_vertices=cfg.remesh.target_vertices, seed=cfg.seed)
        row = {"frame": i, "meshing_seconds": time.perf_counter() - t0}
        for name, tracker in (("warm", warm), ("scratch", scratch)):
            tracked = tracker.track(mesh, points, i)
            matched = mesh.vertices[tracked.result.template_to_scan_vertex]
            row[name] = {
                "mode": tracked.mode, "seconds": tracked.seconds, "quality_ok": tracked.quality_ok,
                "correspondence_error": float(np.linalg.norm(matched - truth, axis=1).mean()),
                "deformed_template_error": float(np.linalg.norm(tracked.result.deformed_template_vertices - truth, axis=1).mean()),
            }
        rows.append(row)
    return rows


def _end_to_end(recording: Path, out: Path) -> dict:
    from .graph import Pipeline, graph_from_dict

    results = {}
    for label, source in (("folder", {"type": "folder_source", "params": {"path": str(recording / "frames")}}),
                          ("mcap_bag", {"type": "bag_source", "params": {"path": str(recording / "walk_mcap")}})):
        source["params"]["ground_truth"] = str(recording / "ground_truth")
        graph = graph_from_dict({"output": str(out / f"run_{label}"), "queue_size": 2, "nodes": [
            {"name": "frames", "output": "clouds", **source},
            {"name": "mesh", "type": "meshing", "input": "clouds", "output": "meshes"},
            {"name": "track", "type": "tracking", "input": "meshes", "output": "results"},
            {"name": "save", "type": "frame_sink", "input": "results"},
            {"name": "summary", "type": "summary_sink", "input": "results"},
        ]})
        report = Pipeline(graph).run(fresh=True)
        summary = json.loads((out / f"run_{label}" / "summary.json").read_text())
        results[label] = {"seconds": report.seconds, "frames": summary["frames"],
                          "frames_per_second": summary["frames"] / report.seconds,
                          "mean_correspondence_error": summary["mean_correspondence_error"], "modes": summary["modes"]}
    return results


def main(argv=None) -> int:
    from ds_registration.evaluation.benchmark import machine_info

    from .recording import write_walk_recording

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recording", help="an existing recording folder (default: generate one into OUT/recording)")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--out", default="results/tracking")
    p.add_argument("--skip-end-to-end", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recording = Path(args.recording) if args.recording else out / "recording"
    if not recording.exists():
        write_walk_recording(recording, args.frames)
    rows = _per_frame(recording, args.frames)
    later = [r for r in rows if r["frame"] > 0]
    summary = {
        name: {"mean_seconds_after_frame_0": float(np.mean([r[name]["seconds"] for r in later])),
               "mean_correspondence_error": float(np.mean([r[name]["correspondence_error"] for r in rows])),
               "mean_deformed_template_error": float(np.mean([r[name]["deformed_template_error"] for r in rows])),
               "quality_ok": sum(r[name]["quality_ok"] for r in rows),
               "modes": {m: sum(r[name]["mode"] == m for r in rows) for m in sorted({r[name]["mode"] for r in rows})}}
        for name in ("warm", "scratch")
    }
    summary["speedup_scratch_over_warm"] = summary["scratch"]["mean_seconds_after_frame_0"] / summary["warm"]["mean_seconds_after_frame_0"]
    summary["mean_meshing_seconds"] = float(np.mean([r["meshing_seconds"] for r in rows]))
    result = {"machine": machine_info(), "command": " ".join(["python -m ros_free_nodes.bench_tracking", *(argv or sys.argv[1:])]),
              "summary": summary, "per_frame": rows}
    (out / "tracking.json").write_text(json.dumps(result, indent=1))  # kept if the end-to-end part fails
    if not args.skip_end_to_end:
        result["end_to_end"] = _end_to_end(recording, out)
        (out / "tracking.json").write_text(json.dumps(result, indent=1))
    w, s = summary["warm"], summary["scratch"]
    print(f"| | registration s/frame (frames 1+) | corr. error (cm) | deformed template error (cm) | quality ok | modes |\n|---|---|---|---|---|---|")
    for name, v in (("warm start", w), ("from scratch", s)):
        print(f"| {name} | {v['mean_seconds_after_frame_0']:.2f} | {100 * v['mean_correspondence_error']:.2f} | "
              f"{100 * v['mean_deformed_template_error']:.2f} | {v['quality_ok']}/{len(rows)} | {v['modes']} |")
    print(f"\nspeed-up (scratch / warm): {summary['speedup_scratch_over_warm']:.2f}x; meshing {summary['mean_meshing_seconds']:.2f} s/frame")
    for label, e in result.get("end_to_end", {}).items():
        print(f"end to end ({label}): {e['frames']} frames in {e['seconds']:.1f} s = {e['frames_per_second']:.3f} frames/s, "
              f"mean correspondence error {100 * e['mean_correspondence_error']:.2f} cm, modes {e['modes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
