"""Tests for ds_registration.geometry.spectral (cotangent Laplacian + eigensolvers)."""

import os
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from ds_registration.geometry import spectral
from ds_registration.geometry.spectral import (
    cotangent_stiffness,
    laplacian_eigenpairs,
    lumped_mass,
)

trimesh = pytest.importorskip("trimesh")

REPO = Path(__file__).resolve().parents[1]


def _data_root():
    return Path(os.environ.get("DS_REGISTRATION_DATA",
                               REPO.parent / "shared" / "data"))


def _icosphere(sub):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=1.0)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _torus(a=40, b=20):
    m = trimesh.creation.torus(1.0, 0.35, major_sections=a, minor_sections=b)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _grid(nx, ny, h=1.0):
    x, y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h, indexing="ij")
    V = np.c_[x.ravel(), y.ravel(), np.zeros(nx * ny)]
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    return V, F, idx


def _clusters(lam, rel=1e-4):
    """Index groups of (numerically) repeated eigenvalues."""
    scale = max(abs(lam[-1]), 1.0)
    cuts = np.flatnonzero(np.diff(lam) > rel * scale) + 1
    return np.split(np.arange(len(lam)), cuts)


def _check_same_eigenspaces(lam1, phi1, lam2, phi2, a, tol=1e-6):
    for g in _clusters(lam2):
        # principal cosines between the two cluster subspaces (A-inner prod.)
        M = phi1[:, g].T @ (a[:, None] * phi2[:, g])
        s = np.linalg.svd(M, compute_uv=False)
        assert s.min() > 1 - tol, (g, s.min())


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread():
    # small dense LAPACK calls are much faster (and robust to shared cores)
    # with one OpenBLAS thread
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield


@pytest.fixture(scope="module")
def sphere():
    V, F = _icosphere(3)  # 642 vertices
    return V, F, cotangent_stiffness(V, F), lumped_mass(V, F)


# --------------------------------------------------------------------------
# operators
# --------------------------------------------------------------------------
def test_stiffness_symmetric_rowsum_psd(sphere):
    V, F, W, a = sphere
    assert sp.isspmatrix_csr(W) and W.shape == (len(V), len(V))
    assert abs(W - W.T).max() == 0.0
    assert np.abs(W @ np.ones(len(V))).max() < 1e-12
    ev = np.linalg.eigvalsh(W.toarray())
    assert ev.min() > -1e-10
    assert np.isclose(a.sum(), 4 * np.pi, rtol=2e-2)  # polyhedral area
    assert np.all(a > 0)


def test_flat_grid_is_five_point_stencil():
    h = 0.1
    V, F, idx = _grid(7, 6, h)
    W = cotangent_stiffness(V, F).toarray()
    a = lumped_mass(V, F)
    i = idx[3, 2]
    nbrs = [idx[2, 2], idx[4, 2], idx[3, 1], idx[3, 3]]
    assert np.isclose(W[i, i], 4.0)
    assert np.allclose(W[i, nbrs], -1.0)
    assert np.isclose(np.abs(W[i]).sum(), 8.0)  # diagonals have weight 0
    assert np.isclose(a[i], h * h)
    # W f = -area * Laplacian(f): f = x^2 + y^2 has Laplacian 4
    f = V[:, 0] ** 2 + V[:, 1] ** 2
    inner = idx[1:-1, 1:-1].ravel()
    assert np.allclose((W @ f)[inner] / a[inner], -4.0)


def test_sphere_spectrum_matches_l_l_plus_1(sphere):
    _, _, W, a = sphere
    lam, phi = laplacian_eigenpairs(W, a, 36, method="dense")
    assert abs(lam[0]) < 1e-8
    start = 1
    for l in range(1, 6):  # discretisation error grows with l (642 vertices)
        mult = 2 * l + 1
        block = lam[start:start + mult]
        rtol = 0.03 if l <= 4 else 0.06
        assert np.allclose(block, l * (l + 1), rtol=rtol), (l, block)
        start += mult
    # the gap to the next multiplet is large
    assert lam[start - 1] < 0.9 * 42


def test_obtuse_triangle_keeps_negative_cotangent():
    # apex angle 120 degrees at vertex 2, opposite edge (0, 1)
    V = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0.0, 1 / np.sqrt(3), 0]])
    W = cotangent_stiffness(V, [[0, 1, 2]]).toarray()
    assert np.isclose(W[0, 1], -0.5 / np.tan(np.radians(120)))  # > 0
    assert W[0, 1] > 0
    assert np.isclose(W[0, 2], -0.5 / np.tan(np.radians(30)))
    assert np.allclose(W.sum(1), 0)
    assert np.linalg.eigvalsh(W).min() > -1e-12


def test_degenerate_and_sliver_faces_are_finite():
    V, F, _ = _grid(4, 4, 1.0)
    n = len(V)
    # a zero-area face (three collinear vertices) and a sliver face
    V2 = np.vstack([V, [[0.5, -1.0, 0.0], [1.0, -1.0, 0.0],
                        [0.0, -1.0, 0.0], [0.5, -1.0 - 1e-9, 0.0]]])
    F2 = np.vstack([F, [[n + 2, n, n + 1]], [[n + 2, n + 3, n + 1]]])
    W = cotangent_stiffness(V2, F2)
    a = lumped_mass(V2, F2)
    assert np.all(np.isfinite(W.data)) and np.all(np.isfinite(a))
    assert abs(W - W.T).max() == 0.0
    assert np.abs(W @ np.ones(len(V2))).max() < 1e-9
    # |cot| clipped at 1e4: no weight above 0.5 * 2e4
    assert np.abs(W.data).max() <= 2e4 + 1e-6
    # the exactly-degenerate face contributes nothing
    W_only_zero = cotangent_stiffness(V2, np.vstack([F, [[n + 2, n, n + 1]]]))
    assert W_only_zero[n:, :].nnz == 0
    assert np.all(lumped_mass(V2, np.vstack([F, [[n + 2, n, n + 1]]]))[n:]
                  == 0)
    # a fully degenerate mesh gives the zero matrix
    Wz = cotangent_stiffness(np.zeros((3, 3)), [[0, 1, 2]])
    assert np.all(Wz.toarray() == 0)


def test_mesh_input_errors():
    V, F, _ = _grid(3, 3)
    with pytest.raises(ValueError):
        cotangent_stiffness(V[:, :2], F)
    with pytest.raises(ValueError):
        cotangent_stiffness(V, F + 100)
    with pytest.raises(ValueError):
        lumped_mass(np.where(V == 0, np.nan, V), F)


# --------------------------------------------------------------------------
# eigensolvers
# --------------------------------------------------------------------------
def test_sliced_matches_eigsh_with_repeated_eigenvalues(sphere):
    _, _, W, a = sphere
    k = 64  # l = 0..7 complete: ends in a spectral gap
    lam_e, phi_e = laplacian_eigenpairs(W, a, k, method="eigsh", tol=1e-12)
    lam_s, phi_s, info = laplacian_eigenpairs(
        W, a, k, method="sliced", window_size=16, log=True)
    assert info["method"] == "sliced"
    assert len(info["windows"]) >= 3
    assert abs(lam_s[0]) < 1e-8
    assert np.all(np.diff(lam_s) >= 0)
    assert np.allclose(lam_s[1:], lam_e[1:], rtol=1e-6, atol=0)
    assert np.abs(phi_s.T @ (a[:, None] * phi_s) - np.eye(k)).max() < 1e-8
    _check_same_eigenspaces(lam_e, phi_e, lam_s, phi_s, a)
    assert info["max_rel_residual"] < 1e-6


def test_sliced_matches_dense_on_torus():
    V, F = _torus(40, 20)  # 800 vertices, double eigenvalues
    W, a = cotangent_stiffness(V, F), lumped_mass(V, F)
    lam_d, phi_d = laplacian_eigenpairs(W, a, 60, method="dense")
    lam_s, phi_s = laplacian_eigenpairs(W, a, 60, window_size=12,
                                        block_size=1, workers=2)
    assert np.allclose(lam_s[1:], lam_d[1:], rtol=1e-6)
    k = _clusters(lam_d)[-1][0]  # drop a cluster that k may cut through
    _check_same_eigenspaces(lam_d[:k], phi_d[:, :k], lam_s[:k],
                            phi_s[:, :k], a)


def _spiky_grid(n=40, eps=1e-6, every=3):
    """A unit grid with near-duplicate vertices hanging off its boundary.

    Each extra vertex sits ``eps`` edge lengths outside a boundary vertex and
    is joined to it and its two boundary neighbours by two slivers: a vertex
    of almost no area and clipped cotangents, as Poisson scan meshes have
    after trimming.  With the preprocessing's mass floor (1e-3 of the mean)
    the scaled matrix has a norm of ~1e10.
    """
    V, F, idx = _grid(n, n, 1.0 / (n - 1))
    extra, faces = [], []
    for t in range(1, n - 1, every):
        x, v, y = idx[t - 1, 0], idx[t, 0], idx[t + 1, 0]
        extra.append(V[v] - [0.0, eps / (n - 1), 0.0])
        w = len(V) + len(extra) - 1
        faces += [[x, w, v], [v, w, y]]
    return np.r_[V, extra], np.r_[F, faces]


def test_sliced_is_accurate_with_near_zero_area_vertices(caplog):
    # The demo's scan mesh warned "max relative residual 2.63e-04": Ritz
    # vectors kept rounding-level components along the ~1e10 eigenvalues of
    # the near-zero-area vertices.  Purified Ritz vectors meet tol there.
    V, F = _spiky_grid()
    W = cotangent_stiffness(V, F)
    a = lumped_mass(V, F)
    a = np.maximum(a, 1e-3 * a.mean())
    d = 1.0 / np.sqrt(a)
    assert (W.diagonal() * d * d).max() > 1e10
    with caplog.at_level("WARNING", logger=spectral.__name__):
        lam, phi, info = laplacian_eigenpairs(W, a, 300, log=True)
    assert info["method"] == "sliced"
    assert info["max_rel_residual"] < 1e-7, info["max_rel_residual"]
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
    assert abs(lam[0]) < 1e-9  # W 1 = 0: the constant is an exact eigenvector
    assert np.abs(phi.T @ (a[:, None] * phi) - np.eye(300)).max() < 1e-10


def test_sliced_is_deterministic_and_sign_normalised(sphere):
    _, _, W, a = sphere
    r1 = laplacian_eigenpairs(W, a, 40, window_size=12, workers=2)
    r2 = laplacian_eigenpairs(W, a, 40, window_size=12, workers=2)
    r3 = laplacian_eigenpairs(W, a, 40, window_size=12, workers=1)
    for x, y in zip(r1, r2):
        assert np.array_equal(x, y)
    for x, y in zip(r1, r3):
        assert np.array_equal(x, y)
    phi = r1[1]
    assert np.all(phi[np.argmax(np.abs(phi), 0), np.arange(phi.shape[1])]
                  > 0)
    # eigsh is deterministic too (seeded v0)
    e1 = laplacian_eigenpairs(W, a, 10, method="eigsh")
    e2 = laplacian_eigenpairs(W, a, 10, method="eigsh")
    assert np.array_equal(e1[1], e2[1])


def test_default_window_threads_follow_the_thread_budget(monkeypatch, sphere):
    """A batch worker with one compute thread (OMP_NUM_THREADS=1) runs the windows in one thread, not one per
    core; a budget above the cores is capped by them; the result is the same."""
    monkeypatch.setattr(spectral.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert spectral._cpu_count() == 1
    _, _, W, a = sphere
    one = laplacian_eigenpairs(W, a, 40, window_size=12)
    monkeypatch.setenv("OMP_NUM_THREADS", "16")
    assert spectral._cpu_count() == 4
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert spectral._cpu_count() == 4
    for x, y in zip(one, laplacian_eigenpairs(W, a, 40, window_size=12)):
        assert np.array_equal(x, y)


def test_inertia_check_repairs_a_missed_eigenvalue(monkeypatch):
    V, F = _icosphere(3)
    rng = np.random.default_rng(1)  # break the symmetry: simple spectrum
    V = V * (1 + 0.05 * rng.standard_normal(len(V)))[:, None]
    W, a = cotangent_stiffness(V, F), lumped_mass(V, F)
    lam_d, _ = laplacian_eigenpairs(W, a, 50, method="dense")
    real = spectral._lanczos_window
    calls = []

    def lossy(solve, n, sigma, nev, block, tol, rng, max_dim, **kw):
        lam, Y, reach, m = real(solve, n, sigma, nev, block, tol, rng,
                                max_dim, **kw)
        calls.append(sigma)
        if len(calls) == 2:  # silently drop the pair nearest the shift
            return lam[1:], Y[:, 1:], reach, m
        return lam, Y, reach, m

    monkeypatch.setattr(spectral, "_lanczos_window", lossy)
    lam_s, _, info = laplacian_eigenpairs(W, a, 50, window_size=12,
                                          log=True)
    assert info["repairs"] >= 1
    assert np.allclose(lam_s[1:], lam_d[1:], rtol=1e-6)


def test_small_problem_uses_dense_and_k_near_n():
    V, F = _icosphere(1)  # 42 vertices
    W, a = cotangent_stiffness(V, F), lumped_mass(V, F)
    lam, phi, info = laplacian_eigenpairs(W, a, 41, log=True)
    assert info["method"] == "dense"
    assert np.abs(phi.T @ (a[:, None] * phi) - np.eye(41)).max() < 1e-8
    ref = scipy.linalg.eigh(W.toarray(), np.diag(a), eigvals_only=True)
    assert np.allclose(lam[1:], ref[1:41], rtol=1e-8)


def test_eigensolver_input_errors(sphere):
    _, _, W, a = sphere
    n = W.shape[0]
    with pytest.raises(ValueError, match="k must"):
        laplacian_eigenpairs(W, a, n)
    with pytest.raises(ValueError, match="k must"):
        laplacian_eigenpairs(W, a, 0)
    with pytest.raises(ValueError, match="square"):
        laplacian_eigenpairs(W[:, :-1], a, 5)
    Wn = W.copy()
    Wn.data[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        laplacian_eigenpairs(Wn, a, 5)
    an = a.copy()
    an[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        laplacian_eigenpairs(W, an, 5)
    an = a.copy()
    an[3] = -1.0
    with pytest.raises(ValueError, match="negative"):
        laplacian_eigenpairs(W, an, 5)
    an[3] = 0.0
    with pytest.raises(ValueError, match="zero"):
        laplacian_eigenpairs(W, an, 5)
    with pytest.raises(ValueError, match="shape"):
        laplacian_eigenpairs(W, a[:-1], 5)
    with pytest.raises(ValueError, match="symmetric"):
        laplacian_eigenpairs(W + sp.triu(W, 1), a, 5)
    with pytest.raises(ValueError, match="method"):
        laplacian_eigenpairs(W, a, 5, method="lobpcg")


@pytest.mark.data
def test_faust_shape_sliced_vs_eigsh():
    path = _data_root() / "FAUST_r" / "off" / "tr_reg_080.off"
    if not path.is_file():
        pytest.skip(f"FAUST_r data not found at {path}")
    m = trimesh.load(path, process=False)
    V = np.asarray(m.vertices, float)
    F = np.asarray(m.faces, np.int64)
    W, a = cotangent_stiffness(V, F), lumped_mass(V, F)
    assert np.isclose(a.sum(), m.area)
    lam_e, phi_e = laplacian_eigenpairs(W, a, 60, method="eigsh", tol=1e-12)
    lam_s, phi_s = laplacian_eigenpairs(W, a, 60, window_size=24)
    assert np.allclose(lam_s[1:], lam_e[1:], rtol=1e-6)
    assert np.abs(phi_s.T @ (a[:, None] * phi_s) - np.eye(60)).max() < 1e-8
    # non-degenerate spectrum: the eigenvectors agree individually
    assert np.allclose(np.abs(np.sum(phi_s * a[:, None] * phi_e, 0)), 1,
                       atol=1e-6)
