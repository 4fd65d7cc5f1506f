"""``car1 prepare``: one offline pass from a nuScenes dataroot to one zarr store per split.

dataroot -> index (plain data, devkit opened once) -> per-shard worker processes, each
preparing its samples and writing whole shards (never two writers on a shard) -> the store
marked complete, atomically, at the very end.

Resuming: a finished shard leaves a marker file in ``<out>/.<split>.zarr.progress/``; the
same command again skips those shards. Options that change the content are hashed into
the store's attrs; a partial store with other options is refused unless --overwrite.
"""
from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import multiprocessing as mp
import os
import queue
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from car1_data import __version__
from car1_data.conventions import (
    CAMERA_ORDER,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    MIN_TARGET_VISIBILITY,
    RADAR_FEATURE_NAMES,
    RADAR_ORDER,
    RADAR_POINT_COLUMNS,
    REF_CHANNEL,
    VEHICLE_CATEGORY_PREFIX,
    is_night,
    is_rain,
    radar_capacity,
)
from car1_data.errors import Car1InputError
from car1_data.images import IMAGE_FORMATS, stored_image_scale, stored_image_size, stored_jpeg
from car1_data.labels import box_footprints, rasterise_vehicle_labels, vehicle_mask
from car1_data.nuscenes_index import NuScenesIndex, SampleInfo, build_index, open_nuscenes
from car1_data.radar_accumulate import MissingSweepError, accumulate_radar, encode_radar_features
from car1_data.radar_pcd import RadarPcdError
from car1_data.store import (
    GRIDS_STORED,
    SCHEMA_VERSION,
    ArraySpec,
    create_store,
    describe_grids,
    encode_token,
    read_car1_attrs,
    store_arrays,
)

ON_ERROR = ("fail", "skip")
MISSING_SWEEPS = ("fail", "skip")


@dataclass(frozen=True)
class PrepareOptions:
    """Everything ``car1 prepare`` takes. ``content_options`` are those that change the store."""

    dataroot: str
    version: str
    split: str
    out: str
    radar_sweeps: int = 7
    radar_min_distance: float = 1.0
    object_motion_compensation: bool = True
    image_format: str = "jpeg"  # original: the dataroot's JPEG bytes; jpeg: decoded at image_scale, re-encoded
    image_scale: float = 0.625
    jpeg_quality: int = 95
    samples_per_shard: int = 32
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    on_error: str = "fail"
    missing_sweeps: str = "fail"
    limit: int | None = None
    overwrite: bool = False
    vehicle_categories: tuple[str, ...] | None = None  # None: every vehicle.* category
    progress: bool = True

    def content_options(self) -> dict:
        """The options a store's content depends on (hashed; a resume must match them)."""
        return {
            "version": self.version,
            "split": self.split,
            "radar_sweeps": self.radar_sweeps,
            "radar_min_distance": self.radar_min_distance,
            "object_motion_compensation": self.object_motion_compensation,
            "image_format": self.image_format,
            "image_scale": self.image_scale,
            "jpeg_quality": self.jpeg_quality,
            "samples_per_shard": self.samples_per_shard,
            "missing_sweeps": self.missing_sweeps,
            "limit": self.limit,
            "vehicle_categories": list(self.vehicle_categories) if self.vehicle_categories else None,
        }

    def options_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.content_options(), sort_keys=True).encode()).hexdigest()[:16]

    def validate(self) -> None:
        checks = [
            (self.radar_sweeps >= 1, f"--radar-sweeps {self.radar_sweeps}: must be at least 1"),
            (self.radar_min_distance >= 0, f"--radar-min-distance {self.radar_min_distance}: must be >= 0"),
            (self.image_format in IMAGE_FORMATS, f"--image-format {self.image_format}: choose original or jpeg"),
            (0 < self.image_scale <= 1, f"--image-scale {self.image_scale}: must be in (0, 1]"),
            (1 <= self.jpeg_quality <= 100, f"--jpeg-quality {self.jpeg_quality}: must be in 1..100"),
            (self.samples_per_shard >= 1, f"--samples-per-shard {self.samples_per_shard}: must be at least 1"),
            (self.workers >= 1, f"--workers {self.workers}: must be at least 1"),
            (self.on_error in ON_ERROR, f"--on-error {self.on_error}: choose fail or skip"),
            (self.missing_sweeps in MISSING_SWEEPS, f"--missing-sweeps {self.missing_sweeps}: choose fail or skip"),
            (self.limit is None or self.limit >= 1, f"--limit {self.limit}: must be at least 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise Car1InputError(message)


@dataclass(frozen=True)
class StoreLayout:
    """Sizes shared by the parent (creating arrays) and the workers (filling them)."""

    path: str
    progress_dir: str
    num_samples: int
    image_size: tuple[int, int]
    radar_capacity: int
    box_capacity: int
    jpeg_capacity: int
    categories: tuple[str, ...]
    scene_names: tuple[str, ...]

    def specs(self) -> tuple[ArraySpec, ...]:
        return store_arrays(self.radar_capacity, self.box_capacity, self.jpeg_capacity)


# --------------------------------------------------------------------------- one sample


class SampleError(Exception):
    """Bad input met while preparing one sample (carries the sample token)."""

    def __init__(self, token: str, message: str):
        super().__init__(f"sample {token}: {message}")
        self.token = token
        self.message = message


def prepare_sample(sample: SampleInfo, options: PrepareOptions, layout: StoreLayout) -> dict[str, np.ndarray]:
    """Every stored array's row for one sample."""
    row: dict[str, np.ndarray] = {}
    row["sample/token"] = encode_token(sample.token)
    row["sample/timestamp"] = np.int64(sample.timestamp)
    row["sample/scene"] = np.int32(layout.scene_names.index(sample.scene_name))
    row["sample/ego_to_global"] = sample.ego_to_global
    row["sample/valid"] = np.uint8(1)

    # cameras
    w, h = layout.image_size
    jpeg = np.zeros((len(CAMERA_ORDER), layout.jpeg_capacity), dtype=np.uint8)
    sizes = np.zeros(len(CAMERA_ORDER), dtype=np.int32)
    intrinsics = np.zeros((len(CAMERA_ORDER), 3, 3))
    for k, cam in enumerate(sample.cameras):
        blob, size, original_to_stored = stored_jpeg(cam.path, (cam.width, cam.height), options.image_format,
                                                     options.image_scale, options.jpeg_quality)
        if size != (w, h):  # build_layout checked every camera is 1600x900: cannot happen unless the file changed
            raise Car1InputError(f"camera image {cam.path}: stored as {size[0]}x{size[1]}, the store holds {w}x{h}")
        if len(blob) > layout.jpeg_capacity:
            raise Car1InputError(f"camera image {cam.path}: {len(blob)} JPEG bytes exceed the store's {layout.jpeg_capacity} "
                                 f"(the file grew since prepare started?)")
        jpeg[k, : len(blob)] = blob
        sizes[k] = len(blob)
        intrinsics[k] = original_to_stored @ cam.intrinsics
    row["camera/jpeg"] = jpeg
    row["camera/jpeg_size"] = sizes
    row["camera/image_size"] = np.tile(np.array([w, h], dtype=np.int32), (len(CAMERA_ORDER), 1))
    row["camera/intrinsics"] = intrinsics
    row["camera/cam_to_ego"] = np.stack([cam.cam_to_ref for cam in sample.cameras])
    row["camera/timestamp"] = np.array([cam.timestamp for cam in sample.cameras], dtype=np.int64)

    # radar
    radar = accumulate_radar(
        sample.radars,
        sweeps=options.radar_sweeps,
        min_distance=options.radar_min_distance,
        object_motion_compensation=options.object_motion_compensation,
        missing_sweeps=options.missing_sweeps,
    )
    n = len(radar.points)
    points = np.zeros((layout.radar_capacity, len(RADAR_POINT_COLUMNS)), dtype=np.float32)
    features = np.zeros((layout.radar_capacity, len(RADAR_FEATURE_NAMES)), dtype=np.float32)
    points[:n] = radar.points
    features[:n] = encode_radar_features(radar.points)
    row["radar/points"] = points
    row["radar/features"] = features
    row["radar/count"] = np.int32(n)
    row["radar/sweeps"] = radar.sweeps_per_radar.astype(np.uint8)

    # boxes and labels
    anns = sample.annotations
    nb = len(anns)
    if nb > layout.box_capacity:
        raise RuntimeError(f"{nb} boxes exceed the capacity {layout.box_capacity} computed from the index")
    footprints = box_footprints(anns.center, anns.size, anns.rotation)
    pad = layout.box_capacity
    row["boxes/center"] = _pad(anns.center.astype(np.float32), pad)
    row["boxes/size"] = _pad(anns.size.astype(np.float32), pad)
    row["boxes/yaw"] = _pad(anns.yaw.astype(np.float32), pad)
    row["boxes/footprint"] = _pad(footprints, pad)
    row["boxes/category"] = _pad(np.array([layout.categories.index(c) for c in anns.category], dtype=np.int16), pad, -1)
    row["boxes/visibility"] = _pad(anns.visibility.astype(np.uint8), pad)
    row["boxes/num_lidar_pts"] = _pad(anns.num_lidar_pts, pad)
    row["boxes/num_radar_pts"] = _pad(anns.num_radar_pts, pad)
    row["boxes/count"] = np.int32(nb)
    is_vehicle = vehicle_mask(anns.category, options.vehicle_categories)
    for grid in GRIDS_STORED:
        vis, target = rasterise_vehicle_labels(footprints, anns.visibility, is_vehicle, grid)
        row[f"bev/visibility_{grid.name}"] = vis
        row[f"bev/vehicle_{grid.name}"] = target
    return row


def _pad(values: np.ndarray, rows: int, fill=0) -> np.ndarray:
    out = np.full((rows, *values.shape[1:]), fill, dtype=values.dtype)
    out[: len(values)] = values
    return out


# --------------------------------------------------------------------------- one shard

_TICKS = None  # per worker process: the queue that carries per-sample progress to the parent


def _init_worker(ticks) -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would oversubscribe
    global _TICKS
    _TICKS = ticks


def write_shard(shard: int, start: int, samples: list[SampleInfo], options: PrepareOptions, layout: StoreLayout) -> dict:
    """Prepare ``samples`` (rows start..start+len) and write them as whole shards, then the
    shard's marker. Returns the marker's content."""
    import zarr

    specs = layout.specs()
    rows = {spec.name: np.zeros((len(samples), *spec.sample_shape), dtype=spec.dtype) for spec in specs}
    skipped = []
    radar_points = 0
    for k, sample in enumerate(samples):
        try:
            row = prepare_sample(sample, options, layout)
        except (Car1InputError, RadarPcdError, FileNotFoundError) as err:
            if options.on_error == "fail":
                raise SampleError(sample.token, str(err)) from None
            skipped.append({"token": sample.token, "index": start + k, "error": str(err)})
            row = {"sample/token": encode_token(sample.token), "sample/timestamp": np.int64(sample.timestamp)}
        for name, value in row.items():
            rows[name][k] = value
        radar_points += int(row.get("radar/count", 0))
        if _TICKS is not None:
            _TICKS.put(1)
    group = zarr.open_group(layout.path, mode="r+")
    for spec in specs:
        group[spec.name][start : start + len(samples)] = rows[spec.name]
    marker = {"shard": shard, "start": start, "samples": len(samples), "skipped": skipped, "radar_points": radar_points}
    _write_json_atomic(Path(layout.progress_dir) / f"shard-{shard:06d}.json", marker)
    return marker


def _write_json_atomic(path: Path, content: dict) -> None:
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(content))
    os.replace(tmp, path)


# --------------------------------------------------------------------------- a split


@dataclass
class PrepareSummary:
    split: str
    path: str
    samples: int
    skipped: list[dict]
    bytes_on_disk: int
    seconds: float
    resumed_shards: int
    already_complete: bool = False

    def line(self) -> str:
        state = "already complete" if self.already_complete else f"{self.seconds:.1f} s"
        return (f"{self.split}: {self.samples} samples, {len(self.skipped)} skipped, "
                f"{self.bytes_on_disk / 1e6:.1f} MB on disk ({self.bytes_on_disk / max(self.samples, 1) / 1e6:.2f} MB/sample), "
                f"{state} -> {self.path}")


def store_path(out: str | Path, split: str) -> Path:
    return Path(out) / f"{split}.zarr"


def progress_path(out: str | Path, split: str) -> Path:
    return Path(out) / f".{split}.zarr.progress"


def directory_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def build_layout(index: NuScenesIndex, options: PrepareOptions) -> StoreLayout:
    if options.image_format == "original":
        w, h = IMAGE_WIDTH, IMAGE_HEIGHT
        # the files themselves are stored: the capacity is the largest one (a stat per image)
        largest = max((_file_bytes(cam.path) for s in index.samples for cam in s.cameras), default=1)
        jpeg_capacity = -(-largest // 4096) * 4096
    else:
        w, h = stored_image_size(IMAGE_WIDTH, IMAGE_HEIGHT, options.image_scale)
        jpeg_capacity = -(-(w * h * 3 // 2) // 4096) * 4096  # half the raw size: q95 JPEGs stay far below
    for sample in index.samples:
        for cam in sample.cameras:
            if (cam.width, cam.height) != (IMAGE_WIDTH, IMAGE_HEIGHT):
                raise Car1InputError(f"sample {sample.token}: {cam.path} is {cam.width}x{cam.height}; car1 expects 1600x900 nuScenes images")
    max_boxes = max((len(s.annotations) for s in index.samples), default=0)
    categories = sorted({c for s in index.samples for c in s.annotations.category.tolist()})
    return StoreLayout(
        path=str(store_path(options.out, options.split)),
        progress_dir=str(progress_path(options.out, options.split)),
        num_samples=len(index),
        image_size=(w, h),
        radar_capacity=radar_capacity(options.radar_sweeps),
        box_capacity=max(32, -(-max_boxes // 32) * 32),
        jpeg_capacity=jpeg_capacity,
        categories=tuple(categories),
        scene_names=tuple(s.name for s in index.scenes),
    )


def _file_bytes(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:  # a missing file fails (or is skipped) when its sample is prepared
        return 0


def store_attrs(index: NuScenesIndex, options: PrepareOptions, layout: StoreLayout) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "complete": False,
        "car1_version": __version__,
        "options": options.content_options(),
        "options_hash": options.options_hash(),
        "dataroot": str(Path(options.dataroot).resolve()),
        "nuscenes_version": index.version,
        "split": index.split,
        "num_samples": layout.num_samples,
        "samples_per_shard": options.samples_per_shard,
        "frame": {
            "name": "ref",
            "definition": f"ego vehicle frame at the timestamp of the sample's {REF_CHANNEL} key frame; x forward, y left, z up, metres",
        },
        "grids": describe_grids(),
        "camera_order": list(CAMERA_ORDER),
        "radar_order": list(RADAR_ORDER),
        "image_size": list(layout.image_size),
        "image_format": options.image_format,
        "stored_image_scale": list(stored_image_scale((IMAGE_WIDTH, IMAGE_HEIGHT), options.image_format, options.image_scale)),
        "image_pixel_convention": ("pixel centres at integer coordinates; K of the stored image; original pixel -> stored "
                                   "pixel is a scaling by stored_image_scale about the image edges"),
        "radar": {
            "point_columns": list(RADAR_POINT_COLUMNS),
            "feature_names": list(RADAR_FEATURE_NAMES),
            "capacity": layout.radar_capacity,
            "velocities": "vx_comp, vy_comp, vx, vy rotated into ref with the full rotation of sensor_to_ref",
            "object_motion_compensation": options.object_motion_compensation,
            "filter": "none: every point kept; filtering is the loader's choice",
        },
        "boxes": {"capacity": layout.box_capacity},
        "jpeg_capacity": layout.jpeg_capacity,
        "categories": list(layout.categories),
        "vehicle_categories": (list(options.vehicle_categories) if options.vehicle_categories
                               else [c for c in layout.categories if c.startswith(VEHICLE_CATEGORY_PREFIX)]),
        "vehicle_rule": f"category in vehicle_categories (default: every {VEHICLE_CATEGORY_PREFIX}* category); target where visibility token >= {MIN_TARGET_VISIBILITY}",
        "scenes": [
            {"name": s.name, "description": s.description, "location": s.location,
             "night": is_night(s.description), "rain": is_rain(s.description)}
            for s in index.scenes
        ],
        "skipped": [],
        "num_valid": None,
    }


def _check_missing_sweeps(index: NuScenesIndex, options: PrepareOptions) -> None:
    """Fail before any work when --missing-sweeps fail meets a key-frame-only dataroot."""
    if options.missing_sweeps != "fail":
        return
    for sample in index.samples:
        for chain in sample.radars:
            for sweep in chain[1: options.radar_sweeps]:
                if not os.path.exists(sweep.path):
                    raise MissingSweepError(sweep.path, sample.token)


def _existing_store_state(path: Path, options: PrepareOptions) -> str:
    """'new', 'resume' or 'complete'; refuses a store made with other options."""
    if not path.exists():
        return "new"
    if options.overwrite:
        shutil.rmtree(path)
        shutil.rmtree(progress_path(options.out, options.split), ignore_errors=True)
        return "new"
    try:
        meta = read_car1_attrs(path)
    except Car1InputError:
        raise Car1InputError(f"{path} exists and is not a car1 store; remove it or pass --overwrite") from None
    if meta.get("options_hash") != options.options_hash():
        theirs, ours = meta.get("options", {}), options.content_options()
        diff = ", ".join(f"{k}: {theirs.get(k)!r} there, {ours[k]!r} now" for k in ours if theirs.get(k) != ours[k])
        state = "complete" if meta.get("complete") else "partial"
        raise Car1InputError(f"{path}: a {state} store prepared with other options ({diff}); pass --overwrite to replace it")
    return "complete" if meta.get("complete") else "resume"


def prepare_split(index: NuScenesIndex, options: PrepareOptions) -> PrepareSummary:
    """Write (or resume, or confirm) the store of one split."""
    started = time.perf_counter()
    path = store_path(options.out, options.split)
    progress_dir = progress_path(options.out, options.split)
    _check_missing_sweeps(index, options)
    state = _existing_store_state(path, options)
    layout = build_layout(index, options)
    if state == "complete":
        meta = read_car1_attrs(path)
        shutil.rmtree(progress_dir, ignore_errors=True)
        return PrepareSummary(options.split, str(path), meta["num_valid"], meta["skipped"], directory_bytes(path),
                              0.0, 0, already_complete=True)
    if state == "new":
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(progress_dir, ignore_errors=True)
        create_store(path, layout.num_samples, layout.specs(), options.samples_per_shard, store_attrs(index, options, layout))
    progress_dir.mkdir(parents=True, exist_ok=True)

    per = options.samples_per_shard
    shards = [(k, k * per) for k in range(-(-len(index) // per))]
    done = {int(p.stem.split("-")[1]) for p in progress_dir.glob("shard-*.json")}
    todo = [(k, start) for k, start in shards if k not in done]
    resumed = len(shards) - len(todo)
    bar = tqdm(total=len(index), initial=sum(min(per, len(index) - s) for k, s in shards if k in done),
               desc=f"prepare {options.split}", unit="sample", disable=not options.progress, dynamic_ncols=True)
    try:
        _run_shards(todo, index, options, layout, bar, path)
    finally:
        bar.close()

    markers = [json.loads(p.read_text()) for p in sorted(progress_dir.glob("shard-*.json"))]
    skipped = [s for m in markers for s in m["skipped"]]
    import zarr

    group = zarr.open_group(str(path), mode="r+")
    meta = dict(group.attrs["car1"])
    meta.update(complete=True, skipped=skipped, num_valid=len(index) - len(skipped),
                radar_points_total=int(sum(m["radar_points"] for m in markers)))
    group.attrs["car1"] = meta  # one atomic write of zarr.json: the store is now complete
    shutil.rmtree(progress_dir, ignore_errors=True)
    return PrepareSummary(options.split, str(path), len(index) - len(skipped), skipped, directory_bytes(path),
                          time.perf_counter() - started, resumed)


def _run_shards(todo, index: NuScenesIndex, options: PrepareOptions, layout: StoreLayout, bar, path: Path) -> None:
    per = options.samples_per_shard

    def fail(err: SampleError):
        return Car1InputError(f"{err}; the partial store {path} is resumable: fix or restore the file and run the same "
                              f"command again, or pass --on-error skip to leave such samples out")

    if options.workers == 1 or len(todo) <= 1:
        _init_worker(None)
        for k, start in todo:
            try:
                marker = write_shard(k, start, list(index.samples[start : start + per]), options, layout)
            except SampleError as err:
                raise fail(err) from None
            bar.update(marker["samples"])
        return
    context = mp.get_context("forkserver")
    with context.Manager() as manager:
        ticks = manager.Queue()
        with cf.ProcessPoolExecutor(max_workers=min(options.workers, len(todo)), mp_context=context,
                                    initializer=_init_worker, initargs=(ticks,)) as pool:
            futures = [pool.submit(write_shard, k, start, list(index.samples[start : start + per]), options, layout)
                       for k, start in todo]
            pending = set(futures)
            try:
                while pending:
                    finished, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
                    _drain(ticks, bar)
                    for future in finished:
                        future.result()  # re-raises a worker's SampleError
            except SampleError as err:
                for future in pending:
                    future.cancel()
                raise fail(err) from None
            _drain(ticks, bar)


def _drain(ticks, bar) -> None:
    while True:
        try:
            bar.update(ticks.get_nowait())
        except queue.Empty:
            return


def prepare(options: PrepareOptions, splits: list[str] | None = None) -> list[PrepareSummary]:
    """Prepare each split of ``options.split`` (comma-separated): the devkit is opened once."""
    options.validate()
    names = splits or [s.strip() for s in options.split.split(",") if s.strip()]
    if not names:
        raise Car1InputError("--split: give at least one split name")
    nusc = open_nuscenes(options.dataroot, options.version)
    known = {c["name"] for c in nusc.category}
    unknown = sorted(set(options.vehicle_categories or ()) - known)
    if unknown:
        raise Car1InputError(f"--vehicle-categories: {', '.join(unknown)} not in this dataroot's category table "
                             f"(known: {', '.join(sorted(known))})")
    indexes = [build_index(options.dataroot, options.version, name, radar_sweeps=options.radar_sweeps,
                           limit=options.limit, progress=options.progress, nusc=nusc) for name in names]
    del nusc  # workers never see it; free the devkit's tables before forking workers
    summaries = []
    for name, index in zip(names, indexes):
        split_options = PrepareOptions(**{**asdict(options), "split": name})
        summaries.append(prepare_split(index, split_options))
    return summaries
