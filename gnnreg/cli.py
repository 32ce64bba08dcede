"""The ``gnnreg`` and ``lightning`` console scripts.

``gnnreg fit|validate|test|predict`` is a LightningCLI (``--config``, ``--print_config``, dotted
overrides such as ``--trainer.max_steps 200``); ``lightning`` is the same CLI under the name users
type. The tool subcommands (``phantom``, ``prepare``, ...) are plain argparse/jsonargparse
programs; every one has ``--help``. Bad input ends with a one-line ``error: <file>: <problem>``
and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# scipy.spatial (Delaunay transforms in the interpolator) oversubscribes OpenBLAS threads on small
# machines: 23 s instead of 0.5 s for 10k points measured here. Set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")
TOOLS = {
    "phantom": "write a folder dataset of synthetic lumbar vertebra CT phantoms",
    "prepare": "prepare (and cache) every vertebra of a dataset: crops, meshes, labels, reference",
    "evaluate": "evaluate trained models (and NiftyReg) as the paper does: TRE, Dice/HD/ASSD, tables, figures",
    "segment": "segment one vertebra of a CT with a trained model: mask (original grid) and labelled mesh",
    "transfer": "carry landmarks / planned trajectories (CSV or Slicer .mrk.json) from one CT to another",
    "demo": "the main job on embedded data: phantoms -> prepare -> train -> evaluate -> tables",
    "experiment": "run the ablations/baselines of Table 3 (run, all, aggregate, sweep-agent)",
    "subregions": "propose the 9 cutting planes (sub-region labels) of a vertebra mask, or re-label from planes",
}


def _fail(exc: Exception) -> int:
    print(f"error: {exc}", file=sys.stderr)
    return 2


def cmd_phantom(argv: list[str]) -> int:
    from data_modules.phantoms import write_phantom_dataset

    p = argparse.ArgumentParser(prog="gnnreg phantom", description=TOOLS["phantom"])
    p.add_argument("--out", required=True, type=Path, help="output folder (must not exist or be empty)")
    p.add_argument("--cases", type=int, default=20, help="number of cases (one subject each)")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same files")
    p.add_argument("--spacing", type=float, default=1.0, help="voxel size in mm")
    p.add_argument("--orientation", default="RAS", help="axis codes of the stored arrays, e.g. RAS, PIR, LPS")
    args = p.parse_args(argv)
    if args.cases < 1:
        p.error("--cases must be at least 1")
    names = write_phantom_dataset(args.out, args.cases, args.seed, args.spacing,
                                  orientation=args.orientation, progress=True)
    print(f"wrote {len(names)} phantom cases to {args.out}")
    return 0


def _data_parser(prog: str, description: str):
    import lightning as L
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", type=str, default=None,
                        help="a gnnreg/LightningCLI YAML config; only its 'data' section is used")
    parser.add_subclass_arguments(L.LightningDataModule, "data", required=False)
    return parser


def build_datamodule(argv: list[str], prog: str, description: str):
    """Parse ``--config CFG`` + ``--data.*`` overrides into an instantiated DataModule."""
    import yaml

    parser = _data_parser(prog, description)
    configs, rest = [], []
    it = iter(argv)
    for arg in it:
        if arg == "--config":
            path = next(it, None)
            if path is None:
                parser.error("--config needs a file")
            configs.append(Path(path))
        else:
            rest.append(arg)
    # the data sections of several --config files apply in order, as in LightningCLI
    sections = []
    for config in configs:
        if not config.is_file():
            raise FileNotFoundError(f"{config}: config file not found")
        loaded = yaml.safe_load(config.read_text()) or {}
        section = loaded.get("data")
        if section is not None:
            if "class_path" not in section:
                section = {"class_path": "data_modules.VertebraDataModule", "init_args": section}
            sections.append(section)
    if not sections:
        sections = [{"class_path": "data_modules.VertebraDataModule"}]
    data_args = [a for s in sections for a in ("--data", json.dumps(s))]
    cfg = parser.parse_args([*data_args, *rest])
    return parser.instantiate_classes(cfg).data


def cmd_prepare(argv: list[str]) -> int:
    dm = build_datamodule(argv, "gnnreg prepare", TOOLS["prepare"])
    prepared = dm.prepare_data(progress=True)
    dm.setup()
    n = sum(len(v) for v in prepared.values())
    ref = dm.reference_mesh
    print(f"prepared {n} vertebrae from {len(prepared)} cases into {dm.cache.root}")
    for split, paths in dm.samples.items():
        print(f"  {split}: {len(paths)} vertebrae ({len(dm.splits[split])} subjects)")
    print(f"  reference mesh: {ref.case} {ref.vertebra}, {len(ref.verts)} vertices, "
          f"{len(ref.faces)} faces -> {dm.reference_path}")
    return 0


def _usage() -> str:
    lines = ["usage: gnnreg <command> [options]", "", "Lightning commands (LightningCLI):"]
    lines += [f"  {c:<10} see 'gnnreg {c} --help'" for c in LIGHTNING_SUBCOMMANDS]
    lines += ["", "Tools:"] + [f"  {c:<10} {d}" for c, d in TOOLS.items()]
    return "\n".join(lines)


#: exit status of a command stopped by SIGTERM (128 + 15, as a shell reports it)
SIGTERM_STATUS = 143


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    command, rest = argv[0], argv[1:]
    if command in LIGHTNING_SUBCOMMANDS:
        from lightning.pytorch.utilities.exceptions import SIGTERMException

        from gnnreg.lightning_cli import run_lightning_cli

        try:
            run_lightning_cli([command, *rest])
        except SIGTERMException:  # Lightning stops the loop on SIGTERM with a SystemExit of status 0
            print(f"error: gnnreg {command} interrupted by SIGTERM; resume a fit from its last periodic "
                  "checkpoint with --ckpt_path last", file=sys.stderr)
            return SIGTERM_STATUS
        return 0
    from gnnreg.cli_demo import cmd_demo
    from gnnreg.cli_evaluate import cmd_evaluate
    from gnnreg.cli_experiments import cmd_experiment
    from gnnreg.cli_subregions import cmd_subregions
    from gnnreg.cli_tools import cmd_segment, cmd_transfer

    handlers = {"phantom": cmd_phantom, "prepare": cmd_prepare, "evaluate": cmd_evaluate,
                "subregions": cmd_subregions, "demo": cmd_demo,
                "segment": cmd_segment, "transfer": cmd_transfer, "experiment": cmd_experiment}
    if command not in handlers:
        print(_usage(), file=sys.stderr)
        print(f"\nerror: unknown command {command!r}", file=sys.stderr)
        return 2
    from data_modules.errors import DataError

    try:
        return handlers[command](rest)
    except (DataError, FileNotFoundError, ValueError) as exc:
        return _fail(exc)


def lightning_main() -> int:
    """The ``lightning`` console script: the same LightningCLI as ``gnnreg fit|validate|...``."""
    return main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
