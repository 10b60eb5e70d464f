"""Other-meshing benchmark: FAUST's test subject in its original SMPL meshing against the FAUST_r remeshing.

    python tools/meshing_bench.py [--weights auto|none|PATH] [--pairs 20] [--out rows.json]

FAUST_r (Ren et al. 2018) remeshed every FAUST shape to ~5k vertices with its own triangulation; the original
registrations share the 6890-vertex SMPL mesh. FAUST_original_sample holds the two test shapes 080 and 081 in that
original meshing, so a pair (original, FAUST_r) has two independent triangulations of different resolution, on
test shapes, with exact ground truth (FAUST_r's ``.vts`` and ``sampleID.vts`` index the same 5000 template points).
Sources are turned by a random rotation seeded by the pair. Directions: original → FAUST_r (16 pairs, the source
above ``matching.max_points``, so its OT runs on a subsample) and FAUST_r → original (4 pairs).

Per pair: the Princeton geodesic error ×100 on the target (heat-method distances, cached), the verdict and its
reasons, seconds. Prints the mean, the median and the pairs above 10, flagged or not. Research data
(``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""
import argparse, json, time
from pathlib import Path

import numpy as np

import ds_registration as dsr
from ds_registration.evaluation import metrics
from ds_registration.evaluation.datasets import FaustR, data_root
from ds_registration.evaluation.synthetic import random_rotation
from ds_registration.geometry.io import read_mesh

ORIGINAL_TO_R = [(80, j) for j in (84, 85, 86, 87, 92, 94, 96, 98)] + [(81, j) for j in (83, 86, 88, 89, 91, 93, 95, 97)]
R_TO_ORIGINAL = [(84, 80), (95, 81), (98, 80), (89, 81)]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--weights", default="auto")
    p.add_argument("--config", default=None)
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    cfg = dsr.load_config(a.config)
    root = data_root()
    faust_r = FaustR(root)

    def original(i):
        v, f = read_mesh(root / "FAUST_original_sample" / "off_gz" / f"tr_reg_{i:03d}.off.gz")
        return v, f, faust_r.template_points()

    def remeshed(i):
        v, f = faust_r.shape(i)
        return np.asarray(v), np.asarray(f), faust_r.gt(i)

    cache = metrics.GeodesicCache()
    pairs = [(s, t, original, remeshed) for s, t in ORIGINAL_TO_R] + [(s, t, remeshed, original) for s, t in R_TO_ORIGINAL]
    rows = []
    for s, t, load_s, load_t in pairs[: a.pairs]:
        (va, fa, ga), (vb, fb, gb) = load_s(s), load_t(t)
        va = va @ random_rotation(1000 * s + t).T
        start = time.perf_counter()
        r = dsr.registration_deep_shells((va, fa), (vb, fb), config=cfg, weights=a.weights)
        seconds = time.perf_counter() - start
        e = 100 * metrics.geodesic_error(vb, fb, np.asarray(r.source_to_target)[ga], gb, geodesics=cache)
        rows.append({"pair": [s, t], "direction": f"{load_s.__name__} -> {load_t.__name__}",
                     "vertices": [len(va), len(vb)], "err": round(float(e.mean()), 3), "ok": bool(r.quality.ok),
                     "reasons": r.quality.reasons, "sec": round(seconds, 2),
                     "chirality": round(r.quality.figures["chirality"], 3)})
        print(json.dumps(rows[-1]), flush=True)
        if a.out:
            Path(a.out).write_text(json.dumps(rows, indent=1))
    errors = np.array([row["err"] for row in rows])
    bad = [row for row in rows if row["err"] > 10]
    print(f"{len(rows)} pairs: mean {errors.mean():.2f}, median {np.median(errors):.2f}, above 10: {len(bad)} "
          f"({sum(not row['ok'] for row in bad)} flagged); flagged below 10: {sum(not row['ok'] for row in rows if row['err'] <= 10)}")


if __name__ == "__main__":
    main()
