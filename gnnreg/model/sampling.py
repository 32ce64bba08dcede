"""Vertex features sampled from the CNN's feature maps along the vertex normals (Eq. 3).

Units: the distances ``alphas`` given to :func:`sample_features` are in **model-frame units**
(see :mod:`gnnreg.mesh.frames`: one unit is ``half_extent_mm`` millimetres). Configs state them
in millimetres; :func:`alphas_to_model` converts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from gnnreg.mesh import frames


def alphas_to_model(alphas_mm: Sequence[float], crop_shape: Sequence[int], spacing_mm: float) -> list[float]:
    """Distances along the normal in mm -> model-frame units for a crop of ``crop_shape`` voxels
    (D, H, W) of isotropic ``spacing_mm``."""
    if spacing_mm <= 0:
        raise ValueError(f"spacing_mm: must be positive, got {spacing_mm}")
    half = frames.half_extent_mm(tuple(int(s) for s in crop_shape), float(spacing_mm))
    return [float(a) / half for a in alphas_mm]


def model_to_norm_for(shape: Sequence[int], like: torch.Tensor) -> torch.Tensor:
    """The model -> normalised map (4, 4) for an image of spatial ``shape`` (D, H, W), as a tensor
    with ``like``'s dtype and device. The voxel spacing cancels in it, so any value does."""
    m = frames.model_to_normalised(tuple(int(s) for s in shape), 1.0)
    return torch.as_tensor(m, dtype=like.dtype, device=like.device)


def sample_features(
    feature_maps: Sequence[torch.Tensor],
    verts_model: torch.Tensor,
    normals: torch.Tensor,
    alphas: Sequence[float],
    model_to_norm: torch.Tensor | np.ndarray,
) -> torch.Tensor:
    """Eq. 3: ``f_CNN,i = concat_{alpha_k} [phi(H, v_i + alpha_k n_i)]``.

    ``phi`` is trilinear interpolation (``grid_sample``, ``align_corners=True``, border padding)
    of every map in ``feature_maps`` (each (B, C_l, D_l, H_l, W_l)); with ``align_corners=True``
    the normalised coordinates address all resolutions alike (-1/+1 = first/last voxel centre).

    Args:
        verts_model: (B, V, 3) vertices in the model frame.
        normals: (B, V, 3) unit vertex normals in the model frame.
        alphas: distances along the normal, model-frame units (see :func:`alphas_to_model`).
        model_to_norm: (4, 4) from :func:`gnnreg.mesh.frames.model_to_normalised`.

    Returns:
        (B, V, K * sum(C_l)) with K = ``len(alphas)``, laid out alpha-major: the block for
        ``alphas[k]`` holds the maps' channels in order.
    """
    if not feature_maps:
        raise ValueError("feature_maps: need at least one feature map")
    if verts_model.dim() != 3 or verts_model.shape[-1] != 3 or normals.shape != verts_model.shape:
        raise ValueError(
            f"verts_model/normals: expected equal shapes (B, V, 3), got {tuple(verts_model.shape)} "
            f"and {tuple(normals.shape)}"
        )
    if len(alphas) == 0:
        raise ValueError("alphas: need at least one distance (use [0.0] for on-surface sampling only)")
    batch = verts_model.shape[0]
    alpha = torch.as_tensor(list(alphas), dtype=verts_model.dtype, device=verts_model.device)
    points = verts_model[:, :, None, :] + alpha[None, None, :, None] * normals[:, :, None, :]  # (B,V,K,3)
    m2n = torch.as_tensor(model_to_norm, dtype=verts_model.dtype, device=verts_model.device)
    grid = frames.to_grid(points, m2n)[:, None]  # (B, 1, V, K, 3) ordered (x, y, z)
    sampled = []
    for fmap in feature_maps:
        if fmap.dim() != 5 or fmap.shape[0] != batch:
            raise ValueError(
                f"feature_maps: expected (B={batch}, C, D, H, W) maps, got shape {tuple(fmap.shape)}"
            )
        sampled.append(trilinear(fmap, grid.to(fmap.dtype)))  # (B, V, K, C)
    feats = torch.cat(sampled, dim=-1)
    return feats.reshape(batch, verts_model.shape[1], -1)


def trilinear(fmap: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``phi`` of Eq. 3: ``grid_sample`` of ``fmap`` (B, C, D, H, W) at ``grid`` (B, 1, V, K, 3)
    (normalised (x, y, z), trilinear, border padding), returned as (B, V, K, C).

    The CPU kernel of 3-D ``grid_sample`` (forward and backward) parallelises over the batch
    only, so a single crop would use one core. On the CPU a batch of one is therefore split into
    one chunk of points per thread, sampled from the map expanded (a view) to that many batch
    entries: every point's value is computed exactly as before, and the gradient of the map is
    the sum of the chunks' (the same terms, summed in another order).
    """
    batch, _, n_verts, n_alpha, _ = grid.shape
    chunks = torch.get_num_threads() if fmap.device.type == "cpu" and batch == 1 else 1
    points = n_verts * n_alpha
    chunks = max(1, min(chunks, points // 256))  # each chunk keeps enough points to pay its way
    if chunks == 1:
        out = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=frames.ALIGN_CORNERS)
        return out[:, :, 0].permute(0, 2, 3, 1)
    per_chunk = -(-points // chunks)
    flat = grid.reshape(points, 3)
    flat = torch.cat([flat, flat.new_zeros(per_chunk * chunks - points, 3)])  # padding points, dropped below
    out = F.grid_sample(
        fmap.expand(chunks, *fmap.shape[1:]), flat.reshape(chunks, 1, per_chunk, 1, 3), mode="bilinear",
        padding_mode="border", align_corners=frames.ALIGN_CORNERS,
    )  # (chunks, C, 1, per_chunk, 1)
    out = out[:, :, 0, :, 0].permute(0, 2, 1).reshape(chunks * per_chunk, -1)[:points]
    return out.reshape(1, n_verts, n_alpha, -1)
