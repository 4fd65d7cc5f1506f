"""The prepared store: one zarr v3 group per split, its layout (``store_arrays``), its
writing (``ArrayFileWriter``) and its reading (``ArrayReader``, ``StoreTables``).

Layout. Every array has the samples on axis 0 and named dimensions (zarr v3
``dimension_names``: ``xarray.open_zarr(store, group="boxes")`` opens a group as one Dataset).
Two chunk layouts, both plain zarr v3 (bytes -> zstd -> crc32c per chunk):

- *small* arrays (tokens, poses, calibration, counts, boxes): one chunk of
  ``samples_per_shard`` samples, no inner chunks, so any zarr reader reads a whole column in
  one call per shard; car1 reads them whole once (``StoreTables``);
- *per-sample* arrays (JPEGs, radar points, BEV maps): shards of ``samples_per_shard``
  samples with one sample per inner chunk, so the loader reads one sample with one pread.

A shard (or small chunk) is one file, written whole by one prepare worker; every file is
written even when all zero (as zarr-python's ``write_empty_chunks``), so a missing file is
damage. Prepare encodes the files itself (``ArrayFileWriter``), the bytes zarr-python writes. Array
attributes carry CF-style ``units``, ``long_name`` and ``frame``, and per-column names and
units where the last axis holds different quantities. ``attrs["car1"]`` describes the rest.
docs/cache-format.md documents each array; tests/test_cache_format_doc.py keeps the two in step.

Reading. ``ArrayReader`` decodes chunk files straight from the zarr v3 metadata in each
array's ``zarr.json`` (not zarr-python internals): zarr-python costs ~0.5-1 ms per call, which
is several ms per loader sample and minutes for a whole per-sample-chunked column. Nothing a
file claims is trusted unchecked (docs/cache-format.md, "What car1's reader checks"): checksums,
index entries, zstd content sizes, each car1 array's zarr.json against ``store_layouts``, the
counts and sizes that slice or size other arrays (``check_store_tables``); no claim is
allocated beyond the chunk's own size. An array outside car1's layout (another writer's) in
a layout it does not decode is read through zarr-python, with a warning. Kept
where it is faster than plain zarr-python, measured on zarr 3.1.5 and 3.1.6, the newest here
(docs/benchmarks.md, "The loader's store reads"): so far every use (per-sample reads, whole
small arrays, whole per-sample arrays).
"""
from __future__ import annotations

import json
import math
import os
import threading
import uuid
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from car1_data.conventions import (
    CAMERA_ORDER,
    GRID_200,
    GRID_256,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    MAP_CLASSES,
    MAP_PROTOCOLS,
    RADAR_ORDER,
    RADAR_POINT_COLUMNS,
)
from car1_data.errors import Car1InputError

SCHEMA_VERSION = 2
GRIDS_STORED = (GRID_200, GRID_256)
TOKEN_LENGTH = 32
# nuScenes timestamps are Unix microseconds; CF's "since" form lets xarray decode them as datetimes
UNIX_MICROSECONDS = "microseconds since 1970-01-01 00:00:00"
DIMENSIONLESS = "1"  # CF's unit for counts, indices, flags and codes

RADAR_POINT_UNITS: dict[str, str] = {
    "x": "m", "y": "m", "z": "m", "rcs": "dBsm", "vx_comp": "m/s", "vy_comp": "m/s", "vx": "m/s", "vy": "m/s",
    "dt": "s", "dyn_prop": "1", "ambig_state": "1", "invalid_state": "1", "pdh0": "1", "is_quality_valid": "1",
    "x_rms": "1", "y_rms": "1", "vx_rms": "1", "vy_rms": "1", "sensor": "1", "sweep": "1",
}
assert tuple(RADAR_POINT_UNITS) == RADAR_POINT_COLUMNS


@dataclass(frozen=True)
class ArraySpec:
    """One store array. ``dims`` names every axis (the first is "sample"); ``columns``, when
    given, names the entries of the last axis with their units."""

    name: str
    sample_shape: tuple[int, ...]
    dtype: str
    dims: tuple[str, ...]
    units: str
    long_name: str
    frame: str = "none"
    columns: tuple[tuple[str, str], ...] = ()  # (name, unit) per entry of the last axis
    per_sample: bool = False  # sharded, one sample per inner chunk (read per sample by the loader)
    compress_level: int = 3  # zstd level

    def attributes(self) -> dict:
        attrs = {"units": self.units, "long_name": self.long_name, "frame": self.frame}
        if self.columns:
            attrs["column_names"] = [c for c, _ in self.columns]
            attrs["column_units"] = [u for _, u in self.columns]
        return attrs


@dataclass(frozen=True)
class MapCapacity:
    """Rows of a store's variable-length map geometry per sample (attrs car1.map): a rule, not
    the split's largest sample, so that every --part agrees on it without preparing the others."""

    vertices: int = 32768
    rings: int = 8192


MAP_RING_COLUMNS: tuple[tuple[str, str], ...] = (  # car1_data.map_layers.RING_COLUMNS, with units
    ("layer", "1"), ("piece", "1"), ("part", "1"), ("kind", "1"), ("first", "1"), ("count", "1"))


def map_arrays(capacity: MapCapacity) -> list[ArraySpec]:
    """The map layers of a store prepared with them (``car1 prepare --map``): rasters under each
    map protocol on each grid, and the sample's map geometry that the loader re-rasterises for
    an augmented sample (docs/cache-format.md, "Map layers")."""
    one = DIMENSIONLESS
    specs = [
        ArraySpec("map/square", (3,), "float64", ("sample", "square"), "m",
                  "the square the geometry is clipped to: centre x, y and half-size", "global",
                  columns=(("x", "m"), ("y", "m"), ("half_size", "m"))),
        ArraySpec("map/vertices", (capacity.vertices, 2), "float64", ("sample", "vertex", "xy"), "m",
                  "map geometry's vertices (map/rings says which ring each belongs to); rows >= map/vertex_count are 0",
                  "global", columns=(("x", "m"), ("y", "m")), per_sample=True, compress_level=1),
        ArraySpec("map/rings", (capacity.rings, len(MAP_RING_COLUMNS)), "int32", ("sample", "ring", "column"), one,
                  "one row per polygon ring or line: layer (index into attrs car1.map.layers), record piece, part, "
                  "kind (0 exterior, 1 hole, 2 line), first vertex, vertex count; rows >= map/ring_count are 0",
                  columns=MAP_RING_COLUMNS, per_sample=True),
        ArraySpec("map/vertex_count", (), "int32", ("sample",), one, "number of valid rows in map/vertices"),
        ArraySpec("map/ring_count", (), "int32", ("sample",), one, "number of valid rows in map/rings"),
    ]
    for protocol in MAP_PROTOCOLS:
        for grid in GRIDS_STORED:
            specs.append(ArraySpec(
                f"map/{protocol}_{grid.name}", (len(MAP_CLASSES), *grid.shape), "uint8",
                ("sample", "map_class", f"x_{grid.name}", f"y_{grid.name}"), one,
                f"map layers of the sample as stored (no augmentation) under the {protocol} protocol, "
                "classes in attrs car1.map.classes, 1 = the class covers the cell",
                f"ref, grid {grid.name} (attrs car1.grids)", per_sample=True))
    return specs


def store_arrays(radar_capacity: int, box_capacity: int, jpeg_capacity: int,
                 map_capacity: MapCapacity | None = None) -> tuple[ArraySpec, ...]:
    """Every array of a store, per-sample shape first-axis-less (the map layers' with
    ``map_capacity``: a store prepared with them)."""
    n_cam, n_radar = len(CAMERA_ORDER), len(RADAR_ORDER)
    xyz = (("x", "m"), ("y", "m"), ("z", "m"))
    one = DIMENSIONLESS
    specs = [
        ArraySpec("sample/token", (TOKEN_LENGTH,), "uint8", ("sample", "char"), one,
                  "nuScenes sample token, 32 ASCII hex characters as bytes"),
        ArraySpec("sample/timestamp", (), "int64", ("sample",), UNIX_MICROSECONDS,
                  "t_ref: timestamp of the LIDAR_TOP key frame"),
        ArraySpec("sample/scene", (), "int32", ("sample",), one, "index into attrs car1.scenes"),
        ArraySpec("sample/ego_to_global", (4, 4), "float64", ("sample", "row", "col"), "m",
                  "ego pose at t_ref, 4x4 homogeneous (translation in m)", "ref -> global"),
        ArraySpec("sample/valid", (), "uint8", ("sample",), one,
                  "1 = sample written; 0 = left out (--on-error skip, listed in attrs car1.skipped)"),
        ArraySpec("camera/jpeg", (n_cam, jpeg_capacity), "uint8", ("sample", "camera", "byte"), one,
                  "JPEG file bytes per camera (attrs car1.camera_order), zero-padded; the first jpeg_size bytes are the file",
                  per_sample=True, compress_level=1),  # JPEG bytes do not shrink; the zero padding does
        ArraySpec("camera/jpeg_size", (n_cam,), "int32", ("sample", "camera"), "byte", "length of each JPEG in camera/jpeg"),
        ArraySpec("camera/image_size", (n_cam, 2), "int32", ("sample", "camera", "wh"), "px",
                  "size of each stored image", columns=(("width", "px"), ("height", "px"))),
        ArraySpec("camera/intrinsics", (n_cam, 3, 3), "float64", ("sample", "camera", "k_row", "k_col"), "px",
                  "K of the stored image (pixel centres at integer coordinates)", "camera -> pixels"),
        ArraySpec("camera/cam_to_ref", (n_cam, 4, 4), "float64", ("sample", "camera", "row", "col"), "m",
                  "camera pose, 4x4 homogeneous (translation in m): camera at its own timestamp -> ref", "camera -> ref"),
        ArraySpec("camera/timestamp", (n_cam,), "int64", ("sample", "camera"), UNIX_MICROSECONDS, "timestamp of each image"),
        ArraySpec("radar/points", (radar_capacity, len(RADAR_POINT_COLUMNS)), "float32", ("sample", "point", "column"),
                  "see column_units", "accumulated radar points; rows >= radar/count are 0", "ref",
                  columns=tuple(RADAR_POINT_UNITS.items()), per_sample=True,
                  compress_level=1),  # level 3: 2.4x the encode time for 2% fewer bytes (bench_prepare)
        ArraySpec("radar/count", (), "int32", ("sample",), one, "number of valid rows in radar/points"),
        ArraySpec("radar/sweeps", (n_radar,), "uint8", ("sample", "radar"), one,
                  "sweeps accumulated per radar (attrs car1.radar_order)"),
        ArraySpec("boxes/center", (box_capacity, 3), "float32", ("sample", "box", "xyz"), "m", "box centre", "ref",
                  columns=xyz),
        ArraySpec("boxes/size", (box_capacity, 3), "float32", ("sample", "box", "wlh"), "m",
                  "box size; l along the heading, w across", columns=(("w", "m"), ("l", "m"), ("h", "m"))),
        ArraySpec("boxes/yaw", (box_capacity,), "float32", ("sample", "box"), "rad",
                  "heading of the box x axis in the ref xy plane", "ref"),
        ArraySpec("boxes/footprint", (box_capacity, 4, 2), "float32", ("sample", "box", "corner", "xy"), "m",
                  "xy of the bottom rectangle's corners, in order around it: the labels' polygons", "ref",
                  columns=xyz[:2]),
        ArraySpec("boxes/category", (box_capacity,), "int16", ("sample", "box"), one,
                  "index into attrs car1.categories; -1 = padding"),
        ArraySpec("boxes/visibility", (box_capacity,), "uint8", ("sample", "box"), one, "nuScenes visibility token 1..4"),
        ArraySpec("boxes/num_lidar_pts", (box_capacity,), "int32", ("sample", "box"), one, "lidar points in the box (nuScenes)"),
        ArraySpec("boxes/num_radar_pts", (box_capacity,), "int32", ("sample", "box"), one, "radar points in the box (nuScenes)"),
        ArraySpec("boxes/count", (), "int32", ("sample",), one, "number of valid rows in boxes/*"),
    ]
    for grid in GRIDS_STORED:
        dims = ("sample", f"x_{grid.name}", f"y_{grid.name}")
        frame = f"ref, grid {grid.name} (attrs car1.grids)"
        specs.append(ArraySpec(f"bev/visibility_{grid.name}", grid.shape, "uint8", dims, one,
                               "highest visibility token of vehicle footprints covering each cell centre, 0 = none",
                               frame, per_sample=True))
        specs.append(ArraySpec(f"bev/vehicle_{grid.name}", grid.shape, "uint8", dims, one,
                               f"vehicle target: bev/visibility_{grid.name} >= 2", frame, per_sample=True))
    if map_capacity is not None:
        specs.extend(map_arrays(map_capacity))
    return tuple(specs)


def create_store(path: Path, num_samples: int, specs: tuple[ArraySpec, ...], samples_per_shard: int, attrs: dict) -> None:
    """Create the group and every array (metadata only) with ``attrs["car1"]``."""
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    for spec in specs:
        whole = (samples_per_shard, *spec.sample_shape)
        group.create_array(
            spec.name,
            shape=(num_samples, *spec.sample_shape),
            chunks=(1, *spec.sample_shape) if spec.per_sample else whole,
            shards=whole if spec.per_sample else None,
            dtype=spec.dtype,
            compressors=[ZstdCodec(level=spec.compress_level), Crc32cCodec()],
            filters=None,
            fill_value=0,
            dimension_names=spec.dims,
            attributes=spec.attributes(),
        )
    group.attrs["car1"] = attrs


# Content options of car1 prepare added after stores existed, with the value every store
# prepared before the option has (its attrs lack the key; its content is that value's).
OPTIONS_BEFORE_THEIR_ADDITION: dict[str, object] = {"radar_time_base": "lidar"}


def stored_content_options(path: str | Path) -> dict:
    """The content options a store was prepared with (attrs car1.options), the ones added since
    it was prepared at the value it has (OPTIONS_BEFORE_THEIR_ADDITION)."""
    return {**OPTIONS_BEFORE_THEIR_ADDITION, **read_car1_attrs(path).get("options", {})}


def read_car1_attrs(path: str | Path) -> dict:
    """attrs["car1"] of a store, or a clear error when ``path`` is no car1 store."""
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise Car1InputError(f"{path}: not a zarr store (no zarr.json); create it with car1 prepare")
    try:
        attrs = json.loads((path / "zarr.json").read_text()).get("attributes") or {}
    except (OSError, ValueError, AttributeError) as err:  # a corrupt zarr.json
        raise Car1InputError(f"{path}: cannot open the store ({err})") from None
    if "car1" not in attrs:
        raise Car1InputError(f"{path}: a zarr store, but not one written by car1 prepare (no attrs car1)")
    return attrs["car1"]


def check_schema(path: str | Path, meta: dict) -> None:
    """Refuse a store of another schema version, in one line that says what to do."""
    version = meta.get("schema_version")
    if version == SCHEMA_VERSION:
        return
    if isinstance(version, int) and version < SCHEMA_VERSION:
        raise Car1InputError(f"{path}: prepared by an older car1 (schema {version}, this car1 reads {SCHEMA_VERSION}): "
                             "run car1 prepare again with --overwrite to rewrite it")
    raise Car1InputError(f"{path}: store schema {version}, this car1 reads {SCHEMA_VERSION}: "
                         "read it with the car1 that prepared it, or run car1 prepare again with --overwrite")


def readable_store_attrs(path: str | Path, require_complete: bool = True) -> dict:
    """attrs["car1"] of a store this car1 reads; refuses an incomplete or foreign-schema one."""
    meta = read_car1_attrs(path)
    check_schema(path, meta)
    if require_complete and not meta.get("complete"):
        raise Car1InputError(f"{path}: store is incomplete (prepare was interrupted); run the same car1 prepare command again to finish it")
    return meta


def open_store(path: str | Path, require_complete: bool = True):
    """Open a prepared store read-only with zarr-python (see readable_store_attrs)."""
    import zarr

    readable_store_attrs(path, require_complete)
    return zarr.open_group(str(path), mode="r")


def decode_token(row: np.ndarray) -> str:
    return bytes(np.asarray(row, dtype=np.uint8)).decode("ascii").rstrip("\x00")


def encode_token(token: str) -> np.ndarray:
    raw = token.encode("ascii")[:TOKEN_LENGTH]
    out = np.zeros(TOKEN_LENGTH, dtype=np.uint8)
    out[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    return out


def describe_grids() -> dict[str, Any]:
    return {grid.name: grid.describe() for grid in GRIDS_STORED}


# --------------------------------------------------------------------------- reading

_EMPTY = 2**64 - 1  # a shard index entry of a chunk that was never written
_NUMERIC = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float32", "float64")
# What a file may claim, bounded before anything is read or allocated for it: a chunk's raw
# bytes (one row of a per-sample array, one whole file of a small one; prepare's largest is a
# row of camera/jpeg, ~5 MB at 1600x900) and the rows of a shard (its index is 16 bytes a row)
MAX_CHUNK_BYTES = 2**31
MAX_ROWS_PER_SHARD = 2**20
_ZSTD_MAGIC = 0xFD2FB528
_MIN_CHUNK_BYTES = 9 + 4  # the smallest zstd frame (magic, header, one empty block) and the CRC32C


def array_file(array_path: str | Path, ndim: int, k: int) -> Path:
    """File k along axis 0 of an ``ndim``-d array split on axis 0 only (zarr v3 default chunk
    keys): ``<array>/c/k/0/.../0``."""
    return Path(array_path).joinpath("c", str(k), *(["0"] * (ndim - 1)))


class LayoutNotHandled(Exception):
    """The array's metadata is not one of the layouts ArrayReader decodes itself."""


def max_stored_chunk_bytes(raw_bytes: int) -> int:
    """The most bytes a chunk of ``raw_bytes`` can take in a file: zstd's compress bound
    (``ZSTD_COMPRESSBOUND``, any level, frame checksum included) and the CRC32C."""
    margin = ((128 << 10) - raw_bytes) >> 11 if raw_bytes < 128 << 10 else 0
    return raw_bytes + (raw_bytes >> 8) + margin + 4


def zstd_frame_content_size(frame: bytes) -> int | None:
    """The content size a zstd frame's header declares (RFC 8878, 3.1.1.1), None when it
    declares none. ValueError when the bytes do not start a zstd frame."""
    if len(frame) < 5 or int.from_bytes(frame[:4], "little") != _ZSTD_MAGIC:
        raise ValueError("not a zstd frame (no zstd magic number)")
    descriptor = frame[4]
    if descriptor & 0x08:
        raise ValueError("not a zstd frame (reserved header bit set)")
    size_flag, single_segment, dictionary_flag = descriptor >> 6, (descriptor >> 5) & 1, descriptor & 3
    at = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dictionary_flag]  # after the window and dictionary fields
    width = (single_segment, 2, 4, 8)[size_flag]
    if width == 0:
        return None
    if len(frame) < at + width:
        raise ValueError("zstd frame header truncated")
    value = int.from_bytes(frame[at: at + width], "little")
    return value + 256 if width == 2 else value


def _chunk_codecs_ok(codecs: list, itemsize: int) -> bool:
    """bytes (little endian) -> zstd -> crc32c, as prepare writes each chunk."""
    if not isinstance(codecs, list) or not all(isinstance(c, dict) for c in codecs):
        return False
    if [c.get("name") for c in codecs] != ["bytes", "zstd", "crc32c"]:
        return False
    endian = (codecs[0].get("configuration") or {}).get("endian")
    return endian == "little" or (itemsize == 1 and endian in (None, "little", "big"))


def _sizes(values: Any, least: int) -> tuple[int, ...] | None:
    """``values`` as a tuple of ints >= least, or None when it is not one (a crafted zarr.json)."""
    if not isinstance(values, list) or not all(isinstance(v, int) and not isinstance(v, bool) and v >= least
                                               for v in values):
        return None
    return tuple(values)


def parse_layout(meta: dict) -> tuple[bool, tuple[int, ...]]:
    """(sharded, rows per file) of an array's zarr.json when ArrayReader can decode it itself:
    a regular grid split on axis 0 only, default "/" chunk keys, a numeric little-endian
    dtype, and either per-chunk bytes-zstd-crc32c (one chunk per file) or sharding_indexed
    with one-row inner chunks coded so and an index (bytes, crc32c) at the end; no chunk
    over MAX_CHUNK_BYTES, no shard over MAX_ROWS_PER_SHARD rows."""
    try:
        shape = _sizes(meta["shape"], 0)
        dtype = meta["data_type"]
        grid = meta["chunk_grid"]
        file_shape = _sizes(grid["configuration"]["chunk_shape"], 1)
        keys = meta["chunk_key_encoding"]
        codecs = meta["codecs"]
    except (KeyError, TypeError) as err:
        raise LayoutNotHandled(f"metadata lacks {err}") from None
    if meta.get("zarr_format") != 3 or meta.get("node_type", "array") != "array" or meta.get("storage_transformers"):
        raise LayoutNotHandled("not plain zarr v3")
    if (shape is None or file_shape is None or dtype not in _NUMERIC or not shape or not isinstance(grid, dict)
            or grid.get("name") != "regular" or file_shape[1:] != shape[1:]):
        raise LayoutNotHandled(f"data type {dtype} / chunk grid {file_shape} for shape {shape}")
    if (not isinstance(keys, dict) or keys.get("name") != "default"
            or (keys.get("configuration") or {}).get("separator", "/") != "/"):
        raise LayoutNotHandled(f"chunk key encoding {keys}")
    if not isinstance(codecs, list) or not all(isinstance(c, dict) for c in codecs):
        raise LayoutNotHandled(f"codecs {codecs}")
    itemsize = np.dtype(dtype).itemsize
    row_bytes = itemsize * math.prod(shape[1:])
    if len(codecs) == 1 and codecs[0].get("name") == "sharding_indexed":
        conf = codecs[0].get("configuration") or {}
        index_codecs = [c.get("name") if isinstance(c, dict) else c for c in conf.get("index_codecs") or []]
        if (_sizes(conf.get("chunk_shape"), 1) != (1, *shape[1:]) or not _chunk_codecs_ok(conf.get("codecs", []), itemsize)
                or index_codecs != ["bytes", "crc32c"] or conf.get("index_location", "end") != "end"):
            raise LayoutNotHandled(f"sharding configuration {conf}")
        if row_bytes > MAX_CHUNK_BYTES or file_shape[0] > MAX_ROWS_PER_SHARD:
            raise LayoutNotHandled(f"shards of {file_shape[0]} rows of {row_bytes} bytes (at most {MAX_ROWS_PER_SHARD} "
                                   f"rows of {MAX_CHUNK_BYTES} bytes)")
        return True, file_shape
    if not _chunk_codecs_ok(codecs, itemsize):
        raise LayoutNotHandled(f"codecs {[c.get('name') for c in codecs]}")
    if row_bytes * file_shape[0] > MAX_CHUNK_BYTES:
        raise LayoutNotHandled(f"chunks of {row_bytes * file_shape[0]} bytes (at most {MAX_CHUNK_BYTES})")
    return False, file_shape


@dataclass(frozen=True)
class ArrayLayout:
    """What car1 prepare writes for one array of a store (from ``store_arrays`` and the store's
    attrs): its zarr.json must say exactly this for car1 to read it."""

    shape: tuple[int, ...]
    dtype: str
    rows_per_file: int
    sharded: bool


def _attr_count(meta: dict, path: str | Path, *keys: str, least: int = 1) -> int:
    value: Any = meta
    for key in keys:
        value = value.get(key) if isinstance(value, dict) else None
    if not isinstance(value, int) or isinstance(value, bool) or value < least:
        raise Car1InputError(f"{path}: attrs car1.{'.'.join(keys)} is {value!r}, not a whole number >= {least} "
                             "(damaged zarr.json); prepare the store again")
    return value


def store_layouts(path: str | Path, meta: dict) -> dict[str, ArrayLayout]:
    """Every array of a store as car1 prepare writes it, from its attrs car1 (``meta``)."""
    num_samples = _attr_count(meta, path, "num_samples", least=0)
    per = _attr_count(meta, path, "samples_per_shard")
    map_capacity = None
    if meta.get("map") is not None:  # a store prepared with its map layers
        map_capacity = MapCapacity(_attr_count(meta, path, "map", "vertex_capacity"),
                                   _attr_count(meta, path, "map", "ring_capacity"))
    specs = store_arrays(_attr_count(meta, path, "radar", "capacity"), _attr_count(meta, path, "boxes", "capacity"),
                         _attr_count(meta, path, "jpeg_capacity"), map_capacity)
    return {s.name: ArrayLayout((num_samples, *s.sample_shape), s.dtype, per, s.per_sample) for s in specs}


def store_reader(store_path: str | Path, name: str, layouts: dict[str, ArrayLayout] | None = None) -> "ArrayReader":
    """The reader of a car1 store's array, its zarr.json checked against the layout the store's
    attrs describe (``layouts``: ``store_layouts`` of the store, read when not given)."""
    if layouts is None:
        layouts = store_layouts(store_path, read_car1_attrs(store_path))
    if name not in layouts:
        raise Car1InputError(f"{store_path}: no array {name} in a store of schema {SCHEMA_VERSION}")
    return ArrayReader(store_path, name, layouts[name])


def _corrupt(file: Path, what: str) -> Car1InputError:
    return Car1InputError(f"{file}: {what} (corrupt store)")


class ArrayReader:
    """A store array read straight from its files: one sample (``row``), a range of files
    (``rows``) or all of it (``whole``). Nothing a file says is trusted before it is checked:
    each chunk's CRC32C (and each shard index's); every index entry inside the file and no
    larger than its row can be once compressed; a zstd frame's declared content size the
    chunk's own size, before anything is allocated for it; a decode error of any kind a
    Car1InputError naming the file and the chunk. A missing file is damage (prepare writes
    every file). Shard indexes are cached.

    ``expect``: the layout car1 prepare writes for this array (``store_reader``); its
    zarr.json must match it (shape, dtype, chunking, codecs), else one Car1InputError naming
    the array. Without it (a store of another writer, a new zarr), an array in a layout car1
    does not decode itself is read with zarr-python instead, with a warning, rather than misread."""

    def __init__(self, store_path: str | Path, name: str, expect: ArrayLayout | None = None):
        self.path = Path(store_path) / name if name else Path(store_path)
        self.name = name
        metadata = self.path / "zarr.json"
        try:
            meta = json.loads(metadata.read_text())
        except (OSError, ValueError) as err:
            raise Car1InputError(f"{metadata}: cannot read the array's zarr.json ({err}); prepare the store again") from None
        import google_crc32c
        from numcodecs import Zstd

        self._zarr = None
        self._crc32c, self._zstd = google_crc32c.value, Zstd()  # decoding needs no level; one codec, any thread
        self.indexes: dict[int, tuple[np.ndarray, int]] = {}
        try:
            if not isinstance(meta, dict):
                raise LayoutNotHandled("not a JSON object")
            self.sharded, file_shape = parse_layout(meta)
            self.shape, self.rows_per_file = tuple(meta["shape"]), file_shape[0]
            self.dtype = np.dtype(meta["data_type"]).newbyteorder("<")  # the bytes codec's order (checked)
            try:
                self.fill = np.array(meta.get("fill_value", 0)).astype(self.dtype)
            except (TypeError, ValueError, OverflowError):
                raise LayoutNotHandled(f"fill value {meta.get('fill_value')!r}") from None
            self.direct = True
        except LayoutNotHandled as why:
            if expect is not None:
                raise Car1InputError(f"{metadata}: {why}: not the layout car1 prepare writes; prepare the store again") from None
            warnings.warn(f"{self.path}: layout not read directly by car1 ({why}); reading it with zarr-python (slower)",
                          stacklevel=2)
            self.direct, self.sharded, self.rows_per_file = False, False, 1
            try:
                array = self.zarr_array()
            except Exception as err:  # noqa: BLE001 - zarr-python on metadata it cannot read
                raise Car1InputError(f"{metadata}: zarr-python cannot open the array ({err})") from None
            self.shape, self.dtype, self.fill = tuple(array.shape), array.dtype, array.fill_value
        if expect is not None:
            self._check_expected(metadata, expect, meta.get("fill_value", 0))
        self.num_files = -(-self.shape[0] // self.rows_per_file) if self.shape else 0
        self.row_bytes = self.dtype.itemsize * math.prod(self.shape[1:])
        # the most bytes a file may hold: a chunk's compress bound (per row in a shard) and the index
        self.max_chunk_bytes = max_stored_chunk_bytes(self.row_bytes if self.sharded else self.row_bytes * self.rows_per_file)
        self.index_bytes = 16 * self.rows_per_file + 4
        self.max_file_bytes = (self.rows_per_file * self.max_chunk_bytes + self.index_bytes if self.sharded
                               else self.max_chunk_bytes)

    def _check_expected(self, metadata: Path, expect: ArrayLayout, fill: Any) -> None:
        got = ArrayLayout(self.shape, str(self.dtype), self.rows_per_file, self.sharded)
        what = {"shape": "shape", "dtype": "data type", "rows_per_file": "samples per file (chunk grid)",
                "sharded": "sharded"}
        for field in fields(ArrayLayout):
            have, want = getattr(got, field.name), getattr(expect, field.name)
            if have != want:
                raise Car1InputError(f"{metadata}: {what[field.name]} {list(have) if isinstance(have, tuple) else have}, "
                                     f"car1 expects {list(want) if isinstance(want, tuple) else want} in this store "
                                     "(its attrs car1); prepare the store again")
        if fill != 0:
            raise Car1InputError(f"{metadata}: fill value {fill!r}, car1 writes 0; prepare the store again")

    # -- plumbing

    def zarr_array(self):
        if self._zarr is None:
            import zarr

            self._zarr = zarr.open_array(str(self.path), mode="r")
        return self._zarr

    def file(self, k: int) -> Path:
        return array_file(self.path, len(self.shape), k)

    def _missing(self, file: Path) -> Car1InputError:
        return Car1InputError(f"{file}: shard file missing (store damaged); prepare the store again")

    def _read_file(self, k: int) -> bytes:
        """File k whole, refused unread when it is larger than its rows can be once compressed."""
        file = self.file(k)
        try:
            with open(file, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size > self.max_file_bytes:
                    raise _corrupt(file, f"{size} bytes, more than its {self.rows_per_file} rows of {self.row_bytes} "
                                         f"bytes can take ({self.max_file_bytes})")
                return f.read(self.max_file_bytes + 1)
        except FileNotFoundError:
            raise self._missing(file) from None

    def _decode(self, chunk: bytes, file: Path, what: str, shape: tuple[int, ...], out: np.ndarray | None = None) -> np.ndarray:
        """One chunk (zstd frame + CRC32C) -> an array of ``shape``, decoded into ``out`` when given
        (a C-contiguous array of ``shape``: a view of it is what zstd writes into). Its frame must
        declare exactly the bytes of ``shape`` before anything is allocated for it."""
        if len(chunk) < _MIN_CHUNK_BYTES or len(chunk) > self.max_chunk_bytes:
            raise _corrupt(file, f"{what}: {len(chunk)} bytes, a chunk of {shape} {self.dtype} takes "
                                 f"{_MIN_CHUNK_BYTES}..{self.max_chunk_bytes}")
        frame = memoryview(chunk)[:-4]
        if self._crc32c(frame) != int.from_bytes(chunk[-4:], "little"):
            raise _corrupt(file, f"{what} checksum mismatch")
        expected = self.row_bytes if len(shape) == len(self.shape) - 1 else self.dtype.itemsize * math.prod(shape)
        try:
            declared = zstd_frame_content_size(frame)
        except ValueError as err:
            raise _corrupt(file, f"{what}: {err}") from None
        if declared != expected:
            raise _corrupt(file, f"{what}: its zstd frame declares {'no' if declared is None else declared} content "
                                 f"bytes, a chunk of {shape} {self.dtype} holds {expected}")
        out = np.empty(shape, dtype=self.dtype) if out is None else out
        try:
            self._zstd.decode(frame, out=out.reshape(-1).view(np.uint8))
        except Exception as err:  # noqa: BLE001 - whatever zstd says of these bytes, the file is damaged
            raise _corrupt(file, f"{what} does not decode ({type(err).__name__}: {err})") from None
        return out

    def _index(self, k: int, blob: bytes | None = None) -> np.ndarray:
        """The shard index of file k: (rows_per_file, 2) uint64 offset, nbytes, checked: its
        CRC32C, and every written entry inside the file and at most a compressed row long."""
        cached = self.indexes.get(k)
        if cached is not None:
            return cached[0]
        file = self.file(k)
        if blob is not None:
            size, raw = len(blob), blob[-self.index_bytes:]
        else:
            try:
                with open(file, "rb") as f:
                    size = os.fstat(f.fileno()).st_size
                    raw = os.pread(f.fileno(), self.index_bytes, max(size - self.index_bytes, 0))
            except FileNotFoundError:
                raise self._missing(file) from None
        if size < self.index_bytes:
            raise _corrupt(file, f"truncated: {size} bytes, shorter than its shard index ({self.index_bytes} bytes)")
        if self._crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            raise _corrupt(file, "shard index checksum mismatch")
        index = np.frombuffer(raw[:-4], dtype="<u8").reshape(self.rows_per_file, 2)
        offset, nbytes, end = index[:, 0], index[:, 1], np.uint64(size - self.index_bytes)
        empty = (offset == _EMPTY) & (nbytes == _EMPTY)
        outside = ~empty & ((offset > end) | (nbytes > end - offset))  # end - offset wraps only where offset > end
        too_big = ~empty & ~outside & ((nbytes > self.max_chunk_bytes) | (nbytes < _MIN_CHUNK_BYTES))
        for bad, why in ((outside, f"lies outside the file's {int(end)} chunk bytes"),
                         (too_big, f"is no chunk of {self.shape[1:]} {self.dtype} "
                                   f"({_MIN_CHUNK_BYTES}..{self.max_chunk_bytes} bytes once compressed)")):
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                raise _corrupt(file, f"shard index entry {j} (offset {int(offset[j])}, {int(nbytes[j])} bytes) {why}")
        self.indexes[k] = (index, size)
        return index

    def _file_rows(self, k: int) -> np.ndarray:
        """All rows of file k (rows_per_file of them; past the array's end: fill)."""
        file = self.file(k)
        blob = self._read_file(k)
        if not self.sharded:
            return self._decode(blob, file, "chunk", (self.rows_per_file, *self.shape[1:]))
        index = self._index(k, blob)
        out = np.full((self.rows_per_file, *self.shape[1:]), self.fill, dtype=self.dtype)
        for j, (offset, nbytes) in enumerate(index):
            if offset != _EMPTY and k * self.rows_per_file + j < self.shape[0]:
                row = out[j: j + 1].reshape(self.shape[1:])  # a view, also of a 0-d row (out[j] is a copy there)
                self._decode(blob[int(offset): int(offset) + int(nbytes)], file, f"chunk {j}", self.shape[1:], out=row)
        return out

    def file_problem(self, k: int, min_chunks: int = 0) -> str | None:
        """What is wrong with file k, or None when it is present and whole: it exists; one
        chunk: it decodes (its CRC32C verifies); a shard: its index verifies (its CRC32C,
        every entry inside the file, ``_index``) and lists at least ``min_chunks`` written
        chunks (each chunk's own CRC32C is checked whenever it is read). Reads only the index
        of a shard."""
        if not self.direct:
            raise LayoutNotHandled(f"{self.path}: not a layout car1 checks file by file")
        file = self.file(k)
        if not file.is_file():
            return f"{file} missing"
        self.indexes.pop(k, None)  # the file may have been rewritten since it was cached
        try:
            if not self.sharded:
                self._file_rows(k)
                return None
            index = self._index(k)
        except Car1InputError as err:
            return str(err)
        finally:
            self.indexes.pop(k, None)
        written = int((index[:, 0] != _EMPTY).sum())
        if written < min_chunks:
            return f"{file}: {written} chunks, {min_chunks} expected"
        return None

    # -- reads

    def row(self, row: int) -> np.ndarray:
        """One sample: for a sharded array one pread (its shard index cached)."""
        if not 0 <= int(row) < self.shape[0]:
            raise IndexError(f"{self.path}: row {row} out of range for {self.shape[0]} rows")
        if not self.direct:
            return np.asarray(self.zarr_array()[row])
        k, j = divmod(int(row), self.rows_per_file)
        if not self.sharded:
            return self._file_rows(k)[j]
        offset, nbytes = (int(v) for v in self._index(k)[j])
        if offset == _EMPTY:
            return np.full(self.shape[1:], self.fill, dtype=self.dtype)
        file = self.file(k)
        try:
            with open(file, "rb") as f:
                chunk = os.pread(f.fileno(), nbytes, offset)  # nbytes: checked against the file when its index was read
        except FileNotFoundError:
            raise self._missing(file) from None
        if len(chunk) != nbytes:
            raise _corrupt(file, f"chunk {j}: {len(chunk)} of its {nbytes} bytes left (the file shrank since its "
                                 "index was read)")
        return self._decode(chunk, file, f"chunk {j}", self.shape[1:])

    def rows(self, start: int, stop: int) -> np.ndarray:
        """Rows start..stop; reads each file they touch once."""
        if not self.direct:
            return np.asarray(self.zarr_array()[start:stop])
        parts = []
        per = self.rows_per_file
        for k in range(start // per, -(-stop // per)):
            lo, hi = max(start, k * per) - k * per, min(stop, (k + 1) * per) - k * per
            parts.append(self._file_rows(k)[lo:hi])
        return np.concatenate(parts) if parts else np.zeros((0, *self.shape[1:]), dtype=self.dtype)

    def whole(self) -> np.ndarray:
        return self.rows(0, self.shape[0])


# --------------------------------------------------------------------------- writing


def write_store_file(path: Path, buffers: list) -> None:
    """One store file written whole: into a temporary sibling ``NAME.<hex>.partial`` (the
    name zarr-python gives its own, which prepare clears before it writes a shard again),
    renamed into place, so a file is either absent or whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex}.partial")
    try:
        with open(tmp, "wb") as f:
            f.writelines(buffers)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class ArrayFileWriter:
    """The files of one store array encoded by car1, byte for byte what zarr-python writes
    for the same rows (tests/test_store_tools.py compares them) from the codecs in the
    array's zarr.json: each chunk bytes (little endian) -> zstd -> crc32c; a shard is its
    one-row chunks in row order, then the index (offset, nbytes as uint64 little endian per
    chunk; rows past the array's end unwritten) and the index's CRC32C. Why not zarr-python:
    its write of one shard (asyncio, a codec pipeline per inner chunk, copies of every row)
    cost prepare more per sample than preparing the sample's radar (docs/benchmarks.md,
    bench_prepare). Prepare encodes each per-sample row as soon as it is made and keeps only
    the encoded chunks; a file is written once, whole (``write_store_file``)."""

    def __init__(self, store_path: str | Path, name: str):
        import google_crc32c
        from numcodecs import Zstd

        self.path = Path(store_path) / name
        meta = json.loads((self.path / "zarr.json").read_text())
        self.sharded, file_shape = parse_layout(meta)  # LayoutNotHandled: not a layout car1 writes
        codecs = meta["codecs"][0]["configuration"]["codecs"] if self.sharded else meta["codecs"]
        zstd = codecs[1].get("configuration") or {}
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"]).newbyteorder("<")
        self.fill = meta.get("fill_value", 0)
        self.rows_per_file = file_shape[0]
        self._zstd = Zstd(level=int(zstd.get("level", 0)), checksum=bool(zstd.get("checksum", False)))
        self._crc32c = google_crc32c.value
        self._empty_chunk: bytes | None = None

    def _checked(self, buffer: bytes) -> list[bytes]:
        return [buffer, self._crc32c(buffer).to_bytes(4, "little")]

    def encode_chunk(self, rows: np.ndarray) -> bytes:
        """One chunk: a per-sample array's row (sample shape) or a small array's whole file
        (rows_per_file rows). Returns zstd(bytes) + CRC32C."""
        data = np.ascontiguousarray(rows, dtype=self.dtype)
        if data.shape not in (self.shape[1:], (self.rows_per_file, *self.shape[1:])):
            raise ValueError(f"{self.path}: a chunk of shape {data.shape}, the array's rows are {self.shape[1:]}")
        return b"".join(self._checked(self._zstd.encode(data)))

    def empty_chunk(self) -> bytes:
        """The encoded chunk of a row of fill values (a skipped sample's), encoded once."""
        if self._empty_chunk is None:
            self._empty_chunk = self.encode_chunk(np.full(self.shape[1:], self.fill, dtype=self.dtype))
        return self._empty_chunk

    def write_file(self, k: int, chunks: list[bytes]) -> None:
        """File k: one encoded chunk (a small array) or the encoded rows of shard k in order
        (those inside the array; the rest of the shard stays unwritten, as zarr-python leaves it)."""
        file = array_file(self.path, len(self.shape), k)
        rows = min(self.rows_per_file, self.shape[0] - k * self.rows_per_file)
        if not self.sharded:
            if len(chunks) != 1:
                raise ValueError(f"{file}: one chunk per file, got {len(chunks)}")
            write_store_file(file, chunks)
            return
        if len(chunks) != rows:
            raise ValueError(f"{file}: shard {k} holds {rows} rows, got {len(chunks)} chunks")
        index = np.full((self.rows_per_file, 2), _EMPTY, dtype="<u8")
        sizes = np.array([len(c) for c in chunks], dtype="<u8")
        index[:rows, 0] = np.cumsum(sizes) - sizes
        index[:rows, 1] = sizes
        write_store_file(file, [*chunks, *self._checked(index.tobytes())])


def read_whole_array(store_path: str | Path, name: str, layouts: dict[str, ArrayLayout] | None = None) -> np.ndarray:
    """All of a store array (see ArrayReader): one file read per shard, checksums checked;
    with ``layouts`` (``store_layouts``) its zarr.json checked against car1's layout."""
    reader = ArrayReader(store_path, name) if layouts is None else store_reader(store_path, name, layouts)
    return reader.whole()


# --------------------------------------------------------------------------- what the loader holds


@dataclass(frozen=True)
class StoreTables:
    """The small per-sample arrays of a store, as flat numpy (indexed by store row): read
    once, no per-sample Python objects, so forked loader workers share these pages.

    Boxes are packed without padding: sample row r owns ``box_offsets[r]:box_offsets[r+1]``.
    """

    num_rows: int
    valid_rows: np.ndarray  # int64 store rows with sample/valid == 1
    tokens: np.ndarray  # (rows,) fixed-width bytes "S32"
    intrinsics: np.ndarray  # (rows, 6, 3, 3) float64
    cam_to_ref: np.ndarray  # (rows, 6, 4, 4) float64
    image_size: np.ndarray  # (rows, 6, 2) int32 (w, h)
    jpeg_size: np.ndarray  # (rows, 6) int32
    radar_count: np.ndarray  # (rows,) int32
    box_offsets: np.ndarray  # (rows + 1,) int64
    footprints: np.ndarray  # (boxes, 4, 2) float32, as stored
    visibility: np.ndarray  # (boxes,) uint8
    is_vehicle: np.ndarray  # (boxes,) bool
    category: np.ndarray  # (boxes,) int16 index into category_names
    lidar_radar_points: np.ndarray  # (boxes,) int32 num_lidar_pts + num_radar_pts (the label protocols select on it)
    category_names: tuple[str, ...] = ()  # attrs car1.categories
    ego_to_global: np.ndarray | None = None  # (rows, 4, 4) float64 ego pose at t_ref
    map_vertex_count: np.ndarray | None = None  # (rows,) int32, a store with map layers only
    map_ring_count: np.ndarray | None = None  # (rows,) int32
    map_square: np.ndarray | None = None  # (rows, 3) float64 x, y, half-size of the stored geometry's square

    @classmethod
    def read(cls, store_path: str | Path) -> "StoreTables":
        """The tables of a store, every value that sizes or indexes something checked first
        (``check_store_tables``): the counts of the variable-length rows (radar points, boxes,
        JPEG bytes) within their arrays, stored image sizes, box categories, tokens."""
        meta = readable_store_attrs(store_path)
        layouts = store_layouts(store_path, meta)
        categories, vehicle_categories = _attr_strings(meta, store_path, "categories"), _attr_strings(
            meta, store_path, "vehicle_categories")

        def whole(name: str) -> np.ndarray:
            return read_whole_array(store_path, name, layouts)

        valid = whole("sample/valid") == 1
        box_count, radar_count, jpeg_size = whole("boxes/count"), whole("radar/count"), whole("camera/jpeg_size")
        image_size, category, tokens = whole("camera/image_size"), whole("boxes/category"), whole("sample/token")
        check_store_tables(store_path, meta, layouts, valid, box_count, radar_count, jpeg_size, image_size, category, tokens)
        map_counts = {}
        if "map/vertex_count" in layouts:
            for name, capacity_of in (("map/vertex_count", "map/vertices"), ("map/ring_count", "map/rings")):
                counts = whole(name)
                _first_outside(store_path, name, layouts, counts, 0, layouts[capacity_of].shape[1], "its capacity")
                map_counts[name.replace("/", "_")] = counts.astype(np.int32)
            map_counts["map_square"] = whole("map/square").astype(np.float64)
        vehicle_index = np.array([c in set(vehicle_categories) for c in categories] + [False], dtype=bool)
        box_count = box_count.astype(np.int64)
        footprints = whole("boxes/footprint")
        keep = np.arange(footprints.shape[1])[None, :] < box_count[:, None]  # drop padding rows
        category = category[keep]
        return cls(
            num_rows=len(box_count),
            valid_rows=np.flatnonzero(valid).astype(np.int64),
            tokens=np.array([decode_token(t) for t in tokens], dtype="S32"),
            intrinsics=whole("camera/intrinsics").astype(np.float64),
            cam_to_ref=whole("camera/cam_to_ref").astype(np.float64),
            image_size=image_size.astype(np.int32),
            jpeg_size=jpeg_size.astype(np.int32),
            radar_count=radar_count.astype(np.int32),
            box_offsets=np.concatenate([[0], np.cumsum(box_count)]).astype(np.int64),
            footprints=footprints.astype(np.float32)[keep],
            visibility=whole("boxes/visibility").astype(np.uint8)[keep],
            is_vehicle=vehicle_index[category],  # category -1 (padding) never survives `keep`
            category=category.astype(np.int16),
            lidar_radar_points=(whole("boxes/num_lidar_pts").astype(np.int32)
                                + whole("boxes/num_radar_pts").astype(np.int32))[keep],
            category_names=tuple(categories),
            ego_to_global=whole("sample/ego_to_global").astype(np.float64),
            **map_counts,
        )

    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray))


def _attr_strings(meta: dict, path: str | Path, key: str) -> list[str]:
    values = meta.get(key)
    if not isinstance(values, list) or not all(isinstance(v, str) for v in values):
        raise Car1InputError(f"{path}: attrs car1.{key} is not a list of names (damaged zarr.json); prepare the store again")
    return values


def _first_outside(store_path: str | Path, name: str, layouts: dict[str, ArrayLayout], values: np.ndarray,
                   low: int, high: int, what: str, where: np.ndarray | None = None) -> None:
    """Raise naming the file and row of the first of ``values`` (rows on axis 0; only those
    ``where`` is true) outside low..high."""
    bad = (values < low) | (values > high)
    if where is not None:
        bad &= where
    if bad.any():
        at = np.argwhere(bad)[0]
        layout = layouts[name]
        file = array_file(Path(store_path) / name, len(layout.shape), int(at[0]) // layout.rows_per_file)
        raise _corrupt(file, f"row {int(at[0])} of {name} holds {values[tuple(at)]}, {what} {low}..{high}")


def check_store_tables(store_path: str | Path, meta: dict, layouts: dict[str, ArrayLayout], valid: np.ndarray,
                       box_count: np.ndarray, radar_count: np.ndarray, jpeg_size: np.ndarray, image_size: np.ndarray,
                       category: np.ndarray, tokens: np.ndarray) -> None:
    """The values of the small arrays that size or index something else, checked before they
    do: counts within their rows' capacity (what is sliced, never read past), stored image
    sizes those of attrs car1.image_size (what decode buffers are made for; at most 1600x900),
    box categories indices into attrs car1.categories, tokens ASCII."""
    try:
        w, h = (int(v) for v in meta["image_size"])
    except (KeyError, TypeError, ValueError):
        w = h = 0
    if not (1 <= w <= IMAGE_WIDTH and 1 <= h <= IMAGE_HEIGHT):
        raise Car1InputError(f"{store_path}: attrs car1.image_size {meta.get('image_size')!r} is no stored image size "
                             f"(1..{IMAGE_WIDTH} x 1..{IMAGE_HEIGHT}; damaged zarr.json); prepare the store again")
    _first_outside(store_path, "boxes/count", layouts, box_count, 0, layouts["boxes/category"].shape[1], "box capacity")
    _first_outside(store_path, "radar/count", layouts, radar_count, 0, layouts["radar/points"].shape[1], "point capacity")
    _first_outside(store_path, "camera/jpeg_size", layouts, jpeg_size, 0, layouts["camera/jpeg"].shape[2], "JPEG capacity")
    for column, (size, axis) in enumerate(((w, "width"), (h, "height"))):  # rows left out (not valid) hold zeros
        _first_outside(store_path, "camera/image_size", layouts, image_size[..., column], size, size,
                       f"stored image {axis} (attrs car1.image_size)", where=np.broadcast_to(valid[:, None], jpeg_size.shape))
    boxes = np.arange(category.shape[1])[None, :] < box_count[:, None]
    _first_outside(store_path, "boxes/category", layouts, category, 0, len(meta["categories"]) - 1,
                   "an index into attrs car1.categories", where=boxes)
    _first_outside(store_path, "sample/token", layouts, tokens, 0, 0x7F, "a token is ASCII bytes")


class ProcessReaders:
    """What one process holds open of a store: an ArrayReader per array (shard indexes
    cached) and scratch buffers per thread (loader threads share the rest). Made again
    after a fork (``pid``): nothing opened before a fork is reused."""

    def __init__(self, store_path: str):
        self.pid = os.getpid()
        self.store_path = store_path
        self.readers: dict[str, ArrayReader] = {}
        self.layouts: dict[str, ArrayLayout] | None = None  # what the store's attrs describe, read once
        self.lock = threading.Lock()
        self.scratch = threading.local()

    def reader(self, name: str) -> ArrayReader:
        """The reader of array ``name``, its zarr.json checked against the store's layout."""
        reader = self.readers.get(name)
        if reader is None:
            with self.lock:
                reader = self.readers.get(name)
                if reader is None:
                    if self.layouts is None:
                        self.layouts = store_layouts(self.store_path, read_car1_attrs(self.store_path))
                    reader = self.readers[name] = store_reader(self.store_path, name, self.layouts)
        return reader
