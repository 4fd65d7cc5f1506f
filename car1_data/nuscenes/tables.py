"""The JSON tables of a nuScenes version folder, read without nuscenes-devkit, as columns.

Each table is decoded with msgspec into small typed records holding only the fields car1
uses (the other fields are skipped by the decoder, never built), turned into numpy columns at
once and let go, so peak memory is about one table's records rather than every table's
dicts. Token references become row indices by a sorted join (``searchsorted``): a reference to
a token that is not in its table is a broken dataroot and gives one line naming the file,
the field and the record.

The joins are the devkit's (``NuScenes.__make_reverse_index__``): a sample_data record's
channel comes from its calibrated_sensor's sensor; a sample's key-frame data per channel is
the last key-frame sample_data record of that sample and channel in file order; a sample's
annotations are the sample_annotation records of that sample in file order; an annotation's
category comes from its instance. Where a token occurs twice in a table the last record wins,
as in the devkit's token map.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from itertools import chain, repeat
from operator import attrgetter
from pathlib import Path

import msgspec
import numpy as np

from car1_data.errors import Car1InputError

NUSCENES_TABLES: tuple[str, ...] = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)
SPLITS_FILE = "splits.json"  # optional custom splits in the version folder: {"name": [scene names]}
NO_ROW = -1  # an empty reference ("" in prev / next) or a join that found nothing


# --------------------------------------------------------------------------- records as decoded


class _Scene(msgspec.Struct, gc=False):
    token: str
    name: str
    description: str
    log_token: str
    nbr_samples: int
    first_sample_token: str


class _Log(msgspec.Struct, gc=False):
    token: str
    location: str


class _Sample(msgspec.Struct, gc=False):
    token: str
    timestamp: int
    next: str


class _SampleData(msgspec.Struct, gc=False):
    token: str
    sample_token: str
    ego_pose_token: str
    calibrated_sensor_token: str
    timestamp: int
    is_key_frame: bool
    filename: str
    prev: str
    width: int = 0
    height: int = 0


class _Pose(msgspec.Struct, gc=False):
    token: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


class _Calibration(msgspec.Struct, gc=False):
    token: str
    sensor_token: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    camera_intrinsic: list[list[float]] = []


class _Sensor(msgspec.Struct, gc=False):
    token: str
    channel: str


class _Annotation(msgspec.Struct, gc=False):
    token: str
    sample_token: str
    instance_token: str
    translation: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    num_lidar_pts: int
    num_radar_pts: int
    visibility_token: str = ""


class _Instance(msgspec.Struct, gc=False):
    token: str
    category_token: str


class _Category(msgspec.Struct, gc=False):
    token: str
    name: str


class _Token(msgspec.Struct, gc=False):
    token: str


# --------------------------------------------------------------------------- columns


class TokenRows:
    """Token -> row of one table (the last record with that token wins, as in the devkit)."""

    def __init__(self, tokens: list[str]) -> None:
        self.row_of = dict(zip(tokens, range(len(tokens))))

    def rows(self, queries: list[str], where: str, allow_empty: bool = False) -> np.ndarray:
        """Row of each query token; ``where`` names the referring file and field for the
        error. Empty tokens give NO_ROW where allowed (prev / next at a chain's end)."""
        out = np.fromiter(map(self.row_of.get, queries, repeat(NO_ROW)), dtype=np.int64, count=len(queries))
        bad = np.flatnonzero(out == NO_ROW)
        if len(bad) and not (allow_empty and all(queries[k] == "" for k in bad.tolist())):
            first = next(k for k in bad.tolist() if not (allow_empty and queries[k] == ""))
            raise Car1InputError(f"{where} of record {first} is {queries[first]!r}, which is not in its table; "
                                 f"the tables are inconsistent: re-extract the version folder")
        return out


@dataclass(frozen=True)
class NuScenesTables:
    """The columns of one version folder that car1's index needs. Row indices refer to the
    row order of the named table's file; NO_ROW (-1) is an empty reference."""

    dataroot: str
    version: str
    # scene
    scene_token: np.ndarray
    scene_name: np.ndarray
    scene_description: np.ndarray
    scene_location: np.ndarray  # via log
    scene_num_samples: np.ndarray
    scene_first_sample: np.ndarray  # row in sample
    # sample
    sample_token: list[str]
    sample_next: np.ndarray  # row in sample or NO_ROW
    # sample_data
    data_sample: np.ndarray  # row in sample
    data_pose: np.ndarray  # row in ego_pose
    data_calibration: np.ndarray  # row in calibrated_sensor
    data_channel: np.ndarray  # row in sensor
    data_timestamp: np.ndarray  # int64 microseconds
    data_is_key_frame: np.ndarray  # bool
    data_filename: list[str]  # strings as lists: the decoded records' own str objects, no copies
    data_prev: np.ndarray  # row in sample_data or NO_ROW
    data_width: np.ndarray
    data_height: np.ndarray
    # ego_pose and calibrated_sensor: (N, 3) translation, (N, 4) quaternion w x y z
    pose_translation: np.ndarray
    pose_rotation: np.ndarray
    calibration_translation: np.ndarray
    calibration_rotation: np.ndarray
    calibration_intrinsics: np.ndarray  # (N, 3, 3), NaN for sensors without one
    calibration_sensor: np.ndarray  # row in sensor
    sensor_channel: np.ndarray  # str
    # sample_annotation
    annotation_token: list[str]
    annotation_sample: np.ndarray  # row in sample
    annotation_instance_token: list[str]
    annotation_category: np.ndarray  # row in category (via instance)
    annotation_translation: np.ndarray
    annotation_size: np.ndarray
    annotation_rotation: np.ndarray
    annotation_visibility: np.ndarray  # int8 token 1..4, 0 where the record has none
    annotation_num_lidar_pts: np.ndarray
    annotation_num_radar_pts: np.ndarray
    category_name: np.ndarray

    @property
    def num_samples(self) -> int:
        return len(self.sample_token)


def check_dataroot(dataroot: str | Path, version: str) -> Path:
    """Fail with one clear line if the dataroot, version folder or a table is missing."""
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


def _decode(path: Path, record_type: type) -> list:
    try:
        return msgspec.json.decode(path.read_bytes(), type=list[record_type])
    except msgspec.ValidationError as err:
        raise Car1InputError(f"{path}: not a nuScenes {path.stem} table ({err}); re-extract the file") from None
    except msgspec.DecodeError as err:
        raise Car1InputError(f"{path}: not valid JSON ({err}); re-extract the file") from None


def read_json(path: Path):
    """A small JSON file (splits.json) with a one-line error."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise Car1InputError(f"{path}: not valid JSON ({err.msg} at line {err.lineno}); re-extract the file") from None


def _floats(records: list, field: str, width: int) -> np.ndarray:
    """(N, width) float64 of a fixed-length field (np.fromiter: much faster than np.array of tuples)."""
    values = chain.from_iterable(map(attrgetter(field), records))
    return np.fromiter(values, dtype=np.float64, count=len(records) * width).reshape(len(records), width)


def _column(records: list, field: str, dtype) -> np.ndarray:
    return np.fromiter(map(attrgetter(field), records), dtype=dtype, count=len(records))


def load_tables(dataroot: str | Path, version: str) -> NuScenesTables:
    """Read the tables car1 needs from ``<dataroot>/<version>/`` (all 13 must exist)."""
    root = check_dataroot(dataroot, version)
    folder = root / version

    def path(table: str) -> Path:
        return folder / f"{table}.json"

    for table in ("attribute", "map", "visibility"):  # unused by the index, but a broken file is a broken dataroot
        _decode(path(table), _Token)

    sensors = _decode(path("sensor"), _Sensor)
    sensor_tokens = TokenRows([r.token for r in sensors])
    sensor_channel = np.array([r.channel for r in sensors], dtype=str)
    del sensors

    calibrations = _decode(path("calibrated_sensor"), _Calibration)
    calibration_tokens = TokenRows([r.token for r in calibrations])
    calibration_sensor = sensor_tokens.rows([r.sensor_token for r in calibrations], f"{path('calibrated_sensor')}: sensor_token")
    intrinsics = np.full((len(calibrations), 3, 3), np.nan)
    for row, record in enumerate(calibrations):
        if record.camera_intrinsic:
            intrinsics[row] = np.asarray(record.camera_intrinsic, dtype=np.float64).reshape(3, 3)
    calibration_translation = _floats(calibrations, "translation", 3)
    calibration_rotation = _floats(calibrations, "rotation", 4)
    del calibrations

    poses = _decode(path("ego_pose"), _Pose)
    pose_tokens = TokenRows(list(map(attrgetter("token"), poses)))
    pose_translation = _floats(poses, "translation", 3)
    pose_rotation = _floats(poses, "rotation", 4)
    del poses

    logs = _decode(path("log"), _Log)
    log_tokens = TokenRows([r.token for r in logs])
    log_location = np.array([r.location for r in logs], dtype=str)
    del logs

    samples = _decode(path("sample"), _Sample)
    sample_token = [r.token for r in samples]
    sample_tokens = TokenRows(sample_token)
    sample_next = sample_tokens.rows([r.next for r in samples], f"{path('sample')}: next", allow_empty=True)
    del samples

    scenes = _decode(path("scene"), _Scene)
    scene_log = log_tokens.rows([r.log_token for r in scenes], f"{path('scene')}: log_token")
    scene_first = sample_tokens.rows([r.first_sample_token for r in scenes], f"{path('scene')}: first_sample_token")
    scene_columns = dict(
        scene_token=np.array([r.token for r in scenes], dtype=str),
        scene_name=np.array([r.name for r in scenes], dtype=str),
        scene_description=np.array([r.description for r in scenes], dtype=str),
        scene_location=log_location[scene_log] if len(scenes) else np.zeros(0, dtype=str),
        scene_num_samples=_column(scenes, "nbr_samples", np.int64),
        scene_first_sample=scene_first,
    )
    del scenes

    data = _decode(path("sample_data"), _SampleData)
    where = f"{path('sample_data')}:"
    data_tokens = TokenRows(list(map(attrgetter("token"), data)))
    data_calibration = calibration_tokens.rows(list(map(attrgetter("calibrated_sensor_token"), data)), f"{where} calibrated_sensor_token")
    data_columns = dict(
        data_sample=sample_tokens.rows(list(map(attrgetter("sample_token"), data)), f"{where} sample_token"),
        data_pose=pose_tokens.rows(list(map(attrgetter("ego_pose_token"), data)), f"{where} ego_pose_token"),
        data_calibration=data_calibration,
        data_channel=calibration_sensor[data_calibration],
        data_timestamp=_column(data, "timestamp", np.int64),
        data_is_key_frame=_column(data, "is_key_frame", bool),
        data_filename=list(map(attrgetter("filename"), data)),
        data_prev=data_tokens.rows(list(map(attrgetter("prev"), data)), f"{where} prev", allow_empty=True),
        data_width=_column(data, "width", np.int64),
        data_height=_column(data, "height", np.int64),
    )
    del data, data_tokens

    categories = _decode(path("category"), _Category)
    category_tokens = TokenRows([r.token for r in categories])
    category_name = np.array([r.name for r in categories], dtype=str)
    del categories
    instances = _decode(path("instance"), _Instance)
    instance_tokens = TokenRows([r.token for r in instances])
    instance_category = category_tokens.rows([r.category_token for r in instances], f"{path('instance')}: category_token")
    del instances

    annotations = _decode(path("sample_annotation"), _Annotation)
    where = f"{path('sample_annotation')}:"
    instance_token = list(map(attrgetter("instance_token"), annotations))
    visibility = list(map(attrgetter("visibility_token"), annotations))
    try:
        visibility_column = np.array([int(v) if v else 0 for v in visibility], dtype=np.int8)
    except ValueError:
        raise Car1InputError(f"{where} a visibility_token is not a number 1..4; re-extract the file") from None
    annotation_columns = dict(
        annotation_token=list(map(attrgetter("token"), annotations)),
        annotation_sample=sample_tokens.rows(list(map(attrgetter("sample_token"), annotations)), f"{where} sample_token"),
        annotation_instance_token=instance_token,
        annotation_category=instance_category[instance_tokens.rows(instance_token, f"{where} instance_token")],
        annotation_translation=_floats(annotations, "translation", 3),
        annotation_size=_floats(annotations, "size", 3),
        annotation_rotation=_floats(annotations, "rotation", 4),
        annotation_visibility=visibility_column,
        annotation_num_lidar_pts=_column(annotations, "num_lidar_pts", np.int32),
        annotation_num_radar_pts=_column(annotations, "num_radar_pts", np.int32),
    )
    del annotations, visibility

    return NuScenesTables(
        dataroot=str(root), version=version, **scene_columns,
        sample_token=sample_token, sample_next=sample_next, **data_columns,
        pose_translation=pose_translation, pose_rotation=pose_rotation,
        calibration_translation=calibration_translation, calibration_rotation=calibration_rotation,
        calibration_intrinsics=intrinsics, calibration_sensor=calibration_sensor, sensor_channel=sensor_channel,
        **annotation_columns, category_name=category_name,
    )


# --------------------------------------------------------------------------- splits


def official_splits() -> dict[str, list[str]]:
    """The official nuScenes split scene lists (train, val, test, mini_train, mini_val,
    train_detect, train_track), kept as data (nuscenes_splits.json)."""
    text = resources.files("car1_data.nuscenes").joinpath("splits.json").read_text()
    return {name: list(scenes) for name, scenes in json.loads(text)["splits"].items()}


def available_splits(dataroot: str | Path, version: str) -> dict[str, list[str]]:
    """Split name -> scene names: the official splits, overridden/extended by
    ``<dataroot>/<version>/splits.json`` where present."""
    splits = official_splits()
    custom_path = Path(dataroot) / version / SPLITS_FILE
    if custom_path.is_file():
        custom = read_json(custom_path)
        if not isinstance(custom, dict) or not all(
            isinstance(v, list) and all(isinstance(s, str) for s in v) for v in custom.values()
        ):
            raise Car1InputError(f"{custom_path}: expected an object mapping split names to lists of scene names")
        splits.update(custom)
    return splits
