"""car1 prepare against nuscenes-devkit, shapely and hand computations: the comparisons on the real
slice and the synthetic world (``source``), resume and bad input on the synthetic world."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
import zarr
from pyquaternion import Quaternion

from car1_data.conventions import CAMERA_ORDER, GRID_200, GRID_256, RADAR_FEATURE_NAMES, RADAR_ORDER, RADAR_POINT_COLUMNS
from car1_data.errors import Car1InputError
from car1_data.nuscenes.images import scale_matrix
from car1_data.store.prepare import PrepareOptions, prepare, progress_path
from car1_data.nuscenes.radar_accumulate import encode_radar_features
from car1_data.store.layout import decode_token, open_store, read_car1_attrs
from tests.conftest import HAS_DEVKIT, NO_DEVKIT

if HAS_DEVKIT:  # the reference; without it the tests that use it skip (NO_DEVKIT)
    from nuscenes.utils.data_classes import RadarPointCloud
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

COL = {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}
LIMIT = 8


def _options(source, out, dataroot=None, **kw) -> PrepareOptions:
    """LIMIT samples of the split that holds every scene of ``source`` (written to <split>.zarr)."""
    base = dict(dataroot=str(dataroot or source.dataroot), version=source.version, split=source.split, out=str(out),
                radar_sweeps=1, limit=LIMIT, workers=1, progress=False)
    base.update(kw)
    return PrepareOptions(**base)


@pytest.fixture(scope="module")
def stores(source, tmp_path_factory):
    """The same samples prepared with and without object-motion compensation."""
    out = tmp_path_factory.mktemp("prepared")
    prepare(_options(source, out / "omc"))
    prepare(_options(source, out / "raw", object_motion_compensation=False))
    return open_store(out / "omc" / f"{source.split}.zarr"), open_store(out / "raw" / f"{source.split}.zarr")


@pytest.fixture(scope="module")
def devkit_filters_disabled():
    """from_file_multisweep reads the class-level filter state: disable it for these tests only."""
    if not HAS_DEVKIT:
        pytest.skip(NO_DEVKIT)
    RadarPointCloud.disable_filters()
    yield
    RadarPointCloud.default_filters()


def _ref_pose(nusc, sample_token):
    lidar = nusc.get("sample_data", nusc.get("sample", sample_token)["data"]["LIDAR_TOP"])
    return nusc.get("ego_pose", lidar["ego_pose_token"]), nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])


def test_store_describes_itself(stores):
    omc, _ = stores
    meta = omc.attrs["car1"]
    assert meta["complete"] and meta["num_samples"] == LIMIT and meta["num_valid"] == LIMIT
    assert meta["camera_order"] == list(CAMERA_ORDER) and meta["radar_order"] == list(RADAR_ORDER)
    assert meta["radar"]["point_columns"] == list(RADAR_POINT_COLUMNS)
    assert meta["grids"]["200"]["resolution"] == 0.5 and meta["grids"]["256"]["x0"] == -51.2
    assert meta["options"]["radar_sweeps"] == 1 and len(meta["options_hash"]) == 16
    assert meta["image_size"] == {"original": [1600, 900], "jpeg": [1000, 563]}[meta["image_format"]]
    assert omc["radar/points"].shape == (LIMIT, 5 * 1 * 125, 20)
    # per-sample arrays: one sample per inner chunk of a shard; small ones: one chunk per shard
    for name in ("radar/points", "bev/vehicle_200", "camera/jpeg"):
        codecs = omc[name].metadata.codecs[0]
        assert codecs.chunk_shape[0] == 1 and omc[name].shards[0] == meta["samples_per_shard"]
        assert any(type(c).__name__ == "Crc32cCodec" for c in codecs.codecs)
    for name in ("sample/token", "boxes/footprint", "camera/cam_to_ref"):
        assert omc[name].shards is None and omc[name].chunks[0] == meta["samples_per_shard"]
        assert any(type(c).__name__ == "Crc32cCodec" for c in omc[name].metadata.codecs)


def test_numeric_arrays_read_by_tensorstore(stores):
    """Any zarr v3 reader, not only zarr-python: tensorstore reads every array identically
    (sharding, zstd and CRC32C codecs included)."""
    import tensorstore as ts

    omc, _ = stores
    root = Path(omc.store.root)
    names = [name for name, member in omc.members(max_depth=None) if isinstance(member, zarr.Array)]
    # 27 arrays, and the 9 map arrays where the dataroot has its map expansion (the synthetic world)
    assert len(names) == (36 if omc.attrs["car1"]["map"] else 27)
    assert any(name.startswith("map/") for name in names) == (omc.attrs["car1"]["map"] is not None)
    for name in names:
        spec = {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(root / name)}}
        theirs = ts.open(spec, read=True).result().read().result()
        np.testing.assert_array_equal(theirs, omc[name][:], err_msg=name)


def _devkit_multisweep_in_ref(nusc, rec, channel: str, nsweeps: int, lidar_cs: dict):
    """The devkit's accumulated sweeps (LIDAR_TOP sensor frame at t_ref) moved into ref (ego at
    t_ref) with pyquaternion: (points (18, n), xyz in ref (n, 3), time lags (n,))."""
    pc, times = RadarPointCloud.from_file_multisweep(nusc, rec, channel, "LIDAR_TOP", nsweeps=nsweeps, min_distance=1.0)
    xyz = np.array([Quaternion(lidar_cs["rotation"]).rotate(p) for p in pc.points[:3].T]).reshape(-1, 3)
    return pc.points, xyz + np.array(lidar_cs["translation"]), times[0]


def _assert_positions_equal(ours: np.ndarray, xyz: np.ndarray) -> None:
    assert len(ours) == len(xyz)
    np.testing.assert_allclose(ours[:, :3], xyz, rtol=0, atol=2e-5 * max(1.0, np.abs(xyz).max(initial=0.0)))


def test_radar_xyz_equal_devkit_multisweep_moved_into_ref(stores, source_nusc, devkit_filters_disabled):
    _, raw = stores
    checked = 0
    for s in range(LIMIT):
        token = decode_token(raw["sample/token"][s])
        rec = source_nusc.get("sample", token)
        pose, lidar_cs = _ref_pose(source_nusc, token)
        n = int(raw["radar/count"][s])
        points = raw["radar/points"][s][:n]
        for sensor, channel in enumerate(RADAR_ORDER):
            devkit, xyz, _ = _devkit_multisweep_in_ref(source_nusc, rec, channel, 1, lidar_cs)
            ours = points[points[:, COL["sensor"]] == sensor]
            _assert_positions_equal(ours, xyz)
            np.testing.assert_array_equal(ours[:, COL["rcs"]], devkit[5].astype(np.float32))
            np.testing.assert_array_equal(ours[:, COL["dyn_prop"]], devkit[3])
            np.testing.assert_array_equal(ours[:, COL["invalid_state"]], devkit[14])
            checked += len(ours)
        assert (points[n:] == 0).all() if n < len(points) else True
        assert (raw["radar/points"][s][n:] == 0).all()
    assert checked > 1000


def test_velocities_rotated_into_ref_by_hand(stores, source_nusc):
    omc, raw = stores
    for s in (0, LIMIT - 1):
        token = decode_token(raw["sample/token"][s])
        rec = source_nusc.get("sample", token)
        pose, _ = _ref_pose(source_nusc, token)
        n = int(raw["radar/count"][s])
        points = raw["radar/points"][s][:n]
        for sensor, channel in enumerate(RADAR_ORDER):
            sd = source_nusc.get("sample_data", rec["data"][channel])
            cs = source_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            sweep_pose = source_nusc.get("ego_pose", sd["ego_pose_token"])
            # sensor -> ref rotation by quaternion algebra: q_ref^-1 * q_ego(t) * q_sensor
            q = Quaternion(pose["rotation"]).inverse * Quaternion(sweep_pose["rotation"]) * Quaternion(cs["rotation"])
            raw_pc = RadarPointCloud.from_file(str(Path(source_nusc.dataroot) / sd["filename"]),
                                               invalid_states=list(range(18)), dynprop_states=list(range(8)),
                                               ambig_states=list(range(5)))
            raw_pc.remove_close(1.0)
            ours = points[points[:, COL["sensor"]] == sensor]
            for vx, vy, k in ((8, 9, COL["vx_comp"]), (6, 7, COL["vx"])):
                v = np.array([q.rotate([a, b, 0.0]) for a, b in zip(raw_pc.points[vx], raw_pc.points[vy])]).reshape(-1, 3)
                np.testing.assert_allclose(ours[:, k], v[:, 0], atol=1e-4)
                np.testing.assert_allclose(ours[:, k + 1], v[:, 1], atol=1e-4)
            if channel in ("RADAR_BACK_LEFT", "RADAR_BACK_RIGHT") and len(ours):
                # a rear radar faces backwards: its frame's velocities differ from ref's (the devkit's flaw)
                assert not np.allclose(ours[:, COL["vx_comp"]], raw_pc.points[8], atol=1e-3)
        # object-motion compensation: x, y += v_comp * dt; everything else unchanged
        moved = omc["radar/points"][s][:n]
        np.testing.assert_allclose(moved[:, 0], points[:, 0] + points[:, COL["vx_comp"]] * points[:, COL["dt"]], atol=1e-4)
        np.testing.assert_allclose(moved[:, 1], points[:, 1] + points[:, COL["vy_comp"]] * points[:, COL["dt"]], atol=1e-4)
        np.testing.assert_array_equal(moved[:, 2:], points[:, 2:])
        assert np.abs(points[:, COL["dt"]]).max() < 0.1  # key frames only: within one radar period of t_ref


def test_features_are_carl1_encoding(stores):
    """The loader's features of stored points (the store holds no features) against a naive encoding."""
    omc, _ = stores
    n = int(omc["radar/count"][0])
    points = omc["radar/points"][0][:n]
    features = encode_radar_features(points)
    names = RADAR_FEATURE_NAMES
    for k in range(n):  # a naive per-point encoding as reference
        p = points[k]
        expect = [p[COL["rcs"]], p[COL["vx_comp"]], p[COL["vy_comp"]], p[COL["dt"]]]
        expect += [float(p[COL["dyn_prop"]] == v) for v in range(8)]
        expect += [float(p[COL["ambig_state"]] == v) for v in range(5)]
        expect += [float(p[COL["invalid_state"]] == v) for v in range(18)]
        expect += [float(p[COL["pdh0"]] > v) for v in range(7)]
        np.testing.assert_array_equal(features[k], np.array(expect, dtype=np.float32))
    assert names[4] == "dyn_prop=0" and names[-1] == "pdh0>6"


def _devkit_footprints_in_ref(nusc, token):
    pose, _ = _ref_pose(nusc, token)
    out = []
    for ann_token in nusc.get("sample", token)["anns"]:
        box = nusc.get_box(ann_token)
        box.translate(-np.array(pose["translation"]))
        box.rotate(Quaternion(pose["rotation"]).inverse)
        ann = nusc.get("sample_annotation", ann_token)
        out.append((ann["category_name"], int(ann["visibility_token"]), box.bottom_corners()[:2].T))
    return out


@pytest.mark.parametrize("grid", [GRID_200, GRID_256], ids=["200", "256"])
def test_masks_equal_shapely_rasterisation(stores, source_nusc, grid):
    omc, _ = stores
    cx, cy = grid.cell_centers()
    near_edge_allowed = 0
    for s in range(LIMIT):
        token = decode_token(omc["sample/token"][s])
        expect = np.zeros(grid.shape, dtype=np.uint8)
        edges = []
        for category, visibility, corners in _devkit_footprints_in_ref(source_nusc, token):
            if not category.startswith("vehicle."):
                continue
            polygon = shapely.Polygon(corners)
            inside = shapely.intersects_xy(polygon, cx, cy)  # inside or on the boundary
            expect = np.maximum(expect, np.where(inside, visibility, 0).astype(np.uint8))
            edges.append(polygon.boundary)
        stored = omc[f"bev/visibility_{grid.name}"][s]
        differ = np.argwhere(stored != expect)
        # footprints are stored as float32: only a cell centre within 1e-5 m of an edge may flip
        for i, j in differ:
            point = shapely.Point(cx[i, j], cy[i, j])
            assert min(e.distance(point) for e in edges) < 1e-5, (token, i, j)
            near_edge_allowed += 1
        np.testing.assert_array_equal(omc[f"bev/vehicle_{grid.name}"][s], (stored >= 2).astype(np.uint8))
        assert (stored > 0).sum() > 50
    assert near_edge_allowed <= 2


def test_box_centres_project_like_devkit_scaled_to_stored_size(stores, source_nusc):
    omc, _ = stores
    w, h = omc.attrs["car1"]["image_size"]
    scale = omc.attrs["car1"]["stored_image_scale"]  # exactly 5/8 (1000x563, a half row) or 1 (the files)
    S = scale_matrix(*scale)
    checked = 0
    for s in range(0, LIMIT, 3):
        token = decode_token(omc["sample/token"][s])
        rec = source_nusc.get("sample", token)
        count = int(omc["boxes/count"][s])
        centers = omc["boxes/center"][s][:count].astype(np.float64)
        K_all, cam_to_ref = omc["camera/intrinsics"][s], omc["camera/cam_to_ref"][s]
        for c, channel in enumerate(CAMERA_ORDER):
            _, boxes, K = source_nusc.get_sample_data(rec["data"][channel], box_vis_level=BoxVisibility.ANY)
            ref_to_cam = np.linalg.inv(cam_to_ref[c])
            for box in boxes:
                if box.center[2] < 1.0:
                    continue
                k = rec["anns"].index(box.token)
                theirs = S @ np.append(view_points(box.center[:, None], K, normalize=True)[:2, 0], 1.0)
                p = ref_to_cam[:3, :3] @ centers[k] + ref_to_cam[:3, 3]
                ours = K_all[c] @ p
                np.testing.assert_allclose(ours[:2] / ours[2], theirs[:2], atol=2e-3)  # float32 box centres
                checked += 1
        # the stored image is the original scaled: compare against an independent resize at that exact
        # scale (the top 896 rows: a whole number of stored rows at any M/8)
        original = cv2.imread(str(Path(source_nusc.dataroot) / source_nusc.get("sample_data", rec["data"]["CAM_FRONT"])["filename"]))
        size = int(omc["camera/jpeg_size"][s][1])
        stored = cv2.imdecode(omc["camera/jpeg"][s][1][:size], cv2.IMREAD_COLOR)
        assert stored.shape == (h, w, 3)
        rows = round(896 * scale[1])
        reference = cv2.resize(original[:896], (w, rows), interpolation=cv2.INTER_AREA)
        psnr = cv2.PSNR(np.ascontiguousarray(stored[:rows]), reference)
        assert psnr > 35, psnr
    assert checked > 50


def test_labels_and_boxes_consistent(stores, source_nusc):
    omc, _ = stores
    meta = omc.attrs["car1"]
    token = decode_token(omc["sample/token"][2])
    anns = source_nusc.get("sample", token)["anns"]
    count = int(omc["boxes/count"][2])
    assert count == len(anns)
    cats = [meta["categories"][c] for c in omc["boxes/category"][2][:count]]
    assert cats == [source_nusc.get("sample_annotation", a)["category_name"] for a in anns]
    assert (omc["boxes/category"][2][count:] == -1).all()
    assert meta["scenes"][int(omc["sample/scene"][2])]["name"] == source_nusc.get("scene", source_nusc.get("sample", token)["scene_token"])["name"]


# --------------------------------------------------------------------------- sweeps


def test_missing_sweeps_fail_names_file_and_remedies(synth_source, tmp_path):
    """A key-frame-only dataroot (the synthetic world without its sweeps/, as the real slice is)."""
    key_frames_only = _dataroot_copy(synth_source, tmp_path)
    with pytest.raises(Car1InputError) as err:
        prepare(_options(synth_source, tmp_path / "out", dataroot=key_frames_only, radar_sweeps=7))
    message = str(err.value)
    assert "sweeps/RADAR_" in message and "is missing" in message
    assert "--missing-sweeps skip" in message and "--radar-sweeps 1" in message
    assert not (tmp_path / "out" / f"{synth_source.split}.zarr").exists()  # refused before anything was written


def test_missing_sweeps_skip_records_sweeps_per_radar(synth_source, tmp_path):
    key_frames_only = _dataroot_copy(synth_source, tmp_path)
    prepare(_options(synth_source, tmp_path / "out", dataroot=key_frames_only, radar_sweeps=7, missing_sweeps="skip",
                     limit=4))
    store = open_store(tmp_path / "out" / f"{synth_source.split}.zarr")
    assert store["radar/points"].shape[1] == 5 * 7 * 125
    sweeps = store["radar/sweeps"][:]
    assert sweeps.shape == (4, 5) and (sweeps >= 1).all() and (sweeps <= 7).all()
    for s in range(4):
        n = int(store["radar/count"][s])
        used = store["radar/points"][s][:n, COL["sweep"]]
        for sensor in range(5):
            rows = store["radar/points"][s][:n][store["radar/points"][s][:n, COL["sensor"]] == sensor]
            assert set(np.unique(rows[:, COL["sweep"]]).astype(int)) <= set(range(sweeps[s, sensor]))
        assert used.max() < sweeps[s].max()


# --------------------------------------------------------------------------- resume and bad input


def _run_cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "cli", "prepare", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _assert_stores_equal(a: Path, b: Path):
    za, zb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    meta_a, meta_b = dict(za.attrs["car1"]), dict(zb.attrs["car1"])
    assert meta_a == meta_b
    for spec_name in _array_names(za):
        np.testing.assert_array_equal(za[spec_name][:], zb[spec_name][:], err_msg=spec_name)


def _array_names(group) -> list[str]:
    out = []
    for name, member in group.members(max_depth=None):
        if isinstance(member, zarr.Array):
            out.append(name)
    return sorted(out)


def test_kill_9_then_resume_equals_uninterrupted(synth_source, tmp_path):
    split = synth_source.split
    args = ["--dataroot", str(synth_source.dataroot), "--version", synth_source.version, "--split", split,
            "--radar-sweeps", "1", "--limit", "12", "--samples-per-shard", "3", "--workers", "1"]
    prepare(_options(synth_source, tmp_path / "reference", limit=12, samples_per_shard=3))  # the same, in process
    out = tmp_path / "killed"
    victim = _run_cli(*args, "--out", str(out), start_new_session=True)
    progress = progress_path(out, split)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(progress.glob("shard-*.json"))) < 1:
        time.sleep(0.05)
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    finished = len(list(progress.glob("shard-*.json")))
    assert 1 <= finished < 4, "the kill must land mid-run"
    store_name = f"{split}.zarr"
    assert not read_car1_attrs(out / store_name)["complete"]
    with pytest.raises(Car1InputError, match="incomplete"):
        open_store(out / store_name)
    resumed = _run_cli(*args, "--out", str(out))
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    _assert_stores_equal(tmp_path / "reference" / store_name, out / store_name)
    assert not progress.exists()
    # the same options on a complete store do nothing
    [again] = prepare(_options(synth_source, out, limit=12, samples_per_shard=3))
    assert again.already_complete


def _dataroot_copy(source, tmp_path: Path) -> Path:
    """Tables copied (they may get corrupted), sample files linked (some get replaced), no sweeps/."""
    root = tmp_path / "root"
    shutil.copytree(source.dataroot / source.version, root / source.version)
    os.symlink(source.dataroot / "maps", root / "maps")
    for folder in (source.dataroot / "samples").iterdir():
        (root / "samples" / folder.name).mkdir(parents=True)
        for f in folder.iterdir():
            os.symlink(f, root / "samples" / folder.name / f.name)
    return root


def _sample_file(nusc, scene_name: str, sample_index: int, channel: str) -> str:
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    token = scene["first_sample_token"]
    for _ in range(sample_index):
        token = nusc.get("sample", token)["next"]
    return token, nusc.get("sample_data", nusc.get("sample", token)["data"][channel])["filename"]


@pytest.mark.parametrize("damage", ["missing_jpeg", "truncated_jpeg", "truncated_pcd"])
def test_bad_sample_file_fail_then_skip(synth_source, synth_nusc, tmp_path, damage):
    root = _dataroot_copy(synth_source, tmp_path)
    channel = "RADAR_FRONT_LEFT" if damage == "truncated_pcd" else "CAM_BACK"
    token, rel = _sample_file(synth_nusc, synth_source.scenes[0], 5, channel)  # store row 5
    target = root / rel
    blob = target.read_bytes()
    target.unlink()
    if damage == "truncated_jpeg":
        target.write_bytes(blob[: len(blob) // 3])
    elif damage == "truncated_pcd":
        target.write_bytes(blob[: blob.index(b"DATA binary") + 12 + 43 * 3])
    out, split = tmp_path / "out", synth_source.split
    opts = _options(synth_source, out, dataroot=root, samples_per_shard=4)
    with pytest.raises(Car1InputError) as err:
        prepare(opts)
    assert f"sample {token}" in str(err.value) and Path(rel).name in str(err.value)
    assert "resumable" in str(err.value)
    assert not read_car1_attrs(out / f"{split}.zarr")["complete"]
    # the first shard (samples 0-3) finished and stays; skip finishes the rest
    assert (progress_path(out, split) / "shard-000000.json").exists()
    [summary] = prepare(PrepareOptions(**{**opts.__dict__, "on_error": "skip"}))
    assert summary.samples == LIMIT - 1 and [s["token"] for s in summary.skipped] == [token]
    store = open_store(out / f"{split}.zarr")
    meta = store.attrs["car1"]
    assert meta["num_valid"] == LIMIT - 1 and meta["skipped"][0]["token"] == token
    assert store["sample/valid"][:].tolist() == [1] * 5 + [0] + [1] * (LIMIT - 6)
    assert decode_token(store["sample/token"][5]) == token


def test_bad_input_cli_one_line_exit_2(synth_source, tmp_path):
    root, version, split = _dataroot_copy(synth_source, tmp_path), synth_source.version, synth_source.split
    (root / version / "sample_annotation.json").write_text('[{"token": ')
    p = _run_cli("--dataroot", str(root), "--version", version, "--split", split, "--out", str(tmp_path / "o"))
    p.wait(timeout=120)
    err = p.stderr.read()
    assert p.returncode == 2 and "sample_annotation.json: not valid JSON" in err and "Traceback" not in err
    p = _run_cli("--dataroot", str(synth_source.dataroot), "--version", version, "--split", split, "--out",
                 str(tmp_path / "o"), "--on-error", "maybe")
    p.wait(timeout=120)
    assert p.returncode == 2 and "--on-error maybe" in p.stderr.read()


def test_other_options_against_existing_store_refused(synth_source, tmp_path):
    store_name = f"{synth_source.split}.zarr"
    prepare(_options(synth_source, tmp_path, limit=2))
    with pytest.raises(Car1InputError, match=r"prepared with other options \(jpeg_quality: 95 there, 80 now\).*--overwrite"):
        prepare(_options(synth_source, tmp_path, limit=2, jpeg_quality=80))
    [summary] = prepare(_options(synth_source, tmp_path, limit=2, jpeg_quality=80, overwrite=True))
    assert summary.samples == 2 and read_car1_attrs(tmp_path / store_name)["options"]["jpeg_quality"] == 80
    (tmp_path / "junk" / store_name).mkdir(parents=True)
    with pytest.raises(Car1InputError, match=f"{store_name} exists and is not a car1 store"):
        prepare(_options(synth_source, tmp_path / "junk", limit=2))


def test_parallel_workers_equal_single_worker(synth_source, tmp_path):
    store_name = f"{synth_source.split}.zarr"
    prepare(_options(synth_source, tmp_path / "one", limit=6, samples_per_shard=2))
    prepare(_options(synth_source, tmp_path / "two", limit=6, samples_per_shard=2, workers=2))
    _assert_stores_equal(tmp_path / "one" / store_name, tmp_path / "two" / store_name)


# --------------------------------------------------------------------------- a synthetic world with sweeps


@pytest.fixture(scope="module")
def synth_stores(synth_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth-prepared")
    base = dict(dataroot=str(synth_world.dataroot), version=synth_world.version, split="val", radar_sweeps=7,
                workers=1, progress=False)
    prepare(PrepareOptions(out=str(out / "raw"), object_motion_compensation=False, **base))
    prepare(PrepareOptions(out=str(out / "omc"), **base))
    return open_store(out / "raw" / "val.zarr"), open_store(out / "omc" / "val.zarr")


def test_seven_sweeps_equal_devkit_multisweep_with_rotated_velocities(synth_stores, synth_nusc, devkit_filters_disabled):
    raw, omc = synth_stores
    assert raw["radar/points"].shape[1] == 5 * 7 * 125
    sweeps = raw["radar/sweeps"][:]
    assert sweeps.max() == 7 and sweeps.min() >= 1  # full histories except near the scene start
    checked = older = 0
    for s in range(raw["sample/token"].shape[0]):
        token = decode_token(raw["sample/token"][s])
        rec = synth_nusc.get("sample", token)
        pose, lidar_cs = _ref_pose(synth_nusc, token)
        n = int(raw["radar/count"][s])
        points = raw["radar/points"][s][:n]
        for sensor, channel in enumerate(RADAR_ORDER):
            _, xyz, times = _devkit_multisweep_in_ref(synth_nusc, rec, channel, 7, lidar_cs)
            ours = points[points[:, COL["sensor"]] == sensor]
            _assert_positions_equal(ours, xyz)
            np.testing.assert_allclose(ours[:, COL["dt"]], times, atol=1e-6)
            # velocities: rotated by each sweep's own sensor -> ref rotation (quaternion algebra)
            sd = synth_nusc.get("sample_data", rec["data"][channel])
            for k in range(int(sweeps[s, sensor])):
                cs = synth_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                sweep_pose = synth_nusc.get("ego_pose", sd["ego_pose_token"])
                q = Quaternion(pose["rotation"]).inverse * Quaternion(sweep_pose["rotation"]) * Quaternion(cs["rotation"])
                mine = ours[ours[:, COL["sweep"]] == k]
                file_pc = RadarPointCloud.from_file(str(Path(synth_nusc.dataroot) / sd["filename"]))
                file_pc.remove_close(1.0)
                v = np.array([q.rotate([a, b, 0.0]) for a, b in zip(file_pc.points[8], file_pc.points[9])]).reshape(-1, 3)
                np.testing.assert_allclose(mine[:, COL["vx_comp"]], v[:, 0], atol=1e-4)
                np.testing.assert_allclose(mine[:, COL["vy_comp"]], v[:, 1], atol=1e-4)
                older += int(k > 0) * len(mine)
                if sd["prev"]:
                    sd = synth_nusc.get("sample_data", sd["prev"])
            checked += len(ours)
        moved = omc["radar/points"][s][:n]
        np.testing.assert_allclose(moved[:, :2], points[:, :2] + points[:, 4:6] * points[:, COL["dt"], None], atol=1e-4)
    assert checked > 1000 and older > checked / 2


def test_vehicle_categories_option(synth_source, tmp_path):
    [summary] = prepare(_options(synth_source, tmp_path, limit=2, vehicle_categories=("vehicle.car",)))
    store = open_store(tmp_path / f"{synth_source.split}.zarr")
    meta = store.attrs["car1"]
    assert meta["vehicle_categories"] == ["vehicle.car"]
    cars = [meta["categories"].index("vehicle.car")]
    for s in range(2):
        count = int(store["boxes/count"][s])
        from car1_data.labels import rasterise_vehicle_labels

        footprints = store["boxes/footprint"][s][:count]
        is_car = np.isin(store["boxes/category"][s][:count], cars)
        vis, _ = rasterise_vehicle_labels(footprints, store["boxes/visibility"][s][:count], is_car, GRID_200)
        np.testing.assert_array_equal(store["bev/visibility_200"][s], vis)
    with pytest.raises(Car1InputError, match="--vehicle-categories: vehicle.spaceship not in"):
        prepare(_options(synth_source, tmp_path / "x", limit=2, vehicle_categories=("vehicle.spaceship",)))


def test_radar_time_base_radar_measures_dt_from_each_radars_key_sweep(synth_source, tmp_path):
    """--radar-time-base radar (the CaR1 authors'): dt = t_key - t_sweep against the point's own
    radar's key sweep and the compensation over that dt; lidar (the default): t_ref - t_sweep.
    Both against the timestamps read straight from sample_data.json; the points are the same
    returns, moved by v_comp times the difference of the two dts. The default's content options
    (and so older stores' hash) do not mention the option."""
    default = _options(synth_source, tmp_path / "lidar", radar_sweeps=3, limit=3)
    assert "radar_time_base" not in default.content_options()
    prepare(default)
    prepare(_options(synth_source, tmp_path / "radar", radar_sweeps=3, limit=3, radar_time_base="radar"))
    lidar = open_store(tmp_path / "lidar" / f"{synth_source.split}.zarr")
    radar = open_store(tmp_path / "radar" / f"{synth_source.split}.zarr")
    assert (lidar.attrs["car1"]["radar"]["time_base"], radar.attrs["car1"]["radar"]["time_base"]) == ("lidar", "radar")
    assert radar.attrs["car1"]["options"]["radar_time_base"] == "radar"
    with pytest.raises(Car1InputError, match="--radar-time-base sensor"):
        _options(synth_source, tmp_path / "x", radar_time_base="sensor").validate()

    records = json.loads((synth_source.dataroot / synth_source.version / "sample_data.json").read_text())
    by_token = {r["token"]: r for r in records}
    key = {(r["sample_token"], r["filename"].split("/")[1]): r for r in records if r["is_key_frame"]}
    checked = 0
    for s in range(3):
        token = decode_token(lidar["sample/token"][s])
        t_ref = key[token, "LIDAR_TOP"]["timestamp"]
        n = int(lidar["radar/count"][s])
        a, b = lidar["radar/points"][s][:n], radar["radar/points"][s][:n]
        assert int(radar["radar/count"][s]) == n
        for sensor, channel in enumerate(RADAR_ORDER):
            chain = [key[token, channel]]
            while len(chain) < 3 and chain[-1]["prev"]:
                chain.append(by_token[chain[-1]["prev"]])
            for j, record in enumerate(chain):
                rows = (a[:, COL["sensor"]] == sensor) & (a[:, COL["sweep"]] == j)
                np.testing.assert_allclose(a[rows, COL["dt"]], (t_ref - record["timestamp"]) * 1e-6, atol=1e-6)
                np.testing.assert_allclose(b[rows, COL["dt"]], (chain[0]["timestamp"] - record["timestamp"]) * 1e-6, atol=1e-6)
                checked += int(rows.sum())
        shift = b[:, COL["dt"]] - a[:, COL["dt"]]
        np.testing.assert_allclose(b[:, 0], a[:, 0] + a[:, COL["vx_comp"]] * shift, atol=1e-4)
        np.testing.assert_allclose(b[:, 1], a[:, 1] + a[:, COL["vy_comp"]] * shift, atol=1e-4)
        others = [k for k in range(len(RADAR_POINT_COLUMNS)) if k not in (0, 1, COL["dt"])]
        np.testing.assert_array_equal(b[:, others], a[:, others])
        assert (b[:, COL["dt"]] >= 0).all() and (b[a[:, COL["sweep"]] == 0, COL["dt"]] == 0).all()
    assert checked > 500
