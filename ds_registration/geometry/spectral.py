r"""Cotangent Laplacian, lumped mass matrix and a fast exact eigensolver.

Everything here is plain arrays in, plain arrays out: no file I/O, no
configuration, no global state.  The three public functions are

* :func:`cotangent_stiffness` -- the cotangent stiffness matrix :math:`W`,
* :func:`lumped_mass` -- the barycentric (lumped) mass vector :math:`a`,
* :func:`laplacian_eigenpairs` -- the :math:`k` smallest eigenpairs of
  the generalised problem :math:`W\phi = \lambda A\phi`,
  :math:`A=\mathrm{diag}(a)`.

Convention
----------
The stiffness matrix uses the textbook weights
:math:`w_{ij} = \tfrac12(\cot\alpha_{ij} + \cot\beta_{ij})`, so that
:math:`\phi^\top W\phi = \int_S \lVert\nabla\phi\rVert^2` for piecewise
linear :math:`\phi` and the generalised eigenvalues converge to those of the
Laplace--Beltrami operator (unit sphere: :math:`l(l+1)`, multiplicity
:math:`2l+1`).  The Deep Shells reference implementation uses
:math:`w_{ij} = \cot\alpha_{ij} + \cot\beta_{ij}`, i.e. **twice** our
matrix, hence its eigenvalues are twice ours (eigenvectors are identical).
Multiply our eigenvalues by 2 to compare with numbers produced by it.

Units: with vertex positions in metres, :math:`W` is dimensionless, the mass
is in m\ :sup:`2` and eigenvalues are in m\ :sup:`-2`.

References
----------
.. [1] U. Pinkall, K. Polthier, "Computing discrete minimal surfaces and
   their conjugates", Experimental Mathematics 2(1), 1993.
.. [2] M. Meyer, M. Desbrun, P. Schroeder, A. H. Barr, "Discrete
   differential-geometry operators for triangulated 2-manifolds",
   VisMath 2002.
.. [3] M. Eisenberger, A. Toker, L. Leal-Taixe, D. Cremers, "Deep Shells:
   Unsupervised shape correspondence with optimal transport", NeurIPS 2020.
.. [4] T. Ericsson, A. Ruhe, "The spectral transformation Lanczos method for
   the numerical solution of large sparse generalized symmetric eigenvalue
   problems", Math. Comp. 35(152), 1980.
.. [5] R. G. Grimes, J. G. Lewis, H. D. Simon, "A shifted block Lanczos
   algorithm for solving sparse symmetric generalized eigenproblems",
   SIAM J. Matrix Anal. Appl. 15(1), 1994 (spectrum slicing with inertia
   checks).
"""

from __future__ import annotations

import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.sparse.csgraph import reverse_cuthill_mckee
from threadpoolctl import threadpool_limits

__all__ = ["cotangent_stiffness", "lumped_mass", "laplacian_eigenpairs"]

logger = logging.getLogger(__name__)

#: default clip for |cot| of a single angle (a 0.006 degree sliver angle)
COT_CLIP = 1e4
#: default relative floor of the cross-product norm (times mean edge length^2)
AREA_EPS = 1e-12


# --------------------------------------------------------------------------
# mesh operators
# --------------------------------------------------------------------------
def _check_mesh(vertices, faces):
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {F.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError("vertices contain NaN or inf")
    if F.size and not np.issubdtype(F.dtype, np.integer):
        if not np.all(np.equal(np.mod(F, 1), 0)):
            raise ValueError("faces must contain integer vertex indices")
    F = F.astype(np.int64, copy=False)
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(
            f"face indices must lie in [0, {len(V) - 1}], "
            f"got [{F.min()}, {F.max()}]"
        )
    return V, F


def _corner_geometry(V, F, eps):
    """Per-face doubled area and per-corner edge dot products.

    Returns ``cross`` of shape (m,) (the norm of the edge cross product, i.e.
    twice the face area) and ``dots`` of shape (m, 3) where ``dots[:, c]`` is
    the dot product of the two edges leaving corner ``c``; and the boolean
    mask of faces whose cross norm is above the degeneracy floor.
    """
    P = V[F]  # (m, 3, 3): face, corner, xyz
    e = P[:, [1, 2, 0]] - P[:, [0, 1, 2]]  # e[:, c]: corner c -> c+1
    cross = np.linalg.norm(np.cross(e[:, 0], e[:, 1]), axis=1)
    # corner c: edges to c+1 (e[:, c]) and to c+2 (-e[:, c-1])
    dots = -np.einsum("mcx,mcx->mc", e, e[:, [2, 0, 1]])
    if len(F):
        scale = float(np.mean(np.einsum("mcx,mcx->mc", e, e)))
    else:
        scale = 0.0
    ok = cross > eps * scale
    return cross, dots, ok


def cotangent_stiffness(vertices, faces, *, cot_clip=COT_CLIP, eps=AREA_EPS):
    r"""Cotangent stiffness matrix (positive semi-definite Laplacian).

    .. math::
        W_{ij} = -w_{ij},\qquad W_{ii} = \sum_{j\ne i} w_{ij},\qquad
        w_{ij} = \tfrac12\left(\cot\alpha_{ij} + \cot\beta_{ij}\right)

    where :math:`\alpha_{ij}, \beta_{ij}` are the angles opposite edge
    :math:`(i,j)` in its (one or two) incident triangles [1]_.  Thus
    :math:`W = D - W_{\mathrm{adj}}` is symmetric, :math:`W\mathbf 1 = 0` and
    :math:`\phi^\top W\phi = \int\lVert\nabla\phi\rVert^2\ge 0` for every
    triangulation (the quadratic form is a sum of per-triangle Dirichlet
    energies, so positive semi-definiteness holds even with obtuse angles,
    whose negative cotangents are kept: this is the correct discretisation).

    .. note:: The Deep Shells reference code [3]_ uses
       :math:`w_{ij}=\cot\alpha_{ij}+\cot\beta_{ij}` (no factor 1/2): its
       stiffness matrix and eigenvalues are **2x ours**.

    Each cotangent is computed as :math:`\cot\theta = (e_1\cdot e_2) /
    \lVert e_1\times e_2\rVert`.  Faces whose cross-product norm is at most
    ``eps * mean(edge length^2)`` are treated as zero-area and contribute
    nothing; for the remaining faces :math:`|\cot\theta|` is clipped to
    ``cot_clip`` so that a sliver cannot blow up the matrix (clipping one
    corner of a sliver can break exact positive semi-definiteness only at
    the level of the clipped amount; ``W @ 1 = 0`` and symmetry are exact).

    Parameters
    ----------
    vertices : array-like, shape (n, 3), float
        Vertex positions (any length unit).
    faces : array-like, shape (m, 3), int
        Triangle vertex indices into ``vertices`` (orientation irrelevant).
    cot_clip : float, optional
        Clip for :math:`|\cot|` of a single angle, default 1e4.
    eps : float, optional
        Relative degeneracy floor of the cross-product norm, default 1e-12.

    Returns
    -------
    W : scipy.sparse.csr_matrix, shape (n, n), float64
        Symmetric positive semi-definite stiffness matrix, dimensionless.

    Examples
    --------
    >>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> W = cotangent_stiffness(V, [[0, 1, 2]])
    >>> np.allclose(W @ np.ones(3), 0)
    True
    """
    V, F = _check_mesh(vertices, faces)
    n = len(V)
    cross, dots, ok = _corner_geometry(V, F, eps)
    cot = np.zeros_like(dots)
    cot[ok] = dots[ok] / cross[ok, None]
    np.clip(cot, -cot_clip, cot_clip, out=cot)
    if not np.all(ok):
        logger.debug("cotangent_stiffness: %d zero-area faces ignored",
                     int(np.count_nonzero(~ok)))
    # the angle at corner c is opposite the edge (c+1, c+2)
    i = F[:, [1, 2, 0]].ravel()
    j = F[:, [2, 0, 1]].ravel()
    w = 0.5 * cot.ravel()
    rows = np.concatenate([i, j, i, j])
    cols = np.concatenate([j, i, i, j])
    vals = np.concatenate([-w, -w, w, w])
    W = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    W.sum_duplicates()
    W.eliminate_zeros()
    return W


def lumped_mass(vertices, faces, *, eps=AREA_EPS):
    r"""Barycentric lumped mass: one third of the incident triangle areas.

    .. math:: a_i = \frac13\sum_{f\ni i}\operatorname{area}(f)

    so that :math:`\sum_i a_i` is the total surface area [2]_.  Faces below
    the same degeneracy floor as :func:`cotangent_stiffness` count as zero
    area.

    Parameters
    ----------
    vertices : array-like, shape (n, 3), float
        Vertex positions.
    faces : array-like, shape (m, 3), int
        Triangle vertex indices.
    eps : float, optional
        Relative degeneracy floor, default 1e-12.

    Returns
    -------
    a : numpy.ndarray, shape (n,), float64
        Vertex areas in (length unit)^2; zero for unreferenced vertices.
    """
    V, F = _check_mesh(vertices, faces)
    cross, _, ok = _corner_geometry(V, F, eps)
    area = np.where(ok, 0.5 * cross, 0.0)
    return np.bincount(F.ravel(), weights=np.repeat(area / 3.0, 3),
                       minlength=len(V)).astype(np.float64)


# --------------------------------------------------------------------------
# eigensolver helpers
# --------------------------------------------------------------------------
def _validate_problem(stiffness, mass, k):
    if sp.issparse(stiffness):
        W = sp.csr_matrix(stiffness, dtype=np.float64)
    else:
        W = np.asarray(stiffness, dtype=np.float64)
        if W.ndim != 2:
            raise ValueError(f"stiffness must be a 2-D matrix, got {W.ndim}-D")
        W = sp.csr_matrix(W)
    if W.shape[0] != W.shape[1]:
        raise ValueError(f"stiffness must be square, got shape {W.shape}")
    n = W.shape[0]
    a = np.asarray(mass, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] != n:
        raise ValueError(f"mass must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(W.data)):
        raise ValueError("stiffness contains NaN or inf")
    if not np.all(np.isfinite(a)):
        raise ValueError("mass contains NaN or inf")
    if np.any(a < 0):
        raise ValueError("mass must be non-negative (got negative entries)")
    if np.any(a == 0):
        raise ValueError(
            f"mass has {int(np.count_nonzero(a == 0))} zero entries "
            "(unreferenced or degenerate vertices): remove them first")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise ValueError(f"k must be an integer, got {k!r}")
    k = int(k)
    if k < 1 or k >= n:
        raise ValueError(f"k must satisfy 1 <= k < n = {n}, got k = {k}")
    if W.nnz:
        asym = abs(W - W.T).max()
        if asym > 1e-10 * abs(W).max():
            raise ValueError(f"stiffness is not symmetric (max |W - W^T| = "
                             f"{asym:.3g})")
    return W, a, k


def _fix_signs(evecs):
    """Make the entry of largest magnitude of every column positive."""
    if evecs.size == 0:
        return evecs
    idx = np.argmax(np.abs(evecs), axis=0)
    s = np.sign(evecs[idx, np.arange(evecs.shape[1])])
    s[s == 0] = 1.0
    evecs *= s
    return evecs


def _lambda_scale(a):
    """Weyl estimate of the first non-zero eigenvalue, 4 pi / area."""
    return 4.0 * math.pi / float(np.sum(a))


def _rel_residuals(Wh, lam, Psi, lam_scale):
    r"""||W phi - lam A phi||_{A^-1} / max(|lam|, lam_scale) per column."""
    R = Wh @ Psi
    R -= Psi * lam
    return np.linalg.norm(R, axis=0) / np.maximum(np.abs(lam), lam_scale)


class _Shift:
    """A factorisation of ``Wh - sigma I``: its solver and inertia count."""

    __slots__ = ("sigma", "solve", "count", "seconds")

    def __init__(self, sigma, solve, count, seconds):
        self.sigma, self.solve = sigma, solve
        self.count, self.seconds = count, seconds


def _factor(Wh, sigma, seed=0, permc_spec="MMD_AT_PLUS_A"):
    r"""LU of ``Wh - sigma I`` without pivoting (symmetric mode) + inertia.

    With ``diag_pivot_thresh=0`` and a symmetric ordering SuperLU computes
    :math:`P^\top(\hat W-\sigma I)P = LU = LDL^\top` with
    :math:`D=\mathrm{diag}(U)`, so by Sylvester's law of inertia the number
    of negative pivots is the number of eigenvalues below ``sigma``.
    ``count`` is ``None`` if SuperLU had to pivot off the diagonal or the
    unpivoted factorisation is not backward stable; a partially pivoted LU
    is then used for the solves.
    """
    t0 = time.perf_counter()
    n = Wh.shape[0]
    S = (Wh - sigma * sp.identity(n, format="csr")).tocsc()
    norm1 = float(abs(S).sum(axis=0).max())
    x = np.random.default_rng([seed, 17]).standard_normal(n)
    try:
        lu = sla.splu(S, permc_spec=permc_spec, diag_pivot_thresh=0.0,
                      options=dict(SymmetricMode=True))
        y = lu.solve(x)
        berr = np.linalg.norm(S @ y - x, 1) / (
            norm1 * np.linalg.norm(y, 1) + np.linalg.norm(x, 1))
        if berr < 1e-12:
            count = None
            if np.array_equal(lu.perm_r, lu.perm_c):
                count = int(np.count_nonzero(lu.U.diagonal() < 0))
            return _Shift(sigma, lu.solve, count, time.perf_counter() - t0)
        logger.debug("unpivoted LU at sigma=%.6g: backward error %.2e, "
                     "pivoting", sigma, berr)
    except RuntimeError:  # an exactly zero pivot
        logger.debug("unpivoted LU at sigma=%.6g failed, pivoting", sigma)
    lu = sla.splu(S, permc_spec="COLAMD")
    return _Shift(sigma, lu.solve, None, time.perf_counter() - t0)


def _lanczos_window(solve, n, sigma, nev, block, tol, rng, max_dim,
                    radius=None, first_check=2.4):
    r"""Block shift-invert Lanczos with full re-orthogonalisation.

    Computes Ritz pairs of :math:`OP=(\hat W-\sigma I)^{-1}` from a block
    Krylov space (BLAS-3 Gram--Schmidt: local step, one full pass, local
    step) until the Ritz values nearest ``sigma`` satisfy
    :math:`\lVert OP\,y-\theta y\rVert< tol\,|\theta|` (ARPACK's
    criterion) out to distance ``radius`` (or, if ``radius`` is None, for
    the ``nev`` nearest).  ``nev`` (expected number of pairs) also schedules
    the convergence checks; the basis never exceeds ``max_dim`` columns.

    Returns ``lam`` (sorted by distance to sigma, only converged pairs of the
    converged prefix), ``Y`` (n, len(lam)) orthonormal, ``radius`` (the
    window is complete in ``(sigma - radius, sigma + radius)``; 0 if nothing
    converged) and the basis size used.
    """
    max_dim = int(min(max_dim, n))
    max_dim = max(max_dim - max_dim % block, block)
    Q = np.empty((n, max_dim), order="F")
    H = np.zeros((max_dim + block, max_dim))
    Q[:, :block] = np.linalg.qr(rng.standard_normal((n, block)))[0]
    m = block
    next_check = max(block, int(math.ceil(first_check * nev / block)) * block)
    while True:
        j0 = m - block
        Z = solve(Q[:, j0:m])
        Qm = Q[:, :m]
        # local (three-term) step against the last two blocks, then one full
        # classical Gram-Schmidt pass against the whole basis (its
        # coefficients are tiny, so there is no cancellation), then a second
        # local pass
        l0 = max(0, j0 - block)
        Ql = Q[:, l0:m]
        C = Ql.T @ Z
        Z -= Ql @ C
        C2 = Qm.T @ Z
        Z -= Qm @ C2
        C3 = Ql.T @ Z
        Z -= Ql @ C3
        C2[l0:m] += C + C3
        H[:m, j0:m] = C2
        # rank-revealing QR of the new block
        Qn, R, piv = la.qr(Z, mode="economic", pivoting=True)
        rdiag = np.abs(np.diag(R))
        thr = 1e-10 * max(rdiag[0], float(np.abs(C2[j0:m]).max()))
        bad = rdiag <= thr
        if np.any(bad) and m + block <= max_dim:
            nb = int(np.count_nonzero(bad))
            Xr = rng.standard_normal((n, nb))
            good = Qn[:, ~bad]
            for _ in range(2):
                Xr -= Qm @ (Qm.T @ Xr)
                Xr -= good @ (good.T @ Xr)
            Qn[:, bad] = np.linalg.qr(Xr)[0]
            R[bad, :] = 0.0
        Rp = np.empty_like(R)
        Rp[:, piv] = R
        H[m:m + block, j0:m] = Rp
        last = m + block > max_dim
        if m >= next_check or last:
            T = H[:m, :m]
            T = 0.5 * (T + T.T)
            theta, S = la.eigh(T, driver="evd")
            res = np.linalg.norm(Rp @ S[j0:m, :], axis=0)
            order = np.argsort(-np.abs(theta))
            conv = res[order] < tol * np.abs(theta[order])
            nconv = int(np.argmin(conv)) if not conv.all() else len(conv)
            reach = abs(1.0 / theta[order[nconv - 1]]) if nconv else 0.0
            enough = (reach >= radius) if radius is not None else (
                nconv >= nev)
            if enough or last:
                sel = order[:nconv]
                lam = sigma + 1.0 / theta[sel]
                Y = _purified_ritz_vectors(solve, Qm @ S[:, sel], theta[sel])
                if not enough:
                    logger.debug("window sigma=%.6g: converged out to %.4g "
                                 "(%d pairs) only, basis size %d", sigma,
                                 reach, nconv, m)
                return lam, Y, reach, m
            # about two basis vectors per missing pair (undershooting a bit)
            missing = max(nev - nconv, 0.05 * nev, 1.0)
            step = max(1, int(math.ceil(2.0 * missing / block)))
            next_check = m + step * block
        Q[:, m:m + block] = Qn
        m += block


def _purified_ritz_vectors(solve, Y, theta):
    r"""Ritz vectors of :math:`OP` after one step of inverse iteration.

    A Ritz vector :math:`y` of the shift-inverted operator has a small
    residual :math:`\lVert OP\,y-\theta y\rVert`, but rounding in the
    Krylov basis leaves components along eigenvectors far from the shift,
    and :math:`\hat W` multiplies them by their eigenvalues.  A vertex of
    near-zero area (a sliver fan, a near-duplicate vertex of a Poisson
    scan mesh) makes :math:`\lVert\hat W\rVert\sim 10^{10}`, and the
    residual :math:`\lVert\hat Wy-\lambda y\rVert` then misses ``tol``
    by orders of magnitude although the Lanczos test passed.  One explicit
    solve, :math:`y \leftarrow OP\,y/\theta` (ARPACK's purification),
    damps those components by :math:`|\lambda-\sigma| /
    |\lambda_{far}-\sigma|` and restores a residual near
    :math:`tol\,|\lambda-\sigma|`.  (The same step through the Lanczos
    relation, without a solve, is not enough: that relation holds only to
    rounding relative to :math:`\lVert OP\rVert`.)
    """
    return solve(Y) / theta


def _orthonormal_extension(B, Y, thresh=1e-2):
    """Columns of span(Y) not (numerically) in span(B), orthonormal."""
    R = Y.copy()
    if B is not None and B.shape[1]:
        for _ in range(2):
            R -= B @ (B.T @ R)
    U, s, _ = np.linalg.svd(R, full_matrices=False)
    return U[:, s > thresh]


def _rayleigh_ritz(Wh, Y, workers=1):
    """RR on span(Y) for nearly orthonormal Y: returns (theta, S).

    ``Y @ S`` are Ritz vectors, exactly orthonormal up to rounding.  The
    two Gram products run in parallel threads when ``workers > 1``.
    """
    WY = Wh @ Y
    G, H = _map(lambda M: Y.T @ M, [Y, WY], workers)
    H = 0.5 * (H + H.T)
    G = 0.5 * (G + G.T)
    theta, S = la.eigh(H, G, driver="gvd")
    return theta, S


def _matmul_cols(Y, S, workers):
    """``Y @ S`` with the columns of S split in two (threads if allowed).

    The split does not depend on ``workers`` so results are bit-identical.
    """
    if S.shape[1] < 64:
        return Y @ S
    parts = np.array_split(np.arange(S.shape[1]), 2)
    out = _map(lambda idx: Y @ S[:, idx], parts, workers)
    return np.hstack(out)


# --------------------------------------------------------------------------
# solvers
# --------------------------------------------------------------------------
def _solve_eigsh(W, a, k, tol, seed):
    n = W.shape[0]
    rng = np.random.default_rng(seed)
    sigma = -1e-6 * _lambda_scale(a)
    lam, phi = sla.eigsh(W.tocsc(), k=k, M=sp.diags(a).tocsc(), sigma=sigma,
                         which="LM", v0=rng.standard_normal(n), tol=tol)
    order = np.argsort(lam)
    return lam[order], phi[:, order]


def _solve_dense(W, a, k):
    d = 1.0 / np.sqrt(a)
    Wh = (sp.diags(d) @ W @ sp.diags(d)).toarray()
    Wh = 0.5 * (Wh + Wh.T)
    # small dense problems: one BLAS thread is faster and robust to load
    limits = 1 if Wh.shape[0] <= 2000 else None
    with threadpool_limits(limits=limits):
        lam, psi = la.eigh(Wh, subset_by_index=[0, k - 1], driver="evr")
    return lam, psi * d[:, None]


def _cpu_count():
    """Threads for the windows: the usable cores, capped by ``OMP_NUM_THREADS`` where it is set (the
    thread budget a batch worker or a user gives this process; the result does not depend on it)."""
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        cores = max(1, os.cpu_count() or 1)
    try:
        return max(1, min(cores, int(os.environ.get("OMP_NUM_THREADS", cores))))
    except ValueError:  # e.g. "4,2" (nested levels): its first level
        first = os.environ["OMP_NUM_THREADS"].split(",")[0]
        return max(1, min(cores, int(first))) if first.isdigit() else cores


class _SlicingError(RuntimeError):
    """Spectrum slicing could not certify its result."""


def _map(fn, items, workers):
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(workers, len(items))) as ex:
        return list(ex.map(fn, items))


def _largest_gap_point(lams, x0, x1):
    """Midpoint of the largest gap of sorted ``lams`` within [x0, x1]."""
    pts = np.concatenate([[x0], np.sort(lams[(lams > x0) & (lams < x1)]),
                          [x1]])
    i = int(np.argmax(np.diff(pts)))
    return 0.5 * (pts[i] + pts[i + 1])


def _solve_sliced(W, a, k, tol, seed, window_size, block_size, overlap,
                  workers, info):
    d = 1.0 / np.sqrt(a)
    Wh = sp.csr_matrix(sp.diags(d) @ W @ sp.diags(d))
    Wh = (0.5 * (Wh + Wh.T)).tocsr()
    lam_scale = _lambda_scale(a)
    b, kw = int(block_size), int(window_size)
    need = k + max(2, int(math.ceil(0.02 * k)))  # a few past k, for the gap
    # One BLAS thread throughout: the skinny products, small eigh calls and
    # SuperLU solves are faster single-threaded, and multi-threaded OpenBLAS
    # collapses when the cores are shared; parallelism comes from running
    # windows in threads instead (SuperLU and BLAS release the GIL).
    # Reverse Cuthill-McKee pre-ordering: SuperLU's minimum-degree ordering
    # breaks ties by input order and is pathological on some very regular
    # vertex numberings (icospheres: 10x slower factor and solve); after RCM
    # it is consistently good.  Deterministic, and better memory locality.
    perm = reverse_cuthill_mckee(Wh, symmetric_mode=True)
    Whp = Wh[perm][:, perm].tocsr()
    with threadpool_limits(limits=1):
        lam, psi_p = _sliced_core(Whp, k, tol, seed, kw, b, need, overlap,
                                  workers, lam_scale, info)
    psi = np.empty_like(psi_p)
    psi[perm] = psi_p
    return lam, psi * d[:, None], Wh, psi


def _sliced_core(Wh, k, tol, seed, kw, b, need, overlap, workers,
                 lam_scale, info):
    n = Wh.shape[0]
    max_dim_factor = 4.0
    timings = dict(factor=0.0, lanczos=0.0)

    def cluster_tol(x):
        return 1e-8 * max(abs(x), lam_scale)

    # ---- 1. probe the counting function N(s) = #{lambda < s} -------------
    # Weyl's law N(s) ~ area s / (4 pi) gives the first guess of the top
    # shift; secant steps on the (nearly linear) N reach N(top) ~ need.
    known = {}  # sigma -> count

    def factor(sig):
        sh = _factor(Wh, sig, seed)
        timings["factor"] += sh.seconds
        if sh.count is not None:
            known[sig] = sh.count
        return sh

    rho = 1.0 / lam_scale
    top = None
    s_probe = 1.02 * need / rho
    slack = max(b, int(math.ceil(0.03 * need)))
    for it in range(8):
        sh = factor(s_probe)
        c = sh.count
        if c is None:  # pivoting was needed: nudge the shift
            s_probe *= 1.0 + 1e-4
            continue
        if c >= need and (top is None or c < top.count):
            top = sh
        if top is not None and (top.count <= need + slack
                                or it >= 2 and top.count <= 1.15 * need):
            break
        rho = max(c, 1) / s_probe
        s_probe = (need + 0.5 * slack) / rho
    if top is None:
        raise _SlicingError("could not bracket lambda_k with inertia counts")
    C = top.count

    def N(x):  # piecewise-linear interpolation of the counting function
        xs = np.array(sorted(known) + [0.0])
        cs = np.array([known[v] for v in sorted(known)] + [0])
        o = np.argsort(xs)
        xs, cs = xs[o], cs[o]
        slope = cs[-1] / xs[-1]
        x = np.asarray(x, float)
        return np.where(x <= xs[-1], np.interp(x, xs, cs),
                        cs[-1] + slope * (x - xs[-1])) * (x > 0)

    # ---- 2. plan windows: equal widths in lambda (N is nearly linear) ----
    # window count independent of `workers`: results are bit-identical for
    # any number of threads (even count: two threads stay busy)
    nw = max(1, int(math.ceil(C / kw)))
    nw += nw % 2 if nw > 1 else 0
    edges = top.sigma * np.arange(nw + 1) / nw
    centres = 0.5 * (edges[:-1] + edges[1:])
    shifts = _map(factor, list(centres), workers)

    def nev_for(centre, r):
        cnt = float(N(centre + r) - N(centre - r))
        return int(min(n // 4, math.ceil(cnt + 2)))

    half = 0.5 * (edges[1] - edges[0])
    reach = half * (1.0 + overlap)
    tasks = [(sh, nev_for(sh.sigma, reach), reach, b, i)
             for i, sh in enumerate(shifts)]

    def run(task):
        sh, nev, want, blk, tag = task
        t0 = time.perf_counter()
        lam, Y, radius, dim = _lanczos_window(
            sh.solve, n, sh.sigma, nev, blk, tol,
            np.random.default_rng([seed, tag]),
            max_dim=max(max_dim_factor * nev + 4 * blk, 12 * blk, 64),
            radius=want)
        dt = time.perf_counter() - t0
        logger.debug("window sigma=%.6g nev=%d: %d pairs in [%.6g, %.6g], "
                     "basis %d, N(sigma)=%s, %.3fs", sh.sigma, nev, len(lam),
                     sh.sigma - radius, sh.sigma + radius, dim, sh.count, dt)
        return dict(sigma=sh.sigma, lam=lam, Y=Y, lo=sh.sigma - radius,
                    hi=sh.sigma + radius, count=sh.count, nev=nev, dim=dim,
                    seconds=dt)

    windows = _map(run, tasks, workers)
    for w in windows:
        timings["lanczos"] += w["seconds"]

    # ---- 3. stitch: greedy interval cover, seams in spectral gaps --------
    fillers = 0
    gap_tries = {}
    while True:
        ws = sorted(windows, key=lambda w: (w["lo"], -w["hi"]))
        cur = ws[0]
        frontier = -np.inf
        owned, gap = [], None
        if cur["lo"] > cluster_tol(0.0):
            gap = (0.0, cur["lo"])
        while gap is None:
            cur_top = cur["hi"] - cluster_tol(cur["hi"])
            if cur_top > top.sigma:
                owned.append((cur, frontier, cur_top))
                break
            cand = [w for w in ws if w is not cur and w["hi"] > cur["hi"]
                    and w["lo"] + cluster_tol(w["lo"]) < cur_top]
            if not cand:
                nxt = [w["lo"] for w in ws if w["lo"] > cur["hi"]]
                gap = (cur["hi"], min(nxt) if nxt else
                       top.sigma + 2 * half)
                break
            nxt = max(cand, key=lambda w: w["hi"])
            x0 = max(nxt["lo"] + cluster_tol(nxt["lo"]), frontier)
            seam = _largest_gap_point(
                np.concatenate([cur["lam"], nxt["lam"]]), x0, cur_top)
            owned.append((cur, frontier, seam))
            frontier, cur = seam, nxt
        if gap is None:
            break
        fillers += 1
        if fillers > 2 * nw + 4:
            raise _SlicingError("could not cover [0, lambda_k] with windows")
        g0, g1 = gap
        # escalate when the same frontier keeps failing
        key = round(g0, 9)
        tries = gap_tries[key] = gap_tries.get(key, 0) + 1
        grow = 1.5 ** (tries - 1)
        margin = max(0.5 * (g1 - g0), 0.25 * half) * grow
        # centre the filler in a spectral gap (never on an eigenvalue)
        known_lams = np.concatenate([w["lam"] for w in windows])
        centre = _largest_gap_point(known_lams, g0 - margin, g1 + margin)
        hw = max(centre - (g0 - margin), (g1 + margin) - centre)
        nev = int(max(nev_for(centre, hw), kw // 2) * grow)
        logger.debug("slicing: gap [%.6g, %.6g], adding a window (nev=%d)",
                     g0, g1, nev)
        sh = factor(centre)
        # a stalled window is usually a cluster wider than the block size:
        # retries use larger blocks
        blk = int(min(4 * b, b * 2 ** (tries - 1), max(b, n // 16)))
        w = run((sh, int(min(nev, n // 4)), hw, blk, 100 + fillers))
        timings["lanczos"] += w["seconds"]
        windows.append(w)

    blocks = []
    for w, x0, x1 in owned:
        m = (w["lam"] >= x0) & (w["lam"] < x1)
        if m.any():
            blocks.append(w["Y"][:, m])
    Y = np.hstack(blocks)

    # ---- 4. global Rayleigh-Ritz + inertia certification ----------------
    checkpoints = sorted((s_, c) for s_, c in known.items()
                         if s_ <= top.sigma)
    repairs = 0
    while True:
        t0 = time.perf_counter()
        theta, S = _rayleigh_ritz(Wh, Y, workers)
        timings["rr"] = timings.get("rr", 0.0) + time.perf_counter() - t0
        bad = None
        lower = (0.0, 0)
        for s_, c in checkpoints:
            if np.any(np.abs(theta - s_) <= cluster_tol(s_) * 0.1):
                continue  # a Ritz value on the checkpoint: ambiguous
            found = int(np.count_nonzero(theta < s_))
            if found != c:
                bad = (lower, (s_, c), found)
                break
            lower = (s_, c)
        if bad is None and np.count_nonzero(theta < top.sigma) >= k:
            break
        if bad is None:
            raise _SlicingError("fewer than k Ritz values below the top "
                                "checkpoint")
        repairs += 1
        if repairs > 3:
            raise _SlicingError("could not reconcile eigenvalue counts")
        (s0, c0), (s1, c1), found = bad
        # expected when an exact multiplicity exceeds the block size
        logger.info("spectrum slicing: N(%.6g) = %d but %d Ritz values "
                    "below it; adding a repair window", s1, c1, found)
        # a missed eigenvalue is almost always a copy of a multiple one
        # (Lanczos with block size p sees at most p copies): repair with a
        # block of at least 8 and 2 + the number of missing pairs
        missing = c1 - found
        blk = int(min(max(2 * b, 8, missing + 2) * 2 ** (repairs - 1),
                      max(8, n // 16)))
        centre = _largest_gap_point(theta, s0, s1)
        hw = 1.1 * max(centre - s0, s1 - centre)
        sh = factor(centre)
        w = run((sh, int(min(n // 4, c1 - c0 + 2 * blk)), hw, blk,
                 1000 + repairs))
        timings["lanczos"] += w["seconds"]
        windows.append(w)
        E = _orthonormal_extension(Y, w["Y"])
        if E.shape[1]:
            Y = np.hstack([Y, E])

    psi = _matmul_cols(Y, S[:, :k], workers)
    lam = theta[:k]
    if info is not None:
        info.update(
            windows=[dict(sigma=w["sigma"], nev=w["nev"], found=len(w["lam"]),
                          lo=w["lo"], hi=w["hi"], basis=w["dim"],
                          inertia=w["count"], seconds=w["seconds"])
                     for w in windows],
            union_size=Y.shape[1], checkpoints=checkpoints, fillers=fillers,
            repairs=repairs, top=(top.sigma, C), **{
                "t_" + key: v for key, v in timings.items()})
    return lam, psi


def laplacian_eigenpairs(stiffness, mass, k, *, method="sliced", tol=1e-10,
                         seed=0, window_size=None, block_size=None,
                         overlap=0.05, workers=None, log=False):
    r"""The ``k`` smallest eigenpairs of :math:`W\phi = \lambda A\phi`.

    Solves the generalised symmetric eigenproblem

    .. math::
        W\Phi = A\Phi\Lambda,\qquad \Phi^\top A\Phi = I_k,\qquad
        A = \mathrm{diag}(a),\quad
        \Lambda = \mathrm{diag}(\lambda_1\le\dots\le\lambda_k)

    for the ``k`` smallest eigenvalues (the first is 0 for a connected
    mesh, eigenvector constant :math:`1/\sqrt{\text{area}}`).  Each column is
    sign-normalised so that its entry of largest magnitude is positive.

    Methods
    -------
    ``"sliced"`` (default, fast)
        Spectrum slicing [4]_ [5]_.  :math:`W` is scaled to
        :math:`\hat W = A^{-1/2}WA^{-1/2}` (and RCM-reordered).  Inertia
        counts :math:`N(s)=\#\{\lambda<s\}`, read off unpivoted symmetric
        LU factorisations of :math:`\hat W-sI` (Sylvester's law), locate a
        shift :math:`\tau` with :math:`N(\tau)\ge k`, starting from Weyl's
        law :math:`N(s)\approx \text{area}\,s/4\pi`.  :math:`[0,\tau]` is
        cut into an even number of equal-width windows of about
        ``window_size`` eigenpairs.  Each window factors
        :math:`\hat W-\sigma I` once (SuperLU) and runs a block Lanczos on
        :math:`(\hat W-\sigma I)^{-1}` with full BLAS-3
        re-orthogonalisation until every Ritz pair within
        ``(1 + overlap)`` half-widths of :math:`\sigma` has converged;
        one more solve purifies the Ritz vectors (ARPACK's step), which
        keeps the residual at ``tol`` even when near-zero-area vertices
        make :math:`\lVert\hat W\rVert` huge.
        Windows run in ``workers`` threads, one BLAS thread each.  A greedy
        interval cover stitches them, with each seam in the largest spectral
        gap of the overlap, so multiplets are never split (uncovered gaps
        get extra windows); one global Rayleigh--Ritz step on the owned
        pairs gives exactly A-orthonormal eigenvectors.  The result is
        **certified**: at every factored shift the number of Ritz values
        below it must equal the inertia count.  A mismatch (a missed
        eigenvalue) adds a repair window with a larger block; if slicing
        still cannot certify its result it logs a warning and falls back to
        ``"dense"`` (``n <= 4000``) or ``"eigsh"``.
    ``"eigsh"``
        Plain baseline: ``scipy.sparse.linalg.eigsh(W, k, M=A,
        sigma=-1e-6 * 4 pi / area, which="LM")`` (ARPACK shift-invert).
    ``"dense"``
        ``scipy.linalg.eigh`` of the dense :math:`\hat W` with
        ``subset_by_index``; :math:`O(n^3)`, for small meshes only.

    Parameters
    ----------
    stiffness : sparse or dense matrix, shape (n, n)
        Symmetric positive semi-definite stiffness :math:`W`, e.g. from
        :func:`cotangent_stiffness`.
    mass : array-like, shape (n,)
        Strictly positive lumped mass :math:`a`, e.g. from
        :func:`lumped_mass`.
    k : int
        Number of eigenpairs, ``1 <= k < n``.
    method : {"sliced", "eigsh", "dense"}
        Solver, see above.
    tol : float
        Convergence tolerance of the shift-inverted Ritz pairs,
        :math:`\lVert OPy-\theta y\rVert\le tol\,|\theta|` (ARPACK's
        criterion; ARPACK's own for ``"eigsh"``).  Ignored by ``"dense"``.
    seed : int
        Seed of the random start vectors; results are bit-reproducible for a
        given seed on a given machine.
    window_size : int, optional
        Target number of eigenpairs per slicing window (``"sliced"`` only).
        Default ``min(k, 96)``; small values force several windows.
    block_size : int, optional
        Lanczos block size (``"sliced"`` only), default
        ``clip(window_size // 12, 2, 8)``.  Clusters larger than the block
        converge more slowly; correctness does not depend on it (inertia
        check).
    overlap : float
        Relative overlap of adjacent windows (``"sliced"``), default 0.05.
    workers : int, optional
        Threads running windows in parallel (``"sliced"``), default: the
        number of usable CPU cores, at most ``OMP_NUM_THREADS`` where that
        is set.  Results do not depend on it.
    log : bool
        If True also return a dict of diagnostics (timings, windows,
        residuals).

    Returns
    -------
    evals : numpy.ndarray, shape (k,)
        Eigenvalues, ascending, in (length unit)^-2 (textbook convention: 1/2
        of the Deep Shells convention).
    evecs : numpy.ndarray, shape (n, k)
        A-orthonormal eigenvectors, :math:`\Phi^\top A\Phi = I`.
    log : dict
        Only if ``log=True``: ``method``, ``seconds``, ``max_rel_residual``
        (:math:`\max_i\lVert W\phi_i-\lambda_i A\phi_i\rVert_{A^{-1}} /
        \max(\lambda_i, 4\pi/\text{area})`) and solver details.

    Raises
    ------
    ValueError
        Non-square or non-symmetric stiffness, wrong mass shape, NaN/inf,
        non-positive mass, ``k`` outside ``[1, n)``, unknown method.

    Notes
    -----
    ``"sliced"`` uses the dense solver when ``n <= 400`` or ``3 k > n``.
    ARPACK (``"eigsh"``) can silently miss copies of repeated eigenvalues
    (observed on a 42-vertex icosphere); ``"sliced"`` detects this with its
    inertia counts.

    Examples
    --------
    >>> import trimesh
    >>> m = trimesh.creation.icosphere(subdivisions=3)
    >>> W = cotangent_stiffness(m.vertices, m.faces)
    >>> a = lumped_mass(m.vertices, m.faces)
    >>> lam, phi = laplacian_eigenpairs(W, a, 9)
    >>> np.round(lam).astype(int).tolist()  # l(l+1), multiplicity 2l+1
    [0, 2, 2, 2, 6, 6, 6, 6, 6]
    """
    W, a, k = _validate_problem(stiffness, mass, k)
    n = W.shape[0]
    if method not in ("sliced", "eigsh", "dense"):
        raise ValueError(f"unknown method {method!r}; expected 'sliced', "
                         "'eigsh' or 'dense'")
    if not tol > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    info = {"method": method}
    t0 = time.perf_counter()
    d = 1.0 / np.sqrt(a)
    Wh = None
    if method == "eigsh":
        lam, phi = _solve_eigsh(W, a, k, tol, seed)
    elif method == "dense":
        lam, phi = _solve_dense(W, a, k)
    else:
        kw = int(window_size) if window_size is not None else min(k, 96)
        # Lanczos convergence needs a polynomial degree ~ sqrt(window), so
        # small windows want small blocks
        b = (int(block_size) if block_size is not None
             else int(np.clip(kw // 12, 2, 8)))
        if kw < 1 or b < 1:
            raise ValueError("window_size and block_size must be >= 1")
        if not 0.0 <= overlap < 0.5:
            raise ValueError("overlap must lie in [0, 0.5)")
        # the Krylov spaces need room: small or nearly full problems go dense
        if n <= 400 or 3 * k > n:
            logger.info("laplacian_eigenpairs: k=%d too large for n=%d, "
                        "using the dense solver", k, n)
            info["method"] = "dense"
            lam, phi = _solve_dense(W, a, k)
        else:
            nwork = int(workers) if workers is not None else _cpu_count()
            try:
                lam, phi, Wh, _ = _solve_sliced(W, a, k, tol, seed, kw, b,
                                                overlap, nwork, info)
            except _SlicingError as exc:
                if n <= 4000:
                    logger.warning("spectrum slicing failed (%s); falling "
                                   "back to the dense solver", exc)
                    info["method"] = "dense (fallback)"
                    lam, phi = _solve_dense(W, a, k)
                else:
                    logger.warning("spectrum slicing failed (%s); falling "
                                   "back to eigsh (uncertified)", exc)
                    info["method"] = "eigsh (fallback)"
                    lam, phi = _solve_eigsh(W, a, k, tol, seed)
    if Wh is None:
        Wh = sp.csr_matrix(sp.diags(d) @ W @ sp.diags(d))
    phi = np.ascontiguousarray(phi)
    _fix_signs(phi)
    res = _rel_residuals(Wh, lam, phi / d[:, None], _lambda_scale(a))
    info["seconds"] = time.perf_counter() - t0
    info["max_rel_residual"] = float(res.max())
    lim = max(1e-6, 1e3 * tol)
    if res.max() > lim:
        logger.warning("laplacian_eigenpairs(%s): max relative residual "
                       "%.2e exceeds %.1e", info["method"], res.max(), lim)
    logger.debug("laplacian_eigenpairs(%s): n=%d k=%d in %.3fs, max rel "
                 "residual %.2e", info["method"], n, k, info["seconds"],
                 res.max())
    if log:
        return lam, phi, info
    return lam, phi
