"""Write ``ds_registration/assets/weights/domains.json``: the spectral domain of each shipped weight set, for
``weights="auto"`` (:mod:`ds_registration.matching.domains`).

    python tools/weight_domains.py [--shrink 0.3] [--limit human=2.5 --limit animals=1.5] [--check]

Each set's domain is the mean and the covariance (shrunk towards its diagonal by ``--shrink``) of the spectral
signatures of the shapes it was trained on: FAUST_r training shapes 000–079 for ``human`` (the shipped ``faust_r.pt``),
the 32 shapes of SMAL_r_train for ``animals``. The file holds only these statistics (20 numbers and a 20 × 20 matrix a
set), no shape. ``--check`` prints, for the training shapes (leave-one-out) and for FAUST_r's test shapes, each
shape's distance to each domain. Research data (``$DS_REGISTRATION_DATA`` or ../shared/data) is read, never written.

The limits are chosen from the measured distances (docs/global_matching.md, "Session 12"): people of other datasets,
meshings, resolutions and scans lie at 0.4–1.9 from the human domain and quadrupeds at 3.0 or more, hence 2.5; SMAL_r
animals lie within 1.26 of the animal domain (leave-one-out) and people at 1.70 or more, the camel at 1.84, hence 1.5.
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import numpy as np

from ds_registration.evaluation.datasets import FaustR, FolderCollection, data_root
from ds_registration.matching.domains import DOMAINS_FILE, SIGNATURE_SIZE, WeightsDomain, mesh_signature

SOURCES = {
    "human": "FAUST_r tr_reg_000-079 (the training shapes of faust_r.pt)",
    "animals": "SMAL_r_train/off_gz, all 32 shapes (the training shapes of animals.pt)",
}


def training_signatures(root: Path) -> dict[str, np.ndarray]:
    faust = FaustR(root)
    smal = FolderCollection(root / "SMAL_r_train" / "off_gz")
    human = [mesh_signature(*map(np.asarray, faust.shape(i))) for i in range(80)]
    animals = [mesh_signature(*smal.shape(i)) for i in range(len(smal.names))]
    return {"human": np.array(human), "animals": np.array(animals)}


def fit(signatures: np.ndarray, shrink: float) -> tuple[np.ndarray, np.ndarray]:
    covariance = np.cov(signatures.T)
    return signatures.mean(0), (1.0 - shrink) * covariance + shrink * np.diag(np.diag(covariance))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--shrink", type=float, default=0.3)
    p.add_argument("--limit", action="append", default=[], help="NAME=DISTANCE (default human=2.5, animals=1.5)")
    p.add_argument("--check", action="store_true")
    p.add_argument("--out", default=str(DOMAINS_FILE))
    a = p.parse_args()
    limits = {"human": 2.5, "animals": 1.5} | {k: float(v) for k, v in (item.split("=") for item in a.limit)}
    root = data_root()
    signatures = training_signatures(root)
    domains = {}
    for name, sig in signatures.items():
        mean, covariance = fit(sig, a.shrink)
        domains[name] = {"source": SOURCES[name], "shapes": int(sig.shape[0]), "limit": limits[name],
                         "mean": mean.round(6).tolist(), "covariance": covariance.round(8).tolist()}
        if a.check:
            loo = [WeightsDomain(name, *fit(np.delete(sig, i, 0), a.shrink), limits[name]).distance(s) for i, s in enumerate(sig)]
            print(f"{name}: leave-one-out distance to its own domain: median {np.median(loo):.2f}, max {max(loo):.2f}")
    blob = {"signature_size": SIGNATURE_SIZE, "shrink": a.shrink, "written": datetime.date.today().isoformat(),
            "command": "python tools/weight_domains.py", "domains": domains}
    Path(a.out).write_text(json.dumps(blob, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {a.out}")
    if a.check:
        from ds_registration.matching.domains import load_domains

        faust = FaustR(root)
        for d in load_domains(Path(a.out)):
            test = [d.distance(mesh_signature(*map(np.asarray, faust.shape(i)))) for i in range(80, 100)]
            print(f"FAUST_r test shapes to {d.name}: {min(test):.2f}..{max(test):.2f}")


if __name__ == "__main__":
    main()
