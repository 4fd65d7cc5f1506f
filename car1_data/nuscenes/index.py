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

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Sequence

import numpy as np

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


@dataclass(frozen=True, eq=False)
class SampleColumns(Sequence):
    """Every sample of an index as columns, S samples: a sequence of SampleInfo, each built
    when it is asked for (``columns[k]``, a slice gives a list). The columns are about 20 KB a
    sample, the SampleInfo objects of every sample would be several times that; whole-split
    questions (``camera_paths``, ``annotation_counts``, ...) read the columns directly.
    Tokens and file names are bytes; radar sweeps beyond a chain's start have
    ``radar_valid`` False."""

    root: str
    token: np.ndarray  # (S,) bytes
    scene: np.ndarray  # (S,) row in scene_name / scene_description
    scene_name: tuple[str, ...]
    scene_description: tuple[str, ...]
    timestamp: np.ndarray  # (S,) int64 t_ref
    ego_to_global: np.ndarray  # (S, 4, 4)
    global_to_ref: np.ndarray  # (S, 4, 4)
    camera_filename: np.ndarray  # (S, cameras) bytes, relative to root
    camera_timestamp: np.ndarray  # (S, cameras) int64
    camera_width: np.ndarray
    camera_height: np.ndarray
    camera_intrinsics: np.ndarray  # (S, cameras, 3, 3)
    camera_to_ref: np.ndarray  # (S, cameras, 4, 4)
    radar_valid: np.ndarray  # (S, radars, sweeps) bool
    radar_filename: np.ndarray  # (S, radars, sweeps) bytes
    radar_timestamp: np.ndarray  # (S, radars, sweeps) int64
    radar_is_key_frame: np.ndarray
    radar_dt: np.ndarray  # float64 seconds
    radar_to_ref: np.ndarray  # (S, radars, sweeps, 4, 4)
    annotation_offsets: np.ndarray  # (S + 1,) sample k's annotations are rows offsets[k]:offsets[k+1]
    annotation_token: np.ndarray  # (A,) bytes
    annotation_instance_token: np.ndarray  # (A,) bytes
    annotation_category: np.ndarray  # (A,) row in category_names
    category_names: np.ndarray  # str
    annotation_translation: np.ndarray  # (A, 3) global
    annotation_size: np.ndarray
    annotation_yaw: np.ndarray
    annotation_rotation: np.ndarray  # (A, 3, 3) in ref
    annotation_visibility: np.ndarray
    annotation_num_lidar_pts: np.ndarray
    annotation_num_radar_pts: np.ndarray

    def __len__(self) -> int:
        return len(self.token)

    def __getitem__(self, key):
        if isinstance(key, slice):
            return [self.sample(k) for k in range(*key.indices(len(self)))]
        k = int(key)
        if not -len(self) <= k < len(self):
            raise IndexError(f"sample {key} of {len(self)}")
        return self.sample(k % len(self))

    def span(self, start: int, stop: int) -> SampleColumns:
        """Samples start..stop as SampleColumns of their own (views: nothing is copied here; a
        pickle of it holds only their rows: what a prepare worker is sent for a shard)."""
        start, stop, _ = slice(start, stop).indices(len(self))
        stop = max(start, stop)
        a, b = int(self.annotation_offsets[start]), int(self.annotation_offsets[stop])
        per_sample = {name: getattr(self, name)[start:stop] for name in _PER_SAMPLE_FIELDS}
        per_annotation = {name: getattr(self, name)[a:b] for name in _PER_ANNOTATION_FIELDS}
        return dataclasses.replace(self, **per_sample, **per_annotation,
                                   annotation_offsets=self.annotation_offsets[start:stop + 1] - a)

    def sample(self, s: int) -> SampleInfo:
        root = self.root
        cameras = tuple(
            CameraFrame(channel, f"{root}/{name.decode()}", stamp, width, height, self.camera_intrinsics[s, c], self.camera_to_ref[s, c])
            for c, (channel, name, stamp, width, height) in enumerate(zip(
                CAMERA_ORDER, self.camera_filename[s].tolist(), self.camera_timestamp[s].tolist(),
                self.camera_width[s].tolist(), self.camera_height[s].tolist()))
        )
        valid, names, stamps = self.radar_valid[s].tolist(), self.radar_filename[s].tolist(), self.radar_timestamp[s].tolist()
        key_frames, dts, to_ref = self.radar_is_key_frame[s].tolist(), self.radar_dt[s].tolist(), self.radar_to_ref[s]
        radars = tuple(
            tuple(RadarSweep(channel, f"{root}/{names[r][k].decode()}", stamps[r][k], key_frames[r][k], dts[r][k], to_ref[r, k])
                  for k in range(len(valid[r])) if valid[r][k])
            for r, channel in enumerate(RADAR_ORDER)
        )
        a, b = self.annotation_offsets[s], self.annotation_offsets[s + 1]
        global_to_ref = self.global_to_ref[s]
        annotations = Annotations(
            token=_strings(self.annotation_token[a:b]),
            instance_token=_strings(self.annotation_instance_token[a:b]),
            category=self.category_names[self.annotation_category[a:b]],
            # the centre per sample as one (n, 3) @ (3, 3) product: the devkit path's exact rounding
            center=self.annotation_translation[a:b] @ global_to_ref[:3, :3].T + global_to_ref[:3, 3],
            size=self.annotation_size[a:b], yaw=self.annotation_yaw[a:b], rotation=self.annotation_rotation[a:b],
            visibility=self.annotation_visibility[a:b], num_lidar_pts=self.annotation_num_lidar_pts[a:b],
            num_radar_pts=self.annotation_num_radar_pts[a:b],
        )
        scene = int(self.scene[s])
        return SampleInfo(self.token[s].decode(), self.scene_name[scene], self.scene_description[scene], int(self.timestamp[s]),
                          self.ego_to_global[s], cameras, radars, annotations)

    # whole-split questions, from the columns
    def _paths(self, filenames: np.ndarray) -> list[str]:
        return [f"{self.root}/{name.decode()}" for name in filenames.reshape(-1).tolist()]

    def camera_paths(self) -> list[str]:
        """Every sample's camera images, sample by sample in CAMERA_ORDER."""
        return self._paths(self.camera_filename)

    def radar_key_frame_paths(self) -> list[str]:
        return self._paths(self.radar_filename[:, :, 0])

    def older_sweep_paths(self, sweeps: int) -> list[tuple[str, int]]:
        """(path, sample) of every sweep before the key frame, up to ``sweeps`` per chain."""
        valid = self.radar_valid[:, :, 1:sweeps]
        samples = np.nonzero(valid)[0].tolist()
        return list(zip(self._paths(self.radar_filename[:, :, 1:sweeps][valid]), samples))

    def annotation_counts(self) -> np.ndarray:
        return np.diff(self.annotation_offsets)

    def categories_present(self) -> list[str]:
        return sorted(self.category_names[np.unique(self.annotation_category)].tolist())


_PER_SAMPLE_FIELDS = tuple(f.name for f in dataclasses.fields(SampleColumns)
                           if f.name not in ("root", "scene_name", "scene_description", "category_names")
                           and not f.name.startswith("annotation_"))
_PER_ANNOTATION_FIELDS = tuple(f.name for f in dataclasses.fields(SampleColumns)
                               if f.name.startswith("annotation_") and f.name != "annotation_offsets")


def _strings(tokens: np.ndarray) -> np.ndarray:
    return np.array([t.decode() for t in tokens.tolist()], dtype=str).reshape(len(tokens))


@dataclass(frozen=True)
class NuScenesIndex:
    dataroot: str
    version: str
    split: str
    radar_sweeps: int
    scenes: tuple[SceneInfo, ...]
    samples: Sequence[SampleInfo]  # SampleColumns when car1 builds it (a tuple in tests' devkit reference)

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
    tables: NuScenesTables | None = None,
) -> NuScenesIndex:
    """Index every sample of ``split`` as plain data (SampleColumns: a SampleInfo is built when
    a sample is asked for). ``tables`` may pass tables already read (prepare reads them once
    for several splits); otherwise they are read here."""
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
        raise Car1InputError(f"sample {tables.sample_token[rows[s]].decode()} (scene {tables.scene_name[row_scene[s]]}) has no "
                             f"{KEY_CHANNELS[c]} record; car1 needs all 6 cameras and 5 radars")

    ego_to_global = _ego_to_global(tables, tables.data_pose[key_data[:, 0]])  # (S, 4, 4): ref -> global
    global_to_ref = np.stack([invert(T) for T in ego_to_global]) if len(rows) else np.zeros((0, 4, 4))
    t_ref = tables.data_timestamp[key_data[:, 0]]
    n_cam = len(CAMERA_ORDER)
    camera_data = key_data[:, 1:1 + n_cam]
    radar_chain = _radar_chains(tables, key_data[:, 1 + n_cam:], radar_sweeps)  # (S, 5, sweeps)
    camera_intrinsics = tables.calibration_intrinsics[tables.data_calibration[camera_data]]
    bad = np.argwhere(np.isnan(camera_intrinsics).any(axis=(2, 3)))
    if len(bad):
        s, c = bad[0]
        raise Car1InputError(f"{root / version / 'calibrated_sensor.json'}: the {CAMERA_ORDER[c]} calibration of sample "
                             f"{tables.sample_token[rows[s]].decode()} has no 3x3 camera_intrinsic; re-extract the version folder")
    radar_rows = np.maximum(radar_chain, 0)
    samples = SampleColumns(
        root=str(root),
        token=tables.sample_token[rows],
        scene=row_scene,
        scene_name=tuple(tables.scene_name.tolist()),
        scene_description=tuple(tables.scene_description.tolist()),
        timestamp=t_ref,
        ego_to_global=ego_to_global,
        global_to_ref=global_to_ref,
        camera_filename=tables.data_filename[camera_data],
        camera_timestamp=tables.data_timestamp[camera_data],
        camera_width=tables.data_width[camera_data],
        camera_height=tables.data_height[camera_data],
        camera_intrinsics=camera_intrinsics,
        camera_to_ref=np.matmul(global_to_ref[:, None], _sensor_to_global(tables, camera_data)),
        radar_valid=radar_chain != NO_ROW,
        radar_filename=tables.data_filename[radar_rows],
        radar_timestamp=tables.data_timestamp[radar_rows],
        radar_is_key_frame=tables.data_is_key_frame[radar_rows],
        radar_dt=microseconds_to_seconds(t_ref[:, None, None] - tables.data_timestamp[radar_rows]),
        radar_to_ref=np.matmul(global_to_ref[:, None, None], _sensor_to_global(tables, radar_chain)),
        category_names=tables.category_name.copy(),
        **_annotations_of_samples(tables, rows, global_to_ref),
    )
    return NuScenesIndex(str(root), version, split, radar_sweeps, scenes, samples)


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


def _annotations_of_samples(tables: NuScenesTables, sample_rows: np.ndarray, global_to_ref: np.ndarray) -> dict[str, np.ndarray]:
    """The annotation columns of SampleColumns: each sample's annotations (the sample_annotation
    records of that sample in file order, as the devkit's sample['anns']), rotations in its ref
    frame (the centres are moved per sample, when a SampleInfo is built)."""
    order = np.argsort(tables.annotation_sample, kind="stable")
    grouped = tables.annotation_sample[order]
    starts = np.searchsorted(grouped, sample_rows, side="left")
    ends = np.searchsorted(grouped, sample_rows, side="right")
    rows = np.concatenate([order[a:b] for a, b in zip(starts.tolist(), ends.tolist())] or [np.zeros(0, np.int64)])
    of_row = np.repeat(np.arange(len(sample_rows)), ends - starts)
    rotations = np.matmul(global_to_ref[:, :3, :3][of_row], quaternions_to_rotations(tables.annotation_rotation[rows]))
    return dict(
        annotation_offsets=np.concatenate([[0], np.cumsum(ends - starts)]).astype(np.int64),
        annotation_token=tables.annotation_token[rows],
        annotation_instance_token=tables.annotation_instance_token[rows],
        annotation_category=tables.annotation_category[rows],
        annotation_translation=tables.annotation_translation[rows],
        annotation_size=tables.annotation_size[rows],
        annotation_yaw=yaw_of_rotation(rotations),
        annotation_rotation=rotations,
        annotation_visibility=tables.annotation_visibility[rows],
        annotation_num_lidar_pts=tables.annotation_num_lidar_pts[rows],
        annotation_num_radar_pts=tables.annotation_num_radar_pts[rows],
    )
