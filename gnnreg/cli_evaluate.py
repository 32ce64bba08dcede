"""``gnnreg evaluate``: the paper's evaluation of one or more trained models (and NiftyReg) on
the test split of a config's data, written to a run folder and printed."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

DESCRIPTION = "evaluate trained models (and NiftyReg) as the paper does: TRE, Dice/HD/ASSD, tables, figures"


def load_module(path: str | Path):
    """A LightningModule from a checkpoint alone (its class is recorded in the checkpoint)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 -- torch raises many types for a corrupt file
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    cls_path = ckpt.get("module_class")
    if cls_path is None:
        raise ValueError(f"{path}: checkpoint has no 'module_class' (not written by gnnreg)")
    module_name, _, cls_name = cls_path.rpartition(".")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls.load_from_checkpoint(path, map_location="cpu")


def check_compatible(module, dm, path) -> None:
    spacing = getattr(module.hparams, "spacing_mm", None)
    if spacing is not None and abs(float(spacing) - dm.preprocess.spacing) > 1e-9:
        raise ValueError(f"{path}: checkpoint was trained at {spacing} mm, the config's data is "
                         f"{dm.preprocess.spacing} mm (incompatible config)")
    crop = getattr(module, "crop_size", None)
    if crop is not None and tuple(crop) != tuple(dm.preprocess.crop_size):
        raise ValueError(f"{path}: checkpoint was trained on crops {tuple(crop)}, the config's data gives "
                         f"{tuple(dm.preprocess.crop_size)} (incompatible config)")


def split_data_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """Separate ``--data.KEY VALUE`` / ``--data.KEY=VALUE`` overrides (by position, so a value that
    also appears elsewhere on the line is not lost) from the other arguments."""
    data, rest = [], []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg.startswith("--data.") and "=" not in arg and i + 1 < len(argv):
            data += argv[i:i + 2]
            i += 2
            continue
        (data if arg.startswith("--data.") else rest).append(arg)
        i += 1
    return data, rest


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gnnreg evaluate", description=DESCRIPTION,
                                epilog="--data.KEY VALUE overrides the config's data section (as in gnnreg prepare)")
    p.add_argument("--checkpoint", action="append", default=[], help="a trained model (repeatable)")
    p.add_argument("--name", action="append", default=[],
                   help="row name of each --checkpoint (default: Ours, or the baseline's variant name)")
    p.add_argument("--config", required=True, help="the config whose data (and test split) to evaluate on")
    p.add_argument("--out", required=True, type=Path, help="the run folder to write")
    p.add_argument("--niftyreg", nargs="*", default=[], choices=["ssd", "nmi"],
                   help="also run NiftyReg reg_f3d with these similarities (NiftyReg-SSD, NiftyReg-NMI)")
    p.add_argument("--niftyreg-threads", type=int, default=1)
    p.add_argument("--niftyreg-affine-init", action="store_true", help="reg_aladin affine initialisation first")
    p.add_argument("--centre-alignment", action="store_true",
                   help="also report the no-registration floor: the reference placed at each vertebra centre")
    p.add_argument("--split", default="test", help="which split to evaluate (default: test)")
    p.add_argument("--n-pairs", type=int, default=100, help="random ordered test pairs for TRE-pair (paper: 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random pairs")
    p.add_argument("--wandb", action="store_true", help="log tables and figures to wandb (offline by default)")
    return p


def cmd_evaluate(argv: list[str]) -> int:
    import os

    import numpy as np

    from gnnreg.cli import build_datamodule
    from gnnreg.evaluation.report import write_report
    from gnnreg.evaluation.runner import Reference, evaluate
    from gnnreg.lightning_cli import run_info

    data_overrides, rest = split_data_overrides(argv)
    args = parser().parse_args(rest)
    if not args.checkpoint and not args.niftyreg and not args.centre_alignment:
        parser().error("give at least one --checkpoint, --niftyreg or --centre-alignment")
    if args.name and len(args.name) != len(args.checkpoint):
        parser().error("--name must be given once per --checkpoint")
    dm = build_datamodule(["--config", args.config, *data_overrides], "gnnreg evaluate", DESCRIPTION)
    dm.prepare_data(progress=True)
    dm.setup()
    items = [dm.dataset_for(args.split)[i] for i in range(len(dm.samples.get(args.split, [])))]
    if len(items) == 0:
        raise ValueError(f"{args.config}: the '{args.split}' split has no vertebrae")
    methods, versions = [], {}
    for k, ckpt in enumerate(args.checkpoint):
        module = load_module(ckpt)
        check_compatible(module, dm, ckpt)
        methods.append(module.registration_method(dm, name=args.name[k] if args.name else None))
    if args.niftyreg:
        from gnnreg.baselines.methods import NiftyRegMethod

        for sim in args.niftyreg:
            m = NiftyRegMethod.from_datamodule(dm, similarity=sim, threads=args.niftyreg_threads,
                                               affine_init=args.niftyreg_affine_init)
            versions[m.name] = m.version()
            methods.append(m)
    ref = dm.reference_mesh
    if args.centre_alignment:
        from gnnreg.registration.identity import CentreAlignment

        methods.append(CentreAlignment(ref.verts, ref.faces, ref.crop_to_world, dm.preprocess.crop_size,
                                       dm.preprocess.spacing))
    reference = Reference(np.asarray(ref.verts, np.float64), ref.subregion, ref.targets)
    results = evaluate(methods, items, reference, n_pairs=args.n_pairs, seed=args.seed)
    run = None
    if args.wandb:
        import wandb

        os.environ.setdefault("WANDB_MODE", "offline")
        run = wandb.init(project="gnnreg", name=f"evaluate-{args.out.name}", dir=str(args.out), job_type="evaluate")
    info = run_info(args.seed) | {"checkpoints": args.checkpoint, "config": args.config, "split": args.split,
                                  "n_items": len(items), "method_versions": versions}
    rep = write_report(results, args.out, items, reference, ref.faces, [m.name for m in methods], info, run)
    if run is not None:
        run.finish()
    for stem, table in rep["tables"].items():
        print(f"\n## {stem}\n\n{table.caption}\n\n{table.to_markdown()}")
    print(f"\nwrote {args.out}/(metrics, tables, figures, meshes)")
    summ = rep["summary"].set_index("method")
    print(json.dumps({m: {k: round(float(v), 3) for k, v in r.items() if np.isfinite(v)}
                      for m, r in summ.iterrows()}, indent=1), file=sys.stderr)
    return 0
