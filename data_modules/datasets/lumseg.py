"""LumSeg ("Lumbar vertebra segmentation CT image data sets", SpineWeb) and the configurable
image/label pairing that the other public-dataset readers share.

LumSeg is distributed as CT volumes with one label map per case, one integer label per vertebra,
as NIfTI or MetaImage. Its exact file naming differs between copies, so the reader takes a small
layout config and the user points it at the files as they have them:

* ``image_glob`` -- glob relative to ``root`` selecting the images, e.g. ``"*.mhd"``,
  ``"images/*.nii.gz"`` or ``"**/*"``; only volume files count (``.raw`` never does), and files
  that are label maps (below) are never taken as images.
* ``label_pattern`` -- the label map's path relative to the image's folder, a ``str.format``
  pattern with ``{case}`` = the image's name without its volume suffix, plus the named groups
  of ``image_regex``; e.g. ``"{case}_label"`` or ``"../labels/{case}"``. Without a volume suffix
  every suffix is tried (exactly one file must exist).
* ``image_regex`` -- optional regex the image name (without suffix) must match in full
  (others are ignored); its named groups feed ``label_pattern`` (xVertSeg: ``image(?P<id>\\d+)``
  with ``"../masks/mask{id}"``).
* ``label_names`` -- ``{value: vertebra name}`` of the label maps.

Every label map found by ``label_pattern`` with each placeholder replaced by ``*`` (searched from
each image folder) must belong to an image: a label map without its image, an image without its
label map, an ambiguous match, a duplicate case name or a MetaImage whose ``.raw`` is missing or
short raise :class:`DataError` naming the file.

The default LumSeg label convention, ``{1: "L1", ..., 5: "L5"}``, is a documented GUESS (the
distribution's label values were not available to check); pass ``label_names`` for your copy
and use ``verify=True`` (:func:`verify_lumbar_labels`) to check it against the label maps.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from data_modules.errors import DataError
from data_modules.io import ITK_SUFFIXES, NIFTI_SUFFIXES, _check_metaimage_header, load_volume
from data_modules.records import CaseRecord
from gnnreg.mesh.frames import voxel_to_world

VOLUME_SUFFIXES = NIFTI_SUFFIXES + ITK_SUFFIXES
LUMBAR = ("L1", "L2", "L3", "L4", "L5")
#: Guessed LumSeg convention (see module docstring): labels 1..5 = L1..L5.
LUMSEG_LABELS: dict[int, str] = {i + 1: name for i, name in enumerate(LUMBAR)}


def volume_stem(path: Path) -> str | None:
    """The file name without its volume suffix (``case1.nii.gz`` -> ``case1``), or ``None``
    when the file is not a volume (e.g. a ``.raw``)."""
    lower = path.name.lower()
    for s in VOLUME_SUFFIXES:
        if lower.endswith(s):
            return path.name[: -len(s)]
    return None


def check_volume_file(path: Path) -> None:
    """Cheap check at listing time: a ``.mhd`` must have its ``.raw`` and the ``.raw`` must be
    long enough (the header check of :mod:`data_modules.io`, without reading the voxels)."""
    if path.name.lower().endswith(".mhd"):
        _check_metaimage_header(path)


def label_names_arg(mapping, name: str = "label_names") -> dict[int, str]:
    """Validate a ``{value: name}`` option (keys may be strings, as from YAML/JSON)."""
    if not isinstance(mapping, dict) or not mapping:
        raise ValueError(f"{name} must be a non-empty dict {{label value: vertebra name}}, got {mapping!r}")
    try:
        return {int(k): str(v) for k, v in mapping.items()}
    except (TypeError, ValueError):
        raise ValueError(f"{name} keys must be integer label values, got {list(mapping)!r}") from None


def _resolve_volume(candidate: Path) -> list[Path]:
    if volume_stem(candidate) is not None:
        return [candidate] if candidate.is_file() else []
    return [p for s in VOLUME_SUFFIXES if (p := candidate.with_name(candidate.name + s)).is_file()]


def _clean(path: Path) -> Path:
    return Path(os.path.normpath(path))


def find_pairs(root: str | Path, image_glob: str, label_pattern: str, *,
               image_regex: str | None = None) -> list[tuple[str, Path, Path]]:
    """Pair images with label maps by the layout config in the module docstring.
    Returns ``[(case, image, label)]`` sorted by case."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "dataset folder not found")
    wildcard = re.sub(r"\{[^{}]*\}", "*", label_pattern)
    if volume_stem(Path(wildcard)) is None:
        wildcard += ".*"
    matched = sorted(p for p in root.glob(image_glob) if p.is_file() and volume_stem(p) is not None)
    labels: set[Path] = set()
    for folder in sorted({p.parent for p in matched}):
        labels |= {_clean(p) for p in folder.glob(wildcard) if p.is_file() and volume_stem(p)}
    pattern = re.compile(image_regex) if image_regex else None
    pairs: dict[str, tuple[Path, Path]] = {}
    claimed: set[Path] = set()
    for image in matched:
        if _clean(image) in labels:
            continue
        case = volume_stem(image)
        fields = {"case": case}
        if pattern is not None:
            m = pattern.fullmatch(case)
            if m is None:
                continue
            fields.update({k: v for k, v in m.groupdict().items() if v is not None})
        try:
            candidate = _clean(image.parent / label_pattern.format(**fields))
        except (KeyError, IndexError):
            raise ValueError(f"label_pattern {label_pattern!r} uses a field not in "
                             f"{sorted(fields)}") from None
        found = _resolve_volume(candidate)
        if not found:
            raise DataError(candidate, f"label map for image {image.name} not found "
                                       f"(label_pattern {label_pattern!r})")
        if len(found) > 1:
            raise DataError(candidate, f"ambiguous label map for {image.name}: "
                                       f"{', '.join(p.name for p in found)}")
        if case in pairs:
            raise DataError(image, f"duplicate case name {case!r} (also {pairs[case][0]})")
        check_volume_file(image)
        check_volume_file(found[0])
        pairs[case] = (image, found[0])
        claimed.add(_clean(found[0]))
    orphans = sorted(labels - claimed)
    if orphans:
        raise DataError(orphans[0], "label map without its image"
                                    + (f" ({len(orphans)} such files)" if len(orphans) > 1 else ""))
    if not pairs:
        raise DataError(root, f"no images match {image_glob!r}"
                              + (f" and image_regex {image_regex!r}" if image_regex else ""))
    return [(case, *pairs[case]) for case in sorted(pairs)]


def verify_lumbar_labels(record: CaseRecord, vertebrae: tuple[str, ...] = LUMBAR) -> dict[str, int]:
    """Load ``record.labels`` and check the label convention against the anatomy.

    Returns ``{name: voxel count}`` of the named ``vertebrae`` present. Raises
    :class:`DataError` when none of them is present (unknown label convention), or when the
    present ones are not ordered top to bottom (L1 most superior: RAS world z decreasing),
    i.e. the convention is reversed."""
    volume = load_volume(record.labels, labels=True)
    array = volume.array
    present: dict[str, tuple[int, float]] = {}
    for name in vertebrae:
        try:
            value = record.label_of(name)
        except KeyError:
            continue
        idx = np.argwhere(array == value)
        if len(idx):
            z = float(voxel_to_world(volume.affine, idx.mean(axis=0))[2])
            present[name] = (len(idx), z)
    if not present:
        values = sorted(int(v) for v in np.unique(array) if v)
        raise DataError(record.labels, f"no {'/'.join(vertebrae)} labels found with label_names "
                                       f"{record.label_names}; the map holds values {values}: "
                                       "unknown label convention, pass label_names")
    order = [name for name in vertebrae if name in present]
    heights = [present[name][1] for name in order]
    if not all(lower < upper for upper, lower in zip(heights, heights[1:], strict=False)):
        raise DataError(record.labels, f"vertebrae {order} are not ordered top to bottom "
                                       f"(world z {np.round(heights, 1).tolist()}): label "
                                       "convention looks reversed, check label_names")
    return {name: present[name][0] for name in order}


def records_from_pairs(pairs, *, dataset: str, label_names: dict[int, str],
                       hu_offset: float | None, verify: bool = False,
                       case_label_names: dict[str, dict[int, str]] | None = None) -> list[CaseRecord]:
    """Turn ``find_pairs`` output into :class:`CaseRecord`\\ s (optionally verified)."""
    overrides = {str(k): label_names_arg(v, f"case_label_names[{k!r}]")
                 for k, v in (case_label_names or {}).items()}
    unknown = sorted(set(overrides) - {case for case, _, _ in pairs})
    if unknown:
        raise ValueError(f"case_label_names names cases that are not in the dataset: {unknown}")
    records = [CaseRecord(case=case, subject=case, image=image, labels=label,
                          label_names=dict(overrides.get(case, label_names)),
                          hu_offset=hu_offset, dataset=dataset)
               for case, image, label in pairs]
    if verify:
        for record in records:
            verify_lumbar_labels(record)
    return records


def read_lumseg(root: str | Path, *, image_glob: str = "**/*", label_pattern: str = "{case}_label",
                image_regex: str | None = None, label_names: dict | None = None,
                case_label_names: dict | None = None, hu_offset: float | None = None,
                verify: bool = False) -> list[CaseRecord]:
    """List LumSeg cases (layout options in the module docstring). ``hu_offset=None`` means
    detect per image (:func:`data_modules.hu.detect_hu_offset`)."""
    names = label_names_arg(label_names) if label_names is not None else dict(LUMSEG_LABELS)
    pairs = find_pairs(root, image_glob, label_pattern, image_regex=image_regex)
    return records_from_pairs(pairs, dataset="lumseg", label_names=names, hu_offset=hu_offset,
                              verify=verify, case_label_names=case_label_names)
