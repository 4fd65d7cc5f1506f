"""BEV labels: box footprints rasterised at cell centres, exactly.

A box's footprint is its bottom rectangle in ref, projected onto the xy plane (the bottom
4 corners). A cell belongs to a box when the cell's centre lies inside the footprint or on
its edge: no integer truncation of corners, no half-cell shift. The same function serves
prepare (stored masks) and the loader (re-rasterising after BEV augmentation), so both
agree bit for bit on the same footprints.
"""
from __future__ import annotations

import numpy as np

from car1_data.boxes import box_corners
from car1_data.conventions import MIN_TARGET_VISIBILITY, VEHICLE_CATEGORY_PREFIX, BevGrid

BOTTOM_CORNERS = (2, 3, 7, 6)  # devkit corner order: bottom face, in order around the rectangle


def box_footprints(center: np.ndarray, size: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 4, 2) float32 xy of each box's bottom rectangle, corners in order around it.

    float32 because the store keeps them so: labels made in prepare and in the loader
    start from the very same numbers.
    """
    corners = box_corners(center, size, rotation)  # (N, 8, 3)
    return corners[:, BOTTOM_CORNERS, :2].astype(np.float32)


def _inside_convex(px: np.ndarray, py: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Points (any shape) inside or on a convex polygon (K, 2) of either orientation."""
    poly = polygon.astype(np.float64)
    nxt = np.roll(poly, -1, axis=0)
    # cross product of each edge with (point - edge start); same sign for all edges = inside
    cross = (nxt[:, 0] - poly[:, 0])[:, None] * (py.ravel()[None, :] - poly[:, 1, None]) - (
        nxt[:, 1] - poly[:, 1]
    )[:, None] * (px.ravel()[None, :] - poly[:, 0, None])
    inside = (cross >= 0).all(axis=0) | (cross <= 0).all(axis=0)
    return inside.reshape(px.shape)


def rasterise_max(footprints: np.ndarray, values: np.ndarray, grid: BevGrid, dtype=np.uint8) -> np.ndarray:
    """(size, size) map: per cell the largest ``value`` among footprints containing the
    cell centre, 0 where none does. Only cells in each footprint's bounding box are tested."""
    out = np.zeros(grid.shape, dtype=dtype)
    cx = grid.cell_centers_x()
    cy = grid.cell_centers_y()
    r = grid.resolution
    for polygon, value in zip(np.asarray(footprints), np.asarray(values)):
        if value <= 0 or not np.isfinite(polygon).all():
            continue
        lo = polygon.min(axis=0).astype(np.float64)
        hi = polygon.max(axis=0).astype(np.float64)
        # candidate cells: centres within [lo, hi] (index range from the centre formula, padded by one)
        i0 = max(int(np.floor((lo[0] - grid.x0) / r - 0.5)), 0)
        i1 = min(int(np.ceil((hi[0] - grid.x0) / r - 0.5)), grid.size - 1)
        j0 = max(int(np.floor((lo[1] - grid.y0) / r - 0.5)), 0)
        j1 = min(int(np.ceil((hi[1] - grid.y0) / r - 0.5)), grid.size - 1)
        if i0 > i1 or j0 > j1:
            continue
        px, py = np.meshgrid(cx[i0:i1 + 1], cy[j0:j1 + 1], indexing="ij")
        inside = _inside_convex(px, py, polygon)
        window = out[i0:i1 + 1, j0:j1 + 1]
        np.maximum(window, np.where(inside, value, 0).astype(dtype), out=window)
    return out


def vehicle_mask(categories: np.ndarray, vehicle_categories: tuple[str, ...] | None = None) -> np.ndarray:
    """Which annotations count as vehicles: every ``vehicle.*`` category by default."""
    categories = np.asarray(categories).astype(str)
    if vehicle_categories is None:
        return np.char.startswith(categories, VEHICLE_CATEGORY_PREFIX)
    return np.isin(categories, np.asarray(vehicle_categories))


def rasterise_vehicle_labels(footprints: np.ndarray, visibility: np.ndarray, is_vehicle: np.ndarray,
                             grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """(visibility map, vehicle target) on ``grid``.

    visibility map: the highest visibility token (1..4) among vehicle footprints covering
    the cell centre, 0 elsewhere. target: 1 where that is >= MIN_TARGET_VISIBILITY.
    A cell with visibility 1 is covered only by barely visible vehicles: losses and IoU
    ignore it.
    """
    vis = np.where(np.asarray(is_vehicle, dtype=bool), np.asarray(visibility), 0)
    visibility_map = rasterise_max(footprints, vis, grid)
    return visibility_map, (visibility_map >= MIN_TARGET_VISIBILITY).astype(np.uint8)
