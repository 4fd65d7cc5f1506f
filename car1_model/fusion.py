"""Adaptive camera-radar fusion on the 256 grid.

Each modality passes a double conv block to ``channels``; a small conv head over both predicts
per-cell modality weights (softmax over the two), the weighted sum is re-weighted per channel by
squeeze-and-excitation. With one modality present the weights are 1 for it (no head runs), which
is what camera-only / radar-only models and sensor-dropout evaluation need.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import FusionConfig
from .layers import ConvBnAct, DoubleConv, SqueezeExcitation


class AdaptiveFusion(nn.Module):
    def __init__(self, camera_channels: int | None, radar_channels: int | None, cfg: FusionConfig) -> None:
        super().__init__()
        if camera_channels is None and radar_channels is None:
            raise ValueError("fusion needs at least one modality")
        c = cfg.channels
        self.camera = DoubleConv(camera_channels, c) if camera_channels is not None else None
        self.radar = DoubleConv(radar_channels, c) if radar_channels is not None else None
        both = self.camera is not None and self.radar is not None
        self.weights = (
            nn.Sequential(ConvBnAct(2 * c, cfg.weight_hidden, 3), nn.Conv2d(cfg.weight_hidden, 2, 1)) if both else None
        )
        self.se = SqueezeExcitation(c, cfg.se_reduction)

    def forward(self, camera: torch.Tensor | None, radar: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns (fused (B, C, S, S), modality weights (B, 2, S, S) [camera, radar] or None)."""
        cam = self.camera(camera) if camera is not None else None
        rad = self.radar(radar) if radar is not None else None
        if cam is None and rad is None:
            raise ValueError("fusion got neither camera nor radar features")
        weights = None
        if cam is not None and rad is not None:
            weights = self.weights(torch.cat([cam, rad], 1)).softmax(1)
            fused = weights[:, :1] * cam + weights[:, 1:] * rad
        else:
            fused = cam if cam is not None else rad
        return self.se(fused), weights
