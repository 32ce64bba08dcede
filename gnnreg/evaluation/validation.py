"""The metrics a training run logs on its validation and test splits: per vertebra the Dice of the
U-Net's mask, the ASSD between the deformed reference mesh and the ground-truth mesh (mm), and the
mean TRE-reference of the sub-region target points (mm), as the paper measures them (Sec. 4)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from gnnreg.evaluation.metrics import dice, point_set_assd
from gnnreg.mesh.frames import apply_affine

__all__ = ["to_world", "validation_rows"]


def to_world(model_to_world: torch.Tensor, verts: torch.Tensor) -> np.ndarray:
    """Model-frame vertices (V, 3) as world mm, in float64."""
    return apply_affine(model_to_world.detach().double().cpu().numpy(), verts.detach().double().cpu().numpy())


def validation_rows(out: dict, batch: dict, reference, phi, landmarks: Callable[[], tuple]) -> list[dict]:
    """One row per vertebra of ``batch``: ``dice``, ``assd`` and, when the reference and the batch
    have target points, ``tre_reference``. ``out`` is the model's output for ``batch["image"]``;
    ``landmarks()`` gives (the world vertices that carry the reference's points, their ``phi``
    basis), asked for only when a TRE is measured."""
    rows = []
    for b in range(batch["image"].shape[0]):
        pred_mask = (out["seg_logits"][b, 0] > 0).cpu().numpy()
        m2w = batch["model_to_world"][b]
        pred_world = to_world(m2w, out["meshes"][-1][b])
        gt_world = to_world(m2w, batch["verts"][b])
        row = {"case": batch["case"][b], "vertebra": batch["vertebra"][b],
               "dice": dice(pred_mask, batch["mask"][b, 0].cpu().numpy() > 0.5),
               "assd": point_set_assd(pred_world, gt_world)}
        if reference.targets_world is not None and "targets" in batch:
            src, basis = landmarks()
            moved = phi(src, pred_world, basis, faces=reference.faces.cpu().numpy())(reference.targets_world).points
            names = batch["target_names"][b]
            truth = batch["targets"][b].numpy()
            errors = [np.linalg.norm(moved[reference.target_names.index(n)] - truth[i])
                      for i, n in enumerate(names) if n in reference.target_names]
            row["tre_reference"] = float(np.mean(errors))
        rows.append(row)
    return rows
