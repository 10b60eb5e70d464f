r"""Smooth shells: coarse-to-fine alignment in a product space of geometry, spectrum and normals.

Two stages (Eisenberger et al., Deep Shells, NeurIPS 2020; Smooth Shells, CVPR 2020; METHOD.md §3, §5):

* :func:`ot_shells` — the differentiable layer. For each spectral resolution :math:`k` of a schedule
  it smooths both shapes, fits a deformation :math:`(C, \tau)` to the current soft correspondence by
  stacked least squares, and computes a new soft correspondence by entropic OT in the product
  embedding. It returns the per-level energies that the unsupervised loss averages.
* :func:`refine_hard` — the test-time refinement up to :math:`k \approx 500` with hard assignments:
  least squares on the current pairs, then new pairs by nearest neighbours in the product embedding,
  in both directions.

Notation: :math:`\Phi_{x,k}` first k eigenvectors of X (A-orthonormal), :math:`X_k = \Phi_{x,k}\Phi_{x,k}^\top
A_x V_x` the smoothed source, :math:`X^*_k = X_k + \Phi_{x,k}\tau` the deformed one, :math:`C` (k × k)
the functional map with :math:`\Phi_{x,k} C \approx \Pi\,\Phi_{y,k}`. Product embeddings:

.. math::
    e_x = [X^*_k,\ \alpha\,\Phi_{x,k}C,\ \beta\,n(X^*_k)], \qquad e_y = [Y_k,\ \alpha\,\Phi_{y,k},\ \beta\,n(Y_k)],

:math:`\alpha = f_{spec}\lVert Y_k\rVert_F / \lVert\Phi_{y,k}\rVert_F`,
:math:`\beta = f_{norm}\lVert Y_k\rVert_F / \lVert n(Y_k)\rVert_F`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from typing import Callable

import numpy as np
import scipy.spatial
import torch

from ds_registration.display import CompactRepr
from ds_registration.matching.sinkhorn import TransportPlan, sinkhorn, squared_distances

logger = logging.getLogger(__name__)

__all__ = [
    "SpectralShape",
    "shell_weights",
    "smooth_target",
    "vertex_normals_torch",
    "solve_deformation",
    "solve_deformation_hard",
    "HardLeastSquares",
    "ot_shells",
    "OTShellsResult",
    "refine_hard",
    "RefinementResult",
    "refinement_schedule",
    "hard_maps_from_ot",
    "candidate_assignment",
    "surface_neighbours",
    "shape_neighbours",
]


@dataclasses.dataclass(repr=False)
class SpectralShape(CompactRepr):
    """Torch view of a prepared shape: positions, eigenbasis, mass, faces, and an optional OT sample.

    ``sample`` indexes the vertices that take part in the dense OT (all when ``None``);
    ``sample_weights`` are their marginal masses (summing to one).
    """

    vertices: torch.Tensor  # (n, 3)
    evecs: torch.Tensor  # (n, K)
    evals: torch.Tensor  # (K,)
    mass: torch.Tensor  # (n,)
    faces: torch.Tensor  # (m, 3) int64
    sample: torch.Tensor | None = None
    sample_weights: torch.Tensor | None = None
    # Values derived from the vertices and the basis, reused by every level and every start of a registration;
    # each entry remembers the vertices tensor it was computed from (registration and tracking move shapes by
    # assigning a new one).
    _derived: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    def derived(self, name: str, compute: Callable[[], object], rigid: bool = False):
        """``compute()``, cached for as long as ``vertices`` and ``evecs`` are the same tensors; a ``rigid`` value
        (unchanged by a rigid motion of the vertices, such as neighbourhoods) only needs the same ``evecs`` and is
        kept by :func:`~ds_registration.matching.global_stage.posed_shape` copies. Vertices are only ever moved
        rigidly once a shape is built (``registration._rotate``, the warm start's pose)."""
        entry = self._derived.get(name)
        if entry is None or (entry[0] is not None and entry[0] is not self.vertices) or entry[1] is not self.evecs:
            entry = (None if rigid else self.vertices, self.evecs, compute())
            self._derived[name] = entry
        return entry[2]

    def rigid_derived(self) -> dict:
        """The cached values a rigidly moved copy keeps (see :meth:`derived`)."""
        return {name: entry for name, entry in self._derived.items() if entry[0] is None}

    @property
    def n(self) -> int:
        return int(self.vertices.shape[0])

    def idx(self) -> torch.Tensor | slice:
        return slice(None) if self.sample is None else self.sample

    def weights(self, area: bool) -> torch.Tensor:
        """Marginal masses of the OT points: area (vertex or sample areas) or uniform."""
        if self.sample is None:
            w = self.mass if area else torch.ones_like(self.mass)
        else:
            w = self.sample_weights if area and self.sample_weights is not None else torch.ones(len(self.sample), dtype=self.mass.dtype)
        return w / w.sum()


def shell_weights(k: int) -> tuple[int, np.ndarray]:
    r"""The reference's sigmoid "shell" on the target: :math:`w_i = 1/(1 + e^{t(i - k)})`, i = 1..k′.

    :math:`t = \ln 99 / 9`, :math:`k' = k + 8` for :math:`k \ge 10`; :math:`t = \ln 99/(k-1)`,
    :math:`k' = 2k - 2` for :math:`2 \le k < 10` (so the weight falls from 0.99 to 0.01 over the band).
    """
    if k < 2:
        raise ValueError(f"k must be at least 2, got {k}")
    if k >= 10:
        t, k_prime = math.log(99.0) / 9.0, k + 8
    else:
        t, k_prime = math.log(99.0) / (k - 1), 2 * k - 2
    i = np.arange(1, k_prime + 1, dtype=np.float64)
    return k_prime, 1.0 / (1.0 + np.exp(t * (i - k)))


def smooth_source(shape: SpectralShape, k: int) -> torch.Tensor:
    """:math:`X_k = \\Phi_k \\Phi_k^\\top A V` (hard truncation), all vertices."""
    return shape.evecs[:, :k] @ _vertex_coefficients(shape)[:k]


def smooth_target(shape: SpectralShape, k: int) -> torch.Tensor:
    """:math:`Y_k = \\Phi_{k'} \\mathrm{diag}(w) \\Phi_{k'}^\\top A V` with the sigmoid shell of :func:`shell_weights`."""
    k_prime, w = shell_weights(k)
    k_prime = min(k_prime, shape.evecs.shape[1])
    w = torch.as_tensor(w[:k_prime], dtype=shape.vertices.dtype)
    return shape.evecs[:, :k_prime] @ (w[:, None] * _vertex_coefficients(shape)[:k_prime])


def _vertex_coefficients(shape: SpectralShape) -> torch.Tensor:
    """:math:`\\Phi^\\top A V` for the whole basis, once per shape (each level takes its first k rows)."""
    if shape.vertices.requires_grad or shape.evecs.requires_grad or shape.mass.requires_grad:
        return shape.evecs.T @ (shape.mass[:, None] * shape.vertices)
    return shape.derived("vertex_coefficients", lambda: shape.evecs.T @ (shape.mass[:, None] * shape.vertices))


def vertex_normals_torch(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals, differentiable; (n, 3), unit length."""
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    cross = torch.linalg.cross(v1 - v0, v2 - v0)
    normals = torch.zeros_like(vertices)
    for i in range(3):
        normals = normals.index_add(0, faces[:, i], cross)
    return normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _embedding(geometry, spectral, normals, alpha, beta):
    return torch.cat([geometry, alpha * spectral, beta * normals], dim=1)


def _scales(y_geom: torch.Tensor, y_spec: torch.Tensor, y_normals: torch.Tensor, fac_spec: float, fac_norm: float):
    y_norm = y_geom.norm()
    return fac_spec * y_norm / y_spec.norm().clamp_min(1e-12), fac_norm * y_norm / y_normals.norm().clamp_min(1e-12)


def solve_deformation(
    phi_x: torch.Tensor,
    phi_y: torch.Tensor,
    x_k: torch.Tensor,
    y_k: torch.Tensor,
    to_x: Callable[[torch.Tensor], torch.Tensor],
    to_y: Callable[[torch.Tensor], torch.Tensor],
    ridge: float,
    row_weights: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Fit the functional map :math:`C` and the displacement coefficients :math:`\tau` to a correspondence.

    .. math::
        S_x = \begin{bmatrix}\Phi_x \\ p^{adj}\Phi_x\end{bmatrix},\;
        S_y = \begin{bmatrix}p\,\Phi_y \\ \Phi_y\end{bmatrix},\;
        R = \begin{bmatrix}p\,Y_k - X_k \\ Y_k - p^{adj}X_k\end{bmatrix},\quad
        [C, \tau] = \arg\min \lVert W^{1/2}(S_x [C, \tau] - [S_y, R])\rVert^2 + \rho\lVert[C,\tau]\rVert^2

    ``to_x`` maps a signal on Y's points to X's points (:math:`p\,\cdot`), ``to_y`` the other way
    (:math:`p^{adj}\cdot`): soft plans or hard index maps. ``row_weights`` = (weights on X's rows,
    weights on Y's rows), e.g. vertex areas, so the fit does not depend on vertex density. The ridge
    :math:`\rho` is relative to the mean diagonal of the normal matrix. Solved through the normal
    equations in float64 (k ≤ a few hundred).
    """
    s_x = torch.cat([phi_x, to_y(phi_x)], dim=0)
    rhs = torch.cat([torch.cat([to_x(phi_y), phi_y], dim=0), torch.cat([to_x(y_k) - x_k, y_k - to_y(x_k)], dim=0)], dim=1)
    if row_weights is not None:
        w = torch.cat(row_weights)[:, None]
        s_xw = s_x * w
    else:
        s_xw = s_x
    normal = (s_xw.T @ s_x).double()
    b = (s_xw.T @ rhs).double()
    k = normal.shape[0]
    normal = normal + (ridge * normal.diagonal().mean()) * torch.eye(k, dtype=normal.dtype, device=normal.device)
    sol = torch.linalg.solve(normal, b).to(phi_x.dtype)
    return sol[:, :k], sol[:, k:]


def solve_deformation_hard(
    phi_x: torch.Tensor,
    phi_y: torch.Tensor,
    x_k: torch.Tensor,
    y_k: torch.Tensor,
    map_xy: torch.Tensor,
    map_yx: torch.Tensor,
    ridge: float,
    row_weights: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r""":func:`solve_deformation` for hard maps, without stacking the rows.

    The rows :math:`\Phi_x[\pi_{yx}]` of the second block repeat rows of :math:`\Phi_x`, so
    :math:`S_x^\top W S_x = \Phi_x^\top \mathrm{diag}(w_x + \textstyle\sum_{j:\pi_{yx}(j)=i} w_j)\Phi_x` and the
    right-hand side is one scatter-add and one product: half the flops and no n × k copies.
    """
    n_x, k = phi_x.shape
    if row_weights is None:
        w_x = torch.ones(n_x, dtype=phi_x.dtype)
        w_y = torch.ones(phi_y.shape[0], dtype=phi_x.dtype)
    else:
        w_x, w_y = row_weights
    counts = w_x + torch.zeros(n_x, dtype=phi_x.dtype).index_add(0, map_yx, w_y)
    normal = (phi_x.T @ (counts[:, None] * phi_x)).double()
    first = torch.cat([phi_y[map_xy], y_k[map_xy] - x_k], dim=1) * w_x[:, None]
    second = torch.cat([phi_y, y_k - x_k[map_yx]], dim=1) * w_y[:, None]
    rhs = (phi_x.T @ first.index_add(0, map_yx, second)).double()
    normal = normal + (ridge * normal.diagonal().mean()) * torch.eye(k, dtype=normal.dtype)
    sol = torch.linalg.solve(normal, rhs).to(phi_x.dtype)
    return sol[:, :k], sol[:, k:]


def transposed_product(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """:math:`a^\top b` for a tall ``a`` and a narrow ``b``, as :math:`(b^\top a)^\top`: the same product, but torch's
    kernel for a transposed tall left factor is slow when ``b`` has few columns (measured, 5000 × 398 by 5000 × 3 at two
    threads: 2.5 against 0.7 ms; 120 columns: about the same)."""
    return (b.T @ a).T


class HardLeastSquares:
    r""":func:`solve_deformation_hard` over the levels of one refinement, updated instead of recomputed.

    Between two levels the basis grows from :math:`k'` to :math:`k` and a few pairs change (measured on FAUST_r: 30 %
    of the points at :math:`k \approx 70`, 4–6 % near :math:`k = 500`). Both :math:`k \times k` products of the
    normal equations are sums over pairs,

    .. math::
        G = \Phi_x^\top \mathrm{diag}(c)\,\Phi_x, \qquad
        R = \Phi_x^\top W_x \Phi_y[\pi_{xy}] + \Phi_x[\pi_{yx}]^\top W_y \Phi_y,

    with :math:`c = w_x + \sum_{j:\pi_{yx}(j)=i} w_j`: the block of the previous level is corrected by the rows of the
    changed pairs only (old pair out, new pair in), and only the new rows and columns of the grown basis are computed
    in full. The geometric right-hand side (three columns, the smoothed shapes change with :math:`k`) is recomputed.
    Per level :math:`O(m k^2 + n k (k - k'))` for :math:`m` changed pairs instead of :math:`O(n k^2)`; the sums are kept
    in float64, each product is float32 as in :func:`solve_deformation_hard`, whose solution it matches to float32
    rounding (``tests/test_registration.py``).

    Below :attr:`FROM_K` each level is solved afresh: there the products are small and up to half the pairs change, so
    the updates cost more than they save (measured in the run-off's races, levels 6 to 58: 0.45 → 0.58 s). From it — the
    winner's levels after the run-off, 65 to 499 — updating is faster (FAUST_r, whole calls: 0.06–0.17 s less
    refinement than from k = 100).
    """

    FROM_K = 60

    def __init__(self, phi_x: torch.Tensor, phi_y: torch.Tensor, ridge: float,
                 row_weights: tuple[torch.Tensor, torch.Tensor] | None = None, k_max: int | None = None):
        # Only the columns the levels reach: a race to k = 60 would otherwise move 500-column rows at every level.
        self.phi_x, self.phi_y, self.ridge = phi_x[:, :k_max], phi_y[:, :k_max], ridge
        if row_weights is None:
            row_weights = (torch.ones(phi_x.shape[0], dtype=phi_x.dtype), torch.ones(phi_y.shape[0], dtype=phi_x.dtype))
        self.w_x, self.w_y = row_weights
        self.k = 0
        self.from_k = self.FROM_K
        self.map_xy = self.map_yx = self.counts = self.paired = self.G = self.R = None

    def _changed(self, map_xy: torch.Tensor, map_yx: torch.Tensor, k: int) -> None:
        r"""Replace the changed pairs' terms: in the first ``k`` rows and columns of G and R, and in every column of
        ``paired``, :math:`P = W_x \Phi_y[\pi_{xy}] + \sum_j e_{\pi_{yx}(j)} w_j \Phi_{y,j}` (so that
        :math:`R = \Phi_x^\top P`)."""
        i = torch.nonzero(map_xy != self.map_xy).squeeze(1)
        j = torch.nonzero(map_yx != self.map_yx).squeeze(1)
        old_yx, new_yx = self.map_yx[j], map_yx[j]
        delta = torch.zeros(self.phi_x.shape[0], dtype=self.w_y.dtype).index_add(0, new_yx, self.w_y[j]).index_add(0, old_yx, -self.w_y[j])
        rows = torch.nonzero(delta).squeeze(1)
        self.counts += delta.double()
        px, py = self.phi_x[:, :k], self.phi_y[:, :k]
        self.G[:k, :k] += (px[rows].T @ (delta[rows, None] * px[rows])).double()
        step = self.w_x[i, None] * (self.phi_y[map_xy[i]] - self.phi_y[self.map_xy[i]])
        seen = self.w_y[j, None] * self.phi_y[j]
        self.R[:k, :k] += (px[i].T @ step[:, :k]).double() + ((px[new_yx] - px[old_yx]).T @ seen[:, :k]).double()
        self.paired.index_add_(0, i, step).index_add_(0, new_yx, seen).index_add_(0, old_yx, -seen)

    def _grown(self, k: int) -> None:
        """Rows and columns ``self.k:k`` of G and R, in full."""
        k0 = self.k
        G = torch.zeros((k, k), dtype=torch.float64)
        R = torch.zeros((k, k), dtype=torch.float64)
        if k0:
            G[:k0, :k0], R[:k0, :k0] = self.G, self.R
        px, new = self.phi_x[:, :k], self.phi_x[:, k0:k]
        column = transposed_product(px, self.counts.to(px.dtype)[:, None] * new).double()
        G[:, k0:k], G[k0:k, :k0] = column, column[:k0].T
        R[:, k0:k] = transposed_product(px, self.paired[:, k0:k]).double()
        R[k0:k, :k0] = (new.T @ self.paired[:, :k0]).double()
        self.G, self.R = G, R

    def solve(self, x_k: torch.Tensor, y_k: torch.Tensor, map_xy: torch.Tensor, map_yx: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, τ) of level ``k`` for the pairs ``map_xy``, ``map_yx`` (as :func:`solve_deformation_hard`)."""
        if k < self.k:
            raise ValueError(f"the levels' k must not decrease ({self.k} -> {k})")
        if k < self.from_k:
            return solve_deformation_hard(self.phi_x[:, :k], self.phi_y[:, :k], x_k, y_k, map_xy, map_yx, self.ridge,
                                          (self.w_x, self.w_y))
        if self.counts is None:
            self.counts = (self.w_x + torch.zeros_like(self.w_x).index_add(0, map_yx, self.w_y)).double()
            self.paired = (self.w_x[:, None] * self.phi_y[map_xy]).index_add_(0, map_yx, self.w_y[:, None] * self.phi_y)
        else:
            self._changed(map_xy, map_yx, self.k)
        if k > self.k:
            self._grown(k)
        self.k, self.map_xy, self.map_yx = k, map_xy.clone(), map_yx.clone()
        px = self.phi_x[:, :k]
        geometric = (self.w_x[:, None] * (y_k[map_xy] - x_k)).index_add(0, map_yx, self.w_y[:, None] * (y_k - x_k[map_yx]))
        rhs = torch.cat([self.R, transposed_product(px, geometric).double()], dim=1)
        normal = self.G + (self.ridge * self.G.diagonal().mean()) * torch.eye(k, dtype=torch.float64)
        sol = torch.linalg.solve(normal, rhs).to(px.dtype)
        return sol[:, :k], sol[:, k:]


def _plan_maps(plan: TransportPlan):
    return plan.rows, plan.cols


@dataclasses.dataclass(repr=False)
class OTShellsResult(CompactRepr):
    """Output of :func:`ot_shells`: per-level energies (differentiable), final C, τ, plan and k."""

    energies: list
    C: torch.Tensor
    tau: torch.Tensor
    plan: TransportPlan
    k: int


def _row_weights(x: SpectralShape, y: SpectralShape, area: bool):
    if not area:
        return None
    wx, wy = x.weights(True), y.weights(True)
    # Scale to mean one so the ridge keeps its meaning.
    return wx * wx.numel(), wy * wy.numel()


def ot_shells(
    x: SpectralShape,
    y: SpectralShape,
    plan: TransportPlan,
    schedule: tuple[int, ...],
    *,
    sigma: float = 0.1,
    iterations: int = 3,
    area_marginals: bool = True,
    fac_spec: float = 0.30,
    fac_norm: float = 0.025,
    ridge: float = 1e-6,
) -> OTShellsResult:
    r"""Differentiable OT smooth shells (Deep Shells §4.2): one level per k of ``schedule``.

    Each level: fit :math:`(C, \tau)` to the current plan (:func:`solve_deformation`), deform
    :math:`X^*_k`, recompute normals on the deformed and the smoothed geometry, build the product
    embeddings, and compute a new plan by Sinkhorn on :math:`D/\bar D` with
    :math:`\varepsilon = 2\sigma^2`. The level energy

    .. math:: E_k = \sum_i \lVert X^*_k(i) - (pY_k)(i)\rVert^2 + \sum_j \lVert (p^{adj}X^*_k)(j) - Y_k(j)\rVert^2

    is evaluated with the new plan on the OT points. Gradients flow through every Sinkhorn iteration
    and every least-squares solve.
    """
    ix, iy = x.idx(), y.idx()
    a, b = x.weights(area_marginals), y.weights(area_marginals)
    row_w = _row_weights(x, y, area_marginals)
    energies = []
    C = tau = None
    k = schedule[0]
    for k in schedule:
        phi_x, phi_y = x.evecs[:, :k], y.evecs[:, :k]
        x_k, y_k = smooth_source(x, k), smooth_target(y, k)
        to_x, to_y = _plan_maps(plan)
        C, tau = solve_deformation(phi_x[ix], phi_y[iy], x_k[ix], y_k[iy], to_x, to_y, ridge, row_w)
        x_star = x_k + phi_x @ tau
        n_x, n_y = vertex_normals_torch(x_star, x.faces), vertex_normals_torch(y_k, y.faces)
        alpha, beta = _scales(y_k[iy], phi_y[iy], n_y[iy], fac_spec, fac_norm)
        e_x = _embedding(x_star[ix], (phi_x @ C)[ix], n_x[ix], alpha, beta)
        e_y = _embedding(y_k[iy], phi_y[iy], n_y[iy], alpha, beta)
        cost = squared_distances(e_x, e_y)
        scale = cost.mean().detach().clamp_min(1e-30)
        cost = cost / scale if cost.requires_grad else cost.div_(scale)
        plan = sinkhorn(cost, 2.0 * sigma**2, iterations, a, b)
        del cost
        xs, ys = x_star[ix], y_k[iy]
        energies.append(((xs - plan.rows(ys)) ** 2).sum() + ((plan.cols(xs) - ys) ** 2).sum())
    return OTShellsResult(energies=energies, C=C, tau=tau, plan=plan, k=k)


def refinement_schedule(k_min: int, k_max: int, levels: int) -> list[int]:
    """``levels`` values log-spaced from k_min to k_max, rounded (as the reference: repeats allowed)."""
    return [int(round(v)) for v in np.geomspace(k_min, k_max, levels)]


@dataclasses.dataclass(repr=False)
class RefinementResult(CompactRepr):
    """Output of :func:`refine_hard` (all numpy, normalised units)."""

    map_xy: np.ndarray  # (n_x,) for each source vertex, its target vertex
    map_yx: np.ndarray  # (n_y,) for each target vertex, its source vertex
    tau: np.ndarray  # (k, 3) displacement coefficients of the last level
    C: np.ndarray  # (k, k) functional map of the last level
    k: int
    confidence: np.ndarray  # (n_x,) soft-assignment mass of the chosen target among its candidates
    distance: np.ndarray  # (n_x,) embedding distance to the chosen target


def _nearest(e_q: torch.Tensor, e_db: torch.Tensor, chunk: int = 2048, tree_max_dim: int = 32) -> torch.Tensor:
    """Exact nearest neighbour of each query row among the database rows (squared Euclidean).

    Up to ``tree_max_dim`` dimensions a k-d tree answers (about 15x faster at 5k points and 12 dimensions than
    the dense product, which writes an n x n matrix); above it the dense product in chunks.
    """
    if e_db.shape[1] <= tree_max_dim:
        tree = scipy.spatial.cKDTree(e_db.double().numpy())
        return torch.as_tensor(tree.query(e_q.double().numpy())[1], dtype=torch.long)
    db_sq = (e_db * e_db).sum(dim=1)[None, :]
    out = torch.empty(e_q.shape[0], dtype=torch.long)
    for s in range(0, e_q.shape[0], chunk):
        out[s : s + chunk] = torch.addmm(db_sq, e_q[s : s + chunk], e_db.T, alpha=-2.0).argmin(dim=1)
    return out


def _nearest_local(e_q: torch.Tensor, e_db: torch.Tensor, start: torch.Tensor, neighbours: torch.Tensor,
                   q_sq: torch.Tensor | None = None, db_sq: torch.Tensor | None = None):
    """Nearest neighbour restricted to the surface neighbourhood of the previous match.

    ``neighbours`` (n_db, c) lists, for each database point, its c nearest points on the surface
    (itself included); the candidates of query i are the neighbours of ``start[i]``. ``q_sq``, ``db_sq``: the
    rows' squared norms, when the caller has them. Returns (index, squared distances to all candidates,
    candidate indices).

    The n × c dot products are a sampled dense–dense product (SDDMM) with the candidate pattern as a
    sparse CSR matrix: no n × c × d copy of the database rows is made, about 13× faster at d = 500.
    """
    n = e_q.shape[0]
    cand = neighbours[start]
    c = cand.shape[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta", "checks disabled"
        pattern = torch.sparse_csr_tensor(
            torch.arange(0, n * c + 1, c, dtype=torch.long), cand.reshape(-1), torch.zeros(n * c, dtype=e_q.dtype),
            size=(n, e_db.shape[0]),
        )
        dots = torch.sparse.sampled_addmm(pattern, e_q, e_db.T, beta=0.0).values().view(n, c)
    q_sq = _squared_norms(e_q) if q_sq is None else q_sq
    db_sq = _squared_norms(e_db) if db_sq is None else db_sq
    d = db_sq[cand] + q_sq[:, None] - 2.0 * dots
    best = cand.gather(1, d.argmin(dim=1, keepdim=True))[:, 0]
    return best, d, cand


def _squared_norms(rows: torch.Tensor) -> torch.Tensor:
    return (rows * rows).sum(dim=1)


def _target_level(y: SpectralShape, k: int, fac_spec: float, fac_norm: float):
    """The target's side of refinement level k — :math:`Y_k`, its normals, the channel scales and the embedding's
    squared row norms —, the same for every start raced on ``y``: computed once per registration."""

    def compute():
        y_k = smooth_target(y, k)
        n_y = vertex_normals_torch(y_k, y.faces)
        alpha, beta = _scales(y_k, y.evecs[:, :k], n_y, fac_spec, fac_norm)
        return y_k, n_y, alpha, beta, _squared_norms(_embedding(y_k, y.evecs[:, :k], n_y, alpha, beta))

    return y.derived(f"target_level_{k}_{fac_spec}_{fac_norm}", compute)


def surface_neighbours(vertices: np.ndarray, count: int) -> torch.Tensor:
    """(n, count) indices of each vertex's nearest vertices in space (itself first), by kd-tree."""
    count = min(count, vertices.shape[0])
    _, idx = scipy.spatial.cKDTree(vertices).query(vertices, k=count)
    return torch.as_tensor(idx.reshape(vertices.shape[0], count), dtype=torch.long)


def shape_neighbours(shape: SpectralShape, count: int) -> torch.Tensor:
    """:func:`surface_neighbours` of the shape's vertices, once per shape and its rigidly moved copies."""
    return shape.derived(f"surface_neighbours_{count}", lambda: surface_neighbours(shape.vertices.double().numpy(), count), rigid=True)


@torch.no_grad()
def refine_hard(
    x: SpectralShape,
    y: SpectralShape,
    map_xy: torch.Tensor,
    map_yx: torch.Tensor,
    schedule: list[int],
    *,
    fac_spec: float = 0.25,
    fac_norm: float = 0.04,
    ridge: float = 1e-6,
    area_weights: bool = True,
    exact_search_max_k: int = 64,
    local_candidates: int = 32,
    final_transport: float | None = None,
) -> RefinementResult:
    r"""Hard-assignment smooth shells up to the last k of ``schedule`` (Deep Shells test time, METHOD §5).

    Each level fits :math:`(C, \tau)` to the current pairs in both directions
    (:func:`solve_deformation` with index maps) and re-pairs every point with its nearest neighbour in
    the product embedding, X → Y and Y → X. Up to ``exact_search_max_k`` the search is exact (dense);
    above it, where the embedding has hundreds of dimensions and pairs move little between levels, it
    is restricted to the ``local_candidates`` surface neighbours of the previous partner, which is what
    keeps the refinement to about a second at 5k vertices.

    ``final_transport`` (a temperature, e.g. 0.25): the last level's pairs are taken from a transport plan over
    the candidates instead of the nearest neighbours (:func:`candidate_assignment`), so that the map spreads
    over the target by area instead of piling several points on one vertex.
    """
    dtype = x.vertices.dtype
    rw = None
    if area_weights:
        rw = (x.mass / x.mass.mean(), y.mass / y.mass.mean())
    neighbours_y, neighbours_x = shape_neighbours(y, local_candidates), shape_neighbours(x, local_candidates)
    C = tau = None
    cand_d = cand_i = None
    least_squares = HardLeastSquares(x.evecs, y.evecs, ridge, rw, k_max=max(schedule))
    for k in schedule:
        phi_x, phi_y = x.evecs[:, :k], y.evecs[:, :k]
        x_k = smooth_source(x, k)
        y_k, n_y, alpha, beta, e_y_sq = _target_level(y, k, fac_spec, fac_norm)
        C, tau = least_squares.solve(x_k, y_k, map_xy, map_yx, k)
        x_star = x_k + phi_x @ tau
        n_x = vertex_normals_torch(x_star, x.faces)
        e_x = _embedding(x_star, phi_x @ C, n_x, alpha, beta).to(dtype)
        e_y = _embedding(y_k, phi_y, n_y, alpha, beta).to(dtype)
        e_x_sq = _squared_norms(e_x)
        if k <= exact_search_max_k:
            map_xy, map_yx = _nearest(e_x, e_y), _nearest(e_y, e_x)
            cand_d = None
        else:
            map_xy, cand_d, cand_i = _nearest_local(e_x, e_y, map_xy, neighbours_y, e_x_sq, e_y_sq)
            map_yx, _, _ = _nearest_local(e_y, e_x, map_yx, neighbours_x, e_y_sq, e_x_sq)
    if cand_d is None or final_transport is not None:  # score the final pairs among their neighbourhoods
        _, cand_d, cand_i = _nearest_local(e_x, e_y, map_xy, neighbours_y, e_x_sq, e_y_sq)
    if final_transport is not None:
        _, cand_d_yx, cand_i_yx = _nearest_local(e_y, e_x, map_yx, neighbours_x, e_y_sq, e_x_sq)
        map_xy = candidate_assignment(cand_d, cand_i, x.mass, y.mass, final_transport)
        map_yx = candidate_assignment(cand_d_yx, cand_i_yx, y.mass, x.mass, final_transport)
    slot = (cand_i == map_xy[:, None]).float().argmax(dim=1, keepdim=True)
    chosen = cand_d.gather(1, slot)[:, 0]
    # Softmax over the partner's surface neighbourhood at the temperature of a typical matched pair:
    # a distinct match scores near one, an ambiguous or distant one low.
    prob = torch.softmax(-cand_d / chosen.median().clamp_min(1e-30), dim=1)
    confidence = prob.gather(1, slot)[:, 0]
    return RefinementResult(
        map_xy=map_xy.numpy().astype(np.int64),
        map_yx=map_yx.numpy().astype(np.int64),
        tau=tau.double().numpy(),
        C=C.double().numpy(),
        k=schedule[-1],
        confidence=confidence.double().numpy(),
        distance=chosen.clamp_min(0).sqrt().double().numpy(),
    )


def candidate_assignment(cost: torch.Tensor, candidates: torch.Tensor, mass_q: torch.Tensor, mass_db: torch.Tensor,
                         temperature: float = 0.25, iterations: int = 100) -> torch.Tensor:
    r"""For each query point, its partner among ``candidates`` by entropic optimal transport restricted to them.

    With :math:`c_{ij}` the squared embedding distance from query :math:`i` to its candidate :math:`j \in N(i)`
    (``cost``, (n, c); ``candidates``, (n, c) database indices) and the area masses :math:`a`, :math:`b`
    (normalised to one), Sinkhorn's scaling [1]_ on the sparse kernel :math:`K_{ij} = e^{-c_{ij}/\varepsilon}`
    approximates

    .. math::
        \min_{P \ge 0,\ \mathrm{supp}\,P \subseteq N}\ \langle P, c\rangle - \varepsilon H(P)
        \quad \text{s.t.}\quad P\mathbf{1} = a,\ P^\top\mathbf{1} = b,

    and each point takes :math:`\arg\max_j P_{ij}`. :math:`\varepsilon` = ``temperature`` × the median of the
    nearest candidates' costs, so the rule is free of the embedding's scale. Nearest neighbours let several points
    of a finely sampled region share one target vertex while a neighbour stays unclaimed; the column marginal
    spreads them by area. Database points in no candidate list keep a unit scaling (the constraint cannot hold
    there). Measured after the k = 499 level, default call, Euclidean proxy ×100: FAUST_r 20 pairs 1.628 → 1.608,
    graded FAUST_r 20 rotated pairs 2.060 → 2.027 (19 of 20 better, none worse; docs/global_matching.md, "Session 14").

    .. [1] M. Cuturi, "Sinkhorn Distances: Lightspeed Computation of Optimal Transport", NeurIPS 2013.
    """
    cost = cost.double().clamp_min(0)
    shifted = cost - cost.min(dim=1, keepdim=True).values
    eps = temperature * float(cost.min(dim=1).values.median().clamp_min(1e-30))
    kernel = torch.exp(-shifted / eps)
    a = mass_q.double() / mass_q.double().sum()
    b = mass_db.double() / mass_db.double().sum()
    n, c = candidates.shape
    # The kernel as a sparse matrix and its transpose: each scaling is a sparse product (3-4x faster than
    # gathering v over the candidates and scattering the columns back, the same sums in another order).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        kernel_q = torch.sparse_csr_tensor(torch.arange(0, n * c + 1, c, dtype=torch.long), candidates.reshape(-1),
                                           kernel.reshape(-1), size=(n, b.numel()))
        kernel_db = kernel_q.t().to_sparse_csr()
    v, unit = torch.ones_like(b), torch.ones_like(b)
    for _ in range(iterations):
        u = a / (kernel_q @ v).clamp_min(1e-300)
        column = kernel_db @ u
        v = torch.where(column > 0, b / column.clamp_min(1e-300), unit)
    plan = kernel * v[candidates]  # the row scaling u does not change a row's argmax
    return candidates.gather(1, plan.argmax(dim=1, keepdim=True))[:, 0]


def hard_maps_from_ot(x: SpectralShape, y: SpectralShape, ot: OTShellsResult, fac_spec: float, fac_norm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-resolution hard maps (X → Y, Y → X) from the OT stage's deformation: nearest neighbours in the
    product embedding at every vertex (valid beyond the OT sample, since the deformation is spectral)."""
    with torch.no_grad():
        k = ot.k
        phi_x, phi_y = x.evecs[:, :k], y.evecs[:, :k]
        x_star = smooth_source(x, k) + phi_x @ ot.tau
        y_k = smooth_target(y, k)
        n_x, n_y = vertex_normals_torch(x_star, x.faces), vertex_normals_torch(y_k, y.faces)
        alpha, beta = _scales(y_k, phi_y, n_y, fac_spec, fac_norm)
        e_x = _embedding(x_star, phi_x @ ot.C, n_x, alpha, beta)
        e_y = _embedding(y_k, phi_y, n_y, alpha, beta)
        return _nearest(e_x, e_y), _nearest(e_y, e_x)
