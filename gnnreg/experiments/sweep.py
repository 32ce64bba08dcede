"""The entry point a wandb sweep agent runs (``sweeps/*.yaml``): one experiment for one seed.

LightningCLI has no wandb-sweep integration (a sweep hands its parameters over as ``--key=value``
arguments or through ``wandb.config``, neither of which names a LightningCLI config), so the sweep
does not parametrise ``gnnreg fit`` directly. Its parameters are the experiment ``name`` and the
``seed`` (and optionally the ``profile``); this module resolves them to the same
:func:`gnnreg.experiments.runs.run_or_wait` that ``gnnreg experiment run`` uses, so a sweep run
and a ``make ablation-all`` run of the same (name, seed) write the same folder, skip each other's
finished work and wait for each other's claimed run.

Parameters come from the command line (the sweep's ``command`` passes ``${args}``, i.e.
``--name=ours --seed=0``) or, when a name is missing and the process was started by ``wandb agent``
(``WANDB_SWEEP_ID`` is set), from ``wandb.config``. Under an agent the fit's WandbLogger attaches to
the agent's run, and the run's summary receives the evaluation's headline numbers (TRE-reference,
TRE-pair, Dice, HD, ASSD) so the sweep dashboard compares the rows. Data root, cache and results
root follow ``GNNREG_DATA_ROOT``, ``GNNREG_CACHE_DIR`` and ``GNNREG_RESULTS`` (or the flags).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from gnnreg.experiments.registry import EXPERIMENTS, PROFILES, get
from gnnreg.experiments.runs import RunSettings, add_location_arguments, run_folder, run_or_wait

__all__ = ["parser", "sweep_agent"]

SUMMARY_KEYS = ("tre_reference", "tre_pair", "Dice", "HD", "ASSD")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gnnreg experiment sweep-agent",
                                description="run one experiment for one seed, as a wandb sweep agent does")
    p.add_argument("--name", choices=list(EXPERIMENTS), help="experiment name (default: wandb.config.name)")
    p.add_argument("--seed", type=int, default=None, help="training seed (default: wandb.config.seed or 0)")
    p.add_argument("--profile", choices=list(PROFILES), default=None,
                   help="profile (default: wandb.config.profile, $GNNREG_PROFILE or cpu)")
    add_location_arguments(p)
    return p


def _summary(folder: Path, label: str) -> dict[str, float]:
    import pandas as pd

    path = folder / "metrics" / "summary.csv"
    if not path.is_file():
        return {}
    df = pd.read_csv(path)
    row = df[df["method"] == label]
    return {k: float(row[k].iloc[0]) for k in SUMMARY_KEYS if k in row and len(row)}


def sweep_agent(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    under_agent = bool(os.environ.get("WANDB_SWEEP_ID"))
    run = None
    params = {"name": args.name, "seed": args.seed, "profile": args.profile}
    if under_agent:
        import wandb

        os.environ.setdefault("WANDB_SILENT", "true")
        run = wandb.init(job_type="sweep-run")
        params = {k: v if v is not None else run.config.get(k) for k, v in params.items()}
    if params["name"] is None:
        parser().error("--name is required outside a wandb sweep")
    exp = get(params["name"])
    seed = 0 if params["seed"] is None else int(params["seed"])
    profile = params["profile"] or os.environ.get("GNNREG_PROFILE") or "cpu"
    settings = RunSettings(profile=profile, data_root=args.data_root, cache_dir=args.cache_dir,
                           results=args.results, wandb=True, claim_stale_after=args.claim_stale_after)
    try:
        run_or_wait(exp.name, seed, settings)  # another agent on the same run: waited for, then skipped
        if run is not None:
            run.config.update({"name": exp.name, "label": exp.label, "seed": seed, "profile": profile},
                              allow_val_change=True)
            run.summary.update(_summary(run_folder(settings, exp.name, seed), exp.label))
    finally:
        if run is not None:
            run.finish()
    return 0
