"""Paired t-tests with Bonferroni correction (captions of the paper's Tables 1 and 2).

Every method is compared with one reference method ("Ours") on every metric, pairing the values
of the same case (or image pair). ``scipy.stats.ttest_rel`` gives a two-sided p-value; the
Bonferroni correction multiplies it by the number of comparisons ``m`` made in that one call,
``m = (number of methods other than the reference) x (number of metrics)`` -- i.e. all the
(method, column) cells of one table -- and caps it at 1. A comparison is significant when the
corrected p-value is below ``alpha`` (the paper's 0.001).

Input is the long format shared with :mod:`gnnreg.evaluation.tables`: one row per
(method, case, metric) with the value in ``value``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats

__all__ = ["paired_tests", "pivot_pairs"]


def pivot_pairs(
    results: pd.DataFrame,
    metric: str,
    *,
    method_col: str = "method",
    pair_key: str = "case",
    metric_col: str = "metric",
    value_col: str = "value",
) -> pd.DataFrame:
    """The values of one ``metric`` as a (pair_key x method) table; raises on duplicate rows."""
    missing = {method_col, pair_key, metric_col, value_col} - set(results.columns)
    if missing:
        raise ValueError(f"results: missing column(s) {sorted(missing)}; has {list(results.columns)}")
    rows = results[results[metric_col] == metric]
    if rows.empty:
        raise ValueError(f"results: no rows for metric {metric!r}")
    dup = rows.duplicated([method_col, pair_key])
    if dup.any():
        first = rows[dup].iloc[0]
        raise ValueError(
            f"results: several values for method {first[method_col]!r}, {pair_key} {first[pair_key]!r}, "
            f"metric {metric!r}"
        )
    wide = rows.pivot(index=pair_key, columns=method_col, values=value_col)
    return wide[list(pd.unique(rows[method_col]))]  # methods in order of appearance


def paired_tests(
    results: pd.DataFrame,
    reference: str = "Ours",
    *,
    alpha: float = 0.001,
    metrics: Sequence[str] | None = None,
    method_col: str = "method",
    pair_key: str = "case",
    metric_col: str = "metric",
    value_col: str = "value",
) -> pd.DataFrame:
    """Paired t-test of ``reference`` against every other method, per metric.

    Only pairs (cases) with a value for both methods enter a test. ``metrics`` defaults to all
    metrics in ``results`` in order of appearance. Returns one row per comparison with columns
    ``method, metric, n, mean_diff`` (mean of method - reference), ``t`` (statistic of
    method - reference), ``p``, ``p_bonferroni = min(1, m p)``, ``significant`` (p_bonferroni <
    alpha) and ``m``.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha: must lie in (0, 1), got {alpha}")
    if metrics is None:
        metrics = list(pd.unique(results[metric_col])) if metric_col in results else []
    keys = dict(method_col=method_col, pair_key=pair_key, metric_col=metric_col, value_col=value_col)
    tables = {metric: pivot_pairs(results, metric, **keys) for metric in metrics}
    rows = []
    for metric, wide in tables.items():
        if reference not in wide.columns:
            raise ValueError(f"results: reference method {reference!r} has no values for metric {metric!r}")
        for method in wide.columns:
            if method == reference:
                continue
            pair = wide[[method, reference]].dropna()
            if len(pair) < 2:
                raise ValueError(
                    f"results: method {method!r} and {reference!r} share {len(pair)} {pair_key}(s) "
                    f"for metric {metric!r}; a paired t-test needs at least 2"
                )
            res = stats.ttest_rel(pair[method], pair[reference])
            rows.append(
                dict(
                    method=method,
                    metric=metric,
                    n=len(pair),
                    mean_diff=float((pair[method] - pair[reference]).mean()),
                    t=float(res.statistic),
                    p=float(res.pvalue),
                )
            )
    out = pd.DataFrame(rows, columns=["method", "metric", "n", "mean_diff", "t", "p"])
    m = len(out)
    out["p_bonferroni"] = np.minimum(1.0, out["p"] * m)
    out["significant"] = out["p_bonferroni"] < alpha  # NaN p (zero variance) -> False
    out["m"] = m
    return out
