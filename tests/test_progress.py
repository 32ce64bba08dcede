"""Logs a person can read: piped output has lines, not carriage-return updates."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

from gnnreg.progress import bar

ROOT = Path(__file__).resolve().parents[1]


def test_bar_prints_lines_every_few_percent_when_not_a_terminal():
    out = io.StringIO()
    assert list(bar(range(20), desc="stage", unit="case", every_percent=25, stream=out)) == list(range(20))
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert lines[0] == "stage: started (20 case)" and lines[-1].startswith("stage: done, 20 case in ")
    assert [line.split(" (")[0] for line in lines[1:-1]] == ["stage: 5/20 case", "stage: 10/20 case",
                                                               "stage: 15/20 case"]


def test_a_piped_fit_writes_no_carriage_returns(phantom_root, tmp_path):
    env = {**os.environ, "WANDB_MODE": "offline", "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-m", "gnnreg.cli", "fit", "--config", str(ROOT / "configs" / "smoke.yaml"),
                          "--data.root", str(phantom_root), "--data.cache_dir", str(tmp_path / "cache"),
                          "--run_dir", str(tmp_path / "run"), "--wandb", "false", "--trainer.max_steps", "3",
                          "--trainer.enable_progress_bar", "true"],
                         capture_output=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    log = res.stdout + res.stderr
    assert b"\r" not in log
    text = log.decode()
    assert "fit: started (3 steps)" in text and "fit: done, 3 steps" in text
    assert text.count("Tip:") <= 1
