"""The store as an interchange format and its tools, on a small store of the synthetic world: car1's one
reader (store.ArrayReader) against zarr-python, xarray, every array's attributes, the old
schema refused, car1 inspect X.zarr (report, --verify) and car1 show."""
from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from car1_data.conventions import GRID_200, RADAR_ORDER

SAMPLES = 4
SAMPLES_PER_SHARD = 2  # two shards per array, so a corrupt shard is told apart from a good one


@pytest.fixture(scope="module")
def small_store(synth_source, tmp_path_factory) -> Path:
    from car1_data.store.prepare import PrepareOptions, prepare

    out = tmp_path_factory.mktemp("store_tools")
    (summary,) = prepare(PrepareOptions(dataroot=str(synth_source.dataroot), version=synth_source.version,
                                        split=synth_source.split, out=str(out),
                                        limit=SAMPLES, radar_sweeps=1, samples_per_shard=SAMPLES_PER_SHARD,
                                        workers=1, progress=False))
    return Path(summary.path)


def car1(*args: str):
    from cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def copy_store(store: Path, tmp_path: Path) -> Path:
    target = tmp_path / store.name
    shutil.copytree(store, target)
    return target


def error_lines(result) -> list[str]:
    return [ln for ln in result.stderr.splitlines() if ln.startswith("car1: error:")]


def array_names(store: Path) -> list[str]:
    import zarr

    group = zarr.open_group(str(store), mode="r")
    return sorted(name for name, node in group.members(max_depth=None) if isinstance(node, zarr.Array))


def flip_byte(file: Path, at: int = 10) -> None:
    blob = bytearray(file.read_bytes())
    blob[at] ^= 0xFF
    file.write_bytes(bytes(blob))


# --------------------------------------------------------------------------- the store's reader


def test_reader_equals_zarr_python_on_every_array(small_store):
    import zarr

    from car1_data.store.layout import ArrayReader

    group = zarr.open_group(str(small_store), mode="r")
    names = array_names(small_store)
    assert len(names) == (36 if group.attrs["car1"]["map"] else 27)  # with the 9 map arrays of a world with its map
    assert any(name.startswith("map/") for name in names) == (group.attrs["car1"]["map"] is not None)
    for name in names:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # prepare's layout: read directly, no fallback warning
            reader = ArrayReader(small_store, name)
        assert reader.direct and reader.num_files == 2, name
        expected = group[name][:]
        whole = reader.whole()
        assert whole.dtype == expected.dtype and np.array_equal(whole, expected), name
        np.testing.assert_array_equal(reader.rows(1, 3), expected[1:3], err_msg=name)  # across two files
        np.testing.assert_array_equal(reader.row(SAMPLES - 1), expected[-1], err_msg=name)


def test_reader_checks_crc_and_a_missing_file_is_damage(small_store, tmp_path):
    from car1_data.errors import Car1InputError
    from car1_data.store.layout import ArrayReader, StoreTables

    store = copy_store(small_store, tmp_path)
    flip_byte(store / "radar" / "points" / "c" / "0" / "0" / "0")  # per-sample shard: sample 0's chunk
    reader = ArrayReader(store, "radar/points")
    with pytest.raises(Car1InputError, match="chunk 0 checksum"):
        reader.row(0)
    np.testing.assert_array_equal(reader.row(1), ArrayReader(small_store, "radar/points").row(1))
    flip_byte(store / "boxes" / "footprint" / "c" / "1" / "0" / "0" / "0")  # small array: one chunk per shard
    with pytest.raises(Car1InputError, match="checksum"):
        StoreTables.read(store)  # what Car1Dataset reads when it is made
    (store / "boxes" / "footprint" / "c" / "1" / "0" / "0" / "0").unlink()
    with pytest.raises(Car1InputError, match="shard file missing"):
        StoreTables.read(store)
    (store / "radar" / "points" / "c" / "1" / "0" / "0").unlink()
    with pytest.raises(Car1InputError, match="shard file missing"):
        ArrayReader(store, "radar/points").row(2)


@pytest.mark.parametrize("variant", ["index_at_start", "no_checksum", "layout_check_fails"])
def test_reader_falls_back_to_zarr_python_on_a_layout_it_does_not_know(small_store, tmp_path, monkeypatch, variant):
    """A layout car1's decoder does not handle (another writer, a future zarr) is read with
    zarr-python, with a warning, never misread."""
    import zarr
    from zarr.codecs import Crc32cCodec, ShardingCodec, ZstdCodec

    from car1_data.store import layout as store_module

    values = np.arange(6 * 3, dtype=np.int16).reshape(6, 3)
    if variant == "layout_check_fails":  # prepare's own layout, with the check simulating a zarr it does not know
        path, name = small_store, "boxes/count"
        values = zarr.open_array(str(small_store / name), mode="r")[:]

        def unknown(meta):
            raise store_module.LayoutNotHandled("simulated unknown zarr layout")

        monkeypatch.setattr(store_module, "parse_layout", unknown)
    else:
        path, name = tmp_path / "other.zarr", "x"
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        if variant == "index_at_start":
            serializer = ShardingCodec(chunk_shape=(1, 3), codecs=[zarr.codecs.BytesCodec(), ZstdCodec(), Crc32cCodec()],
                                       index_location="start")
            array = group.create_array(name, shape=(6, 3), chunks=(2, 3), dtype="int16", serializer=serializer,
                                       compressors=None, fill_value=0)
        else:
            array = group.create_array(name, shape=(6, 3), chunks=(2, 3), dtype="int16", fill_value=0)
        array[:] = values
    with pytest.warns(UserWarning, match="zarr-python"):
        reader = store_module.ArrayReader(path, name)
    assert not reader.direct
    np.testing.assert_array_equal(reader.whole(), values)
    np.testing.assert_array_equal(reader.row(3), values[3])
    np.testing.assert_array_equal(reader.rows(1, 4), values[1:4])


def test_xarray_opens_each_group_with_named_dims_and_units(small_store):
    import xarray as xr
    import zarr

    from car1_data.store.layout import read_car1_attrs, store_arrays

    meta = read_car1_attrs(small_store)
    specs = {s.name: s for s in store_arrays(meta["radar"]["capacity"], meta["boxes"]["capacity"], meta["jpeg_capacity"])}
    group = zarr.open_group(str(small_store), mode="r")
    tree = xr.open_datatree(small_store, engine="zarr", consolidated=False)
    assert tree.attrs["car1"]["schema_version"] == 2
    for name in ("sample", "camera", "radar", "boxes", "bev"):
        dataset = xr.open_zarr(small_store, group=name, consolidated=False)
        assert set(dataset.data_vars) == {s.split("/")[1] for s in specs if s.startswith(name + "/")}
        assert dataset.sizes["sample"] == SAMPLES
        for var, values in dataset.data_vars.items():
            spec = specs[f"{name}/{var}"]
            assert values.dims == spec.dims and values.attrs["long_name"] == spec.long_name, spec.name
            raw = group[spec.name][:]
            if spec.units.startswith("microseconds since"):  # decoded as datetimes: the Unix timestamps
                assert values.dtype.kind == "M"
                np.testing.assert_array_equal(values.values.astype("datetime64[us]").astype(np.int64), raw)
            else:
                assert values.attrs["units"] == spec.units, spec.name
                np.testing.assert_array_equal(values.values, raw, err_msg=spec.name)
        assert set(tree[name].data_vars) == set(dataset.data_vars)
    boxes = xr.open_zarr(small_store, group="boxes", consolidated=False)
    assert boxes.center.attrs["column_names"] == ["x", "y", "z"] and boxes.size.attrs["column_names"] == ["w", "l", "h"]


def test_every_array_carries_units_long_name_frame_and_dims(small_store):
    from car1_data.conventions import RADAR_POINT_COLUMNS

    for name in array_names(small_store):
        meta = json.loads((small_store / name / "zarr.json").read_text())
        attrs, ndim = meta["attributes"], len(meta["shape"])
        assert {"units", "long_name", "frame"} <= set(attrs) and all(attrs[k] for k in ("units", "long_name", "frame")), name
        dims = meta["dimension_names"]
        assert len(dims) == ndim and dims[0] == "sample" and len(set(dims)) == ndim, name
        if "column_names" in attrs:
            assert len(attrs["column_names"]) == len(attrs["column_units"]) == meta["shape"][-1], name
    columns = {name: json.loads((small_store / name / "zarr.json").read_text())["attributes"].get("column_names")
               for name in ("radar/points", "boxes/center", "boxes/size", "boxes/footprint", "camera/image_size")}
    assert columns["radar/points"] == list(RADAR_POINT_COLUMNS) and all(columns.values()), columns
    units = json.loads((small_store / "radar/points/zarr.json").read_text())["attributes"]["column_units"]
    assert dict(zip(RADAR_POINT_COLUMNS, units))["vx_comp"] == "m/s" and units[:3] == ["m", "m", "m"]


def test_a_store_of_the_old_schema_is_one_line_exit_2(small_store, tmp_path):
    import zarr

    from car1_data.errors import Car1InputError
    from car1_data.store.layout import StoreTables

    store = copy_store(small_store, tmp_path)
    group = zarr.open_group(str(store), mode="r+")
    group.attrs["car1"] = {**group.attrs["car1"], "schema_version": 1}
    for args in (("inspect", store), ("show", store, "--out", tmp_path / "x.png")):
        result = car1(*args)
        lines = error_lines(result)
        assert result.exit_code == 2 and len(lines) == 1, result.output
        assert "prepared by an older car1 (schema 1" in lines[0] and "car1 prepare again" in lines[0] and str(store) in lines[0]
    with pytest.raises(Car1InputError, match="older car1"):
        StoreTables.read(store)  # what Car1Dataset reads first


# --------------------------------------------------------------------------- inspect


def test_inspect_store_reports_samples_bytes_and_radar(small_store):
    import zarr

    result = car1("inspect", small_store, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["complete"] and report["schema_version"] == 2 and report["options"]["radar_sweeps"] == 1
    assert report["samples"] == {"total": SAMPLES, "valid": SAMPLES, "skipped": 0, "skipped_samples": []}
    files = sum(f.stat().st_size for f in small_store.rglob("*") if f.is_file())
    assert report["bytes"]["total"] == files and report["bytes"]["per_sample"] == files / SAMPLES
    group = zarr.open_group(str(small_store), mode="r")
    arrays = {name for name, node in group.members(max_depth=None) if isinstance(node, zarr.Array)}
    assert set(report["bytes"]["arrays"]) == arrays
    jpeg = report["bytes"]["arrays"]["camera/jpeg"]
    assert jpeg["bytes"] == sum(f.stat().st_size for f in (small_store / "camera/jpeg").rglob("*") if f.is_file())
    assert jpeg["bytes"] > 0.9 * files  # images are most of the store
    counts = group["radar/count"][:]
    points = report["radar"]["points_per_sample"]
    assert points == {"mean": float(counts.mean()), "min": int(counts.min()), "max": int(counts.max())}
    assert all(s == {"mean": 1.0, "min": 1, "max": 1} for s in report["radar"]["sweeps_per_radar"].values())
    assert list(report["radar"]["sweeps_per_radar"]) == list(RADAR_ORDER) and report["verify"] is None

    text = car1("inspect", small_store)
    assert text.exit_code == 0 and "complete" in text.stdout and "camera/jpeg" in text.stdout
    assert f"samples: {SAMPLES}  valid: {SAMPLES}  skipped: 0" in text.stdout


def test_verify_passes_on_a_good_store(small_store):
    result = car1("inspect", small_store, "--verify", "--json")
    assert result.exit_code == 0, result.output
    verify = json.loads(result.stdout)["verify"]
    assert verify["ok"] and not verify["failures"] and not verify["missing_shards"]
    assert verify["chunks_read"] > 0


def test_verify_detects_a_corrupted_chunk_byte(small_store, tmp_path):
    store = copy_store(small_store, tmp_path)
    shard = store / "bev" / "vehicle_200" / "c" / "1" / "0" / "0"  # samples 2 and 3
    data = bytearray(shard.read_bytes())
    data[10] ^= 0xFF  # inside the first stored chunk of the shard, far from the index at the end
    shard.write_bytes(bytes(data))
    result = car1("inspect", store, "--verify", "--json")
    assert result.exit_code == 1, result.output
    verify = json.loads(result.stdout)["verify"]
    assert not verify["ok"]
    assert [(f["array"], f["sample"] in (2, 3)) for f in verify["failures"]] == [("bev/vehicle_200", True)]
    assert "checksum" in verify["failures"][0]["error"]
    text = car1("inspect", store, "--verify")
    assert text.exit_code == 1 and "FAILED" in text.stdout and "bev/vehicle_200" in text.stdout


def test_verify_detects_a_lost_shard_file(small_store, tmp_path):
    store = copy_store(small_store, tmp_path)
    (store / "camera" / "jpeg_size" / "c" / "0" / "0").unlink()
    result = car1("inspect", store, "--verify", "--json")
    assert result.exit_code == 1
    verify = json.loads(result.stdout)["verify"]
    assert [m["array"] for m in verify["missing_shards"]] == ["camera/jpeg_size"]


def test_verify_reports_an_incomplete_store(small_store, tmp_path):
    import zarr

    store = copy_store(small_store, tmp_path)
    group = zarr.open_group(str(store), mode="r+")
    group.attrs["car1"] = {**group.attrs["car1"], "complete": False}
    plain = car1("inspect", store)
    assert plain.exit_code == 0 and "INCOMPLETE" in plain.stdout  # a report, not a check
    result = car1("inspect", store, "--verify")
    assert result.exit_code == 1 and "incomplete" in result.stdout


@pytest.mark.parametrize("kind", ["folder", "foreign_zarr"])
def test_inspect_bad_input_is_one_line_exit_2(tmp_path, kind):
    import zarr

    path = tmp_path / "x.zarr"
    if kind == "folder":
        path.mkdir()
    else:
        zarr.open_group(str(path), mode="w", zarr_format=3).attrs["other"] = 1
    result = car1("inspect", path, "--verify")
    assert result.exit_code == 2
    lines = error_lines(result)
    assert len(lines) == 1 and str(path) in lines[0], result.stderr


def test_inspect_without_store_or_dataroot_is_exit_2():
    result = car1("inspect")
    assert result.exit_code == 2 and len(error_lines(result)) == 1


# --------------------------------------------------------------------------- show


def known_vehicle_cell(store: Path, index: int) -> tuple[float, float]:
    """Centre (x, y) of a vehicle cell nothing else is drawn over: its 3x3 neighbourhood is
    vehicle, it is 0.6 m from every footprint edge, 1.5 m from every radar point, 5 m from ego."""
    import shapely
    import zarr

    group = zarr.open_group(str(store), mode="r")
    vehicle = group["bev/vehicle_200"][index]
    footprints = group["boxes/footprint"][index, : group["boxes/count"][index]]
    radar = group["radar/points"][index, : group["radar/count"][index]]
    x, y = GRID_200.cell_centers()
    interior = vehicle.astype(bool).copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            interior &= np.roll(np.roll(vehicle, di, 0), dj, 1).astype(bool)
    edges = shapely.MultiLineString([np.vstack([f, f[:1]]).astype(float) for f in footprints])
    for i, j in zip(*np.nonzero(interior)):
        cx, cy = x[i, j], y[i, j]
        if np.hypot(cx, cy) < 5 or edges.distance(shapely.Point(cx, cy)) < 0.6:
            continue
        if len(radar) and np.hypot(radar[:, 0] - cx, radar[:, 1] - cy).min() < 1.5:
            continue
        return float(cx), float(cy)
    pytest.fail("no clear vehicle cell in this sample")


def test_show_writes_a_png_with_vehicle_cells_where_the_mask_says(small_store, tmp_path):
    import cv2

    import zarr

    from car1_data.training.visualize import FIGURE_DPI, FIGURE_SIZE_INCHES, VEHICLE_RGB, bev_pixel, read_sample, render_sample

    index = 0
    out = tmp_path / "sample.png"
    result = car1("show", small_store, "--index", index, "--out", out)
    assert result.exit_code == 0, result.output
    png = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB).astype(int)
    assert png.shape == (round(FIGURE_SIZE_INCHES[1] * FIGURE_DPI), round(FIGURE_SIZE_INCHES[0] * FIGURE_DPI), 3)

    figure = render_sample(read_sample(small_store, index))
    # orientation: forward (+x) up, left (+y) to the left
    assert bev_pixel(figure, 20.0, 0.0)[1] < bev_pixel(figure, -20.0, 0.0)[1]
    assert bev_pixel(figure, 0.0, 20.0)[0] < bev_pixel(figure, 0.0, -20.0)[0]

    x, y = known_vehicle_cell(small_store, index)
    col, row = bev_pixel(figure, x, y)
    vehicle_colour = np.round(np.array(VEHICLE_RGB) * 255)
    assert np.abs(png[row, col] - vehicle_colour).max() <= 2, (x, y, png[row, col])
    # the mirror image of that cell (y -> -y) would be it if left and right were swapped
    mirror_col, mirror_row = bev_pixel(figure, x, -y)
    i, j, _ = GRID_200.metric_to_index(x, -y)
    if not zarr.open_group(str(small_store), mode="r")["bev/vehicle_200"][index][i, j]:
        assert np.abs(png[mirror_row, mirror_col] - vehicle_colour).max() > 2


def test_show_bad_index_is_one_line_exit_2(small_store, tmp_path):
    result = car1("show", small_store, "--index", SAMPLES, "--out", tmp_path / "x.png")
    assert result.exit_code == 2
    lines = error_lines(result)
    assert len(lines) == 1 and "--index" in lines[0]
