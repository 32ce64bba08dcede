"""Loss terms of the learning-based registration baselines (VoxelMorph, WeaklySup).

Every function takes batched volumes ``(B, C, X, Y, Z)`` and returns a scalar tensor (mean over the
batch). Label terms compare the warped moving mask with the fixed mask, image terms the warped
moving image with the fixed image, and regularisers act on the displacement field ``(B, 3, X, Y,
Z)`` in voxel units. The definitions follow the reference implementations the paper used:

* :func:`dice_loss` -- ``1 - 2 sum(p t) / (sum p + sum t)`` (soft Dice, DeepReg's ``DiceScore``),
  optionally multi-scale (:func:`multiscale`, Hu et al. 2018 / DeepReg's ``MultiScaleMixin``:
  both labels are smoothed by a Gaussian of each sigma and the losses averaged).
* :func:`bce_loss` -- binary cross-entropy of the warped mask (a probability in [0, 1]).
* :func:`ssd_loss` -- mean squared intensity difference (VoxelMorph's ``MSE``).
* :func:`ncc_loss` -- ``1 - mean(cc)`` with VoxelMorph's local squared correlation
  ``cc = cross^2 / (var_I var_J + eps)`` over a cubic window; the epsilon (and the clamp of the
  variances at 0) keeps it finite and its gradient zero on flat backgrounds, where neurite's NCC
  asserts.
* :func:`bending_energy` -- DeepReg's ``BendingEnergy``: second derivatives by repeated central
  differences, ``mean(u_xx^2 + u_yy^2 + u_zz^2 + 2 (u_xy^2 + u_xz^2 + u_yz^2))`` over voxels and
  components.
* :func:`gradient_smoothness` -- VoxelMorph's ``Grad('l2')``: the mean squared forward difference
  of the field along each axis, averaged over the three axes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

__all__ = ["IMAGE_LOSSES", "LABEL_LOSSES", "SMOOTHNESS", "bce_loss", "bending_energy", "dice_loss",
           "gaussian_smooth", "gradient_smoothness", "multiscale", "ncc_loss", "ssd_loss"]


def _check_volumes(a: torch.Tensor, b: torch.Tensor, name: str) -> None:
    if a.ndim != 5 or a.shape != b.shape:
        raise ValueError(f"{name}: expected two (B, C, X, Y, Z) tensors of one shape, got "
                         f"{tuple(a.shape)} and {tuple(b.shape)}")


def dice_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Soft Dice loss ``1 - (2 sum(p t) + eps) / (sum p + sum t + eps)``, per sample and channel,
    averaged."""
    _check_volumes(pred, target, "dice_loss")
    dims = (2, 3, 4)
    inter = (pred * target).sum(dims)
    denom = pred.sum(dims) + target.sum(dims)
    return (1.0 - (2.0 * inter + eps) / (denom + eps)).mean()


def bce_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Binary cross-entropy ``-mean(t log p + (1 - t) log(1 - p))`` of a probability ``pred``
    (clamped to [eps, 1 - eps]) against a (possibly soft) ``target``."""
    _check_volumes(pred, target, "bce_loss")
    return F.binary_cross_entropy(pred.clamp(eps, 1.0 - eps), target.clamp(0.0, 1.0))


def ssd_loss(warped: torch.Tensor, fixed: torch.Tensor) -> torch.Tensor:
    """Sum-of-squared-differences similarity as a mean: ``mean((I - J)^2)``."""
    _check_volumes(warped, fixed, "ssd_loss")
    return ((warped - fixed) ** 2).mean()


def ncc_loss(warped: torch.Tensor, fixed: torch.Tensor, window: int = 9, eps: float = 1e-5) -> torch.Tensor:
    """Local normalised cross-correlation loss ``1 - mean(cc)`` (VoxelMorph's NCC).

    Over each ``window``^3 neighbourhood (zero padding at the border, ``n = window^3`` voxels)::

        cross = sum(I J) - sum(I) sum(J) / n
        var_I = sum(I^2) - sum(I)^2 / n        (clamped at 0)
        cc    = cross^2 / (var_I var_J + eps)

    On a flat image both variances and ``cross`` vanish, so ``cc = 0`` and the gradient is 0."""
    _check_volumes(warped, fixed, "ncc_loss")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"ncc_loss: window must be a positive odd integer, got {window}")
    channels = warped.shape[1]
    kernel = torch.ones(channels, 1, window, window, window, dtype=warped.dtype, device=warped.device)
    n = float(window**3)

    def box(x):
        return F.conv3d(x, kernel, padding=window // 2, groups=channels)

    i_sum, j_sum = box(warped), box(fixed)
    cross = box(warped * fixed) - i_sum * j_sum / n
    i_var = (box(warped * warped) - i_sum * i_sum / n).clamp_min(0.0)
    j_var = (box(fixed * fixed) - j_sum * j_sum / n).clamp_min(0.0)
    cc = cross * cross / (i_var * j_var + eps)
    return 1.0 - cc.mean()


def gaussian_smooth(volume: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian smoothing of (B, C, X, Y, Z) with ``sigma`` voxels (kernel radius
    ``int(3 sigma)``, normalised to sum 1, zero padding as DeepReg's ``separable_filter``);
    ``sigma = 0`` returns the input."""
    if sigma < 0:
        raise ValueError(f"gaussian_smooth: sigma must be >= 0, got {sigma}")
    if sigma == 0:
        return volume
    tail = max(int(3 * sigma), 1)
    x = torch.arange(-tail, tail + 1, dtype=volume.dtype, device=volume.device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    channels = volume.shape[1]
    out = volume
    for axis in range(3):
        shape = [1, 1, 1]
        shape[axis] = k.numel()
        pad = [0, 0, 0]
        pad[axis] = tail
        out = F.conv3d(out, k.reshape(1, 1, *shape).repeat(channels, 1, 1, 1, 1), padding=tuple(pad),
                       groups=channels)
    return out


def multiscale(loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], scales: Sequence[float]):
    """The multi-scale version of a label loss (Hu et al. 2018): the mean of ``loss`` over both
    labels smoothed by a Gaussian of each sigma in ``scales`` (voxels; 0 = unsmoothed)."""
    scales = [float(s) for s in scales]
    if not scales:
        raise ValueError("multiscale: scales must not be empty (use [0] for a single scale)")

    def wrapped(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return torch.stack([loss(gaussian_smooth(pred, s), gaussian_smooth(target, s))
                            for s in scales]).mean()

    return wrapped


def _central(u: torch.Tensor, axis: int) -> torch.Tensor:
    """Central difference along spatial ``axis`` (0..2 of X, Y, Z), interior only on every axis."""
    inner = [slice(1, -1)] * 3
    plus, minus = list(inner), list(inner)
    plus[axis], minus[axis] = slice(2, None), slice(None, -2)
    return (u[(..., *plus)] - u[(..., *minus)]) / 2.0


def bending_energy(displacement: torch.Tensor) -> torch.Tensor:
    """DeepReg's bending energy of a field (B, 3, X, Y, Z) (see the module docstring); needs at
    least 5 voxels per axis."""
    if displacement.ndim != 5 or min(displacement.shape[2:]) < 5:
        raise ValueError(f"bending_energy: expected (B, 3, X, Y, Z) with every axis >= 5, "
                         f"got {tuple(displacement.shape)}")
    first = [_central(displacement, a) for a in range(3)]
    energy = 0.0
    for a in range(3):
        for b in range(a, 3):
            second = _central(first[a], b)
            energy = energy + (1.0 if a == b else 2.0) * second**2
    return energy.mean()


def gradient_smoothness(displacement: torch.Tensor) -> torch.Tensor:
    """VoxelMorph's ``Grad('l2')``: ``(mean(du/dx^2) + mean(du/dy^2) + mean(du/dz^2)) / 3`` with
    forward differences."""
    if displacement.ndim != 5:
        raise ValueError(f"gradient_smoothness: expected (B, 3, X, Y, Z), got {tuple(displacement.shape)}")
    terms = [torch.diff(displacement, dim=d).pow(2).mean() for d in (2, 3, 4)]
    return sum(terms) / 3.0


LABEL_LOSSES = {"bce": bce_loss, "dice": dice_loss}
IMAGE_LOSSES = {"ssd": ssd_loss, "ncc": ncc_loss}
SMOOTHNESS = {"bending": bending_energy, "gradient": gradient_smoothness}
