r"""Generated recordings: a CC0 human moving, captured frame by frame by virtual depth cameras.

* :func:`walk_sequence` poses the shipped template on its walk cycle (linear blend skinning, so
  template vertex ``i`` is known to be at ``truth[i]`` in every frame), captures it with
  :func:`~ds_registration.evaluation.scan_simulation.simulate_scan` (noise, outliers, self-occlusion)
  from a rig that follows the subject, and keeps the ground truth.
* :func:`hard_sequence` is the harder test: the subject is *another body* than the template
  (:func:`subject_template`: heavier, taller, a belly), moves fast (several walk-cycle frames per
  capture, a turn about the vertical axis, arms, spine and head driven through random poses) and is
  seen by 1 or 4 cameras. Vertex ``i`` of the subject is still body point ``i`` of the template, so
  ``truth`` is the exact position of every template vertex on the subject.

Body shape of the subject. With :math:`b` a bone (head :math:`h_b`, tail :math:`t_b`) and
:math:`p_b(x)` the closest point of the segment :math:`[h_b, t_b]` to a rest vertex :math:`x`, the
girth change blends per-bone radial scalings with the skinning weights :math:`w_{ik}`

.. math::
    x_i' = \sum_k w_{ik}\,\bigl(p_{j_{ik}}(x_i) + s_{j_{ik}}\,(x_i - p_{j_{ik}}(x_i))\bigr)
           + \beta\, w^{belly}_i\, \max(0, \hat z_i)^2\, e_z ,

then a global scaling :math:`\mathrm{diag}(g, \eta, g)` about the soles (height factor
:math:`\eta`, width factor :math:`g`) moves vertices and joints alike, so the skeleton stays inside
the body. Everything is deterministic given ``seed``. Writing a recording as files or a ROS bag is
:mod:`ros_free_nodes.recording`'s job.
"""

from __future__ import annotations

import dataclasses
from typing import Iterator

import numpy as np

from ds_registration.display import CompactRepr

__all__ = ["RecordedFrame", "walk_sequence", "subject_template", "hard_sequence", "surface_error"]


@dataclasses.dataclass(frozen=True, repr=False)
class RecordedFrame(CompactRepr):
    """``points``/``normals`` as a scanner reports them; ``truth`` (n_template, 3): where each template
    vertex really is; ``stamp_ns``: capture time."""

    index: int
    stamp_ns: int
    points: np.ndarray
    normals: np.ndarray
    truth: np.ndarray
    camera_locations: np.ndarray


def walk_sequence(n_frames: int = 30, *, seed: int = 0, target_points: int = 40_000, n_cameras: int = 4,
                  cycles: float = 1.0, heading_deg: float = 30.0) -> Iterator[RecordedFrame]:
    """Yield ``n_frames`` frames spanning ``cycles`` walk cycles of the embedded template.

    The subject walks along a heading of ``heading_deg`` about the vertical axis (so nothing is
    axis-aligned); the capture rate follows from the template's walk-cycle frame rate.
    """
    from ds_registration.evaluation.scan_simulation import simulate_scan
    from ds_registration.assets.template import load_human_template, pose_template

    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    template = load_human_template()
    faces = np.asarray(template.faces, dtype=np.int64)
    step = cycles * template.n_walk_frames / n_frames
    a = np.deg2rad(heading_deg)
    rotation = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    for i in range(n_frames):
        posed = pose_template(template, frame=i * step) @ rotation.T
        scan = simulate_scan(posed, faces, n_cameras=n_cameras, target_points=target_points, seed=seed * 100_003 + i)
        stamp = int(round(i * step / template.walk_fps * 1e9))
        yield RecordedFrame(i, stamp, scan.points, scan.normals, posed, scan.camera_locations)


#: Radial (girth) scale per bone-name prefix for :func:`subject_template` ("heavy" body); unlisted bones: 1.
_GIRTH = {"spine": 1.20, "pelvis": 1.18, "root": 1.18, "upperleg": 1.16, "lowerleg": 1.07, "upperarm": 1.16,
          "lowerarm": 1.08, "neck": 1.10, "clavicle": 1.05, "shoulder": 1.10}


def subject_template(template=None, *, girth: float = 1.0, height: float = 1.05, width: float = 1.03,
                     belly: float = 0.06):
    """A rigged body of another shape than ``template`` (default: the shipped one), same vertex order.

    ``girth`` multiplies the excess of every per-bone radial factor (``_GIRTH``; 0 keeps the limbs'
    thickness), ``belly`` is the forward bulge in metres at the front of the lower spine, ``height``
    and ``width`` the global scalings about the soles (see the module docstring for the maths).
    Returns a :class:`~ds_registration.assets.template.HumanTemplate` that poses like the original.
    """
    from ds_registration.assets.template import load_human_template

    t = load_human_template() if template is None else template
    v = np.asarray(t.vertices, dtype=np.float64)
    heads, tails = np.asarray(t.bone_heads), np.asarray(t.bone_tails)
    scale = np.ones(t.n_bones)
    for b, name in enumerate(t.bone_names):
        for prefix, s in _GIRTH.items():
            if name.startswith(prefix):
                scale[b] = 1.0 + girth * (s - 1.0)
    out = np.zeros_like(v)
    for k in range(t.skin_indices.shape[1]):
        j, w = t.skin_indices[:, k], t.skin_weights[:, k]
        h, axis = heads[j], tails[j] - heads[j]
        u = np.clip(np.einsum("ij,ij->i", v - h, axis) / np.maximum(np.einsum("ij,ij->i", axis, axis), 1e-12), 0.0, 1.0)
        p = h + u[:, None] * axis
        out += w[:, None] * (p + scale[j][:, None] * (v - p))
    lower_spine = np.isin(t.skin_indices, [t.bone_index(n) for n in ("spine01", "spine02", "spine03")])
    w_belly = (t.skin_weights * lower_spine).sum(axis=1)
    front = out[:, 2] - np.median(out[w_belly > 0.5, 2]) if np.any(w_belly > 0.5) else out[:, 2]
    zhat = np.clip(front / max(np.percentile(front[w_belly > 0.5], 99), 1e-6) if np.any(w_belly > 0.5) else 0.0, 0.0, 1.0)
    out[:, 2] += belly * w_belly * zhat**2
    sole = v[:, 1].min()
    g = np.array([width, height, width])

    def scaled(x):
        x = np.array(x, dtype=np.float64)
        x[..., 1] -= sole
        x = x * g
        x[..., 1] += sole
        return x

    rest = np.array(t.bone_rest, dtype=np.float64)
    rest[:, :3, 3] = scaled(rest[:, :3, 3])
    return dataclasses.replace(
        t, vertices=scaled(out), bone_heads=scaled(heads), bone_tails=scaled(tails), bone_rest=rest,
        walk_root_translation=np.asarray(t.walk_root_translation) * g, walk_cycle_offset=np.asarray(t.walk_cycle_offset) * g,
    )


def _blend_poses(a: dict, b: dict, s: float) -> dict:
    """Per bone, the rotation a fraction ``s`` of the way from ``a[bone]`` to ``b[bone]`` (geodesic)."""
    from scipy.spatial.transform import Rotation

    out = {}
    for name in a:
        ra, rb = Rotation.from_matrix(a[name]), Rotation.from_matrix(b[name])
        out[name] = (ra * Rotation.from_rotvec(s * (ra.inv() * rb).as_rotvec())).as_matrix()
    return out


def hard_sequence(n_frames: int = 25, *, seed: int = 0, target_points: int = 40_000, n_cameras: int = 4,
                  speed: float = 4.0, turn_deg_per_frame: float = 6.0, pose_every: int = 6, pose_scale: float = 1.0,
                  subject=None, noise_std: float = 0.001, outlier_fraction: float = 0.01,
                  floor: float = 0.0) -> Iterator[RecordedFrame]:
    """Yield ``n_frames`` frames of a fast-moving subject of another body shape than the template.

    Per frame ``i``: the walk cycle advances ``speed`` template frames (the walk recording advances
    1.33), the body turns by ``turn_deg_per_frame`` about the vertical axis, and a random pose
    (:func:`~ds_registration.assets.template.random_pose`, ``pose_scale``) of spine, neck, head, arms
    and legs, re-drawn every ``pose_every`` frames and interpolated between, is composed on top of the
    walk. ``subject`` is a rigged body (default :func:`subject_template`); ``truth`` is where each
    template vertex is on it. Cameras stand at fixed azimuths around the subject (1 camera: one side
    only; what faces away is unseen). ``floor`` > 0: the subject walks on a floor the cameras see
    (:func:`~ds_registration.evaluation.scan_simulation.simulate_scan`'s ``floor``).
    """
    from ds_registration.evaluation.scan_simulation import simulate_scan
    from ds_registration.assets.template import pose_template, random_pose, walk_cycle_pose

    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    body = subject_template() if subject is None else subject
    faces = np.asarray(body.faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    keys = [random_pose(body, rng, scale=pose_scale) for _ in range(n_frames // max(pose_every, 1) + 2)]
    heading0 = rng.uniform(0.0, 360.0)
    for i in range(n_frames):
        walk, tau = walk_cycle_pose(body, i * speed)
        q, s = divmod(i, max(pose_every, 1))
        extra = _blend_poses(keys[q], keys[q + 1], s / max(pose_every, 1))
        pose = dict(extra)
        for name, rot in walk.items():
            pose[name] = rot @ extra[name] if name in extra else rot
        a = np.deg2rad(heading0 + i * turn_deg_per_frame)
        rotation = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        posed = pose_template(body, pose, translation=tau) @ rotation.T
        scan = simulate_scan(posed, faces, n_cameras=n_cameras, target_points=target_points, seed=seed * 100_003 + i,
                             noise_std=noise_std, outlier_fraction=outlier_fraction, floor=floor)
        stamp = int(round(i * speed / body.walk_fps * 1e9))
        yield RecordedFrame(i, stamp, scan.points, scan.normals, posed, scan.camera_locations)


def surface_error(deformed: np.ndarray, truth: np.ndarray, faces: np.ndarray) -> float:
    """Mean distance between each deformed template vertex and its true position, over the square root
    of the true surface's area, ×100 (the tracking error figure: :math:`\\tfrac{100}{n\\sqrt{A}}\\sum_i
    \\lVert \\hat x_i - x_i \\rVert`)."""
    from ds_registration.geometry.shape import Shape

    d = np.linalg.norm(np.asarray(deformed, dtype=np.float64) - truth, axis=1)
    return float(100.0 * d.mean() / np.sqrt(Shape(np.asarray(truth, dtype=np.float64), np.asarray(faces)).area))
