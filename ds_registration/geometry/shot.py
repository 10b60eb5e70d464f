"""
SHOT (Signature of Histograms of OrienTations) local surface descriptor.

A vectorised numpy/scipy implementation of the 352-dimensional SHOT
descriptor used as the input feature of Deep Shells.  All per-point maths is
done on flattened (feature point, neighbour) pair arrays -- segment sums with
``np.bincount``, histogram scatter with ``np.add.at`` -- so there is no Python
loop over points; feature points are processed in spatially coherent chunks
to bound memory.

References
----------
.. [1] Tombari, F., Salti, S., Di Stefano, L. (2010). Unique signatures of
   histograms for local surface description. ECCV 2010, pp. 356-369.
.. [2] Eisenberger, M., Lähner, Z., Cremers, D. (2020). Deep Shells:
   Unsupervised shape correspondence with optimal transport. NeurIPS 2020.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["shot_descriptors", "SHOT_DIM"]

log = logging.getLogger(__name__)

#: Number of azimuth sectors, elevation volumes, radial shells, cosine bins.
N_AZIMUTH, N_ELEVATION, N_RADIAL, N_COS = 8, 2, 2, 11
N_VOLUMES = N_AZIMUTH * N_ELEVATION * N_RADIAL
#: Length of one descriptor (32 volumes x 11 cosine bins).
SHOT_DIM = N_VOLUMES * N_COS

_LRF_WEIGHTS = ("linear", "reference_quirk")

# Chunking: at most this many (feature point, neighbour) pairs and feature
# points are processed at once.  Each pair costs ~0.3 kB of temporaries and a
# chunk's histogram (features x 352 floats) should stay cache-sized, which
# matters more for speed than the per-chunk Python overhead (measured: 2**16
# pairs is ~1.5x faster than 2**20).  Module level so tests can shrink them.
_PAIR_BUDGET = 2**16
_MAX_CHUNK_FEATURES = 2048

# Relative tolerance below which a weighted moment counts as a tie in the
# sign disambiguation (so a rigid motion's rounding cannot decide it).
_TIE_RTOL = 1e-9


def shot_descriptors(
    vertices: np.ndarray,
    normals: np.ndarray,
    radius: float,
    *,
    min_neighbours: int = 5,
    lrf_weight: str = "linear",
    keypoints: np.ndarray | None = None,
    point_weights: np.ndarray | None = None,
) -> np.ndarray:
    r"""
    Compute 352-d SHOT descriptors of a point set with normals.

    For every feature point :math:`p` the support is the Euclidean ball
    :math:`B(p, r) = \{q : 0 < \|q - p\| \le r\}` over all input points
    (the point itself, and exact duplicates of it, are excluded).

    **Local reference frame.** With offsets :math:`v_q = q - p`,
    :math:`d_q = \|v_q\|` and weights :math:`w_q`,

    .. math::
        M_p = \frac{\sum_q w_q \, v_q v_q^\top}{\sum_q w_q},
        \qquad
        w_q = \begin{cases} r - d_q & \text{lrf\_weight="linear"} \\
                            r - d_q^2 & \text{lrf\_weight="reference\_quirk"}
              \end{cases}

    :math:`x` is the eigenvector of the largest eigenvalue of :math:`M_p`,
    :math:`z` that of the smallest.  Each of :math:`x` and :math:`z` is
    oriented so that the majority of offsets project non-negatively on it,
    :math:`\#\{v_q \cdot a > 0\} > \#\{v_q \cdot a < 0\}` (SHOT's sign
    disambiguation [1]_).  Ties are broken, in order, by the sign of
    :math:`\sum_q w_q (v_q \cdot a)`, then of :math:`\sum_q (v_q \cdot a)^3`
    (each only when it exceeds ``1e-9`` of its absolute counterpart), and
    finally by making the largest-magnitude component of :math:`a` positive
    (deterministic but not rotation invariant; only reached for symmetric
    neighbourhoods).  Then :math:`y = z \times x`, a right-handed frame.

    **Histogram.** The ball is split into 32 volumes: 8 azimuth sectors of
    :math:`\operatorname{atan2}(v\cdot y, v\cdot x)`, 2 elevations (lower /
    upper hemisphere, :math:`v \cdot z \lessgtr 0`) and 2 radial shells
    (:math:`d < r/2`, :math:`d \ge r/2`).  Each volume holds an 11-bin
    histogram of :math:`\cos\theta_q = n_q \cdot z` on :math:`[-1, 1]`.
    Every neighbour is spread over :math:`2^4 = 16` bins by quadrilinear
    interpolation: along each of (cosine, azimuth, elevation angle, radius)
    it gives weight :math:`1 - \delta / \Delta` to its own and the adjacent
    bin, :math:`\delta` being the distance to the bin centre and
    :math:`\Delta` the bin width; azimuth wraps around, the other three
    dimensions clamp (beyond the outermost bin centre all weight stays in the
    outermost bin).  The four weights are multiplied, so each neighbour adds
    total mass 1.  Finally each descriptor is L2-normalised.

    Parameters
    ----------
    vertices : array-like, shape (n, 3)
        Point positions (mesh vertices), float64.  Units: any length unit;
        ``radius`` must be in the same unit.
    normals : array-like, shape (n, 3)
        Per-point normals.  They are re-normalised; zero normals give
        :math:`\cos\theta = 0`.
    radius : float
        Support radius :math:`r > 0` (Deep Shells uses 5 % of the square root
        of the total surface area).
    min_neighbours : int, default 5
        Feature points with fewer neighbours in the ball (excluding
        themselves) get an all-zero descriptor.
    lrf_weight : {"linear", "reference_quirk"}, default "linear"
        LRF covariance weights.  ``"linear"`` is the published SHOT,
        :math:`r - d`, and is scale-covariant.  ``"reference_quirk"`` uses
        :math:`r - d^2` as the Deep Shells reference code does; that code runs
        it on a copy of the shape scaled to total area 1.93e4, so to reproduce
        it the *caller* must pass vertices (and radius) in that scale.  Note
        :math:`r - d^2` can be negative; the covariance is still divided by
        the (signed) weight sum as written above.
    point_weights : array-like, shape (n,), optional
        A mass per input point, e.g. its lumped vertex area. Each neighbour's
        contribution to the LRF covariance and to the histogram is multiplied
        by it, so the descriptor measures surface area rather than vertex
        counts and does not change with the local sampling density (a
        remedy for irregular meshes; the published SHOT counts points).
    keypoints : array-like of int, shape (m,), optional
        Indices into ``vertices`` of the feature points.  Default: all points.

    Returns
    -------
    desc : ndarray, shape (m, 352) or (n, 352), float64
        SHOT descriptors.  Row layout: ``desc[i, vol * 11 + c]`` with
        ``vol = (azimuth * 2 + elevation) * 2 + shell`` (azimuth sector 0
        starts at angle :math:`-\pi`; elevation 0 = lower hemisphere; shell
        0 = inner).  Rows have unit L2 norm, except rows with fewer than
        ``min_neighbours`` neighbours, which are exactly zero (norm 0 marks
        an invalid descriptor).

    Raises
    ------
    ValueError
        On bad shapes, non-finite input, ``radius <= 0``, an unknown
        ``lrf_weight``, negative ``min_neighbours`` or out-of-range
        ``keypoints``.

    Notes
    -----
    Cost is linear in the number of (point, neighbour) pairs, about
    0.3-0.6 us per pair on one CPU core (numpy >= 1.25 is needed for a fast
    ``np.add.at``).  With ``radius`` = 5 % of sqrt(area) a point has about
    0.8 % of all points as neighbours, so the cost grows quadratically with
    mesh resolution: ~0.15 s at 5k vertices, ~1.5 s at 20k, ~6 s at 50k.
    Peak extra memory is bounded by the chunking (tens of MB), independent
    of the mesh size apart from the (m, 352) output.

    The result is invariant to rigid motions (up to rounding) except where
    the sign or axis choice is (nearly) tied; it is invariant to uniform
    scaling of ``vertices`` and ``radius`` together for ``"linear"`` only.

    Examples
    --------
    >>> import trimesh
    >>> m = trimesh.creation.icosphere(subdivisions=3)
    >>> d = shot_descriptors(m.vertices, m.vertex_normals, 0.3)
    >>> d.shape
    (642, 352)

    References
    ----------
    .. [1] Tombari, F., Salti, S., Di Stefano, L. (2010). Unique signatures of
       histograms for local surface description. ECCV 2010.
    .. [2] Eisenberger, M., Lähner, Z., Cremers, D. (2020). Deep Shells:
       Unsupervised shape correspondence with optimal transport. NeurIPS 2020.
    """
    t_start = time.perf_counter()
    if lrf_weight not in _LRF_WEIGHTS:
        raise ValueError(
            f"unknown lrf_weight {lrf_weight!r}; expected one of {_LRF_WEIGHTS}"
        )
    V = np.asarray(vertices, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {V.shape}")
    if N.shape != V.shape:
        raise ValueError(
            f"normals must have the shape of vertices {V.shape}, got {N.shape}"
        )
    if not np.isfinite(V).all():
        raise ValueError("vertices contain NaN or inf")
    if not np.isfinite(N).all():
        raise ValueError("normals contain NaN or inf")
    try:
        radius = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f"radius must be a positive number, got {radius!r}")
    if not np.isfinite(radius) or radius <= 0.0:
        raise ValueError(f"radius must be a positive finite number, got {radius}")
    if int(min_neighbours) != min_neighbours or min_neighbours < 0:
        raise ValueError(
            f"min_neighbours must be a non-negative integer, got {min_neighbours!r}"
        )
    min_neighbours = int(min_neighbours)

    n = V.shape[0]
    if keypoints is None:
        kp = np.arange(n, dtype=np.intp)
    else:
        kp_in = np.asarray(keypoints)
        if kp_in.size and not np.issubdtype(kp_in.dtype, np.integer):
            raise ValueError(f"keypoints must be integers, got dtype {kp_in.dtype}")
        kp = kp_in.astype(np.intp).reshape(-1)
        if kp.size and (kp.min() < 0 or kp.max() >= n):
            raise ValueError(f"keypoints must lie in [0, {n}), got out-of-range indices")
    pw_all = None
    if point_weights is not None:
        pw_all = np.asarray(point_weights, dtype=np.float64).reshape(-1)
        if pw_all.shape != (n,) or not np.all(np.isfinite(pw_all)) or np.any(pw_all < 0):
            raise ValueError(f"point_weights must be {n} finite non-negative values, got shape {pw_all.shape}")
        pw_all = pw_all / pw_all.mean()  # scale-free: the descriptor is normalised anyway
    m = kp.size
    desc = np.zeros((m, SHOT_DIM), dtype=np.float64)
    if m == 0 or n < 2:
        return desc

    nrm = np.linalg.norm(N, axis=1, keepdims=True)
    N = np.divide(N, nrm, out=np.zeros_like(N), where=nrm > 0)

    tree = cKDTree(V)
    # Spatially coherent processing order: the leaf order of a kd-tree over
    # the feature points, so that each chunk is compact (fast dual-tree query).
    order = cKDTree(V[kp]).indices.astype(np.intp)

    chunk = _chunk_size(tree, V[kp[order]], radius)
    log.debug("shot: n=%d m=%d r=%.4g, %d feature points per chunk", n, m, radius, chunk)

    # Work stack of feature-point blocks; a block whose neighbourhoods turn
    # out much larger than estimated (dense regions) is split in two.
    stack = [order[s : s + chunk] for s in range(0, m, chunk)][::-1]
    n_invalid = n_chunks = 0
    while stack:
        rows = stack.pop()
        out = _shot_chunk(
            V, N, tree, kp[rows], radius, min_neighbours, lrf_weight,
            max_pairs=4 * _PAIR_BUDGET if rows.size > 1 else None, point_weights=pw_all,
        )
        if out is None:
            half = rows.size // 2
            stack += [rows[half:], rows[:half]]
            continue
        desc[rows] = out[0]
        n_invalid += out[1]
        n_chunks += 1
    log.debug(
        "shot: %d descriptors (%d zero, < %d neighbours), %d chunks, %.3f s",
        m, n_invalid, min_neighbours, n_chunks, time.perf_counter() - t_start,
    )
    return desc


def _chunk_size(tree, points, r):
    """Feature points per chunk, from a deterministic sample of ball sizes."""
    m = points.shape[0]
    sample = points[:: max(1, m // 512)]
    counts = tree.query_ball_point(sample, r, return_length=True)
    per_point = max(1.0, float(np.percentile(counts, 95)))
    return int(max(1, min(m, _MAX_CHUNK_FEATURES, _PAIR_BUDGET // per_point)))


def _shot_chunk(V, N, tree, feat, r, min_neighbours, lrf_weight, max_pairs=None, point_weights=None):
    """SHOT rows for the feature points ``V[feat]``: (rows, n_zero_rows).

    Returns None, to ask for a split, when there are more than ``max_pairs``
    (feature point, neighbour) pairs.
    """
    c = feat.size
    P = V[feat]
    pairs = cKDTree(P).sparse_distance_matrix(tree, r, output_type="ndarray")
    if max_pairs is not None and pairs.size > max_pairs:
        return None
    keep = pairs["v"] > 0.0  # drop the point itself and exact duplicates
    fi = pairs["i"][keep].astype(np.intp)
    nj = pairs["j"][keep].astype(np.intp)
    del pairs, keep
    D = V[nj]
    D -= P[fi]
    d = np.sqrt(np.einsum("ij,ij->i", D, D))

    counts = np.bincount(fi, minlength=c)
    valid = counts >= max(min_neighbours, 1)

    # --- local reference frame -------------------------------------------
    w = r - d if lrf_weight == "linear" else r - d * d
    pw = None if point_weights is None else point_weights[nj]
    if pw is not None:
        w = w * pw
    wsum = np.bincount(fi, weights=w, minlength=c)
    cov = np.empty((c, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s = np.bincount(fi, weights=w * D[:, a] * D[:, b], minlength=c)
            cov[:, a, b] = s
            cov[:, b, a] = s
    cov /= np.where(wsum != 0.0, wsum, 1.0)[:, None, None]
    _, evec = np.linalg.eigh(cov)  # ascending eigenvalues, vectors in columns
    # Offsets in the raw eigenbasis: L[:, k] = D . e_k, one gather per pair.
    E = evec[fi]
    L = np.einsum("pjk,pj->pk", E, D)
    cos_raw = np.einsum("pj,pj->p", N[nj], E[:, :, 0])
    del E, D
    sx = _orient(L[:, 2], fi, w, c, evec[:, :, 2])
    sz = _orient(L[:, 0], fi, w, c, evec[:, :, 0])
    # y = z x x = sx sz (e0 x e2) = -sx sz det(evec) e1.
    sy = -sx * sz * np.sign(np.linalg.det(evec))
    lx = sx[fi] * L[:, 2]
    ly = sy[fi] * L[:, 1]
    lz = sz[fi] * L[:, 0]
    cos_t = np.clip(sz[fi] * cos_raw, -1.0, 1.0)
    del L, cos_raw, w
    azim = np.arctan2(ly, lx)  # [-pi, pi]
    elev = np.arcsin(np.clip(lz / d, -1.0, 1.0))  # [-pi/2, pi/2]
    del lx, ly, lz

    # Continuous bin coordinates (bin k spans [k, k+1), centre k + 0.5).
    ic, wc = _soft_bins((cos_t + 1.0) * (0.5 * N_COS), N_COS, circular=False)
    ia, wa = _soft_bins((azim + np.pi) * (N_AZIMUTH / (2 * np.pi)), N_AZIMUTH, circular=True)
    ie, we = _soft_bins((elev + np.pi / 2) * (N_ELEVATION / np.pi), N_ELEVATION, circular=False)
    ir, wr = _soft_bins(d * (N_RADIAL / r), N_RADIAL, circular=False)
    del cos_t, azim, elev, d
    if pw is not None:
        wc = (wc[0] * pw, wc[1] * pw)

    size = c * SHOT_DIM
    hist = np.zeros(size)
    base = fi * SHOT_DIM
    for a in range(2):
        for e in range(2):
            ae = base + (ia[a] * N_ELEVATION + ie[e]) * (N_RADIAL * N_COS)
            w_ae = wa[a] * we[e]
            for s in range(2):
                idx = ae + ir[s] * N_COS
                w_aes = w_ae * wr[s]
                for k in range(2):
                    # Unbuffered scatter-add; fast since numpy 1.25.
                    np.add.at(hist, idx + ic[k], w_aes * wc[k])
    hist = hist.reshape(c, SHOT_DIM)
    hist[~valid] = 0.0
    norm = np.linalg.norm(hist, axis=1, keepdims=True)
    np.divide(hist, norm, out=hist, where=norm > 0)
    return hist, int(np.count_nonzero(~valid))


def _soft_bins(u, nbins, circular):
    """Linear interpolation of coordinate ``u`` (in bin units) onto 2 bins.

    Returns ``((i0, i1), (w0, w1))`` with ``w0 + w1 = 1``; ``w = 1 - delta``
    where ``delta`` is the distance (in bin widths) to the bin centre.
    """
    g = u - 0.5
    k0 = np.floor(g)
    t = g - k0
    k0 = k0.astype(np.intp)
    k1 = k0 + 1
    if circular:
        k0 %= nbins
        k1 %= nbins
    else:
        np.clip(k0, 0, nbins - 1, out=k0)
        np.clip(k1, 0, nbins - 1, out=k1)
    return (k0, k1), (1.0 - t, t)


def _orient(proj, fi, w, c, axis):
    """Signs (c,) orienting ``axis`` (c, 3) by SHOT's majority rule.

    ``proj`` (pairs,) are the offsets projected on the unoriented axis.
    """
    sign = np.bincount(fi, weights=np.sign(proj), minlength=c)  # exact ints
    tie = sign == 0
    if tie.any():
        sel = tie[fi]
        f2, p2 = fi[sel], proj[sel]
        # Tie-break 1: weighted first moment; tie-break 2: third moment.
        for vals in (w[sel] * p2, p2**3):
            tot = np.bincount(f2, weights=vals, minlength=c)
            mag = np.bincount(f2, weights=np.abs(vals), minlength=c)
            decided = tie & (np.abs(tot) > _TIE_RTOL * mag)
            sign[decided] = np.sign(tot[decided])
            tie = sign == 0
        # Last resort (symmetric neighbourhood): largest |component| positive.
        if tie.any():
            comp = axis[tie, np.argmax(np.abs(axis[tie]), axis=1)]
            sign[tie] = np.where(comp < 0, -1.0, 1.0)
    return np.where(sign < 0, -1.0, 1.0)
