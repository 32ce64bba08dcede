"""The model as composed parts: each part's spec rebuilds it, the module's hyperparameters rebuild
the module, the flat keys of earlier versions map onto the parts, and configs extend a base."""

from __future__ import annotations

import pytest
import torch
import yaml

from gnnreg.config_files import config_chain, expand_config_args, merged_config
from gnnreg.lightning_module import GNNRegModule
from gnnreg.losses import CompositeLoss
from gnnreg.model import CNNGNN
from gnnreg.model.pose_stage import PoseStage
from gnnreg.model.surface_fit import SurfaceFit
from gnnreg.optimisation import Optimisation
from gnnreg.parts import build, spec
from gnnreg.registration.phi import Phi

SMALL = {"encoder_channels": [4, 8], "gnn_hidden": 8, "gnn_layers_per_step": 1, "steps": 1, "alphas": [0.0]}


def test_a_parts_spec_rebuilds_it():
    loss = CompositeLoss(lambda_edge=2.0, seg_schedule=1.0, lambda_part=3.0)
    assert spec(loss)["class_path"] == "gnnreg.losses.composite.CompositeLoss"
    again = build(spec(loss), CompositeLoss, "loss")
    assert again.weights(50) == loss.weights(50) and spec(again) == spec(loss)
    phi = Phi("thin_plate", 3.0, centres=20)
    assert build(spec(phi), Phi, "phi") == phi
    assert spec(PoseStage("rigid", trim=0.2))["init_args"]["trim"] == 0.2
    assert build(None, Optimisation, "optimisation") == Optimisation()
    with pytest.raises(TypeError, match="phi: gnnreg.optimisation.Optimisation is not a Phi"):
        build({"class_path": "gnnreg.optimisation.Optimisation"}, Phi, "phi")


def test_the_module_rebuilds_from_its_hyperparameters_alone():
    torch.manual_seed(0)
    module = GNNRegModule(network=CNNGNN(**SMALL), loss=CompositeLoss(lambda_target=0.5),
                          pose_stage=PoseStage("affine", "predicted"), phi=Phi("thin_plate", 2.0),
                          optimisation=Optimisation(lr_cnn=1e-3), spacing_mm=2.0, reference_landmarks="image",
                          surface_fit=SurfaceFit(iterations=3, stiffness=(5.0, 1.0)),
                          predicted_fit=SurfaceFit(iterations=2, trim_mm=10.0, grow_to=0.3))
    hp = dict(module.hparams)
    assert set(hp) == {"network", "loss", "pose_stage", "phi", "optimisation", "spacing_mm", "reference_landmarks",
                       "variable_reference", "surface_fit", "predicted_fit"}
    again = GNNRegModule(**yaml.safe_load(yaml.safe_dump(hp)))  # as a checkpoint or a YAML file holds them
    assert dict(again.hparams) == hp and again.network.spacing_mm == 2.0
    assert again.phi == Phi("thin_plate", 2.0) and again.pose_stage.target == "predicted"
    assert again.loss.lambda_target == 0.5 and again.optimisation.lr_cnn == 1e-3
    assert again.surface_fit == SurfaceFit(iterations=3, stiffness=(5.0, 1.0))
    assert again.predicted_fit == SurfaceFit(iterations=2, trim_mm=10.0, grow_to=0.3)
    assert again.state_dict().keys() == module.state_dict().keys()


def test_flat_hyperparameters_of_earlier_versions_map_onto_the_parts():
    flat = GNNRegModule(**SMALL, spacing_mm=3.0, lambda_part=2.0, pose_init="similarity", pose_target="predicted",
                        interpolator="thin_plate", interpolator_smoothing=4.0, lr_gnn=1e-3, reference_landmarks="image")
    assert flat.network.alphas == [0.0] and flat.network.spacing_mm == 3.0
    assert flat.loss.lambdas["part"] == 2.0 and flat.pose_stage.mode == "similarity"
    assert flat.pose_stage.target == "predicted" and flat.phi == Phi("thin_plate", 4.0)
    assert flat.optimisation.lr_gnn == 1e-3 and flat.hparams.reference_landmarks == "image"
    assert flat.hparams.loss["init_args"]["lambda_part"] == 2.0  # stored as parts from then on
    with pytest.raises(ValueError, match=r"unknown hyperparameters \['no_such_key'\]"):
        GNNRegModule(no_such_key=1)
    with pytest.raises(ValueError, match="give each setting inside its part"):
        GNNRegModule(phi=Phi(), lambda_part=1.0)


def test_an_old_flat_checkpoint_loads(tmp_path):
    from gnnreg.registration.checkpoint import load_module

    torch.manual_seed(0)
    module = GNNRegModule(**SMALL, spacing_mm=2.0, pose_init="affine")
    flat = {**SMALL, "spacing_mm": 2.0, "pose_init": "affine", "lambda_edge": 5.0, "interpolator": "piecewise_linear"}
    path = tmp_path / "old.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": flat, "pytorch-lightning_version": "2.6.6",
                "module_class": "gnnreg.lightning_module.GNNRegModule", "crop_size": [24, 24, 16]}, path)
    loaded = load_module(path)
    assert loaded.pose_stage.mode == "affine" and loaded.crop_size == (24, 24, 16)
    for key, value in module.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)


def test_a_config_reads_its_bases_first(tmp_path):
    (tmp_path / "a.yaml").write_text("model:\n  init_args:\n    x: 1\n    y: {p: 1, q: 2}\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text("base: ../a.yaml\nmodel:\n  init_args:\n    y: {q: 3}\n")
    (tmp_path / "c.yaml").write_text("base: [sub/b.yaml]\nrun_dir: r\n")
    chain = config_chain(tmp_path / "c.yaml")
    assert [p.resolve() for p in chain] == [(tmp_path / n).resolve() for n in ("a.yaml", "sub/b.yaml", "c.yaml")]
    assert merged_config(tmp_path / "c.yaml") == {"model": {"init_args": {"x": 1, "y": {"p": 1, "q": 3}}},
                                                  "run_dir": "r"}
    args = expand_config_args(["fit", f"--config={tmp_path / 'c.yaml'}", "--trainer.max_steps", "3"])
    assert args[0] == "fit" and args[-2:] == ["--trainer.max_steps", "3"]
    assert [a for a in args if a.endswith(".yaml")] == [str(p) for p in chain]
    (tmp_path / "a.yaml").write_text("base: c.yaml\n")
    with pytest.raises(ValueError, match="comes back to it"):
        config_chain(tmp_path / "c.yaml")


def test_fields_on_the_command_line_override_a_base_part():
    from gnnreg.parts import from_fields

    base = Phi("thin_plate", 3.0, tangential_weight=0.03, centres=200, inverse_consistent=True)
    assert from_fields(Phi, ["smoothing=1"], base=base) == Phi("thin_plate", 1.0, 0.03, 200, True)
    assert from_fields(Phi, ["smoothing=1", "kind=thin_plate"]) == Phi("thin_plate", 1.0)  # defaults otherwise
    assert from_fields(SurfaceFit, ["stiffness=[3, 1]"]).stiffness == (3.0, 1.0)
    with pytest.raises(ValueError, match="FIELD one of"):
        from_fields(Phi, ["smooth=1"], base=base)
    with pytest.raises(ValueError, match="piecewise linear"):
        from_fields(Phi, ["kind=piecewise_linear"], base=base)  # the base's smoothing 3 does not fit it
