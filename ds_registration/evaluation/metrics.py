r"""Correspondence quality: geodesic errors (Princeton protocol), cumulative curves, conformal distortion.

The Princeton benchmark protocol [1]_ scores a map :math:`T: X \to Y` by the geodesic distance on the
target between the predicted and the true image of each ground-truth point, normalised by the square
root of the target's area so that the unit does not matter:

.. math::

    e_k = \frac{d_Y\big(T(x_k),\, y_k\big)}{\sqrt{\mathrm{area}(Y)}} .

Papers (GeomFmaps, Deep Shells, ...) report :math:`100 \cdot \operatorname{mean}_k e_k` and the
cumulative curve :math:`\theta \mapsto |\{k : e_k \le \theta\}| / K`.

For ~5000 ground-truth points per pair the geodesics are read from a dense distance matrix of the
target, computed once by the heat method [2]_ (potpourri3d) and kept on disk by :class:`GeodesicCache`.

References
----------
.. [1] Kim, Lipman, Funkhouser, "Blended intrinsic maps", ACM TOG 30(4), 2011 (SIGGRAPH).
.. [2] Crane, Weischedel, Wardetzky, "Geodesics in heat: a new approach to computing distance based
   on heat flow", ACM TOG 32(5), 2013.
.. [3] Sharp, Soliman, Crane, "Navigating intrinsic triangulations", ACM TOG 38(4), 2019 (the intrinsic
   Delaunay "robust" variant of [2] used by potpourri3d).
.. [4] Hormann, Greiner, "MIPS: an efficient global parametrization method", in Curve and Surface
   Design: Saint-Malo 1999, Vanderbilt University Press, 2000, pp. 153-162.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import tempfile
import time
from collections import OrderedDict
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "CACHE_ENV",
    "mesh_area",
    "geodesic_distances",
    "GeodesicCache",
    "geodesic_error",
    "DEFAULT_THRESHOLDS",
    "cumulative_curve",
    "plot_curves",
    "triangle_jacobians",
    "mips_distortion",
]

CACHE_ENV = "DS_REGISTRATION_CACHE"
DEFAULT_THRESHOLDS = np.linspace(0.0, 0.25, 101)
# Bump when the stored matrices change meaning: older files then read as stale.
_GEODESIC_FORMAT = 1


def _as_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"vertices must be (n, 3) with n > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"faces must be (m, 3) triangles with m > 0, got {f.shape}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"face indices must lie in [0, {v.shape[0]}), found [{f.min()}, {f.max()}]")
    return v, f


def mesh_area(vertices, faces) -> float:
    r"""Total area :math:`\sum_t \tfrac12 \|(x_1 - x_0) \times (x_2 - x_0)\|` of a triangle mesh."""
    v, f = _as_mesh(vertices, faces)
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    return float(0.5 * np.linalg.norm(np.cross(e1, e2), axis=1).sum())


# ----------------------------------------------------------------------------------------------
# geodesic distances
# ----------------------------------------------------------------------------------------------
def geodesic_distances(vertices, faces, sources, t_coef: float = 1.0, robust: bool = True, progress: bool | None = None) -> np.ndarray:
    r"""Geodesic distances from each source vertex to every vertex, by the heat method [2]_.

    For each source :math:`s`: diffuse heat for a short time :math:`t = c\,h^2` (:math:`h` the mean
    edge length, :math:`c` = ``t_coef``) by one backward Euler step :math:`(M + tL)\,u = \delta_s`,
    normalise its gradient :math:`X = -\nabla u / |\nabla u|` and solve the Poisson problem
    :math:`L\phi = \nabla\!\cdot X`; :math:`\phi - \phi(s)` is the distance. The factorisations are
    computed once per mesh (potpourri3d's ``MeshHeatMethodDistanceSolver``), so each source costs two
    back-substitutions. With ``robust=True`` the operators are built on the intrinsic Delaunay
    triangulation [3]_, which keeps the result sane on poor triangles.

    Cost and accuracy, measured on FAUST_r ``tr_reg_080`` (5000 vertices; Intel Xeon, one core):
    1.5-2.5 ms per source, so the full :math:`5000 \times 5000` matrix takes **about 7-13 s**
    depending on load. potpourri3d has no batched many-source solve (``compute_distance_multisource``
    is the distance to the *nearest* of several sources) and holds the GIL (two threads were slower
    than one), so sources are solved one by one. Against the exact
    polyhedral geodesics of Mitchell-Mount-Papadimitriou (``pygeodesic``, ~80 ms per source, i.e.
    ~7 min per matrix) on 8 sources × 5000 targets of two FAUST_r shapes, in units of
    :math:`\sqrt{\mathrm{area}}`: mean absolute error 0.0012 for exact distances below 0.02,
    0.0019 in [0.02, 0.05), 0.0035 in [0.05, 0.1), 0.0049 in [0.1, 0.25), 0.0075 in [0.25, 0.5) and
    0.011 beyond; the relative bias is within ±1.5 % except very close to the source (-7 % below 0.02,
    where the diffusion smooths the cone tip). ``t_coef`` = 1 was the best of {0.25, 0.5, 1, 2}; the
    non-robust operators differ by < 0.0002. potpourri3d's fast marching is similar on average but
    biased +1.5-3.5 %. On a unit icosphere (2562 vertices) the antipodal distance is within 1 % of
    :math:`\pi`. A mean Princeton error of 0.02 therefore carries roughly ±0.002 of method error.

    Parameters
    ----------
    vertices : (n, 3) array
    faces : (m, 3) int array
    sources : int or sequence of int
        Source vertex indices.
    t_coef : float
        Diffusion time as a multiple of the squared mean edge length.
    robust : bool
        Intrinsic-Delaunay operators (recommended).
    progress : bool, optional
        Show a progress bar; default only for 1000 sources or more.

    Returns
    -------
    (len(sources), n) float64
        Row ``i`` holds the distances from ``sources[i]``; a scalar ``sources`` gives shape (1, n).
    """
    import potpourri3d as pp3d
    from tqdm.auto import tqdm

    v, f = _as_mesh(vertices, faces)
    src = np.atleast_1d(np.asarray(sources, dtype=np.int64))
    if src.ndim != 1:
        raise ValueError(f"sources must be an int or a 1-D sequence, got shape {src.shape}")
    if src.size and (src.min() < 0 or src.max() >= v.shape[0]):
        raise IndexError(f"source vertices must lie in [0, {v.shape[0]}), found [{src.min()}, {src.max()}]")
    solver = pp3d.MeshHeatMethodDistanceSolver(v, f, t_coef=float(t_coef), use_robust=bool(robust))
    out = np.empty((src.size, v.shape[0]), dtype=np.float64)
    show = src.size >= 1000 if progress is None else progress
    for row, s in enumerate(tqdm(src, desc="geodesics", unit="src", disable=not show, leave=False)):
        out[row] = solver.compute_distance(int(s))
    return out


class GeodesicCache:
    r"""Dense all-pairs geodesic matrices of shapes, computed once and kept on disk.

    The Princeton protocol needs :math:`d_Y(T(x_k), y_k)` for thousands of :math:`k` per pair, i.e.
    essentially all rows of the target's distance matrix, and the same target appears in many pairs.
    The :math:`n \times n` matrix (heat method, :func:`geodesic_distances`) is stored as float32
    ``<key>.npy`` (100 MB for 5000 vertices) plus a ``<key>.json`` sidecar holding its SHA-256, under
    ``directory``; the key is a SHA-256 of the exact vertex/face bytes and the solver settings. Files
    are written atomically (temporary file, then rename); on reading, a file that is missing, truncated,
    of the wrong shape or whose checksum differs is recomputed, never trusted.

    With ``symmetrize=True`` (default) the stored matrix is :math:`(D + D^\top)/2`: the heat method is
    not exactly symmetric (mean asymmetry ~0.005 :math:`\sqrt{\mathrm{area}}` on FAUST_r), and averaging
    makes :math:`d(a, b) = d(b, a)` and slightly reduces the error against exact geodesics.

    Parameters
    ----------
    directory : path, optional
        Default ``$DS_REGISTRATION_CACHE/geodesics``, else ``~/.cache/ds_registration/geodesics``.
    t_coef, robust : see :func:`geodesic_distances`.
    symmetrize : bool
    in_memory : int
        How many matrices to keep loaded (least recently used are dropped).

    Examples
    --------
    >>> cache = GeodesicCache()                               # doctest: +SKIP
    >>> d = cache.matrix(vb, fb)                              # (n_B, n_B) float32
    >>> err = geodesic_error(vb, fb, pred, gt, geodesics=cache)
    """

    def __init__(self, directory: "str | os.PathLike | None" = None, t_coef: float = 1.0, robust: bool = True,
                 symmetrize: bool = True, in_memory: int = 2):
        if directory is None:
            env = os.environ.get(CACHE_ENV)
            base = Path(env).expanduser() if env else Path.home() / ".cache" / "ds_registration"
            directory = base / "geodesics"
        self.directory = Path(directory).expanduser()
        self.t_coef = float(t_coef)
        self.robust = bool(robust)
        self.symmetrize = bool(symmetrize)
        self.in_memory = int(in_memory)
        self._loaded: "OrderedDict[str, np.ndarray]" = OrderedDict()

    def __repr__(self) -> str:
        return f"GeodesicCache(directory={str(self.directory)!r}, t_coef={self.t_coef}, symmetrize={self.symmetrize})"

    def key(self, vertices, faces) -> str:
        """SHA-256 of the vertex (float64) and face (int64) bytes and of the solver settings."""
        v, f = _as_mesh(vertices, faces)
        h = hashlib.sha256()
        h.update(f"ds_registration-geodesics-v{_GEODESIC_FORMAT}-t{self.t_coef!r}-r{self.robust}-s{self.symmetrize}".encode())
        h.update(np.asarray(v.shape, dtype="<i8").tobytes())
        h.update(v.astype("<f8", copy=False).tobytes())
        h.update(f.astype("<i8", copy=False).tobytes())
        return h.hexdigest()

    def path(self, vertices, faces) -> Path:
        return self.directory / f"{self.key(vertices, faces)}.npy"

    def matrix(self, vertices, faces) -> np.ndarray:
        """The (n, n) float32 geodesic matrix of the mesh (read-only), from memory, disk or computed."""
        v, f = _as_mesh(vertices, faces)
        key = self.key(v, f)
        if key in self._loaded:
            self._loaded.move_to_end(key)
            return self._loaded[key]
        d = self._read(key, v.shape[0])
        if d is None:
            t = time.perf_counter()
            d = geodesic_distances(v, f, np.arange(v.shape[0]), t_coef=self.t_coef, robust=self.robust)
            if self.symmetrize:
                d = 0.5 * (d + d.T)
            d = d.astype(np.float32)
            logger.info("geodesic matrix %d x %d computed in %.1f s", d.shape[0], d.shape[1], time.perf_counter() - t)
            self._write(key, d)
        d.setflags(write=False)
        self._loaded[key] = d
        while len(self._loaded) > max(self.in_memory, 0):
            self._loaded.popitem(last=False)
        return d

    def clear_memory(self) -> None:
        self._loaded.clear()

    def _read(self, key: str, n: int) -> np.ndarray | None:
        npy, meta = self.directory / f"{key}.npy", self.directory / f"{key}.json"
        if not npy.is_file():
            return None
        try:
            info = json.loads(meta.read_text(encoding="utf-8"))
            raw = npy.read_bytes()
            if hashlib.sha256(raw).hexdigest() != info["sha256"]:
                raise ValueError("checksum mismatch")
            d = np.load(io.BytesIO(raw), allow_pickle=False)
            if d.dtype != np.float32 or d.shape != (n, n):
                raise ValueError(f"expected ({n}, {n}) float32, found {d.shape} {d.dtype}")
        except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
            logger.warning("geodesic cache %s unusable (%s); recomputing", npy, exc)
            return None
        return d

    def _write(self, key: str, d: np.ndarray) -> None:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            buf = io.BytesIO()
            np.save(buf, d, allow_pickle=False)
            raw = buf.getvalue()
            meta = {"format": _GEODESIC_FORMAT, "n": int(d.shape[0]), "sha256": hashlib.sha256(raw).hexdigest(),
                    "t_coef": self.t_coef, "robust": self.robust, "symmetrize": self.symmetrize}
            _atomic_write(self.directory / f"{key}.npy", raw)
            _atomic_write(self.directory / f"{key}.json", json.dumps(meta, indent=1).encode())
        except OSError as exc:
            logger.warning("cannot write geodesic cache under %s (%s); continuing without it", self.directory, exc)


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


# ----------------------------------------------------------------------------------------------
# Princeton-protocol error and cumulative curves
# ----------------------------------------------------------------------------------------------
def geodesic_error(target_vertices, target_faces, predicted, ground_truth, geodesics=None) -> np.ndarray:
    r"""Normalised geodesic error of predicted correspondences (Princeton protocol, Kim et al. 2011 [1]_).

    .. math::

        e_k = \frac{d_Y(p_k, g_k)}{\sqrt{\mathrm{area}(Y)}}

    where :math:`p_k` is the predicted and :math:`g_k` the ground-truth target vertex of the
    :math:`k`-th ground-truth point. Papers report :math:`100\,\bar e`.

    Parameters
    ----------
    target_vertices : (n, 3) array
    target_faces : (m, 3) int array
    predicted, ground_truth : (K,) int arrays
        Target vertex indices.
    geodesics : None, (n, n) array or GeodesicCache
        Distances on the target. ``None`` computes by the heat method only the rows needed (those of
        the distinct predicted or ground-truth vertices, whichever are fewer); a cache gives the
        stored full matrix.

    Returns
    -------
    (K,) float64
    """
    v, f = _as_mesh(target_vertices, target_faces)
    pred = np.asarray(predicted, dtype=np.int64).ravel()
    gt = np.asarray(ground_truth, dtype=np.int64).ravel()
    if pred.shape != gt.shape:
        raise ValueError(f"predicted and ground_truth differ in length: {pred.shape[0]} vs {gt.shape[0]}")
    n = v.shape[0]
    for name, idx in (("predicted", pred), ("ground_truth", gt)):
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"{name} indices must lie in [0, {n}), found [{idx.min()}, {idx.max()}]")
    scale = np.sqrt(mesh_area(v, f))
    if pred.size == 0:
        return np.empty(0)
    if isinstance(geodesics, GeodesicCache):
        geodesics = geodesics.matrix(v, f)
    if geodesics is None:
        up, ip = np.unique(pred, return_inverse=True)
        ug, ig = np.unique(gt, return_inverse=True)
        if up.size <= ug.size:
            dist = geodesic_distances(v, f, up)[ip.ravel(), gt]
        else:
            dist = geodesic_distances(v, f, ug)[ig.ravel(), pred]
    else:
        d = np.asarray(geodesics)
        if d.shape != (n, n):
            raise ValueError(f"geodesics must be ({n}, {n}) for this target, got {d.shape}")
        dist = d[pred, gt]
    return np.asarray(dist, dtype=np.float64) / scale


def _flat_errors(errors) -> np.ndarray:
    if isinstance(errors, np.ndarray):
        return errors.astype(np.float64, copy=False).ravel()
    parts = [np.asarray(e, dtype=np.float64).ravel() for e in errors]
    return np.concatenate(parts) if parts else np.empty(0)


def cumulative_curve(errors, thresholds=DEFAULT_THRESHOLDS) -> np.ndarray:
    r"""Fraction of correspondences whose error is at most each threshold.

    .. math:: c(\theta) = \frac{1}{K}\,\big|\{k : e_k \le \theta\}\big|

    Parameters
    ----------
    errors : array or sequence of arrays
        Errors (e.g. from :func:`geodesic_error`); several arrays are pooled.
    thresholds : (T,) array
        Default 101 values from 0 to 0.25.

    Returns
    -------
    (T,) float64 in [0, 1], non-decreasing for sorted thresholds; NaN errors count as failures.
    """
    e = _flat_errors(errors)
    th = np.asarray(thresholds, dtype=np.float64).ravel()
    if e.size == 0:
        raise ValueError("no errors given")
    finite = np.sort(e[~np.isnan(e)])
    return np.searchsorted(finite, th, side="right") / e.size


def plot_curves(curves: Mapping[str, Sequence], path: "str | os.PathLike", thresholds=DEFAULT_THRESHOLDS,
                title: str | None = None) -> Path:
    """Write the cumulative error curves of several methods to a PNG (matplotlib, Agg; no display needed).

    Parameters
    ----------
    curves : mapping label -> errors
        Each value is what :func:`cumulative_curve` accepts; the legend adds its mean error × 100.
    path : path of the PNG (folders are created).
    thresholds : the x axis.
    title : optional title.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    th = np.asarray(thresholds, dtype=np.float64)
    fig = Figure(figsize=(5.5, 4.2), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    for label, errors in curves.items():
        e = _flat_errors(errors)
        ax.plot(th, cumulative_curve(e, th), label=f"{label} ({100 * np.nanmean(e):.2f})")
    ax.set_xlim(th[0], th[-1])
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("geodesic error / sqrt(area)")
    ax.set_ylabel("fraction of correspondences")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, title="mean error ×100", title_fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


# ----------------------------------------------------------------------------------------------
# conformal distortion
# ----------------------------------------------------------------------------------------------
def _local_frames(p0, p1, p2):
    """2-D coordinates (m, 2, 2) of the edges p1-p0, p2-p0 (columns) in each triangle's own plane.

    First axis along p1-p0, second axis in the plane towards p2: ``[[|e1|, e2.u], [0, |e1 x e2|/|e1|]]``.
    """
    e1, e2 = p1 - p0, p2 - p0
    len1 = np.linalg.norm(e1, axis=1)
    safe = np.where(len1 > 0, len1, 1.0)
    out = np.zeros((p0.shape[0], 2, 2))
    out[:, 0, 0] = len1
    out[:, 0, 1] = (e2 * e1).sum(axis=1) / safe
    out[:, 1, 1] = np.linalg.norm(np.cross(e1, e2), axis=1) / safe
    return out


def triangle_jacobians(source_vertices, source_faces, mapped_vertices) -> np.ndarray:
    r"""Per-triangle 2×2 Jacobian of the piecewise-affine map, in local orthonormal frames.

    Triangle :math:`t = (i, j, k)` with edges :math:`P = [x_j - x_i,\ x_k - x_i]` and image edges
    :math:`Q = [y_j - y_i,\ y_k - y_i]`, each written in 2-D coordinates of its own plane (first axis
    along the first edge, second axis in the plane, so both frames have positive orientation):
    :math:`J = Q P^{-1}`. Source triangles of zero area give NaN.

    Returns
    -------
    (m, 2, 2) float64
    """
    xs, f = _as_mesh(source_vertices, source_faces)
    ys = np.asarray(mapped_vertices, dtype=np.float64)
    if ys.shape != xs.shape:
        raise ValueError(f"mapped_vertices must have the shape of source_vertices {xs.shape}, got {ys.shape}")
    p = _local_frames(xs[f[:, 0]], xs[f[:, 1]], xs[f[:, 2]])
    q = _local_frames(ys[f[:, 0]], ys[f[:, 1]], ys[f[:, 2]])
    det = p[:, 0, 0] * p[:, 1, 1]
    ok = det > 0
    inv = np.full_like(p, np.nan)
    inv[ok, 0, 0] = p[ok, 1, 1] / det[ok]
    inv[ok, 0, 1] = -p[ok, 0, 1] / det[ok]
    inv[ok, 1, 0] = 0.0
    inv[ok, 1, 1] = p[ok, 0, 0] / det[ok]
    return q @ inv


def mips_distortion(source_vertices, source_faces, mapped_vertices, rtol: float = 1e-12) -> np.ndarray:
    r"""Conformal (MIPS) distortion of each source triangle under a map, Hormann & Greiner 2000 [4]_.

    With :math:`J` the 2×2 Jacobian of the affine map from a source triangle onto its image
    (:func:`triangle_jacobians`) and :math:`\sigma_1 \ge \sigma_2` its singular values,

    .. math::

        E_\mathrm{MIPS} = \frac12\left(\frac{\sigma_1}{\sigma_2} + \frac{\sigma_2}{\sigma_1}\right)
                        = \frac{\|J\|_F^2}{2\,|\det J|} \;\ge 1,

    with equality exactly when the map is conformal (a similarity) on that triangle. It does not
    depend on scale, so maps onto a target of another size compare directly. Local frames are each
    positively oriented, so a flipped image triangle is not flagged; only its shape counts.

    Parameters
    ----------
    source_vertices : (n, 3) array
    source_faces : (m, 3) int array
    mapped_vertices : (n, 3) array
        Image of each source vertex (e.g. ``target_vertices[source_to_target]`` or a deformed source).
    rtol : float
        An image triangle with :math:`2\,\mathrm{area} \le` ``rtol`` × (longest edge)² is degenerate.

    Returns
    -------
    (m,) float64
        ``inf`` for degenerate image triangles (collapsed to a segment or a point), ``nan`` for
        degenerate source triangles.
    """
    xs, f = _as_mesh(source_vertices, source_faces)
    jac = triangle_jacobians(xs, f, mapped_vertices)
    ys = np.asarray(mapped_vertices, dtype=np.float64)
    y0, y1, y2 = ys[f[:, 0]], ys[f[:, 1]], ys[f[:, 2]]
    twice_area = np.linalg.norm(np.cross(y1 - y0, y2 - y0), axis=1)
    longest2 = np.max([((y1 - y0) ** 2).sum(1), ((y2 - y1) ** 2).sum(1), ((y0 - y2) ** 2).sum(1)], axis=0)
    degenerate = twice_area <= rtol * longest2
    frob2 = (jac**2).sum(axis=(1, 2))
    det = np.abs(jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        mips = frob2 / (2.0 * det)
    mips = np.where(np.isfinite(mips), np.maximum(mips, 1.0), mips)  # >= 1 in exact arithmetic
    mips[degenerate & ~np.isnan(frob2)] = np.inf
    return mips
