"""Experiments: ablation overrides change exactly their keys, the sweep files are valid and their
command runs, the runner fits/evaluates/skips/resumes, and aggregation rebuilds Table 3, its seed
spread and the appendix TRE tables (numbers checked against pandas-free numpy on hand-made runs)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from gnnreg import SUBREGIONS
from gnnreg.cli.experiments import cmd_experiment
from gnnreg.evaluation.tables import ABLATION_METHODS
from gnnreg.experiments import registry
from gnnreg.experiments.aggregate import aggregate
from gnnreg.experiments.runs import planned_runs

ROOT = Path(__file__).resolve().parents[1]

#: What each ablation must change relative to "ours" (dotted key -> resolved value), from Sec. 4.5.
M = "model.init_args."
NET, LOSS, POSE = M + "network.init_args.", M + "loss.init_args.", M + "pose_stage.init_args."
EXPECTED_CHANGES = {
    "ours": {},
    "variable_ref": {M + "variable_reference": True, "data.init_args.reference_pool": True},
    "no_normal_features": {NET + "alphas": [0.0]},
    "constant_lambda_vox": {LOSS + "seg_schedule": 1.0},
    "classical_chamfer": {LOSS + "use_curvature": False},
    "laplacian": {LOSS + "displacement_weighting": "uniform"},
    "no_disp_reg": {LOSS + "disp_reg": False},
    "constant_lambda_edge": {LOSS + "edge_schedule": 1.0},
    "ours_global": {NET + "global_pose": "similarity", "data.init_args.augment_rotation_deg": 10.0,
                    "data.init_args.augment_scale": 0.05},
    "ours_pose": {POSE + "mode": "affine"},
    "ours_pose_part": {POSE + "mode": "affine", LOSS + "lambda_part": 3.0, M + "reference_landmarks": "image",
                       M + "phi": {"kind": "thin_plate", "smoothing": 3.0, "tangential_weight": 0.03, "centres": 200,
                                   "inverse_consistent": True},
                       M + "predicted_fit": {"iterations": 5, "stiffness": [10.0, 3.0, 1.0], "trim_mm": 10.0,
                                             "normal_agreement": 0.0, "grow_to": 0.3}},
}


def resolved(configs: list[Path]) -> dict:
    """The config LightningCLI resolves from ``--config`` files in order (``--print_config``)."""
    from gnnreg.cli import main

    out = io.StringIO()
    args = ["fit"] + [a for c in configs for a in ("--config", str(c))] + ["--print_config"]
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_, pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["gnnreg", *args])
        main(args)
    assert exit_.value.code in (0, None), out.getvalue()[-2000:]
    return yaml.safe_load(out.getvalue())


def flatten(d: dict, prefix: str = "") -> dict:
    """Dotted keys; the values under ``init_args`` are leaves (a schedule dict, a Phi, is one value),
    except a part's own ``class_path`` / ``init_args``."""
    flat = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        part = isinstance(v, dict) and "class_path" in v
        nested = isinstance(v, dict) and v and (part or not prefix.endswith("init_args."))
        flat |= flatten(v, key + ".") if nested else {key: v}
    return flat


# ------------------------------------------------------------------------------ registry / configs
def test_registry_rows_match_the_tables_and_files_exist():
    assert {e.label for e in registry.ABLATIONS} == set(ABLATION_METHODS)
    assert [e.label for e in registry.ABLATIONS][:8] == [
        "Ours", "Variable ref.", "w/o norm. feat.", "Constant λ_vox", "Classical chamfer", "Laplacian",
        "w/o disp. reg.", "Constant λ_edge"]
    assert set(EXPECTED_CHANGES) == {e.name for e in registry.ABLATIONS}
    for exp in registry.ABLATIONS + registry.BASELINES:
        for path in exp.config_paths():
            assert path.is_file(), path
    for exp in registry.ABLATIONS:
        first = exp.config_paths()[-1].read_text().splitlines()[0]  # the row's own override
        assert first.startswith("# ") and "Table 3 row" in first, exp.name
    with pytest.raises(ValueError, match="unknown experiment 'nope'.*ours"):
        registry.get("nope")


@pytest.mark.parametrize("profile", ["cpu"])
def test_each_ablation_changes_exactly_its_keys(profile):
    spec = registry.get_profile(profile)
    base = flatten(resolved(spec.base_configs() + registry.get("ours").config_paths()))
    profile_cfg = flatten(resolved(spec.base_configs()))
    # "ours" is the profile itself with the paper's method (no pose stage, no part-aware Chamfer,
    # training crops uncut by a field of view, whatever the default)
    assert base[POSE + "mode"] == "none" and base[LOSS + "lambda_part"] == 0.0
    assert base[M + "reference_landmarks"] == "mesh"
    assert base[M + "phi"] is None  # Phi's defaults: the paper's piecewise linear interpolator
    assert base.get("data.init_args.fov_cut") is None
    assert base[M + "predicted_fit"] is None  # no fit onto the U-Net's mask
    changed = {k for k in set(base) | set(profile_cfg) if base.get(k) != profile_cfg.get(k)}
    assert changed <= {POSE + "mode", LOSS + "lambda_part", M + "reference_landmarks", M + "phi",
                       "data.init_args.fov_cut", M + "predicted_fit"}
    fov_cut = "data.init_args.fov_cut"
    for exp in registry.ABLATIONS:
        expected = dict(EXPECTED_CHANGES[exp.name])
        if not exp.configs[0].endswith("paper_method.yaml") and profile_cfg.get(fov_cut) is not None:
            expected[fov_cut] = profile_cfg[fov_cut]  # the profile's own row keeps its field-of-view cuts
        cfg = flatten(resolved(spec.base_configs() + exp.config_paths()))
        assert set(cfg) >= set(base) - {k for k in base if k in expected}
        differ = {k: cfg.get(k) for k in set(cfg) | set(base) if cfg.get(k) != base.get(k)}
        assert differ == expected, exp.name


def test_planned_runs_seed_niftyreg_once():
    runs = planned_runs([0, 1])
    assert ("ours", 0) in runs and ("ours", 1) in runs and ("weaklysup_bce", 1) in runs
    assert ("niftyreg_ssd", 0) in runs and ("niftyreg_ssd", 1) not in runs
    assert len(runs) == 2 * 18 + 2  # 11 Table 3 rows + 7 learning baselines, x 2 seeds; NiftyReg once
    cpu = planned_runs([0, 1], baseline_seeds=registry.get_profile("cpu").baseline_seeds)
    assert ("ours", 1) in cpu and ("weaklysup_bce", 0) in cpu and ("weaklysup_bce", 1) not in cpu
    assert len(cpu) == 2 * 11 + 7 + 2


# ------------------------------------------------------------------------------------------ sweeps
def load_sweep(name: str) -> dict:
    return yaml.safe_load((ROOT / "sweeps" / name).read_text())


@pytest.mark.parametrize("name,group,seeds", [("ablations.yaml", registry.ABLATIONS, [0, 1]),
                                              ("baselines.yaml", registry.BASELINES, [0])])
def test_sweep_files_validate(name, group, seeds):
    sweep = load_sweep(name)
    assert {"program", "command", "method", "parameters"} <= set(sweep)
    assert sweep["method"] == "grid"
    assert (ROOT / sweep["program"]).is_file()
    cmd = sweep["command"]
    assert cmd[cmd.index("-m") + 1] == "gnnreg.cli.experiments" and "sweep-agent" in cmd and cmd[-1] == "${args}"
    params = sweep["parameters"]
    assert params["name"]["values"] == [e.name for e in group]
    assert all(v in registry.EXPERIMENTS for v in params["name"]["values"])
    assert params["seed"]["values"] == seeds


def expand_agent_command(sweep: dict, params: dict) -> list[str]:
    """The command ``wandb agent`` runs for one parameter set, expanded with wandb's own helpers as
    its agent does (``${interpreter}`` is ``python`` there, i.e. the active venv's; here the same)."""
    from wandb.sdk.launch.sweeps import utils as sweep_utils

    variables = sweep_utils.create_sweep_command_args({"args": {k: {"value": v} for k, v in params.items()}})
    variables |= {"interpreter": [sys.executable], "program": [sweep["program"]], "env": ["/usr/bin/env"]}
    out = []
    for c in sweep_utils.create_sweep_command(sweep["command"]):
        out += variables.get(c[2:-1]) or [] if c.startswith("${") and c.endswith("}") else [c]
    return out


def test_sweep_agent_command_runs_one_experiment(phantom_root, tmp_path):
    cmd = expand_agent_command(load_sweep("ablations.yaml"), {"name": "no_normal_features", "seed": 1})
    assert cmd[-2:] == ["--name=no_normal_features", "--seed=1"]
    env = os.environ | {"WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path / "wandb"), "GNNREG_PROFILE": "smoke",
                        "GNNREG_DATA_ROOT": str(phantom_root), "GNNREG_CACHE_DIR": str(tmp_path / "cache"),
                        "GNNREG_RESULTS": str(tmp_path / "results")}
    (tmp_path / "wandb").mkdir()
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    folder = tmp_path / "results" / "smoke" / "no_normal_features" / "seed1"
    done = json.loads((folder / "DONE").read_text())
    assert done["experiment"] == "no_normal_features" and done["label"] == "w/o norm. feat." and done["seed"] == 1
    assert json.loads((folder / "run_info.json").read_text())["seed"] == 1
    ckpt = torch.load(folder / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 4 and ckpt["hyper_parameters"]["network"]["init_args"]["alphas"] == [0.0]
    assert set(pd.read_csv(folder / "metrics" / "tre_reference.csv")["method"]) == {"w/o norm. feat."}
    assert list((folder / "wandb").glob("offline-run-*")), "the fit logged no offline wandb run"


# ------------------------------------------------------------------------------- runner end to end
def run_all(phantom_root, tmp_path, only, capsys) -> tuple[int, str]:
    rc = cmd_experiment(["all", "--profile", "smoke", "--seeds", "0", "--only", *only, "--data-root",
                         str(phantom_root), "--cache-dir", str(tmp_path / "cache"), "--results",
                         str(tmp_path / "results"), "--no-wandb", "--n-pairs", "2"])
    return rc, capsys.readouterr().out


def check_rerun_redoes_only_deleted(phantom_root, tmp_path, only, capsys):
    """Delete one run's DONE (-> re-evaluated) and another's DONE + FIT_DONE (-> fit resumed from
    last.ckpt); every other run is skipped with its DONE untouched."""
    res = tmp_path / "results" / "smoke"
    before = {n: (res / n / "seed0" / "DONE").read_bytes() for n in only}
    redo, resume = only[1], only[0]
    (res / redo / "seed0" / "DONE").unlink()
    (res / resume / "seed0" / "DONE").unlink()
    (res / resume / "seed0" / "FIT_DONE").unlink()
    rc, log = run_all(phantom_root, tmp_path, only, capsys)
    assert rc == 0, log[-3000:]
    actions = [line.split()[:2] for line in log.splitlines() if line.startswith("[")]
    touched = {tag.split("/")[1] for act, tag in actions if act in ("[fit]", "[resume]", "[evaluate]")}
    assert touched == {redo, resume}
    assert ["[resume]", f"smoke/{resume}/seed0"] in actions and ["[fit]", f"smoke/{redo}/seed0"] not in actions
    for n in only:
        if n not in (redo, resume):
            assert ["[skip]", f"smoke/{n}/seed0"] in actions
            assert (res / n / "seed0" / "DONE").read_bytes() == before[n]
        else:
            assert (res / n / "seed0" / "DONE").is_file()


def check_table3(tmp_path, labels):
    tables = aggregate("smoke", tmp_path / "results", wandb=True, log=lambda *_: None)
    t3 = tables["table3_ablation"]
    assert list(t3.mean.index) == [m for m in ABLATION_METHODS if m in labels]
    # independent recomputation of one cell: Ours' TRE-reference pooled over (case, sub-region)
    tre = pd.read_csv(tmp_path / "results" / "smoke" / "ours" / "seed0" / "metrics" / "tre_reference.csv")
    assert t3.mean.at["Ours", "tre_reference"] == pytest.approx(np.mean(tre["value"]))
    out = tmp_path / "results" / "smoke" / "tables"
    for stem in ("table3_ablation", "table3_ablation_seed_spread", "appendix_tre_reference", "appendix_tre_pair"):
        for ext in ("md", "tex", "csv"):
            assert (out / f"{stem}.{ext}").is_file(), f"{stem}.{ext}"
    used = json.loads((tmp_path / "results" / "smoke" / "runs_used.json").read_text())
    assert {r["label"] for r in used["runs"]} >= set(labels)
    assert all(r["fit_git_commit"] or r["experiment"].startswith("niftyreg") for r in used["runs"])
    wandb_tables = list((tmp_path / "results" / "smoke" / "wandb").glob(
        "offline-run-*/files/media/table/tables/table3_ablation_*.table.json"))
    assert wandb_tables, "aggregate logged no wandb table"
    logged = json.loads(wandb_tables[0].read_text())
    assert [row[0] for row in logged["data"]] == list(t3.mean.index)
    # the dashboard's bar charts live in the offline run's record stream (no summary file offline)
    stream = next(wandb_tables[0].parents[4].glob("run-*.wandb")).read_bytes()
    assert stream.count(b"wandb/bar/v0") >= len(t3.mean.columns)
    for key in t3.mean.columns:
        assert f"charts/table3_ablation/{key}_table".encode() in stream, key


def test_all_every_config_skip_resume_and_aggregate(phantom_root, tmp_path, capsys, monkeypatch):
    """The PROFILE=smoke run of issue 7: every ablation and every learning baseline fits a few steps
    and is evaluated (plus NiftyReg-SSD where its binaries are installed), Table 3 and the appendix
    tables are built, and a re-run redoes only what was deleted."""
    from gnnreg.baselines.niftyreg import NiftyRegNotFound, find_binaries

    monkeypatch.setenv("WANDB_MODE", "offline")
    learning = [e.name for e in registry.BASELINES if e.trains]
    only = [e.name for e in registry.ABLATIONS] + learning
    try:
        find_binaries()
        only.append("niftyreg_ssd")
    except NiftyRegNotFound:
        pass
    rc, log = run_all(phantom_root, tmp_path, only, capsys)
    assert rc == 0, log[-5000:]
    check_table3(tmp_path, [e.label for e in registry.ABLATIONS])
    appendix = aggregate("smoke", tmp_path / "results", wandb=False, log=lambda *_: None)["appendix_tre_reference"]
    assert list(appendix.mean.index) == ["Ours"] + [registry.get(n).label for n in only if n in learning
                                                    or n.startswith("niftyreg")]
    check_rerun_redoes_only_deleted(phantom_root, tmp_path, only, capsys)


def test_all_stops_at_a_sigterm_instead_of_starting_the_next_run(phantom_root, tmp_path, capsys, monkeypatch):
    """A fit stopped by SIGTERM (``gnnreg fit`` exits 143, see tests/test_training.py) stops the whole
    ``experiment all`` with status 143: no FIT_DONE/DONE for that run, no later run started."""
    from gnnreg.experiments import runs as runner

    calls = []

    def interrupted_fit(args):
        calls.append(args[0])
        raise runner.RunInterrupted("gnnreg fit was stopped by SIGTERM")

    monkeypatch.setattr(runner, "_cli", interrupted_fit)
    rc, log = run_all(phantom_root, tmp_path, ["ours", "laplacian"], capsys)
    assert rc == 143 and calls == ["fit"], log[-2000:]
    assert "[interrupted] ours/seed0" in log and "interrupted: 1" in log
    res = tmp_path / "results" / "smoke"
    assert not (res / "ours" / "seed0" / "FIT_DONE").exists() and not (res / "ours" / "seed0" / "DONE").exists()
    assert not (res / "laplacian").exists()


# ----------------------------------------------------------------------------- aggregation numbers
def fake_run(profile_dir: Path, name: str, seed: int, rng) -> dict[str, pd.DataFrame]:
    """A finished run folder with random metrics CSVs (two cases, all sub-regions)."""
    label = registry.get(name).label
    folder = profile_dir / name / f"seed{seed}"
    cases = ["a:L3", "b:L3"]
    frames = {
        "vertebra": pd.DataFrame([{"method": label, "case": c, "metric": m, "value": rng.uniform(0.5, 1.0)}
                                  for c in cases for m in ("Dice", "HD", "HD95", "ASSD")]),
        "tre_reference": pd.DataFrame([{"method": label, "case": c, "metric": s, "value": rng.uniform(1, 5)}
                                       for c in cases for s in SUBREGIONS]),
        "tre_pair": pd.DataFrame([{"method": label, "case": "a:L3->b:L3", "metric": s, "value": rng.uniform(1, 5)}
                                  for s in SUBREGIONS]),
    }
    for kind, df in frames.items():
        (folder / "metrics").mkdir(parents=True, exist_ok=True)
        df.to_csv(folder / "metrics" / f"{kind}.csv", index=False)
    (folder / "DONE").write_text(json.dumps({"experiment": name, "seed": seed, "fit_git_commit": "abc"}))
    return frames


def test_aggregate_pools_seeds_and_reports_the_seed_spread(tmp_path):
    rng = np.random.default_rng(5)
    prof = tmp_path / "results" / "cpu"
    data = {(n, s): fake_run(prof, n, s, rng) for n in ("ours", "no_disp_reg", "weaklysup_bce") for s in (0, 1)}
    (prof / "laplacian" / "seed0").mkdir(parents=True)  # unfinished: no DONE, not used
    tables = aggregate("cpu", tmp_path / "results", wandb=False, log=lambda *_: None)
    t3, spread = tables["table3_ablation"], tables["table3_ablation_seed_spread"]
    assert list(t3.mean.index) == ["Ours", "w/o disp. reg."]
    tre = [data[("no_disp_reg", s)]["tre_reference"]["value"].to_numpy() for s in (0, 1)]
    assert t3.mean.at["w/o disp. reg.", "tre_reference"] == pytest.approx(np.concatenate(tre).mean())
    assert t3.std.at["w/o disp. reg.", "tre_reference"] == pytest.approx(np.concatenate(tre).std(ddof=1))
    per_seed = [t.mean() for t in tre]
    assert spread.std.at["w/o disp. reg.", "tre_reference"] == pytest.approx(np.std(per_seed, ddof=1))
    dice = [data[("ours", s)]["vertebra"].query("metric == 'Dice'")["value"].mean() for s in (0, 1)]
    assert spread.mean.at["Ours", "Dice"] == pytest.approx(100 * np.mean(dice))
    assert spread.std.at["Ours", "Dice"] == pytest.approx(100 * np.std(dice, ddof=1))
    better = min(("Ours", "w/o disp. reg."), key=lambda m: t3.mean.at[m, "HD"])
    assert t3.bold.at[better, "HD"] and not spread.bold.to_numpy().any()
    app = tables["appendix_tre_pair"]
    assert list(app.mean.index) == ["Ours", "WeaklySup-BCE"] and list(app.mean.columns)[:1] == ["SP"]
    used = json.loads((prof / "runs_used.json").read_text())
    assert len(used["runs"]) == 6 and "laplacian/seed0" in used["missing"] and "niftyreg_nmi/seed0" in used["missing"]
    assert "niftyreg_nmi/seed1" not in used["missing"] and "weaklysup_dice/seed1" not in used["missing"]


# ---------------------------------------------------------------------------------------- bad input
def test_bad_input_is_reported(tmp_path, capsys):
    assert cmd_experiment(["aggregate", "--profile", "smoke", "--results", str(tmp_path), "--no-wandb"]) == 2
    assert "no finished runs" in capsys.readouterr().err
    assert cmd_experiment(["run", "ours", "--profile", "paper", "--data-root", str(tmp_path / "none"),
                           "--results", str(tmp_path / "r")]) == 2
    assert "none: data root not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cmd_experiment(["run", "no_such_experiment"])
    assert "invalid choice" in capsys.readouterr().err


# ------------------------------------------------------------------------------ learning, end to end
@pytest.mark.slow
def test_cpu_profile_ours_learns_beyond_centre_alignment(tmp_path, capsys, monkeypatch):
    """``gnnreg experiment`` with the cpu profile (24 phantoms at 1 mm, 200 steps, ~5 min on 2 cores):
    the trained "Ours" carries the reference's sub-region centroids to held-out vertebrae clearly
    better than the centre-alignment floor (measured here: TRE-reference 4.5 vs 7.2 mm) and segments
    them (Dice 0.90). A model that did not learn stays at the floor and fails."""
    from gnnreg.cli import main

    monkeypatch.setenv("WANDB_MODE", "offline")
    data = tmp_path / "phantoms"  # missing: the runner writes the profile's phantoms
    rc = cmd_experiment(["all", "--profile", "cpu", "--seeds", "0", "--only", "ours", "--data-root", str(data),
                         "--cache-dir", str(tmp_path / "cache"), "--results", str(tmp_path / "results"),
                         "--no-wandb", "--n-pairs", "10"])
    assert rc == 0, capsys.readouterr().out[-3000:]
    run = tmp_path / "results" / "cpu" / "ours" / "seed0"
    floor = tmp_path / "floor"
    assert main(["evaluate", "--centre-alignment", "--config", str(run / "config.yaml"), "--out", str(floor),
                 "--n-pairs", "10", "--data.reference_pool", "false"]) in (0, None)

    def mean(folder, stem, metric=None):
        df = pd.read_csv(folder / "metrics" / f"{stem}.csv")
        return float(df[df["metric"] == metric]["value"].mean() if metric else df["value"].mean())

    ours, centre = mean(run, "tre_reference"), mean(floor, "tre_reference")
    assert ours < 0.8 * centre, (ours, centre)
    assert mean(run, "tre_pair") < 0.85 * mean(floor, "tre_pair")
    assert mean(run, "vertebra", "Dice") > 0.85


def test_aggregate_draws_each_learning_baselines_validation_curve(tmp_path):
    """Issue 15: one convergence figure per learning baseline from its runs' CSVLogger metrics.csv
    (training rows, without validation values, are dropped), centre alignment as the floor."""
    from gnnreg.experiments.aggregate import convergence_figures, finished_runs, validation_curves

    rng = np.random.default_rng(0)
    prof = tmp_path / "results" / "cpu"
    for name in ("ours", "weaklysup_bce"):
        fake_run(prof, name, 0, rng)
    rows = [{"step": s, "train/loss": 1.0 / (s + 1)} for s in range(0, 60, 10)]
    rows += [{"step": s, "val/dice": d, "val/tre_reference": t, "val/dice_centre": 0.6, "val/tre_reference_centre": 8.0}
             for s, d, t in ((19, 0.7, 6.0), (39, 0.8, 5.0), (59, 0.85, 4.0))]
    pd.DataFrame(rows).to_csv(prof / "weaklysup_bce" / "seed0" / "metrics.csv", index=False)
    runs = finished_runs(prof)
    curves, reference = validation_curves(next(r for r in runs if r.name == "weaklysup_bce"))
    assert list(curves["step"]) == [19, 39, 59] and list(curves["dice"]) == [0.7, 0.8, 0.85]
    assert list(curves["tre_reference"]) == [6.0, 5.0, 4.0] and reference == {"centre alignment": (0.6, 8.0)}
    # Ours is no learning baseline and has no metrics.csv: no figure for it
    assert convergence_figures(runs, prof / "figures") == [prof / "figures" / "convergence_weaklysup_bce.png"]
    aggregate("cpu", tmp_path / "results", wandb=False, log=lambda *_: None)
    png = prof / "figures" / "convergence_weaklysup_bce.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((prof / "runs_used.json").read_text())["figures"] == ["figures/convergence_weaklysup_bce.png"]


def test_an_experiments_own_budget_is_merged_last_in_its_profile_only(tmp_path):
    """A learning baseline's step budget (gnnreg/experiments/budgets/cpu/<name>.yaml) overrides the
    profile's shared budget after the experiment's own config, and the smoke profile does not see it."""
    import yaml

    from gnnreg.experiments.runs import RunSettings, fit_args

    exp = registry.get("voxelmorph_dice")
    budget = registry.BUDGETS / "cpu" / "voxelmorph_dice.yaml"
    settings = RunSettings(profile="cpu", data_root=tmp_path, results=tmp_path)
    args = fit_args(exp, settings, 0, tmp_path, False)
    configs = [a for i, a in enumerate(args) if args[i - 1] == "--config"]
    assert configs[-2:] == [str(p) for p in exp.config_paths()] + [str(budget)]
    assert yaml.safe_load(budget.read_text())["trainer"]["max_steps"] > 200  # the shared cpu budget
    smoke = fit_args(exp, RunSettings(profile="smoke", data_root=tmp_path, results=tmp_path), 0, tmp_path, False)
    assert str(budget) not in smoke and registry.get_profile("smoke").experiment_budget("voxelmorph_dice") is None
