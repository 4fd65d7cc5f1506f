"""The CaR1 network: camera and radar branches to the 256 BEV grid, fusion, Attention U-Net,
heads at the 200 grid.

Batch contract (what the loader of issue 5 produces; B samples, cameras in ``CAMERA_ORDER``)
------------------------------------------------------------------------------------------
``images``          (B, 6, 3, H, W), H and W multiples of 32: float32 ImageNet-normalised RGB, or
                    uint8 RGB 0..255 (normalised here, on the model's device: the trainer's way).
``intrinsics``      (B, 6, 3, 3) K of each image as stored (before image augmentation).
``image_transform`` (B, 6, 3, 3) A: stored-image pixel -> network-input pixel (the image
                    augmentation). The network projects with A @ K; integer pixel coordinates
                    are pixel centres.
``cam_to_ref``      (B, 6, 4, 4) camera -> ref after the BEV augmentation (may include its
                    scale); the network inverts it.
``radar_points``    (N_total, >=3) float32, columns 0-2 = x, y, z in ref (further columns unused).
``radar_features``  (N_total, 42) float32 network input features of the points.
``radar_offsets``   (B,) int64 cumulative end index of each sample's points (Pointcept's
                    "offset"); a sample may have no points, the whole batch may have none.
``target_200``, ``valid_200`` (B, 1, 200, 200); ``target_256``, ``valid_256`` (B, 1, 256, 256);
``map_200`` (B, 6, 200, 200), ``map_256`` (B, 6, 256, 256) uint8 0/1 (map tasks):
                    used by :func:`car1_model.training.losses.car1_loss`, not by the network.
``token``           list[str], not used by the network.
``modality_present`` optional (B, 2) bool [camera, radar] (``car1 train --modality-dropout``): a
                    fusion model runs each sample on the modalities it marks present, as
                    ``forward(modality=...)`` would run it alone (fusion.py).

Camera-only models read only the camera keys, radar-only models only the radar keys.

Output: a dict with
``logits_200``  (B, 1, 200, 200) vehicle logits at GRID_200, indexed [i, j] (i along x forward);
``aux_logits``  auxiliary logits from the fused features: (B, 1, 200, 200) at GRID_200
                (``head.aux_grid`` 200, the authors'; compared with target_200 / valid_200) or
                (B, 1, 256, 256) at GRID_256 (car1 v1; target_256 / valid_256);
``map_logits``  (B, 6, 200, 200) map-layer logits at GRID_200 in MAP_CLASSES order (cfg.task
                map or multitask; then ``map_aux_logits`` as ``aux_logits``, 6 channels; compared
                with the batch's ``map_200`` / ``map_256``). A map-only model has no
                ``logits_200`` / ``aux_logits``.
``modality_weights`` (B, 2, 256, 256) [camera, radar], only when both ran: the softmax fusion's
                weights, or the gated fusion's gates averaged over channels.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from car1_data.conventions import CAMERA_ORDER, GRID_256, MAP_CLASSES

from .config import CaR1Config, preset
from .deformable_attention import build_deformable
from .fusion import build_fusion
from .heads import LogitHead, SegmentationHead
from .image_backbone import ImageBackbone, normalise_images
from .radar_bev import RadarBranch
from .unet import build_decoder
from .view_transform import ViewTransform, build_view_transform


class CameraBranch(nn.Module):
    """Six images -> (B, view.out_channels, 256, 256): backbone + neck, self-attention over the
    neck's levels, then the view transform of the stride-8 level."""

    def __init__(self, cfg: CaR1Config) -> None:
        super().__init__()
        self.backbone = ImageBackbone(cfg.image)
        self.deformable = build_deformable(cfg.image.fpn_channels, cfg.deformable, levels=self.backbone.out_levels)
        self.view = build_view_transform(cfg.image.fpn_channels, cfg.view, GRID_256)
        self.out_channels = cfg.view.out_channels

    def dense_bev_modules(self) -> list[nn.Module]:
        """The camera branch's convolutions on the BEV grid (projection's 3x3 conv; none after LSS)."""
        return [self.view.bev_conv] if isinstance(self.view, ViewTransform) else []

    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, image_transform: torch.Tensor, cam_to_ref: torch.Tensor) -> torch.Tensor:
        b, n_cam, _, h, w = images.shape
        if n_cam != len(CAMERA_ORDER):
            raise ValueError(f"expected {len(CAMERA_ORDER)} cameras in CAMERA_ORDER, got {n_cam}")
        if images.dtype == torch.uint8:
            images = normalise_images(images)
        levels = self.deformable(self.backbone(images.flatten(0, 1)))
        return self.view(levels[0], intrinsics, image_transform, cam_to_ref, (h, w))


class CaR1(nn.Module):
    def __init__(self, cfg: CaR1Config) -> None:
        super().__init__()
        self.cfg = cfg
        self.camera = CameraBranch(cfg) if cfg.uses_camera else None
        self.radar = RadarBranch(cfg.ptv3, cfg.radar_bev, GRID_256) if cfg.uses_radar else None
        self.fusion = build_fusion(
            cfg.view.out_channels if cfg.uses_camera else None,
            cfg.radar_bev.out_channels if cfg.uses_radar else None,
            cfg.fusion,
        )
        head = cfg.head
        # built in this order so a vehicle model's initial weights are those of car1 before the
        # map task (the same draws), and a multitask model's vehicle side is the vehicle model's
        self.aux_head = build_aux_head(cfg, head.prior_probability, 1) if cfg.predicts_vehicles else None
        self.decoder = build_decoder(cfg.fusion.channels, cfg.unet)
        self.head = (SegmentationHead(self.decoder.out_channels, head.channels, head.prior_probability, head.convs)
                     if cfg.predicts_vehicles else None)
        if cfg.predicts_map:
            if len(head.map_prior_probability) != len(MAP_CLASSES):
                raise ValueError(f"head.map_prior_probability: {len(MAP_CLASSES)} values, one per map class {MAP_CLASSES}")
            self.map_aux_head = build_aux_head(cfg, head.map_prior_probability, len(MAP_CLASSES))
            self.map_head = SegmentationHead(self.decoder.out_channels, head.channels, head.map_prior_probability,
                                             head.convs, len(MAP_CLASSES))
        else:
            self.map_aux_head = self.map_head = None

    def heads(self) -> list[nn.Module]:
        """The heads this model's task has: vehicle (main, aux), map (main, aux)."""
        return [m for m in (self.head, self.aux_head, self.map_head, self.map_aux_head) if m is not None]

    def dense_bev_modules(self) -> list[nn.Module]:
        """The dense 2-D convolution blocks on the 256 / 200 grids: the lifted volume's conv, the
        radar neck, fusion, U-Net and heads. channels_last and ``--compile`` apply to these
        (the image backbone and PTv3 are left as they are)."""
        modules: list[nn.Module] = []
        if self.camera is not None:
            modules += self.camera.dense_bev_modules()
        if self.radar is not None:
            modules.append(self.radar.neck)
        return modules + [self.fusion, self.decoder, *self.heads()]

    def bev_channels_last(self) -> "CaR1":
        """Dense BEV weights in channels_last (NHWC) memory format, which cuDNN's tensor-core
        convolutions want; their outputs then stay channels_last. Same values, same state dict
        keys; on CPU equal outputs within float rounding (tested)."""
        for module in self.dense_bev_modules():
            module.to(memory_format=torch.channels_last)
        return self

    def compile_bev(self, **options: Any) -> "CaR1":
        """``torch.compile`` each dense BEV block in place (``nn.Module.compile``: the state dict
        keeps its keys, so checkpoints do not change). ``options`` go to torch.compile."""
        for module in self.dense_bev_modules():
            module.compile(**options)
        return self

    # The three stages are separate methods so benchmarks and tools can run them apart.
    def encode_camera(self, batch: dict[str, Any]) -> torch.Tensor:
        return self.camera(batch["images"], batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"])

    def encode_radar(self, batch: dict[str, Any], voxels=None) -> torch.Tensor:
        """``voxels``: ``self.radar.prepare``'s (made here when not given)."""
        return self.radar(batch["radar_points"], batch["radar_features"], batch["radar_offsets"], voxels)

    def decode(self, camera_bev: torch.Tensor | None, radar_bev: torch.Tensor | None,
               present: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``present``: the batch's ``modality_present`` (per-sample dropout; both BEVs given)."""
        fused, weights = self.fusion(camera_bev, radar_bev, present)
        decoded = self.decoder(fused)
        out: dict[str, torch.Tensor] = {}
        if self.head is not None:
            out.update(logits_200=self.head(decoded), aux_logits=self.aux_head(fused))
        if self.map_head is not None:
            out.update(map_logits=self.map_head(decoded), map_aux_logits=self.map_aux_head(fused))
        if weights is not None:
            out["modality_weights"] = weights
        return out

    def forward(self, batch: dict[str, Any], modality: str | None = None) -> dict[str, torch.Tensor]:
        """``modality``: None = every modality this model has; "camera" / "radar" runs a fusion
        model on that sensor alone (sensor-dropout evaluation). Without ``modality``, a batch's
        ``modality_present`` drops modalities per sample (training with modality dropout)."""
        use_camera = self.camera is not None and modality in (None, "fusion", "camera")
        use_radar = self.radar is not None and modality in (None, "fusion", "radar")
        if modality not in (None, "fusion", "camera", "radar") or not (use_camera or use_radar):
            raise ValueError(f"modality {modality!r} is not available in a {self.cfg.mode!r} model")
        # radar voxelisation first: it holds the step's one host read, which queued behind the
        # camera kernels would wait for all of them; after it, the camera kernels are queued and
        # PTv3's many small launches are made while the GPU still runs them
        voxels = self.radar.prepare(batch["radar_points"], batch["radar_features"], batch["radar_offsets"]) if use_radar else None
        camera_bev = self.encode_camera(batch) if use_camera else None
        radar_bev = self.encode_radar(batch, voxels) if use_radar else None
        present = batch.get("modality_present") if use_camera and use_radar else None
        return self.decode(camera_bev, radar_bev, present)


def build_aux_head(cfg: CaR1Config, prior, out_channels: int) -> nn.Module:
    """An auxiliary head on the fused features: resampled to the 200 grid (head.aux_grid 200,
    the authors') or at the 256 grid (car1 v1)."""
    head = cfg.head
    kind = SegmentationHead if head.aux_grid == 200 else LogitHead
    return kind(cfg.fusion.channels, head.aux_channels, prior, head.convs, out_channels)


def build_car1(name_or_config: str | CaR1Config = "full", **overrides: Any) -> CaR1:
    """CaR1 from a preset name (with optional nested overrides) or a config."""
    cfg = preset(name_or_config, **overrides) if isinstance(name_or_config, str) else name_or_config
    return CaR1(cfg)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
