"""``gnnreg experiment``: the ablation and baseline runs behind Table 3 and the appendix TRE tables.

    gnnreg experiment run NAME --profile P --seed S     fit + evaluate one run (skips a finished one,
                                                         waits for one another runner holds)
    gnnreg experiment all --profile P [--seeds 0 1] [--only NAME ...]   every ablation and baseline
    gnnreg experiment aggregate --profile P             the tables from every finished run
    gnnreg experiment list                               the experiment names and their row labels
    gnnreg experiment sweep-agent --name=NAME --seed=S  what a wandb sweep's ``command`` runs

Runs land in ``results/<profile>/<name>/seed<k>/`` (see :mod:`gnnreg.experiments.runs`), tables in
``results/<profile>/tables/``. ``python -m gnnreg.cli.experiments ...`` is the same program (the
sweeps call it so).
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as gnnreg.cli: before numpy is imported

DESCRIPTION = "ablation and baseline experiments: run, run all, aggregate into the paper's tables, sweep agent"


def _add_locations(p: argparse.ArgumentParser) -> None:
    from gnnreg.experiments.runs import add_location_arguments

    p.add_argument("--profile", default=os.environ.get("GNNREG_PROFILE", "cpu"), choices=["smoke", "cpu", "paper"],
                   help="configs/<profile>.yaml (default: $GNNREG_PROFILE or cpu)")
    add_location_arguments(p)
    p.add_argument("--no-wandb", action="store_true", help="no wandb logging (default: offline unless WANDB_MODE)")


def parser() -> argparse.ArgumentParser:
    from gnnreg.experiments.registry import EXPERIMENTS

    p = argparse.ArgumentParser(prog="gnnreg experiment", description=DESCRIPTION)
    sub = p.add_subparsers(dest="action", required=True)
    run = sub.add_parser("run", help="fit and evaluate one experiment for one seed")
    run.add_argument("name", choices=list(EXPERIMENTS))
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--n-pairs", type=int, default=None, help="random test pairs (default: the profile's)")
    _add_locations(run)
    every = sub.add_parser("all", help="every ablation and baseline for every seed (finished runs are skipped)")
    every.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    every.add_argument("--only", nargs="+", choices=list(EXPERIMENTS), default=None, help="only these experiments")
    every.add_argument("--n-pairs", type=int, default=None, help="random test pairs (default: the profile's)")
    _add_locations(every)
    agg = sub.add_parser("aggregate", help="Table 3, its seed spread and the appendix TRE tables")
    _add_locations(agg)
    sub.add_parser("list", help="experiment names, row labels and config files")
    sub.add_parser("sweep-agent", add_help=False, help="one run from sweep parameters (see sweeps/*.yaml)")
    return p


def cmd_experiment(argv: list[str]) -> int:
    """``gnnreg experiment ...``; returns the exit status (1: some run failed, 2: bad input)."""
    from data_modules.errors import DataError

    argv = list(argv)
    if argv and argv[0] == "sweep-agent":
        from gnnreg.experiments.sweep import sweep_agent

        return sweep_agent(argv[1:])
    args = parser().parse_args(argv)
    try:
        return _dispatch(args)
    except (DataError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _dispatch(args) -> int:
    from gnnreg.experiments.registry import EXPERIMENTS

    if args.action == "list":
        for name, exp in EXPERIMENTS.items():
            print(f"{name:<22} {exp.label:<22} {exp.group:<9} {' '.join(exp.configs) or '--niftyreg ' + exp.niftyreg}")
        return 0
    from gnnreg.experiments.runs import SIGTERM_STATUS, RunInterrupted, RunSettings, run_all, run_or_wait

    settings = RunSettings(profile=args.profile, data_root=args.data_root, cache_dir=args.cache_dir,
                           results=args.results, wandb=not args.no_wandb, n_pairs=getattr(args, "n_pairs", None),
                           claim_stale_after=args.claim_stale_after)
    if args.action == "aggregate":
        from gnnreg.experiments.aggregate import aggregate

        aggregate(args.profile, settings.results, wandb=not args.no_wandb)
        return 0
    if args.action == "run":
        try:
            run_or_wait(args.name, args.seed, settings)  # a run another runner holds: waited for
        except RuntimeError as exc:  # a failed or SIGTERM-stopped fit/evaluate, or NiftyReg not installed
            print(f"error: {exc}", file=sys.stderr)
            return SIGTERM_STATUS if isinstance(exc, RunInterrupted) else 1
        return 0
    status = run_all(settings, seeds=args.seeds, only=args.only)
    if "interrupted" in status.values():
        return SIGTERM_STATUS
    return 1 if "failed" in status.values() else 0


if __name__ == "__main__":
    sys.exit(cmd_experiment(sys.argv[1:]))
