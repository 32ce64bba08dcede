"""Per-dataset DataModules and the paper's mixed-dataset DataModule, each selectable from YAML::

    data:
      class_path: data_modules.dataset_datamodules.XVertSegDataModule
      init_args: {root: /path/to/xVertSeg.v1, vertebrae: [L1, L2, L3, L4, L5]}

Each per-dataset class is a thin :class:`~data_modules.vertebra_datamodule.VertebraDataModule` that fixes
``dataset=`` and exposes its reader's options (:mod:`data_modules.datasets`) as typed arguments;
every other argument (spacing, crop, split, reference, ...) passes through unchanged.

:class:`MixedSpineDataModule` concatenates several datasets (the paper, Sec. 3: LumSeg, SpiSeg and
xVertSeg, "35 subjects with 175 lumbar vertebrae ... a training set of 24 subjects and a holdout
test set of 11 subjects"). Case AND subject ids are prefixed with the source name
(``xvertseg-image001``), so names cannot collide and a subject stays one subject; the
subject-level split by ``seed`` is VertebraDataModule's (``split: {train: 24, test: 11}`` works:
the fractions are normalised).
"""

from __future__ import annotations

import re
from dataclasses import replace

from data_modules.datasets.registry import DATASET_READERS, read_dataset
from data_modules.records import CaseRecord
from data_modules.vertebra_datamodule import VertebraDataModule

#: separator between a mixed source's name and its case / subject ids
SOURCE_SEPARATOR = "-"
_SOURCE_NAME = re.compile(r"[A-Za-z0-9]+")


def _options(**options) -> dict:
    """Reader options without the unset (``None``) ones, so the reader's defaults apply."""
    return {k: v for k, v in options.items() if v is not None}


class XVertSegDataModule(VertebraDataModule):
    """xVertSeg (``Data1``, 15 labelled cases, MetaImage); ``hu_offset=None`` detects the
    stored HU + 1000 per image (:func:`data_modules.datasets.xvertseg.read_xvertseg`)."""

    def __init__(self, root: str, hu_offset: float | None = None, verify: bool = False, **kwargs):
        super().__init__(root=root, dataset="xvertseg",
                         dataset_options={"hu_offset": hu_offset, "verify": verify}, **kwargs)


class SpiSegDataModule(VertebraDataModule):
    """SpiSeg (SpineWeb dataset 2): ``caseN`` + ``caseN_label``. ``label_names`` overrides the
    guessed T1..T12/L1..L5 = 1..17 convention (:func:`data_modules.datasets.spiseg.read_spiseg`)."""

    def __init__(self, root: str, label_names: dict[int, str] | None = None,
                 case_label_names: dict[str, dict[int, str]] | None = None,
                 hu_offset: float | None = None, verify: bool = False, **kwargs):
        super().__init__(root=root, dataset="spiseg", dataset_options=_options(
            label_names=label_names, case_label_names=case_label_names, verify=verify)
            | {"hu_offset": hu_offset}, **kwargs)


class LumSegDataModule(VertebraDataModule):
    """LumSeg (SpineWeb): image/label pairing by ``image_glob`` + ``label_pattern``
    (:func:`data_modules.datasets.lumseg.read_lumseg`)."""

    def __init__(self, root: str, image_glob: str = "**/*", label_pattern: str = "{case}_label",
                 image_regex: str | None = None, label_names: dict[int, str] | None = None,
                 case_label_names: dict[str, dict[int, str]] | None = None,
                 hu_offset: float | None = None, verify: bool = False, **kwargs):
        super().__init__(root=root, dataset="lumseg", dataset_options=_options(
            image_glob=image_glob, label_pattern=label_pattern, image_regex=image_regex,
            label_names=label_names, case_label_names=case_label_names, verify=verify)
            | {"hu_offset": hu_offset}, **kwargs)


class VerSeDataModule(VertebraDataModule):
    """VerSe 2019/2020 (BIDS or flat layout); subjects are the ``sub-XXX`` entity
    (:func:`data_modules.datasets.verse.read_verse`)."""

    def __init__(self, root: str, hu_offset: float | None = 0.0, verify: bool = False, **kwargs):
        super().__init__(root=root, dataset="verse",
                         dataset_options={"hu_offset": hu_offset, "verify": verify}, **kwargs)


class TotalSegmentatorDataModule(VertebraDataModule):
    """TotalSegmentator: per-class files merged into ``merge_dir`` (the Zenodo layout, default)
    or one multi-label file per image via ``label_pattern``
    (:func:`data_modules.datasets.totalseg.read_totalseg`)."""

    def __init__(self, root: str, image_glob: str = "*/ct.nii.gz", label_pattern: str | None = None,
                 merge_dir: str | None = None, version: str = "v2", hu_offset: float | None = 0.0,
                 verify: bool = False, **kwargs):
        super().__init__(root=root, dataset="totalseg", dataset_options=_options(
            image_glob=image_glob, label_pattern=label_pattern, merge_dir=merge_dir,
            version=version, verify=verify) | {"hu_offset": hu_offset}, **kwargs)


def check_sources(sources: list[dict]) -> list[dict]:
    """Validate the mixed sources: each ``{dataset, root, options?, name?}`` with a known
    dataset, a root, and a unique alphanumeric name (default: the dataset name)."""
    if not isinstance(sources, list) or not sources:
        raise ValueError(f"sources must be a non-empty list of {{dataset, root, options, name}}, got {sources!r}")
    out, seen = [], set()
    for i, src in enumerate(sources):
        if not isinstance(src, dict):
            raise ValueError(f"sources[{i}] must be a mapping, got {src!r}")
        unknown = sorted(set(src) - {"dataset", "root", "options", "name"})
        if unknown:
            raise ValueError(f"sources[{i}]: unknown key(s) {unknown} (keys: dataset, root, options, name)")
        if "dataset" not in src or "root" not in src:
            raise ValueError(f"sources[{i}] needs 'dataset' and 'root', got keys {sorted(src)}")
        if src["dataset"] not in DATASET_READERS:
            raise ValueError(f"sources[{i}]: unknown dataset {src['dataset']!r}; known: {sorted(DATASET_READERS)}")
        name = str(src.get("name") or src["dataset"])
        if not _SOURCE_NAME.fullmatch(name):
            raise ValueError(f"sources[{i}]: name {name!r} must be letters and digits only "
                             f"(it prefixes case ids as '<name>{SOURCE_SEPARATOR}<case>')")
        if name in seen:
            raise ValueError(f"sources[{i}]: duplicate source name {name!r}; give each source its own name")
        seen.add(name)
        options = src.get("options") or {}
        if not isinstance(options, dict):
            raise ValueError(f"sources[{i}] ({name}): options must be a mapping, got {options!r}")
        out.append({"dataset": src["dataset"], "root": str(src["root"]), "options": dict(options), "name": name})
    return out


def prefixed(record: CaseRecord, name: str) -> CaseRecord:
    """``record`` with case and subject ids prefixed by the source ``name``."""
    return replace(record, case=f"{name}{SOURCE_SEPARATOR}{record.case}",
                   subject=f"{name}{SOURCE_SEPARATOR}{record.subject}")


class MixedSpineDataModule(VertebraDataModule):
    """Several datasets as one (module docstring). ``sources``: a list of
    ``{dataset: xvertseg, root: /path, options: {...}, name: xvertseg}``; ``name`` defaults to
    the dataset and must be unique. The remaining arguments are VertebraDataModule's."""

    def __init__(self, sources: list[dict], **kwargs):
        self.sources = check_sources(sources)
        super().__init__(root=self.sources[0]["root"], dataset="mixed", dataset_options=None, **kwargs)

    def records(self) -> list[CaseRecord]:
        records: list[CaseRecord] = []
        for src in self.sources:
            records += [prefixed(r, src["name"]) for r in read_dataset(src["dataset"], src["root"], **src["options"])]
        return records
