"""Map layers through prepare, the store and the dataset: a synthetic world with a map expansion
written for it (random maps about its scenes' ego paths, tests/map_crafting.py), prepared with
``--map on``; the stored rasters against the devkit's get_map_mask at each sample's ego pose
(BEVFusion's call) and against shapely (exact), augmented samples against the devkit at the
augmented pose, and the bad inputs of ``--map``."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import shapely

from car1_data.conventions import GRID_200, GRID_256, MAP_CLASSES, MAP_DIVIDER_HALF_WIDTH, MAP_LAYERS, MAP_PROTOCOLS
from car1_data.errors import Car1InputError
from car1_data.map_layers import map_view
from car1_data.store.layout import read_car1_attrs, read_whole_array
from car1_data.store.prepare import PrepareOptions, prepare
from car1_data.training.augment import BevAugConfig, bev_transform, sample_bev_augmentation
from car1_data.training.dataset import Car1Dataset
from tests.conftest import HAS_DEVKIT, NO_DEVKIT
from tests.map_crafting import random_map

GRIDS = (GRID_200, GRID_256)


def ego_positions(dataroot, version) -> dict[str, np.ndarray]:
    """The ego xy of every key frame per location (from the world's own tables)."""
    tables = {name: json.loads((dataroot / version / f"{name}.json").read_text())
              for name in ("scene", "log", "sample", "sample_data", "ego_pose")}
    location_of_log = {log["token"]: log["location"] for log in tables["log"]}
    location_of_scene = {s["token"]: location_of_log[s["log_token"]] for s in tables["scene"]}
    pose = {p["token"]: p["translation"][:2] for p in tables["ego_pose"]}
    scene_of_sample = {s["token"]: s["scene_token"] for s in tables["sample"]}
    out: dict[str, list] = {}
    for sd in tables["sample_data"]:
        if sd["is_key_frame"] and "LIDAR_TOP" in sd["filename"]:
            out.setdefault(location_of_scene[scene_of_sample[sd["sample_token"]]], []).append(pose[sd["ego_pose_token"]])
    return {loc: np.array(v, dtype=np.float64) for loc, v in out.items()}


@pytest.fixture(scope="module")
def map_world(synth_world, tmp_path_factory):
    """synth_world's dataroot (linked, not copied) with a random map expansion about the ego path of
    each location its scenes use."""
    root = tmp_path_factory.mktemp("map_world") / "world"
    root.mkdir()
    for entry in synth_world.dataroot.iterdir():
        if entry.name != "maps":
            (root / entry.name).symlink_to(entry)
    seed = 100
    for location, xy in sorted(ego_positions(synth_world.dataroot, synth_world.version).items()):
        while True:  # random star polygons may cross themselves: a drivable area must not (prepare refuses it)
            seed += 1
            # about the location's scenes (they lie apart), as dense as the tests' random map
            centre = xy.mean(axis=0)
            radius = float(np.linalg.norm(xy - centre, axis=1).max()) + 80.0
            builder = random_map(np.random.default_rng(seed), centre=centre, radius=radius,
                                 scale=max(1, round((radius / 110.0) ** 2)))
            if drivable_areas_valid(builder.doc):
                break
        builder.write(root, location)
    return root


def drivable_areas_valid(doc: dict) -> bool:
    nodes = {n["token"]: (n["x"], n["y"]) for n in doc["node"]}
    polygons = {p["token"]: p for p in doc["polygon"]}
    for record in doc["drivable_area"]:
        for token in record["polygon_tokens"]:
            p = polygons[token]
            shape = shapely.Polygon([nodes[k] for k in p["exterior_node_tokens"]],
                                    [[nodes[k] for k in h["node_tokens"]] for h in p["holes"]])
            if not shape.is_valid:
                return False
    return True


@pytest.fixture(scope="module")
def map_store(map_world, synth_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("map_store")
    options = PrepareOptions(dataroot=str(map_world), version=synth_world.version, split="all", out=str(out),
                             workers=2, samples_per_shard=4, progress=False, image_scale=0.25, map="on")
    prepare(options)
    return out / "all.zarr"


def devkit_maps(dataroot, monkeypatch):
    """NuScenesMap per location, ``mask_for_lines`` patched to iterate ``.geoms`` (nuscenes-devkit
    1.2.0 under Shapely 2 raises TypeError on a MultiLineString there; the patch draws each piece
    as the original draws one LineString). Nothing else is changed."""
    import cv2
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

    def mask_for_lines(lines, mask):
        for line in (lines.geoms if lines.geom_type == "MultiLineString" else [lines]):
            cv2.polylines(mask, [np.asarray(list(line.coords), np.int32).reshape((-1, 2))], False, 1, 2)
        return mask

    monkeypatch.setattr(NuScenesMapExplorer, "mask_for_lines", staticmethod(mask_for_lines))
    locations = [p.stem for p in (dataroot / "maps" / "expansion").glob("*.json")]
    return {loc: NuScenesMap(dataroot=str(dataroot), map_name=loc) for loc in locations}


def devkit_classes(nusc_map, x, y, patch, angle_degrees, cells) -> np.ndarray:
    """BEVFusion's LoadBEVSegmentation: get_map_mask over the seven layers, dividers united, [class, x, y]."""
    masks = nusc_map.explorer.get_map_mask((x, y, patch, patch), angle_degrees, list(MAP_LAYERS), (cells, cells))
    return np.concatenate([masks[:5], (masks[5] | masks[6])[None]]).transpose(0, 2, 1).astype(np.uint8)


def sample_locations(store) -> list[str]:
    meta = read_car1_attrs(store)
    scenes = read_whole_array(store, "sample/scene")
    return [meta["scenes"][int(k)]["location"] for k in scenes]


def test_store_holds_the_map_attrs_and_geometry(map_store):
    meta = read_car1_attrs(map_store)
    assert meta["map"]["classes"] == list(MAP_CLASSES)
    assert meta["options"]["map"] is True
    counts = read_whole_array(map_store, "map/vertex_count")
    assert counts.min() > 0 and counts.max() <= meta["map"]["vertex_capacity"]
    square = read_whole_array(map_store, "map/square")
    poses = read_whole_array(map_store, "sample/ego_to_global")
    np.testing.assert_array_equal(square[:, :2], poses[:, :2, 3])
    assert np.all(square[:, 2] == meta["map"]["half_size"])


@pytest.mark.skipif(not HAS_DEVKIT, reason=NO_DEVKIT)
def test_stored_bevfusion_layers_equal_the_devkit_at_the_ego_pose(map_store, map_world, monkeypatch):
    """BEVFusion's call: patch centre = ego x, y; angle = yaw of the ego x axis (degrees); patch
    = the grid's extent; canvas = its cells; transposed."""
    maps = devkit_maps(map_world, monkeypatch)
    poses = read_whole_array(map_store, "sample/ego_to_global")
    locations = sample_locations(map_store)
    covered = np.zeros(len(MAP_CLASSES))
    for grid in GRIDS:
        stored = read_whole_array(map_store, f"map/bevfusion_{grid.name}")
        for row, E in enumerate(poses):
            yaw = np.arctan2(E[1, 0], E[0, 0])
            expected = devkit_classes(maps[locations[row]], E[0, 3], E[1, 3], grid.extent, yaw / np.pi * 180, grid.size)
            np.testing.assert_array_equal(stored[row], expected, err_msg=f"row {row}, grid {grid.name}")
            covered += expected.reshape(len(MAP_CLASSES), -1).sum(axis=1)
    assert (covered > 0).all(), f"every class drawn somewhere: {covered}"


def test_stored_exact_layers_equal_shapely(map_store, map_world):
    """exact: cell centres strictly inside a layer's polygons (holes out) / within 0.5 m of a divider."""
    from car1_data.nuscenes.map_expansion import read_map_expansion
    from car1_data.map_layers import local_map

    poses = read_whole_array(map_store, "sample/ego_to_global")
    locations = sample_locations(map_store)
    expansions = {loc: read_map_expansion(map_world, loc) for loc in set(locations)}
    grid = GRID_200
    stored = read_whole_array(map_store, f"map/exact_{grid.name}")
    for row in (0, len(poses) - 1):
        E = poses[row]
        whole = local_map(expansions[locations[row]], E[0, 3], E[1, 3], None)
        X, Y = grid.cell_centers()
        # the view is level (BEVFusion's patch): rotated by the yaw of the ego x axis only
        yaw = np.arctan2(E[1, 0], E[0, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        gx, gy = E[0, 3] + c * X - s * Y, E[1, 3] + s * X + c * Y
        for c, name in enumerate(MAP_CLASSES):
            layers = [MAP_LAYERS.index(n) for n in (("road_divider", "lane_divider") if name == "divider" else (name,))]
            geoms = []
            for ring_rows in _pieces(whole, layers):
                geoms.append(ring_rows)
            union = shapely.union_all(geoms) if geoms else shapely.Polygon()
            if name == "divider":
                expected = shapely.dwithin(union, shapely.points(gx, gy), MAP_DIVIDER_HALF_WIDTH)
            else:
                expected = shapely.contains_xy(union, gx, gy)
            np.testing.assert_array_equal(stored[row, c], expected.astype(np.uint8), err_msg=f"row {row} {name}")


def _pieces(local, layers):
    """shapely geometries of a LocalMap's parts of ``layers`` (polygons with their holes, lines)."""
    out = []
    rings = local.rings
    for part in np.unique(rings[np.isin(rings[:, 0], layers), 2]):
        rows = rings[rings[:, 2] == part]
        coords = [local.vertices[f:f + n] for f, n in rows[:, 4:6]]
        if rows[0, 3] == 2:
            out.append(shapely.LineString(coords[0]))
        else:
            out.append(shapely.Polygon(coords[0], coords[1:]))
    return out


@pytest.mark.skipif(not HAS_DEVKIT, reason=NO_DEVKIT)
def test_an_augmented_sample_equals_the_devkit_at_the_augmented_pose(map_store, map_world, monkeypatch):
    """The loader's map_200 / map_256 of an augmented sample (rotation, scale, translation) equal
    get_map_mask at the view the augmentation gives: centre E·M⁻¹·0, angle of E·M⁻¹'s x axis, patch
    extent / scale."""
    maps = devkit_maps(map_world, monkeypatch)
    dataset = Car1Dataset(map_store, augment=True, map_protocol="bevfusion", seed=3)
    locations = sample_locations(map_store)
    poses = read_whole_array(map_store, "sample/ego_to_global")
    for index in (0, 5, len(dataset) - 1):
        sample = dataset[index]
        row = int(dataset.rows[index])
        # the loader's M in float64, drawn as it draws it (the sample carries a float32 copy)
        M = bev_transform(sample_bev_augmentation(dataset.rng(index, 0), dataset.bev_aug))
        np.testing.assert_allclose(M, sample["bev_transform"], atol=1e-5)
        view = map_view(poses[row], M)
        assert abs(view.scale - 1) > 1e-6 and not np.allclose(M[:3, :3], np.eye(3))
        for grid in GRIDS:
            expected = devkit_classes(maps[locations[row]], view.x, view.y, view.patch_size(grid), view.angle_degrees,
                                      grid.size)
            np.testing.assert_array_equal(sample[f"map_{grid.name}"], expected, err_msg=f"index {index} grid {grid.name}")


def test_unaugmented_samples_read_the_stored_layers(map_store):
    dataset = Car1Dataset(map_store, augment=False, map_protocol="exact")
    sample = dataset[2]
    row = int(dataset.rows[2])
    for grid in GRIDS:
        assert sample[f"map_{grid.name}"].shape == (len(MAP_CLASSES), grid.size, grid.size)
        np.testing.assert_array_equal(sample[f"map_{grid.name}"], read_whole_array(map_store, f"map/exact_{grid.name}")[row])
    assert "map_200" not in Car1Dataset(map_store, augment=False)[2]


@pytest.mark.parametrize("protocol", MAP_PROTOCOLS)
def test_map_grids_carry_the_same_layers_on_fewer_grids(map_store, protocol):
    """Car1Dataset(map_grids=("200",)), as the trainer asks for a model whose heads all predict
    on the 200 grid: the augmented sample's map_200 is the one the two-grid dataset gives (the
    same draws), and map_256 is not computed."""
    both = Car1Dataset(map_store, augment=True, map_protocol=protocol, seed=4)
    one = Car1Dataset(map_store, augment=True, map_protocol=protocol, seed=4, map_grids=("200",))
    for index in (1, 6):
        a, b = both[index], one[index]
        assert "map_256" in a and "map_256" not in b
        np.testing.assert_array_equal(a["map_200"], b["map_200"])
        assert a["map_200"].any()
    with pytest.raises(Car1InputError, match="map_grids"):
        Car1Dataset(map_store, map_protocol=protocol, map_grids=("300",))
    with pytest.raises(Car1InputError, match="map_grids"):
        Car1Dataset(map_store, map_protocol=protocol, map_grids=())


def test_head_grids_name_the_grids_the_heads_predict_on():
    from car1_model.network.config import preset

    assert preset("full").head_grids == ("200",) and preset("tiny").head_grids == ("200",)
    assert preset("tiny", head={"aux_grid": 256}).head_grids == ("200", "256")


def test_a_store_without_maps_is_refused_naming_the_fix(no_map_cache):
    with pytest.raises(Car1InputError, match="no map layers.*--map on"):
        Car1Dataset(no_map_cache / "train.zarr", map_protocol="bevfusion")


def test_an_augmentation_beyond_the_stored_geometry_is_refused(map_store):
    with pytest.raises(Car1InputError, match="map geometry covers"):
        Car1Dataset(map_store, augment=True, map_protocol="exact", bev_aug=BevAugConfig(scale_range=(0.5, 1.0)))


def test_map_auto_without_files_prepares_no_map_and_with_them_stores_them(synth_world, tmp_path, capsys):
    root = tmp_path / "world"  # synth_world without its maps/ folder
    root.mkdir()
    for entry in synth_world.dataroot.iterdir():
        if entry.name != "maps":
            (root / entry.name).symlink_to(entry)
    for dataroot, name in ((root, "without"), (synth_world.dataroot, "with")):
        prepare(PrepareOptions(dataroot=str(dataroot), version=synth_world.version, split="all", out=str(tmp_path / name),
                               workers=1, limit=4, samples_per_shard=4, image_scale=0.25))
    said = capsys.readouterr()
    assert "map layers: not stored (--map auto)" in said.out + said.err and "boston-seaport.json missing" in said.out + said.err
    meta = read_car1_attrs(tmp_path / "without" / "all.zarr")
    assert meta["map"] is None and "map" not in meta["options"]
    meta = read_car1_attrs(tmp_path / "with" / "all.zarr")
    assert meta["map"]["files"] and meta["options"]["map"] is True


@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_map_on_with_a_bad_file_names_it_and_writes_nothing(map_world, synth_world, tmp_path, damage):
    root = tmp_path / "world"
    root.mkdir()
    for entry in map_world.iterdir():
        if entry.name != "maps":
            (root / entry.name).symlink_to(entry.resolve())
    shutil.copytree(map_world / "maps", root / "maps")
    victim = sorted((root / "maps" / "expansion").glob("*.json"))[0]
    if damage == "missing":
        victim.unlink()
    else:
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "cli", "prepare", "--dataroot", str(root), "--version",
                             synth_world.version, "--split", "all", "--out", str(out), "--map", "on", "--workers", "1",
                             "--image-scale", "0.25"], capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    lines = [ln for ln in result.stderr.strip().splitlines() if not ln.startswith("reading tables")]  # progress bars
    assert len(lines) == 1 and str(victim) in lines[0] and "Traceback" not in result.stderr, result.stderr
    assert not (out / "all.zarr").exists()


def test_a_broken_record_with_several_workers_is_named(synth_world, tmp_path):
    """A self-crossing drivable area (a bow-tie: GEOS cannot clip it where a sample's square edge
    crosses it) met in a worker process: one line naming the file and record, exit 2. (Before
    SampleError pickled with both arguments, the parent could not rebuild it and reported a dead
    worker instead.)"""
    from car1_data.store.prepare_map import stored_map_half_size
    from tests.map_crafting import MapBuilder

    root = tmp_path / "world"
    root.mkdir()
    for entry in synth_world.dataroot.iterdir():
        if entry.name != "maps":
            (root / entry.name).symlink_to(entry)
    edge = stored_map_half_size()
    for location, xy in ego_positions(synth_world.dataroot, synth_world.version).items():
        builder = MapBuilder()
        x, y = xy[0] + np.array([edge - 6.0, -4.5])  # straddles the first sample's square's right edge
        builder.drivable_area([([(x, y), (x + 12.0, y + 9.0), (x + 12.0, y), (x, y + 9.0)], [])])
        builder.write(root, location)
    result = subprocess.run([sys.executable, "-m", "cli", "prepare", "--dataroot", str(root), "--version",
                             synth_world.version, "--split", "all", "--out", str(tmp_path / "out"), "--map", "on",
                             "--workers", "2", "--samples-per-shard", "4", "--image-scale", "0.25"],
                            capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert "drivable_area record" in last and "cannot be clipped" in last and "expansion" in last, last
    assert "Traceback" not in result.stderr and "worker process died" not in result.stderr


def test_inspect_verifies_a_store_with_map_layers(map_store):
    result = subprocess.run([sys.executable, "-m", "cli", "inspect", str(map_store), "--verify"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    line = next(ln for ln in result.stdout.splitlines() if ln.startswith("map layers:"))
    assert "drivable_area" in line and "bevfusion, exact" in line and ("boston-seaport" in line or "singapore" in line)
    assert "FAILED" not in result.stdout


def test_augmented_map_layers_stay_under_the_augmented_vehicles(train_cache):
    """End to end on the synthetic world's own map (train_cache): the street's vehicles stand on
    its drivable area, in every augmented sample as in the stored one (labels, images and map
    moved by the same M); the map turned a quarter turn would put most of them off it."""
    for augment in (False, True):
        dataset = Car1Dataset(train_cache / "train.zarr", augment=augment, map_protocol="bevfusion", image_dtype="uint8",
                              seed=1)
        on = off = quarter = 0
        for index in range(len(dataset)):
            sample = dataset[(0, index)]
            vehicles = sample["target_200"][0] > 0.5
            drivable = sample["map_200"][MAP_CLASSES.index("drivable_area")] > 0
            on, off = on + (vehicles & drivable).sum(), off + (vehicles & ~drivable).sum()
            quarter += (vehicles & np.rot90(drivable)).sum()
        assert on > 200 and on / (on + off) > 0.97, (augment, on, off)
        assert quarter / (on + off) < 0.6, (augment, quarter)
