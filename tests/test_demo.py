"""The README's first command, ``gnnreg demo``, on the smoke profile: both Ours rows (the paper's
method, and the profile's default: the pose stage and the part-aware Chamfer), NiftyReg-SSD/-NMI,
Affine ICP on the U-Net's and on the label masks and centre alignment are evaluated on the same
held-out pairs, with the paired t-tests of each Ours row against every other row."""

from __future__ import annotations

import pandas as pd

from gnnreg.cli import main


def test_demo_smoke_profile_evaluates_every_row_on_the_same_pairs(phantom_root, tmp_path, monkeypatch, capsys,
                                                                   niftyreg_binaries):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "demo"
    assert main(["demo", "--profile", "smoke", "--data", str(phantom_root), "--out", str(out), "--baseline", "none",
                 "--n-pairs", "4"]) == 0
    printed = capsys.readouterr().out
    summary = pd.read_csv(out / "evaluation" / "metrics" / "summary.csv")
    rows = ["Ours", "Ours + pose + part", "NiftyReg-SSD", "NiftyReg-NMI", "Affine ICP", "Affine ICP (GT masks)",
            "Centre alignment"]
    assert list(summary["method"]) == rows
    pairs = pd.read_csv(out / "evaluation" / "metrics" / "tre_pair.csv")
    keys = {m: set(pairs[pairs["method"] == m]["case"]) for m in rows}
    assert all(k == keys["Ours"] and k for k in keys.values())  # the same pairs for every row
    tests = pd.read_csv(out / "evaluation" / "tables" / "tre_tests.csv")
    assert len(tests) == 2 * 2 * 5  # 2 tasks x 2 Ours rows x 5 other rows
    assert set(tests["ours"]) == {"Ours", "Ours + pose + part"} and "NiftyReg-NMI" in set(tests["other"])
    assert "## tre_tests" in printed and "Ours + pose + part" in printed
    # the phantoms' anatomical landmarks, on the same pairs, with their own tests
    landmarks = pd.read_csv(out / "evaluation" / "metrics" / "landmark_pair.csv")
    assert {m: set(landmarks[landmarks["method"] == m]["case"]) for m in rows} == {m: keys["Ours"] for m in rows}
    assert summary["landmarks_pair"].notna().all() and summary["landmarks_reference"].notna().all()
    assert "## landmarks_tre_pair" in printed and "## landmark_tests" in printed
    # the run records how it was made, and `gnnreg report` writes its numbers with that provenance
    import json

    info = json.loads((out / "evaluation" / "evaluation_info.json").read_text())
    assert info["command"].startswith("gnnreg demo --profile smoke") and info["machine"]["cores"] >= 1
    assert main(["report", "--run", str(out), "--out", str(tmp_path / "demo.md")]) == 0
    doc = (tmp_path / "demo.md").read_text()
    assert info["git_commit"][:12] in doc and info["machine"]["cpu"] in doc
    for _, row in summary.iterrows():
        assert f"| {row['method']} | " in doc and f"{row['tre_pair']:.2f} ± {row['tre_pair_std']:.2f}" in doc
    # the pose model's checkpoint records its pose stage; the paper row's does not use one
    import torch

    for run, mode, part in (("ours", "none", 0.0), ("ours_pose", "affine", 3.0)):
        ckpt = torch.load(out / run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
        assert ckpt["hyper_parameters"]["pose_stage"]["init_args"]["mode"] == mode
        assert ckpt["hyper_parameters"]["loss"]["init_args"]["lambda_part"] == part
