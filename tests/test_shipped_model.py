"""The shipped models: each loads, is small, holds no optimizer state, matches its card and
reproduces the card's reference case; segment/transfer use them without --checkpoint (the
mask-conditioned one when a label map gives the mask)."""

from __future__ import annotations

import pytest
import torch

from gnnreg.models import (
    DEFAULT_CHECKPOINT,
    MASKS_CHECKPOINT,
    MODEL_CARD,
    card_data,
    default_checkpoint,
    file_digest,
    reference_tre,
)
from gnnreg.registration.inference import load_model

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(),
                                reason=f"no shipped model in this checkout ({DEFAULT_CHECKPOINT}; `make model`)")
SHIPPED = [pytest.param(DEFAULT_CHECKPOINT, id="default"),
           pytest.param(MASKS_CHECKPOINT, id="with_masks",
                        marks=pytest.mark.skipif(not MASKS_CHECKPOINT.is_file(), reason="no mask-conditioned model"))]


@pytest.mark.parametrize("ckpt", SHIPPED)
def test_the_shipped_model_loads_and_reproduces_its_card(ckpt, tmp_path):
    card = card_data(ckpt.parent / "card.json")
    assert ckpt.stat().st_size == card["size_bytes"] < 5_000_000
    assert file_digest(ckpt) == card["sha256"]
    raw = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert not {"optimizer_states", "lr_schedulers", "loops", "callbacks"} & set(raw)
    model = load_model(ckpt)
    assert model.config.source.startswith("run config")  # its data settings travel beside it
    assert model.uses_mask == bool(card.get("given_masks")) == (ckpt == MASKS_CHECKPOINT)
    calls = []
    forward = model.module.forward
    model.module.forward = lambda *a, **k: calls.append(1) or forward(*a, **k)
    frame = model.landmark_frame()
    assert model.landmark_frame() is frame and len(calls) <= 1  # one forward pass per loaded model, not per pair
    ref = card["reference_case"]
    assert f"{ref['tre_mm']:.2f} mm" in (ckpt.parent / MODEL_CARD.name).read_text()
    tre = reference_tre(ckpt, tuple(ref["seeds"]), ref["spacing_mm"], tmp_path, masks=bool(ref.get("given_masks")))
    assert abs(tre - ref["tre_mm"]) <= ref["tolerance_mm"], (tre, ref)


@pytest.mark.parametrize("how", ["labels", "center"])
def test_segment_without_a_checkpoint_says_which_shipped_model_it_uses(how, tmp_path, capsys):
    from data_modules.io import load_volume, save_nifti
    from data_modules.phantoms import make_phantom
    from gnnreg.cli.transfer import cmd_segment
    from gnnreg.registration.inference import vertebra_centre

    case = make_phantom(5, 2.0)
    save_nifti(case.image, case.affine, tmp_path / "ct.nii.gz")
    save_nifti(case.labels, case.affine, tmp_path / "lab.nii.gz")
    if how == "labels":
        where = ["--labels", str(tmp_path / "lab.nii.gz"), "--vertebra", "L3"]
    else:
        centre = vertebra_centre(load_volume(tmp_path / "lab.nii.gz", labels=True), "L3")
        where = ["--center", ",".join(f"{c:.2f}" for c in centre)]
    assert cmd_segment(["--image", str(tmp_path / "ct.nii.gz"), *where, "--out", str(tmp_path / "seg")]) == 0
    out = capsys.readouterr()
    masks = how == "labels" and MASKS_CHECKPOINT.is_file()
    assert out.err.count("using the shipped") == 1
    assert str(MASKS_CHECKPOINT if masks else default_checkpoint()) in out.err
    assert ("image+mask" in out.out) == masks
    assert (tmp_path / "seg" / "ct_mask.nii.gz").is_file()


def test_a_ct_without_a_plausible_vertebra_is_warned_about(tmp_path, capsys):
    """No vertebra where the centre says (here: air): the pose stage has nothing to fit, and
    segment says in one line that the result is unreliable and what would help."""
    import numpy as np

    from data_modules.io import save_nifti
    from gnnreg.cli.transfer import cmd_segment

    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    save_nifti(np.full((60, 60, 40), -1000.0, np.float32), affine, tmp_path / "air.nii.gz")
    assert cmd_segment(["--image", str(tmp_path / "air.nii.gz"), "--center", "60,60,40",
                        "--out", str(tmp_path / "seg")]) == 0
    err = capsys.readouterr().err
    assert err.count("so the correspondence is unreliable") == 1
    assert "air.nii.gz" in err and "give the vertebra's label map" in err


def _meshes_with_and_without_fit(tmp_path, extra: list[str]):
    """``segment`` on a phantom's L3 with its label map, with and without ``--no-fit``: how far
    each vertex of the fitted mesh lies from the network's own (mm)."""
    import numpy as np
    import trimesh

    from data_modules.io import save_nifti
    from data_modules.phantoms import make_phantom
    from gnnreg.cli.transfer import cmd_segment

    case = make_phantom(5, 2.0)
    save_nifti(case.image, case.affine, tmp_path / "ct.nii.gz")
    save_nifti(case.labels, case.affine, tmp_path / "lab.nii.gz")
    where = ["--image", str(tmp_path / "ct.nii.gz"), "--labels", str(tmp_path / "lab.nii.gz"), "--vertebra", "L3",
             *extra]
    meshes = {}
    for no_fit in ([], ["--no-fit"]):
        out = tmp_path / ("plain" if no_fit else "fit")
        assert cmd_segment([*where, "--out", str(out), *no_fit]) == 0
        meshes[bool(no_fit)] = np.asarray(trimesh.load(out / "ct_mesh.ply", process=False).vertices)
    return np.linalg.norm(meshes[True] - meshes[False], axis=1)


@pytest.mark.skipif(not MASKS_CHECKPOINT.is_file(), reason="no mask-conditioned model")
def test_no_fit_keeps_the_networks_mesh_with_a_given_mask(tmp_path):
    """--no-fit: the mask-conditioned model still reads the mask, but its mesh is not fitted onto
    the mask's surface (the fit moves it by millimetres on this phantom)."""
    moved = _meshes_with_and_without_fit(tmp_path, [])
    assert moved.mean() > 0.2 and moved.max() < 15.0 + 1.0, (moved.mean(), moved.max())


def test_the_default_fits_its_mesh_onto_its_unets_mask_unless_no_fit(tmp_path):
    """Image only, the shipped default fits its mesh onto its U-Net's grown mask (predicted_fit);
    --no-fit keeps the network's mesh, so the two differ by at most the fit's trim."""
    assert load_model(DEFAULT_CHECKPOINT).module.predicted_fit.enabled
    moved = _meshes_with_and_without_fit(tmp_path, ["--checkpoint", str(DEFAULT_CHECKPOINT)])
    assert moved.mean() > 0.05 and moved.max() < 10.0 + 1.0, (moved.mean(), moved.max())
