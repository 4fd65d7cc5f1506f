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


def rasterise_max(footprints: np.ndarray, values: np.ndarray, grid: BevGrid, dtype=np.uint8) -> np.ndarray:
    """(size, size) map: per cell the largest ``value`` among footprints containing the
    cell centre (inside or on an edge), 0 where none does.

    Vectorised over boxes: every cell centre in each footprint's bounding window is a
    candidate (box, i, j); a candidate is inside when the cross products of the 4 edges with
    (centre - edge start) share a sign. The polygons may be convex quadrilaterals of either
    orientation (flips in augmentation reverse it).
    """
    out = np.zeros(grid.shape, dtype=dtype)
    polygons = np.asarray(footprints, dtype=np.float64).reshape(-1, 4, 2)
    values = np.asarray(values)
    keep = (values > 0) & np.isfinite(polygons).all(axis=(1, 2))
    polygons, values = polygons[keep], values[keep]
    if len(polygons) == 0:
        return out
    r = grid.resolution
    lo, hi = polygons.min(axis=1), polygons.max(axis=1)  # (n, 2)
    # candidate cells: centres within [lo, hi] (index range from the centre formula, padded by one)
    i0 = np.maximum(np.floor((lo[:, 0] - grid.x0) / r - 0.5), 0).astype(np.int64)
    i1 = np.minimum(np.ceil((hi[:, 0] - grid.x0) / r - 0.5), grid.size - 1).astype(np.int64)
    j0 = np.maximum(np.floor((lo[:, 1] - grid.y0) / r - 0.5), 0).astype(np.int64)
    j1 = np.minimum(np.ceil((hi[:, 1] - grid.y0) / r - 0.5), grid.size - 1).astype(np.int64)
    ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    counts = ni * nj
    if counts.sum() == 0:
        return out
    box = np.repeat(np.arange(len(polygons)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    i = i0[box] + local // nj[box]
    j = j0[box] + local % nj[box]
    px, py = grid.cell_centers_x()[i], grid.cell_centers_y()[j]
    poly = polygons[box]  # (m, 4, 2)
    edge = np.roll(poly, -1, axis=1) - poly
    cross = edge[:, :, 0] * (py[:, None] - poly[:, :, 1]) - edge[:, :, 1] * (px[:, None] - poly[:, :, 0])
    inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)
    np.maximum.at(out, (i[inside], j[inside]), values[box[inside]].astype(dtype))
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
