"""The synthetic world (car1 synth) against nuscenes-devkit and against geometry computed
here independently: layout, pixel alignment of rendered objects, radar clustering after
ego-motion compensation, visibility from occlusion, splits and determinism."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from car1_data.conventions import CAMERA_ORDER, RADAR_ORDER, compose, invert, transform_from_record, transform_points
from car1_data.nuscenes.radar_pcd import DEVKIT_DEFAULT_FILTER, radar_keep_mask, read_radar_pcd
from car1_data.synth import COMPLETE_MARKER, SynthConfig, generate_world
from tests.conftest import HAS_DEVKIT

if HAS_DEVKIT:  # the reference; without it the tests that use it skip (NO_DEVKIT)
    from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")


def _static(nusc, ann) -> bool:
    names = {nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]}
    return bool(names & {"vehicle.parked", "vehicle.stopped", "cycle.without_rider", "pedestrian.standing"}) or \
        ann["category_name"].startswith("movable_object")


# --------------------------------------------------------------------------- layout


def test_devkit_loads_world_with_nuscenes_layout(synth_world, synth_nusc):
    nusc = synth_nusc
    root = synth_world.dataroot
    assert (root / COMPLETE_MARKER).is_file()
    for t in TABLES:
        assert (root / synth_world.version / f"{t}.json").is_file()
    assert len(nusc.scene) == 2 and len(nusc.sample) == 16
    assert {s["channel"] for s in nusc.sensor} == set(CAMERA_ORDER) | set(RADAR_ORDER) | {"LIDAR_TOP"}
    assert {v["token"] for v in nusc.visibility} == {"1", "2", "3", "4"}
    vehicle_cats = {c["name"] for c in nusc.category if c["name"].startswith("vehicle.")}
    used = {a["category_name"] for a in nusc.sample_annotation}
    assert vehicle_cats <= used, f"vehicle categories never used: {vehicle_cats - used}"
    assert {"human.pedestrian.adult", "movable_object.barrier", "movable_object.trafficcone"} <= used

    for sample in nusc.sample:
        assert set(sample["data"]) == set(CAMERA_ORDER) | set(RADAR_ORDER) | {"LIDAR_TOP"}
        for ch in CAMERA_ORDER:
            sd = nusc.get("sample_data", sample["data"][ch])
            offset_ms = (sd["timestamp"] - sample["timestamp"]) / 1000
            assert -50 < offset_ms < 5, (ch, offset_ms)  # cameras fire a few tens of ms before the lidar
            img = cv2.imread(str(root / sd["filename"]))
            assert img.shape == (900, 1600, 3) and (sd["width"], sd["height"]) == (1600, 900)
        lidar = LidarPointCloud.from_file(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]))
        assert lidar.points.shape[1] > 1000
    for sd in nusc.sample_data:
        assert (root / sd["filename"]).is_file(), sd["filename"]
        assert sd["ego_pose_token"] == sd["token"]
    for m in nusc.map:
        assert m["mask"].mask().shape[0] > 100  # the map PNG loads through the devkit's MapMask

    # Radar: real binary layout, <= 125 points, z = 0, ~74 ms between sweeps of one radar.
    for ch in RADAR_ORDER:
        sd = nusc.get("sample_data", nusc.sample[5]["data"][ch])
        lags = []
        while sd["prev"]:
            prev = nusc.get("sample_data", sd["prev"])
            lags.append(sd["timestamp"] - prev["timestamp"])
            path = root / sd["filename"]
            pts = read_radar_pcd(path)
            assert path.stat().st_size == 4096 + 43 * max(len(pts), 1)
            assert len(pts) <= 125 and np.all(pts["z"] == 0)
            sd = prev
        assert len(lags) >= 6 and 70_000 < np.median(lags) < 78_000


def test_radar_fields_have_realistic_mixtures(synth_world, synth_nusc):
    pts = np.concatenate([read_radar_pcd(synth_world.dataroot / sd["filename"]) for sd in synth_nusc.sample_data
                          if sd["channel"].startswith("RADAR") and sd["is_key_frame"]])
    keep = radar_keep_mask(pts["invalid_state"], pts["dyn_prop"], pts["ambig_state"], DEVKIT_DEFAULT_FILTER).mean()
    assert 0.3 < keep < 0.75  # real data: about 46 %
    assert set(np.unique(pts["dyn_prop"])) <= set(range(8)) and len(np.unique(pts["dyn_prop"])) >= 5
    assert set(np.unique(pts["ambig_state"])) <= {0, 1, 2, 3, 4} and (pts["ambig_state"] == 3).mean() > 0.6
    assert set(np.unique(pts["pdh0"])) <= set(range(8)) and len(np.unique(pts["invalid_state"])) >= 5
    per_frame = len(pts) / len(synth_nusc.sample)
    assert 150 < per_frame < 625  # real: about 430 points per key frame over the 5 radars


# --------------------------------------------------------------------------- pixels


def _object_mask(img: np.ndarray, hull: np.ndarray) -> np.ndarray:
    """Pixels near ``hull`` whose colour matches none of the ground colours sampled in a ring
    around it: the rendered object, found from the JPEG alone."""
    k = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    near = cv2.dilate(hull, k(14)) > 0
    ring = near & ~(cv2.dilate(hull, k(5)) > 0)
    ground = img[ring].astype(np.float32)
    ground = ground[np.random.default_rng(0).choice(len(ground), min(150, len(ground)), replace=False)]
    cand = img[near].astype(np.float32)
    dmin = np.full(len(cand), np.inf, dtype=np.float32)
    for chunk in np.array_split(ground, 8):
        dmin = np.minimum(dmin, np.linalg.norm(cand[:, None] - chunk[None], axis=-1).min(1))
    out = np.zeros(hull.shape, dtype=bool)
    out[near] = dmin > 30.0
    return out


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_devkit_projected_boxes_coincide_with_rendered_objects(synth_world, synth_nusc):
    nusc = synth_nusc
    checked, ious, shifted, edges = 0, [], [], []
    for sample in nusc.sample:
        scene = nusc.get("scene", sample["scene_token"])
        if "Night" in scene["description"]:
            continue
        for ch in CAMERA_ORDER:
            path, boxes, K = nusc.get_sample_data(sample["data"][ch], box_vis_level=BoxVisibility.NONE)
            hulls = {}
            for box in boxes:
                corners = box.corners()
                if corners[2].min() < 0.5:
                    continue
                uv = view_points(corners, K, normalize=True)[:2].T
                hulls[box.token] = cv2.convexHull(np.round(uv).astype(np.int32))
            img = None
            for box in boxes:
                ann = nusc.get("sample_annotation", box.token)
                if not (ann["category_name"].startswith("vehicle.") and _static(nusc, ann)
                        and ann["visibility_token"] == "4" and box.token in hulls):
                    continue
                hull = np.zeros((900, 1600), np.uint8)
                cv2.fillConvexPoly(hull, hulls[box.token], 1)
                x, y, w, h = cv2.boundingRect(hulls[box.token])
                if not 2000 < hull.sum() < 60000 or x < 20 or y < 20 or x + w > 1580 or y + h > 880:
                    continue
                others = np.zeros_like(hull)
                for t, hh in hulls.items():
                    if t != box.token:
                        cv2.fillConvexPoly(others, hh, 1)
                if (cv2.dilate(hull, np.ones((41, 41), np.uint8)) & others).any():
                    continue  # another object nearby would spoil the ground-colour ring
                if img is None:
                    img = cv2.imread(path)
                inner = cv2.erode(hull, np.ones((7, 7), np.uint8)) > 0
                ring = (cv2.dilate(hull, np.ones((25, 25), np.uint8)) > 0) & ~(cv2.dilate(hull, np.ones((9, 9), np.uint8)) > 0)
                contrast = np.abs(np.median(img[inner], 0) - np.median(img[ring], 0)).max()
                if contrast < 40:
                    continue  # an object the colour of the ground cannot be found from pixels alone
                mask = _object_mask(img, hull)
                ious.append(_iou(mask, hull > 0))
                ys, xs = np.nonzero(mask)
                edges.append(np.abs(np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]) - [x, y, x + w, y + h]).max()
                             if len(xs) else 10**6)
                shifted.append(_iou(mask, np.roll(hull, 8, axis=1) > 0))
                checked += 1
                if checked >= 10:
                    break
    assert checked >= 3, "too few isolated, fully visible static vehicles to compare"
    ious, shifted = np.array(ious), np.array(shifted)
    # A few faces (a white side in shade) can match the pavement's colour; most objects must match fully.
    assert np.median(ious) > 0.95 and np.mean(ious > 0.9) >= 0.75, ious
    good = ious > 0.9
    assert np.all(np.array(edges)[good] <= 3), edges  # box edges within 3 pixels of the devkit's projection
    assert np.all(shifted[good] < ious[good] - 0.01), "the test must notice an 8-pixel misalignment"


# --------------------------------------------------------------------------- radar


def _box_distance_2d(points_xy: np.ndarray, box) -> np.ndarray:
    """Distance of points to the footprint rectangle of a devkit Box (0 inside)."""
    R = box.orientation.rotation_matrix[:2, :2]
    local = (points_xy - box.center[:2]) @ R
    half = np.array([box.wlh[1], box.wlh[0]]) / 2
    excess = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(excess, axis=1)


def test_static_object_radar_returns_over_seven_sweeps_cluster_on_the_object(synth_nusc):
    nusc = synth_nusc
    err_comp, err_nocomp, v_comp, v_raw, sweeps_seen = [], [], [], [], []
    for sample in nusc.sample:
        if not sample["prev"]:
            continue
        lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        _, boxes, _ = nusc.get_sample_data(lidar_sd["token"])  # in the LIDAR_TOP frame at the key frame
        static_boxes = [b for b in boxes if _static(nusc, nusc.get("sample_annotation", b.token))
                        and b.name.startswith("vehicle.")]
        ref_cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        ref_pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
        global_to_ref = invert(compose(transform_from_record(ref_pose), transform_from_record(ref_cs)))
        for ch in RADAR_ORDER:
            pc, times = RadarPointCloud.from_file_multisweep(nusc, sample, ch, "LIDAR_TOP", nsweeps=7)
            sweeps_seen.append(len(np.unique(times)))
            # The same points without ego-motion compensation: every sweep through the key frame's pose.
            key_sd = nusc.get("sample_data", sample["data"][ch])
            cs = nusc.get("calibrated_sensor", key_sd["calibrated_sensor_token"])
            key_pose = nusc.get("ego_pose", key_sd["ego_pose_token"])
            T_wrong = compose(global_to_ref, transform_from_record(key_pose), transform_from_record(cs))
            sd, raw = key_sd, []
            for _ in range(7):
                pts = read_radar_pcd(nusc.get_sample_data_path(sd["token"]))
                keep = radar_keep_mask(pts["invalid_state"], pts["dyn_prop"], pts["ambig_state"], DEVKIT_DEFAULT_FILTER)
                pts = pts[keep]
                xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1).astype(np.float64)
                far = ~((np.abs(xyz[:, 0]) < 1.0) & (np.abs(xyz[:, 1]) < 1.0))
                raw.append((transform_points(T_wrong, xyz[far]), pts[far]))
                if not sd["prev"]:
                    break
                sd = nusc.get("sample_data", sd["prev"])
            old = times[0] > 0.2  # sweeps at least 0.2 s older than the key frame
            xy = pc.points[:2].T
            for box in static_boxes:
                d = _box_distance_2d(xy, box)
                near = d < 2.0
                err_comp.extend(d[near & old])
                v_comp.extend(np.hypot(pc.points[8], pc.points[9])[near])
                v_raw.extend(np.hypot(pc.points[6], pc.points[7])[near])
                wrong = np.concatenate([r[0][:, :2] for r in raw[2:]]) if len(raw) > 2 else np.zeros((0, 2))
                dw = _box_distance_2d(wrong, box)
                err_nocomp.extend(dw[dw < 2.0])
    assert max(sweeps_seen) == 7
    err_comp = np.array(err_comp)
    assert len(err_comp) >= 30, "too few radar returns on static vehicles in older sweeps"
    assert np.median(err_comp) < 0.2 and np.mean(err_comp < 0.6) > 0.85, (np.median(err_comp), np.mean(err_comp < 0.6))
    # Without the per-sweep ego pose the same returns smear along the ego's path.
    assert np.mean(np.array(err_nocomp) < 0.6) < np.mean(err_comp < 0.6) - 0.15
    # Compensated velocity of a static object is ~0; the raw one carries the ego's motion.
    assert np.median(v_comp) < 0.3 and np.median(v_raw) > 1.0


# --------------------------------------------------------------------------- visibility


def _ray_box_t(dirs: np.ndarray, box) -> np.ndarray:
    """Entry distance of rays from the origin (camera) into a devkit Box; inf on a miss."""
    R = box.orientation.rotation_matrix
    o = -box.center @ R  # camera origin in the box frame
    d = dirs @ R
    half = np.array([box.wlh[1], box.wlh[0], box.wlh[2]]) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=1)
    tf = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((tn <= tf) & (tn > 0), tn, np.inf)


def test_visibility_tokens_follow_occlusion(synth_nusc):
    """Fractions ray-cast here over the devkit's boxes (every 8th pixel of all 6 cameras)
    against the tokens the renderer's z-buffer gave."""
    nusc = synth_nusc
    stride = 8
    agree, total, diffs, occluded_low = 0, 0, [], 0
    for sample in nusc.sample[1::3]:
        own, vis = {}, {}
        for ch in CAMERA_ORDER:
            sd = nusc.get("sample_data", sample["data"][ch])
            _, boxes, K = nusc.get_sample_data(sd["token"], box_vis_level=BoxVisibility.NONE)
            u, v = np.meshgrid(np.arange(stride // 2, 1600, stride), np.arange(stride // 2, 900, stride))
            dirs = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)
            boxes = [b for b in boxes if b.corners()[2].max() > 0.05]
            if not boxes:
                continue
            T = np.stack([_ray_box_t(dirs, b) for b in boxes], 1)
            nearest = np.argmin(T, axis=1)
            hit_any = np.isfinite(T.min(1))
            for j, b in enumerate(boxes):
                own[b.token] = own.get(b.token, 0) + int(np.isfinite(T[:, j]).sum())
                vis[b.token] = vis.get(b.token, 0) + int(((nearest == j) & hit_any).sum())
        for token in sample["anns"]:
            ann = nusc.get("sample_annotation", token)
            if own.get(token, 0) < 30 or not _static(nusc, ann):
                continue  # too small to sample at this stride / moving (cameras fire before the key frame)
            frac = vis[token] / own[token]
            expected = "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"
            total += 1
            agree += expected == ann["visibility_token"]
            diffs.append(abs(int(expected) - int(ann["visibility_token"])))
            occluded_low += frac < 0.3 and ann["visibility_token"] == "1"
    assert total >= 40
    assert agree / total > 0.85, (agree, total)
    assert max(diffs) <= 1  # a miss is at most a neighbouring bin
    assert occluded_low >= 5, "the world must contain objects hidden behind others"


def test_world_has_low_visibility_vehicles_and_radar_on_vehicles(synth_nusc):
    vehicles = [a for a in synth_nusc.sample_annotation if a["category_name"].startswith("vehicle.")]
    tokens = np.array([a["visibility_token"] for a in vehicles])
    assert 0.1 < np.mean(tokens == "1") < 0.7 and np.mean(tokens == "4") > 0.15
    assert np.mean([a["num_radar_pts"] > 0 for a in vehicles if a["visibility_token"] == "4"]) > 0.4
    assert np.mean([a["num_lidar_pts"] > 0 for a in vehicles if a["visibility_token"] == "4"]) > 0.8


# --------------------------------------------------------------------------- splits, determinism, CLI


def test_splits_json_holds_out_val_scenes(synth_world):
    from car1_data.nuscenes.index import resolve_split

    splits = json.loads((synth_world.dataroot / synth_world.version / "splits.json").read_text())
    names = [s["name"] for s in json.loads((synth_world.dataroot / synth_world.version / "scene.json").read_text())]
    assert set(splits["train"]) | set(splits["val"]) == set(names)
    assert not set(splits["train"]) & set(splits["val"]) and splits["val"]
    assert resolve_split("val", names, synth_world.dataroot, synth_world.version) == splits["val"]
    assert resolve_split("train", names, synth_world.dataroot, synth_world.version) == splits["train"]


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_world_other_seed_other_world(tmp_path):
    cfg = dict(scenes=1, samples_per_scene=2, objects_per_scene=12, workers=1)
    a = _tree_bytes(generate_world(tmp_path / "a", SynthConfig(seed=3, **cfg)))
    b = _tree_bytes(generate_world(tmp_path / "b", SynthConfig(seed=3, **cfg)))
    c = _tree_bytes(generate_world(tmp_path / "c", SynthConfig(seed=4, **cfg)))
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert a["v1.0-trainval/sample_annotation.json"] != c["v1.0-trainval/sample_annotation.json"]


def _cli_app():
    from cli.main import app

    return app


def test_cli_synth_writes_atomically_and_rejects_bad_input(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from car1_data.synth import render

    app = _cli_app()
    runner = CliRunner()
    res = runner.invoke(app, ["synth", "--help"])
    assert res.exit_code == 0 and "--samples" in res.output and "--seed" in res.output
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("keep")
    res = runner.invoke(app, ["synth", "--out", str(busy), "--scenes", "1", "--samples", "2"])
    assert res.exit_code == 2 and "--overwrite" in res.output and (busy / "x").read_text() == "keep"

    # A crash half-way leaves neither a world nor a temporary folder behind.
    calls = {"n": 0}
    real = render.render_camera

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("simulated crash")
        return real(*args, **kwargs)

    monkeypatch.setattr(render, "render_camera", flaky)
    with pytest.raises(RuntimeError):
        generate_world(tmp_path / "crash", SynthConfig(scenes=1, samples_per_scene=2, objects_per_scene=5, workers=1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]
    monkeypatch.setattr(render, "render_camera", real)

    res = runner.invoke(app, ["synth", "--out", str(busy), "--scenes", "1", "--samples", "2", "--objects", "5",
                              "--workers", "1", "--overwrite"])
    assert res.exit_code == 0, res.output
    assert (busy / COMPLETE_MARKER).is_file() and not (busy / "x").exists()
