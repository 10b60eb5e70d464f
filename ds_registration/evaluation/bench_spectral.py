r"""Benchmark of :func:`ds_registration.geometry.spectral.laplacian_eigenpairs`.

Compares the spectrum-slicing solver (``method="sliced"``) with the plain
SciPy baseline (``scipy.sparse.linalg.eigsh`` shift-invert, default BLAS
threads) in the same process, and checks accuracy against a tight
(``tol=1e-12``) ``eigsh`` reference.

Meshes are normalised to total area 0.44 (centred, uniformly scaled) before
timing, as in the Deep Shells pipeline.  Reported per stage: wall seconds,
speed-up over the baseline, max relative eigenvalue error w.r.t. the tight
reference, :math:`\max|\Phi^\top A\Phi-I|` and the max relative residual.

Run ``python -m ds_registration.evaluation.bench_spectral [--data-root DIR]``.  With the
research data present it uses FAUST_r ``tr_reg_080`` (5k vertices) and
subdivisions of it (20k, 50k vertices); otherwise generated spheres.  The
data are only read, never copied.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np

from ds_registration.geometry.spectral import cotangent_stiffness, laplacian_eigenpairs, lumped_mass

__all__ = ["run", "main", "normalise_area", "generated_mesh"]

logger = logging.getLogger(__name__)

TARGET_AREA = 0.44
FAUST_SHAPE = Path("FAUST_r") / "off" / "tr_reg_080.off"


def default_data_root():
    env = os.environ.get("DS_REGISTRATION_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def normalise_area(vertices, faces, area=TARGET_AREA):
    """Centre at the area-weighted centroid and scale to total ``area``."""
    V = np.asarray(vertices, float)
    a = lumped_mass(V, faces)
    V = V - (a[:, None] * V).sum(0) / a.sum()
    return V * math.sqrt(area / a.sum())


def _load(path):
    import trimesh

    m = trimesh.load(str(path), process=False)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _subdivide_to(V, F, n_target):
    """Uniformly refine (trimesh ``subdivide_to_size``) to ~n_target verts."""
    import trimesh

    if len(V) >= 0.9 * n_target:
        return V, F
    edges = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    lo, hi = 1e-3 * edges.mean(), edges.max()  # max_edge bracket
    best = None
    for _ in range(30):
        mid = math.sqrt(lo * hi)
        V2, F2 = trimesh.remesh.subdivide_to_size(V, F, max_edge=mid,
                                                  max_iter=20)
        if best is None or abs(len(V2) - n_target) < abs(len(best[0])
                                                          - n_target):
            best = (V2, F2)
        if abs(len(V2) - n_target) < 0.03 * n_target:
            break
        if len(V2) > n_target:
            lo = mid
        else:
            hi = mid
    return np.asarray(best[0], float), np.asarray(best[1], np.int64)


def generated_mesh(n_vertices, data_root=None):
    """A mesh with about ``n_vertices`` vertices and a short description.

    Refines FAUST_r ``tr_reg_080`` when the data are present (midpoint
    subdivision, then ``subdivide_to_size``), else an icosphere refined
    and projected onto the sphere.
    """
    import trimesh

    root = Path(data_root) if data_root is not None else default_data_root()
    path = root / FAUST_SHAPE
    if path.is_file():
        V, F = _load(path)
        name = "tr_reg_080"
        while len(V) * 4 <= 1.15 * n_vertices:
            V, F = trimesh.remesh.subdivide(V, F)
            name += "+midpoint"
        if len(V) < 0.9 * n_vertices:
            V, F = _subdivide_to(V, F, n_vertices)
            name += "+to_size"
        return np.asarray(V, float), np.asarray(F, np.int64), name
    sub = max(0, int(math.floor(math.log(max(n_vertices, 12) / 10, 4))))
    m = trimesh.creation.icosphere(subdivisions=sub)
    V, F = _subdivide_to(np.asarray(m.vertices), np.asarray(m.faces),
                         n_vertices)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    return V, F, f"sphere(ico{sub}+to_size)"


def _orth_err(phi, a):
    """max |Phi^T A Phi - I|."""
    return float(np.abs(phi.T @ (a[:, None] * phi)
                        - np.eye(phi.shape[1])).max())


def _relerr(lam, ref):
    """Max relative eigenvalue error (lambda_0 ~ 0 measured against
    lambda_1)."""
    scale = abs(ref[1]) if len(ref) > 1 else 1.0
    return float(np.max(np.abs(lam - ref) / np.maximum(np.abs(ref), scale)))


def _eigsh_job(W, a, k, tol):
    t0 = time.perf_counter()
    lam, phi, info = laplacian_eigenpairs(W, a, k, method="eigsh", tol=tol,
                                          log=True)
    dt = time.perf_counter() - t0
    return dt, lam, _orth_err(phi, a), info["max_rel_residual"]


def _child(conn, W, a, k, tol):  # pragma: no cover - runs in a subprocess
    try:
        conn.send(_eigsh_job(W, a, k, tol))
    except Exception as exc:  # noqa: BLE001 - report anything to the parent
        conn.send(exc)
    conn.close()


def _eigsh_with_timeout(W, a, k, tol, timeout):
    """Run the eigsh stage in a forked child, killed after ``timeout`` s."""
    if timeout is None or "fork" not in mp.get_all_start_methods():
        return _eigsh_job(W, a, k, tol)
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(child, W, a, k, tol), daemon=True)
    p.start()
    child.close()
    got = parent.poll(timeout)
    out = parent.recv() if got else None
    if p.is_alive():
        p.kill()
    p.join()
    if isinstance(out, Exception):
        raise out
    return out


def run(paths_or_sizes, k=510, *, data_root=None, repeats=2,
        baseline_timeout=120.0, timeout_above=30000, extra=False,
        solver_kwargs=None):
    """Benchmark the eigensolvers on meshes; returns one dict per stage.

    Parameters
    ----------
    paths_or_sizes : iterable of (str | Path | int | tuple)
        Mesh files (read with ``trimesh.load(process=False)``), vertex
        counts for :func:`generated_mesh`, or ``(name, vertices, faces)``.
    k : int
        Number of eigenpairs, default 510 (Deep Shells).
    data_root : path, optional
        Root of the research data (for generated meshes).
    repeats : int
        Timed repetitions of the fast solver (the minimum is reported).
    baseline_timeout : float or None
        For meshes with more than ``timeout_above`` vertices the eigsh stages
        run in a forked child and are abandoned after this many seconds.
    extra : bool
        Also time eigsh with one BLAS thread and (n <= 6000) dense eigh.
    solver_kwargs : dict, optional
        Extra keyword arguments for the sliced solver.

    Returns
    -------
    rows : list of dict
        Keys ``mesh, stage, vertices, k, seconds, ratio, max_rel_err,
        orth_err, residual, note``.
    """
    from threadpoolctl import threadpool_limits

    rows = []
    for item in paths_or_sizes:
        if isinstance(item, tuple):
            name, V, F = item
        elif isinstance(item, (int, np.integer)):
            V, F, name = generated_mesh(int(item), data_root)
        else:
            V, F = _load(item)
            name = Path(item).stem
        V = normalise_area(V, F)
        W, a = cotangent_stiffness(V, F), lumped_mass(V, F)
        n = len(V)
        kk = min(k, n - 1)
        timeout = baseline_timeout if n > timeout_above else None
        logger.info("mesh %s: %d vertices, k=%d", name, n, kk)
        base = dict(mesh=name, vertices=n, k=kk)

        def stage(label, seconds, lam=None, phi=None, orth=None, res=None,
                  note=""):
            row = dict(base, stage=label, seconds=seconds, ratio=None,
                       max_rel_err=None, orth_err=orth, residual=res,
                       note=note, _lam=lam)
            if phi is not None:
                row["orth_err"] = _orth_err(phi, a)
            rows.append(row)
            return row

        mesh_rows = []
        try:
            out = _eigsh_with_timeout(W, a, kk, 1e-10, timeout)
        except Exception as exc:  # noqa: BLE001
            out, note = None, f"failed: {exc}"
        else:
            note = "" if out else f"skipped: > {baseline_timeout:.0f} s"
        if out:
            dt, lam, orth, res = out
            mesh_rows.append(stage("eigsh (plain scipy, tol=1e-10)", dt, lam,
                                   orth=orth, res=res))
        else:
            mesh_rows.append(stage("eigsh (plain scipy, tol=1e-10)", None,
                                   note=note))
        baseline_s = out[0] if out else None
        if out is None and timeout is not None:
            ref_out = None  # the tighter run would time out as well
            note = "skipped: baseline timed out"
        else:
            try:
                ref_out = _eigsh_with_timeout(W, a, kk, 1e-12, timeout)
            except Exception as exc:  # noqa: BLE001
                ref_out, note = None, f"failed: {exc}"
            else:
                note = ("" if ref_out else
                        f"skipped: > {baseline_timeout:.0f} s")
        ref = ref_out[1] if ref_out else None
        mesh_rows.append(stage("eigsh reference (tol=1e-12)",
                               ref_out[0] if ref_out else None,
                               ref, orth=ref_out[2] if ref_out else None,
                               res=ref_out[3] if ref_out else None,
                               note=note))
        if extra:
            with threadpool_limits(limits=1):
                t0 = time.perf_counter()
                lam, phi, inf = laplacian_eigenpairs(W, a, kk, method="eigsh",
                                                     log=True)
                mesh_rows.append(stage("eigsh, 1 BLAS thread",
                                       time.perf_counter() - t0, lam, phi,
                                       res=inf["max_rel_residual"]))
            if n <= 6000:
                t0 = time.perf_counter()
                lam, phi, inf = laplacian_eigenpairs(W, a, kk, method="dense",
                                                     log=True)
                mesh_rows.append(stage("dense eigh (subset_by_index)",
                                       time.perf_counter() - t0, lam, phi,
                                       res=inf["max_rel_residual"]))
        best = None
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            lam, phi, info = laplacian_eigenpairs(W, a, kk, log=True,
                                                  **(solver_kwargs or {}))
            dt = time.perf_counter() - t0
            if best is None or dt < best[0]:
                best = (dt, lam, phi, info)
        dt, lam, phi, info = best
        nwin = len(info.get("windows", []))
        label = ("sliced" if info["method"] == "sliced"
                 else f"sliced -> {info['method']}")
        mesh_rows.append(stage(
            label, dt, lam, phi,
            res=info["max_rel_residual"],
            note=f"{nwin} windows, min of {max(1, repeats)}"))
        for row in mesh_rows:
            if ref is not None and row["_lam"] is not None:
                row["max_rel_err"] = _relerr(row["_lam"], ref)
            if baseline_s and row["seconds"]:
                row["ratio"] = baseline_s / row["seconds"]
    for row in rows:
        row.pop("_lam", None)
    return rows


def format_table(rows):
    head = (f"{'mesh':<24} {'stage':<34} {'verts':>6} {'k':>4} {'seconds':>8} "
            f"{'ratio':>6} {'max_rel_err':>11} {'orth_err':>9} "
            f"{'resid':>8}  note")
    lines = [head, "-" * len(head)]

    def f(x, fmt):
        return format(x, fmt) if x is not None else "-"

    for r in rows:
        lines.append(
            f"{r['mesh'][:24]:<24} {r['stage'][:34]:<34} {r['vertices']:>6} "
            f"{r['k']:>4} {f(r['seconds'], '8.3f'):>8} "
            f"{f(r['ratio'], '6.1f'):>6} {f(r['max_rel_err'], '11.1e'):>11} "
            f"{f(r['orth_err'], '9.1e'):>9} {f(r['residual'], '8.1e'):>8}  "
            f"{r['note']}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m ds_registration.evaluation.bench_spectral",
        description="Benchmark the cotangent-Laplacian eigensolvers.")
    p.add_argument("--data-root", type=Path, default=None,
                   help="research data root (default: $DS_REGISTRATION_DATA "
                        "or <repo>/../shared/data)")
    p.add_argument("-k", type=int, default=510)
    p.add_argument("--sizes", type=int, nargs="*", default=[20000, 50000],
                   help="extra generated mesh sizes (default 20000 50000)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--baseline-timeout", type=float, default=120.0)
    p.add_argument("--extra", action="store_true",
                   help="also eigsh with 1 BLAS thread and dense eigh")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else
                        logging.WARNING, format="%(levelname)s %(message)s")
    root = args.data_root or default_data_root()
    faust = root / FAUST_SHAPE
    items = [faust if faust.is_file() else 5000] + list(args.sizes)
    if not faust.is_file():
        print(f"note: {faust} not found, using generated spheres")
    rows = run(items, k=args.k, data_root=root, repeats=args.repeats,
               baseline_timeout=args.baseline_timeout, extra=args.extra)
    print(format_table(rows))
    return rows


if __name__ == "__main__":  # pragma: no cover
    main()
