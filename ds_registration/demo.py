"""The embedded default, offline: a generated scan of the shipped CC0 human, registered to the template.

The scan generator poses the template (linear blend skinning of the MakeHuman rig: a new pose with
exact correspondence), moves it rigidly, captures it with several virtual depth cameras (Open3D ray
casting) with sensor noise and outliers, and fuses the views into one point cloud. The pipeline then
meshes the cloud, remeshes it, aligns the template rigidly and runs Deep Shells; the demo reports the
error against the known ground truth.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ds_registration.display import CompactRepr

__all__ = ["DemoScan", "generate_demo_scan", "run_demo"]


@dataclasses.dataclass(repr=False)
class DemoScan(CompactRepr):
    """A generated scan with its ground truth: ``truth[i]`` is where template vertex i really is."""

    points: np.ndarray
    normals: np.ndarray
    camera_locations: np.ndarray
    truth: np.ndarray
    template_vertices: np.ndarray
    template_faces: np.ndarray


def generate_demo_scan(seed: int = 0, *, target_points: int = 100_000, n_cameras: int = 4) -> DemoScan:
    """Pose the template (random pose from ``seed``), move it rigidly, and scan it virtually."""
    from ds_registration.evaluation.scan_simulation import simulate_scan
    from ds_registration.assets.template import load_human_template, pose_template

    template = load_human_template()
    v = np.asarray(template.vertices, dtype=np.float64)
    f = np.asarray(template.faces, dtype=np.int64)
    posed = pose_template(template, seed=seed)
    rng = np.random.default_rng(seed)
    # A subject standing anywhere in front of the rig, turned by any angle about the vertical axis.
    angle = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    truth = (posed - posed.mean(0)) @ rotation.T + rng.uniform(-0.5, 0.5, size=3)
    scan = simulate_scan(truth, f, n_cameras=n_cameras, target_points=target_points, seed=seed)
    return DemoScan(scan.points, scan.normals, scan.camera_locations, truth, v, f)


def run_demo(output: str | Path, *, overwrite: bool = True, seed: int = 0, report: Callable[[str], None] = print) -> dict:
    """Generate the demo scan, register the template to it, write the outputs, return the headline."""
    from ds_registration.scan.outputs import OutputFolder, write_scan_registration
    from ds_registration.scan.pipeline import register_scan_to_template

    t0 = time.perf_counter()
    report("generating a scan: the embedded CC0 human template in a new pose, 4 virtual depth cameras, noise, outliers")
    demo = generate_demo_scan(seed)
    report(f"  {len(demo.points)} points ({time.perf_counter() - t0:.1f} s)")
    t1 = time.perf_counter()
    result = register_scan_to_template(
        demo.points, (demo.template_vertices, demo.template_faces), normals=demo.normals,
        camera_locations=demo.camera_locations, progress=report,
    )
    seconds = time.perf_counter() - t1
    for stage, value in result.timings.items():
        if "." not in stage:
            report(f"  {stage:<16s} {value:7.2f} s")
    matched = result.scan_mesh.vertices[result.template_to_scan_vertex]
    correspondence_error = np.linalg.norm(matched - demo.truth, axis=1)
    deformation_error = np.linalg.norm(result.deformed_template_vertices - demo.truth, axis=1)
    headline = {
        "scan_points": int(len(demo.points)),
        "template_vertices": int(len(demo.template_vertices)),
        "registration_seconds": round(seconds, 2),
        "mean_correspondence_error_m": round(float(correspondence_error.mean()), 4),
        "fraction_within_3cm": round(float(np.mean(correspondence_error < 0.03)), 3),
        "mean_deformed_template_error_m": round(float(deformation_error.mean()), 4),
        "quality_ok": result.quality["ok"],
    }
    with OutputFolder(output, overwrite=overwrite) as out:
        write_scan_registration(out, result, demo.points, demo.template_vertices, extra={"demo": headline, "seed": seed})
    report(f"wrote {output}")
    return {"headline": headline, "result": result}
