r"""Evaluation of :func:`ds_registration.matching.registration.registration_deep_shells` on benchmark datasets.

::

    ds-registration evaluate --dataset {faust_r,scape,faust_r_anisotropic,scape_anisotropic}
                             [--pairs N|all] [--weights auto|shipped|animals|none|PATH] [--config YAML] [--adapt-steps K]
                             [--data-root DIR] [--out DIR] [--method deep_shells|xyz_nn]
    python -m ds_registration.evaluation.benchmark [--dataset NAME] [the same options]

Datasets
--------
Each is an :class:`ds_registration.evaluation.datasets.EvaluationDataset` (:func:`~ds_registration.evaluation.datasets.evaluation_dataset`):
``name``, ``shape(i)``, ``source_shape(i)``, ``gt(i)``, ``test_pairs(n)``, ``pair_kind(a, b)`` and, where
the data has it, ``gt_sym(i)``.

``faust_r``
    FAUST_r test shapes 080-099; the 24 pairs of :func:`~ds_registration.evaluation.datasets.faust_r_test_pairs`
    (12 intra-, 12 inter-subject).
``scape``
    SCAPE remeshed by the project (:class:`~ds_registration.evaluation.datasets.ScapeRemeshed`), test shapes
    mesh052-071; the 24 pairs of :func:`~ds_registration.evaluation.datasets.scape_test_pairs` (one actor: no kinds).
``faust_r_anisotropic``, ``scape_anisotropic``
    The same pairs with each *source* re-sampled unevenly (:func:`ds_registration.evaluation.synthetic.refine_region`,
    one round: the faces on the +x half split 1→4, e.g. 5000 → ~12,600 vertices, same surface). Original
    vertices keep their indices, so the ground truth still applies; targets stay plain.

``--pairs N`` takes the first ``N`` of the fixed list (continued by the remaining ordered pairs in
lexicographic order past 24); ``--pairs all`` all 380 ordered pairs of the 20 test shapes.

Protocol
--------
For each ordered pair :math:`(A, B)`: ``T = registration_deep_shells(source_shape(A), shape(B), config,
weights).source_to_target``, predicted :math:`p_k = T[\mathrm{gt}_A[k]]` and the Princeton error
:math:`e_k = d_B(p_k, \mathrm{gt}_B[k]) / \sqrt{\mathrm{area}(B)}` (:func:`ds_registration.evaluation.metrics.geodesic_error`,
heat-method geodesics cached on disk by :class:`~ds_registration.evaluation.metrics.GeodesicCache`). Reported per
pair: the mean and median error × 100, the registration's seconds (total and per stage, from
``result.timings``) and its peak memory; for scale, the error of nearest neighbours in xyz after centring
both shapes (about 22 on FAUST_r); on FAUST_r also the error against the left-right mirrored ground truth
(``.sym.vts``): when that is low and the plain error high, the map is a symmetry flip, not a wrong match.

Conformal distortion: :func:`ds_registration.evaluation.metrics.mips_distortion` of each source triangle under
the piecewise-linear map that sends source vertex :math:`i` to target vertex :math:`T[i]` (``mapped_vertices
= V_B[T]``): 1 for a similarity, larger the more the triangle's shape is distorted, ``inf`` where the
image triangle is degenerate (two or three corners on one target vertex, or collinear). Vertex-to-vertex
maps collapse many triangles, most of all from a denser source (anisotropic datasets), so each pair
records ``fraction_finite``, the median over the finite values (``median_finite``) and the fractions of
*all* triangles with MIPS ≤ :data:`MIPS_THRESHOLDS`; the same for the NN-xyz map.

``--config`` and ``--weights`` are passed to every registration; ``--adapt-steps K`` sets
``adaptation.steps = K`` in the config (test-time adaptation). The effective config is recorded and
hashed.

Before the pairs run, every shape is preprocessed once in its role (:func:`ds_registration.geometry.preprocess.preprocess`,
on-disk cache) and the geodesic matrix of every target is computed, so per-pair seconds measure the
registration with cached preprocessing (the ``preprocess`` stage is then only the cache read).

Peak memory
-----------
Each pair runs in a fresh Python process (``python -m ds_registration.evaluation.benchmark --worker``), so
memory left over by earlier pairs or by this driver (which holds geodesic matrices) does not count.
``peak_mb`` is that worker's ``VmHWM`` (``/proc/self/status``: the high-water mark of its resident set
since its ``exec``), read right after the registration returns; ``baseline_mb`` is the same value just
before the call (interpreter, numpy/scipy/torch and the two meshes, ~0.3-0.4 GB), so
``peak_mb - baseline_mb`` is what the registration itself added. The ``ru_maxrss`` that
:func:`os.wait4` (or ``RUSAGE_CHILDREN``) reports for the child is also recorded
(``rusage_maxrss_mb``) but is **not** used: on Linux the kernel folds the parent's high-water mark into
the child's at ``exec`` (Python's subprocess forks or vforks first), so it reads at least the driver's
own peak (measured: a ``python -c pass`` child of an 800 MB parent reports 790 MB, VmHWM 13 MB).
Where ``/proc`` is missing, ``peak_mb`` falls back to the worker's ``getrusage(RUSAGE_SELF)``.

Outputs (``--out``, default ``results/eval/<dataset>[-<weights file stem>]``)
---------------------------------------------------------------------------
``results.json``
    Per pair (``pairs``, keyed ``"AAA-BBB"``), ``summary``, effective config, machine and command line.
``pairs/<key>.json``
    The same per-pair record, one file per pair.
``results.md``
    A markdown table and the summary line.
``cumulative.png``, ``mips.png``
    Cumulative curves of the geodesic error and of the MIPS distortion (method and NN xyz).
``errors/<key>.npy``, ``errors/<key>.nn_xyz.npy``
    Per-point errors (float32, one per ground-truth point).
``mips/<key>.npy``, ``mips/<key>.nn_xyz.npy``
    Per-source-triangle MIPS values (float32, ``inf`` for degenerate images).
``logs/<key>.log``
    Each worker's output.

The summary reports the mean error × 100 over all points of all pairs (and its intra/inter split where
the dataset has pair kinds), the median, the NN-xyz baseline, median seconds per pair, peak memory and the
MIPS median (over the finite values of all triangles of all pairs) with the finite fraction. It covers the
pairs of the current list.

The run is resumable: pairs already in ``results.json`` under the same hash (dataset, config, weights
file content, method and :func:`code_fingerprint` of the package sources) are skipped; a ``results.json``
of another hash is renamed ``results-<hash>.json`` and a new run starts (``--fresh`` forces that;
``--allow-code-change`` leaves the code out of the hash, and each pair still records its fingerprint).

**Research data.** FAUST (non-commercial research licence) and SCAPE are research-only, and so is
everything derived from them here (remeshed or refined shapes, maps, errors, figures): keep the outputs
out of the repository and do not redistribute them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from ds_registration.evaluation import metrics as ev
from ds_registration.evaluation.datasets import EVALUATION_DATASETS, EvaluationDataset, evaluation_dataset

logger = logging.getLogger(__name__)

__all__ = [
    "nearest_neighbour_xyz", "machine_info", "code_fingerprint", "config_hash", "mips_summary", "plot_mips",
    "default_out", "BenchSettings", "add_arguments", "settings_from_args", "run_benchmark", "main",
]

BENCH_FORMAT = 2  # 2: several datasets, MIPS distortion, per-pair JSON files
METHODS = ("deep_shells", "xyz_nn")
MIPS_THRESHOLDS = (1.1, 1.5, 2.0, 4.0)


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------
def nearest_neighbour_xyz(source_vertices: np.ndarray, target_vertices: np.ndarray) -> np.ndarray:
    """Baseline map: each source vertex to the nearest target vertex after centring both (vertex means)."""
    from scipy.spatial import cKDTree

    src = np.asarray(source_vertices, dtype=np.float64)
    tgt = np.asarray(target_vertices, dtype=np.float64)
    _, idx = cKDTree(tgt - tgt.mean(axis=0)).query(src - src.mean(axis=0))
    return np.asarray(idx, dtype=np.int64)


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info() -> dict:
    """CPU model (``/proc/cpuinfo``), cores, memory, OS and library versions."""
    cpu = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gb = round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError):
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info = {
        "cpu_model": cpu,
        "cpu_count": os.cpu_count(),
        "usable_cores": usable,
        "memory_gb": mem_gb,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "torch": _version("torch"),
        "potpourri3d": _version("potpourri3d"),
        "ds_registration": _version("ds_registration"),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    try:
        repo = Path(__file__).resolve().parents[2]
        info["git_commit"] = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def code_fingerprint() -> str:
    """SHA-256 (16 hex digits) of the package's ``*.py`` and ``*.yaml`` files, ``bench_*.py`` excepted.

    Any edit to the code that makes or scores the maps changes it, so resumed runs never mix versions.
    """
    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    files = sorted(p for p in pkg.rglob("*") if p.suffix in (".py", ".yaml") and p.is_file()
                   and not p.name.startswith("bench_") and "__pycache__" not in p.parts)
    for path in files:
        h.update(path.relative_to(pkg).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def config_hash(config_dict: dict, weights: "str | None", method: str, code: "str | None" = None,
                dataset: str = "faust_r") -> str:
    """SHA-256 (16 hex digits) of what changes the results: dataset, config, weights bytes, method, code, format."""
    from ds_registration.matching.weights import weights_fingerprint

    payload = {
        "bench_format": BENCH_FORMAT,
        "dataset": dataset,
        "code": code,
        "method": method,
        "config": config_dict if method == "deep_shells" else None,
        "weights_sha256": weights_fingerprint(weights) if (weights and method == "deep_shells") else None,
        "geodesics": {"t_coef": 1.0, "robust": True, "symmetrize": True},
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ev._atomic_write(path, text.encode("utf-8"))


def _pair_key(a: int, b: int) -> str:
    return f"{a:03d}-{b:03d}"


def default_out(dataset: str, weights: "str | None" = None) -> str:
    """``results/eval/<dataset>``, with ``-<weights file stem>`` appended when weights are given."""
    return f"results/eval/{dataset}" + (f"-{Path(weights).stem}" if weights else "")


def _finite_or_none(x: float) -> "float | None":
    return float(x) if np.isfinite(x) else None


def mips_summary(values: np.ndarray, thresholds=MIPS_THRESHOLDS) -> dict:
    """Per-pair summary of per-triangle MIPS values (:func:`ds_registration.evaluation.metrics.mips_distortion`).

    ``median_finite``: median over the finite values (``None`` when there are none); ``fraction_finite``
    and ``fraction_le`` (one entry per threshold): fractions of *all* triangles, so degenerate (``inf``)
    and NaN triangles count as above every threshold.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    finite = v[np.isfinite(v)]
    return {
        "triangles": int(v.size),
        "median_finite": float(np.median(finite)) if finite.size else None,
        "fraction_finite": float(finite.size / v.size) if v.size else 0.0,
        "fraction_le": {f"{t:g}": float(np.mean(v <= t)) if v.size else 0.0 for t in thresholds},
    }


def plot_mips(curves: "dict[str, list[np.ndarray]]", path: "str | os.PathLike", title: "str | None" = None) -> Path:
    """Cumulative MIPS curves (fraction of triangles with MIPS ≤ x, x from 1 to 5) of several maps to a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    x = np.linspace(1.0, 5.0, 161)
    fig = Figure(figsize=(5.5, 4.2), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    for label, values in curves.items():
        pooled = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in values])
        finite = pooled[np.isfinite(pooled)]
        median = f"{np.median(finite):.2f}" if finite.size else "–"
        ax.plot(x, ev.cumulative_curve(pooled, x), label=f"{label} (median {median}, {finite.size / pooled.size:.0%} finite)")
    ax.set(xlim=(x[0], x[-1]), ylim=(0.0, 1.0), xlabel="MIPS conformal distortion (1 = conformal)",
           ylabel="fraction of source triangles")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return Path(path)


# ----------------------------------------------------------------------------------------------
# the worker: one registration in a fresh process
# ----------------------------------------------------------------------------------------------
def _peak_rss_mb() -> float:
    """This process's peak resident set size in MB: VmHWM on Linux, else getrusage (may include the parent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    import resource

    scale = 1.0 if sys.platform == "darwin" else 1024.0  # bytes on macOS, kB elsewhere
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale / 1024.0


def _worker(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text(encoding="utf-8"))
    code = code_fingerprint()  # of the code this process actually imports
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    ds = evaluation_dataset(spec["dataset"], spec["data_root"])
    a, b = int(spec["source"]), int(spec["target"])
    mesh_a, mesh_b = ds.source_shape(a), ds.shape(b)
    if spec["method"] == "deep_shells":
        from ds_registration.config import load_config
        from ds_registration.matching.registration import registration_deep_shells

        cfg = load_config(spec["config"])  # the effective config, as a mapping
        baseline_mb = _peak_rss_mb()
        t = time.perf_counter()
        result = registration_deep_shells(mesh_a, mesh_b, config=cfg, weights=spec["weights"])
        seconds = time.perf_counter() - t
        peak_mb = _peak_rss_mb()
        s2t = np.asarray(result.source_to_target, dtype=np.int64)
        timings = {k: float(v) for k, v in dict(result.timings).items()}
        # The verdict's own figures (scalars only) beside it, so that a limit can be studied against the errors.
        figures = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in result.quality.figures.items()
                   if isinstance(v, (bool, int, float, str, np.floating)) or v is None}
        verdict = {"ok": bool(result.quality.ok), "reasons": list(result.quality.reasons),
                   "weights": result.quality.figures.get("weights"),  # the set "auto" chose (absent otherwise)
                   "figures": figures}
    else:  # xyz_nn: the stand-in map, to exercise this code path cheaply
        baseline_mb = _peak_rss_mb()
        t = time.perf_counter()
        s2t = nearest_neighbour_xyz(mesh_a[0], mesh_b[0])
        seconds = time.perf_counter() - t
        peak_mb = _peak_rss_mb()
        timings = {"match": seconds}
        verdict = {"ok": True, "reasons": []}
    if s2t.shape != (mesh_a[0].shape[0],):
        raise ValueError(f"source_to_target has shape {s2t.shape}, expected ({mesh_a[0].shape[0]},)")
    np.savez(spec["output"], source_to_target=s2t, seconds=seconds, baseline_mb=baseline_mb, peak_mb=peak_mb,
             timings=json.dumps(timings), code_fingerprint=code, verdict=json.dumps(verdict))
    return 0


def _wait_with_rusage(proc: subprocess.Popen, timeout: float) -> tuple[int, Any, bool]:
    """Reap ``proc`` with os.wait4 (to get its rusage); kill it after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    timed_out = False
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid == proc.pid:
            break
        if time.monotonic() > deadline and not timed_out:
            proc.kill()
            timed_out = True
        time.sleep(0.05)
    code = os.waitstatus_to_exitcode(status)
    proc.returncode = code  # reaped here: tell Popen
    return code, usage, timed_out


def _run_pair_in_subprocess(spec: dict, work: Path, log_path: Path, timeout: float) -> dict:
    tag = _pair_key(spec["source"], spec["target"])
    spec = dict(spec, output=str(work / f"{tag}.npz"))
    spec_path = work / f"{tag}.json"
    spec_path.write_text(json.dumps(spec), encoding="utf-8")
    cmd = [sys.executable, "-m", "ds_registration.evaluation.benchmark", "--worker", str(spec_path)]
    env = dict(os.environ)
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as log:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        code, usage, timed_out = _wait_with_rusage(proc, timeout)
        wall = time.perf_counter() - t
    out = {"returncode": code, "timed_out": timed_out, "process_seconds": wall,
           "rusage_maxrss_mb": usage.ru_maxrss / 1024.0}  # kB on Linux; includes the parent's peak (see above)
    npz = Path(spec["output"])
    if code == 0 and npz.is_file():
        with np.load(npz) as z:
            out["source_to_target"] = z["source_to_target"].astype(np.int64)
            out["seconds"] = float(z["seconds"])
            out["baseline_mb"] = float(z["baseline_mb"])
            out["peak_mb"] = float(z["peak_mb"])
            out["timings"] = json.loads(str(z["timings"]))
            out["code_fingerprint"] = str(z["code_fingerprint"]) if "code_fingerprint" in z.files else None
            out["verdict"] = json.loads(str(z["verdict"])) if "verdict" in z.files else None
    for p in (npz, spec_path):
        p.unlink(missing_ok=True)
    return out


def run_pair_task(spec: dict, work: str, log_path: str, timeout: float) -> dict:
    """One pair in its own process (what an executor runs per pair: ``evaluate --workers``); the run's record."""
    return _run_pair_in_subprocess(spec, Path(work), Path(log_path), timeout)


def _serial_map(fn, tasks):
    for index, task in enumerate(tasks):
        yield index, fn(*task)


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class BenchSettings:
    dataset: str = "faust_r"
    data_root: "str | None" = None
    pairs: "int | str | None" = None  # None = the 24 fixed pairs, "all" = 380
    config: "str | None" = None
    weights: "str | None" = "auto"  # as the registration's default; None = untrained features
    adapt_steps: "int | None" = None  # sets adaptation.steps in the config
    out: "str | None" = None  # None = default_out(dataset, weights)
    method: str = "deep_shells"
    timeout: float = 3600.0
    fresh: bool = False
    allow_code_change: bool = False
    command: str = ""


def _load_results(path: Path, chash: str, fresh: bool) -> dict | None:
    if not path.is_file():
        return None
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        logger.warning("%s unreadable (%s); starting afresh", path, exc)
        old = None
    if old is not None and old.get("config_hash") == chash and not fresh:
        return old
    backup = path.with_name(f"results-{(old or {}).get('config_hash', 'unknown')}.json")
    os.replace(path, backup)
    logger.warning("%s was for another configuration (or --fresh): moved to %s", path, backup.name)
    return None


def _pooled_mips_median(values: list[np.ndarray]) -> "float | None":
    pooled = np.concatenate(values) if values else np.empty(0)
    finite = pooled[np.isfinite(pooled)]
    return float(np.median(finite)) if finite.size else None


def _summary(records: list[dict], errors: list[np.ndarray], nn_errors: list[np.ndarray],
             mips: list[np.ndarray], nn_mips: list[np.ndarray]) -> dict:
    if not records:
        return {"pairs_done": 0}
    pooled = np.concatenate(errors)
    pooled_nn = np.concatenate(nn_errors)
    by_kind = {}
    for kind in sorted({r["kind"] for r in records if r.get("kind")}, key=lambda k: (k != "intra", k)):
        by_kind[kind] = float(100 * np.concatenate([e for r, e in zip(records, errors) if r.get("kind") == kind]).mean())
    stages = sorted({k for r in records for k in r["timings"]})
    triangles = np.concatenate(mips)
    return {
        "pairs_done": len(records),
        "points": int(pooled.size),
        "mean_error_x100": float(100 * pooled.mean()),
        "median_error_x100": float(100 * np.median(pooled)),
        "median_pair_error_x100": float(np.median([r["mean_error_x100"] for r in records])),
        "pairs_above_10": int(sum(r["mean_error_x100"] > 10 for r in records)),
        "pairs_above_10_unflagged": int(sum(r["mean_error_x100"] > 10 and (r.get("verdict") or {}).get("ok", True) for r in records)),
        "pairs_flagged": int(sum(not (r.get("verdict") or {}).get("ok", True) for r in records)),
        "mean_error_x100_by_kind": by_kind,
        "nn_xyz_mean_error_x100": float(100 * pooled_nn.mean()),
        "fraction_below_0.05": float(np.mean(pooled <= 0.05)),
        "mips_median": _pooled_mips_median(mips),
        "mips_fraction_finite": float(np.isfinite(triangles).mean()),
        "nn_xyz_mips_median": _pooled_mips_median(nn_mips),
        "median_seconds": float(statistics.median(r["seconds"] for r in records)),
        "total_seconds": float(sum(r["seconds"] for r in records)),
        "median_stage_seconds": {s: float(statistics.median(r["timings"].get(s, 0.0) for r in records)) for s in stages},
        "max_peak_mb": float(max(r["peak_mb"] for r in records)),
        "median_peak_mb": float(statistics.median(r["peak_mb"] for r in records)),
    }


def _fmt(x: "float | None", spec: str = ".2f") -> str:
    return "–" if x is None else format(x, spec)


def _markdown(results: dict, records: list[dict]) -> str:
    stages: list[str] = []
    for r in records:
        stages += [s for s in r["timings"] if s not in stages]
    s = results["summary"]
    m = results["machine"]
    lines = [
        f"# Registration benchmark: {results['dataset']}, method `{results['method']}`",
        "",
        f"config hash `{results['config_hash']}`, config `{results['config_path']}`, weights `{results['weights']}`, "
        f"adaptation steps {results['config'].get('adaptation', {}).get('steps', '–')}  ",
        f"machine: {m.get('cpu_model')}, {m.get('usable_cores')} usable cores, torch {m.get('torch')}, numpy {m.get('numpy')}  ",
        f"command: `{results['command']}`",
        "",
        "Error: Princeton geodesic error / sqrt(area) × 100 (mean over the ground-truth points). "
        "'vs mirrored GT': the same error against the left-right mirrored GT (`.sym.vts`): low = a symmetry flip. "
        "MIPS: conformal distortion of the source triangles under the vertex map, median of the finite values "
        "(finite %: image not degenerate). "
        "Seconds: the registration call with cached preprocessing. Peak: VmHWM (peak RSS) of the fresh worker process "
        "(interpreter and libraries included; `baseline_mb` in results.json is the part before the call).",
        "",
        "| pair | kind | error ×100 | vs mirrored GT | NN-xyz ×100 | MIPS | finite % | seconds | "
        + " | ".join(stages) + " | peak MB |",
        "|---|---|---:|---:|---:|---:|---:|---:|" + "---:|" * len(stages) + "---:|",
    ]
    for r in records:
        cells = [f"{r['source']:03d}→{r['target']:03d}", r.get("kind") or "–", f"{r['mean_error_x100']:.2f}",
                 _fmt(r.get("sym_gt_mean_error_x100")), f"{r['nn_xyz_mean_error_x100']:.2f}",
                 _fmt(r["mips"]["median_finite"]), f"{100 * r['mips']['fraction_finite']:.0f}", f"{r['seconds']:.1f}"]
        cells += [f"{r['timings'][st]:.2f}" if st in r["timings"] else "–" for st in stages]
        cells += [f"{r['peak_mb']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if records:
        kinds = ", ".join(f"{k} {v:.2f}" for k, v in s["mean_error_x100_by_kind"].items())
        lines += [
            "",
            f"**{s['pairs_done']} pairs**: mean error ×100 **{s['mean_error_x100']:.2f}**"
            + (f" ({kinds})" if kinds else "") + f", median {s['median_error_x100']:.2f}; median pair "
            f"{s['median_pair_error_x100']:.2f}; pairs above 10: {s['pairs_above_10']} ({s['pairs_above_10_unflagged']} not flagged), "
            f"flagged {s['pairs_flagged']}; "
            f"NN-xyz baseline {s['nn_xyz_mean_error_x100']:.2f}; MIPS median {_fmt(s['mips_median'])} "
            f"({100 * s['mips_fraction_finite']:.0f} % finite; NN-xyz {_fmt(s['nn_xyz_mips_median'])}); "
            f"median seconds {s['median_seconds']:.1f}; max peak {s['max_peak_mb']:.0f} MB.",
        ]
    if results.get("failed"):
        lines += ["", "Failed pairs: " + ", ".join(sorted(results["failed"]))]
    return "\n".join(lines) + "\n"


def _score_pair(ds: EvaluationDataset, a: int, b: int, run: dict, geodesics: "ev.GeodesicCache", out: Path) -> dict:
    """Errors and MIPS of one registered pair: writes ``errors/``, ``mips/`` and returns the pair's record."""
    key = _pair_key(a, b)
    (va, fa), (vb, fb) = ds.source_shape(a), ds.shape(b)
    gta, gtb = ds.gt(a), ds.target_gt(b)
    s2t, nn = run["source_to_target"], nearest_neighbour_xyz(va, vb)
    errors = ev.geodesic_error(vb, fb, s2t[gta], gtb, geodesics=geodesics)
    nn_errors = ev.geodesic_error(vb, fb, nn[gta], gtb, geodesics=geodesics)
    sym = None
    if ds.has_gt_sym:
        try:  # error against the mirrored ground truth: low when the map is a left-right flip
            sym = float(100 * ev.geodesic_error(vb, fb, s2t[gta], ds.target_gt_sym(b), geodesics=geodesics).mean())
        except (OSError, ValueError):
            pass
    mips = ev.mips_distortion(va, fa, vb[s2t])
    nn_mips = ev.mips_distortion(va, fa, vb[nn])
    for folder, values in (("errors", (errors, nn_errors)), ("mips", (mips, nn_mips))):
        (out / folder).mkdir(exist_ok=True)
        np.save(out / folder / f"{key}.npy", values[0].astype(np.float32))
        np.save(out / folder / f"{key}.nn_xyz.npy", values[1].astype(np.float32))
    return {
        "source": a, "target": b, "dataset": ds.name, "kind": ds.pair_kind(a, b),
        **({"names": [ds.shape_name(a), ds.shape_name(b)]} if hasattr(ds, "shape_name") else {}),
        "source_vertices": int(len(va)), "target_vertices": int(len(vb)),
        "mean_error_x100": float(100 * errors.mean()),
        "median_error_x100": float(100 * np.median(errors)),
        "nn_xyz_mean_error_x100": float(100 * nn_errors.mean()),
        "sym_gt_mean_error_x100": sym,
        "mips": mips_summary(mips),
        "nn_xyz_mips": mips_summary(nn_mips),
        "seconds": run["seconds"], "timings": run["timings"], "process_seconds": run["process_seconds"],
        "peak_mb": run["peak_mb"], "baseline_mb": run["baseline_mb"], "rusage_maxrss_mb": run["rusage_maxrss_mb"],
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "code_fingerprint": run["code_fingerprint"],
        "verdict": run.get("verdict"),
    }


def _effective_config(settings: BenchSettings):
    from ds_registration.config import load_config

    cfg = load_config(settings.config)
    if settings.adapt_steps is not None:
        cfg = cfg.replace(adaptation={"steps": int(settings.adapt_steps)})
    return cfg


def _weights_path(weights: "str | None") -> "str | None":
    from ds_registration.matching.weights import weights_option

    path = weights_option(weights)
    return None if path is None else str(path)


def run_benchmark(settings: BenchSettings, map_unordered=None) -> dict:
    """Run (or resume) the evaluation; returns the results dict also written to ``results.json``.

    ``map_unordered(fn, tasks)`` — yielding ``(index, fn(*tasks[index]))`` as each finishes — runs the pairs
    (default: one after the other here); ``ds-registration evaluate --workers`` passes the batch's Dask executor.
    """
    from tqdm.auto import tqdm

    from ds_registration.config import config_to_dict

    if settings.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {settings.method!r}")
    ds = evaluation_dataset(settings.dataset, settings.data_root)
    pairs = ds.test_pairs(settings.pairs)
    data_folder = ds.root  # opens the collection: a missing data folder fails here
    cfg = _effective_config(settings)
    cfg_dict = config_to_dict(cfg)
    weights = _weights_path(settings.weights)
    code = code_fingerprint()
    chash = config_hash(cfg_dict, weights, settings.method, None if settings.allow_code_change else code, ds.name)
    out = Path(settings.out or default_out(ds.name, weights))
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"

    results = _load_results(results_path, chash, settings.fresh) or {
        "bench_format": BENCH_FORMAT, "config_hash": chash, "method": settings.method, "dataset": ds.name,
        "config_path": settings.config, "config": cfg_dict, "weights": weights, "pairs": {}, "failed": {}, "runs": [],
    }
    machine = machine_info()
    results["machine"] = machine
    results["code_fingerprint"] = code
    results["command"] = settings.command
    results["runs"].append({"started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                            "command": settings.command, "machine": machine})
    results["pair_list"] = [list(p) for p in pairs]
    todo = [p for p in pairs if _pair_key(*p) not in results["pairs"]]
    stale = sorted(k for k, r in results["pairs"].items() if r.get("code_fingerprint") != code)
    if stale:
        logger.warning("%d pairs were computed with other code (--allow-code-change): %s", len(stale), ", ".join(stale))
    logger.info("%s: %d pairs, %d already done (config %s), %d to run", ds.name, len(pairs), len(pairs) - len(todo),
                chash, len(todo))

    if todo and settings.method == "deep_shells":
        if not cfg.cache.enabled:
            logger.warning("the preprocessing cache is disabled in the config: per-pair seconds include preprocessing")
        else:
            from ds_registration.geometry.preprocess import preprocess

            meshes = [(ds.source_shape, i) for i in sorted({a for a, _ in todo})]
            meshes += [(ds.shape, i) for i in sorted({b for _, b in todo})]
            for get, i in tqdm(meshes, desc="preprocess (warm cache)", unit="shape"):
                preprocess(get(i), cfg)
    geodesics = ev.GeodesicCache()
    for i in tqdm(sorted({b for _, b in todo}), desc="geodesic matrices", unit="shape"):
        geodesics.matrix(*ds.shape(i))

    work = Path(tempfile.mkdtemp(prefix="work-", dir=out))
    spec = {"dataset": ds.name, "data_root": str(data_folder), "config": cfg_dict, "weights": weights,
            "method": settings.method}
    try:
        tasks = [(dict(spec, source=a, target=b), str(work), str(out / "logs" / f"{_pair_key(a, b)}.log"), settings.timeout)
                 for a, b in todo]
        for index, run in tqdm((map_unordered or _serial_map)(run_pair_task, tasks), total=len(todo), desc="pairs", unit="pair"):
            a, b = todo[index]
            key = _pair_key(a, b)
            log_path = Path(tasks[index][2])
            if "source_to_target" not in run:
                tail = log_path.read_text(errors="replace").strip().splitlines()[-5:] if log_path.is_file() else []
                results["failed"][key] = {"returncode": run["returncode"], "timed_out": run["timed_out"], "log_tail": tail}
                logger.error("pair %s failed (rc %s%s); see %s", key, run["returncode"], ", timed out" if run["timed_out"] else "", log_path)
                _atomic_write_text(results_path, json.dumps(results, indent=1))
                continue
            record = dict(_score_pair(ds, a, b, run, geodesics, out), cpu_model=machine.get("cpu_model"))
            results["failed"].pop(key, None)
            results["pairs"][key] = record
            _atomic_write_text(out / "pairs" / f"{key}.json", json.dumps(record, indent=1))
            if run["code_fingerprint"] != code:
                logger.warning("pair %s ran with code %s, not %s: the package changed during this run", key,
                               run["code_fingerprint"], code)
            logger.info("pair %s: error x100 %.2f (NN-xyz %.2f), MIPS median %s, %.1f s, peak %.0f MB", key,
                        record["mean_error_x100"], record["nn_xyz_mean_error_x100"], _fmt(record["mips"]["median_finite"]),
                        run["seconds"], run["peak_mb"])
            _atomic_write_text(results_path, json.dumps(results, indent=1))
    finally:
        for p in work.glob("*"):
            p.unlink(missing_ok=True)
        work.rmdir()

    done = [_pair_key(*p) for p in pairs if _pair_key(*p) in results["pairs"]]
    records = [results["pairs"][k] for k in done]
    arrays = {name: [np.load(out / folder / f"{k}{suffix}.npy").astype(np.float64) for k in done]
              for name, folder, suffix in (("errors", "errors", ""), ("nn", "errors", ".nn_xyz"),
                                           ("mips", "mips", ""), ("nn_mips", "mips", ".nn_xyz"))}
    results["summary"] = _summary(records, arrays["errors"], arrays["nn"], arrays["mips"], arrays["nn_mips"])
    results["out"] = str(out)
    _atomic_write_text(results_path, json.dumps(results, indent=1))
    _atomic_write_text(out / "results.md", _markdown(results, records))
    if records:
        label = "Deep Shells" if settings.method == "deep_shells" else settings.method
        title = f"{ds.name}, {len(records)} pairs"
        ev.plot_curves({label: arrays["errors"], "NN xyz (centred)": arrays["nn"]}, out / "cumulative.png", title=title)
        plot_mips({label: arrays["mips"], "NN xyz (centred)": arrays["nn_mips"]}, out / "mips.png", title=title)
    return results


def _pairs_arg(value: str) -> "int | str":
    if value.strip().lower() == "all":
        return "all"
    if Path(value).expanduser().is_file():  # a pairs file (--dataset folder)
        return str(Path(value).expanduser())
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of pairs or 'all', got {value!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"the number of pairs must be >= 1, got {n}")
    return n


def add_arguments(p: argparse.ArgumentParser, dataset_required: bool = False) -> argparse.ArgumentParser:
    """The evaluation options, shared by ``ds-registration evaluate`` and ``python -m ...bench_registration``."""
    p.add_argument("--dataset", choices=EVALUATION_DATASETS, required=dataset_required,
                   default=None if dataset_required else "faust_r",
                   help="evaluation dataset" + ("" if dataset_required else " (default faust_r)"))
    p.add_argument("--pairs", type=_pairs_arg, default=None, metavar="N|all|FILE",
                   help="first N pairs of the dataset's fixed list (default: its 24), 'all' (380), or for --dataset folder "
                        "a file of 'SOURCE TARGET [KIND]' shape names")
    p.add_argument("--weights", metavar="PATH|auto|shipped|animals|none", default="auto",
                   help="feature weights: 'auto' (default, as the registration's: chosen per pair by the shapes), "
                        "'shipped' (the package's human set), 'animals', 'none' (untrained features) or a file")
    p.add_argument("--config", metavar="YAML", help="YAML configuration (default: the package defaults)")
    p.add_argument("--adapt-steps", type=int, metavar="K", help="set adaptation.steps = K (test-time adaptation)")
    p.add_argument("--data-root", metavar="DIR", help="folder holding FAUST_r/ and SCAPE_original/ "
                                       "(default: $DS_REGISTRATION_DATA or ../shared/data); for --dataset folder: the "
                                       "folder of shapes (.vts ground truth in corres/ inside or beside it)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: results/eval/<dataset>[-<weights stem>])")
    p.add_argument("--method", choices=METHODS, default="deep_shells",
                   help="deep_shells, or xyz_nn: the stand-in baseline map (checks the harness quickly)")
    p.add_argument("--timeout", type=float, default=3600.0, metavar="S", help="seconds allowed per pair (default 3600)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing results.json (it is kept as a backup)")
    p.add_argument("--allow-code-change", action="store_true",
                   help="resume even if the package code changed (each pair records its code fingerprint)")
    return p


def settings_from_args(args: argparse.Namespace, command: str) -> BenchSettings:
    """:class:`BenchSettings` from the options of :func:`add_arguments`."""
    if args.adapt_steps is not None and args.adapt_steps < 0:
        raise ValueError(f"--adapt-steps must be >= 0, got {args.adapt_steps}")
    return BenchSettings(
        dataset=args.dataset, data_root=args.data_root, pairs=args.pairs, config=args.config, weights=args.weights,
        adapt_steps=args.adapt_steps, out=args.out, method=args.method, timeout=args.timeout, fresh=args.fresh,
        allow_code_change=args.allow_code_change, command=command,
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ds_registration.evaluation.benchmark",
                                description="Deep Shells registration benchmark (Princeton protocol, MIPS distortion); "
                                            "the same as `ds-registration evaluate`.")
    add_arguments(p)
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p


def main(argv: "list[str] | None" = None) -> int:
    args = _parser().parse_args(argv)
    if args.worker:
        return _worker(args.worker)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv_used = sys.argv[1:] if argv is None else argv
    settings = settings_from_args(args, shlex.join(["python", "-m", "ds_registration.evaluation.benchmark", *argv_used]))
    results = run_benchmark(settings)
    print((Path(results["out"]) / "results.md").read_text(encoding="utf-8"))
    return 1 if results.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
