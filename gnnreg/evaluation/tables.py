"""The paper's result tables from long-format per-case results.

Input: a :class:`pandas.DataFrame` with one row per (method, case, metric) and columns
``method``, ``case`` (or any ``pair_key``, e.g. ``pair`` for pairwise registration), ``metric``
and ``value``. Metric keys: ``HD``, ``ASSD``, ``Dice`` (a fraction in [0, 1], shown as %),
the sub-region names ``SP``..``VB`` (Table 2 HD, appendix TRE tables) and ``tre_reference`` /
``tre_pair`` (Table 3, one row per (case, sub-region) so the mean pools all sub-regions as the
paper's "average TRE on all sub-regions"). Pass each builder the rows of its own experiment.

Each cell is ``mean±std`` over all rows of that (method, metric), std with ddof=1, two decimals.
Bold marks either

* ``"best"``: per column the lowest mean (highest for Dice), ties all bold (Table 3, appendix), or
* ``"significance"``: the reference method's cell when its paired t-test
  (:func:`gnnreg.evaluation.stats.paired_tests`, Bonferroni over all comparisons of the table,
  alpha = 0.001) is significant against *every* other method of the table *and* its mean is better
  (Tables 1, 2 -- the paper bolds only "Ours").

:func:`write_table` writes ``stem.md``, ``stem.tex`` and ``stem.csv``, each atomically.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from gnnreg import SUBREGIONS
from gnnreg.atomic import atomic_write
from gnnreg.evaluation.stats import paired_tests

__all__ = [
    "ABLATION_METHODS",
    "HIGHER_IS_BETTER",
    "Table",
    "build_table",
    "table_ablation",
    "table_landmarks",
    "table_subregion_hd",
    "table_tre",
    "table_vertebra_segmentation",
    "write_table",
]

#: Row order of Table 3 (the paper's), then our extra rows "Ours + global" (ours with a learnt
#: global pre-alignment), "Ours + pose init" (the classical ICP pose stage) and "Ours + pose + part"
#: (the pose stage and the part-aware Chamfer), which are optional.
ABLATION_METHODS: tuple[str, ...] = (
    "Ours",
    "Variable ref.",
    "w/o norm. feat.",
    "Constant λ_vox",
    "Classical chamfer",
    "Laplacian",
    "w/o disp. reg.",
    "Constant λ_edge",
    "Ours + global",
    "Ours + pose init",
    "Ours + pose + part",
)

#: Metrics where a larger value is better; every other metric is a distance.
HIGHER_IS_BETTER: frozenset[str] = frozenset({"Dice"})

_PERCENT = {"Dice": 100.0}
_VERTEBRA_COLUMNS = {"HD": "HD (mm)", "ASSD": "ASSD (mm)", "Dice": "Dice (%)"}
_ABLATION_COLUMNS = {
    "tre_reference": "TRE-reference",
    "tre_pair": "TRE-pair",
    "HD": "HD",
    "ASSD": "ASSD",
    "Dice": "Dice",
}
_SUBREGION_COLUMNS = {name: name for name in SUBREGIONS}


@dataclass(frozen=True)
class Table:
    """A results table: ``mean``, ``std`` (floats) and ``bold`` (bools), each a DataFrame indexed
    by method (row order = table order) with metric keys as columns; ``labels`` maps a key to its
    column header; LaTeX output is cut into blocks of ``split`` columns (the paper's two halves)."""

    mean: pd.DataFrame
    std: pd.DataFrame
    bold: pd.DataFrame
    labels: Mapping[str, str]
    caption: str = ""
    split: int | None = None
    n: pd.DataFrame | None = None  #: number of values behind each cell

    def cells(self, style: str = "markdown") -> pd.DataFrame:
        """Formatted ``mean±std`` strings; ``style`` is ``"markdown"`` or ``"latex"``."""
        pm, wrap = {"markdown": ("±", "**{}**"), "latex": ("$\\pm$", "\\textbf{{{}}}")}[style]
        out = pd.DataFrame(index=self.mean.index, columns=self.mean.columns, dtype=object)
        for key in self.mean.columns:
            for method in self.mean.index:
                m, s = self.mean.at[method, key], self.std.at[method, key]
                text = "–" if np.isnan(m) else f"{m:.2f}" if np.isnan(s) else f"{m:.2f}{pm}{s:.2f}"
                out.at[method, key] = wrap.format(text) if self.bold.at[method, key] else text
        return out

    def to_markdown(self) -> str:
        cells = self.cells("markdown").rename(columns=dict(self.labels))
        cells.index.name = ""
        return cells.to_markdown() + "\n"

    def to_latex(self) -> str:
        cells = self.cells("latex")
        keys = list(cells.columns)
        step = self.split or len(keys)
        blocks = [keys[i : i + step] for i in range(0, len(keys), step)]
        lines = [f"% {latex_escape(self.caption)}"] if self.caption else []
        lines += [f"\\begin{{tabular}}{{l{'c' * step}}}", "\\hline"]
        for block in blocks:
            header = [""] + [latex_escape(self.labels[k]) for k in block] + [""] * (step - len(block))
            lines += [" & ".join(header) + " \\\\ \\hline"]
            for method in cells.index:
                row = (
                    [latex_escape(str(method))] + list(cells.loc[method, block]) + [""] * (step - len(block))
                )
                lines.append(" & ".join(row) + " \\\\")
            lines.append("\\hline")
        lines.append("\\end{tabular}")
        return "\n".join(lines) + "\n"

    def to_csv_frame(self) -> pd.DataFrame:
        """Numeric frame: ``method`` then ``<key>_mean``, ``<key>_std`` per column."""
        data = {"method": list(self.mean.index)}
        for key in self.mean.columns:
            data[f"{key}_mean"] = self.mean[key].to_numpy(dtype=float)
            data[f"{key}_std"] = self.std[key].to_numpy(dtype=float)
        return pd.DataFrame(data)


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "±": r"$\pm$",
}


def latex_escape(text: str) -> str:
    """Escape LaTeX specials; ``λ_name`` becomes ``$\\lambda_{\\text{name}}$``."""
    parts = re.split(r"λ_(\w+)", text)  # odd items are the captured subscripts
    out = []
    for i, part in enumerate(parts):
        if i % 2:
            out.append(f"$\\lambda_{{\\text{{{latex_escape(part)}}}}}$")
        else:
            out.append("".join(_LATEX_SPECIAL.get(c, c) for c in part))
    return "".join(out)


def _method_order(results: pd.DataFrame, methods: Sequence[str] | None) -> list[str]:
    present = list(pd.unique(results["method"]))
    if methods is None:
        return present
    missing = [m for m in methods if m not in present]
    if missing:
        raise ValueError(f"results: no rows for method(s) {missing}; present: {present}")
    return list(methods)


def build_table(
    results: pd.DataFrame,
    columns: Mapping[str, str],
    *,
    methods: Sequence[str] | None = None,
    bold: str | None = "best",
    reference: str = "Ours",
    alpha: float = 0.001,
    pair_key: str = "case",
    caption: str = "",
    split: int | None = None,
) -> Table:
    """Aggregate ``results`` into a :class:`Table` with metric keys ``columns`` (key -> header).

    ``methods`` fixes the rows and their order (default: order of appearance); ``bold`` is
    ``"best"``, ``"significance"`` or ``None`` (module docstring)."""
    missing = {"method", "metric", "value"} - set(results.columns)
    if missing:
        raise ValueError(f"results: missing column(s) {sorted(missing)}; has {list(results.columns)}")
    keys = list(columns)
    rows = results[results["metric"].isin(keys)]
    absent = [k for k in keys if k not in set(rows["metric"])]
    if absent:
        raise ValueError(f"results: no rows for metric(s) {absent}")
    order = _method_order(rows, methods)
    rows = rows[rows["method"].isin(order)]
    grouped = rows.groupby(["method", "metric"])["value"]
    scale = pd.Series({k: _PERCENT.get(k, 1.0) for k in keys})

    def frame(stat: str) -> pd.DataFrame:
        return grouped.agg(stat).unstack("metric").reindex(index=order, columns=keys).astype(float)

    mean, std, n = frame("mean") * scale, frame("std") * scale, frame("count")
    mean.index.name = std.index.name = n.index.name = "method"
    if bold == "best":
        marks = _best(mean)
    elif bold == "significance":
        marks = _significance(rows, mean, keys, reference, alpha, pair_key)
    elif bold is None:
        marks = pd.DataFrame(False, index=mean.index, columns=mean.columns)
    else:
        raise ValueError(f"bold: expected 'best', 'significance' or None, got {bold!r}")
    return Table(mean, std, marks, dict(columns), caption, split, n)


def _best(mean: pd.DataFrame) -> pd.DataFrame:
    marks = pd.DataFrame(False, index=mean.index, columns=mean.columns)
    for key in mean.columns:
        col = mean[key]
        if col.notna().any():
            target = col.max() if key in HIGHER_IS_BETTER else col.min()
            marks[key] = col == target
    return marks


def _significance(rows, mean, keys, reference, alpha, pair_key) -> pd.DataFrame:
    if reference not in mean.index:
        raise ValueError(
            f"reference method {reference!r} is not among the table's methods {list(mean.index)}"
        )
    tests = paired_tests(rows, reference, alpha=alpha, metrics=keys, pair_key=pair_key)
    marks = pd.DataFrame(False, index=mean.index, columns=mean.columns)
    for key in keys:
        t = tests[tests["metric"] == key]
        better = t["mean_diff"] < 0 if key in HIGHER_IS_BETTER else t["mean_diff"] > 0
        marks.at[reference, key] = bool(len(t)) and bool((t["significant"] & better).all())
    return marks


def table_vertebra_segmentation(results: pd.DataFrame, **kwargs) -> Table:
    """Table 1: rows methods, columns HD (mm), ASSD (mm), Dice (%); significance bold."""
    kwargs.setdefault("bold", "significance")
    kwargs.setdefault("caption", "Vertebra segmentation results.")
    return build_table(results, _VERTEBRA_COLUMNS, **kwargs)


def table_subregion_hd(results: pd.DataFrame, **kwargs) -> Table:
    """Table 2: sub-region HD (mm), columns SP..VB; significance bold; LaTeX in two halves."""
    kwargs.setdefault("bold", "significance")
    kwargs.setdefault("split", 5)
    kwargs.setdefault("caption", "Sub-regions segmentation HD results in mm with average±standard deviation.")
    return build_table(results, _SUBREGION_COLUMNS, **kwargs)


def table_tre(results: pd.DataFrame, **kwargs) -> Table:
    """Appendix tables: TRE (mm) per sub-region SP..VB (reference-to-target or pairwise); best bold."""
    kwargs.setdefault("bold", "best")
    kwargs.setdefault("split", 5)
    kwargs.setdefault("caption", "TRE results (mm).")
    return build_table(results, _SUBREGION_COLUMNS, **kwargs)


def table_landmarks(results: pd.DataFrame, **kwargs) -> Table:
    """TRE (mm) at named landmarks (:mod:`data_modules.phantom_landmarks`; metric = the landmark's
    name): one column per part (a name's first word, ``RTP`` of ``RTP tip``, in order of
    appearance) and ``all`` pooling every landmark; best bold."""
    from data_modules.phantom_landmarks import landmark_part

    parts = results.assign(metric=results["metric"].map(landmark_part))
    columns = {part: part for part in pd.unique(parts["metric"])} | {"all": "all"}
    kwargs.setdefault("bold", "best")
    kwargs.setdefault("split", 6)
    kwargs.setdefault("caption", "TRE (mm) at the anatomical landmarks.")
    return build_table(pd.concat([parts, results.assign(metric="all")], ignore_index=True), columns, **kwargs)


def table_ablation(results: pd.DataFrame, methods: Sequence[str] | None = None, **kwargs) -> Table:
    """Table 3: TRE-reference, TRE-pair, HD, ASSD, Dice; best bold. Rows default to
    :data:`ABLATION_METHODS` order (those present), then any other methods in order of appearance."""
    if methods is None:
        present = list(pd.unique(results["method"]))
        methods = [m for m in ABLATION_METHODS if m in present] + [
            m for m in present if m not in ABLATION_METHODS
        ]
    kwargs.setdefault("bold", "best")
    kwargs.setdefault("caption", "Ablation study results. The best results are in bold.")
    return build_table(results, _ABLATION_COLUMNS, methods=methods, **kwargs)


def write_table(table: Table, out_dir: str | Path, stem: str) -> dict[str, Path]:
    """Write ``stem.md``, ``stem.tex`` and ``stem.csv`` into ``out_dir`` (created if needed), each
    atomically (temporary sibling + ``os.replace``). Returns the paths by suffix."""
    out_dir = Path(out_dir)
    paths = {ext: out_dir / f"{stem}.{ext}" for ext in ("md", "tex", "csv")}
    for ext, text in (("md", table.to_markdown()), ("tex", table.to_latex())):
        with atomic_write(paths[ext]) as tmp:
            tmp.write_text(text, encoding="utf-8")
    with atomic_write(paths["csv"]) as tmp:
        table.to_csv_frame().to_csv(tmp, index=False)
    return paths
