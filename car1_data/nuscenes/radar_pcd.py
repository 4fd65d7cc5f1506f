"""nuScenes radar PCD files (Continental ARS408): an exact, vectorised reader and writer.

A file is an ASCII header ending in ``DATA binary``, then WIDTH packed little-endian
43-byte records of 18 fields, then zero padding (real files are 4096 + 43*WIDTH bytes).
The reader decodes exactly WIDTH records with one structured ``np.frombuffer``; it is
bit-for-bit equal to ``nuscenes.utils.data_classes.RadarPointCloud.from_file`` with the
filters disabled (see tests/test_radar_pcd.py), about 20x faster.

Filtering is a separate pure function (``radar_keep_mask``) over parsed fields: the devkit
keeps its keep-lists as mutable class attributes shared by the whole process; here a
filter is a value you pass.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Field layout of every nuScenes radar file, in file order.
RADAR_FIELDS: tuple[str, ...] = (
    "x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp",
    "is_quality_valid", "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0",
    "vx_rms", "vy_rms",
)
_RADAR_SIZES = ("4", "4", "4", "1", "2", "4", "4", "4", "4", "4", "1", "1", "1", "1", "1", "1", "1", "1")
_RADAR_TYPES = ("F", "F", "F", "I", "I", "F", "F", "F", "F", "F", "I", "I", "I", "I", "I", "I", "I", "I")
_NUMPY_CODE = {("F", "4"): "<f4", ("F", "8"): "<f8", ("I", "1"): "i1", ("I", "2"): "<i2", ("I", "4"): "<i4",
               ("U", "1"): "u1", ("U", "2"): "<u2", ("U", "4"): "<u4"}

RADAR_DTYPE = np.dtype([(name, _NUMPY_CODE[(t, s)]) for name, t, s in zip(RADAR_FIELDS, _RADAR_TYPES, _RADAR_SIZES)])
assert RADAR_DTYPE.itemsize == 43

# Header lines in the fixed order of real files (the devkit parses by line position).
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_DATA_MARKER = b"DATA binary"
_MAX_HEADER_BYTES = 4096
_PADDED_SIZE = 4096  # real files: header + padding = 4096 bytes, then 43*WIDTH bytes of points


class RadarPcdError(ValueError):
    """A radar PCD file that cannot be read; the message names the file and the problem."""


def _header_error(path: str, what: str) -> RadarPcdError:
    return RadarPcdError(f"{path}: malformed radar PCD header: {what}")


def _parse_header(path: str, blob: bytes) -> tuple[int, int]:
    """Return (width, offset of the first record) after validating the header."""
    end = blob.find(_DATA_MARKER, 0, _MAX_HEADER_BYTES)
    if end < 0:
        raise _header_error(path, "no 'DATA binary' line in the first 4096 bytes (is this a binary PCD file?)")
    newline = blob.find(b"\n", end)
    if newline < 0:
        raise RadarPcdError(f"{path}: truncated: the file ends inside the header")
    try:
        text = blob[:newline].decode("ascii")
    except UnicodeDecodeError:
        raise _header_error(path, "non-ASCII bytes before 'DATA binary'") from None
    lines = [ln.strip() for ln in text.split("\n") if ln.strip()]
    if not lines or not lines[0].startswith("#"):
        raise _header_error(path, "the first line must be a '#' comment")
    fields: dict[str, list[str]] = {}
    keys = []
    for ln in lines[1:]:
        key, *values = ln.split()
        keys.append(key)
        fields[key] = values
    if tuple(keys) != _HEADER_KEYS:
        raise _header_error(path, f"expected lines {' '.join(_HEADER_KEYS)} in that order, found {' '.join(keys)}")
    if tuple(fields["FIELDS"]) != RADAR_FIELDS:
        raise _header_error(path, f"FIELDS are {' '.join(fields['FIELDS'])}, expected the 18 nuScenes radar fields")
    if tuple(fields["SIZE"]) != _RADAR_SIZES or tuple(fields["TYPE"]) != _RADAR_TYPES:
        raise _header_error(path, "SIZE/TYPE do not match the nuScenes radar record layout (43 bytes)")
    if any(c != "1" for c in fields["COUNT"]) or len(fields["COUNT"]) != len(RADAR_FIELDS):
        raise _header_error(path, "COUNT must be 1 for every field")
    try:
        width = int(fields["WIDTH"][0])
        height = int(fields["HEIGHT"][0])
        points = int(fields["POINTS"][0])
    except (IndexError, ValueError):
        raise _header_error(path, "WIDTH, HEIGHT and POINTS must be integers") from None
    if width < 0:
        raise _header_error(path, f"WIDTH {width} is negative")
    if height != 1:
        raise _header_error(path, f"HEIGHT {height} is not supported (radar files are unorganised, HEIGHT 1)")
    if points != width:
        raise _header_error(path, f"POINTS {points} differs from WIDTH {width}")
    return width, newline + 1


def parse_radar_pcd(blob: bytes, path: str = "<bytes>") -> np.ndarray:
    """Decode the bytes of a radar PCD file into a structured array of RADAR_DTYPE, shape (WIDTH,).

    The devkit's convention holds: a file whose first record contains a NaN is an empty
    cloud (the sensor writes one NaN point when it saw nothing).
    """
    width, offset = _parse_header(path, blob)
    need = width * RADAR_DTYPE.itemsize
    have = len(blob) - offset
    if have < need:
        raise RadarPcdError(
            f"{path}: truncated: header says WIDTH {width} ({need} bytes of points) but only {have} bytes follow the header"
        )
    points = np.frombuffer(blob, dtype=RADAR_DTYPE, count=width, offset=offset).copy()
    if width > 0:
        first = points[0]
        if any(np.isnan(first[name]) for name in RADAR_FIELDS if RADAR_DTYPE[name].kind == "f"):
            return np.zeros(0, dtype=RADAR_DTYPE)
    return points


def read_radar_pcd(path: str | os.PathLike) -> np.ndarray:
    """Read a nuScenes radar PCD file: structured array (WIDTH,) with the 18 named fields."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: radar file not found") from None
    return parse_radar_pcd(blob, path)


def radar_points_to_matrix(points: np.ndarray) -> np.ndarray:
    """(18, N) float64 in field order: the devkit's ``RadarPointCloud.points`` layout."""
    return np.stack([points[name].astype(np.float64) for name in RADAR_FIELDS], axis=0) if len(points) else np.zeros(
        (len(RADAR_FIELDS), 0), dtype=np.float64
    )


def encode_radar_pcd(points: np.ndarray) -> bytes:
    """Bytes of a radar PCD file in the exact layout of real nuScenes files (with padding)."""
    points = np.asarray(points, dtype=RADAR_DTYPE)
    width = len(points)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(RADAR_FIELDS)}\n"
        f"SIZE {' '.join(_RADAR_SIZES)}\n"
        f"TYPE {' '.join(_RADAR_TYPES)}\n"
        f"COUNT {' '.join('1' for _ in RADAR_FIELDS)}\n"
        f"WIDTH {width}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {width}\n"
        "DATA binary\n"
    ).encode("ascii")
    body = points.tobytes()
    padding = b"\x00" * max(0, _PADDED_SIZE - len(header))
    return header + body + padding


def write_radar_pcd(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write a radar PCD file in the real layout. An empty cloud is written the devkit's way:
    one record whose first value is NaN."""
    points = np.asarray(points, dtype=RADAR_DTYPE)
    if len(points) == 0:
        points = np.zeros(1, dtype=RADAR_DTYPE)
        points["x"] = np.nan
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(encode_radar_pcd(points))
    os.replace(tmp, path)


# --------------------------------------------------------------------------- filters


@dataclass(frozen=True)
class RadarFilter:
    """Keep-lists for the three state fields; ``None`` keeps every value of that field."""

    invalid_state: tuple[int, ...] | None
    dyn_prop: tuple[int, ...] | None
    ambig_state: tuple[int, ...] | None

    def describe(self) -> dict:
        return {"invalid_state": self.invalid_state, "dyn_prop": self.dyn_prop, "ambig_state": self.ambig_state}


# The devkit's defaults (RadarPointCloud class attributes): chosen by its maintainers for
# visualisation; CaR1 trains with them.
DEVKIT_DEFAULT_FILTER = RadarFilter(invalid_state=(0,), dyn_prop=tuple(range(7)), ambig_state=(3,))
# The devkit's ``disable_filters()``: every state value it knows.
NO_FILTER = RadarFilter(invalid_state=None, dyn_prop=None, ambig_state=None)
RADAR_FILTERS: dict[str, RadarFilter] = {"devkit": DEVKIT_DEFAULT_FILTER, "none": NO_FILTER}


def radar_filter_by_name(name: str) -> RadarFilter:
    try:
        return RADAR_FILTERS[name]
    except KeyError:
        raise ValueError(f"unknown radar filter {name!r}; choose one of: {', '.join(RADAR_FILTERS)}") from None


def radar_keep_mask(
    invalid_state: np.ndarray, dyn_prop: np.ndarray, ambig_state: np.ndarray, radar_filter: RadarFilter
) -> np.ndarray:
    """Boolean mask of the points a filter keeps. Pure: depends only on its arguments.

    Works on any numeric arrays of equal shape (raw int8 fields or float columns of a store).
    """
    keep = np.ones(np.shape(invalid_state), dtype=bool)
    for values, allowed in (
        (invalid_state, radar_filter.invalid_state),
        (dyn_prop, radar_filter.dyn_prop),
        (ambig_state, radar_filter.ambig_state),
    ):
        if allowed is not None:
            keep &= np.isin(np.asarray(values), np.asarray(allowed, dtype=np.float64))
    return keep


def filter_radar_points(points: np.ndarray, radar_filter: RadarFilter) -> np.ndarray:
    """The points of a structured radar array that a filter keeps."""
    return points[radar_keep_mask(points["invalid_state"], points["dyn_prop"], points["ambig_state"], radar_filter)]
