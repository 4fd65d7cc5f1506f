"""Synthetic batches in the loader's layout (see car1.py): for tests, benchmarks and smoke runs.

The camera rig imitates nuScenes: six cameras at 1.5 m height looking out at the yaws below,
focal length 1266 px at 1600x900 scaled to the requested image size.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from car1_data.conventions import CAMERA_ORDER, GRID_200, GRID_256, IMAGE_HEIGHT, IMAGE_WIDTH, MAP_CLASSES, make_transform

CAMERA_YAW_DEG = {
    "CAM_FRONT_LEFT": 55.0,
    "CAM_FRONT": 0.0,
    "CAM_FRONT_RIGHT": -55.0,
    "CAM_BACK_LEFT": 110.0,
    "CAM_BACK": 180.0,
    "CAM_BACK_RIGHT": -110.0,
}


def camera_to_ego(yaw_deg: float, position: tuple[float, float, float] = (0.0, 0.0, 1.5)) -> np.ndarray:
    """4x4 camera -> ego for an upright camera (x right, y down, z forward) looking along yaw."""
    yaw = math.radians(yaw_deg)
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return make_transform(np.stack([right, down, forward], 1), position)


def pinhole(width: int, height: int, focal: float) -> np.ndarray:
    """K with the principal point at the image centre (pixel centres at integer coordinates)."""
    return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])


def synthetic_batch(
    batch_size: int = 1,
    image_size: tuple[int, int] = (64, 160),
    points_per_sample: int | list[int] = 200,
    feature_channels: int = 42,
    seed: int = 0,
    map_layers: bool = False,
) -> dict:
    """Random images, the nuScenes-like rig, random radar points within 60 m, random targets;
    ``map_layers``: also map_200 / map_256 (B, 6, n, n) uint8 0/1, each class with its own
    share of positive cells (drawn after everything else: the other keys do not change)."""
    gen = torch.Generator().manual_seed(seed)
    h, w = image_size
    counts = [points_per_sample] * batch_size if isinstance(points_per_sample, int) else list(points_per_sample)
    scale = w / IMAGE_WIDTH
    k = torch.from_numpy(pinhole(IMAGE_WIDTH, IMAGE_HEIGHT, 1266.0)).float()
    # Resize to the network width and crop the bottom rows: A maps stored pixels to network pixels.
    a = torch.tensor([[scale, 0.0, 0.5 * scale - 0.5], [0.0, scale, 0.5 * scale - 0.5 - (IMAGE_HEIGHT * scale - h)], [0.0, 0.0, 1.0]])
    cams = torch.from_numpy(np.stack([camera_to_ego(CAMERA_YAW_DEG[c]) for c in CAMERA_ORDER])).float()
    n_cam = len(CAMERA_ORDER)
    total = sum(counts)
    radius = 60.0 * torch.rand(total, generator=gen).sqrt()
    angle = 2 * math.pi * torch.rand(total, generator=gen)
    points = torch.stack([radius * angle.cos(), radius * angle.sin(), 0.5 + 0.2 * torch.randn(total, generator=gen)], 1)
    batch = {
        "images": torch.randn(batch_size, n_cam, 3, h, w, generator=gen),
        "intrinsics": k.expand(batch_size, n_cam, 3, 3).clone(),
        "image_transform": a.expand(batch_size, n_cam, 3, 3).clone(),
        "cam_to_ref": cams.expand(batch_size, n_cam, 4, 4).clone(),
        "radar_points": points,
        "radar_features": torch.randn(total, feature_channels, generator=gen),
        "radar_offsets": torch.tensor(np.cumsum(counts), dtype=torch.long) if counts else torch.zeros(0, dtype=torch.long),
        "target_200": (torch.rand(batch_size, 1, GRID_200.size, GRID_200.size, generator=gen) > 0.9).float(),
        "valid_200": (torch.rand(batch_size, 1, GRID_200.size, GRID_200.size, generator=gen) > 0.05).float(),
        "target_256": (torch.rand(batch_size, 1, GRID_256.size, GRID_256.size, generator=gen) > 0.9).float(),
        "valid_256": (torch.rand(batch_size, 1, GRID_256.size, GRID_256.size, generator=gen) > 0.05).float(),
        "token": [f"synthetic-{seed}-{i}" for i in range(batch_size)],
    }
    if map_layers:
        share = torch.tensor(MAP_CLASS_SHARES).view(1, -1, 1, 1)
        for grid in (GRID_200, GRID_256):
            draws = torch.rand(batch_size, len(MAP_CLASSES), grid.size, grid.size, generator=gen)
            batch[f"map_{grid.name}"] = (draws < share).to(torch.uint8)
    return batch


# positive share of each map class in synthetic map layers (MAP_CLASSES order)
MAP_CLASS_SHARES: tuple[float, ...] = (0.4, 0.05, 0.1, 0.02, 0.05, 0.08)
