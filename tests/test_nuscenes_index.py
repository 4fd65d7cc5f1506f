"""The plain-data index (car1 reads the tables itself) against nuscenes-devkit: the whole index
field by field against the one built through the devkit, and single fields against the devkit's
own geometry (get_box, get_sample_data, pyquaternion), on the real slice and the synthetic world."""
from __future__ import annotations

import json
import os
import pickle
import pickletools
import shutil
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from car1_data.boxes import box_corners
from car1_data.conventions import CAMERA_ORDER, RADAR_ORDER, compose, invert, transform_points
from car1_data.errors import Car1InputError
from car1_data.nuscenes.index import NUSCENES_TABLES, build_index, check_dataroot
from car1_data.nuscenes import tables as nuscenes_tables
from car1_data.nuscenes.tables import NO_ROW, TokenRows, bytes_column, load_tables, official_splits
from tests.conftest import HAS_DEVKIT, REAL_VERSION, requires_devkit

if HAS_DEVKIT:  # the reference; without it the tests that use it skip (NO_DEVKIT)
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points
from tests.devkit_index import devkit_index, devkit_splits, index_differences


@pytest.fixture(scope="module")
def source_index(source):
    return build_index(source.dataroot, source.version, source.split, radar_sweeps=7)


def test_index_covers_the_split_in_time_order(source, source_index):
    index = source_index
    assert len(index) == sum(source.samples_per_scene)
    assert [s.name for s in index.scenes] == list(source.scenes)
    per_scene = {}
    for s in index.samples:
        per_scene.setdefault(s.scene_name, []).append(s.timestamp)
    assert [len(per_scene[name]) for name in source.scenes] == list(source.samples_per_scene)
    for stamps in per_scene.values():
        assert stamps == sorted(stamps)
    # mini_val (the real slice) / val (the synthetic world) holds only the last scene
    last = build_index(source.dataroot, source.version, source.last_scene_split)
    assert {s.scene_name for s in last.samples} == {source.scenes[-1]} and len(last) == source.samples_per_scene[-1]


def test_index_is_plain_data(synth_source):
    sample = build_index(synth_source.dataroot, synth_source.version, synth_source.split).samples[0]
    allowed = (str, int, float, bool, np.ndarray, tuple, type(None))

    def walk(obj):
        if hasattr(obj, "__dataclass_fields__"):
            for name in obj.__dataclass_fields__:
                walk(getattr(obj, name))
        elif isinstance(obj, tuple):
            for item in obj:
                walk(item)
        else:
            assert isinstance(obj, allowed), type(obj)
            if isinstance(obj, np.ndarray):
                assert obj.dtype != object

    walk(sample)
    # the pickle a worker receives references no devkit module
    strings = [arg for op, arg, _ in pickletools.genops(pickle.dumps(sample)) if isinstance(arg, str)]
    modules = {m for m in strings if m.startswith(("nuscenes", "pyquaternion"))}
    assert not modules, modules


def test_a_span_of_the_index_is_its_samples_and_pickles_only_them(source_index):
    """What prepare sends a worker for a shard: SampleColumns.span, unpickled, gives the same
    SampleInfo field by field as the whole index at those positions."""
    samples, n = source_index.samples, len(source_index)
    # the real slice's 81 samples: (0, 32), (32, 64), (64, 96), (40, 41), (5, 5)
    for start, stop in ((0, 2 * n // 5), (2 * n // 5, 4 * n // 5), (4 * n // 5, n + 15), (n // 2, n // 2 + 1), (5, 5)):
        span = pickle.loads(pickle.dumps(samples.span(start, stop)))
        assert len(span) == len(range(n)[start:stop])
        assert not index_differences(span, tuple(samples[start:stop]))
    assert len(pickle.dumps(samples.span(0, n // 10))) < len(pickle.dumps(samples)) / 5


def test_ref_is_lidar_key_frame_ego_pose(source_index, source_nusc):
    for sample in source_index.samples[::10]:
        lidar = source_nusc.get("sample_data", source_nusc.get("sample", sample.token)["data"]["LIDAR_TOP"])
        pose = source_nusc.get("ego_pose", lidar["ego_pose_token"])
        assert sample.timestamp == lidar["timestamp"]
        np.testing.assert_allclose(sample.ego_to_global[:3, 3], pose["translation"])
        np.testing.assert_allclose(sample.ego_to_global[:3, :3], Quaternion(pose["rotation"]).rotation_matrix, atol=1e-12)


def test_boxes_equal_devkit_get_box_moved_into_ref(source, source_index, source_nusc):
    n = 0
    for sample in source_index.samples:
        rec = source_nusc.get("sample", sample.token)
        pose = source_nusc.get("ego_pose", source_nusc.get("sample_data", rec["data"]["LIDAR_TOP"])["ego_pose_token"])
        anns = sample.annotations
        assert list(anns.token) == rec["anns"]
        for k, token in enumerate(anns.token):
            box = source_nusc.get_box(token)
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            np.testing.assert_allclose(anns.center[k], box.center, atol=1e-9)
            np.testing.assert_allclose(anns.size[k], box.wlh)
            np.testing.assert_allclose(anns.rotation[k], box.rotation_matrix, atol=1e-12)
            # yaw = heading of the box's forward axis in the ref xy plane
            forward = box.orientation.rotate([1.0, 0.0, 0.0])
            assert abs(np.angle(np.exp(1j * (anns.yaw[k] - np.arctan2(forward[1], forward[0]))))) < 1e-9
            np.testing.assert_allclose(box_corners(anns.center[k], anns.size[k], anns.rotation[k])[0], box.corners().T, atol=1e-9)
            ann = source_nusc.get("sample_annotation", token)
            assert anns.category[k] == ann["category_name"]
            assert anns.visibility[k] == int(ann["visibility_token"])
            assert anns.num_lidar_pts[k] == ann["num_lidar_pts"] and anns.num_radar_pts[k] == ann["num_radar_pts"]
            n += 1
    assert n == source.annotations


def test_boxes_project_into_the_images_where_devkit_puts_them(source_index, source_nusc):
    """Our K and cam_to_ref against the devkit's own camera chain (get_sample_data + view_points),
    on about 20 samples."""
    worst, checked = 0.0, 0
    for sample in source_index.samples[::max(1, len(source_index) // 20)]:
        rec = source_nusc.get("sample", sample.token)
        for cam in sample.cameras:
            _, dev_boxes, K = source_nusc.get_sample_data(rec["data"][cam.channel], box_vis_level=BoxVisibility.ANY)
            np.testing.assert_allclose(cam.intrinsics, K)
            ref_to_cam = invert(cam.cam_to_ref)
            anns = sample.annotations
            for box in dev_boxes:
                k = list(anns.token).index(box.token)
                theirs = view_points(box.corners(), K, normalize=True)[:2].T
                corners_cam = transform_points(ref_to_cam, box_corners(anns.center[k], anns.size[k], anns.rotation[k])[0])
                assert (corners_cam[:, 2] > 0).any()
                ours = view_points(corners_cam.T, cam.intrinsics, normalize=True)[:2].T
                ours_by_hand = (corners_cam @ cam.intrinsics.T)[:, :2] / (corners_cam @ cam.intrinsics.T)[:, 2:3]
                np.testing.assert_allclose(ours, ours_by_hand, rtol=1e-12, atol=1e-9)
                front = corners_cam[:, 2] > 0.1
                worst = max(worst, float(np.abs(ours[front] - theirs[front]).max()))
                checked += 1
    assert checked > 500
    assert worst < 0.5, f"worst corner disagreement {worst:.3f} px"


def test_camera_uses_its_own_ego_pose(source_index, source_nusc):
    sample = source_index.samples[5]
    rec = source_nusc.get("sample", sample.token)
    for cam in sample.cameras:
        sd = source_nusc.get("sample_data", rec["data"][cam.channel])
        assert cam.timestamp == sd["timestamp"] and cam.timestamp != sample.timestamp
        assert cam.path.endswith(sd["filename"]) and cam.width == 1600 and cam.height == 900
    assert tuple(c.channel for c in sample.cameras) == CAMERA_ORDER


def test_radar_sweep_chains(source_index, source_nusc):
    first_of_scene = {}
    for sample in source_index.samples:
        first_of_scene.setdefault(sample.scene_name, sample)
        assert tuple(chain[0].channel for chain in sample.radars) == RADAR_ORDER
        rec = source_nusc.get("sample", sample.token)
        for chain in sample.radars:
            assert 1 <= len(chain) <= 7
            assert chain[0].is_key_frame and chain[0].path.endswith(
                source_nusc.get("sample_data", rec["data"][chain[0].channel])["filename"])
            stamps = [s.timestamp for s in chain]
            assert stamps == sorted(stamps, reverse=True)
            for sweep in chain:
                assert sweep.dt == pytest.approx((sample.timestamp - sweep.timestamp) * 1e-6, abs=1e-12)
            # a chain stops short only at the scene start
            if len(chain) < 7:
                last = source_nusc.get("sample_data", source_nusc.get("sample", sample.token)["data"][chain[0].channel])
                for _ in range(len(chain) - 1):
                    last = source_nusc.get("sample_data", last["prev"])
                assert last["prev"] == ""
    # dt can be negative (a radar key frame newer than LIDAR_TOP) and spans ~6 periods
    dts = np.array([sw.dt for s in source_index.samples for c in s.radars for sw in c])
    assert dts.min() < 0 < dts.max() and 0.3 < dts.max() < 0.7


def test_radar_sensor_to_ref_matches_devkit_multisweep_chain(source_index, source_nusc):
    """sensor_to_ref per sweep = the devkit's from_file_multisweep chain with the ref sensor
    replaced by the ego frame at t_ref."""
    sample = source_index.samples[len(source_index) // 4]  # the real slice: its 21st sample
    rec = source_nusc.get("sample", sample.token)
    lidar = source_nusc.get("sample_data", rec["data"]["LIDAR_TOP"])
    ref_pose = source_nusc.get("ego_pose", lidar["ego_pose_token"])
    car_from_global = Box([0, 0, 0], [1, 1, 1], Quaternion(ref_pose["rotation"]))
    for chain in sample.radars:
        for sweep in chain:
            sd = source_nusc.get("sample_data", rec["data"][chain[0].channel])
            while sd["timestamp"] != sweep.timestamp:
                sd = source_nusc.get("sample_data", sd["prev"])
            cs = source_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = source_nusc.get("ego_pose", sd["ego_pose_token"])
            p = np.array([[10.0, -3.0, 0.5]])
            # sensor -> ego(t) -> global -> ref, with pyquaternion as the independent path
            q = Quaternion(cs["rotation"]).rotate(p[0]) + cs["translation"]
            q = Quaternion(pose["rotation"]).rotate(q) + pose["translation"]
            q = Quaternion(ref_pose["rotation"]).inverse.rotate(q - np.array(ref_pose["translation"]))
            np.testing.assert_allclose(transform_points(sweep.sensor_to_ref, p)[0], q, atol=1e-8)
    del car_from_global


def test_limit_and_custom_splits(synth_source, tmp_path):
    first, last = synth_source.scenes
    idx = build_index(synth_source.dataroot, synth_source.version, synth_source.split, limit=3)
    assert len(idx) == 3
    root = _copy_tables(synth_source, tmp_path)
    version = synth_source.version
    (root / version / "splits.json").write_text(json.dumps({"mine": [first], "val": [last]}))
    mine = build_index(root, version, "mine")
    assert {s.scene_name for s in mine.samples} == {first} and len(mine) == synth_source.samples_per_scene[0]
    (root / version / "splits.json").write_text(json.dumps({"mine": [first], "train": [last]}))
    train = build_index(root, version, "train")  # a custom split overrides the official one
    assert {s.scene_name for s in train.samples} == {last}
    (root / version / "splits.json").write_text(json.dumps({"typo": ["scene-9999"]}))
    with pytest.raises(Car1InputError, match="names scenes not in"):
        build_index(root, version, "typo")


def _copy_tables(source, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(source.dataroot / source.version, root / source.version)
    shutil.copytree(source.dataroot / "maps", root / "maps")
    return root


def test_bad_input_errors_name_the_problem(synth_source, tmp_path):
    dataroot, version = synth_source.dataroot, synth_source.version
    with pytest.raises(Car1InputError, match=r"--dataroot .*nowhere: folder not found"):
        check_dataroot(tmp_path / "nowhere", version)
    with pytest.raises(Car1InputError, match=rf"--version v1.0-test: folder .* not found; versions found there: {version}"):
        check_dataroot(dataroot, "v1.0-test")
    with pytest.raises(Car1InputError, match="--split nonsense: no such split; choose one of: all, mini_train"):
        build_index(dataroot, version, "nonsense")
    with pytest.raises(Car1InputError, match="--split test: none of its 150 scenes"):
        build_index(dataroot, version, "test")
    root = _copy_tables(synth_source, tmp_path)
    (root / version / "visibility.json").unlink()
    with pytest.raises(Car1InputError, match=r"table .*visibility.json is missing"):
        check_dataroot(root, version)
    assert len(NUSCENES_TABLES) == 13


# --------------------------------------------------------------------------- the whole index against the devkit's


def _assert_equals_devkit(root, version, nusc, split, radar_sweeps=7, limit=None, tables=None):
    mine = build_index(root, version, split, radar_sweeps=radar_sweeps, limit=limit, tables=tables)
    reference = devkit_index(nusc, [s.name for s in mine.scenes], split, radar_sweeps=radar_sweeps, limit=limit)
    assert [s.name for s in mine.scenes] == [s["name"] for s in nusc.scene if s["name"] in {x.name for x in mine.scenes}]
    differences = index_differences(mine, reference)
    assert not differences, differences[:10]
    return mine


def test_index_equals_devkit_field_by_field_on_the_real_slice(real_dataroot, real_nusc):
    """Every field of every sample, arrays compared exactly (bit for bit), for the splits,
    sweep counts and limits prepare uses; the slice is key-frame only (no sweep files), and
    chains still follow the sweep records."""
    tables = load_tables(real_dataroot, REAL_VERSION)
    for split, sweeps, limit in (("val", 7, None), ("mini_val", 1, None), ("all", 3, 5)):
        index = _assert_equals_devkit(real_dataroot, REAL_VERSION, real_nusc, split, sweeps, limit, tables)
        assert len(index) == {"val": 81, "mini_val": 41, "all": 5}[split]
    assert sum(len(s.annotations) for s in build_index(real_dataroot, REAL_VERSION, "val", tables=tables).samples) == 5049


def test_index_equals_devkit_field_by_field_on_the_synthetic_world(synth_world, synth_nusc):
    """The synthetic world: a moving ego (every sensor through its own pose), 13 Hz radar
    sweeps (7-sweep chains cut at the scene start) and its splits.json splits."""
    for split in ("train", "val", "all"):
        index = _assert_equals_devkit(synth_world.dataroot, synth_world.version, synth_nusc, split)
        chains = [len(c) for s in index.samples for c in s.radars]
        assert max(chains) == 7 and min(chains) == 1
    poses = np.array([s.ego_to_global[:3, 3] for s in index.samples])
    assert np.ptp(poses[:, 0]) + np.ptp(poses[:, 1]) > 10.0  # the ego moves


@requires_devkit
def test_tables_read_in_small_pieces_equal_the_devkit(source, tmp_path, monkeypatch):
    """The tables decoded a few hundred bytes at a time (pieces cut between records, in place)
    give the index the devkit gives, also where a string holds the '},' a cut looks for."""
    from nuscenes.nuscenes import NuScenes

    root, version = _copy_tables(source, tmp_path), source.version
    scenes = json.loads((root / version / "scene.json").read_text())
    scenes[0]["description"] = 'a "},{" and a }, { inside a string'
    (root / version / "scene.json").write_text(json.dumps(scenes, indent=2))
    monkeypatch.setattr(nuscenes_tables, "CHUNK_BYTES", 997)
    index = _assert_equals_devkit(root, version, NuScenes(version=version, dataroot=str(root), verbose=False), source.split)
    assert index.samples[0].scene_description == scenes[0]["description"] and len(index) == sum(source.samples_per_scene)


@pytest.mark.parametrize("chunk_bytes", [997, None])
def test_table_read_progress_counts_every_byte_of_the_13_files(synth_source, monkeypatch, chunk_bytes):
    """load_tables' progress: many small reports (pieces of 997 bytes) or a few, summing to the
    13 files' sizes (os.stat by hand) and never past them, and the tables read are the same."""
    if chunk_bytes:
        monkeypatch.setattr(nuscenes_tables, "CHUNK_BYTES", chunk_bytes)
    folder = Path(synth_source.dataroot) / synth_source.version
    by_hand = sum(os.stat(folder / f"{table}.json").st_size for table in nuscenes_tables.NUSCENES_TABLES)
    reports: list[int] = []
    tables = load_tables(synth_source.dataroot, synth_source.version, progress=reports.append)
    assert nuscenes_tables.table_bytes(synth_source.dataroot, synth_source.version) == by_hand
    assert sum(reports) == by_hand and min(reports) >= 0
    if chunk_bytes:
        assert len(reports) > by_hand // 997 // 2  # reported as it reads, not once per file
    plain = load_tables(synth_source.dataroot, synth_source.version)
    assert np.array_equal(tables.sample_token, plain.sample_token) and np.array_equal(tables.scene_name, plain.scene_name)


@pytest.mark.parametrize("hash_collides", [False, True])
def test_token_rows_equal_a_dict_last_record_wins(monkeypatch, hash_collides):
    """Token joins against a dict of the same tokens (the devkit's token map: the last record
    of a token wins), with repeated, unequal-width and non-ASCII tokens; hash_collides forces
    the exact join on the tokens themselves (every token one hash)."""
    if hash_collides:
        monkeypatch.setattr(nuscenes_tables, "_token_hash", lambda keys: np.zeros(len(keys), dtype=np.uint64))
    rng = np.random.default_rng(0)
    table = [f"{v:032x}" for v in rng.integers(0, 2**62, 300)] + ["short", "ümlaut-token", "a" * 40]
    table += [table[k] for k in (3, 17, 17, 301)]  # repeated: the last row of each wins
    queries = [table[k] for k in rng.integers(0, len(table), 500)] + ["", "short", table[17]]
    for tokens in (table, list(dict.fromkeys(table))):  # with repeats (always the exact join) and without
        row_of = dict(zip(tokens, range(len(tokens))))
        rows = TokenRows(bytes_column(tokens)).rows(bytes_column(queries), "q", allow_empty=True)
        assert rows.tolist() == [row_of.get(q, NO_ROW) for q in queries]
    with pytest.raises(Car1InputError, match=r"q of record 1 is 'f{32}', which is not in its table"):
        TokenRows(bytes_column(table)).rows(bytes_column([table[0], "f" * 32]), "q")
    with pytest.raises(Car1InputError, match=r"q of record 0 is ''"):
        TokenRows(bytes_column(table)).rows(bytes_column(["", table[0]]), "q")


@requires_devkit
def test_official_splits_are_the_devkits():
    assert official_splits() == devkit_splits()


def test_official_splits_are_complete_and_disjoint():
    splits = official_splits()
    assert not set(splits["train"]) & set(splits["val"]) and not set(splits["val"]) & set(splits["test"])
    assert set(splits["mini_val"]) <= set(splits["val"]) and len(set(splits["train"]) | set(splits["val"])) == 850
    assert {k: len(v) for k, v in splits.items()} == {
        "train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2, "train_detect": 350, "train_track": 350}


def _edit_table(folder, table, edit):
    path = folder / f"{table}.json"
    path.write_text(edit(path.read_text()))
    return path


@pytest.mark.parametrize("damage", ["missing", "truncated", "broken_reference", "missing_field", "not_a_list"])
def test_bad_tables_give_one_line_naming_the_file(synth_source, tmp_path, damage):
    root = _copy_tables(synth_source, tmp_path)
    tables = root / synth_source.version
    if damage == "missing":
        (tables / "ego_pose.json").unlink()
        match = r"table .*ego_pose.json is missing"
    elif damage == "truncated":
        _edit_table(tables, "sample_annotation", lambda text: text[: len(text) // 2])
        match = r".*sample_annotation.json: not valid JSON \(.*truncated.*\); re-extract the file"
    elif damage == "broken_reference":
        records = json.loads((tables / "sample_data.json").read_text())
        records[7]["ego_pose_token"] = "f" * 32
        (tables / "sample_data.json").write_text(json.dumps(records))
        match = r"sample_data.json: ego_pose_token of record 7 is 'f{32}', which is not in its table"
    elif damage == "missing_field":
        records = json.loads((tables / "instance.json").read_text())
        del records[3]["category_token"]
        (tables / "instance.json").write_text(json.dumps(records))
        match = r"instance.json: not a nuScenes instance table \(Object missing required field `category_token` - at `\$\[3\]`\)"
    else:
        _edit_table(tables, "scene", lambda text: "{}")
        match = r"scene.json: not a nuScenes scene table"
    with pytest.raises(Car1InputError, match=match) as err:
        build_index(root, synth_source.version, synth_source.split)
    assert "\n" not in str(err.value)


def test_bad_table_on_the_command_line_exit_2(synth_source, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = _copy_tables(synth_source, tmp_path)
    _edit_table(root / synth_source.version, "sample", lambda text: text[:-10])
    run = subprocess.run([sys.executable, "-m", "cli", "inspect", "--dataroot", str(root), "--version", synth_source.version],
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert run.returncode == 2 and len(lines) == 1 and "sample.json: not valid JSON" in lines[0], run.stderr
