"""The CNN module: a 3-D residual U-Net (Vox2Cortex's voxel encoder/decoder).

It predicts the vertebra segmentation logits and exposes its feature maps so that the GNN can
sample them at the mesh vertices (Eq. 3). Vox2Cortex (Bongratz et al., CVPR 2022) used encoder
channels 16-32-64-128-256; any depth >= 2 works here, and so does any input size: each strided
convolution gives ``ceil(n / 2)`` voxels and every up-sampled map is cropped (or padded) to its
skip connection's size.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

NORMS = ("instance", "batch", "none")

#: the U-Net's arithmetic: float32, bfloat16 autocast, or bfloat16 where the device does it natively
PRECISIONS = ("32", "bf16", "auto")
#: the memory layout of the U-Net's convolution weights and activations
MEMORY_FORMATS = {"contiguous": torch.contiguous_format, "channels_last": torch.channels_last_3d}


@functools.cache
def _cpu_has_bf16() -> bool:
    try:  # oneDNN's own test for native bfloat16 (AVX512-BF16 / AMX); a private function
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The dtype the U-Net's convolutions run in under ``precision`` on ``device``: ``None`` for
    float32, ``torch.bfloat16`` for ``"bf16"``, and for ``"auto"`` bfloat16 only where the hardware
    computes it natively (a CPU with AVX512-BF16 or AMX, a CUDA GPU that supports it; elsewhere
    bfloat16 is emulated and slower than float32)."""
    if precision not in PRECISIONS:
        raise ValueError(f"unet_precision: expected one of {PRECISIONS}, got {precision!r}")
    if precision == "32" or device.type not in ("cpu", "cuda"):
        return None
    if precision == "auto":
        native = torch.cuda.is_bf16_supported() if device.type == "cuda" else _cpu_has_bf16()
        if not native:
            return None
    return torch.bfloat16


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm3d(channels, affine=True)
    if kind == "batch":
        return nn.BatchNorm3d(channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"norm: expected one of {NORMS}, got {kind!r}")


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` with two CPU fast paths: a single volume as two halves in a batch, and 1 x 1 x 1 as a product.

    For a batch of one float32 volume, torch's CPU heuristic sends a 3-D convolution whose
    ``N * C * D * H`` is at most 20480 (and whose kernel is at most 3 wide) to its unvectorised
    "slow" im2col kernel instead of oneDNN, several times slower at the cpu profile's inner levels
    (benchmarks/model_speed.py times it). Here such a volume is split along depth into two halves, each
    with the padding's halo of neighbouring slices, and the pair is convolved as a batch of two,
    which torch gives to oneDNN: every output voxel is the same sum over the same inputs and
    weights (equal to float rounding), and autograd carries the backward through the slices.
    A 1 x 1 x 1 convolution of several channels on the CPU (the skips' projections, the head) is
    the matrix product it is, ``W (C_out x C_in) @ x (C_in x voxels)`` on every ``stride``-th
    voxel, which a BLAS product computes faster than oneDNN's convolution.
    The weights, their names and the checkpoints are those of ``nn.Conv3d``.
    """

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if self._pointwise(x):
            w = weight.reshape(weight.shape[0], weight.shape[1])
            channels_last = x.is_contiguous(memory_format=torch.channels_last_3d) and not x.is_contiguous()
            x = x[:, :, ::self.stride[0], ::self.stride[1], ::self.stride[2]]
            if channels_last:
                # channels innermost: the voxels' rows times W^T, and the result stays channels-last
                out = torch.matmul(x.permute(0, 2, 3, 4, 1), w.t())
                if bias is not None:
                    out = out + bias
                return out.permute(0, 4, 1, 2, 3)
            out = torch.matmul(w, x.reshape(*x.shape[:2], -1))
            if bias is not None:
                out = out + bias[:, None]
            return out.reshape(x.shape[0], weight.shape[0], *x.shape[2:])
        if not self._split_pays(x, weight, bias):
            return super()._conv_forward(x, weight, bias)
        depth, pad = x.shape[2], self.padding[0]
        half = (depth + 1) // 2
        padded = F.pad(x, (0, 0, 0, 0, pad, pad))
        pair = torch.cat([padded[:, :, :half + 2 * pad], padded[:, :, depth - half:]])
        out = F.conv3d(pair, weight, bias, 1, (0, *self.padding[1:]), 1, 1)
        # the second half's outputs are depth - half .. depth - 1; an odd depth shares one slice
        return torch.cat([out[:1], out[1:, :, 2 * half - depth:]], dim=2)

    def _pointwise(self, x: torch.Tensor) -> bool:
        # one input channel (the CT) is an outer product: torch's kernels are faster there
        return (x.device.type == "cpu" and x.dim() == 5 and self.kernel_size == (1, 1, 1) and self.groups == 1
                and self.in_channels > 1
                and self.dilation == (1, 1, 1) and not isinstance(self.padding, str) and self.padding == (0, 0, 0))

    def _split_pays(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> bool:
        if (x.device.type != "cpu" or x.dtype != torch.float32 or x.dim() != 5 or x.shape[0] != 1
                or self.padding_mode != "zeros" or isinstance(self.padding, str) or self.groups != 1
                or any(s != 1 for s in self.stride) or any(d != 1 for d in self.dilation)
                or 2 * self.padding[0] != self.kernel_size[0] - 1 or x.shape[2] < 2 * self.kernel_size[0]
                or not torch.backends.mkldnn.is_available()):
            return False
        try:  # torch's own choice for this call (a private function: without it, no split)
            backend = torch._C._select_conv_backend(x, weight, bias, self.stride, self.padding, self.dilation,
                                                    False, (0, 0, 0), self.groups, None)
        except (AttributeError, RuntimeError, TypeError):
            return False
        return backend == torch._C._ConvBackend.Slow3d


class ResidualBlock3D(nn.Module):
    """Two 3x3x3 convolutions with normalisation and LeakyReLU, plus a skip that is a 1x1x1
    projection (with the same stride) whenever the channel count or resolution changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, norm: str = "instance"):
        super().__init__()
        self.conv1 = Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _norm(norm, out_channels)
        self.conv2 = Conv3d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm2 = _norm(norm, out_channels)
        self.act = nn.LeakyReLU(0.01, inplace=True)
        if stride != 1 or in_channels != out_channels:
            self.skip = nn.Sequential(
                Conv3d(in_channels, out_channels, 1, stride=stride, bias=False), _norm(norm, out_channels)
            )
        else:
            self.skip = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.act(y + self.skip(x))


def match_spatial(x: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """Crop (at the far end) or zero-pad ``x`` (B, C, D, H, W) to the spatial ``shape``."""
    pad = []
    for have, want in zip(reversed(x.shape[2:]), reversed(tuple(shape)), strict=True):
        pad += [0, want - have]  # negative padding crops
    return F.pad(x, pad) if any(pad) else x


def sampling_layout(feature_map: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``feature_map`` (B, C, D, H, W) in the memory layout the point sampling of Eq. 3 reads
    fastest: on the CPU channels-last (the C values of a voxel side by side, so trilinear
    interpolation of all channels at a point touches 8 cache lines, not 8 per channel), elsewhere
    unchanged. Same values, cast to
    ``dtype`` when given (in the same copy)."""
    if feature_map.device.type != "cpu":
        return feature_map if dtype is None else feature_map.to(dtype)
    return feature_map.to(dtype=dtype or feature_map.dtype, memory_format=torch.channels_last_3d)


class ResidualUNet3D(nn.Module):
    """3-D residual U-Net.

    Args:
        in_channels: image channels (1 for CT).
        out_channels: segmentation channels (1: vertebra-vs-background logits for the BCE loss).
        encoder_channels: channels per encoder level, fine -> coarse; the last is the bottleneck.
        decoder_channels: channels per decoder level, coarse -> fine, one fewer than the encoder
            levels; ``None`` mirrors the encoder (``encoder_channels[-2::-1]``).
        norm: ``"instance"``, ``"batch"`` or ``"none"``.
        deep_supervision: also predict logits at every decoder level but the finest.
        precision: ``"32"`` (float32), ``"bf16"`` (the convolutions under bfloat16 autocast) or
            ``"auto"`` (bfloat16 where the device computes it natively, else float32; see
            :func:`autocast_dtype`). Parameters, logits and feature maps stay float32 either way,
            so the GNN, the losses and the optimiser are unchanged; only the convolutions' products
            round to bfloat16's 8-bit mantissa (accumulated in float32 by oneDNN / cuDNN).
        memory_format: ``"contiguous"`` (N, C, D, H, W) or ``"channels_last"`` (the convolution
            weights and the activations with the channels innermost). Same values to float
            rounding; which is faster depends on the sizes (benchmarks/model_speed.py times both): on a
            CPU in bfloat16, channels-last speeds up the cpu profile's small U-Net and slows the
            paper-size one.

    ``forward(x)`` returns ``(logits, features)``: ``logits`` (B, out_channels, D, H, W) and
    ``features``, the maps the GNN may sample, coarse -> fine: ``features[0]`` is the bottleneck
    and ``features[l]`` (l >= 1) the output of decoder level l, so ``features[-1]`` has the input's
    resolution and there are ``len(encoder_channels)`` of them (channels :attr:`feature_channels`),
    laid out by :func:`sampling_layout`.
    With ``deep_supervision`` a third element lists the coarser decoder levels' logits (coarse ->
    fine, at their own resolution).
    """

    def __init__(
        self,
        in_channels: int = 1,
        out_channels: int = 1,
        encoder_channels: Sequence[int] = (16, 32, 64, 128, 256),
        decoder_channels: Sequence[int] | None = None,
        norm: str = "instance",
        deep_supervision: bool = False,
        precision: str = "32",
        memory_format: str = "contiguous",
    ):
        super().__init__()
        if memory_format not in MEMORY_FORMATS:
            raise ValueError(f"unet_memory_format: expected one of {tuple(MEMORY_FORMATS)}, got {memory_format!r}")
        self.memory_format = MEMORY_FORMATS[memory_format]
        precision = str(precision)  # YAML reads 32 as a number
        autocast_dtype(precision, torch.device("cpu"))  # validates the name
        self.precision = precision
        encoder_channels = tuple(int(c) for c in encoder_channels)
        if len(encoder_channels) < 2 or min(encoder_channels) < 1:
            raise ValueError(f"encoder_channels: need >= 2 positive entries, got {encoder_channels}")
        if decoder_channels is None:
            decoder_channels = encoder_channels[-2::-1]
        decoder_channels = tuple(int(c) for c in decoder_channels)
        if len(decoder_channels) != len(encoder_channels) - 1 or min(decoder_channels) < 1:
            raise ValueError(
                f"decoder_channels: need {len(encoder_channels) - 1} positive entries (one per decoder "
                f"level), got {decoder_channels}"
            )
        _norm(norm, 1)  # validates the name
        self.encoder_channels = encoder_channels
        self.decoder_channels = decoder_channels
        self.deep_supervision = bool(deep_supervision)

        self.encoder = nn.ModuleList()
        prev = in_channels
        for level, ch in enumerate(encoder_channels):
            self.encoder.append(ResidualBlock3D(prev, ch, stride=1 if level == 0 else 2, norm=norm))
            prev = ch
        self.upsample = nn.ModuleList()
        self.decoder = nn.ModuleList()
        skips = encoder_channels[-2::-1]
        for ch, skip in zip(decoder_channels, skips, strict=True):
            self.upsample.append(nn.ConvTranspose3d(prev, ch, kernel_size=2, stride=2))
            self.decoder.append(ResidualBlock3D(ch + skip, ch, norm=norm))
            prev = ch
        self.head = Conv3d(prev, out_channels, 1)
        self.aux_heads = (
            nn.ModuleList(Conv3d(ch, out_channels, 1) for ch in decoder_channels[:-1])
            if self.deep_supervision
            else None
        )
        self.to(memory_format=self.memory_format)  # the 5-D convolution weights; a no-op for contiguous

    @property
    def feature_channels(self) -> tuple[int, ...]:
        """Channels of the returned feature maps, coarse -> fine."""
        return (self.encoder_channels[-1], *self.decoder_channels)

    def forward(self, x: torch.Tensor):
        if x.dim() != 5:
            raise ValueError(f"ResidualUNet3D input: expected (B, C, D, H, W), got shape {tuple(x.shape)}")
        x = x.contiguous(memory_format=self.memory_format)
        dtype = autocast_dtype(self.precision, x.device)
        if dtype is None:
            return self._forward(x)
        with torch.autocast(x.device.type, dtype=dtype):
            logits, features, *aux = self._forward(x, layout=False)
        features = [sampling_layout(f, torch.float32) for f in features]  # one copy: layout and dtype
        return (logits.float(), features, *([[a.float() for a in aux[0]]] if aux else []))

    def _forward(self, x: torch.Tensor, layout: bool = True):
        skips = []
        for block in self.encoder:
            x = block(x)
            skips.append(x)
        features = [x]
        for up, block, skip in zip(self.upsample, self.decoder, reversed(skips[:-1]), strict=True):
            x = match_spatial(up(x), skip.shape[2:])
            x = block(torch.cat([x, skip], dim=1))
            features.append(x)
        logits = self.head(x)
        if layout:
            features = [sampling_layout(f) for f in features]
        if self.aux_heads is None:
            return logits, features
        aux = [head(f) for head, f in zip(self.aux_heads, features[1:-1], strict=True)]
        return logits, features, aux
