"""Training crops cut by a field of view (data_modules.field_of_view): left-right and cranio-caudal
cuts, their rates, and a cut training crop as a model of any input mode gets it."""

from __future__ import annotations

import numpy as np
import pytest

from data_modules import field_of_view as fv


def rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_a_left_right_cut_blanks_one_side_or_both_beyond_the_kept_half_width():
    spacing = 2.0
    sides = set()
    for seed in range(12):
        fov = fv.cut_field_of_view((40, 20, 10), rng(seed), spacing, keep_mm=(20.0, 30.0))
        x = (np.arange(40) - 19.5) * spacing
        cut = x[fov[:, 0, 0] == 0]
        assert cut.size > 0 and (np.abs(cut) > 20.0).all()  # only beyond the kept half-width
        assert (fov.min(axis=(1, 2)) == fov.max(axis=(1, 2))).all()  # planes across left-right
        sides.add((bool((cut < 0).any()), bool((cut > 0).any())))
    assert sides == {(True, False), (False, True), (True, True)}


def test_a_cranio_caudal_cut_ends_the_scan_above_or_below_within_its_range():
    spacing = 2.0
    z = (np.arange(16) - 7.5) * spacing
    ends = set()
    for seed in range(12):
        fov = fv.cranio_caudal_field_of_view((10, 8, 16), rng(seed), spacing, keep_mm=(4.0, 10.0))
        assert (fov.min(axis=(0, 1)) == fov.max(axis=(0, 1))).all()  # planes across the axial slices
        cut = z[fov[0, 0] == 0]
        assert cut.size > 0 and (np.abs(cut) > 4.0).all() and (np.abs(cut) >= 10.0 - spacing).any()
        assert (cut > 0).all() or (cut < 0).all()  # one end only
        ends.add(bool((cut > 0).all()))
    assert ends == {True, False}


def test_the_cut_is_drawn_at_its_rates_and_seeded():
    spec = fv.RandomFieldOfView(probability=0.4, cranio_caudal=0.5)
    draws = [spec.draw((60, 28, 24), 2.0, rng(s)) for s in range(400)]
    cut = [d for d in draws if d is not None]
    cranio_caudal = np.mean([(d.min(axis=(0, 1)) == d.max(axis=(0, 1))).all() and d[:, :, 0].any() != d[:, :, -1].any()
                             for d in cut])
    assert 0.33 < len(cut) / len(draws) < 0.47 and 0.4 < cranio_caudal < 0.6
    np.testing.assert_array_equal(spec.draw((60, 28, 24), 2.0, rng(3)), spec.draw((60, 28, 24), 2.0, rng(3)))
    assert all(fv.RandomFieldOfView(probability=0.0).draw((8, 8, 8), 2.0, rng(s)) is None for s in range(20))
    with pytest.raises(ValueError, match="cranio_caudal"):
        fv.RandomFieldOfView(cranio_caudal=1.5)
    with pytest.raises(ValueError, match="left_right_mm"):
        fv.RandomFieldOfView(left_right_mm=(30.0, 20.0))


def test_a_cut_training_crop_is_blank_and_unknown_beyond_the_scan_and_keeps_its_truth(phantom_root, tmp_path):
    """An image-only model's training crop, cut cranio-caudally: the CT is the HU window's minimum
    (as inference pads) and ``fov`` 0 beyond the cut; the ground-truth mask and surface are whole,
    so the mesh terms teach completing what the scan lost."""
    from data_modules import VertebraDataModule

    kwargs = dict(root=str(phantom_root), cache_dir=str(tmp_path / "cache"), spacing=3.0, crop_size=[32, 32, 22],
                  margin=1, reference_vertices=0)
    plain = VertebraDataModule(**kwargs)
    cutting = VertebraDataModule(**kwargs, fov_cut={"probability": 1.0, "cranio_caudal": 1.0,
                                                    "cranio_caudal_mm": [6.0, 6.0]})
    for dm in (plain, cutting):
        dm.setup()
    whole, cut = plain.dataset_for("train", train=True)[0], cutting.dataset_for("train", train=True)[0]
    fov = cut["fov"][0].numpy()
    assert 0.45 < fov.mean() < 0.7 and (fov.min(axis=(0, 1)) == fov.max(axis=(0, 1))).all()
    assert not cut["image"][0].numpy()[fov == 0].any()  # blank: the window's minimum
    np.testing.assert_array_equal(cut["image"][0].numpy()[fov > 0], whole["image"][0].numpy()[fov > 0])
    np.testing.assert_array_equal(cut["mask"], whole["mask"])
    assert (cut["mask"][0].numpy()[fov == 0] > 0).any()  # the truth goes on beyond the scan
    np.testing.assert_array_equal(cut["verts"], whole["verts"])
    assert cut["scan"].all()  # a phantom's truth is known everywhere: the losses keep it
    # the held-out splits are never cut
    np.testing.assert_array_equal(cutting.dataset_for("val")[0]["fov"], plain.dataset_for("val")[0]["fov"])
