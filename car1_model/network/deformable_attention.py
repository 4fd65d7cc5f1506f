"""Image branch, part 2: multi-scale deformable self-attention on ``grid_sample``, as the
authors' FeaturePyramidAttention (``fpa``: residual attention blocks only) or as a
Deformable-DETR encoder (``detr``: embeddings, FFN, LayerNorms).

Every query (a pixel of one of the FPN levels) looks at ``points`` learned locations around its
own position on every level, per head, and sums the bilinearly sampled values with softmaxed
weights. Locations are normalised to [0, 1] per level with 0 and 1 at the outer edges of the border
pixels (the ``align_corners=False`` convention), so a pixel centre (i + 0.5) / W means the same
place on every level.

Precision: the sampling offsets, the locations, the attention weights, the bilinear sampling and
its accumulation over levels and points run in float32 with autocast off (as the CUDA kernels of
Deformable-DETR accumulate in float32); a bf16 location (spacing 1/256 near 1) would be off by up
to a fifth of a pixel on a 100-pixel level. Only the value / output projections follow autocast.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import DeformableConfig
from .layers import at_least_float32, float32_region


def ms_deform_attn_sample(
    values: list[torch.Tensor], locations: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """The sampling core.

    values: per level (N, heads, head_dim, H_l, W_l); locations: (N, Q, heads, levels, points, 2)
    as (x, y) in [0, 1]; weights: (N, Q, heads, levels, points). Outside the map samples are zero.
    Returns (N, Q, heads * head_dim).
    """
    n, q, heads, levels, points, _ = locations.shape
    head_dim = values[0].shape[2]
    grids = 2.0 * locations - 1.0
    out = None
    for level, value in enumerate(values):
        grid = grids[:, :, :, level].transpose(1, 2).flatten(0, 1)  # (N*heads, Q, P, 2)
        sampled = F.grid_sample(
            value.flatten(0, 1), grid.to(value.dtype), mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (N*heads, head_dim, Q, P)
        w = weights[:, :, :, level].transpose(1, 2).flatten(0, 1).unsqueeze(1).to(sampled.dtype)
        part = (sampled * w).sum(-1)  # (N*heads, head_dim, Q)
        out = part if out is None else out + part
    return out.view(n, heads, head_dim, q).permute(0, 3, 1, 2).reshape(n, q, heads * head_dim)


class MSDeformAttention(nn.Module):
    def __init__(self, channels: int, heads: int, levels: int, points: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels {channels} not divisible by heads {heads}")
        self.heads, self.levels, self.points = heads, levels, points
        self.sampling_offsets = nn.Linear(channels, heads * levels * points * 2)
        self.attention_weights = nn.Linear(channels, heads * levels * points)
        self.value_proj = nn.Linear(channels, channels)
        self.output_proj = nn.Linear(channels, channels)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Start with each head looking in its own direction, point k at distance k+1 pixels, and
        # uniform attention: the layer begins as a fixed local aggregation (Deformable-DETR's init).
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        directions = torch.stack([angles.cos(), angles.sin()], -1)
        directions = directions / directions.abs().max(-1, keepdim=True).values
        scale = torch.arange(1, self.points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        bias = directions.view(self.heads, 1, 1, 2).repeat(1, self.levels, self.points, 1) * scale
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(
        self,
        query: torch.Tensor,
        value: torch.Tensor,
        reference: torch.Tensor,
        shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        """query, value: (N, Q, C) over all levels concatenated; reference: (N, Q, 2) (x, y) in
        [0, 1]; shapes: (H_l, W_l) per level. Returns (N, Q, C)."""
        n, q, c = query.shape
        h, lv, p = self.heads, self.levels, self.points
        v = self.value_proj(value)
        per_level = torch.split(v, [hh * ww for hh, ww in shapes], dim=1)
        with float32_region(query.device):
            values = [
                at_least_float32(x).view(n, hh, ww, h, c // h).permute(0, 3, 4, 1, 2) for x, (hh, ww) in zip(per_level, shapes)
            ]
            query = at_least_float32(query)
            offsets = self.sampling_offsets(query).view(n, q, h, lv, p, 2)
            # Offsets are in pixels of each level: divide by that level's (W, H), made on the
            # device (a tensor of host values would be a host-to-device copy every forward).
            normaliser = torch.stack([torch.stack([offsets.new_full((), ww), offsets.new_full((), hh)]) for hh, ww in shapes])
            locations = reference.to(offsets.dtype).view(n, q, 1, 1, 1, 2) + offsets / normaliser.view(1, 1, 1, lv, 1, 2)
            weights = self.attention_weights(query).view(n, q, h, lv * p).softmax(-1).view(n, q, h, lv, p)
            sampled = ms_deform_attn_sample(values, locations, weights)
        return self.output_proj(sampled.to(v.dtype))


def sine_position_embedding(height: int, width: int, channels: int, device: torch.device) -> torch.Tensor:
    """(H*W, channels) 2D sine embedding of pixel centres normalised to (0, 1): half y, half x."""
    if channels % 4:
        raise ValueError("sine position embedding needs channels divisible by 4")
    quarter = channels // 4
    ys = (torch.arange(height, device=device, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(width, device=device, dtype=torch.float32) + 0.5) / width
    freqs = 10000.0 ** (-torch.arange(quarter, device=device, dtype=torch.float32) / quarter)
    y = ys[:, None] * 2 * math.pi * freqs  # (H, quarter)
    x = xs[:, None] * 2 * math.pi * freqs
    ey = torch.cat([y.sin(), y.cos()], -1)[:, None, :].expand(height, width, 2 * quarter)
    ex = torch.cat([x.sin(), x.cos()], -1)[None, :, :].expand(height, width, 2 * quarter)
    return torch.cat([ey, ex], -1).reshape(height * width, channels)


def reference_points(shapes: list[tuple[int, int]], device: torch.device) -> torch.Tensor:
    """(Q, 2) pixel centres (x, y) in [0, 1] of every level, levels concatenated."""
    refs = []
    for hh, ww in shapes:
        ys = (torch.arange(hh, device=device, dtype=torch.float32) + 0.5) / hh
        xs = (torch.arange(ww, device=device, dtype=torch.float32) + 0.5) / ww
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        refs.append(torch.stack([gx, gy], -1).reshape(-1, 2))
    return torch.cat(refs, 0)


class DeformableEncoderLayer(nn.Module):
    """Post-norm encoder layer: deformable self-attention then FFN, each with a residual."""

    def __init__(self, channels: int, cfg: DeformableConfig, levels: int) -> None:
        super().__init__()
        self.attention = MSDeformAttention(channels, cfg.heads, levels, cfg.points)
        self.norm1 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(
            nn.Linear(channels, cfg.ffn_channels),
            nn.ReLU(inplace=True),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.ffn_channels, channels),
        )
        self.norm2 = nn.LayerNorm(channels)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, reference: torch.Tensor, shapes: list[tuple[int, int]]) -> torch.Tensor:
        x = self.norm1(x + self.dropout(self.attention(x + pos, x, reference, shapes)))
        return self.norm2(x + self.dropout(self.ffn(x)))


class DeformableEncoder(nn.Module):
    """Self-attention across the FPN levels of each image; maps in, maps of the same shapes out."""

    def __init__(self, channels: int, cfg: DeformableConfig, levels: int = 3) -> None:
        super().__init__()
        self.level_embed = nn.Parameter(torch.randn(levels, channels) * 0.02)
        self.layers = nn.ModuleList(DeformableEncoderLayer(channels, cfg, levels) for _ in range(cfg.layers))

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        n, c = features[0].shape[:2]
        device = features[0].device
        shapes = [(f.shape[-2], f.shape[-1]) for f in features]
        x = torch.cat([f.flatten(2).transpose(1, 2) for f in features], 1)  # (N, Q, C)
        pos = torch.cat(
            [sine_position_embedding(hh, ww, c, device) + self.level_embed[i] for i, (hh, ww) in enumerate(shapes)], 0
        ).to(x.dtype)
        reference = reference_points(shapes, device).unsqueeze(0).expand(n, -1, -1)
        for layer in self.layers:
            x = layer(x, pos, reference, shapes)
        out = torch.split(x, [hh * ww for hh, ww in shapes], dim=1)
        return [o.transpose(1, 2).reshape(n, c, hh, ww) for o, (hh, ww) in zip(out, shapes)]


class FeaturePyramidAttention(nn.Module):
    """The authors' ``fpa`` (bevradar layers/msda.py over mmcv's MultiScaleDeformableAttention):
    per block x = x + dropout(MSDeformAttn(query=x, value=x)) at every level's pixel centres.
    No position or level embedding (mmcv's query_pos is None), no norm, no FFN."""

    def __init__(self, channels: int, cfg: DeformableConfig, levels: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(MSDeformAttention(channels, cfg.heads, levels, cfg.points) for _ in range(cfg.layers))
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        n, c = features[0].shape[:2]
        shapes = [(f.shape[-2], f.shape[-1]) for f in features]
        x = torch.cat([f.flatten(2).transpose(1, 2) for f in features], 1)  # (N, Q, C)
        reference = reference_points(shapes, features[0].device).unsqueeze(0).expand(n, -1, -1)
        for block in self.blocks:
            x = x + self.dropout(block(x, x, reference, shapes))
        out = torch.split(x, [hh * ww for hh, ww in shapes], dim=1)
        return [o.transpose(1, 2).reshape(n, c, hh, ww) for o, (hh, ww) in zip(out, shapes)]


def build_deformable(channels: int, cfg: DeformableConfig, levels: int) -> nn.Module:
    """The self-attention over ``levels`` neck levels that ``cfg.kind`` names."""
    if cfg.kind == "fpa":
        return FeaturePyramidAttention(channels, cfg, levels)
    return DeformableEncoder(channels, cfg, levels)
