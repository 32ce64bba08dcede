"""Results documents written from run folders, with their provenance: ``gnnreg report``.

A results table is only as good as the record of what produced it, so tables are never typed by
hand: this module reads a run folder and writes a Markdown document whose header says when, on what
machine (CPU model, cores, vector extensions), at which git commit (and whether the tree had
uncommitted changes), by which command and with which package versions the run was made, followed
by the run's own tables. With ``--readme`` it also rewrites the block between
:data:`BEGIN` and :data:`END` of a README with the summary table and a short provenance.

Three kinds of run folder are read:

* a demo run (``gnnreg demo --out DIR``): its evaluation is ``DIR/evaluation``;
* an evaluation (``gnnreg evaluate --out DIR``): ``metrics/summary.csv``, ``tables/*.md`` and
  ``evaluation_info.json``; the checkpoints' training runs add their ``run_info.json``;
* an experiment profile (``gnnreg experiment aggregate``, ``results/<profile>``): ``tables/*.md``
  and ``runs_used.json``, whose runs each hold ``run_info.json`` and ``evaluation_info.json``.

A field a run did not record (older run folders have no machine or command) is printed as "not
recorded", never filled in from the machine that writes the document.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from gnnreg.atomic import atomic_write
from gnnreg.machine import command_line, now

__all__ = ["BEGIN", "END", "RunFolder", "cmd_report", "provenance", "provenance_table", "read_run", "readme_block",
           "replace_block", "results_document", "summary_table"]

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"

#: summary.csv columns shown, their headings, and the factor to the unit of the heading.
SUMMARY_COLUMNS = {
    "tre_reference": ("TRE-reference (mm)", 1.0),
    "tre_pair": ("TRE-pair (mm)", 1.0),
    "landmarks_reference": ("landmarks, reference (mm)", 1.0),
    "landmarks_pair": ("landmarks, pair (mm)", 1.0),
    "Dice": ("Dice (%)", 100.0),
    "HD": ("HD (mm)", 1.0),
    "ASSD": ("ASSD (mm)", 1.0),
}
_DECIMALS = {"Dice": 1}

#: The evaluation's tables in the order a reader wants them, then any other ``tables/*.md``.
EVALUATION_TABLES = ("table1_vertebra_segmentation", "table2_subregion_hd", "appendix_tre_reference",
                     "appendix_tre_pair", "landmarks_tre_reference", "landmarks_tre_pair", "tre_tests",
                     "landmark_tests")
AGGREGATE_TABLES = ("table3_ablation", "table3_ablation_seed_spread", "appendix_tre_reference",
                    "appendix_tre_pair")


class RunFolder:
    """A run folder's tables and the provenance records (JSON dicts) of every step that made it."""

    def __init__(self, path: Path, kind: str, tables_dir: Path, summary: pd.DataFrame | None,
                 records: list[tuple[str, dict]]):
        self.path, self.kind, self.tables_dir, self.summary, self.records = path, kind, tables_dir, summary, records

    def tables(self) -> list[tuple[str, str]]:
        """``(stem, markdown)`` of the folder's ``tables/*.md``, known stems first."""
        order = AGGREGATE_TABLES if self.kind == "experiments" else EVALUATION_TABLES
        found = {p.stem: p for p in sorted(self.tables_dir.glob("*.md"))}
        stems = [s for s in order if s in found] + [s for s in found if s not in order]
        return [(s, found[s].read_text().strip()) for s in stems]


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except ValueError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None


def _checkpoint_folder(checkpoint: str, run: Path) -> Path:
    """The training run folder of an evaluated checkpoint (``RUN/checkpoints/x.ckpt``). A relative
    path was relative to the evaluation's working folder, unknown here: it is looked up from the
    run folder ``run`` upwards first (the run's own tree), then from the current folder."""
    folder = Path(checkpoint).parent.parent
    if folder.is_absolute():
        return folder
    for base in [run.resolve(), *run.resolve().parents]:
        if (base / folder / "run_info.json").is_file():
            return base / folder
    return folder


def _training_records(info: dict, extra: list[Path], run: Path = Path(".")) -> list[tuple[str, dict]]:
    """The ``run_info.json`` of each evaluated checkpoint's run folder (:func:`_checkpoint_folder`)
    and of the folders in ``extra``."""
    folders = [_checkpoint_folder(c, run) for c in info.get("checkpoints", []) if Path(c).parent.name == "checkpoints"]
    out, seen = [], set()
    for folder in [*folders, *extra]:
        record = _json(folder / "run_info.json")
        key = folder.resolve()
        if record and key not in seen:
            seen.add(key)
            out.append((f"training ({folder.name})", record))
    return out


def read_run(path: str | Path) -> RunFolder:
    """The run folder at ``path`` (a demo run, an evaluation or an experiment profile). Raises
    ``FileNotFoundError`` naming the folder when it is none of them."""
    path = Path(path)
    evaluation = path / "evaluation" if (path / "evaluation" / "metrics" / "summary.csv").is_file() else path
    if (evaluation / "metrics" / "summary.csv").is_file():
        info = _json(evaluation / "evaluation_info.json")
        records = [("evaluation", info)] if info else []
        kind = "demo" if evaluation != path else "evaluation"
        runs = sorted(p.parent for p in path.glob("*/run_info.json")) if kind == "demo" else []
        records += _training_records(info, runs, path)
        return RunFolder(path, kind, evaluation / "tables", pd.read_csv(evaluation / "metrics" / "summary.csv"),
                         records)
    if (path / "runs_used.json").is_file():
        used = _json(path / "runs_used.json")
        records = []
        for run in used.get("runs", []):
            folder = path / run["folder"]
            for name, stage in (("run_info.json", "training"), ("evaluation_info.json", "evaluation")):
                record = _json(folder / name)
                if record:
                    records.append((f"{stage} ({run['folder']})", record))
        return RunFolder(path, "experiments", path / "tables", None, records)
    raise FileNotFoundError(f"{path}: not a run folder (no metrics/summary.csv, evaluation/metrics/summary.csv "
                            "or runs_used.json)")


def summary_table(summary: pd.DataFrame) -> str:
    """The summary as a Markdown table: one row per method, each column ``mean ± std`` (Dice in %,
    one decimal; distances in mm, two), the best mean of each column in bold (ties all bold)."""
    cols = [c for c in SUMMARY_COLUMNS if c in summary.columns and summary[c].notna().any()]
    cells = pd.DataFrame(index=summary.index, columns=cols, dtype=object)
    for c in cols:
        scale, decimals = SUMMARY_COLUMNS[c][1], _DECIMALS.get(c, 2)
        mean = summary[c] * scale
        std = summary.get(f"{c}_std", pd.Series(np.nan, index=summary.index)) * scale
        shown = pd.Series([float(f"{v:.{decimals}f}") for v in mean], index=mean.index)  # as printed: decides the bold
        best = shown.max() if c == "Dice" else shown.min()
        for i in summary.index:
            if np.isnan(mean[i]):
                cells.loc[i, c] = "–"
                continue
            text = f"{mean[i]:.{decimals}f}" + ("" if np.isnan(std[i]) else f" ± {std[i]:.{decimals}f}")
            cells.loc[i, c] = f"**{text}**" if shown[i] == best else text
    head = ["method", *(SUMMARY_COLUMNS[c][0] for c in cols)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i in summary.index:
        lines.append("| " + " | ".join([str(summary.loc[i, "method"]), *(cells.loc[i, c] for c in cols)]) + " |")
    return "\n".join(lines)


def _distinct(records: list[tuple[str, dict]], key: str) -> list:
    out = []
    for _, r in records:
        value = r.get(key)
        if value is not None and value not in out:
            out.append(value)
    return out


def _commit(record: dict) -> str | None:
    commit = record.get("git_commit")
    if commit is None:
        return None
    return commit[:12] + (" (with uncommitted changes)" if record.get("git_dirty") else "")


def _machine(m: dict) -> str:
    flags = ", ".join(m.get("vector_flags") or []) or "none of AVX2/AVX-512/AMX"
    text = f"{m.get('cpu', 'unknown CPU')}, {m.get('cores', '?')} cores ({flags})"
    return text + (f"; GPU {m['gpu']}" if m.get("gpu") else "")


def provenance(run: RunFolder) -> dict[str, str]:
    """Date, machine, commit, command, Python and package versions of the run as text, each value
    once, with the steps that share it named where the steps differ."""
    recs = run.records

    def field(values: list[str]) -> str:
        return "; ".join(f"`{v}`" if v else v for v in values) if values else "not recorded"

    def by_step(fmt) -> str:
        seen: dict[str, list[str]] = {}
        for step, r in recs:
            value = fmt(r)
            if value is not None:
                seen.setdefault(value, []).append(step)
        if not seen:
            return "not recorded"
        if len(seen) == 1:
            return next(iter(seen))
        return "; ".join(f"{v} ({', '.join(steps)})" for v, steps in seen.items())

    dates = sorted(_distinct(recs, "date"))
    date = "not recorded" if not dates else dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"
    packages = _distinct(recs, "packages")
    pkg = ", ".join(f"{k} {v}" for k, v in packages[0].items()) if packages else "not recorded"
    if len(packages) > 1:
        pkg += f" (and {len(packages) - 1} other version set(s) among the steps)"
    return {"run folder": f"`{run.path}`", "date (UTC)": date,
            "machine": by_step(lambda r: _machine(r["machine"]) if r.get("machine") else None),
            "git commit": by_step(_commit), "command": field(_distinct(recs, "command")),
            "Python": ", ".join(_distinct(recs, "python")) or "not recorded", "packages": pkg}


def provenance_table(run: RunFolder) -> str:
    """:func:`provenance` as a two-column Markdown table."""
    return "\n".join(["| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in provenance(run).items())])


def results_document(run: RunFolder, title: str | None = None, writer: str | None = None) -> str:
    """The whole document: title, how it was written, provenance, summary, every table of the run."""
    title = title or f"Results: {run.path.name}"
    parts = [f"# {title}", "",
             f"Written by `{writer or command_line()}` on {now()} from the run folder; re-run that command "
             "to update it, do not edit it by hand.", "", "## Provenance", "", provenance_table(run)]
    if run.summary is not None:
        parts += ["", "## Summary", "",
                  "Mean ± std over the test vertebrae (TRE-reference, Dice, HD, ASSD) or ordered pairs "
                  "(TRE-pair), pooled over sub-regions or landmarks; the best mean of each column in bold.",
                  "", summary_table(run.summary)]
    for stem, markdown in run.tables():
        parts += ["", f"## {stem}", "", markdown]
    return "\n".join(parts) + "\n"


def readme_block(run: RunFolder, document: str | None = None) -> str:
    """The README's results block: the summary (Table 3 for an experiment profile), the machine, the
    commit and the command in three lines, and a link to the full document."""
    if run.summary is not None:
        table = summary_table(run.summary)
    else:
        table = dict(run.tables()).get("table3_ablation")
        if table is None:
            raise FileNotFoundError(f"{run.tables_dir}: no table3_ablation.md to show")
    prov = provenance(run)
    # the command that made the run folder: the evaluation's (a demo's own), else every step's
    first = run.records[0][1].get("command") if run.records and run.kind != "experiments" else None
    lines = [BEGIN, "", table, "",
             f"Machine: {prov['machine']}. Commit: {prov['git commit']}. Date: {prov['date (UTC)']}.",
             f"Command: {f'`{first}`' if first else prov['command']}."]
    if document:
        lines.append(f"All tables and the full provenance: [{document}]({document}).")
    return "\n".join([*lines, "", END])


def replace_block(text: str, block: str, where: str = "README") -> str:
    """``text`` with the part from :data:`BEGIN` to :data:`END` (markers included) replaced by
    ``block``. Raises ``ValueError`` when the markers are missing or out of order."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{where}: no results block (a line '{BEGIN}' followed by a line '{END}')")
    return text[:start] + block + text[end + len(END):]


def cmd_report(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="gnnreg report", description=(
        "write a results document (Markdown, with the run's date, machine, commit, command and versions) "
        "from a run folder, and optionally rewrite a README's results block"))
    p.add_argument("--run", type=Path, required=True,
                   help="a run folder: gnnreg demo's --out, gnnreg evaluate's --out, or results/<profile>")
    p.add_argument("--out", type=Path, required=True, help="the Markdown document to write")
    p.add_argument("--readme", type=Path, default=None,
                   help=f"also rewrite this file's block between '{BEGIN}' and '{END}'")
    p.add_argument("--title", default=None)
    args = p.parse_args(argv)
    run = read_run(args.run)
    writer = command_line(["gnnreg", "report", *argv])
    text = results_document(run, args.title, writer)
    readme = None
    if args.readme is not None:
        try:
            current = args.readme.read_text()
        except OSError as exc:
            raise FileNotFoundError(f"{args.readme}: {exc.strerror}") from None
        link = Path(os.path.relpath(args.out.resolve(), args.readme.resolve().parent)).as_posix()
        readme = replace_block(current, readme_block(run, link), str(args.readme))
    with atomic_write(args.out) as tmp:
        tmp.write_text(text)
    if readme is not None:
        with atomic_write(args.readme) as tmp:
            tmp.write_text(readme)
    print(f"wrote {args.out}" + (f" and the results block of {args.readme}" if readme is not None else ""))
    return 0
