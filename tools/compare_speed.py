"""Seconds per registration against an earlier commit, in one command (cached preprocessing, same pairs).

    python tools/compare_speed.py [--baseline ba90a1a] [--pairs 6] [--config YAML] [--warm]
                                  [--smal lion3:lion6,cow_alph4:hippo5 --weights animals]

The baseline commit is checked out into a temporary git worktree; each pair is registered alternately by the
baseline and by this tree, each in a fresh Python process with the same warm preprocessing cache and the same
shipped weights file, and the registration call alone is timed: the process's first call (imports such as
Open3D's, weights, first-use costs: ~1 s), or with ``--warm`` a second call of the same pair, what each pair of a
batch costs. Threads: ``OMP_NUM_THREADS`` (default 1). Prints both medians and their ratio. Research
data (FAUST_r, or with ``--smal`` named pairs of SMAL_r_train, under ``$DS_REGISTRATION_DATA`` or ../shared/data) is
read, never written.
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
import ds_registration as dsr
from pathlib import Path
import numpy as np
spec = json.loads(sys.argv[1])
sys.path.insert(0, spec["repo"])
def shape(i):
    if spec.get("smal"):
        from ds_registration.evaluation.datasets import FolderCollection
        shapes = FolderCollection(spec["smal"])
        return shapes.shape(shapes.index(i))
    root = Path(spec["faust"])
    import trimesh
    m = trimesh.load(root / "off" / f"tr_reg_{i:03d}.off", process=False)
    return np.asarray(m.vertices), np.asarray(m.faces)
a, b = shape(spec["source"]), shape(spec["target"])
cfg = dsr.load_config(spec["config"])
pa, pb = dsr.preprocess(a, cfg), dsr.preprocess(b, cfg)
if spec["warm"]:  # what each pair of a batch sees: the process's first-call costs paid once, untimed
    dsr.registration_deep_shells(pa, pb, config=cfg, weights=spec["weights"])
t = time.perf_counter()
dsr.registration_deep_shells(pa, pb, config=cfg, weights=spec["weights"])
print(json.dumps({"seconds": time.perf_counter() - t}))
"""


def run(repo: Path, spec: dict) -> float:
    env = dict(os.environ, PYTHONPATH=str(repo), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    out = subprocess.run([sys.executable, "-c", WORKER, json.dumps({**spec, "repo": str(repo)})], env=env, cwd=repo,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--baseline", default="ba90a1a")
    p.add_argument("--pairs", type=int, default=6)
    p.add_argument("--config", default=None)
    p.add_argument("--warm", action="store_true", help="time a second call in the process (a batch's per-pair cost)")
    p.add_argument("--smal", default=None, help="pairs of SMAL_r_train shapes by name, 'a:b,c:d' (instead of FAUST_r)")
    p.add_argument("--weights", default=None, help="weights argument of the call (default: the shipped human file)")
    args = p.parse_args()
    from ds_registration.evaluation.datasets import data_root, faust_r_test_pairs
    from ds_registration.matching.weights import shipped_weights

    faust = data_root() / "FAUST_r"
    smal = str(data_root() / "SMAL_r_train" / "off_gz") if args.smal else None
    weights = args.weights or str(shipped_weights())
    pairs = [tuple(pair.split(":")) for pair in args.smal.split(",")] if args.smal else faust_r_test_pairs(args.pairs)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), args.baseline], check=True,
                       capture_output=True)
        try:
            times: dict[str, list[float]] = {"baseline": [], "this tree": []}
            for source, target in pairs:
                spec = {"faust": str(faust), "smal": smal, "source": source, "target": target, "weights": weights,
                        "config": args.config, "warm": args.warm}
                run(REPO, spec)  # warms the cache for both (rigid-invariant preprocessing, same key scheme)
                times["baseline"].append(run(base, spec))
                times["this tree"].append(run(REPO, spec))
                print(source, target, {k: round(v[-1], 2) for k, v in times.items()}, flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"median seconds per pair: baseline {med['baseline']:.2f}, this tree {med['this tree']:.2f}, "
          f"ratio {med['this tree'] / med['baseline']:.2f}")


if __name__ == "__main__":
    main()
