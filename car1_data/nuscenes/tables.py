"""The JSON tables of a nuScenes version folder, read without nuscenes-devkit, as columns.

Each table is read in pieces of about CHUNK_BYTES (cut between records) and each piece
decoded with msgspec into small typed records holding only the fields car1 uses (the other
fields are skipped by the decoder, never built), turned into numpy columns at once and let
go: peak memory is one piece's records and the columns, never a whole table of Python
objects or its whole file. Tokens are kept as fixed-width bytes (``S32``, 32 bytes a token
rather than a Python str of about 80), and a token reference becomes a row index by a sorted
join on a 64-bit hash of the token, each match checked against the whole token: a reference
to a token that is not in its table is a broken dataroot and gives one line naming the file,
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
import re
from dataclasses import dataclass
from importlib import resources
from itertools import chain
from operator import attrgetter
from pathlib import Path
from typing import Callable, Iterator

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


# --------------------------------------------------------------------------- token joins

_HASH_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0x27D4EB2F165667C5], dtype=np.uint64)
_SORT_QUERIES_ABOVE = 1 << 17  # a join into a table larger than this sorts its queries first (cache-friendly search)


def bytes_column(strings: list[str]) -> np.ndarray:
    """Strings as fixed-width bytes, UTF-8 (``S32`` for nuScenes' tokens of 32 hex digits); "" is b""."""
    try:
        return np.array(strings, dtype="S") if strings else np.zeros(0, dtype="S32")
    except UnicodeEncodeError:  # not ASCII
        return np.array([t.encode() for t in strings], dtype="S")


def _token_hash(keys: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each fixed-width token (a join key; equal tokens, equal hashes)."""
    width = keys.dtype.itemsize
    words = -(-width // 8)
    padded = np.zeros((len(keys), words * 8), dtype=np.uint8)
    padded[:, :width] = np.frombuffer(keys.tobytes(), dtype=np.uint8).reshape(len(keys), width) if len(keys) else 0
    lanes = padded.view(np.uint64)
    out = np.zeros(len(keys), dtype=np.uint64)
    for k in range(words):
        out ^= lanes[:, k] * _HASH_MIX[k % 4]
        out = (out << np.uint64(29)) | (out >> np.uint64(35))
    return out


class TokenRows:
    """Token -> row of one table (the last record with that token wins, as in the devkit)."""

    def __init__(self, tokens: np.ndarray) -> None:
        self.tokens = tokens
        hashes = _token_hash(tokens)
        order = np.argsort(hashes, kind="stable")
        self.sorted_hash = hashes[order]
        if len(order) > 1 and (self.sorted_hash[1:] == self.sorted_hash[:-1]).any():
            # a token twice (or two tokens with one hash): join on the tokens themselves, the last of each run
            order = np.argsort(tokens, kind="stable")
            last = np.append(tokens[order][1:] != tokens[order][:-1], True)
            order = order[last]
            self.sorted_hash = None
        self.order = order

    def rows(self, queries: np.ndarray, where: str, allow_empty: bool = False, strict: bool = True) -> np.ndarray:
        """Row of each query token (``bytes_column``); ``where`` names the referring file and
        field for the error. Empty tokens give NO_ROW where allowed (prev / next at a chain's end).
        ``strict=False``: every token not found gives NO_ROW (the caller names the record)."""
        n = len(queries)
        if n == len(self.tokens) and self.sorted_hash is not None and np.array_equal(queries, self.tokens):
            return np.arange(n, dtype=np.int64)  # the table's own order (ego_pose_token of sample_data)
        out = np.full(n, NO_ROW, dtype=np.int64)
        if len(self.order) and n:
            if self.sorted_hash is None:
                keys, search = self.tokens[self.order], queries
            else:
                keys, search = self.sorted_hash, _token_hash(queries)
            by_query = np.argsort(search) if len(keys) > _SORT_QUERIES_ABOVE else None
            where_sorted = np.searchsorted(keys, search if by_query is None else search[by_query])
            found = np.minimum(where_sorted, len(keys) - 1)
            rows = self.order[found]
            if by_query is not None:
                out[by_query] = rows
            else:
                out[:] = rows
            out[self.tokens[np.maximum(out, 0)] != queries] = NO_ROW  # the whole token, not only its hash
        if not strict:
            return out
        bad = np.flatnonzero(out == NO_ROW)
        if len(bad) and allow_empty:
            bad = bad[queries[bad] != b""]
        if len(bad):
            first = int(bad[0])
            raise Car1InputError(f"{where} of record {first} is {queries[first].decode(errors='replace')!r}, which is not in "
                                 f"its table; the tables are inconsistent: re-extract the version folder")
        return out


# --------------------------------------------------------------------------- columns


@dataclass(frozen=True)
class NuScenesTables:
    """The columns of one version folder that car1's index needs. Row indices refer to the
    row order of the named table's file; NO_ROW (-1) is an empty reference. Tokens and file
    names are fixed-width bytes (``bytes_column``)."""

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
    sample_token: np.ndarray  # bytes
    sample_next: np.ndarray  # row in sample or NO_ROW
    # sample_data
    data_sample: np.ndarray  # row in sample
    data_pose: np.ndarray  # row in ego_pose
    data_calibration: np.ndarray  # row in calibrated_sensor
    data_channel: np.ndarray  # row in sensor
    data_timestamp: np.ndarray  # int64 microseconds
    data_is_key_frame: np.ndarray  # bool
    data_filename: np.ndarray  # bytes (UTF-8), relative to the dataroot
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
    annotation_token: np.ndarray  # bytes
    annotation_sample: np.ndarray  # row in sample
    annotation_instance_token: np.ndarray  # bytes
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


# a table is decoded this much JSON at a time: a piece's records stay in the CPU caches while
# they become columns (measured: 1.6x faster than 64 MB pieces)
CHUNK_BYTES = 1 << 20
_LEADING_SPACE = re.compile(rb"\s*")


def _decode_whole(path: Path, record_type: type) -> list:
    """The whole file at once; its errors name the file (and msgspec's place in it)."""
    try:
        return msgspec.json.decode(path.read_bytes(), type=list[record_type])
    except msgspec.ValidationError as err:
        raise Car1InputError(f"{path}: not a nuScenes {path.stem} table ({err}); re-extract the file") from None
    except msgspec.DecodeError as err:
        raise Car1InputError(f"{path}: not valid JSON ({err}); re-extract the file") from None


def _decode_pieces(path: Path, record_type: type, chunk_bytes: int | None = None,
                   progress: Callable[[int], None] | None = None) -> Iterator[list]:
    """The records of a table file, a piece of about ``chunk_bytes`` of JSON at a time, so
    neither the whole file nor all its records are held at once. A piece ends after a ``},``
    and is decoded in place (its first byte, the ``[`` or ``,`` before it, made a ``[`` and the
    ``,`` after it a ``]``); a piece that decodes is whole records (a cut inside a string or
    a nested object leaves text that is not valid JSON). A piece that does not decode is
    decoded again together with the rest of the file; if that fails too, the file is broken
    and the whole file's decode gives the error (which names the record). ``progress(n)`` is
    told each n bytes read."""
    decoder = msgspec.json.Decoder(list[record_type])
    chunk_bytes = chunk_bytes or CHUNK_BYTES
    progress = progress or (lambda n: None)
    with open(path, "rb") as f:
        buffer = bytearray(f.read(chunk_bytes))
        progress(len(buffer))
        start = _LEADING_SPACE.match(buffer).end()
        if buffer[start:start + 1] != b"[":
            records = _decode_whole(path, record_type)
            progress(path.stat().st_size - len(buffer))
            yield records
            return
        while True:
            more = f.read(chunk_bytes)
            progress(len(more))
            if more:
                del buffer[:start]  # the unread part of the last piece: less than a record
                buffer += more
                start = 0
                cut = buffer.rfind(b"},")
                if cut < 0:
                    continue
                end = cut + 2
            else:
                end = len(buffer)  # the rest, with its closing bracket
            first = buffer[start]
            buffer[start] = ord("[")
            if more:
                buffer[end - 1] = ord("]")
            try:
                piece = decoder.decode(memoryview(buffer)[start:end])
            except (msgspec.DecodeError, msgspec.ValidationError):
                buffer[start] = first
                if more:
                    buffer[end - 1] = ord(",")
                rest = f.read()
                progress(len(rest))
                yield _decode_rest(path, record_type, decoder, b"[" + bytes(buffer[start + 1:]) + rest)
                return
            yield piece
            del piece
            if not more:
                return
            buffer[end - 1] = ord(",")
            start = end - 1  # the ',' before the next record


def _decode_rest(path: Path, record_type: type, decoder: msgspec.json.Decoder, text: bytes) -> list:
    """A piece that did not decode, with the rest of the file: a broken file's error is the
    whole file's decode's (it names the record)."""
    try:
        return decoder.decode(text)
    except (msgspec.DecodeError, msgspec.ValidationError):
        _decode_whole(path, record_type)
        raise RuntimeError(f"{path}: decodes whole but not from a record boundary") from None


def _table_columns(path: Path, record_type: type, extract, progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """``extract(records) -> {name: column}`` on each piece of the table, concatenated."""
    parts: dict[str, list] = {}
    for records in _decode_pieces(path, record_type, progress=progress):
        for name, column in extract(records).items():
            parts.setdefault(name, []).append(column)
        del records
    return {name: np.concatenate(columns) if len(columns) > 1 else columns[0] for name, columns in parts.items()}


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


def _tokens(records: list, field: str) -> np.ndarray:
    """A str field of every record (tokens, file names) as fixed-width bytes."""
    return bytes_column(list(map(attrgetter(field), records)))


def _visibility(records: list, where: str) -> np.ndarray:
    try:
        return np.array([int(v) if v else 0 for v in map(attrgetter("visibility_token"), records)], dtype=np.int8)
    except ValueError:
        raise Car1InputError(f"{where} a visibility_token is not a number 1..4; re-extract the file") from None


def table_bytes(dataroot: str | Path, version: str) -> int:
    """The size of the 13 table files: what :func:`load_tables` reports to its ``progress``."""
    folder = check_dataroot(dataroot, version) / version
    return sum((folder / f"{table}.json").stat().st_size for table in NUSCENES_TABLES)


def load_tables(dataroot: str | Path, version: str, progress: Callable[[int], None] | None = None) -> NuScenesTables:
    """Read the tables car1 needs from ``<dataroot>/<version>/`` (all 13 must exist).
    ``progress(n)``, if given, is told each n bytes of table files read (trainval's 13 files
    are about 3 GB: half a minute), summing to :func:`table_bytes`."""
    root = check_dataroot(dataroot, version)
    folder = root / version
    read = progress or (lambda n: None)

    def path(table: str) -> Path:
        return folder / f"{table}.json"

    def whole(table_path: Path, record_type: type) -> list:  # a small table at once, its bytes reported
        records = _decode_whole(table_path, record_type)
        read(table_path.stat().st_size)
        return records

    def columns(table_path: Path, record_type: type, extract) -> dict[str, np.ndarray]:
        return _table_columns(table_path, record_type, extract, progress=read)

    for table in ("attribute", "map", "visibility"):  # unused by the index, but a broken file is a broken dataroot
        for _ in _decode_pieces(path(table), _Token, progress=read):
            pass

    sensors = whole(path("sensor"), _Sensor)
    sensor_tokens = TokenRows(_tokens(sensors, "token"))
    sensor_channel = np.array([r.channel for r in sensors], dtype=str)
    del sensors

    calibrations = whole(path("calibrated_sensor"), _Calibration)
    calibration_tokens = TokenRows(_tokens(calibrations, "token"))
    calibration_sensor = sensor_tokens.rows(_tokens(calibrations, "sensor_token"), f"{path('calibrated_sensor')}: sensor_token")
    intrinsics = np.full((len(calibrations), 3, 3), np.nan)
    for row, record in enumerate(calibrations):
        if record.camera_intrinsic:
            intrinsics[row] = np.asarray(record.camera_intrinsic, dtype=np.float64).reshape(3, 3)
    calibration_translation = _floats(calibrations, "translation", 3)
    calibration_rotation = _floats(calibrations, "rotation", 4)
    del calibrations

    poses = columns(path("ego_pose"), _Pose, lambda records: dict(
        token=_tokens(records, "token"), translation=_floats(records, "translation", 3), rotation=_floats(records, "rotation", 4)))
    pose_tokens = TokenRows(poses.pop("token"))

    logs = whole(path("log"), _Log)
    log_tokens = TokenRows(_tokens(logs, "token"))
    log_location = np.array([r.location for r in logs], dtype=str)
    del logs

    samples = whole(path("sample"), _Sample)
    sample_token = _tokens(samples, "token")
    sample_tokens = TokenRows(sample_token)
    sample_next = sample_tokens.rows(_tokens(samples, "next"), f"{path('sample')}: next", allow_empty=True)
    del samples

    scenes = whole(path("scene"), _Scene)
    scene_log = log_tokens.rows(_tokens(scenes, "log_token"), f"{path('scene')}: log_token")
    scene_first = sample_tokens.rows(_tokens(scenes, "first_sample_token"), f"{path('scene')}: first_sample_token")
    scene_columns = dict(
        scene_token=np.array([r.token for r in scenes], dtype=str),
        scene_name=np.array([r.name for r in scenes], dtype=str),
        scene_description=np.array([r.description for r in scenes], dtype=str),
        scene_location=log_location[scene_log] if len(scenes) else np.zeros(0, dtype=str),
        scene_num_samples=_column(scenes, "nbr_samples", np.int64),
        scene_first_sample=scene_first,
    )
    del scenes

    data = columns(path("sample_data"), _SampleData, lambda records: dict(
        token=_tokens(records, "token"),
        sample_token=_tokens(records, "sample_token"),
        pose_token=_tokens(records, "ego_pose_token"),
        calibration_token=_tokens(records, "calibrated_sensor_token"),
        data_timestamp=_column(records, "timestamp", np.int64),
        data_is_key_frame=_column(records, "is_key_frame", bool),
        data_filename=_tokens(records, "filename"),
        prev=_tokens(records, "prev"),
        data_width=_column(records, "width", np.int32),
        data_height=_column(records, "height", np.int32),
    ))
    where = f"{path('sample_data')}:"
    data["data_sample"] = sample_tokens.rows(data.pop("sample_token"), f"{where} sample_token")
    data["data_pose"] = pose_tokens.rows(data.pop("pose_token"), f"{where} ego_pose_token")
    del pose_tokens
    data["data_calibration"] = calibration_tokens.rows(data.pop("calibration_token"), f"{where} calibrated_sensor_token")
    data["data_channel"] = calibration_sensor[data["data_calibration"]]
    data["data_prev"] = TokenRows(data.pop("token")).rows(data.pop("prev"), f"{where} prev", allow_empty=True)

    categories = whole(path("category"), _Category)
    category_tokens = TokenRows(_tokens(categories, "token"))
    category_name = np.array([r.name for r in categories], dtype=str)
    del categories
    instances = columns(path("instance"), _Instance, lambda records: dict(
        token=_tokens(records, "token"), category=_tokens(records, "category_token")))
    instance_tokens = TokenRows(instances["token"])
    instance_category = category_tokens.rows(instances["category"], f"{path('instance')}: category_token")
    del instances

    where = f"{path('sample_annotation')}:"
    annotations = columns(path("sample_annotation"), _Annotation, lambda records: dict(
        annotation_token=_tokens(records, "token"),
        sample_token=_tokens(records, "sample_token"),
        annotation_instance_token=_tokens(records, "instance_token"),
        annotation_translation=_floats(records, "translation", 3),
        annotation_size=_floats(records, "size", 3),
        annotation_rotation=_floats(records, "rotation", 4),
        annotation_visibility=_visibility(records, where),
        annotation_num_lidar_pts=_column(records, "num_lidar_pts", np.int32),
        annotation_num_radar_pts=_column(records, "num_radar_pts", np.int32),
    ))
    annotations["annotation_sample"] = sample_tokens.rows(annotations.pop("sample_token"), f"{where} sample_token")
    annotations["annotation_category"] = instance_category[
        instance_tokens.rows(annotations["annotation_instance_token"], f"{where} instance_token")]

    return NuScenesTables(
        dataroot=str(root), version=version, **scene_columns,
        sample_token=sample_token, sample_next=sample_next, **data,
        pose_translation=poses["translation"], pose_rotation=poses["rotation"],
        calibration_translation=calibration_translation, calibration_rotation=calibration_rotation,
        calibration_intrinsics=intrinsics, calibration_sensor=calibration_sensor, sensor_channel=sensor_channel,
        **annotations, category_name=category_name,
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
