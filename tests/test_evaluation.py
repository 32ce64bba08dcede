"""Metrics (TRE, Dice, HD, ASSD), paired tests and the paper's tables."""

import itertools

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from scipy.ndimage import gaussian_filter
from scipy.spatial.distance import cdist, directed_hausdorff

from gnnreg import SUBREGIONS
from gnnreg.evaluation import (
    assd,
    dice,
    hausdorff,
    paired_tests,
    point_set_assd,
    point_set_hausdorff,
    subregion_hausdorff,
    table_ablation,
    table_subregion_hd,
    table_tre,
    table_vertebra_segmentation,
    tre,
    write_table,
)

# --- TRE --------------------------------------------------------------------------------------


def test_tre_is_euclidean_distance_per_target():
    out = tre({"SP": [3, 4, 0], "VB": [1, 1, 1]}, {"VB": [1, 1, 2], "SP": [0, 0, 0]})
    assert out == {"VB": 1.0, "SP": 5.0}
    assert list(out) == ["VB", "SP"]  # ordered as the true points


def test_tre_rejects_mismatched_names():
    with pytest.raises(ValueError, match="only predicted \\['RL'\\]"):
        tre({"SP": [0, 0, 0], "RL": [0, 0, 0]}, {"SP": [0, 0, 0]})


# --- mask metrics -----------------------------------------------------------------------------


def _box(shape, lo, hi):
    m = np.zeros(shape, dtype=bool)
    m[tuple(slice(a, b + 1) for a, b in zip(lo, hi, strict=True))] = True
    return m


def _box_surface_points(lo, hi):
    """Integer voxel coordinates on the faces of the box [lo, hi] (inclusive)."""
    grid = np.stack(
        np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi, strict=True)], indexing="ij"), -1
    ).reshape(-1, 3)
    on_face = ((grid == np.asarray(lo)) | (grid == np.asarray(hi))).any(axis=1)
    return grid[on_face]


def test_dice_hand_count():
    a = _box((10, 10, 10), (0, 0, 0), (3, 3, 3))  # 64 voxels
    b = _box((10, 10, 10), (2, 0, 0), (5, 3, 3))  # 64 voxels, overlap 2*4*4 = 32
    assert dice(a, b) == pytest.approx(2 * 32 / 128)
    assert dice(a, a) == 1.0
    with pytest.raises(ValueError, match="both masks are empty"):
        dice(np.zeros((3, 3)), np.zeros((3, 3)))


def test_identical_masks_have_zero_distances():
    a = _box((12, 12, 12), (2, 3, 4), (8, 9, 7))
    assert hausdorff(a, a, (0.5, 1.0, 2.0)) == 0.0
    assert assd(a, a, (0.5, 1.0, 2.0)) == 0.0


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_shifted_box_hausdorff_is_shift_times_spacing(axis):
    spacing = (0.5, 0.8, 2.0)
    k = 3
    lo, hi = np.array([4, 4, 4]), np.array([12, 11, 10])
    shift = np.eye(3, dtype=int)[axis] * k
    a, b = _box((20, 20, 20), lo, hi), _box((20, 20, 20), lo + shift, hi + shift)
    assert hausdorff(a, b, spacing) == pytest.approx(k * spacing[axis], abs=1e-12)
    assert hausdorff(b, a, spacing) == pytest.approx(k * spacing[axis], abs=1e-12)


def test_concentric_boxes_match_closed_form_distances():
    """Inner box [4, 9]x[5, 8]x[6, 8] inside outer [1, 12]x[2, 11]x[2, 13] at anisotropic spacing.

    Inner surface point -> outer surface: the nearest face, min over axes of its gap x spacing.
    Outer surface point -> inner surface: the distance to its clamp into the inner box."""
    spacing = np.array([0.7, 1.1, 0.4])
    ilo, ihi, olo, ohi = np.array([4, 5, 6]), np.array([9, 8, 8]), np.array([1, 2, 2]), np.array([12, 11, 13])
    a, b = _box((15, 14, 16), ilo, ihi), _box((15, 14, 16), olo, ohi)
    pin, pout = _box_surface_points(ilo, ihi), _box_surface_points(olo, ohi)
    d_in = np.minimum((pin - olo) * spacing, (ohi - pin) * spacing).min(axis=1)
    d_out = np.linalg.norm((pout - np.clip(pout, ilo, ihi)) * spacing, axis=1)
    assert hausdorff(a, b, spacing) == pytest.approx(max(d_in.max(), d_out.max()), abs=1e-12)
    assert hausdorff(a, b, spacing, percentile=95) == pytest.approx(
        max(np.percentile(d_in, 95), np.percentile(d_out, 95)), abs=1e-12
    )
    expected_assd = (d_in.sum() + d_out.sum()) / (len(d_in) + len(d_out))
    assert assd(a, b, spacing) == pytest.approx(expected_assd, abs=1e-12)


def test_concentric_balls_distances_are_about_the_radius_gap():
    spacing = 0.5
    c = (np.arange(48) - 23.5) * spacing
    r = np.sqrt(sum(x**2 for x in np.meshgrid(c, c, c, indexing="ij")))
    r1, r2 = 5.0, 9.0
    a, b = r <= r1, r <= r2
    assert hausdorff(a, b, spacing) == pytest.approx(r2 - r1, abs=spacing)
    assert assd(a, b, spacing) == pytest.approx(r2 - r1, abs=spacing)


def test_mask_metrics_agree_with_monai():
    from monai.metrics import compute_average_surface_distance, compute_hausdorff_distance

    rng = np.random.default_rng(3)
    a = gaussian_filter(rng.normal(size=(24, 20, 18)), 2.5) > 0.02
    b = gaussian_filter(rng.normal(size=(24, 20, 18)), 2.5) > 0.02
    spacing = (0.6, 1.0, 1.7)
    batch = (a[None, None].astype(np.float32), b[None, None].astype(np.float32))
    hd = float(compute_hausdorff_distance(*batch, include_background=True, spacing=spacing))
    hd95 = float(compute_hausdorff_distance(*batch, include_background=True, percentile=95, spacing=spacing))
    asd = float(
        compute_average_surface_distance(*batch, include_background=True, symmetric=True, spacing=spacing)
    )
    assert hausdorff(a, b, spacing) == pytest.approx(hd, rel=1e-5)
    assert hausdorff(a, b, spacing, percentile=95) == pytest.approx(hd95, rel=1e-5)
    assert assd(a, b, spacing) == pytest.approx(asd, rel=1e-5)


def test_mask_metric_errors_name_the_problem():
    a = _box((5, 5, 5), (1, 1, 1), (2, 2, 2))
    with pytest.raises(ValueError, match="mask b is empty"):
        hausdorff(a, np.zeros_like(a), 1.0)
    with pytest.raises(ValueError, match="differ in shape"):
        assd(a, a[:4], 1.0)
    with pytest.raises(ValueError, match="spacing"):
        assd(a, a, (1.0, 1.0))
    with pytest.raises(ValueError, match="percentile"):
        hausdorff(a, a, 1.0, percentile=101)


# --- point-set metrics ------------------------------------------------------------------------


def test_point_set_metrics_match_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(60, 3)), rng.normal(size=(45, 3)) + 0.3
    hd = max(directed_hausdorff(a, b)[0], directed_hausdorff(b, a)[0])
    assert point_set_hausdorff(a, b) == pytest.approx(hd, abs=1e-12)
    d = cdist(a, b)
    d_ab, d_ba = d.min(axis=1), d.min(axis=0)
    assert point_set_assd(a, b) == pytest.approx((d_ab.sum() + d_ba.sum()) / 105, abs=1e-12)
    hd95 = max(np.percentile(d_ab, 95), np.percentile(d_ba, 95))
    assert point_set_hausdorff(a, b, percentile=95) == pytest.approx(hd95, abs=1e-12)


def test_point_set_hausdorff_hand_value():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0], [0, 3, 0]])  # b's (0,3,0) is 3 from (0,0,0), sqrt(10) from (1,0,0)
    assert point_set_hausdorff(a, b) == pytest.approx(3.0)
    assert point_set_assd(a, b) == pytest.approx((0 + 1 + 0 + 3) / 4)


def test_subregion_hausdorff_per_label():
    rng = np.random.default_rng(2)
    pred, gt = rng.normal(size=(200, 3)), rng.normal(size=(150, 3))
    pl, gl = rng.integers(1, 4, size=200), rng.integers(1, 4, size=150)
    out = subregion_hausdorff(pred, pl, gt, gl, names=("SP", "RL", "LL"))
    assert list(out) == ["SP", "RL", "LL"]
    for i, name in enumerate(("SP", "RL", "LL"), start=1):
        d = cdist(pred[pl == i], gt[gl == i])
        assert out[name] == pytest.approx(max(d.min(axis=1).max(), d.min(axis=0).max()), abs=1e-12)
    with pytest.raises(ValueError, match="'RTP' \\(label 4\\) has no vertices in pred_labels"):
        subregion_hausdorff(pred, pl, gt, gl, names=SUBREGIONS)
    with pytest.raises(ValueError, match="gt_labels: expected one label per vertex"):
        subregion_hausdorff(pred, pl, gt, gl[:-1])


# --- paired tests -----------------------------------------------------------------------------


def _long(values: dict[str, dict[str, np.ndarray]], key="case") -> pd.DataFrame:
    """{method: {metric: values per case}} -> long format."""
    rows = [
        {"method": method, key: c, "metric": metric, "value": float(v)}
        for method, per_metric in values.items()
        for metric, vals in per_metric.items()
        for c, v in enumerate(vals)
    ]
    return pd.DataFrame(rows)


@pytest.fixture
def seg_results():
    rng = np.random.default_rng(4)
    n = 25
    base = rng.normal(size=n)
    return {
        "Ours": {"HD": 1 + 0.3 * base, "ASSD": 0.5 + 0.1 * rng.normal(size=n), "Dice": 0.93 + 0.01 * base},
        "WeaklySup": {
            "HD": 3 + 0.3 * base + 0.1 * rng.normal(size=n),
            "ASSD": 0.5 + 0.1 * rng.normal(size=n),
            "Dice": 0.86 + 0.01 * base + 0.005 * rng.normal(size=n),
        },
        "NiftyReg": {
            "HD": 8 + rng.normal(size=n),
            "ASSD": 2.5 + 0.2 * rng.normal(size=n),
            "Dice": 0.72 + 0.05 * rng.normal(size=n),
        },
    }


def test_paired_tests_match_scipy_and_hand_bonferroni(seg_results):
    out = paired_tests(_long(seg_results), "Ours", alpha=0.001)
    assert len(out) == 6 and (out["m"] == 6).all()  # 2 methods x 3 metrics
    for _, row in out.iterrows():
        x, y = seg_results[row["method"]][row["metric"]], seg_results["Ours"][row["metric"]]
        ref = stats.ttest_rel(x, y)
        assert row["t"] == pytest.approx(ref.statistic, rel=1e-12)
        assert row["p"] == pytest.approx(ref.pvalue, rel=1e-12)
        assert row["p_bonferroni"] == pytest.approx(min(1.0, 6 * ref.pvalue), rel=1e-12)
        assert row["significant"] == (min(1.0, 6 * ref.pvalue) < 0.001)
        assert row["mean_diff"] == pytest.approx(np.mean(x - y))
    weakly_assd = out[(out["method"] == "WeaklySup") & (out["metric"] == "ASSD")].iloc[0]
    assert not weakly_assd["significant"] and weakly_assd["p_bonferroni"] <= 1.0
    assert out[out["metric"] == "HD"]["significant"].all()


def test_paired_tests_pair_only_shared_cases(seg_results):
    df = _long(seg_results)
    df = df[~((df["method"] == "NiftyReg") & (df["case"] < 5))]
    out = paired_tests(df, metrics=["HD"])
    row = out[out["method"] == "NiftyReg"].iloc[0]
    assert row["n"] == 20 and row["m"] == 2
    ref = stats.ttest_rel(seg_results["NiftyReg"]["HD"][5:], seg_results["Ours"]["HD"][5:])
    assert row["p"] == pytest.approx(ref.pvalue, rel=1e-12)


def test_paired_tests_reject_bad_input(seg_results):
    df = _long(seg_results)
    with pytest.raises(ValueError, match="reference method 'Mine'"):
        paired_tests(df, "Mine")
    with pytest.raises(ValueError, match="several values for method"):
        paired_tests(pd.concat([df, df.iloc[:1]]))
    with pytest.raises(ValueError, match="missing column"):
        paired_tests(df.drop(columns="case"))


# --- tables -----------------------------------------------------------------------------------


def test_table_vertebra_segmentation_layout_numbers_and_significance_bold(seg_results):
    table = table_vertebra_segmentation(_long(seg_results), methods=["Ours", "WeaklySup", "NiftyReg"])
    cells = table.cells("markdown")
    assert list(cells.index) == ["Ours", "WeaklySup", "NiftyReg"]
    assert list(cells.columns) == ["HD", "ASSD", "Dice"]
    hd = seg_results["NiftyReg"]["HD"]
    assert cells.at["NiftyReg", "HD"] == f"{hd.mean():.2f}±{hd.std(ddof=1):.2f}"
    dice_ours = seg_results["Ours"]["Dice"] * 100
    # Ours beats both baselines significantly on HD and Dice; WeaklySup ties it on ASSD.
    assert cells.at["Ours", "Dice"] == f"**{dice_ours.mean():.2f}±{dice_ours.std(ddof=1):.2f}**"
    assert cells.at["Ours", "HD"].startswith("**")
    assert not cells.at["Ours", "ASSD"].startswith("**")
    assert not table.bold.drop(index="Ours").to_numpy().any()
    md = table.to_markdown()
    assert [c.strip() for c in md.splitlines()[0].split("|")[2:5]] == ["HD (mm)", "ASSD (mm)", "Dice (%)"]
    assert md.splitlines()[2].split("|")[1].strip() == "Ours"


def test_significance_bold_requires_ours_to_be_better(seg_results):
    worse = {m: {"HD": -v["HD"]} for m, v in seg_results.items()}  # Ours now significantly *worse*
    table = table_vertebra_segmentation(_long({m: {**seg_results[m], **worse[m]} for m in seg_results}))
    assert not table.bold.at["Ours", "HD"]
    assert table.bold.at["Ours", "Dice"]


def _subregion_results(rng, methods, n=12, key="case"):
    return _long(
        {m: {s: rng.gamma(2.0, 1.0 + i, size=n) for s in SUBREGIONS} for i, m in enumerate(methods)}, key
    )


def test_table_subregion_hd_latex_is_split_in_two_halves():
    rng = np.random.default_rng(5)
    table = table_subregion_hd(_subregion_results(rng, ["Ours", "VoxelMorph"]))
    assert list(table.mean.columns) == list(SUBREGIONS)
    tex = table.to_latex()
    assert " & SP & RL & LL & RTP & LTP \\\\ \\hline" in tex
    assert " & RAP & LAP & RP & LP & VB \\\\ \\hline" in tex
    assert tex.count("\nOurs & ") == 2 and tex.count("\nVoxelMorph & ") == 2
    assert "\\begin{tabular}{lccccc}" in tex


def test_table_tre_bolds_the_best_cell_per_column():
    df = _long(
        {"Ours": {s: [1.0, 2.0] for s in SUBREGIONS}, "WeaklySup": {s: [2.0, 3.0] for s in SUBREGIONS}}
    )
    df.loc[(df["method"] == "WeaklySup") & (df["metric"] == "RL"), "value"] = [0.5, 1.0]
    df.loc[(df["method"] == "WeaklySup") & (df["metric"] == "VB"), "value"] = [1.0, 2.0]  # a tie
    table = table_tre(df)
    assert table.bold.at["WeaklySup", "RL"] and not table.bold.at["Ours", "RL"]
    assert table.bold.at["Ours", "SP"] and not table.bold.at["WeaklySup", "SP"]
    assert table.bold.at["Ours", "VB"] and table.bold.at["WeaklySup", "VB"]
    assert "\\textbf{0.75$\\pm$0.35}" in table.to_latex()


def test_table_ablation_row_order_and_best_bold():
    rng = np.random.default_rng(6)
    metrics = ("tre_reference", "tre_pair", "HD", "ASSD", "Dice")
    methods = ["Laplacian", "Ours", "Constant λ_vox", "Ours + global", "Variable ref."]
    values = {m: {k: rng.uniform(0.5, 0.9, size=6) for k in metrics} for m in methods}
    values["Variable ref."]["Dice"] = np.full(6, 0.95)
    values["Laplacian"]["HD"] = np.full(6, 0.1)
    table = table_ablation(_long(values))
    assert list(table.mean.index) == ["Ours", "Variable ref.", "Constant λ_vox", "Laplacian", "Ours + global"]
    assert list(table.mean.columns) == list(metrics)
    assert table.bold["Dice"].tolist() == [False, True, False, False, False]  # max for Dice (Variable ref.)
    assert table.bold["HD"].tolist() == [False, False, False, True, False]  # min for distances (Laplacian)
    assert table.mean.at["Variable ref.", "Dice"] == pytest.approx(95.0)
    assert "Constant $\\lambda_{\\text{vox}}$ &" in table.to_latex()
    assert table.cells().at["Variable ref.", "Dice"] == "**95.00±0.00**"


def test_table_errors_name_the_problem(seg_results):
    df = _long(seg_results)
    with pytest.raises(ValueError, match="no rows for metric\\(s\\) \\['SP'"):
        table_subregion_hd(df)
    with pytest.raises(ValueError, match="no rows for method\\(s\\) \\['VoxelMorph'\\]"):
        table_vertebra_segmentation(df, methods=["Ours", "VoxelMorph"])
    with pytest.raises(ValueError, match="bold"):
        table_vertebra_segmentation(df, bold="loud")


def test_write_table_writes_md_tex_csv_and_csv_round_trips(tmp_path):
    rng = np.random.default_rng(7)
    table = table_tre(
        _subregion_results(rng, ["Ours", "NiftyReg-SSD", "NiftyReg-NMI"], key="pair"), pair_key="pair"
    )
    paths = write_table(table, tmp_path / "tables", "tre_pair")
    assert sorted(p.name for p in (tmp_path / "tables").iterdir()) == [
        "tre_pair.csv",
        "tre_pair.md",
        "tre_pair.tex",
    ]
    csv = pd.read_csv(paths["csv"])
    assert list(csv["method"]) == ["Ours", "NiftyReg-SSD", "NiftyReg-NMI"]
    assert all(
        csv[f"{s}_{stat}"].dtype == float for s, stat in itertools.product(SUBREGIONS, ("mean", "std"))
    )
    np.testing.assert_allclose(
        csv[[f"{s}_mean" for s in SUBREGIONS]].to_numpy(), table.mean.to_numpy(), rtol=1e-12
    )
    np.testing.assert_allclose(
        csv[[f"{s}_std" for s in SUBREGIONS]].to_numpy(), table.std.to_numpy(), rtol=1e-12
    )
    assert paths["md"].read_text(encoding="utf-8") == table.to_markdown()
    assert "NiftyReg-NMI &" in paths["tex"].read_text(encoding="utf-8")
