"""``gnnreg report``: a results document and the README's results block written from a run folder,
with the run's provenance and the run's numbers exactly as its summary.csv holds them."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from gnnreg.cli import main
from gnnreg.evaluation.results_doc import BEGIN, END, read_run, replace_block, summary_table
from gnnreg.machine import command_line, machine

MACHINE = {"cpu": "Test CPU 9000", "cores": 2, "vector_flags": ["avx2", "avx512_bf16"], "os": "Linux"}
COMMIT = "0123456789abcdef0123456789abcdef01234567"


def _demo_run(root, dirty=False):
    """A demo run folder as ``gnnreg demo`` leaves it: the evaluation's summary, one table, the
    evaluation's record and one training run's record."""
    ev = root / "demo" / "evaluation"
    (ev / "metrics").mkdir(parents=True)
    (ev / "tables").mkdir()
    pd.DataFrame([
        {"method": "Ours", "tre_reference": 3.4312, "tre_reference_std": 1.5251, "tre_pair": 3.4449,
         "tre_pair_std": 1.8401, "landmarks_reference": 3.351, "landmarks_reference_std": 1.84,
         "landmarks_pair": 3.52, "landmarks_pair_std": 1.93, "Dice": 0.90312, "Dice_std": 0.0104,
         "HD": 5.6849, "HD_std": 1.0512, "HD95": 4.0, "ASSD": 1.4512, "ASSD_std": 0.0911},
        {"method": "NiftyReg-NMI", "tre_reference": 1.4938, "tre_reference_std": 1.0312, "tre_pair": 1.4751,
         "tre_pair_std": 1.1049, "landmarks_reference": 1.49, "landmarks_reference_std": 1.36,
         "landmarks_pair": 1.32, "landmarks_pair_std": 1.40, "Dice": 0.8861, "Dice_std": 0.031,
         "HD": 5.80, "HD_std": 0.65, "HD95": 4.5, "ASSD": 1.65, "ASSD_std": 0.14},
    ]).to_csv(ev / "metrics" / "summary.csv", index=False)
    (ev / "tables" / "appendix_tre_pair.md").write_text("| | SP |\n|---|---|\n| Ours | 1.56±0.20 |\n")
    info = {"git_commit": COMMIT, "git_dirty": dirty, "python": "3.11.9", "packages": {"torch": "2.13.0"},
            "seed": 0, "date": "2026-12-21T10:00:00+00:00", "machine": MACHINE,
            "command": "gnnreg demo --profile cpu --out runs/demo",
            "checkpoints": [str(root / "demo/ours/checkpoints/last.ckpt")]}
    (ev / "evaluation_info.json").write_text(json.dumps(info))
    (root / "demo" / "ours").mkdir()
    (root / "demo" / "ours" / "run_info.json").write_text(json.dumps(info | {"date": "2026-12-21T09:55:00+00:00"}))
    return root / "demo"


def test_summary_table_has_the_exact_numbers_and_bolds_the_best():
    table = summary_table(pd.DataFrame([
        {"method": "A", "tre_pair": 1.005, "tre_pair_std": 0.5, "Dice": 0.9049, "Dice_std": 0.01},
        {"method": "B", "tre_pair": 2.0, "tre_pair_std": float("nan"), "Dice": 0.95, "Dice_std": 0.02}]))
    lines = table.splitlines()
    assert lines[0] == "| method | TRE-pair (mm) | Dice (%) |"
    assert lines[2] == "| A | **1.00 ± 0.50** | 90.5 ± 1.0 |"
    assert lines[3] == "| B | 2.00 | **95.0 ± 2.0** |"


def test_report_writes_provenance_tables_and_the_readme_block(tmp_path, capsys):
    run = _demo_run(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n\n{BEGIN}\nold table\n{END}\n\nafter\n")
    out = tmp_path / "docs" / "results" / "demo.md"
    assert main(["report", "--run", str(run), "--out", str(out), "--readme", str(readme)]) == 0
    doc = out.read_text()
    for text in ("Test CPU 9000, 2 cores (avx2, avx512_bf16)", COMMIT[:12],
                 "`gnnreg demo --profile cpu --out runs/demo`",
                 "2026-12-21T09:55:00+00:00 to 2026-12-21T10:00:00+00:00", "torch 2.13.0", "3.11.9",
                 "| Ours | 3.43 ± 1.53 | 3.44 ± 1.84 | 3.35 ± 1.84 | 3.52 ± 1.93 | **90.3 ± 1.0** | **5.68 ± 1.05** "
                 "| **1.45 ± 0.09** |",
                 "| NiftyReg-NMI | **1.49 ± 1.03** | **1.48 ± 1.10** | **1.49 ± 1.36** | **1.32 ± 1.40** "
                 "| 88.6 ± 3.1 | 5.80 ± 0.65 | 1.65 ± 0.14 |",
                 "## appendix_tre_pair", "| Ours | 1.56±0.20 |", "gnnreg report --run"):
        assert text in doc, text
    assert "uncommitted" not in doc and "HD95" not in doc
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n\n" + BEGIN) and text.endswith(END + "\n\nafter\n")
    assert "old table" not in text and "| Ours | 3.43 ± 1.53 |" in text
    assert "Test CPU 9000" in text and COMMIT[:12] in text and "(docs/results/demo.md)" in text
    assert "Command: `gnnreg demo --profile cpu --out runs/demo`." in text
    # run again: the block is replaced, not added
    assert main(["report", "--run", str(run), "--out", str(out), "--readme", str(readme)]) == 0
    assert readme.read_text().count(BEGIN) == 1 and readme.read_text().count("| Ours | 3.43") == 1


def test_report_says_what_a_run_did_not_record(tmp_path):
    run = _demo_run(tmp_path, dirty=True)
    info_path = run / "evaluation" / "evaluation_info.json"
    info = json.loads(info_path.read_text())
    for key in ("machine", "command", "date"):
        info.pop(key)
    info_path.write_text(json.dumps(info))
    (run / "ours" / "run_info.json").unlink()
    folder = read_run(run)
    assert folder.kind == "demo"
    out = tmp_path / "r.md"
    assert main(["report", "--run", str(run), "--out", str(out)]) == 0
    doc = out.read_text()
    assert "| machine | not recorded |" in doc and "| command | not recorded |" in doc
    assert f"{COMMIT[:12]} (with uncommitted changes)" in doc


def test_experiment_profile_folder_gives_table3_and_every_runs_commit(tmp_path):
    profile = tmp_path / "results" / "cpu"
    (profile / "tables").mkdir(parents=True)
    (profile / "tables" / "table3_ablation.md").write_text("| | TRE-reference |\n|:--|:--|\n| Ours | 3.33±2.14 |\n")
    runs = []
    for k, commit in enumerate(("a" * 40, "b" * 40)):
        folder = profile / "ours" / f"seed{k}"
        folder.mkdir(parents=True)
        (folder / "run_info.json").write_text(json.dumps({"git_commit": commit, "machine": MACHINE}))
        runs.append({"experiment": "ours", "label": "Ours", "seed": k, "folder": f"ours/seed{k}"})
    (profile / "runs_used.json").write_text(json.dumps({"profile": "cpu", "runs": runs}))
    readme = tmp_path / "README.md"
    readme.write_text(f"{BEGIN}\n{END}\n")
    assert main(["report", "--run", str(profile), "--out", str(tmp_path / "t3.md"), "--readme", str(readme)]) == 0
    doc = (tmp_path / "t3.md").read_text()
    assert "## table3_ablation" in doc and "| Ours | 3.33±2.14 |" in doc
    assert "aaaaaaaaaaaa (training (ours/seed0)); bbbbbbbbbbbb (training (ours/seed1))" in doc
    assert "| Ours | 3.33±2.14 |" in readme.read_text()


def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x.md"
    assert main(["report", "--run", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "not a run folder" in err[0]
    run = _demo_run(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text("no markers\n")
    assert main(["report", "--run", str(run), "--out", str(out), "--readme", str(readme)]) == 2
    assert "no results block" in capsys.readouterr().err
    assert not out.exists() and readme.read_text() == "no markers\n"
    with pytest.raises(ValueError, match="no results block"):
        replace_block(f"{END}\n{BEGIN}\n", "x")


def test_machine_reads_cpu_model_and_vector_flags(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: AMD EPYC Test\nflags\t\t: fpu sse avx2 avx512f amx_bf16\n\n"
                       "processor\t: 1\nmodel name\t: AMD EPYC Test\nflags\t\t: fpu\n")
    m = machine(cpuinfo)
    assert m["cpu"] == "AMD EPYC Test" and m["vector_flags"] == ["avx2", "avx512f", "amx_bf16"]
    assert m["cores"] >= 1
    assert command_line(["/x/.venv/bin/gnnreg", "demo", "--out", "a b"]) == "gnnreg demo --out 'a b'"


def test_relative_checkpoints_are_read_from_the_runs_own_tree(tmp_path, monkeypatch):
    """A demo records its checkpoints relative to where it ran; reported from another folder that
    holds an older run of the same names, the run's own training records are the ones read."""
    run = _demo_run(tmp_path / "clone" / "runs")
    info_path = run / "evaluation" / "evaluation_info.json"
    info = json.loads(info_path.read_text())
    info["checkpoints"] = ["runs/demo/ours/checkpoints/last.ckpt"]
    info_path.write_text(json.dumps(info))
    elsewhere = tmp_path / "other"
    (elsewhere / "runs" / "demo" / "ours").mkdir(parents=True)
    (elsewhere / "runs" / "demo" / "ours" / "run_info.json").write_text(json.dumps({"git_commit": "f" * 40}))
    monkeypatch.chdir(elsewhere)
    records = read_run(run).records
    assert [r["git_commit"] for _, r in records] == [COMMIT, COMMIT]
