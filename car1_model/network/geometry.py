"""Torch-side geometry: the conventions module's grids and cameras as tensors.

Cell centres and grid_sample coordinates always come from ``car1_data.conventions`` (numpy,
float64) and are only converted here; the one piece of grid arithmetic done in torch is the
cell index of radar points (:func:`bev_cell_index`), tested against
``BevGrid.metric_to_index``.
"""
from __future__ import annotations

import numpy as np
import torch

from car1_data.conventions import BevGrid


def bev_cell_centres(grid: BevGrid) -> torch.Tensor:
    """(size, size, 2) float32 metric (x, y) of every cell centre, indexed [i, j]."""
    x, y = grid.cell_centers()
    return torch.from_numpy(np.stack([x, y], -1).astype(np.float32))


def z_bin_centres(z_range: tuple[float, float], bins: int) -> torch.Tensor:
    """(bins,) float32 centres of ``bins`` equal bins over [z_lo, z_hi) (same rule as BEV cells)."""
    lo, hi = z_range
    step = (hi - lo) / bins
    return torch.from_numpy((lo + (np.arange(bins, dtype=np.float64) + 0.5) * step).astype(np.float32))


def voxel_centres(grid: BevGrid, z_range: tuple[float, float], bins: int) -> torch.Tensor:
    """(bins * size * size, 3) float32 (x, y, z) of the lifting voxels, ordered [z, i, j]."""
    xy = bev_cell_centres(grid)
    z = z_bin_centres(z_range, bins)
    s = grid.size
    xyz = torch.cat([xy.unsqueeze(0).expand(bins, s, s, 2), z.view(bins, 1, 1, 1).expand(bins, s, s, 1)], -1)
    return xyz.reshape(-1, 3)


def resample_grid(source: BevGrid, target: BevGrid) -> torch.Tensor:
    """(1, target.size, target.size, 2) grid_sample coordinates (align_corners=False) that read a
    map laid out on ``source`` at the cell centres of ``target``."""
    x, y = target.cell_centers()
    u, v = source.metric_to_normalized(x, y)
    return torch.from_numpy(np.stack([u, v], -1).astype(np.float32)).unsqueeze(0)


def bev_cell_index(grid: BevGrid, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Torch twin of ``BevGrid.metric_to_index`` for (N, 2) metric points: (i, j, inside).

    Computed in float64 so a point on a cell edge falls where the numpy version puts it.
    """
    xy = xy.double()
    i = torch.floor((xy[:, 0] - grid.x0) / grid.resolution).long()
    j = torch.floor((xy[:, 1] - grid.y0) / grid.resolution).long()
    inside = (i >= 0) & (i < grid.size) & (j >= 0) & (j < grid.size)
    return i.clamp(0, grid.size - 1), j.clamp(0, grid.size - 1), inside


def ref_to_pixel_matrices(
    intrinsics: torch.Tensor, image_transform: torch.Tensor, cam_to_ref: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(ref_to_cam (..., 4, 4), A @ K (..., 3, 3)), both float32, built in float64.

    cam_to_ref may carry the BEV augmentation's scale, so it is inverted in general (not as a
    rigid transform). Built in float64 because bf16/fp16 would shift pixels by whole units.
    ``inv_ex``: ``inv`` would read its error flag on the host, a synchronisation every step (a
    camera pose is never singular).
    """
    ref_to_cam = torch.linalg.inv_ex(cam_to_ref.double()).inverse
    pixel = image_transform.double() @ intrinsics.double()
    return ref_to_cam.float(), pixel.float()
