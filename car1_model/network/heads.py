"""Segmentation heads.

The main head reads the decoder's 256-grid map (0.4 m cells) at the cell centres of the 200 grid
(0.5 m), exactly where the labels put them: the sampling coordinates come from
``GRID_256.metric_to_normalized(*GRID_200.cell_centers())``, bilinear, align_corners=False. The
authors' BEVGridTransform samples the same points (output cell centres omin + step/2, normalised
over the input extent, align_corners=False; the 200 grid lies inside the 256 grid, so their
zero padding and car1's border padding never differ). Then ``convs`` 3x3 conv-BN-ReLU (no conv
bias) and a 1x1 conv give one logit per cell (the authors: 2 at 256 channels; car1 v1: 1 at
128). The auxiliary head is the same on the fused features: resampled to the 200 grid
(``aux_grid`` 200, as the authors) or at the 256 grid (car1 v1). The map heads are the same
with one logit per map class (car1_data.conventions.MAP_CLASSES), as the authors declared them.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from car1_data.conventions import GRID_200, GRID_256, BevGrid

from .geometry import resample_grid
from .layers import Conv2d, ConvBnAct, at_least_float32, float32_region


Prior = float | Sequence[float]  # one probability for every output channel, or one per channel


class LogitHead(nn.Sequential):
    """``convs`` x (3x3 conv-BN-ReLU), 1x1 conv to ``out_channels`` logits; each logit's bias
    starts at its prior's logit."""

    def __init__(self, in_channels: int, channels: int, prior_probability: Prior = 0.5, convs: int = 1,
                 out_channels: int = 1) -> None:
        priors = [prior_probability] * out_channels if isinstance(prior_probability, (int, float)) else list(prior_probability)
        if len(priors) != out_channels or not all(0.0 < p < 1.0 for p in priors):
            raise ValueError(f"prior_probability {prior_probability}: {out_channels} value(s), each in (0, 1)")
        logit = Conv2d(channels, out_channels, 1)
        with torch.no_grad():
            logit.bias.copy_(torch.tensor([math.log(p / (1.0 - p)) for p in priors]))
        layers = [ConvBnAct(in_channels if i == 0 else channels, channels, 3) for i in range(convs)]
        super().__init__(*layers, logit)


class GridResample(nn.Module):
    """Bilinear resampling of a map on ``source`` to the cell centres of ``target``, in float32
    whatever the autocast dtype (a bf16 grid would move the samples by up to 0.05 m); the
    result comes back in the input's dtype, so a float32 input gives exactly the float32
    resampling under autocast too."""

    def __init__(self, source: BevGrid = GRID_256, target: BevGrid = GRID_200) -> None:
        super().__init__()
        self.register_buffer("grid", resample_grid(source, target), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with float32_region(x.device):
            x32 = at_least_float32(x)
            grid = self.grid.to(x32.dtype).expand(x.shape[0], -1, -1, -1)
            out = F.grid_sample(x32, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return out.to(x.dtype)


class SegmentationHead(nn.Module):
    """(B, C, 256, 256) -> (B, out_channels, 200, 200) logits."""

    def __init__(self, in_channels: int, channels: int, prior_probability: Prior = 0.5, convs: int = 1,
                 out_channels: int = 1) -> None:
        super().__init__()
        self.resample = GridResample(GRID_256, GRID_200)
        self.logits = LogitHead(in_channels, channels, prior_probability, convs, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.logits(self.resample(x))
