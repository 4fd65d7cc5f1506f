"""car1's reader of the nuScenes map expansion against the JSON itself (parsed here by the standard
library), its spatial index against a brute-force search, and every kind of broken file giving
one line that names the file (and the record)."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import shapely

from car1_data.conventions import MAP_LAYERS, MAP_POLYGON_LAYERS
from car1_data.errors import Car1InputError
from car1_data.nuscenes.map_expansion import MAP_LOCATIONS, map_expansion_path, read_map_expansion
from tests.map_crafting import MapBuilder, random_map

LOCATION = "boston-seaport"


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("expansion")
    builder = random_map(np.random.default_rng(4), scale=2)
    builder.doc["lane"] = [{"token": "ffff", "polygon_token": builder.doc["polygon"][0]["token"]}]  # a layer car1 skips
    builder.write(root)
    return root, json.loads(map_expansion_path(root, LOCATION).read_text())


def expected_items(doc) -> list[tuple[str, str, list[np.ndarray]]]:
    """(layer, record token, rings) in the devkit's drawing order, from the parsed JSON."""
    node = {n["token"]: (n["x"], n["y"]) for n in doc["node"]}
    polygon = {p["token"]: p for p in doc["polygon"]}
    line = {ln["token"]: ln for ln in doc["line"]}

    def rings(token):
        p = polygon[token]
        return [np.array([node[t] for t in p["exterior_node_tokens"]])] + \
            [np.array([node[t] for t in h["node_tokens"]]) for h in p["holes"] if h["node_tokens"]]

    out = []
    for layer in MAP_LAYERS:
        for record in doc[layer]:
            if layer == "drivable_area":
                out += [(layer, record["token"], rings(t)) for t in record["polygon_tokens"]]
            elif layer in MAP_POLYGON_LAYERS:
                out.append((layer, record["token"], rings(record["polygon_token"])))
            else:
                out.append((layer, record["token"], [np.array([node[t] for t in line[record["line_token"]]["node_tokens"]])]))
    return out


def test_reader_gives_every_record_piece_in_devkit_order(written):
    root, doc = written
    expansion = read_map_expansion(root, LOCATION)
    expected = expected_items(doc)
    assert expansion.num_items == len(expected) and expansion.version == "1.3" and expansion.location == LOCATION
    for k, (layer, token, rings) in enumerate(expected):
        assert MAP_LAYERS[expansion.item_layer[k]] == layer and expansion.item_token[k].decode() == token
        ours = [expansion.vertices[expansion.ring_vertices[r]:expansion.ring_vertices[r + 1]]
                for r in range(expansion.item_rings[k], expansion.item_rings[k + 1])]
        assert len(ours) == len(rings) and all(np.array_equal(a, b) for a, b in zip(ours, rings))
        stacked = np.concatenate(rings)
        assert np.array_equal(expansion.item_bounds[k], [*stacked.min(axis=0), *stacked.max(axis=0)])
    valid = [layer in ("road_divider", "lane_divider") or shapely.Polygon(rings[0], rings[1:]).is_valid
             for layer, _, rings in expected]
    assert expansion.item_valid.tolist() == valid
    assert "ped_crossing" in [MAP_LAYERS[expansion.item_layer[k]] for k in np.flatnonzero(~expansion.item_valid)]  # the bow-tie
    assert expansion.vertices.dtype == np.float64
    again = pickle.loads(pickle.dumps(expansion))  # plain data: goes to worker processes as it is
    assert np.array_equal(again.vertices, expansion.vertices) and np.array_equal(again.index.items, expansion.index.items)


def test_spatial_index_finds_exactly_the_items_a_box_meets(written):
    root, _ = written
    expansion = read_map_expansion(root, LOCATION, index_cell=16.0)
    rng = np.random.default_rng(0)
    b = expansion.item_bounds
    for _ in range(50):
        x0, y0 = rng.uniform(b[:, :2].min(axis=0) - 40, b[:, 2:].max(axis=0) + 40)
        x1, y1 = x0 + rng.uniform(0, 120), y0 + rng.uniform(0, 120)
        brute = np.flatnonzero((b[:, 0] <= x1) & (b[:, 2] >= x0) & (b[:, 1] <= y1) & (b[:, 3] >= y0))
        assert np.array_equal(expansion.items_near(x0, y0, x1, y1), brute)


def test_a_line_without_nodes_is_skipped_as_the_devkit_skips_it(tmp_path):
    b = MapBuilder()
    b.divider("road_divider", [])
    b.divider("road_divider", [(0.0, 0.0), (5.0, 1.0)])
    b.write(tmp_path)
    expansion = read_map_expansion(tmp_path, LOCATION)
    assert expansion.num_items == 1 and expansion.item_record.tolist() == [1]


# --------------------------------------------------------------------------- bad input


def small_map() -> MapBuilder:
    b = MapBuilder()
    b.drivable_area([([(0, 0), (10, 0), (10, 10)], [])])
    b.area("walkway", [(0, 0), (3, 0), (3, 3)])
    b.divider("lane_divider", [(0, 0), (4, 4)])
    return b


def broken(tmp_path, edit) -> str:
    """The one-line message of reading a small map broken by ``edit(doc)`` (or text edit)."""
    b = small_map()
    path = b.write(tmp_path)
    if callable(edit):
        edited = edit(b.doc)
        path.write_text(edited if isinstance(edited, str) else json.dumps(b.doc))
    with pytest.raises(Car1InputError) as info:
        read_map_expansion(tmp_path, LOCATION)
    message = str(info.value)
    assert "\n" not in message and str(path) in message, message
    return message


def test_missing_file_names_it_and_the_download(tmp_path):
    with pytest.raises(Car1InputError, match=r"boston-seaport\.json: map expansion not found; download"):
        read_map_expansion(tmp_path, LOCATION)


def test_unknown_location_is_refused(tmp_path):
    with pytest.raises(Car1InputError, match="not a nuScenes map; known: " + ", ".join(MAP_LOCATIONS)):
        read_map_expansion(tmp_path, "paris")


def test_truncated_file_is_not_valid_json(tmp_path):
    message = broken(tmp_path, lambda doc: json.dumps(doc)[:-40])
    assert "not valid JSON" in message


def test_not_a_map_expansion(tmp_path):
    assert "not a nuScenes map expansion" in broken(tmp_path, lambda doc: json.dumps({"version": "1.3"}))
    assert "not a nuScenes map expansion" in broken(tmp_path, lambda doc: doc["node"][0].pop("x"))


@pytest.mark.parametrize("version", ["1.2", "1.0", None])
def test_an_outdated_version_is_refused(tmp_path, version):
    def edit(doc):
        if version is None:
            doc.pop("version")
        else:
            doc["version"] = version
    assert "older than 1.3" in broken(tmp_path, edit)


def test_a_record_whose_polygon_is_missing_names_record_and_token(tmp_path):
    def edit(doc):
        doc["walkway"][0]["polygon_token"] = "deadbeef"
    message = broken(tmp_path, edit)
    assert "walkway record" in message and "deadbeef" in message and "not in the file's polygon list" in message


def test_a_drivable_area_polygon_that_is_missing(tmp_path):
    def edit(doc):
        doc["drivable_area"][0]["polygon_tokens"].append("cafe")
    assert "drivable_area record" in broken(tmp_path, edit)


def test_a_divider_whose_line_is_missing(tmp_path):
    def edit(doc):
        doc["lane_divider"][0]["line_token"] = "f00d"
    assert "refers to line f00d" in broken(tmp_path, edit)


def test_a_node_that_is_missing_names_the_record(tmp_path):
    def edit(doc):
        doc["polygon"][1]["exterior_node_tokens"][1] = "beef"
    message = broken(tmp_path, edit)
    assert "walkway record" in message and "uses node beef" in message


def test_a_non_finite_coordinate(tmp_path):
    def edit(doc):
        text = json.dumps(doc)
        return text.replace(f'"x": {float(doc["node"][0]["x"])!r}', '"x": 1e999', 1)
    message = broken(tmp_path, edit)
    assert "node" in message and ("out of range" in message or "not finite" in message), message


def test_a_ring_too_short(tmp_path):
    def edit(doc):
        doc["polygon"][0]["exterior_node_tokens"] = doc["polygon"][0]["exterior_node_tokens"][:2]
    assert "needs at least 3 nodes" in broken(tmp_path, edit)
