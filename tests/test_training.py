"""Training through the real CLI on phantoms: a smoke fit + evaluate, resume after SIGKILL/SIGTERM at the
same step and schedule position, seeded reproducibility, DDP on two CPU processes, and the clear
errors for bad configs and checkpoints."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from gnnreg.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMOKE = str(ROOT / "configs" / "smoke.yaml")


def fit_args(phantom_root, tmp_path, run="run", *extra):
    return ["fit", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir",
            str(tmp_path / "cache"), "--run_dir", str(tmp_path / run), "--wandb", "false",
            "--trainer.enable_progress_bar", "false", *extra]


def gnnreg_cmd(*args) -> list[str]:
    # ``-m`` so Lightning's DDP launcher can re-run the same command in the child processes
    return [sys.executable, "-m", "gnnreg.cli", *args]


@pytest.fixture(scope="module")
def trained(phantom_root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit")
    assert main(fit_args(phantom_root, tmp, "run", "--trainer.max_steps", "6")) == 0
    return tmp, tmp / "run"


def test_fit_writes_run_folder(trained):
    _, run = trained
    for name in ("config.yaml", "run_info.json", "metrics.csv", "checkpoints/last.ckpt"):
        assert (run / name).is_file(), name
    metrics = pd.read_csv(run / "metrics.csv")
    assert {"train/loss", "train/chamfer", "weight/delay", "val/tre_reference", "val/dice"} <= set(metrics.columns)
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 6
    assert ckpt["reference_mesh"]["verts_model"].shape[1] == 3
    assert ckpt["module_class"] == "gnnreg.lightning_module.GNNRegModule"


def test_default_root_dir_is_the_run_folder(phantom_root, tmp_path, monkeypatch, capsys):
    """Lightning's ``--trainer.default_root_dir DIR`` holds the run (over the config's ``run_dir:
    runs/smoke``) when ``--run_dir`` is not given; typed with another ``--run_dir`` it is refused."""
    import yaml

    monkeypatch.chdir(tmp_path)  # the smoke config's run_dir is relative: runs/smoke
    args = fit_args(phantom_root, tmp_path, "unused", "--trainer.max_steps", "2")
    i = args.index("--run_dir")
    no_run_dir = args[:i] + args[i + 2:]
    assert main([*no_run_dir, "--trainer.default_root_dir", str(tmp_path / "root")]) == 0
    for name in ("config.yaml", "run_info.json", "metrics.csv", "checkpoints/last.ckpt"):
        assert (tmp_path / "root" / name).is_file(), name
    assert yaml.safe_load((tmp_path / "root" / "config.yaml").read_text())["run_dir"] == str(tmp_path / "root")
    assert not (tmp_path / "runs").exists() and not (tmp_path / "unused").exists()

    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--trainer.default_root_dir", str(tmp_path / "other")])
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and len(err.splitlines()) == 1
    assert err.startswith("error: --trainer.default_root_dir") and "--run_dir" in err
    assert not (tmp_path / "other").exists() and not (tmp_path / "unused").exists()


def _niftyreg_available() -> bool:
    from gnnreg.baselines.niftyreg import NiftyRegNotFound, find_binaries

    try:
        find_binaries()
        return True
    except NiftyRegNotFound:
        return False


def test_evaluate_from_checkpoint_alone(phantom_root, trained, capsys):
    tmp, run = trained
    out = tmp / "eval"
    niftyreg = ["--niftyreg", "ssd"] if _niftyreg_available() else []
    rc = main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.ckpt"), "--config", SMOKE,
               "--data.root", str(phantom_root), "--data.cache_dir", str(tmp / "cache"), "--out", str(out),
               "--n-pairs", "2", "--centre-alignment", *niftyreg])
    assert rc == 0
    summary = pd.read_csv(out / "metrics" / "summary.csv").set_index("method")
    if niftyreg:
        # crops of different phantoms lie far apart in world space: NiftyReg must register them in
        # their centred frames and so beat the centre alignment it starts from
        assert summary.loc["NiftyReg-SSD", "Dice"] > summary.loc["Centre alignment", "Dice"] + 0.05
    printed = capsys.readouterr().out
    assert "appendix_tre_reference" in printed and "| Ours" in printed
    for rel in ("tables/table1_vertebra_segmentation.md", "tables/appendix_tre_pair.tex", "metrics/tre_reference.csv",
                "figures/tre_reference_boxplot.png", "figures/mesh_subregions.png", "evaluation_info.json"):
        assert (out / rel).is_file(), rel
    tre = pd.read_csv(out / "metrics" / "tre_reference.csv")
    assert set(tre["metric"]) == {"SP", "RL", "LL", "RTP", "LTP", "RAP", "LAP", "RP", "LP", "VB"}
    assert (tre["value"] >= 0).all() and tre["value"].notna().all()


def test_reference_landmarks_ride_on_the_networks_view_of_the_reference_image(phantom_root, trained):
    """``reference_landmarks: image`` (the smoke and cpu profiles): the checkpoint keeps the
    reference vertebra's crop, and the reference's points are carried from the network's own
    deformation of it -- the mesh the evaluation gets for the reference vertebra as a target --
    so the reference maps onto itself by the identity; ``mesh`` is the paper's reference mesh."""
    import numpy as np

    from data_modules.config import build_datamodule
    from gnnreg.registration.checkpoint import load_module
    from gnnreg.registration.ours import GNNRegMethod

    tmp, run = trained
    module = load_module(run / "checkpoints" / "last.ckpt")
    assert module.hparams.reference_landmarks == "image"
    dm = build_datamodule(["--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir",
                           str(tmp / "cache")], "test", "")
    dm.prepare_data(progress=False)
    dm.setup()
    item = dm.reference_item()
    assert torch.equal(module.reference.image, item["image"])  # the crop travelled in the checkpoint
    method = GNNRegMethod(module, dm.preprocess.crop_size, dm.preprocess.spacing)
    as_target, _ = method.deform(item)
    frame = method.landmark_frame()
    np.testing.assert_allclose(frame, as_target, atol=1e-9)
    assert np.abs(frame - module.reference.verts_world).max() > 0.1  # not the reference mesh
    moved = method.reference_to_target(item).transfer(module.reference.targets_world).points
    np.testing.assert_allclose(moved, module.reference.targets_world, atol=1e-6)  # identity on itself
    # the reference's target points are its vertebra's own (defined as every target's), so the
    # training-time validation, measuring the same way, scores the reference vertebra 0 with "image"
    batch = {k: item[k][None] for k in ("image", "mask", "verts", "model_to_world", "targets")}
    batch |= {"case": [item["case"]], "vertebra": [item["vertebra"]], "target_names": [item["target_names"]]}
    ref = module.reference
    own = np.stack([ref.targets_world[ref.target_names.index(n)] for n in item["target_names"]])
    np.testing.assert_allclose(own, item["targets"].numpy(), atol=1e-9)
    cached = np.stack([dm.reference_mesh.targets[n] for n in item["target_names"]])  # read back from the cache
    np.testing.assert_allclose(cached, item["targets"].numpy(), atol=1e-9)
    module.on_validation_epoch_start()
    assert module.evaluate_batch(batch)[0]["tre_reference"] < 1e-6
    module.hparams.reference_landmarks = "mesh"  # the module reads its switch from its hyperparameters
    np.testing.assert_array_equal(module.landmark_frame(), module.reference.verts_world)
    assert module.evaluate_batch(batch)[0]["tre_reference"] > 1e-3  # the mesh is not its own vertebra's map
    module.hparams.reference_landmarks, module.reference.image = "image", None
    with pytest.raises(ValueError, match="reference vertebra's crop"):
        module.landmark_frame()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["sigkill", "sigterm"])
def test_resume_after_a_kill_continues_step_and_schedule(phantom_root, tmp_path, sig):
    """SIGKILL, or SIGTERM (which Lightning turns into a SystemExit of status 0: gnnreg reports 143
    so that `gnnreg experiment` and shells see the fit did not finish), then ``--ckpt_path last``."""
    args = fit_args(phantom_root, tmp_path, "run", "--trainer.max_steps", "400",
                    "--checkpoint_every_n_steps", "3", "--trainer.check_val_every_n_epoch", "1000")
    # prepare the cache first so the killed run spends its time training
    assert main(["prepare", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir",
                 str(tmp_path / "cache")]) == 0
    stderr = open(tmp_path / "stderr.txt", "w")  # closed once the process has ended
    proc = subprocess.Popen(gnnreg_cmd(*args), stdout=subprocess.DEVNULL, stderr=stderr,
                            env=os.environ | {"WANDB_MODE": "offline"})
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    deadline = time.time() + 240
    step = 0
    while time.time() < deadline and proc.poll() is None:
        time.sleep(1.0)
        if last.is_file():
            try:
                step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
            except Exception:  # noqa: BLE001 -- the file may be mid-rename
                continue
            if step >= 6:
                break
    proc.send_signal(sig)
    rc = proc.wait(timeout=120)
    stderr.close()
    assert step >= 6, "the run never wrote a checkpoint"
    if sig == signal.SIGTERM:
        assert rc == 143, (tmp_path / "stderr.txt").read_text()[-2000:]
        assert "interrupted by SIGTERM" in (tmp_path / "stderr.txt").read_text()
    killed_at = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    final = killed_at + 3
    assert main([*fit_args(phantom_root, tmp_path, "run", "--trainer.max_steps", str(final),
                           "--checkpoint_every_n_steps", "3", "--trainer.check_val_every_n_epoch", "1000"),
                 "--ckpt_path", "last"]) == 0
    assert torch.load(last, map_location="cpu", weights_only=False)["global_step"] == final
    metrics = pd.read_csv(tmp_path / "run" / "metrics.csv")
    rows = metrics.dropna(subset=["weight/delay"])
    assert rows["step"].min() >= killed_at  # the resumed run did not start again from step 0
    # the schedule continues from the restored step: lambda_delay(t) = 0.5 + arctan(t - 1) / pi
    for _, row in rows.iterrows():
        assert math.isclose(row["weight/delay"], 0.5 + math.atan(row["step"] - 1) / math.pi, rel_tol=1e-5)


def test_seeded_runs_are_reproducible(phantom_root, tmp_path):
    states = []
    for run in ("a", "b"):
        assert main(fit_args(phantom_root, tmp_path, run, "--trainer.max_steps", "3")) == 0
        states.append(torch.load(tmp_path / run / "checkpoints" / "last.ckpt", map_location="cpu",
                                 weights_only=False)["state_dict"])
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    assert any(not torch.equal(states[0][k], torch.zeros_like(states[0][k])) for k in states[0] if "head" in k)


def test_ddp_two_cpu_processes(phantom_root, tmp_path):
    assert main(["prepare", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir",
                 str(tmp_path / "cache")]) == 0
    args = fit_args(phantom_root, tmp_path, "ddp", "--trainer.max_steps", "3", "--trainer.accelerator", "cpu",
                    "--trainer.devices", "2", "--trainer.strategy", "ddp", "--trainer.deterministic", "false")
    res = subprocess.run(gnnreg_cmd(*args), capture_output=True, text=True, timeout=600,
                         env=os.environ | {"WANDB_MODE": "offline"})
    assert res.returncode == 0, res.stderr[-3000:]
    ckpt = torch.load(tmp_path / "ddp" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 3
    assert "distributed_backend=gloo" in res.stderr or "gloo" in res.stdout + res.stderr


# ------------------------------------------------------------------------------------ bad input
def test_unknown_config_key_is_rejected(phantom_root, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  init_args:\n    no_such_key: 1\n")
    res = subprocess.run(gnnreg_cmd(*fit_args(phantom_root, tmp_path, "x", "--config", str(bad))),
                         capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "no_such_key" in res.stderr


def test_missing_and_incompatible_checkpoints(phantom_root, trained, tmp_path, capsys):
    tmp, run = trained
    common = ["--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir", str(tmp / "cache"),
              "--out", str(tmp_path / "e")]
    assert main(["evaluate", "--checkpoint", str(tmp_path / "nope.ckpt"), *common]) == 2
    assert "nope.ckpt: checkpoint not found" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.ckpt"), *common,
                 "--data.spacing", "4.0", "--data.cache_dir", str(tmp_path / "c3")]) == 2
    assert "incompatible config" in capsys.readouterr().err
    # another reference mesh than the checkpoint's: TRE-reference would compare two references
    assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.ckpt"), *common,
                 "--data.reference_smoothing", "3"]) == 2
    assert "is not this data's reference" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_nan_loss_names_term_and_step(phantom_root, trained):
    from gnnreg.losses import LossNaNError
    from gnnreg.registration.checkpoint import load_module
    from gnnreg.registration.ours import GNNRegMethod  # noqa: F401 -- the module imports cleanly

    _, run = trained
    module = load_module(run / "checkpoints" / "last.ckpt")
    from data_modules import VertebraDataModule

    dm = VertebraDataModule(root=str(phantom_root), cache_dir=str(run.parent / "cache"), spacing=3.0,
                            crop_size=[32, 32, 22], margin=1, reference_vertices=0)
    dm.setup()
    from data_modules.dataset import collate

    batch = collate([dm.dataset_for("train")[0]])
    batch["image"][..., 3] = float("nan")
    with pytest.raises(LossNaNError, match=r"seg.*(step|t)") as err:
        module.compute_loss(batch, module.reference, module(batch["image"]))
    assert "seg" in str(err.value)


def test_lightning_console_script_is_the_same_cli_and_collides_with_nothing():
    from importlib.metadata import distributions

    owners = {(d.metadata["Name"], ep.value) for d in distributions() for ep in d.entry_points
              if ep.group == "console_scripts" and ep.name == "lightning"}
    assert owners == {("gnnreg", "gnnreg.cli:lightning_main")}
    script = Path(sys.executable).with_name("lightning")
    res = subprocess.run([str(script), "fit", "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--run_dir" in res.stdout and "--trainer.max_steps" in res.stdout


def test_evaluate_splits_data_overrides_by_position():
    from gnnreg.cli.evaluate import split_data_overrides

    data, rest = split_data_overrides(["--n-pairs", "2", "--data.spacing", "2", "--data.root=x", "--out", "o"])
    assert data == ["--data.spacing", "2", "--data.root=x"]
    assert rest == ["--n-pairs", "2", "--out", "o"]  # the "2" of --n-pairs survives


def test_part_chamfer_without_subregion_maps_is_refused_at_setup_naming_the_data(tmp_path):
    """The default profile's part-aware Chamfer needs sub-region labels: data without them is
    refused before training starts, naming the data folder and the way out (lambda_part 0)."""
    from types import SimpleNamespace

    import numpy as np
    import trimesh

    from gnnreg.lightning_module import GNNRegModule

    sphere = trimesh.creation.icosphere(subdivisions=2)
    reference = SimpleNamespace(verts=sphere.vertices * 10, faces=sphere.faces, subregion=None, targets={},
                                model_verts=lambda crop, spacing: (sphere.vertices * 0.5).astype(np.float32))
    dm = SimpleNamespace(preprocess=SimpleNamespace(spacing=2.0, crop_size=(16, 16, 16)),
                         reference_mesh=reference, reference_pool=[], root=tmp_path / "no_maps")
    with pytest.raises(ValueError, match=r"no_maps.*sub-region map.*lambda_part 0"):
        GNNRegModule(spacing_mm=2.0, lambda_part=1.0).set_data(dm)
    GNNRegModule(spacing_mm=2.0, lambda_part=0.0).set_data(dm)  # the paper's loss needs no labels


def test_target_term_is_zero_for_an_affine_match_and_the_squared_shift_for_a_translation():
    """The landmark term carries the reference's targets by Phi (exact for affine maps inside the
    hull), so a prediction that is an affine image of the reference scores 0 against the targets'
    affine images, and a further shift s of every vertex scores |s|^2 (sum of lam = 1)."""
    import numpy as np
    import trimesh

    from gnnreg.losses.target import TargetTerm
    from gnnreg.model.reference_state import ReferenceState
    from gnnreg.registration.phi import Phi

    sphere = trimesh.creation.icosphere(subdivisions=2)
    verts = sphere.vertices * np.array([0.5, 0.4, 0.3])
    ref_m2w = np.diag([30.0, 30.0, 30.0, 1.0])
    targets_model = np.array([[0.1, 0.0, 0.05], [-0.2, 0.1, 0.0], [0.0, -0.15, 0.1]])
    apply = lambda m, p: p @ m[:3, :3].T + m[:3, 3]  # noqa: E731
    ref = ReferenceState(verts, sphere.faces, apply(ref_m2w, verts), None, ["SP", "VB", "RL"],
                         apply(ref_m2w, targets_model))
    a = np.array([[1.1, 0.1, 0.0, 0.02], [0.0, 0.9, 0.05, -0.01], [0.02, 0.0, 1.05, 0.03], [0, 0, 0, 1.0]])
    item_m2w = np.array([[28.0, 0, 0, 5.0], [0, 28.0, 0, -3.0], [0, 0, 28.0, 2.0], [0, 0, 0, 1.0]])
    # the item's own targets, world mm, in another order and with one the reference lacks
    order = ["VB", "LP", "SP", "RL"]
    own = {"SP": targets_model[0], "VB": targets_model[1], "RL": targets_model[2], "LP": np.zeros(3)}
    truth = apply(item_m2w, np.stack([apply(a, own[n]) for n in order]))
    batch = {"target_names": [order], "targets": [torch.as_tensor(truth)],
             "model_to_world": torch.as_tensor(item_m2w)[None]}
    term = TargetTerm()
    triangulation = Phi().basis(ref.verts_world)
    pred = torch.as_tensor(apply(a, verts), dtype=torch.float32)[None]
    assert float(term(batch, ref, pred, triangulation)) == pytest.approx(0.0, abs=1e-10)
    shift = torch.tensor([0.03, -0.04, 0.0])
    assert float(term(batch, ref, pred + shift, triangulation)) == pytest.approx(0.0025, rel=1e-4)
