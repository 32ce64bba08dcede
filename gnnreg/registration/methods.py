"""The one interface every registration method of the evaluation implements.

A method registers the fixed reference (the reference vertebra's crop and its mesh) to a target
vertebra, and one target vertebra to another. Evaluation (:mod:`gnnreg.evaluation.protocol`) only
talks to this interface, so "Ours", NiftyReg, VoxelMorph and WeaklySup are measured by the same
code.

Items are the dicts :func:`data_modules.dataset.crop_item` makes (one vertebra, unbatched):
``image``/``mask`` (1, X, Y, Z) tensors on the crop grid, ``model_to_world`` (4, 4), ground-truth
``verts`` (model frame), ``targets`` (world mm) and ``subregion`` labels. Every coordinate a
method returns is in world millimetres.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gnnreg.mesh import frames
from gnnreg.mesh.voxelize import mesh_to_mask
from gnnreg.registration.interpolator import TransferResult

#: carries points (N, 3) from one image's world frame into another's
PointTransfer = Callable[[np.ndarray], TransferResult]


def mesh_mask_on_crop(item: dict, verts_world: np.ndarray, faces: np.ndarray, crop_size, spacing: float) -> np.ndarray:
    """A mesh carried into ``item`` (world mm) voxelised on the item's crop grid: the predicted
    mask of a method that moves the reference mesh."""
    crop_to_world = item["model_to_world"].double().numpy() @ frames.model_frame(tuple(crop_size), spacing)
    return mesh_to_mask(frames.world_to_voxel(crop_to_world, verts_world), np.asarray(faces), tuple(crop_size))


def affine_transfer(affine: np.ndarray) -> PointTransfer:
    """The transfer of a global map given as a 4x4 matrix (world mm -> world mm); no point is
    outside its domain."""
    affine = np.asarray(affine, dtype=np.float64)

    def transfer(points: np.ndarray) -> TransferResult:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return TransferResult(frames.apply_affine(affine, pts), np.zeros(len(pts), dtype=bool))

    return transfer


@dataclass
class ReferenceToTarget:
    """A method's registration of the reference onto one target vertebra."""

    #: predicted vertebra mask on the target item's crop grid (the warped reference mask, or
    #: for "Ours" the voxelised deformed reference mesh)
    mask: np.ndarray
    #: the reference mesh's vertices carried into the target, world mm (V_ref, 3); with the
    #: reference's labels these are the predicted sub-region vertex sets (Table 2) and surface
    reference_vertices: np.ndarray
    #: carries reference-world points into the target's world frame
    transfer: PointTransfer
    #: optional extra per-vertebra figures (e.g. the CNN's own Dice for "Ours")
    extras: dict | None = None


class RegistrationMethod(ABC):
    """A registration method under evaluation; ``name`` is its row label in the tables."""

    name: str = "method"
    #: which input the method registers from: ``"image only"`` (the CTs; the paper's comparison)
    #: or ``"given masks"`` (the CTs' vertebra masks as well); tables keep the two apart
    track: str = "image only"

    @abstractmethod
    def reference_to_target(self, target: dict) -> ReferenceToTarget:
        """Register the reference to ``target``."""

    @abstractmethod
    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        """Register ``source`` to ``target``: a map from source-world to target-world points."""

    def version(self) -> str:
        """A version string for the run log (e.g. the NiftyReg binaries')."""
        return ""
