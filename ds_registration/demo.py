"""The embedded default: register the shipped CC0 human template onto a new pose of itself.

The target is the template in a random pose (linear blend skinning: exact ground truth), moved
rigidly and with its vertices shuffled, so nothing but the geometry tells the matcher which vertex
is which. The demo reports the mean correspondence error against that ground truth.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["run_demo", "demo_pair"]


def demo_pair(seed: int = 0):
    """(template (V, F), target (V, F), ground truth: target vertex of each template vertex)."""
    from .template import load_human_template, pose_template

    template = load_human_template()
    v, f = np.asarray(template.vertices, dtype=np.float64), np.asarray(template.faces, dtype=np.int64)
    posed = pose_template(template, seed=seed)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(v))
    inverse = np.argsort(perm)
    angle = rng.uniform(-0.3, 0.3)  # a modest turn about the vertical axis: a subject facing the camera
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    moved = (posed - posed.mean(0)) @ rot.T + rng.normal(scale=0.2, size=3)
    return (v, f), (moved[perm], inverse[f]), inverse


def run_demo(output: str | Path, *, overwrite: bool = True, seed: int = 0, report: Callable[[str], None] = print) -> dict:
    from .cli import OutputFolder, _write_registration
    from .registration import registration_deep_shells

    t0 = time.perf_counter()
    report("loading the embedded template (MakeHuman CC0) and posing a target with known correspondence")
    (tv, tf), (gv, gf), truth = demo_pair(seed)
    with OutputFolder(output, overwrite=overwrite) as out:
        report(f"registering template ({len(tv)} vertices) -> target ({len(gv)} vertices)")
        result = registration_deep_shells((tv, tf), (gv, gf), config={"matching": {"rigid_alignment": "features"}})
        for stage, seconds in result.timings.items():
            report(f"  {stage:<16s} {seconds:7.2f} s")
        area = 0.5 * np.linalg.norm(np.cross(gv[gf[:, 1]] - gv[gf[:, 0]], gv[gf[:, 2]] - gv[gf[:, 0]]), axis=1).sum()
        errors = np.linalg.norm(gv[result.source_to_target] - gv[truth], axis=1)
        headline = {
            "mean_correspondence_error_m": float(errors.mean()),
            "mean_error_over_sqrt_area_x100": float(100 * errors.mean() / np.sqrt(area)),
            "fraction_within_2cm": float(np.mean(errors < 0.02)),
            "fitness": result.fitness,
            "seconds": round(time.perf_counter() - t0, 2),
        }
        _write_registration(out, result, "embedded template", "posed template", {"headline": headline})
    report(f"wrote {output}")
    return {"headline": headline, "result": result}
