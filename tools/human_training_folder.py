"""Link the human training shapes (FAUST_r tr_reg_000-079 and SCAPE mesh000-050, research-only) into one folder.

    python tools/human_training_folder.py [--data-root ../shared/data] [--out runs/human_shapes] [--sets faust scape]

``--sets scape --out runs/scape_shapes`` links SCAPE's training split alone (``configs/train_scape.yaml``: the
SCAPE-trained weights of the cross-dataset figures S→F).

Symbolic links only: the research data is never copied into the repository (``runs/`` is git-ignored). The
folder feeds ``ds-registration train --config configs/train_human.yaml``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data-root", default=os.environ.get("DS_REGISTRATION_DATA", str(REPO.parent / "shared" / "data")))
    p.add_argument("--out", default=str(REPO / "runs" / "human_shapes"))
    p.add_argument("--sets", nargs="+", choices=("faust", "scape"), default=["faust", "scape"])
    a = p.parse_args()
    root, out = Path(a.data_root).resolve(), Path(a.out)
    sources = [root / "FAUST_r" / "off" / f"tr_reg_{i:03d}.off" for i in range(80)] if "faust" in a.sets else []
    if "scape" in a.sets:
        sources += [root / "SCAPE_original" / "off_gz" / f"mesh{i:03d}.off.gz" for i in range(51)]
    missing = [s for s in sources if not s.is_file()]
    if missing:
        raise SystemExit(f"{missing[0]}: not found ({len(missing)} training shapes missing under {root})")
    out.mkdir(parents=True, exist_ok=True)
    for source in sources:
        link = out / (f"scape_{source.name}" if "SCAPE" in str(source) else source.name)
        if not link.is_symlink():
            link.symlink_to(source)
    print(f"{len(sources)} shapes linked in {out}")


if __name__ == "__main__":
    main()
