"""Random bone contrast for training crops: the phantoms' intensities as real CTs vary them.

A phantom's bone has one appearance: bright cancellous bone inside a brighter cortex. Real lumbar
vertebrae differ from patient to patient and from the phantoms: cancellous bone of an older
patient is close to soft tissue, the cortex is thin and blurred by the scanner. A U-Net trained
on one appearance misses the others. :class:`BoneContrast` draws, per training crop, a monotone
piecewise-linear map of the HU values that leaves air, fat and soft tissue (below
``soft_tissue_hu``) as they are and moves the bone's knots to random values within the given
ranges, then adds scanner blur and noise. It works on the normalised crop (``hu_window``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from data_modules.preprocess import hu_of, normalise_hu

__all__ = ["BoneContrast"]


@dataclass
class BoneContrast:
    """How training crops' bone contrast is varied (the data module's ``bone_contrast``).

    Args:
        probability: the share of training crops that are varied.
        soft_tissue_hu: the HU below which nothing is moved.
        cancellous_hu: the phantom's cancellous level (the first knot) and the range it is moved into.
        cortical_hu: the phantom's cortical level (the second knot) and its range.
        dense_hu: the phantom's densest bone (the third knot) and its range.
        noise_hu: the largest standard deviation of the added Gaussian noise (HU).
        blur_voxels: the largest Gaussian blur (standard deviation, voxels).
    """

    probability: float = 0.8
    soft_tissue_hu: float = 100.0
    cancellous_hu: tuple[float, float, float] = (250.0, 40.0, 320.0)
    cortical_hu: tuple[float, float, float] = (600.0, 200.0, 900.0)
    dense_hu: tuple[float, float, float] = (1000.0, 500.0, 1400.0)
    noise_hu: float = 40.0
    blur_voxels: float = 0.8

    def __post_init__(self):
        for name in ("cancellous_hu", "cortical_hu", "dense_hu"):
            knot, lo, hi = (float(v) for v in getattr(self, name))
            if not (lo <= hi and self.soft_tissue_hu < knot):
                raise ValueError(f"bone_contrast.{name}: (knot, low, high) with low <= high and knot > "
                                 f"soft_tissue_hu={self.soft_tissue_hu}, got {getattr(self, name)}")
            setattr(self, name, (knot, lo, hi))
        if not 0.0 <= self.probability <= 1.0 or self.noise_hu < 0 or self.blur_voxels < 0:
            raise ValueError(f"bone_contrast: probability in [0, 1], noise_hu and blur_voxels >= 0, got {asdict(self)}")

    def transfer(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One draw of the HU map's knots (x, y): fixed up to ``soft_tissue_hu``, then each bone
        knot moved into its range, kept increasing."""
        x, y = [self.soft_tissue_hu], [self.soft_tissue_hu]
        for knot, lo, hi in (self.cancellous_hu, self.cortical_hu, self.dense_hu):
            x.append(knot)
            y.append(max(rng.uniform(lo, hi), y[-1] + 1.0))
        return np.asarray(x), np.asarray(y)

    def __call__(self, image: np.ndarray, hu_window: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
        """The crop ``image`` (normalised to [0, 1] over ``hu_window``) with one random bone contrast."""
        if rng.random() >= self.probability:
            return image
        hu = hu_of(image, hu_window)
        x, y = self.transfer(rng)
        slope = (y[-1] - y[-2]) / (x[-1] - x[-2])
        bone = hu > x[0]
        hu[bone] = np.where(hu[bone] <= x[-1], np.interp(hu[bone], x, y), y[-1] + (hu[bone] - x[-1]) * slope)
        sigma = rng.uniform(0.0, self.blur_voxels)
        if sigma > 0.05:
            hu = ndimage.gaussian_filter(hu, sigma)
        if self.noise_hu > 0:
            hu = hu + rng.normal(0.0, rng.uniform(0.0, self.noise_hu), hu.shape)
        return normalise_hu(hu, hu_window)
