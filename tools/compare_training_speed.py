"""Seconds per training pair (loss + backward) against an earlier commit, in one command; and the same numbers.

    OMP_NUM_THREADS=1 python tools/compare_training_speed.py [--baseline fa73829] [--samples 2000] [--repeats 5] [--threads 1] [--step]

The baseline commit is checked out into a temporary git worktree. Each measurement runs in a fresh Python
process (``--threads``, default one), alternating baseline and this tree, on the same FAUST_r pairs (cached preprocessing),
the same shipped weights and the same seeds; the first pair of each process is a warm-up and not timed (it
fills per-process caches). Every process also writes the loss and the weight gradients of one fixed pair and
seed, and the script prints how far this tree's are from the baseline's (relative norm), so the speed-up is
shown to leave the maths unchanged. Research data (FAUST_r) is read, never written.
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
import numpy as np, torch
spec = json.loads(sys.argv[1])
torch.set_num_threads(spec.get("threads", 1))
import ds_registration as dsr
from ds_registration.evaluation.datasets import FaustR
from ds_registration.learning.training import pair_loss
from ds_registration.matching.weights import load_weights
from ds_registration.matching.sinkhorn import flush_denormals
cfg = dsr.load_config(None)
ds = FaustR(spec["root"])
shapes = [dsr.preprocess(ds.shape(i), cfg) for i in spec["ids"]]
model = load_weights(spec["weights"])
times = []
from ds_registration.learning import training
step_pairs = [(a % len(shapes), (a + 1) % len(shapes)) for a in range(spec["pairs"])]
def sequential_step():
    model.zero_grad()
    for r, (i, j) in enumerate(step_pairs):
        pair_loss(model, shapes[i], shapes[j], cfg, np.random.default_rng([spec["seed"], r]), spec["samples"]).backward()
def training_step():  # this tree's step: the pairs side by side on the threads
    jobs = [training.PairJob(shapes[i], shapes[j], np.random.default_rng([spec["seed"], r])) for r, (i, j) in enumerate(step_pairs)]
    training.step_gradients(model, jobs, cfg, spec["samples"])
with flush_denormals():
    if spec["step"]:
        step = training_step if hasattr(training, "step_gradients") else sequential_step
        step()  # warm-up
        t = time.perf_counter()
        step()
        times = [(time.perf_counter() - t) / len(step_pairs)] * len(step_pairs)
    for r, (i, j) in enumerate([] if spec["step"] else [(0, 1)] + [(a % len(shapes), (a + 1) % len(shapes)) for a in range(spec["pairs"])]):
        model.zero_grad()
        t = time.perf_counter()
        loss = pair_loss(model, shapes[i], shapes[j], cfg, np.random.default_rng([spec["seed"], r]), spec["samples"])
        loss.backward()
        if r:
            times.append(time.perf_counter() - t)
    model.zero_grad()
    loss = pair_loss(model, shapes[0], shapes[1], cfg, np.random.default_rng(12345), spec["samples"])
    loss.backward()
np.savez(spec["grads"], loss=float(loss.detach()), weight=model.filter.weight.grad.numpy(), bias=model.filter.bias.grad.numpy())
print(json.dumps({"seconds": times}))
"""


def run(repo: Path, spec: dict) -> list[float]:
    threads = str(spec.get("threads", 1))
    env = dict(os.environ, PYTHONPATH=str(repo), OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    out = subprocess.run([sys.executable, "-c", WORKER, json.dumps(spec)], env=env, cwd=repo, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"worker failed in {repo}:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def main() -> None:
    import numpy as np

    p = argparse.ArgumentParser()
    p.add_argument("--baseline", default="fa73829", help="commit to compare against (default: before issue 13)")
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--pairs", type=int, default=3, help="timed pairs per process")
    p.add_argument("--repeats", type=int, default=3, help="processes per side")
    p.add_argument("--threads", type=int, default=1, help="torch / BLAS threads per process")
    p.add_argument("--step", action="store_true", help="time whole training steps of --pairs pairs (seconds per pair = "
                   "step time / pairs): the baseline's pairs one after the other, this tree's as its training runs them")
    args = p.parse_args()
    from ds_registration.evaluation.datasets import data_root
    from ds_registration.matching.weights import shipped_weights

    spec = {"root": str(data_root()), "ids": [0, 11, 25, 37], "weights": str(shipped_weights()), "samples": args.samples,
            "pairs": args.pairs, "threads": args.threads, "step": args.step}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), args.baseline], check=True,
                       capture_output=True)
        try:
            times: dict[str, list[float]] = {"baseline": [], "this tree": []}
            for r in range(args.repeats):
                for name, repo in (("baseline", base), ("this tree", REPO)):
                    grads = str(Path(tmp) / f"{name.replace(' ', '_')}.npz")
                    times[name] += run(repo, {**spec, "seed": r, "grads": grads})
                print(r, {k: [round(t, 3) for t in v[-args.pairs:]] for k, v in times.items()}, flush=True)
            old, new = np.load(Path(tmp) / "baseline.npz"), np.load(Path(tmp) / "this_tree.npz")
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    rel = {k: float(np.linalg.norm(new[k] - old[k]) / np.linalg.norm(old[k])) for k in ("weight", "bias")}
    print(f"samples {args.samples}, {args.threads} thread(s): median seconds per training pair: baseline {med['baseline']:.3f}, this tree "
          f"{med['this tree']:.3f}, speed-up {med['baseline'] / med['this tree']:.2f}x")
    print(f"same pair and seed: loss {float(old['loss']):.7g} vs {float(new['loss']):.7g} "
          f"(relative {abs(float(new['loss']) - float(old['loss'])) / abs(float(old['loss'])):.1e}); "
          f"gradient relative difference: weight {rel['weight']:.1e}, bias {rel['bias']:.1e}")


if __name__ == "__main__":
    main()
