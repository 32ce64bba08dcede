"""TotalSegmentator outputs and dataset (https://github.com/wasserth/TotalSegmentator).

Two layouts:

* **multi-label file** -- one label map with the "total" class map (v2, the default:
  ``totalsegmentator/map_to_binary.py``: 25 sacrum, 26 S1, 27..31 = L5..L1, 32..43 = T12..T1,
  44..50 = C7..C1; organs use the other values and are not named here). v1 maps
  (``version="v1"``: 18..22 = L5..L1, 23..34 = T12..T1, 35..41 = C7..C1, 92 sacrum) are read too.
  Give ``label_pattern`` (relative to each image's folder, ``{case}`` = image name without
  suffix), e.g. ``read_totalseg(root, image_glob="*_ct.nii.gz", label_pattern="{case}_seg")``.
* **per-class files** (the Zenodo dataset ``sNNNN/ct.nii.gz`` + ``sNNNN/segmentations/
  vertebrae_L3.nii.gz``, ``sacrum.nii.gz`` ... binary masks) -- the default when
  ``label_pattern`` is None: each case's spine classes are merged into one v2-numbered label map
  ``merge_dir/<case>.nii.gz`` by :func:`merge_totalseg_classes` (written atomically, reused while
  newer than every class file). ``merge_dir`` is required: the dataset folder is not written to.

Case names: the image's folder name when the image is called ``ct.nii.gz``, otherwise the image
name without suffix. Intensities are HU (``hu_offset=0.0``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_modules.datasets.lumseg import find_pairs, records_from_pairs, volume_stem
from data_modules.errors import DataError
from data_modules.io import load_volume, save_nifti
from data_modules.records import CaseRecord

_V2_SPINE = ["sacrum", "S1", *(f"L{i}" for i in range(5, 0, -1)), *(f"T{i}" for i in range(12, 0, -1)),
             *(f"C{i}" for i in range(7, 0, -1))]
#: Spine classes of the TotalSegmentator v2 "total" map.
TOTALSEG_V2_SPINE: dict[int, str] = {25 + i: name for i, name in enumerate(_V2_SPINE)}
#: Spine classes of the TotalSegmentator v1 "total" map.
TOTALSEG_V1_SPINE: dict[int, str] = {**{18 + i: name for i, name in enumerate(_V2_SPINE[2:])},
                                     92: "sacrum"}
TOTALSEG_SPINE = {"v2": TOTALSEG_V2_SPINE, "v1": TOTALSEG_V1_SPINE}


def class_file_name(vertebra: str) -> str:
    """TotalSegmentator's per-class file name for a spine class (``L3`` -> ``vertebrae_L3``)."""
    return "sacrum" if vertebra == "sacrum" else f"vertebrae_{vertebra}"


def spine_labels(version: str) -> dict[int, str]:
    try:
        return dict(TOTALSEG_SPINE[version])
    except KeyError:
        raise ValueError(f"unknown TotalSegmentator class map version {version!r} "
                         f"(known: {sorted(TOTALSEG_SPINE)})") from None


def merge_totalseg_classes(folder: str | Path, out_path: str | Path) -> Path:
    """Merge the per-class spine masks in ``folder`` (``vertebrae_L3.nii.gz``, ``sacrum.nii.gz``
    ...) into one uint8 label map with the v2 "total" numbering, written atomically to
    ``out_path``. Raises :class:`DataError` when no spine class file is present, a file's grid
    differs from the first one's, or two classes claim the same voxel."""
    folder = Path(folder)
    files = []
    for value, name in TOTALSEG_V2_SPINE.items():
        for path in (folder / f"{class_file_name(name)}{s}" for s in (".nii.gz", ".nii")):
            if path.is_file():
                files.append((value, path))
    if not files:
        raise DataError(folder, "no TotalSegmentator spine class files (vertebrae_*.nii.gz, sacrum.nii.gz)")
    merged = owner = affine = None
    for value, path in files:
        volume = load_volume(path, labels=True)
        if merged is None:
            merged = np.zeros(volume.array.shape, dtype=np.uint8)
            owner, affine = {}, volume.affine
        elif volume.array.shape != merged.shape or not np.allclose(volume.affine, affine, atol=1e-4):
            raise DataError(path, f"grid differs from {files[0][1].name} "
                                  f"(shape {volume.array.shape} vs {merged.shape} or affine)")
        voxels = volume.array > 0
        clash = voxels & (merged > 0)
        if clash.any():
            other = owner[int(merged[clash][0])]
            raise DataError(path, f"{int(clash.sum())} voxels are also labelled in {other.name}")
        merged[voxels] = value
        owner[value] = path
    return save_nifti(merged, affine, out_path)


def _case_of(image: Path) -> str:
    return image.parent.name if image.name in ("ct.nii.gz", "ct.nii") else volume_stem(image)


def read_totalseg(root: str | Path, *, image_glob: str = "*/ct.nii.gz",
                  label_pattern: str | None = None, merge_dir: str | Path | None = None,
                  version: str = "v2", hu_offset: float | None = 0.0,
                  verify: bool = False) -> list[CaseRecord]:
    """List TotalSegmentator cases (layouts in the module docstring)."""
    root = Path(root)
    if label_pattern is not None:
        names = spine_labels(version)
        pairs = [(_case_of(image), image, label)
                 for _, image, label in find_pairs(root, image_glob, label_pattern)]
    else:
        if version != "v2":
            raise ValueError("per-class TotalSegmentator files are always merged with the v2 numbering")
        names = dict(TOTALSEG_V2_SPINE)
        if merge_dir is None:
            raise ValueError("per-class TotalSegmentator layout: pass merge_dir, the folder to write "
                             "the merged label maps to (or label_pattern for a multi-label file)")
        images = sorted(p for p in root.glob(image_glob) if p.is_file() and volume_stem(p))
        if not images:
            raise DataError(root, f"no images match {image_glob!r}")
        pairs = []
        for image in images:
            case, classes = _case_of(image), image.parent / "segmentations"
            if not classes.is_dir():
                raise DataError(classes, f"segmentations/ folder for {image} not found")
            out = Path(merge_dir) / f"{case}.nii.gz"
            sources = list(classes.glob("*.nii*"))
            if not out.is_file() or any(p.stat().st_mtime > out.stat().st_mtime for p in sources):
                merge_totalseg_classes(classes, out)
            pairs.append((case, image, out))
    if len({case for case, _, _ in pairs}) != len(pairs):
        raise DataError(root, "duplicate case names; give each image its own folder or name")
    return records_from_pairs(pairs, dataset="totalseg", label_names=names, hu_offset=hu_offset,
                              verify=verify)
