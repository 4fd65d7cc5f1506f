"""The sensor rig of the synthetic car: 6 cameras, 5 radars and LIDAR_TOP, mounted as on the
nuScenes Renault Zoe (positions and angles rounded from public calibration values), with
per-scene jitter of a few millimetres and tenths of a degree, as between real logs."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from car1_data.conventions import (
    CAMERA_ORDER,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    RADAR_ORDER,
    REF_CHANNEL,
    make_transform,
    rotation_from_euler,
)

# Camera optical frame (x right, y down, z forward) expressed in a frame whose x is the
# viewing direction, y left, z up.
_OPTICAL_TO_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# channel: (x, y, z, yaw deg, focal px). CAM_BACK has the wider lens, as in nuScenes.
CAMERA_MOUNTS: dict[str, tuple[float, float, float, float, float]] = {
    "CAM_FRONT": (1.70, 0.00, 1.51, 0.0, 1260.0),
    "CAM_FRONT_RIGHT": (1.55, -0.49, 1.52, -55.0, 1260.0),
    "CAM_BACK_RIGHT": (1.04, -0.48, 1.56, -110.0, 1255.0),
    "CAM_BACK": (0.03, 0.00, 1.57, 180.0, 800.0),
    "CAM_BACK_LEFT": (1.05, 0.48, 1.56, 110.0, 1255.0),
    "CAM_FRONT_LEFT": (1.56, 0.49, 1.51, 55.0, 1260.0),
}
# channel: (x, y, z, yaw deg)
RADAR_MOUNTS: dict[str, tuple[float, float, float, float]] = {
    "RADAR_FRONT": (3.41, 0.00, 0.51, 0.0),
    "RADAR_FRONT_LEFT": (2.42, 0.80, 0.78, 90.5),
    "RADAR_FRONT_RIGHT": (2.42, -0.80, 0.77, -90.0),
    "RADAR_BACK_LEFT": (-0.56, 0.63, 0.53, 174.8),
    "RADAR_BACK_RIGHT": (-0.56, -0.62, 0.53, -175.0),
}
LIDAR_MOUNT = (0.94, 0.00, 1.84, -90.0)  # LIDAR_TOP: x axis points to the right of the car

# Camera exposure relative to the LIDAR_TOP key frame (the spinning lidar triggers each
# camera as it sweeps past): mean offset in ms; real data shows the same pattern.
CAMERA_OFFSETS_MS: dict[str, float] = {
    "CAM_FRONT_LEFT": -44.0,
    "CAM_FRONT": -37.0,
    "CAM_FRONT_RIGHT": -29.0,
    "CAM_BACK_RIGHT": -21.0,
    "CAM_BACK": -12.0,
    "CAM_BACK_LEFT": -2.0,
}
RADAR_PERIOD_US = 74_000  # ARS408 cycle, 13.5 Hz
SAMPLE_PERIOD_US = 500_000  # key frames at 2 Hz

assert set(CAMERA_MOUNTS) == set(CAMERA_ORDER) and set(RADAR_MOUNTS) == set(RADAR_ORDER)


@dataclass(frozen=True)
class Camera:
    channel: str
    sensor_to_ego: np.ndarray  # 4x4, optical frame to ego
    intrinsic: np.ndarray  # 3x3
    width: int = IMAGE_WIDTH
    height: int = IMAGE_HEIGHT


@dataclass(frozen=True)
class Radar:
    channel: str
    sensor_to_ego: np.ndarray  # 4x4, radar frame (x forward, y left, z up) to ego


@dataclass(frozen=True)
class Rig:
    cameras: dict[str, Camera]
    radars: dict[str, Radar]
    lidar_to_ego: np.ndarray


def make_rig(rng: np.random.Generator) -> Rig:
    """One scene's calibration: the nominal mounts plus small random jitter."""
    cams = {}
    for ch in CAMERA_ORDER:
        x, y, z, yaw, f = CAMERA_MOUNTS[ch]
        t = np.array([x, y, z]) + rng.normal(0.0, 0.005, 3)
        R = rotation_from_euler(
            np.radians(yaw + rng.normal(0.0, 0.3)), np.radians(rng.normal(0.0, 0.3)), np.radians(rng.normal(0.0, 0.2))
        ) @ _OPTICAL_TO_FORWARD
        fx = f * (1.0 + rng.normal(0.0, 0.002))
        cx = IMAGE_WIDTH / 2 + rng.uniform(10.0, 35.0)
        cy = IMAGE_HEIGHT / 2 + rng.uniform(0.0, 25.0)
        K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
        cams[ch] = Camera(ch, make_transform(R, t), K)
    radars = {}
    for ch in RADAR_ORDER:
        x, y, z, yaw = RADAR_MOUNTS[ch]
        R = rotation_from_euler(np.radians(yaw + rng.normal(0.0, 0.3)))
        radars[ch] = Radar(ch, make_transform(R, [x, y, z]))
    x, y, z, yaw = LIDAR_MOUNT
    lidar = make_transform(
        rotation_from_euler(np.radians(yaw), np.radians(rng.normal(0.0, 0.5)), np.radians(rng.normal(0.0, 0.5))), [x, y, z]
    )
    return Rig(cams, radars, lidar)


SENSOR_CHANNELS: tuple[tuple[str, str], ...] = (
    tuple((ch, "camera") for ch in CAMERA_ORDER)
    + ((REF_CHANNEL, "lidar"),)
    + tuple((ch, "radar") for ch in RADAR_ORDER)
)
