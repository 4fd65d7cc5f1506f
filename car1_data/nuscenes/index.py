"""A plain-data index of one nuScenes split.

Built from the tables as car1 reads them (``nuscenes_tables``, no nuscenes-devkit), with
vectorised joins and transforms; every sample of the split becomes plain data (numpy arrays,
str, int), so worker processes never hold table rows. The index equals the one the devkit
gives, field by field (tests/test_nuscenes_index.py builds that one as the reference). All
geometry is expressed in "ref" (see conventions.py): the ego frame at the sample's LIDAR_TOP
key-frame timestamp.

Each sensor reading gets its transform through its *own* ego pose:
    X_to_ref = global_to_ref · ego_to_global(t_X) · sensor_to_ego(X)
which is what the devkit does for lidar multisweep, but not what many projects do for
cameras and radars.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from car1_data.conventions import (
    CAMERA_ORDER,
    RADAR_ORDER,
    REF_CHANNEL,
    invert,
    make_transforms,
    microseconds_to_seconds,
    quaternions_to_rotations,
    yaw_of_rotation,
)
from car1_data.errors import Car1InputError
from car1_data.nuscenes.tables import (  # noqa: F401  (check_dataroot, NUSCENES_TABLES: part of this module's API)
    NO_ROW,
    NUSCENES_TABLES,
    SPLITS_FILE,
    NuScenesTables,
    available_splits,
    check_dataroot,
    load_tables,
    read_json,
)

ALL_SCENES = "all"
KEY_CHANNELS: tuple[str, ...] = (REF_CHANNEL, *CAMERA_ORDER, *RADAR_ORDER)  # the key-frame data a sample needs


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class CameraFrame:
    channel: str
    path: str  # absolute path of the JPEG
    timestamp: int  # microseconds
    width: int
    height: int
    intrinsics: np.ndarray  # (3, 3) float64, pixels of the original image
    cam_to_ref: np.ndarray  # (4, 4) float64, through the image's own ego pose


@dataclass(frozen=True)
class RadarSweep:
    channel: str
    path: str  # absolute path of the PCD file (may not exist: key-frame-only downloads)
    timestamp: int  # microseconds
    is_key_frame: bool
    dt: float  # t_ref - t_sweep in seconds; negative for a sweep newer than t_ref
    sensor_to_ref: np.ndarray  # (4, 4) float64, through the sweep's own ego pose


@dataclass(frozen=True)
class Annotations:
    """All annotations of a sample as columns (N rows), boxes in ref."""

    token: np.ndarray  # (N,) str
    instance_token: np.ndarray  # (N,) str
    category: np.ndarray  # (N,) str, e.g. "vehicle.car"
    center: np.ndarray  # (N, 3) float64
    size: np.ndarray  # (N, 3) float64, (w, l, h) as nuScenes: width across, length along heading
    yaw: np.ndarray  # (N,) float64, heading about z in ref
    rotation: np.ndarray  # (N, 3, 3) float64, full box rotation in ref
    visibility: np.ndarray  # (N,) int8, token 1..4 (0 where the record has none)
    num_lidar_pts: np.ndarray  # (N,) int32
    num_radar_pts: np.ndarray  # (N,) int32

    def __len__(self) -> int:
        return len(self.token)


@dataclass(frozen=True)
class SceneInfo:
    token: str
    name: str
    description: str
    location: str
    num_samples: int


@dataclass(frozen=True)
class SampleInfo:
    token: str
    scene_name: str
    scene_description: str
    timestamp: int  # t_ref, microseconds: the LIDAR_TOP key frame
    ego_to_global: np.ndarray  # (4, 4) float64: ref -> global
    cameras: tuple[CameraFrame, ...]  # in CAMERA_ORDER
    radars: tuple[tuple[RadarSweep, ...], ...]  # in RADAR_ORDER; each key frame first, then older
    annotations: Annotations


@dataclass(frozen=True)
class NuScenesIndex:
    dataroot: str
    version: str
    split: str
    radar_sweeps: int
    scenes: tuple[SceneInfo, ...]
    samples: tuple[SampleInfo, ...]

    def __len__(self) -> int:
        return len(self.samples)


# --------------------------------------------------------------------------- splits


def resolve_split(split: str, scene_names_present: Sequence[str], dataroot: str | Path, version: str) -> list[str]:
    """The scenes of ``split`` that this dataroot holds, in the dataroot's scene order."""
    present = list(scene_names_present)
    if split == ALL_SCENES:
        return present
    splits = available_splits(dataroot, version)
    if split not in splits:
        raise Car1InputError(
            f"--split {split}: no such split; choose one of: {', '.join([ALL_SCENES, *sorted(splits)])} "
            f"(or add it to {Path(dataroot) / version / SPLITS_FILE})"
        )
    wanted = set(splits[split])
    custom_path = Path(dataroot) / version / SPLITS_FILE
    if custom_path.is_file() and split in read_json(custom_path):
        missing = sorted(wanted - set(present))
        if missing:
            raise Car1InputError(f"{custom_path}: split {split!r} names scenes not in {version}: {', '.join(missing[:5])}")
    chosen = [name for name in present if name in wanted]
    if not chosen:
        raise Car1InputError(
            f"--split {split}: none of its {len(wanted)} scenes is in {Path(dataroot) / version} "
            f"(which holds {len(present)} scenes); pick a split of this version"
        )
    return chosen


# --------------------------------------------------------------------------- building


def build_index(
    dataroot: str | Path,
    version: str,
    split: str,
    radar_sweeps: int = 7,
    limit: int | None = None,
    progress: bool = True,
    tables: NuScenesTables | None = None,
) -> NuScenesIndex:
    """Index every sample of ``split`` as plain data. ``tables`` may pass tables already read
    (prepare reads them once for several splits); otherwise they are read here."""
    if radar_sweeps < 1:
        raise Car1InputError(f"--radar-sweeps {radar_sweeps}: must be at least 1")
    if tables is None:
        tables = load_tables(dataroot, version)
    root = Path(tables.dataroot)
    chosen = set(resolve_split(split, tables.scene_name.tolist(), root, version))
    scene_rows = [k for k, name in enumerate(tables.scene_name.tolist()) if name in chosen]
    scenes = tuple(
        SceneInfo(str(tables.scene_token[k]), str(tables.scene_name[k]), str(tables.scene_description[k]),
                  str(tables.scene_location[k]), int(tables.scene_num_samples[k]))
        for k in scene_rows
    )
    rows, row_scene = _scene_sample_rows(tables, scene_rows, root / version / "sample.json")
    if limit is not None:
        rows, row_scene = rows[: max(0, limit)], row_scene[: max(0, limit)]
    key_data = _key_frame_data(tables)[rows]  # (S, len(KEY_CHANNELS)) sample_data rows
    missing = np.argwhere(key_data == NO_ROW)
    if len(missing):
        s, c = missing[0]
        raise Car1InputError(f"sample {tables.sample_token[rows[s]]} (scene {tables.scene_name[row_scene[s]]}) has no "
                             f"{KEY_CHANNELS[c]} record; car1 needs all 6 cameras and 5 radars")

    ego_to_global = _ego_to_global(tables, tables.data_pose[key_data[:, 0]])  # (S, 4, 4): ref -> global
    global_to_ref = np.stack([invert(T) for T in ego_to_global]) if len(rows) else np.zeros((0, 4, 4))
    t_ref = tables.data_timestamp[key_data[:, 0]]
    stamps, filenames, root_text = tables.data_timestamp, tables.data_filename, str(root)
    n_cam = len(CAMERA_ORDER)
    camera_data = key_data[:, 1:1 + n_cam]
    radar_chain = _radar_chains(tables, key_data[:, 1 + n_cam:], radar_sweeps)  # (S, 5, sweeps)
    camera_to_ref = np.matmul(global_to_ref[:, None], _sensor_to_global(tables, camera_data))
    radar_to_ref = np.matmul(global_to_ref[:, None, None], _sensor_to_global(tables, radar_chain))
    camera_intrinsics = tables.calibration_intrinsics[tables.data_calibration[camera_data]]
    bad = np.argwhere(np.isnan(camera_intrinsics).any(axis=(2, 3)))
    if len(bad):
        s, c = bad[0]
        raise Car1InputError(f"{root / version / 'calibrated_sensor.json'}: the {CAMERA_ORDER[c]} calibration of sample "
                             f"{tables.sample_token[rows[s]]} has no 3x3 camera_intrinsic; re-extract the version folder")
    annotations = _annotations_of_samples(tables, rows, global_to_ref)

    # Python values gathered once (numpy scalar access per field is the loop's cost otherwise)
    root_text, filenames = str(root), tables.data_filename
    radar_valid = (radar_chain != NO_ROW).tolist()
    radar_rows = np.maximum(radar_chain, 0)
    radar_stamps = tables.data_timestamp[radar_rows].tolist()
    radar_key = tables.data_is_key_frame[radar_rows].tolist()
    radar_dt = microseconds_to_seconds(t_ref[:, None, None] - tables.data_timestamp[radar_rows]).tolist()
    radar_paths = [[[f"{root_text}/{filenames[sd]}" for sd in chain] for chain in sample] for sample in radar_rows.tolist()]
    camera_paths = [[f"{root_text}/{filenames[sd]}" for sd in sample] for sample in camera_data.tolist()]
    camera_stamps = tables.data_timestamp[camera_data].tolist()
    camera_width = tables.data_width[camera_data].tolist()
    camera_height = tables.data_height[camera_data].tolist()
    scene_name, scene_description = tables.scene_name.tolist(), tables.scene_description.tolist()
    sweeps_range = range(radar_sweeps)

    samples = []
    for s in tqdm(range(len(rows)), desc=f"index {split}", unit="sample", disable=not progress, dynamic_ncols=True):
        scene = int(row_scene[s])
        cameras = tuple(
            CameraFrame(channel, camera_paths[s][c], camera_stamps[s][c], camera_width[s][c], camera_height[s][c],
                        camera_intrinsics[s, c], camera_to_ref[s, c])
            for c, channel in enumerate(CAMERA_ORDER)
        )
        radars = tuple(
            tuple(
                RadarSweep(channel, radar_paths[s][r][k], radar_stamps[s][r][k], radar_key[s][r][k], radar_dt[s][r][k],
                           radar_to_ref[s, r, k])
                for k in sweeps_range if radar_valid[s][r][k]
            )
            for r, channel in enumerate(RADAR_ORDER)
        )
        samples.append(SampleInfo(
            token=tables.sample_token[rows[s]],
            scene_name=scene_name[scene],
            scene_description=scene_description[scene],
            timestamp=int(t_ref[s]),
            ego_to_global=ego_to_global[s],
            cameras=cameras,
            radars=radars,
            annotations=annotations[s],
        ))
    return NuScenesIndex(str(root), version, split, radar_sweeps, scenes, tuple(samples))


def _scene_sample_rows(tables: NuScenesTables, scene_rows: list[int], sample_file: Path) -> tuple[np.ndarray, np.ndarray]:
    """Sample rows of each scene from its first sample along ``next``, and their scene rows."""
    rows: list[int] = []
    row_scene: list[int] = []
    next_row = tables.sample_next.tolist()
    for k in scene_rows:
        row = int(tables.scene_first_sample[k])
        for _ in range(tables.num_samples + 1):
            if row == NO_ROW:
                break
            rows.append(row)
            row_scene.append(k)
            row = next_row[row]
        else:
            raise Car1InputError(f"{sample_file}: the next chain of scene {tables.scene_name[k]} loops; re-extract the version folder")
    return np.array(rows, dtype=np.int64), np.array(row_scene, dtype=np.int64)


def _key_frame_data(tables: NuScenesTables) -> np.ndarray:
    """(samples, len(KEY_CHANNELS)) the key-frame sample_data row of each sample and channel
    (the last one in file order, as the devkit's sample['data']), NO_ROW where none."""
    slot_of_sensor = np.array([KEY_CHANNELS.index(c) if c in KEY_CHANNELS else NO_ROW for c in tables.sensor_channel.tolist()],
                              dtype=np.int64)
    data = np.flatnonzero(tables.data_is_key_frame)
    slot = slot_of_sensor[tables.data_channel[data]] if len(slot_of_sensor) else np.zeros(0, np.int64)
    data, slot = data[slot != NO_ROW], slot[slot != NO_ROW]
    code = tables.data_sample[data] * len(KEY_CHANNELS) + slot
    codes, last_reversed = np.unique(code[::-1], return_index=True)
    out = np.full(tables.num_samples * len(KEY_CHANNELS), NO_ROW, dtype=np.int64)
    out[codes] = data[::-1][last_reversed]
    return out.reshape(tables.num_samples, len(KEY_CHANNELS))


def _radar_chains(tables: NuScenesTables, key_data: np.ndarray, sweeps: int) -> np.ndarray:
    """(S, radars, sweeps) sample_data rows: each key frame, then ``prev`` until ``sweeps`` or
    the scene start (NO_ROW after it)."""
    chain = np.full((*key_data.shape, sweeps), NO_ROW, dtype=np.int64)
    chain[..., 0] = key_data
    for k in range(1, sweeps):
        before = chain[..., k - 1]
        chain[..., k] = np.where(before != NO_ROW, tables.data_prev[np.maximum(before, 0)], NO_ROW)
    return chain


def _ego_to_global(tables: NuScenesTables, pose_rows: np.ndarray) -> np.ndarray:
    flat = pose_rows.reshape(-1)
    T = make_transforms(quaternions_to_rotations(tables.pose_rotation[flat]), tables.pose_translation[flat])
    return T.reshape(*pose_rows.shape, 4, 4)


def _sensor_to_global(tables: NuScenesTables, data_rows: np.ndarray) -> np.ndarray:
    """(..., 4, 4) ego_to_global(t_X) · sensor_to_ego(X) of sample_data rows (identity at NO_ROW)."""
    flat = data_rows.reshape(-1)
    valid = flat != NO_ROW
    out = np.tile(np.eye(4), (len(flat), 1, 1))
    rows = flat[valid]
    calibration = tables.data_calibration[rows]
    sensor_to_ego = make_transforms(quaternions_to_rotations(tables.calibration_rotation[calibration]),
                                    tables.calibration_translation[calibration])
    out[valid] = np.matmul(_ego_to_global(tables, tables.data_pose[rows]), sensor_to_ego)
    return out.reshape(*data_rows.shape, 4, 4)


def _annotations_of_samples(tables: NuScenesTables, sample_rows: np.ndarray, global_to_ref: np.ndarray) -> list[Annotations]:
    """Each sample's annotations (the sample_annotation records of that sample in file order,
    as the devkit's sample['anns']), moved into its ref frame."""
    order = np.argsort(tables.annotation_sample, kind="stable")
    grouped = tables.annotation_sample[order]
    starts = np.searchsorted(grouped, sample_rows, side="left")
    ends = np.searchsorted(grouped, sample_rows, side="right")
    rows = np.concatenate([order[a:b] for a, b in zip(starts.tolist(), ends.tolist())] or [np.zeros(0, np.int64)])
    bounds = np.concatenate([[0], np.cumsum(ends - starts)]).tolist()
    of_row = np.repeat(np.arange(len(sample_rows)), ends - starts)
    rot_ref = global_to_ref[:, :3, :3]
    rotations = np.matmul(rot_ref[of_row], quaternions_to_rotations(tables.annotation_rotation[rows]))
    yaw = yaw_of_rotation(rotations)
    translation = tables.annotation_translation[rows]
    token = np.array([tables.annotation_token[k] for k in rows.tolist()], dtype=str)
    instance_token = np.array([tables.annotation_instance_token[k] for k in rows.tolist()], dtype=str)
    category = tables.category_name[tables.annotation_category[rows]]
    size = tables.annotation_size[rows]
    visibility = tables.annotation_visibility[rows]
    lidar, radar = tables.annotation_num_lidar_pts[rows], tables.annotation_num_radar_pts[rows]
    out = []
    for s, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        # the centre per sample as one (n, 3) @ (3, 3) product: the devkit path's exact rounding
        out.append(Annotations(token[a:b].copy(), instance_token[a:b].copy(), category[a:b].copy(),
                               translation[a:b] @ rot_ref[s].T + global_to_ref[s, :3, 3], size[a:b], yaw[a:b],
                               rotations[a:b], visibility[a:b], lidar[a:b], radar[a:b]))
    return out
