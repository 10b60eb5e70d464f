r"""Spectral non-rigid ICP: the template deformed from a state straight onto bare points — tracking's warm path
(from the previous frame's state) and partial scans (:mod:`ds_registration.scan.partial`, from rigid starts).

No mesh of the frame and no eigen-decomposition of it: only the template's basis
(:mod:`ds_registration.matching.template_basis`) and a k-d tree of the points. It is hard-assignment smooth
shells (Eisenberger et al., CVPR 2020, §4; the refinement of Deep Shells) turned into a spectral
non-rigid ICP (Amberg et al., CVPR 2007) whose deformation graph is the template's own
Laplace–Beltrami basis, run coarse to fine in :math:`k` up to ``k_max`` (≈ 500).

**Matching in a product space.** A template vertex and a frame point are compared by

.. math::
    e_X(i) = \bigl[x_i,\; \beta\, n_X(i)\bigr], \qquad e_P(j) = \bigl[p_j,\; \beta\, n_P(j)\bigr],

positions and unit normals (the frame's from the sensor, or estimated by Open3D and turned towards
the template), :math:`\beta` = ``normal_weight`` · :math:`\sqrt{\mathrm{area}}`. Both directions are
used: every vertex takes its nearest point (forward), every point votes for its nearest vertex
(backward, which pulls limbs the forward pairs miss into place).

**Robust weights.** A pair at distance :math:`d` with normals :math:`\cos\gamma` apart weighs

.. math::
    w = \Bigl(1 - \bigl(d / d_{\max}\bigr)^2\Bigr)_+^2 \,[\cos\gamma > c_{\min}]

(Tukey's biweight; :math:`d_{\max}` anneals from ``max_distance_start`` to ``max_distance_end`` ×
:math:`\sqrt{\mathrm{area}}`), so outliers, clutter and points of the wrong side get no weight.
A vertex's target is the weighted mean :math:`y_i` of its pairs, with total weight :math:`W_i`
(zero where the cameras see nothing of it).

**The update** (one ICP iteration at level :math:`k`). The rigid part is the weighted Procrustes fit
of the body-frame template to the targets; then, with :math:`r_i = R^\top (y_i - t) - x^0_i` the
targets' displacement in the body frame and :math:`c_i = W_i / (W_i + w_0)` the confidence,

.. math::
    \tilde r_i = c_i\, r_i + (1 - c_i)\,(\Phi_k \tau)_i, \qquad
    \tau_l \leftarrow \frac{(\Phi_k^\top A \tilde r)_l + \nu\, \hat\tau_l}{1 + \nu + \mu\,(\lambda_l / \lambda_k)},
    \quad l < k .

:math:`\tilde r` fills the unseen vertices with their current displacement, so the projection (the
exact least-squares solution for a complete target, :math:`\Phi^\top A \Phi = I`) is one step of the
EM / majorisation iteration of the weighted problem
:math:`\min_\tau \sum_i W_i \lVert (\Phi_k\tau)_i - r_i \rVert^2 + \mu \sum_l \tfrac{\lambda_l}{\lambda_k}\lVert\tau_l\rVert^2
+ \nu\lVert\tau - \hat\tau\rVert^2`; :math:`\mu` (``smoothness``) damps the high frequencies,
:math:`\nu` (``prior_weight``) ties the coefficients softly to the prediction :math:`\hat\tau` from
earlier frames — a prior on the state, the geometry is always the rest template deformed anew. Each
iteration costs two k-d tree queries and two :math:`n \times k` products.

Figures for the quality gates (:func:`fit_figures`): the fraction of frame points the deformed template
explains, the median point-to-template distance, the fraction of template vertices near a point, the
stretched-edge fraction and the folded-face fraction of the deformation.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import logging
import time

import numpy as np
import scipy.spatial

from ds_registration.display import CompactRepr
from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.geometry.shape import face_normals
from ds_registration.matching.template_basis import TemplateBasis, WarmState, edge_stretch

logger = logging.getLogger(__name__)

__all__ = ["WarmFitParams", "WarmFit", "PreparedFrame", "prepare_frame", "warm_fit", "facing_weights", "fit_figures",
           "point_to_template"]


@dataclasses.dataclass(frozen=True)
class WarmFitParams:
    """Settings of :func:`warm_fit`; lengths are fractions of the template's :math:`\\sqrt{\\mathrm{area}}`
    unless named otherwise."""

    levels: tuple = (8, 16, 32, 64, 128, 256, 500)  # coarse-to-fine spectral resolutions k
    iterations: tuple = (3, 2, 2, 2, 2, 2, 3)  # ICP iterations per level
    voxel: float = 0.75  # frame downsampling voxel, in template mean edge lengths
    backward_points: int = 6000  # frame points voting for vertices (random subset of the downsampled frame)
    normal_weight: float = 0.1  # beta: weight of the normals in the product space
    min_normal_cos: float = 0.2  # pairs whose normals are further apart get no weight
    max_distance_start: float = 0.2  # Tukey cut-off, first iteration
    max_distance_end: float = 0.02  # Tukey cut-off, last iteration
    confidence_weight: float = 0.3  # w0: a vertex's confidence is W / (W + w0)
    smoothness: float = 0.05  # mu: high-frequency damping (eigenvalue ratio weighted)
    prior_weight: float = 0.0  # nu: pull of the predicted coefficients
    truncate: bool = False  # coarse levels start from the prediction low-passed to k (else keep its details)
    explained_distance: float = 0.015  # a point within this of the template is explained by it
    workers: int = 2  # threads for the k-d tree queries (the bulk of an iteration): 2 runs the two directions side by side
    query_eps: float = 0.0  # approximate nearest neighbours within (1 + eps) of the nearest (0: exact)
    visibility: bool = True  # vertices facing away from the sensor get no pairs (when it is known or the view one-sided)
    facing_ramp: tuple = (0.0, 0.2)  # a vertex's pairs weigh 0 below the first cosine to the sensor, fully above the second
    one_sided: float = 0.3  # without camera locations: |mean point normal| above this is one view (its direction the sensor's)
    seed: int = 0


@dataclasses.dataclass(frozen=True, repr=False)
class PreparedFrame(CompactRepr):
    """A frame ready for fitting: all finite points (``points``) and the downsampled, oriented cloud used
    for matching (``sample_points``, ``sample_normals``), with k-d trees on both."""

    points: np.ndarray
    sample_points: np.ndarray
    sample_normals: np.ndarray
    tree: scipy.spatial.cKDTree
    product_tree: scipy.spatial.cKDTree
    beta: float
    normals_estimated: bool
    seconds: float
    cameras: np.ndarray | None = None  # (c, 3) sensor centres, when known
    view_direction: np.ndarray | None = None  # (3,) towards the sensor of a one-sided view without camera locations


@dataclasses.dataclass(repr=False)
class WarmFit(CompactRepr):
    """Result of :func:`warm_fit`.

    ``vertices`` (n, 3) the deformed template; ``state``; ``template_to_point`` (n,) index of the frame
    point nearest each deformed vertex (into the frame's finite points as given) and ``residuals`` its
    distance; ``figures`` for the gates; ``timings`` seconds per stage.
    """

    vertices: np.ndarray
    state: WarmState
    template_to_point: np.ndarray
    residuals: np.ndarray
    figures: dict
    timings: dict


def prepare_frame(basis: TemplateBasis, points: np.ndarray, normals: np.ndarray | None, params: WarmFitParams,
                  reference: np.ndarray | None = None, camera_locations: np.ndarray | None = None) -> PreparedFrame:
    """Downsample the frame (Open3D voxel grid, ``params.voxel`` × mean edge), estimate normals where none
    are given (Open3D, 16 neighbours), orient them — towards the nearest camera when known, else like the
    nearest vertex of ``reference`` (the predicted template, (n, 3)) — and build the k-d trees."""
    import open3d as o3d

    t = time.perf_counter()
    p = np.asarray(points, dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    estimated = normals is None
    if not estimated:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    voxel = params.voxel * basis.mean_edge
    down = pcd.voxel_down_sample(voxel)
    if estimated:
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=16))
    q = np.asarray(down.points)
    n = np.asarray(down.normals).copy()
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    if estimated:
        if camera_locations is not None and len(camera_locations):
            cams = np.asarray(camera_locations, dtype=np.float64)
            nearest = np.argmin(((q[:, None, :] - cams[None]) ** 2).sum(-1), axis=1)
            flip = np.einsum("ij,ij->i", n, cams[nearest] - q) < 0
        elif reference is not None:
            _, i = scipy.spatial.cKDTree(reference).query(q)
            flip = np.einsum("ij,ij->i", n, basis.normals(reference)[i]) < 0
        else:
            flip = np.einsum("ij,ij->i", n, q - q.mean(axis=0)) < 0  # outwards from the centroid
        n[flip] *= -1.0
    beta = params.normal_weight * basis.sqrt_area
    cameras = None if camera_locations is None or not len(camera_locations) else np.asarray(camera_locations, dtype=np.float64)
    view = None
    if cameras is None and len(n):
        mean_normal = n.mean(axis=0)  # normals point to the sensors: one camera gives ~0.75, a ring of them ~0.03
        if np.linalg.norm(mean_normal) > params.one_sided:
            view = mean_normal / np.linalg.norm(mean_normal)
    return PreparedFrame(
        points=p, sample_points=q, sample_normals=n, tree=scipy.spatial.cKDTree(p),
        product_tree=scipy.spatial.cKDTree(np.hstack([q, beta * n])), beta=beta, normals_estimated=estimated,
        seconds=time.perf_counter() - t, cameras=cameras, view_direction=view,
    )


def facing_weights(frame: PreparedFrame, x: np.ndarray, nx: np.ndarray, params: WarmFitParams) -> np.ndarray | None:
    r"""Per vertex, how far it faces a sensor: the cosine :math:`\max_c n_x^\top (c - x) / \lVert c - x\rVert`
    (to the view direction for a one-sided view without camera locations), ramped from 0 at
    ``facing_ramp[0]`` to 1 at ``facing_ramp[1]``. ``None`` when nothing is known of the sensors (every vertex
    may be seen). A vertex facing away from every sensor cannot have been seen: its pairs would be with the
    silhouette or the other side, and they pull the template round the body."""
    if not params.visibility or (frame.cameras is None and frame.view_direction is None):
        return None
    if frame.cameras is not None:
        to_camera = frame.cameras[:, None, :] - x[None]
        to_camera /= np.maximum(np.linalg.norm(to_camera, axis=2, keepdims=True), 1e-12)
        cosine = np.einsum("nj,cnj->cn", nx, to_camera).max(axis=0)
    else:
        cosine = nx @ frame.view_direction
    lo, hi = params.facing_ramp
    return np.clip((cosine - lo) / max(hi - lo, 1e-12), 0.0, 1.0)


def _tukey(distance: np.ndarray, cutoff: float) -> np.ndarray:
    u = distance / cutoff
    return np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)


def _targets(basis: TemplateBasis, frame: PreparedFrame, x: np.ndarray, nx: np.ndarray, cutoff: float,
             params: WarmFitParams, backward: np.ndarray, pool=None) -> tuple[np.ndarray, np.ndarray, float]:
    """Per vertex: the weighted mean of its forward and backward partners (targets) and their total weight.

    With a ``pool`` (one worker thread) the backward query runs there while this thread runs the forward
    one: two queries side by side instead of each split over threads started per call."""
    q, nq, beta = frame.sample_points, frame.sample_normals, frame.beta
    ex = np.hstack([x, beta * nx])
    qb, nb = q[backward], nq[backward]
    backward_query = functools.partial(scipy.spatial.cKDTree(ex).query, np.hstack([qb, beta * nb]), eps=params.query_eps)
    if pool is not None:
        pending = pool.submit(backward_query)
        _, j = frame.product_tree.query(ex, eps=params.query_eps)
        _, i = pending.result()
    else:
        _, j = frame.product_tree.query(ex, eps=params.query_eps, workers=params.workers)
        _, i = backward_query(workers=params.workers)
    d = np.linalg.norm(q[j] - x, axis=1)
    cos = np.einsum("ij,ij->i", nx, nq[j])
    wf = _tukey(d, cutoff) * (cos > params.min_normal_cos)
    db = np.linalg.norm(qb - x[i], axis=1)
    cosb = np.einsum("ij,ij->i", nb, nx[i])
    wb = _tukey(db, cutoff) * (cosb > params.min_normal_cos)
    facing = facing_weights(frame, x, nx, params)
    if facing is not None:
        wf = wf * facing
        wb = wb * facing[i]
    # Balance the two directions: as many backward votes in total as forward pairs.
    scale = wf.sum() / max(wb.sum(), 1e-12)
    wb = wb * scale
    n = basis.n_vertices
    weight = wf + np.bincount(i, weights=wb, minlength=n)
    acc = wf[:, None] * q[j]
    for c in range(3):
        acc[:, c] += np.bincount(i, weights=wb * qb[:, c], minlength=n)
    target = np.divide(acc, weight[:, None], out=x.copy(), where=weight[:, None] > 0)
    agreement = float((wf * cos).sum() / max(wf.sum(), 1e-12))
    return target, weight, agreement


def warm_fit(basis: TemplateBasis, frame: PreparedFrame, start: WarmState, params: WarmFitParams = WarmFitParams(),
             prior: WarmState | None = None) -> WarmFit:
    """Deform the template from ``start`` onto the frame (see the module docstring for the iteration).

    ``prior`` (default ``start``) gives the coefficients :math:`\\hat\\tau` of the soft prior.
    """
    from threadpoolctl import threadpool_limits

    with contextlib.ExitStack() as stack:
        stack.enter_context(threadpool_limits(limits=1, user_api="blas"))  # skinny products: one thread is faster, and leaves a core to I/O
        pool = stack.enter_context(concurrent.futures.ThreadPoolExecutor(1)) if params.workers >= 2 else None
        return _warm_fit(basis, frame, start, params, prior, pool)


def _warm_fit(basis: TemplateBasis, frame: PreparedFrame, start: WarmState, params: WarmFitParams, prior: WarmState | None,
              pool) -> WarmFit:
    timings = {"prepare": frame.seconds}
    t = time.perf_counter()
    levels = [min(int(k), basis.k_max) for k in params.levels]
    k_top = max(levels)
    tau = np.zeros((k_top, 3))
    m = min(start.coefficients.shape[0], k_top)
    tau[:m] = start.coefficients[:m]
    prior_tau = np.zeros((k_top, 3))
    p = start if prior is None else prior
    mp = min(p.coefficients.shape[0], k_top)
    prior_tau[:mp] = p.coefficients[:mp]
    rotation, translation = start.rotation.copy(), start.translation.copy()
    rng = np.random.default_rng(params.seed)
    n_sample = frame.sample_points.shape[0]
    backward = rng.choice(n_sample, size=min(params.backward_points, n_sample), replace=False)
    total = sum(params.iterations[: len(levels)])
    schedule = np.geomspace(params.max_distance_start, params.max_distance_end, max(total, 1)) * basis.sqrt_area
    mass = basis.mass[:, None]
    step, agreement, weight = 0, 0.0, np.zeros(basis.n_vertices)
    for level, k in enumerate(levels):
        if params.truncate:
            tau[k:] = 0.0
        phi = basis.evecs[:, :k]
        damp = 1.0 + params.prior_weight + params.smoothness * (basis.evals[:k] / max(basis.evals[k - 1], 1e-12))
        for _ in range(params.iterations[level]):
            displacement = phi @ tau[:k]
            body = basis.vertices + displacement
            x = body @ rotation.T + translation
            nx = basis.normals(x)
            target, weight, agreement = _targets(basis, frame, x, nx, schedule[min(step, total - 1)], params, backward, pool)
            step += 1
            seen = weight > 0
            if seen.sum() < 10:
                break
            rotation, translation = weighted_kabsch(body[seen], target[seen], weight[seen])
            local = (target - translation) @ rotation - basis.vertices
            c = (weight / (weight + params.confidence_weight))[:, None]
            filled = c * local + (1.0 - c) * displacement
            tau[:k] = (phi.T @ (mass * filled) + params.prior_weight * prior_tau[:k]) / damp[:, None]
    state = WarmState(rotation, translation, tau)
    vertices = basis.deform(state)
    timings["fit"] = time.perf_counter() - t
    t = time.perf_counter()
    residuals, nearest = frame.tree.query(vertices, workers=params.workers)
    figures = fit_figures(basis, frame, state, vertices, residuals, params)
    figures["normal_agreement"] = agreement
    figures["seen_vertex_fraction"] = float(np.mean(weight > 0))
    timings["figures"] = time.perf_counter() - t
    return WarmFit(vertices, state, nearest.astype(np.int64), residuals, figures, timings)


def point_to_template(basis: TemplateBasis, vertices: np.ndarray, points: np.ndarray, cap: float) -> np.ndarray:
    r"""Approximate distance from each point to the deformed template's surface (capped at ``cap``):
    with :math:`x` the nearest vertex, :math:`n` its normal, :math:`d_n = |n^\top(p - x)|` and
    :math:`d_t` the tangential offset, :math:`\sqrt{d_n^2 + \max(0, d_t - h/2)^2}` (:math:`h` the mean
    rest edge length) — the point-to-plane distance near the vertex, so the figure does not depend on the
    template's resolution."""
    d, i = scipy.spatial.cKDTree(vertices).query(points, distance_upper_bound=cap + basis.mean_edge)
    near = np.isfinite(d)
    out = np.full(len(points), cap)
    if near.any():
        offset = points[near] - vertices[i[near]]
        dn = np.abs(np.einsum("ij,ij->i", offset, basis.normals(vertices)[i[near]]))
        dt = np.sqrt(np.maximum(d[near] ** 2 - dn**2, 0.0))
        out[near] = np.minimum(np.sqrt(dn**2 + np.maximum(dt - 0.5 * basis.mean_edge, 0.0) ** 2), cap)
    return out


def fit_figures(basis: TemplateBasis, frame: PreparedFrame, state: WarmState, vertices: np.ndarray,
                residuals: np.ndarray, params: WarmFitParams) -> dict:
    """Quality figures of a deformed template against a frame (lengths over the template's sqrt(area)):

    * ``explained_fraction``: frame points (downsampled) within ``explained_distance`` of a vertex —
      low when the template does not cover what the cameras saw (a wrong pose, another object);
    * ``point_residual_median_over_sqrt_area``: median point-to-template distance (:func:`point_to_template`);
    * ``fitness``: template vertices with a frame point within ``explained_distance`` (1 for a full
      view, lower where the cameras do not see the body);
    * ``stretched_edge_fraction``: edges stretched or shrunk more than 2× against the rest template;
    * ``folded_face_fraction``: faces whose normal the deformation (rigid part removed) turns by more
      than 90° — a fold or a mirrored part.
    """
    d_ok = params.explained_distance * basis.sqrt_area
    dist = point_to_template(basis, vertices, frame.sample_points, 4 * d_ok)
    rest_n = face_normals(basis.vertices, basis.faces)
    body_n = face_normals(basis.body(state), basis.faces)
    return {
        "explained_fraction": float(np.mean(dist < d_ok)),
        "point_residual_median_over_sqrt_area": float(np.median(dist) / basis.sqrt_area),
        "fitness": float(np.mean(residuals < d_ok)),
        "residual_median_over_sqrt_area": float(np.median(residuals) / basis.sqrt_area),
        "stretched_edge_fraction": edge_stretch(basis, vertices),
        "folded_face_fraction": float(np.mean(np.einsum("ij,ij->i", rest_n, body_n) < 0)),
    }
