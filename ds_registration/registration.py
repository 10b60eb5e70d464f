"""Non-rigid registration with Deep Shells, shaped like ``open3d.pipelines.registration.registration_icp``.

    import open3d as o3d, ds_registration as dsr
    result = dsr.registration_deep_shells(source_mesh, target_mesh)
    result.correspondence_set      # (n_source, 2) int64 [source vertex, target vertex]
    result.deformed_source_mesh()  # the source deformed onto the target, in the target's units
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import scipy.spatial
import torch

from . import features as _features
from .weights import load_weights
from .config import Config, load_config
from .preprocess import PreparedShape, preprocess
from .shells import SpectralShape, ot_shells, refine_hard, refinement_schedule, smooth_source, smooth_target
from .sinkhorn import flush_denormals, sinkhorn, squared_distances

logger = logging.getLogger(__name__)

__all__ = ["DeepShellsResult", "registration_deep_shells", "farthest_point_sampling", "weighted_kabsch"]


@dataclasses.dataclass
class DeepShellsResult:
    """The outcome of :func:`registration_deep_shells`. Indices refer to the caller's input vertices.

    Attributes
    ----------
    correspondence_set : (n_source, 2) int64
        ``[source_vertex, target_vertex]`` for every source vertex (as Open3D's ``correspondence_set``).
    inverse_correspondence_set : (n_target, 2) int64
        ``[target_vertex, source_vertex]`` for every target vertex.
    deformed_source_vertices : (n_source, 3) float64
        The source deformed onto the target, in the target's input units.
    source_faces : (m, 3) int64
        Faces of the source (for :meth:`deformed_source_mesh`).
    fitness : float
        Fraction of source vertices whose deformed position lies within ``max_correspondence_distance``
        of their corresponding target vertex.
    inlier_rmse : float
        RMS of those distances over the inliers (target units).
    residuals : (n_source,) float64
        Distance from each deformed source vertex to its corresponding target vertex (target units).
    confidence : (n_source,) float64 in [0, 1]
        How distinct each match is among its target neighbourhood in the final product embedding
        (a soft assignment); 0 for vertices dropped by cleaning (matched through a kept neighbour).
    timings : dict
        Seconds per stage.
    """

    correspondence_set: np.ndarray
    inverse_correspondence_set: np.ndarray
    deformed_source_vertices: np.ndarray
    source_faces: np.ndarray
    fitness: float
    inlier_rmse: float
    residuals: np.ndarray
    confidence: np.ndarray
    timings: dict
    max_correspondence_distance: float

    @property
    def source_to_target(self) -> np.ndarray:
        """(n_source,) target vertex of each source vertex."""
        return self.correspondence_set[:, 1]

    @property
    def target_to_source(self) -> np.ndarray:
        """(n_target,) source vertex of each target vertex."""
        return self.inverse_correspondence_set[:, 1]

    def transfer_to_target(self, values: np.ndarray) -> np.ndarray:
        """Carry per-source-vertex data (labels, colours, ...) to every target vertex along the map."""
        values = np.asarray(values)
        if values.shape[0] != self.correspondence_set.shape[0]:
            raise ValueError(f"expected one value per source vertex ({self.correspondence_set.shape[0]}), got {values.shape[0]}")
        return values[self.target_to_source]

    def transfer_to_source(self, values: np.ndarray) -> np.ndarray:
        """Carry per-target-vertex data to every source vertex along the map."""
        values = np.asarray(values)
        if values.shape[0] != self.inverse_correspondence_set.shape[0]:
            raise ValueError(f"expected one value per target vertex ({self.inverse_correspondence_set.shape[0]}), got {values.shape[0]}")
        return values[self.source_to_target]

    def transfer_landmarks_to_target(self, source_indices) -> np.ndarray:
        """Target vertex indices of the given source landmark vertices."""
        return self.source_to_target[np.asarray(source_indices, dtype=np.int64)]

    def deformed_source_mesh(self):
        """The deformed source as an ``open3d.geometry.TriangleMesh`` (target units)."""
        from .shape import Shape

        return Shape(self.deformed_source_vertices, self.source_faces).to_open3d()

    def __repr__(self) -> str:
        return (
            f"DeepShellsResult(source vertices={len(self.correspondence_set)}, target vertices="
            f"{len(self.inverse_correspondence_set)}, fitness={self.fitness:.4f}, inlier_rmse={self.inlier_rmse:.4g}, "
            f"seconds={sum(self.timings.values()):.2f})"
        )


def farthest_point_sampling(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices of ``count`` points chosen greedily, each the farthest from those already chosen.

    Open3D's C++ implementation (13× faster than a numpy loop at 5k points), started at point
    ``seed mod n``; the chosen points are mapped back to indices exactly (they are input points).
    """
    import open3d as o3d

    n = points.shape[0]
    if count >= n:
        return np.arange(n)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(points, dtype=np.float64)))
    chosen = np.asarray(cloud.farthest_point_down_sample(count, start_index=int(seed) % n).points)
    return scipy.spatial.cKDTree(points).query(chosen)[1].astype(np.int64)


def _spectral_shape(prepared: PreparedShape, k: int, max_points: int, seed: int) -> SpectralShape:
    dtype = torch.float32
    shape = SpectralShape(
        vertices=torch.tensor(prepared.vertices, dtype=dtype),
        evecs=torch.as_tensor(prepared.evecs[:, :k], dtype=dtype),
        evals=torch.as_tensor(prepared.evals[:k], dtype=dtype),
        mass=torch.as_tensor(prepared.mass, dtype=dtype),
        faces=torch.tensor(prepared.shape.faces, dtype=torch.long),
    )
    if prepared.n_vertices > max_points:
        sample = farthest_point_sampling(prepared.vertices, max_points, seed)
        # Each sample carries the area of the vertices nearest to it, so marginals stay area-true.
        _, owner = scipy.spatial.cKDTree(prepared.vertices[sample]).query(prepared.vertices)
        weights = np.bincount(owner, weights=prepared.mass, minlength=max_points)
        shape.sample = torch.as_tensor(sample, dtype=torch.long)
        shape.sample_weights = torch.as_tensor(weights, dtype=dtype)
    return shape


def _features_for(prepared: PreparedShape, config: Config, model) -> np.ndarray:
    fc = config.features
    k = fc.num_eigenpairs
    if model is not None:
        with torch.no_grad():
            out = model(
                torch.as_tensor(prepared.shot, dtype=torch.float32),
                torch.as_tensor(prepared.evals[:k], dtype=torch.float32),
                torch.as_tensor(prepared.evecs[:, :k], dtype=torch.float32),
                torch.as_tensor(prepared.mass, dtype=torch.float32),
            )
        return out.numpy()
    if fc.untrained == "shot":
        return prepared.shot
    if fc.untrained == "wks":
        return _features.wave_kernel_signature(prepared.evals[:k], prepared.evecs[:, :k])
    return _features.spectral_lowpass(prepared.shot, prepared.evecs[:, :k], prepared.mass)


def adapt_features(model, source: PreparedShape, target: PreparedShape, config: Config):
    r"""Test-time adaptation: ``config.adaptation.steps`` Adam steps of the unsupervised training loss
    (:func:`ds_registration.training.pair_loss`, mean OT-shells energy) on this pair, both directions
    alternating; no labels. Returns an adapted copy; ``model`` is left unchanged. Without a model the
    adaptation starts from the untrained features (:meth:`SpectralConvFeatures.init_lowpass` with the
    pair's own principal directions)."""
    import copy

    from .training import lowpass_principal_directions, pair_loss

    ac, fc = config.adaptation, config.features
    if model is None:
        model = _features.SpectralConvFeatures(352, fc.out_channels, fc.num_cosines, fc.frequency_range, fc.nonlinearity)
        model.init_lowpass(lowpass_principal_directions([source, target], fc.out_channels, fc.num_eigenpairs))
    else:
        model = copy.deepcopy(model)
    optimiser = torch.optim.Adam(model.parameters(), lr=ac.learning_rate)
    rng = np.random.default_rng([config.seed, 1])
    losses = []
    with torch.enable_grad():
        for step in range(ac.steps):
            optimiser.zero_grad()
            x, y = (source, target) if step % 2 == 0 else (target, source)
            loss = pair_loss(model, x, y, config, rng, ac.samples)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
    logger.debug("test-time adaptation losses %s", losses)
    return model.eval()


def _initial_cost(fx, fy, x: SpectralShape, y: SpectralShape, xyz_weight: float, k: int) -> torch.Tensor:
    r"""Cost of the initial matching: :math:`D/\bar D` of the features, plus ``xyz_weight`` times the
    same for the coarse (k-smoothed) geometry, which presumes roughly aligned poses and breaks the
    intrinsic symmetries that descriptors alone cannot."""
    ix, iy = x.idx(), y.idx()
    cost = squared_distances(torch.as_tensor(fx, dtype=torch.float32)[ix], torch.as_tensor(fy, dtype=torch.float32)[iy])
    cost.div_(cost.mean().clamp_min(1e-30))  # in place: at 5k × 5k every copy is 100 MB
    if xyz_weight > 0:
        geo = squared_distances(smooth_source(x, k)[ix], smooth_target(y, k)[iy])
        cost.add_(geo.mul_(xyz_weight / geo.mean().clamp_min(1e-30)))
        del geo
    return cost


def _select_init_weight(fx, fy, xs: SpectralShape, ys: SpectralShape, config: Config) -> tuple[float, list[float]]:
    """Pick the initialisation whose OT-shells energy at the end of the training schedule is lowest.

    Each candidate weight of the geometric term is run through the full differentiable schedule on
    a farthest-point subsample (cheap); a wrong initialisation (a flipped or misaligned start) ends
    in a visibly higher energy. Returns (chosen weight, energies).
    """
    mc = config.matching
    weights = list(mc.init_xyz_weights)
    if len(weights) == 1:
        return weights[0], []
    area = mc.marginals == "area"
    energies = []
    for w in weights:
        cost = _initial_cost(fx, fy, xs, ys, w, mc.schedule[0])
        plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, xs.weights(area), ys.weights(area))
        ot = ot_shells(
            xs, ys, plan, mc.schedule, sigma=mc.sigma, iterations=mc.sinkhorn_iterations, area_marginals=area,
            fac_spec=mc.fac_spec, fac_norm=mc.fac_norm, ridge=mc.ridge,
        )
        energies.append(float(ot.energies[-1]))
    best = int(np.argmin(energies))
    logger.debug("initialisation energies %s for xyz weights %s", energies, weights)
    return weights[best], energies


def weighted_kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""The rotation R and translation t minimising :math:`\sum_i w_i \lVert R s_i + t - q_i\rVert^2`.

    Kabsch (1976) / Umeyama (1991), without scaling, reflections excluded.
    """
    w = weights / weights.sum()
    mu_s, mu_t = w @ source, w @ target
    cov = ((target - mu_t) * w[:, None]).T @ (source - mu_s)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    return rotation, mu_t - rotation @ mu_s


def _rigid_alignment(fx, fy, x: SpectralShape, y: SpectralShape, config: Config, rounds: int = 6):
    """Rigidly align X to Y from the feature soft map, then refine with features plus geometry.

    A weighted Procrustes fit to the soft correspondence (the barycentric targets of every source
    point), repeated with the geometric term switched on: feature-guided ICP. Returns (R, t).
    """
    ix, iy = x.idx(), y.idx()
    mc = config.matching
    area = mc.marginals == "area"
    a, b = x.weights(area), y.weights(area)
    feat = _initial_cost(fx, fy, x, y, 0.0, 0)
    src = x.vertices[ix].double().numpy()
    tgt = y.vertices[iy]
    rotation, translation = np.eye(3), np.zeros(3)
    for r in range(rounds):
        cost = feat
        if r > 0:
            moved = torch.as_tensor(src @ rotation.T + translation, dtype=torch.float32)
            geo = squared_distances(moved, tgt)
            cost = feat + max(max(mc.init_xyz_weights), 1.0) * geo / geo.mean().clamp_min(1e-30)
        plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, a, b)
        soft_targets = plan.rows(tgt).double().numpy()
        rotation, translation = weighted_kabsch(src, soft_targets, a.double().numpy())
    return rotation, translation


def _to_prepared(obj: Any, config: Config) -> PreparedShape:
    if isinstance(obj, PreparedShape):
        return obj
    return preprocess(obj, config, cache=config.cache.enabled)


@dataclasses.dataclass
class _Carry:
    """How a remeshed stand-in speaks for the caller's vertices: nearest stand-in vertex, the
    barycentric position on the stand-in surface, and which input vertices cleaning kept."""

    nearest: np.ndarray  # (n_input,)
    corners: np.ndarray  # (n_input, 3)
    weights: np.ndarray  # (n_input, 3)
    kept: np.ndarray  # (n_input,) bool


def _regularised(obj: Any, config: Config):
    """An irregularly sampled input is remeshed to the unified resolution (SHOT and the marginals
    depend on vertex density); returns (what to match, input (V, F), map input vertex -> remeshed
    vertex) — the last two None when the input is used as it is."""
    rc = config.remesh
    if not rc.irregular_inputs or isinstance(obj, PreparedShape):
        return obj, None, None
    from .remesh import remesh, sampling_irregularity, surface_barycentric, transfer_map
    from .shape import as_shape, mesh_arrays

    vertices, faces = (np.asarray(a) for a in mesh_arrays(obj))
    shape, report = as_shape((vertices, faces), on_components=config.preprocess.on_components)
    irregularity = sampling_irregularity(shape.vertices, shape.faces)
    if irregularity <= rc.anisotropy_threshold:
        return obj, None, None
    logger.info("input sampling is irregular (area ratio %.1f > %.1f): remeshing to %d vertices", irregularity, rc.anisotropy_threshold, rc.target_vertices)
    rv, rf = remesh(shape.vertices, shape.faces, rc.target_vertices, seed=config.seed)
    vertices = np.asarray(vertices, dtype=np.float64)
    kept = np.zeros(len(vertices), dtype=bool)
    kept[report.vertex_map] = True
    carry = _Carry(transfer_map(vertices, rv, rf), *surface_barycentric(vertices, rv, rf), kept)
    return (rv, rf), (vertices, np.asarray(faces, dtype=np.int64)), carry


def _carry_back(result: DeepShellsResult, matched_target_vertices, source_input, source_carry, target_input, target_carry, max_distance) -> DeepShellsResult:
    """Express a result computed on remeshed stand-ins in the caller's original vertices.

    ``*_input`` is the caller's (V, F) and ``*_carry`` how the stand-in represents it (None when that
    side was matched as given). Deformed positions are interpolated barycentrically over the stand-in
    surface (so the deformed mesh keeps its shape); matches and confidence come from the nearest
    stand-in vertex (confidence 0 for vertices cleaning dropped); each original target vertex takes
    the source vertex whose deformed position is nearest.
    """
    s2t, deformed, confidence, faces = result.source_to_target, result.deformed_source_vertices, result.confidence, result.source_faces
    if source_carry is not None:
        sc = source_carry
        s2t = s2t[sc.nearest]
        deformed = np.einsum("nj,njk->nk", sc.weights, deformed[sc.corners])
        confidence = np.where(sc.kept, confidence[sc.nearest], 0.0)
        faces = source_input[1]
    target_vertices = np.asarray(matched_target_vertices, dtype=np.float64)
    if target_carry is not None:
        # Matches go to the nearest original target vertex that cleaning kept (never a stray one).
        kept_idx = np.flatnonzero(target_carry.kept)
        s2t = kept_idx[scipy.spatial.cKDTree(target_input[0][kept_idx]).query(target_vertices)[1]][s2t]
        target_vertices = target_input[0]
    t2s = scipy.spatial.cKDTree(deformed).query(target_vertices)[1]
    residuals = np.linalg.norm(deformed - target_vertices[s2t], axis=1)
    threshold = result.max_correspondence_distance if max_distance is None else max_distance
    inliers = residuals <= threshold
    return dataclasses.replace(
        result,
        correspondence_set=np.stack([np.arange(len(s2t)), s2t], axis=1).astype(np.int64),
        inverse_correspondence_set=np.stack([np.arange(len(t2s)), t2s], axis=1).astype(np.int64),
        deformed_source_vertices=deformed,
        source_faces=faces,
        residuals=residuals,
        confidence=confidence,
        fitness=float(inliers.mean()),
        inlier_rmse=float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else 0.0,
    )


def registration_deep_shells(
    source: Any,
    target: Any,
    max_correspondence_distance: float | None = None,
    config: Any = None,
    weights: Any = None,
    init: np.ndarray | None = None,
    init_correspondence: np.ndarray | None = None,
) -> DeepShellsResult:
    r"""Register ``source`` onto ``target`` non-rigidly with Deep Shells (Eisenberger et al., NeurIPS 2020).

    Pipeline (METHOD.md §2–5): per-shape preprocessing (cached); features — the learned spectral
    convolution when ``weights`` is given, else the axiomatic features of ``config.features.untrained``;
    an initial soft correspondence by Sinkhorn on feature distances; the OT smooth-shells levels of
    ``config.matching.test_schedule``; nearest-neighbour hand-over to full resolution; hard-assignment
    smooth shells up to ``config.refinement.k_max``. With ``config.remesh.irregular_inputs``, an
    irregularly sampled input is remeshed internally and the result carried back to its vertices.

    Parameters
    ----------
    source, target : open3d.geometry.TriangleMesh, trimesh.Trimesh, (V, F) pair, Shape or PreparedShape
    max_correspondence_distance : float, optional
        Inlier threshold for ``fitness``/``inlier_rmse``, in the target's units; default 2 % of
        :math:`\sqrt{\mathrm{area}(Y)}`.
    config : Config, mapping, YAML path or None
    weights : path, SpectralConvFeatures or None
        Trained feature weights (``torch.load(..., weights_only=True)``); ``None`` = untrained mode.
    init : (4, 4) array, optional
        Rigid pose of the source relative to the target (source units → target units), as Open3D's
        ``init``: the matching sees the source in this pose. Because preprocessing is invariant to rigid
        motions, a source given as a :class:`PreparedShape` is not prepared again for a new pose.
    init_correspondence : (n_source,) int array, optional
        A warm start: a target vertex for every source vertex (input indices), e.g. the previous
        frame's result in tracking. The feature matching and OT stages are skipped; the source is
        placed by the weighted Procrustes fit of these pairs and the hard refinement starts from them.

    Returns
    -------
    DeepShellsResult
    """
    cfg = load_config(config)
    with flush_denormals():
        return _register_regularised(source, target, max_correspondence_distance, cfg, weights, init, init_correspondence)


def _register_regularised(source, target, max_correspondence_distance, cfg: Config, weights, init=None, init_correspondence=None) -> DeepShellsResult:
    t = time.perf_counter()
    src, tgt = _regularised(source, cfg), _regularised(target, cfg)
    remesh_seconds = time.perf_counter() - t
    if init_correspondence is not None and (src[2] is not None or tgt[2] is not None):
        raise ValueError("init_correspondence cannot be combined with remesh.irregular_inputs on irregular inputs")
    result = _register(src[0], tgt[0], max_correspondence_distance, cfg, weights, init, init_correspondence)
    if src[2] is None and tgt[2] is None:
        return result
    from .shape import mesh_arrays

    matched = tgt[0].input_vertices if isinstance(tgt[0], PreparedShape) else mesh_arrays(tgt[0])[0]
    result = _carry_back(result, matched, src[1], src[2], tgt[1], tgt[2], max_correspondence_distance)
    result.timings["remesh_irregular"] = remesh_seconds
    return result


def _register(source: Any, target: Any, max_correspondence_distance: float | None, cfg: Config, weights: Any,
              init=None, init_correspondence=None) -> DeepShellsResult:
    """The pipeline on inputs used as they are (see :func:`registration_deep_shells`)."""
    timings: dict[str, float] = {}
    torch.manual_seed(cfg.seed)
    t = time.perf_counter()
    px, py = _to_prepared(source, cfg), _to_prepared(target, cfg)
    timings["preprocess"] = time.perf_counter() - t

    model = None
    if weights is not None:
        model = weights if isinstance(weights, _features.SpectralConvFeatures) else load_weights(
            weights, expected={"in_channels": 352, "out_channels": cfg.features.out_channels}
        )
    if cfg.adaptation.steps > 0:
        t = time.perf_counter()
        model = adapt_features(model, px, py, cfg)
        timings["adaptation"] = time.perf_counter() - t
    if init_correspondence is not None:
        return _register_warm(px, py, init_correspondence, max_correspondence_distance, cfg, timings, model)
    t = time.perf_counter()
    fx, fy = _features_for(px, cfg, model), _features_for(py, cfg, model)
    timings["features"] = time.perf_counter() - t

    mc, rc = cfg.matching, cfg.refinement
    k_needed = max(rc.k_max + 8 if rc.enabled else 0, max(mc.test_schedule) + 8, cfg.features.num_eigenpairs)
    for name, prepared in (("source", px), ("target", py)):
        if prepared.evecs.shape[1] < k_needed:
            raise ValueError(
                f"the {name} was prepared with {prepared.evecs.shape[1]} eigenpairs; this configuration needs "
                f"{k_needed} (refinement.k_max + 8, features.num_eigenpairs): prepare it with the same config"
            )
    x = _spectral_shape(px, k_needed, mc.max_points, cfg.seed)
    y = _spectral_shape(py, k_needed, mc.max_points, cfg.seed + 1)
    area = mc.marginals == "area"

    # Global decisions (rigid pose, which initialisation) are taken on a farthest-point subsample.
    t = time.perf_counter()
    k_select = max(mc.schedule) + 8
    xs = _spectral_shape(px, k_select, mc.selection_points, cfg.seed)
    ys = _spectral_shape(py, k_select, mc.selection_points, cfg.seed + 1)
    rotation, translation = np.eye(3), np.zeros(3)
    if init is not None:
        # Both shapes are centred on their vertex mean before scaling, so a rigid pose of the input is
        # the same rotation of the normalised source, with no translation.
        rotation = _check_pose(init)[:3, :3]
        for shape in (x, xs):
            shape.vertices = torch.as_tensor(shape.vertices.double().numpy() @ rotation.T, dtype=shape.vertices.dtype)
    with torch.no_grad():
        if mc.rigid_alignment == "features":
            r, translation = _rigid_alignment(fx, fy, xs, ys, cfg)
            for shape in (x, xs):
                shape.vertices = torch.as_tensor(shape.vertices.double().numpy() @ r.T + translation, dtype=shape.vertices.dtype)
            rotation = r @ rotation
            timings["rigid_alignment"] = time.perf_counter() - t
            t = time.perf_counter()
        xyz_weight, _ = _select_init_weight(fx, fy, xs, ys, cfg)
        timings["init_selection"] = time.perf_counter() - t
        t = time.perf_counter()
        cost = _initial_cost(fx, fy, x, y, xyz_weight, mc.schedule[0])
        plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, x.weights(area), y.weights(area))
        del cost
    return _shells_from_plan(px, py, x, y, plan, cfg, timings, rotation, translation, max_correspondence_distance, t)


def _shells_from_plan(px, py, x: SpectralShape, y: SpectralShape, plan, cfg: Config, timings: dict, rotation, translation,
                      max_distance, t: float) -> DeepShellsResult:
    """From the initial plan on: the OT shells, the hand-over, the hard refinement, the result."""
    mc, rc = cfg.matching, cfg.refinement
    area = mc.marginals == "area"
    with torch.no_grad():
        ot = ot_shells(
            x, y, plan, mc.test_schedule, sigma=mc.sigma, iterations=mc.sinkhorn_iterations, area_marginals=area,
            fac_spec=mc.fac_spec, fac_norm=mc.fac_norm, ridge=mc.ridge,
        )
    del plan
    timings["ot_shells"] = time.perf_counter() - t

    t = time.perf_counter()
    map_xy, map_yx = _hand_over(x, y, ot, mc)
    schedule = refinement_schedule(rc.k_min, rc.k_max, rc.levels) if rc.enabled else [ot.k]
    refined = refine_hard(
        x, y, map_xy, map_yx, schedule, fac_spec=rc.fac_spec, fac_norm=rc.fac_norm, ridge=mc.ridge,
        area_weights=area, exact_search_max_k=rc.exact_search_max_k, local_candidates=rc.local_candidates,
    )
    timings["refinement"] = time.perf_counter() - t

    t = time.perf_counter()
    result = _assemble(px, py, refined, max_distance, timings, rotation, translation)
    timings["assemble"] = time.perf_counter() - t
    logger.info("%r", result)
    return result


def _check_pose(pose) -> np.ndarray:
    m = np.asarray(pose, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"init must be a finite 4x4 rigid transform, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError("init must be a rigid transform (a rotation without scaling or reflection)")
    return m


def _register_warm(px: PreparedShape, py: PreparedShape, init_correspondence, max_distance, cfg: Config, timings: dict,
                   model=None) -> DeepShellsResult:
    """Tracking's warm start: the given pairs replace the rigid search and the choice of initialisation.

    The source is placed by the Procrustes fit of the pairs; the initial plan is Sinkhorn on the feature
    distances plus ``matching.warm_prior_weight`` times the (mean-normalised) squared distance between
    each source vertex's given partner and every target vertex; the OT shells and the refinement then
    run as in the full pipeline. Measured on the walk recording (frames 3 and 12, correspondence error
    in cm, scratch 1.82 / 2.04): refining straight from the previous frame's hard pairs 1.98 / 2.24 (its
    errors carry over), the positions alone as the cost 2.2, features + positions with weight 2:
    1.73 / 2.06.
    """
    init_map = np.asarray(init_correspondence)
    if init_map.shape != (px.input_vertices.shape[0],) or not np.issubdtype(init_map.dtype, np.integer):
        raise ValueError(f"init_correspondence must be ({px.input_vertices.shape[0]},) integer target vertex ids, got {init_map.shape} {init_map.dtype}")
    if init_map.min() < 0 or init_map.max() >= py.input_vertices.shape[0]:
        raise ValueError(f"init_correspondence has target ids outside 0..{py.input_vertices.shape[0] - 1}")
    mc, rc = cfg.matching, cfg.refinement
    area = mc.marginals == "area"
    t = time.perf_counter()
    partner = _follow_nearest_kept(py.input_vertices, py.report.vertex_map)[init_map[px.report.vertex_map]]
    rotation, translation = weighted_kabsch(px.vertices, py.vertices[partner], px.mass)
    k_needed = max(rc.k_max + 8 if rc.enabled else 0, max(mc.test_schedule) + 8, cfg.features.num_eigenpairs)
    x = _spectral_shape(px, k_needed, mc.max_points, cfg.seed)
    y = _spectral_shape(py, k_needed, mc.max_points, cfg.seed + 1)
    x.vertices = torch.as_tensor(px.vertices @ rotation.T + translation, dtype=x.vertices.dtype)
    with torch.no_grad():
        fx, fy = _features_for(px, cfg, model), _features_for(py, cfg, model)
        cost = squared_distances(torch.as_tensor(fx, dtype=torch.float32)[x.idx()], torch.as_tensor(fy, dtype=torch.float32)[y.idx()])
        cost.div_(cost.mean().clamp_min(1e-30))
        predicted = torch.as_tensor(py.vertices[partner], dtype=torch.float32)
        prior = squared_distances(predicted[x.idx()], y.vertices[y.idx()])
        cost.add_(prior.mul_(mc.warm_prior_weight / prior.mean().clamp_min(1e-30)))
        del prior
        plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, x.weights(area), y.weights(area))
        del cost
    timings["warm_start"] = time.perf_counter() - t
    return _shells_from_plan(px, py, x, y, plan, cfg, timings, rotation, translation, max_distance, time.perf_counter())


def _hand_over(x: SpectralShape, y: SpectralShape, ot, mc) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-resolution hard maps from the OT stage's deformation (valid at every vertex: it is spectral)."""
    from .shells import _embedding, _nearest, _scales, smooth_source, smooth_target, vertex_normals_torch

    with torch.no_grad():
        k = ot.k
        phi_x, phi_y = x.evecs[:, :k], y.evecs[:, :k]
        x_star = smooth_source(x, k) + phi_x @ ot.tau
        y_k = smooth_target(y, k)
        n_x, n_y = vertex_normals_torch(x_star, x.faces), vertex_normals_torch(y_k, y.faces)
        alpha, beta = _scales(y_k, phi_y, n_y, mc.fac_spec, mc.fac_norm)
        e_x = _embedding(x_star, phi_x @ ot.C, n_x, alpha, beta)
        e_y = _embedding(y_k, phi_y, n_y, alpha, beta)
        return _nearest(e_x, e_y), _nearest(e_y, e_x)


def _follow_nearest_kept(input_vertices: np.ndarray, vertex_map: np.ndarray) -> np.ndarray:
    """For every input vertex, the cleaned vertex standing in for it (itself if kept, else the nearest)."""
    stand_in = np.full(input_vertices.shape[0], -1, dtype=np.int64)
    stand_in[vertex_map] = np.arange(vertex_map.size)
    dropped = np.flatnonzero(stand_in < 0)
    if dropped.size:
        _, nearest = scipy.spatial.cKDTree(input_vertices[vertex_map]).query(input_vertices[dropped])
        stand_in[dropped] = nearest
    return stand_in


def _assemble(px: PreparedShape, py: PreparedShape, refined, max_distance, timings, rotation, translation) -> DeepShellsResult:
    # Cleaning may have dropped vertices (small components, unreferenced points): they follow the
    # nearest kept vertex, with confidence 0, so every input vertex gets an answer.
    src_stand_in = _follow_nearest_kept(px.input_vertices, px.report.vertex_map)
    tgt_stand_in = _follow_nearest_kept(py.input_vertices, py.report.vertex_map)
    kept_x = np.zeros(src_stand_in.size, dtype=bool)
    kept_x[px.report.vertex_map] = True

    k = refined.tau.shape[0]
    displacement = px.evecs[:, :k] @ refined.tau  # on the full-detail source, not the smoothed one
    # Source input vertex -> target input vertex: through the stand-ins and the cleaned map.
    map_src = py.report.vertex_map[refined.map_xy[src_stand_in]]
    map_tgt = px.report.vertex_map[refined.map_yx[tgt_stand_in]]
    source_norm = px.transform.apply(px.input_vertices) @ rotation.T + translation
    deformed = py.transform.inverse(source_norm + displacement[src_stand_in])
    confidence = np.where(kept_x, refined.confidence[src_stand_in], 0.0)

    residuals = np.linalg.norm(deformed - py.input_vertices[map_src], axis=1)
    if max_distance is None:
        max_distance = 0.02 * np.sqrt(py.shape.area) / py.transform.scale
    inliers = residuals <= max_distance
    fitness = float(inliers.mean())
    rmse = float(np.sqrt(np.mean(residuals[inliers] ** 2))) if inliers.any() else 0.0
    return DeepShellsResult(
        correspondence_set=np.stack([np.arange(src_stand_in.size), map_src], axis=1),
        inverse_correspondence_set=np.stack([np.arange(tgt_stand_in.size), map_tgt], axis=1),
        deformed_source_vertices=deformed,
        source_faces=px.input_faces,
        fitness=fitness,
        inlier_rmse=rmse,
        residuals=residuals,
        confidence=confidence,
        timings=timings,
        max_correspondence_distance=float(max_distance),
    )
