"""Affine pre-alignment of two crops by NiftyReg's ``reg_aladin`` (Modat et al. 2014), the step the
learning baselines' own pipelines put before the network.

VoxelMorph (Balakrishnan et al. 2019, Sec. IV-A) registers images that are "affinely aligned as a
preprocessing step" (FreeSurfer's affine there); Hu et al. (2018, MedIA) put a global (affine)
network before the local one. Both dense baselines here can take ``reg_aladin``'s affine instead
(``pre_align: affine`` in :class:`gnnreg.baselines.module.DenseRegistrationModule`): image-only,
at training and inference alike, so the networks still need only the two CT crops.

Frames: NiftyReg registers in world space, so both crops are written in their *centred* frames
(:func:`write_centred`: world mm shifted so the crop centre, the vertebra's centre, is the origin)
and ``reg_aladin``'s matrix ``A`` (fixed world -> moving world in those frames, "Affine * Reference
= Floating") is returned in the real world frames:

    A_w = T(c_moving) A T(-c_fixed)

A world affine does not depend on where a crop is cut, so one ``A_w`` per (reference, sample)
serves every randomly shifted training crop of that sample. :class:`AffineCache` keeps the
affines by the crops' content, on disk next to the prepared data, so the seven learning baselines
of one dataset (and their evaluations) run ``reg_aladin`` once per pair between them.
:func:`voxel_map` turns an affine into the fixed-crop voxel -> moving-crop voxel map ``V`` that
:func:`gnnreg.baselines.dense.warp` and :class:`gnnreg.baselines.dense.DenseField` compose with the
network's displacement.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from gnnreg.atomic import atomic_write
from gnnreg.baselines import niftyreg as nr
from gnnreg.baselines.dense import item_crop_to_world
from gnnreg.mesh.frames import voxel_to_world

__all__ = ["AffineCache", "aladin_affine", "crop_centre", "voxel_map", "write_centred"]


def crop_centre(item: dict) -> np.ndarray:
    """World position of the crop's centre (the vertebral centre the crop was cut around)."""
    shape = np.asarray(item["image"].shape[1:], dtype=np.float64)
    return voxel_to_world(item_crop_to_world(item), (shape - 1) / 2)


def write_centred(item: dict, path: Path) -> Path:
    """The crop as NIfTI in its *centred* frame: world mm translated so the crop centre is the origin.

    Crops of different patients lie anywhere in their scanners' world frames; NiftyReg registers in
    world space, so without this shared origin it would start from non-overlapping images. Every
    crop is centred on its vertebra, so this is the same centre alignment the networks see; points
    are moved into and out of the centred frames by :func:`crop_centre`."""
    from data_modules.io import save_nifti

    affine = item_crop_to_world(item).copy()
    affine[:3, 3] -= crop_centre(item)
    return save_nifti(np.asarray(item["image"][0], dtype=np.float32), affine, path)


def _translation(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = t
    return out


def aladin_affine(fixed: dict, moving: dict, args: Sequence[str] = (), threads: int = 1,
                  workdir: str | Path | None = None) -> np.ndarray:
    """``reg_aladin -ref fixed -flo moving [args]`` on the two crop dicts (``image`` (1, X, Y, Z)
    and ``model_to_world`` or ``crop_to_world``): the 4x4 world map fixed mm -> moving mm.

    Runs in a temporary folder (inside ``workdir`` when given) that is removed afterwards; raises
    :class:`gnnreg.baselines.niftyreg.NiftyRegNotFound` without the binaries and
    :class:`gnnreg.baselines.niftyreg.NiftyRegError` (with the command and its output) when
    ``reg_aladin`` fails."""
    binary = nr.find_binaries()["reg_aladin"]
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="aladin-", dir=workdir) as name:
        tmp = Path(name)
        f, m = write_centred(fixed, tmp / "fixed.nii.gz"), write_centred(moving, tmp / "moving.nii.gz")
        out = tmp / "affine.txt"
        nr._run([binary, "-ref", f, "-flo", m, "-aff", out, "-res", tmp / "warped.nii.gz", "-omp", str(int(threads)),
                 "-voff", *[str(a) for a in args]], tmp, int(threads), expect=[out])
        matrix = np.loadtxt(out)
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise nr.NiftyRegError([str(binary)], 0, "", "", f"wrote an unreadable affine {matrix.tolist()}")
    return _translation(crop_centre(moving)) @ matrix @ _translation(-crop_centre(fixed))


def voxel_map(world_affine: np.ndarray, fixed_to_world: np.ndarray, moving_to_world: np.ndarray) -> np.ndarray:
    """``V = M_moving^-1 A_w M_fixed``: fixed-crop voxel -> moving-crop voxel through the world map
    ``A_w`` (fixed mm -> moving mm)."""
    return np.linalg.inv(np.asarray(moving_to_world, np.float64)) @ np.asarray(world_affine, np.float64) \
        @ np.asarray(fixed_to_world, np.float64)


class AffineCache:
    """:func:`aladin_affine` results keyed by both crops' content (image voxels and voxel -> world
    affine), the flags and the NiftyReg version: in memory, and in ``folder`` (one text file per
    pair, written atomically) when given."""

    def __init__(self, folder: str | Path | None = None):
        self.folder = None if folder is None else Path(folder)
        self._memory: dict[str, np.ndarray] = {}
        self._version: str | None = None
        #: reg_aladin runs this cache made (the rest came from memory or disk)
        self.runs = 0

    def key(self, fixed: dict, moving: dict, args: Sequence[str]) -> str:
        if self._version is None:
            self._version = nr.niftyreg_version()
        h = hashlib.sha1(f"reg_aladin {self._version} {' '.join(map(str, args))}".encode())
        for crop in (fixed, moving):
            h.update(torch.as_tensor(crop["image"]).detach().float().cpu().contiguous().numpy().tobytes())
            h.update(np.ascontiguousarray(item_crop_to_world(crop), dtype=np.float64).tobytes())
        return h.hexdigest()

    def get(self, fixed: dict, moving: dict, args: Sequence[str] = (), threads: int = 1) -> np.ndarray:
        """The world map fixed mm -> moving mm, from memory, disk or a new ``reg_aladin`` run."""
        args = [str(a) for a in args]
        key = self.key(fixed, moving, args)
        if key in self._memory:
            return self._memory[key]
        path = None if self.folder is None else self.folder / f"{key}.txt"
        if path is not None and path.is_file():
            affine = np.loadtxt(path)
        else:
            affine = aladin_affine(fixed, moving, args=args, threads=threads)
            self.runs += 1
            if path is not None:
                with atomic_write(path) as tmp:
                    np.savetxt(tmp, affine)
        self._memory[key] = affine
        return affine
