"""Scan to template in one call: mesh the scan, meet at one resolution, align rigidly, then Deep Shells.

    result = register_scan_to_template(points, template_mesh)
    result.deformed_template_vertices   # the template deformed onto the scan, in the scan's units

Each stage is also callable alone: :func:`ds_registration.scan.meshing.mesh_point_cloud`,
:func:`ds_registration.geometry.remesh.remesh`, :func:`ds_registration.scan.meshing.rigid_prealign`,
:func:`ds_registration.matching.registration.registration_deep_shells`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Callable

import numpy as np
import scipy.spatial

from ds_registration.display import CompactRepr
from ds_registration.matching.weights import DEFAULT_WEIGHTS
from ds_registration.config import Config, load_config
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.matching.inputs import eigenpairs_needed, prepared_input
from ds_registration.matching.quality import RegistrationQuality, cycle_error, stretched_edge_fraction
from ds_registration.matching.template_basis import template_basis
from ds_registration.matching.registration import DeepShellsResult, feature_model, registration_deep_shells
from ds_registration.scan.articulated import part_stretch, template_rig
from ds_registration.scan.background import without_support_planes
from ds_registration.scan.completion import completed_cloud
from ds_registration.scan.meshing import ScanError, ScanMesh, as_points, mesh_point_cloud
from ds_registration.scan.partial import (DESCRIPTOR_CHECK_MIN_RATIO, FROM_SCRATCH, PARTIAL_RATIO, deformed_feature_cost, fit_partial,
                                          input_feature_cost, vector_area_ratio)
from ds_registration.scan.prealign import rigid_prealign
from ds_registration.geometry.shape import Shape, as_shape, mesh_arrays, vertex_normals

logger = logging.getLogger(__name__)

__all__ = ["ScanRegistrationResult", "register_scan_to_template", "mesh_scan", "register_scan_mesh", "register_partial_scan_mesh", "check_units", "ScanError"]


@dataclasses.dataclass(repr=False)
class ScanRegistrationResult(CompactRepr):
    """Template registered onto a scan; every array is in the scan's coordinates and units.

    Attributes
    ----------
    deformed_template_vertices : (n_template, 3)
        The template's vertices deformed onto the scan (faces: ``template_faces``).
    template_faces : (m, 3) int64
    template_to_scan_vertex : (n_template,) int64
        For each template vertex, its corresponding vertex of the remeshed scan (``scan_mesh``).
    template_to_scan_point : (n_template,) int64
        For each template vertex, the index of the nearest original scan point to its deformed position.
    residuals : (n_template,)
        Distance from each deformed template vertex to that nearest original scan point.
    rigid_transform : (4, 4)
        The rigid pre-alignment, template coordinates → scan coordinates.
    scan_mesh : ScanMesh
        The scan meshed and remeshed to the unified resolution.
    registration : DeepShellsResult
        The non-rigid step (template → remeshed scan).
    quality : dict
        Flags and figures: fitness, rigid-alignment fitness, residual percentiles, warnings.
    timings : dict
        Seconds per stage.
    observed : (n_template,) bool or None
        Partial scans only: the template vertices that have a partner on the scan (the correspondences
        of the others are their nearest scan points, not partners). None for a complete scan.
    """

    deformed_template_vertices: np.ndarray
    template_faces: np.ndarray
    template_to_scan_vertex: np.ndarray
    template_to_scan_point: np.ndarray
    residuals: np.ndarray
    rigid_transform: np.ndarray
    scan_mesh: ScanMesh
    registration: DeepShellsResult
    quality: dict
    timings: dict
    observed: np.ndarray | None = None


def _is_mesh(scan: Any) -> bool:
    return (isinstance(scan, tuple) and len(scan) == 2 and np.asarray(scan[1]).ndim == 2) or hasattr(scan, "triangles")


#: A two-sided scan goes to the partial path (``scan.partial: auto``) when the complete path's rigid alignment leaves
#: less than ``scan.min_overlap`` of the template near it, but at least this much, and its area is at least this
#: fraction of the template's (measured: FAUST_r upper bodies cut at the waist 0.25–0.47; the CLI test's potato 0.004).
PARTIAL_MIN_OVERLAP = 0.1
PARTIAL_MIN_AREA_RATIO = 0.2

#: Poisson depth of a completed partial scan: finer than its 5000-vertex mesh needs, 4x faster than depth 8.
COMPLETION_POISSON_DEPTH = 7
#: A partial fit whose deformed template's descriptors disagree with the template's by less than this (of chance) is not
#: completed. Measured (one- and two-camera views): FAUST_r fits at 0.095 and 0.102 had 2.7 / 3.6 on the seen part alone
#: and 3.2 / 4.4 completed, the CC0 body's own views at 0.076-0.086 1.0-1.5 (median) alone and 1.9-3.1 completed; fits
#: at 0.13-0.17 went from 4.4-6.7 to 2.5-3.6.
COMPLETION_MIN_FEATURE_COST = 0.12
#: The completed registration's deformation is projected onto this many of the template's eigenfunctions: its
#: stretched-edge fraction 1.6-3.5 % -> 0.7-1.6 % on the right one-camera fits, the error on the seen part within ±0.15.
COMPLETION_SMOOTH_K = 100
#: The completed registration's refinement stops at this k, and the completed scan is prepared with only the eigenpairs
#: that needs (the learned features' 200 included): what the result keeps of it is the deformation's first
#: COMPLETION_SMOOTH_K coefficients and which part of the completed scan each template vertex reached.
COMPLETION_K_MAX = 200
#: After an articulated start the "ambiguous pose" check asks for at least this margin between basins (the configured
#: ``quality.min_partial_margin``, 0.05, elsewhere): on a second set of eight FAUST_r pairs a two-camera view of a
#: body turned round (91->85, 22.9 x100) passed at 6.6 %; the right fits of both sets' 32 scans lay at 5.0 % or more,
#: all but one above 7.5 %.
ARTICULATED_MIN_PARTIAL_MARGIN = 0.07
#: With a rig, a part whose share of stretched edges the completed registration's correction raises by more than this
#: keeps the fit's place (the correction faded out by the part's blend weights before the smoothing): the completed
#: scan's registration folds unseen limbs onto the completion's copy of them (one-camera 88->95: the unseen left arm
#: 2 % -> 34 % of its edges, the template 1.1 % -> 4.2 %; with the arm kept 1.5 %, the seen part's error the same).
COMPLETION_PART_STRETCH_RISE = 0.05

#: Scan and template bounding-box diagonals further apart than this factor are a units mismatch.
UNITS_RATIO = 20.0
_UNIT_PAIRS = {1000.0: ("millimetres", "metres"), 100.0: ("centimetres", "metres"), 25.4: ("millimetres", "inches"),
               39.37: ("inches", "metres")}


def _diagonal(points: Any) -> float:
    """Bounding-box diagonal of the finite rows of an (n, 3) array; NaN when there is nothing to measure."""
    try:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError):
        return float("nan")
    p = p[np.isfinite(p).all(axis=1)]
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) if len(p) > 1 else float("nan")


def check_units(scan_points: Any, template_vertices: Any, max_ratio: float = UNITS_RATIO) -> None:
    """Fail with :class:`ScanError` when scan and template sizes differ by more than ``max_ratio``:
    they are in different units (millimetres against metres, say), which no later stage can fix."""
    ratio = _diagonal(scan_points) / _diagonal(template_vertices)
    if not np.isfinite(ratio) or ratio <= 0 or 1.0 / max_ratio <= ratio <= max_ratio:
        return  # same units, or nothing to measure (the stages' own checks name that)
    factor = max(ratio, 1.0 / ratio)
    known = min(_UNIT_PAIRS, key=lambda f: abs(np.log(factor / f)))
    if abs(np.log(factor / known)) < 0.15:  # within 15 % of a unit conversion: name it
        small, large = _UNIT_PAIRS[known]
        factor, guess = known, (f": {small} vs {large}?" if ratio > 1 else f": {large} vs {small}?")
    else:
        factor, guess = float(f"{factor:.2g}"), ""
    raise ScanError(
        f"units differ (scan ~{factor:g}× {'larger' if ratio > 1 else 'smaller'} than the template{guess}); "
        "scale the scan or the template so that both use the same unit"
    )


def mesh_scan(scan: Any, *, normals: np.ndarray | None = None, camera_locations: np.ndarray | None = None,
              config: Any = None) -> tuple[ScanMesh, np.ndarray]:
    """The first stage of :func:`register_scan_to_template`, which needs no template: a point cloud goes
    through Poisson meshing (:func:`~ds_registration.scan.meshing.mesh_point_cloud`) to ``config.scan.mesh_vertices``,
    a mesh is cleaned and remeshed to ``config.remesh.target_vertices``. Returns ``(scan mesh, the scan's points)`` — the points
    the residuals are measured against (a mesh scan: its vertices as given)."""
    cfg = load_config(config)
    sc, rm = cfg.scan, cfg.remesh
    if _is_mesh(scan):
        from ds_registration.geometry.remesh import remesh

        t = time.perf_counter()
        vertices, faces = mesh_arrays(scan)
        shape, _ = as_shape((vertices, faces), on_components="largest")
        v, f = shape.vertices, shape.faces
        if abs(shape.n_vertices - rm.target_vertices) > 0.1 * rm.target_vertices:
            v, f = remesh(v, f, rm.target_vertices, seed=cfg.seed)
        mesh = ScanMesh(v, f, np.ones(len(v)), {"seconds": {"remesh": time.perf_counter() - t}, "input": "mesh"})
        return mesh, np.asarray(vertices, dtype=np.float64)
    points = np.asarray(scan.points if hasattr(scan, "points") else scan, dtype=np.float64)
    mesh = mesh_point_cloud(
        scan, normals, depth=sc.poisson_depth, density_quantile=sc.density_quantile,
        camera_locations=camera_locations, target_vertices=sc.mesh_vertices, seed=cfg.seed,
    )
    return mesh, points


def register_scan_to_template(
    scan: Any,
    template: Any,
    *,
    normals: np.ndarray | None = None,
    camera_locations: np.ndarray | None = None,
    known_pose: np.ndarray | None = None,
    config: Any = None,
    weights: Any = DEFAULT_WEIGHTS,
    progress: Callable[[str], None] | None = None,
) -> ScanRegistrationResult:
    """Register ``template`` (a mesh) onto ``scan`` (a point cloud, or a mesh).

    Stages: scan meshing (normals, Poisson, density trimming, repair) and remeshing to
    ``config.remesh.target_vertices``; rigid pre-alignment of the template to the scan (FPFH + RANSAC
    then point-to-plane ICP; ``known_pose`` skips the global step, ``config.scan.prealign = "none"``
    skips both); Deep Shells from the aligned template to the remeshed scan. A point cloud first loses its support
    planes (``config.scan.support_planes``: the floor, a wall, a table — planes far flatter than the template,
    :mod:`ds_registration.scan.background`); every index in the result still refers to the points as given. A scan seen from one side
    (``config.scan.partial``: ``"auto"`` decides by the scan mesh's vector area, :mod:`ds_registration.scan.partial`)
    takes the partial path instead (:func:`register_partial_scan_mesh`): ``result.observed`` says which
    template vertices have a partner on the scan.

    Parameters
    ----------
    scan : (n, 3) array, open3d PointCloud, or a mesh (TriangleMesh, trimesh, (V, F))
    template : mesh in any supported form, in the same units as the scan
    normals : (n, 3), optional — scan normals (oriented towards the sensor)
    camera_locations : (c, 3), optional — sensor positions, to orient estimated normals
    known_pose : (4, 4), optional — template → scan pose if known (turntable, calibrated rig)

    Raises
    ------
    ScanError
        Empty, tiny or non-finite clouds; scan and template in different units (:func:`check_units`); a
        scan that does not overlap the template after alignment.
    ShapeError
        A template too large to preprocess (:data:`~ds_registration.geometry.preprocess.MAX_VERTICES`).
    """
    cfg = load_config(config)
    say = progress or (lambda message: logger.info("%s", message))
    check_units(mesh_arrays(scan)[0] if _is_mesh(scan) else getattr(scan, "points", scan), _template_arrays(template)[0])
    t = time.perf_counter()
    kept, planes = None, []
    if not _is_mesh(scan) and cfg.scan.support_planes == "remove":
        if normals is None and hasattr(scan, "has_normals") and scan.has_normals():
            normals = np.asarray(scan.normals)
        scan, normals, camera_locations, kept, planes = without_support_planes(
            as_points(scan), normals, camera_locations, *_template_arrays(template), seed=cfg.seed)
        if planes:
            say(f"removed {len(planes)} support plane(s) (floor, wall, table): {sum(p['points'] for p in planes)} points")
    planes_seconds = time.perf_counter() - t
    t = time.perf_counter()
    say("meshing the scan")
    scan_mesh, scan_points = mesh_scan(scan, normals=normals, camera_locations=camera_locations, config=cfg)
    meshing = time.perf_counter() - t
    say(f"  scan mesh: {scan_mesh.n_vertices} vertices ({meshing:.1f} s)")
    result = register_scan_mesh(scan_mesh, scan_points, template, known_pose=known_pose, config=cfg, weights=weights, progress=say,
                                normals=None if _is_mesh(scan) else normals, camera_locations=camera_locations)
    result.timings = {"support_planes": planes_seconds, "scan_meshing": meshing, **result.timings}
    if kept is not None:
        result.template_to_scan_point = kept[result.template_to_scan_point]
        result.quality["support_plane_points"] = int(sum(p["points"] for p in planes))
    return result


def register_scan_mesh(
    scan_mesh: ScanMesh,
    scan_points: np.ndarray,
    template: Any,
    *,
    known_pose: np.ndarray | None = None,
    init_correspondence: np.ndarray | None = None,
    config: Any = None,
    weights: Any = DEFAULT_WEIGHTS,
    progress: Callable[[str], None] | None = None,
    normals: np.ndarray | None = None,
    camera_locations: np.ndarray | None = None,
) -> ScanRegistrationResult:
    """The stages of :func:`register_scan_to_template` after meshing: rigid pre-alignment and Deep Shells, or the
    partial path for a scan seen from one side (``config.scan.partial``; ``normals`` and ``camera_locations``
    of ``scan_points`` serve it; a warm start or a known pose always takes the complete path).

    ``template`` may be a :class:`~ds_registration.geometry.preprocess.PreparedShape`: preprocessing is invariant
    to rigid motions, so one prepared template serves every scan (the pose reaches the matcher as
    ``init``). ``init_correspondence`` — a scan-mesh vertex for every template vertex — is a warm start
    (tracking): the rigid step and the global matching are skipped. ``scan_points`` are the raw points
    the residuals are measured against.
    """
    cfg = load_config(config)
    say = progress or (lambda message: logger.info("%s", message))
    ratio = vector_area_ratio(scan_mesh.vertices, scan_mesh.faces)
    if init_correspondence is None and known_pose is None and (
            cfg.scan.partial == "always" or (cfg.scan.partial == "auto" and ratio > PARTIAL_RATIO)):
        say(f"partial scan (vector area / area {ratio:.2f}): the template is fitted in its own basis")
        result = register_partial_scan_mesh(scan_mesh, scan_points, template, normals=normals, camera_locations=camera_locations,
                                            config=cfg, weights=weights, progress=say)
        result.quality["partial_reason"] = "one-sided scan" if cfg.scan.partial == "auto" else "scan.partial: always"
        return result
    timings: dict[str, float] = {}
    t = time.perf_counter()
    template_v, template_f = _template_arrays(template)
    check_units(scan_mesh.vertices, template_v)
    transform = np.eye(4)
    info: dict = {}
    if init_correspondence is None:
        if cfg.scan.prealign != "none":
            say("rigid pre-alignment (global registration + ICP)")
            transform, info = rigid_prealign(
                template_v, scan_mesh.vertices, known_pose=known_pose, method=cfg.scan.prealign, seed=cfg.seed
            )
        elif known_pose is not None:
            transform = np.asarray(known_pose, dtype=np.float64)
        aligned = template_v @ transform[:3, :3].T + transform[:3, 3]
        timings["rigid_alignment"] = time.perf_counter() - t
        overlap = template_overlap(aligned, scan_mesh.vertices)
        may_be_partial = PARTIAL_MIN_OVERLAP <= overlap < cfg.scan.min_overlap and cfg.scan.partial == "auto" and known_pose is None
        area_ratio = (Shape(scan_mesh.vertices, scan_mesh.faces).area / Shape(template_v, template_f).area) if may_be_partial else None
        if may_be_partial and area_ratio >= PARTIAL_MIN_AREA_RATIO:
            # A two-sided partial scan (an upper body, a body cut by a plane) has a low vector-area ratio; that it covers
            # too little of the template for the complete path, while its area is a good part of the template's, says it.
            say(f"the scan covers {overlap:.0%} of the rigidly aligned template: partial, the template is fitted in its own basis")
            result = register_partial_scan_mesh(scan_mesh, scan_points, template, normals=normals,
                                                camera_locations=camera_locations, config=cfg, weights=weights, progress=say)
            result.quality["template_overlap"] = overlap
            result.quality["scan_over_template_area"] = area_ratio
            result.quality["partial_reason"] = f"low coverage of the template ({overlap:.0%})"
            return result
        _check_overlap(overlap, cfg.scan.min_overlap)

    t = time.perf_counter()
    say("Deep Shells registration" + (" (warm start)" if init_correspondence is not None else ""))
    # A point-cloud scan's Poisson mesh keeps its openings (density-trimmed where no point was: its loops reach 14-36
    # edges, and the scan benchmarks were measured with them open); a mesh given as the scan has its holes closed as
    # the plain call does (remesh.min_hole_edges). Its surface also joins parts that touch, where a right map jumps
    # by a girdle's width: the animal set's short-seam check (quality.max_short_seam) is for meshes (SMAL_r scans: a
    # right hippo 0.54, and every scan above 10 flagged without it; docs/global_matching.md, "Session 30").
    matching = cfg if scan_mesh.report.get("input") == "mesh" else dataclasses.replace(
        cfg, remesh=dataclasses.replace(cfg.remesh, min_hole_edges=0),
        quality=dataclasses.replace(cfg.quality, max_short_seam=float("inf")))
    result = registration_deep_shells(
        template, (scan_mesh.vertices, scan_mesh.faces), config=matching, weights=weights,
        init=None if init_correspondence is not None else transform, init_correspondence=init_correspondence,
    )
    timings["deep_shells"] = time.perf_counter() - t
    for stage, seconds in result.timings.items():
        timings[f"deep_shells.{stage}"] = seconds

    t = time.perf_counter()
    deformed = result.deformed_source_vertices
    if init_correspondence is not None:  # the pose the matcher found, for the record
        rotation, translation = weighted_kabsch(template_v, deformed, np.ones(len(template_v)))
        transform = np.eye(4)
        transform[:3, :3], transform[:3, 3] = rotation, translation
    distance, nearest_point = scipy.spatial.cKDTree(scan_points).query(deformed)
    scale = np.sqrt(Shape(scan_mesh.vertices, scan_mesh.faces).area)
    quality = {
        "fitness": result.fitness,
        "inlier_rmse": result.inlier_rmse,
        "rigid_fitness": info.get("fitness"),
        "residual_median": float(np.median(distance)),
        "residual_p95": float(np.percentile(distance, 95)),
        "residual_median_over_sqrt_area": float(np.median(distance) / scale),
        "cycle_error_mean_over_sqrt_area": cycle_error(template_v, result.source_to_target, result.target_to_source, np.sqrt(Shape(template_v, template_f).area)),
        "stretched_edge_fraction": stretched_edge_fraction(template_v, deformed, template_f),
        "warnings": [],
    }
    verdict = result.quality
    if verdict is not None:
        quality.update({key: value for key, value in verdict.figures.items() if key not in ("stretched_edge_fraction", "cycle_error")})
        quality["warnings"].extend(verdict.reasons)
    quality["verdict_ok"] = verdict is None or verdict.ok
    quality["view_vector_area_ratio"] = ratio
    if result.fitness < 0.8:
        quality["warnings"].append(f"low fitness {result.fitness:.2f}: parts of the template did not find the scan")
    if quality["residual_median_over_sqrt_area"] > 0.02:
        quality["warnings"].append("large residuals: the deformed template is far from the scan in places")
    quality["ok"] = not quality["warnings"]
    timings["outputs"] = time.perf_counter() - t
    return ScanRegistrationResult(
        deformed_template_vertices=deformed,
        template_faces=template_f,
        template_to_scan_vertex=result.source_to_target,
        template_to_scan_point=nearest_point.astype(np.int64),
        residuals=distance,
        rigid_transform=transform,
        scan_mesh=scan_mesh,
        registration=result,
        quality=quality,
        timings=timings,
    )


def register_partial_scan_mesh(
    scan_mesh: ScanMesh,
    scan_points: np.ndarray,
    template: Any,
    *,
    normals: np.ndarray | None = None,
    camera_locations: np.ndarray | None = None,
    config: Any = None,
    weights: Any = DEFAULT_WEIGHTS,
    progress: Callable[[str], None] | None = None,
) -> ScanRegistrationResult:
    """The partial path (:func:`ds_registration.scan.partial.fit_partial`): the complete template deformed in
    its own spectral basis onto the scan's points, from no pose. The result has the complete path's fields;
    its ``registration`` holds nearest-vertex maps between the deformed template and ``scan_mesh`` and the
    partial verdict, and ``observed`` the template vertices seen on the scan. ``weights`` (as for
    :func:`~ds_registration.matching.registration.registration_deep_shells`) give the descriptors the verdict compares
    on the deformed template (:func:`~ds_registration.scan.partial.deformed_feature_cost`: with the human set, on
    scans seen from one side)."""
    cfg = load_config(config)
    say = progress or (lambda message: logger.info("%s", message))
    t = time.perf_counter()
    prepared = template if isinstance(template, PreparedShape) else prepared_input(template, cfg)
    basis = template_basis(prepared, min(500, prepared.evecs.shape[1]))
    check_units(scan_mesh.vertices, basis.vertices)
    model, weights_figures = feature_model(weights, cfg, prepared, prepared)
    ratio = vector_area_ratio(scan_mesh.vertices, scan_mesh.faces)
    # The rig is a person's: with the human set (named, or chosen by "auto" for a human-like template) only. And only on
    # surfaces seen from one side, where the deformed template's descriptors judge the fit: the freedom of the limbs
    # also fits wrong poses, and on halves cut through the body's left-right axis (no descriptor check) five of sixteen
    # ended wrong and unflagged with it, one without (docs/partial.md, session 24).
    articulate = (cfg.scan.partial_articulated and weights_figures.get("weights") == "human"
                  and ratio >= DESCRIPTOR_CHECK_MIN_RATIO)
    rig = template_rig(prepared, cfg) if articulate else None
    timings = {"template": time.perf_counter() - t}
    say("partial fit (rigid starts scored on the scan, spectral non-rigid ICP)")
    t = time.perf_counter()
    points = np.asarray(scan_points, dtype=np.float64)
    # Outliers pull the fit's first, wide iterations and count as unexplained points: statistical outlier removal
    # (Open3D, as the meshing does) first. Measured on tools/partial_bench.py's 16 scans (1 % outliers): without it the
    # verdict's explained fractions dropped by up to 0.08 and 11 of 16 were flagged, against 6 with it.
    kept = _inliers(points)
    scan_tree = scipy.spatial.cKDTree(scan_mesh.vertices)
    if normals is None:  # the scan mesh's normals are consistently oriented (outwards): carry them to the points
        _, nearest = scan_tree.query(points)
        normals = vertex_normals(scan_mesh.vertices, scan_mesh.faces)[nearest]
    # A mesh cut by a plane is no camera's view: what lies beyond its cut is not free space (on the plane-cut benchmark
    # the silhouette in the choice lost the one right front half, 4.6 -> 45.9; docs/partial.md, session 26).
    camera_view = camera_locations is not None or (scan_mesh.report.get("input") != "mesh" and ratio >= DESCRIPTOR_CHECK_MIN_RATIO)
    fit = fit_partial(basis, points[kept], np.asarray(normals)[kept], camera_locations, seed=cfg.seed, rig=rig,
                      camera_view=camera_view)
    fit.template_to_point = kept[fit.template_to_point]
    timings["partial_fit"] = time.perf_counter() - t
    timings.update({f"partial_fit.{k}": v for k, v in fit.timings.items()})

    t = time.perf_counter()
    deformed = fit.vertices
    figures = {**fit.figures, "articulated": rig is not None}
    figures.update(weights_figures)
    # The descriptor check's limit was measured with the human set on surfaces seen from one side (right fits of people
    # 0.05-0.18); on two-sided parts such as halves cut through the body's left-right axis (vector-area ratio 0.21-0.32)
    # right fits score up to 0.30, the unseen half's limbs following no data, so those are not judged by it.
    if figures.get("weights") == "human" and ratio >= DESCRIPTOR_CHECK_MIN_RATIO:
        figures["deformed_feature_cost"] = deformed_feature_cost(prepared, deformed, model, cfg)
    timings["deformed_features"] = time.perf_counter() - t
    completion = None
    # Point clouds only: on meshes cut by a plane (front and back halves, tools/partial_bench.py --cuts) the completion
    # made four of sixteen right fits wrong (flagged), and none better.
    # And not when the fit is already excellent (its deformed template's descriptors within COMPLETION_MIN_FEATURE_COST of
    # the template's): there the complete path's own error, about 3 at 5000 vertices, is the worse of the two.
    if (cfg.scan.partial_completion and scan_mesh.report.get("input") != "mesh"
            and (camera_locations is not None or ratio >= DESCRIPTOR_CHECK_MIN_RATIO)
            and not figures.get("deformed_feature_cost", np.inf) < COMPLETION_MIN_FEATURE_COST):
        t = time.perf_counter()
        say("completing the scan with the fitted template, then the complete path")
        completion = _completed_registration(points[kept], np.asarray(normals)[kept], fit, prepared, basis.faces,
                                             camera_locations, cfg, weights, model)
        timings["completion"] = time.perf_counter() - t
        timings["completion.feature_cost"] = completion[0].timings.get("feature_cost", 0.0)
    figures["completed"] = completion is not None

    t = time.perf_counter()
    observed, template_to_point, residuals = fit.observed, fit.template_to_point, fit.residuals
    completion_reasons = []
    if completion is not None:
        result_c, n_scan = completion
        # The deformation smoothed in the template's basis (Deep Shells' own stretches some edges where the scan and the
        # fitted template meet); each vertex's partner is its nearest scan point, as for the fit, and a vertex the
        # completed registration put on the template's own surface (the unseen part) has none.
        # Smoothed as a correction of the fit (whose limbs the articulated start may have turned far from the template's
        # rest pose, which the first eigenfunctions cannot express): the mass-weighted projection of the change.
        phi = basis.evecs[:, :COMPLETION_SMOOTH_K]
        change = result_c.deformed_template_vertices - fit.vertices
        deformed = fit.vertices + phi @ (phi.T @ (basis.mass[:, None] * change))
        if rig is not None:
            rise = (part_stretch(rig, basis.vertices, deformed, basis.faces)
                    - part_stretch(rig, basis.vertices, fit.vertices, basis.faces))
            folded = rise > COMPLETION_PART_STRETCH_RISE
            figures["completion_parts_kept_from_fit"] = [rig.names[g] for g in np.flatnonzero(folded)]
            if folded.any():
                keep = 1.0 - rig.weights[:, folded].sum(axis=1)
                deformed = fit.vertices + phi @ (phi.T @ (basis.mass[:, None] * change * keep[:, None]))
        residuals, nearest = scipy.spatial.cKDTree(points[kept]).query(deformed)
        template_to_point = kept[nearest]
        observed = (result_c.template_to_scan_point < n_scan) & (residuals < FROM_SCRATCH.explained_distance * basis.sqrt_area)
        figures["stretched_edge_fraction"] = stretched_edge_fraction(basis.vertices, deformed, basis.faces)
        figures["observed_fraction"] = float(observed.mean())
        figures.update({f"completed_{k}": v for k, v in result_c.quality.items()
                        if k in ("feature_cost", "feature_cost_ratio", "chirality", "torn_seam_length", "largest_stretched_region", "fitness")})
        completion_reasons = [f"on the completed scan: {reason}" for reason in result_c.quality["warnings"]]
    _, to_scan_vertex = scan_tree.query(deformed)
    _, to_template = scipy.spatial.cKDTree(deformed).query(scan_mesh.vertices)
    gap = np.linalg.norm(deformed - scan_mesh.vertices[to_scan_vertex], axis=1)
    scale = np.sqrt(Shape(scan_mesh.vertices, scan_mesh.faces).area)
    limit = 0.02 * scale
    inlier = (gap <= limit) & observed  # fitness: of the vertices with a partner on the scan
    qc = cfg.quality
    reasons = []
    if figures["explained_fraction"] < qc.min_explained_fraction:
        reasons.append(f"the deformed template explains only {100 * figures['explained_fraction']:.0f} % of the scan's points "
                       f"(need {100 * qc.min_explained_fraction:.0f} %): a wrong pose, or another object")
    # Limbs turned freely explain more of any reading of the view, so after an articulated start two basins lie closer by
    # their scores: there the margin must be wider (docs/partial.md, session 25: a body turned round passed at 6.6 %).
    min_margin = max(qc.min_partial_margin, ARTICULATED_MIN_PARTIAL_MARGIN) if rig is not None else qc.min_partial_margin
    if figures["partial_margin"] < min_margin:
        reasons.append(f"ambiguous pose on a partial scan: a fit from another pose explains the scan almost as well (score "
                       f"{100 * figures['partial_margin']:.1f} % lower, need {100 * min_margin:.0f} %): this view "
                       "cannot tell the two apart")
    if figures.get("deformed_feature_cost", 0.0) > qc.max_partial_feature_cost:
        reasons.append(f"the deformed template's descriptors disagree with the template's ({figures['deformed_feature_cost']:.2f} of "
                       f"chance, limit {qc.max_partial_feature_cost:.2f}): parts of the template were fitted onto other parts of "
                       "the scan")
    if figures["stretched_edge_fraction"] > qc.max_stretched_edges:
        reasons.append(f"the deformed template is torn: {100 * figures['stretched_edge_fraction']:.1f} % of its edges stretched "
                       f"or shrunk more than 2x (limit {100 * qc.max_stretched_edges:.1f} %)")
    reasons += [reason for reason in completion_reasons if reason not in reasons]
    verdict = RegistrationQuality(ok=not reasons, reasons=reasons, figures={**figures, "partial": True})
    registration = DeepShellsResult(
        correspondence_set=np.stack([np.arange(len(deformed)), to_scan_vertex], axis=1),
        inverse_correspondence_set=np.stack([np.arange(scan_mesh.n_vertices), to_template], axis=1),
        deformed_source_vertices=deformed, source_faces=basis.faces, fitness=float(inlier.sum() / max(observed.sum(), 1)),
        inlier_rmse=float(np.sqrt(np.mean(gap[inlier] ** 2))) if inlier.any() else 0.0, residuals=gap,
        confidence=observed.astype(np.float64), timings=dict(timings), max_correspondence_distance=float(limit),
        quality=verdict,
    )
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = fit.state.rotation, fit.state.translation
    quality = {
        "partial": True,
        "fitness": registration.fitness,
        "observed_fraction": figures["observed_fraction"],
        "residual_median": float(np.median(residuals[observed])) if observed.any() else float("nan"),
        "residual_median_over_sqrt_area": float(np.median(residuals[observed]) / scale) if observed.any() else float("nan"),
        "cycle_error_mean_over_sqrt_area": _observed_cycle_error(basis.vertices, to_scan_vertex, to_template, observed, basis.sqrt_area),
        "stretched_edge_fraction": figures["stretched_edge_fraction"],
        **{k: v for k, v in figures.items() if k not in ("stretched_edge_fraction", "observed_fraction")},
        "view_vector_area_ratio": ratio,
        "warnings": list(reasons),
        "verdict_ok": verdict.ok,
        "ok": verdict.ok,
    }
    timings["outputs"] = time.perf_counter() - t
    if not verdict.ok:
        logger.warning("partial registration flagged: %s", "; ".join(reasons))
    return ScanRegistrationResult(
        deformed_template_vertices=deformed, template_faces=basis.faces, template_to_scan_vertex=to_scan_vertex.astype(np.int64),
        template_to_scan_point=template_to_point, residuals=residuals, rigid_transform=transform, scan_mesh=scan_mesh,
        registration=registration, quality=quality, timings=timings, observed=observed,
    )


def _completed_registration(points: np.ndarray, normals: np.ndarray, fit, template: PreparedShape, faces: np.ndarray,
                            camera_locations, cfg: Config, weights, model=None) -> tuple[ScanRegistrationResult, int]:
    """The complete path on the scan completed by the partial fit (:mod:`ds_registration.scan.completion`), warm-started
    from the fit (each template vertex on the completed mesh's vertex nearest to it: the fit's basin, the descriptors'
    correspondences): ``(its result, the number of scan points)`` — the completed cloud's first points are the scan's.
    The completed mesh has the unified resolution (``remesh.target_vertices``; measured on the one-camera benchmark:
    8000 vertices gave the same errors, 2 s slower)."""
    cloud, cloud_normals, n_scan = completed_cloud(points, normals, fit.vertices, faces, camera_locations, seed=cfg.seed)
    mesh = mesh_point_cloud(cloud, cloud_normals, depth=COMPLETION_POISSON_DEPTH, density_quantile=cfg.scan.density_quantile,
                            target_vertices=cfg.remesh.target_vertices, seed=cfg.seed)
    _, start = scipy.spatial.cKDTree(mesh.vertices).query(fit.vertices)
    complete = cfg.replace(scan={"partial": "never"}, refinement={"k_max": min(COMPLETION_K_MAX, cfg.refinement.k_max)})
    complete = complete.replace(preprocess={"num_eigenpairs": min(cfg.preprocess.num_eigenpairs, eigenpairs_needed(complete) + 2)})
    result = register_scan_mesh(mesh, cloud, template, init_correspondence=start, config=complete, weights=weights)
    if model is not None:
        # The learned descriptors on the completed scan — a whole body, its seen part the subject's own surface — against
        # the template's, through the completed scan's map (the warm-started path reports no feature cost of its own).
        t = time.perf_counter()
        result.quality["feature_cost"] = input_feature_cost(template, prepared_input((mesh.vertices, mesh.faces), complete),
                                                            result.template_to_scan_vertex, model, complete)
        result.timings["feature_cost"] = time.perf_counter() - t
    return result, n_scan


def _inliers(points: np.ndarray, neighbours: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """Indices of the points Open3D's statistical outlier removal keeps (mean distance to the ``neighbours`` nearest
    within ``std_ratio`` standard deviations of the cloud's)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return np.asarray(kept, dtype=np.int64)


def _observed_cycle_error(template_vertices, to_scan, to_template, observed, sqrt_area) -> float:
    """Template -> scan mesh -> template on the observed vertices: mean distance over sqrt(area)."""
    if not observed.any():
        return float("nan")
    back = to_template[to_scan[observed]]
    return float(np.linalg.norm(template_vertices[back] - template_vertices[observed], axis=1).mean() / sqrt_area)


def _template_arrays(template: Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(template, PreparedShape):
        return np.asarray(template.input_vertices, dtype=np.float64), np.asarray(template.input_faces, dtype=np.int64)
    v, f = mesh_arrays(template)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def template_overlap(template_vertices: np.ndarray, scan_vertices: np.ndarray) -> float:
    """The fraction of the (aligned) template's vertices within 5 % of the scan's diagonal of a scan vertex."""
    extent = np.linalg.norm(scan_vertices.max(0) - scan_vertices.min(0))
    distance, _ = scipy.spatial.cKDTree(scan_vertices).query(template_vertices)
    return float(np.mean(distance < 0.05 * extent))


def _check_overlap(overlap: float, min_overlap: float) -> None:
    """Fail clearly when, after alignment, too little of the template lies near the scan."""
    if overlap < min_overlap:
        raise ScanError(
            f"the scan does not overlap the template: after rigid alignment only {overlap:.0%} of the template "
            f"lies within 5 % of the scan's size of it (need {min_overlap:.0%}); check units, the object, or pass known_pose"
        )
