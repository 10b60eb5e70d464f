r"""An articulated fit: the template's limbs turned about their joints onto a partial scan.

The partial path's spectral fit (:mod:`ds_registration.scan.partial`) pulls the template onto the scan by nearest
points, and a smooth deformation cannot carry an arm from the template's side to where the subject raised it: the
nearest points of the scan's arm lie on the template's head or chest. Measured on the one-camera benchmark
(``tools/partial_bench.py``), the four flagged scans are of that kind (arms crossed, raised, a knee lifted); no rigid
start reaches them. A body moves by turning its parts about joints, so before the spectral fit the template is posed
by a coarse skeleton.

**The rig** (:class:`BodyRig`): eleven parts — pelvis (the root), chest, head, upper and lower arms, upper and lower
legs — each a rigid transform :math:`T_g`, blended per vertex by weights :math:`W_{ig}` (rows sum to one: linear blend
skinning, :math:`x_i = \sum_g W_{ig} T_g v_i`). :func:`human_rig` sums the shipped CC0 body's 163-bone skinning weights
into the parts; :func:`transfer_rig` carries them to any human template through a correspondence (the complete path's
map template → CC0 body), smooths them over the template's edges, and places each joint at the centroid of the
template vertices on the seam between a part and its parent (subtree weight :math:`S_{ig} \in [0.35, 0.65]`): the ring
round an elbow, a knee, the neck. :func:`template_rig` does it for a prepared template (the map by
:func:`~ds_registration.matching.registration.registration_deep_shells`, human weights) and keeps the rig per process
and in the preprocessing cache.

**The fit** (:func:`articulated_fit`) minimises over the parts' rotations about their joints and the root's translation

.. math::
    E = \sum_{p} \rho\bigl(n_p^\top (x_{i(p)} - p)\bigr) + \beta \lVert x_{i(p)} - p\rVert^2

with :math:`i(p)` the posed template vertex nearest to scan point :math:`p` whose normal agrees (scan → template: the
scan is the incomplete side), by Gauss–Newton. A small turn :math:`\omega_g` of part :math:`g`'s subtree about its
posed joint :math:`c'_g` moves vertex :math:`i` by :math:`\omega_g \times (y_{ig} - S_{ig} c'_g)` with
:math:`y_{ig} = \sum_{h \in \mathrm{sub}(g)} W_{ih} T_h v_i`, so every iteration is one small linear least-squares
problem (3 unknowns a part, 3 more for the translation), damped (Levenberg). Turns are applied children first, each
about its joint as the linearisation saw it.

**Capture.** Nearest points do not carry a limb across the body either, so each limb (upper arm or leg with what hangs
from it) is searched first, the rest of the body fixed: the limb is *aimed* about its joint along each of
:data:`AIMS` directions spread over the sphere (the least rotation taking the upper part's axis, joint to elbow or knee,
onto the direction; its twist is left to the refinement), and for the :data:`UPPER_KEPT` best aims the lower part is
aimed again about the elbow or knee — a forearm folded against its upper arm, a shin folded under a lifted knee are
otherwise out of reach (the elbow's bend is not the rest pose's). Every aim is scored by the truncated distance of
:data:`SEARCH_POINTS` scan points to the posed template; the limb as it is and the ``refined`` best aims are refined by
the fit of that limb alone, and an aim replaces the limb as it is only when it lowers the cost by :data:`TURN_MARGIN`
(a freer fit also explains a view with wrong parts). The two arms, then the two legs, are searched in turn; where
both limbs of a pair moved, the pair is searched again in the other order and the cheaper pose kept — the first limb
searched can take its twin's points (arms crossed in front of the chest: the left arm on the right forearm). Then the
whole body is refined together.

**The torso.** Where the scan's limbs are held otherwise than the template's, the rigid start can leave the torso slid
along the body (arms raised above the head taken by the template's head and hands), and no limb search repairs a
torso. The pose is therefore also searched — quickly, with :data:`QUICK_AIMS` aims and one refined — from the root
shifted by each of :data:`ROOT_SHIFTS` along the template's long axis; the best shift, if clearly cheaper
(:data:`TURN_MARGIN`), is searched fully and kept when its cost is lower. :attr:`ArticulatedFit.figures` holds the
shift kept (``root_shift``) and the posed template's scan fitness (the fraction of
the scan points within :data:`FITNESS_DISTANCE` of it).

References
----------
J. P. Lewis, M. Cordner, N. Fong, "Pose space deformation", SIGGRAPH 2000 (linear blend skinning).
S. Pellegrini, K. Schindler, D. Nardi, "A generalisation of the ICP algorithm for articulated bodies", BMVC 2008.
Y. Chen, G. Medioni, "Object modelling by registration of multiple range images", IVC 10(3), 1992.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging

import numpy as np
import scipy.sparse
import scipy.spatial
from scipy.spatial.transform import Rotation

from ds_registration.config import Config
from ds_registration.display import CompactRepr
from ds_registration.geometry.preprocess import PreparedShape, read_cache_entry, resolve_cache, write_cache_entry
from ds_registration.geometry.shape import vertex_normals
from ds_registration.matching.inputs import prepared_input
from ds_registration.matching.quality import mesh_edges, stretched_edges
from ds_registration.matching.registration import registration_deep_shells

logger = logging.getLogger(__name__)

__all__ = ["BodyRig", "human_rig", "transfer_rig", "template_rig", "rig_arrays", "rig_from_arrays", "pose_vertices", "articulated_fit", "ArticulatedFit",
           "part_stretch"]

# The parts: name -> the CC0 body's bone that starts it (with its subtree, until another part starts).
PARTS = (("pelvis", "root"), ("chest", "spine03"), ("head", "neck01"),
         ("upperarm.L", "upperarm01.L"), ("lowerarm.L", "lowerarm01.L"),
         ("upperarm.R", "upperarm01.R"), ("lowerarm.R", "lowerarm01.R"),
         ("upperleg.L", "upperleg01.L"), ("lowerleg.L", "lowerleg01.L"),
         ("upperleg.R", "upperleg01.R"), ("lowerleg.R", "lowerleg01.R"))

#: The limbs searched, in pairs, each with what hangs from it (its lower part aimed within the same search: searched on
#: their own after the upper parts, as eight limbs, the lower parts were worse on the one-camera benchmark, mean 5.70 ->
#: 7.04; docs/partial.md, session 24).
LIMB_PAIRS = (("upperarm.L", "upperarm.R"), ("upperleg.L", "upperleg.R"))
LIMBS = tuple(limb for pair in LIMB_PAIRS for limb in pair)

# The refinement of a searched limb: one Gauss-Newton step at each correspondence distance (x sqrt(area)).
LIMB_SCHEDULE = (0.06, 0.06, 0.04, 0.04, 0.03, 0.03)

#: A limb is turned only when that lowers the pose's cost by this fraction (of its cost not turned, after both are
#: refined): where the template's limb already lies near its place, a turn that explains a few more points puts it on
#: another part as often as on its own (the CC0 body's two-camera view: 3.5 -> 8.6 with every gain taken).
TURN_MARGIN = 0.1

# The template vertices the scan points are paired with (a random subset of the template's): the residuals are
# point-to-plane on the scan's normals, so a sparser template loses little and halves the k-d trees.
MATCH_VERTICES = 2500

#: Directions each limb is aimed along (a Fibonacci lattice on the sphere: about 36° apart).
AIMS = 32

#: The best aims of an upper part whose lower part is aimed as well (4 x 32 more scores a limb).
UPPER_KEPT = 4

#: Scan points the aims are scored on (a fixed random subset of the fit's; the refinement uses them all).
SEARCH_POINTS = 800

#: Shifts of the root along the body's long axis (x sqrt(area)) from which the pose is also searched, quickly (with
#: :data:`QUICK_AIMS` aims, one refined), and then fully where clearly cheaper than from the rigid start.
ROOT_SHIFTS = (-0.2, 0.2)
QUICK_AIMS = 16

# A scan point within this distance (x sqrt(area)) of the posed template counts towards its fitness.
FITNESS_DISTANCE = 0.03

# Subtree weights in this band mark the seam between a part and its parent, where its joint is.
SEAM_BAND = (0.35, 0.65)


@dataclasses.dataclass(frozen=True, repr=False)
class BodyRig(CompactRepr):
    """Parts of a body: ``names`` (G,), ``parents`` (G,) (−1 for the root, parents before children), ``weights``
    (n, G) per-vertex blend weights (rows sum to one), ``joints`` (G, 3) rest joint centres (the root's: the body's
    centroid)."""

    names: tuple
    parents: np.ndarray
    weights: np.ndarray
    joints: np.ndarray

    def subtree(self) -> np.ndarray:
        """(G, G) bool: ``[g, h]`` when part ``h`` is ``g`` or hangs from it."""
        g = len(self.names)
        below = np.eye(g, dtype=bool)
        for h in range(g):
            p = self.parents[h]
            while p >= 0:
                below[p, h] = True
                p = self.parents[p]
        return below

    def part(self, name: str) -> int:
        return self.names.index(name)

    def forward(self) -> np.ndarray:
        """(3,) the body's front at rest (not normalised): across the hips (left minus right) × up the spine (root to
        head)."""
        hips = self.joints[self.part("upperleg.L")] - self.joints[self.part("upperleg.R")]
        return np.cross(hips, self.joints[self.part("head")] - self.joints[0])


def rig_arrays(rig: BodyRig) -> dict[str, np.ndarray]:
    """The rig as plain arrays (to store: :func:`rig_from_arrays` reads them back)."""
    return {"names": np.array(rig.names), "parents": rig.parents, "weights": rig.weights, "joints": rig.joints}


def rig_from_arrays(arrays: dict) -> BodyRig | None:
    """The rig :func:`rig_arrays` stored; None when the arrays are not one (missing or inconsistent)."""
    try:
        names = tuple(str(n) for n in arrays["names"])
        rig = BodyRig(names, np.asarray(arrays["parents"], dtype=np.int64), np.asarray(arrays["weights"], dtype=np.float64),
                      np.asarray(arrays["joints"], dtype=np.float64))
    except KeyError:
        return None
    g = len(names)
    if rig.parents.shape != (g,) or rig.joints.shape != (g, 3) or rig.weights.ndim != 2 or rig.weights.shape[1] != g:
        return None
    return rig


def human_rig() -> BodyRig:
    """The eleven-part rig of the shipped CC0 body (:func:`ds_registration.assets.template.load_human_template`)."""
    from ds_registration.assets.template import load_human_template

    body = load_human_template()
    starts = {body.bone_index(bone): g for g, (_, bone) in enumerate(PARTS)}
    part_of_bone = np.empty(body.n_bones, dtype=np.int64)
    for b in range(body.n_bones):  # parents are listed before children
        part_of_bone[b] = starts[b] if b in starts else part_of_bone[body.bone_parents[b]]
    parents = np.array([-1 if b == 0 else part_of_bone[body.bone_parents[b]] for b in starts], dtype=np.int64)
    weights = np.zeros((body.n_vertices, len(PARTS)))
    for k in range(body.skin_indices.shape[1]):
        np.add.at(weights, (np.arange(body.n_vertices), part_of_bone[body.skin_indices[:, k]]), body.skin_weights[:, k])
    joints = np.array([body.vertices.mean(axis=0) if b == 0 else body.bone_heads[b] for b in starts])
    return BodyRig(tuple(name for name, _ in PARTS), parents, weights / weights.sum(axis=1, keepdims=True), joints)


def transfer_rig(rig: BodyRig, correspondence: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                 smoothing: int = 10) -> BodyRig:
    """``rig`` carried onto another body: ``correspondence`` (n,) gives each of its ``vertices`` a vertex of the rig's
    body. The weights are averaged over each vertex's edge neighbours ``smoothing`` times (a map's stray vertices would
    otherwise carry a hand's weight onto the hip); each joint is the centroid of the vertices on the seam between its
    part and the parent (see the module docstring), the root's the body's centroid."""
    v = np.asarray(vertices, dtype=np.float64)
    w = rig.weights[np.asarray(correspondence, dtype=np.int64)]
    edges = mesh_edges(np.asarray(faces, dtype=np.int64))
    adjacency = scipy.sparse.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                                        shape=(len(v), len(v))).tocsr() + scipy.sparse.identity(len(v), format="csr")
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    for _ in range(int(smoothing)):
        w = (adjacency @ w) / degree[:, None]
    w /= w.sum(axis=1, keepdims=True)
    below = rig.subtree()
    joints = np.empty_like(rig.joints)
    joints[0] = v.mean(axis=0)
    for g in range(1, len(rig.names)):
        s = w[:, below[g]].sum(axis=1)
        seam = (s >= SEAM_BAND[0]) & (s <= SEAM_BAND[1])
        if seam.sum() < 3:  # a part the map did not reach: at its heaviest vertices
            seam = s >= 0.5 * s.max()
        joints[g] = v[seam].mean(axis=0)
    return BodyRig(rig.names, rig.parents, w, joints)


def _turn_about(rotation: np.ndarray, centre: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = centre - rotation @ centre
    return t


def _per_part(vertices: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(n, G, 3): every vertex moved by every part's transform (one product)."""
    g = transforms.shape[0]
    stacked = transforms[:, :3, :].transpose(2, 0, 1).reshape(4, 3 * g)  # [R_g | t_g]^T side by side
    return (vertices @ stacked[:3] + stacked[3]).reshape(len(vertices), g, 3)


def pose_vertices(rig: BodyRig, vertices: np.ndarray, transforms: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Linear blend skinning :math:`x_i = \\sum_g W_{ig} T_g v_i`; ``transforms`` (G, 4, 4); ``rows`` only those vertices."""
    w = rig.weights if rows is None else rig.weights[rows]
    v = vertices if rows is None else vertices[rows]
    return np.einsum("ng,ngc->nc", w, _per_part(v, transforms), optimize=False)


@dataclasses.dataclass(repr=False)
class ArticulatedFit(CompactRepr):
    """``vertices`` (n, 3) the posed template; ``transforms`` (G, 4, 4) its parts' transforms; ``cost`` the truncated
    distance of the scan points to it (mean, over the truncation); ``figures``."""

    vertices: np.ndarray
    transforms: np.ndarray
    cost: float
    figures: dict


class _Problem:
    """The scan and the rig, with what every evaluation needs."""

    def __init__(self, rig: BodyRig, vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                 sqrt_area: float):
        self.rig, self.rest, self.faces = rig, np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
        self.points, self.normals = np.asarray(points, dtype=np.float64), np.asarray(normals, dtype=np.float64)
        self.sqrt_area = float(sqrt_area)
        self.below = rig.subtree()
        rng = np.random.default_rng(0)
        n = len(self.rest)
        self.rows = np.arange(n) if n <= MATCH_VERTICES else np.sort(rng.choice(n, size=MATCH_VERTICES, replace=False))
        self.rest_normals = vertex_normals(self.rest, self.faces)[self.rows]
        m = len(self.points)
        self.search_points = np.arange(m) if m <= SEARCH_POINTS else np.sort(rng.choice(m, size=SEARCH_POINTS, replace=False))

    def joints(self, transforms: np.ndarray) -> np.ndarray:
        """Posed joint centres: each joint moves with its parent part (the root's with the root)."""
        j = self.rig.joints
        owner = np.where(self.rig.parents < 0, 0, self.rig.parents)
        return np.einsum("gab,gb->ga", transforms[owner, :3, :3], j) + transforms[owner, :3, 3]

    def cost(self, posed: np.ndarray, truncation: float) -> float:
        """The scan points' truncated squared distance to the posed template, over the truncation's square (mean)."""
        d, _ = scipy.spatial.cKDTree(posed).query(self.points, distance_upper_bound=truncation)
        return float(np.mean(np.minimum(d, truncation) ** 2) / truncation ** 2)

    def fitness(self, posed: np.ndarray) -> float:
        """The fraction of the scan points within :data:`FITNESS_DISTANCE` of the posed template (the rigid starts'
        scan fitness, :func:`ds_registration.scan.partial.partial_starts`, for this pose)."""
        d, _ = scipy.spatial.cKDTree(posed).query(self.points, distance_upper_bound=FITNESS_DISTANCE * self.sqrt_area)
        return float(np.mean(np.isfinite(d)))

    def pairs(self, transforms: np.ndarray, distance: float):
        """Scan points paired with their nearest posed vertex (of ``rows``) if its normal agrees (cosine > 0.3), within
        ``distance``: (scan point ids, vertex ids). The posed normals are the rest normals turned by the blend of the
        parts' rotations (no mesh needed)."""
        posed = pose_vertices(self.rig, self.rest, transforms, rows=self.rows)
        turns = transforms.copy()
        turns[:, :3, 3] = 0.0
        normals = np.einsum("ng,ngc->nc", self.rig.weights[self.rows], _per_part(self.rest_normals, turns))
        d, i = scipy.spatial.cKDTree(posed).query(self.points, distance_upper_bound=distance)
        rows = np.flatnonzero(np.isfinite(d))
        rows = rows[np.einsum("ij,ij->i", normals[i[rows]], self.normals[rows]) > 0.3]
        return rows, self.rows[i[rows]]

    def step(self, transforms: np.ndarray, distance: float, parts: np.ndarray, damping: float,
             point_weight: float = 0.1) -> np.ndarray:
        """One Gauss–Newton step over ``parts`` (bool, G; the root's translation moves with the root part)."""
        rig = self.rig
        rows, vid = self.pairs(transforms, distance)
        if len(rows) < 20:
            return transforms
        w = rig.weights[vid]
        weighted = w[:, :, None] * _per_part(self.rest[vid], transforms)  # (pairs, G, 3)
        p, n, x = self.points[rows], self.normals[rows], weighted.sum(axis=1)
        joints = self.joints(transforms)
        active = np.flatnonzero(parts)
        below = self.below[active].astype(np.float64)
        y = np.matmul(below, weighted)  # (pairs, active, 3): the part of x carried by each active subtree
        s = w @ below.T  # (pairs, active): its weight
        blocks = [y[:, c] - s[:, c, None] * joints[g] for c, g in enumerate(active)]  # d x / d omega_g = -[lever]_x
        # Unknowns: omega per active part (3 each), then the translation if the root is active.
        with_translation = bool(parts[0])
        m = 3 * len(active) + (3 if with_translation else 0)
        r_plane = np.einsum("ij,ij->i", n, x - p)
        # Rows: point-to-plane (1 per pair) and a weak point-to-point (3 per pair).
        a_plane = np.zeros((len(rows), m))
        a_point = np.zeros((len(rows), 3, m))
        for c, lever in enumerate(blocks):
            # omega x lever: d/d omega of n.(omega x lever) = lever x n
            a_plane[:, 3 * c:3 * c + 3] = np.cross(lever, n)
            a_point[:, :, 3 * c:3 * c + 3] = -_skew(lever)
        if with_translation:
            a_plane[:, -3:] = n
            a_point[:, :, -3:] = np.eye(3)
        # Tukey-like robust weights on the plane residual.
        scale = max(distance, 1e-12)
        robust = np.clip(1.0 - (r_plane / scale) ** 2, 0.0, None) ** 2
        sw = np.sqrt(robust)
        a = np.vstack([a_plane * sw[:, None], (np.sqrt(point_weight) * sw[:, None, None] * a_point).reshape(-1, m)])
        b = -np.concatenate([r_plane * sw, (np.sqrt(point_weight) * sw[:, None] * (x - p)).ravel()])
        ata = a.T @ a
        ata[np.diag_indices(m)] += damping * (np.trace(ata) / m + 1e-12)
        delta = np.linalg.solve(ata, a.T @ b)
        out = transforms.copy()
        # Children first, each about its joint as linearised (the parents' turns carry them afterwards).
        for c in range(len(active) - 1, -1, -1):
            g = active[c]
            turn = _turn_about(Rotation.from_rotvec(delta[3 * c:3 * c + 3]).as_matrix(), joints[g])
            out[self.below[g]] = turn @ out[self.below[g]]
        if with_translation:
            out[:, :3, 3] += delta[-3:]
        return out


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _sphere_directions(count: int) -> np.ndarray:
    """``count`` unit vectors spread evenly over the sphere (a Fibonacci lattice; deterministic)."""
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    phi = np.pi * (1.0 + 5 ** 0.5) * k
    r = np.sqrt(1.0 - z ** 2)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _aiming(current: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(m, 3, 3): the least rotations taking the direction ``current`` onto each of ``targets`` (unit)."""
    a = current / max(np.linalg.norm(current), 1e-12)
    axes = np.cross(a, targets)
    sin = np.linalg.norm(axes, axis=1)
    angle = np.arctan2(sin, targets @ a)
    fallback = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])  # a half turn about any axis across ``current``
    axes = np.where(sin[:, None] > 1e-9, axes / np.maximum(sin, 1e-12)[:, None], fallback / np.linalg.norm(fallback))
    return Rotation.from_rotvec(axes * angle[:, None]).as_matrix()


def _search_limb(problem, transforms, limb, directions, refined, upper_kept, truncation):
    """The limb ``limb`` (an upper arm or leg with what hangs from it) aimed along each of ``directions`` about its
    joint, and for the ``upper_kept`` best aims its lower part aimed along each again about its own joint; the unturned limb and the
    ``refined`` best-scoring aims refined, the best kept by :data:`TURN_MARGIN`. Returns the transforms and the
    search's figures: ``turn`` the kept pose's index among those scored (0: the limb as it was), its ``cost`` and the
    unturned limb's."""
    rig, rest = problem.rig, problem.rest
    root = rig.part(limb)
    child = int(np.flatnonzero(rig.parents == root)[0])
    parts, lower = problem.below[root], problem.below[child]
    posed = pose_vertices(rig, rest, transforms)
    others = rig.weights[:, parts].sum(axis=1) < 0.5
    limb_rows = np.flatnonzero(~others)
    lower_rows = np.flatnonzero(rig.weights[:, lower].sum(axis=1) >= 0.5)
    probe = problem.points[problem.search_points]
    d_rest, _ = scipy.spatial.cKDTree(posed[others]).query(probe, distance_upper_bound=truncation)
    d_rest = np.minimum(d_rest, truncation)

    def score(candidate):
        d, _ = scipy.spatial.cKDTree(pose_vertices(rig, rest, candidate, rows=limb_rows)).query(
            probe, distance_upper_bound=truncation)
        return float(np.mean(np.minimum(np.minimum(d, truncation), d_rest) ** 2))

    def aimed(candidate, part, turn):
        joints = problem.joints(candidate)
        out = candidate.copy()
        out[problem.below[part]] = _turn_about(turn, joints[part]) @ out[problem.below[part]]
        return out

    joints = problem.joints(transforms)
    upper_axis = joints[child] - joints[root]
    scored = [(score(transforms), transforms)]
    upper = [aimed(transforms, root, r) for r in _aiming(upper_axis, directions)]
    upper_scores = [score(c) for c in upper]
    scored += list(zip(upper_scores, upper))
    for c in np.argsort(upper_scores)[:upper_kept]:
        base = upper[c]
        j = problem.joints(base)
        lower_axis = pose_vertices(rig, rest, base, rows=lower_rows).mean(axis=0) - j[child]
        for r in _aiming(lower_axis, directions):
            candidate = aimed(base, child, r)
            scored.append((score(candidate), candidate))
    order = [0] + [i for i in np.argsort([s for s, _ in scored]) if i != 0][:refined]
    best = []
    for i in order:
        candidate = scored[i][1]
        for distance in LIMB_SCHEDULE:
            candidate = problem.step(candidate, distance * problem.sqrt_area, parts, damping=0.05)
        best.append((problem.cost(pose_vertices(rig, rest, candidate), truncation), int(i), candidate))
    kept = best[0]
    rival = min(best[1:], key=lambda b: b[0], default=kept)
    if rival[0] < (1.0 - TURN_MARGIN) * kept[0]:
        kept = rival
    return kept[2], {"turn": kept[1], "cost": kept[0], "unturned_cost": best[0][0]}


def articulated_fit(rig: BodyRig, vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                    rotation: np.ndarray, translation: np.ndarray, *, sqrt_area: float, aims: int = AIMS,
                    refined: int = 3, max_points: int = 2000, seed: int = 0) -> ArticulatedFit:
    """Pose the template (``vertices``, ``faces``, rigged by ``rig``) onto the scan's ``points`` (m, 3) with their
    ``normals``, from the rigid pose ``rotation``, ``translation`` (template → scan). See the module docstring.
    ``sqrt_area``: the template's; distances are fractions of it. At most ``max_points`` of the points are used (drawn
    with ``seed``)."""
    rng = np.random.default_rng(seed)
    use = np.sort(rng.choice(len(points), size=min(int(max_points), len(points)), replace=False))
    problem = _Problem(rig, vertices, faces, np.asarray(points)[use], np.asarray(normals)[use], sqrt_area)
    g = len(rig.names)
    start = np.tile(np.eye(4), (g, 1, 1))
    start[:, :3, :3], start[:, :3, 3] = rotation, translation
    truncation = 0.05 * sqrt_area
    transforms, cost, searched = _pose(problem, start, _sphere_directions(aims), refined, UPPER_KEPT, truncation)
    shift = 0.0
    if ROOT_SHIFTS:
        # The rigid start may have slid the torso along the body towards limbs held otherwise than the template's (arms
        # raised above the head explained by the template's head and hands): the pose from the root shifted along the
        # body's long axis, by a quicker search first, taken when clearly cheaper.
        rest = problem.rest - problem.rest.mean(axis=0)
        axis = rotation @ np.linalg.svd(rest, full_matrices=False)[2][0]
        quick = []
        for offset in ROOT_SHIFTS:
            shifted = start.copy()
            shifted[:, :3, 3] += offset * sqrt_area * axis
            quick.append((_pose(problem, shifted, _sphere_directions(QUICK_AIMS), 1, 1, truncation)[1], offset, shifted))
        quick_cost, offset, shifted = min(quick, key=lambda q: q[0])
        if quick_cost < (1.0 - TURN_MARGIN) * cost:
            moved, moved_cost, moved_searched = _pose(problem, shifted, _sphere_directions(aims), refined, UPPER_KEPT, truncation)
            if moved_cost < cost:
                transforms, cost, searched, shift = moved, moved_cost, moved_searched, offset
        logger.debug("articulated fit: root shifts %s, kept %.2f", [(q[1], round(q[0], 4)) for q in quick], shift)
    posed = pose_vertices(rig, problem.rest, transforms)
    return ArticulatedFit(posed, transforms, cost, {"articulated_cost": cost, "scan_fitness": problem.fitness(posed),
                                                    "root_shift": shift, "limb_search": searched})


def _pose(problem: _Problem, transforms: np.ndarray, directions: np.ndarray, refined: int, upper_kept: int,
          truncation: float):
    """From ``transforms``: the torso fitted first, the limbs searched in pairs, the whole body refined. Returns
    (transforms, cost, the limbs' search figures)."""
    rig, sqrt_area = problem.rig, problem.sqrt_area
    every = np.ones(len(rig.names), dtype=bool)
    for distance in (0.08, 0.05):  # the torso first, the limbs as they are
        for _ in range(3):
            transforms = problem.step(transforms, distance * sqrt_area, every, damping=0.05)
    searched = {}
    for pair in LIMB_PAIRS:
        tries = []
        for order in (pair, pair[::-1]):
            candidate, found = transforms, {}
            for limb in order:
                candidate, found[limb] = _search_limb(problem, candidate, limb, directions, refined, upper_kept, truncation)
            tries.append((problem.cost(pose_vertices(rig, problem.rest, candidate), truncation), candidate, found))
            if not all(f["turn"] for f in found.values()):
                break  # the order matters only when both limbs moved (one took the other's points)
        _, transforms, found = min(tries, key=lambda t: t[0])
        searched.update(found)
        logger.debug("articulated fit, %s: %s (costs in either order %s)", pair, found, [t[0] for t in tries])
    for distance in (0.04, 0.03, 0.02):
        for _ in range(3):
            transforms = problem.step(transforms, distance * sqrt_area, every, damping=0.02)
    return transforms, problem.cost(pose_vertices(rig, problem.rest, transforms), truncation), searched


def part_stretch(rig: BodyRig, rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(G,): each part's share of stretched edges (length changed more than 2x either way,
    :func:`ds_registration.matching.quality.stretched_edges`), the edges weighted by their first vertex's blend weights."""
    edges, bad = stretched_edges(rest, deformed, faces)
    w = rig.weights[edges[:, 0]]
    return (w * bad[:, None]).sum(axis=0) / np.maximum(w.sum(axis=0), 1e-12)


def template_rig(template: PreparedShape, cfg: Config) -> BodyRig | None:
    """The eleven-part rig of the shipped CC0 body carried onto a human ``template`` by the complete path's map template
    → CC0 body (human weights; :func:`ds_registration.scan.articulated.transfer_rig`); None, with a warning, when the
    verdict does not trust that map (the partial fit then starts from rigid poses alone). Rigging takes 3-4 s, so a rig
    is kept per process and in the preprocessing cache (``cache``), by the template's geometry and the seed."""
    key = hashlib.sha256(f"ds_registration-rig-v{RIG_FORMAT}-{template.key}-{cfg.seed}".encode()).hexdigest()
    if key in _RIGS:
        return _RIGS[key]
    cache_dir, limit = resolve_cache(True, cfg.cache)
    stored = read_cache_entry(cache_dir, key, RIG_FORMAT) if cache_dir is not None else None
    if stored is not None and "unrigged" in stored:  # the map onto the CC0 body was flagged before: no rig
        rig = None
    else:
        rig = rig_from_arrays(stored) if stored is not None else None
        if rig is None or rig.weights.shape[0] != len(template.input_vertices):
            rig = _rig_template(template, cfg)
            if cache_dir is not None:
                write_cache_entry(cache_dir, key, RIG_FORMAT, {"unrigged": np.array(True)} if rig is None else rig_arrays(rig), limit)
    while len(_RIGS) >= 4:
        _RIGS.pop(next(iter(_RIGS)))
    _RIGS[key] = rig
    return rig


def _rig_template(template: PreparedShape, cfg: Config) -> BodyRig | None:
    from ds_registration.assets.template import load_human_template

    body = load_human_template()
    result = registration_deep_shells(template, prepared_input((body.vertices, body.faces), cfg), config=cfg, weights="human")
    if not result.quality.ok:
        logger.warning("the template could not be rigged (its map onto the CC0 body is flagged: %s); the partial fit "
                       "starts from rigid poses only", "; ".join(result.quality.reasons))
        return None
    to_body = np.empty(len(template.input_vertices), dtype=np.int64)
    to_body[result.correspondence_set[:, 0]] = result.correspondence_set[:, 1]
    return transfer_rig(human_rig(), to_body, template.input_vertices, template.input_faces)


#: Bump when the rig or its transfer changes: stored rigs then read as stale.
RIG_FORMAT = 1

# Rigs of the templates rigged in this process (template_rig), oldest first.
_RIGS: dict = {}
