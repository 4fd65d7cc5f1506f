"""docs/cache-format.md stays true: its reading examples run against a real store (plain
zarr-python and xarray, no car1 import), its array table lists exactly the store's arrays
with their dtypes, dims, units and frames, and every file it says is written is there."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest


DOC = Path(__file__).resolve().parents[1] / "docs" / "cache-format.md"
EXAMPLE_PATH_LITERAL = '"prepared/val.zarr"'


@pytest.fixture(scope="module")
def small_store(train_cache) -> Path:
    """The session's cached val store (6 samples of the synthetic world, one scene, 1 radar sweep): read only."""
    return train_cache / "val.zarr"


def reading_example(marker: str = "reading-example") -> str:
    """The python block right after the ``<!-- marker -->`` line."""
    text = DOC.read_text()
    match = re.search(rf"<!-- {marker} -->\s*```python\n(.*?)```", text, re.S)
    assert match, f"docs/cache-format.md lost its <!-- {marker} --> python block"
    return match.group(1)


def documented_arrays() -> dict[str, tuple[str, ...]]:
    """{array name: (dtype, shape text, dims, units, frame)} from the rows of the doc's array table."""
    rows = {}
    for line in DOC.read_text().splitlines():
        match = re.match(r"\|\s*`([a-z]+/[a-z0-9_]+)`\s*\|\s*(\w+)\s*\|\s*(\([^|]*\))\s*\|([^|]*)\|([^|]*)\|([^|]*)\|", line)
        if match:
            rows[match.group(1)] = tuple(g.strip() for g in match.groups()[1:])
    return rows


def test_reading_example_is_short_and_imports_no_car1():
    code = reading_example()
    lines = [ln for ln in code.splitlines() if ln.strip()]
    assert 10 <= len(lines) <= 20
    assert "car1" not in re.sub(r'attrs\["car1"\]', "", code), "the example must not need car1"
    assert EXAMPLE_PATH_LITERAL in code


def test_reading_example_runs_and_reads_the_right_things(small_store):
    from car1_data.conventions import GRID_200, RADAR_POINT_COLUMNS
    from car1_data.nuscenes.images import decode_jpeg
    from car1_data.store.layout import open_store

    code = reading_example().replace(EXAMPLE_PATH_LITERAL, repr(str(small_store)))
    namespace: dict = {}
    exec(compile(code, str(DOC), "exec"), namespace)

    group = open_store(small_store)
    expected_token = bytes(group["sample/token"][0]).decode("ascii")
    assert namespace["token"] == expected_token and re.fullmatch(r"[0-9a-f]{32}", namespace["token"])
    image = namespace["image"]
    w, h = group.attrs["car1"]["image_size"]  # 1600x900 (--image-format original) or 1000x563 (jpeg at 5/8)
    assert image.shape == (h, w, 3) and (w, h) in ((1600, 900), (1000, 563)) and image.dtype == np.uint8
    cam = 1  # CAM_FRONT in the fixed camera order
    assert np.array_equal(image, decode_jpeg(group["camera/jpeg"][0, cam, : group["camera/jpeg_size"][0, cam]]))
    points = namespace["points"]
    assert points.shape == (int(group["radar/count"][0]), len(RADAR_POINT_COLUMNS)) and len(points) > 100
    assert namespace["column"] == {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}
    assert np.array_equal(namespace["vehicle"], group["bev/vehicle_200"][0]) and namespace["vehicle"].any()
    np.testing.assert_array_equal(namespace["x_centres"], GRID_200.cell_centers_x())


def test_every_store_array_is_documented_and_vice_versa(small_store):
    import zarr

    from car1_data.store.layout import MapCapacity, read_car1_attrs, store_arrays

    meta = read_car1_attrs(small_store)
    capacities = (meta["radar"]["capacity"], meta["boxes"]["capacity"], meta["jpeg_capacity"])
    base = {s.name for s in store_arrays(*capacities)}  # a store without map layers (tests/test_store_map.py has its own)
    specs = {s.name: s for s in store_arrays(*capacities, MapCapacity())}
    group = zarr.open_group(str(small_store), mode="r")
    in_store = {name for name, node in group.members(max_depth=None) if isinstance(node, zarr.Array)}
    documented = documented_arrays()
    assert set(documented) == set(specs), (
        f"undocumented: {sorted(set(specs) - set(documented))}; documented but not in store_arrays: "
        f"{sorted(set(documented) - set(specs))}")
    assert in_store == (set(specs) if meta["map"] else base) and base < set(specs)
    for name, (dtype, shape, dims, units, frame) in documented.items():
        spec = specs[name]
        assert dtype == spec.dtype, f"{name}: doc says {dtype}, store has {spec.dtype}"
        sizes = [d for d in shape.strip("()").split(",") if d.strip()]
        assert len(sizes) == 1 + len(spec.sample_shape), f"{name}: doc shape {shape}"
        assert tuple(d.strip() for d in dims.split(",")) == spec.dims and units == spec.units and frame == spec.frame, name
        if name not in in_store:
            continue
        assert group[name].ndim == len(sizes)
        attrs = group[name].attrs
        assert tuple(d.strip() for d in dims.split(",")) == spec.dims == tuple(group[name].metadata.dimension_names), name
        assert units == spec.units == attrs["units"] and frame == spec.frame == attrs["frame"], name
        assert attrs["long_name"] == spec.long_name, name


def test_every_file_is_written_even_all_zero_ones(small_store):
    """The doc says a missing file is damage because prepare writes all-zero files too."""
    import zarr

    group = zarr.open_group(str(small_store), mode="r")
    for name, array in group.members(max_depth=None):
        if isinstance(array, zarr.Array):
            per = (array.shards or array.chunks)[0]
            files = [f for f in (small_store / name / "c").rglob("*") if f.is_file()]
            assert len(files) == -(-array.shape[0] // per), name
    assert not group["sample/scene"][:].any()  # one scene: an all-zero array, its file written all the same


def test_xarray_example_runs_and_reads_the_right_things(small_store):
    import zarr

    code = reading_example("xarray-example").replace(EXAMPLE_PATH_LITERAL, repr(str(small_store)))
    assert "car1" not in code and 8 <= len([ln for ln in code.splitlines() if ln.strip()]) <= 20
    namespace: dict = {}
    exec(compile(code, str(DOC), "exec"), namespace)
    group = zarr.open_group(str(small_store), mode="r")
    counts = group["boxes/count"][:]
    np.testing.assert_array_equal(namespace["box_counts"], counts)
    np.testing.assert_array_equal(namespace["centres"].values, group["boxes/center"][0, : counts[0]])
    assert namespace["centres"].dims == ("box", "xyz") and namespace["rcs_unit"] == "dBsm"
    n = int(group["radar/count"][0])
    np.testing.assert_array_equal(namespace["rcs"], group["radar/points"][0, :n, 3])
    expected = group["sample/timestamp"][:].astype("datetime64[us]")
    np.testing.assert_array_equal(namespace["times"].astype("datetime64[us]"), expected)
    assert str(expected[0]).startswith("2018-")  # nuScenes' Unix microseconds, decoded


def test_documented_attrs_exist(small_store):
    from car1_data.store.layout import read_car1_attrs

    meta = read_car1_attrs(small_store)
    text = DOC.read_text()
    section = text.split('## Group attributes')[1].split("\n## ")[0]
    documented = set()
    for line in section.splitlines():
        match = re.match(r"\|\s*(`[^|]*`)\s*\|", line)
        if match:
            documented.update(re.findall(r"`(\w+)`", match.group(1)))
    assert documented == set(meta), f"attrs not documented: {sorted(set(meta) - documented)}; " \
                                    f"documented but absent: {sorted(documented - set(meta))}"
