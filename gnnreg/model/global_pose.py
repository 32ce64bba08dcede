"""Optional global pose stage (our addition, not in the paper): a 3-D affine or similarity
transform predicted from globally pooled CNN features and applied to the reference mesh in the
model frame (whose origin is the crop centre) before the GNN steps."""

from __future__ import annotations

import torch
from torch import nn

MODES = ("affine", "similarity")
_N_PARAMS = {"affine": 12, "similarity": 7}


def transform_points(affine: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (B, 4, 4) homogeneous transforms to points (B, V, 3)."""
    return points @ affine[:, :3, :3].transpose(1, 2) + affine[:, None, :3, 3]


def _skew(r: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(r[:, 0])
    x, y, z = r.unbind(-1)
    return torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )


def params_to_matrix(params: torch.Tensor, mode: str) -> torch.Tensor:
    """(B, P) parameters -> (B, 4, 4); all-zero parameters give the identity.

    * ``affine`` (P = 12): ``A = I + reshape(p[:9], 3, 3)``, translation ``p[9:12]``.
    * ``similarity`` (P = 7): rotation ``exp(skew(p[:3]))`` (axis-angle), scale ``exp(p[3])``,
      translation ``p[4:7]``.
    """
    if mode not in MODES:
        raise ValueError(f"global pose mode: expected one of {MODES}, got {mode!r}")
    if params.dim() != 2 or params.shape[1] != _N_PARAMS[mode]:
        raise ValueError(f"{mode} parameters: expected (B, {_N_PARAMS[mode]}), got {tuple(params.shape)}")
    batch = params.shape[0]
    eye = torch.eye(3, dtype=params.dtype, device=params.device).expand(batch, 3, 3)
    if mode == "affine":
        linear, translation = eye + params[:, :9].reshape(batch, 3, 3), params[:, 9:12]
    else:
        rotation = torch.linalg.matrix_exp(_skew(params[:, :3]))
        linear, translation = torch.exp(params[:, 3])[:, None, None] * rotation, params[:, 4:7]
    out = torch.zeros(batch, 4, 4, dtype=params.dtype, device=params.device)
    out[:, :3, :3] = linear
    out[:, :3, 3] = translation
    out[:, 3, 3] = 1.0
    return out


class GlobalAffine(nn.Module):
    """Global average pool of a (B, C, D, H, W) feature map -> MLP -> (B, 4, 4) transform.

    The last layer is zero-initialised, so the transform starts as the identity. Translations are
    in model-frame units.
    """

    def __init__(self, in_channels: int, mode: str = "affine", hidden: int = 64):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"global_pose: expected one of {MODES}, got {mode!r}")
        self.mode = mode
        self.mlp = nn.Sequential(
            nn.Linear(int(in_channels), int(hidden)), nn.ReLU(), nn.Linear(int(hidden), _N_PARAMS[mode])
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.dim() != 5:
            raise ValueError(f"GlobalAffine: expected (B, C, D, H, W) features, got {tuple(features.shape)}")
        return params_to_matrix(self.mlp(features.mean(dim=(2, 3, 4))), self.mode)
