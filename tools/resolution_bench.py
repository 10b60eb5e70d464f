"""Other resolutions and bodies: the default call on meshes remeshed to another vertex count, and the scan-folder graph.

    python tools/resolution_bench.py --set faust_r --vertices 2500 [--pairs 12] [--weights auto|none|PATH]
    python tools/resolution_bench.py --set cc0 --vertices 2500 [--pairs 8]
    python tools/resolution_bench.py --set walk --vertices 2500 [--frames 10]

* ``faust_r``: the fixed FAUST_r test pairs, both shapes remeshed by the project's remesher to ``--vertices``, the
  source randomly rotated; ground truth carried by ``remesh.transfer_map``; error: the Euclidean proxy (×100 over
  sqrt(target area)) of the map at the ground-truth points.
* ``cc0``: the shipped CC0 body in random poses (``pose_template(seed=...)``) onto itself in other random poses, every
  second source another body shape (``subject_template``: thicker, shorter, wider, a belly), both remeshed, the source
  rotated; same error.
* ``walk``: a generated walk cycle (``--frames`` frames over one stride cycle, 40k points a frame, 4 cameras) through
  the scan-folder graph of ``configs/pipeline_scan_folder.yaml`` (meshing at ``--vertices``, FPFH + RANSAC, Deep Shells);
  error: the pipeline's correspondence mean, in cm.

Prints each pair or frame with the verdict, then the mean, the worst and the failures (above 10, or 4 cm for ``walk``)
and how many of them were flagged.
"""
import argparse, json, tempfile, time
from pathlib import Path

import numpy as np

import ds_registration as dsr
from ds_registration.evaluation.synthetic import random_rotation
from ds_registration.geometry.remesh import remesh, transfer_map


def _proxy(result, target_vertices, target_faces, source_gt, target_gt) -> float:
    area = dsr.Shape(target_vertices, target_faces).area
    pred = target_vertices[result.source_to_target[source_gt]]
    return float(100 * np.linalg.norm(pred - target_vertices[target_gt], axis=1).mean() / np.sqrt(area))


def mesh_pairs(which: str, vertices: int, count: int):
    """(name, (source v, f, gt), (target v, f, gt)) with the ground truth at common points."""
    if which == "faust_r":
        from ds_registration.evaluation.datasets import FaustR, faust_r_test_pairs

        ds, done = FaustR(), {}

        def shape(i):
            if i not in done:
                v, f = ds.shape(i)
                rv, rf = remesh(v, f, vertices)
                done[i] = rv, rf, transfer_map(v, rv, rf)[ds.gt(i)]
            return done[i]

        for a, b in faust_r_test_pairs(count):
            yield f"{a}->{b}", shape(a), shape(b)
        return
    from ds_registration.assets.template import load_human_template, pose_template
    from ds_registration.evaluation.sequence import subject_template

    body = load_human_template()
    other = subject_template(girth=1.6, height=0.95, width=1.08, belly=0.08)
    faces = np.asarray(body.faces)
    for s in range(count):
        posed = [pose_template(body if s % 2 == 0 else other, seed=100 + s), pose_template(body, seed=200 + s)]
        meshes = [remesh(v, faces, vertices) for v in posed]
        yield (f"{'same' if s % 2 == 0 else 'other'} body, seed {s}",
               *[(rv, rf, transfer_map(v, rv, rf)) for v, (rv, rf) in zip(posed, meshes)])


def walk(vertices: int, frames: int, weights: str) -> list[dict]:
    from ros_free_nodes import Pipeline
    from ros_free_nodes.graph import graph_from_dict
    from ros_free_nodes.recording import write_walk_recording
    from ros_free_nodes.store import FrameStore
    import yaml

    graph = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "pipeline_scan_folder.yaml").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        recording = Path(tmp) / "walk"
        write_walk_recording(recording, frames, target_points=40_000, cycles=1.0, progress=False)
        graph["output"] = str(Path(tmp) / "run")
        graph["method"] = {"remesh": {"target_vertices": vertices}}
        for node in graph["nodes"]:
            if node["type"] == "folder_source":
                node["params"] = {"path": str(recording / "frames"), "ground_truth": str(recording / "ground_truth")}
            if node["type"] == "deep_shells":
                node["params"] = {**node.get("params", {}), "weights": weights}
        Pipeline(graph_from_dict(graph)).run(progress=False)
        store = FrameStore(graph["output"])
        return [{"name": f"frame {i}", "err": round(100 * store.record(i)["error"]["correspondence_mean"], 2),
                 "ok": bool(store.record(i)["quality"]["ok"])} for i in range(frames)]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--set", choices=["faust_r", "cc0", "walk"], required=True)
    p.add_argument("--vertices", type=int, default=2500)
    p.add_argument("--pairs", type=int, default=12)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--weights", default="auto")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.set == "walk":
        rows, limit = walk(a.vertices, a.frames, a.weights), 4.0
        for row in rows:
            print(json.dumps(row), flush=True)
    else:
        rows, limit = [], 10.0
        for name, (va, fa, ga), (vb, fb, gb) in mesh_pairs(a.set, a.vertices, a.pairs):
            start = time.perf_counter()
            r = dsr.registration_deep_shells((va @ random_rotation(len(rows) + 7).T, fa), (vb, fb), weights=a.weights)
            rows.append({"name": name, "err": round(_proxy(r, vb, fb, ga, gb), 2), "ok": bool(r.quality.ok),
                         "reasons": r.quality.reasons, "sec": round(time.perf_counter() - start, 1)})
            print(json.dumps(rows[-1]), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))
    e = np.array([row["err"] for row in rows])
    bad = [row for row in rows if row["err"] > limit]
    print(f"{a.set} at {a.vertices} vertices, weights {a.weights}: {len(rows)}, mean {e.mean():.2f}, median "
          f"{np.median(e):.2f}, worst {e.max():.2f}; above {limit:g}: {len(bad)} ({sum(not row['ok'] for row in bad)} flagged); "
          f"flagged below: {sum(not row['ok'] for row in rows if row['err'] <= limit)}")


if __name__ == "__main__":
    main()
