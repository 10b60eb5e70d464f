"""``ds-registration`` — the command line: demo, preprocess, register, batch, train, evaluate, pipeline, bench.

Every command exits non-zero with a one-line message naming the problem on bad input; outputs are
written to a temporary folder and moved into place only when complete.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("ds_registration").setLevel(level)


def _stage(message: str) -> None:
    print(f"[ds-registration] {message}", flush=True)


def _cmd_preprocess(args) -> int:
    from ds_registration import preprocess
    from ds_registration.geometry.io import read_mesh

    mesh = read_mesh(args.mesh)
    config = args.config
    t = time.perf_counter()
    p = preprocess(mesh, config, cache=args.cache_dir if args.cache_dir else not args.no_cache)
    print(
        json.dumps(
            {
                "mesh": str(args.mesh),
                "vertices": p.n_vertices,
                "faces": int(p.shape.n_faces),
                "cleanup": p.report.summary(),
                "scale_to_normalised": p.transform.scale,
                "eigenpairs": int(p.evals.size),
                "lambda_1": float(p.evals[1]),
                "lambda_last": float(p.evals[-1]),
                "shot_zero_rows": int((np.linalg.norm(p.shot, axis=1) == 0).sum()),
                "cache_hit": p.cache_hit,
                "seconds": round(time.perf_counter() - t, 3),
                "timings": {k: round(v, 3) for k, v in p.timings.items()},
            },
            indent=2,
        )
    )
    return 0


def _read_scan(path: str):
    """A scan file: a mesh (faces present) is used as a mesh, anything else as a point cloud."""
    from ds_registration.batch.jobs import read_scan  # the same reader as the batch's tasks

    return read_scan(path)


EXIT_NOT_OK = 3  # outputs written, but the quality verdict says the result is not to be trusted


def _cmd_register(args) -> int:
    from ds_registration.geometry.io import read_mesh
    from ds_registration.scan.outputs import OutputFolder, write_scan_registration
    from ds_registration.config import load_config
    from ds_registration.scan.pipeline import register_scan_to_template
    from ds_registration.matching.weights import weights_option

    scan, normals = _read_scan(args.scan)
    template = read_mesh(args.template)
    config = load_config(args.config)
    if args.partial != "auto":
        config = config.replace(scan={"partial": args.partial})
    cameras = None if args.camera is None else np.asarray(args.camera, dtype=np.float64).reshape(-1, 3)
    with OutputFolder(args.output, overwrite=args.overwrite) as out:
        _stage(f"registering template {args.template} onto scan {args.scan}")
        result = register_scan_to_template(scan, template, normals=normals, camera_locations=cameras, config=config,
                                           weights=weights_option(args.weights), progress=_stage)
        for stage, seconds in result.timings.items():
            if "." not in stage:
                _stage(f"  {stage:<16s} {seconds:7.2f} s")
        if args.weights == "auto" and "weights" in result.quality:
            _stage(f"  features: the {result.quality['weights']} weights (auto: chosen by the shapes' spectra)")
        points = scan[0] if isinstance(scan, tuple) else scan
        write_scan_registration(out, result, np.asarray(points), np.asarray(template[0]), config=config,
                                extra={"scan": str(args.scan), "template": str(args.template)})
    flags = "ok" if result.quality["ok"] else "; ".join(result.quality["warnings"])
    _stage(f"fitness {result.quality['fitness']:.3f}, median residual {result.quality['residual_median']:.4g} ({flags}); wrote {args.output}")
    if not result.quality["ok"]:
        print(f"ds-registration: result not trustworthy: {'; '.join(result.quality['warnings'])} (outputs written to {args.output})",
              file=sys.stderr)
        return EXIT_NOT_OK
    return 0


def _cmd_demo(args) -> int:
    from ds_registration.demo import run_demo

    summary = run_demo(args.output, overwrite=True, seed=args.seed, report=_stage)
    _stage(json.dumps(summary["headline"]))
    return 0


def _cmd_train(args) -> int:
    import dataclasses

    if args.config is None and not args.shapes:
        args.config = "configs/train_faust_r.yaml"
    if args.output is None:
        args.output = "runs/faust_r" if not args.shapes else f"runs/{Path(args.shapes).name}"

    from ds_registration import preprocess
    from ds_registration.config import load_config
    from ds_registration.evaluation.datasets import FaustR
    from ds_registration.learning.training import TrainSettings, load_train_settings, plot_loss_curve, train, train_folder

    if args.config:
        settings, data, method = load_train_settings(args.config)
    else:
        settings, data, method = TrainSettings(), {}, {}
    overrides = {k: v for k, v in (("steps", args.steps), ("seed", args.seed)) if v is not None}
    if overrides:
        settings = dataclasses.replace(settings, **overrides)
    cfg = load_config(method)
    folder = args.shapes or data.get("folder")
    if folder:
        _stage(f"training on the shapes in {folder}: {settings.steps} steps x {settings.pairs_per_step} pairs; run folder {args.output}")
        run = train_folder(folder, args.output, settings, cfg, val_pairs=args.val_pairs or data.get("val_pairs"),
                           gt_dir=args.gt or data.get("gt"), device=args.device, licence=args.licence or data.get("licence", ""))
        _stage(f"wrote {run.weights} ({run.steps} steps), {run.model_card}, metrics.jsonl, loss_curve.png")
        return 0
    if data.get("dataset", "faust_r") != "faust_r":
        raise ValueError(f"data.dataset {data.get('dataset')!r} is not supported (faust_r is; or train on a folder with --shapes)")
    ds = FaustR(args.data_root or data.get("root") or None)
    ids = data.get("shapes") or ds.train_ids
    _stage(f"preparing {len(ids)} training shapes (cached)")
    shapes = [preprocess(ds.shape(i), cfg) for i in ids]
    _stage(f"training {settings.steps} steps x {settings.pairs_per_step} pairs; checkpoints in {args.output}")
    train(shapes, args.output, settings, config=cfg, device=args.device)
    plot_loss_curve(Path(args.output) / "metrics.jsonl", Path(args.output) / "loss_curve.png")
    _stage(f"wrote {args.output}/checkpoint.pt, metrics.jsonl, loss_curve.png")
    return 0


def _run_checkpoints(run_dir: Path) -> list[Path]:
    """The weights of a training run folder, in step order: ``snapshots/weights_step_N.pt``, then ``weights.pt``."""
    found = sorted((run_dir / "snapshots").glob("weights_step_*.pt")) + ([run_dir / "weights.pt"] if (run_dir / "weights.pt").is_file() else [])
    if not found:
        raise ValueError(f"{run_dir}: a folder without weights (no snapshots/weights_step_*.pt or weights.pt in it)")
    return found


def _cmd_evaluate_checkpoints(args) -> int:
    """``evaluate --weights RUN_DIR``: every checkpoint of a training run, one summary line per checkpoint."""
    import copy

    run_dir = Path(args.weights)
    base_out = Path(args.out or f"results/eval/{args.dataset}-{run_dir.name}")
    rows, code = [], 0
    for weights in _run_checkpoints(run_dir):
        one = copy.copy(args)
        one.weights, one.out = str(weights), str(base_out / weights.stem)
        code = max(code, _cmd_evaluate(one))
        results = json.loads((Path(one.out) / "results.json").read_text(encoding="utf-8"))
        rows.append({"weights": str(weights), **results["summary"]})
    lines = ["| checkpoint | pairs | mean ×100 | median pair ×100 | above 10 | by kind |", "|---|---:|---:|---:|---:|---|"]
    for r in rows:
        if r.get("pairs_done"):
            kinds = ", ".join(f"{k} {v:.2f}" for k, v in r["mean_error_x100_by_kind"].items())
            lines.append(f"| {Path(r['weights']).stem} | {r['pairs_done']} | {r['mean_error_x100']:.2f} | "
                         f"{r['median_pair_error_x100']:.2f} | {r['pairs_above_10']} | {kinds} |")
    base_out.mkdir(parents=True, exist_ok=True)
    (base_out / "checkpoints.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    (base_out / "checkpoints.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    _stage(f"wrote {base_out}/checkpoints.md, checkpoints.json")
    return code


def _cmd_evaluate(args) -> int:
    import shlex

    from ds_registration.evaluation import benchmark as bench

    if args.weights and Path(args.weights).is_dir():
        return _cmd_evaluate_checkpoints(args)

    argv = ["ds-registration", "evaluate", "--dataset", args.dataset]
    for flag, value in (("--pairs", args.pairs), ("--weights", args.weights), ("--config", args.config),
                        ("--adapt-steps", args.adapt_steps), ("--data-root", args.data_root), ("--out", args.out)):
        argv += [] if value is None else [flag, str(value)]
    argv += [] if args.method == "deep_shells" else ["--method", args.method]
    map_unordered = None
    if args.workers is not None or args.scheduler:  # the pairs go to the batch's Dask executor
        from ds_registration.batch.engine import map_unordered as dask_map

        executor = _executor(args)
        argv += ["--workers", str(executor.workers)] + (["--scheduler", args.scheduler] if args.scheduler else [])
        map_unordered = lambda fn, tasks: dask_map(fn, tasks, executor)  # noqa: E731
    results = bench.run_benchmark(bench.settings_from_args(args, command=shlex.join(argv)), map_unordered=map_unordered)
    s = results["summary"]
    if s.get("pairs_done"):
        kinds = "".join(f", {k} {v:.2f}" for k, v in s["mean_error_x100_by_kind"].items())
        mips = "–" if s["mips_median"] is None else f"{s['mips_median']:.3f}"
        _stage(f"{results['dataset']}: {s['pairs_done']} pairs, mean error x100 {s['mean_error_x100']:.2f}{kinds}, "
               f"MIPS median {mips}, median {s['median_seconds']:.1f} s/pair")
    _stage(f"wrote {results['out']}/results.json, results.md, cumulative.png, mips.png, pairs/")
    if results.get("failed"):
        _stage("failed pairs: " + ", ".join(sorted(results["failed"])))
        return 1
    return 0


def _executor(args):
    """The Dask executor of ``--workers/--threads-per-worker/--scheduler/--memory-limit``."""
    import logging as _logging

    import distributed  # noqa: F401  (imported first: its own logging set-up would undo the level below)

    from ds_registration.batch.engine import ExecutorSettings

    if args.verbose < 2:
        _logging.getLogger("distributed").setLevel(_logging.WARNING)
    threads = getattr(args, "threads_per_worker", 1)
    workers = args.workers or max(1, (os.cpu_count() or 1) // threads)
    return ExecutorSettings(workers=workers, threads_per_worker=threads, scheduler=args.scheduler,
                            memory_limit=getattr(args, "memory_limit", "auto"))


def _batch_command(args, executor) -> str:
    import shlex

    argv = ["ds-registration", "batch", *args.scans, args.template, "-o", args.output, "--weights", str(args.weights)]
    argv += ["--config", args.config] if args.config else []
    argv += ["--scheduler", args.scheduler] if args.scheduler else ["--workers", str(executor.workers)]
    return shlex.join(argv + ["--threads-per-worker", str(executor.threads_per_worker)])


def _cmd_batch(args) -> int:
    from ds_registration.batch.engine import batch_exit_status, run_batch

    executor = _executor(args)
    where = f"the Dask scheduler at {args.scheduler}" if args.scheduler else \
        f"a local Dask cluster ({executor.workers} workers, {executor.threads_per_worker} compute thread{'s' if executor.threads_per_worker > 1 else ''} each)"
    _stage(f"registering template {args.template} onto the scans of {' '.join(args.scans)} on {where}")
    summary = run_batch(args.scans, args.template, args.output, config=args.config, weights=args.weights, executor=executor,
                        progress=not args.quiet, command=_batch_command(args, executor))
    c = summary["counts"]
    _stage(f"{summary['scans_total']} scans in {summary['seconds']:.1f} s: {c['ok']} ok, {c['not_ok']} not ok, "
           f"{c['failed']} failed ({c['resumed']} done before, skipped); wrote {args.output}/summary.json")
    code = batch_exit_status(summary)
    if code:
        bad = {stem: r for stem, r in summary["scans"].items() if r["status"] != "ok"}
        for stem, record in sorted(bad.items()):
            print(f"ds-registration: {stem}: {record['status']}: {record.get('reason')}", file=sys.stderr)
        what = f"{c['failed']} scans failed (nothing written for them; a rerun retries them)" if c["failed"] else \
            f"{c['not_ok']} results not trustworthy (outputs written)"
        print(f"ds-registration: batch incomplete: {what}; see {args.output}/summary.json", file=sys.stderr)
    return code


def _cmd_pipeline(args) -> int:
    if args.action == "record":
        from ros_free_nodes.recording import write_walk_recording

        out = write_walk_recording(args.target, args.frames, seed=args.seed, target_points=args.points)
        _stage(f"wrote {out}: {args.frames} frames (frames/, ground_truth/), walk.bag (ROS 1), walk_mcap/ (ROS 2 MCAP)")
        return 0
    from ros_free_nodes import run_graph_file

    report = run_graph_file(args.target, args.output, fresh=args.fresh)
    resumed = f", {len(report.resumed_frames)} kept from earlier runs" if report.resumed_frames else ""
    skipped = f", {len(report.skipped)} frames skipped after errors" if report.skipped else ""
    _stage(f"run {report.run_id} finished in {report.seconds:.1f} s{resumed}{skipped}; outputs in {report.output_dir}")
    return 1 if report.skipped else 0


def _cmd_bench(args) -> int:
    from ds_registration.evaluation import bench

    return bench.main([args.what, *args.rest])


def _add_executor_arguments(p: argparse.ArgumentParser, threads: bool) -> None:
    p.add_argument("--workers", type=int, metavar="N", help="local Dask worker processes" +
                   (" (default: cores / threads per worker)" if threads else " (default: run the pairs one by one, no Dask)"))
    if threads:
        p.add_argument("--threads-per-worker", type=int, default=1, metavar="T", help="compute threads per scan (default 1)")
        p.add_argument("--memory-limit", default="auto", metavar="BYTES", help="per local worker, e.g. 4GB (default: memory / workers)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler (tcp://host:8786) instead of a local cluster")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ds-registration", description="Deep Shells non-rigid registration")
    parser.add_argument("-v", "--verbose", action="count", default=1, help="more log output (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the embedded default end to end")
    p.add_argument("-o", "--output", default="ds_registration_demo", help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("preprocess", help="preprocess one mesh (eigenpairs, SHOT) into the cache")
    p.add_argument("mesh")
    p.add_argument("--config")
    p.add_argument("--cache-dir")
    p.add_argument("--no-cache", action="store_true")
    p.set_defaults(func=_cmd_preprocess)

    p = sub.add_parser("register", help="register TEMPLATE (a mesh) onto SCAN (a point cloud or mesh)")
    p.add_argument("scan", help="point cloud (.ply .pcd .xyz .npy) or mesh (.ply .off .obj .stl)")
    p.add_argument("template", help="template mesh")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--config")
    p.add_argument("--weights", default="auto", help="feature weights: 'auto' (default: the animal set when both shapes' spectra are a quadruped's, else the human set), 'shipped' (the trained human weights), 'animals' (trained on SMAL_r animals), 'none' (untrained features) or a file")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--partial", choices=["auto", "always", "never"], default="auto",
                   help="partial scans (one or two views): 'auto' detects them (default), 'always' forces the partial path")
    p.add_argument("--camera", type=float, nargs=3, action="append", metavar=("X", "Y", "Z"),
                   help="a sensor position (repeatable): orients estimated normals, e.g. --camera 0 0 0 for a depth camera's own frame")
    p.set_defaults(func=_cmd_register)

    p = sub.add_parser("train", help="unsupervised training of the features (resumes from OUT/checkpoint.pt)")
    p.add_argument("--shapes", metavar="DIR", help="train on every mesh/scan in DIR (.off .off.gz .ply .obj .stl, clouds); no labels")
    p.add_argument("--val-pairs", metavar="FILE", help="labelled validation pairs: 'SOURCE TARGET' names per line (.vts ground truth)")
    p.add_argument("--gt", metavar="DIR", help="folder of the .vts ground truth (default: corres/ in or beside DIR)")
    p.add_argument("--config", help="training YAML (default: configs/train_faust_r.yaml without --shapes, built-in settings with it)")
    p.add_argument("-o", "--output", default=None, help="run folder (resumes from its checkpoint)")
    p.add_argument("--data-root")
    p.add_argument("--steps", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--device", default=None, help="torch device for the loss, e.g. cuda (default: cpu)")
    p.add_argument("--licence", help="the training data's terms, written into the model card")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("batch", help="register TEMPLATE onto every scan of SCANS on Dask (this machine or a cluster); resumes")
    p.add_argument("scans", nargs="+", metavar="SCANS", help="a folder of scans, a glob ('scans/*.ply') or files")
    p.add_argument("template", help="template mesh")
    p.add_argument("-o", "--output", required=True, help="output folder: OUT/<scan stem>/ per scan, OUT/summary.json")
    p.add_argument("--config")
    p.add_argument("--weights", default="auto", help="as for register: 'auto' (default), 'shipped', 'animals', 'none' or a file")
    _add_executor_arguments(p, threads=True)
    p.set_defaults(func=_cmd_batch)

    from ds_registration.evaluation.benchmark import add_arguments as add_evaluate_arguments

    p = sub.add_parser("evaluate", help="evaluate the registration on a dataset's test pairs (geodesic error, MIPS)")
    add_evaluate_arguments(p, dataset_required=True)
    _add_executor_arguments(p, threads=False)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("pipeline", help="ROS-free node graphs: run CONFIG.yaml | record OUT (generated walk recording)")
    p.add_argument("action", choices=["run", "record"])
    p.add_argument("target", help="run: the graph file (configs/pipeline_*.yaml); record: the folder to create")
    p.add_argument("-o", "--output", help="run: run folder (default: the graph's 'output')")
    p.add_argument("--fresh", action="store_true", help="run: refuse a non-empty run folder instead of resuming")
    p.add_argument("--frames", type=int, default=30, help="record: number of frames (default 30)")
    p.add_argument("--points", type=int, default=40_000, help="record: points per frame (default 40000)")
    p.add_argument("--seed", type=int, default=0, help="record: seed")
    p.set_defaults(func=_cmd_pipeline)

    p = sub.add_parser("bench", help="benchmarks: preprocess | registration")
    p.add_argument("what", choices=["preprocess", "registration"])
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(0 if args.quiet else args.verbose)
    from ds_registration.config import ConfigError
    from ds_registration.matching.weights import WeightsError
    from ds_registration.geometry.io import MeshFileError
    from ds_registration.geometry.shape import ShapeError

    try:
        return int(args.func(args) or 0)
    except (MeshFileError, ShapeError, ConfigError, WeightsError, FileExistsError, PermissionError, OSError, ValueError) as exc:
        print(f"ds-registration: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ds-registration: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        if type(exc).__name__ != "PipelineError":  # a node failed: the message names it and the frame
            raise
        print(f"ds-registration: error: {exc} (traceback in the log above)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
