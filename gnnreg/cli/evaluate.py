"""``gnnreg evaluate``: the paper's evaluation of one or more trained models (and NiftyReg) on
the test split of a config's data, written to a run folder and printed."""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = "evaluate trained models (and NiftyReg) as the paper does: TRE, Dice/HD/ASSD, tables, figures"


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
    p.add_argument("--checkpoint", action="append", default=[],
                   help="a trained model (repeatable); with no method named at all: the shipped model")
    p.add_argument("--name", action="append", default=[],
                   help="row name of each --checkpoint (default: Ours, or the baseline's variant name)")
    p.add_argument("--config", required=True, help="the config whose data (and test split) to evaluate on")
    p.add_argument("--out", required=True, type=Path, help="the run folder to write")
    p.add_argument("--niftyreg", nargs="*", default=[], choices=["ssd", "nmi"],
                   help="also run NiftyReg reg_f3d with these similarities (NiftyReg-SSD, NiftyReg-NMI)")
    p.add_argument("--niftyreg-threads", type=int, default=1)
    p.add_argument("--niftyreg-affine-init", action="store_true", help="reg_aladin affine initialisation first")
    p.add_argument("--affine-icp", nargs="*", default=[], choices=["unet", "gt"],
                   help="also run Affine ICP of the two surfaces: 'unet' from the first checkpoint's U-Net masks "
                        "(image-only), 'gt' from the label masks (uses the ground truth)")
    p.add_argument("--centre-alignment", action="store_true",
                   help="also report the no-registration floor: the reference placed at each vertebra centre")
    p.add_argument("--split", default="test", help="which split to evaluate (default: test)")
    p.add_argument("--n-pairs", type=int, default=100, help="random ordered test pairs for TRE-pair (paper: 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random pairs")
    p.add_argument("--wandb", action="store_true", help="log tables and figures to wandb (offline by default)")
    p.add_argument("--phi", nargs="+", metavar="FIELD=VALUE", default=None,
                   help="carry Ours' points with this Phi instead of the checkpoint's own: the fields of "
                        "gnnreg.registration.phi.Phi, e.g. --phi kind=thin_plate smoothing=3 (kind=piecewise_linear: "
                        "the paper's)")
    return p


def phi_from_fields(fields: list[str]):
    """A :class:`gnnreg.registration.phi.Phi` from ``FIELD=VALUE`` strings (values read as YAML)."""
    from gnnreg.parts import from_fields
    from gnnreg.registration.phi import Phi

    try:
        return from_fields(Phi, fields)
    except ValueError as err:
        parser().error(f"--phi {err}")


def cmd_evaluate(argv: list[str]) -> int:
    from gnnreg.experiments.evaluate_checkpoints import print_report, run_evaluation

    data_overrides, rest = split_data_overrides(argv)
    args = parser().parse_args(rest)
    if not args.checkpoint and not args.niftyreg and not args.centre_alignment and not args.affine_icp:
        from gnnreg.models import resolve_checkpoint

        args.checkpoint = [str(resolve_checkpoint(None))]  # no method named: the shipped model
    if args.name and len(args.name) != len(args.checkpoint):
        parser().error("--name must be given once per --checkpoint")
    phi = None if args.phi is None else phi_from_fields(args.phi)
    rep = run_evaluation(args.config, args.out, checkpoints=args.checkpoint, names=args.name,
                         niftyreg=args.niftyreg, niftyreg_threads=args.niftyreg_threads,
                         niftyreg_affine_init=args.niftyreg_affine_init, centre_alignment=args.centre_alignment,
                         affine_icp=args.affine_icp,
                         split=args.split, n_pairs=args.n_pairs, seed=args.seed, wandb=args.wandb,
                         data_overrides=data_overrides, phi=phi)
    print_report(rep, args.out)
    return 0
