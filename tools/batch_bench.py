"""Batch speed-up: the same scans through ``run_batch`` on 1 worker x 1 thread and on 2 workers x 1 thread,
in one run, and whether both wrote the same registrations.

    python tools/batch_bench.py [--scans 4] [--points 100000] [--out results/batch_bench]

The scans are the demo's: the shipped CC0 human template (5k vertices) in a new pose per seed, turned and
moved, captured by four virtual depth cameras with noise and outliers. Default configuration and weights,
as ``ds-registration batch`` runs them. Each configuration starts from an empty preprocessing cache (so
neither profits from the other's cached scan meshes) and is timed end to end as a user sees it: cluster
start, template preparation, scatter, every scan, shut-down. Before and after, the machine's own ceiling: two
single-threaded kernels that share nothing, side by side, over one alone (:func:`parallel_ceiling`) — a
batch of independent scans cannot beat it. Writes ``results.json`` with the machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def make_scans(folder: Path, n: int, points: int) -> Path:
    """``folder/scans/scan<seed>.npy`` (xyz + normals) and ``folder/template.ply``; returns the template path."""
    from ds_registration.demo import generate_demo_scan
    from ds_registration.geometry.io import write_mesh

    (folder / "scans").mkdir(parents=True, exist_ok=True)
    for seed in range(n):
        path = folder / "scans" / f"scan{seed}.npy"
        demo = generate_demo_scan(seed=seed, target_points=points)
        if not path.is_file():
            np.save(path, np.hstack([demo.points, demo.normals]))
    write_mesh(folder / "template.ply", demo.template_vertices, demo.template_faces)
    return folder / "template.ply"


# Two fixed single-threaded kernels (interpreter loop; small cache-resident matrix products) that need no memory
# bandwidth: what two processes side by side get out of this machine's two cores when nothing is shared.
CEILING_KERNEL = """
import time, numpy as np
t = time.perf_counter(); x = 0
for i in range(6_000_000): x += i * i % 7
a = np.random.default_rng(0).random((160, 160))
for _ in range(1500): a = np.tanh(a @ a.T * 1e-2)
print(time.perf_counter() - t)
"""


def parallel_ceiling(rounds: int = 2) -> dict:
    """The speed-up of two copies of :data:`CEILING_KERNEL` side by side over one alone (2.0 on two free
    cores; less where the two vCPUs share a physical core or the host is busy), best of ``rounds``."""
    import subprocess

    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def run(copies: int) -> float:
        t = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", CEILING_KERNEL], env=env, stdout=subprocess.PIPE) for _ in range(copies)]
        for proc in procs:
            proc.communicate()
        return time.perf_counter() - t

    alone = min(run(1) for _ in range(rounds))
    pair = min(run(2) for _ in range(rounds))
    return {"one_alone_seconds": alone, "two_side_by_side_seconds": pair, "speedup": 2.0 * alone / pair}


def same_outputs(a: Path, b: Path, stems: list[str]) -> dict:
    """Per scan: equal maps (exactly) and the largest difference of the deformed positions."""
    from ds_registration.geometry.io import read_mesh

    out = {}
    for stem in stems:
        ca, cb = np.load(a / stem / "correspondences.npz"), np.load(b / stem / "correspondences.npz")
        maps = all(np.array_equal(ca[k], cb[k]) for k in ("template_to_scan_point", "template_to_scan_vertex", "scan_vertex_to_template"))
        diff = float(np.abs(read_mesh(a / stem / "deformed_template.ply")[0] - read_mesh(b / stem / "deformed_template.ply")[0]).max())
        out[stem] = {"maps_equal": maps, "max_position_difference": diff}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=4)
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--out", default=str(REPO / "results" / "batch_bench"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    import distributed  # noqa: F401  (its logging set-up first, then quieter)

    logging.getLogger("distributed").setLevel(logging.ERROR)
    from ds_registration.batch.engine import ExecutorSettings, run_batch
    from ds_registration.evaluation.benchmark import machine_info

    root = Path(args.out)
    t = time.perf_counter()
    template = make_scans(root / "input", args.scans, args.points)
    print(f"{args.scans} scans of {args.points} points generated in {time.perf_counter() - t:.1f} s", flush=True)
    runs = {}
    load_before = os.getloadavg()
    ceiling = [parallel_ceiling()]
    print(f"machine ceiling (two single-threaded kernels side by side over one): {ceiling[0]['speedup']:.2f}x", flush=True)
    for workers in (1, 2):
        name = f"{workers}x1"
        out = root / name
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(root / f"cache-{name}", ignore_errors=True)
        os.environ["DS_REGISTRATION_CACHE"] = str(root / f"cache-{name}")  # a cold cache for each (workers inherit it)
        t, t_unix = time.perf_counter(), time.time()
        summary = run_batch(root / "input" / "scans", template, out, executor=ExecutorSettings(workers=workers, threads_per_worker=1),
                            progress=False)
        seconds = time.perf_counter() - t
        runs[name] = {"seconds": seconds, "template_seconds": summary["template_seconds"], "counts": summary["counts"],
                      "per_scan_seconds": {k: r.get("seconds") for k, r in summary["scans"].items()},
                      "per_scan_cpu_seconds": {k: r.get("cpu_seconds") for k, r in summary["scans"].items()},
                      "loadavg_after": os.getloadavg(),
                      # seconds after the run began: scan meshed from, registered from, written at
                      "timeline": {k: [round(r["timeline"][s] - t_unix, 2) for s in ("meshing_started", "registration_started", "finished")]
                                   for k, r in summary["scans"].items() if "timeline" in r}}
        print(f"{name}: {seconds:.1f} s ({summary['counts']}), per scan "
              + ", ".join(f"{v:.1f}" for v in runs[name]["per_scan_seconds"].values()) + " (CPU "
              + ", ".join(f"{v:.1f}" for v in runs[name]["per_scan_cpu_seconds"].values()) + f"); load {os.getloadavg()}", flush=True)
        print(f"  timeline (meshing from, registration from, done; s): {runs[name]['timeline']}", flush=True)
    ceiling.append(parallel_ceiling())
    print(f"machine ceiling after: {ceiling[1]['speedup']:.2f}x", flush=True)
    stems = sorted(runs["1x1"]["per_scan_seconds"])
    result = {
        "command": " ".join(["python", "tools/batch_bench.py", *(argv if argv is not None else sys.argv[1:])]),
        "scans": args.scans, "points": args.points, "runs": runs,
        "speedup_2x1_over_1x1": runs["1x1"]["seconds"] / runs["2x1"]["seconds"],
        "machine_parallel_ceiling": ceiling,
        "identical": same_outputs(root / "1x1", root / "2x1", stems),
        "machine": machine_info(), "loadavg_before": load_before,
    }
    (root / "results.json").write_text(json.dumps(result, indent=1, default=str))
    print(f"speed-up 2 workers x 1 thread over 1 x 1: {result['speedup_2x1_over_1x1']:.2f}x; "
          f"maps equal: {all(v['maps_equal'] for v in result['identical'].values())}, largest position difference "
          f"{max(v['max_position_difference'] for v in result['identical'].values()):.2g}; load average before {load_before}")
    print(f"wrote {root / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
