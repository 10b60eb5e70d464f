r"""Which shipped feature weights fit a pair of shapes (``weights="auto"``): the shapes' Laplacian spectra against
the spectra of the shapes each weight set was trained on.

Learned features are a filter of SHOT fitted to one category: the human set helps on people and hurts on
quadrupeds (SMAL_r validation pairs, sources rotated: 15.4 ×100 with the human set against 6.1 with the animal set,
docs/global_matching.md, "Session 12"). ``auto`` therefore looks at the inputs before it picks.

The Laplace–Beltrami spectrum of a surface scaled to unit area is invariant to isometric deformation and rigid motion
and depends little on the meshing ("Shape-DNA", Reuter, Wolter and Peinecke, Computer-Aided Design 2006), so it tells
a body's category without knowing its pose. The signature of a shape :math:`X` is

.. math:: s_i(X) = \log\big(\lambda_i(X)\,\mathrm{area}(X)\big), \qquad i = 1 \dots K,

with :math:`0 = \lambda_0 < \lambda_1 \le \dots` the eigenvalues of :math:`W\phi = \lambda A\phi` (the preprocessing's
cotangent stiffness and lumped mass, METHOD.md §1). A weight set's *domain* is the mean :math:`\mu` and the
covariance :math:`\Sigma` of the signatures of its training shapes, shrunk towards its diagonal (a few dozen shapes
for K = 20 dimensions), kept in ``assets/weights/domains.json`` (written by ``tools/weight_domains.py``); a shape's
distance to it is the Mahalanobis distance per dimension,

.. math:: d(X, D) = \sqrt{(s(X) - \mu)^\top \Sigma^{-1} (s(X) - \mu) / K}.

A shape belongs to the nearest domain (relative to the limits) when :math:`d \le` that domain's ``limit``. A shape
outside every domain still *leans* to the nearest one when it is clearly nearer to it than to any other: its relative
distance :math:`r_D = d(X, D) / \mathrm{limit}_D` at most :data:`LEAN_REACH` and every other domain's at least
:data:`LEAN_FACTOR` times larger. A pair takes the weight set whose domain holds both shapes or to which both lean, else
the human set.

Why the lean (session 13): quadrupeds unlike the training animals fall just outside the animal domain, and on them the
animal set is still the matcher. Keenan Crane's cartoon cow Spot lies at 1.54–1.82 from it (limit 1.5) and 5.7–5.9 from
the human domain (relative distances 1.94–2.3× apart); six bent, remeshed, rotated Spot pairs measure 2.33 ×100 with the
animal set, all right, against 9.59 with the human set and 9.70 untrained (one body turned each). A species held out of
the domain (the hippos, domain refitted without them) lies 1.47–1.57 relative outside it, 1.51–1.54× nearer than to the
human domain: hence the factor 1.4. Shapes nearer to neither by the factor keep the human set (the camel gallop, 1.21×,
where the sets tie: 1.46 human, 1.47 animals). A person cut in half by a plane leans to the animal domain as well (up to
1.53×), but its pair's other shape — the template it is registered onto — is a person, so the pair keeps the human set;
the measured default where the shapes disagree (a person scanned onto a person's template keeps it when the scan's
spectrum strays, as a partial scan's does). The generated blobs lean too (1.69×): on their right pairs the animal set
measured 3.1–6.7 against 2.5–4.9 with the human set, a cost taken for the quadrupeds' sake.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

from ds_registration.display import CompactRepr

__all__ = ["SIGNATURE_SIZE", "WeightsDomain", "DomainChoice", "spectral_signature", "mesh_signature", "load_domains",
           "choose_weights"]

SIGNATURE_SIZE = 20
DOMAINS_FILE = Path(__file__).resolve().parents[1] / "assets" / "weights" / "domains.json"
#: The set a pair gets when no domain holds both of its shapes.
FALLBACK = "human"
#: Outside every domain, how much nearer (relative to the limits) the nearest domain must be than any other to lean to it.
LEAN_FACTOR = 1.4
#: ... and how far outside (relative distance ``d / limit``) a shape may lie and still lean.
LEAN_REACH = 2.0


def spectral_signature(evals: np.ndarray, area: float, size: int = SIGNATURE_SIZE) -> np.ndarray:
    r""":math:`\log(\lambda_i \cdot \mathrm{area})` for :math:`i = 1 \dots` ``size`` from ascending eigenvalues (the first,
    zero, dropped). A shape in several pieces has several zero eigenvalues: their logs are very negative, so such a shape
    belongs to no domain."""
    evals = np.asarray(evals, dtype=np.float64)
    if evals.shape[0] < size + 1:
        raise ValueError(f"a spectral signature of size {size} needs {size + 1} eigenvalues, got {evals.shape[0]}")
    return np.log(np.clip(evals[1 : size + 1] * float(area), 1e-12, None))


def mesh_signature(vertices: np.ndarray, faces: np.ndarray, size: int = SIGNATURE_SIZE) -> np.ndarray:
    """:func:`spectral_signature` of a mesh that has not been prepared (its largest component, as the preprocessing
    keeps): the same eigenproblem, solved for its first ``size + 1`` eigenpairs only."""
    from ds_registration.geometry import spectral
    from ds_registration.geometry.shape import as_shape

    shape, _ = as_shape((vertices, faces), on_components="largest")
    stiffness = spectral.cotangent_stiffness(shape.vertices, shape.faces)
    mass = spectral.lumped_mass(shape.vertices, shape.faces)
    evals, _ = spectral.laplacian_eigenpairs(stiffness, mass, size + 1)
    return spectral_signature(evals, float(np.sum(mass)), size)


@dataclasses.dataclass(frozen=True, repr=False)
class WeightsDomain(CompactRepr):
    """The signatures of one weight set's training shapes: their mean and (shrunk) covariance, and the distance that
    still counts as inside."""

    name: str
    mean: np.ndarray
    covariance: np.ndarray
    limit: float

    def distance(self, signature: np.ndarray) -> float:
        """The Mahalanobis distance per dimension of ``signature`` to the domain (see the module notes)."""
        k = self.mean.shape[0]
        offset = np.asarray(signature, dtype=np.float64)[:k] - self.mean
        return float(np.sqrt(offset @ np.linalg.solve(self.covariance, offset) / k))


@dataclasses.dataclass(frozen=True, repr=False)
class DomainChoice(CompactRepr):
    """What ``auto`` picked (``weights``: a shipped set's name) and why: each shape's distance to each domain, the
    domain it counts for (None: none) and how (``placement``: "inside", "leaning" or "none")."""

    weights: str
    distances: dict
    belongs: tuple
    placement: tuple

    def figures(self) -> dict:
        return {"weights": self.weights, "weights_domain": {"source": self.belongs[0], "target": self.belongs[1],
                                                           "placement": dict(zip(("source", "target"), self.placement)),
                                                           "distances": self.distances}}


@functools.lru_cache(maxsize=4)
def load_domains(path: "str | Path" = DOMAINS_FILE) -> tuple[WeightsDomain, ...]:
    """The shipped weight sets' domains (``assets/weights/domains.json``). A missing or malformed file, or one written
    for another signature size, is a :class:`ValueError` that names it."""
    try:
        with open(path, encoding="utf-8") as fh:
            blob = json.load(fh)
        size = blob["signature_size"]
        blob["domains"].items()
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{path}: not a readable weights-domains file ({exc}); weights='auto' needs it: reinstall the "
                         f"package, or pass the weights by name") from exc
    if size != SIGNATURE_SIZE:
        raise ValueError(f"{path}: domains of signature size {size}, this version uses {SIGNATURE_SIZE}: rewrite it with "
                         f"tools/weight_domains.py")
    return tuple(WeightsDomain(name, np.asarray(d["mean"], dtype=np.float64), np.asarray(d["covariance"], dtype=np.float64),
                               float(d["limit"])) for name, d in blob["domains"].items())


def _placement(signature: np.ndarray, domains: tuple[WeightsDomain, ...]) -> tuple["str | None", str, dict]:
    """The domain a shape counts for (None: none), how ("inside", "leaning" or "none"), and its distances."""
    distances = {d.name: d.distance(signature) for d in domains}
    relative = sorted((distances[d.name] / d.limit, d.name) for d in domains)
    (nearest, name), others = relative[0], relative[1:]
    if nearest <= 1.0:
        return name, "inside", distances
    if nearest <= LEAN_REACH and all(r >= LEAN_FACTOR * nearest for r, _ in others):
        return name, "leaning", distances
    return None, "none", distances


def choose_weights(source_signature: np.ndarray, target_signature: np.ndarray,
                   domains: "tuple[WeightsDomain, ...] | None" = None) -> DomainChoice:
    """The shipped weight set for a pair (a name of :data:`~ds_registration.matching.weights.SHIPPED`): the one whose
    domain holds both shapes or to which both lean (see the module notes), else :data:`FALLBACK`."""
    domains = load_domains() if domains is None else domains
    (a, how_a, da), (b, how_b, db) = _placement(source_signature, domains), _placement(target_signature, domains)
    chosen = a if a is not None and a == b else FALLBACK
    rounded = {side: {k: round(v, 3) for k, v in d.items()} for side, d in (("source", da), ("target", db))}
    return DomainChoice(chosen, rounded, (a, b), (how_a, how_b))
