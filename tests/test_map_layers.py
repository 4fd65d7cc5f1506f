"""The map protocols against their independent references, on synthetic v1.3 expansions (the real
slice has no map expansion): ``bevfusion`` against nuscenes-devkit's get_map_mask cell for cell
(its MultiLineString loop patched, see ``devkit_map``), ``exact`` against shapely, augmented
views against the devkit queried at the augmented pose, and clipping (what the store keeps)
changing no cell."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import shapely

from car1_data.conventions import GRID_200, GRID_256, MAP_CLASSES, MAP_DIVIDER_HALF_WIDTH, MAP_LAYERS, rotation_from_euler
from car1_data.map_layers import (
    MapView,
    local_map,
    local_map_counts,
    local_map_from_arrays,
    local_map_to_arrays,
    map_view,
    rasterise_bevfusion,
    rasterise_exact,
    rasterise_map,
    rasterise_map_grids,
    reach_half_size,
    view_cell_centres,
)
from car1_data.nuscenes.map_expansion import read_map_expansion
from car1_data.training.augment import BevAugParams, bev_transform
from tests.conftest import HAS_DEVKIT, NO_DEVKIT, requires_devkit
from tests.map_crafting import random_map, write_city_map

CENTRE = np.array([600.0, 1700.0])
GRIDS = [GRID_200, GRID_256]
REACH = reach_half_size(GRID_256.extent, min_scale=0.9, max_shift=2.0)


@pytest.fixture(scope="module")
def synthetic_map(tmp_path_factory):
    """(dataroot, builder, expansion) of a random map about CENTRE."""
    root = tmp_path_factory.mktemp("map_root")
    builder = random_map(np.random.default_rng(11), centre=CENTRE)
    builder.write(root)
    return root, builder, read_map_expansion(root, "boston-seaport")


def random_views(seed: int, count: int, scaled: bool = False, flipped: bool = False) -> list[MapView]:
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(count):
        x, y = CENTRE + rng.uniform(-70, 70, 2)
        views.append(MapView(float(x), float(y), float(rng.uniform(-math.pi, math.pi)),
                             float(rng.uniform(0.9, 1.1)) if scaled else 1.0,
                             bool(flipped and rng.uniform() < 0.5), bool(flipped and rng.uniform() < 0.5)))
    return views


@pytest.fixture
def devkit_map(synthetic_map, monkeypatch):
    """The devkit's NuScenesMap over the synthetic map (see ``patched_devkit_map``)."""
    return patched_devkit_map(synthetic_map[0], monkeypatch)


def patched_devkit_map(root, monkeypatch):
    """The devkit's NuScenesMap over the map under ``root``, with ONE patch: nuscenes-devkit 1.2.0's
    ``NuScenesMapExplorer.mask_for_lines`` iterates a MultiLineString directly (``for line in
    lines``), which Shapely 2 refuses (TypeError: 'MultiLineString' object is not iterable) for
    every divider the patch cuts into pieces; the patched version iterates ``lines.geoms`` and
    draws each piece exactly as the original draws a single LineString
    (``cv2.polylines(mask, [np.asarray(coords, np.int32)], False, 1, 2)``). Nothing else changes."""
    if not HAS_DEVKIT:
        pytest.skip(NO_DEVKIT)
    import cv2
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

    def mask_for_lines(lines, mask):
        for line in (lines.geoms if lines.geom_type == "MultiLineString" else [lines]):
            coords = np.asarray(list(line.coords), np.int32).reshape((-1, 2))
            cv2.polylines(mask, [coords], False, 1, 2)
        return mask

    monkeypatch.setattr(NuScenesMapExplorer, "mask_for_lines", staticmethod(mask_for_lines))
    return NuScenesMap(dataroot=str(root), map_name="boston-seaport")


def devkit_classes(nusc_map, x: float, y: float, patch: float, angle_degrees: float, cells: int) -> np.ndarray:
    """BEVFusion's LoadBEVSegmentation on the devkit: get_map_mask over the 7 layers, the two
    dividers united, transposed to [class, x, y]."""
    masks = nusc_map.explorer.get_map_mask((x, y, patch, patch), angle_degrees, list(MAP_LAYERS), (cells, cells))
    classes = np.concatenate([masks[:5], (masks[5] | masks[6])[None]]).transpose(0, 2, 1)
    return classes.astype(np.uint8)


# --------------------------------------------------------------------------- bevfusion


@requires_devkit
@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.name)
def test_bevfusion_equals_devkit_get_map_mask(synthetic_map, devkit_map, grid):
    _, _, expansion = synthetic_map
    views = random_views(1, 6) + random_views(2, 4, scaled=True)
    drawn = np.zeros(len(MAP_CLASSES), dtype=np.int64)
    for view in views:
        local = local_map(expansion, view.x, view.y, REACH)
        ours = rasterise_bevfusion(local, view, grid)
        theirs = devkit_classes(devkit_map, view.x, view.y, view.patch_size(grid), view.angle_degrees, grid.size)
        assert ours.dtype == np.uint8 and ours.shape == (6, grid.size, grid.size)
        for c, name in enumerate(MAP_CLASSES):
            assert np.array_equal(ours[c], theirs[c]), (name, view, int((ours[c] != theirs[c]).sum()))
        drawn += theirs.sum(axis=(1, 2)).astype(np.int64)
    assert (drawn > 0).all(), drawn  # every class was on some patch


@requires_devkit
def test_bevfusion_equals_devkit_on_a_map_of_real_density(tmp_path, monkeypatch):
    """City blocks (tests/map_crafting.write_city_map: road and walkway rings with their holes,
    a node every 1-2 m, dividers with a node every metre), so that every view cuts long rings
    with holes across the patch boundary (clipped in the patch's frame, see
    map_layers._polygon_pixels) and dividers at many points: equal to the devkit cell for cell
    on both grids, at rotated, scaled and flipped views."""
    write_city_map(tmp_path / "maps" / "expansion" / "boston-seaport.json", (3, 3), origin=(300.0, 300.0))
    expansion = read_map_expansion(tmp_path, "boston-seaport")
    nusc_map = patched_devkit_map(tmp_path, monkeypatch)
    rng = np.random.default_rng(3)
    drawn = np.zeros(len(MAP_CLASSES), dtype=np.int64)
    for _ in range(5):
        x, y = rng.uniform(300.0, 580.0, 2)
        view = MapView(float(x), float(y), float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.9, 1.1)),
                       bool(rng.uniform() < 0.5), bool(rng.uniform() < 0.5))
        local = local_map(expansion, view.x, view.y, REACH)
        for grid, ours in zip(GRIDS, rasterise_map_grids(local, view, tuple(GRIDS), "bevfusion")):
            theirs = devkit_classes(nusc_map, view.x, view.y, view.patch_size(grid), view.angle_degrees, grid.size)
            theirs = theirs[:, ::-1] if view.flip_x else theirs
            theirs = theirs[:, :, ::-1] if view.flip_y else theirs
            for c, name in enumerate(MAP_CLASSES):
                assert np.array_equal(ours[c], theirs[c]), (name, grid.name, view, int((ours[c] != theirs[c]).sum()))
            drawn += theirs.sum(axis=(1, 2)).astype(np.int64)
    assert (drawn > 0).all(), drawn  # every class was on some view


@requires_devkit
def test_devkit_needs_the_multilinestring_patch(synthetic_map):
    """Why devkit_map patches: unpatched, the devkit raises on a divider the patch cuts in pieces
    (the case the test above covers), so this test fails once a devkit release fixes it."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    root, _, expansion = synthetic_map
    nusc_map = NuScenesMap(dataroot=str(root), map_name="boston-seaport")
    for view in random_views(1, 6):
        local = local_map(expansion, view.x, view.y, REACH)
        patch = shapely.affinity.rotate(shapely.box(view.x - 50, view.y - 50, view.x + 50, view.y + 50), view.angle_degrees,
                                        origin=(view.x, view.y))
        if any(shapely.intersection(shapely.LineString(local.vertices[f:f + n]), patch).geom_type == "MultiLineString"
               for _, _, _, kind, f, n in local.rings if kind == 2):
            with pytest.raises(TypeError, match="not iterable"):
                nusc_map.explorer.get_map_mask((view.x, view.y, 100.0, 100.0), view.angle_degrees, ["lane_divider", "road_divider"], (200, 200))
            return
    pytest.fail("no view cut a divider into pieces: the synthetic map does not exercise the patch")


@requires_devkit
@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.name)
def test_augmented_view_equals_devkit_at_the_augmented_pose(synthetic_map, devkit_map, grid):
    """A sample augmented by car1's BEV matrix (rotation, scale, translation, flips) against the
    devkit queried as BEVFusion queries it after an augmentation: patch centre and angle from
    ego_to_global · M⁻¹, patch = extent / scale, the raster mirrored by the flips."""
    _, _, expansion = synthetic_map
    rng = np.random.default_rng(5)
    for k in range(6):
        ego = np.eye(4)
        ego[:3, :3] = rotation_from_euler(rng.uniform(-math.pi, math.pi), rng.normal(0, 0.01), rng.normal(0, 0.01))
        ego[:3, 3] = [*(CENTRE + rng.uniform(-60, 60, 2)), 1.5]
        flip_x, flip_y = bool(k % 2), bool(k // 2 % 2)
        params = BevAugParams(float(rng.uniform(-math.pi / 4, math.pi / 4)), float(rng.uniform(0.9, 1.1)), flip_x, flip_y,
                              tuple(rng.normal(0, 0.5, 3)))
        M = bev_transform(params)
        view = map_view(ego, M, (flip_x, flip_y))

        A = ego @ np.linalg.inv(M)  # BEVFusion: lidar2global = ego2global · lidar2ego · inv(lidar_aug_matrix)
        heading = A[:3, :3] @ np.array([-1.0 if flip_x else 1.0, 0.0, 0.0])
        angle = np.arctan2(heading[1], heading[0]) / np.pi * 180
        theirs = devkit_classes(devkit_map, A[0, 3], A[1, 3], grid.extent / params.scale, angle, grid.size)
        if flip_x:
            theirs = theirs[:, ::-1, :]
        if flip_y:
            theirs = theirs[:, :, ::-1]
        local = local_map(expansion, ego[0, 3], ego[1, 3], REACH)
        ours = rasterise_bevfusion(local, view, grid)
        assert np.array_equal(ours, theirs), (k, (ours != theirs).sum(axis=(1, 2)))
        assert np.array_equal(rasterise_map(local, view, grid, "bevfusion"), ours)


def test_map_view_is_where_the_augmented_cells_look():
    """On a level pose, the cell at augmented q of the view shows global ego_to_global · M⁻¹ · q,
    for every combination of flips (view_cell_centres is where ``exact`` looks)."""
    rng = np.random.default_rng(3)
    for flip_x in (False, True):
        for flip_y in (False, True):
            ego = np.eye(4)
            ego[:3, :3] = rotation_from_euler(rng.uniform(-3, 3))
            ego[:3, 3] = [700.0, -300.0, 2.0]
            params = BevAugParams(float(rng.uniform(-0.8, 0.8)), float(rng.uniform(0.9, 1.1)), flip_x, flip_y,
                                  tuple(rng.normal(0, 0.5, 3)))
            M = bev_transform(params)
            for grid in GRIDS:
                X, Y = view_cell_centres(map_view(ego, M, (flip_x, flip_y)), grid)
                Xq, Yq = grid.cell_centers()
                q = np.stack([Xq.ravel(), Yq.ravel(), np.full(Xq.size, M[2, 3]), np.ones(Xq.size)])
                g = ego @ np.linalg.inv(M) @ q
                assert np.allclose(X.ravel(), g[0], atol=1e-9) and np.allclose(Y.ravel(), g[1], atol=1e-9)
            if flip_x != flip_y:  # a mirror: without the flips, the canonical choice is flip_x
                view = map_view(ego, M)
                assert view.flip_x and not view.flip_y
    identity = map_view(ego)
    assert (identity.x, identity.y, identity.scale, identity.flip_x, identity.flip_y) == (700.0, -300.0, 1.0, False, False)
    assert math.isclose(identity.yaw, math.atan2(ego[1, 0], ego[0, 0]))


# --------------------------------------------------------------------------- exact


def reference_geometry(builder):
    """The synthetic map's polygons (per class, shapely, invalid non-drivable ones dropped) and
    divider lines, straight from the JSON document (not through car1's reader)."""
    doc = builder.doc
    node = {n["token"]: (n["x"], n["y"]) for n in doc["node"]}
    polygon = {p["token"]: p for p in doc["polygon"]}

    def shape(token):
        p = polygon[token]
        return shapely.Polygon([node[t] for t in p["exterior_node_tokens"]],
                               [[node[t] for t in h["node_tokens"]] for h in p["holes"] if h["node_tokens"]])

    classes = {"drivable_area": [shape(t) for r in doc["drivable_area"] for t in r["polygon_tokens"]]}
    for layer in MAP_CLASSES[1:5]:
        classes[layer] = [s for s in (shape(r["polygon_token"]) for r in doc[layer]) if s.is_valid]
    lines = {ln["token"]: ln for ln in doc["line"]}
    dividers = [shapely.LineString([node[t] for t in lines[r["line_token"]]["node_tokens"]])
                for layer in ("road_divider", "lane_divider") for r in doc[layer]]
    return classes, dividers


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: g.name)
def test_exact_equals_shapely(synthetic_map, grid):
    _, builder, expansion = synthetic_map
    classes, dividers = reference_geometry(builder)
    assert len(classes["ped_crossing"]) == len(builder.doc["ped_crossing"]) - 1  # the bow-tie is out
    for polygons in classes.values():
        shapely.prepare(polygons)
    segments = shapely.STRtree([shapely.LineString(pair) for line in dividers
                                for pair in zip(line.coords[:-1], line.coords[1:])])
    for view in random_views(7, 3) + random_views(8, 3, scaled=True, flipped=True):
        ours = rasterise_exact(local_map(expansion, view.x, view.y, REACH), view, grid)
        X, Y = view_cell_centres(view, grid)
        for c, name in enumerate(MAP_CLASSES[:5]):
            inside = np.zeros(X.shape, dtype=bool)
            for polygon in classes[name]:
                inside |= shapely.contains_xy(polygon, X, Y)
            assert np.array_equal(ours[c].astype(bool), inside), (name, view, int((ours[c] != inside).sum()))
        near = np.zeros(X.size, dtype=bool)  # GEOS's distance <= 0.5 m to some divider segment
        near[np.unique(segments.query(shapely.points(X.ravel(), Y.ravel()), predicate="dwithin",
                                      distance=MAP_DIVIDER_HALF_WIDTH)[0])] = True
        near = near.reshape(X.shape)
        assert np.array_equal(ours[5].astype(bool), near), (view, int((ours[5] != near).sum()))
        assert ours[:5].sum() > 0 and ours[5].sum() > 0


def test_exact_polygon_rule_on_a_hand_computed_case(tmp_path):
    """A 10 m square with a 4 m hole, seen unrotated on the 200 grid (0.5 m cells): exactly
    the cells with centres inside the square and outside the hole, counted by hand."""
    from tests.map_crafting import MapBuilder

    b = MapBuilder()
    square = [(1000.1, 2000.1), (1010.1, 2000.1), (1010.1, 2010.1), (1000.1, 2010.1)]
    hole = [(1003.1, 2003.1), (1003.1, 2007.1), (1007.1, 2007.1), (1007.1, 2003.1)]
    b.area("walkway", square, [hole])
    b.divider("lane_divider", [(1020.0, 2000.3), (1030.0, 2000.3)])
    b.write(tmp_path)
    local = local_map(read_map_expansion(tmp_path, "boston-seaport"), 1000.0, 2000.0, 80.0)
    out = rasterise_exact(local, MapView(1000.0, 2000.0, 0.0), GRID_200)
    # cell i's centre is at x = 1000 - 50 + (i + 0.5) * 0.5: inside (1000.1, 1010.1) for i = 100..119
    expected = np.zeros((200, 200), dtype=np.uint8)
    expected[100:120, 100:120] = 1
    expected[106:114, 106:114] = 0  # the hole (1003.1, 1007.1): centres 1003.25 .. 1006.75
    assert np.array_equal(out[MAP_CLASSES.index("walkway")], expected)
    # the divider at y = 2000.3 from x = 1020 to 1030: centres within 0.5 m: j = 100 (2000.25), 101 (2000.75)
    # for i = 140 .. 159 (1020.25 .. 1029.75); beyond the ends, 1019.75 (i = 139) and 1030.25 (i = 160),
    divider = out[MAP_CLASSES.index("divider")]
    # (1019.75, 2000.75) is 0.515 m from the end (1020, 2000.3): out
    expected = {(i, j) for i in range(140, 160) for j in (100, 101)} | {(139, 100), (160, 100)}
    assert set(zip(*np.nonzero(divider))) == expected


# --------------------------------------------------------------------------- the stored geometry


def test_clipping_to_the_reach_changes_no_cell(synthetic_map):
    """What the store keeps (the geometry clipped to the reach square) rasterises as the whole map
    does, under both protocols, at views the augmentation can reach."""
    _, _, expansion = synthetic_map
    rng = np.random.default_rng(9)
    for k in range(4):
        ego = CENTRE + rng.uniform(-50, 50, 2)
        clipped = local_map(expansion, ego[0], ego[1], REACH)
        whole = local_map(expansion, ego[0], ego[1], None)
        assert clipped.num_vertices < whole.num_vertices
        for grid in GRIDS:
            shift = rng.normal(0, 0.5, 2)
            view = MapView(float(ego[0] + shift[0]), float(ego[1] + shift[1]), float(rng.uniform(-3, 3)), 0.9, bool(k % 2), False)
            for rasterise in (rasterise_bevfusion, rasterise_exact):
                assert np.array_equal(rasterise(clipped, view, grid), rasterise(whole, view, grid)), (rasterise.__name__, k)


def test_local_map_arrays_round_trip_and_counts(synthetic_map):
    _, _, expansion = synthetic_map
    local = local_map(expansion, *CENTRE, REACH)
    arrays = local_map_to_arrays(local)
    assert arrays["map_vertices"].dtype == np.float64 and arrays["map_vertices"].shape == (local.num_vertices, 2)
    assert arrays["map_rings"].dtype == np.int32 and arrays["map_rings"].shape == (local.num_rings, 6)
    assert local_map_counts(local) == {"vertices": len(arrays["map_vertices"]), "rings": len(arrays["map_rings"])}
    back = local_map_from_arrays(pickle.loads(pickle.dumps(arrays)))
    view = MapView(*CENTRE, 0.4)
    for rasterise in (rasterise_bevfusion, rasterise_exact):
        assert np.array_equal(rasterise(back, view, GRID_256), rasterise(local, view, GRID_256))
    rings = arrays["map_rings"]
    assert (np.diff(rings[:, 1]) >= 0).all()  # map order
    polygon_rings = rings[rings[:, 3] != 2]
    closed = arrays["map_vertices"][polygon_rings[:, 4]] == arrays["map_vertices"][polygon_rings[:, 4] + polygon_rings[:, 5] - 1]
    assert closed.all()
    broken = dict(arrays, map_rings=rings.copy())
    broken["map_rings"][-1, 5] += 1
    with pytest.raises(ValueError, match="past map_vertices"):
        local_map_from_arrays(broken)
    empty = local_map(expansion, 1e5, 1e5, 50.0)
    assert empty.num_rings == 0 and not rasterise_bevfusion(empty, MapView(1e5, 1e5, 0.0), GRID_200).any()
    assert not rasterise_exact(empty, MapView(1e5, 1e5, 0.0), GRID_200).any()


def test_an_invalid_drivable_area_polygon_is_named_where_it_cannot_be_clipped(tmp_path):
    """The devkit draws invalid drivable_area polygons (it checks only the other layers); GEOS
    cannot clip a bow-tie, so the sample whose square crosses it fails with one line naming the
    file and the record (the devkit raises GEOS's TopologyException there)."""
    from car1_data.errors import Car1InputError
    from tests.map_crafting import MapBuilder

    b = MapBuilder()
    bow_tie = b.drivable_area([([(0.0, 0.0), (12.0, 9.0), (12.0, 0.0), (0.0, 9.0)], [])])
    b.area("walkway", [(100.0, 0.0), (110.0, 0.0), (110.0, 10.0)])
    path = b.write(tmp_path)
    expansion = read_map_expansion(tmp_path, "boston-seaport")
    assert expansion.invalid_drivable_area() == [bow_tie]
    with pytest.raises(Car1InputError) as info:
        local_map(expansion, 6.0, 60.0, 57.0)  # the square's lower edge crosses the bow-tie
    message = str(info.value)
    assert str(path) in message and f"drivable_area record {bow_tie}" in message and "\n" not in message
    assert local_map(expansion, 105.0, 0.0, 20.0).num_rings == 1  # samples away from it are fine


def test_a_view_that_only_dividers_reach(tmp_path):
    """No polygon meets the patch, a divider crosses it: the divider drawn, nothing else (this
    once indexed an empty ring list), and the devkit (patched as above) agrees when installed."""
    from tests.map_crafting import MapBuilder

    builder = MapBuilder()
    builder.drivable_area([(np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]]), [])])  # far away
    builder.divider("lane_divider", np.array([[900.0, 1000.0], [1100.0, 1010.0]]))
    builder.write(tmp_path)
    expansion = read_map_expansion(tmp_path, "boston-seaport")
    view = MapView(1000.0, 1000.0, 0.3)
    local = local_map(expansion, view.x, view.y, REACH)
    for grid in GRIDS:
        masks = rasterise_bevfusion(local, view, grid)
        assert masks[MAP_CLASSES.index("divider")].any() and not masks[:5].any()
        exact = rasterise_exact(local, view, grid)
        assert exact[MAP_CLASSES.index("divider")].any() and not exact[:5].any()


def test_a_clip_that_is_not_a_valid_polygon_is_named(tmp_path, monkeypatch):
    """The loader takes a clipped LocalMap's polygons as valid (GEOS's overlay output always is:
    a self-touching ring, a spike, a hole outside its shell all clip to valid polygons), so
    local_map refuses a clip that is not, naming the record; shapely.is_valid is made to say so
    here, since GEOS gives no such clip."""
    from car1_data import map_layers
    from car1_data.errors import Car1InputError
    from tests.map_crafting import MapBuilder

    b = MapBuilder()
    self_touching = b.drivable_area([([(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (5.0, 0.0), (0.0, 10.0)], [])])
    path = b.write(tmp_path)
    expansion = read_map_expansion(tmp_path, "boston-seaport")
    assert expansion.invalid_drivable_area() == [self_touching]
    local = local_map(expansion, 5.0, 5.0, 40.0)  # GEOS clips it into valid polygons
    pieces, _, _ = map_layers._pieces(local, polygon=True)
    assert len(pieces) and shapely.is_valid(pieces).all()
    monkeypatch.setattr(map_layers.shapely, "is_valid", lambda geoms: np.zeros(len(geoms), dtype=bool))
    with pytest.raises(Car1InputError) as info:
        local_map(expansion, 5.0, 5.0, 40.0)
    message = str(info.value)
    assert str(path) in message and f"drivable_area record {self_touching}" in message and "not a valid polygon" in message

