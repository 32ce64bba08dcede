"""xVertSeg (``xVertSeg.v1.zip``, released 2015-10-05, http://lit.fe.uni-lj.si/xVertSeg/)::

    xVertSeg.v1/Data1/images/imageNNN.mhd + .raw   CT lumbar spine images (15 labelled cases)
    xVertSeg.v1/Data1/masks/maskNNN.mhd + .raw     reference masks, 200/210/220/230/240 = L1..L5
    xVertSeg.v1/Data2/images/imageNNN.mhd + .raw   validation images, masks withheld

``root`` may be the ``xVertSeg.v1`` folder or the folder it was unzipped into. Only ``Data1`` is
listed: ``Data2`` has no masks, so its images are skipped with a logged note (a
:class:`CaseRecord` always has a label map).

Intensities are stored as HU + 1000 in the versions seen in public loaders, so the records carry
``hu_offset=None`` (detect per image with :func:`data_modules.hu.detect_hu_offset`); pass
``hu_offset=-1000.0`` (or ``0.0``) to fix it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from data_modules.datasets.lumseg import find_pairs, records_from_pairs, volume_stem
from data_modules.errors import DataError
from data_modules.records import CaseRecord

log = logging.getLogger(__name__)

#: xVertSeg mask values.
XVERTSEG_LABELS: dict[int, str] = {200: "L1", 210: "L2", 220: "L3", 230: "L4", 240: "L5"}


def _package_root(root: Path) -> Path:
    if (root / "Data1").is_dir():
        return root
    if (root / "xVertSeg.v1" / "Data1").is_dir():
        return root / "xVertSeg.v1"
    raise DataError(root / "Data1", "not an xVertSeg folder: Data1/ not found")


def read_xvertseg(root: str | Path, *, hu_offset: float | None = None,
                  verify: bool = False) -> list[CaseRecord]:
    """List the labelled xVertSeg cases (``Data1``), case names ``image001`` ..."""
    base = _package_root(Path(root))
    if not (base / "Data1" / "images").is_dir():
        raise DataError(base / "Data1" / "images", "xVertSeg images folder not found")
    pairs = find_pairs(base / "Data1", "images/image*.mhd", "../masks/mask{id}.mhd",
                       image_regex=r"image(?P<id>\d+)")
    unlabelled = sorted(p for p in (base / "Data2" / "images").glob("*") if volume_stem(p))
    if unlabelled:
        log.info("xVertSeg %s: skipped %d images without masks (Data2 masks are withheld)",
                 base / "Data2" / "images", len(unlabelled))
    return records_from_pairs(pairs, dataset="xvertseg", label_names=XVERTSEG_LABELS,
                              hu_offset=hu_offset, verify=verify)
