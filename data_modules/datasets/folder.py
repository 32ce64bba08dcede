"""The project's folder dataset format (also the format users bring their own data in)::

    ROOT/dataset.json               {"name": ..., "labels": {"22": "L3", ...},
                                     "subregions": {"1": "SP", ..., "10": "VB"},
                                     "subjects": {"<case>": "<subject>", ...}   (optional)}
    ROOT/images/<case>.nii.gz       CT in HU
    ROOT/labels/<case>.nii.gz       integer vertebra label map (default VerSe numbering)
    ROOT/subregions/<case>.nii.gz   optional voxel sub-region map, values as in dataset.json
    ROOT/planes/<case>.json         optional: 9 cutting planes per vertebra (gnnreg.mesh.labels)
    ROOT/landmarks/<case>.mrk.json  optional: named anatomical points (3D Slicer markups, or a .csv as
                                    gnnreg.registration.points_io reads it), each labelled
                                    <vertebra>/<landmark> (e.g. L3/RTP tip): evaluation reports the TRE
                                    at them (the phantoms write theirs: data_modules.phantom_landmarks)

Any of the volume formats :func:`data_modules.io.load_volume` reads may replace ``.nii.gz``.
"""

from __future__ import annotations

import json
from pathlib import Path

from data_modules.errors import DataError
from data_modules.io import ITK_SUFFIXES, NIFTI_SUFFIXES
from data_modules.records import PAPER_SUBREGIONS, VERSE_LABELS, CaseRecord

VOLUME_SUFFIXES = NIFTI_SUFFIXES + ITK_SUFFIXES
LANDMARK_SUFFIXES = (".mrk.json", ".json", ".csv")


def _case_name(path: Path) -> str | None:
    for s in VOLUME_SUFFIXES:
        if path.name.lower().endswith(s):
            return path.name[: -len(s)]
    return None


def _find(folder: Path, case: str) -> Path | None:
    for s in VOLUME_SUFFIXES:
        p = folder / f"{case}{s}"
        if p.is_file():
            return p
    return None


def _int_keyed(mapping: dict, path: Path, key: str) -> dict[int, str]:
    try:
        return {int(k): str(v) for k, v in mapping.items()}
    except (TypeError, ValueError, AttributeError):
        raise DataError(path, f"'{key}' must map integer label values to names") from None


def read_folder_dataset(root: str | Path, cases: list[str] | None = None) -> list[CaseRecord]:
    """List the cases of a folder dataset. Raises :class:`DataError` for a missing
    ``dataset.json``/``images``/``labels`` entry, naming the file."""
    root = Path(root)
    meta_path = root / "dataset.json"
    if not root.is_dir():
        raise DataError(root, "dataset folder not found")
    meta: dict = {}
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(meta_path, f"invalid JSON ({exc})") from None
    labels = _int_keyed(meta["labels"], meta_path, "labels") if "labels" in meta else dict(VERSE_LABELS)
    if "labels" in meta:
        # names the user did not list keep the VerSe meaning, so neighbours are still recognised
        labels = {**{k: v for k, v in VERSE_LABELS.items() if v not in labels.values()}, **labels}
    subregions = (_int_keyed(meta["subregions"], meta_path, "subregions")
                  if "subregions" in meta else dict(PAPER_SUBREGIONS))
    subjects = meta.get("subjects", {})
    image_dir, label_dir = root / "images", root / "labels"
    if not image_dir.is_dir():
        raise DataError(image_dir, "missing the images/ folder of the dataset")
    found = sorted(n for n in (_case_name(p) for p in image_dir.iterdir()) if n)
    names = cases if cases is not None else found
    if not names:
        raise DataError(image_dir, "no images found")
    records = []
    for case in names:
        image = _find(image_dir, case)
        if image is None:
            raise DataError(image_dir / f"{case}.nii.gz", "missing case file (image)")
        label = _find(label_dir, case)
        if label is None:
            raise DataError(label_dir / f"{case}.nii.gz", "missing case file (label map)")
        planes = root / "planes" / f"{case}.json"
        landmarks = next((p for p in (root / "landmarks" / f"{case}{s}" for s in LANDMARK_SUFFIXES) if p.is_file()),
                         None)
        records.append(CaseRecord(
            case=case, subject=str(subjects.get(case, case)), image=image, labels=label,
            label_names=labels, subregions=_find(root / "subregions", case),
            subregion_names=subregions, planes=planes if planes.is_file() else None, landmarks=landmarks,
            hu_offset=float(meta.get("hu_offset", 0.0)), dataset=str(meta.get("name", root.name)),
        ))
    return records
