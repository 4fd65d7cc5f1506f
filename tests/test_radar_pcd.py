"""The radar reader against nuscenes-devkit's RadarPointCloud.from_file, bit for bit."""
from __future__ import annotations

import numpy as np
import pytest

from car1_data.nuscenes.radar_pcd import (
    DEVKIT_DEFAULT_FILTER,
    NO_FILTER,
    RADAR_DTYPE,
    RADAR_FIELDS,
    RadarFilter,
    RadarPcdError,
    encode_radar_pcd,
    filter_radar_points,
    radar_keep_mask,
    radar_points_to_matrix,
    read_radar_pcd,
    write_radar_pcd,
)
from tests.conftest import HAS_DEVKIT, requires_devkit

if HAS_DEVKIT:  # the reference; without it the tests that use it skip (NO_DEVKIT)
    from nuscenes.utils.data_classes import RadarPointCloud

# The devkit's disable_filters() values, passed as arguments so no class state is touched.
DEVKIT_DISABLED = dict(invalid_states=list(range(18)), dynprop_states=list(range(8)), ambig_states=list(range(5)))
DEVKIT_DEFAULTS = dict(invalid_states=[0], dynprop_states=list(range(7)), ambig_states=[3])


def _real_radar_files(root):
    return sorted((root / "samples").glob("RADAR_*/*.pcd"))


@requires_devkit
def test_all_real_files_equal_devkit_bit_for_bit(real_dataroot):
    files = _real_radar_files(real_dataroot)
    assert len(files) == 405, f"expected the 405 real radar files, found {len(files)}"
    total = 0
    for path in files:
        ours = read_radar_pcd(path)
        theirs = RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED).points
        mine = radar_points_to_matrix(ours)
        assert mine.shape == theirs.shape, path
        assert mine.dtype == theirs.dtype == np.float64
        # bit for bit, NaN-aware: compare the raw bytes
        assert mine.tobytes() == theirs.tobytes(), path
        assert path.stat().st_size == 4096 + 43 * len(ours), "real layout: 4096 + 43 * WIDTH bytes"
        total += len(ours)
    assert total > 10_000


@requires_devkit
def test_filters_equal_devkit_defaults_on_real_files(real_dataroot):
    kept = raw = 0
    for path in _real_radar_files(real_dataroot)[::5]:
        points = read_radar_pcd(path)
        ours = radar_points_to_matrix(filter_radar_points(points, DEVKIT_DEFAULT_FILTER))
        theirs = RadarPointCloud.from_file(str(path), **DEVKIT_DEFAULTS).points
        assert ours.tobytes() == theirs.tobytes(), path
        none = radar_points_to_matrix(filter_radar_points(points, NO_FILTER))
        assert none.tobytes() == RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED).points.tobytes()
        kept += ours.shape[1]
        raw += len(points)
    # reference-facts: the devkit defaults keep about 46 % of raw points
    assert 0.3 < kept / raw < 0.6


def _synthetic_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = np.zeros(n, dtype=RADAR_DTYPE)
    for name in RADAR_FIELDS:
        kind = RADAR_DTYPE[name]
        if kind.kind == "f":
            pts[name] = rng.normal(0, 20, n).astype(np.float32)
        else:
            pts[name] = rng.integers(0, 5, n)
    pts["z"] = 0
    pts["invalid_state"] = rng.integers(0, 18, n)
    pts["dyn_prop"] = rng.integers(0, 8, n)
    return pts


@requires_devkit
def test_round_trip_and_devkit_agree_on_written_file(tmp_path):
    pts = _synthetic_points(77)
    path = tmp_path / "a.pcd"
    write_radar_pcd(path, pts)
    assert path.stat().st_size == 4096 + 43 * 77
    back = read_radar_pcd(path)
    assert back.tobytes() == pts.tobytes()
    theirs = RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED).points
    assert radar_points_to_matrix(back).tobytes() == theirs.tobytes()
    assert set(back.dtype.names) == set(RADAR_FIELDS) and len(RADAR_FIELDS) == 18


@requires_devkit
def test_first_point_nan_means_empty(tmp_path):
    pts = _synthetic_points(5)
    pts["rcs"][0] = np.nan
    path = tmp_path / "nan.pcd"
    path.write_bytes(encode_radar_pcd(pts))
    assert len(read_radar_pcd(path)) == 0
    assert RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED).points.shape == (18, 0)
    # a NaN elsewhere is a value, not the empty marker (the devkit agrees)
    pts = _synthetic_points(5)
    pts["rcs"][3] = np.nan
    path.write_bytes(encode_radar_pcd(pts))
    ours = radar_points_to_matrix(read_radar_pcd(path))
    assert ours.tobytes() == RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED).points.tobytes()
    # an empty cloud written by us is the devkit's empty marker
    write_radar_pcd(path, np.zeros(0, dtype=RADAR_DTYPE))
    assert len(read_radar_pcd(path)) == 0
    assert RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED).points.shape == (18, 0)


@requires_devkit
def test_width_zero_is_empty(tmp_path):
    path = tmp_path / "zero.pcd"
    path.write_bytes(encode_radar_pcd(np.zeros(0, dtype=RADAR_DTYPE)))
    points = read_radar_pcd(path)
    assert points.shape == (0,) and points.dtype == RADAR_DTYPE
    assert radar_points_to_matrix(points).shape == (18, 0)
    # the devkit asserts width > 0 here; we return the empty cloud it would mean
    with pytest.raises(AssertionError):
        RadarPointCloud.from_file(str(path), **DEVKIT_DISABLED)


def test_reads_exactly_width_records_ignoring_padding(tmp_path):
    pts = _synthetic_points(3)
    blob = encode_radar_pcd(pts) + encode_radar_pcd(_synthetic_points(4, seed=1))[:200]
    path = tmp_path / "pad.pcd"
    path.write_bytes(blob)
    assert read_radar_pcd(path).tobytes() == pts.tobytes()


def test_truncated_file_names_file_and_problem(tmp_path):
    blob = encode_radar_pcd(_synthetic_points(10))
    header_len = blob.index(b"DATA binary\n") + len(b"DATA binary\n")
    path = tmp_path / "cut.pcd"
    path.write_bytes(blob[: header_len + 43 * 10 - 1])
    with pytest.raises(RadarPcdError, match=r"cut\.pcd: truncated: header says WIDTH 10 \(430 bytes"):
        read_radar_pcd(path)
    path.write_bytes(blob[: header_len - 5])
    with pytest.raises(RadarPcdError, match=r"cut\.pcd: (truncated|malformed)"):
        read_radar_pcd(path)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda h: h.replace(b"WIDTH 10", b"WIDTH ten"), "WIDTH, HEIGHT and POINTS must be integers"),
        (lambda h: h.replace(b"DATA binary", b"DATA ascii"), "no 'DATA binary' line"),
        (lambda h: h.replace(b"FIELDS x y z", b"FIELDS x y q"), "FIELDS are"),
        (lambda h: h.replace(b"TYPE F F F I", b"TYPE F F F F"), "SIZE/TYPE"),
        (lambda h: h.replace(b"HEIGHT 1", b"HEIGHT 2"), "HEIGHT 2 is not supported"),
        (lambda h: h.replace(b"POINTS 10", b"POINTS 11"), "POINTS 11 differs from WIDTH 10"),
        (lambda h: h.replace(b"VERSION 0.7\n", b""), "expected lines"),
        (lambda h: h.replace(b"# .PCD", b"X .PCD"), "first line must be a '#' comment"),
    ],
)
def test_malformed_header_names_file_and_problem(tmp_path, mutate, message):
    path = tmp_path / "bad.pcd"
    path.write_bytes(mutate(encode_radar_pcd(_synthetic_points(10))))
    with pytest.raises(RadarPcdError) as err:
        read_radar_pcd(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_missing_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pcd: radar file not found"):
        read_radar_pcd(tmp_path / "nope.pcd")


def test_keep_mask_is_pure_and_matches_a_naive_loop():
    pts = _synthetic_points(500, seed=3)
    flt = RadarFilter(invalid_state=(0, 4), dyn_prop=(0, 2, 6), ambig_state=None)
    mask = radar_keep_mask(pts["invalid_state"], pts["dyn_prop"], pts["ambig_state"], flt)
    naive = [p["invalid_state"] in (0, 4) and p["dyn_prop"] in (0, 2, 6) for p in pts]
    assert mask.tolist() == naive
    # same answer for float columns (as stored in a cache) and unchanged filter objects
    mask_f = radar_keep_mask(pts["invalid_state"].astype(np.float32), pts["dyn_prop"].astype(np.float32),
                             pts["ambig_state"].astype(np.float32), flt)
    assert (mask_f == mask).all()
    assert DEVKIT_DEFAULT_FILTER.invalid_state == (0,) and NO_FILTER.dyn_prop is None
    assert radar_keep_mask(pts["invalid_state"], pts["dyn_prop"], pts["ambig_state"], NO_FILTER).all()
