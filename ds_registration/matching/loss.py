r"""The unsupervised Deep Shells loss (METHOD.md §4): the mean OT-shells level energy of a pair.

For a pair (X, Y) of prepared shapes the features :math:`G_x, G_y` give an initial plan by Sinkhorn on
:math:`\lVert G_x(i) - G_y(j)\rVert^2`; the differentiable OT shells run the training schedule on
``samples`` vertices drawn per shape, and the loss is :math:`\frac1L\sum_k E_k`. Used by training, by
test-time adaptation, and nowhere needs labels.
"""

from __future__ import annotations

import weakref
from typing import Sequence

import numpy as np
import torch

from ds_registration.config import Config
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.matching.features import SpectralConvFeatures, spectral_lowpass
from ds_registration.matching.shells import SpectralShape, ot_shells, shell_weights, solve_deformation, vertex_normals_torch
from ds_registration.matching.sinkhorn import AbsorptionNeeded, sinkhorn, sinkhorn_readouts, squared_distances

__all__ = ["pair_loss", "pair_loss_reference", "chirality_loss", "sampled_spectral_shape", "lowpass_principal_directions"]


def lowpass_principal_directions(shapes: Sequence[PreparedShape], out_channels: int, num_eigenpairs: int) -> np.ndarray:
    r"""The ``out_channels`` principal directions (C_in × C_out) of the low-passed SHOT
    :math:`\Phi\Phi^\top A F` over ``shapes``, area-weighted: the projection that keeps most of the
    descriptor's variance, used to start training from the untrained matcher."""
    dim = shapes[0].shot.shape[1]
    second, first, total = np.zeros((dim, dim)), np.zeros(dim), 0.0
    for p in shapes:
        f = spectral_lowpass(p.shot, p.evecs[:, :num_eigenpairs], p.mass)
        w = p.mass / p.mass.sum()
        second += (f * w[:, None]).T @ f
        first += w @ f
        total += 1.0
    cov = second / total - np.outer(first / total, first / total)
    _, vectors = np.linalg.eigh(cov)
    directions = vectors[:, ::-1][:, :out_channels]
    return directions * np.where(directions.sum(axis=0) < 0, -1.0, 1.0)  # a fixed sign per direction


def sampled_spectral_shape(prepared: PreparedShape, k: int, count: int, rng: np.random.Generator,
                           rotation: "np.ndarray | None" = None) -> SpectralShape:
    """A :class:`SpectralShape` of ``prepared`` with ``count`` vertices drawn uniformly by ``rng`` as its OT sample
    (marginals: their vertex areas); ``rotation`` (3 × 3) turns its vertices (augmentation)."""
    n = prepared.n_vertices
    sample = np.sort(rng.choice(n, size=min(count, n), replace=False))
    vertices = prepared.vertices if rotation is None else prepared.vertices @ np.asarray(rotation).T
    return SpectralShape(
        vertices=torch.tensor(vertices, dtype=torch.float32),
        evecs=torch.tensor(prepared.evecs[:, :k], dtype=torch.float32),
        evals=torch.tensor(prepared.evals[:k], dtype=torch.float32),
        mass=torch.tensor(prepared.mass, dtype=torch.float32),
        faces=torch.tensor(prepared.shape.faces, dtype=torch.long),
        sample=torch.as_tensor(sample, dtype=torch.long),
        sample_weights=torch.tensor(prepared.mass[sample], dtype=torch.float32),
    )


def pair_loss_reference(model: SpectralConvFeatures, x: PreparedShape, y: PreparedShape, config: Config, rng: np.random.Generator,
                        samples: int, rotations: "tuple[np.ndarray, np.ndarray] | None" = None) -> torch.Tensor:
    """The unsupervised loss of one pair, written plainly: features, :func:`sinkhorn`, :func:`ot_shells`, autograd
    through all of it. The reference that :func:`pair_loss` (fused, several times faster) is tested against, and its
    fallback when a Sinkhorn scaling needs absorbing."""
    mc, fc = config.matching, config.features
    k = max(max(mc.schedule) + 8, fc.num_eigenpairs)
    rx, ry = rotations if rotations is not None else (None, None)
    xs, ys = sampled_spectral_shape(x, k, samples, rng, rx), sampled_spectral_shape(y, k, samples, rng, ry)
    area = mc.marginals == "area"

    def feats(p: PreparedShape, s: SpectralShape) -> torch.Tensor:
        kf = fc.num_eigenpairs
        g = model(torch.tensor(p.shot, dtype=torch.float32), s.evals[:kf], s.evecs[:, :kf], s.mass)
        return g[s.sample]

    cost = squared_distances(feats(x, xs), feats(y, ys))
    cost = cost / cost.mean().detach().clamp_min(1e-30)
    plan = sinkhorn(cost, 2.0 * mc.sigma**2, mc.feature_sinkhorn_iterations, xs.weights(area), ys.weights(area))
    result = ot_shells(
        xs, ys, plan, mc.schedule, sigma=mc.sigma, iterations=mc.sinkhorn_iterations, area_marginals=area,
        fac_spec=mc.fac_spec, fac_norm=mc.fac_norm, ridge=mc.ridge,
    )
    return torch.stack(result.energies).mean()


def pair_loss(model: SpectralConvFeatures, x: PreparedShape, y: PreparedShape, config: Config, rng: np.random.Generator,
              samples: int, device: "str | torch.device | None" = None,
              rotations: "tuple[np.ndarray, np.ndarray] | None" = None) -> torch.Tensor:
    """The unsupervised loss of one pair: mean OT-shells level energy from the learned features.

    The same maths and the same random draws as :func:`pair_loss_reference`, computed faster: the per-shape
    constants (the spectral transform of SHOT, the smoothed shapes and their normals) are kept between calls,
    the features are synthesised at the sampled vertices only, and every Sinkhorn with its read-outs is one
    :func:`~ds_registration.matching.sinkhorn.sinkhorn_readouts` step with a hand-written backward pass.
    ``device`` (default: the model's) is where the computation runs; the shapes' constants are copied there once.
    ``rotations`` (two 3 × 3 matrices) turn the shapes' vertices first (augmentation; the features do not change).
    """
    mc, fc = config.matching, config.features
    k = max(max(mc.schedule) + 8, fc.num_eigenpairs)
    device = torch.device(device) if device is not None else model.filter.weight.device
    n_x, n_y = x.n_vertices, y.n_vertices
    sample_x = np.sort(rng.choice(n_x, size=min(samples, n_x), replace=False))
    sample_y = np.sort(rng.choice(n_y, size=min(samples, n_y), replace=False))
    cx, cy = _constants(x, k, fc.num_eigenpairs, device), _constants(y, k, fc.num_eigenpairs, device)
    if rotations is not None:
        cx, cy = (_Rotated(c, r) for c, r in zip((cx, cy), rotations))
    try:
        return _pair_loss_fused(model, cx, cy, sample_x, sample_y, config, device)
    except AbsorptionNeeded:
        if device.type != "cpu":
            raise RuntimeError("a Sinkhorn scaling needs absorbing, which only the CPU path does; train on the CPU") from None
        replay = _Replay([sample_x, sample_y])
        return pair_loss_reference(model, x, y, config, replay, samples, rotations)


def chirality_loss(model: SpectralConvFeatures, x: PreparedShape, mirror: PreparedShape, twin: np.ndarray, config: Config,
                   rng: np.random.Generator, samples: int, device: "str | torch.device | None" = None,
                   lateral: float = 0.1) -> torch.Tensor:
    r"""How much the features confuse a shape's left with its right: a two-way choice per lateral vertex.

    ``mirror`` is :math:`X^m`, the mirror image of :math:`x` vertex for vertex, and ``twin`` the map
    :math:`\sigma` from :math:`X` to :math:`X^m` that keeps each point at its place of the body
    (:mod:`ds_registration.learning.twins`); the identity :math:`v \mapsto v` is the mirrored map (vertex :math:`v` of
    :math:`X^m` is the reflection of :math:`v`, so it sits where :math:`v`'s twin on the other side does). With the
    features :math:`G` and the matcher's normalised cost :math:`c(v, w) = \lVert G_X(v) - G_{X^m}(w)\rVert^2 / \bar c`
    (:math:`\bar c` its mean over the samples, held constant), a Sinkhorn plan at :math:`\varepsilon = 2\sigma^2`
    weighs the two readings of :math:`v` by :math:`e^{-c/\varepsilon}`, so the loss is the cross-entropy of choosing
    the right one,

    .. math::
        L = \frac{1}{|S|} \sum_{v \in S} \log\bigl(1 + e^{(c(v, \sigma(v)) - c(v, v)) / \varepsilon}\bigr),

    over the ``samples`` vertices drawn by ``rng`` that lie farther than ``lateral`` :math:`\sqrt{\text{area}}` from
    their twin (on the midline both readings are right). It is :math:`\log 2` for features blind to orientation and
    tends to 0 as they tell the sides apart. SHOT carries the orientation (its local frame is right-handed); the
    spectral convolution decides whether the features keep it.
    """
    mc, fc = config.matching, config.features
    k = max(max(mc.schedule) + 8, fc.num_eigenpairs)
    device = torch.device(device) if device is not None else model.filter.weight.device
    twin = np.asarray(twin, dtype=np.int64)
    if twin.shape != (x.n_vertices,) or mirror.n_vertices != x.n_vertices:
        raise ValueError(f"the twin map must give one vertex of the {x.n_vertices}-vertex mirror image per vertex")
    sample = np.sort(rng.choice(x.n_vertices, size=min(samples, x.n_vertices), replace=False))
    away = np.linalg.norm(x.vertices[sample] - x.vertices[twin[sample]], axis=1) > lateral * np.sqrt(x.mass.sum())
    cx, cm = _constants(x, k, fc.num_eigenpairs, device), _constants(mirror, k, fc.num_eigenpairs, device)
    if not away.any():
        return model.filter.bias.sum() * 0.0
    idx = lambda a: torch.as_tensor(a, dtype=torch.long, device=device)
    g = _features_at(model, cx, idx(sample[away]), fc.num_eigenpairs)
    g_place = _features_at(model, cm, idx(twin[sample[away]]), fc.num_eigenpairs)
    g_mirror_sample = _features_at(model, cm, idx(sample), fc.num_eigenpairs)
    g_mirror = g_mirror_sample[torch.as_tensor(away, device=device)]
    scale = squared_distances(g, g_mirror_sample).mean().detach().clamp_min(1e-30)
    eps = 2.0 * mc.sigma**2
    margin = (((g - g_place) ** 2).sum(1) - ((g - g_mirror) ** 2).sum(1)) / (scale * eps)
    return torch.nn.functional.softplus(margin).mean()


class _Replay:
    """Stands in for the generator in :func:`pair_loss_reference`: hands back the samples already drawn."""

    def __init__(self, draws):
        self._draws = list(draws)

    def choice(self, *args, **kwargs):
        return self._draws.pop(0)


class _ShapeConstants:
    """Tensors of one prepared shape that every training pair reuses (on one device)."""

    def __init__(self, p: PreparedShape, k: int, kf: int, device: torch.device):
        f32 = dict(dtype=torch.float32, device=device)
        self.vertices = torch.tensor(p.vertices, **f32)
        self.evecs = torch.tensor(p.evecs[:, :k], **f32)
        self.evals = torch.tensor(p.evals[:k], **f32)
        self.mass = torch.tensor(p.mass, **f32)
        self.faces = torch.tensor(p.shape.faces, dtype=torch.long, device=device)
        shot = torch.tensor(p.shot, **f32)
        # Φᵀ A F: the first step of SpectralConvFeatures.forward, constant per shape.
        self.spectrum = self.evecs[:, :kf].T @ (self.mass[:, None] * shot)
        self.massv = self.mass[:, None] * self.vertices
        self._smooth: dict = {}

    def smooth(self, k: int):
        """(X_k, Y_k, normals of Y_k) at all vertices, as shells.smooth_source / smooth_target compute them."""
        if k not in self._smooth:
            phi = self.evecs[:, :k]
            x_k = phi @ (phi.T @ self.massv)
            k_prime, w = shell_weights(k)
            k_prime = min(k_prime, self.evecs.shape[1])
            w = torch.as_tensor(w[:k_prime], dtype=self.vertices.dtype, device=self.vertices.device)
            phi_p = self.evecs[:, :k_prime]
            y_k = phi_p @ (w[:, None] * (phi_p.T @ self.massv))
            self._smooth[k] = (x_k, y_k, vertex_normals_torch(y_k, self.faces))
        return self._smooth[k]


class _Rotated:
    """:class:`_ShapeConstants` of the shape turned by a rotation R: the smoothed shapes and normals are linear in
    the vertices, so they turn with them (X_k Rᵀ); the spectral quantities do not change."""

    def __init__(self, constants: _ShapeConstants, rotation: np.ndarray):
        self._c = constants
        self._r = torch.as_tensor(np.asarray(rotation).T, dtype=constants.vertices.dtype, device=constants.vertices.device)
        self._smooth: dict = {}

    def __getattr__(self, name):
        return getattr(self._c, name)

    def smooth(self, k: int):
        if k not in self._smooth:
            self._smooth[k] = tuple(t @ self._r for t in self._c.smooth(k))
        return self._smooth[k]


_CONSTANTS: "weakref.WeakKeyDictionary[PreparedShape, dict]" = weakref.WeakKeyDictionary()


def _constants(p: PreparedShape, k: int, kf: int, device: torch.device) -> _ShapeConstants:
    per_shape = _CONSTANTS.setdefault(p, {})
    key = (k, kf, str(device))
    if key not in per_shape:
        per_shape[key] = _ShapeConstants(p, k, kf, device)
    return per_shape[key]


def _embedding(geometry, spectral, normals, alpha, beta):
    """shells' product embedding [X, α Φ C, β n]."""
    return torch.cat([geometry, alpha * spectral, beta * normals], dim=1)


def _scales(y_geom, y_spec, y_normals, fac_spec: float, fac_norm: float):
    """shells' channel weights α = f_spec ‖Y_k‖ / ‖Φ_y‖, β = f_norm ‖Y_k‖ / ‖n(Y_k)‖."""
    y_norm = y_geom.norm()
    return fac_spec * y_norm / y_spec.norm().clamp_min(1e-12), fac_norm * y_norm / y_normals.norm().clamp_min(1e-12)


def _features_at(model: SpectralConvFeatures, c: _ShapeConstants, sample: torch.Tensor, kf: int) -> torch.Tensor:
    r"""``model(shot, evals, evecs, mass)[sample]``, computed at the sampled rows only, and without the
    (k × C_in × C_out) filter tensor: :math:`\hat G_{i,m} = \sum_{j,l} \cos(\pi j\lambda_i/T)\,\hat F_{i,l}\,w_{l,m,j}
    + \sum_l \hat F_{i,l} b_{l,m}` as one matrix product (the same sums in another order)."""
    evals = c.evals[:kf]
    cin, cout, nj = model.in_channels, model.out_channels, model.num_cosines
    j = torch.arange(nj, dtype=evals.dtype, device=evals.device)
    basis = torch.cos(torch.pi * evals[:, None] * j[None, :] / model.frequency_range).to(model.filter.weight.dtype)
    spectrum = c.spectrum.to(basis.dtype)
    z = (basis[:, :, None] * spectrum[:, None, :]).reshape(kf, nj * cin)  # (k, J·C_in): cos_j(λ_i) F̂_{i,l}
    w = model.filter.weight.view(cin, cout, nj).permute(2, 0, 1).reshape(nj * cin, cout)  # w[(j, l), m]
    out_spectrum = z @ w + spectrum @ model.filter.bias.view(cin, cout)
    out = c.evecs[sample, :kf].to(out_spectrum.dtype) @ out_spectrum
    return torch.relu(out) if model.nonlinearity else out


def _pair_loss_fused(model, cx: _ShapeConstants, cy: _ShapeConstants, sample_x, sample_y, config: Config, device) -> torch.Tensor:
    mc, fc = config.matching, config.features
    ix = torch.as_tensor(sample_x, dtype=torch.long, device=device)
    iy = torch.as_tensor(sample_y, dtype=torch.long, device=device)
    area = mc.marginals == "area"

    def marginal(c: _ShapeConstants, idx):
        w = c.mass[idx] if area else torch.ones(len(idx), dtype=c.mass.dtype, device=device)
        return w / w.sum()

    a, b = marginal(cx, ix), marginal(cy, iy)
    row_w = (a * a.numel(), b * b.numel()) if area else None  # shells._row_weights
    eps = 2.0 * mc.sigma**2
    schedule = list(mc.schedule)

    def next_signals(k):
        """What the plan will be applied to at level k: (on Y: Φ_y, Y_k), (on X: Φ_x, X_k), at the samples."""
        x_k = cx.smooth(k)[0][ix]
        y_k = cy.smooth(k)[1][iy]
        return cy.evecs[iy, :k], y_k, cx.evecs[ix, :k], x_k

    gx, gy = _features_at(model, cx, ix, fc.num_eigenpairs), _features_at(model, cy, iy, fc.num_eigenpairs)
    phi_y_s, y_k_s, phi_x_s, x_k_s = next_signals(schedule[0])
    rows, cols = sinkhorn_readouts(gx, gy, eps, mc.feature_sinkhorn_iterations, a, b,
                                   torch.cat([phi_y_s, y_k_s], dim=1), torch.cat([phi_x_s, x_k_s], dim=1))
    energies = []
    for level, k in enumerate(schedule):
        k_rows = {id(phi_y_s): rows[:, :k], id(y_k_s): rows[:, k:]}
        k_cols = {id(phi_x_s): cols[:, :k], id(x_k_s): cols[:, k:]}
        C, tau = solve_deformation(phi_x_s, phi_y_s, x_k_s, y_k_s, lambda s: k_rows[id(s)], lambda s: k_cols[id(s)],
                                   mc.ridge, row_w)
        phi_x = cx.evecs[:, :k]
        x_k_full, y_k_full, n_y_full = cx.smooth(k)[0], cy.smooth(k)[1], cy.smooth(k)[2]
        x_star = x_k_full + phi_x @ tau
        n_x = vertex_normals_torch(x_star, cx.faces)
        alpha, beta = _scales(y_k_s, phi_y_s, n_y_full[iy], mc.fac_spec, mc.fac_norm)
        e_x = _embedding(x_star[ix], (phi_x[ix] @ C), n_x[ix], alpha, beta)
        e_y = _embedding(y_k_s, phi_y_s, n_y_full[iy], alpha, beta)
        xs, ys = x_star[ix], y_k_s
        row_sig, col_sig = [ys], [xs]
        if level + 1 < len(schedule):
            phi_y_s, y_k_s, phi_x_s, x_k_s = next_signals(schedule[level + 1])
            row_sig += [phi_y_s, y_k_s]
            col_sig += [phi_x_s, x_k_s]
        rows_all, cols_all = sinkhorn_readouts(e_x, e_y, eps, mc.sinkhorn_iterations, a, b, torch.cat(row_sig, dim=1),
                                               torch.cat(col_sig, dim=1))
        energies.append(((xs - rows_all[:, :3]) ** 2).sum() + ((cols_all[:, :3] - ys) ** 2).sum())
        rows, cols = rows_all[:, 3:], cols_all[:, 3:]
    return torch.stack(energies).mean()
