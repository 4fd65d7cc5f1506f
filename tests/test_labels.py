"""Label rasterisation against shapely, on random boxes of both orientations."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from car1_data.conventions import GRID_200, GRID_256
from car1_data.labels import rasterise_max, rasterise_vehicle_labels


def _random_footprints(rng, n):
    c = rng.uniform(-60, 60, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    l, w = rng.uniform(0.3, 12, n), rng.uniform(0.3, 3, n)
    corners = []
    for sx, sy in ((1, -1), (1, 1), (-1, 1), (-1, -1)):
        dx, dy = sx * l / 2, sy * w / 2
        corners.append(c + np.stack([np.cos(yaw) * dx - np.sin(yaw) * dy, np.sin(yaw) * dx + np.cos(yaw) * dy], -1))
    return np.stack(corners, 1).astype(np.float32)


@pytest.mark.parametrize("grid", [GRID_200, GRID_256], ids=["200", "256"])
def test_rasterise_max_equals_shapely(grid):
    rng = np.random.default_rng(1)
    cx, cy = grid.cell_centers()
    for trial in range(6):
        footprints = _random_footprints(rng, 25)
        if trial % 2:
            footprints = footprints[:, ::-1]  # clockwise: flips in augmentation reverse the order
        values = rng.integers(0, 5, 25)
        expect = np.zeros(grid.shape, np.uint8)
        for polygon, value in zip(footprints.astype(np.float64), values):
            inside = shapely.intersects_xy(shapely.Polygon(polygon), cx, cy)
            expect = np.maximum(expect, np.where(inside, value, 0).astype(np.uint8))
        got = rasterise_max(footprints, values, grid)
        differ = np.argwhere(got != expect)
        # only a centre within rounding distance of an edge may go either way
        for i, j in differ:
            point = shapely.Point(cx[i, j], cy[i, j])
            assert min(shapely.Polygon(p).boundary.distance(point) for p in footprints.astype(np.float64)) < 1e-9
        assert len(differ) <= 2 and (got > 0).sum() > 100


def test_cell_centre_rule_no_half_cell_shift():
    # a 1 m x 1 m square [0, 1) x [0, 1) covers exactly the 2 x 2 cells whose centres are inside
    square = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]], np.float32)
    got = rasterise_max(square, np.array([3]), GRID_200)
    assert np.argwhere(got).tolist() == [[100, 100], [100, 101], [101, 100], [101, 101]]
    # shifted by a quarter cell it still covers the centres at 0.25 and 0.75 only
    got = rasterise_max(square + np.float32(0.125), np.array([3]), GRID_200)
    assert np.argwhere(got).tolist() == [[100, 100], [100, 101], [101, 100], [101, 101]]
    vis, target = rasterise_vehicle_labels(np.concatenate([square, square + 5]), np.array([1, 4]),
                                           np.array([True, True]), GRID_200)
    assert vis[100, 100] == 1 and target[100, 100] == 0 and target[110, 110] == 1
    empty = rasterise_max(np.zeros((0, 4, 2), np.float32), np.zeros(0), GRID_256)
    assert empty.shape == (256, 256) and not empty.any()
