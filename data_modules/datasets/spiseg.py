"""SpiSeg: "Spine and Vertebrae Segmentation Datasets" (SpineWeb dataset 2, the CSI 2014 spine
segmentation challenge: 10 training + 5 test CTs of healthy spines).

Each case is an image ``caseN`` with its label map ``caseN_label`` beside it (MetaImage
``.mhd``/``.raw`` or ``.mha``; NIfTI also accepted), possibly in sub-folders such as ``train/``
and ``test/``; one integer label per vertebra. Case names (``case1`` ...) must be unique over
the sub-folders.

Which label values are L1..L5 is not documented with the data we could check, so it is
configurable: ``label_names`` for the whole set, ``case_label_names={"case3": {...}}`` per case.
The default, :data:`SPISEG_LABELS`, is a GUESS: the thoraco-lumbar spine numbered from the top,
1..12 = T1..T12 and 13..17 = L1..L5. Run with ``verify=True`` (or call
:func:`~data_modules.datasets.lumseg.verify_lumbar_labels`) to check it against the label maps:
it fails when no lumbar label is present or when the named vertebrae are not ordered top to
bottom. Intensities: ``hu_offset=None`` (detect per image) by default.
"""

from __future__ import annotations

from pathlib import Path

from data_modules.datasets.lumseg import find_pairs, label_names_arg, records_from_pairs
from data_modules.records import CaseRecord

#: Guessed SpiSeg label convention (see module docstring).
SPISEG_LABELS: dict[int, str] = {**{i: f"T{i}" for i in range(1, 13)},
                                 **{12 + i: f"L{i}" for i in range(1, 6)}}


def read_spiseg(root: str | Path, *, label_names: dict | None = None,
                case_label_names: dict | None = None, hu_offset: float | None = None,
                verify: bool = False) -> list[CaseRecord]:
    """List the SpiSeg cases under ``root`` (any depth)."""
    names = label_names_arg(label_names) if label_names is not None else dict(SPISEG_LABELS)
    pairs = find_pairs(root, "**/*", "{case}_label")
    return records_from_pairs(pairs, dataset="spiseg", label_names=names, hu_offset=hu_offset,
                              verify=verify, case_label_names=case_label_names)
