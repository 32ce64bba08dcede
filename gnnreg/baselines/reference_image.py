"""The baselines' reference (Sec. 3: "the same ... reference case" as ours): the reference crop
(the moving image) and its mesh's world vertices, sub-region labels and target points. Shared by
the learning-based baselines' LightningModule (:mod:`.module`, which stores it in its checkpoint)
and the evaluation adapters (:mod:`.methods`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from gnnreg.baselines.dense import crop_to_world

__all__ = ["ReferenceImage"]


@dataclass
class ReferenceImage:
    """The fixed moving image of the baselines: the reference crop and its mesh's evaluation data."""

    image: torch.Tensor                  # (1, X, Y, Z)
    mask: torch.Tensor                   # (1, X, Y, Z)
    crop_to_world: np.ndarray            # (4, 4) crop voxel -> world mm
    target_names: list[str] = field(default_factory=list)
    targets_world: np.ndarray | None = None   # (T, 3)
    verts_world: np.ndarray | None = None     # (V, 3) the reference mesh
    faces: np.ndarray | None = None
    subregion: np.ndarray | None = None

    @classmethod
    def from_datamodule(cls, dm) -> ReferenceImage:
        item = dm.reference_item()
        ref = dm.reference_mesh
        names = list(ref.targets) if ref is not None else []
        return cls(item["image"], item["mask"], crop_to_world(item), names,
                   np.stack([ref.targets[n] for n in names]) if names else None,
                   None if ref is None else ref.verts, None if ref is None else ref.faces,
                   None if ref is None else ref.subregion)

    def item(self) -> dict:
        """A crop dict of the reference for :meth:`DenseRegistrationModule.register` (``reference``
        marks it, so the module keeps its pre-alignment onto each named sample)."""
        return {"image": self.image, "mask": self.mask, "crop_to_world": self.crop_to_world, "reference": True}

    def __post_init__(self):
        self.image, self.mask = (torch.as_tensor(v).float().cpu() for v in (self.image, self.mask))
        self.target_names = [str(n) for n in self.target_names]
        self.crop_to_world = _array(self.crop_to_world, np.float64)
        self.targets_world, self.verts_world = (_array(v, np.float64) for v in (self.targets_world, self.verts_world))
        self.faces, self.subregion = (_array(v, np.int64) for v in (self.faces, self.subregion))

    def state(self) -> dict:
        """Tensors, strings and None only, so ``torch.load(weights_only=True)`` reads it."""
        def tensor(v):
            return None if v is None else torch.from_numpy(np.asarray(v))

        return {"image": self.image, "mask": self.mask, "crop_to_world": tensor(self.crop_to_world),
                "target_names": list(self.target_names), "targets_world": tensor(self.targets_world),
                "verts_world": tensor(self.verts_world), "faces": tensor(self.faces),
                "subregion": tensor(self.subregion)}


def _array(value, dtype) -> np.ndarray | None:
    if value is None:
        return None
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=dtype)
