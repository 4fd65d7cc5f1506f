"""Image branch, part 1: a timm EfficientViT backbone (strides 8/16/32) and a neck to C channels:
the authors' GeneralizedLSSFPN (two outputs) or an additive FPN (three)."""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from car1_data.training.device_images import imagenet_normalise
from car1_data.errors import Car1InputError

from .config import ImageBackboneConfig
from .image_weights import load_backbone_weights
from .layers import Conv2d, ConvBnAct, with_car1_convs

EXPECTED_STRIDES = (8, 16, 32)


def normalise_images(images: torch.Tensor) -> torch.Tensor:
    """uint8 RGB (..., 3, H, W) -> float32 ImageNet-normalised, on the images' device (the
    loader ships uint8: 4x fewer bytes to collate, pin and copy than float32)."""
    if images.dtype != torch.uint8:
        raise TypeError(f"normalise_images expects uint8 images, got {images.dtype}")
    return imagenet_normalise(images)


def create_backbone(cfg: ImageBackboneConfig) -> nn.Module:
    """timm ``features_only`` model with ``cfg.weights``: "none" (random init) or a local weight file.

    The file is a state dict of the plain timm model (as ``timm.create_model(name)`` has it,
    classifier included or not), a torch file or ``.safetensors`` (as the Hugging Face hub stores
    timm's weights); every backbone tensor must come from it. timm's pretrained weights are
    resolved to such a file first by :func:`car1_model.network.image_weights.resolve_image_weights`.
    Its convolutions are :class:`car1_model.network.layers.Conv2d` (the same parameters).
    """
    weights = cfg.weights
    if weights in ("auto", "timm") or (isinstance(weights, str) and weights.startswith("timm:")):
        raise Car1InputError(
            f"create_backbone takes image weights 'none' or a local weight file, not {weights!r}: resolve timm's "
            "pretrained weights first with car1_model.network.image_weights.resolve_image_weights (Hugging Face cache, "
            "download when online, a clear message offline) and pass its path"
        )
    path = None
    if weights not in ("none", "", None):
        path = Path(weights)
        if not path.is_file():
            raise Car1InputError(f"image backbone weight file {str(path)!r} not found (or use 'none')")
    import timm  # here, not at the top: radar-only processes never pay its ~4 s import

    model = timm.create_model(cfg.name, pretrained=False, features_only=True, out_indices=tuple(cfg.out_indices))
    strides = tuple(model.feature_info.reduction())
    if strides != EXPECTED_STRIDES:
        raise ValueError(f"{cfg.name} out_indices {cfg.out_indices} give strides {strides}, need {EXPECTED_STRIDES}")
    if path is not None:
        load_backbone_weights(model, path, cfg.name)
    return with_car1_convs(model)  # CPU bf16 autocast without bf16 units: float32 kernels (layers.Conv2d)


class FPN(nn.Module):
    """Feature pyramid: 1x1 laterals to C, top-down nearest upsampling + add, 3x3 smoothing."""

    def __init__(self, in_channels: list[int], channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(Conv2d(c, channels, 1) for c in in_channels)
        self.smooth = nn.ModuleList(Conv2d(channels, channels, 3, padding=1) for _ in in_channels)

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        laterals = [conv(f) for conv, f in zip(self.lateral, features)]
        for level in range(len(laterals) - 2, -1, -1):  # coarse to fine
            up = F.interpolate(laterals[level + 1], size=laterals[level].shape[-2:], mode="nearest")
            laterals[level] = laterals[level] + up
        return [conv(x) for conv, x in zip(self.smooth, laterals)]


class LSSFPN(nn.Module):
    """BEVFusion's GeneralizedLSSFPN as the authors use it: from the coarsest level down, the
    coarser map is upsampled (bilinear, align_corners=False) to the finer one, concatenated after
    it, and mixed by a 1x1 then a 3x3 conv-BN-ReLU to C. n input levels give the n - 1 finest
    outputs (strides 8 and 16 from 8/16/32); the coarsest level only feeds the others."""

    def __init__(self, in_channels: list[int], channels: int) -> None:
        super().__init__()
        if len(in_channels) < 2:
            raise ValueError(f"LSSFPN needs at least two input levels, got {len(in_channels)}")
        last = len(in_channels) - 2  # the level that receives the raw coarsest map
        self.lateral = nn.ModuleList(
            ConvBnAct(c + (in_channels[i + 1] if i == last else channels), channels, 1) for i, c in enumerate(in_channels[:-1])
        )
        self.smooth = nn.ModuleList(ConvBnAct(channels, channels, 3) for _ in in_channels[:-1])
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # mmcv ConvModule's own init, which the authors' neck gets: Kaiming normal (fan_out, ReLU).
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        x = features[-1]
        outs = []
        for level in range(len(features) - 2, -1, -1):  # coarse to fine
            fine = features[level]
            up = F.interpolate(x, size=fine.shape[-2:], mode="bilinear", align_corners=False)
            x = self.smooth[level](self.lateral[level](torch.cat([fine, up], 1)))
            outs.append(x)
        return outs[::-1]


def build_neck(kind: str, in_channels: list[int], channels: int) -> nn.Module:
    return LSSFPN(in_channels, channels) if kind == "lssfpn" else FPN(in_channels, channels)


class ImageBackbone(nn.Module):
    """(N, 3, H, W) ImageNet-normalised images -> the neck's (N, C, H/s, W/s) maps, finest first:
    s = 8, 16 (lssfpn) or 8, 16, 32 (fpn). The neck is the attribute ``fpn`` for either kind, so
    checkpoints of the additive FPN keep their keys."""

    def __init__(self, cfg: ImageBackboneConfig) -> None:
        super().__init__()
        self.backbone = create_backbone(cfg)
        in_channels = list(self.backbone.feature_info.channels())
        self.fpn = build_neck(cfg.neck, in_channels, cfg.fpn_channels)
        self.out_levels = len(in_channels) - 1 if cfg.neck == "lssfpn" else len(in_channels)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        h, w = images.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"image size {h}x{w} must be a multiple of 32 (stride-8 features must tile the image)")
        return self.fpn(self.backbone(images))
