"""The shipped model: it loads, is small, holds no optimizer state, matches its card, reproduces
the card's reference case, and is what segment/transfer use without --checkpoint."""

from __future__ import annotations

import pytest
import torch

from gnnreg.models import DEFAULT_CHECKPOINT, MODEL_CARD, card_data, default_checkpoint, file_digest, reference_tre
from gnnreg.registration.inference import load_model

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(),
                                reason=f"no shipped model in this checkout ({DEFAULT_CHECKPOINT}; `make model`)")


def test_the_shipped_model_loads_and_reproduces_its_card(tmp_path):
    ckpt = default_checkpoint()
    card = card_data()
    assert ckpt.stat().st_size == card["size_bytes"] < 5_000_000
    assert file_digest(ckpt) == card["sha256"]
    raw = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert not {"optimizer_states", "lr_schedulers", "loops", "callbacks"} & set(raw)
    model = load_model(ckpt)
    assert model.config.source.startswith("run config")  # its data settings travel beside it
    calls = []
    forward = model.module.forward
    model.module.forward = lambda *a, **k: calls.append(1) or forward(*a, **k)
    frame = model.landmark_frame()
    assert model.landmark_frame() is frame and len(calls) <= 1  # one forward pass per loaded model, not per pair
    ref = card["reference_case"]
    assert f"{ref['tre_mm']:.2f} mm" in MODEL_CARD.read_text()
    tre = reference_tre(ckpt, tuple(ref["seeds"]), ref["spacing_mm"], tmp_path)
    assert abs(tre - ref["tre_mm"]) <= ref["tolerance_mm"], (tre, ref)


def test_segment_without_a_checkpoint_says_it_uses_the_shipped_model(tmp_path, capsys):
    from data_modules.io import save_nifti
    from data_modules.phantoms import make_phantom
    from gnnreg.cli.transfer import cmd_segment

    case = make_phantom(5, 2.0)
    save_nifti(case.image, case.affine, tmp_path / "ct.nii.gz")
    save_nifti(case.labels, case.affine, tmp_path / "lab.nii.gz")
    assert cmd_segment(["--image", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "lab.nii.gz"),
                        "--vertebra", "L3", "--out", str(tmp_path / "seg")]) == 0
    err = capsys.readouterr().err
    assert err.count("using the shipped model") == 1 and str(default_checkpoint()) in err
    assert (tmp_path / "seg" / "ct_mask.nii.gz").is_file()
