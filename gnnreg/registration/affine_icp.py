"""The classical floor of segmentation-based correspondence, "Affine ICP" (our baseline):
the two vertebrae's surfaces fitted by the trimmed ICP of :func:`gnnreg.mesh.icp.fit_pose`
(rigid -> similarity -> affine), points carried by that affine map alone -- no network, no
deformation. Whatever the GNN's deformation adds must beat it.

It is computed from two kinds of surface:

* ``unet`` -- the U-Net's mask of a trained "Ours" model (image-only, like Ours);
* ``gt`` -- the given label masks (uses the ground truth: an upper bound on what a perfect
  segmentation plus an affine map gives).

Reference -> target fits the reference mesh to the target's surface; pairwise fits the source's
surface to the target's.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from gnnreg.mesh import frames, icp
from gnnreg.model.pose_stage import surface_from_logits
from gnnreg.registration.methods import (
    PointTransfer,
    ReferenceToTarget,
    RegistrationMethod,
    affine_transfer,
    mesh_mask_on_crop,
)

SURFACES = ("unet", "gt")
LABELS = {"unet": "Affine ICP", "gt": "Affine ICP (GT masks)"}


class AffineICPMethod(RegistrationMethod):
    """Affine ICP between surfaces (world mm). ``surface``: ``unet`` (needs ``module``, a trained
    :class:`gnnreg.lightning_module.GNNRegModule` whose U-Net segments each crop) or ``gt``."""

    def __init__(self, reference_verts_world, reference_faces, crop_size, spacing: float, surface: str = "unet",
                 module=None, mode: str = "affine", trim: float = 0.1, name: str | None = None):
        if surface not in SURFACES:
            raise ValueError(f"affine ICP surface: expected one of {SURFACES}, got {surface!r}")
        if surface == "unet" and module is None:
            raise ValueError("affine ICP on the U-Net's masks needs a trained model (a --checkpoint of Ours)")
        self.ref_verts = np.asarray(reference_verts_world, dtype=np.float64)
        self.ref_faces = np.asarray(reference_faces)
        self.crop_size = tuple(int(c) for c in crop_size)
        self.spacing = float(spacing)
        self.surface, self.module, self.mode, self.trim = surface, module, mode, float(trim)
        self.name = name or LABELS[surface]
        self.track = "given masks" if surface == "gt" else "image only"
        self._surfaces: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self.fits: dict[str, icp.PoseFit] = {}

    def target_surface(self, item: dict) -> tuple[np.ndarray, np.ndarray]:
        """(vertices, outward normals) of the item's vertebra surface in world mm."""
        key = (item["case"], item["vertebra"])
        if key not in self._surfaces:
            m2w = item["model_to_world"].double().numpy()
            if self.surface == "gt":
                mesh = trimesh.Trimesh(frames.apply_affine(m2w, item["verts"].double().numpy()),
                                       item["faces"].numpy(), process=False)
                surf = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
            else:
                with torch.inference_mode():
                    x = self.module.network_input(item["image"][None].to(self.module.device))  # image only
                    logits = self.module.network.unet(x)[0]
                found = surface_from_logits(logits[0, 0].float().cpu().numpy(), self.crop_size, self.spacing)
                if found is None:
                    raise ValueError(f"{item['case']} {item['vertebra']}: the U-Net found no vertebra to fit")
                verts = frames.apply_affine(m2w, found[0])
                normals = found[1] @ m2w[:3, :3].T  # model -> world is a similarity: normals rotate
                surf = verts, normals / np.linalg.norm(normals, axis=1, keepdims=True)
            self._surfaces[key] = surf
        return self._surfaces[key]

    def _fit(self, source: np.ndarray, target: dict, label: str) -> np.ndarray:
        verts, normals = self.target_surface(target)
        fit = icp.fit_pose(source, verts, self.mode, target_normals=normals, trim=self.trim)
        self.fits[label] = fit
        return fit.affine

    def reference_to_target(self, target: dict) -> ReferenceToTarget:
        affine = self._fit(self.ref_verts, target, f"reference->{target['case']}")
        moved = frames.apply_affine(affine, self.ref_verts)
        mask = mesh_mask_on_crop(target, moved, self.ref_faces, self.crop_size, self.spacing)
        fit = self.fits[f"reference->{target['case']}"]
        return ReferenceToTarget(mask, moved, affine_transfer(affine),
                                 {"pose_fell_back": float(fit.stage != self.mode)})

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        src_verts, _ = self.target_surface(source)
        return affine_transfer(self._fit(src_verts, target, f"{source['case']}->{target['case']}"))
