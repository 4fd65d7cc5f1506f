"""``car1 prepare`` against a straightforward nuscenes-devkit implementation of the same
outputs, one worker each, on the same samples in one run, at several sizes: the time per
sample (the slope of a line fitted to end-to-end CPU time against samples) apart from the fixed
cost (its intercept: tables or devkit opened, index, store created, finalised); car1's slope
against its own ``prepare_sample`` (image work included) measured inside the same runs; and
bytes on disk per sample against the dataroot's.

The baseline (``devkit_prepare``) is what one writes with the devkit at hand:
``RadarPointCloud.from_file_multisweep`` per radar (filters disabled) moved from LIDAR_TOP into
ref, velocities rotated by hand; ``nusc.get_box`` moved into ref; full-size JPEG decode +
``cv2.resize`` + encode; labels by testing cell centres in each vehicle footprint's bounding
box with matplotlib's point-in-polygon. It writes the same arrays, whole shards at a time
through zarr-python.

Run: ``.venv/bin/python -m bench.bench_prepare [--json out.json] [--before earlier.json]``;
results go to docs/benchmarks.md (``--before``: a table of an earlier run, e.g. of another
commit, printed beside this one's).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bench.report import machine_line, write_section
from car1_data.conventions import (
    CAMERA_ORDER,
    MIN_TARGET_VISIBILITY,
    RADAR_ORDER,
    RADAR_POINT_COLUMNS,
    VEHICLE_CATEGORY_PREFIX,
    radar_capacity,
)
from car1_data.store.prepare import PrepareOptions, directory_bytes, prepare
from car1_data.store.layout import GRIDS_STORED, create_store, encode_token, store_arrays

REPO = Path(__file__).resolve().parents[1]
REAL_DATAROOT = (REPO / ".." / "shared" / "nuscenes-real").resolve()
REAL_VERSION = "v1.0-mini"
# whole shards of 32 at every size, so a shard's own costs count per sample as they do at scale
REAL_SIZES = (32, 64)  # samples of the real slice's val split (key frames only; 81 there)
SYNTH_SIZES = (32, 64)  # samples of the synthetic world (4 scenes x 16 key frames, 7 sweeps)
SYNTH_SWEEPS = 7
REPEATS, DEVKIT_REPEATS = 3, 2  # tries of each size; the fastest counts (the machine is shared)
IMAGE_SIZE = (1000, 562)  # the baseline's resize: 0.625 of 1600x900, rounded
IMAGE_FORMATS = ("original", "jpeg")
JPEG_QUALITY = 95
SHARD = 32
# devkit radar matrix rows (file field order) -> car1 point columns
DEVKIT_FIELDS = ("x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp", "is_quality_valid",
                 "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0", "vx_rms", "vy_rms")


# --------------------------------------------------------------------------- the devkit baseline


def _transform(rotation, translation) -> np.ndarray:
    from pyquaternion import Quaternion

    T = np.eye(4)
    T[:3, :3] = Quaternion(rotation).rotation_matrix
    T[:3, 3] = translation
    return T


def devkit_sample(nusc, sample: dict, sweeps: int, categories: list[str], scenes: list[str], caps: dict) -> dict:
    from matplotlib.path import Path as PolygonPath
    from nuscenes.utils.data_classes import RadarPointCloud
    from pyquaternion import Quaternion

    row = {}
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    lidar_cs = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", lidar["ego_pose_token"])
    ego_to_global = _transform(ego["rotation"], ego["translation"])
    global_to_ego = np.linalg.inv(ego_to_global)
    row["sample/token"] = encode_token(sample["token"])
    row["sample/timestamp"] = lidar["timestamp"]
    row["sample/scene"] = scenes.index(nusc.get("scene", sample["scene_token"])["name"])
    row["sample/ego_to_global"] = ego_to_global
    row["sample/valid"] = 1

    jpeg = np.zeros((6, caps["jpeg"]), np.uint8)
    sizes, intr, cam_to_ref, stamps = [], [], [], []
    sx, sy = IMAGE_SIZE[0] / 1600, IMAGE_SIZE[1] / 900
    S = np.array([[sx, 0, (sx - 1) / 2], [0, sy, (sy - 1) / 2], [0, 0, 1]])
    for k, channel in enumerate(CAMERA_ORDER):
        sd = nusc.get("sample_data", sample["data"][channel])
        image = cv2.imread(os.path.join(nusc.dataroot, sd["filename"]), cv2.IMREAD_COLOR)
        image = cv2.resize(image, IMAGE_SIZE, interpolation=cv2.INTER_AREA)
        blob = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].ravel()
        jpeg[k, : len(blob)] = blob
        sizes.append(len(blob))
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cam_ego = nusc.get("ego_pose", sd["ego_pose_token"])
        intr.append(S @ np.array(cs["camera_intrinsic"]))
        cam_to_ref.append(global_to_ego @ _transform(cam_ego["rotation"], cam_ego["translation"])
                          @ _transform(cs["rotation"], cs["translation"]))
        stamps.append(sd["timestamp"])
    row.update({"camera/jpeg": jpeg, "camera/jpeg_size": sizes, "camera/image_size": [IMAGE_SIZE] * 6,
                "camera/intrinsics": np.stack(intr), "camera/cam_to_ref": np.stack(cam_to_ref), "camera/timestamp": stamps})

    lidar_to_ego = _transform(lidar_cs["rotation"], lidar_cs["translation"])
    blocks, used = [], []
    for s, channel in enumerate(RADAR_ORDER):
        pc, times = RadarPointCloud.from_file_multisweep(nusc, sample, channel, "LIDAR_TOP", nsweeps=sweeps, min_distance=1.0)
        pts = pc.points
        n = pts.shape[1]
        xyz = (lidar_to_ego[:3, :3] @ pts[:3] + lidar_to_ego[:3, 3:4]).T
        # the devkit leaves velocities in the sensor frame: rotate them by the radar's sensor_to_ref
        sd = nusc.get("sample_data", sample["data"][channel])
        radar_to_ego = _transform(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["rotation"], [0, 0, 0])
        R = (global_to_ego @ _transform(nusc.get("ego_pose", sd["ego_pose_token"])["rotation"], [0, 0, 0]) @ radar_to_ego)[:3, :3]
        field = {name: pts[k] for k, name in enumerate(DEVKIT_FIELDS)}
        out = np.zeros((n, len(RADAR_POINT_COLUMNS)))
        col = {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}
        out[:, :3] = xyz
        for vx, vy in (("vx_comp", "vy_comp"), ("vx", "vy")):
            v = R @ np.stack([field[vx], field[vy], np.zeros(n)])
            out[:, col[vx]], out[:, col[vy]] = v[0], v[1]
        dt = times[0]
        out[:, 0] += out[:, col["vx_comp"]] * dt
        out[:, 1] += out[:, col["vy_comp"]] * dt
        out[:, col["dt"]] = dt
        for name in ("rcs", "dyn_prop", "ambig_state", "invalid_state", "pdh0", "is_quality_valid",
                     "x_rms", "y_rms", "vx_rms", "vy_rms"):
            out[:, col[name]] = field[name]
        out[:, col["sensor"]] = s
        # sweep index: the devkit does not say; recover it from the distinct time lags
        out[:, col["sweep"]] = np.searchsorted(np.unique(dt), dt)
        blocks.append(out.astype(np.float32))
        used.append(len(np.unique(dt)))
    points = np.concatenate(blocks)
    padded = np.zeros((caps["radar"], len(RADAR_POINT_COLUMNS)), np.float32)
    padded[: len(points)] = points
    row.update({"radar/points": padded, "radar/count": len(points), "radar/sweeps": used})

    boxes = []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        box = nusc.get_box(token)
        box.translate(-np.array(ego["translation"]))
        box.rotate(Quaternion(ego["rotation"]).inverse)
        boxes.append((box, ann))
    B = caps["boxes"]
    center, size, yaw = np.zeros((B, 3)), np.zeros((B, 3)), np.zeros(B)
    footprint, cat = np.zeros((B, 4, 2)), np.full(B, -1)
    vis, lidar_pts, radar_pts = np.zeros(B), np.zeros(B), np.zeros(B)
    for k, (box, ann) in enumerate(boxes):
        center[k], size[k], yaw[k] = box.center, box.wlh, box.orientation.yaw_pitch_roll[0]
        footprint[k] = box.bottom_corners()[:2].T
        cat[k] = categories.index(ann["category_name"])
        vis[k], lidar_pts[k], radar_pts[k] = int(ann["visibility_token"]), ann["num_lidar_pts"], ann["num_radar_pts"]
    row.update({"boxes/center": center, "boxes/size": size, "boxes/yaw": yaw, "boxes/footprint": footprint,
                "boxes/category": cat, "boxes/visibility": vis, "boxes/num_lidar_pts": lidar_pts,
                "boxes/num_radar_pts": radar_pts, "boxes/count": len(boxes)})
    for grid in GRIDS_STORED:
        X, Y = grid.cell_centers()
        visibility = np.zeros(grid.shape, np.uint8)
        for box, ann in boxes:
            if not ann["category_name"].startswith(VEHICLE_CATEGORY_PREFIX):
                continue
            corners = box.bottom_corners()[:2].T
            inside_bbox = ((X >= corners[:, 0].min()) & (X <= corners[:, 0].max())
                           & (Y >= corners[:, 1].min()) & (Y <= corners[:, 1].max()))
            cells = np.nonzero(inside_bbox)
            if len(cells[0]) == 0:
                continue
            hit = PolygonPath(corners).contains_points(np.stack([X[cells], Y[cells]], axis=1))
            v = int(ann["visibility_token"])
            visibility[cells[0][hit], cells[1][hit]] = np.maximum(visibility[cells[0][hit], cells[1][hit]], v)
        row[f"bev/visibility_{grid.name}"] = visibility
        row[f"bev/vehicle_{grid.name}"] = (visibility >= MIN_TARGET_VISIBILITY).astype(np.uint8)
    return row


def devkit_prepare(dataroot: Path, version: str, split: str, limit: int | None, sweeps: int, out: Path) -> dict:
    """The baseline end to end: open the devkit, every sample's arrays, whole-shard writes."""
    import zarr
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import RadarPointCloud
    from nuscenes.utils.splits import create_splits_scenes

    started = time.process_time()
    cv2.setNumThreads(1)
    RadarPointCloud.disable_filters()
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    opened = time.process_time()
    if split == "all":
        scene_names = [s["name"] for s in nusc.scene]
    else:
        import json

        splits_file = Path(dataroot) / version / "splits.json"
        table = json.loads(splits_file.read_text()) if splits_file.is_file() else create_splits_scenes()
        scene_names = list(table[split])
    scenes = [s for s in nusc.scene if s["name"] in scene_names]
    samples = []
    for scene in scenes:
        token = scene["first_sample_token"]
        while token:
            samples.append(nusc.get("sample", token))
            token = samples[-1]["next"]
    samples = samples[:limit] if limit else samples
    categories = sorted({nusc.get("sample_annotation", a)["category_name"] for s in samples for a in s["anns"]})
    caps = {"radar": radar_capacity(sweeps), "boxes": max(32, -(-max(len(s["anns"]) for s in samples) // 32) * 32),
            "jpeg": -(-(IMAGE_SIZE[0] * IMAGE_SIZE[1] * 3 // 2) // 4096) * 4096}
    specs = store_arrays(caps["radar"], caps["boxes"], caps["jpeg"])
    path = out / f"{split}.zarr"
    create_store(path, len(samples), specs, SHARD, {"baseline": True})
    group = zarr.open_group(str(path), mode="r+")
    names = [s["name"] for s in scenes]
    for start in range(0, len(samples), SHARD):
        chunk = samples[start : start + SHARD]
        rows = [devkit_sample(nusc, s, sweeps, categories, names, caps) for s in chunk]
        for spec in specs:
            group[spec.name][start : start + len(chunk)] = np.stack([np.asarray(r[spec.name], dtype=spec.dtype) for r in rows])
    return {"samples": len(samples), "seconds": time.process_time() - started, "open_seconds": opened - started}


# --------------------------------------------------------------------------- car1 and the comparison


def car1_prepare(dataroot: Path, version: str, split: str, limit: int | None, sweeps: int, out: Path,
                 missing_sweeps: str = "fail", image_format: str = "jpeg", map_mode: str = "off") -> dict:
    """car1 prepare end to end in this process (one worker), timing inside it the seconds spent
    in ``prepare_sample`` (of which ``map_rows``: the map layers) and in ``write_shard`` (which
    calls it, then encodes and writes)."""
    import car1_data.store.prepare as prepare_module

    inside = {"prepare_sample": 0.0, "write_shard": 0.0, "map_rows": 0.0}

    def timed(name, fn):
        def call(*args, **kwargs):
            started = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                inside[name] += time.process_time() - started
        return call

    originals = prepare_module.prepare_sample, prepare_module.write_shard, prepare_module.map_rows
    prepare_module.prepare_sample = timed("prepare_sample", originals[0])
    prepare_module.write_shard = timed("write_shard", originals[1])
    prepare_module.map_rows = timed("map_rows", originals[2])
    try:
        started = time.process_time()
        (summary,) = prepare(PrepareOptions(dataroot=str(dataroot), version=version, split=split, out=str(out),
                                            limit=limit, radar_sweeps=sweeps, missing_sweeps=missing_sweeps, workers=1,
                                            progress=False, image_format=image_format, map=map_mode))
        seconds = time.process_time() - started
    finally:
        prepare_module.prepare_sample, prepare_module.write_shard, prepare_module.map_rows = originals
    return {"samples": summary.samples, "seconds": seconds, "bytes": summary.bytes_on_disk, "path": summary.path,
            "prepare_sample": inside["prepare_sample"], "encode_write": inside["write_shard"] - inside["prepare_sample"],
            "map_rows": inside["map_rows"]}


def fit_line(sizes, seconds) -> tuple[float, float]:
    """(slope, intercept) of the least-squares line through (size, seconds)."""
    x, y = np.asarray(sizes, dtype=float), np.asarray(seconds, dtype=float)
    slope = ((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum()
    return float(slope), float(y.mean() - slope * x.mean())


def dataroot_bytes_per_sample(store_path: str, dataroot: Path, version: str, sweeps: int) -> float:
    """Bytes of the files a sample reads: 6 key-frame JPEGs and up to ``sweeps`` PCDs per radar
    that exist on disk (the samples of the store, by token)."""
    import zarr
    from nuscenes.nuscenes import NuScenes

    from car1_data.store.layout import decode_token

    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    tokens = [decode_token(t) for t in zarr.open_group(store_path, mode="r")["sample/token"][:]]
    total = 0
    for token in tokens:
        sample = nusc.get("sample", token)
        for channel in CAMERA_ORDER:
            total += os.path.getsize(os.path.join(str(dataroot), nusc.get("sample_data", sample["data"][channel])["filename"]))
        for channel in RADAR_ORDER:
            sd = nusc.get("sample_data", sample["data"][channel])
            for _ in range(sweeps):
                file = os.path.join(str(dataroot), sd["filename"])
                if os.path.exists(file):
                    total += os.path.getsize(file)
                if not sd["prev"]:
                    break
                sd = nusc.get("sample_data", sd["prev"])
    return total / len(tokens)


def image_seconds_per_sample(dataroot: Path, version: str, split: str, limit: int | None, image_format: str) -> float:
    """car1's own image work alone per sample (the 6 cameras as prepare stores them: the file
    read and its header checked for ``original``; DCT-scaled decode + encode for ``jpeg``)."""
    from car1_data.nuscenes.images import stored_jpeg
    from car1_data.nuscenes.index import build_index

    index = build_index(dataroot, version, split, radar_sweeps=1, limit=limit)
    tries = []
    for _ in range(2):  # the faster of two (the machine is shared)
        started = time.process_time()
        for sample in index.samples:
            for cam in sample.cameras:
                stored_jpeg(cam.path, (cam.width, cam.height), image_format, 0.625, JPEG_QUALITY)
        tries.append((time.process_time() - started) / len(index))
    return min(tries)


def warm_file_cache(dataroot: Path) -> None:
    """Read every file once so neither contender pays for the first disk read."""
    for folder, _dirs, files in os.walk(dataroot):
        for f in files:
            with open(os.path.join(folder, f), "rb") as handle:
                while handle.read(1 << 22):
                    pass


def compare(name: str, dataroot: Path, version: str, split: str, sizes: tuple[int, ...], sweeps: int,
            missing_sweeps: str, work: Path) -> dict:
    """Each contender at each size (the devkit baseline, then car1 with each image format),
    one after the other; a line fitted per contender."""
    warm_file_cache(dataroot)
    result = {"name": name, "sizes": list(sizes), "sweeps": sweeps, "devkit": [], "formats": {}}
    # a first, untimed run of each contender: imports and first calls would otherwise land on the smallest size
    devkit_prepare(dataroot, version, split, 2, sweeps, work / f"{name}-devkit-warm")
    for image_format in IMAGE_FORMATS:
        car1_prepare(dataroot, version, split, 2, sweeps, work / f"{name}-car1-{image_format}-warm", missing_sweeps,
                     image_format)
    runs = {contender: {n: [] for n in sizes} for contender in ("devkit", *IMAGE_FORMATS)}
    for repeat in range(REPEATS):  # each size again after the others: a burst of load on the machine hits one try
        for n in sizes:
            if repeat < DEVKIT_REPEATS:
                out = work / f"{name}-devkit-{n}-{repeat}"
                base = devkit_prepare(dataroot, version, split, n, sweeps, out)
                assert base["samples"] == n, (base, n)
                base["bytes"] = directory_bytes(out / f"{split}.zarr")
                shutil.rmtree(out)  # disk is shared
                runs["devkit"][n].append(base)
            for image_format in IMAGE_FORMATS:
                out = work / f"{name}-car1-{image_format}-{n}-{repeat}"
                ours = car1_prepare(dataroot, version, split, n, sweeps, out, missing_sweeps, image_format)
                assert ours["samples"] == n, (ours, n)
                if repeat or n != max(sizes):  # one store of the largest size kept, for its tokens
                    shutil.rmtree(out)
                runs[image_format][n].append(ours)
    fastest = {c: [min(runs[c][n], key=lambda r: r["seconds"]) for n in sizes] for c in runs}  # best of the tries
    result["devkit"] = fastest["devkit"]
    for image_format in IMAGE_FORMATS:
        result["formats"][image_format] = {
            "runs": fastest[image_format],
            "image_seconds": image_seconds_per_sample(dataroot, version, split, max(sizes), image_format),
            # samples per CPU second per worker, from the slope (what bench_image_format ranks by)
            "car1_rate": 1.0 / fit_line(sizes, [r["seconds"] for r in fastest[image_format]])[0],
        }
        result.setdefault("dataroot_per_sample", dataroot_bytes_per_sample(runs[image_format][max(sizes)][0]["path"],
                                                                           dataroot, version, sweeps))
    return result


def summarise(result: dict) -> dict:
    """Per contender: slope (s/sample), intercept (s); the slopes of car1's in-process
    prepare_sample and encode + write seconds."""
    sizes = result["sizes"]
    devkit = fit_line(sizes, [r["seconds"] for r in result["devkit"]])
    out = {"devkit": devkit, "devkit_open": result["devkit"][-1]["open_seconds"],
           "devkit_store_per_sample": result["devkit"][-1]["bytes"] / sizes[-1], "formats": {}}
    for image_format, f in result["formats"].items():
        runs = f["runs"]
        out["formats"][image_format] = {
            "line": fit_line(sizes, [r["seconds"] for r in runs]),
            "prepare_sample": fit_line(sizes, [r["prepare_sample"] for r in runs])[0],
            "encode_write": fit_line(sizes, [r["encode_write"] for r in runs])[0],
            "image": f["image_seconds"],
            "end_to_end_ratio": (result["devkit"][-1]["seconds"] / runs[-1]["seconds"]),
            "store_per_sample": runs[-1]["bytes"] / runs[-1]["samples"],
        }
    return out


def table_lines(results: list[dict]) -> list[str]:
    lines = [
        "| data | sizes | car1 --image-format | car1 CPU ms/sample (slope) | car1 fixed CPU s | devkit CPU ms/sample | devkit fixed CPU s | "
        "speed-up per sample | speed-up end to end (largest) | car1 `prepare_sample` ms (image work) | encode + write ms | "
        "slope / `prepare_sample` |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        s = summarise(r)
        for image_format, f in s["formats"].items():
            slope, fixed = f["line"]
            lines.append(
                f"| {r['name']} | {'/'.join(map(str, r['sizes']))} | {image_format} | {slope * 1e3:.1f} | {fixed:.2f} | "
                f"{s['devkit'][0] * 1e3:.0f} | {s['devkit'][1]:.2f} | {s['devkit'][0] / slope:.1f}x | "
                f"{f['end_to_end_ratio']:.1f}x | {f['prepare_sample'] * 1e3:.1f} ({f['image'] * 1e3:.1f}) | "
                f"{f['encode_write'] * 1e3:.1f} | {slope / f['prepare_sample']:.2f}x |")
    return lines


def make_synthetic_world(out: Path) -> Path | None:
    command = [str(Path(sys.executable).parent / "car1"), "synth", "--out", str(out), "--scenes", "4", "--samples", "16",
               "--val-scenes", "1"]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out if done.returncode == 0 else None


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="also write the raw results here")
    parser.add_argument("--before", type=Path, help="raw results (--json) of an earlier run, shown as a second table")
    parser.add_argument("--before-label", default="before", help="what the earlier run was (a commit)")
    parser.add_argument("--synth-world", type=Path, help="an existing `car1 synth --scenes 4 --samples 16 --val-scenes 1` world")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="car1-bench-prepare-"))
    results, notes = [], []
    try:
        results.append(compare("nuscenes-real (v1.0-mini val, key frames only)", REAL_DATAROOT, REAL_VERSION, "val",
                               REAL_SIZES, 1, "fail", work))
        world = args.synth_world or make_synthetic_world(work / "synth")
        if world is None:
            notes.append("synthetic world: `car1 synth` unavailable or failed; not measured.")
        else:
            results.append(compare(f"synthetic world (car1 synth, {SYNTH_SWEEPS} sweeps)", world,
                                   "v1.0-trainval", "all", SYNTH_SIZES, SYNTH_SWEEPS, "fail", work))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for r in results:  # paths of deleted stores: not worth keeping
        for f in r["formats"].values():
            for run in f["runs"]:
                run.pop("path", None)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine_line(), "results": results}, indent=1))
    lines = [
        "## car1 prepare vs a straightforward nuscenes-devkit implementation",
        "",
        f"`bench/bench_prepare.py`: one worker each, the same samples, files pre-read into the page cache; each contender "
        f"end to end (devkit or tables opened, index, every array computed, whole shards written, store finalised) at "
        f"several sizes, one after the other in one run, timed in CPU seconds of this process (its threads included: what other jobs on the machine do barely counts; the fastest of {REPEATS} tries per size, {DEVKIT_REPEATS} for the devkit), and a least-squares line through (samples, CPU seconds): its slope is "
        f"the cost per sample, its intercept the fixed cost. Baseline: `RadarPointCloud.from_file_multisweep` (filters "
        f"disabled) + velocities rotated by hand, `nusc.get_box` moved into ref, full-size `cv2.imread` + `cv2.resize` + "
        f"encode, labels by matplotlib point-in-polygon over each vehicle footprint's bounding box, shards written through "
        f"zarr-python. {machine_line()}.",
        "",
        *table_lines(results),
        "",
        "`prepare_sample` ms: car1's own work per sample (every array's row of one sample: images, radar accumulation, "
        "boxes, labels), timed inside the same runs (its slope over the sizes); in brackets the 6 camera images alone (timed alone, same samples: "
        "for `original` reading each file and checking its header, for `jpeg` libjpeg-turbo's DCT-scaled decode to 5/8 "
        "and a q95 4:2:0 encode). Encode + write ms: the slope of the rest of `write_shard` (zstd + CRC32C of every "
        "chunk, shard index, files written). slope / `prepare_sample`: what a sample costs end to end against its own work "
        "(goal: within 1.5x); the rest of the slope beyond these two is the index and progress per sample.",
        "",
        "| data | car1 --image-format | car1 store MB/sample | devkit store MB/sample | dataroot MB/sample | store / dataroot |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        s = summarise(r)
        for image_format, f in s["formats"].items():
            lines.append(f"| {r['name']} | {image_format} | {f['store_per_sample'] / 1e6:.3f} | "
                         f"{s['devkit_store_per_sample'] / 1e6:.3f} | {r['dataroot_per_sample'] / 1e6:.3f} | "
                         f"{f['store_per_sample'] / r['dataroot_per_sample']:.2f} |")
    lines += [
        "",
        "Dataroot bytes per sample: the 6 key-frame JPEGs (1600x900) plus the radar PCDs a sample reads (up to `sweeps` "
        "per radar that exist on disk); the store holds the JPEGs (zero-padded, zstd level 1), radar, boxes, labels and "
        "calibration. Devkit open time (in its fixed cost): "
        + ", ".join(f"{summarise(r)['devkit_open']:.1f} s ({r['name'].split(' ')[0]})" for r in results) + ". "
        "The machine is shared with other jobs: compare ratios within a table, not absolute rates across tables.",
    ]
    if args.before and args.before.is_file():
        before = json.loads(args.before.read_text())
        lines += ["", f"### {args.before_label}", "", f"The same bench, an earlier run ({before['machine']}):", "",
                  *table_lines(before["results"])]
    lines.extend(notes)
    write_section("prepare", "\n".join(lines))
    print("\n".join(lines))
    return results


if __name__ == "__main__":
    main()
