"""The one source of truth for frames, grids, sensor orders and poses.

Frames
------
"ref"   the reference frame of a sample: the ego vehicle frame at the timestamp of the
        sample's LIDAR_TOP key frame (t_ref). x forward, y left, z up, metres.
Every other frame (a camera at its own timestamp, a radar sweep at its own timestamp,
global) is reached through 4x4 homogeneous matrices named ``<from>_to_<to>``: a point
p_from maps to ``p_to = A_to_B @ p_from`` (column vectors).

BEV grids
---------
A grid covers x in [x0, x0 + n*r) and y in [y0, y0 + n*r). Index [i, j]: i along x
(forward), j along y (left). Cell (i, j) has its centre at
(x0 + (i + 0.5) r, y0 + (j + 0.5) r). Code that needs a cell centre or a cell index
asks a ``BevGrid``; nobody writes that arithmetic again.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

# --------------------------------------------------------------------------- sensors

CAMERA_ORDER: tuple[str, ...] = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)
RADAR_ORDER: tuple[str, ...] = (
    "RADAR_FRONT",
    "RADAR_FRONT_LEFT",
    "RADAR_FRONT_RIGHT",
    "RADAR_BACK_LEFT",
    "RADAR_BACK_RIGHT",
)
REF_CHANNEL = "LIDAR_TOP"  # the key-frame sensor whose ego pose defines "ref"

# Native nuScenes camera image size (width, height).
IMAGE_WIDTH = 1600
IMAGE_HEIGHT = 900

# The Continental ARS408 reports at most this many clusters per sweep.
RADAR_MAX_POINTS_PER_SWEEP = 125

# ImageNet statistics, RGB order, for images scaled to [0, 1].
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

# nuScenes visibility tokens: 1 = 0-40 %, 2 = 40-60 %, 3 = 60-80 %, 4 = 80-100 %.
VISIBILITY_TOKENS: tuple[int, ...] = (1, 2, 3, 4)
# CaR1 / SimpleBEV: vehicles under 40 % visibility are not targets (their cells are ignored).
MIN_TARGET_VISIBILITY = 2
VEHICLE_CATEGORY_PREFIX = "vehicle."


# --------------------------------------------------------------------------- grids


@dataclass(frozen=True)
class BevGrid:
    """A square BEV grid in ref: ``size`` x ``size`` cells of ``resolution`` metres.

    ``x0``/``y0`` are the lower edges of the covered range, so the grid covers
    [x0, x0 + size*resolution) along x (index i) and likewise along y (index j).
    """

    name: str
    size: int
    resolution: float
    x0: float
    y0: float

    @property
    def shape(self) -> tuple[int, int]:
        return (self.size, self.size)

    @property
    def extent(self) -> float:
        return self.size * self.resolution

    @property
    def x_range(self) -> tuple[float, float]:
        return (self.x0, self.x0 + self.extent)

    @property
    def y_range(self) -> tuple[float, float]:
        return (self.y0, self.y0 + self.extent)

    def cell_centers_x(self) -> np.ndarray:
        """Metric x of the cell centres along i, float64, shape (size,)."""
        return self.x0 + (np.arange(self.size, dtype=np.float64) + 0.5) * self.resolution

    def cell_centers_y(self) -> np.ndarray:
        """Metric y of the cell centres along j, float64, shape (size,)."""
        return self.y0 + (np.arange(self.size, dtype=np.float64) + 0.5) * self.resolution

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(X, Y) of every cell centre, each (size, size), indexed [i, j]."""
        return np.meshgrid(self.cell_centers_x(), self.cell_centers_y(), indexing="ij")

    def index_to_metric(self, i: np.ndarray | float, j: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Continuous index (i, j) to metric (x, y). Integer indices give cell centres."""
        i = np.asarray(i, dtype=np.float64)
        j = np.asarray(j, dtype=np.float64)
        return self.x0 + (i + 0.5) * self.resolution, self.y0 + (j + 0.5) * self.resolution

    def metric_to_continuous_index(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) to continuous index (i, j): a cell centre maps to an integer."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return (x - self.x0) / self.resolution - 0.5, (y - self.y0) / self.resolution - 0.5

    def metric_to_index(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Metric (x, y) to the integer cell (i, j) that contains it, plus an inside mask.

        Cells are half-open: x in [x0 + i r, x0 + (i+1) r) belongs to cell i.
        Outside points get i, j clipped into range and ``inside`` False.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        i = np.floor((x - self.x0) / self.resolution).astype(np.int64)
        j = np.floor((y - self.y0) / self.resolution).astype(np.int64)
        inside = (i >= 0) & (i < self.size) & (j >= 0) & (j < self.size)
        return np.clip(i, 0, self.size - 1), np.clip(j, 0, self.size - 1), inside

    def metric_to_normalized(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) to torch ``grid_sample`` coordinates with align_corners=False.

        For an image tensor laid out [.., i, j] (H = i, W = j), grid_sample takes
        (u, v) = (coordinate along W, coordinate along H) in [-1, 1], where -1 and 1 are
        the outer edges of the border cells. So u follows y and v follows x.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        v = 2.0 * (x - self.x0) / self.extent - 1.0
        u = 2.0 * (y - self.y0) / self.extent - 1.0
        return u, v

    def describe(self) -> dict:
        """Plain-data description, for store attributes and checkpoint compatibility checks."""
        return {
            "name": self.name,
            "size": self.size,
            "resolution": self.resolution,
            "x0": self.x0,
            "y0": self.y0,
            "index_order": "[i, j]: i along x (forward), j along y (left)",
            "cell_center": "(x0 + (i + 0.5) * resolution, y0 + (j + 0.5) * resolution)",
        }


GRID_200 = BevGrid(name="200", size=200, resolution=0.5, x0=-50.0, y0=-50.0)
GRID_256 = BevGrid(name="256", size=256, resolution=0.4, x0=-51.2, y0=-51.2)
GRIDS: dict[str, BevGrid] = {g.name: g for g in (GRID_200, GRID_256)}


def grid_by_name(name: str) -> BevGrid:
    try:
        return GRIDS[str(name)]
    except KeyError:
        raise ValueError(f"unknown BEV grid {name!r}; known grids: {', '.join(GRIDS)}") from None


# --------------------------------------------------------------------------- map layers

# The nuScenes map expansion's layers car1 reads, in this order (car1_data/nuscenes/map_expansion.py):
# five polygon layers (drivable_area records hold several polygons, the others one each) and two
# line layers.
MAP_POLYGON_LAYERS: tuple[str, ...] = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area")
MAP_LINE_LAYERS: tuple[str, ...] = ("road_divider", "lane_divider")
MAP_LAYERS: tuple[str, ...] = MAP_POLYGON_LAYERS + MAP_LINE_LAYERS
# BEVFusion's six map classes (the benchmark of every BEV map table) and the layers each unites:
# the map channels of the store and the dataset, in this order.
MAP_CLASSES: tuple[str, ...] = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
MAP_CLASS_LAYERS: dict[str, tuple[str, ...]] = {
    **{name: (name,) for name in MAP_POLYGON_LAYERS}, "divider": MAP_LINE_LAYERS}
# How map geometry becomes cells (docs/conventions.md, "Map protocols"; car1_data/map_layers.py):
# ``bevfusion`` is nuscenes-devkit's get_map_mask as BEVFusion and the CaR1 authors use it,
# ``exact`` is cell centres inside polygons / within MAP_DIVIDER_HALF_WIDTH of a divider.
MAP_PROTOCOLS: tuple[str, ...] = ("bevfusion", "exact")
MAP_DIVIDER_HALF_WIDTH = 0.5  # metres on the ground: ``exact`` divider cells lie this close to a divider line


# --------------------------------------------------------------------------- poses


def quaternion_to_rotation(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix (3x3, float64) of a unit quaternion in nuScenes order (w, x, y, z).

    The quaternion is normalised first, as pyquaternion does for nuScenes records.
    """
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError("zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def quaternions_to_rotations(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z) -> (N, 3, 3) rotations: :func:`quaternion_to_rotation`
    on every row, the same float64 operations in the same order (bit-identical results)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    n = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
    if (n == 0.0).any():
        raise ValueError("zero quaternion")
    w, x, y, z = (q[:, k] / n for k in range(4))
    out = np.empty((len(q), 3, 3), dtype=np.float64)
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - z * w)
    out[:, 0, 2] = 2 * (x * z + y * w)
    out[:, 1, 0] = 2 * (x * y + z * w)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - x * w)
    out[:, 2, 0] = 2 * (x * z - y * w)
    out[:, 2, 1] = 2 * (y * z + x * w)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def make_transforms(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """(N, 4, 4) homogeneous transforms from (N, 3, 3) rotations and (N, 3) translations."""
    out = np.zeros((len(rotations), 4, 4), dtype=np.float64)
    out[:, :3, :3] = rotations
    out[:, :3, 3] = translations
    out[:, 3, 3] = 1.0
    return out


def make_transform(rotation: np.ndarray | None = None, translation: Sequence[float] | None = None) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation."""
    T = np.eye(4, dtype=np.float64)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def transform_from_record(record: dict) -> np.ndarray:
    """4x4 ``child_to_parent`` from a nuScenes record with ``translation`` and ``rotation``.

    For a calibrated_sensor record that is sensor_to_ego; for an ego_pose record ego_to_global.
    """
    return make_transform(quaternion_to_rotation(record["rotation"]), record["translation"])


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Matrix product left to right: compose(A_to_B... ) reads as in maths, A @ B @ C."""
    out = np.eye(4, dtype=np.float64)
    for T in transforms:
        out = out @ T
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (rotation transposed), exact to rounding."""
    R = T[:3, :3]
    t = T[:3, 3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points, returning (N, 3)."""
    points = np.asarray(points)
    return points @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Apply the rotation (linear part) of T to (N, 3) vectors such as velocities."""
    return np.asarray(vectors) @ T[:3, :3].T


def yaw_of_rotation(R: np.ndarray) -> np.ndarray:
    """Heading about z of rotation matrices (..., 3, 3): angle of the rotated x axis in xy."""
    R = np.asarray(R)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def microseconds_to_seconds(t_us: int | np.ndarray) -> float | np.ndarray:
    return np.asarray(t_us, dtype=np.float64) * 1e-6


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), nuScenes order, w >= 0, of a 3x3 rotation matrix.

    The inverse of ``quaternion_to_rotation`` (Shepperd's method, stable for every angle).
    """
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rotation_from_euler(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """3x3 rotation Rz(yaw) @ Ry(pitch) @ Rx(roll), radians (z up, the ego/global convention)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


# --------------------------------------------------------------------------- radar columns

# Columns of an accumulated radar point, as stored in ``radar/points`` (all float32).
# Positions and velocities are in ref; dt = t_ref - t_sweep (s); sensor = index in
# RADAR_ORDER; sweep = 0 for the key frame, 1 for the sweep before it, ...
RADAR_POINT_COLUMNS: tuple[str, ...] = (
    "x", "y", "z", "rcs", "vx_comp", "vy_comp", "vx", "vy", "dt",
    "dyn_prop", "ambig_state", "invalid_state", "pdh0", "is_quality_valid",
    "x_rms", "y_rms", "vx_rms", "vy_rms", "sensor", "sweep",
)
# Value ranges of the ARS408 state fields (one-hot sizes) and pdh0's thermometer length.
RADAR_DYN_PROP_STATES = 8
RADAR_AMBIG_STATES = 5
RADAR_INVALID_STATES = 18
RADAR_PDH0_LEVELS = 7  # pdh0 in 0..7 -> 7 thermometer bits (bit k = pdh0 > k)

# The network's radar feature vector (CaR1): xyz are coordinates only, not features.
RADAR_FEATURE_NAMES: tuple[str, ...] = (
    ("rcs", "vx_comp", "vy_comp", "dt")
    + tuple(f"dyn_prop={k}" for k in range(RADAR_DYN_PROP_STATES))
    + tuple(f"ambig_state={k}" for k in range(RADAR_AMBIG_STATES))
    + tuple(f"invalid_state={k}" for k in range(RADAR_INVALID_STATES))
    + tuple(f"pdh0>{k}" for k in range(RADAR_PDH0_LEVELS))
)
assert len(RADAR_FEATURE_NAMES) == 42
# Feature columns that are velocity vectors in ref (x, y): augmentations rotate them with positions.
RADAR_FEATURE_VELOCITY_PAIRS: tuple[tuple[int, int], ...] = ((1, 2),)
RADAR_POINT_VELOCITY_PAIRS: tuple[tuple[int, int], ...] = ((4, 5), (6, 7))


def radar_capacity(sweeps: int) -> int:
    """Rows reserved per sample: 5 radars x sweeps x the sensor's 125-cluster limit."""
    return len(RADAR_ORDER) * sweeps * RADAR_MAX_POINTS_PER_SWEEP


def is_night(description: str) -> bool:
    return "night" in description.lower()


def is_rain(description: str) -> bool:
    return "rain" in description.lower()
