"""The remesher against other remeshers (the table of docs/remeshing.md): ``python -m ds_registration.evaluation.bench_remesh``."""

from __future__ import annotations

import logging
import time

import numpy as np

from ds_registration.evaluation.scan_simulation import simulate_scan
from ds_registration.evaluation.synthetic import blob
from ds_registration.geometry.remesh import mesh_quality, remesh, sampling_irregularity
from ds_registration.scan.meshing import mesh_point_cloud

logger = logging.getLogger(__name__)

__all__ = ["compare_remeshers"]


def o3d_mesh(v: np.ndarray, f: np.ndarray):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))


def _edge_length_for(v: np.ndarray, f: np.ndarray, n: int) -> float:
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    return float(np.sqrt(2.0 * area / (np.sqrt(3.0) * n)))


def _others(v: np.ndarray, f: np.ndarray, n: int) -> dict:
    """Candidate remeshers, each a thunk returning (V, F); missing packages are left out."""
    import importlib.util

    def o3d_quadric():
        mesh = o3d_mesh(v, f).simplify_quadric_decimation(2 * n - 4)
        mesh.remove_unreferenced_vertices()
        return np.asarray(mesh.vertices), np.asarray(mesh.triangles)

    def fast():
        import fast_simplification

        return fast_simplification.simplify(v, f.astype(np.int32), target_reduction=1 - (2 * n - 4) / f.shape[0])

    def acvd():
        import pyacvd
        import pyvista

        clustering = pyacvd.Clustering(pyvista.PolyData(v, np.hstack([np.full((f.shape[0], 1), 3), f]).ravel()))
        if v.shape[0] < 3 * n:
            clustering.subdivide(int(np.ceil(np.log(3 * n / v.shape[0]) / np.log(4))))
        clustering.cluster(n)
        out = clustering.create_mesh()
        return np.asarray(out.points), np.asarray(out.faces).reshape(-1, 4)[:, 1:]

    def meshlab():
        import pymeshlab

        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(v, f))
        ms.meshing_isotropic_explicit_remeshing(iterations=10, targetlen=pymeshlab.PureValue(_edge_length_for(v, f, n)))
        return ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()

    def botsch():
        import gpytoolbox

        return gpytoolbox.remesh_botsch(v, f.astype(np.int32), i=10, h=_edge_length_for(v, f, n), project=True)

    candidates = {
        "remesh (this module)": lambda: remesh(v, f, n),
        "remesh, decimator='open3d'": lambda: remesh(v, f, n, decimator="open3d"),
        "open3d quadric decimation": o3d_quadric,
        "fast-simplification": fast,
        "pyacvd (10 Lloyd its)": acvd,
        "pymeshlab isotropic (10 its)": meshlab,
        "gpytoolbox remesh_botsch (10 its)": botsch,
    }
    needs = {"fast-simplification": "fast_simplification", "remesh (this module)": None, "pyacvd (10 Lloyd its)": "pyacvd",
             "pymeshlab isotropic (10 its)": "pymeshlab", "gpytoolbox remesh_botsch (10 its)": "gpytoolbox"}
    return {k: fn for k, fn in candidates.items() if needs.get(k) is None or importlib.util.find_spec(needs[k])}


def compare_remeshers(inputs: dict | None = None, target_vertices: int = 5000) -> list[dict]:
    """Measure the candidate remeshers on ``inputs`` (name → (V, F)); rows for docs/remeshing.md.

    Default inputs: ``synthetic.blob(6)`` (40,962 vertices, good triangles) and the Poisson mesh
    (depth 8, not trimmed) of a simulated 100k-point scan of ``synthetic.blob(5)``. Columns: vertex
    count, worst and 5th-percentile smallest angle, % of angles under 20°, sampling irregularity,
    topology, largest two-sided deviation from the input (% of its bounding-box diagonal), seconds.
    """
    if inputs is None:
        v5, f5 = blob(5)
        scan = simulate_scan(v5, f5, seed=0)
        poisson = mesh_point_cloud(scan.points, scan.normals, target_vertices=None, density_quantile=0.0)
        inputs = {"blob(6)": blob(6), "Poisson of a blob(5) scan": (poisson.vertices, poisson.faces)}
    import open3d as o3d

    def distance(points, v, f):
        scene = o3d.t.geometry.RaycastingScene()
        centre = v.mean(axis=0)
        scene.add_triangles(o3d.core.Tensor((v - centre).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        return scene.compute_distance(o3d.core.Tensor((points - centre).astype(np.float32))).numpy()

    rows = []
    for name, (v, f) in inputs.items():
        v, f = np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64)
        diagonal = float(np.linalg.norm(np.ptp(v, axis=0)))
        q = mesh_quality(v, f)
        rows.append({"input": name, "method": "(input)", **q, "irregularity": sampling_irregularity(v, f), "deviation_pct": 0.0, "seconds": 0.0})
        for method, run in _others(v, f, target_vertices).items():
            start = time.perf_counter()
            try:
                rv, rf = run()
            except Exception as exc:  # a candidate failing is a result too
                rows.append({"input": name, "method": method, "error": str(exc)})
                continue
            seconds = time.perf_counter() - start
            rv, rf = np.asarray(rv, dtype=np.float64), np.asarray(rf, dtype=np.int64)
            deviation = max(distance(rv, v, f).max(), distance(v, rv, rf).max()) / diagonal
            rows.append({
                "input": name, "method": method, **mesh_quality(rv, rf), "irregularity": sampling_irregularity(rv, rf),
                "deviation_pct": 100.0 * float(deviation), "seconds": seconds,
            })
            logger.info("%s / %s: %s", name, method, rows[-1])
    return rows


def _markdown(rows: list[dict]) -> str:
    head = "| input | method | vertices | min angle | 5 % min angle | angles < 20° | irregularity | manifold, closed, 1 comp. | max deviation | seconds |"
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['input']} | {r['method']} | failed: {r['error']} |||||||")
            continue
        topo = f"{'yes' if r['non_manifold_edges'] == 0 else 'NO'}, {'yes' if r['watertight'] else 'no'}, {'yes' if r['components'] == 1 else r['components']}"
        lines.append(
            f"| {r['input']} | {r['method']} | {r['n_vertices']} | {r['min_angle']:.1f}° | {r['p05_min_angle']:.1f}° | "
            f"{r['pct_angles_below_20']:.2f} % | {r['irregularity']:.2f} | {topo} | {r['deviation_pct']:.3f} % | {r['seconds']:.2f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover - the measurement behind docs/remeshing.md
    logging.basicConfig(level=logging.WARNING)
    print(_markdown(compare_remeshers()))
