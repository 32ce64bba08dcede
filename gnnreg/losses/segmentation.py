"""Segmentation loss L_seg (appendix "Segmentation Loss")."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bce_segmentation(logits: torch.Tensor, target: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
    """Binary cross entropy between the predicted soft mask and the binary ground truth.

    L_seg = -(1/N) sum_i [Y_gt,i log Y_p,i + (1 - Y_gt,i) log(1 - Y_p,i)] with Y_p = sigmoid(logits),
    averaged over all N voxels (and the batch). Computed from the logits with
    ``binary_cross_entropy_with_logits`` (log-sum-exp form), which stays finite where
    ``sigmoid`` saturates to exactly 0 or 1.

    Args:
        logits: raw network output, any shape, e.g. (B, 1, D, H, W).
        target: ground-truth mask of the same shape, values in {0, 1} (bool, int or float).
        known: optional mask of the same shape, 1 where the ground truth is known (inside the
            scan); the mean is then taken over the known voxels only, so a vertebra cut by the
            field of view is supervised where it was imaged and nowhere else.
    """
    if logits.shape != target.shape:
        raise ValueError(
            f"bce_segmentation: logits shape {tuple(logits.shape)} != target shape {tuple(target.shape)}"
        )
    if not logits.is_floating_point():
        raise ValueError(f"bce_segmentation: logits must be floating point, got {logits.dtype}")
    if known is None:
        return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), reduction="mean")
    if known.shape != logits.shape:
        raise ValueError(f"bce_segmentation: known shape {tuple(known.shape)} != logits shape {tuple(logits.shape)}")
    weight = known.to(logits.dtype)
    per_voxel = F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), reduction="none")
    return (per_voxel * weight).sum() / weight.sum().clamp_min(1.0)
