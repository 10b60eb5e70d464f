r"""Benchmark of :func:`ds_registration.registration.registration_deep_shells` on FAUST_r test pairs.

::

    python -m ds_registration.bench_registration [--data-root DIR] [--pairs N|all] [--config YAML]
                                                 [--weights PATH] [--out DIR] [--method deep_shells|xyz_nn]

Protocol
--------
For each ordered pair :math:`(A, B)` of :func:`ds_registration.datasets.faust_r_test_pairs` (the first
``N``; ``all`` = the 380 pairs of :func:`~ds_registration.datasets.faust_r_all_test_pairs`):
``T = registration_deep_shells((V_A, F_A), (V_B, F_B), config, weights).source_to_target``, predicted
:math:`p_k = T[\mathrm{gt}_A[k]]` and the Princeton error :math:`e_k = d_B(p_k, \mathrm{gt}_B[k]) /
\sqrt{\mathrm{area}(B)}` (:func:`ds_registration.evaluation.geodesic_error`, heat-method geodesics
cached on disk by :class:`~ds_registration.evaluation.GeodesicCache`). Reported per pair: the mean
error × 100, the registration's seconds (total and per stage, from ``result.timings``) and its peak
memory; and, for scale, the error of nearest neighbours in xyz after centring both shapes
(about 22 on FAUST_r).

Before the pairs run, every shape is preprocessed once (:func:`ds_registration.preprocess.preprocess`,
on-disk cache) and the geodesic matrix of every target is computed, so per-pair seconds measure the
registration with cached preprocessing (the ``preprocess`` stage is then only the cache read).

Peak memory
-----------
Each pair runs in a fresh Python process (``python -m ds_registration.bench_registration --worker``), so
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

Outputs (``--out``, default ``./results/registration``)
-------------------------------------------------------
``results.json`` (per pair, summary, machine and command line), ``results.md`` (a markdown table),
``cumulative.png`` (cumulative error curves), ``errors/*.npy`` (per-point errors, float32) and
``logs/*.log`` (each worker's output). The run is resumable: pairs already in ``results.json`` under
the same hash (config, weights file content, method and :func:`code_fingerprint` of the package
sources) are skipped; a ``results.json`` of another hash is renamed ``results-<hash>.json`` and a new
run starts (``--fresh`` forces that; ``--allow-code-change`` leaves the code out of the hash, and each
pair still records its fingerprint). The summary covers the pairs of the current list. Each pair also
records its error against the left-right mirrored ground truth (``.sym.vts``): when that is low and
the plain error high, the map is a symmetry flip rather than a wrong match.

These outputs derive from FAUST (non-commercial research licence): keep them out of the repository.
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

from . import evaluation as ev
from .datasets import FaustR, faust_r_all_test_pairs, faust_r_pair_kind, faust_r_test_pairs

logger = logging.getLogger(__name__)

__all__ = ["nearest_neighbour_xyz", "machine_info", "code_fingerprint", "config_hash", "run_benchmark", "main"]

BENCH_FORMAT = 1
METHODS = ("deep_shells", "xyz_nn")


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
        repo = Path(__file__).resolve().parents[1]
        info["git_commit"] = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _file_sha256(path: "str | os.PathLike") -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_config(config: "str | None"):
    from .config import load_config

    return load_config(config)


def code_fingerprint() -> str:
    """SHA-256 (16 hex digits) of the package's ``*.py`` and ``*.yaml`` files, ``bench_*.py`` excepted.

    Any edit to the code that makes or scores the maps changes it, so resumed runs never mix versions.
    """
    pkg = Path(__file__).resolve().parent
    h = hashlib.sha256()
    files = sorted(p for p in pkg.rglob("*") if p.suffix in (".py", ".yaml") and p.is_file()
                   and not p.name.startswith("bench_") and "__pycache__" not in p.parts)
    for path in files:
        h.update(path.relative_to(pkg).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def config_hash(config_dict: dict, weights: "str | None", method: str, code: "str | None" = None) -> str:
    """SHA-256 (16 hex digits) of what changes the results: config, weights bytes, method, code, format."""
    payload = {
        "bench_format": BENCH_FORMAT,
        "code": code,
        "method": method,
        "config": config_dict if method == "deep_shells" else None,
        "weights_sha256": _file_sha256(weights) if (weights and method == "deep_shells") else None,
        "geodesics": {"t_coef": 1.0, "robust": True, "symmetrize": True},
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ev._atomic_write(path, text.encode("utf-8"))


def _pair_key(a: int, b: int) -> str:
    return f"{a:03d}-{b:03d}"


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
    ds = FaustR(spec["data_root"])
    a, b = int(spec["source"]), int(spec["target"])
    mesh_a, mesh_b = ds.shape(a), ds.shape(b)
    if spec["method"] == "deep_shells":
        from .registration import registration_deep_shells

        cfg = _load_config(spec["config"])
        baseline_mb = _peak_rss_mb()
        t = time.perf_counter()
        result = registration_deep_shells(mesh_a, mesh_b, config=cfg, weights=spec["weights"])
        seconds = time.perf_counter() - t
        peak_mb = _peak_rss_mb()
        s2t = np.asarray(result.source_to_target, dtype=np.int64)
        timings = {k: float(v) for k, v in dict(result.timings).items()}
    else:  # xyz_nn: the stand-in map, to exercise this code path cheaply
        baseline_mb = _peak_rss_mb()
        t = time.perf_counter()
        s2t = nearest_neighbour_xyz(mesh_a[0], mesh_b[0])
        seconds = time.perf_counter() - t
        peak_mb = _peak_rss_mb()
        timings = {"match": seconds}
    if s2t.shape != (mesh_a[0].shape[0],):
        raise ValueError(f"source_to_target has shape {s2t.shape}, expected ({mesh_a[0].shape[0]},)")
    np.savez(spec["output"], source_to_target=s2t, seconds=seconds, baseline_mb=baseline_mb, peak_mb=peak_mb,
             timings=json.dumps(timings), code_fingerprint=code)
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
    cmd = [sys.executable, "-m", "ds_registration.bench_registration", "--worker", str(spec_path)]
    env = dict(os.environ)
    repo = str(Path(__file__).resolve().parents[1])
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
    for p in (npz, spec_path):
        p.unlink(missing_ok=True)
    return out


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class BenchSettings:
    data_root: "str | None" = None
    pairs: "int | str | None" = None  # None = the 24 fixed pairs, "all" = 380
    config: "str | None" = None
    weights: "str | None" = None
    out: str = "results/registration"
    method: str = "deep_shells"
    timeout: float = 3600.0
    fresh: bool = False
    allow_code_change: bool = False
    command: str = ""


def _select_pairs(pairs) -> list[tuple[int, int]]:
    if pairs is None:
        return faust_r_test_pairs()
    if isinstance(pairs, str):
        if pairs.lower() == "all":
            return faust_r_all_test_pairs()
        pairs = int(pairs)
    if pairs <= 24:
        return faust_r_test_pairs(limit=pairs)
    # beyond the fixed 24: continue with the remaining ordered pairs in lexicographic order
    rest = [p for p in faust_r_all_test_pairs() if p not in set(faust_r_test_pairs())]
    return (faust_r_test_pairs() + rest)[:pairs]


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


def _summary(records: list[dict], errors: list[np.ndarray], nn_errors: list[np.ndarray]) -> dict:
    if not records:
        return {"pairs_done": 0}
    pooled = np.concatenate(errors)
    pooled_nn = np.concatenate(nn_errors)
    by_kind = {}
    for kind in ("intra", "inter"):
        sel = [e for r, e in zip(records, errors) if r["kind"] == kind]
        if sel:
            by_kind[kind] = float(100 * np.concatenate(sel).mean())
    stages = sorted({k for r in records for k in r["timings"]})
    return {
        "pairs_done": len(records),
        "points": int(pooled.size),
        "mean_error_x100": float(100 * pooled.mean()),
        "median_error_x100": float(100 * np.median(pooled)),
        "mean_error_x100_by_kind": by_kind,
        "nn_xyz_mean_error_x100": float(100 * pooled_nn.mean()),
        "fraction_below_0.05": float(np.mean(pooled <= 0.05)),
        "median_seconds": float(statistics.median(r["seconds"] for r in records)),
        "total_seconds": float(sum(r["seconds"] for r in records)),
        "median_stage_seconds": {s: float(statistics.median(r["timings"].get(s, 0.0) for r in records)) for s in stages},
        "max_peak_mb": float(max(r["peak_mb"] for r in records)),
        "median_peak_mb": float(statistics.median(r["peak_mb"] for r in records)),
    }


def _markdown(results: dict, records: list[dict]) -> str:
    stages: list[str] = []
    for r in records:
        stages += [s for s in r["timings"] if s not in stages]
    s = results["summary"]
    m = results["machine"]
    lines = [
        f"# Registration benchmark: FAUST_r, method `{results['method']}`",
        "",
        f"config hash `{results['config_hash']}`, config `{results['config_path']}`, weights `{results['weights']}`  ",
        f"machine: {m.get('cpu_model')}, {m.get('usable_cores')} usable cores, torch {m.get('torch')}, numpy {m.get('numpy')}  ",
        f"command: `{results['command']}`",
        "",
        "Error: Princeton geodesic error / sqrt(area) × 100 (mean over the 5000 GT points). "
        "'vs mirrored GT': the same error against the left-right mirrored GT (`.sym.vts`): low = a symmetry flip. "
        "Seconds: the registration call with cached preprocessing. Peak: VmHWM (peak RSS) of the fresh worker process "
        "(interpreter and libraries included; `baseline_mb` in results.json is the part before the call).",
        "",
        "| pair | kind | error ×100 | vs mirrored GT | NN-xyz ×100 | seconds | " + " | ".join(stages) + " | peak MB |",
        "|---|---|---:|---:|---:|---:|" + "---:|" * len(stages) + "---:|",
    ]
    for r in records:
        sym = r.get("sym_gt_mean_error_x100")
        cells = [f"{r['source']:03d}→{r['target']:03d}", r["kind"], f"{r['mean_error_x100']:.2f}",
                 "–" if sym is None else f"{sym:.2f}", f"{r['nn_xyz_mean_error_x100']:.2f}", f"{r['seconds']:.1f}"]
        cells += [f"{r['timings'][st]:.2f}" if st in r["timings"] else "–" for st in stages]
        cells += [f"{r['peak_mb']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if records:
        kinds = ", ".join(f"{k} {v:.2f}" for k, v in s["mean_error_x100_by_kind"].items())
        lines += [
            "",
            f"**{s['pairs_done']} pairs**: mean error ×100 **{s['mean_error_x100']:.2f}** ({kinds}); "
            f"NN-xyz baseline {s['nn_xyz_mean_error_x100']:.2f}; median seconds {s['median_seconds']:.1f}; "
            f"max peak {s['max_peak_mb']:.0f} MB.",
        ]
    if results.get("failed"):
        lines += ["", "Failed pairs: " + ", ".join(sorted(results["failed"]))]
    return "\n".join(lines) + "\n"


def run_benchmark(settings: BenchSettings) -> dict:
    """Run (or resume) the benchmark; returns the results dict also written to ``results.json``."""
    from tqdm.auto import tqdm

    if settings.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {settings.method!r}")
    ds = FaustR(settings.data_root)
    from .config import config_to_dict

    cfg = _load_config(settings.config)
    cfg_dict = config_to_dict(cfg)
    weights = str(Path(settings.weights).resolve()) if settings.weights else None
    if weights and not Path(weights).is_file():
        raise FileNotFoundError(f"{weights}: weights file not found")
    code = code_fingerprint()
    chash = config_hash(cfg_dict, weights, settings.method, None if settings.allow_code_change else code)
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"
    pairs = _select_pairs(settings.pairs)

    results = _load_results(results_path, chash, settings.fresh) or {
        "bench_format": BENCH_FORMAT, "config_hash": chash, "method": settings.method, "dataset": "FAUST_r",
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
    logger.info("%d pairs, %d already done (config %s), %d to run", len(pairs), len(pairs) - len(todo), chash, len(todo))

    if todo and settings.method == "deep_shells":
        if not cfg.cache.enabled:
            logger.warning("the preprocessing cache is disabled in the config: per-pair seconds include preprocessing")
        else:
            from .preprocess import preprocess

            shapes = sorted({i for p in todo for i in p})
            for i in tqdm(shapes, desc="preprocess (warm cache)", unit="shape"):
                preprocess(ds.shape(i), cfg)
    geodesics = ev.GeodesicCache()
    for i in tqdm(sorted({b for _, b in todo}), desc="geodesic matrices", unit="shape"):
        geodesics.matrix(*ds.shape(i))

    work = Path(tempfile.mkdtemp(prefix="work-", dir=out))
    spec = {"data_root": str(ds.root), "config": str(Path(settings.config).resolve()) if settings.config else None,
            "weights": weights, "method": settings.method}
    try:
        for a, b in tqdm(todo, desc="pairs", unit="pair"):
            key = _pair_key(a, b)
            log_path = out / "logs" / f"{key}.log"
            run = _run_pair_in_subprocess(dict(spec, source=a, target=b), work, log_path, settings.timeout)
            if "source_to_target" not in run:
                tail = log_path.read_text(errors="replace").strip().splitlines()[-5:] if log_path.is_file() else []
                results["failed"][key] = {"returncode": run["returncode"], "timed_out": run["timed_out"], "log_tail": tail}
                logger.error("pair %s failed (rc %s%s); see %s", key, run["returncode"], ", timed out" if run["timed_out"] else "", log_path)
                _atomic_write_text(results_path, json.dumps(results, indent=1))
                continue
            (va, fa), (vb, fb) = ds.shape(a), ds.shape(b)
            gta, gtb = ds.gt(a), ds.gt(b)
            errors = ev.geodesic_error(vb, fb, run["source_to_target"][gta], gtb, geodesics=geodesics)
            nn_errors = ev.geodesic_error(vb, fb, nearest_neighbour_xyz(va, vb)[gta], gtb, geodesics=geodesics)
            try:  # error against the mirrored ground truth: low when the map is a left-right flip
                sym = float(100 * ev.geodesic_error(vb, fb, run["source_to_target"][gta], ds.gt_sym(b), geodesics=geodesics).mean())
            except (OSError, ValueError):
                sym = None
            (out / "errors").mkdir(exist_ok=True)
            np.save(out / "errors" / f"{key}.npy", errors.astype(np.float32))
            np.save(out / "errors" / f"{key}.nn_xyz.npy", nn_errors.astype(np.float32))
            results["failed"].pop(key, None)
            results["pairs"][key] = {
                "source": a, "target": b, "kind": faust_r_pair_kind(a, b),
                "mean_error_x100": float(100 * errors.mean()),
                "median_error_x100": float(100 * np.median(errors)),
                "nn_xyz_mean_error_x100": float(100 * nn_errors.mean()),
                "sym_gt_mean_error_x100": sym,
                "seconds": run["seconds"], "timings": run["timings"], "process_seconds": run["process_seconds"],
                "peak_mb": run["peak_mb"], "baseline_mb": run["baseline_mb"], "rusage_maxrss_mb": run["rusage_maxrss_mb"],
                "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "cpu_model": machine.get("cpu_model"), "code_fingerprint": run["code_fingerprint"],
            }
            if run["code_fingerprint"] != code:
                logger.warning("pair %s ran with code %s, not %s: the package changed during this run", key,
                               run["code_fingerprint"], code)
            logger.info("pair %s: error x100 %.2f (NN-xyz %.2f), %.1f s, peak %.0f MB", key,
                        100 * errors.mean(), 100 * nn_errors.mean(), run["seconds"], run["peak_mb"])
            _atomic_write_text(results_path, json.dumps(results, indent=1))
    finally:
        for p in work.glob("*"):
            p.unlink(missing_ok=True)
        work.rmdir()

    done = [p for p in pairs if _pair_key(*p) in results["pairs"]]
    records = [results["pairs"][_pair_key(*p)] for p in done]
    errs = [np.load(out / "errors" / f"{_pair_key(*p)}.npy").astype(np.float64) for p in done]
    nn = [np.load(out / "errors" / f"{_pair_key(*p)}.nn_xyz.npy").astype(np.float64) for p in done]
    results["summary"] = _summary(records, errs, nn)
    _atomic_write_text(results_path, json.dumps(results, indent=1))
    _atomic_write_text(out / "results.md", _markdown(results, records))
    if records:
        label = "Deep Shells" if settings.method == "deep_shells" else settings.method
        ev.plot_curves({label: errs, "NN xyz (centred)": nn}, out / "cumulative.png",
                       title=f"FAUST_r, {len(records)} pairs")
    return results


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ds_registration.bench_registration",
                                description="Deep Shells registration benchmark on FAUST_r (Princeton protocol).")
    p.add_argument("--data-root", help="folder holding FAUST_r/ (default: $DS_REGISTRATION_DATA or ../shared/data)")
    p.add_argument("--pairs", default=None, help="first N pairs of the fixed list (default: all 24), or 'all' (380)")
    p.add_argument("--config", help="YAML configuration (default: the package defaults)")
    p.add_argument("--weights", help="trained feature weights (default: untrained features)")
    p.add_argument("--out", default="results/registration", help="output folder (default: ./results/registration)")
    p.add_argument("--method", choices=METHODS, default="deep_shells",
                   help="deep_shells, or xyz_nn: the stand-in baseline map (checks the harness quickly)")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds allowed per pair (default 3600)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing results.json (it is kept as a backup)")
    p.add_argument("--allow-code-change", action="store_true",
                   help="resume even if the package code changed (each pair records its code fingerprint)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p


def main(argv: "list[str] | None" = None) -> int:
    args = _parser().parse_args(argv)
    if args.worker:
        return _worker(args.worker)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv_used = sys.argv[1:] if argv is None else argv
    settings = BenchSettings(
        data_root=args.data_root, pairs=args.pairs, config=args.config, weights=args.weights, out=args.out,
        method=args.method, timeout=args.timeout, fresh=args.fresh, allow_code_change=args.allow_code_change,
        command=shlex.join(["python", "-m", "ds_registration.bench_registration", *argv_used]),
    )
    results = run_benchmark(settings)
    print((Path(settings.out) / "results.md").read_text(encoding="utf-8"))
    return 1 if results.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
