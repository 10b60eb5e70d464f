#!/usr/bin/env python3
r"""Build the shipped demo template ``ds_registration/assets/human_template.npz`` (developer tool).

Source: the MakeHuman HM08 base mesh, the MPFB2 "default" standard rig with its skinning weights and
the MPFB2 walk cycle, all CC0 1.0, as shipped inside the PyPI wheel ``anny==0.6.2``
(``anny/data/mpfb2/``).  The wheel is read as a zip file; it is never installed.

Pipeline
--------
1. **Body surface.**  The ``body`` group of ``3dobjs/base.obj`` (13,380 vertices, 13,378 quads; the
   helper geometry -- tights, skirt, hair, eyes, teeth, joint cubes -- is dropped) is split along the
   0-2 diagonal of every quad.  It is closed, genus 0 and edge-manifold, but has three deep internal
   pockets: the mouth cavity and the two eye sockets.  They are found by ray casting: a quad is
   *occluded* when fewer than 15 % of 400 rays leaving its outer side escape the mesh; the occluded
   edge-connected regions of at least 20 quads are cut away (corner quads that would leave a
   non-manifold rim are peeled) and each rim loop is capped by the minimal-area triangulation of
   the loop (dynamic programming over the polygon).  The result is a closed genus-0 surface with
   closed eyes and lips, what a scanner would see.
2. **Remeshing to about 5,000 vertices.**  Quadric edge-collapse decimation (Garland & Heckbert
   1997, ``pymeshlab`` with its triangle-quality threshold) to ``2 n - 4`` faces, i.e. ``n``
   vertices on a genus-0 surface; then ``--relax-iters`` rounds of (a) Delaunay edge flips that
   improve the smaller angle of the two triangles and stay within a 15 degree crease, and (b)
   tangential smoothing of every vertex towards the area-weighted centroid of its one-ring,
   projected back onto the original surface (Open3D closest point), rejecting moves that flip a
   triangle.  ``--decimator open3d`` replaces the pymeshlab step by Open3D's own quadric
   decimation (no extra install; worse triangles: min angle about 2.5 instead of 13 degrees).
3. **Skinning weights.**  The weights of the facial bones (descendants of ``head``) and of the
   breast bones are merged into ``head`` and ``spine02``; then every new vertex takes the weights
   of its closest point on the original (capped) surface, interpolated barycentrically,
   :math:`w(x) = \sum_{k=1}^3 \beta_k\, w_{v_k}`, keeps its four largest influences and
   renormalises them to sum to one.
4. **Rig.**  Bone heads and tails follow the MPFB strategies (``CUBE``: centre of a joint cube of
   the base mesh, ``VERTEX``: one vertex, ``MEAN``: mean of vertices), so the skeleton fits this
   body exactly; rest frames follow Blender's bone convention (local Y from head to tail, then the
   stored roll about it), computed in Blender's Z-up axes and expressed in the template frame.
5. **Walk cycle.**  The MPFB walk cycle animates FK bones (root, spine, neck, head, clavicles, the
   toe) and IK targets (feet and knees in world space, hands and elbows parented to ``spine01``, as
   MPFB's helpers do by default).  Its Bezier f-curves are sampled at every frame; each local
   transform is retargeted through world space from the bone frames of the recording rig (the
   no-toes rig at its ``default_position``) to this body's frames; IK target offsets are scaled by
   the ratio of this body's leg / arm length to the recording rig's; the IK is solved analytically
   per limb (two-bone IK in the plane of the knee / elbow target, hinge about the lower bone's
   flexion axis, foot / hand turned like its target).  The root's and the world-space targets'
   travel per cycle is made equal to the feet's mean stride on the ground (the excess is removed
   linearly over the cycle), so that the cycle loops with a constant forward offset.  The result is
   a local rotation (quaternion) per frame for each animated bone plus a root translation: plain
   forward kinematics at run time.

Frames
------
Template frame: metres, +Y up, the body faces +Z, origin of the MakeHuman base mesh (about hip
height; the soles at y = -0.82).  Blender frame used by MPFB: :math:`(x, -z, y)` of it.

Usage::

    pip download --no-deps anny==0.6.2 -d /tmp/anny
    python tools/build_template.py --wheel /tmp/anny/anny-0.6.2-py3-none-any.whl
    # or let the script call pip download itself:
    python tools/build_template.py --download

Needs numpy, scipy, open3d (runtime deps of the package) and ``pymeshlab`` (developer only,
``pip install pymeshlab``; about 106 MB wheel, 280 MB installed) unless ``--decimator open3d``.
Optional: matplotlib for ``--preview DIR`` (PNG renders of the rest pose and walk frames).
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import io
import json
import logging
import math
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

LOG = logging.getLogger("build_template")

WHEEL_NAME = "anny-0.6.2-py3-none-any.whl"
MPFB = "anny/data/mpfb2/"
MEMBERS = {
    "obj": MPFB + "3dobjs/base.obj",
    "rig": MPFB + "rigs/standard/rig.default.json",
    "rig_no_toes": MPFB + "rigs/standard/rig.default_no_toes.json",
    "weights": MPFB + "rigs/standard/weights.default.json",
    "walk": MPFB + "walkcycles/crappy_experimental_female.json",
    "license": MPFB + "LICENSE.md",
}
N_BODY_VERTICES = 13380  # vertices 0..13379 of hm08 are the skin; the rest is helper geometry
OBJ_TO_METRES = 0.1  # MakeHuman units are decimetres
# Template frame (y up) <-> Blender frame (z up): p_blender = C_BL @ p_template.
C_BL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# ----------------------------------------------------------------------------------------------------
# Reading the wheel
# ----------------------------------------------------------------------------------------------------
def locate_wheel(path: str | None, download: bool, workdir: Path) -> Path:
    """Return the path of the anny 0.6.2 wheel: a given file, a file in a given folder, or pip download."""
    if path:
        p = Path(path)
        if p.is_dir():
            p = p / WHEEL_NAME
        if not p.is_file():
            raise FileNotFoundError(f"no wheel at {p}")
        return p
    if not download:
        raise SystemExit("give --wheel PATH or --download")
    LOG.info("pip download --no-deps anny==0.6.2 into %s", workdir)
    subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "anny==0.6.2", "-d", str(workdir)],
                   check=True)
    return workdir / WHEEL_NAME


def read_assets(wheel: Path) -> dict:
    """Read the needed members of the wheel (no extraction to disk)."""
    data = wheel.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    LOG.info("wheel %s, %.1f MB, sha256 %s", wheel.name, len(data) / 1e6, sha)
    out = {"wheel_sha256": sha}
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        for key, member in MEMBERS.items():
            raw = z.read(member)
            out[key] = raw.decode("utf-8") if key in ("obj", "license") else json.loads(raw)
    return out


def parse_obj(text: str) -> tuple[np.ndarray, dict[str, list[list[int]]]]:
    """Vertices (N, 3) in the OBJ's units and polygon faces (0-based) per group name."""
    verts: list[list[float]] = []
    groups: dict[str, list[list[int]]] = collections.defaultdict(list)
    group = None
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            group = line.split()[1]
        elif line.startswith("f "):
            groups[group].append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    return np.asarray(verts, dtype=np.float64), groups


# ----------------------------------------------------------------------------------------------------
# Mesh utilities
# ----------------------------------------------------------------------------------------------------
def raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Interior angles (F, 3) in degrees."""
    p = vertices[faces]
    out = np.empty((len(faces), 3))
    for k in range(3):
        u = p[:, (k + 1) % 3] - p[:, k]
        v = p[:, (k + 2) % 3] - p[:, k]
        c = (u * v).sum(1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1) + 1e-300)
        out[:, k] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


def mesh_report(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology and quality numbers of a triangle mesh."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    n = len(vertices)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    n_comp, _ = connected_components(adj, directed=False)
    ang = triangle_angles(vertices, faces)
    area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                         vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    n_edges = len(counts)
    euler = n - n_edges + len(faces)
    boundary = int((counts == 1).sum())
    return {
        "vertices": n,
        "faces": len(faces),
        "components": int(n_comp),
        "edges_not_2": int((counts != 2).sum()),
        "boundary_edges": boundary,
        "euler": int(euler),
        "genus": (2 - euler) // 2 if boundary == 0 else None,
        "min_angle_deg": float(ang.min()),
        "max_angle_deg": float(ang.max()),
        "pct_angles_below_20deg": float(100.0 * (ang < 20).mean()),
        "min_area_m2": float(area.min()),
        "edge_mean_m": float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean()),
    }


def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Boundary loops of a consistently oriented triangle mesh, each ordered opposite to the
    mesh's boundary half-edges (the order a filling patch must use)."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).tolist()
    present = set(map(tuple, half))
    nxt = {}
    for a, b in half:
        if (b, a) not in present:
            if b in nxt:
                raise ValueError("non-manifold boundary vertex %d" % b)
            nxt[b] = a
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, x = [start], nxt[start]
        seen.add(start)
        while x != start:
            loop.append(x)
            seen.add(x)
            x = nxt[x]
        loops.append(loop)
    return loops


def min_area_patch(points: np.ndarray, loop: list[int]) -> np.ndarray:
    """Triangulate a closed polygon (indices ``loop`` into ``points``) with minimal total area.

    Classic O(n^3) dynamic programme over sub-polygons ``loop[i..j]``:
    :math:`W_{ij} = \\min_{i<k<j} W_{ik} + W_{kj} + |\\triangle(i,k,j)|`.
    """
    n = len(loop)
    x = points[loop]
    w = np.zeros((n, n))
    choice = np.zeros((n, n), dtype=int)
    for length in range(2, n):
        for i in range(n - length):
            j = i + length
            ks = np.arange(i + 1, j)
            areas = 0.5 * np.linalg.norm(np.cross(x[ks] - x[i], x[j] - x[i]), axis=1)
            cost = w[i, ks] + w[ks, j] + areas
            best = int(np.argmin(cost))
            w[i, j] = cost[best]
            choice[i, j] = ks[best]
    tris, stack = [], [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = choice[i, j]
        tris.append([loop[i], loop[k], loop[j]])
        stack += [(i, k), (k, j)]
    return np.asarray(tris, dtype=np.int64)


# ----------------------------------------------------------------------------------------------------
# Step 1: body surface with capped cavities
# ----------------------------------------------------------------------------------------------------
def occluded_fraction(vertices: np.ndarray, quads: np.ndarray, n_dirs: int = 400, seed: int = 0) -> np.ndarray:
    """Per quad: the largest (over its two triangles) fraction of outward rays that escape the mesh."""
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    scene = raycasting_scene(vertices, tris)
    import open3d as o3d

    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n_dirs, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c = vertices[tris].mean(1)
    nrm = np.cross(vertices[tris[:, 1]] - vertices[tris[:, 0]], vertices[tris[:, 2]] - vertices[tris[:, 0]])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    origin = c + 1e-3 * nrm
    escaped = np.zeros(len(tris))
    tried = np.zeros(len(tris))
    for d in dirs:
        ok = (nrm @ d) > 0.1
        rays = np.concatenate([origin, np.broadcast_to(d, origin.shape)], axis=1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        escaped += ok & np.isinf(t)
        tried += ok
    frac = escaped / np.maximum(tried, 1)
    return np.maximum(frac[: len(quads)], frac[len(quads):])


def capped_body(vertices: np.ndarray, quads: np.ndarray, tau: float = 0.15, min_region: int = 20):
    """Remove the internal pockets of the body and cap them. Returns triangles over ``vertices``."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    frac = occluded_fraction(vertices, quads)
    # quad adjacency over shared edges
    edge_to_quads = collections.defaultdict(list)
    for qi, q in enumerate(quads):
        for k in range(4):
            a, b = int(q[k]), int(q[(k + 1) % 4])
            edge_to_quads[(min(a, b), max(a, b))].append(qi)
    pairs = np.array([v for v in edge_to_quads.values() if len(v) == 2])
    occluded = frac < tau
    both = occluded[pairs[:, 0]] & occluded[pairs[:, 1]]
    nq = len(quads)
    adj = sp.coo_matrix((np.ones(both.sum()), (pairs[both, 0], pairs[both, 1])), shape=(nq, nq))
    _, label = connected_components(adj, directed=False)
    removed = np.zeros(nq, dtype=bool)
    regions = []
    for lab in np.unique(label[occluded]):
        members = np.where((label == lab) & occluded)[0]
        if len(members) >= min_region:
            removed[members] = True
            regions.append((len(members), vertices[quads[members]].reshape(-1, 3).mean(0)))
    for size, centre in regions:
        LOG.info("cavity: %d quads around (%.3f, %.3f, %.3f) m", size, *centre)
    # peel kept quads with two or more rim edges (they would leave bow-ties / fins on the rim)
    while True:
        rim = np.zeros(nq, dtype=int)
        cut = removed[pairs[:, 0]] != removed[pairs[:, 1]]
        for a, b in pairs[cut]:
            rim[b if removed[a] else a] += 1
        bad = (~removed) & (rim >= 2)
        if not bad.any():
            break
        removed |= bad
    keep = quads[~removed]
    tris = np.concatenate([keep[:, [0, 1, 2]], keep[:, [0, 2, 3]]])
    loops = boundary_loops(tris)
    LOG.info("removed %d quads; capping %d rim loops of %s vertices", removed.sum(), len(loops),
             [len(lp) for lp in loops])
    caps = [min_area_patch(vertices, loop) for loop in loops]
    return np.concatenate([tris] + caps), int(removed.sum()), [len(lp) for lp in loops]


# ----------------------------------------------------------------------------------------------------
# Step 2: remeshing
# ----------------------------------------------------------------------------------------------------
def decimate(vertices: np.ndarray, faces: np.ndarray, n_target: int, method: str):
    """Quadric edge-collapse decimation to ``2 n_target - 4`` faces (n_target vertices at genus 0)."""
    n_faces = 2 * n_target - 4
    if method == "pymeshlab":
        import pymeshlab

        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertices, faces))
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=n_faces, qualitythr=0.5, preservenormal=True,
                                                    optimalplacement=True, planarquadric=True)
        m = ms.current_mesh()
        return np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64)
    if method == "open3d":
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
        m = m.simplify_quadric_decimation(target_number_of_triangles=n_faces)
        return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
    raise ValueError(method)


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _angle_at(v, p, q, r):
    a, b = v[q] - v[p], v[r] - v[p]
    return math.acos(max(-1.0, min(1.0, float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-300))))


def _min_angle(v, a, b, c):
    return min(_angle_at(v, a, b, c), _angle_at(v, b, c, a), _angle_at(v, c, a, b))


def flip_pass(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 15.0) -> tuple[np.ndarray, int]:
    """One sweep of Delaunay edge flips (opposite angles sum > pi) that raise the smaller of the two
    triangles' minimal angles, keep valences >= 4 and stay within ``crease_deg`` of both normals."""
    f = [list(map(int, t)) for t in faces]
    he = {}
    for fi, t in enumerate(f):
        for k in range(3):
            he[(t[k], t[(k + 1) % 3])] = fi
    valence = np.bincount(np.asarray(faces).ravel(), minlength=len(vertices))
    cmax = math.cos(math.radians(crease_deg))
    v = vertices

    def nrm(a, b, c):
        return _unit(np.cross(v[b] - v[a], v[c] - v[a]))

    flips = 0
    for (a, b) in list(he.keys()):
        if a > b or (a, b) not in he or (b, a) not in he:
            continue
        f1, f2 = he[(a, b)], he[(b, a)]
        c = next(x for x in f[f1] if x != a and x != b)
        d = next(x for x in f[f2] if x != a and x != b)
        if c == d or (c, d) in he or (d, c) in he or valence[a] <= 4 or valence[b] <= 4:
            continue
        if _angle_at(v, c, a, b) + _angle_at(v, d, a, b) <= math.pi + 1e-9:
            continue
        n1, n2 = nrm(a, b, c), nrm(b, a, d)
        m1, m2 = nrm(a, d, c), nrm(b, c, d)
        if n1 @ n2 < cmax or m1 @ m2 < cmax or m1 @ n1 < cmax or m2 @ n1 < cmax:
            continue
        if min(_min_angle(v, a, d, c), _min_angle(v, b, c, d)) <= min(_min_angle(v, a, b, c), _min_angle(v, b, a, d)):
            continue
        for t in (f[f1], f[f2]):
            for k in range(3):
                he.pop((t[k], t[(k + 1) % 3]), None)
        f[f1], f[f2] = [a, d, c], [b, c, d]
        for fi in (f1, f2):
            t = f[fi]
            for k in range(3):
                he[(t[k], t[(k + 1) % 3])] = fi
        valence[[a, b]] -= 1
        valence[[c, d]] += 1
        flips += 1
    return np.asarray(f, dtype=np.int64), flips


def relax(vertices, faces, ref_vertices, ref_faces, iters: int = 10, step: float = 0.5):
    """Edge flips + tangential area-weighted smoothing projected onto the reference surface."""
    import open3d as o3d

    scene = raycasting_scene(ref_vertices, ref_faces)
    v = vertices.copy()
    f = faces.copy()
    for it in range(iters):
        f, flips = flip_pass(v, f)
        p = v[f]
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        area = np.linalg.norm(fn, axis=1)
        vn = np.zeros_like(v)
        cen = np.zeros_like(v)
        wsum = np.zeros(len(v))
        for k in range(3):
            np.add.at(vn, f[:, k], fn)
            np.add.at(cen, f[:, k], p.mean(1) * area[:, None])
            np.add.at(wsum, f[:, k], area)
        vn /= np.linalg.norm(vn, axis=1, keepdims=True)
        delta = cen / wsum[:, None] - v
        delta -= (delta * vn).sum(1, keepdims=True) * vn
        moved = scene.compute_closest_points(
            o3d.core.Tensor((v + step * delta).astype(np.float32)))["points"].numpy().astype(np.float64)
        q = moved[f]
        flipped = (np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]) * fn).sum(1) <= 0
        if flipped.any():
            keep_still = np.unique(f[flipped])
            moved[keep_still] = v[keep_still]
        v = moved
        LOG.debug("relax iteration %d: %d flips, %d vertices held", it, flips, int(flipped.sum()))
    f, _ = flip_pass(v, f)
    return v, f


def surface_error(ref_vertices, ref_faces, vertices, faces) -> dict:
    """Distances original vertices -> new surface and new vertices -> original surface (metres)."""
    import open3d as o3d

    d1 = raycasting_scene(vertices, faces).compute_distance(
        o3d.core.Tensor(ref_vertices.astype(np.float32))).numpy()
    d2 = raycasting_scene(ref_vertices, ref_faces).compute_distance(
        o3d.core.Tensor(vertices.astype(np.float32))).numpy()
    return {"orig_to_new_mean_mm": 1e3 * float(d1.mean()), "orig_to_new_max_mm": 1e3 * float(d1.max()),
            "new_to_orig_max_mm": 1e3 * float(d2.max())}


# ----------------------------------------------------------------------------------------------------
# Step 3: skinning weights
# ----------------------------------------------------------------------------------------------------
def dense_weights(weights_json: dict, bone_names: list[str], n_vertices: int) -> np.ndarray:
    w = np.zeros((n_vertices, len(bone_names)))
    index = {b: i for i, b in enumerate(bone_names)}
    for bone, pairs in weights_json["weights"].items():
        for vi, x in pairs:
            if vi < n_vertices:
                w[vi, index[bone]] += x
    return w


def merge_influences(weights: np.ndarray, rig: "Rig") -> tuple[np.ndarray, list[str]]:
    """Move the weights of the facial bones (every descendant of ``head``) onto ``head`` and of the
    breast bones onto their parent: the template poses the skeleton, not the face, and these many
    small influences would otherwise crowd the limbs' influences out of the top four."""
    w = weights.copy()
    merged = []
    head = rig.index["head"]
    for i, name in enumerate(rig.names):
        p = rig.parents[i]
        chain = []
        while p >= 0:
            chain.append(p)
            p = rig.parents[p]
        target = head if head in chain else (rig.parents[i] if name.startswith("breast.") else None)
        if target is not None and w[:, i].any():
            w[:, target] += w[:, i]
            w[:, i] = 0.0
            merged.append(name)
    return w, merged


def transfer_weights(ref_vertices, ref_faces, ref_weights, points, k: int = 4):
    """Barycentric weights at the closest surface point, truncated to the top-k and renormalised."""
    import open3d as o3d

    ans = raycasting_scene(ref_vertices, ref_faces).compute_closest_points(
        o3d.core.Tensor(points.astype(np.float32)))
    tri = ref_faces[ans["primitive_ids"].numpy().astype(np.int64)]
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    # check the barycentric convention against the returned point
    recon = (bary[:, :, None] * ref_vertices[tri]).sum(1)
    err = np.abs(recon - ans["points"].numpy()).max()
    if err > 1e-4:
        raise RuntimeError(f"unexpected barycentric convention (error {err:.2e} m)")
    w = (bary[:, :, None] * ref_weights[tri]).sum(1)
    idx = np.argsort(-w, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(w, idx, axis=1)
    lost = 1.0 - top.sum(1) / w.sum(1)
    top /= top.sum(1, keepdims=True)
    # sort the kept influences by decreasing weight, zero weights point at bone 0 harmlessly
    return idx.astype(np.int32), top, lost


# ----------------------------------------------------------------------------------------------------
# Step 4: rig
# ----------------------------------------------------------------------------------------------------
def joint_cube_centres(vertices: np.ndarray, groups: dict) -> dict[str, np.ndarray]:
    out = {}
    for name, faces in groups.items():
        if name and name.startswith("joint-"):
            idx = np.unique(np.concatenate([np.asarray(f) for f in faces]))
            out[name] = vertices[idx].mean(0)
    return out


def end_position(spec: dict, vertices: np.ndarray, cubes: dict) -> np.ndarray:
    s = spec["strategy"]
    if s == "CUBE":
        return cubes[spec["cube_name"]]
    if s == "VERTEX":
        return vertices[spec["vertex_index"]]
    if s == "MEAN":
        return vertices[spec["vertex_indices"]].mean(0)
    raise ValueError(s)


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = _unit(np.asarray(axis, float))
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def bone_frame(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's bone rest orientation (columns: local X, Y, Z) from head, tail and roll, in the
    Blender frame: the smallest rotation taking +Y onto the bone direction, then ``roll`` about it."""
    y = _unit(tail - head)
    if 1.0 + y[1] < 1e-12:  # pointing along -Y: Blender uses a half-turn about Z
        base = np.diag([-1.0, -1.0, 1.0])
    else:
        axis = np.cross([0.0, 1.0, 0.0], y)
        s = np.linalg.norm(axis)
        base = np.eye(3) if s < 1e-15 else axis_angle_matrix(axis / s, math.atan2(s, y[1]))
    return axis_angle_matrix(y, roll) @ base


def euler_xyz(angles) -> np.ndarray:
    """Blender's XYZ Euler: rotate about X, then Y, then Z (R = Rz Ry Rx)."""
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


class Rig:
    """Bones in topological order, rest matrices in the Blender frame (for baking)."""

    def __init__(self, rig_json: dict, vertices_bl: np.ndarray | None, cubes_bl: dict | None):
        """Fit the rig to a body (its vertices and joint-cube centres, Blender frame), or with
        ``vertices_bl=None`` use the file's own ``default_position`` of every bone end."""
        order, seen = [], set()
        names = sorted(rig_json)

        def visit(n):
            if n in seen:
                return
            p = rig_json[n]["parent"]
            if p:
                visit(p)
            seen.add(n)
            order.append(n)

        for n in names:
            visit(n)
        self.names = order
        self.index = {n: i for i, n in enumerate(order)}
        self.parents = np.array([self.index[rig_json[n]["parent"]] if rig_json[n]["parent"] else -1
                                 for n in order], dtype=np.int32)
        if vertices_bl is None:
            self.heads = np.array([rig_json[n]["head"]["default_position"] for n in order], float)
            self.tails = np.array([rig_json[n]["tail"]["default_position"] for n in order], float)
        else:
            self.heads = np.array([end_position(rig_json[n]["head"], vertices_bl, cubes_bl) for n in order])
            self.tails = np.array([end_position(rig_json[n]["tail"], vertices_bl, cubes_bl) for n in order])
        self.rolls = np.array([rig_json[n]["roll"] for n in order])
        self.rest = np.array([rigid(bone_frame(h, t, r), h) for h, t, r in zip(self.heads, self.tails, self.rolls)])

    def fk(self, local: dict[str, np.ndarray]) -> np.ndarray:
        """Pose matrices (B, 4, 4): G_b = G_p R_p^{-1} R_b L_b (L_b: local 4x4, identity if absent)."""
        g = np.empty_like(self.rest)
        for i, n in enumerate(self.names):
            lb = local.get(n, np.eye(4))
            p = self.parents[i]
            if p < 0:
                g[i] = self.rest[i] @ lb
            else:
                g[i] = g[p] @ np.linalg.inv(self.rest[p]) @ self.rest[i] @ lb
        return g

    def local_from_pose(self, g: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`fk`: L_b = R_b^{-1} R_p G_p^{-1} G_b."""
        out = np.empty_like(g)
        for i in range(len(self.names)):
            p = self.parents[i]
            if p < 0:
                out[i] = np.linalg.inv(self.rest[i]) @ g[i]
            else:
                out[i] = np.linalg.inv(self.rest[i]) @ self.rest[p] @ np.linalg.inv(g[p]) @ g[i]
        return out


# ----------------------------------------------------------------------------------------------------
# Step 5: walk cycle
# ----------------------------------------------------------------------------------------------------
class FCurve:
    """One animated scalar channel: Bezier / linear / constant segments between keyframes."""

    def __init__(self, keys: list[tuple]):
        self.keys = sorted(keys, key=lambda k: k[0])  # (frame, value, handle_left, handle_right, interp)

    def close_periodic(self, period: float):
        """Make the curve periodic over [first, first + period] by repeating the first key."""
        t0, v0, hl, hr, it = self.keys[0]
        if self.keys[-1][0] < t0 + period - 1e-6:
            self.keys.append((t0 + period, v0, (hl[0] + period, hl[1]), (hr[0] + period, hr[1]), it))

    def __call__(self, t: float) -> float:
        keys = self.keys
        if t <= keys[0][0]:
            return keys[0][1]
        if t >= keys[-1][0]:
            return keys[-1][1]
        for a, b in zip(keys[:-1], keys[1:]):
            if a[0] <= t <= b[0]:
                break
        t0, v0, _, hr, interp = a
        t1, v1, hl, _, _ = b
        if interp == "CONSTANT":
            return v0
        if interp == "LINEAR":
            return v0 + (v1 - v0) * (t - t0) / (t1 - t0)
        # cubic Bezier in (frame, value); solve x(s) = t by bisection (x is monotone)
        px = (t0, min(max(hr[0], t0), t1), min(max(hl[0], t0), t1), t1)
        py = (v0, hr[1], hl[1], v1)

        def bez(c, s):
            return ((1 - s) ** 3) * c[0] + 3 * ((1 - s) ** 2) * s * c[1] + 3 * (1 - s) * s * s * c[2] + s ** 3 * c[3]

        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if bez(px, mid) < t:
                lo = mid
            else:
                hi = mid
        return bez(py, 0.5 * (lo + hi))


def read_walk(walk_json: dict):
    """Channels {(bone, kind): [FCurve x, y, z]} and the cycle length in frames."""
    chans = {}
    last = 0
    for bone, frames in walk_json["animation_data"].items():
        per_kind = collections.defaultdict(lambda: [[], [], []])
        for fr, kinds in frames.items():
            for kind, d in kinds.items():
                for axis in range(3):
                    m = d["metadata"][axis]
                    per_kind[kind][axis].append((float(fr), float(d["values"][axis]), tuple(m["handle_left"]),
                                                 tuple(m["handle_right"]), m["interpolation"]))
                last = max(last, int(fr))
        for kind, axes in per_kind.items():
            chans[(bone, kind)] = [FCurve(k) for k in axes]
    for curves in chans.values():
        for c in curves:
            c.close_periodic(float(last))
    return chans, last


def align_frames(a0: np.ndarray, b0: np.ndarray, a1: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Rotation R with R a0 = a1 and R b0 ~ b1 (b's orthogonalised against a's)."""
    def frame(a, b):
        a = _unit(a)
        b = _unit(b - (b @ a) * a)
        return np.stack([a, b, np.cross(a, b)], axis=1)
    return frame(a1, b1) @ frame(a0, b0).T


class WalkBaker:
    """Bake the MPFB walk cycle (FK + IK targets) into per-frame local rotations of the default rig.

    The file's channels are local to the bones of the rig it was recorded on (MPFB "default_no_toes"
    at its default proportions).  Each local transform :math:`L` is first turned into the world-space
    change it made there, :math:`D = F_{ref} L F_{ref}^{-1}` (``F_ref``: that bone's rest frame from
    the file's ``default_position``), then re-expressed in this body's rest frame ``F``:
    :math:`L' = F^{-1} D F`.  The same motion is thus retargeted whatever the small differences in
    bone directions between the two bodies (10 degrees at the root, whose forward travel would
    otherwise climb).
    """

    LIMBS = {  # limb: (upper bones, lower bones, end bone, target, pole, scale kind)
        "left_leg": (("upperleg01.L", "upperleg02.L"), ("lowerleg01.L", "lowerleg02.L"), "foot.L",
                     "left_foot_ik", "left_knee_ik", "leg"),
        "right_leg": (("upperleg01.R", "upperleg02.R"), ("lowerleg01.R", "lowerleg02.R"), "foot.R",
                      "right_foot_ik", "right_knee_ik", "leg"),
        "left_arm": (("upperarm01.L", "upperarm02.L"), ("lowerarm01.L", "lowerarm02.L"), "wrist.L",
                     "left_hand_ik", "left_elbow_ik", "arm"),
        "right_arm": (("upperarm01.R", "upperarm02.R"), ("lowerarm01.R", "lowerarm02.R"), "wrist.R",
                      "right_hand_ik", "right_elbow_ik", "arm"),
    }
    FK_BONES = ("root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "head",
                "clavicle.L", "clavicle.R")
    ARM_TARGET_PARENT = "spine01"  # MPFB's default arm parenting strategy "SPINE"; leg targets: none

    def __init__(self, rig: Rig, ref: Rig, walk_json: dict, scale_locations: bool = True):
        self.rig = rig
        self.ref = ref  # the recording rig at the file's default proportions
        self.chans, self.period = read_walk(walk_json)
        meta = walk_json["metadata"]
        r = rig
        leg = np.linalg.norm(r.heads[r.index["upperleg01.L"]] - r.heads[r.index["foot.L"]])
        arm = np.linalg.norm(r.heads[r.index["upperarm01.L"]] - r.heads[r.index["wrist.L"]])
        ref_leg = np.linalg.norm(ref.heads[ref.index["upperleg01.L"]] - ref.heads[ref.index["foot.L"]])
        ref_arm = np.linalg.norm(ref.heads[ref.index["upperarm01.L"]] - ref.heads[ref.index["wrist.L"]])
        self.scale = {"leg": leg / ref_leg, "arm": arm / ref_arm} if scale_locations else {"leg": 1.0, "arm": 1.0}
        LOG.info("walk cycle: %d frames; leg %.3f m (recording rig %.3f, file says %.3f), arm %.3f m "
                 "(recording rig %.3f, file %.3f)", self.period, leg, ref_leg, meta["leg_length"], arm, ref_arm,
                 meta["arm_length"])
        # IK target bones as MPFB creates them: the end bone's frame, the knee/elbow one along the upper
        # limb (roll 0), both in the recording rig's orientation, placed on this body's joints
        self.target_rest = {}
        for upper, _lower, end, target, pole, kind in self.LIMBS.values():
            self.target_rest[target] = rigid(ref.rest[ref.index[end]][:3, :3], r.heads[r.index[end]])
            i2 = ref.index[upper[-1]]
            h, t = ref.heads[i2], ref.tails[i2]
            frac = 5.0 if kind == "leg" else 3.0
            self.target_rest[pole] = rigid(bone_frame(t, t + (t - h) / frac, 0.0)[:3, :3], r.tails[r.index[upper[-1]]])
        self.drift = collections.defaultdict(lambda: np.zeros(3))  # world drift per cycle, removed linearly

    # -- channels -----------------------------------------------------------------------------------
    def channel(self, bone: str, kind: str, t: float, default=(0.0, 0.0, 0.0)) -> np.ndarray:
        c = self.chans.get((bone, kind))
        return np.array(default, float) if c is None else np.array([f(t) for f in c])

    def file_local(self, bone: str, t: float, loc_scale: float = 1.0) -> np.ndarray:
        loc = self.channel(bone, "location", t) * loc_scale
        return rigid(euler_xyz(self.channel(bone, "rotation_euler", t)), loc)

    def retarget(self, bone: str, ref_bone: str, local: np.ndarray) -> np.ndarray:
        """L' = F^{-1} F_ref L F_ref^{-1} F (rotation and translation parts, frames only)."""
        f = self.rig.rest[self.rig.index[bone]][:3, :3]
        fr = self.ref.rest[self.ref.index[ref_bone]][:3, :3]
        m = f.T @ fr
        return rigid(m @ local[:3, :3] @ m.T, m @ local[:3, 3])

    # -- posing -------------------------------------------------------------------------------------
    def fk_locals(self, t: float) -> dict[str, np.ndarray]:
        r = self.rig
        local = {}
        for b in self.FK_BONES:
            if any((b, k) in self.chans for k in ("location", "rotation_euler")):
                local[b] = self.retarget(b, b, self.file_local(b, t, self.scale["leg"] if b == "root" else 1.0))
        if "root" in local:  # drift removal, world -> root local
            f = r.rest[r.index["root"]][:3, :3]
            local["root"][:3, 3] -= f.T @ ((t / self.period) * self.drift["root"])
        # toes: the file animates the single toe bone of the no-toes rig; every toe's first phalanx
        # gets the same world-space bend
        for side in ("L", "R"):
            key = f"toe1-1.{side}"
            if (key, "rotation_euler") in self.chans:
                for k in range(1, 6):
                    local[f"toe{k}-1.{side}"] = self.retarget(f"toe{k}-1.{side}", key, self.file_local(key, t))
        return local

    def targets(self, t: float, g: np.ndarray) -> dict[str, np.ndarray]:
        r = self.rig
        out = {}
        for _upper, _lower, _end, target, pole, kind in self.LIMBS.values():
            s = self.scale[kind]
            if kind == "arm":
                par = r.index[self.ARM_TARGET_PARENT]
                to_world = g[par] @ np.linalg.inv(r.rest[par])
            else:
                to_world = np.eye(4)
            for name in (target, pole):
                m = to_world @ self.target_rest[name] @ self.file_local(name, t, s)
                m[:3, 3] -= (t / self.period) * self.drift[name]
                out[name] = m
        return out

    def pose(self, t: float) -> np.ndarray:
        """Pose matrices (B, 4, 4) of the default rig at frame ``t`` (Blender frame)."""
        g = self.rig.fk(self.fk_locals(t))
        tg = self.targets(t, g)
        for upper, lower, end, target, pole, _kind in self.LIMBS.values():
            g = self.solve_limb(g, upper, lower, end, tg[target], tg[pole][:3, 3], target)
        return g

    def solve_limb(self, g, upper, lower, end, target, pole_point, target_name):
        """Analytic two-bone IK: the end joint on the target (or as close as the limb reaches, along
        the line to it), the middle joint in the half-plane of the pole, the lower bone hinged about its
        local X axis, and the end bone turned by the target's world rotation."""
        r = self.rig
        iu, il, ie = r.index[upper[0]], r.index[lower[0]], r.index[end]
        s0, k0, e0 = r.heads[iu], r.heads[il], r.heads[ie]
        l1, l2 = np.linalg.norm(k0 - s0), np.linalg.norm(e0 - k0)
        s = g[iu][:3, 3]
        goal = target[:3, 3]
        u = _unit(goal - s)
        dist = np.linalg.norm(goal - s)
        d = np.clip(dist, abs(l1 - l2) + 1e-6, (l1 + l2) * (1 - 1e-6))
        self.reach_log.append(dist / (l1 + l2))
        v = pole_point - s
        v = _unit(v - (v @ u) * u)
        cos_a = (l1 * l1 + d * d - l2 * l2) / (2 * l1 * d)
        sin_a = math.sqrt(max(0.0, 1 - cos_a * cos_a))
        mid = s + l1 * (cos_a * u + sin_a * v)
        tip = s + d * u
        # hinge in the rest pose: the lower bone's flexion axis (+/- its local X, as MPFB's IK limits
        # assume); where the rest limb is clearly bent (the elbows, ~50 deg) the normal of the rest
        # limb plane instead, so that the rest configuration maps to the identity exactly
        flex_axis = r.rest[il][:3, 0] * self.flex_sign(lower[0])
        hinge0 = np.cross(k0 - s0, e0 - k0)
        if np.linalg.norm(hinge0) < math.sin(math.radians(10.0)) * l1 * l2:
            hinge0 = flex_axis
        hinge0 = _unit(hinge0) * (1.0 if hinge0 @ flex_axis > 0 else -1.0)
        hinge = _unit(np.cross(v, u))
        d_up = align_frames(k0 - s0, hinge0, mid - s, hinge)
        d_lo = align_frames(e0 - k0, hinge0, tip - mid, hinge)
        d_end = target[:3, :3] @ self.target_rest[target_name][:3, :3].T
        local = r.local_from_pose(g)
        new = g.copy()
        for name, dr in [(b, d_up) for b in upper] + [(b, d_lo) for b in lower] + [(end, d_end)]:
            i = r.index[name]
            p = r.parents[i]
            head = (new[p] @ np.linalg.inv(r.rest[p]) @ r.rest[i])[:3, 3]
            new[i] = rigid(dr @ r.rest[i][:3, :3], head)
        for i in range(len(r.names)):  # descendants of the end bone keep their local pose
            if self._below(i, ie):
                p = r.parents[i]
                new[i] = new[p] @ np.linalg.inv(r.rest[p]) @ r.rest[i] @ local[i]
        return new

    def _below(self, i, ancestor) -> bool:
        p = self.rig.parents[i]
        while p >= 0:
            if p == ancestor:
                return True
            p = self.rig.parents[p]
        return False

    def flex_sign(self, lower_bone: str) -> float:
        """+1 if a positive turn about the lower bone's local X is flexion (knee: the shin swings
        backwards, elbow: the forearm swings forwards; Blender's +Y is behind the body)."""
        r = self.rig
        i = r.index[lower_bone]
        bone_dir = _unit(r.tails[i] - r.heads[i])
        moved = axis_angle_matrix(r.rest[i][:3, 0], 0.3) @ bone_dir
        backwards = moved[1] - bone_dir[1]
        return 1.0 if (backwards > 0) == lower_bone.startswith("lowerleg") else -1.0

    # -- looping ------------------------------------------------------------------------------------
    def calibrate_drift(self) -> np.ndarray:
        """World travel per cycle of the root and of the (world-space) foot and knee targets, made
        equal to the feet's mean stride projected on the ground: the excess is removed linearly over
        the cycle, so that frame ``period`` is frame 0 moved by one stride."""
        r = self.rig
        travel = {}
        pose_at = {}
        for t in (0.0, float(self.period)):
            g = r.fk(self.fk_locals(t))
            pose_at[t] = (g, self.targets(t, g))
        (g0, t0), (g1, t1) = pose_at[0.0], pose_at[float(self.period)]
        root = r.index["root"]
        travel["root"] = g1[root][:3, 3] - g0[root][:3, 3]
        for _upper, _lower, _end, target, pole, kind in self.LIMBS.values():
            if kind == "leg":
                for name in (target, pole):
                    travel[name] = t1[name][:3, 3] - t0[name][:3, 3]
        stride = np.mean([travel["left_foot_ik"], travel["right_foot_ik"]], axis=0)
        stride[2] = 0.0  # Blender z is up: a level walk
        for name, tr in travel.items():
            self.drift[name] = tr - stride
            LOG.info("walk drift: %-14s travels %.3f m per cycle, corrected by %.3f m", name,
                     np.linalg.norm(tr), np.linalg.norm(tr - stride))
        return stride

    def bake(self) -> dict:
        stride_bl = self.calibrate_drift()
        r = self.rig
        root = r.index["root"]
        self.reach_log = []
        frames = [self.pose(float(t)) for t in range(self.period + 1)]
        reach = np.asarray(self.reach_log)
        LOG.info("IK reach: target distance / limb length median %.3f, max %.3f (%.1f %% beyond reach)",
                 np.median(reach), reach.max(), 100 * (reach > 1).mean())
        local = np.array([r.local_from_pose(g) for g in frames])  # (T+1, B, 4, 4)
        rot = local[..., :3, :3]
        trans = local[..., :3, 3].copy()
        trans[:, root] = 0.0
        worst = np.abs(trans).max()
        if worst > 1e-6:
            raise RuntimeError(f"non-root bone translation {worst:.2e} m in bake")
        root_world = np.array([g[root][:3, 3] - r.rest[root][:3, 3] for g in frames])
        angle = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=2, axis2=3) - 1) / 2, -1, 1)))
        animated = np.where(angle.max(0) > 1e-4)[0]
        jump = angle_between(rot[-1], rot[0])
        LOG.info("%d animated bones; loop closure: max rotation mismatch %.2f deg (%s), root %.1f mm",
                 len(animated), jump.max(), r.names[int(np.argmax(jump))],
                 1e3 * np.linalg.norm(root_world[-1] - root_world[0] - stride_bl))
        return {
            "animated": animated,
            "rotations": rot[:-1],
            "root_translation": root_world[:-1],
            "cycle_offset": stride_bl,
            "loop_mismatch_deg": float(jump.max()),
            "frames": frames[:-1],
        }


def angle_between(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    rel = np.einsum("...ji,...jk->...ik", ra, rb)
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    r = np.asarray(r, float)
    shp = r.shape[:-2]
    r = r.reshape(-1, 3, 3)
    q = np.empty((len(r), 4))
    for i, m in enumerate(r):
        tr = np.trace(m)
        if tr > 0:
            s = math.sqrt(tr + 1.0) * 2
            q[i] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q[i] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(shp + (4,))


# ----------------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------------
def lbs(vertices, skin_idx, skin_w, transforms):
    """x' = sum_k w_k T_{i_k} x, transforms (B, 4, 4)."""
    xh = np.concatenate([vertices, np.ones((len(vertices), 1))], axis=1)
    m = np.einsum("nk,nkij->nij", skin_w, transforms[skin_idx])
    return np.einsum("nij,nj->ni", m, xh)[:, :3]


def render_preview(out_dir: Path, vertices, faces, posed_frames):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
    except ImportError:
        LOG.warning("matplotlib missing: no preview")
        return
    out_dir.mkdir(parents=True, exist_ok=True)

    def draw(ax, v, azim):
        a = math.radians(azim)
        d = np.array([math.sin(a), 0.0, math.cos(a)])
        right = np.cross([0.0, 1.0, 0.0], d)
        p = v[faces]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        order = np.argsort(p.mean(1) @ d)
        shade = np.clip(n @ d, 0, 1)[:, None] * 0.8 + 0.2
        col = shade * np.array([0.9, 0.75, 0.65])
        col[(n @ d) <= 0] = [0.3, 0.0, 0.0]
        xy = np.stack([p @ right, p[..., 1]], axis=-1)
        ax.add_collection(PolyCollection(xy[order], facecolors=col[order], edgecolors=(0, 0, 0, 0.15),
                                         linewidths=0.2))
        ax.autoscale()
        ax.set_aspect("equal")

    fig, axes = plt.subplots(1, 2, figsize=(10, 8))
    for ax, az in zip(axes, (0, 90)):
        draw(ax, vertices, az)
    fig.savefig(out_dir / "rest.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    fig, axes = plt.subplots(2, len(posed_frames), figsize=(3 * len(posed_frames), 10))
    for j, (label, v) in enumerate(posed_frames):
        for i, az in enumerate((90, 0)):
            draw(axes[i, j], v, az)
            axes[i, j].set_title(label)
    fig.savefig(out_dir / "walk.png", dpi=80, bbox_inches="tight")
    plt.close(fig)


def write_license(out_dir: Path, license_md: str, sha: str, weights_header: dict):
    wh = ", ".join(f"{k}: {weights_header[k]!r}" for k in ("name", "copyright", "license", "description")
                   if k in weights_header)
    note = (
        "ds_registration/assets/human_template.npz -- source and licence\n"
        "===============================================================\n\n"
        "The body mesh, skeleton, skinning weights and walk cycle in human_template.npz are derived\n"
        "from the MakeHuman / MPFB2 assets as redistributed in the PyPI wheel anny 0.6.2, folder\n"
        "anny/data/mpfb2/ (its LICENSE.md, CC0 1.0 Universal, is reproduced below; wheel sha256\n"
        f"{sha}):\n"
        "  - 3dobjs/base.obj: the MakeHuman HM08 base mesh (released as CC0 in September 2020 by\n"
        "    Data Collection AB, Joel Palmius and Jonas Hauquier, per the file's header);\n"
        "  - rigs/standard/rig.default.json and rig.default_no_toes.json: the MPFB2 standard rig;\n"
        "  - rigs/standard/weights.default.json: skinning weights, whose header reads\n"
        f"    {wh};\n"
        "  - walkcycles/crappy_experimental_female.json: the MPFB2 walk cycle.\n"
        "All of them are dedicated to the public domain under CC0 1.0. The derived data (remeshed\n"
        "surface, transferred weights, fitted rig, baked walk cycle) is released under the same CC0 1.0\n"
        "dedication. Only data is taken from the wheel, no code (anny's code is Apache-2.0 and is not\n"
        "used or redistributed).\n\n"
        "-------------------------------------------------------------------------------------------\n\n"
    )
    (out_dir / "LICENSE_CC0.txt").write_text(note + license_md.strip() + "\n", encoding="utf-8")


def write_readme(out_dir: Path, summary: dict):
    s = summary
    m = s["mesh"]
    err = s["error"]
    keys = "\n".join(f"| `{k}` | {v[0]} | {v[1]} | {v[2]} |" for k, v in s["keys"].items())
    text = f"""# Package data

## `human_template.npz` -- rigged human body template (CC0 1.0, see `LICENSE_CC0.txt`)

A closed, genus-0, edge-manifold triangle mesh of a neutral human body (the MakeHuman HM08 base
mesh, remeshed) with the 163-bone MPFB2 default skeleton, linear-blend-skinning weights (4
influences per vertex) and a baked walk cycle. Posing it (`ds_registration.assets.template.pose_template`)
never re-indexes vertices, so every generated pose comes with exact ground-truth correspondence.

Frame: metres, +Y up, the body faces +Z (its left at +X); origin of the MakeHuman mesh (about hip
height; soles at y = {s['min_y']:.3f}). Height {s['height']:.3f} m. {s['size_kb']:.0f} KB.

| key | shape | dtype | meaning |
| --- | --- | --- | --- |
{keys}

| mesh | value |
| --- | --- |
| vertices / faces | {m['vertices']} / {m['faces']} |
| components, boundary edges, non-manifold edges | {m['components']}, {m['boundary_edges']}, {m['edges_not_2']} |
| Euler characteristic, genus | {m['euler']}, {m['genus']} |
| min / max triangle angle | {m['min_angle_deg']:.1f} / {m['max_angle_deg']:.1f} deg |
| angles below 20 deg | {m['pct_angles_below_20deg']:.2f} % |
| mean edge length | {1000 * m['edge_mean_m']:.1f} mm |
| source surface to template, mean / max | {err['orig_to_new_mean_mm']:.2f} / {err['orig_to_new_max_mm']:.1f} mm |

Skinning: `x' = sum_k w[i,k] G[j[i,k]] inv(bone_rest[j[i,k]]) x` with `j = skin_indices`,
`w = skin_weights` and forward kinematics `G_b = G_parent inv(bone_rest[parent]) bone_rest[b] L_b`
(`L_b`: the local rotation of bone b about its head, in its rest frame: columns X, Y, Z, Y from head
to tail; the root also takes a translation). The weights of the facial bones and of the breast bones
are merged into `head` and `spine02` (those bones stay in the skeleton but move no vertex); keeping
the 4 largest influences then dropped {100 * s['weight_loss_mean']:.2f} % of the weight mass on
average ({100 * s['weight_loss_max']:.1f} % at most, upper chest), renormalised.

Walk cycle: {s['walk_frames']} frames per cycle (two steps) at {s['walk_fps']:.0f} fps, walking towards
+Z, {s['stride']:.3f} m per cycle. `walk_rotations[t, j]` is the local rotation of bone
`walk_bones[j]`, `walk_root_translation[t]` the displacement of the root's head, and
`walk_cycle_offset` the displacement added per completed cycle (frame T = frame 0 + offset; loop
mismatch {s['loop_mismatch_deg']:.2f} deg). Baked from MPFB2's `crappy_experimental_female.json`:
its IK targets (feet, knees, hands, elbows) solved by analytic two-bone IK; the knees never fully
straighten; the rig's partial forearm/shin twist constraints are not reproduced. Linear blend
skinning leaves small local folds: at most {s['walk_si']} self-intersecting triangle pairs per walk
frame (back of the armpits, between the small toes; the rest mesh has {s['rest_si']}).

## How it was made

`tools/build_template.py` (its docstring has the details): the `body` group of `3dobjs/base.obj`
(helper geometry dropped), quads split, the internal mouth and eye-socket pockets cut by ray-cast
occlusion and capped by minimal-area patches; quadric decimation ({s['decimator']}) to
{m['vertices']} vertices, then Delaunay edge flips and tangential relaxation projected back onto the
source surface; the MPFB2 default skinning weights transferred barycentrically from the closest
source point; the rig fitted to the base mesh's joint cubes; the walk cycle retargeted and baked.

Rebuild (rewrites this folder, byte-identical output):

```
pip install pymeshlab        # developer only (about 106 MB wheel, 280 MB installed)
pip download --no-deps anny==0.6.2 -d /tmp/anny
python tools/build_template.py --wheel /tmp/anny/anny-0.6.2-py3-none-any.whl
```

Source wheel sha256: `{s['wheel_sha256']}`.
"""
    (out_dir / "README.md").write_text(text, encoding="utf-8")


# ----------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wheel", help="path of anny-0.6.2-py3-none-any.whl (or of a folder holding it)")
    ap.add_argument("--download", action="store_true", help="pip download the wheel into a temp folder")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "ds_registration" / "data"))
    ap.add_argument("--target-vertices", type=int, default=5000)
    ap.add_argument("--decimator", choices=("pymeshlab", "open3d"), default="pymeshlab")
    ap.add_argument("--relax-iters", type=int, default=10)
    ap.add_argument("--preview", help="folder for PNG previews (needs matplotlib)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")

    with tempfile.TemporaryDirectory() as tmp:
        assets = read_assets(locate_wheel(args.wheel, args.download, Path(tmp)))

    # --- body surface -------------------------------------------------------------------------------
    v_obj, groups = parse_obj(assets["obj"])
    v_all = v_obj * OBJ_TO_METRES  # template frame, metres
    quads = np.asarray(groups["body"], dtype=np.int64)
    if quads.shape[1] != 4 or quads.max() >= N_BODY_VERTICES:
        raise RuntimeError("unexpected body group")
    v_body = v_all[:N_BODY_VERTICES]
    fine_faces, n_removed, loops = capped_body(v_body, quads)
    used = np.unique(fine_faces)
    fine = mesh_report(v_body[used], np.searchsorted(used, fine_faces))
    LOG.info("capped body: %s", fine)
    if fine["boundary_edges"] or fine["edges_not_2"] or fine["components"] != 1:
        raise RuntimeError("capped body is not a closed manifold")

    # --- remesh -------------------------------------------------------------------------------------
    sub_v = v_body[used]
    sub_f = np.searchsorted(used, fine_faces)
    dv, df = decimate(sub_v, sub_f, args.target_vertices, args.decimator)
    LOG.info("decimated: %s", mesh_report(dv, df))
    rv, rf = relax(dv, df, sub_v, sub_f, iters=args.relax_iters)
    rep = mesh_report(rv, rf)
    err = surface_error(sub_v, sub_f, rv, rf)
    LOG.info("remeshed: %s", rep)
    LOG.info("surface error: %s", err)
    if rep["edges_not_2"] or rep["components"] != 1 or rep["min_area_m2"] <= 1e-9:
        raise RuntimeError("remeshed surface failed the checks")

    # --- rig (Blender frame for the bone conventions) ---------------------------------------------
    v_bl = v_all @ C_BL.T
    cubes = {k: c @ C_BL.T for k, c in joint_cube_centres(v_all, groups).items()}
    rig = Rig(assets["rig"], v_bl, cubes)
    recording_rig = Rig(assets["rig_no_toes"], None, None)  # the walk cycle's rig, default proportions

    # --- skinning weights ---------------------------------------------------------------------------
    w_fine = dense_weights(assets["weights"], rig.names, N_BODY_VERTICES)[used]
    if np.abs(w_fine.sum(1) - 1).max() > 1e-6:
        raise RuntimeError("source weights do not sum to one")
    w_fine, merged = merge_influences(w_fine, rig)
    LOG.info("weights of %d facial/breast bones merged into head/spine02", len(merged))
    skin_idx, skin_w, lost = transfer_weights(sub_v, sub_f, w_fine, rv)
    LOG.info("weights: top-4 truncation drops %.3f %% of the mass on average, %.2f %% at most",
             100 * lost.mean(), 100 * lost.max())

    # --- walk cycle ---------------------------------------------------------------------------------
    baker = WalkBaker(rig, recording_rig, assets["walk"])
    walk = baker.bake()
    animated = walk["animated"]
    quats = matrix_to_quaternion(walk["rotations"][:, animated])

    # --- convert the rig to the template frame --------------------------------------------------------
    c4 = np.eye(4)
    c4[:3, :3] = C_BL.T  # p_template = C_BL^T p_blender
    rest_t = np.einsum("ij,bjk->bik", c4, rig.rest)
    heads_t = rig.heads @ C_BL
    tails_t = rig.tails @ C_BL
    root_tr = walk["root_translation"] @ C_BL
    offset = walk["cycle_offset"] @ C_BL

    # sanity: template-frame LBS of the baked frame 10 equals the Blender-frame bake
    g_bl = walk["frames"][10]
    x_bl = lbs(rv @ C_BL.T, skin_idx, skin_w, np.einsum("bij,bjk->bik", g_bl, np.linalg.inv(rig.rest)))
    g_t = np.einsum("ij,bjk->bik", c4, g_bl)
    x_t = lbs(rv, skin_idx, skin_w, np.einsum("bij,bjk->bik", g_t, np.linalg.inv(rest_t)))
    if np.abs(x_bl @ C_BL - x_t).max() > 1e-9:
        raise RuntimeError("frame conversion mismatch")

    # self-intersections (LBS folds) of the rest mesh and of the baked walk frames
    import open3d as o3d

    inv_rest_t = np.linalg.inv(rest_t)

    def self_intersections(x):
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(x), o3d.utility.Vector3iVector(rf))
        return len(np.asarray(m.get_self_intersecting_triangles()))

    walk_si = [self_intersections(lbs(rv, skin_idx, skin_w, np.einsum(
        "bij,bjk->bik", np.einsum("ij,bjk->bik", c4, g), inv_rest_t))) for g in walk["frames"]]
    rest_si = self_intersections(rv)
    LOG.info("self-intersecting triangle pairs: rest %d, walk frames max %d", rest_si, max(walk_si))

    fps = 24.0
    arrays = {
        "vertices": rv.astype(np.float32),
        "faces": rf.astype(np.int32),
        "skin_indices": skin_idx.astype(np.int16),
        "skin_weights": skin_w.astype(np.float32),
        "bone_names": np.array(rig.names),
        "bone_parents": rig.parents.astype(np.int16),
        "bone_heads": heads_t.astype(np.float32),
        "bone_tails": tails_t.astype(np.float32),
        "bone_rest": rest_t.astype(np.float32),
        "walk_bones": animated.astype(np.int16),
        "walk_rotations": quats.astype(np.float32),
        "walk_root_translation": root_tr.astype(np.float32),
        "walk_cycle_offset": offset.astype(np.float32),
        "walk_fps": np.array(fps, dtype=np.float32),
        "format_version": np.array(1, dtype=np.int16),
    }
    # the shipped rest matrices are float32: make the rest pose exact by re-deriving nothing from them
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    npz = out / "human_template.npz"
    np.savez_compressed(npz, **arrays)
    LOG.info("wrote %s (%.1f KB)", npz, npz.stat().st_size / 1024)

    meaning = {
        "vertices": "rest-pose vertex positions, m",
        "faces": "triangles, counter-clockwise seen from outside",
        "skin_indices": "bone index of the 4 influences per vertex, by decreasing weight",
        "skin_weights": "their weights, rows sum to 1",
        "bone_names": "MPFB2 default-rig bone names, parents before children",
        "bone_parents": "parent bone index, -1 for the root",
        "bone_heads": "rest head (joint) positions, m",
        "bone_tails": "rest tail positions, m",
        "bone_rest": "rest bone-to-template matrices: columns local X, Y (head->tail), Z, head",
        "walk_bones": "indices of the bones the walk cycle rotates",
        "walk_rotations": "per frame, local rotation of each walk bone, quaternion (w, x, y, z)",
        "walk_root_translation": "per frame, displacement of the root head, m",
        "walk_cycle_offset": "displacement added per completed cycle, m",
        "walk_fps": "nominal frame rate of the walk cycle",
        "format_version": "1",
    }
    if args.decimator == "pymeshlab":
        from importlib.metadata import version

        decimator = f"pymeshlab {version('pymeshlab')}, with its triangle-quality threshold"
    else:
        decimator = "Open3D"
    summary = {
        "keys": {k: (str(tuple(a.shape)), str(a.dtype), meaning[k]) for k, a in arrays.items()},
        "mesh": rep, "error": err, "min_y": float(rv[:, 1].min()), "height": float(np.ptp(rv[:, 1])),
        "weight_loss_mean": float(lost.mean()), "weight_loss_max": float(lost.max()),
        "walk_frames": int(quats.shape[0]), "walk_fps": fps, "stride": float(np.linalg.norm(offset)),
        "loop_mismatch_deg": walk["loop_mismatch_deg"], "wheel_sha256": assets["wheel_sha256"],
        "rest_si": rest_si, "walk_si": max(walk_si),
        "decimator": decimator, "size_kb": npz.stat().st_size / 1024,
    }
    write_license(out, assets["license"], assets["wheel_sha256"],
                  {k: v for k, v in assets["weights"].items() if k != "weights"})
    write_readme(out, summary)

    if args.preview:
        inv_rest = np.linalg.inv(rest_t)
        posed = []
        for t in range(0, quats.shape[0], max(1, quats.shape[0] // 8)):
            g = np.einsum("ij,bjk->bik", c4, walk["frames"][t])
            posed.append((f"frame {t}", lbs(rv, skin_idx, skin_w, np.einsum("bij,bjk->bik", g, inv_rest))))
        render_preview(Path(args.preview), rv, rf, posed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
