"""The baselines behind the evaluation's one interface (:class:`RegistrationMethod`).

Both adapters register the reference crop (moving) onto the target crop (fixed), so the warped
reference mask lands on the target grid directly, and carry reference points into the target by
inverting the fixed -> moving map (a fixed-point iteration for the networks' fields, Newton's
method for NiftyReg's); pairwise registration puts the *source* on the fixed side instead, so its
points reach the target by sampling the map, with no inversion:

=====================  ==========================  =============================================
call                   fixed / moving              points
=====================  ==========================  =============================================
reference_to_target    target / reference          reference -> target: inverse of T
pairwise(src, tgt)     source / target             source -> target: T sampled
=====================  ==========================  =============================================

Points are in world mm throughout; ``outside_hull`` flags points that left the fixed grid (the
displacement is extended by its border value there) or whose inversion failed.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Literal

import nibabel as nib
import numpy as np

from gnnreg.baselines import niftyreg as nr
from gnnreg.baselines.prealign import crop_centre, write_centred
from gnnreg.baselines.reference_image import ReferenceImage
from gnnreg.registration.interpolator import TransferResult
from gnnreg.registration.methods import PointTransfer, ReferenceToTarget, RegistrationMethod

__all__ = ["DenseFieldMethod", "NiftyRegMethod"]


class DenseFieldMethod(RegistrationMethod):
    """A trained :class:`~gnnreg.baselines.module.DenseRegistrationModule` (VoxelMorph or WeaklySup;
    its reference crop and mesh come from its checkpoint). ``name`` defaults to the loss variant's
    label, e.g. ``"VoxelMorph-BCE-SSD"``."""

    def __init__(self, module, name: str | None = None):
        if module.reference is None:
            raise ValueError(f"DenseFieldMethod: {type(module).__name__} has no reference image; load it "
                             "from a checkpoint or set it up with a DataModule first")
        if module.reference.verts_world is None:
            raise ValueError("DenseFieldMethod: the module's reference has no mesh vertices")
        self.module = module.eval()
        self.reference = module.reference
        self.name = name or module.variant_name

    def reference_to_target(self, target: dict) -> ReferenceToTarget:
        start = time.perf_counter()
        field = self.module.register(self.reference.item(), target)
        seconds = time.perf_counter() - start
        mask = field.warp(self.reference.mask, mode="bilinear")[0].numpy() > 0.5
        verts = field.moving_to_fixed(self.reference.verts_world).points
        return ReferenceToTarget(mask, verts, field.moving_to_fixed, {"seconds": seconds})

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        return self.module.register(moving=target, fixed=source).fixed_to_moving


class NiftyRegMethod(RegistrationMethod):
    """NiftyReg ``reg_f3d`` (:func:`gnnreg.baselines.niftyreg.register_f3d`) on the crops.

    Each call writes the two crops as NIfTI (their crop voxel -> world affines as sform and qform)
    into a temporary folder inside ``workdir`` (the system's temporary folder by default), runs
    ``reg_f3d`` with ``similarity`` (``"ssd"`` as in the paper, or ``"nmi"``), ``bending_energy``,
    an optional ``reg_aladin`` affine initialisation and ``threads`` OpenMP threads, and keeps only
    the dense deformation field in memory. The reference mask is resampled nearest-neighbour onto
    the target grid (``reg_resample -inter 0``). ``reference=None`` makes a pairwise-only method
    (its :meth:`reference_to_target` refuses), e.g. for pairs outside any data module.
    """

    def __init__(self, reference: ReferenceImage | None, similarity: Literal["ssd", "nmi"] = "ssd",
                 bending_energy: float = 0.001, affine_init: bool = False, threads: int = 1,
                 workdir: str | Path | None = None, extra_args: tuple[str, ...] = (), name: str | None = None):
        if similarity not in ("ssd", "nmi"):
            raise ValueError(f"NiftyRegMethod: similarity must be 'ssd' or 'nmi', got {similarity!r}")
        if reference is not None and reference.verts_world is None:
            raise ValueError("NiftyRegMethod: the reference has no mesh vertices")
        self.reference = reference
        self.similarity = similarity
        self.bending_energy = float(bending_energy)
        self.affine_init = bool(affine_init)
        self.threads = int(threads)
        self.workdir = None if workdir is None else Path(workdir)
        self.extra_args = tuple(str(a) for a in extra_args)
        self.name = name or f"NiftyReg-{similarity.upper()}"

    @classmethod
    def from_datamodule(cls, dm, **kwargs) -> NiftyRegMethod:
        """The reference crop and mesh of a set-up :class:`data_modules.VertebraDataModule`."""
        return cls(ReferenceImage.from_datamodule(dm), **kwargs)

    def version(self) -> str:
        return nr.niftyreg_version()

    def _register(self, fixed: dict, moving: dict, tmp: Path) -> nr.F3DResult:
        paths = [write_centred(item, tmp / f"{role}.nii.gz") for item, role in ((fixed, "fixed"), (moving, "moving"))]
        return nr.register_f3d(paths[0], paths[1], tmp, similarity=self.similarity,
                               bending_energy=self.bending_energy, affine_init=self.affine_init,
                               threads=self.threads, extra_args=self.extra_args)

    def _tempdir(self) -> tempfile.TemporaryDirectory:
        if self.workdir is not None:
            self.workdir.mkdir(parents=True, exist_ok=True)
        return tempfile.TemporaryDirectory(prefix="niftyreg-", dir=self.workdir)

    def reference_to_target(self, target: dict) -> ReferenceToTarget:
        ref = self.reference
        if ref is None:
            raise ValueError(f"{self.name}: built without a reference (pairwise only)")
        with self._tempdir() as name:
            tmp = Path(name)
            result = self._register(target, ref.item(), tmp)
            ref_mask = write_centred({"image": ref.mask, "crop_to_world": ref.crop_to_world},
                                     tmp / "reference_mask.nii.gz")
            warped = nr.resample(result.fixed, ref_mask, result.cpp, tmp / "warped_mask.nii.gz", "nearest",
                                 threads=self.threads)
            mask = np.asarray(nib.load(warped).dataobj) > 0.5
            field = nr.DeformationField.load(result.deformation)
        c_ref, c_tgt = crop_centre(ref.item()), crop_centre(target)

        def transfer(points) -> TransferResult:
            moved = _moving_to_fixed(field, _as_points(points) - c_ref)
            return TransferResult(moved.points + c_tgt, moved.outside_hull)

        return ReferenceToTarget(mask, transfer(ref.verts_world).points, transfer, {"seconds": result.seconds})

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        with self._tempdir() as name:
            field = nr.DeformationField.load(self._register(source, target, Path(name)).deformation)
        c_src, c_tgt = crop_centre(source), crop_centre(target)

        def transfer(points) -> TransferResult:
            moved = _fixed_to_moving(field, _as_points(points) - c_src)
            return TransferResult(moved.points + c_tgt, moved.outside_hull)

        return transfer


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p[None] if p.shape == (3,) else p


def _fixed_to_moving(field: nr.DeformationField, points) -> TransferResult:
    """T sampled at fixed-image points; beyond the grid T's border displacement, flagged."""
    p = _as_points(points)
    clamped = field.clamp(p)
    outside = np.abs(clamped - p).max(axis=1) > 1e-6
    return TransferResult(field.sample(clamped) + (p - clamped), outside)


def _moving_to_fixed(field: nr.DeformationField, points) -> TransferResult:
    """T^-1 by Newton's method; where it fails (the solution leaves the fixed grid) the first-order
    inverse ``p - (T(p) - p)`` with T's border displacement, flagged."""
    p = _as_points(points)
    x = nr.map_points_moving_to_fixed(field, p)
    failed = ~np.isfinite(x).all(axis=1)
    if failed.any():
        approx = _fixed_to_moving(field, p[failed]).points
        x[failed] = p[failed] - (approx - p[failed])
    return TransferResult(x, failed)
