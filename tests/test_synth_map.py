"""The synthetic world's map expansion (``car1 synth``: maps/expansion/<location>.json).

Against independent readers: nuscenes-devkit's ``NuScenesMap`` loads it and rasterises it
(``get_map_mask``) at the samples' ego poses; shapely (on the devkit's records) says where each
layer is, and the rendered JPEGs must show that layer's ground colour there; the devkit's
``MapMask`` reads the semantic-prior PNG, which must cover the same ground.

nuscenes-devkit 1.2.0 under Shapely 2 raises ``TypeError: 'MultiLineString' object is not
iterable`` in ``NuScenesMapExplorer.mask_for_lines`` whenever the patch cuts a divider into
several pieces (1.2.0 iterates ``.geoms`` for polygons, not for lines). ``_devkit_map`` patches
that one loop to iterate ``.geoms`` and draws each piece exactly as the devkit draws a line.
"""
from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from car1_data.conventions import CAMERA_ORDER
from car1_data.synth import SynthConfig, render, streetmap
from car1_data.synth import world as W
from car1_data.synth.build import make_scene, scene_offsets, write_location_maps
from car1_data.synth.streetmap import build_street_map
from tests.conftest import HAS_DEVKIT, NO_DEVKIT

shapely = pytest.importorskip("shapely")
from shapely import geometry as sg  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

LOCATION = "boston-seaport"  # both scenes of the session world (scenes come two by two per location)
TOKEN = re.compile(r"^[0-9a-f]{32}$")
MIN_LINE_PX = 12  # painted lines are checked where they are 3 ground samples wide (render.BG_SCALE = 4)


def _devkit_map(dataroot, monkeypatch):
    if not HAS_DEVKIT:
        pytest.skip(NO_DEVKIT)
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

    def mask_for_lines(lines, mask):  # the devkit's own drawing, each piece of a MultiLineString
        for line in getattr(lines, "geoms", [lines]):
            coords = np.asarray(list(line.coords), np.int32).reshape((-1, 2))
            cv2.polylines(mask, [coords], False, 1, 2)
        return mask

    monkeypatch.setattr(NuScenesMapExplorer, "mask_for_lines", staticmethod(mask_for_lines))
    return NuScenesMap(dataroot=str(dataroot), map_name=LOCATION)


def _expansion(synth_world) -> dict:
    return json.loads((synth_world.dataroot / "maps" / "expansion" / f"{LOCATION}.json").read_text())


def _shapes(exp: dict):
    """Shapely geometry of each layer, from the JSON records (independent of car1's classes)."""
    node = {n["token"]: (n["x"], n["y"]) for n in exp["node"]}
    line = {r["token"]: sg.LineString([node[t] for t in r["node_tokens"]]) for r in exp["line"]}
    poly = {r["token"]: sg.Polygon([node[t] for t in r["exterior_node_tokens"]],
                                   [[node[t] for t in h["node_tokens"]] for h in r["holes"]]) for r in exp["polygon"]}
    out = {name: [poly[r["polygon_token"]] for r in exp[name]]
           for name in ("road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area")}
    out["drivable_area"] = [[poly[t] for t in r["polygon_tokens"]] for r in exp["drivable_area"]]
    out["road_divider"] = [line[r["line_token"]] for r in exp["road_divider"]]
    out["lane_divider"] = [(line[r["line_token"]], r["lane_divider_segments"][0]["segment_type"])
                           for r in exp["lane_divider"]]
    return out


def _ego_poses(nusc, scene_token):
    sample = nusc.get("sample", nusc.get("scene", scene_token)["first_sample_token"])
    while True:
        yield sample, nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        if not sample["next"]:
            return
        sample = nusc.get("sample", sample["next"])


# --------------------------------------------------------------------------- (a) the devkit reads it


def test_devkit_loads_expansion_with_every_layer_and_rasterises_it_at_the_ego(synth_world, synth_nusc, monkeypatch):
    from pyquaternion import Quaternion

    nmap = _devkit_map(synth_world.dataroot, monkeypatch)
    exp = _expansion(synth_world)
    n_scenes = synth_world.config.scenes
    assert exp["version"] == "1.3" and nmap.version == "1.3" and len(exp["canvas_edge"]) == 2
    assert {log["location"] for log in synth_nusc.log} == {LOCATION}
    # Per scene: 1 drivable area of 2 polygons (carriageway, car park), 1 road segment, 2 road
    # blocks, 4 lanes, 1 car park; crossings with 2 stop lines each; pavements cut by the driveway.
    assert len(nmap.drivable_area) == n_scenes and all(len(r["polygon_tokens"]) == 2 for r in nmap.drivable_area)
    assert (len(nmap.road_segment), len(nmap.road_block), len(nmap.lane), len(nmap.carpark_area)) == \
        (n_scenes, 2 * n_scenes, 4 * n_scenes, n_scenes)
    assert len(nmap.ped_crossing) >= n_scenes and len(nmap.stop_line) == 2 * len(nmap.ped_crossing)
    assert len(nmap.walkway) >= 3 * n_scenes
    assert len(nmap.road_divider) >= 3 * n_scenes and len(nmap.lane_divider) >= 6 * n_scenes  # cut into pieces
    assert nmap.traffic_light == [] and nmap.lane_connector == [] and exp["arcline_path_3"] == {} == exp["connectivity"]
    assert all(r["stop_line_type"] == "PED_CROSSING" and len(r["ped_crossing_tokens"]) == 1
               and r["traffic_light_tokens"] == [] for r in nmap.stop_line)
    assert all(r["left_lane_divider_segments"] or r["right_lane_divider_segments"] for r in nmap.lane)

    tokens = [r["token"] for name in nmap.layer_names for r in getattr(nmap, name)]
    assert len(tokens) == len(set(tokens)) and all(TOKEN.match(t) for t in tokens)
    shapes = _shapes(exp)
    for polygons in shapes["drivable_area"]:
        assert all(p.is_valid for p in polygons) and len(polygons[0].interiors) >= 1  # median island(s)
    assert all(p.is_valid for name in ("lane", "walkway", "ped_crossing", "stop_line", "carpark_area")
               for p in shapes[name])

    layers = ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider"]
    seen = np.zeros(len(layers))
    for k, scene in enumerate(synth_nusc.scene):
        own = unary_union(shapes["drivable_area"][k])
        for sample, pose in _ego_poses(synth_nusc, scene["token"]):
            x, y = pose["translation"][:2]
            yaw = Quaternion(pose["rotation"]).yaw_pitch_roll[0]
            mask = nmap.get_map_mask((x, y, 100.0, 100.0), np.degrees(yaw), layers, (200, 200))
            assert mask.shape == (7, 200, 200)
            assert mask[0].any() and (mask[5] | mask[6]).any()
            assert mask[0, 100, 100] == 1  # the ego stands on the drivable area (row = local y, col = local x)
            assert own.contains(sg.Point(x, y))
            seen += mask.reshape(7, -1).any(1)
    assert (seen > 0).all(), dict(zip(layers, seen))  # every layer shows up around some sample


# --------------------------------------------------------------------------- (b) the images show it


def _camera(nusc, sd_token):
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    from pyquaternion import Quaternion

    R_e, t_e = Quaternion(pose["rotation"]).rotation_matrix, np.array(pose["translation"])
    R_c, t_c = Quaternion(cs["rotation"]).rotation_matrix, np.array(cs["translation"])
    return sd, np.array(cs["camera_intrinsic"]), R_e @ R_c, R_e @ t_c + t_e  # cam_to_global rotation, origin


def _occluders(nusc, sd_token) -> np.ndarray:
    """Pixels covered by any annotated box (dilated: moving objects are drawn at the camera's time)."""
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    _, boxes, K = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.NONE)
    mask = np.zeros((900, 1600), np.uint8)
    for box in boxes:
        corners = box.corners()
        if corners[2].max() <= 0.1:
            continue
        corners[2] = np.maximum(corners[2], 0.1)  # a box reaching behind the camera covers out to the border
        uv = np.clip(view_points(corners, K, normalize=True)[:2].T, -4000, 6000)
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return cv2.dilate(mask, np.ones((31, 31), np.uint8)) > 0


def _points_in(region, centre, radius, rng, n=300):
    """Random points of ``region`` near ``centre`` (drawn in the overlap of their bounding boxes)."""
    lo = np.maximum(np.array(region.bounds[:2]), np.asarray(centre) - radius)
    hi = np.minimum(np.array(region.bounds[2:]), np.asarray(centre) + radius)
    if (hi <= lo).any():
        return np.zeros((0, 2))
    pts = rng.uniform(lo, hi, (n, 2))
    return pts[shapely.contains_xy(region, pts[:, 0], pts[:, 1])]


def _points_on(lines, centre, radius, rng, n=200):
    """Random points on the lines near ``centre``, and the lines' unit normals there."""
    near = [ln for ln in lines if ln.distance(sg.Point(centre)) < radius]
    pts, normals = [], []
    for ln in near:
        for f in rng.uniform(1.0, ln.length - 1.0, max(2, int(n * ln.length / sum(x.length for x in near)))):
            a, b = np.array(ln.interpolate(max(f - 0.1, 0.0)).coords[0]), np.array(ln.interpolate(f + 0.1).coords[0])
            t = (b - a) / np.linalg.norm(b - a)
            pts.append(ln.interpolate(f).coords[0])
            normals.append((-t[1], t[0]))
    return np.array(pts).reshape(-1, 2), np.array(normals).reshape(-1, 2)


def _project(pts, K, R, origin):
    """Ground points (N, 2) -> pixel (N, 2), depth along the optical axis, distance."""
    p_cam = (np.concatenate([pts, np.zeros((len(pts), 1))], 1) - origin) @ R  # global -> camera
    uv = p_cam @ K.T
    return uv[:, :2] / np.maximum(uv[:, 2:], 1e-9), p_cam[:, 2], np.linalg.norm(p_cam, axis=1)


def test_rendered_ground_shows_the_map_layers(synth_world, synth_nusc):
    """Points the map puts on asphalt, pavement, car park, island, the yellow centre line and the
    solid white bike-lane line land, projected with the world's calibration, on pixels of that
    ground colour (nearest of the palette after the scene's night/rain levels), wherever no
    annotated object stands in front; zebra crossings are about half white."""
    nusc = synth_nusc
    shapes = _shapes(_expansion(synth_world))
    drivable = unary_union([p for ps in shapes["drivable_area"] for p in ps])
    islands = unary_union([sg.Polygon(h) for ps in shapes["drivable_area"] for h in ps[0].interiors])
    carpark = unary_union(shapes["carpark_area"])
    crossing = unary_union(shapes["ped_crossing"])
    bike_lines = [ln for ln, kind in shapes["lane_divider"] if kind == "SINGLE_SOLID_WHITE"]
    all_lines = unary_union(shapes["road_divider"] + [ln for ln, _ in shapes["lane_divider"]])
    asphalt = drivable.difference(carpark).difference(crossing.buffer(0.3)).difference(
        unary_union(shapes["stop_line"]).buffer(0.3)).difference(all_lines.buffer(0.4)).buffer(-0.2)
    regions = {render.GROUND_ROAD: asphalt, render.GROUND_PAVEMENT: unary_union(shapes["walkway"]).buffer(-0.3),
               render.GROUND_CARPARK: carpark.buffer(-0.3), render.GROUND_OFFROAD: islands.buffer(-0.1),
               "crossing": crossing.buffer(-0.2)}
    lines = {render.GROUND_YELLOW: shapes["road_divider"], render.GROUND_MARKING: bike_lines}
    for region in regions.values():
        shapely.prepare(region)

    rng = np.random.default_rng(0)
    hits: dict = {}  # per area class: the palette class of each point's pixel
    line_hits: dict = {}  # per line class: (paint within 2 px of the point, paint within 2 px of a point 0.6 m aside)
    for sample in nusc.sample[::2]:
        scene = nusc.get("scene", sample["scene_token"])
        alpha, beta = (render.NIGHT_LEVELS if "Night" in scene["description"] else
                       render.RAIN_LEVELS if "Rain" in scene["description"] else render.DAY_LEVELS)
        palette = np.clip(render.GROUND_RGB * alpha + beta, 0, 255)
        for ch in CAMERA_ORDER:
            sd, K, R, origin = _camera(nusc, sample["data"][ch])
            img = cv2.imread(str(synth_world.dataroot / sd["filename"]))[..., ::-1].astype(np.float32)
            blocked = _occluders(nusc, sd["token"])
            centre = origin[:2]

            def visible(pts):
                uv, depth, dist = _project(pts, K, R, origin)
                ok = (depth > 1.0) & (dist > 3.0) & (dist < 30.0)
                ok &= (uv[:, 0] > 4) & (uv[:, 0] < 1595) & (uv[:, 1] > 4) & (uv[:, 1] < 895)
                u, v = np.round(np.where(ok[:, None], uv, 0)).astype(int).T
                return ok & ~blocked[v, u], u, v

            for cls, region in regions.items():
                ok, u, v = visible(_points_in(region, centre, 30.0, rng, 300 if cls == render.GROUND_ROAD else 800))
                for uu, vv in zip(u[ok], v[ok]):
                    colour = np.median(img[vv - 1: vv + 2, uu - 1: uu + 2].reshape(-1, 3), 0)
                    hits.setdefault(cls, []).append(int(np.argmin(np.linalg.norm(palette - colour, axis=1))))
            for cls, group in lines.items():
                pts, normals = _points_on(group, centre, 30.0, rng, 600)
                aside = pts + 0.6 * normals * rng.choice([-1.0, 1.0], (len(pts), 1))
                half = streetmap.PAINT_WIDTH / 2 * normals
                across = _project(pts + half, K, R, origin)[0] - _project(pts - half, K, R, origin)[0]
                tangent = normals[:, ::-1] * [1.0, -1.0] * 0.5
                along = _project(pts + tangent, K, R, origin)[0] - _project(pts - tangent, K, R, origin)[0]
                # the paint's width in the image, perpendicular to the line's image direction
                width = np.abs(np.cross(across, along)) / np.maximum(np.linalg.norm(along, axis=1), 1e-9)
                (ok, u, v), (ok2, u2, v2) = visible(pts), visible(aside)
                ok &= ok2 & (width >= MIN_LINE_PX)  # where the paint is 3 ground samples wide (1/4 scale)
                def painted(uu, vv):  # some pixel within 2 px has the paint's colour
                    window = img[vv - 2: vv + 3, uu - 2: uu + 3].reshape(-1, 1, 3)
                    return bool((np.argmin(np.linalg.norm(window - palette, axis=-1), axis=-1) == cls).any())

                for a, b, c, d in zip(u[ok], v[ok], u2[ok], v2[ok]):
                    line_hits.setdefault(cls, []).append((painted(a, b), painted(c, d)))
    for cls in (render.GROUND_ROAD, render.GROUND_PAVEMENT, render.GROUND_CARPARK, render.GROUND_OFFROAD):
        got = np.array(hits.get(cls, []))
        assert len(got) >= 20, (cls, len(got))
        assert np.mean(got == cls) >= 0.9, (cls, np.bincount(got, minlength=6))
    zebra = np.array(hits["crossing"])
    # about half white (stripes and gaps alternate), where plain asphalt has next to no white
    assert len(zebra) >= 50 and 0.25 <= np.mean(zebra == render.GROUND_MARKING) <= 0.75, np.bincount(zebra)
    for cls in (render.GROUND_YELLOW, render.GROUND_MARKING):
        on, aside = np.array(line_hits.get(cls, np.zeros((0, 2)))).T
        assert len(on) >= 20, (cls, len(on))
        assert on.mean() >= 0.9 and aside.mean() <= 0.1, (cls, on.mean(), aside.mean())


def test_semantic_prior_png_covers_the_drivable_area_walkways_and_car_parks(synth_world, synth_nusc):
    from nuscenes.utils.map_mask import MapMask

    shapes = _shapes(_expansion(synth_world))
    (record,) = [m for m in synth_nusc.map if set(m["log_tokens"]) == {log["token"] for log in synth_nusc.log}]
    prior = MapMask(str(synth_world.dataroot / record["filename"]))
    ground = unary_union([p for ps in shapes["drivable_area"] for p in ps] + shapes["walkway"])
    lo, hi = np.array(ground.bounds[:2]) - 20, np.array(ground.bounds[2:]) + 20
    pts = np.random.default_rng(1).uniform(lo, hi, (20000, 2))
    shrunk, grown = ground.buffer(-0.3), ground.buffer(0.3)
    shapely.prepare(shrunk)
    shapely.prepare(grown)
    inside = shapely.contains_xy(shrunk, pts[:, 0], pts[:, 1])
    outside = ~shapely.contains_xy(grown, pts[:, 0], pts[:, 1])
    on = prior.is_on_mask(pts[:, 0], pts[:, 1])
    assert inside.sum() > 500 and outside.sum() > 500
    assert on[inside].all() and not on[outside].any()


# --------------------------------------------------------------------------- (c) determinism, (d) placement


def _log_tokens(synth_world) -> list[str]:
    version = synth_world.dataroot / synth_world.version
    logs = {r["token"]: r for r in json.loads((version / "log.json").read_text())}
    scenes = json.loads((version / "scene.json").read_text())
    return [logs[s["log_token"]]["token"] for s in sorted(scenes, key=lambda s: s["name"])]


def test_map_files_are_a_function_of_the_seed(synth_world, tmp_path):
    config = synth_world.config
    offsets, logs = scene_offsets(config), _log_tokens(synth_world)
    records = write_location_maps(tmp_path / "again", config, offsets, logs)
    (png,) = [r["filename"] for r in records]
    name = f"maps/expansion/{LOCATION}.json"
    for rel in (name, png):  # the world's files (scenes built in workers) byte for byte again
        assert (tmp_path / "again" / rel).read_bytes() == (synth_world.dataroot / rel).read_bytes(), rel
    other = SynthConfig(**{**config.__dict__, "seed": config.seed + 1})
    write_location_maps(tmp_path / "other", other, scene_offsets(other), logs)
    assert (tmp_path / "other" / name).read_bytes() != (synth_world.dataroot / name).read_bytes()
    no_map = SynthConfig(**{**config.__dict__, "map": False})
    write_location_maps(tmp_path / "none", no_map, offsets, logs)
    assert not (tmp_path / "none" / "maps" / "expansion").exists() and (tmp_path / "none" / png).is_file()


def test_scenes_of_a_location_lie_apart_in_its_frame(synth_world):
    """The session world's two scenes share boston-seaport's file without touching; and in a
    bigger layout every pair of scenes of one location keeps its footprint apart."""
    drivable = [unary_union(ps) for ps in _shapes(_expansion(synth_world))["drivable_area"]]
    assert drivable[0].distance(drivable[1]) > 10.0

    config = SynthConfig(seed=3, scenes=9, samples_per_scene=6, objects_per_scene=0)
    offsets = scene_offsets(config)
    scenes = [make_scene(i, config, offsets[i]) for i in range(config.scenes)]
    locations = [s.location for s in scenes]
    assert locations[:4] == [W.LOCATIONS[0]] * 2 + [W.LOCATIONS[1]] * 2 and len(set(locations)) == 4
    footprints = {}
    for s in scenes:
        street = build_street_map(s)
        outline = sg.Polygon(street.road.exterior).union(sg.Polygon(street.carpark_drivable.exterior))
        footprints[s.index] = outline.union(unary_union([sg.Polygon(w.exterior) for w in street.walkways]))
        lo, _ = street.footprint()
        assert (lo > 0).all()  # the location's PNG starts at the global origin
    for i in range(config.scenes):
        for j in range(i + 1, config.scenes):
            if locations[i] == locations[j]:
                assert footprints[i].distance(footprints[j]) >= W.MAP_MARGIN - 1.0, (i, j)


def test_cli_no_map_writes_no_expansion(tmp_path):
    from cli.main import app

    out = tmp_path / "world"
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--scenes", "1", "--samples", "2", "--objects", "0",
                                      "--workers", "1", "--no-map"])
    assert result.exit_code == 0, result.output
    assert not (out / "maps" / "expansion").exists() and list((out / "maps").glob("*.png"))
    assert json.loads((out / "car1_synth_complete.json").read_text())["config"]["map"] is False
