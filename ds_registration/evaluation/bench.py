"""Benchmarks: ``python -m ds_registration.evaluation.bench preprocess|registration [options]``.

* ``preprocess`` — eigen-solve (ours against plain scipy ``eigsh`` in the same run, with accuracy) and
  SHOT, per stage and vertex count (:mod:`ds_registration.evaluation.bench_spectral` and :func:`shot_timings`).
* ``registration`` — the Princeton-protocol evaluation (:mod:`ds_registration.evaluation.benchmark`; FAUST_r by default, ``--dataset`` for SCAPE and the anisotropic variants; the same as ``ds-registration evaluate``).
"""

from __future__ import annotations

import sys
import time

import numpy as np


def shot_timings(sizes=(5000, 20000, 50000), data_root=None, repeats: int = 2) -> list[dict]:
    """Seconds for SHOT (area 0.44, radius 5 % of sqrt(area)) on the meshes the spectral bench uses."""
    from ds_registration.evaluation.bench_spectral import generated_mesh, normalise_area
    from ds_registration.geometry.shape import Shape
    from ds_registration.geometry.shot import shot_descriptors

    rows = []
    for n in sizes:
        v, f, _ = generated_mesh(n, data_root)
        v = normalise_area(v, f)
        shape = Shape(v, f)
        radius = 0.05 * np.sqrt(shape.area)
        best = np.inf
        for _ in range(repeats):
            t = time.perf_counter()
            shot_descriptors(shape.vertices, shape.normals, radius, point_weights=shape.vertex_areas)
            best = min(best, time.perf_counter() - t)
        rows.append({"stage": "shot", "vertices": shape.n_vertices, "seconds": best})
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("preprocess", "registration"):
        print("usage: python -m ds_registration.evaluation.bench preprocess|registration [options]", file=sys.stderr)
        return 2
    what, rest = argv[0], argv[1:]
    if what == "registration":
        from ds_registration.evaluation import benchmark as bench_registration

        return int(bench_registration.main(rest) or 0)
    from ds_registration.evaluation import bench_spectral

    code = int(bench_spectral.main(rest) or 0)
    print("\nstage  vertices  seconds")
    for row in shot_timings():
        print(f"shot   {row['vertices']:8d}  {row['seconds']:7.3f}")
    return code


if __name__ == "__main__":
    sys.exit(main())
