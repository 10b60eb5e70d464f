"""Robustness to meshing: FAUST_r pairs with the source re-sampled unevenly, against the plain pairs.

``python -m ds_registration.bench_anisotropic [--data-root DIR] [--pairs N] [--config YAML]``

The source of each pair is refined on one side (:func:`ds_registration.synthetic.refine_region`:
1→4 midpoint subdivision of the faces on the +x half, so the vertex density there is 4× and the
surface is unchanged). Its original vertices keep their indices, so the FAUST_r ground truth still
applies. Each pair is matched twice — plain source, refined source — and the Princeton-protocol
errors are compared; the remedies (area-weighted SHOT and marginals, internal remesh) are config
values, so ``--config`` measures each.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .datasets import FaustR, faust_r_test_pairs
from .evaluation import GeodesicCache, geodesic_error
from .registration import registration_deep_shells
from .synthetic import refine_region


def run(pairs, config=None, data_root=None) -> list[dict]:
    ds = FaustR(data_root)
    geodesics = GeodesicCache()
    rows = []
    for a, b in pairs:
        va, fa = ds.shape(a)
        vb, fb = ds.shape(b)
        gta, gtb = ds.gt(a), ds.gt(b)
        dense_v, dense_f = refine_region(va, fa, rounds=1)
        row = {"pair": f"{a:03d}->{b:03d}", "source_vertices": len(va), "refined_source_vertices": len(dense_v)}
        for name, source in (("plain", (va, fa)), ("refined", (dense_v, dense_f))):
            t = time.perf_counter()
            result = registration_deep_shells(source, (vb, fb), config=config)
            row[f"{name}_seconds"] = time.perf_counter() - t
            errors = geodesic_error(vb, fb, result.source_to_target[gta], gtb, geodesics=geodesics)
            row[f"{name}_error_x100"] = float(100 * errors.mean())
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root")
    p.add_argument("--pairs", type=int, default=6, help="first N pairs of the fixed benchmark list")
    p.add_argument("--config")
    args = p.parse_args(argv)
    rows = run(faust_r_test_pairs(args.pairs), args.config, args.data_root)
    plain = np.mean([r["plain_error_x100"] for r in rows])
    refined = np.mean([r["refined_error_x100"] for r in rows])
    print(f"\nmean error x100: plain {plain:.2f}, refined source {refined:.2f}, ratio {refined / plain:.2f} ({len(rows)} pairs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
