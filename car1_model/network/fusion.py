"""Camera-radar fusion on the 256 grid (``FusionConfig.kind``).

"gated" (the authors' gated_fusion.py): per modality a double conv3-BN-ReLU (biased convs) to
``channels``; per modality a gate, a double conv3-BN-ReLU then a sigmoid, computed from the sum
of the modalities' features (the ReLU before the sigmoid puts every gate in [0.5, 1), as in
their code); the gated sum; squeeze-and-excitation (two bias-free maps through
channels // se_reduction). With one modality present (camera-only / radar-only models,
sensor-dropout evaluation) the sums run over the modalities present, so the network computes
exactly what the authors' list-based forward computes given that one input.

"softmax" (car1 v1): per modality a double conv block; a small conv head over both predicts
per-cell modality weights (softmax over the two); the weighted sum; squeeze-and-excitation.
With one modality present the weight is 1 for it (no head runs).

Per-sample dropout (``present``, (B, 2) bool [camera, radar], ``car1 train --modality-dropout``):
both branches run on the whole batch and a sample's absent modality is masked out of every
sum, so each sample gets what the single-modality forward gives it (up to the BatchNorm
statistics of a training batch), and every parameter stays in the graph (DDP needs each rank's
step to reach all of them; an absent branch contributes exact zeros to its gradients).
"""
from __future__ import annotations

import torch
from torch import nn

from .config import FusionConfig
from .layers import Conv2d, ConvBnAct, DoubleConv, SqueezeExcitation


class AdaptiveFusion(nn.Module):
    """The softmax fusion (car1 v1)."""

    def __init__(self, camera_channels: int | None, radar_channels: int | None, cfg: FusionConfig) -> None:
        super().__init__()
        if camera_channels is None and radar_channels is None:
            raise ValueError("fusion needs at least one modality")
        c = cfg.channels
        self.camera = DoubleConv(camera_channels, c) if camera_channels is not None else None
        self.radar = DoubleConv(radar_channels, c) if radar_channels is not None else None
        both = self.camera is not None and self.radar is not None
        self.weights = (
            nn.Sequential(ConvBnAct(2 * c, cfg.weight_hidden, 3), Conv2d(cfg.weight_hidden, 2, 1)) if both else None
        )
        self.se = SqueezeExcitation(c, cfg.se_reduction)

    def forward(self, camera: torch.Tensor | None, radar: torch.Tensor | None,
                present: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns (fused (B, C, S, S), modality weights (B, 2, S, S) [camera, radar] or None;
        with ``present``, a sample with one modality has weight 1 for it)."""
        cam = self.camera(camera) if camera is not None else None
        rad = self.radar(radar) if radar is not None else None
        if cam is None and rad is None:
            raise ValueError("fusion got neither camera nor radar features")
        weights = None
        if cam is not None and rad is not None:
            weights = self.weights(torch.cat([cam, rad], 1)).softmax(1)
            if present is None:
                fused = weights[:, :1] * cam + weights[:, 1:] * rad
            else:  # a one-modality sample: weight 1 for it; where(), not 0 x features (no NaN from an absent branch)
                weights = torch.where(present.all(1)[:, None, None, None], weights, present_maps(present, weights))
                fused = torch.where(present[:, 0, None, None, None], weights[:, :1] * cam, 0.0) + torch.where(
                    present[:, 1, None, None, None], weights[:, 1:] * rad, 0.0)
        else:
            fused = cam if cam is not None else rad
        return self.se(fused), weights


class Gate(nn.Sequential):
    """Double conv3-BN-ReLU then a sigmoid: per-cell, per-channel weights in [0.5, 1)."""

    def __init__(self, channels: int) -> None:
        super().__init__(DoubleConv(channels, channels, bias=True), nn.Sigmoid())


class GatedFusion(nn.Module):
    """The authors' gated fusion."""

    def __init__(self, camera_channels: int | None, radar_channels: int | None, cfg: FusionConfig) -> None:
        super().__init__()
        if camera_channels is None and radar_channels is None:
            raise ValueError("fusion needs at least one modality")
        c = cfg.channels
        self.camera = DoubleConv(camera_channels, c, bias=True) if camera_channels is not None else None
        self.radar = DoubleConv(radar_channels, c, bias=True) if radar_channels is not None else None
        self.camera_gate = Gate(c) if camera_channels is not None else None
        self.radar_gate = Gate(c) if radar_channels is not None else None
        self.se = SqueezeExcitation(c, cfg.se_reduction, bias=False, min_hidden=1)

    def forward(self, camera: torch.Tensor | None, radar: torch.Tensor | None,
                present: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns (fused (B, C, S, S), gates (B, 2, S, S) [camera, radar]: each gate's mean over
        channels, when both modalities ran; else None). ``present``: see the module doc (a
        one-modality sample's weights are then 1 for it, 0 for the other)."""
        if present is not None and camera is not None and radar is not None:
            return self._forward_per_sample(camera, radar, present)
        present = []
        if camera is not None:
            present.append((self.camera(camera), self.camera_gate))
        if radar is not None:
            present.append((self.radar(radar), self.radar_gate))
        if not present:
            raise ValueError("fusion got neither camera nor radar features")
        summed = present[0][0] if len(present) == 1 else present[0][0] + present[1][0]
        gates = [gate(summed) for _, gate in present]
        fused = present[0][0] * gates[0]
        if len(present) == 2:
            fused = fused + present[1][0] * gates[1]
        weights = torch.stack([g.mean(1) for g in gates], 1) if len(present) == 2 else None
        return self.se(fused), weights

    def _forward_per_sample(self, camera: torch.Tensor, radar: torch.Tensor,
                            present: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The forward above with the sums over each sample's present modalities."""
        has_cam, has_rad = present[:, 0, None, None, None], present[:, 1, None, None, None]
        cam = torch.where(has_cam, self.camera(camera), 0.0)
        rad = torch.where(has_rad, self.radar(radar), 0.0)
        summed = cam + rad  # a one-modality sample: exactly its one term
        cam_gate, rad_gate = self.camera_gate(summed), self.radar_gate(summed)
        fused = cam * cam_gate + rad * rad_gate  # the absent term is an exact 0
        gates = torch.stack([cam_gate.mean(1), rad_gate.mean(1)], 1)
        weights = torch.where(present.all(1)[:, None, None, None], gates, present_maps(present, gates))
        return self.se(fused), weights


def present_maps(present: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B, 2, S, S) maps of 1 for each sample's present modalities, 0 for the absent, as ``like``."""
    return present[:, :, None, None].to(like.dtype).expand_as(like)


def build_fusion(camera_channels: int | None, radar_channels: int | None, cfg: FusionConfig) -> nn.Module:
    cls = GatedFusion if cfg.kind == "gated" else AdaptiveFusion
    return cls(camera_channels, radar_channels, cfg)
