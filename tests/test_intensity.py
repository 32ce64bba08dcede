"""Random bone contrast of training crops (data_modules.intensity.BoneContrast)."""

import numpy as np
import pytest

from data_modules.intensity import BoneContrast

WINDOW = (-1000.0, 2000.0)


def _norm(hu):
    return ((np.asarray(hu, np.float64) - WINDOW[0]) / (WINDOW[1] - WINDOW[0])).astype(np.float32)


def _hu(x):
    return np.asarray(x, np.float64) * (WINDOW[1] - WINDOW[0]) + WINDOW[0]


def test_soft_tissue_stays_and_bone_knots_land_in_their_ranges():
    contrast = BoneContrast(probability=1.0, noise_hu=0.0, blur_voxels=0.0)
    hu = np.array([-1000.0, -100.0, 40.0, 100.0, 250.0, 600.0, 1000.0, 1500.0])[:, None, None]
    for seed in range(20):
        out = _hu(contrast(_norm(hu), WINDOW, np.random.default_rng(seed)))[:, 0, 0]
        assert np.allclose(out[:4], hu[:4, 0, 0], atol=0.05)
        assert 40.0 - 0.05 <= out[4] <= 320.0 + 0.05
        assert 200.0 - 0.05 <= out[5] <= 900.0 + 0.05 or out[5] == pytest.approx(out[4] + 1.0, abs=0.05)
        assert np.all(np.diff(out) > 0)  # monotone: the bone stays brighter than what is around it


def test_the_map_between_knots_is_linear():
    contrast = BoneContrast(probability=1.0, noise_hu=0.0, blur_voxels=0.0)
    rng = np.random.default_rng(3)
    rng.random()  # the draw of whether this crop is varied
    x, y = contrast.transfer(rng)
    mid = (x[1] + x[2]) / 2
    out = _hu(contrast(_norm([[[mid]]]), WINDOW, np.random.default_rng(3)))
    assert out[0, 0, 0] == pytest.approx((y[1] + y[2]) / 2, abs=0.1)


def test_seeded_and_probability_zero_is_the_identity():
    rng = np.random.default_rng(0)
    image = rng.uniform(0.2, 0.6, (8, 8, 8)).astype(np.float32)
    contrast = BoneContrast(probability=1.0)
    a = contrast(image, WINDOW, np.random.default_rng(5))
    b = contrast(image, WINDOW, np.random.default_rng(5))
    assert np.array_equal(a, b) and not np.array_equal(a, image)
    assert BoneContrast(probability=0.0)(image, WINDOW, np.random.default_rng(5)) is image


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="cancellous_hu"):
        BoneContrast(cancellous_hu=(50.0, 40.0, 300.0))
    with pytest.raises(ValueError, match="cortical_hu"):
        BoneContrast(cortical_hu=(600.0, 900.0, 200.0))
