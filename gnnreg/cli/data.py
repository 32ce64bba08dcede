"""``gnnreg phantom`` and ``gnnreg prepare``: write a synthetic data set, and prepare (and cache)
every vertebra of a data set for training and evaluation."""

from __future__ import annotations

import argparse
from pathlib import Path

TOOLS = {
    "phantom": "write a folder dataset of synthetic lumbar vertebra CT phantoms",
    "prepare": "prepare (and cache) every vertebra of a dataset: crops, meshes, labels, reference "
               "(--strict: fail on a vertebra that cannot be prepared instead of skipping it)",
}


def cmd_phantom(argv: list[str]) -> int:
    from data_modules.phantoms import LEVELS, write_phantom_dataset

    p = argparse.ArgumentParser(prog="gnnreg phantom", description=TOOLS["phantom"])
    p.add_argument("--out", required=True, type=Path, help="output folder (must not exist or be empty)")
    p.add_argument("--cases", type=int, default=20, help="number of cases (one subject each)")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same files")
    p.add_argument("--spacing", type=float, default=1.0, help="voxel size in mm")
    p.add_argument("--orientation", default="RAS", help="axis codes of the stored arrays, e.g. RAS, PIR, LPS")
    p.add_argument("--levels", nargs="+", default=["L3"], choices=list(LEVELS),
                   help="central vertebra of the cases, taking turns (default: L3)")
    args = p.parse_args(argv)
    if args.cases < 1:
        p.error("--cases must be at least 1")
    names = write_phantom_dataset(args.out, args.cases, args.seed, args.spacing,
                                  orientation=args.orientation, progress=True, levels=args.levels)
    print(f"wrote {len(names)} phantom cases to {args.out}")
    return 0


def cmd_prepare(argv: list[str]) -> int:
    from data_modules.config import build_datamodule

    strict = "--strict" in argv  # the data.strict of any DataModule (a VertebraDataModule)
    dm = build_datamodule([a for a in argv if a != "--strict"], "gnnreg prepare", TOOLS["prepare"])
    dm.strict = dm.strict or strict
    prepared = dm.prepare_data(progress=True)
    dm.setup()
    n = sum(len(v) for v in prepared.values())
    ref = dm.reference_mesh
    print(f"prepared {n} vertebrae from {len(prepared)} cases into {dm.cache.root}")
    for split, paths in dm.samples.items():
        print(f"  {split}: {len(paths)} vertebrae ({len(dm.splits[split])} subjects)")
    how = "given" if dm.reference_case is not None else dm.reference_choice
    print(f"  reference mesh: {ref.case} {ref.vertebra} ({how}), {len(ref.verts)} vertices, "
          f"{len(ref.faces)} faces -> {dm.reference_path}")
    return 0
