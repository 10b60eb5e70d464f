"""Processing nodes: meshing, remeshing, rigid ICP, Deep Shells registration, tracking.

Each wraps one call of the core library (``ds_registration``); the method settings come from the
graph's ``method`` configuration, and a node's own parameters override the few that belong to it.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ds_registration.scan.meshing import ScanMesh

from .messages import MeshMsg, PointCloudMsg, RegistrationMsg
from .node import Node, register

logger = logging.getLogger(__name__)


def _expect(node: Node, message: Any, kind: type) -> None:
    if not isinstance(message, kind):
        raise node.error(f"expects {kind.__name__} messages, got {type(message).__name__} (check the graph's topics)")


def load_template(node: Node, value: str):
    """``embedded`` = the shipped CC0 human; otherwise a mesh file (path relative to the graph)."""
    if value in ("", "embedded"):
        from ds_registration.assets.template import load_human_template

        t = load_human_template()
        return np.asarray(t.vertices, dtype=np.float64), np.asarray(t.faces, dtype=np.int64)
    from ds_registration.geometry.io import read_mesh

    path = node.context.path(value)
    if not path.is_file():
        raise node.error(f"template mesh {path} does not exist")
    return read_mesh(path)


def load_weights_param(node: Node, value: str):
    """``auto`` (the default: chosen per registration by the shapes, ``matching.domains``), ``shipped`` = the
    package's trained human weights, ``animals``, ``none`` = untrained features, else a path."""
    from ds_registration.matching.weights import WeightsError, weights_option

    try:
        return weights_option(value, node.context.base_dir)
    except WeightsError as exc:
        raise node.error(str(exc)) from exc


def frame_error(ground_truth: np.ndarray | None, deformed: np.ndarray, matched: np.ndarray,
                faces: np.ndarray | None = None) -> dict | None:
    """Errors against a generated recording's ground truth (template vertex positions), in its units;
    with the template's ``faces`` also ``deformed_template_over_sqrt_area_x100`` (mean distance over the
    square root of the true surface's area, ×100)."""
    if ground_truth is None:
        return None
    gt = np.asarray(ground_truth, dtype=np.float64)
    if gt.shape != deformed.shape:
        raise ValueError(f"ground truth has shape {gt.shape}, the template {deformed.shape}")
    corr = np.linalg.norm(matched - gt, axis=1)
    dense = np.linalg.norm(deformed - gt, axis=1)
    out = {"correspondence_mean": float(corr.mean()), "correspondence_median": float(np.median(corr)),
           "deformed_template_mean": float(dense.mean()), "deformed_template_p95": float(np.percentile(dense, 95))}
    if faces is not None:
        from ds_registration.geometry.shape import Shape

        out["deformed_template_over_sqrt_area_x100"] = float(100.0 * dense.mean() / np.sqrt(Shape(gt, np.asarray(faces)).area))
    return out


@register("meshing")
class Meshing(Node):
    """Point cloud → Poisson mesh, cleaned and remeshed to ``target_vertices`` (default ``scan.mesh_vertices``, as
    ``register`` meshes a scan; :func:`ds_registration.scan.meshing.mesh_point_cloud`, the ``scan`` section of the method)."""

    PARAMS = {"target_vertices": 0, "poisson_depth": 0}

    def process(self, message):
        from ds_registration.scan.meshing import mesh_point_cloud

        _expect(self, message, PointCloudMsg)
        sc = self.method.scan
        t = time.perf_counter()
        mesh = mesh_point_cloud(
            message.points, message.normals, depth=self.params["poisson_depth"] or sc.poisson_depth,
            density_quantile=sc.density_quantile, camera_locations=message.camera_locations,
            target_vertices=self.params["target_vertices"] or sc.mesh_vertices, seed=self.method.seed,
        )
        return MeshMsg(message.header, mesh.vertices, mesh.faces, message.points, message.ground_truth,
                       {"seconds": {"meshing": time.perf_counter() - t}})


@register("support_planes")
class SupportPlanes(Node):
    """Point cloud → the same cloud without its support planes: the floor, walls, a table — planes far flatter than
    the ``template`` (:func:`ds_registration.scan.background.find_support_planes`). Put it before ``meshing`` or
    ``tracking``; later nodes see (and index) the remaining points."""

    PARAMS = {"template": "embedded"}

    def setup(self, context):
        from ds_registration.scan.background import largest_flat_area

        super().setup(context)
        self.template_vertices, self.template_faces = load_template(self, self.params["template"])
        self.template_flat = largest_flat_area(self.template_vertices, self.template_faces, seed=self.method.seed)

    def process(self, message):
        from ds_registration.scan.background import without_support_planes

        _expect(self, message, PointCloudMsg)
        points, normals, cameras, _, planes = without_support_planes(
            message.points, message.normals, message.camera_locations, self.template_vertices, self.template_faces,
            seed=self.method.seed, template_flat=self.template_flat)
        return PointCloudMsg(message.header, points, normals, cameras, message.ground_truth) if planes else message


@register("remesh")
class Remesh(Node):
    """Mesh → the same surface remeshed to ``target_vertices`` (:func:`ds_registration.geometry.remesh.remesh`)."""

    PARAMS = {"target_vertices": 0}

    def process(self, message):
        from ds_registration.geometry.remesh import remesh

        _expect(self, message, MeshMsg)
        t = time.perf_counter()
        v, f = remesh(message.vertices, message.faces, self.params["target_vertices"] or self.method.remesh.target_vertices,
                      seed=self.method.seed)
        info = {**message.info, "seconds": {**message.info.get("seconds", {}), "remesh": time.perf_counter() - t}}
        return MeshMsg(message.header, v, f, message.points, message.ground_truth, info)


@register("rigid_icp")
class RigidICP(Node):
    """Rigid template → scan pose (FPFH + RANSAC, then point-to-plane ICP), passed on in
    ``info["rigid_transform"]`` for the registration node."""

    PARAMS = {"template": "embedded", "method": "ransac"}

    def setup(self, context):
        super().setup(context)
        self.template_vertices, _ = load_template(self, self.params["template"])

    def process(self, message):
        from ds_registration.scan.prealign import rigid_prealign

        _expect(self, message, MeshMsg)
        t = time.perf_counter()
        transform, info = rigid_prealign(self.template_vertices, message.vertices, method=self.params["method"], seed=self.method.seed)
        seconds = {**message.info.get("seconds", {}), "rigid_icp": time.perf_counter() - t}
        return MeshMsg(message.header, message.vertices, message.faces, message.points, message.ground_truth,
                       {**message.info, "rigid_transform": transform, "rigid_fitness": info.get("fitness"), "seconds": seconds})


def _registration_msg(message: MeshMsg, result, mode: str, extra_timings: dict) -> RegistrationMsg:
    matched = result.scan_mesh.vertices[result.template_to_scan_vertex]
    quality = {k: v for k, v in result.quality.items()}
    timings = {**message.info.get("seconds", {}), **result.timings, **extra_timings}
    return RegistrationMsg(
        header=message.header, deformed_template_vertices=result.deformed_template_vertices,
        template_faces=result.template_faces, template_to_scan_vertex=result.template_to_scan_vertex,
        scan_vertices=result.scan_mesh.vertices, scan_faces=result.scan_mesh.faces, quality=quality, timings=timings,
        mode=mode, rigid_transform=result.rigid_transform,
        error=frame_error(message.ground_truth, result.deformed_template_vertices, matched, result.template_faces),
    )


def _scan_mesh(message: MeshMsg) -> ScanMesh:
    return ScanMesh(message.vertices, message.faces, np.ones(len(message.vertices)), {"input": "mesh"})


@register("deep_shells")
class DeepShells(Node):
    """Template → scan mesh, every frame on its own (:func:`ds_registration.scan.pipeline.register_scan_mesh`).
    Uses the pose of an upstream ``rigid_icp`` node when present, else runs the rigid step itself."""

    PARAMS = {"template": "embedded", "weights": "auto"}

    def setup(self, context):
        super().setup(context)
        from ds_registration.geometry.preprocess import preprocess

        self.template = preprocess(load_template(self, self.params["template"]), self.method, cache=self.method.cache.enabled)
        self.weights = load_weights_param(self, self.params["weights"])

    def process(self, message):
        from ds_registration.scan.pipeline import register_scan_mesh

        _expect(self, message, MeshMsg)
        cfg = self.method
        pose = message.info.get("rigid_transform")
        if pose is not None:
            cfg = cfg.replace(scan={"prealign": "none"})
        t = time.perf_counter()
        result = register_scan_mesh(_scan_mesh(message), message.points, self.template, known_pose=pose, config=cfg, weights=self.weights)
        return _registration_msg(message, result, "scratch", {"registration": time.perf_counter() - t})


@register("tracking")
class Tracking(Node):
    """Deformable tracking (:class:`ds_registration.tracking.tracker.DeformableTracker`): frame 0 from scratch,
    then warm starts from the previous frame, quality gates, automatic re-initialisation.

    Point clouds in (``PointCloudMsg``, straight from a source): the warm path — the template deformed
    in its own spectral basis onto the points, no meshing (``correspondences`` index the frame's points;
    ``scan_mesh.ply`` holds the points). Meshes in (``MeshMsg``, after a ``meshing`` node): the earlier
    warm start on the scan mesh. On a resumed run the previous frame's result is read back from the
    run's frame store."""

    PARAMS = {"template": "embedded", "weights": "auto", "warm_start": True, "reinit_every": -1}

    def setup(self, context):
        super().setup(context)
        from ds_registration.tracking.tracker import DeformableTracker

        overrides = {"warm_start": self.params["warm_start"]}
        if self.params["reinit_every"] >= 0:
            overrides["reinit_every"] = self.params["reinit_every"]
        cfg = self.method.replace(tracking=overrides)
        self.tracker = DeformableTracker(load_template(self, self.params["template"]), cfg,
                                         load_weights_param(self, self.params["weights"]))

    def process(self, message):
        from .store import FrameStore

        if not isinstance(message, (PointCloudMsg, MeshMsg)):
            raise self.error(f"expects PointCloudMsg or MeshMsg messages, got {type(message).__name__} (check the graph's topics)")
        i = message.header.frame
        if self.tracker.previous_index != i - 1 and (i - 1) in self.context.completed:
            self.tracker.restore(i - 1, FrameStore(self.context.output_dir).deformed_template(i - 1))
            logger.info("tracking resumes at frame %d from the stored frame %d", i, i - 1)
        elif self.tracker.previous_index is not None and self.tracker.previous_index != i - 1:
            logger.warning("frame %d follows frame %d: a frame is missing, registering from scratch", i, self.tracker.previous_index)
            self.tracker.reset()
        if isinstance(message, MeshMsg):
            tracked = self.tracker.track(_scan_mesh(message), message.points, i)
            msg = _registration_msg(message, tracked.result, tracked.mode, {"registration": tracked.seconds})
        else:
            tracked = self.tracker.track(message.points, index=i, normals=message.normals, camera_locations=message.camera_locations)
            msg = _point_registration_msg(message, tracked, self.tracker.template_faces)
        msg.quality["tracking_ok"] = tracked.quality_ok
        msg.quality["attempts"] = tracked.attempts
        return msg


def _point_registration_msg(message: PointCloudMsg, tracked, template_faces: np.ndarray) -> RegistrationMsg:
    """A tracked point-cloud frame as a registration message: the ``scan`` is the frame's points (no faces)."""
    points = message.points
    matched = points[tracked.template_to_point]
    timings = {**tracked.timings, "registration": tracked.seconds}
    return RegistrationMsg(
        header=message.header, deformed_template_vertices=tracked.deformed_template_vertices,
        template_faces=np.asarray(template_faces, dtype=np.int64), template_to_scan_vertex=tracked.template_to_point,
        scan_vertices=points, scan_faces=np.zeros((0, 3), dtype=np.int64), quality=dict(tracked.quality), timings=timings,
        mode=tracked.mode, rigid_transform=_rigid_of(tracked),
        error=frame_error(message.ground_truth, tracked.deformed_template_vertices, matched, template_faces),
    )


def _rigid_of(tracked) -> np.ndarray | None:
    return None if tracked.result is None else tracked.result.rigid_transform
