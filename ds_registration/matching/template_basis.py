r"""The template's deformation space for fitting it to bare points (tracking's warm path, partial scans): its
Laplace–Beltrami basis, and a state in it.

A tracked template is the rest template :math:`X^0` (n×3, input units) deformed in its own spectral
basis and moved rigidly,

.. math::
    X(\theta) = \bigl(X^0 + \Phi_k \tau\bigr) R^\top + \mathbf 1 t^\top,
    \qquad \theta = (R, t, \tau), \quad \tau \in \mathbb R^{k \times 3},

with :math:`\Phi` the first eigenvectors of the template's cotangent Laplacian, orthonormal for its
lumped mass :math:`A` (:math:`\Phi^\top A \Phi = I`, from
:func:`~ds_registration.geometry.preprocess.preprocess`; the mass is the normalised one, which only
scales the inner product). Every frame deforms the *rest* template: the state of the previous frame
is a starting point and a prior, never a new rest shape, so errors cannot accumulate in the geometry.

:func:`state_from_vertices` expresses any deformed template (a Deep Shells result) as a state: it
alternates the weighted Procrustes fit of :math:`R, t` with the projection
:math:`\tau = \Phi_k^\top A\,(R^\top(V - t) - X^0)`, the :math:`A`-orthogonal least-squares fit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ds_registration.display import CompactRepr
from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.geometry.rigid import weighted_kabsch
from ds_registration.geometry.shape import Shape, vertex_normals
from ds_registration.matching.quality import mesh_edges
from ds_registration.matching.result import follow_nearest_kept

__all__ = ["TemplateBasis", "WarmState", "template_basis", "state_from_vertices", "extrapolate"]


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class TemplateBasis(CompactRepr):
    """The template's rest geometry and spectral basis, per input vertex.

    Attributes
    ----------
    vertices : (n, 3) rest positions, input units.
    faces : (m, 3) int64.
    evecs : (n, K) float64, :math:`\\Phi` (a vertex dropped by cleaning uses its stand-in's row).
    evals : (K,) ascending Laplacian eigenvalues (normalised units; only their ratios are used).
    mass : (n,) lumped vertex areas, normalised so that :math:`\\Phi^\\top A \\Phi = I`.
    edges : (e, 2) unique edges; rest_lengths : (e,) their rest lengths.
    sqrt_area : float, square root of the rest surface area (input units), the scale of every
        threshold and error.
    mean_edge : float, mean rest edge length (input units).
    """

    vertices: np.ndarray
    faces: np.ndarray
    evecs: np.ndarray
    evals: np.ndarray
    mass: np.ndarray
    edges: np.ndarray
    rest_lengths: np.ndarray
    sqrt_area: float
    mean_edge: float

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def k_max(self) -> int:
        return int(self.evecs.shape[1])

    def deform(self, state: "WarmState") -> np.ndarray:
        """(n, 3) deformed vertices :math:`X(\\theta)`."""
        return self.body(state) @ state.rotation.T + state.translation

    def body(self, state: "WarmState") -> np.ndarray:
        """(n, 3) the template deformed in its body frame, :math:`X^0 + \\Phi_k\\tau` (before the rigid motion)."""
        k = state.coefficients.shape[0]
        return self.vertices + self.evecs[:, :k] @ state.coefficients

    def normals(self, vertices: np.ndarray) -> np.ndarray:
        """(n, 3) area-weighted unit vertex normals of the template with these vertex positions."""
        return vertex_normals(vertices, self.faces)


@dataclasses.dataclass(frozen=True, repr=False)
class WarmState(CompactRepr):
    """:math:`\\theta = (R, t, \\tau)`: rotation (3, 3), translation (3,), coefficients (k, 3)."""

    rotation: np.ndarray
    translation: np.ndarray
    coefficients: np.ndarray


def template_basis(template: PreparedShape, k_max: int = 500) -> TemplateBasis:
    """The warm path's view of a prepared template: its first ``k_max`` eigenpairs, per input vertex."""
    k = min(int(k_max), template.evecs.shape[1])
    stand_in = follow_nearest_kept(template.input_vertices, template.report.vertex_map)
    vertices = np.asarray(template.input_vertices, dtype=np.float64)
    faces = np.asarray(template.input_faces, dtype=np.int64)
    # Column-major, so that the leading columns Phi_k are one contiguous block at every level.
    evecs = np.asfortranarray(template.evecs[stand_in, :k], dtype=np.float64)
    # Input vertices sharing a stand-in share its mass, so Phi^T A Phi stays the identity.
    counts = np.bincount(stand_in, minlength=template.mass.shape[0])
    mass = template.mass[stand_in] / counts[stand_in]
    edges = mesh_edges(faces)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return TemplateBasis(
        vertices=vertices, faces=faces, evecs=evecs, evals=np.asarray(template.evals[:k], dtype=np.float64),
        mass=np.asarray(mass, dtype=np.float64), edges=edges, rest_lengths=lengths,
        sqrt_area=float(np.sqrt(Shape(vertices, faces).area)), mean_edge=float(lengths.mean()),
    )


def state_from_vertices(basis: TemplateBasis, vertices: np.ndarray, k: int | None = None, iterations: int = 4) -> WarmState:
    """The state whose deformed template best fits ``vertices`` (n, 3) (alternating Procrustes and projection)."""
    v = np.asarray(vertices, dtype=np.float64)
    k = basis.k_max if k is None else min(int(k), basis.k_max)
    phi = basis.evecs[:, :k]
    tau = np.zeros((k, 3))
    rotation, translation = weighted_kabsch(basis.vertices, v, basis.mass)
    for _ in range(iterations):
        local = (v - translation) @ rotation
        tau = phi.T @ (basis.mass[:, None] * (local - basis.vertices))
        rotation, translation = weighted_kabsch(basis.vertices + phi @ tau, v, basis.mass)
    return WarmState(rotation, translation, tau)


def extrapolate(basis: TemplateBasis, previous: WarmState, before: WarmState | None, gain: float) -> WarmState:
    r"""Damped constant-velocity prediction of the next state (``gain`` :math:`g \in [0, 1]`):

    .. math::
        R' = (R_1 R_0^\top)^{g} R_1, \qquad c' = c_1 + g\,(c_1 - c_0), \qquad \tau' = \tau_1 + g\,(\tau_1 - \tau_0),

    with :math:`c` the deformed template's centroid (so the turn is about the body, not the origin)
    and :math:`t'` chosen to put the predicted centroid at :math:`c'`. ``before=None`` or ``gain=0``: no motion."""
    from scipy.spatial.transform import Rotation

    if before is None or gain <= 0:
        return previous
    k = max(previous.coefficients.shape[0], before.coefficients.shape[0])
    t1, t0 = _pad(previous.coefficients, k), _pad(before.coefficients, k)
    tau = t1 + gain * (t1 - t0)
    step = Rotation.from_rotvec(gain * Rotation.from_matrix(previous.rotation @ before.rotation.T).as_rotvec()).as_matrix()
    rotation = step @ previous.rotation
    c1 = basis.deform(previous).mean(axis=0)
    c0 = basis.deform(before).mean(axis=0)
    centre = c1 + gain * (c1 - c0)
    body = basis.vertices.mean(axis=0) + basis.evecs[:, :k].mean(axis=0) @ tau
    return WarmState(rotation, centre - rotation @ body, tau)


def _pad(tau: np.ndarray, k: int) -> np.ndarray:
    out = np.zeros((k, 3))
    out[: tau.shape[0]] = tau
    return out


def edge_stretch(basis: TemplateBasis, deformed: np.ndarray, factor: float = 2.0) -> float:
    """Fraction of template edges whose length changed by more than ``factor`` (either way)."""
    e = basis.edges
    after = np.linalg.norm(deformed[e[:, 0]] - deformed[e[:, 1]], axis=1)
    ratio = np.abs(np.log(np.maximum(after, 1e-300) / np.maximum(basis.rest_lengths, 1e-300)))
    return float(np.mean(ratio > np.log(factor)))
