r"""Rigged human body template with linear blend skinning: new poses with exact correspondence.

The package ships ``assets/human_template.npz`` (built by ``tools/build_template.py`` from the CC0
MakeHuman / MPFB2 assets, see ``assets/README.md``): a closed genus-0 body surface of 5,000 vertices,
a 163-bone skeleton, four skinning influences per vertex and a baked walk cycle. Posing moves every
vertex but never re-indexes it, so vertex :math:`i` of any posed mesh is the same body point as
vertex :math:`i` of the template: ground-truth correspondence for registration tests, demo scans and
tracking sequences.

Frame: metres, +Y up, the body faces +Z, its left side at +X; rest pose = MakeHuman base pose.

Skeleton. Bone :math:`b` has a rest matrix :math:`R_b \in SE(3)` (bone to template frame; its
columns are the bone's local X, Y, Z axes and its head, Y pointing from head to tail) and a parent
:math:`p(b)`. A pose gives every bone a local rotation :math:`Q_b \in SO(3)` about its head, in its
rest frame, plus a translation :math:`\tau` of the root. Forward kinematics

.. math::
    G_b = G_{p(b)} R_{p(b)}^{-1} R_b \begin{pmatrix} Q_b & 0 \\ 0 & 1 \end{pmatrix},
    \qquad G_{root} = T(\tau)\, R_{root} \begin{pmatrix} Q_{root} & 0 \\ 0 & 1 \end{pmatrix}

and linear blend skinning

.. math::
    x_i' = \sum_{k=1}^{4} w_{ik}\, G_{j_{ik}} R_{j_{ik}}^{-1} \tilde x_i,
    \qquad \sum_k w_{ik} = 1, \; w_{ik} \ge 0,

with :math:`\tilde x_i` the homogeneous rest position. All :math:`Q_b = I`, :math:`\tau = 0` give
the rest mesh back exactly.

Example
-------
>>> from ds_registration.assets.template import load_human_template, pose_template
>>> tpl = load_human_template()
>>> walking = pose_template(tpl, frame=12.5)        # walk cycle, fractional frames interpolate
>>> random = pose_template(tpl, seed=0)             # plausible random pose, deterministic
>>> bent = pose_template(tpl, {"lowerarm01.L": [0.5, 0.0, 0.0]})   # rotation vector, radians
>>> walking.shape == tpl.vertices.shape
True
"""

from __future__ import annotations

import dataclasses
import functools
import io
import logging
import math
from importlib import resources
from typing import Mapping

import numpy as np

__all__ = [
    "HumanTemplate",
    "load_human_template",
    "pose_template",
    "random_pose",
    "walk_cycle_pose",
    "forward_kinematics",
    "linear_blend_skinning",
    "rotation_matrix",
]

log = logging.getLogger(__name__)

_DATA_FILE = "human_template.npz"

# Random poses: per joint, ranges in degrees of (flexion about local X, twist about local Y,
# side bend / abduction about local Z). Flexion > 0 bends forwards (spine, neck, head, shoulder,
# elbow, hip) or backwards (knee); abduction > 0 moves the limb away from the mid-sagittal plane.
# The signs are resolved from the rest geometry at load time. Ranges are kept inside anatomical
# limits and away from self-contact (a thigh adducts by at most 3 degrees, elbows and knees only flex).
_RANDOM_JOINTS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "spine04": ((-7.5, 7.5), (-7.5, 7.5), (-7.5, 7.5)),
    "spine03": ((-7.5, 7.5), (-7.5, 7.5), (-7.5, 7.5)),
    "spine02": ((-7.5, 7.5), (-7.5, 7.5), (-7.5, 7.5)),
    "spine01": ((-7.5, 7.5), (-7.5, 7.5), (-7.5, 7.5)),
    "neck01": ((-15.0, 15.0), (-20.0, 20.0), (-10.0, 10.0)),
    "head": ((-15.0, 15.0), (-20.0, 20.0), (-10.0, 10.0)),
    "upperarm01.L": ((-30.0, 30.0), (-20.0, 20.0), (-20.0, 30.0)),
    "upperarm01.R": ((-30.0, 30.0), (-20.0, 20.0), (-20.0, 30.0)),
    "lowerarm01.L": ((0.0, 30.0), (-15.0, 15.0), (0.0, 0.0)),
    "lowerarm01.R": ((0.0, 30.0), (-15.0, 15.0), (0.0, 0.0)),
    "wrist.L": ((-20.0, 20.0), (0.0, 0.0), (-10.0, 10.0)),
    "wrist.R": ((-20.0, 20.0), (0.0, 0.0), (-10.0, 10.0)),
    "upperleg01.L": ((-15.0, 30.0), (-10.0, 10.0), (-3.0, 10.0)),
    "upperleg01.R": ((-15.0, 30.0), (-10.0, 10.0), (-3.0, 10.0)),
    "lowerleg01.L": ((0.0, 30.0), (0.0, 0.0), (0.0, 0.0)),
    "lowerleg01.R": ((0.0, 30.0), (0.0, 0.0), (0.0, 0.0)),
    "foot.L": ((-15.0, 15.0), (0.0, 0.0), (0.0, 0.0)),
    "foot.R": ((-15.0, 15.0), (0.0, 0.0), (0.0, 0.0)),
}
_FLEXES_BACKWARDS = ("lowerleg",)
_FORWARD = np.array([0.0, 0.0, 1.0])


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class HumanTemplate:
    r"""The rigged body template (immutable; arrays are read-only).

    Attributes
    ----------
    vertices : ndarray, shape (n, 3), float64
        Rest-pose vertex positions, metres.
    faces : ndarray, shape (m, 3), int64
        Triangles, counter-clockwise seen from outside (outward normals).
    skin_indices : ndarray, shape (n, 4), int64
        Bones :math:`j_{ik}` influencing vertex :math:`i`, by decreasing weight.
    skin_weights : ndarray, shape (n, 4), float64
        Their weights :math:`w_{ik} \ge 0`, rows sum to one.
    bone_names : tuple of str, length B
        MPFB2 default-rig bone names (e.g. ``"upperarm01.L"``), parents listed before children.
    bone_parents : ndarray, shape (B,), int64
        Parent index of each bone, -1 for the root.
    bone_heads, bone_tails : ndarray, shape (B, 3), float64
        Rest head (joint centre) and tail positions, metres.
    bone_rest : ndarray, shape (B, 4, 4), float64
        Rest matrices :math:`R_b`: columns local X, Y (head to tail), Z axes and the head.
    walk_bones : ndarray, shape (K,), int64
        Bones animated by the walk cycle.
    walk_rotations : ndarray, shape (T, K, 4), float64
        Local rotation of each walk bone per frame, unit quaternion (w, x, y, z).
    walk_root_translation : ndarray, shape (T, 3), float64
        Root translation :math:`\tau` per frame, metres.
    walk_cycle_offset : ndarray, shape (3,), float64
        Translation added per completed cycle (one stride of both feet), metres.
    walk_fps : float
        Nominal frame rate of the walk cycle (frames per second).
    """

    vertices: np.ndarray
    faces: np.ndarray
    skin_indices: np.ndarray
    skin_weights: np.ndarray
    bone_names: tuple[str, ...]
    bone_parents: np.ndarray
    bone_heads: np.ndarray
    bone_tails: np.ndarray
    bone_rest: np.ndarray
    walk_bones: np.ndarray
    walk_rotations: np.ndarray
    walk_root_translation: np.ndarray
    walk_cycle_offset: np.ndarray
    walk_fps: float
    _rest_inv: np.ndarray = dataclasses.field(init=False, repr=False)
    _rest_rel: np.ndarray = dataclasses.field(init=False, repr=False)
    _bone_index: Mapping[str, int] = dataclasses.field(init=False, repr=False)
    _signs: Mapping[str, tuple[float, float]] = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if not f.init:
                continue
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                object.__setattr__(self, f.name, _readonly(v))
        rest = self.bone_rest
        inv = np.linalg.inv(rest)
        rel = np.empty_like(rest)
        for b, p in enumerate(self.bone_parents):
            rel[b] = rest[b] if p < 0 else inv[p] @ rest[b]
        object.__setattr__(self, "_rest_inv", _readonly(inv))
        object.__setattr__(self, "_rest_rel", _readonly(rel))
        object.__setattr__(self, "_bone_index", {n: i for i, n in enumerate(self.bone_names)})
        object.__setattr__(self, "_signs", {n: self._joint_signs(n) for n in _RANDOM_JOINTS if n in self._bone_index})

    def __repr__(self) -> str:
        return (f"HumanTemplate(n_vertices={self.n_vertices}, n_faces={len(self.faces)}, n_bones={self.n_bones}, "
                f"n_walk_frames={self.n_walk_frames}, walk_fps={self.walk_fps:g})")

    # ------------------------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        """Number of vertices n."""
        return len(self.vertices)

    @property
    def n_bones(self) -> int:
        """Number of bones B."""
        return len(self.bone_names)

    @property
    def n_walk_frames(self) -> int:
        """Frames T in one walk cycle (two steps)."""
        return len(self.walk_rotations)

    def bone_index(self, name: str) -> int:
        """Index of the bone called ``name``; ``KeyError`` listing close names if unknown."""
        try:
            return self._bone_index[name]
        except KeyError:
            close = [n for n in self.bone_names if n.split(".")[0] == name.split(".")[0]][:8]
            raise KeyError(f"unknown bone {name!r}" + (f"; similar: {close}" if close else "")) from None

    def _joint_signs(self, name: str) -> tuple[float, float]:
        """Signs making +flexion (about local X) and +abduction (about local Z) anatomical: the
        bone's tail moves forwards (+Z; backwards for the knee) resp. away from the mid-sagittal
        plane (for bones off the midline) for a small positive turn."""
        b = self._bone_index[name]
        frame = self.bone_rest[b, :3, :3]
        tip = self.bone_tails[b] - self.bone_heads[b]
        flex = 1.0 if np.cross(frame[:, 0], tip) @ _FORWARD > 0 else -1.0
        if name.startswith(_FLEXES_BACKWARDS):
            flex = -flex
        side = float(np.sign(self.bone_heads[b, 0]))
        lateral = np.array([side if side != 0.0 else 1.0, 0.0, 0.0])
        abd = 1.0 if np.cross(frame[:, 2], tip) @ lateral > 0 else -1.0
        return flex, abd


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------
def _normalise_rows(w: np.ndarray) -> np.ndarray:
    return w / w.sum(axis=1, keepdims=True)


@functools.lru_cache(maxsize=1)
def _load_cached() -> HumanTemplate:
    ref = resources.files("ds_registration.assets").joinpath(_DATA_FILE)
    with ref.open("rb") as fh:
        raw = fh.read()
    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    version = int(d.get("format_version", 1))
    if version != 1:
        raise ValueError(f"{_DATA_FILE}: unsupported format_version {version}")
    tpl = HumanTemplate(
        vertices=d["vertices"].astype(np.float64),
        faces=d["faces"].astype(np.int64),
        skin_indices=d["skin_indices"].astype(np.int64),
        # float32 rows sum to one only to ~1e-7: renormalise so that the blend is affine to ~1e-16
        skin_weights=_normalise_rows(d["skin_weights"].astype(np.float64)),
        bone_names=tuple(str(s) for s in d["bone_names"]),
        bone_parents=d["bone_parents"].astype(np.int64),
        bone_heads=d["bone_heads"].astype(np.float64),
        bone_tails=d["bone_tails"].astype(np.float64),
        bone_rest=d["bone_rest"].astype(np.float64),
        walk_bones=d["walk_bones"].astype(np.int64),
        walk_rotations=d["walk_rotations"].astype(np.float64),
        walk_root_translation=d["walk_root_translation"].astype(np.float64),
        walk_cycle_offset=d["walk_cycle_offset"].astype(np.float64),
        walk_fps=float(d["walk_fps"]),
    )
    log.debug("loaded %s: %d vertices, %d faces, %d bones, %d walk frames (%d KB)", _DATA_FILE,
              tpl.n_vertices, len(tpl.faces), tpl.n_bones, tpl.n_walk_frames, len(raw) // 1024)
    return tpl


def load_human_template() -> HumanTemplate:
    """Load the shipped rigged body template (``ds_registration/assets/human_template.npz``).

    The result is cached and immutable (read-only arrays), so repeated calls are free and safe.

    Returns
    -------
    template : HumanTemplate
        About 5,000 vertices, metres, +Y up, facing +Z; see :class:`HumanTemplate`.
    """
    return _load_cached()


# ----------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------
def rotation_matrix(rotation) -> np.ndarray:
    r"""A rotation matrix from a rotation vector, a matrix or a unit quaternion.

    Parameters
    ----------
    rotation : array_like, shape (3,), (3, 3) or (4,)
        Rotation vector :math:`\theta \hat a` (radians; Rodrigues:
        :math:`I + \sin\theta [\hat a]_\times + (1 - \cos\theta)[\hat a]_\times^2`), a rotation
        matrix (returned as float64), or a quaternion (w, x, y, z) (normalised here).

    Returns
    -------
    R : ndarray, shape (3, 3)
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (3, 3):
        if not np.all(np.isfinite(r)) or np.abs(r @ r.T - np.eye(3)).max() > 1e-5 or np.linalg.det(r) < 0:
            raise ValueError("not a rotation matrix")
        return r.copy()
    if r.shape == (4,):
        return _quat_to_matrix(r[None])[0]
    if r.shape != (3,):
        raise ValueError(f"rotation must have shape (3,), (3, 3) or (4,), got {r.shape}")
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    x, y, z = r / theta
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of (K, 4) unit quaternions, shortest arc, a in [0, 1]."""
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    s = np.sin(theta)
    s = np.where(small, 1.0, s)
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / s)
    w1 = np.where(small, a, np.sin(a * theta) / s)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _euler_xyz(ax: float, ay: float, az: float) -> np.ndarray:
    """R = Rz Ry Rx (radians): about local X first, then Y, then Z."""
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


# ----------------------------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------------------------
def random_pose(template: HumanTemplate, seed=None, *, scale: float = 1.0) -> dict[str, np.ndarray]:
    r"""A random plausible pose: small local rotations of the major joints.

    Every joint of the spine (4 bones, up to :math:`\pm 7.5^\circ` each about each axis), neck and
    head (:math:`\pm 15^\circ` flexion, :math:`\pm 20^\circ` twist, :math:`\pm 10^\circ` side bend),
    shoulders (:math:`\pm 30^\circ` flexion, :math:`-20..30^\circ` abduction, :math:`\pm 20^\circ`
    twist), elbows and knees (flexion :math:`0..30^\circ`), wrists, hips (flexion
    :math:`-15..30^\circ`, abduction :math:`-3..10^\circ`, twist :math:`\pm 10^\circ`) and ankles
    gets Euler angles drawn uniformly in its range, composed as :math:`R = R_Z R_Y R_X`
    (flexion about the bone's X, twist about its Y, abduction about its Z).

    Parameters
    ----------
    template : HumanTemplate
    seed : int, numpy.random.Generator or None
        Source of randomness; the same int gives the same pose.
    scale : float, default 1.0
        Multiplies every range (0 gives the rest pose, 0.5 gentler poses).

    Returns
    -------
    pose : dict str -> ndarray, shape (3, 3)
        Local rotation matrix per bone name, usable as ``pose_template(template, pose)``.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    out = {}
    for name, ranges in _RANDOM_JOINTS.items():
        if name not in template._signs:
            continue
        flex_sign, abd_sign = template._signs[name]
        lo = np.radians([r[0] for r in ranges]) * scale
        hi = np.radians([r[1] for r in ranges]) * scale
        ax, ay, az = rng.uniform(lo, hi)
        out[name] = _euler_xyz(flex_sign * ax, ay, abd_sign * az)
    return out


def walk_cycle_pose(template: HumanTemplate, frame: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    r"""Local rotations and root translation of the walk cycle at a (fractional) frame.

    Frames are periodic with period :math:`T` = ``template.n_walk_frames`` (one cycle = two steps):
    frame :math:`f = cT + k + a` (:math:`c` completed cycles, :math:`0 \le k < T`, :math:`0 \le a < 1`)
    interpolates frames :math:`k` and :math:`k+1` by quaternion slerp and linear interpolation of
    the root translation, which also advances by ``walk_cycle_offset`` per cycle:

    .. math::
        \tau(f) = (1-a)\,\tau_k + a\,\tau_{k+1} + c\,\Delta, \qquad
        \tau_T := \tau_0 + \Delta .

    Parameters
    ----------
    template : HumanTemplate
    frame : float
        Frame index (``template.walk_fps`` frames per second); any real number.

    Returns
    -------
    rotations : dict str -> ndarray, shape (3, 3)
        Local rotations of the animated bones.
    translation : ndarray, shape (3,)
        Root translation, metres.
    """
    f = float(frame)
    if not math.isfinite(f):
        raise ValueError("frame must be finite")
    t = template.n_walk_frames
    k = math.floor(f)
    a = f - k
    c0, i0 = divmod(k, t)
    c1, i1 = divmod(k + 1, t)
    q = _slerp(template.walk_rotations[i0], template.walk_rotations[i1], a)
    tau0 = template.walk_root_translation[i0] + c0 * template.walk_cycle_offset
    tau1 = template.walk_root_translation[i1] + c1 * template.walk_cycle_offset
    rots = _quat_to_matrix(q)
    names = [template.bone_names[b] for b in template.walk_bones]
    return dict(zip(names, rots)), (1.0 - a) * tau0 + a * tau1


def forward_kinematics(template: HumanTemplate, rotations: Mapping[str, object] | None = None,
                       translation=None) -> np.ndarray:
    r"""Posed bone matrices :math:`G_b` (forward kinematics, see the module docstring).

    Parameters
    ----------
    template : HumanTemplate
    rotations : mapping str -> array_like, optional
        Local rotation per bone name (rotation vector (3,) in radians, matrix (3, 3) or quaternion
        (4,)), about the bone's head in its rest frame; bones not listed keep the rest orientation.
    translation : array_like, shape (3,), optional
        Root translation :math:`\tau`, metres.

    Returns
    -------
    G : ndarray, shape (B, 4, 4)
        Posed bone-to-template matrices; ``G[:, :3, 3]`` are the posed joint positions.
    """
    nb = template.n_bones
    q = np.tile(np.eye(4), (nb, 1, 1))
    for name, rot in (rotations or {}).items():
        q[template.bone_index(name), :3, :3] = rotation_matrix(rot)
    rel = template._rest_rel
    g = np.empty((nb, 4, 4))
    for b, p in enumerate(template.bone_parents):
        g[b] = rel[b] @ q[b] if p < 0 else g[p] @ rel[b] @ q[b]
    if translation is not None:
        tau = np.asarray(translation, dtype=np.float64).reshape(3)
        g[:, :3, 3] += tau  # the root's translation carries every bone
    return g


def linear_blend_skinning(vertices: np.ndarray, skin_indices: np.ndarray, skin_weights: np.ndarray,
                          transforms: np.ndarray) -> np.ndarray:
    r"""Linear blend skinning :math:`x_i' = \sum_k w_{ik} M_{j_{ik}} \tilde x_i`.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Rest positions.
    skin_indices : ndarray, shape (n, k), int
        Bone index of each influence.
    skin_weights : ndarray, shape (n, k)
        Influence weights (rows summing to one for an affine-invariant blend).
    transforms : ndarray, shape (B, 4, 4)
        Skinning matrices :math:`M_b = G_b R_b^{-1}` (rest-to-posed).

    Returns
    -------
    posed : ndarray, shape (n, 3), float64
    """
    m = np.einsum("nk,nkij->nij", skin_weights, transforms[skin_indices][:, :, :3, :])
    return np.einsum("nij,nj->ni", m[:, :, :3], vertices) + m[:, :, 3]


def pose_template(template: HumanTemplate, pose: Mapping[str, object] | None = None, *,
                  frame: float | None = None, seed=None, translation=None) -> np.ndarray:
    r"""Pose the template by linear blend skinning; vertex i stays vertex i (exact correspondence).

    Give at most one of ``pose``, ``frame`` and ``seed``; none gives the rest pose.

    Parameters
    ----------
    template : HumanTemplate
        From :func:`load_human_template`.
    pose : mapping str -> array_like, optional
        Local rotation per bone name, about the bone's head in its rest frame: a rotation vector
        (3,) in radians, a rotation matrix (3, 3) or a quaternion (w, x, y, z). Unlisted bones keep
        their rest orientation. Bone names: ``template.bone_names`` (e.g. ``"upperleg01.L"``,
        ``"lowerleg01.R"``, ``"spine01"``, ``"head"``).
    frame : float, optional
        Walk-cycle frame (fractional frames interpolate; periodic, advancing one stride per cycle),
        see :func:`walk_cycle_pose`.
    seed : int or numpy.random.Generator, optional
        Random plausible pose from :func:`random_pose` (deterministic for an int).
    translation : array_like, shape (3,), optional
        Extra root translation, metres (added to the walk cycle's).

    Returns
    -------
    vertices : ndarray, shape (n, 3), float64
        Posed vertex positions, metres; faces are ``template.faces``.
    """
    given = [name for name, v in (("pose", pose), ("frame", frame), ("seed", seed)) if v is not None]
    if len(given) > 1:
        raise ValueError(f"give at most one of pose, frame, seed (got {', '.join(given)})")
    tau = np.zeros(3)
    rotations: Mapping[str, object] = {}
    if pose is not None:
        rotations = pose
    elif frame is not None:
        rotations, tau = walk_cycle_pose(template, frame)
    elif seed is not None:
        rotations = random_pose(template, seed)
    if translation is not None:
        tau = tau + np.asarray(translation, dtype=np.float64).reshape(3)
    g = forward_kinematics(template, rotations, tau)
    skin = g @ template._rest_inv
    out = linear_blend_skinning(template.vertices, template.skin_indices, template.skin_weights, skin)
    if not np.all(np.isfinite(out)):
        raise FloatingPointError("posing produced non-finite vertices")
    return out
