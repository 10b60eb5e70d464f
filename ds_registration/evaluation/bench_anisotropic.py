"""Robustness to meshing: FAUST_r pairs with the source re-sampled unevenly, against the plain pairs.

``python -m ds_registration.evaluation.bench_anisotropic [--data-root DIR] [--pairs N] [--config YAML] [--weights PATH]
[--out DIR]``

Two runs of the evaluation (:mod:`ds_registration.evaluation.benchmark`, i.e. ``ds-registration evaluate``)
on the same first ``N`` fixed pairs and config: ``faust_r`` (plain source) and ``faust_r_anisotropic``
(the source refined on one side, :func:`ds_registration.evaluation.synthetic.refine_region`: 1→4 midpoint
subdivision of the faces on the +x half, so the vertex density there is 4× and the surface is
unchanged; its original vertices keep their indices, so the FAUST_r ground truth still applies). Each
run keeps its full outputs (resumable) under ``<out>/faust_r`` and ``<out>/faust_r_anisotropic``
(default ``results/anisotropic``: FAUST-derived, research-only, keep out of the repository); this
prints the Princeton-protocol errors side by side. The remedies (area-weighted SHOT and marginals,
internal remesh) are config values, so ``--config`` measures each.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from ds_registration.evaluation.benchmark import BenchSettings, run_benchmark


def run(pairs: int = 6, config=None, data_root=None, weights=None, out="results/anisotropic") -> list[dict]:
    """Evaluate the first ``pairs`` fixed pairs plain and with refined sources; one row per pair done in both."""
    runs = {}
    for variant, dataset in (("plain", "faust_r"), ("refined", "faust_r_anisotropic")):
        settings = BenchSettings(dataset=dataset, data_root=data_root, pairs=pairs, config=config, weights=weights,
                                 out=str(Path(out) / dataset), command=f"bench_anisotropic run(pairs={pairs!r})")
        runs[variant] = run_benchmark(settings)["pairs"]
    rows = []
    for key in sorted(set(runs["plain"]) & set(runs["refined"])):
        plain, refined = runs["plain"][key], runs["refined"][key]
        rows.append({
            "pair": f"{plain['source']:03d}->{plain['target']:03d}",
            "source_vertices": plain["source_vertices"], "refined_source_vertices": refined["source_vertices"],
            "plain_seconds": plain["seconds"], "refined_seconds": refined["seconds"],
            "plain_error_x100": plain["mean_error_x100"], "refined_error_x100": refined["mean_error_x100"],
            "refined_mips_median": refined["mips"]["median_finite"],
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root")
    p.add_argument("--pairs", type=int, default=6, help="first N pairs of the fixed benchmark list")
    p.add_argument("--config")
    p.add_argument("--weights")
    p.add_argument("--out", default="results/anisotropic")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    rows = run(args.pairs, args.config, args.data_root, args.weights, args.out)
    if not rows:
        print("no pair finished in both runs", file=sys.stderr)
        return 1
    plain = np.mean([r["plain_error_x100"] for r in rows])
    refined = np.mean([r["refined_error_x100"] for r in rows])
    print(f"\nmean error x100: plain {plain:.2f}, refined source {refined:.2f}, ratio {refined / plain:.2f} ({len(rows)} pairs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
