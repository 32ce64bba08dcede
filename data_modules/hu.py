"""Hounsfield units: detect whether a CT is stored in HU or as HU + 1000.

Some public spine CT sets (xVertSeg in the versions seen in public loaders) store intensities
shifted by +1000 so that they fit an unsigned type. :func:`detect_hu_offset` returns the offset
to ADD to the stored values to obtain HU: ``0.0`` (already HU) or ``-1000.0``.

The rule (robust statistics, no fitting):

1. Voxels at or below :data:`PADDING_BELOW` (-1500) are outside-the-field-of-view padding
   (-2048, -3024 in HU; -2024 if shifted) and are left out of the statistics.
2. ``low`` = the 0.5th percentile of the rest. Shifted data never goes below about -24
   (air, -1024 HU, plus 1000) except by noise, so ``low < -200`` means **HU** (air, lung or fat
   present at HU values): offset 0, no warning.
3. Otherwise the image holds no HU air. ``high`` = the fraction of voxels in [800, 1150]:
   HU + 1000 fat and soft tissue (-200..150 HU) land there, whereas in HU that window is
   dense bone only, a few percent of any spine CT. So
   ``high >= 0.15`` means **HU + 1000** (offset -1000) and ``high <= 0.05`` means **HU**.
   In between the image is ambiguous: the nearer threshold decides (``high >= 0.10`` means
   shifted) and a :class:`HUOffsetWarning` is emitted.

On the real data (``shared/data/real``): TotalSegmentator CT low = -1023 (HU); the same CT + 1000
gives low = -23, high = 0.595 (shifted); TPTBox L3 crop low = -227 (HU); + 1000: high = 0.861.
"""

from __future__ import annotations

import warnings

import numpy as np

PADDING_BELOW = -1500.0
AIR_LOW_PERCENTILE = 0.5
HU_IF_LOW_BELOW = -200.0
SHIFTED_WINDOW = (800.0, 1150.0)
SHIFTED_IF_FRACTION_AT_LEAST = 0.15
HU_IF_FRACTION_AT_MOST = 0.05


class HUOffsetWarning(UserWarning):
    """The HU offset of an image could not be decided with confidence."""


def hu_statistics(array: np.ndarray) -> tuple[float, float]:
    """``(low, high)`` of the rule above: the 0.5th percentile and the [800, 1150] fraction."""
    values = np.asarray(array, dtype=np.float64).ravel()
    values = values[np.isfinite(values) & (values > PADDING_BELOW)]
    if values.size == 0:
        raise ValueError("image has no voxels above the padding value; cannot detect HU offset")
    low = float(np.percentile(values, AIR_LOW_PERCENTILE))
    lo, hi = SHIFTED_WINDOW
    high = float(np.count_nonzero((values >= lo) & (values <= hi)) / values.size)
    return low, high


def detect_hu_offset(array: np.ndarray, *, name: str = "image") -> float:
    """Return the offset (0.0 or -1000.0) to add to ``array`` to obtain HU (rule in the module
    docstring). Warns with :class:`HUOffsetWarning` when the image is ambiguous."""
    low, high = hu_statistics(array)
    if low < HU_IF_LOW_BELOW:
        return 0.0
    if high >= SHIFTED_IF_FRACTION_AT_LEAST:
        return -1000.0
    if high <= HU_IF_FRACTION_AT_MOST:
        return 0.0
    middle = (SHIFTED_IF_FRACTION_AT_LEAST + HU_IF_FRACTION_AT_MOST) / 2
    offset = -1000.0 if high >= middle else 0.0
    warnings.warn(
        f"{name}: HU offset is ambiguous (0.5th percentile {low:.0f}, fraction in "
        f"[{SHIFTED_WINDOW[0]:.0f}, {SHIFTED_WINDOW[1]:.0f}] = {high:.3f}); assuming offset "
        f"{offset:.0f}. Set hu_offset explicitly for this dataset.",
        HUOffsetWarning, stacklevel=2)
    return offset
