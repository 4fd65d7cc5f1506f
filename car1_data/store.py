"""The prepared store: one zarr v3 group per split, described by ``STORE_ARRAYS``.

Every array has one sample per chunk on axis 0 and shards of ``samples_per_shard``
samples; every chunk carries a CRC32C checksum. All arrays are plain numeric (tokens are
ASCII bytes in uint8, JPEGs zero-padded uint8 with their sizes), so any zarr v3 reader can
open them. ``attrs["car1"]`` describes the rest (options, frame, grids, orders, names).
docs/cache-format.md documents each array; tests/test_cache_format_doc.py keeps the two in step.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from car1_data.conventions import (
    CAMERA_ORDER,
    GRID_200,
    GRID_256,
    RADAR_FEATURE_NAMES,
    RADAR_ORDER,
    RADAR_POINT_COLUMNS,
)
from car1_data.errors import Car1InputError

SCHEMA_VERSION = 1
GRIDS_STORED = (GRID_200, GRID_256)
TOKEN_LENGTH = 32


@dataclass(frozen=True)
class ArraySpec:
    name: str
    sample_shape: tuple[int, ...]
    dtype: str
    unit: str
    description: str
    compress_level: int = 3  # zstd level; 0 = no compression (data that does not shrink)


def store_arrays(radar_capacity: int, box_capacity: int, jpeg_capacity: int) -> tuple[ArraySpec, ...]:
    """Every array of a store, per-sample shape first-axis-less."""
    n_cam, n_radar = len(CAMERA_ORDER), len(RADAR_ORDER)
    specs = [
        ArraySpec("sample/token", (TOKEN_LENGTH,), "uint8", "ASCII", "nuScenes sample token, 32 ASCII hex characters"),
        ArraySpec("sample/timestamp", (), "int64", "microseconds", "t_ref: timestamp of the LIDAR_TOP key frame"),
        ArraySpec("sample/scene", (), "int32", "index", "index into attrs car1.scenes"),
        ArraySpec("sample/ego_to_global", (4, 4), "float64", "m", "ref -> global (ego pose at t_ref)"),
        ArraySpec("sample/valid", (), "uint8", "flag", "1 = sample written; 0 = left out (--on-error skip, listed in attrs car1.skipped)"),
        ArraySpec("camera/jpeg", (n_cam, jpeg_capacity), "uint8", "bytes",
                  "JPEG file bytes per camera (camera_order), zero-padded; the first jpeg_size bytes are the file", 1),
        ArraySpec("camera/jpeg_size", (n_cam,), "int32", "bytes", "length of each JPEG in camera/jpeg"),
        ArraySpec("camera/image_size", (n_cam, 2), "int32", "pixels", "(width, height) of each stored image"),
        ArraySpec("camera/intrinsics", (n_cam, 3, 3), "float64", "pixels", "K of the stored image (pixel centres at integers)"),
        ArraySpec("camera/cam_to_ego", (n_cam, 4, 4), "float64", "m", "camera at its own timestamp -> ref"),
        ArraySpec("camera/timestamp", (n_cam,), "int64", "microseconds", "timestamp of each image"),
        ArraySpec("radar/points", (radar_capacity, len(RADAR_POINT_COLUMNS)), "float32", "see columns",
                  "accumulated radar points in ref, columns in attrs car1.radar.point_columns; rows >= radar/count are 0"),
        ArraySpec("radar/features", (radar_capacity, len(RADAR_FEATURE_NAMES)), "float32", "see names",
                  "CaR1's 42-feature encoding of each point, names in attrs car1.radar.feature_names"),
        ArraySpec("radar/count", (), "int32", "points", "number of valid rows in radar/points and radar/features"),
        ArraySpec("radar/sweeps", (n_radar,), "uint8", "sweeps", "sweeps accumulated per radar (radar_order)"),
        ArraySpec("boxes/center", (box_capacity, 3), "float32", "m", "box centre in ref"),
        ArraySpec("boxes/size", (box_capacity, 3), "float32", "m", "(w, l, h): l along the heading"),
        ArraySpec("boxes/yaw", (box_capacity,), "float32", "rad", "heading of the box x axis in the ref xy plane"),
        ArraySpec("boxes/footprint", (box_capacity, 4, 2), "float32", "m",
                  "xy of the bottom rectangle's corners in ref, in order around it: the labels' polygons"),
        ArraySpec("boxes/category", (box_capacity,), "int16", "index", "index into attrs car1.categories; -1 = padding"),
        ArraySpec("boxes/visibility", (box_capacity,), "uint8", "token", "nuScenes visibility token 1..4"),
        ArraySpec("boxes/num_lidar_pts", (box_capacity,), "int32", "points", "lidar points in the box (nuScenes)"),
        ArraySpec("boxes/num_radar_pts", (box_capacity,), "int32", "points", "radar points in the box (nuScenes)"),
        ArraySpec("boxes/count", (), "int32", "boxes", "number of valid rows in boxes/*"),
    ]
    for grid in GRIDS_STORED:
        specs.append(ArraySpec(f"bev/visibility_{grid.name}", grid.shape, "uint8", "token",
                               f"highest visibility token of vehicle footprints covering each cell centre of grid {grid.name}, 0 = none"))
        specs.append(ArraySpec(f"bev/vehicle_{grid.name}", grid.shape, "uint8", "flag",
                               f"vehicle target on grid {grid.name}: bev/visibility_{grid.name} >= 2"))
    return tuple(specs)


def create_store(path: Path, num_samples: int, specs: tuple[ArraySpec, ...], samples_per_shard: int, attrs: dict) -> None:
    """Create the group and every array (metadata only) with ``attrs["car1"]``."""
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    for spec in specs:
        compressors = ([ZstdCodec(level=spec.compress_level)] if spec.compress_level else []) + [Crc32cCodec()]
        group.create_array(
            spec.name,
            shape=(num_samples, *spec.sample_shape),
            chunks=(1, *spec.sample_shape),
            shards=(samples_per_shard, *spec.sample_shape),
            dtype=spec.dtype,
            compressors=compressors,
            filters=None,
            fill_value=0,
            # every shard gets a file, even an all-zero one: a lost shard is then always detectable
            config={"write_empty_chunks": True},
            attributes={"unit": spec.unit, "description": spec.description},
        )
    group.attrs["car1"] = attrs


def read_car1_attrs(path: str | Path) -> dict:
    """attrs["car1"] of a store, or a clear error when ``path`` is no car1 store."""
    import zarr

    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise Car1InputError(f"{path}: not a zarr store (no zarr.json); create it with car1 prepare")
    try:
        attrs = zarr.open_group(str(path), mode="r").attrs.asdict()
    except Exception as err:  # a corrupt zarr.json
        raise Car1InputError(f"{path}: cannot open the store ({err})") from None
    if "car1" not in attrs:
        raise Car1InputError(f"{path}: a zarr store, but not one written by car1 prepare (no attrs car1)")
    return attrs["car1"]


def open_store(path: str | Path, require_complete: bool = True):
    """Open a prepared store read-only; refuse an incomplete or foreign-schema one."""
    import zarr

    meta = read_car1_attrs(path)
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise Car1InputError(
            f"{path}: store schema version {meta.get('schema_version')}, this car1 reads {SCHEMA_VERSION}; prepare it again"
        )
    if require_complete and not meta.get("complete"):
        raise Car1InputError(f"{path}: store is incomplete (prepare was interrupted); run the same car1 prepare command again to finish it")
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
