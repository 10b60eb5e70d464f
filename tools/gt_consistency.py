"""How much of an evaluation's error sits on ground-truth points whose ground truth contradicts itself.

    python tools/gt_consistency.py results/eval/faust_r [--rings 4]

FAUST_r's ground truth maps each template point to one vertex of each remeshed shape; where two parts of a body touch
(a hand on the hip, the inner thighs), a point can be assigned to the other, touching surface. Measured on pair
092→087: the 33 points above 10 ×100 were mapped by the matcher a few millimetres from their ground-truth vertex, but
that vertex lies 70–90 ×100 (geodesic) from the ground-truth vertices of the points around it — the ground truth
jumps, the map does not.

A ground-truth point k of a pair is *contested* when its target vertex g_t(k) lies farther than ``--rings`` edge rings
from the target vertices g_t(k') of most points k' whose source vertices are mesh neighbours of g_s(k). The test uses
the ground truth and the meshes only, never the map. Per pair and over all, it prints the contested share, the
evaluation's mean error and the mean over uncontested points (a secondary figure: the primary stays the Princeton
mean over every point). Reads a ``ds-registration evaluate --dataset faust_r`` output folder (``errors/<s>-<t>.npy``);
research data (``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.sparse

from ds_registration.evaluation.datasets import data_root
from ds_registration.geometry.io import read_mesh
from ds_registration.matching.quality import mesh_edges


def vertex_reach(faces: np.ndarray, n: int, rings: int) -> scipy.sparse.csr_matrix:
    """Boolean (n, n): vertices within ``rings`` edges of each other."""
    e = mesh_edges(faces)
    step = scipy.sparse.coo_matrix((np.ones(2 * len(e) + n, dtype=bool),
                                    (np.r_[e[:, 0], e[:, 1], np.arange(n)], np.r_[e[:, 1], e[:, 0], np.arange(n)])),
                                   shape=(n, n)).tocsr()
    reach = step
    for _ in range(rings - 1):
        reach = reach @ step
    return reach.tocsr()


def contested_points(source_faces, n_source, target_faces, n_target, gt_source, gt_target, rings: int) -> np.ndarray:
    """(K,) bool: ground-truth points whose target vertex is out of reach of most of their neighbours' (see above)."""
    source_step = vertex_reach(source_faces, n_source, 1)
    reach = vertex_reach(target_faces, n_target, rings)
    points_of = [[] for _ in range(n_source)]
    for k, v in enumerate(gt_source):
        points_of[v].append(k)
    contested = np.zeros(len(gt_source), dtype=bool)
    for k, v in enumerate(gt_source):
        around = [kk for u in source_step.indices[source_step.indptr[v]:source_step.indptr[v + 1]] if u != v for kk in points_of[u]]
        if not around:
            continue
        near = np.asarray(reach[gt_target[k], gt_target[around]].todense()).ravel()
        contested[k] = near.mean() < 0.5
    return contested


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("eval_dir")
    p.add_argument("--rings", type=int, default=4)
    args = p.parse_args()
    root = data_root() / "FAUST_r"
    shapes: dict[str, tuple] = {}

    def shape(name: str):
        if name not in shapes:
            mesh = read_mesh(root / "off" / f"tr_reg_{name}.off")
            gt = np.loadtxt(root / "corres" / f"tr_reg_{name}.vts", dtype=np.int64) - 1
            shapes[name] = (np.asarray(mesh[1]), len(mesh[0]), gt)
        return shapes[name]

    every, kept, share = [], [], []
    for path in sorted(Path(args.eval_dir, "errors").glob("*-*.npy")):
        if path.name.endswith(".nn_xyz.npy"):
            continue
        s, t = path.stem.split("-")
        (fs, ns, gs), (ft, nt, gt) = shape(s), shape(t)
        errors = np.load(path) * 100
        contested = contested_points(fs, ns, ft, nt, gs, gt, args.rings)
        every.append(errors.mean())
        kept.append(errors[~contested].mean())
        share.append(contested.mean())
        print(f"{s}->{t}: contested {100 * contested.mean():.2f} %, error {errors.mean():.3f}, uncontested {kept[-1]:.3f}, "
              f"above 10 {int((errors > 10).sum())} of which contested {int((contested & (errors > 10)).sum())}", flush=True)
    print(f"{len(every)} pairs: error {np.mean(every):.3f}, over uncontested points {np.mean(kept):.3f}, "
          f"contested share {100 * np.mean(share):.2f} %")


if __name__ == "__main__":
    main()
