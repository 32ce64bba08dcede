"""VerSe (Large Scale Vertebrae Segmentation Challenge, https://github.com/anjany/verse), BIDS
layout of the 2020 release and the 2019 re-release::

    ROOT/rawdata/sub-XXX/sub-XXX[_...]_ct.nii.gz                   CT in HU
    ROOT/derivatives/sub-XXX/sub-XXX[_...]_seg-vert_msk.nii.gz     vertebra labels
    ROOT/derivatives/sub-XXX/sub-XXX[_...]_seg-subreg_ctd.json     vertebra centroids

or the flat sample layout (all three files in one folder), at any depth below ``ROOT``. Image and
mask are paired by their common prefix (``sub-verse500_dir-ax``), which is the case name; the
subject is its first entity (``sub-verse500``). Labels: :data:`~data_modules.records.VERSE_LABELS`
(20..25 = L1..L6, 28 = T13).

Centroid JSON (:func:`read_verse_centroids`): a list whose first element is
``{"direction": [a0, a1, a2]}`` and then ``{"label": k, "X": .., "Y": .., "Z": ..}``. ``X, Y, Z``
are VOXEL coordinates (0-based, voxel centres) along the array axes of the mask reoriented to the
axis codes ``direction`` (nibabel axis codes: the direction each axis increases towards). When
``direction`` equals the mask's own axis codes -- as in the real ``sub-verse004`` file (P, I, R)
-- X, Y, Z index the mask's axes 0, 1, 2 directly: ``world = mask_affine @ (X, Y, Z, 1)``.
Otherwise the reoriented affine is built with nibabel's ``ornt_transform``/``inv_ornt_aff``
(flipped axes map c -> size - 1 - c; VerSe's own ``reorient_centroids_to`` uses size - c, one
voxel different). The centroids are those of the vertebral BODY: they lie well anterior of the
whole-label centroid (which the posterior elements pull backwards); :func:`label_centroids` gives
the whole-label ones.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import nibabel.orientations as nio
import numpy as np

from data_modules.datasets.lumseg import records_from_pairs
from data_modules.errors import DataError
from data_modules.records import VERSE_LABELS, CaseRecord
from gnnreg.mesh.frames import voxel_to_world

IMAGE_SUFFIX = "_ct.nii.gz"
MASK_SUFFIX = "_seg-vert_msk.nii.gz"
CENTROID_SUFFIX = "_seg-subreg_ctd.json"


def _by_prefix(root: Path, suffix: str) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for path in sorted(root.rglob(f"*{suffix}")):
        prefix = path.name[: -len(suffix)]
        if prefix in found:
            raise DataError(path, f"duplicate VerSe case {prefix!r} (also {found[prefix]})")
        found[prefix] = path
    return found


def read_verse(root: str | Path, *, hu_offset: float | None = 0.0,
               verify: bool = False) -> list[CaseRecord]:
    """List the VerSe cases below ``root`` (BIDS or flat layout)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "dataset folder not found")
    images, masks = _by_prefix(root, IMAGE_SUFFIX), _by_prefix(root, MASK_SUFFIX)
    for prefix in sorted(set(masks) - set(images)):
        raise DataError(masks[prefix], f"mask without its image ({prefix}{IMAGE_SUFFIX} not found)")
    for prefix in sorted(set(images) - set(masks)):
        raise DataError(images[prefix], f"image without its mask ({prefix}{MASK_SUFFIX} not found)")
    if not images:
        raise DataError(root, f"no VerSe images (*{IMAGE_SUFFIX}) found")
    pairs = [(prefix, images[prefix], masks[prefix]) for prefix in sorted(images)]
    records = records_from_pairs(pairs, dataset="verse", label_names=VERSE_LABELS,
                                 hu_offset=hu_offset, verify=verify)
    for record in records:
        record.subject = record.case.split("_")[0]
    return records


def verse_centroid_file(mask: str | Path) -> Path | None:
    """The centroid JSON that belongs to a VerSe mask (same folder, same prefix), if any."""
    mask = Path(mask)
    if not mask.name.endswith(MASK_SUFFIX):
        return None
    path = mask.with_name(mask.name[: -len(MASK_SUFFIX)] + CENTROID_SUFFIX)
    return path if path.is_file() else None


def read_verse_centroids(json_path: str | Path, mask_affine: np.ndarray,
                         mask_shape: tuple[int, int, int] | None = None,
                         label_names: dict[int, str] | None = None) -> dict[str, np.ndarray]:
    """Read a VerSe centroid JSON into ``{vertebra name: xyz world RAS mm}`` (mapping in the
    module docstring). ``mask_shape`` is needed only when ``direction`` flips an axis of the
    mask. Entries with NaN coordinates are skipped (VerSe's own loader does the same)."""
    json_path = Path(json_path)
    names = VERSE_LABELS if label_names is None else label_names
    try:
        entries = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(json_path, f"cannot read centroid JSON ({exc})") from None
    if not isinstance(entries, list) or not entries or not isinstance(entries[0], dict) \
            or "direction" not in entries[0]:
        raise DataError(json_path, 'expected a list starting with {"direction": [..]}')
    direction = tuple(str(c) for c in entries[0]["direction"])
    try:
        ornt_from = nio.axcodes2ornt(direction)
    except ValueError:
        raise DataError(json_path, f"invalid direction {direction}") from None
    if len(direction) != 3 or np.isnan(ornt_from).any():
        raise DataError(json_path, f"invalid direction {direction}")
    affine = np.asarray(mask_affine, dtype=np.float64)
    # transform taking the mask's axes to `direction`; its inverse maps X,Y,Z back
    trans = nio.ornt_transform(nio.io_orientation(affine), ornt_from)
    if np.array_equal(trans, [[0, 1], [1, 1], [2, 1]]):
        to_world = affine
    else:
        if mask_shape is None and np.any(trans[:, 1] < 0):
            raise DataError(json_path, f"direction {direction} flips an axis of the mask "
                                       f"({''.join(nio.aff2axcodes(affine))}): pass mask_shape")
        shape = mask_shape if mask_shape is not None else (1, 1, 1)
        to_world = affine @ nio.inv_ornt_aff(trans, shape)
    centroids: dict[str, np.ndarray] = {}
    for entry in entries[1:]:
        try:
            label = int(entry["label"])
            xyz = np.array([float(entry[k]) for k in ("X", "Y", "Z")])
        except (KeyError, TypeError, ValueError):
            raise DataError(json_path, f"bad centroid entry {entry!r}") from None
        if any(math.isnan(v) for v in xyz):
            continue
        if label not in names:
            raise DataError(json_path, f"centroid label {label} has no vertebra name")
        centroids[names[label]] = voxel_to_world(to_world, xyz)
    return centroids


def label_centroids(labels: np.ndarray, affine: np.ndarray,
                    label_names: dict[int, str] | None = None) -> dict[str, np.ndarray]:
    """World RAS centroid (mm) of every named label's voxels: ``{name: xyz}``."""
    names = VERSE_LABELS if label_names is None else label_names
    out = {}
    for value in np.unique(labels):
        if value and int(value) in names:
            out[names[int(value)]] = voxel_to_world(affine, np.argwhere(labels == value).mean(axis=0))
    return out
