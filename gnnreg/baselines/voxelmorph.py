"""VoxelMorph (Balakrishnan et al. 2019) as a weakly-supervised baseline.

The network is MONAI's re-implementation (:class:`monai.networks.nets.VoxelMorphUNet`: the
official U-Net with max-pooling, nearest-neighbour up-sampling, LeakyReLU(0.2), no normalisation,
and two full-resolution convolutions before the 3-channel output) followed, when
``integration_steps > 0``, by scaling and squaring of the predicted stationary velocity field
(:class:`monai.networks.blocks.DVF2DDF`, the official ``VecInt``). The official ``voxelmorph``
0.3.4 package imports ``six`` (through neurite) and ``pystrum`` at module level, which this
project's environment does not install, so it is not used; its losses are deprecated stubs anyway
(ours are in :mod:`gnnreg.baselines.losses`).

``channels`` lists (down, up) channel pairs per level as MONAI does; the default
``(16, 32, 32, 32, 32, 32)`` is MONAI's match of the paper's network, with
``len(channels) // 2`` poolings, so crop sides must be multiples of ``2 ** (len(channels) // 2)``
(8 by default): the cpu crop 48x48x32 and the paper's 192x192x128 both are; other sizes are padded
(:class:`gnnreg.baselines.module.DenseRegistrationModule`). As in the official code the output
convolution starts near zero (weights ~ N(0, 1e-5), bias 0), so training starts at the identity.
The other convolutions are initialised as in the original (TensorFlow/Keras) VoxelMorph,
``kernel_initializer='he_normal'`` in its ``_conv_block`` (``init="keras"``, the default), or with
torch's default as MONAI and VoxelMorph's PyTorch port leave them (``init="torch"``). Torch's
default (variance 1/(3 fan_in) per layer, a sixth of what LeakyReLU keeps) leaves the first layers'
gradients near Adam's epsilon at the start, so only the output layer learns at first; ``keras``
trains from the first steps.

The paper's variants (appendix tables) are configs: VoxelMorph-BCE-SSD (the main tables),
-Dice, -Dice-SSD, -Dice-NCC (``configs/baselines/voxelmorph_*.yaml``).
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import nn

from gnnreg.baselines.module import DenseRegistrationModule

__all__ = ["VoxelMorphModule", "he_normal_"]

#: std of a unit normal truncated at +-2 (Keras divides by it so the truncated draw has the set std)
_TRUNCATED_STD = 0.87962566103423978


def he_normal_(conv: nn.Conv3d) -> None:
    """Keras' ``he_normal`` in place: weights from a normal of std ``sqrt(2 / fan_in)`` truncated
    at two standard deviations (Keras' ``VarianceScaling(2, 'fan_in', 'truncated_normal')``), bias 0
    (Keras' default ``bias_initializer='zeros'``)."""
    fan_in = conv.weight[0].numel()
    std = (2.0 / fan_in) ** 0.5 / _TRUNCATED_STD
    nn.init.trunc_normal_(conv.weight, 0.0, std, -2.0 * std, 2.0 * std)
    if conv.bias is not None:
        nn.init.zeros_(conv.bias)


class VoxelMorphModule(DenseRegistrationModule):
    """VoxelMorph trained moving = reference crop, fixed = each training crop.

    Network: ``channels``, ``unet_out_channels``, ``final_conv_channels`` (MONAI
    ``VoxelMorphUNet``), ``integration_steps`` (0 = a plain displacement, 7 = the official
    diffeomorphic default), ``integration_downsize`` (VoxelMorph's ``int_downsize``, 2 in the
    official code: the velocity is integrated at 1/k resolution; 1 integrates at full resolution),
    ``init`` (``keras``: He-normal convolutions as the original VoxelMorph; ``torch``: torch's
    default). Loss: see :class:`DenseRegistrationModule` (defaults: BCE label term +
    SSD image term + VoxelMorph's gradient smoothness, lambda 0.01 -- the paper's VoxelMorph-BCE-SSD).
    """

    method_name = "VoxelMorph"

    def __init__(
        self,
        channels: list[int] = (16, 32, 32, 32, 32, 32),
        unet_out_channels: int = 32,
        final_conv_channels: list[int] = (16, 16),
        integration_steps: int = 7,
        integration_downsize: int = 1,
        image_loss: str = "ssd",
        init: str = "keras",
        **kwargs,
    ):
        super().__init__(image_loss=image_loss, **kwargs)
        from monai.networks.blocks.warp import DVF2DDF
        from monai.networks.nets import VoxelMorphUNet

        channels = [int(c) for c in channels]
        if len(channels) < 2 or len(channels) % 2:
            raise ValueError(f"VoxelMorphModule: channels must hold (down, up) pairs, got {channels}")
        if init not in ("keras", "torch"):
            raise ValueError(f"VoxelMorphModule: init must be 'keras' or 'torch', got {init!r}")
        if integration_downsize < 1:
            raise ValueError(f"VoxelMorphModule: integration_downsize must be >= 1, got {integration_downsize}")
        if integration_steps < 0:
            raise ValueError(f"VoxelMorphModule: integration_steps must be >= 0, got {integration_steps}")
        self.size_multiple = 2 ** (len(channels) // 2)
        self.network = VoxelMorphUNet(spatial_dims=3, in_channels=2, unet_out_channels=int(unet_out_channels),
                                      channels=channels, final_conv_channels=[int(c) for c in final_conv_channels])
        out = self.network.net[-1].final_conv_out.conv
        if init == "keras":
            for conv in self.network.modules():
                if isinstance(conv, nn.Conv3d) and conv is not out:
                    he_normal_(conv)
        nn.init.normal_(out.weight, 0.0, 1e-5)
        nn.init.zeros_(out.bias)
        self.integrate = None
        if integration_steps > 0:
            with warnings.catch_warnings():  # "Using PyTorch native grid_sample": expected on CPU
                warnings.simplefilter("ignore", UserWarning)
                self.integrate = DVF2DDF(num_steps=int(integration_steps), mode="bilinear", padding_mode="zeros")

    def to_displacement(self, output: torch.Tensor) -> torch.Tensor:
        if self.integrate is None:
            return output
        k = int(self.hparams.integration_downsize)
        if k == 1:
            return self.integrate(output)
        # VoxelMorph's int_downsize (ResizeTransform): the velocity resized by 1/k (and its values
        # scaled by 1/k) is integrated at the coarse grid, the result resized back and scaled by k
        shape = output.shape[2:]
        coarse = [max(n // k, 1) for n in shape]
        v = F.interpolate(output, size=coarse, mode="trilinear", align_corners=True) / k
        return F.interpolate(self.integrate(v) * k, size=shape, mode="trilinear", align_corners=True)
