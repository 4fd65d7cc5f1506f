"""Attention U-Net decoder on the 256 grid (Oktay et al. 2018): three levels at 256, 128 and 64
cells; each skip is gated by an attention map computed from the coarser decoder feature."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import UNetConfig
from .layers import DoubleConv


class AttentionGate(nn.Module):
    """skip * sigmoid(psi(relu(W_g g + W_x skip))): the coarse context says which cells of the
    fine skip to pass."""

    def __init__(self, gate_channels: int, skip_channels: int, inter_channels: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(nn.Conv2d(gate_channels, inter_channels, 1, bias=False), nn.BatchNorm2d(inter_channels))
        self.skip = nn.Sequential(nn.Conv2d(skip_channels, inter_channels, 1, bias=False), nn.BatchNorm2d(inter_channels))
        self.psi = nn.Sequential(nn.Conv2d(inter_channels, 1, 1), nn.BatchNorm2d(1), nn.Sigmoid())

    def forward(self, gate: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return skip * self.psi(torch.relu(self.gate(gate) + self.skip(skip)))


class AttentionUNet(nn.Module):
    """(B, C_in, S, S) -> (B, channels[0], S, S)."""

    def __init__(self, in_channels: int, cfg: UNetConfig) -> None:
        super().__init__()
        ch = list(cfg.channels)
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
        skips = []
        for level, block in enumerate(self.down):
            if level > 0:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        x = skips.pop()
        for gate, block in zip(self.gates, self.up):
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, gate(x, skip)], 1))
        return x
