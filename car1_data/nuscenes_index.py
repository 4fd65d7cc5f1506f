"""A plain-data index of one nuScenes split.

nuscenes-devkit is opened once, here, and every sample of the split becomes plain data
(numpy arrays, str, int): no devkit object leaves this module, so worker processes never
hold a NuScenes instance (~8 GB for trainval). All geometry is expressed in "ref" (see
conventions.py): the ego frame at the sample's LIDAR_TOP key-frame timestamp.

Each sensor reading gets its transform through its *own* ego pose:
    X_to_ref = global_to_ref · ego_to_global(t_X) · sensor_to_ego(X)
which is what the devkit does for lidar multisweep, but not what many projects do for
cameras and radars.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from tqdm import tqdm

from car1_data.conventions import (
    CAMERA_ORDER,
    RADAR_ORDER,
    REF_CHANNEL,
    compose,
    invert,
    microseconds_to_seconds,
    quaternion_to_rotation,
    transform_from_record,
    yaw_of_rotation,
)
from car1_data.errors import Car1InputError

NUSCENES_TABLES: tuple[str, ...] = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)
SPLITS_FILE = "splits.json"  # optional custom splits in the version folder: {"name": [scene names]}
ALL_SCENES = "all"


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


# --------------------------------------------------------------------------- checks and splits


def check_dataroot(dataroot: str | Path, version: str) -> Path:
    """Fail with one clear line if the dataroot, version folder or a table is missing or unreadable."""
    root = Path(dataroot)
    if not root.is_dir():
        raise Car1InputError(f"--dataroot {root}: folder not found; point it at the folder that holds '{version}/', 'samples/' and 'sweeps/'")
    version_dir = root / version
    if not version_dir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "sample.json").exists())
        hint = f"versions found there: {', '.join(found)}" if found else "no version folder (one holding sample.json) found there"
        raise Car1InputError(f"--version {version}: folder {version_dir} not found; {hint}")
    for table in NUSCENES_TABLES:
        path = version_dir / f"{table}.json"
        if not path.is_file():
            raise Car1InputError(f"table {path} is missing; a nuScenes version folder needs all 13 tables")
    return root


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise Car1InputError(f"{path}: not valid JSON ({err.msg} at line {err.lineno}); re-extract the file") from None


def available_splits(dataroot: str | Path, version: str) -> dict[str, list[str]]:
    """Split name -> scene names: the devkit's predefined splits, overridden/extended by
    ``<dataroot>/<version>/splits.json`` where present."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = {name: list(scenes) for name, scenes in create_splits_scenes(verbose=False).items()}
    custom_path = Path(dataroot) / version / SPLITS_FILE
    if custom_path.is_file():
        custom = _read_json(custom_path)
        if not isinstance(custom, dict) or not all(
            isinstance(v, list) and all(isinstance(s, str) for s in v) for v in custom.values()
        ):
            raise Car1InputError(f"{custom_path}: expected an object mapping split names to lists of scene names")
        splits.update(custom)
    return splits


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
    if custom_path.is_file() and split in _read_json(custom_path):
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


def open_nuscenes(dataroot: str | Path, version: str):
    """Open the devkit once after checking the dataroot (devkit errors are assertions)."""
    root = check_dataroot(dataroot, version)
    for table in NUSCENES_TABLES:  # malformed JSON: name the file instead of a devkit traceback
        path = root / version / f"{table}.json"
        if path.stat().st_size < 64 * 1024 * 1024:
            _read_json(path)
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=version, dataroot=str(root), verbose=False)


def build_index(
    dataroot: str | Path,
    version: str,
    split: str,
    radar_sweeps: int = 7,
    limit: int | None = None,
    progress: bool = True,
    nusc=None,
) -> NuScenesIndex:
    """Index every sample of ``split`` as plain data. ``nusc`` may pass an open devkit
    instance (tests reuse one); otherwise the devkit is opened here."""
    if radar_sweeps < 1:
        raise Car1InputError(f"--radar-sweeps {radar_sweeps}: must be at least 1")
    if nusc is None:
        nusc = open_nuscenes(dataroot, version)
    root = Path(nusc.dataroot)
    scene_names = [s["name"] for s in nusc.scene]
    chosen = set(resolve_split(split, scene_names, root, version))

    scenes: list[SceneInfo] = []
    sample_tokens: list[tuple[str, dict]] = []
    for scene in nusc.scene:
        if scene["name"] not in chosen:
            continue
        log = nusc.get("log", scene["log_token"])
        scenes.append(SceneInfo(scene["token"], scene["name"], scene["description"], log["location"], scene["nbr_samples"]))
        token = scene["first_sample_token"]
        while token:
            sample_tokens.append((token, scene))
            token = nusc.get("sample", token)["next"]
    if limit is not None:
        sample_tokens = sample_tokens[: max(0, limit)]

    samples = [
        _index_sample(nusc, root, token, scene, radar_sweeps)
        for token, scene in tqdm(sample_tokens, desc=f"index {split}", unit="sample", disable=not progress, dynamic_ncols=True)
    ]
    return NuScenesIndex(str(root), version, split, radar_sweeps, tuple(scenes), tuple(samples))


def _sensor_to_global(nusc, sample_data: dict) -> np.ndarray:
    calib = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sample_data["ego_pose_token"])
    return compose(transform_from_record(pose), transform_from_record(calib))


def _index_sample(nusc, root: Path, sample_token: str, scene: dict, radar_sweeps: int) -> SampleInfo:
    sample = nusc.get("sample", sample_token)
    data = sample["data"]
    for channel in (REF_CHANNEL, *CAMERA_ORDER, *RADAR_ORDER):
        if channel not in data:
            raise Car1InputError(f"sample {sample_token} (scene {scene['name']}) has no {channel} record; car1 needs all 6 cameras and 5 radars")
    ref_sd = nusc.get("sample_data", data[REF_CHANNEL])
    t_ref = int(ref_sd["timestamp"])
    ego_to_global = transform_from_record(nusc.get("ego_pose", ref_sd["ego_pose_token"]))
    global_to_ref = invert(ego_to_global)

    cameras = []
    for channel in CAMERA_ORDER:
        sd = nusc.get("sample_data", data[channel])
        calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cameras.append(
            CameraFrame(
                channel=channel,
                path=str(root / sd["filename"]),
                timestamp=int(sd["timestamp"]),
                width=int(sd["width"]),
                height=int(sd["height"]),
                intrinsics=np.asarray(calib["camera_intrinsic"], dtype=np.float64),
                cam_to_ref=global_to_ref @ _sensor_to_global(nusc, sd),
            )
        )

    radars = []
    for channel in RADAR_ORDER:
        chain = []
        sd = nusc.get("sample_data", data[channel])
        while True:
            chain.append(
                RadarSweep(
                    channel=channel,
                    path=str(root / sd["filename"]),
                    timestamp=int(sd["timestamp"]),
                    is_key_frame=bool(sd["is_key_frame"]),
                    dt=float(microseconds_to_seconds(t_ref - int(sd["timestamp"]))),
                    sensor_to_ref=global_to_ref @ _sensor_to_global(nusc, sd),
                )
            )
            if len(chain) == radar_sweeps or not sd["prev"]:  # prev is empty at the scene start
                break
            sd = nusc.get("sample_data", sd["prev"])
        radars.append(tuple(chain))

    return SampleInfo(
        token=sample_token,
        scene_name=scene["name"],
        scene_description=scene["description"],
        timestamp=t_ref,
        ego_to_global=ego_to_global,
        cameras=tuple(cameras),
        radars=tuple(radars),
        annotations=_index_annotations(nusc, sample["anns"], global_to_ref),
    )


def _index_annotations(nusc, ann_tokens: Iterable[str], global_to_ref: np.ndarray) -> Annotations:
    records = [nusc.get("sample_annotation", t) for t in ann_tokens]
    n = len(records)
    rot_ref = global_to_ref[:3, :3]
    centers = np.array([r["translation"] for r in records], dtype=np.float64).reshape(n, 3)
    rotations = np.array([rot_ref @ quaternion_to_rotation(r["rotation"]) for r in records], dtype=np.float64).reshape(n, 3, 3)
    return Annotations(
        token=np.array([r["token"] for r in records], dtype=str),
        instance_token=np.array([r["instance_token"] for r in records], dtype=str),
        category=np.array([r["category_name"] for r in records], dtype=str),
        center=centers @ rot_ref.T + global_to_ref[:3, 3],
        size=np.array([r["size"] for r in records], dtype=np.float64).reshape(n, 3),
        yaw=yaw_of_rotation(rotations),
        rotation=rotations,
        visibility=np.array([int(r["visibility_token"] or 0) for r in records], dtype=np.int8),
        num_lidar_pts=np.array([r["num_lidar_pts"] for r in records], dtype=np.int32),
        num_radar_pts=np.array([r["num_radar_pts"] for r in records], dtype=np.int32),
    )
