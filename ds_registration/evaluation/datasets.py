r"""Benchmark shape collections: where the data lives and how its ground truth is read.

:class:`FaustR` (FAUST remeshed to about 5k vertices, Ren et al. 2018) and :class:`ScapeRemeshed`
(SCAPE remeshed here, with the ground truth carried through). The data is
**not** shipped with the package (the MPI-FAUST licence forbids redistribution): it is looked up at
run time by :func:`data_root`, and code that needs it should test :func:`faust_r_available` first.

The evaluation command (``ds-registration evaluate``, :mod:`ds_registration.evaluation.benchmark`) sees
them through :class:`EvaluationDataset` (:func:`evaluation_dataset`): ``faust_r``, ``scape`` and the
``*_anisotropic`` variants whose pair sources are unevenly re-sampled, the ``*_decimated`` variants whose every shape is
re-triangulated by another family of remeshers (Loop subdivision, then quadric edge collapse), and the ``*_graded``
variants whose every shape is re-triangulated with a density graded across the body; each has a documented fixed list
of 24 test pairs (:func:`faust_r_test_pairs`, :func:`scape_test_pairs`). Everything derived from this
data (remeshed shapes, maps, errors, figures) is research-only: keep it out of the repository.

Layout expected under ``<root>/FAUST_r`` (as in ``shared/data/FAUST_r/SOURCE.md``)::

    off/tr_reg_XXX.off       ASCII OFF, 4996-5004 vertices, XXX = 000..099
    corres/tr_reg_XXX.vts    5000 lines of 1-based vertex indices into that shape

Line :math:`k` of every ``.vts`` is the same point of the FAUST template, so the ground truth of an
ordered pair :math:`(A, B)` is :math:`A[\mathrm{gt}_A[k]] \leftrightarrow B[\mathrm{gt}_B[k]]`,
:math:`k = 0 \dots 4999` (0-based after :meth:`FaustR.gt`). Shape ``i`` shows subject ``i // 10`` in
pose ``i % 10``; shapes 000-079 are the usual training split and 080-099 the test split.

References
----------
.. [1] Bogo, Romero, Loper, Black, "FAUST: Dataset and evaluation for 3D mesh registration", CVPR 2014.
.. [2] Ren, Poulenard, Wonka, Ovsjanikov, "Continuous and orientation-preserving correspondences via
   functional maps", SIGGRAPH Asia 2018 (the ~5k-vertex remeshing and the ``.vts`` files).
"""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path

import numpy as np

from ds_registration.geometry.io import read_mesh

logger = logging.getLogger(__name__)

__all__ = [
    "SCAN_PAIRS",
    "posed_scan_pairs",
    "DATA_ENV",
    "data_root",
    "faust_r_available",
    "FaustR",
    "FAUST_R_TEST_IDS",
    "FAUST_R_TRAIN_IDS",
    "faust_r_test_pairs",
    "faust_r_all_test_pairs",
    "faust_r_pair_kind",
    "ScapeRemeshed",
    "SCAPE_TRAIN_IDS",
    "SCAPE_TEST_IDS",
    "scape_test_pairs",
    "scape_all_test_pairs",
    "EvaluationDataset",
    "FaustREvaluation",
    "ScapeEvaluation",
    "EVALUATION_DATASETS",
    "evaluation_dataset",
    "FolderCollection",
    "FolderEvaluation",
]

DATA_ENV = "DS_REGISTRATION_DATA"
FAUST_R_TRAIN_IDS: tuple[int, ...] = tuple(range(0, 80))
FAUST_R_TEST_IDS: tuple[int, ...] = tuple(range(80, 100))
_FAUST_R_N_GT = 5000


def _candidate_roots(explicit: "str | os.PathLike | None") -> list[tuple[str, Path]]:
    if explicit is not None:
        return [("explicit argument", Path(explicit).expanduser())]
    out = []
    env = os.environ.get(DATA_ENV)
    if env:
        out.append((f"${DATA_ENV}", Path(env).expanduser()))
    out.append(("beside the repository", Path(__file__).resolve().parents[2] / "shared" / "data"))
    out.append(("relative to the working directory", Path.cwd() / ".." / "shared" / "data"))
    return out


def data_root(explicit: "str | os.PathLike | None" = None) -> Path:
    """The folder that holds the benchmark data sets (``FAUST_r/``, ...).

    Looked up in this order, the first existing folder wins:

    1. ``explicit`` (when given, it is the only place tried);
    2. the environment variable ``$DS_REGISTRATION_DATA``;
    3. ``<repository>/../shared/data`` (next to the source checkout);
    4. ``./../shared/data`` relative to the current working directory.

    Raises
    ------
    FileNotFoundError
        Naming every place tried and the environment variable to set.
    """
    tried = _candidate_roots(explicit)
    for label, path in tried:
        if path.is_dir():
            return path.resolve()
        if label.startswith("$"):
            logger.warning("$%s=%s is not a folder; trying the default places", DATA_ENV, path)
    places = "; ".join(f"{path} ({label})" for label, path in tried)
    raise FileNotFoundError(
        f"no benchmark data folder found; tried: {places}. Pass the folder explicitly "
        f"(e.g. --data-root DIR) or set ${DATA_ENV}."
    )


def _faust_r_dir(root: "str | os.PathLike | None") -> Path:
    base = data_root(root)
    # Accept both the data root and the FAUST_r folder itself.
    for cand in (base / "FAUST_r", base):
        if (cand / "off").is_dir() and (cand / "corres").is_dir():
            return cand
    raise FileNotFoundError(f"{base}: no FAUST_r/off and FAUST_r/corres folders inside")


def faust_r_available(root: "str | os.PathLike | None" = None) -> bool:
    """Whether FAUST_r (all 20 test shapes with their ``.vts``) can be found; never raises."""
    try:
        folder = _faust_r_dir(root)
    except FileNotFoundError:
        return False
    return all(
        (folder / "off" / f"tr_reg_{i:03d}.off").is_file() and (folder / "corres" / f"tr_reg_{i:03d}.vts").is_file()
        for i in FAUST_R_TEST_IDS
    )


def faust_r_pair_kind(source: int, target: int) -> str:
    """``"intra"`` when both shapes show the same subject (``i // 10``), else ``"inter"``."""
    return "intra" if source // 10 == target // 10 else "inter"


def faust_r_test_pairs(limit: int | None = None) -> list[tuple[int, int]]:
    r"""The fixed benchmark list: 24 ordered (source, target) pairs of FAUST_r test shapes.

    The test split has subject 8 (shapes 080-089) and subject 9 (090-099) in poses 0-9. For
    :math:`p = 0, \dots, 5` the list holds, in this order, the four pairs

    ====================  ======================  =================================
    ``(80 + p, 84 + p)``  intra-subject, subj. 8   pose :math:`p \to p + 4`
    ``(90 + p, 94 + p)``  intra-subject, subj. 9   pose :math:`p \to p + 4`
    ``(80 + p, 99 - p)``  inter-subject, 8 → 9     pose :math:`p \to 9 - p`
    ``(90 + p, 89 - p)``  inter-subject, 9 → 8     pose :math:`p \to 9 - p`
    ====================  ======================  =================================

    so 12 intra- and 12 inter-subject pairs, every one of the 20 test shapes used, no pair repeated
    and no two pairs in the same pose. Any prefix (``limit``) is balanced: ``limit=4`` gives one pair
    of each kind. Deterministic by construction (no random draw); the full protocol of
    GeomFmaps / Deep Shells uses all 380 ordered pairs (:func:`faust_r_all_test_pairs`).

    Parameters
    ----------
    limit : int, optional
        Keep the first ``limit`` pairs.
    """
    pairs: list[tuple[int, int]] = []
    for p in range(6):
        pairs += [(80 + p, 84 + p), (90 + p, 94 + p), (80 + p, 99 - p), (90 + p, 89 - p)]
    return _first(pairs, limit)


def faust_r_all_test_pairs() -> list[tuple[int, int]]:
    """All 20 × 19 = 380 ordered pairs ``(i, j)``, ``i != j``, of test shapes, in lexicographic order."""
    return _ordered_pairs(FAUST_R_TEST_IDS)


def _first(pairs: list[tuple[int, int]], limit: int | None) -> list[tuple[int, int]]:
    if limit is None:
        return pairs
    if limit < 0:
        raise ValueError(f"limit must be >= 0, got {limit}")
    return pairs[:limit]


def _ordered_pairs(ids) -> list[tuple[int, int]]:
    return [(i, j) for i in ids for j in ids if i != j]


class FaustR:
    """FAUST remeshed (~5k vertices) with its template ground truth.

    Parameters
    ----------
    root : path, optional
        The data root (holding ``FAUST_r/``) or the ``FAUST_r`` folder itself; default
        :func:`data_root`. Raises :class:`FileNotFoundError` when it cannot be found.

    Examples
    --------
    >>> ds = FaustR()                                    # doctest: +SKIP
    >>> (va, fa), (vb, fb) = ds.shape(80), ds.shape(84)  # doctest: +SKIP
    >>> ga, gb = ds.gt(80), ds.gt(84)                    # va[ga[k]] <-> vb[gb[k]]
    """

    train_ids = FAUST_R_TRAIN_IDS
    test_ids = FAUST_R_TEST_IDS
    test_pairs = staticmethod(faust_r_test_pairs)
    all_test_pairs = staticmethod(faust_r_all_test_pairs)
    pair_kind = staticmethod(faust_r_pair_kind)

    def __init__(self, root: "str | os.PathLike | None" = None):
        self.root = _faust_r_dir(root)

    def __repr__(self) -> str:
        return f"FaustR(root={str(self.root)!r})"

    @staticmethod
    def name(i: int) -> str:
        if not 0 <= int(i) <= 99:
            raise IndexError(f"FAUST_r shape ids are 0..99, got {i}")
        return f"tr_reg_{int(i):03d}"

    def mesh_path(self, i: int) -> Path:
        return self.root / "off" / f"{self.name(i)}.off"

    def gt_path(self, i: int) -> Path:
        return self.root / "corres" / f"{self.name(i)}.vts"

    @functools.lru_cache(maxsize=64)
    def shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(V (n, 3) float64, F (m, 3) int64)`` of shape ``i``, in file order (read-only arrays)."""
        vertices, faces = read_mesh(self.mesh_path(i))
        vertices.setflags(write=False)
        faces.setflags(write=False)
        return vertices, faces

    def gt_sym_path(self, i: int) -> Path:
        return self.root / "corres" / f"{self.name(i)}.sym.vts"

    @functools.lru_cache(maxsize=128)
    def gt(self, i: int) -> np.ndarray:
        """(5000,) int64, 0-based vertex of shape ``i`` at each template point (read-only)."""
        return _read_vts(self.gt_path(i))

    @functools.lru_cache(maxsize=1)
    def template_points(self) -> np.ndarray:
        """(5000,) int64, 0-based vertex of the 6890-vertex FAUST template (SMPL) at each ground-truth point
        (``sampleID.vts``): the ground truth of a shape in the original FAUST meshing, whose vertex i is template
        vertex i (read-only)."""
        return _read_vts(self.root / "corres" / "sampleID.vts")

    @functools.lru_cache(maxsize=128)
    def gt_sym(self, i: int) -> np.ndarray:
        """(5000,) int64, like :meth:`gt` but at the left-right mirrored template point (``.sym.vts``).

        A map that matches ``gt(A)`` to ``gt_sym(B)`` is the intrinsic-symmetry flip of the true one;
        a low error against it flags a flipped (not a wrong) correspondence.
        """
        return _read_vts(self.gt_sym_path(i))


def _read_vts(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        idx = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as exc:
        raise ValueError(f"{path}: not a list of integer vertex indices: {exc}") from exc
    if idx.shape != (_FAUST_R_N_GT,):
        raise ValueError(f"{path}: expected {_FAUST_R_N_GT} indices, found {idx.shape[0]}")
    if idx.min() < 1:
        raise ValueError(f"{path}: indices are 1-based, found {idx.min()}")
    idx = idx - 1
    idx.setflags(write=False)
    return idx


SCAPE_TRAIN_IDS: tuple[int, ...] = tuple(range(0, 51))
SCAPE_TEST_IDS: tuple[int, ...] = tuple(range(52, 72))


def scape_test_pairs(limit: int | None = None) -> list[tuple[int, int]]:
    r"""The fixed SCAPE list: 24 ordered (source, target) pairs of the test shapes mesh052–071.

    With :math:`s_j = 52 + j` (:math:`j = 0 \dots 19`, the 20 test shapes in order), the list is

    ====================================  ======================================================
    :math:`(s_j,\ s_{(j + 7) \bmod 20})`   :math:`j = 0 \dots 19`: 20 pairs, one cycle through all
    :math:`(s_j,\ s_{j + 10})`             :math:`j = 0 \dots 3`: 4 pairs, mesh052→062 … 055→065
    ====================================  ======================================================

    so every test shape is the source of one or two pairs and the target of one or two (each exactly
    once within the first 20), no pair repeats and none is the reverse of another (offsets 7 and 10,
    never 13). SCAPE shows one actor, so there is no intra/inter-subject split. Deterministic by
    construction; the full protocol uses all 380 ordered pairs (:func:`scape_all_test_pairs`).

    Parameters
    ----------
    limit : int, optional
        Keep the first ``limit`` pairs.
    """
    ids = SCAPE_TEST_IDS
    pairs = [(ids[j], ids[(j + 7) % 20]) for j in range(20)] + [(ids[j], ids[j + 10]) for j in range(4)]
    return _first(pairs, limit)


def scape_all_test_pairs() -> list[tuple[int, int]]:
    """All 20 × 19 = 380 ordered pairs ``(i, j)``, ``i != j``, of SCAPE test shapes, in lexicographic order."""
    return _ordered_pairs(SCAPE_TEST_IDS)


class ScapeRemeshed:
    """SCAPE (71 poses, 12,500 vertices, one template) remeshed by this project to ~5k vertices per shape.

    SCAPE_r itself could not be obtained (see ``SCAPE_original/SOURCE.md``), so each original mesh is
    remeshed on its own with :func:`ds_registration.geometry.remesh.remesh` — independent triangulations, as in
    SCAPE_r — and the ground truth is carried through: the originals share vertex ids, so template point
    ``k`` is original vertex ``template_ids[k]`` (5000 farthest-point samples of mesh000), and on a
    remeshed shape it is the remeshed vertex :func:`~ds_registration.geometry.remesh.transfer_map` gives for that
    original vertex. Remeshed shapes are cached under ``cache_dir`` (derived research data: never
    commit or ship it). Split: train mesh000–050, test mesh052–071 (mesh051 does not exist).
    """

    train_ids = SCAPE_TRAIN_IDS
    test_ids = SCAPE_TEST_IDS
    test_pairs = staticmethod(scape_test_pairs)
    all_test_pairs = staticmethod(scape_all_test_pairs)

    def __init__(self, root: "str | os.PathLike | None" = None, cache_dir: "str | os.PathLike | None" = None,
                 target_vertices: int = 5000, n_gt: int = 5000):
        base = data_root(root) if root is None or not (Path(root) / "off_gz").is_dir() else Path(root).parent
        self.root = base / "SCAPE_original" if (base / "SCAPE_original").is_dir() else base
        if not (self.root / "off_gz").is_dir():
            raise FileNotFoundError(f"{self.root}: no SCAPE_original/off_gz folder")
        if cache_dir is None:
            from ds_registration.config import CacheConfig

            cache_dir = CacheConfig().resolved_directory() / "scape_remeshed"
        self.cache_dir = Path(cache_dir)
        self.target_vertices = int(target_vertices)
        self.n_gt = int(n_gt)

    def original(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The original 12,500-vertex mesh ``i`` (vertex ids shared by all poses)."""
        if int(i) == 51 or not 0 <= int(i) <= 71:
            raise IndexError(f"SCAPE shape ids are 0..71 without 51, got {i}")
        return read_mesh(self.root / "off_gz" / f"mesh{int(i):03d}.off.gz")

    @functools.cached_property
    def template_ids(self) -> np.ndarray:
        from ds_registration.geometry.sampling import farthest_point_sampling

        return farthest_point_sampling(self.original(0)[0], self.n_gt, seed=0)

    @functools.lru_cache(maxsize=32)
    def _remeshed(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from ds_registration.geometry.remesh import remesh, transfer_map

        path = self.cache_dir / f"mesh{int(i):03d}_{self.target_vertices}.npz"
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as data:
                    return data["vertices"], data["faces"], data["original_to_remeshed"]
            except Exception as exc:  # a damaged cache entry is recomputed
                logger.warning("SCAPE cache file %s unusable (%s); recomputing", path, exc)
        v, f = self.original(i)
        rv, rf = remesh(v, f, self.target_vertices, seed=0)
        back = transfer_map(v, rv, rf)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, vertices=rv, faces=rf, original_to_remeshed=back)
        os.replace(tmp, path)
        return rv, rf, back

    def shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(V, F)`` of remeshed shape ``i`` (~``target_vertices`` vertices)."""
        v, f, _ = self._remeshed(int(i))
        return v, f

    def gt(self, i: int) -> np.ndarray:
        """(n_gt,) int64: the remeshed vertex of shape ``i`` at each template point."""
        return np.asarray(self._remeshed(int(i))[2][self.template_ids], dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# evaluation datasets: what the benchmark (ds-registration evaluate) needs of a collection
# ----------------------------------------------------------------------------------------------
class EvaluationDataset:
    r"""Base of the evaluation datasets: the protocol :mod:`ds_registration.evaluation.benchmark` uses.

    ``name``
        The dataset's name (``faust_r``, ``scape``, ``faust_r_anisotropic``, ``scape_anisotropic``, ``faust_r_graded``,
        ``scape_graded``, ``faust_r_decimated``, ``scape_decimated``, ``scape_original`` (the published 12,500-vertex
        meshes), and each of them with ``_rotated``: every source turned by a uniformly random rotation, seeded by its id);
        ``faust_r_mirrored[_rotated]``: every target reflected (:func:`~ds_registration.geometry.shape.mirror_image`).
    ``shape(i) -> (V, F)``
        Shape ``i`` as a target: the plain shape, or for the ``*_graded`` variants another triangulation of it whose
        density varies smoothly across the body (:func:`ds_registration.evaluation.synthetic.graded_remesh`, seeded by
        ``i``; 5000–7000 vertices), or for the ``*_decimated`` variants by an edge collapser
        (:func:`ds_registration.evaluation.synthetic.decimated_remesh`, 5000 vertices, density following curvature):
        every shape, source or target, is re-sampled on its own, and :meth:`gt` follows it.
        For the ``*_mirrored`` variants the target is reflected in a plane, faces rewound: a mirrored body is a body,
        whose left side is where the original's right side was.
    ``source_shape(i) -> (V, F)``
        Shape ``i`` as a source: the target shape (not mirrored), or for the ``*_anisotropic`` variants
        ``refine_region(V, F, rounds=1)`` (:func:`ds_registration.evaluation.synthetic.refine_region`: the faces on
        the +x half subdivided 1→4, same surface, ~2.5× the vertices). Original vertices keep their
        indices, so :meth:`gt` holds for both.
    ``gt(i)``
        (K,) int64: the vertex of shape ``i`` at each template point, so a pair's ground truth is
        ``source[gt(a)[k]] <-> target[gt(b)[k]]``.
    ``test_pairs(n=None)``
        ``None``: the dataset's fixed subset of 24 ordered test pairs; an int ``n``: the first ``n`` of
        that list, continued past it by the remaining ordered pairs in lexicographic order; ``"all"``:
        every ordered pair of distinct test shapes (380 for both collections).
    ``pair_kind(a, b)``
        ``"intra"`` / ``"inter"`` subject where that means something (FAUST_r), else ``None``.
    ``gt_sym(i)`` (optional: ``has_gt_sym``)
        Like :meth:`gt` at the left-right mirrored template point.
    ``target_gt(i)``, ``target_gt_sym(i)``
        The ground truth on shape ``i`` as a target: :meth:`gt` and :meth:`gt_sym`, exchanged for the ``*_mirrored``
        variants — the right map onto a mirror image keeps orientation (the source's left hand onto the hand that is a
        left hand on the mirrored body: ``gt_sym``), and the map to ``gt`` is the mirrored one.

    Construction is cheap and never reads data: the underlying collection is opened on first use
    (:attr:`base`; a missing data folder then raises :class:`FileNotFoundError`), and refined sources
    are built on first request and kept in memory.
    """

    base_name: str = ""
    test_ids: tuple[int, ...] = ()
    has_gt_sym: bool = False

    def __init__(self, root: "str | os.PathLike | None" = None, anisotropic: bool = False, rotated: bool = False,
                 graded: bool = False, decimated: bool = False, mirrored: bool = False):
        if sum((bool(anisotropic), bool(graded), bool(decimated))) > 1:
            raise ValueError("a dataset is at most one of anisotropic (sources refined on one half), graded or decimated "
                             "(every shape re-sampled)")
        if mirrored and not self.has_gt_sym:
            raise ValueError(f"a mirrored target is scored against the left-right symmetric ground truth (.sym.vts), "
                             f"which {self.base_name} does not have")
        self.mirrored = bool(mirrored)
        self._root = root
        self.anisotropic = bool(anisotropic)
        self.rotated = bool(rotated)
        self.graded = bool(graded)
        self.decimated = bool(decimated)
        self.name = (self.base_name + ("_anisotropic" if self.anisotropic else "") + ("_graded" if self.graded else "")
                     + ("_decimated" if self.decimated else "") + ("_mirrored" if self.mirrored else "")
                     + ("_rotated" if self.rotated else ""))
        self._sources: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._mirrored: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._resampled: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(root={self._root!r}, anisotropic={self.anisotropic}, rotated={self.rotated}, "
                f"graded={self.graded}, decimated={self.decimated}, mirrored={self.mirrored})")

    def _open(self):
        raise NotImplementedError

    @functools.cached_property
    def base(self):
        """The underlying :class:`FaustR` / :class:`ScapeRemeshed` (opened on first use)."""
        return self._open()

    @property
    def root(self) -> Path:
        """The collection's folder (what the constructor accepts back as ``root``)."""
        return Path(self.base.root)

    @property
    def _retriangulated(self) -> bool:
        """Every shape, source or target, is served re-triangulated on its own (graded or decimated)."""
        return self.graded or self.decimated

    def shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if not self.mirrored:
            return self._served_shape(i)
        if int(i) not in self._mirrored:
            from ds_registration.geometry.shape import mirror_image

            v, f = mirror_image(*self._served_shape(i))
            for a in (v, f):
                a.setflags(write=False)
            self._mirrored[int(i)] = (v, f)
        return self._mirrored[int(i)]

    def _served_shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape ``i`` before any mirroring (the source's geometry)."""
        if self._retriangulated:
            return self._resampled_shape(int(i))[:2]
        return self.base.shape(int(i))

    def _resampled_shape(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Shape ``i`` re-triangulated — by :func:`~ds_registration.evaluation.synthetic.graded_remesh` (seeded by
        ``i``) or :func:`~ds_registration.evaluation.synthetic.decimated_remesh` — and the new vertex standing for each
        original vertex."""
        if i not in self._resampled:
            from ds_registration.evaluation.synthetic import decimated_remesh, graded_remesh
            from ds_registration.geometry.remesh import transfer_map

            v, f = (np.asarray(a) for a in self.base.shape(i))
            gv, gf = graded_remesh(v, f, seed=GRADED_SEED + i) if self.graded else decimated_remesh(v, f)
            for a in (gv, gf):
                a.setflags(write=False)
            self._resampled[i] = (gv, gf, transfer_map(v, gv, gf))
        return self._resampled[i]

    def _carry(self, i: int, original_ids: np.ndarray) -> np.ndarray:
        """Vertex ids of the original shape ``i`` as ids of the shape this dataset serves."""
        return self._resampled_shape(int(i))[2][original_ids] if self._retriangulated else original_ids

    def source_shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if not (self.anisotropic or self.rotated):
            return self._served_shape(i)
        if int(i) not in self._sources:
            v, f = self._served_shape(i)
            if self.anisotropic:
                from ds_registration.evaluation.synthetic import refine_region

                v, f = refine_region(v, f, rounds=1)
            if self.rotated:
                from ds_registration.evaluation.synthetic import random_rotation

                v = np.asarray(v, dtype=np.float64) @ random_rotation(ROTATION_SEED + int(i)).T
            v, f = np.ascontiguousarray(v), np.ascontiguousarray(f)
            v.setflags(write=False)
            f.setflags(write=False)
            self._sources[int(i)] = (v, f)
        return self._sources[int(i)]

    def gt(self, i: int) -> np.ndarray:
        return self._carry(i, self.base.gt(int(i)))

    def target_gt(self, i: int) -> np.ndarray:
        return self.gt_sym(i) if self.mirrored else self.gt(i)

    def target_gt_sym(self, i: int) -> np.ndarray:
        return self.gt(i) if self.mirrored else self.gt_sym(i)

    def fixed_pairs(self) -> list[tuple[int, int]]:
        raise NotImplementedError

    def all_pairs(self) -> list[tuple[int, int]]:
        return _ordered_pairs(self.test_ids)

    def test_pairs(self, n: "int | str | None" = None) -> list[tuple[int, int]]:
        fixed = self.fixed_pairs()
        if n is None:
            return fixed
        if isinstance(n, str):
            if n.strip().lower() == "all":
                return self.all_pairs()
            try:
                n = int(n)
            except ValueError:
                raise ValueError(f"pairs must be a count or 'all', got {n!r}") from None
        if n < 0:
            raise ValueError(f"pairs must be >= 0, got {n}")
        if n <= len(fixed):
            return fixed[:n]
        chosen = set(fixed)
        return (fixed + [p for p in self.all_pairs() if p not in chosen])[:n]

    def pair_kind(self, source: int, target: int) -> str | None:
        return None


class FaustREvaluation(EvaluationDataset):
    """FAUST_r test shapes 080–099; fixed pairs :func:`faust_r_test_pairs`; intra/inter subject."""

    base_name = "faust_r"
    test_ids = FAUST_R_TEST_IDS
    has_gt_sym = True

    def _open(self):
        return FaustR(self._root)

    def fixed_pairs(self):
        return faust_r_test_pairs()

    def pair_kind(self, source, target):
        return faust_r_pair_kind(source, target)

    def gt_sym(self, i: int) -> np.ndarray:
        return self._carry(i, self.base.gt_sym(int(i)))


class ScapeEvaluation(EvaluationDataset):
    """SCAPE remeshed (:class:`ScapeRemeshed`) test shapes 052–071; fixed pairs :func:`scape_test_pairs`."""

    base_name = "scape"
    test_ids = SCAPE_TEST_IDS

    def _open(self):
        return ScapeRemeshed(self._root)

    def fixed_pairs(self):
        return scape_test_pairs()


class ScapeOriginal(ScapeRemeshed):
    """The SCAPE meshes as published (12,500 vertices, vertex ids shared by every pose), with the remeshed collection's
    template points (:attr:`ScapeRemeshed.template_ids`) as ground truth: what a user who passes the meshes as they are
    registers."""

    def shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.original(int(i))

    def gt(self, i: int) -> np.ndarray:
        return np.asarray(self.template_ids, dtype=np.int64)


class ScapeOriginalEvaluation(ScapeEvaluation):
    """SCAPE test shapes 052–071 at their published resolution (:class:`ScapeOriginal`); fixed pairs :func:`scape_test_pairs`."""

    base_name = "scape_original"

    def _open(self):
        return ScapeOriginal(self._root)


class FolderCollection:
    """Any folder of shapes with ``.vts`` ground truth (:mod:`ds_registration.learning.folder`): shape ``i`` is the
    ``i``-th file by name; its ground truth ``<gt>/<name>.vts`` (default: ``corres/`` in or beside the folder)."""

    def __init__(self, root: "str | os.PathLike | None", gt: "str | os.PathLike | None" = None):
        from ds_registration.learning.folder import find_gt_folder, find_shapes, shape_name

        if root is None:
            raise ValueError("--dataset folder needs the folder of shapes: pass it as --data-root DIR")
        self.root = Path(root).expanduser().resolve()
        self.files = find_shapes(self.root)
        self.names = [shape_name(f) for f in self.files]
        self.gt_folder = find_gt_folder(self.root, gt)

    @functools.lru_cache(maxsize=64)
    def shape(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        v, f = read_mesh(self.files[int(i)])
        v.setflags(write=False)
        f.setflags(write=False)
        return v, f

    def gt(self, i: int) -> np.ndarray:
        from ds_registration.learning.folder import read_vts

        return read_vts(self.gt_folder / f"{self.names[int(i)]}.vts", len(self.shape(i)[0]))

    def index(self, name: str) -> int:
        if name not in self.names:
            raise ValueError(f"{self.root}: no shape {name!r} (shapes: {', '.join(self.names[:8])}{' …' if len(self.names) > 8 else ''})")
        return self.names.index(name)


class FolderEvaluation(EvaluationDataset):
    """``--dataset folder``: the shapes of a folder (``--data-root DIR``) with ``.vts`` ground truth. Pairs: a text file
    (``--pairs FILE``: ``SOURCE TARGET [KIND]`` names per line, the optional kind, e.g. ``within``/``across``, splits the
    summary), else every ordered pair of distinct shapes (``--pairs N``: the first N of them)."""

    base_name = "folder"

    def _open(self):
        return FolderCollection(self._root)

    @property
    def test_ids(self) -> tuple[int, ...]:
        return tuple(range(len(self.base.names)))

    def shape_name(self, i: int) -> str:
        return self.base.names[int(i)]

    def fixed_pairs(self):
        return self.all_pairs()

    def test_pairs(self, n: "int | str | None" = None) -> list[tuple[int, int]]:
        if isinstance(n, str) and n.strip().lower() != "all":
            from ds_registration.learning.folder import read_val_pairs

            pairs = read_val_pairs(n, self.base.names)
            self._kinds = {(self.base.index(p.source), self.base.index(p.target)): p.kind for p in pairs}
            return list(self._kinds)
        return super().test_pairs(n)

    def pair_kind(self, source, target):
        return getattr(self, "_kinds", {}).get((int(source), int(target)))


# Seeds of the uniformly random rotation (synthetic.random_rotation) applied to source shape i of a *_rotated variant.
ROTATION_SEED = 7000
# Seeds of the graded re-sampling (synthetic.graded_remesh) of shape i of a *_graded variant.
GRADED_SEED = 8000

EVALUATION_DATASETS: tuple[str, ...] = (
    "faust_r", "scape", "faust_r_anisotropic", "scape_anisotropic", "faust_r_graded", "scape_graded",
    "faust_r_rotated", "scape_rotated", "faust_r_anisotropic_rotated", "scape_anisotropic_rotated",
    "faust_r_graded_rotated", "scape_graded_rotated", "faust_r_decimated", "scape_decimated",
    "faust_r_decimated_rotated", "scape_decimated_rotated", "scape_original", "scape_original_rotated",
    "faust_r_mirrored", "faust_r_mirrored_rotated", "folder",
)


def evaluation_dataset(name: str, root: "str | os.PathLike | None" = None) -> EvaluationDataset:
    """The evaluation dataset called ``name`` (one of :data:`EVALUATION_DATASETS`); reads no data yet."""
    if name not in EVALUATION_DATASETS:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(EVALUATION_DATASETS)}")
    if name == "folder":
        return FolderEvaluation(root)
    rotated = name.endswith("_rotated")
    plain = name.removesuffix("_rotated")
    mirrored = plain.endswith("_mirrored")
    plain = plain.removesuffix("_mirrored")
    base = plain.removesuffix("_anisotropic").removesuffix("_graded").removesuffix("_decimated")
    kind = {"faust_r": FaustREvaluation, "scape": ScapeEvaluation, "scape_original": ScapeOriginalEvaluation}[base]
    return kind(root, anisotropic=plain.endswith("_anisotropic"), rotated=rotated, graded=plain.endswith("_graded"),
                decimated=plain.endswith("_decimated"), mirrored=mirrored)


#: (subject, template) FAUST_r pairs of the scan benchmarks (``tools/scan_bench.py``, ``tools/partial_bench.py``):
#: inter- and intra-subject, as in the FAUST_r test split.
SCAN_PAIRS = [(80, 84), (81, 98), (90, 96), (82, 97), (93, 86), (85, 91), (88, 95), (99, 83)]


def posed_scan_pairs(first: int = 0, count: int = len(SCAN_PAIRS), root: "str | os.PathLike | None" = None, *,
                     dataset: "EvaluationDataset | None" = None, pairs: "list[tuple[int, int]] | None" = None):
    """Yield ``(n, subject, template, posed, subject_faces, template_mesh, rotation)`` for ``pairs[first:first+count]``
    (default :data:`SCAN_PAIRS` of FAUST_r; ``dataset`` another evaluation dataset, e.g. a folder, with its own pairs):
    the subject turned by ``random_rotation(9000 + n)`` and moved by (0.3, -0.2, 0.5) — the scan benchmarks' poses."""
    from ds_registration.evaluation.synthetic import random_rotation

    ds = evaluation_dataset("faust_r", root) if dataset is None else dataset
    for n, (subject, template) in enumerate((SCAN_PAIRS if pairs is None else pairs)[first: first + count], start=first):
        vs, fs = (np.asarray(a) for a in ds.shape(subject))
        vt, ft = (np.asarray(a) for a in ds.shape(template))
        rotation = random_rotation(9000 + n)
        yield n, subject, template, vs @ rotation.T + np.array([0.3, -0.2, 0.5]), fs, (vt, ft), rotation
