"""Global-matching benchmark: pairs of an evaluation dataset through ``registration_deep_shells`` in one process.

    python tools/global_matching_bench.py --dataset scape --pairs 20 --rotate [--weights shipped|none|PATH]
        [--mirror] [--set matching.finalists=1] [--only '[[59, 66]]'] [--out rows.json]
    python tools/global_matching_bench.py --dataset folder --data-root ../shared/data/SMAL_r_train/off_gz \
        --pairs configs/smal_r_val_pairs.txt --rotate

Per pair: the mean Euclidean error x100 of the map at the ground-truth points over sqrt(target area) (a fast
proxy of the Princeton geodesic error; ``ds-registration evaluate`` gives the geodesic one), the error against
the left-right symmetric ground truth where the dataset has it, seconds, and the verdict with its figures.
``--rotate`` turns each source by a random rotation seeded by the pair; ``--mirror`` reflects the target.
Research data (``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""
import argparse, json, sys, time
import numpy as np
import ds_registration as dsr
from ds_registration.evaluation.datasets import evaluation_dataset
from ds_registration.evaluation.synthetic import random_rotation

p = argparse.ArgumentParser()
p.add_argument("--dataset", default="faust_r")
p.add_argument("--pairs", default="8", help="how many test pairs, or a pairs file for --dataset folder")
p.add_argument("--data-root", default=None, help="for --dataset folder: the folder of shapes with .vts ground truth")
p.add_argument("--rotate", action="store_true")
p.add_argument("--mirror", action="store_true")
p.add_argument("--weights", default="auto")
p.add_argument("--config", default=None)
p.add_argument("--set", action="append", default=[])
p.add_argument("--out", default=None)
p.add_argument("--only", default=None)
a = p.parse_args()
cfg = dsr.load_config(a.config)
for s in a.set:
    k, v = s.split("="); sec, key = k.split(".")
    cfg = cfg.replace(**{sec: {key: json.loads(v)}})
w = None if a.weights == "none" else a.weights
ds = evaluation_dataset(a.dataset, a.data_root)
pairs_arg = int(a.pairs) if a.pairs.isdigit() else a.pairs
rows = []
for (i, j) in (ds.test_pairs(pairs_arg) if a.only is None else [tuple(x) for x in json.loads(a.only)]):
    va, fa = ds.source_shape(i); vb, fb = ds.shape(j)
    va = np.array(va); vb = np.array(vb); fb = np.array(fb)
    if a.rotate:
        va = va @ random_rotation(1000 * i + j).T
    gt_b = ds.gt(j)
    if a.mirror:
        vb = vb * np.array([-1.0, 1, 1]); fb = fb[:, ::-1].copy()
    t = time.perf_counter()
    r = dsr.registration_deep_shells((va, fa), (vb, fb), config=cfg, weights=w)
    sec = time.perf_counter() - t
    area = dsr.Shape(vb, fb).area
    pred = r.source_to_target[ds.gt(i)]
    err = 100 * np.linalg.norm(vb[pred] - vb[gt_b], axis=1).mean() / np.sqrt(area)
    extra = {}
    if ds.has_gt_sym:
        gs = ds.gt_sym(j)
        extra["sym_err"] = round(100 * np.linalg.norm(vb[pred] - vb[gs], axis=1).mean() / np.sqrt(area), 2)
    q = getattr(r, "quality", None)
    row = {"pair": [i, j], "err": round(err, 2), "sec": round(sec, 2), **extra}
    if q is not None:
        row["ok"] = q.ok; row["q"] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in q.figures.items() if k != "global_candidates"}
    rows.append(row)
    print(json.dumps(row), flush=True)
errs = np.array([r["err"] for r in rows])
print(f"mean {errs.mean():.2f} median {np.median(errs):.2f} >10: {(errs > 10).sum()}/{len(errs)}  sec {np.mean([r['sec'] for r in rows]):.2f}")
if a.out:
    json.dump(rows, open(a.out, "w"))
