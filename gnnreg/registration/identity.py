"""The "no registration" floor: the reference placed at the target's vertebra centre.

Every crop is centred on its vertebra's centroid, so the undeformed reference mesh in the model
frame lands on the target's centre: this is the reference -> target map before any learning (the
network at initialisation, whose displacement head is zero), and pairwise it is the alignment of the
two vertebra centres alone. Any method worth reporting must beat it."""

from __future__ import annotations

import numpy as np

from gnnreg.mesh import frames
from gnnreg.registration.methods import (
    PointTransfer,
    ReferenceToTarget,
    RegistrationMethod,
    affine_transfer,
    mesh_mask_on_crop,
)


def _translation(delta: np.ndarray) -> PointTransfer:
    shift = np.eye(4)
    shift[:3, 3] = delta
    return affine_transfer(shift)


def crop_centre_world(item: dict) -> np.ndarray:
    return frames.apply_affine(item["model_to_world"].double().numpy(), np.zeros(3))


class CentreAlignment(RegistrationMethod):
    """Translation that maps one crop centre (vertebral centroid) onto the other."""

    def __init__(self, reference_verts_world, reference_faces, reference_crop_to_world, crop_size, spacing: float,
                 name: str = "Centre alignment"):
        self.verts = np.asarray(reference_verts_world, dtype=np.float64)
        self.faces = np.asarray(reference_faces)
        self.crop_size = tuple(int(c) for c in crop_size)
        self.spacing = float(spacing)
        self.ref_centre = frames.apply_affine(np.asarray(reference_crop_to_world), (np.asarray(self.crop_size) - 1) / 2)
        self.name = name

    def reference_to_target(self, target: dict) -> ReferenceToTarget:
        delta = crop_centre_world(target) - self.ref_centre
        moved = self.verts + delta
        mask = mesh_mask_on_crop(target, moved, self.faces, self.crop_size, self.spacing)
        return ReferenceToTarget(mask, moved, _translation(delta))

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        return _translation(crop_centre_world(target) - crop_centre_world(source))
