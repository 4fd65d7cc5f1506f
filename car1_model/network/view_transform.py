"""Camera features to BEV: :func:`build_view_transform` picks ``view.kind``, "lss"
(car1_model/network/lss.py, the authors' network) or "projection", here: voxel centres projected into
the images (SimpleBEV style, the paper's prose).

The voxels are the 256 BEV grid's cells times ``z_bins`` height bins in ref. Each voxel centre
is taken into every camera with the inverse of cam_to_ref and projected with A @ K (A: the image
augmentation's pixel transform). Where it lies 1-60 m in front of the camera and inside the
image, the stride-8 feature map is sampled bilinearly there; a voxel's feature is the mean over
the cameras that see it (zero where none does). Z is then folded into channels.

Pixel convention: integer pixel coordinates are pixel centres, so the image covers
u in [-0.5, W - 0.5); with ``align_corners=False`` this is grid_sample's [-1, 1).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from car1_data.conventions import GRID_256, BevGrid

from .config import ViewTransformConfig
from .geometry import ref_to_pixel_matrices, voxel_centres
from .layers import Conv2d, ConvBnAct, float32_region
from .lss import LSSTransform


def lift_to_voxels(
    features: torch.Tensor,
    voxels: torch.Tensor,
    ref_to_cam: torch.Tensor,
    pixel_from_cam: torch.Tensor,
    image_size: tuple[int, int],
    depth_range: tuple[float, float],
) -> torch.Tensor:
    """Mean over seeing cameras of bilinearly sampled features at projected voxel centres.

    features: (B, N_cam, C, Hf, Wf) maps covering the whole (H, W) network-input image;
    voxels: (V, 3) in ref; ref_to_cam: (B, N_cam, 4, 4); pixel_from_cam: (B, N_cam, 3, 3) = A @ K.
    Returns (B, C, V) float32. Cameras are accumulated one at a time so that memory stays at a
    few (B, C, V) buffers whatever the number of cameras.
    """
    b, n_cam, c = features.shape[:3]
    height, width = image_size
    d_min, d_max = depth_range
    with float32_region(features.device):
        voxels = voxels.float()
        homogeneous = torch.cat([voxels, voxels.new_ones(voxels.shape[0], 1)], 1).t()  # (4, V)
        total = features.new_zeros((b, c, voxels.shape[0]), dtype=torch.float32)
        seen = features.new_zeros((b, 1, voxels.shape[0]), dtype=torch.float32)
        for cam in range(n_cam):
            in_cam = ref_to_cam[:, cam].float() @ homogeneous  # (B, 4, V)
            depth = in_cam[:, 2]
            pix = pixel_from_cam[:, cam].float() @ in_cam[:, :3]  # (B, 3, V)
            # Guard the division only; points behind the camera are masked by depth below.
            w = torch.where(pix[:, 2].abs() < 1e-6, torch.full_like(pix[:, 2], 1e-6), pix[:, 2])
            u, v = pix[:, 0] / w, pix[:, 1] / w
            gx = (u + 0.5) * (2.0 / width) - 1.0
            gy = (v + 0.5) * (2.0 / height) - 1.0
            valid = (depth >= d_min) & (depth <= d_max) & (gx >= -1) & (gx < 1) & (gy >= -1) & (gy < 1)
            grid = torch.stack([gx, gy], -1).unsqueeze(1)  # (B, 1, V, 2)
            # "border": a voxel inside the image but near its edge must not fade towards zero.
            sampled = F.grid_sample(features[:, cam].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
            mask = valid.unsqueeze(1).float()
            total = total + sampled[:, :, 0] * mask
            seen = seen + mask
        return total / seen.clamp(min=1.0)


class ViewTransform(nn.Module):
    """(B*6, C, H/8, W/8) stride-8 features + cameras -> (B, out_channels, 256, 256) BEV."""

    def __init__(self, in_channels: int, cfg: ViewTransformConfig, grid: BevGrid = GRID_256) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.reduce = Conv2d(in_channels, cfg.lift_channels, 1)  # reduce before lifting: memory
        self.register_buffer("voxels", voxel_centres(grid, cfg.z_range, cfg.z_bins), persistent=False)
        self.bev_conv = ConvBnAct(cfg.lift_channels * cfg.z_bins, cfg.out_channels, 3)

    def lift(
        self,
        features: torch.Tensor,
        intrinsics: torch.Tensor,
        image_transform: torch.Tensor,
        cam_to_ref: torch.Tensor,
        image_size: tuple[int, int],
    ) -> torch.Tensor:
        """(B, N_cam, C, Hf, Wf) -> (B, C * z_bins, size, size), channel index = c * z_bins + z.
        Lifted in float32 (autocast off), returned in the features' dtype."""
        with float32_region(features.device):
            ref_to_cam, pixel_from_cam = ref_to_pixel_matrices(intrinsics, image_transform, cam_to_ref)
        volume = lift_to_voxels(features, self.voxels, ref_to_cam, pixel_from_cam, image_size, self.cfg.depth_range)
        b, c = volume.shape[:2]
        s = self.grid.size
        return volume.view(b, c * self.cfg.z_bins, s, s).to(features.dtype)

    def forward(
        self,
        features: torch.Tensor,
        intrinsics: torch.Tensor,
        image_transform: torch.Tensor,
        cam_to_ref: torch.Tensor,
        image_size: tuple[int, int],
    ) -> torch.Tensor:
        b, n_cam = intrinsics.shape[:2]
        reduced = self.reduce(features)
        reduced = reduced.view(b, n_cam, *reduced.shape[1:])
        return self.bev_conv(self.lift(reduced, intrinsics, image_transform, cam_to_ref, image_size))


def build_view_transform(in_channels: int, cfg: ViewTransformConfig, grid: BevGrid = GRID_256) -> nn.Module:
    """The lifting ``cfg.kind`` names, from ``in_channels`` stride-8 features to ``cfg.out_channels``."""
    return LSSTransform(in_channels, cfg, grid) if cfg.kind == "lss" else ViewTransform(in_channels, cfg, grid)
