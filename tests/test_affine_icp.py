"""The Affine ICP baseline (gnnreg.registration.affine_icp) against a known affine map between two
crops far apart in world space, and the paired TRE comparisons the demo prints."""

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import stats
from test_icp import _bumpy_mesh

from gnnreg.evaluation.protocol import EvaluationResults
from gnnreg.evaluation.report import tre_comparisons
from gnnreg.mesh import frames, icp
from gnnreg.registration.affine_icp import AffineICPMethod

CROP, SPACING = (40, 40, 28), 2.0


def _item(case, verts_world, faces, origin):
    """An evaluation item whose crop is centred at ``origin`` (world mm)."""
    crop_to_world = np.eye(4)
    crop_to_world[:3, :3] *= SPACING
    crop_to_world[:3, 3] = origin - SPACING * (np.asarray(CROP) - 1) / 2
    model_to_world = crop_to_world @ np.linalg.inv(frames.model_frame(CROP, SPACING))
    verts_model = frames.apply_affine(np.linalg.inv(model_to_world), verts_world)
    return {"case": case, "vertebra": "L3", "model_to_world": torch.from_numpy(model_to_world),
            "verts": torch.from_numpy(verts_model.astype(np.float32)),
            "faces": torch.from_numpy(np.asarray(faces, dtype=np.int64)),
            "mask": torch.zeros(1, *CROP)}


def test_affine_icp_on_label_surfaces_recovers_a_known_affine_map():
    mesh = _bumpy_mesh()
    src_world = np.asarray(mesh.vertices) * 0.8 + np.array([100.0, -40.0, 250.0])
    truth = icp.homogeneous(np.array([[1.08, 0.06, 0.0], [-0.05, 0.97, 0.05], [0.03, 0.0, 1.04]]),
                            np.array([-180.0, 60.0, -90.0]))
    tgt_world = frames.apply_affine(truth, src_world)
    src = _item("a", src_world, mesh.faces, src_world.mean(axis=0))
    tgt = _item("b", tgt_world, mesh.faces, tgt_world.mean(axis=0) + np.array([1.0, -2.0, 0.5]))
    method = AffineICPMethod(src_world, mesh.faces, CROP, SPACING, surface="gt")
    assert method.name == "Affine ICP (GT masks)"
    points = src_world[::50] + np.array([0.5, -0.3, 0.2])  # near, not on, the surface
    moved = method.pairwise(src, tgt)(points).points
    np.testing.assert_allclose(moved, frames.apply_affine(truth, points), atol=0.05)
    r = method.reference_to_target(tgt)
    np.testing.assert_allclose(r.reference_vertices, tgt_world, atol=0.05)
    assert r.extras == {"pose_fell_back": 0.0} and r.mask.shape == CROP and r.mask.any()
    with pytest.raises(ValueError, match="needs a trained model"):
        AffineICPMethod(src_world, mesh.faces, CROP, SPACING, surface="unet")


def _results(values: dict[str, np.ndarray], task="tre_pair"):
    rows = [{"method": m, "case": f"p{i}", "metric": name, "value": float(v[i] + off)}
            for m, v in values.items() for i in range(len(v)) for name, off in (("SP", 0.0), ("VB", 1.0))]
    empty = pd.DataFrame(columns=["method", "case", "metric", "value"])
    frames_ = {"tre_reference": empty, "tre_pair": empty, task: pd.DataFrame(rows)}
    return EvaluationResults(empty, empty, frames_["tre_reference"], frames_["tre_pair"],
                             pd.DataFrame(columns=["method", "task", "seconds"]))


def test_tre_comparisons_test_each_ours_row_against_each_baseline_on_case_means():
    rng = np.random.default_rng(0)
    ours, pose = rng.uniform(2, 4, 12), rng.uniform(1, 3, 12)
    nifty, icp_ = ours + rng.normal(0.5, 0.3, 12), ours + rng.normal(-0.2, 0.3, 12)
    out = tre_comparisons(_results({"Ours": ours, "Ours + pose": pose, "NiftyReg-SSD": nifty, "Affine ICP": icp_}))
    assert list(zip(out["ours"], out["other"], strict=True)) == [
        ("Ours", "NiftyReg-SSD"), ("Ours", "Affine ICP"),
        ("Ours + pose", "NiftyReg-SSD"), ("Ours + pose", "Affine ICP")]
    row = out.iloc[2]
    # case mean = value + 0.5 (the two sub-regions), the same shift for both: the test is on the raw values
    expected = stats.ttest_rel(nifty, pose)
    assert row["task"] == "TRE-pair" and row["n"] == 12
    np.testing.assert_allclose([row["t"], row["p"]], [expected.statistic, expected.pvalue])
    np.testing.assert_allclose(row["mean_diff"], (nifty - pose).mean())
    np.testing.assert_allclose(row["p_bonferroni"], min(1.0, 4 * expected.pvalue))
    assert row["ours_better"] == pytest.approx(np.mean(pose < nifty))
    np.testing.assert_allclose(row["ours_mean"], pose.mean() + 0.5)


def test_the_two_tracks_stay_apart_in_tests_and_tables():
    """A row that reads the vertebra masks is compared, tabled and bolded only with rows of its own
    track: "Ours (given masks)" against "Affine ICP (GT masks)", "Ours" against NiftyReg."""
    from gnnreg.evaluation.report import build_tables, summary

    rng = np.random.default_rng(1)
    values = {"Ours": rng.uniform(2, 4, 10), "NiftyReg-NMI": rng.uniform(2, 4, 10),
              "Ours (given masks)": rng.uniform(1, 2, 10), "Affine ICP (GT masks)": rng.uniform(2, 3, 10)}
    from gnnreg import SUBREGIONS

    res = _results(values)
    res.tre_pair = pd.DataFrame([{"method": m, "case": f"p{i}", "metric": n, "value": float(v[i])}
                                 for m, v in values.items() for i in range(len(v)) for n in SUBREGIONS])
    res.tracks = {"Ours": "image only", "NiftyReg-NMI": "image only", "Ours (given masks)": "given masks",
                  "Affine ICP (GT masks)": "given masks"}
    res.vertebra = pd.DataFrame([{"method": m, "case": f"c{i}", "metric": k, "value": 0.9}
                                 for m in values for i in range(3) for k in ("Dice", "HD", "ASSD")])
    out = tre_comparisons(res)
    assert sorted(zip(out["ours"], out["other"], strict=True)) == [
        ("Ours", "NiftyReg-NMI"), ("Ours (given masks)", "Affine ICP (GT masks)")]
    np.testing.assert_allclose(out["p_bonferroni"], np.minimum(1, 2 * out["p"]))  # one family of two tests
    tables = build_tables(res, list(values))
    assert set(tables["appendix_tre_pair"].cells().index) == {"Ours", "NiftyReg-NMI"}
    assert set(tables["appendix_tre_pair_given_masks"].cells().index) == {"Ours (given masks)",
                                                                          "Affine ICP (GT masks)"}
    assert "given masks" in tables["appendix_tre_pair_given_masks"].caption
    assert dict(zip(summary(res)["method"], summary(res)["track"], strict=True)) == res.tracks
