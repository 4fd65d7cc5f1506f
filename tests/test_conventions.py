"""Grids and pose helpers against hand computations and pyquaternion."""
from __future__ import annotations

import numpy as np
import pytest
from pyquaternion import Quaternion

from car1_data.conventions import (
    CAMERA_ORDER,
    GRID_200,
    GRID_256,
    RADAR_ORDER,
    compose,
    grid_by_name,
    invert,
    make_transform,
    quaternion_to_rotation,
    rotate_vectors,
    transform_from_record,
    transform_points,
    yaw_of_rotation,
)


def test_grid_definitions_by_hand():
    assert GRID_200.shape == (200, 200) and GRID_200.x_range == (-50.0, 50.0)
    assert GRID_256.shape == (256, 256) and GRID_256.y_range == pytest.approx((-51.2, 51.2))
    x, y = GRID_200.cell_centers()
    assert x[0, 0] == -49.75 and y[0, 0] == -49.75 and x[199, 0] == 49.75 and y[0, 199] == 49.75
    assert x[3, 7] == -50 + 3.5 * 0.5 and y[3, 7] == -50 + 7.5 * 0.5  # i along x, j along y
    x, y = GRID_256.cell_centers()
    assert x[0, 0] == pytest.approx(-51.0) and x[128, 0] == pytest.approx(0.2)
    assert grid_by_name("256") is GRID_256
    with pytest.raises(ValueError, match="unknown BEV grid"):
        grid_by_name("300")


@pytest.mark.parametrize("grid", [GRID_200, GRID_256])
def test_metric_index_maps_round_trip(grid):
    i, j = np.meshgrid(np.arange(grid.size), np.arange(grid.size), indexing="ij")
    x, y = grid.index_to_metric(i, j)
    ci, cj = grid.metric_to_continuous_index(x, y)
    np.testing.assert_allclose(ci, i, atol=1e-9)
    np.testing.assert_allclose(cj, j, atol=1e-9)
    ii, jj, inside = grid.metric_to_index(x, y)
    assert inside.all() and (ii == i).all() and (jj == j).all()
    # half-open cells: the lower edge belongs to the cell, the upper edge to the next one
    # (checked where edges are exact binary numbers: 0.4 m edges are not representable)
    if grid is not GRID_200:
        return
    r = grid.resolution
    ii, _, inside = grid.metric_to_index(np.array([grid.x0, grid.x0 + r, grid.x0 + grid.extent]), np.zeros(3))
    assert ii.tolist()[:2] == [0, 1] and inside.tolist() == [True, True, False]


def test_normalized_coordinates_match_grid_sample():
    import torch
    import torch.nn.functional as F

    grid = GRID_256
    field = torch.arange(grid.size * grid.size, dtype=torch.float64).reshape(1, 1, grid.size, grid.size)
    i, j = np.array([0, 5, 255, 100]), np.array([0, 200, 3, 100])
    x, y = grid.index_to_metric(i, j)
    u, v = grid.metric_to_normalized(x, y)
    sample_at = torch.tensor(np.stack([u, v], -1)[None, None], dtype=torch.float64)
    got = F.grid_sample(field, sample_at, mode="bilinear", align_corners=False)[0, 0, 0].numpy()
    np.testing.assert_allclose(got, field[0, 0, i, j].numpy(), atol=1e-6)


def test_pose_helpers_against_pyquaternion():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = Quaternion(rng.normal(size=4)).normalised
        t = rng.normal(size=3) * 10
        T = transform_from_record({"rotation": list(q.elements), "translation": list(t)})
        np.testing.assert_allclose(T[:3, :3], q.rotation_matrix, atol=1e-12)
        p = rng.normal(size=(5, 3))
        np.testing.assert_allclose(transform_points(T, p), np.array([q.rotate(v) + t for v in p]), atol=1e-12)
        np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(invert(T), np.linalg.inv(T), atol=1e-12)
        np.testing.assert_allclose(rotate_vectors(T, p), np.array([q.rotate(v) for v in p]), atol=1e-12)
    A = make_transform(quaternion_to_rotation([np.cos(0.2), 0, 0, np.sin(0.2)]), [1, 2, 3])
    B = make_transform(None, [4, 5, 6])
    np.testing.assert_allclose(compose(A, B), A @ B)
    assert yaw_of_rotation(A[:3, :3]) == pytest.approx(0.4)
    # unnormalised quaternions are normalised, as pyquaternion does for nuScenes records
    np.testing.assert_allclose(quaternion_to_rotation([2, 0, 0, 0]), np.eye(3))


def test_sensor_orders():
    assert len(CAMERA_ORDER) == 6 and len(set(CAMERA_ORDER)) == 6 and CAMERA_ORDER[1] == "CAM_FRONT"
    assert len(RADAR_ORDER) == 5 and RADAR_ORDER[0] == "RADAR_FRONT"
