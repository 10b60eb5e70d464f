"""Non-human, same-animal pairs without ground truth: the 30 camel-gallop pairs of pyFM, against its noisy maps.

    python tools/camel_bench.py [--weights auto|none|animals|PATH] [--rotate] [--set matching.reanchor_keep=[]] [--out rows.json]

The ten frames of the camel gallop (`../shared/data/camel_gallop_pyFM`, each frame remeshed on its own to ~5k vertices)
come with 30 "noisy pointwise maps" and no ground truth. Most of a noisy map is exact and a minority of vertices is
scattered, so the figure is a **disagreement**, not an error: per source vertex the median, over itself and its 8
nearest neighbours, of the distance x100 / sqrt(target area) between our image and the noisy map's — the scattered
noise drops out, a limb matched to the wrong limb does not. Right maps measure 0.5–2.2, a swapped pair of legs 6–11.
Research data (``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""
import argparse, json, time
from pathlib import Path

import numpy as np
import scipy.spatial

import ds_registration as dsr
from ds_registration.evaluation.datasets import data_root
from ds_registration.evaluation.synthetic import random_rotation
from ds_registration.geometry.io import read_mesh

p = argparse.ArgumentParser()
p.add_argument("--data-root", default=None)
p.add_argument("--weights", default="auto")
p.add_argument("--rotate", action="store_true", help="turn each source by a random rotation seeded by the pair")
p.add_argument("--set", action="append", default=[], help="section.key=JSON, e.g. matching.reanchor_keep=[]")
p.add_argument("--out", default=None)
a = p.parse_args()
cfg = dsr.load_config(None)
for s in a.set:
    k, v = s.split("=", 1); sec, key = k.split(".")
    cfg = cfg.replace(**{sec: {key: json.loads(v)}})
root = data_root(a.data_root) / "camel_gallop_pyFM"
weights = None if a.weights == "none" else a.weights
rows = []
for ref_file in sorted((root / "maps_noisy").iterdir()):
    i, j = map(int, ref_file.name.split("_to_"))
    va, fa = read_mesh(root / "off" / f"camel-gallop-{i:02d}.off")
    vb, fb = read_mesh(root / "off" / f"camel-gallop-{j:02d}.off")
    reference = np.loadtxt(ref_file, dtype=np.int64)
    _, near = scipy.spatial.cKDTree(va).query(va, k=9)
    source = np.array(va) @ random_rotation(1000 * i + j).T if a.rotate else va
    t = time.perf_counter()
    r = dsr.registration_deep_shells((source, fa), (vb, fb), config=cfg, weights=weights)
    seconds = time.perf_counter() - t
    d = 100 * np.linalg.norm(vb[r.source_to_target] - vb[reference], axis=1) / np.sqrt(dsr.Shape(vb, fb).area)
    row = {"pair": [i, j], "disagreement": round(float(np.median(d[near], axis=1).mean()), 2), "ok": r.quality.ok,
           "reasons": r.quality.reasons, "reanchored": r.quality.figures.get("reanchor", {}).get("taken"), "sec": round(seconds, 2),
           "reanchor": r.quality.figures.get("reanchor"), "basin_margin": r.quality.figures.get("basin_margin"),
           "feature_cost_ratio": r.quality.figures.get("feature_cost_ratio"), "weights": r.quality.figures.get("weights")}
    rows.append(row)
    print(json.dumps(row), flush=True)
d = np.array([r["disagreement"] for r in rows])
print(json.dumps({"pairs": len(rows), "mean": round(float(d.mean()), 2), "median": round(float(np.median(d)), 2),
                  "above_5": int((d > 5).sum()), "above_5_unflagged": sum(1 for r in rows if r["disagreement"] > 5 and r["ok"]),
                  "seconds_median": float(np.median([r["sec"] for r in rows]))}))
if a.out:
    Path(a.out).write_text(json.dumps(rows, indent=1))
