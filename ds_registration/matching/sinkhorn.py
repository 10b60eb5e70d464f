r"""Entropic optimal transport (Sinkhorn) in torch: stable at low temperature, fast, differentiable.

The plan of the entropic problem

.. math::
    P^\star = \arg\min_{P \in \Pi(a, b)} \langle P, D\rangle - \varepsilon H(P), \qquad
    P^\star_{ij} = \exp\big((f_i + g_j - D_{ij})/\varepsilon\big)

is found by alternating projections on the row and column marginals. Written in the log domain every
projection is a ``logsumexp`` over the whole n×m matrix (about 1.2 s at 5k×5k on two CPU cores). Here
the potentials start at the hard c-transforms :math:`f_i = \min_j D_{ij}`, :math:`g_j = \min_i(D_{ij}-f_i)`
(no exponential needed), which make the *stabilised kernel*
:math:`\tilde K_{ij} = \exp((f_i + g_j - D_{ij})/\varepsilon)` at most one with a one in every row and
column; the projections then run as scaling updates :math:`u \leftarrow a / \tilde K v`,
:math:`v \leftarrow b / \tilde K^\top u` — matrix–vector products, milliseconds at 5k×5k. This is the
absorption idea of Schmitzer (2019): scalings that leave a safe range are absorbed into the kernel, so
the scheme is as stable as the log domain at the method's low temperatures, for one exponential pass.

Deep Shells (Eisenberger et al. 2020) reads the plan out two ways: ``p`` with rows summing to one
(maps signals on Y to X: :math:`(pF)_i = \sum_j p_{ij}F_j`), and ``p_adj`` with the columns of the plan
normalised (maps signals on X to Y). :class:`TransportPlan` applies both without forming them.

References
----------
M. Cuturi, "Sinkhorn Distances: Lightspeed Computation of Optimal Transport", NeurIPS 2013.
B. Schmitzer, "Stabilized Sparse Scaling Algorithms for Entropy Regularized Transport Problems",
SIAM J. Sci. Comput. 41(3), 2019.
M. Eisenberger et al., "Deep Shells: Unsupervised Shape Correspondence with Optimal Transport", NeurIPS 2020.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

import torch

from ds_registration.display import CompactRepr

__all__ = ["TransportPlan", "sinkhorn", "squared_distances", "sinkhorn_dense_log", "flush_denormals",
           "sinkhorn_readouts", "AbsorptionNeeded"]

# Scalings beyond this range are absorbed into the potentials (exp(±50) is far from float64 limits).
_ABSORB = math.exp(50.0)
_MIN_EXPONENT = -60.0


@dataclasses.dataclass(repr=False)
class TransportPlan(CompactRepr):
    r"""An entropic plan :math:`P = \mathrm{diag}(u)\,\tilde K\,\mathrm{diag}(v)` kept in factored form.

    ``kernel`` is :math:`\tilde K` (n × m); ``u`` (n,) and ``v`` (m,) the scalings.
    """

    kernel: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor

    def plan(self) -> torch.Tensor:
        """The dense plan P (n × m); rows sum to ``a``, columns to ``b`` at convergence."""
        return self.u[:, None] * self.kernel * self.v[None, :]

    def rows(self, signal_y: torch.Tensor) -> torch.Tensor:
        r"""Apply the row-stochastic read-out: :math:`p\,F` with :math:`p_{ij} = P_{ij} / \sum_j P_{ij}`.

        ``signal_y`` is (m,) or (m, c) on Y; the result lives on X. The scaling ``u`` cancels.
        """
        s = signal_y if signal_y.dim() == 2 else signal_y[:, None]
        kv = self.kernel @ self.v
        out = (self.kernel @ (self.v[:, None] * s)) / kv[:, None]
        return out if signal_y.dim() == 2 else out[:, 0]

    def cols(self, signal_x: torch.Tensor) -> torch.Tensor:
        r"""Apply the column read-out: :math:`p^{adj} G` with :math:`p^{adj}_{ji} = P_{ij} / \sum_i P_{ij}`."""
        s = signal_x if signal_x.dim() == 2 else signal_x[:, None]
        # (sᵀ K)ᵀ rather than Kᵀ s: a row-major pass over K, several times faster than the transposed one.
        ktu = self.u @ self.kernel
        out = ((self.u[:, None] * s).T @ self.kernel).T / ktu[:, None]
        return out if signal_x.dim() == 2 else out[:, 0]

    def row_stochastic(self) -> torch.Tensor:
        """p (n × m), rows sum to one."""
        kv = self.kernel * self.v[None, :]
        return kv / kv.sum(dim=1, keepdim=True)

    def col_stochastic(self) -> torch.Tensor:
        """p_adj (m × n), rows sum to one (the plan's columns, normalised, transposed)."""
        ku = (self.u[:, None] * self.kernel).T
        return ku / ku.sum(dim=1, keepdim=True)

    def argmax_rows(self) -> torch.Tensor:
        """For each x, the y of largest plan mass (a hard map X → Y)."""
        return torch.argmax(self.kernel * self.v[None, :], dim=1)

    def argmax_cols(self) -> torch.Tensor:
        """For each y, the x of largest plan mass (a hard map Y → X)."""
        return torch.argmax(self.u[:, None] * self.kernel, dim=0)


@contextlib.contextmanager
def flush_denormals():
    """Within the block, treat subnormal floats as zero (restored to torch's default after).

    Kernel entries and their products with the scalings underflow into the subnormal range, where
    x86 arithmetic is one to two orders of magnitude slower; measured here, a 1500×1500 Sinkhorn ran
    9× faster with flushing. Their values are far below any mass that matters.
    """
    supported = torch.set_flush_denormal(True)
    try:
        yield supported
    finally:
        if supported:
            torch.set_flush_denormal(False)


def squared_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    r""":math:`D_{ij} = \lVert x_i - y_j \rVert^2` via one matrix product, clamped at zero."""
    xx = (x * x).sum(dim=1, keepdim=True)
    yy = (y * y).sum(dim=1)[None, :]
    if torch.is_grad_enabled() and (x.requires_grad or y.requires_grad):
        return (xx + yy - 2.0 * (x @ y.T)).clamp_min(0.0)
    # Inference: one fused product and in-place updates, no n × m temporaries.
    return torch.addmm(yy, x, y.T, alpha=-2.0).add_(xx).clamp_min_(0.0)


def sinkhorn(
    cost: torch.Tensor,
    epsilon: float,
    iterations: int,
    a: torch.Tensor | None = None,
    b: torch.Tensor | None = None,
) -> TransportPlan:
    r"""Entropic OT between marginals ``a`` (n,) and ``b`` (m,) for the cost matrix ``cost`` (n × m).

    Parameters
    ----------
    cost : (n, m) tensor
        :math:`D`; any scale (Deep Shells divides it by its mean first, see :func:`deep_shells_epsilon`).
    epsilon : float
        Temperature :math:`\varepsilon` (> 0): :math:`\log K = -D/\varepsilon`.
    iterations : int
        Number of (row, column) projection pairs; Deep Shells' reference uses 3, the paper 10.
    a, b : (n,), (m,) tensors, optional
        Marginals, each summing to one; uniform when omitted. Area marginals (vertex areas normalised)
        make the plan independent of how densely each region is sampled.

    Returns
    -------
    TransportPlan
        Differentiable in ``cost`` (autograd goes through every projection).

    Notes
    -----
    Iterations start from the hard c-transform potentials rather than from zero, a better start for a
    few projections (the fixed point is the same). Kernel entries below the dtype's range underflow to
    zero; their mass is below machine precision relative to the row and column maxima, which are one.
    """
    if epsilon <= 0:
        raise ValueError(f"epsilon must be positive, got {epsilon}")
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    if cost.dim() != 2 or cost.shape[0] == 0 or cost.shape[1] == 0:
        raise ValueError(f"cost must be a non-empty matrix, got shape {tuple(cost.shape)}")
    n, m = cost.shape
    dtype = cost.dtype
    a = torch.full((n,), 1.0 / n, dtype=dtype) if a is None else a.to(dtype)
    b = torch.full((m,), 1.0 / m, dtype=dtype) if b is None else b.to(dtype)
    if a.shape != (n,) or b.shape != (m,):
        raise ValueError(f"marginals must have shapes ({n},) and ({m},), got {tuple(a.shape)} and {tuple(b.shape)}")

    kernel, _, _ = _stabilised_kernel(cost, epsilon)
    u = torch.ones(n, dtype=dtype)
    v = torch.ones(m, dtype=dtype)
    for _ in range(iterations):
        u = a / (kernel @ v)
        v = b / (u @ kernel)
        if (u.detach().max() > _ABSORB) or (v.detach().max() > _ABSORB) or (u.detach().min() < 1 / _ABSORB):
            kernel = u[:, None] * kernel * v[None, :]
            u = torch.ones_like(u)
            v = torch.ones_like(v)
    return TransportPlan(kernel=kernel, u=u, v=v)


def _stabilised_kernel(cost: torch.Tensor, epsilon: float):
    r""":math:`\tilde K = \exp(-(D_{ij} - r_i - c_j)/\varepsilon)` with :math:`r_i = \min_j D_{ij}`,
    :math:`c_j = \min_i (D_{ij} - r_i)`: every entry is at most one and every row and column holds a one,
    so no scaling update can overflow or divide by an underflowed sum."""
    if not (torch.is_grad_enabled() and cost.requires_grad):
        # Inference: the same arithmetic in place on one copy (a 5k × 5k kernel is 100 MB a pass), and the minima
        # by amin, which skips the indices: the same values, the column minimum 10-16x faster (2.5k-5k points).
        r = cost.amin(dim=1)
        work = cost - r[:, None]
        c = work.amin(dim=0)
        return work.sub_(c[None, :]).div_(-epsilon).clamp_(min=_MIN_EXPONENT).exp_(), r, c
    # Not detached: the starting potentials depend on the cost, and after a finite number of
    # iterations so does the plan (min is differentiable almost everywhere).
    r = cost.min(dim=1).values
    c = (cost - r[:, None]).min(dim=0).values
    # The exponent is floored at -60: exp(-60) ~ 1e-26 is negligible next to the ones in every row and
    # column, and it keeps the kernel out of float32's subnormal range, where every later product
    # runs about a hundred times slower on x86 CPUs.
    return torch.exp(((cost - r[:, None] - c[None, :]) / (-epsilon)).clamp_min(_MIN_EXPONENT)), r, c


def sinkhorn_dense_log(cost: torch.Tensor, epsilon: float, iterations: int, a=None, b=None) -> torch.Tensor:
    """Plain log-domain Sinkhorn returning the dense plan: the slow, obviously-correct reference.

    It starts from the same potentials as :func:`sinkhorn` (the row and column minima of the cost),
    so after the same number of iterations both give the same plan up to rounding.
    """
    n, m = cost.shape
    dtype = cost.dtype
    log_a = torch.log(torch.full((n,), 1.0 / n, dtype=dtype) if a is None else a.to(dtype))
    log_b = torch.log(torch.full((m,), 1.0 / m, dtype=dtype) if b is None else b.to(dtype))
    _, r, c = _stabilised_kernel(cost, epsilon)
    log_k = (-(cost - r[:, None] - c[None, :]) / epsilon).clamp_min(_MIN_EXPONENT) - (r[:, None] + c[None, :]) / epsilon
    f = r / epsilon
    g = c / epsilon
    for _ in range(iterations):
        f = log_a - torch.logsumexp(log_k + g[None, :], dim=1)
        g = log_b - torch.logsumexp(log_k + f[:, None], dim=0)
    return torch.exp(log_k + f[:, None] + g[None, :])


class AbsorptionNeeded(RuntimeError):
    """:func:`sinkhorn_readouts` met scalings outside the safe range: use :func:`sinkhorn` (which absorbs them)."""


def sinkhorn_readouts(
    x: torch.Tensor,
    y: torch.Tensor,
    epsilon: float,
    iterations: int,
    a: torch.Tensor,
    b: torch.Tensor,
    rows_signal: torch.Tensor,
    cols_signal: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Sinkhorn on the mean-normalised cost :math:`D/\bar D`, :math:`D_{ij} = \lVert x_i - y_j\rVert^2`, and
    the plan's two read-outs, fused into one differentiable step with a hand-written backward pass.

    Returns ``(plan.rows(rows_signal), plan.cols(cols_signal))`` for ``plan = sinkhorn(cost, epsilon,
    iterations, a, b)`` with ``cost = squared_distances(x, y) / mean`` (the mean detached) — the same
    arithmetic as those functions, so the values agree to float rounding; ``rows_signal`` is (m, c1) on
    Y, ``cols_signal`` (n, c2) on X (pass every signal the plan will be applied to, concatenated).

    Why: autograd through the unrolled iterations and read-outs materialises one n × m gradient per
    matrix–vector product and sums them. Every one of those gradients is an outer product, so
    :math:`\partial L/\partial \tilde K = A B^\top` with thin A (n × R), B (m × R); here it is formed
    once, and the rest of the backward pass (through the stabilising minima, the clamp and the squared
    distances) runs in place on that one matrix. The forward pass keeps a single n × m buffer (the cost,
    turned into the kernel in place).

    Differences from autograd, below float precision: kernel entries at the exponent floor
    (:math:`e^{-60}`) pass their (negligible) gradient instead of zero. Raises :class:`AbsorptionNeeded`
    when a scaling leaves the safe range (where :func:`sinkhorn` would absorb it into the kernel): the
    caller falls back to the autograd path.
    """
    return _SinkhornReadouts.apply(x, y, a, b, rows_signal, cols_signal, float(epsilon), int(iterations))


class _BufferPool:
    """n × m work matrices handed from one fused Sinkhorn step to the next.

    A fresh 16 MB tensor costs its first touch (page faults: measured here, a copy into a new 2000 × 2000
    buffer took 10–20 ms against 2 ms into a used one), and training makes dozens per pair. The kernels
    saved for the backward pass and its gradient buffer come back here when that pass is done.
    """

    def __init__(self, keep: int = 24):
        self.keep = keep
        self._free: dict = {}

    def take(self, shape, dtype, device) -> torch.Tensor:
        free = self._free.get((tuple(shape), dtype, str(device)))
        return free.pop() if free else torch.empty(shape, dtype=dtype, device=device)

    def give(self, tensor: torch.Tensor) -> None:
        free = self._free.setdefault((tuple(tensor.shape), tensor.dtype, str(tensor.device)), [])
        if len(free) < self.keep:
            free.append(tensor)


_POOL = _BufferPool()


class _SinkhornReadouts(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y, a, b, rows_signal, cols_signal, epsilon, iterations):
        n, m = x.shape[0], y.shape[0]
        dtype, device = x.dtype, x.device
        a, b = a.to(dtype), b.to(dtype)
        # squared_distances (gradient form): xx + yy - 2 x yᵀ, clamped at zero
        xx = (x * x).sum(dim=1, keepdim=True)
        yy = (y * y).sum(dim=1)[None, :]
        work = torch.addmm(yy, x, y.T, alpha=-2.0, out=_POOL.take((n, m), dtype, device)).add_(xx)
        # _stabilised_kernel's row minima, taken before the clamp and the scaling (both monotone, so the same minima):
        # only rows whose minimum is negative hold the rounding negatives the clamp zeroes, found without a full pass.
        r, arg_r = work.min(dim=1)
        rows = (r < 0).nonzero()[:, 0]
        if rows.numel():
            hits = (work[rows] < 0).nonzero()
            negative = torch.stack([rows[hits[:, 0]], hits[:, 1]], dim=1)
        else:
            negative = torch.empty((0, 2), dtype=torch.long, device=device)
        work.clamp_min_(0.0)
        scale = work.mean().clamp_min(1e-30)
        work.div_(scale)
        # _stabilised_kernel: r = row minima, c = column minima of cost - r
        r = r.clamp_min(0.0).div_(scale)
        work.sub_(r[:, None])
        c = work.amin(dim=0)
        # torch.min's index (the first minimum) without its slow strided pass: the first row holding c_j
        hits = (work == c[None, :]).nonzero()
        arg_c = torch.full((m,), n, dtype=torch.long, device=device).scatter_reduce_(0, hits[:, 1], hits[:, 0], "amin")
        kernel = work.sub_(c[None, :]).div_(-epsilon).clamp_min_(_MIN_EXPONENT).exp_()
        u = torch.ones(n, dtype=dtype, device=device)
        v = torch.ones(m, dtype=dtype, device=device)
        trace = []
        for _ in range(iterations):
            v_prev = v
            p = kernel @ v
            u = a / p
            q = u @ kernel
            v = b / q
            trace.append((v_prev, p, u, q, v))
            if (u.max() > _ABSORB) or (v.max() > _ABSORB) or (u.min() < 1 / _ABSORB):
                raise AbsorptionNeeded("Sinkhorn scalings left the safe range")
        c1 = rows_signal.shape[1]
        c2 = cols_signal.shape[1]
        rk = kernel @ torch.cat([v[:, None] * rows_signal, v[:, None]], dim=1)  # (n, c1 + 1): K(v s), K v
        ck = (torch.cat([u[:, None] * cols_signal, u[:, None]], dim=1).T @ kernel).T  # (m, c2 + 1): Kᵀ(u s), Kᵀ u
        kv, ktu = rk[:, c1], ck[:, c2]
        rows_out = rk[:, :c1] / kv[:, None]
        cols_out = ck[:, :c2] / ktu[:, None]
        ctx.save_for_backward(x, y, kernel, rows_signal, cols_signal, rows_out, cols_out, kv, ktu, arg_r, arg_c, negative)
        ctx.trace, ctx.scale, ctx.epsilon, ctx.spent = trace, scale, epsilon, False
        return rows_out, cols_out

    @staticmethod
    def backward(ctx, g_rows, g_cols):
        if ctx.spent:
            raise RuntimeError("sinkhorn_readouts: backward through the same step twice is not supported")
        ctx.spent = True
        x, y, kernel, s1, s2, rows_out, cols_out, kv, ktu, arg_r, arg_c, negative = ctx.saved_tensors
        trace = ctx.trace
        n, m = kernel.shape
        u, v = trace[-1][2], trace[-1][4]
        if g_rows is None:
            g_rows = torch.zeros_like(rows_out)
        if g_cols is None:
            g_cols = torch.zeros_like(cols_out)
        # read-outs: rows = N / kv with N = K (v s1); cols = N' / ktu with N' = Kᵀ(u s2)
        d_n = g_rows / kv[:, None]
        d_kv = -(g_rows * rows_out).sum(dim=1) / kv
        d_n2 = g_cols / ktu[:, None]
        d_ktu = -(g_cols * cols_out).sum(dim=1) / ktu
        c1, c2 = s1.shape[1], s2.shape[1]
        kt_rows = (torch.cat([d_n, d_kv[:, None]], dim=1).T @ kernel).T  # (m, c1 + 1)
        k_cols = kernel @ torch.cat([d_n2, d_ktu[:, None]], dim=1)  # (n, c2 + 1)
        dv = (s1 * kt_rows[:, :c1]).sum(dim=1) + kt_rows[:, c1]
        du = (s2 * k_cols[:, :c2]).sum(dim=1) + k_cols[:, c2]
        d_s1 = v[:, None] * kt_rows[:, :c1] if ctx.needs_input_grad[4] else None
        d_s2 = u[:, None] * k_cols[:, :c2] if ctx.needs_input_grad[5] else None
        left = [d_n, d_kv[:, None], u[:, None] * s2, u[:, None]]  # ∂L/∂K = Σ left_r right_rᵀ
        right = [v[:, None] * s1, v[:, None], d_n2, d_ktu[:, None]]
        for v_prev, p, u_t, q, v_t in reversed(trace):
            d_q = -dv * v_t / q  # v = b / q
            du = du + kernel @ d_q  # q = uᵀ K
            left.append(u_t[:, None])
            right.append(d_q[:, None])
            d_p = -du * u_t / p  # u = a / p
            dv = d_p @ kernel  # p = K v_prev
            left.append(d_p[:, None])
            right.append(v_prev[:, None])
            du = torch.zeros_like(du)
        grad = torch.mm(torch.cat(left, dim=1), torch.cat(right, dim=1).T, out=_POOL.take((n, m), kernel.dtype, kernel.device))  # ∂L/∂K
        grad.mul_(kernel).mul_(-1.0 / ctx.epsilon)  # through exp and the division by -ε: ∂L/∂cost, direct part
        d_c = -grad.sum(dim=0)
        d_r = -grad.sum(dim=1)
        cols = torch.arange(m, device=grad.device)
        grad.index_put_((arg_c, cols), d_c, accumulate=True)  # c_j = min_i (cost_ij - r_i)
        d_r = d_r - torch.zeros_like(d_r).index_add_(0, arg_c, d_c)
        grad.index_put_((torch.arange(n, device=grad.device), arg_r), d_r, accumulate=True)  # r_i = min_j cost_ij
        grad.div_(ctx.scale)
        if negative.numel():
            grad[negative[:, 0], negative[:, 1]] = 0.0  # clamp_min(0) of the squared distances
        d_x = 2.0 * x * grad.sum(dim=1)[:, None] - 2.0 * (grad @ y) if ctx.needs_input_grad[0] else None
        d_y = 2.0 * y * grad.sum(dim=0)[:, None] - 2.0 * (x.T @ grad).T if ctx.needs_input_grad[1] else None
        _POOL.give(grad)
        _POOL.give(kernel)
        return d_x, d_y, None, None, d_s1, d_s2, None, None
