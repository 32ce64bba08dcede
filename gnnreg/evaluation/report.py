"""Writes an evaluation's run folder: every per-vertebra and per-pair figure as CSV, the paper's
tables (Markdown, LaTeX, CSV), the figures (PNG) and the deformed meshes (PLY); optionally logs the
tables and images to wandb."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from gnnreg.atomic import atomic_write
from gnnreg.evaluation import figures
from gnnreg.evaluation.protocol import EvaluationResults, Reference, item_world
from gnnreg.evaluation.stats import paired_tests
from gnnreg.evaluation.tables import (
    table_landmarks,
    table_subregion_hd,
    table_tre,
    table_vertebra_segmentation,
    write_table,
)
from gnnreg.mesh.io import labels_to_colors, write_ply

#: the track of a method that registers from the CTs alone (the paper's comparison)
IMAGE_ONLY = "image only"


def _csv(df: pd.DataFrame, path: Path) -> None:
    with atomic_write(path) as tmp:
        df.to_csv(tmp, index=False)


def build_tables(results: EvaluationResults, methods: list[str]) -> dict:
    """The paper's tables, one set per track (:attr:`gnnreg.registration.methods.RegistrationMethod.track`):
    the image-only rows under the paper's names, the given-masks rows (methods that also read the
    CTs' vertebra masks) in tables of their own (``..._given_masks``), so no row is compared with a
    row of the other track. Tables 1-2 bold "Ours" where its paired t-tests are significant against
    every other row of its track (as the paper); without an "Ours" row they bold nothing."""
    tables = {}
    for track in dict.fromkeys(results.tracks.get(m, IMAGE_ONLY) for m in methods):
        names = [m for m in methods if results.tracks.get(m, IMAGE_ONLY) == track]
        suffix = "" if track == IMAGE_ONLY else "_" + track.replace(" ", "_")
        tables |= {stem + suffix: table for stem, table in _track_tables(results.only(names), names, track).items()}
    return tables


def _track_tables(results: EvaluationResults, methods: list[str], track: str) -> dict:
    tables = {}
    vert = results.vertebra
    bold = {"bold": "significance"} if "Ours" in methods else {"bold": None}
    note = "" if track == IMAGE_ONLY else f" Track: {track} (every row also reads the vertebra masks)."
    if not vert.empty:
        tables["table1_vertebra_segmentation"] = table_vertebra_segmentation(vert, methods=methods, **bold)
    if not results.subregion_hd.empty:
        tables["table2_subregion_hd"] = table_subregion_hd(results.subregion_hd, methods=methods, **bold)
    if not results.tre_reference.empty:
        tables["appendix_tre_reference"] = table_tre(results.tre_reference, methods=methods,
                                                     caption="TRE results in Reference to target registration."
                                                     + note)
    if not results.tre_pair.empty:
        tables["appendix_tre_pair"] = table_tre(results.tre_pair, methods=methods, pair_key="case",
                                                caption="TRE results in Pairwise image registration." + note)
    for stem, df, task in (("landmarks_tre_reference", results.landmark_reference, "Reference to target"),
                           ("landmarks_tre_pair", results.landmark_pair, "Pairwise image")):
        if not df.empty:
            tables[stem] = table_landmarks(df, methods=[m for m in methods if m in set(df["method"])],
                                           caption=f"TRE (mm) at the anatomical landmarks in {task} registration "
                                                   "(not the sub-region centroids; per part and all)." + note)
    return tables


def summary(results: EvaluationResults) -> pd.DataFrame:
    """One row per method: mean±std of TRE-reference, TRE-pair (pooled over sub-regions), the landmark
    TREs (pooled over landmarks; columns only when the data has landmarks), Dice, HD, ASSD, and the
    row's track (image only / given masks)."""
    rows = []
    for method in pd.unique(results.vertebra["method"]):
        row = {"method": method, "track": results.tracks.get(method, IMAGE_ONLY)}
        for name, df in (("tre_reference", results.tre_reference), ("tre_pair", results.tre_pair),
                         ("landmarks_reference", results.landmark_reference),
                         ("landmarks_pair", results.landmark_pair)):
            if name.startswith("landmarks") and df.empty:
                continue
            v = df[df["method"] == method]["value"]
            row[name], row[f"{name}_std"] = (v.mean(), v.std()) if len(v) else (np.nan, np.nan)
        v = results.vertebra[results.vertebra["method"] == method]
        for metric in ("Dice", "HD", "HD95", "ASSD", "dice_cnn"):
            vals = v[v["metric"] == metric]["value"]
            if len(vals):
                row[metric], row[f"{metric}_std"] = vals.mean(), vals.std()
        rows.append(row)
    return pd.DataFrame(rows)


def tre_comparisons(results: EvaluationResults, alpha: float = 0.001) -> pd.DataFrame:
    """Paired t-tests of every "Ours..." row against every other row, on the mean TRE over the
    sub-regions of each target vertebra (TRE-reference) and of each ordered pair (TRE-pair),
    Bonferroni-corrected over all the comparisons made (:func:`gnnreg.evaluation.stats.paired_tests`).

    One row per (task, Ours row, other row): ``n``, both means, ``mean_diff`` (other - Ours; > 0:
    Ours is better), ``t``, ``p``, ``p_bonferroni``, ``significant`` and ``ours_better`` (the
    fraction of vertebrae or pairs where Ours' TRE is lower)."""
    return _comparisons((("TRE-reference", results.tre_reference), ("TRE-pair", results.tre_pair)), alpha,
                        results.tracks)


def landmark_comparisons(results: EvaluationResults, alpha: float = 0.001) -> pd.DataFrame:
    """:func:`tre_comparisons` on the mean TRE over the landmarks of each vertebra / pair: a family of
    its own, so the landmarks do not change the sub-region tests' Bonferroni factor."""
    return _comparisons((("landmarks-reference", results.landmark_reference),
                         ("landmarks-pair", results.landmark_pair)), alpha, results.tracks)


def _comparisons(tasks, alpha: float, tracks: dict | None = None) -> pd.DataFrame:
    """Each "Ours..." row against every other row of its own track (``tracks``: method -> track)."""
    tracks = tracks or {}
    cols = ["task", "ours", "other", "n", "ours_mean", "other_mean", "mean_diff", "t", "p", "p_bonferroni",
            "significant", "ours_better"]
    rows = []
    for task, df in tasks:
        if df.empty:
            continue
        per_case = df.groupby(["method", "case"], sort=False)["value"].mean().reset_index()
        per_case["metric"] = task
        wide = per_case.pivot(index="case", columns="method", values="value")
        methods = list(pd.unique(per_case["method"]))
        for ours in (m for m in methods if m.startswith("Ours")):
            track = tracks.get(ours, IMAGE_ONLY)
            others = [m for m in methods if m != ours and not m.startswith("Ours")
                      and tracks.get(m, IMAGE_ONLY) == track]
            if not others:
                continue
            keep = per_case[per_case["method"].isin([ours, *others])]
            tests = paired_tests(keep, reference=ours, alpha=alpha)
            for _, t in tests.iterrows():
                pair = wide[[ours, t["method"]]].dropna()
                rows.append({"task": task, "ours": ours, "other": t["method"], "n": int(t["n"]),
                             "ours_mean": float(pair[ours].mean()), "other_mean": float(pair[t["method"]].mean()),
                             "mean_diff": float(t["mean_diff"]), "t": float(t["t"]), "p": float(t["p"]),
                             "ours_better": float((pair[ours] < pair[t["method"]]).mean())})
    out = pd.DataFrame(rows, columns=[c for c in cols if c not in ("p_bonferroni", "significant")])
    out["p_bonferroni"] = np.minimum(1.0, out["p"] * len(out))
    out["significant"] = out["p_bonferroni"] < alpha
    return out[cols]


def write_report(results: EvaluationResults, out_dir: str | Path, items: list[dict], reference: Reference,
                 faces: np.ndarray, methods: list[str], info: dict | None = None,
                 wandb_run=None) -> dict:
    out = Path(out_dir)
    for name in ("vertebra", "subregion_hd", "tre_reference", "tre_pair", "timings"):
        _csv(getattr(results, name), out / "metrics" / f"{name}.csv")
    for name in ("landmark_reference", "landmark_pair"):
        if not getattr(results, name).empty:
            _csv(getattr(results, name), out / "metrics" / f"{name}.csv")
    summ = summary(results)
    _csv(summ, out / "metrics" / "summary.csv")
    tables = build_tables(results, methods)
    for stem, table in tables.items():
        write_table(table, out / "tables", stem)
    comparisons, landmark_tests = tre_comparisons(results), landmark_comparisons(results)
    for stem, tests in (("tre_tests", comparisons), ("landmark_tests", landmark_tests)):
        if not tests.empty:
            _csv(tests, out / "tables" / f"{stem}.csv")
            with atomic_write(out / "tables" / f"{stem}.md") as tmp:
                tmp.write_text(tests.to_markdown(index=False, floatfmt=".3g") + "\n")
    figs = []
    if not results.tre_reference.empty:
        figs.append(figures.tre_boxplot(results.tre_reference, out / "figures" / "tre_reference_boxplot.png",
                                        "Reference to target registration"))
    if not results.tre_pair.empty:
        figs.append(figures.tre_boxplot(results.tre_pair, out / "figures" / "tre_pair_boxplot.png",
                                        "Arbitrary image pair registration"))
    by_key = {f"{it['case']}:{it['vertebra']}": it for it in items}
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    for (method, key), verts in results.meshes.items():
        stem = f"{method}_{key}".replace(" ", "_").replace(":", "_").replace("/", "_")
        labels = reference.subregion
        write_ply(out / "meshes" / f"{stem}.ply", verts, faces, labels=labels,
                  colors=labels_to_colors(labels) if labels is not None else None)
    first = methods[0]
    example = next((k for (m, k) in results.meshes if m == first), None)
    if example is not None:
        verts = results.meshes[(first, example)]
        if reference.subregion is not None:
            figs.append(figures.mesh_subregions(verts, faces, reference.subregion,
                                                out / "figures" / "mesh_subregions.png",
                                                f"{first}: deformed reference mesh on {example}"))
        err = cKDTree(item_world(by_key[example])).query(verts)[0]
        figs.append(figures.mesh_error(verts, faces, err, out / "figures" / "mesh_surface_error.png",
                                       f"{first}: surface distance to the ground truth, {example}"))
    if info is not None:
        with atomic_write(out / "evaluation_info.json") as tmp:
            tmp.write_text(json.dumps(info, indent=2, default=str))
    if wandb_run is not None:
        import wandb

        wandb_run.log({f"eval/{stem}": wandb.Table(dataframe=t.cells().reset_index()) for stem, t in tables.items()}
                      | {"eval/summary": wandb.Table(dataframe=summ)}
                      | {f"eval/{p.stem}": wandb.Image(str(p)) for p in figs})
    return {"tables": tables, "summary": summ, "figures": figs, "tre_tests": comparisons,
            "landmark_tests": landmark_tests}
