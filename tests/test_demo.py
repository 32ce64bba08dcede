"""The README's first command, ``gnnreg demo``, on the smoke profile: the Ours rows (the paper's
method, the profile's default: the pose stage and the part-aware Chamfer, and the mask-conditioned
model on both tracks), NiftyReg-SSD/-NMI,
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
    rows = ["Ours", "Ours + pose + part", "Ours + masks", "Ours + masks (given masks)", "NiftyReg-SSD",
            "NiftyReg-NMI", "Affine ICP", "Affine ICP (GT masks)", "Centre alignment"]
    assert list(summary["method"]) == rows
    given = {"Ours + masks (given masks)", "Affine ICP (GT masks)"}  # the two tracks, on the same pairs
    assert dict(zip(summary["method"], summary["track"], strict=True)) == {
        m: "given masks" if m in given else "image only" for m in rows}
    pairs = pd.read_csv(out / "evaluation" / "metrics" / "tre_pair.csv")
    keys = {m: set(pairs[pairs["method"] == m]["case"]) for m in rows}
    assert all(k == keys["Ours"] and k for k in keys.values())  # the same pairs for every row
    tests = pd.read_csv(out / "evaluation" / "tables" / "tre_tests.csv")
    # 2 tasks x (3 image-only Ours rows x 4 image-only others + 1 given-masks Ours row x 1 given-masks other)
    assert len(tests) == 2 * (3 * 4 + 1 * 1)
    assert set(tests["ours"]) == {"Ours", "Ours + pose + part", "Ours + masks", "Ours + masks (given masks)"}
    assert set(tests[tests["ours"] == "Ours + masks (given masks)"]["other"]) == {"Affine ICP (GT masks)"}
    assert "## appendix_tre_pair_given_masks" in printed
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

    for run, mode, part, inputs in (("ours", "none", 0.0, "image"), ("ours_pose", "affine", 3.0, "image"),
                                    ("ours_masks", "affine", 3.0, "image+mask")):
        ckpt = torch.load(out / run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
        assert ckpt["hyper_parameters"]["pose_stage"]["init_args"]["mode"] == mode
        assert ckpt["hyper_parameters"]["loss"]["init_args"]["lambda_part"] == part
        assert ckpt["hyper_parameters"]["network"]["init_args"]["input_mode"] == inputs
