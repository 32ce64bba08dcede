"""Scans that stop short of the vertebra: the training-time field-of-view cut of any model.

Real spine CTs cut vertebrae in two ways: the reconstructed field of view is narrow left-right
(VerSe-style scans that stop at the transverse processes), and the scan's range ends inside a
vertebra at its top or bottom (the TPTBox scan ends in L2 above and in L4 below). A network that
never saw such a crop in training reads the blank beyond the scan's edge as air next to bone and
misses the vertebra that the scan does hold. :class:`RandomFieldOfView` draws, per training crop, a
field of view (1 inside the scan) that cuts the crop left-right (axis 0, R) or cranio-caudally
(axis 2, S); :func:`with_field_of_view` blanks the CT outside it as inference sees it (the HU
window's minimum), marks it unknown (``fov``, ``mask_known``) and keeps the phantom's ground truth,
which is known everywhere, so the mesh terms teach the GNN to complete what the scan lost.

Axes are the crop's R, A, S voxel axes with isotropic ``spacing`` mm (:mod:`data_modules.dataset`);
every draw takes a ``numpy.random.Generator``: the same seed gives the same cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RandomFieldOfView", "cranio_caudal_field_of_view", "cut_field_of_view", "left_right_field_of_view",
           "scan_end_field_of_view", "with_field_of_view"]


def _mm_from_centre(size: int, spacing: float) -> np.ndarray:
    return (np.arange(int(size)) - (int(size) - 1) / 2.0) * spacing


def cut_field_of_view(shape, rng: np.random.Generator, spacing: float, keep_mm: tuple = (25.0, 50.0),
                      side_probability: float = 0.6) -> np.ndarray:
    """A field of view (uint8, 1 inside the scan) that stops short of the crop left and right
    (axis 0, the narrow left-right field of view of many spine scans), each side with
    ``side_probability``, at ``keep_mm`` from the crop centre; at least one side is cut."""
    shape = tuple(int(s) for s in shape)
    fov = np.ones(shape, dtype=np.uint8)
    x = _mm_from_centre(shape[0], spacing)
    sides = [s for s in (-1, 1) if rng.random() < side_probability] or [int(rng.choice([-1, 1]))]
    for side in sides:
        fov[(side * x) > rng.uniform(*keep_mm)] = 0
    return fov


def cranio_caudal_field_of_view(shape, rng: np.random.Generator, spacing: float,
                                keep_mm: tuple = (4.0, 18.0)) -> np.ndarray:
    """A field of view (uint8) whose scan range ends inside the crop, above or below (axis 2, one
    side drawn), at ``keep_mm`` from the crop centre: a scan that starts or stops in the vertebra."""
    side = int(rng.choice([-1, 1]))
    return scan_end_field_of_view(shape, spacing, rng.uniform(*keep_mm), side)


def scan_end_field_of_view(shape, spacing: float, end_mm: float, side: int = 1) -> np.ndarray:
    """A field of view (uint8) whose scan ends ``end_mm`` from the crop centre above it (``side``
    1, superior) or below it (-1), axis 2."""
    shape = tuple(int(s) for s in shape)
    fov = np.ones(shape, dtype=np.uint8)
    fov[:, :, (side * _mm_from_centre(shape[2], spacing)) > end_mm] = 0
    return fov


def left_right_field_of_view(shape, spacing: float, width_mm: float, centre_mm: float = 0.0) -> np.ndarray:
    """A field of view (uint8) ``width_mm`` wide left-right (axis 0) centred ``centre_mm`` from the
    crop centre: a scan that stops at the transverse processes."""
    x = _mm_from_centre(int(shape[0]), spacing) - centre_mm
    fov = np.zeros(tuple(int(s) for s in shape), dtype=np.uint8)
    fov[np.abs(x) <= width_mm / 2.0] = 1
    return fov


def with_field_of_view(item: dict, fov: np.ndarray) -> dict:
    """A crop (:func:`data_modules.dataset.crop_item`) as a scan limited to ``fov`` would give it:
    the CT blanked (0, the HU window's minimum, as inference pads) and the given mask unknown
    outside it; the ground truth is kept (a phantom's truth is known everywhere)."""
    import torch

    keep = torch.from_numpy(np.asarray(fov, np.float32))[None] * item["fov"]
    out = dict(item)
    out["image"] = item["image"] * keep
    out["fov"], out["mask_known"], out["given_mask"] = keep, item["mask_known"] * keep, item["given_mask"] * keep
    return out


@dataclass(frozen=True)
class RandomFieldOfView:
    """How training crops are cut by a field of view (the data module's ``fov_cut``).

    Args:
        probability: the share of training crops that are cut.
        cranio_caudal: of the cut crops, the share cut above or below
            (:func:`cranio_caudal_field_of_view`); the others are cut left-right
            (:func:`cut_field_of_view`).
        left_right_mm: the left-right cut's distance from the crop centre (mm, a range).
        side_probability: the probability that each left-right side is cut.
        cranio_caudal_mm: the cranio-caudal cut's distance from the crop centre (mm, a range).
    """

    probability: float = 0.2
    cranio_caudal: float = 0.0
    left_right_mm: tuple[float, float] = (25.0, 50.0)
    side_probability: float = 0.6
    cranio_caudal_mm: tuple[float, float] = (4.0, 18.0)

    def __post_init__(self):
        for name in ("probability", "cranio_caudal", "side_probability"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"fov_cut.{name}: a probability in [0, 1], got {getattr(self, name)}")
        for name in ("left_right_mm", "cranio_caudal_mm"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not 0.0 <= lo <= hi:
                raise ValueError(f"fov_cut.{name}: (low, high) mm with 0 <= low <= high, got {getattr(self, name)}")
            object.__setattr__(self, name, (lo, hi))

    def draw(self, shape, spacing: float, rng: np.random.Generator) -> np.ndarray | None:
        """One crop's field of view (uint8, the crop's ``shape``), or ``None`` when it is not cut."""
        if rng.random() >= self.probability:
            return None
        if rng.random() < self.cranio_caudal:
            return cranio_caudal_field_of_view(shape, rng, spacing, self.cranio_caudal_mm)
        return cut_field_of_view(shape, rng, spacing, self.left_right_mm, self.side_probability)
