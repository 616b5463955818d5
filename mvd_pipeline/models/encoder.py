"""Image encoder and decoder (Dreamer-style 4x4 stride-2 convolutions) and small shared layers.

Images travel as uint8 up to the model and are converted to float and centred on the device
(`images_to_float`). The encoder sees (N, C, H, W) where N folds batch, time and (for PoE methods)
views, so all views go through one convolution call.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def activation(name: str) -> nn.Module:
    return {"elu": nn.ELU, "silu": nn.SiLU, "relu": nn.ReLU}[name]()


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 [0, 255] -> float [-0.5, 0.5] (Dreamer's centring); never modifies its input."""
    return images.to(torch.float32) * (1.0 / 255.0) - 0.5


class MLP(nn.Sequential):
    """Linear -> [LayerNorm] -> act, `layers` times; then an optional output projection."""

    def __init__(self, inp: int, units: int, layers: int, out: int | None, act: str, norm: bool):
        mods: list[nn.Module] = []
        for _ in range(layers):
            mods.append(nn.Linear(inp, units, bias=not norm))
            if norm:
                mods.append(nn.LayerNorm(units, eps=1e-3))
            mods.append(activation(act))
            inp = units
        if out is not None:
            mods.append(nn.Linear(inp, out))
        super().__init__(*mods)


def conv_stages(image_size: int) -> int:
    """Stride-2 stages until the feature map is 4x4 (64 -> 32 -> 16 -> 8 -> 4: 4 stages)."""
    stages = int(math.log2(image_size // 4))
    if image_size < 8 or 4 * 2**stages != image_size:
        raise ValueError(f"image_size must be 4 * 2^k >= 8, got {image_size}")
    return stages


class ConvEncoder(nn.Module):
    """4x4 stride-2 convolutions with padding 1 (halving), depth doubling: 32/64/128/256 at depth 32.

    Padding 1 (rather than DreamerV2's valid convolutions) keeps the size a power of two, so the
    same code serves 64x64 and the tiny images of the tests; the output is a 4x4 map, flattened.
    """

    def __init__(self, in_channels: int, depth: int, image_size: int, act: str, norm: bool, out_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        ch = in_channels
        for i in range(conv_stages(image_size)):
            out = depth * 2**i
            layers.append(nn.Conv2d(ch, out, 4, 2, 1, bias=not norm))
            if norm:
                layers.append(ChannelNorm(out))
            layers.append(activation(act))
            ch = out
        self.net = nn.Sequential(*layers)
        self.out_dim = ch * 16
        self.out_norm = nn.LayerNorm(self.out_dim, eps=1e-3) if out_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # channels-last activations: oneDNN's (and cuDNN's) fast path, ~1.5-3x on the CPU convs.
        # Weights stay in the default layout, so checkpoints see plain contiguous tensors.
        return self.out_norm(self.net(x.contiguous(memory_format=torch.channels_last)).flatten(1))


class ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of an (N, C, H, W) map."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class ConvDecoder(nn.Module):
    """Mirror of the encoder: linear to a 4x4 map, then 4x4 stride-2 transposed convolutions.

    Output is the mean of a unit-variance Gaussian over centred pixels, `out_channels` = 3 per view.
    """

    def __init__(self, feat_dim: int, out_channels: int, depth: int, image_size: int, act: str, norm: bool):
        super().__init__()
        stages = conv_stages(image_size)
        self.top = depth * 2 ** (stages - 1)
        self.inp = nn.Linear(feat_dim, self.top * 16)
        layers: list[nn.Module] = []
        ch = self.top
        for i in reversed(range(stages)):
            last = i == 0
            out = out_channels if last else depth * 2 ** (i - 1)
            layers.append(nn.ConvTranspose2d(ch, out, 4, 2, 1, bias=last or not norm))
            if not last:
                if norm:
                    layers.append(ChannelNorm(out))
                layers.append(activation(act))
            ch = out
        self.net = nn.Sequential(*layers)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = self.inp(feat).reshape(-1, self.top, 4, 4).contiguous(memory_format=torch.channels_last)
        return self.net(x).contiguous()


def random_shift(images: torch.Tensor, pad: int, shift: torch.Tensor | None = None) -> torch.Tensor:
    """Random-shift crop (DrQ-style): replicate-pad by `pad`, crop back at a random offset per image
    (or at the given `shift` (N, 2) of (row, column) offsets in [-pad, pad], e.g. `sequence_shift`'s).

    Replicate padding is a clamped index, so each crop is one gather over the flattened pixels: the
    same crops as padding then gathering rows and columns, 4x faster (33 to 8 ms for 512 images).
    (N, C, H, W) in, same shape out.
    """
    n, c, h, w = images.shape
    if shift is None:
        shift = torch.randint(0, 2 * pad + 1, (n, 2), device=images.device) - pad
    rows = (torch.arange(h, device=images.device)[None] + shift[:, :1]).clamp_(0, h - 1)  # (N, H)
    cols = (torch.arange(w, device=images.device)[None] + shift[:, 1:]).clamp_(0, w - 1)  # (N, W)
    index = (rows[:, :, None] * w + cols[:, None, :]).reshape(n, 1, h * w).expand(n, c, h * w)
    return images.reshape(n, c, h * w).gather(2, index).reshape(n, c, h, w)


def sequence_shift(b: int, t: int, k: int, pad: int, device=None) -> torch.Tensor:
    """(B*T*K, 2) offsets for images laid out (B, T, K): one offset per sequence and view (K), the same
    at every step, so two steps of one sequence differ in their crops only where their frames do."""
    shift = torch.randint(0, 2 * pad + 1, (b, 1, k, 2), device=device) - pad
    return shift.expand(b, t, k, 2).reshape(b * t * k, 2)
