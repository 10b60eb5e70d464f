"""Seconds per partial scan against an earlier commit, in one command (the partial benchmark's scans, warm caches).

    python tools/partial_speed.py [--baseline 3507291] [--scans 4] [--views 1]

The baseline commit is checked out into a temporary git worktree; each scan of ``tools/partial_bench.py`` (one or two
cameras) is registered alternately by the baseline and by this tree, each in a fresh Python process, and the second
call of the same scan is timed (the first pays imports, the template's rig and the preprocessing cache: what a
recording's later scans cost). Prints both means, medians and their ratio. Research data (FAUST_r under
``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WORKER = r"""
import json, sys, time
import numpy as np
spec = json.loads(sys.argv[1])
import ds_registration as dsr
from ds_registration.evaluation.datasets import posed_scan_pairs
from ds_registration.evaluation.scan_simulation import simulate_scan
cameras = {1: (0,), 2: (0, 1)}[spec["views"]]
for n, subject, template, posed, fs, template_mesh, rotation in posed_scan_pairs(spec["scan"], 1):
    ring = simulate_scan(posed, fs, n_cameras=8, seed=n, up=tuple(rotation[:, 1]), target_points=None,
                         outlier_fraction=0.0, resolution=(480, 360))
    rng = np.random.default_rng(n)
    hit = np.flatnonzero(np.isin(ring.camera_index, cameras))
    points = ring.points[rng.choice(hit, size=min(40_000, hit.size), replace=False)]
    where = ring.camera_locations[list(cameras)]
    dsr.register_scan_to_template(points, template_mesh, camera_locations=where)
    t = time.perf_counter()
    dsr.register_scan_to_template(points, template_mesh, camera_locations=where)
    print(json.dumps({"seconds": time.perf_counter() - t, "module": dsr.__file__}))
"""


def run(tree: Path, scan: int, views: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", WORKER, json.dumps({"scan": scan, "views": views})], env=env,
                         capture_output=True, text=True, check=True, cwd=tree)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    if not row["module"].startswith(str(tree)):
        raise RuntimeError(f"the worker imported {row['module']}, not the tree {tree}")
    return float(row["seconds"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", default="3507291")
    p.add_argument("--scans", type=int, default=4)
    p.add_argument("--views", type=int, default=1, choices=(1, 2))
    args = p.parse_args()
    times = {"baseline": [], "this tree": []}
    with tempfile.TemporaryDirectory(prefix="partial_speed_") as folder:
        base = Path(folder) / "baseline"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), args.baseline], check=True,
                       capture_output=True)
        try:
            for scan in range(args.scans):
                order = (("baseline", base), ("this tree", REPO))
                for name, tree in order if scan % 2 == 0 else order[::-1]:
                    times[name].append(run(tree, scan, args.views))
                    print(f"scan {scan} {name}: {times[name][-1]:.2f} s", flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], check=False,
                           capture_output=True)
    for name, values in times.items():
        print(f"{name}: mean {statistics.mean(values):.2f} s, median {statistics.median(values):.2f} s")
    print(f"ratio (this tree / baseline, means): {statistics.mean(times['this tree']) / statistics.mean(times['baseline']):.3f}")


if __name__ == "__main__":
    main()
