"""WeaklySup: label-driven weakly-supervised registration (Hu et al. 2018), as in DeepReg.

The network is MONAI's LocalNet (:class:`monai.networks.nets.LocalNet`, adapted from DeepReg): an
encoder with a 7^3 first kernel and residual blocks, additive up-sampling in the decoder, and
displacement heads at ``extract_levels`` that are up-sampled and summed into one dense
displacement field (voxels) -- Hu et al.'s "local net" predicting a DDF directly (no integration).
Training is label-driven: the multi-scale label loss of DeepReg (Gaussian-smoothed labels at
``label_scales`` voxels, averaged) on the warped reference mask, regularised by bending energy.
The paper's variants: WeaklySup-BCE (its main tables), -Dice and -BCE-SSD
(``configs/baselines/weaklysup_*.yaml``).

Crop sides must be multiples of ``2 ** max(extract_levels)`` (8 by default); other sizes are
padded (:class:`gnnreg.baselines.module.DenseRegistrationModule`).
"""

from __future__ import annotations

from gnnreg.baselines.module import DenseRegistrationModule

__all__ = ["WeaklySupModule"]


class WeaklySupModule(DenseRegistrationModule):
    """WeaklySup trained moving = reference crop, fixed = each training crop.

    Network: ``num_channel_initial``, ``extract_levels``, ``out_kernel_initializer`` (MONAI
    ``LocalNet``; ``"zeros"`` -- our default -- starts training at the identity, while MONAI's
    default ``"kaiming_uniform"`` starts from random displacements of several voxels).

    Loss: see :class:`DenseRegistrationModule` (defaults: multi-scale BCE with Hu et al.'s scales
    0..32 voxels, no image term, bending energy weighted 0.5 as in DeepReg's demos).
    """

    method_name = "WeaklySup"

    def __init__(
        self,
        num_channel_initial: int = 32,
        extract_levels: list[int] = (0, 1, 2, 3),
        out_kernel_initializer: str = "zeros",
        smoothness: str = "bending",
        lambda_smooth: float = 0.5,
        label_scales: list[float] = (0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
        **kwargs,
    ):
        super().__init__(smoothness=smoothness, lambda_smooth=lambda_smooth, label_scales=label_scales, **kwargs)
        from monai.networks.nets import LocalNet

        levels = tuple(int(level) for level in extract_levels)
        if not levels or min(levels) < 0:
            raise ValueError(f"WeaklySupModule: extract_levels must be non-negative levels, got {extract_levels}")
        if out_kernel_initializer not in ("kaiming_uniform", "zeros"):
            raise ValueError("WeaklySupModule: out_kernel_initializer must be 'kaiming_uniform' or 'zeros', "
                             f"got {out_kernel_initializer!r}")
        self.size_multiple = 2 ** max(levels)
        self.network = LocalNet(spatial_dims=3, in_channels=2, num_channel_initial=int(num_channel_initial),
                                extract_levels=levels, out_kernel_initializer=out_kernel_initializer,
                                out_activation=None, out_channels=3)
