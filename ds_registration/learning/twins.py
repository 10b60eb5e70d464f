r"""Each training shape's left-right twins, found without labels: the shape registered onto its own mirror image.

Why. Humans and animals are bilaterally symmetric, so a left leg and a right leg have the same intrinsic geometry; only
the orientation of the surface tells them apart. SHOT is chiral (its local frame is right-handed), but the unsupervised
loss alone does not reward keeping that: on SMAL_r the trained features prefer a lateral point's mirror twin over its
true partner almost as often as not (docs/training.md, "Session 31"). The chirality term of training
(:func:`ds_registration.matching.loss.chirality_loss`) needs, for each shape :math:`X`, its mirror image
:math:`X^m` (:math:`x \mapsto (-x_1, x_2, x_3)`, faces rewound so that normals still point out) and the map
:math:`\sigma` that sends each vertex of :math:`X` to the vertex of :math:`X^m` *at the same place of the body*:
the orientation-preserving one. The identity :math:`v \mapsto v` is the orientation-reversing one — vertex :math:`v` of
:math:`X^m` sits on the other side of the body, where :math:`v`'s twin is.

How. :math:`\sigma` is the default call :func:`~ds_registration.matching.registration.registration_deep_shells`
from :math:`X` onto :math:`X^m` (its pose search and its orientation check reject the mirror-imaged map). Its
verdict is logged; its map is used all the same (the shapes are exact isometries, so the map is mostly right even
where the verdict hesitates; measured on SMAL_r: 21 of 32 shapes' twins within 0.05 √area of the ground truth's, the rest
with a pair of legs read the wrong way). The maps depend only on the shapes, the configuration and the weights, so a
resumed run reads them back from its folder (``twins.npz``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ds_registration.geometry.preprocess import PreparedShape, preprocess
from ds_registration.geometry.shape import mirror_image

logger = logging.getLogger(__name__)

__all__ = ["mirrored_shapes", "left_right_twins", "load_or_find_twins"]


def mirrored_shapes(shapes: Sequence[PreparedShape], config=None) -> list[PreparedShape]:
    """Each prepared shape's mirror image, prepared (its own SHOT; the same Laplacian), vertex for vertex."""
    out = []
    for p in shapes:
        m = preprocess(mirror_image(p.shape.vertices, p.shape.faces), config)
        if m.n_vertices != p.n_vertices:
            raise ValueError(f"the mirror image of a {p.n_vertices}-vertex shape was cleaned to {m.n_vertices} vertices")
        out.append(m)
    return out


def left_right_twins(shapes: Sequence[PreparedShape], mirrors: Sequence[PreparedShape], names: Sequence[str], config=None,
                     weights: Any = None, progress: bool = True) -> list[np.ndarray]:
    """For each shape, ``sigma[i]``: the vertex of its mirror image at the same place of the body as vertex ``i``
    (prepared indices of both), by the default call from the shape onto its mirror image."""
    from tqdm import tqdm

    from ds_registration.matching.registration import registration_deep_shells

    twins = []
    for p, m, name in tqdm(list(zip(shapes, mirrors, names)), desc="left-right twins", unit="shape", disable=not progress):
        result = registration_deep_shells(p, m, config=config, weights=weights)
        if not result.quality.ok:
            logger.info("%s onto its mirror image: the verdict did not pass (%s); its map is used all the same",
                        name, "; ".join(result.quality.reasons))
        to_prepared = np.full(len(m.input_vertices), -1, dtype=np.int64)
        to_prepared[np.asarray(m.report.vertex_map)] = np.arange(m.n_vertices)
        twin = to_prepared[np.asarray(result.source_to_target)[np.asarray(p.report.vertex_map)]]
        if (twin < 0).any():
            raise ValueError(f"{name}: its map onto the mirror image reaches vertices the cleaning dropped")
        twins.append(twin)
    return twins


def load_or_find_twins(path: "str | os.PathLike", shapes: Sequence[PreparedShape], mirrors: Sequence[PreparedShape],
                       names: Sequence[str], config=None, weights: Any = None, progress: bool = True) -> list[np.ndarray]:
    """The twins in ``path`` (``.npz``) when they are for these ``names`` and sizes; else :func:`left_right_twins`,
    written to ``path``."""
    path = Path(path)
    if path.is_file():
        with np.load(path, allow_pickle=False) as blob:
            stored = [str(n) for n in blob["names"]]
            twins = [blob[f"twin_{i}"] for i in range(len(stored))]
        if stored == list(names) and all(len(t) == p.n_vertices for t, p in zip(twins, shapes)):
            return twins
        logger.warning("%s holds the twins of other shapes; finding them again", path)
    twins = left_right_twins(shapes, mirrors, names, config, weights, progress)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez_compressed(tmp, names=np.array(list(names)), **{f"twin_{i}": t for i, t in enumerate(twins)})
    os.replace(tmp, path)
    return twins
