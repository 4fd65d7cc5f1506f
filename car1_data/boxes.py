"""Box geometry shared by prepare (labels) and the loader (re-rasterising after augmentation)."""
from __future__ import annotations

import numpy as np


def box_corners(center: np.ndarray, size: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The 8 corners (N, 8, 3) of boxes, in the order of the devkit's ``Box.corners()``.

    ``size`` is nuScenes (w, l, h): l along the box's x axis (heading), w along its y.
    Corners 0-3 face forward (+l/2), 4-7 backward; 0, 1, 4, 5 are the top ones.
    """
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 3)
    rotation = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    w, l, h = size[:, 0:1], size[:, 1:2], size[:, 2:3]
    sx = np.array([1, 1, 1, 1, -1, -1, -1, -1], dtype=np.float64)
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    sz = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    local = np.stack([l / 2 * sx, w / 2 * sy, h / 2 * sz], axis=-1)  # (N, 8, 3)
    return np.einsum("nij,nkj->nki", rotation, local) + center[:, None, :]
