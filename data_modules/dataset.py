"""Torch datasets over prepared vertebrae: the crop the network sees and its ground truth in the
model frame (``gnnreg.mesh.frames``), with the paper's random offset from the vertebral centre and
optional rotation/scale augmentation for training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial.transform import Rotation

from data_modules.cache import load_sample
from data_modules.field_of_view import RandomFieldOfView, with_field_of_view
from data_modules.intensity import BoneContrast
from data_modules.mask_corruption import MaskInput
from data_modules.preprocess import VertebraSample
from gnnreg.mesh import frames


def _translate(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def crop_item(sample: VertebraSample, crop_size: tuple[int, int, int], spacing: float,
              offset: np.ndarray | None = None, augment: np.ndarray | None = None) -> dict:
    """Cut the network's crop out of a prepared (padded) sample.

    ``offset`` (voxels, each within ±margin) moves the crop away from the vertebral centre;
    ``augment`` is a 3x3 matrix (rotation x scale) applied about the crop centre to the image,
    mask and ground-truth mesh (training only).

    Besides the image and the ground truth, an item holds ``scan`` (1 where the source scan holds
    the voxel) and the inputs of a mask-conditioned model as evaluation gives them: the
    ground-truth mask as ``given_mask``, known (``mask_known``) and imaged (``fov``) wherever the
    scan is (:mod:`gnnreg.model.inputs`)."""
    m = sample.margin
    start = np.full(3, m) + (np.zeros(3, int) if offset is None else np.asarray(offset, int))
    sl = tuple(slice(int(s), int(s) + c) for s, c in zip(start, crop_size, strict=True))
    crop_to_world = sample.crop_to_world @ _translate(start)
    verts_vox = frames.world_to_voxel(crop_to_world, sample.verts)
    normals = np.asarray(sample.normals, dtype=np.float64)
    if augment is not None:
        # new voxel x' = c + A (x - c); image'(x') = image(c + A^-1 (x' - c)), sampled from the
        # padded array so the rotated corners still see real data
        c = (np.asarray(crop_size) - 1) / 2.0
        inv = np.linalg.inv(augment)
        offset_src = start + c - inv @ c
        image = ndimage.affine_transform(sample.image, inv, offset=offset_src, output_shape=crop_size,
                                         order=1, mode="nearest")
        mask = ndimage.affine_transform(sample.mask.astype(np.float32), inv, offset=offset_src,
                                        output_shape=crop_size, order=1) > 0.5
        scan = None if sample.scan is None else ndimage.affine_transform(
            sample.scan.astype(np.float32), inv, offset=offset_src, output_shape=crop_size, order=1) > 0.5
        verts_vox = (verts_vox - c) @ augment.T + c
        normals = normals @ np.linalg.inv(augment)  # normals transform with A^-T
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        inv4 = np.eye(4)
        inv4[:3, :3] = inv
        crop_to_world = crop_to_world @ _translate(c) @ inv4 @ _translate(-c)
    else:
        image = sample.image[sl]
        mask = sample.mask[sl]
        scan = None if sample.scan is None else sample.scan[sl] > 0
    scan = (torch.ones((1, *crop_size)) if scan is None
            else torch.from_numpy(np.ascontiguousarray(scan, np.float32))[None])
    to_model = frames.model_frame(crop_size, spacing)
    half = frames.half_extent_mm(crop_size, spacing)
    item = {
        "image": torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None],
        "mask": torch.from_numpy(np.ascontiguousarray(mask, dtype=np.float32))[None],
        "verts": torch.from_numpy(frames.apply_affine(to_model, verts_vox).astype(np.float32)),
        "faces": torch.from_numpy(np.asarray(sample.faces, dtype=np.int64)),
        "normals": torch.from_numpy(normals.astype(np.float32)),
        # curvature in model-frame units (1/mm * mm per model unit): the loss's frame
        "curvature": torch.from_numpy((np.asarray(sample.curvature) * half).astype(np.float32)),
        "model_to_world": torch.from_numpy(crop_to_world @ np.linalg.inv(to_model)),
        "case": sample.case, "subject": sample.subject, "vertebra": sample.vertebra,
        "scan": scan,
    }
    item["fov"], item["given_mask"], item["mask_known"] = scan, item["mask"] * scan, scan
    if sample.subregion is not None:
        item["subregion"] = torch.from_numpy(np.asarray(sample.subregion, dtype=np.int64))
    if sample.targets:
        item["target_names"] = list(sample.targets)
        item["targets"] = torch.from_numpy(np.stack([sample.targets[k] for k in sample.targets]))
    return item


class VertebraDataset(torch.utils.data.Dataset):
    def __init__(self, paths: list[Path], crop_size, spacing: float, train: bool = False, seed: int = 0,
                 rotation_deg: float = 0.0, scale: float = 0.0, in_memory: bool = True,
                 mask_input: MaskInput | None = None, bone_contrast: BoneContrast | None = None,
                 fov_cut: RandomFieldOfView | None = None, hu_window: tuple[float, float] = (-1000.0, 2000.0)):
        self.paths = list(paths)
        self.crop_size = tuple(int(c) for c in crop_size)
        self.spacing = float(spacing)
        self.train = train
        self.seed = seed
        self.rotation_deg = rotation_deg
        self.scale = scale
        self._cache: dict[int, VertebraSample] = {}
        self.in_memory = in_memory
        self._epoch_draws = 0
        #: training crops' mask inputs (corrupted, dropped; None: the ground truth as given)
        self.mask_input = mask_input
        #: training crops' random bone contrast (None: the images as prepared), over ``hu_window``
        self.bone_contrast = bone_contrast
        #: training crops' field-of-view cuts (None: the crops as their scans hold them)
        self.fov_cut = fov_cut
        self.hu_window = tuple(float(h) for h in hu_window)

    def __len__(self) -> int:
        return len(self.paths)

    def sample(self, index: int) -> VertebraSample:
        if index in self._cache:
            return self._cache[index]
        s = load_sample(self.paths[index])
        if self.in_memory:
            self._cache[index] = s
        return s

    def __getitem__(self, index: int) -> dict:
        s = self.sample(index)
        if not self.train:
            return crop_item(s, self.crop_size, self.spacing)
        self._epoch_draws += 1
        rng = np.random.default_rng([self.seed, index, self._epoch_draws, torch.initial_seed() % (2**31)])
        offset = rng.integers(-s.margin, s.margin + 1, size=3)
        augment = None
        if self.rotation_deg > 0 or self.scale > 0:
            rot = Rotation.from_rotvec(np.deg2rad(rng.uniform(-self.rotation_deg, self.rotation_deg, 3)))
            augment = rot.as_matrix() * rng.uniform(1 - self.scale, 1 + self.scale)
        item = crop_item(s, self.crop_size, self.spacing, offset=offset, augment=augment)
        if self.bone_contrast is not None:
            item["image"] = torch.from_numpy(self.bone_contrast(item["image"][0].numpy(), self.hu_window, rng))[None]
        if self.fov_cut is not None:
            fov = self.fov_cut.draw(self.crop_size, self.spacing, rng)
            if fov is not None:
                item = with_field_of_view(item, fov)
        if self.mask_input is not None:
            drawn = self.mask_input.draw(item["image"][0].numpy(), item["mask"][0].numpy() > 0.5,
                                         item["fov"][0].numpy() > 0.5, self.spacing, rng)
            item.update({key: torch.from_numpy(value)[None] for key, value in drawn.items()})
        return item


def collate(items: list[dict]) -> dict:
    """Stack images and masks; keep meshes (different vertex counts) and metadata as lists."""
    out: dict = {}
    for key in items[0]:
        values = [it[key] for it in items]
        if key in ("image", "mask", "model_to_world", "scan", "fov", "given_mask", "mask_known"):
            out[key] = torch.stack(values)
        else:
            out[key] = values
    return out
