"""Radar branch, part 2: PTv3 point features into the 256 BEV grid, then the radar neck.

Every radar point carries its PTv3 feature (tokens "points": its own; "voxel_mean": its voxel's);
the features of the points in a BEV cell are summed at the points' own x, y (the authors'
``scatter_to_bev_grid``: reduce "sum", 0.4 m cells; so a cell's magnitude also says how many
returns it holds). Points outside the grid inform PTv3's context but are not scattered.

Necks (``RadarBevConfig.neck``):
- "residual" (the authors' ptv3_resconv.py): two kernel_size conv-BN-GELU to ``out_channels``
  plus a kernel_size conv-BN shortcut, summed, then GELU; the convs carry a bias as theirs do.
- "pan" (car1 v1): a three-level conv pyramid (large kernels, since radar returns are sparse)
  with a top-down path (coarse context to fine cells) and a bottom-up path (fine detail back to
  coarse levels, as in PANet), whose levels are upsampled, concatenated and mixed to
  ``out_channels`` at the 256 grid.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from car1_data.conventions import GRID_256, BevGrid

from .config import PTv3Config, RadarBevConfig
from .geometry import bev_cell_index
from .layers import Conv2d, ConvBnAct
from .ptv3 import PointTransformerV3, Voxels, grid_coordinates, grid_sample_points, measure_levels, offsets_to_batch, zeros_through


def scatter_to_bev(
    point_feat: torch.Tensor, xy: torch.Tensor, batch: torch.Tensor, num_samples: int, grid: BevGrid
) -> torch.Tensor:
    """Sum (N, C) point features into (B, C, size, size) by the cell that contains each point.

    The cell indices come from float64 metric coordinates (``bev_cell_index``) and the sums are
    taken in float32 whatever the autocast dtype (returned in the features' dtype). Points outside
    the grid land in one extra row that is dropped: no boolean mask, whose size the host would
    have to read."""
    s = grid.size
    i, j, inside = bev_cell_index(grid, xy)
    outside_row = num_samples * s * s
    flat = torch.where(inside, (batch * s + i) * s + j, torch.full_like(i, outside_row))
    bev = torch.zeros((outside_row + 1, point_feat.shape[1]), dtype=torch.float32, device=point_feat.device)
    bev = bev.index_add(0, flat, point_feat.float())[:outside_row]
    return bev.view(num_samples, s, s, -1).permute(0, 3, 1, 2).contiguous().to(point_feat.dtype)


class PyramidAggregation(nn.Module):
    """(B, C_in, S, S) -> (B, out_channels, S, S) through levels at S, S/2, S/4."""

    def __init__(self, in_channels: int, cfg: RadarBevConfig) -> None:
        super().__init__()
        ch, neck, k = cfg.pyramid_channels, cfg.neck_channels, cfg.kernel_size
        self.levels = nn.ModuleList()
        previous = in_channels
        for level, c in enumerate(ch):
            stride = 1 if level == 0 else 2
            self.levels.append(nn.Sequential(ConvBnAct(previous, c, 3, stride), ConvBnAct(c, c, k)))
            previous = c
        self.lateral = nn.ModuleList(Conv2d(c, neck, 1) for c in ch)
        self.top_down = nn.ModuleList(ConvBnAct(neck, neck, 3) for _ in ch)
        self.down = nn.ModuleList(ConvBnAct(neck, neck, 3, 2) for _ in ch[1:])
        self.bottom_up = nn.ModuleList(ConvBnAct(neck, neck, 3) for _ in ch[1:])
        self.out = ConvBnAct(neck * len(ch), cfg.out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = []
        for level in self.levels:
            x = level(x)
            feats.append(x)
        td = [lat(f) for lat, f in zip(self.lateral, feats)]
        for level in range(len(td) - 2, -1, -1):
            td[level] = td[level] + F.interpolate(td[level + 1], size=td[level].shape[-2:], mode="bilinear", align_corners=False)
        td = [conv(t) for conv, t in zip(self.top_down, td)]
        bu = [td[0]]
        for level in range(1, len(td)):
            bu.append(self.bottom_up[level - 1](td[level] + self.down[level - 1](bu[-1])))
        size = bu[0].shape[-2:]
        up = [bu[0]] + [F.interpolate(b, size=size, mode="bilinear", align_corners=False) for b in bu[1:]]
        return self.out(torch.cat(up, 1))


class ResidualNeck(nn.Module):
    """(B, C_in, S, S) -> (B, out_channels, S, S): GELU(main(x) + shortcut(x)), where main is two
    k x k conv-BN-GELU and shortcut one k x k conv-BN (the authors' radar_bev_encoder and
    radar_bev_bottleneck)."""

    def __init__(self, in_channels: int, cfg: RadarBevConfig) -> None:
        super().__init__()
        c, k = cfg.out_channels, cfg.kernel_size
        self.main = nn.Sequential(ConvBnAct(in_channels, c, k, bias=True, act="gelu"), ConvBnAct(c, c, k, bias=True, act="gelu"))
        self.shortcut = ConvBnAct(in_channels, c, k, bias=True, act="none")
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.main(x) + self.shortcut(x))


def build_radar_neck(in_channels: int, cfg: RadarBevConfig) -> nn.Module:
    return ResidualNeck(in_channels, cfg) if cfg.neck == "residual" else PyramidAggregation(in_channels, cfg)


def _rename_legacy_neck_keys(state_dict, prefix, *args) -> None:
    """car1 v1 checkpoints call the neck ``pyramid``: read those keys as ``neck``."""
    for key in [k for k in state_dict if k.startswith(prefix + "pyramid.")]:
        state_dict[prefix + "neck." + key[len(prefix + "pyramid."):]] = state_dict.pop(key)


class RadarBranch(nn.Module):
    """Concatenated radar points (Pointcept offsets) -> (B, out_channels, 256, 256)."""

    def __init__(self, ptv3_cfg: PTv3Config, bev_cfg: RadarBevConfig, grid: BevGrid = GRID_256) -> None:
        super().__init__()
        self.grid = grid
        self.ptv3_cfg = ptv3_cfg
        self.ptv3 = PointTransformerV3(ptv3_cfg)
        self.neck = build_radar_neck(ptv3_cfg.out_channels, bev_cfg)
        self._register_load_state_dict_pre_hook(_rename_legacy_neck_keys)

    def prepare(self, points: torch.Tensor, features: torch.Tensor, offsets: torch.Tensor) -> Voxels | None:
        """The batch's PTv3 tokens (None without points), with the batch's one host read:
        tokens per sample at every PTv3 level. Called before the camera branch is queued, so
        PTv3's small kernels overlap camera work. Deterministic (no random numbers drawn).
        Tokens "points": every point its own token (``point_to_voxel`` None); "voxels": one
        token per occupied cell, features averaged."""
        if points.shape[0] == 0:
            return None
        cfg, num_samples = self.ptv3_cfg, offsets.shape[0]
        origin = None if cfg.grid_origin == "batch_min" else (self.grid.x0, self.grid.y0, cfg.z_min)
        batch = offsets_to_batch(offsets.long(), points.shape[0])
        levels = len(cfg.enc_depths)
        if cfg.tokens == "points":
            coords = grid_coordinates(points[:, :3], cfg.grid_size, origin)
            sizes = measure_levels(coords, batch, num_samples, levels, points_at_level0=True)
            return Voxels(coords=coords, batch=batch, feat=features, point_to_voxel=None, sizes=sizes)
        return grid_sample_points(points[:, :3], features, batch, cfg.grid_size, origin, num_samples, levels=levels)

    def point_bev(self, points: torch.Tensor, features: torch.Tensor, offsets: torch.Tensor,
                  voxels: Voxels | None = None) -> torch.Tensor:
        """The scattered (B, C_ptv3, S, S) map before the neck; ``voxels``: from ``prepare``
        (made here when not given)."""
        num_samples, n = offsets.shape[0], points.shape[0]
        if num_samples:  # checked on the device: raising here would need a host read
            torch._assert_async(offsets[-1] == n, f"radar_offsets must end at the number of radar points ({n})")
        batch = offsets_to_batch(offsets.long(), n)
        c = self.ptv3_cfg.out_channels
        if points.shape[0] == 0:  # an empty map, still reaching PTv3's parameters (zero gradients: DDP needs them)
            s = self.grid.size
            return zeros_through(self.ptv3, features, (num_samples, c, s, s))
        if voxels is None:
            voxels = self.prepare(points, features, offsets)
        token_feat = self.ptv3(voxels.feat, voxels.coords, voxels.batch, num_samples, voxels.sizes)
        point_feat = token_feat if voxels.point_to_voxel is None else token_feat[voxels.point_to_voxel]
        return scatter_to_bev(point_feat, points[:, :2], batch, num_samples, self.grid)

    def forward(self, points: torch.Tensor, features: torch.Tensor, offsets: torch.Tensor,
                voxels: Voxels | None = None) -> torch.Tensor:
        return self.neck(self.point_bev(points, features, offsets, voxels))
