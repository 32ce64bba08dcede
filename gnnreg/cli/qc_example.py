"""The QC page of one transfer between two CTs of a phantom data set: the first case's anatomical
landmarks (its ``landmarks/<case>.mrk.json``) carried to the second case by ``gnnreg transfer --qc``."""

from __future__ import annotations

import json
from pathlib import Path


def write_example(checkpoint: str | Path | None, root: str | Path, out: str | Path) -> Path:
    """Run ``gnnreg transfer`` (``checkpoint`` None: the shipped model) from the first to the second
    case of ``root`` with ``--qc out/qc``; returns the QC page."""
    from gnnreg.cli.transfer import cmd_transfer

    root, out = Path(root), Path(out)
    cases = json.loads((root / "dataset.json").read_text())["cases"][:2]
    if len(cases) < 2:
        raise ValueError(f"{root}: a QC example needs two cases")
    side = {}
    for key, case in zip(("source", "target"), cases, strict=True):
        side[key] = [f"--{key}", str(root / "images" / f"{case}.nii.gz"), f"--{key}-labels",
                     str(root / "labels" / f"{case}.nii.gz"), f"--{key}-vertebra", "L3"]
    ckpt = [] if checkpoint is None else ["--checkpoint", str(checkpoint)]
    cmd_transfer([*ckpt, *side["source"], *side["target"], "--points",
                  str(root / "landmarks" / f"{cases[0]}.mrk.json"), "--out", str(out / f"{cases[1]}.mrk.json"),
                  "--qc", str(out / "qc")])
    return out / "qc" / "index.html"
