"""How well feature weights tell a body's left from its right, on labelled pairs (docs/training.md, "Session 31").

For each pair (A, B) and each lateral ground-truth point (farther than --lateral sqrt(area) from its left-right twin on
B), the feature distance from A's point to its true partner on B against the distance to the partner's twin. The
twins: the reference shape's map onto its own mirror image by the default call (learning/twins.py), carried to every
shape by the ground truth. Reports the share of lateral points closer to the twin (0.5: blind to the side), the pairs
where most are, the mean true / twin cost, and the pairs where the twin is cheaper on the whole.

    python tools/side_preference.py --data-root ../shared/data/SMAL_r_train/off_gz --pairs PAIRS \
        --weights animals animals_aligned faust_r shot lowpass
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from ds_registration.config import load_config
from ds_registration.learning.folder import find_gt_folder, read_val_pairs, read_vts
from ds_registration.learning.training import prepare_folder
from ds_registration.learning.twins import left_right_twins, mirrored_shapes
from ds_registration.matching.features import spectral_lowpass
from ds_registration.matching.weights import load_weights, resolve_weights


def on_prepared(p, indices):
    """Indices of the input mesh as indices of the prepared (cleaned) one (a dropped vertex: its nearest kept one)."""
    kept = np.asarray(p.report.vertex_map)
    inverse = np.full(len(p.input_vertices), -1, dtype=np.int64)
    inverse[kept] = np.arange(len(kept))
    out = inverse[indices]
    if (out < 0).any():
        out[out < 0] = cKDTree(p.input_vertices[kept]).query(p.input_vertices[indices[out < 0]])[1]
    return out


def features_of(which: str, model, p, cfg) -> np.ndarray:
    k = cfg.features.num_eigenpairs
    if which == "shot":
        return p.shot
    if which == "lowpass":
        return spectral_lowpass(p.shot, p.evecs[:, :k], p.mass)
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)
    with torch.no_grad():
        return model(f32(p.shot), f32(p.evals[:k]), f32(p.evecs[:, :k]), f32(p.mass)).numpy()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", required=True, type=Path, help="folder of shapes with .vts ground truth beside it")
    parser.add_argument("--pairs", required=True, type=Path, help="'SOURCE TARGET [KIND]' lines")
    parser.add_argument("--weights", nargs="+", default=["animals"],
                        help="weight files or shipped names; 'shot' and 'lowpass' for the descriptors themselves")
    parser.add_argument("--reference", default="00049424_ferrari", help="the shape whose map onto its mirror gives the twins")
    parser.add_argument("--lateral", type=float, default=0.15, help="points nearer their twin than this x sqrt(area) are left out")
    args = parser.parse_args(argv)

    cfg = load_config(None)
    names, prepared, _, raw = prepare_folder(args.data_root, cfg, progress=True)
    shapes = dict(zip(names, prepared))
    pairs = read_val_pairs(args.pairs, names)
    gt_folder = find_gt_folder(args.data_root)
    gt = {n: on_prepared(shapes[n], read_vts(gt_folder / f"{n}.vts", len(raw[i][0]))) for i, n in enumerate(names)}
    ref = shapes[args.reference]
    twin = left_right_twins([ref], mirrored_shapes([ref], cfg), [args.reference], cfg, progress=False)[0]
    # the twin of every ground-truth point, as a ground-truth point: carried by the reference
    template_twin = cKDTree(ref.vertices[gt[args.reference]]).query(ref.vertices[twin[gt[args.reference]]])[1]
    print(f"{len(pairs)} pairs; twins from {args.reference} onto its mirror image")
    for which in args.weights:
        model = None if which in ("shot", "lowpass") else load_weights(resolve_weights(which)).eval()
        feats = {n: features_of(which, model, shapes[n], cfg) for n in sorted({p.source for p in pairs} | {p.target for p in pairs})}
        shares, ratios = [], []
        for pair in pairs:
            fa, fb, b = feats[pair.source], feats[pair.target], shapes[pair.target]
            gb = gt[pair.target]
            lateral = np.linalg.norm(b.vertices[gb] - b.vertices[gb[template_twin]], axis=1) > args.lateral * np.sqrt(b.mass.sum())
            scale = ((fa[::7, None] - fb[None, ::7]) ** 2).sum(-1).mean()
            source = fa[gt[pair.source]][lateral]
            true = ((source - fb[gb][lateral]) ** 2).sum(1) / scale
            mirrored = ((source - fb[gb[template_twin]][lateral]) ** 2).sum(1) / scale
            shares.append(float((mirrored < true).mean()))
            ratios.append(float(true.mean() / mirrored.mean()))
        shares, ratios = np.array(shares), np.array(ratios)
        print(f"{which}: lateral points closer to the twin {shares.mean():.3f}, pairs with most so {(shares > 0.5).sum()}, "
              f"true / twin cost {ratios.mean():.3f}, pairs where the twin is cheaper {(ratios > 1).sum()} of {len(pairs)}")


if __name__ == "__main__":
    main()
