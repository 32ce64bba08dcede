"""Coordinate frames. This module owns every conversion between them.

* **world** -- millimetres in RAS as the NIfTI affine defines (nibabel convention).
* **voxel** -- (i, j, k) indices of an array; a 4x4 ``affine`` maps voxel -> world.
  A prepared crop is stored as a tensor ``(1, D, H, W)`` with ``D, H, W = i, j, k``.
* **model** -- the isotropic frame the network deforms meshes in: crop voxel coordinates
  centred on the crop centre, multiplied by the voxel spacing (mm) and divided by
  ``half_extent_mm`` (half the largest crop extent). Same unit on every axis, so Chamfer and
  edge losses are not distorted by an anisotropic crop, and values lie in about [-1, 1].
* **normalised** -- ``grid_sample`` coordinates in [-1, 1]. The last dimension is ordered
  (x, y, z) = (W, H, D) = (k, j, i), the reverse of the tensor axes. We always use
  ``align_corners=True``: -1 and +1 are the centres of the first and last voxels.
* **LPS** -- 3D Slicer markups; converted only at the file boundary (:func:`ras_to_lps`).
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

ALIGN_CORNERS = True


def apply_affine(affine, points):
    """Apply a 4x4 homogeneous ``affine`` to ``points`` of shape (..., 3): ``points @ A.T + t``.

    NumPy input (or anything array-like) is computed in float64. A torch tensor stays a tensor of
    its own dtype and device; its ``affine`` must then be a tensor of the same dtype. Torch is not
    imported here: this module is loaded before it by the k-d tree's users (:mod:`.kdtree`)."""
    torch_module = sys.modules.get("torch")
    if torch_module is not None and isinstance(points, torch_module.Tensor):
        return points @ affine[:3, :3].T + affine[:3, 3]
    points = np.asarray(points, dtype=np.float64)
    return points @ np.asarray(affine)[:3, :3].T + np.asarray(affine)[:3, 3]


def nearest_voxel(crop_shape: tuple[int, int, int], points_model) -> np.ndarray:
    """(N, 3) integer indices of the crop voxels nearest to model-frame points, clipped into the
    crop (the inverse of :func:`model_frame`, whose scale does not depend on the spacing)."""
    shape = np.asarray(crop_shape, dtype=int)
    vox = np.rint(apply_affine(np.linalg.inv(model_frame(tuple(shape), 1.0)), np.asarray(points_model)))
    return np.clip(vox.astype(int), 0, shape - 1)


def voxel_to_world(affine: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    return apply_affine(affine, ijk)


def world_to_voxel(affine: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return apply_affine(np.linalg.inv(affine), xyz)


def voxel_spacing(affine: np.ndarray) -> np.ndarray:
    """Voxel size (mm) along each array axis: the column norms of the affine's 3x3 part."""
    return np.linalg.norm(np.asarray(affine)[:3, :3], axis=0)


def model_frame(crop_shape: tuple[int, int, int], spacing_mm: float) -> np.ndarray:
    """4x4 affine mapping crop voxel (i, j, k) -> model frame (see module docstring)."""
    shape = np.asarray(crop_shape, dtype=np.float64)
    center = (shape - 1.0) / 2.0
    half_extent = half_extent_mm(crop_shape, spacing_mm)
    scale = spacing_mm / half_extent
    m = np.eye(4)
    m[:3, :3] *= scale
    m[:3, 3] = -center * scale
    return m


def half_extent_mm(crop_shape: tuple[int, int, int], spacing_mm: float) -> float:
    return float(max(crop_shape) - 1) * spacing_mm / 2.0


def model_to_normalised(crop_shape: tuple[int, int, int], spacing_mm: float) -> np.ndarray:
    """4x4 affine mapping model-frame points to ``grid_sample`` coordinates in voxel-axis
    order (i, j, k); flip the last axis (``[..., [2, 1, 0]]``) to get (x, y, z) for
    ``grid_sample`` -- :func:`to_grid` does both."""
    shape = np.asarray(crop_shape, dtype=np.float64)
    vox_to_norm = np.eye(4)
    vox_to_norm[:3, :3] = np.diag(2.0 / (shape - 1.0))
    vox_to_norm[:3, 3] = -1.0
    return vox_to_norm @ np.linalg.inv(model_frame(crop_shape, spacing_mm))


def to_grid(points_model: torch.Tensor, model_to_norm: torch.Tensor) -> torch.Tensor:
    """Model-frame points (..., 3) -> ``grid_sample`` grid (..., 3) ordered (x, y, z)."""
    return apply_affine(model_to_norm, points_model).flip(-1)


def ras_to_lps(points: np.ndarray) -> np.ndarray:
    """RAS <-> LPS (its own inverse): negate x and y."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., :2] *= -1.0
    return out


lps_to_ras = ras_to_lps
