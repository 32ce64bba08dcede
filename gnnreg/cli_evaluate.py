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
    p.add_argument("--interpolator", choices=["piecewise_linear", "thin_plate"], default=None,
                   help="carry Ours' points with this Phi, not the checkpoint's own (the paper's: piecewise_linear)")
    p.add_argument("--interpolator-smoothing", type=float, default=None,
                   help="the thin-plate Phi's smoothing per vertex pair (with --interpolator thin_plate)")
    p.add_argument("--interpolator-tangential-weight", type=float, default=None,
                   help="the thin-plate Phi's weight of the vertex pairs' tangential misfit (1: isotropic)")
    p.add_argument("--interpolator-centres", type=int, default=None,
                   help="the thin-plate Phi's kernel centres (0: every vertex)")
    p.add_argument("--interpolator-inverse-consistent", choices=["true", "false"], default=None,
                   help="the thin-plate Phi as the mean of the forward spline and the inverse of the backward one")
    return p


def cmd_evaluate(argv: list[str]) -> int:
    from gnnreg.experiments.evaluate import print_report, run_evaluation

    data_overrides, rest = split_data_overrides(argv)
    args = parser().parse_args(rest)
    if not args.checkpoint and not args.niftyreg and not args.centre_alignment and not args.affine_icp:
        from gnnreg.models import resolve_checkpoint

        args.checkpoint = [str(resolve_checkpoint(None))]  # no method named: the shipped model
    if args.name and len(args.name) != len(args.checkpoint):
        parser().error("--name must be given once per --checkpoint")
    thin_plate = (args.interpolator_smoothing, args.interpolator_tangential_weight, args.interpolator_centres,
                  args.interpolator_inverse_consistent)
    if any(v is not None for v in thin_plate) and args.interpolator != "thin_plate":
        parser().error("--interpolator-smoothing / -tangential-weight / -centres / -inverse-consistent need "
                       "--interpolator thin_plate")
    phi = None
    if args.interpolator is not None:
        from gnnreg.registration.phi import Phi

        smoothing, weight, centres, inverse = thin_plate
        try:
            phi = Phi(args.interpolator, smoothing or 0.0, 1.0 if weight is None else weight, centres or 0,
                      inverse == "true")
        except ValueError as err:
            parser().error(str(err))
    rep = run_evaluation(args.config, args.out, checkpoints=args.checkpoint, names=args.name,
                         niftyreg=args.niftyreg, niftyreg_threads=args.niftyreg_threads,
                         niftyreg_affine_init=args.niftyreg_affine_init, centre_alignment=args.centre_alignment,
                         affine_icp=args.affine_icp,
                         split=args.split, n_pairs=args.n_pairs, seed=args.seed, wandb=args.wandb,
                         data_overrides=data_overrides, phi=phi)
    print_report(rep, args.out)
    return 0
