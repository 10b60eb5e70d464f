r"""One pose for every training shape: the rotation that brings each shape onto a reference shape, found by the matcher.

Why. The unsupervised loss (the OT-shells energy, :mod:`ds_registration.matching.loss`) compares the deformed source
with the target *in space* as well as spectrally, so a training pair whose shapes face opposite ways rewards features
that match front to back and left to right. FAUST_r and SCAPE come aligned; SMAL_r does not — measured with its ground
truth, 17 of 40 random pairs are turned 127–179° apart — and a user's scans never are. At test time the matcher aligns
the pair first (the pose search of :mod:`ds_registration.matching.global_stage`), so training should see aligned pairs
too (docs/training.md, "Session 29").

How. Each shape :math:`X_i` is registered onto the reference :math:`X_r` with the default call
(:func:`~ds_registration.matching.registration.registration_deep_shells`: the pose search, the repairs), and its pose
is the least-squares rotation of its vertices onto their images (Kabsch 1976),

.. math:: R_i = \arg\min_{R \in SO(3)} \sum_v \lVert R\,(x_v - \bar x) - (y_{\pi(v)} - \bar y) \rVert^2 ,

which a wrongly matched limb or a twin-leg exchange barely moves (the body's bulk decides it). Training then turns
shape :math:`i` by :math:`R_i` before any augmentation. The poses depend only on the shapes, the configuration and
the weights of the alignment, so a resumed run reads them back from its folder (``poses.json``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ds_registration.geometry.preprocess import PreparedShape
from ds_registration.geometry.rigid import rotation_angle_deg, weighted_kabsch

logger = logging.getLogger(__name__)

__all__ = ["TrainingPoses", "common_poses", "load_or_align_poses"]

POSES_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class TrainingPoses:
    """Per shape the rotation onto the reference's frame (``rotations[i] @ v``), the reference's index, and whether the
    verdict passed the registration each rotation came from (a failed verdict is logged; its rotation is still used)."""

    names: list
    rotations: list
    reference: int
    ok: list

    def to_json(self) -> dict:
        return {"format": POSES_FORMAT, "names": list(self.names), "reference": int(self.reference),
                "rotations": [np.asarray(r).tolist() for r in self.rotations], "ok": [bool(o) for o in self.ok],
                "angles_deg": [round(rotation_angle_deg(np.asarray(r)), 2) for r in self.rotations]}

    @classmethod
    def from_json(cls, blob: dict) -> "TrainingPoses":
        if blob.get("format") != POSES_FORMAT:
            raise ValueError(f"poses of another format ({blob.get('format')!r}, expected {POSES_FORMAT})")
        rotations = [np.asarray(r, dtype=np.float64) for r in blob["rotations"]]
        if any(r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) for r in rotations):
            raise ValueError("poses: every rotation must be an orthonormal 3x3 matrix")
        return cls(names=list(blob["names"]), rotations=rotations, reference=int(blob["reference"]), ok=list(blob["ok"]))


def common_poses(shapes: Sequence[PreparedShape], names: Sequence[str], config=None, weights: Any = None,
                 reference: int = 0, progress: bool = True) -> TrainingPoses:
    """Register every shape onto ``shapes[reference]`` (the default call with ``weights``; ``None``: the untrained
    features, which assume nothing about the category) and return each shape's rotation onto the reference's frame."""
    from tqdm import tqdm

    from ds_registration.matching.registration import registration_deep_shells

    if len(shapes) != len(names):
        raise ValueError(f"{len(shapes)} shapes but {len(names)} names")
    if not 0 <= reference < len(shapes):
        raise ValueError(f"reference {reference} is not one of the {len(shapes)} shapes")
    target = shapes[reference]
    target_vertices = np.asarray(target.input_vertices, dtype=np.float64)
    rotations, ok = [], []
    for i in tqdm(range(len(shapes)), desc="aligning training shapes", unit="shape", disable=not progress):
        if i == reference:
            rotations.append(np.eye(3))
            ok.append(True)
            continue
        result = registration_deep_shells(shapes[i], target, config=config, weights=weights)
        source_vertices = np.asarray(shapes[i].input_vertices, dtype=np.float64)
        pairs = result.correspondence_set
        rotation, _ = weighted_kabsch(source_vertices[pairs[:, 0]], target_vertices[pairs[:, 1]], np.ones(len(pairs)))
        rotations.append(rotation)
        ok.append(bool(result.quality.ok))
        if not result.quality.ok:
            logger.warning("aligning %s onto %s: the verdict did not pass (%s); its pose is used all the same",
                           names[i], names[reference], "; ".join(result.quality.reasons))
    return TrainingPoses(names=list(names), rotations=rotations, reference=reference, ok=ok)


def load_or_align_poses(path: "str | os.PathLike", shapes: Sequence[PreparedShape], names: Sequence[str], config=None,
                        weights: Any = None, progress: bool = True) -> TrainingPoses:
    """The poses in ``path`` when they are for these ``names``; else :func:`common_poses`, written to ``path``."""
    path = Path(path)
    if path.is_file():
        poses = TrainingPoses.from_json(json.loads(path.read_text(encoding="utf-8")))
        if poses.names == list(names):
            return poses
        logger.warning("%s holds the poses of other shapes; aligning again", path)
    poses = common_poses(shapes, names, config, weights, progress=progress)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(poses.to_json(), indent=1), encoding="utf-8")
    os.replace(tmp, path)
    return poses
