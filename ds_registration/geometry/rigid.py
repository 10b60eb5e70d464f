"""Rigid motions: the weighted Procrustes fit and validation of 4 × 4 poses."""

from __future__ import annotations

import numpy as np

__all__ = ["weighted_kabsch", "check_rigid_transform", "rotation_angle_deg"]


def weighted_kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray, allow_reflection: bool = False) -> tuple[np.ndarray, np.ndarray]:
    r"""The rotation R and translation t minimising :math:`\sum_i w_i \lVert R s_i + t - q_i\rVert^2`.

    Kabsch (1976) / Umeyama (1991), without scaling; reflections excluded unless ``allow_reflection``
    (then R is the best orthogonal matrix, :math:`\det R = \pm 1`).
    """
    w = weights / weights.sum()
    mu_s, mu_t = w @ source, w @ target
    cov = ((target - mu_t) * w[:, None]).T @ (source - mu_s)
    u, _, vt = np.linalg.svd(cov)
    d = 1.0 if allow_reflection else np.sign(np.linalg.det(u @ vt))
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    return rotation, mu_t - rotation @ mu_s


def check_rigid_transform(pose, what: str = "init", error: type[Exception] = ValueError) -> np.ndarray:
    """``pose`` as a float (4, 4) array; raises ``error`` naming ``what`` unless it is a finite proper rigid motion
    (orthonormal 3 × 3 block with determinant +1, last row 0 0 0 1)."""
    m = np.asarray(pose, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise error(f"{what} must be a finite 4x4 rigid transform, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise error(f"{what} must be a rigid transform (a rotation without scaling or reflection, last row 0 0 0 1)")
    return m


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a rotation matrix, in degrees (0 for the identity, 180 for a half turn)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))
