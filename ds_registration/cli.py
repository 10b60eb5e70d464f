"""``ds-registration`` — the command line: demo, preprocess, register, bench.

Every command exits non-zero with a one-line message naming the problem on bad input; outputs are
written to a temporary folder and moved into place only when complete.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("ds_registration.cli")


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("ds_registration").setLevel(level)


def _stage(message: str) -> None:
    print(f"[ds-registration] {message}", flush=True)


class OutputFolder:
    """Write into a hidden sibling folder; rename onto ``path`` only when everything is written."""

    def __init__(self, path: str | os.PathLike, overwrite: bool = False):
        self.path = Path(path)
        self.overwrite = overwrite

    def __enter__(self) -> Path:
        parent = self.path.resolve().parent
        if self.path.exists() and not self.overwrite and any(self.path.iterdir()):
            raise FileExistsError(f"{self.path}: output folder exists and is not empty (use --overwrite)")
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        except OSError as exc:
            raise PermissionError(f"{self.path}: cannot write the output folder: {exc.strerror or exc}") from exc
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        if self.path.exists():
            shutil.rmtree(self.path)
        os.replace(self.tmp, self.path)
        return False


def _cmd_preprocess(args) -> int:
    from . import preprocess
    from .io import read_mesh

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


def _write_registration(out: Path, result, source, target, extra: dict | None = None) -> None:
    from .io import write_mesh

    write_mesh(out / "deformed_source.ply", result.deformed_source_vertices, result.source_faces)
    np.savez(
        out / "correspondences.npz",
        source_to_target=result.source_to_target,
        target_to_source=result.target_to_source,
        confidence=result.confidence,
        residuals=result.residuals,
    )
    summary = {
        "source": str(source),
        "target": str(target),
        "fitness": result.fitness,
        "inlier_rmse": result.inlier_rmse,
        "max_correspondence_distance": result.max_correspondence_distance,
        "timings": result.timings,
        **(extra or {}),
    }
    with open(out / "result.json", "w") as fh:
        json.dump(summary, fh, indent=2)


def _cmd_register(args) -> int:
    from .io import read_mesh
    from .registration import registration_deep_shells

    source, target = read_mesh(args.source), read_mesh(args.target)
    with OutputFolder(args.output, overwrite=args.overwrite) as out:
        _stage(f"registering {args.source} -> {args.target}")
        result = registration_deep_shells(source, target, config=args.config, weights=args.weights)
        for stage, seconds in result.timings.items():
            _stage(f"  {stage:<16s} {seconds:7.2f} s")
        _write_registration(out, result, args.source, args.target)
    _stage(f"fitness {result.fitness:.3f}, inlier rmse {result.inlier_rmse:.4g}; wrote {args.output}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    summary = run_demo(args.output, overwrite=True, seed=args.seed, report=_stage)
    _stage(json.dumps(summary["headline"]))
    return 0


def _cmd_bench(args) -> int:
    from . import bench

    return bench.main([args.what, *args.rest])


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

    p = sub.add_parser("register", help="register SOURCE mesh onto TARGET mesh")
    p.add_argument("source")
    p.add_argument("target")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--config")
    p.add_argument("--weights")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_cmd_register)

    p = sub.add_parser("bench", help="benchmarks: preprocess | registration")
    p.add_argument("what", choices=["preprocess", "registration"])
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(0 if args.quiet else args.verbose)
    from .config import ConfigError
    from .features import WeightsError
    from .io import MeshFileError
    from .shape import ShapeError

    try:
        return int(args.func(args) or 0)
    except (MeshFileError, ShapeError, ConfigError, WeightsError, FileExistsError, PermissionError, ValueError) as exc:
        print(f"ds-registration: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ds-registration: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
