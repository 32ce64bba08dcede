"""Collect every finished run of a profile (``<results>/<profile>/<name>/seed<k>/DONE``) into the
paper's tables, under ``<results>/<profile>/tables/`` as Markdown, LaTeX and CSV:

* ``table3_ablation``: Table 3 (TRE-reference, TRE-pair, HD, ASSD, Dice) in the paper's row order,
  each cell mean±std pooled over all seeds' test values (TRE: every (case, sub-region) value, as the
  paper's "average TRE on all sub-regions"), best bold;
* ``table3_ablation_seed_spread``: the same columns as mean±std over seeds of each seed's mean, i.e.
  the seed-to-seed spread (a bare mean where there is one seed);
* ``appendix_tre_reference`` / ``appendix_tre_pair``: the appendix TRE tables per sub-region over
  "Ours" and the baselines, pooled over seeds, best bold.

``<results>/<profile>/figures/convergence_<name>.png`` plots each learning baseline's validation
Dice and TRE-reference against the training step (from its runs' ``metrics.csv``, one line per seed,
centre alignment on the same validation crops dashed): the evidence its step budget converged.

Only runs marked ``DONE`` are read (a run being fitted or evaluated by a runner, or one a killed runner
left, has none). ``runs_used.json`` lists every run folder used (experiment, label, seed, git commits),
and under ``left_out`` every planned run and every run folder without ``DONE``, with why (claimed by a
runner, fitted but not evaluated, fit not finished, not run); the same list is printed.
The tables are also logged to a wandb run (``aggregate-<profile>``,
offline unless ``WANDB_MODE`` says otherwise) as ``wandb.Table``s, formatted and numeric, with one
bar chart per Table 3 column (TRE-reference, TRE-pair, HD, ASSD, Dice by method) for the dashboard.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from gnnreg.atomic import atomic_write
from gnnreg.evaluation.tables import Table, build_table, table_ablation, table_tre, write_table
from gnnreg.experiments.registry import ABLATIONS, BASELINES, EXPERIMENTS, PROFILES, get_profile
from gnnreg.experiments.runs import DONE, FIT_DONE, planned_runs

__all__ = ["FinishedRun", "aggregate", "build_tables", "convergence_figures", "finished_runs", "left_out",
           "load_metrics", "validation_curves"]

_TABLE3_KEYS = ("tre_reference", "tre_pair", "HD", "ASSD", "Dice")
_COLUMNS = {"tre_reference": "TRE-reference", "tre_pair": "TRE-pair", "HD": "HD", "ASSD": "ASSD", "Dice": "Dice"}


@dataclass(frozen=True)
class FinishedRun:
    name: str
    label: str
    seed: int
    folder: Path
    done: dict


def finished_runs(profile_dir: Path) -> list[FinishedRun]:
    """Every ``<name>/seed<k>/`` with a ``DONE`` marker under ``profile_dir``, for known experiments,
    in registry order then seed."""
    runs = []
    for name, exp in EXPERIMENTS.items():
        for done in sorted((profile_dir / name).glob(f"seed*/{DONE}")):
            seed = done.parent.name.removeprefix("seed")
            if not seed.isdigit():
                continue
            try:
                info = json.loads(done.read_text())
            except ValueError as exc:
                raise ValueError(f"{done}: unreadable DONE marker ({exc})") from None
            runs.append(FinishedRun(name, exp.label, int(seed), done.parent, info))
    return sorted(runs, key=lambda r: (list(EXPERIMENTS).index(r.name), r.seed))


def load_metrics(runs: list[FinishedRun]) -> dict[str, pd.DataFrame]:
    """The runs' ``metrics/{vertebra,tre_reference,tre_pair}.csv`` concatenated, rows of each run's own
    method only (named by its label), with a ``seed`` column."""
    frames: dict[str, list[pd.DataFrame]] = {"vertebra": [], "tre_reference": [], "tre_pair": []}
    for run in runs:
        for kind in frames:
            path = run.folder / "metrics" / f"{kind}.csv"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing, although {run.folder / DONE} exists")
            df = pd.read_csv(path)
            df = df[df["method"] == run.label]
            if df.empty and kind != "tre_pair":
                raise ValueError(f"{path}: no rows for method {run.label!r}")
            frames[kind].append(df.assign(seed=run.seed))
    cols = ["method", "case", "metric", "value", "seed"]
    return {k: pd.concat(v, ignore_index=True) if v else pd.DataFrame(columns=cols) for k, v in frames.items()}


def _table3_rows(metrics: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Long rows with Table 3's metric keys: every sub-region TRE value becomes ``tre_reference`` /
    ``tre_pair`` (the pooled average), HD / ASSD / Dice come per vertebra."""
    vert = metrics["vertebra"]
    parts = [vert[vert["metric"].isin(["HD", "ASSD", "Dice"])]]
    parts += [metrics[k].assign(metric=k) for k in ("tre_reference", "tre_pair") if not metrics[k].empty]
    return pd.concat(parts, ignore_index=True)


def _seed_means(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per (method, seed, metric): that seed's mean, with the seed as the ``case``."""
    means = rows.groupby(["method", "seed", "metric"], as_index=False)["value"].mean()
    return means.assign(case=[f"seed{s}" for s in means["seed"]])


def build_tables(metrics: dict[str, pd.DataFrame]) -> dict[str, Table]:
    """The four tables (module docstring) from :func:`load_metrics`' frames; tables whose methods
    have no rows are left out."""
    tables: dict[str, Table] = {}
    ablation_labels = {e.label for e in ABLATIONS}
    rows = _table3_rows(metrics)
    rows3 = rows[rows["method"].isin(ablation_labels)]
    present = set(rows3["metric"])
    keys = {k: v for k, v in _COLUMNS.items() if k in present}
    if not rows3.empty:
        tables["table3_ablation"] = table_ablation(rows3)
        order = list(tables["table3_ablation"].mean.index)
        tables["table3_ablation_seed_spread"] = build_table(
            _seed_means(rows3), keys, methods=order, bold=None,
            caption="Ablation study: mean±std over seeds of each seed's mean (the seed-to-seed spread).")
    appendix = [e.label for e in (ABLATIONS[0], *BASELINES)]
    for kind, caption in (("tre_reference", "TRE results in Reference to target registration."),
                          ("tre_pair", "TRE results in Pairwise image registration.")):
        df = metrics[kind]
        df = df[df["method"].isin(appendix)]
        if not df.empty:
            methods = [m for m in appendix if m in set(df["method"])]
            tables[f"appendix_{kind}"] = table_tre(df, methods=methods, caption=caption)
    return tables


def validation_curves(run: FinishedRun) -> tuple[pd.DataFrame, dict[str, tuple[float, float]]]:
    """The validation rows of a run's ``metrics.csv`` (CSVLogger) as columns ``seed``, ``step``,
    ``dice``, ``tre_reference``, and centre alignment's ``(dice, tre)`` on the same crops where the run
    logged it (``val/dice_centre``, ``val/tre_reference_centre``); empty without a ``metrics.csv``."""
    path = run.folder / "metrics.csv"
    cols = ["seed", "step", "dice", "tre_reference"]
    if not path.is_file():
        return pd.DataFrame(columns=cols), {}
    df = pd.read_csv(path)
    if "val/dice" not in df:
        return pd.DataFrame(columns=cols), {}
    df = df[df["val/dice"].notna()]
    curves = pd.DataFrame({"seed": run.seed, "step": df["step"], "dice": df["val/dice"],
                           "tre_reference": df.get("val/tre_reference", pd.Series(float("nan"), index=df.index))})
    reference = {}
    if {"val/dice_centre", "val/tre_reference_centre"} <= set(df.columns):
        reference["centre alignment"] = (float(df["val/dice_centre"].mean()),
                                         float(df["val/tre_reference_centre"].mean()))
    return curves, reference


def convergence_figures(runs: list[FinishedRun], out: Path) -> list[Path]:
    """One ``convergence_<name>.png`` per learning baseline with a logged validation curve."""
    from gnnreg.evaluation.figures import convergence

    paths = []
    for exp in BASELINES:
        parts = [validation_curves(r) for r in runs if r.name == exp.name and exp.trains]
        curves = [c for c, _ in parts if not c.empty]
        if curves:
            reference = next((ref for _, ref in parts if ref), {})
            paths.append(convergence(pd.concat(curves, ignore_index=True), out / f"convergence_{exp.name}.png",
                                     f"{exp.label}: validation during training", reference))
    return paths


def left_out(profile: str, profile_dir: Path, runs: list[FinishedRun]) -> dict[str, str]:
    """``{"<name>/seed<k>": why}`` for the runs ``all`` plans for the seeds seen and the run folders on
    disk that have no ``DONE``."""
    have = {(r.name, r.seed) for r in runs}
    spec = get_profile(profile) if profile in PROFILES else None
    plan = planned_runs(sorted({r.seed for r in runs}), baseline_seeds=spec.baseline_seeds if spec else None)
    on_disk = [(name, int(f.name[4:])) for name in EXPERIMENTS for f in sorted((profile_dir / name).glob("seed*"))
               if f.name[4:].isdigit() and f.is_dir()]
    keys = dict.fromkeys((n, s) for n, s in [*plan, *on_disk] if (n, s) not in have)
    return {f"{n}/seed{s}": _why_not_done(profile_dir / n / f"seed{s}") for n, s in keys}


def _why_not_done(folder: Path) -> str:
    from gnnreg.experiments.claim import describe, read_claim

    claim = read_claim(folder)
    if claim is not None:
        return f"running: claimed by {describe(claim)}"
    if (folder / FIT_DONE).is_file():
        return f"fitted but not evaluated (no {DONE})"
    if any((folder / "checkpoints").glob("*.ckpt")):
        return f"fit not finished (no {FIT_DONE})"
    return "not run" if not folder.is_dir() else f"started, nothing finished (no {DONE})"


def aggregate(profile: str, results: str | Path = "results", wandb: bool = True, log=print) -> dict[str, Table]:
    """Write ``<results>/<profile>/tables/*`` and ``runs_used.json`` from every finished run (and log
    the tables to wandb); returns the tables by file stem."""
    profile_dir = Path(results) / profile
    runs = finished_runs(profile_dir)
    if not runs:
        raise FileNotFoundError(f"{profile_dir}: no finished runs (no */seed*/{DONE}); run "
                                f"'gnnreg experiment all --profile {profile}' first")
    tables = build_tables(load_metrics(runs))
    out = profile_dir / "tables"
    for stem, table in tables.items():
        write_table(table, out, stem)
    figures = convergence_figures(runs, profile_dir / "figures")
    used = {
        "profile": profile,
        "runs": [{"experiment": r.name, "label": r.label, "seed": r.seed,
                  "folder": str(r.folder.relative_to(profile_dir)),
                  "fit_git_commit": r.done.get("fit_git_commit"), "fit_git_dirty": r.done.get("fit_git_dirty"),
                  "evaluate_git_commit": r.done.get("evaluate_git_commit"),
                  "configs": r.done.get("configs")} for r in runs],
        "left_out": left_out(profile, profile_dir, runs),
        "tables": sorted(tables),
        "figures": [str(p.relative_to(profile_dir)) for p in figures],
    }
    used["missing"] = list(used["left_out"])
    with atomic_write(profile_dir / "runs_used.json") as tmp:
        tmp.write_text(json.dumps(used, indent=2))
    for stem, table in tables.items():
        log(f"\n## {stem}\n\n{table.caption}\n\n{table.to_markdown()}")
    if used["left_out"]:
        log("left out of the tables (no DONE): " + ", ".join(f"{k} ({why})" for k, why in used["left_out"].items()))
    if wandb:
        _log_wandb(profile, profile_dir, tables, used)
    if figures:
        log(f"wrote {len(figures)} convergence figures to {profile_dir / 'figures'}/")
    log(f"wrote {out}/ ({', '.join(sorted(tables))}) and {profile_dir / 'runs_used.json'}")
    return tables


def _log_wandb(profile: str, profile_dir: Path, tables: dict[str, Table], used: dict) -> None:
    import wandb

    os.environ.setdefault("WANDB_MODE", "offline")
    os.environ.setdefault("WANDB_SILENT", "true")
    run = wandb.init(project="gnnreg", name=f"aggregate-{profile}", job_type="aggregate", dir=str(profile_dir),
                     config={"profile": profile, "runs": [f"{r['experiment']}/seed{r['seed']}" for r in used["runs"]]},
                     reinit="finish_previous")
    try:
        payload = {}
        for stem, table in tables.items():
            cells = table.cells().rename(columns=dict(table.labels)).reset_index()
            payload[f"tables/{stem}"] = wandb.Table(dataframe=cells.astype(str))
            numbers = wandb.Table(dataframe=table.to_csv_frame())
            payload[f"numbers/{stem}"] = numbers
            if stem == "table3_ablation":  # the dashboard's comparison: one bar chart per column
                for key, label in table.labels.items():
                    payload[f"charts/{stem}/{key}"] = wandb.plot.bar(
                        numbers, "method", f"{key}_mean", title=f"Table 3: {label} (mean over cases and seeds)")
        run.log(payload)
    finally:
        run.finish()
