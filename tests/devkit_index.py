"""The plain-data index built through nuscenes-devkit: the independent reference that car1's
own table reader (car1_data/nuscenes/tables.py + nuscenes_index.py) must equal field by field.

This is how car1 built its index before it read the tables itself: every join is the
devkit's (``nusc.get``, ``sample['data']``, ``sample['anns']``, ``category_name``), every
transform one record at a time.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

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
from car1_data.nuscenes.index import Annotations, CameraFrame, NuScenesIndex, RadarSweep, SampleColumns, SampleInfo, SceneInfo


def devkit_splits() -> dict[str, list[str]]:
    from nuscenes.utils.splits import create_splits_scenes

    return {name: list(scenes) for name, scenes in create_splits_scenes(verbose=False).items()}


def devkit_index(nusc, scene_names: list[str], split: str, radar_sweeps: int = 7, limit: int | None = None) -> NuScenesIndex:
    """The index of the scenes named (in the dataroot's order) through the devkit."""
    root = Path(nusc.dataroot)
    chosen = set(scene_names)
    scenes, sample_tokens = [], []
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
    samples = [_sample(nusc, root, token, scene, radar_sweeps) for token, scene in sample_tokens]
    return NuScenesIndex(str(root), nusc.version, split, radar_sweeps, tuple(scenes), tuple(samples))


def _sensor_to_global(nusc, sample_data: dict) -> np.ndarray:
    calib = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sample_data["ego_pose_token"])
    return compose(transform_from_record(pose), transform_from_record(calib))


def _sample(nusc, root: Path, sample_token: str, scene: dict, radar_sweeps: int) -> SampleInfo:
    sample = nusc.get("sample", sample_token)
    data = sample["data"]
    ref_sd = nusc.get("sample_data", data[REF_CHANNEL])
    t_ref = int(ref_sd["timestamp"])
    ego_to_global = transform_from_record(nusc.get("ego_pose", ref_sd["ego_pose_token"]))
    global_to_ref = invert(ego_to_global)
    cameras = []
    for channel in CAMERA_ORDER:
        sd = nusc.get("sample_data", data[channel])
        calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cameras.append(CameraFrame(channel, str(root / sd["filename"]), int(sd["timestamp"]), int(sd["width"]), int(sd["height"]),
                                   np.asarray(calib["camera_intrinsic"], dtype=np.float64),
                                   global_to_ref @ _sensor_to_global(nusc, sd)))
    radars = []
    for channel in RADAR_ORDER:
        chain = []
        sd = nusc.get("sample_data", data[channel])
        while True:
            chain.append(RadarSweep(channel, str(root / sd["filename"]), int(sd["timestamp"]), bool(sd["is_key_frame"]),
                                    float(microseconds_to_seconds(t_ref - int(sd["timestamp"]))),
                                    global_to_ref @ _sensor_to_global(nusc, sd)))
            if len(chain) == radar_sweeps or not sd["prev"]:
                break
            sd = nusc.get("sample_data", sd["prev"])
        radars.append(tuple(chain))
    records = [nusc.get("sample_annotation", t) for t in sample["anns"]]
    n = len(records)
    rot_ref = global_to_ref[:3, :3]
    rotations = np.array([rot_ref @ quaternion_to_rotation(r["rotation"]) for r in records], dtype=np.float64).reshape(n, 3, 3)
    annotations = Annotations(
        token=np.array([r["token"] for r in records], dtype=str),
        instance_token=np.array([r["instance_token"] for r in records], dtype=str),
        category=np.array([r["category_name"] for r in records], dtype=str),
        center=np.array([r["translation"] for r in records], dtype=np.float64).reshape(n, 3) @ rot_ref.T + global_to_ref[:3, 3],
        size=np.array([r["size"] for r in records], dtype=np.float64).reshape(n, 3),
        yaw=yaw_of_rotation(rotations),
        rotation=rotations,
        visibility=np.array([int(r["visibility_token"] or 0) for r in records], dtype=np.int8),
        num_lidar_pts=np.array([r["num_lidar_pts"] for r in records], dtype=np.int32),
        num_radar_pts=np.array([r["num_radar_pts"] for r in records], dtype=np.int32),
    )
    return SampleInfo(sample_token, scene["name"], scene["description"], t_ref, ego_to_global, tuple(cameras), tuple(radars), annotations)


def index_differences(mine, reference, path: str = "index") -> list[str]:
    """Every field where two indexes differ (arrays compared exactly, as values)."""
    out: list[str] = []
    if hasattr(reference, "__dataclass_fields__"):
        if type(mine) is not type(reference):
            return [f"{path}: {type(mine).__name__} != {type(reference).__name__}"]
        for name in reference.__dataclass_fields__:
            out += index_differences(getattr(mine, name), getattr(reference, name), f"{path}.{name}")
    elif isinstance(reference, tuple):
        # car1's samples are SampleColumns, a sequence of SampleInfo built on access: every one is compared
        if not isinstance(mine, (tuple, SampleColumns)) or len(mine) != len(reference):
            return [f"{path}: length {len(mine) if isinstance(mine, (tuple, SampleColumns)) else type(mine)} != {len(reference)}"]
        for k, (a, b) in enumerate(zip(mine, reference)):
            out += index_differences(a, b, f"{path}[{k}]")
    elif isinstance(reference, np.ndarray):
        if not isinstance(mine, np.ndarray) or mine.shape != reference.shape or mine.dtype.kind != reference.dtype.kind \
                or not np.array_equal(mine, reference):
            worst = ""
            if isinstance(mine, np.ndarray) and mine.shape == reference.shape and reference.dtype.kind == "f":
                worst = f" (max |diff| {np.max(np.abs(mine - reference)):.3g})"
            out.append(f"{path}: arrays differ{worst}")
    elif type(mine) is not type(reference) or mine != reference:
        out.append(f"{path}: {mine!r} != {reference!r}")
    return out
