"""Attention U-Net decoders on the 256 grid (Oktay et al. 2018): levels at 256, 128 and 64 cells;
each skip is gated by an attention map computed from the coarser decoder feature
(``UNetConfig.kind``).

"bevradar" (:class:`UpConvAttentionUNet`, the authors' attention_unet.py): double conv3-BN-ReLU
per level (biased convs) with 2x2 max pooling between; up the decoder, a 2x bilinear upsampling
(align_corners=True) then conv3-BN-ReLU to the finer level's width, the attention gate
(W_g and W_x: 1x1 conv-BN, to half that width; psi: 1x1 conv then sigmoid, no norm) on the skip,
[gated skip, upsampled] concatenated into a double conv, and a final 1x1 conv to out_channels.

"v1" (:class:`AttentionUNet`, car1 v1): the coarse feature is bilinearly resized (no conv) and
concatenated at its own width; psi has a BatchNorm; the output is channels[0] wide.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import UNetConfig
from .layers import Conv2d, ConvBnAct, DoubleConv


def encode_levels(down: nn.ModuleList, x: torch.Tensor) -> list[torch.Tensor]:
    """The U-Net encoder both variants share: each level's block, a 2x max-pool before every
    level but the first; the outputs of every level, finest first (the last is the bottleneck)."""
    skips = []
    for level, block in enumerate(down):
        if level > 0:
            x = F.max_pool2d(x, 2)
        x = block(x)
        skips.append(x)
    return skips


class AttentionGate(nn.Module):
    """skip * sigmoid(psi(relu(W_g g + W_x skip))): the coarse context says which cells of the
    fine skip to pass."""

    def __init__(self, gate_channels: int, skip_channels: int, inter_channels: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(Conv2d(gate_channels, inter_channels, 1, bias=False), nn.BatchNorm2d(inter_channels))
        self.skip = nn.Sequential(Conv2d(skip_channels, inter_channels, 1, bias=False), nn.BatchNorm2d(inter_channels))
        self.psi = nn.Sequential(Conv2d(inter_channels, 1, 1), nn.BatchNorm2d(1), nn.Sigmoid())

    def forward(self, gate: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return skip * self.psi(torch.relu(self.gate(gate) + self.skip(skip)))


class AttentionUNet(nn.Module):
    """(B, C_in, S, S) -> (B, channels[0], S, S)."""

    def __init__(self, in_channels: int, cfg: UNetConfig) -> None:
        super().__init__()
        ch = list(cfg.channels)
        self.out_channels = ch[0]
        self.down = nn.ModuleList()
        previous = in_channels
        for c in ch:
            self.down.append(DoubleConv(previous, c))
            previous = c
        self.gates = nn.ModuleList()
        self.up = nn.ModuleList()
        for level in range(len(ch) - 2, -1, -1):  # decoder, coarse to fine
            coarse = ch[level + 1]  # the decoder feature arriving from the level below
            self.gates.append(AttentionGate(coarse, ch[level], max(ch[level] // 2, 1)))
            self.up.append(DoubleConv(coarse + ch[level], ch[level]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = encode_levels(self.down, x)
        x = skips.pop()
        for gate, block in zip(self.gates, self.up):
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, gate(x, skip)], 1))
        return x


class UpConvAttentionGate(nn.Module):
    """skip * sigmoid(psi(relu(W_g g + W_x skip))), the authors' AttentionBlock: biased 1x1 convs
    with a BatchNorm on W_g and W_x, none on psi."""

    def __init__(self, gate_channels: int, skip_channels: int, inter_channels: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(Conv2d(gate_channels, inter_channels, 1), nn.BatchNorm2d(inter_channels))
        self.skip = nn.Sequential(Conv2d(skip_channels, inter_channels, 1), nn.BatchNorm2d(inter_channels))
        self.psi = nn.Sequential(Conv2d(inter_channels, 1, 1), nn.Sigmoid())

    def forward(self, gate: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return skip * self.psi(torch.relu(self.gate(gate) + self.skip(skip)))


class UpConv(nn.Module):
    """2x bilinear upsampling (align_corners=True, as the authors' nn.Upsample) + conv3-BN-ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = ConvBnAct(in_channels, out_channels, 3, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True))


class UpConvAttentionUNet(nn.Module):
    """(B, C_in, S, S) -> (B, out_channels, S, S), S divisible by 2 ** (levels - 1)."""

    def __init__(self, in_channels: int, cfg: UNetConfig) -> None:
        super().__init__()
        ch = list(cfg.channels)
        self.out_channels = cfg.out_channels
        self.down = nn.ModuleList()
        previous = in_channels
        for c in ch:
            self.down.append(DoubleConv(previous, c, bias=True))
            previous = c
        self.ups = nn.ModuleList()
        self.gates = nn.ModuleList()
        self.merge = nn.ModuleList()
        for level in range(len(ch) - 2, -1, -1):  # decoder, coarse to fine
            c = ch[level]
            self.ups.append(UpConv(ch[level + 1], c))
            self.gates.append(UpConvAttentionGate(c, c, c // 2))
            self.merge.append(DoubleConv(2 * c, c, bias=True))
        self.project = Conv2d(ch[0], cfg.out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = encode_levels(self.down, x)
        x = skips.pop()
        for up, gate, merge in zip(self.ups, self.gates, self.merge):
            skip = skips.pop()
            x = up(x)
            x = merge(torch.cat([gate(x, skip), x], 1))
        return self.project(x)


def build_decoder(in_channels: int, cfg: UNetConfig) -> nn.Module:
    """The decoder of ``cfg.kind``; its ``out_channels`` attribute is its output width."""
    return UpConvAttentionUNet(in_channels, cfg) if cfg.kind == "bevradar" else AttentionUNet(in_channels, cfg)
