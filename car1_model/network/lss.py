"""Camera features to BEV by Lift-Splat (BEVFusion's LSSTransform as the CaR1 authors configure
it), without a custom kernel.

Lift: a 1x1 depth net turns each stride-8 feature pixel into a softmax over D depth values
(d_min, d_min + step, ... < d_max: 118 for [1, 60) at 0.5 m) and C context channels. Each
(pixel, depth) pair is a frustum point; its feature is p_d * f. Splat: every frustum point is
summed into the cell of the 256 grid x ``z_bins`` height bins that contains it. Nothing follows
(the authors' ``downsample: 1`` is an identity).

Frustum geometry. Feature pixel (r, c) of an Hf x Wf map that covers the H x W network input is
the mean of an (H/Hf) x (W/Wf) block of input pixels, so its place is that block's centre:
u = (c + 0.5) W / Wf - 0.5, v = (r + 0.5) H / Hf - 0.5 (car1's convention: integer pixel
coordinates are pixel centres; the projection lifting's grid_sample(align_corners=False) reads
the same place). BEVFusion spaces them with linspace(0, W - 1, Wf) instead, up to 3.5 input
pixels off at the image borders. The point at depth d is x_cam = d · r / r_z with
r = (A·K)^-1 (u, v, 1) (A: the image augmentation, K: the intrinsics; d is the camera-frame z, as
in LSS), then x_ref = cam_to_ref · x_cam (cam_to_ref includes the BEV augmentation). The
geometry is float64 (one camera at a time), the sums float32, autocast off.

Cells follow ``car1_data.conventions``: x in [x0 + i r, x0 + (i + 1) r) is cell i
(``geometry.bev_cell_index``); z bins are [z_lo + k s, z_lo + (k + 1) s). Points outside go to
an extra dropped row (no boolean mask). BEVFusion truncates towards zero (``.long()``), which
keeps points up to one cell below each lower edge (with one 20 m z bin: z down to -30 m).

Splat without the outer product: the (D x C) feature of every pixel (0.9 GB in float32 per
sample at 6 x 40 x 100 x 118 x 80) is never held at once. The sum runs over chunks of depth
bins: ``index_add_`` of p_d ⊗ f for a few bins at a time (:func:`depth_chunk`), so at most
chunk x pixels x C values exist, in forward and in backward. The backward is written out
(an autograd Function: autograd's own ``index_add`` backward saves every chunk's source, the
outer product again): per chunk it gathers the output gradient at the chunk's cells.
"""
from __future__ import annotations

import torch
from torch import nn

from car1_data.conventions import GRID_256, BevGrid

from .config import ViewTransformConfig
from .geometry import bev_cell_index
from .layers import Conv2d, at_least_float32, float32_region

# Products (depth bins x pixels x channels) splatted at a time: 2**21 float32 = 8 MiB, as many
# depth bins as fit (one at the full size, 6 x 40 x 100 pixels x 80 channels: there the fastest
# and leanest on CPU, bench/bench_lss.py; all 118 at once for tiny's small maps).
SPLAT_CHUNK_ELEMENTS = 2**21


def depth_chunk(pixels: int, channels: int) -> int:
    """Depth bins per splat chunk: as many as keep the products within SPLAT_CHUNK_ELEMENTS."""
    return max(1, SPLAT_CHUNK_ELEMENTS // max(1, pixels * channels))


def depth_values(cfg: ViewTransformConfig, device: torch.device) -> torch.Tensor:
    """(D,) float64 LSS depths d_min + k step, k = 0 .. D - 1 (torch.arange(*dbound)'s values),
    made on the device (no host-to-device copy)."""
    return cfg.depth_range[0] + torch.arange(cfg.depth_bins, device=device, dtype=torch.float64) * cfg.depth_step


def feature_pixel_centres(image_size: tuple[int, int], feature_size: tuple[int, int], device: torch.device) -> torch.Tensor:
    """(Hf * Wf, 3) float64 homogeneous input-image pixel (u, v, 1) of each feature pixel's
    centre, row-major: u = (c + 0.5) W / Wf - 0.5, v = (r + 0.5) H / Hf - 0.5."""
    (h, w), (hf, wf) = image_size, feature_size
    u = (torch.arange(wf, device=device, dtype=torch.float64) + 0.5) * (w / wf) - 0.5
    v = (torch.arange(hf, device=device, dtype=torch.float64) + 0.5) * (h / hf) - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv, torch.ones_like(uu)], -1).reshape(-1, 3)


def frustum_rays(
    intrinsics: torch.Tensor,
    image_transform: torch.Tensor,
    cam_to_ref: torch.Tensor,
    image_size: tuple[int, int],
    feature_size: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor]:
    """(origin (B, N, 3), direction (B, N, Hf * Wf, 3)), float64, in ref: the frustum point of
    feature pixel p at depth d is origin + d * direction[p] (direction = the ray at camera z = 1)."""
    pixels = feature_pixel_centres(image_size, feature_size, intrinsics.device)
    pixel_from_cam = image_transform.double() @ intrinsics.double()
    cam_from_pixel = torch.linalg.inv_ex(pixel_from_cam).inverse  # inv_ex: no host read of an error flag
    rays = pixels @ cam_from_pixel.transpose(-1, -2)  # (B, N, P, 3) in the camera frame
    rays = rays / rays[..., 2:3]  # camera z = 1 (already 1 for affine A; exact for any homography)
    cam_to_ref = cam_to_ref.double()
    direction = rays @ cam_to_ref[..., :3, :3].transpose(-1, -2)
    return cam_to_ref[..., :3, 3], direction


def frustum_points(origin: torch.Tensor, direction: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """(..., D, P, 3) float64 frustum points from :func:`frustum_rays` and (D,) depths."""
    return origin[..., None, None, :] + depths.view(-1, 1, 1) * direction[..., None, :, :]


def cell_index(points: torch.Tensor, grid: BevGrid, z_range: tuple[float, float], z_bins: int) -> torch.Tensor:
    """Flat cell k * size² + i * size + j of (..., 3) ref points in the grid x z bins, or
    z_bins * size² for points outside (the dropped row)."""
    flat_points = points.reshape(-1, 3)
    i, j, inside = bev_cell_index(grid, flat_points[:, :2])
    lo, hi = z_range
    z = flat_points[:, 2].double()
    k = torch.floor((z - lo) / ((hi - lo) / z_bins)).long()
    inside = inside & (k >= 0) & (k < z_bins)
    s = grid.size
    flat = (k.clamp(0, z_bins - 1) * s + i) * s + j
    return torch.where(inside, flat, torch.full_like(flat, z_bins * s * s)).view(points.shape[:-1])


class _ChunkedSplat(torch.autograd.Function):
    """The splat with its own backward: autograd's ``index_add`` saves its whole source (for its
    shape), which would keep every chunk's products, the outer product again. Backward per chunk:
    g = the output gradient gathered at the chunk's cells; grad p_d = <g, f>, grad f += sum_d p_d g."""

    @staticmethod
    def forward(ctx, depth_probs, context, cells, n_cells: int, chunk: int):
        total = context.new_zeros((n_cells + 1, context.shape[1]))
        for start in range(0, depth_probs.shape[0], chunk):
            products = depth_probs[start : start + chunk, :, None] * context[None]  # (chunk, P, C)
            total.index_add_(0, cells[start : start + chunk].reshape(-1), products.flatten(0, 1))
            del products
        ctx.save_for_backward(depth_probs, context, cells)
        ctx.chunk = chunk
        return total[:n_cells]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_total):
        depth_probs, context, cells = ctx.saved_tensors
        d, p = depth_probs.shape
        grad = torch.cat([grad_total, grad_total.new_zeros((1, grad_total.shape[1]))])  # dropped row: zero
        grad_probs = torch.empty_like(depth_probs) if ctx.needs_input_grad[0] else None
        grad_context = torch.zeros_like(context) if ctx.needs_input_grad[1] else None
        for start in range(0, d, ctx.chunk):
            stop = min(start + ctx.chunk, d)
            gathered = grad.index_select(0, cells[start:stop].reshape(-1)).view(stop - start, p, -1)  # (chunk, P, C)
            if grad_probs is not None:
                grad_probs[start:stop] = (gathered * context[None]).sum(-1)
            if grad_context is not None:
                grad_context += (gathered * depth_probs[start:stop, :, None]).sum(0)
            del gathered
        return grad_probs, grad_context, None, None, None


def splat(
    depth_probs: torch.Tensor, context: torch.Tensor, cells: torch.Tensor, n_cells: int, chunk: int | None = None
) -> torch.Tensor:
    """sum over (d, p) of depth_probs[d, p] * context[p] into row cells[d, p].

    depth_probs: (D, P); context: (P, C); cells: (D, P) int64 in [0, n_cells] (n_cells: dropped).
    Returns (n_cells, C) in the inputs' dtype. Chunked over depth bins (``chunk`` at a time,
    default :func:`depth_chunk`): at most chunk * P * C products exist at a time, in forward and
    in backward."""
    chunk = depth_chunk(*context.shape) if chunk is None else chunk
    return _ChunkedSplat.apply(depth_probs, context, cells, n_cells, chunk)


class LSSTransform(nn.Module):
    """(B*N, C_in, Hf, Wf) stride-8 features + cameras -> (B, out_channels, size, size) BEV sums.
    Output channel c * z_bins + k is context channel c in height bin k."""

    def __init__(self, in_channels: int, cfg: ViewTransformConfig, grid: BevGrid = GRID_256) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.depth_bins = cfg.depth_bins
        self.context_channels = cfg.out_channels // cfg.z_bins
        self.depth_net = Conv2d(in_channels, self.depth_bins + self.context_channels, 1)

    def cells(
        self, intrinsics: torch.Tensor, image_transform: torch.Tensor, cam_to_ref: torch.Tensor,
        image_size: tuple[int, int], feature_size: tuple[int, int],
    ) -> torch.Tensor:
        """(D, B * N * Hf * Wf) int64 flat cells over the batch (sample b's rows start at
        b * z_bins * size²; B * z_bins * size² = dropped), one camera's geometry at a time."""
        b, n_cam = intrinsics.shape[:2]
        per_sample = self.cfg.z_bins * self.grid.size**2
        with float32_region(intrinsics.device):
            origin, direction = frustum_rays(intrinsics, image_transform, cam_to_ref, image_size, feature_size)
            depths = depth_values(self.cfg, intrinsics.device)
            out = []
            for cam in range(n_cam):
                points = frustum_points(origin[:, cam], direction[:, cam], depths)  # (B, D, P, 3)
                cell = cell_index(points, self.grid, self.cfg.z_range, self.cfg.z_bins)
                sample = torch.arange(b, device=cell.device).view(b, 1, 1) * per_sample
                out.append(torch.where(cell < per_sample, cell + sample, torch.full_like(cell, b * per_sample)))
            return torch.stack(out, 2).permute(1, 0, 2, 3).reshape(self.depth_bins, -1)  # (D, B, N, P) -> (D, B*N*P)

    def forward(
        self,
        features: torch.Tensor,
        intrinsics: torch.Tensor,
        image_transform: torch.Tensor,
        cam_to_ref: torch.Tensor,
        image_size: tuple[int, int],
    ) -> torch.Tensor:
        b = intrinsics.shape[0]
        hf, wf = features.shape[-2:]
        logits = self.depth_net(features)
        cells = self.cells(intrinsics, image_transform, cam_to_ref, image_size, (hf, wf))
        with float32_region(features.device):
            logits = at_least_float32(logits)
            depth = logits[:, : self.depth_bins].softmax(1)
            depth = depth.permute(1, 0, 2, 3).reshape(self.depth_bins, -1)  # (D, B*N*Hf*Wf)
            context = logits[:, self.depth_bins :].permute(0, 2, 3, 1).reshape(-1, self.context_channels)
            s, bins = self.grid.size, self.cfg.z_bins
            bev = splat(depth, context, cells, b * bins * s * s)
            bev = bev.view(b, bins, s, s, self.context_channels).permute(0, 4, 1, 2, 3).reshape(b, -1, s, s)
        return bev.contiguous().to(features.dtype)
