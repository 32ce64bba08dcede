"""What the network sees: the CT crop alone (the paper), or the CT crop beside a given vertebra mask.

Input modes (``input_mode`` of :class:`gnnreg.model.CNNGNN`, stored in every checkpoint):

* ``"image"`` -- one channel, the normalised CT crop (the paper's network, unchanged).
* ``"image+mask"`` -- four channels: the CT crop, its *field of view* (1 where the scan holds the
  voxel, 0 outside it or where no CT is given), the given vertebra mask, and the mask's *known*
  channel (1 where a mask was given and covers the voxel, 0 elsewhere).

Evidence that is absent is never encoded as "background": a voxel outside the scan, or a crop
for which no mask was given, has 0 in the corresponding known channel, so the network can tell
"no bone here" from "nothing is known here". One checkpoint therefore serves three cases:
image only (mask channels zero, as with ``--center``), image and mask (a label map is given),
and mask only (no CT: image and field-of-view channels zero).
"""

from __future__ import annotations

import torch

#: the accepted ``input_mode`` values
INPUT_MODES = ("image", "image+mask")
#: channel order of the ``"image+mask"`` input
CHANNELS = ("image", "fov", "mask", "mask_known")


def input_channels(mode: str) -> int:
    """Number of U-Net input channels of an input mode."""
    check_mode(mode)
    return 1 if mode == "image" else len(CHANNELS)


def check_mode(mode: str) -> str:
    if mode not in INPUT_MODES:
        raise ValueError(f"input_mode: expected one of {INPUT_MODES}, got {mode!r}")
    return mode


def uses_mask(mode: str) -> bool:
    """Whether a model of this input mode can take a given vertebra mask."""
    return check_mode(mode) != "image"


def assemble(mode: str, image: torch.Tensor | None, fov: torch.Tensor | None = None,
             mask: torch.Tensor | None = None, mask_known: torch.Tensor | None = None) -> torch.Tensor:
    """The network input (B, C, D, H, W) of ``mode`` from its parts, each (B, 1, D, H, W) or ``None``.

    ``image`` ``None`` means no CT (mask only); ``fov`` ``None`` means the whole crop lies in the
    scan (when there is an image); ``mask`` ``None`` means no mask was given; ``mask_known``
    ``None`` with a mask means it is known wherever the scan is (``fov``) -- or everywhere when
    there is no CT. For ``"image"`` the mask parts are ignored and the image is returned as is.
    """
    check_mode(mode)
    if mode == "image":
        if image is None:
            raise ValueError("input_mode 'image': this model needs the CT crop (it cannot take a mask alone)")
        return image
    ref = next(t for t in (image, mask, fov) if t is not None)
    zeros = torch.zeros_like(ref, dtype=torch.float32)
    has_image = image is not None
    if not has_image:
        image, fov = zeros, zeros
    elif fov is None:
        fov = torch.ones_like(zeros)
    if mask is None:
        mask, mask_known = zeros, zeros
    elif mask_known is None:
        mask_known = fov if has_image else torch.ones_like(zeros)
    known = mask_known.to(zeros.dtype)
    return torch.cat([image.to(zeros.dtype), fov.to(zeros.dtype), mask.to(zeros.dtype) * known, known], dim=1)


def given_mask(mode: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The given mask and its known channel (B, 1, D, H, W) of an assembled input, or ``None``
    for a mode without them."""
    if check_mode(mode) == "image":
        return None
    i = CHANNELS.index("mask")
    return x[:, i:i + 1], x[:, i + 1:i + 2]
