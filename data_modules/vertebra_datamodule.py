"""Lightning DataModules over prepared vertebrae (configured entirely from YAML).

``VertebraDataModule`` reads any dataset the registry knows (the folder format by default:
``--data.root DIR``), prepares every vertebra once into the cache (:mod:`data_modules.cache`),
splits subjects by seed and builds the reference mesh from one training vertebra."""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import numpy as np
import torch

from data_modules.cache import SampleCache, case_key, digest, load_sample
from data_modules.dataset import VertebraDataset, collate, crop_item
from data_modules.errors import DataError
from data_modules.field_of_view import RandomFieldOfView
from data_modules.intensity import BoneContrast
from data_modules.mask_corruption import MaskInput
from data_modules.preprocess import SKIP_WARNING, PreprocessConfig, cut_warning, prepare_case
from data_modules.records import CaseRecord
from data_modules.reference_mesh import ReferenceMesh, build_reference
from data_modules.splits import split_subjects
from gnnreg.atomic import atomic_write
from gnnreg.progress import bar as tqdm

log = logging.getLogger(__name__)

#: how the reference vertebra is chosen when no ``reference_case`` is given
REFERENCE_CHOICES = ("random", "medoid")


def _moved_fov_cut(mask_input: dict) -> dict:
    """``mask_input`` as :class:`MaskInput` takes it; its former ``fov_cut`` (a field of view cuts
    the CT for any model, not only the mask) is refused with where it went."""
    if "fov_cut" in mask_input:
        raise ValueError(f"data.mask_input.fov_cut: the field-of-view cut moved to data.fov_cut "
                         f"(data_modules.field_of_view.RandomFieldOfView), e.g. fov_cut: {{probability: "
                         f"{mask_input['fov_cut']}}}; remove it from mask_input")
    return mask_input


class VertebraDataModule(L.LightningDataModule):
    """One sample = one vertebra.

    Args:
        root: dataset folder (for ``dataset="folder"``: the project's folder format).
        dataset: reader name in :data:`data_modules.datasets.registry.DATASET_READERS`.
        dataset_options: extra keyword arguments of that reader.
        cache_dir: where prepared vertebrae and the reference mesh are cached.
        spacing: isotropic voxel size in mm (paper: 0.5).
        crop_size: crop in voxels, (R, A, S) axis order (paper's 128x192x192 = [192, 192, 128]).
        margin: extra voxels stored around the crop; training crops are offset by up to this
            many voxels from the vertebral centre (the paper's random crop).
        crop_centre: where crops are centred: ``bbox`` (the vertebra's world bounding-box
            centre) or ``centroid`` (its voxel centroid); see :mod:`data_modules.preprocess`.
        strict: fail the dataset (:class:`DataError`) for a vertebra that cannot be prepared,
            instead of skipping it with a warning.
        vertebrae: names to use (e.g. ``[L1, L2, L3, L4, L5]``); ``None`` = every complete one.
        reference_case / reference_vertebra: the training vertebra whose surface becomes the
            reference mesh; ``None`` = chosen by ``reference_choice``.
        reference_choice: ``random`` (drawn from the training split with ``seed``) or ``medoid``
            (the training vertebra the others differ least from after an affine fit,
            :func:`data_modules.reference_mesh.medoid`; among at most
            :data:`~data_modules.reference_mesh.MEDOID_MAX_VERTEBRAE` drawn with ``seed``; the choice is
            cached).
        reference_vertices: vertex count of the decimated reference mesh.
        reference_smoothing: Laplacian smoothing iterations of the reference surface.
        split: subject fractions per split; ``seed`` draws it.
        augment_rotation_deg / augment_scale: random rotation (per axis, degrees) and scale
            (relative) of training crops.
        reference_pool: also build a reference-like mesh for every training vertebra (the
            "variable reference" ablation draws from it).
        max_outside_fraction: a vertebra the image border cuts is prepared (its unknown part
            ignored by the losses) up to this estimated fraction of its bounding box outside the
            image, skipped beyond it (0: every cut vertebra is skipped).
        mask_input: how training crops give a mask-conditioned model (``input_mode: image+mask``)
            its mask: the probabilities of :class:`data_modules.mask_corruption.MaskInput` (dropout,
            the corruptions of real segmenters); ``None`` gives the ground truth unchanged (and
            an image-only model ignores it).
        fov_cut: training crops cut by a field of view, left-right or above and below, the CT
            blanked and the mask unknown beyond it (the arguments of
            :class:`data_modules.field_of_view.RandomFieldOfView`); ``None``: uncut.
        bone_contrast: a random bone contrast of training crops (the arguments of
            :class:`data_modules.intensity.BoneContrast`, ``{}`` for its defaults); ``None``: the
            images as prepared.
    """

    def __init__(
        self,
        root: str = "data/phantoms",
        dataset: str = "folder",
        dataset_options: dict | None = None,
        cache_dir: str = ".cache/gnnreg",
        spacing: float = 2.0,
        crop_size: list[int] = (48, 48, 32),
        margin: int = 2,
        hu_window: list[float] = (-1000.0, 2000.0),
        image_order: int = 1,
        mesh_smoothing: int = 10,
        crop_centre: str = "bbox",
        strict: bool = False,
        vertebrae: list[str] | None = None,
        reference_case: str | None = None,
        reference_vertebra: str | None = None,
        reference_choice: str = "random",
        reference_vertices: int = 1500,
        reference_smoothing: int = 30,
        split: dict[str, float] | None = None,
        seed: int = 0,
        batch_size: int = 1,
        num_workers: int = 0,
        augment_rotation_deg: float = 0.0,
        augment_scale: float = 0.0,
        reference_pool: bool = False,
        mask_input: dict | None = None,
        max_outside_fraction: float = 0.35,
        bone_contrast: dict | None = None,
        fov_cut: dict | None = None,
    ):
        super().__init__()
        self.root = Path(root)
        self.dataset = dataset
        self.dataset_options = dict(dataset_options or {})
        self.cache = SampleCache(cache_dir)
        self.preprocess = PreprocessConfig(
            spacing=float(spacing), crop_size=tuple(int(c) for c in crop_size), margin=int(margin),
            hu_window=tuple(float(h) for h in hu_window), image_order=int(image_order),
            mesh_smoothing=int(mesh_smoothing), crop_centre=str(crop_centre),
            max_outside_fraction=float(max_outside_fraction))
        self.strict = bool(strict)
        self.vertebrae = list(vertebrae) if vertebrae else None
        self.reference_case = reference_case
        self.reference_vertebra = reference_vertebra
        if reference_choice not in REFERENCE_CHOICES:
            raise ValueError(f"reference_choice: expected one of {REFERENCE_CHOICES}, got {reference_choice!r}")
        self.reference_choice = reference_choice
        self.reference_vertices = int(reference_vertices)
        self.reference_smoothing = int(reference_smoothing)
        self.split = dict(split or {"train": 0.7, "val": 0.1, "test": 0.2})
        self.seed = int(seed)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.augment_rotation_deg = float(augment_rotation_deg)
        self.augment_scale = float(augment_scale)
        self.reference_pool_enabled = bool(reference_pool)
        self.mask_input = None if mask_input is None else MaskInput(**_moved_fov_cut(mask_input))
        self.fov_cut = None if fov_cut is None else RandomFieldOfView(**fov_cut)
        self.bone_contrast = None if bone_contrast is None else BoneContrast(**bone_contrast)
        self.samples: dict[str, list[Path]] = {}
        self.splits: dict[str, list[str]] = {}
        self.reference_mesh: ReferenceMesh | None = None
        self.reference_source: Path | None = None
        #: the reference mesh's PLY in the cache (set by setup)
        self.reference_path: Path | None = None
        self.reference_pool: list[ReferenceMesh] = []
        self._prepared_paths: dict[str, list[Path]] | None = None

    # ------------------------------------------------------------------ records and cache
    def records(self) -> list[CaseRecord]:
        from data_modules.datasets.registry import read_dataset

        return read_dataset(self.dataset, self.root, **self.dataset_options)

    def prepare_data(self, progress: bool = True) -> dict[str, list[Path]]:
        """Prepare (or find in the cache) every vertebra of every case."""
        if self._prepared_paths is not None:
            return self._prepared_paths
        records = self.records()
        out: dict[str, list[Path]] = {}
        bar = tqdm(records, desc="prepare", unit="case", disable=not progress)
        for rec in bar:
            key = case_key(rec, self.preprocess, self.vertebrae)
            paths = self.cache.get(rec, key)
            if paths is None:
                bar.set_postfix_str(rec.case)
                prepared = prepare_case(rec, self.preprocess, self.vertebrae, strict=self.strict)
                paths = self.cache.put(rec, key, prepared)
            else:
                self._repeat_warnings(rec, self.cache.index(rec, key))
            out[rec.case] = paths
        self._records = {r.case: r for r in records}
        self._prepared_paths = out
        return out

    def _repeat_warnings(self, record: CaseRecord, index: dict) -> None:
        """A cached case says again what preparing it said: its cut and skipped vertebrae (and a
        strict run fails on a skipped one, as preparing it would have)."""
        for vertebra, cut in index.get("cut", {}).items():
            log.warning(cut_warning(record.labels, vertebra, cut, self.preprocess))
        for problem in index.get("skipped", []):
            if self.strict:
                raise DataError(None, problem)
            log.warning(SKIP_WARNING, problem)

    def setup(self, stage: str | None = None) -> None:
        if self.samples:
            return
        prepared = self.prepare_data(progress=False)
        subjects = {self._records[c].subject for c in prepared}
        self.splits = split_subjects(sorted(subjects), self.split, self.seed)
        for name, subs in self.splits.items():
            keep = set(subs)
            # a vertebra the image border cuts trains (its losses ignore the unknown part) but is not
            # evaluated: its ground-truth targets would be those of the visible part
            self.samples[name] = [p for c, ps in sorted(prepared.items())
                                  if self._records[c].subject in keep for p in ps
                                  if name == "train" or not self._outside_scan(p)]
        if not self.samples.get("train"):
            raise DataError(self.root, f"no training vertebrae after the split {self.split}")
        self.reference_source = self._reference_source()
        self.reference_mesh = self._reference(self.reference_source)
        if self.reference_pool_enabled:
            self.reference_pool = [self._reference(path) for path in self.samples["train"]]

    def _outside_scan(self, path: Path) -> bool:
        """Whether the image border cuts the prepared vertebra ``path`` (``<case>__<vertebra>.*``)."""
        case, _, vertebra = path.name.split(".")[0].partition("__")
        rec = self._records[case]
        index = self.cache.index(rec, case_key(rec, self.preprocess, self.vertebrae)) or {}
        return vertebra in index.get("outside_scan", [])

    def whole_samples(self, split: str) -> list[Path]:
        """The prepared vertebrae of ``split`` that the image border does not cut (the held-out
        splits hold only those; training also keeps the cut ones)."""
        return [p for p in self.samples[split] if not self._outside_scan(p)]

    def landmarks(self, case: str, vertebra: str) -> dict[str, np.ndarray]:
        """Landmark name -> world point (mm) of one prepared vertebra, from its case's landmarks
        file (:meth:`data_modules.records.CaseRecord.read_landmarks`); empty when there is none."""
        self.prepare_data(progress=False)
        return self._records[case].read_landmarks().get(vertebra, {})

    # ------------------------------------------------------------------ reference mesh
    def _reference_source(self) -> Path:
        train = self.samples["train"]
        if self.reference_case is None:
            # drawn among whole vertebrae: one the image border cuts trains, but as the reference
            # its mesh would hold only the visible part (and only some of the ten sub-regions)
            pool = self.whole_samples("train") or train
            if self.reference_choice == "medoid":
                return self._medoid_source(pool)
            return pool[int(np.random.default_rng(self.seed).integers(len(pool)))]
        for path in train:
            s = path.name.split(".")[0]
            case, _, vertebra = s.partition("__")
            if case == self.reference_case and self.reference_vertebra in (None, vertebra):
                return path
        raise DataError(self.root, f"reference case {self.reference_case!r} "
                                   f"(vertebra {self.reference_vertebra}) is not in the training split")

    def _medoid_source(self, train: list[Path]) -> Path:
        """The medoid training vertebra (:func:`data_modules.reference_mesh.medoid`), cached by the
        prepared samples' names (which carry their preprocessing keys)."""
        import json

        from data_modules.reference_mesh import MEDOID_MAX_VERTEBRAE, medoid

        pool = sorted(train, key=lambda p: p.name)
        if len(pool) > MEDOID_MAX_VERTEBRAE:
            pick = np.random.default_rng(self.seed).choice(len(pool), MEDOID_MAX_VERTEBRAE, replace=False)
            pool = [pool[i] for i in sorted(pick)]
        names = [p.name for p in pool]
        path = self.cache.root / "references" / f"medoid.{digest([names, 'affine icp residual v1'])}.json"
        if path.is_file():
            chosen = json.loads(path.read_text()).get("medoid")
            for p in pool:
                if p.name == chosen:
                    return p
        samples = [load_sample(p) for p in pool]
        best, scores = medoid([s.verts for s in samples], [s.normals for s in samples])
        with atomic_write(path) as tmp:
            tmp.write_text(json.dumps({"medoid": names[best], "mean_residual_mm": dict(zip(names, scores.tolist(),
                                                                                           strict=True))}, indent=1))
        return pool[best]

    def _reference(self, source: Path | None = None) -> ReferenceMesh:
        source = source or self._reference_source()
        # "targets: vertebra": the reference's target points are its vertebra's own (data_modules.reference_mesh)
        key = digest([source.name, self.reference_vertices, self.reference_smoothing, "targets: vertebra"])
        path = self.cache.root / "references" / f"{source.name.split('.')[0]}.{key}.ply"
        if source == self.reference_source:
            self.reference_path = path
        if path.is_file() and path.with_suffix(".npz").is_file():
            return ReferenceMesh.load(path)
        ref = build_reference(load_sample(source), self.reference_vertices, self.reference_smoothing)
        path.parent.mkdir(parents=True, exist_ok=True)
        ref.save(path)
        return ref

    def reference_item(self) -> dict:
        """The reference vertebra's centred crop (image, mask, ...): the fixed "moving" image
        of the registration baselines, the image the reference mesh came from."""
        return crop_item(load_sample(self.reference_source), self.preprocess.crop_size, self.preprocess.spacing)

    # ------------------------------------------------------------------ loaders
    def dataset_for(self, split: str, train: bool = False) -> VertebraDataset:
        return VertebraDataset(
            self.samples.get(split, []), self.preprocess.crop_size, self.preprocess.spacing, train=train,
            seed=self.seed, rotation_deg=self.augment_rotation_deg if train else 0.0,
            scale=self.augment_scale if train else 0.0, mask_input=self.mask_input if train else None,
            bone_contrast=self.bone_contrast if train else None, fov_cut=self.fov_cut if train else None,
            hu_window=self.preprocess.hu_window)

    def _loader(self, split: str, train: bool) -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(
            self.dataset_for(split, train), batch_size=self.batch_size if train else 1, shuffle=train,
            num_workers=self.num_workers, collate_fn=collate, persistent_workers=self.num_workers > 0)

    def train_dataloader(self):
        return self._loader("train", True)

    def val_dataloader(self):
        return self._loader("val" if self.samples.get("val") else "test", False)

    def test_dataloader(self):
        return self._loader("test", False)

    def predict_dataloader(self):
        return self._loader("test", False)
