"""``car1 prepare``: one offline pass from a nuScenes dataroot to one zarr store per split.

dataroot -> index (plain data; the tables read once, no devkit, freed before any worker starts) ->
per-shard worker processes, each preparing its samples and writing whole shards (never two
writers on a shard) -> every shard checked present and whole -> the store marked complete,
atomically, at the very end.

Resuming: a finished shard leaves a marker file in ``<out>/.<split>.zarr.progress/``; the
same command again skips the shards whose marker and files check out. Options that change
the content are hashed into the store's attrs; a partial store with other options is
refused unless --overwrite. Any failure stops every worker at once (``_run_shards``).

Many machines: ``--part I/N`` writes only the shards k with k % N == I into a store created
atomically by whichever part comes first; ``--finalize`` checks and marks it complete.

A run touches only the dataroot files of the shards it writes (a part's own; on resume, those
not yet finished): ``check_shard_files`` looks them up before any work, in threads, and the
workers read them. Nothing whole-split is asked of the filesystem (a shared one answers every
lookup with a round trip to its metadata server).
"""
from __future__ import annotations

import concurrent.futures as cf
import ctypes
import errno
import gc
import hashlib
import json
import multiprocessing as mp
import os
import queue
import shutil
import time
import uuid
from collections.abc import Sequence
from concurrent.futures.process import BrokenProcessPool  # not imported by concurrent.futures itself
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from car1_data import __version__
from car1_data.store.cpus import usable_cpus
from car1_data.conventions import (
    CAMERA_ORDER,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    MIN_TARGET_VISIBILITY,
    RADAR_ORDER,
    RADAR_POINT_COLUMNS,
    REF_CHANNEL,
    VEHICLE_CATEGORY_PREFIX,
    is_night,
    is_rain,
    radar_capacity,
)
from car1_data.errors import Car1InputError
from car1_data.files import write_text_atomically
from car1_data.nuscenes.images import IMAGE_FORMATS, stored_image_scale, stored_image_size, stored_jpeg
from car1_data.labels import box_footprints, rasterise_vehicle_labels, vehicle_mask
from car1_data.nuscenes.index import NuScenesIndex, SampleInfo, build_index
from car1_data.nuscenes.tables import load_tables, table_bytes
from car1_data.nuscenes.radar_accumulate import RADAR_TIME_BASES, MissingSweepError, accumulate_radar
from car1_data.nuscenes.radar_pcd import RadarPcdError
from car1_data.store.layout import (
    GRIDS_STORED,
    SCHEMA_VERSION,
    ArrayFileWriter,
    ArrayReader,
    ArraySpec,
    array_file,
    create_store,
    describe_grids,
    encode_token,
    read_car1_attrs,
    store_arrays,
    stored_content_options,
)
from car1_data.store.layout import MapCapacity
from car1_data.store.prepare_map import MAP_MODES, map_attrs, map_rows, resolve_maps, stored_map_half_size
from car1_data.nuscenes.map_expansion import MapExpansion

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
    radar_time_base: str = "lidar"  # dt against LIDAR_TOP's key frame; "radar": each radar's own key sweep (the authors')
    image_format: str = "jpeg"  # original: the dataroot's JPEG bytes; jpeg: decoded at image_scale, re-encoded
    image_scale: float = 0.625
    jpeg_quality: int = 95
    samples_per_shard: int = 32
    workers: int = field(default_factory=usable_cpus)  # the CPUs this process may use, not the machine's
    on_error: str = "fail"
    missing_sweeps: str = "fail"
    limit: int | None = None
    overwrite: bool = False
    vehicle_categories: tuple[str, ...] | None = None  # None: every vehicle.* category
    progress: bool = True
    part: tuple[int, int] | None = None  # (I, N): only the shards k with k % N == I; --finalize marks complete
    finalize: bool = False  # only check that every shard is present and whole, and mark the store complete
    lookup_threads: int = 16  # file lookups in flight at start-up (a shared filesystem's metadata server answers many at once)
    map: str = "auto"  # the map layers: auto (when every location's map expansion is there), on, off

    def content_options(self) -> dict:
        """The options a store's content depends on (hashed; a resume must match them)."""
        return {
            "version": self.version,
            "split": self.split,
            "radar_sweeps": self.radar_sweeps,
            "radar_min_distance": self.radar_min_distance,
            "object_motion_compensation": self.object_motion_compensation,
            # only when not the default: stores prepared before the option keep their hash (and resume)
            **({"radar_time_base": self.radar_time_base} if self.radar_time_base != "lidar" else {}),
            "image_format": self.image_format,
            "image_scale": self.image_scale,
            "jpeg_quality": self.jpeg_quality,
            "samples_per_shard": self.samples_per_shard,
            "missing_sweeps": self.missing_sweeps,
            "limit": self.limit,
            "vehicle_categories": list(self.vehicle_categories) if self.vehicle_categories else None,
            # only when stored: stores prepared before the option keep their hash (and resume);
            # "auto" counts as what it resolved to (prepare() replaces it before any store is touched)
            **({"map": True} if self.map == "on" else {}),
        }

    def options_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.content_options(), sort_keys=True).encode()).hexdigest()[:16]

    def validate(self) -> None:
        checks = [
            (self.radar_sweeps >= 1, f"--radar-sweeps {self.radar_sweeps}: must be at least 1"),
            (self.radar_min_distance >= 0, f"--radar-min-distance {self.radar_min_distance}: must be >= 0"),
            (self.radar_time_base in RADAR_TIME_BASES,
             f"--radar-time-base {self.radar_time_base}: choose one of {', '.join(RADAR_TIME_BASES)}"),
            (self.image_format in IMAGE_FORMATS, f"--image-format {self.image_format}: choose original or jpeg"),
            (0 < self.image_scale <= 1, f"--image-scale {self.image_scale}: must be in (0, 1]"),
            (1 <= self.jpeg_quality <= 100, f"--jpeg-quality {self.jpeg_quality}: must be in 1..100"),
            (self.samples_per_shard >= 1, f"--samples-per-shard {self.samples_per_shard}: must be at least 1"),
            (self.workers >= 1, f"--workers {self.workers}: must be at least 1"),
            (self.lookup_threads >= 1, f"--lookup-threads {self.lookup_threads}: must be at least 1"),
            (self.map in MAP_MODES, f"--map {self.map}: choose one of {', '.join(MAP_MODES)}"),
            (self.on_error in ON_ERROR, f"--on-error {self.on_error}: choose fail or skip"),
            (self.missing_sweeps in MISSING_SWEEPS, f"--missing-sweeps {self.missing_sweeps}: choose fail or skip"),
            (self.limit is None or self.limit >= 1, f"--limit {self.limit}: must be at least 1"),
            (self.part is None or 0 <= self.part[0] < self.part[1],
             f"--part {self.part and '/'.join(map(str, self.part))}: I/N with 0 <= I < N"),
            (not (self.part and self.overwrite), "--overwrite with --part: parts share one store; remove it once before starting them"),
            (not (self.part and self.finalize), "--finalize with --part: finalize once, without --part, after every part has finished"),
            (not (self.finalize and self.overwrite), "--finalize with --overwrite: finalize checks an existing store, it does not replace it"),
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
    scene_locations: tuple[str, ...] = ()  # the map location of each scene of scene_names
    map_capacity: MapCapacity | None = None  # None: no map layers
    map_half_size: float = 0.0

    def specs(self) -> tuple[ArraySpec, ...]:
        return store_arrays(self.radar_capacity, self.box_capacity, self.jpeg_capacity, self.map_capacity)


# --------------------------------------------------------------------------- one sample


class SampleError(Exception):
    """Bad input met while preparing one sample (carries the sample token)."""

    def __init__(self, token: str, message: str):
        super().__init__(f"sample {token}: {message}")
        self.token = token
        self.message = message

    def __reduce__(self):  # from a worker process: rebuilt with both arguments (not the one message)
        return type(self), (self.token, self.message)


def prepare_sample(sample: SampleInfo, options: PrepareOptions, layout: StoreLayout,
                   maps: dict[str, MapExpansion] | None = None) -> dict[str, np.ndarray]:
    """Every stored array's row for one sample (``maps``: the decoded map expansion of each
    location, for a store with map layers)."""
    row: dict[str, np.ndarray] = {}
    row["sample/token"] = encode_token(sample.token)
    row["sample/timestamp"] = np.int64(sample.timestamp)
    scene = layout.scene_names.index(sample.scene_name)
    row["sample/scene"] = np.int32(scene)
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
            raise Car1InputError(f"camera image {cam.path}: {len(blob)} JPEG bytes exceed the store's capacity of "
                                 f"{layout.jpeg_capacity} (half the raw size of a {w}x{h} image)")
        jpeg[k, : len(blob)] = blob
        sizes[k] = len(blob)
        intrinsics[k] = original_to_stored @ cam.intrinsics
    row["camera/jpeg"] = jpeg
    row["camera/jpeg_size"] = sizes
    row["camera/image_size"] = np.tile(np.array([w, h], dtype=np.int32), (len(CAMERA_ORDER), 1))
    row["camera/intrinsics"] = intrinsics
    row["camera/cam_to_ref"] = np.stack([cam.cam_to_ref for cam in sample.cameras])
    row["camera/timestamp"] = np.array([cam.timestamp for cam in sample.cameras], dtype=np.int64)

    # radar
    radar = accumulate_radar(
        sample.radars,
        sweeps=options.radar_sweeps,
        min_distance=options.radar_min_distance,
        object_motion_compensation=options.object_motion_compensation,
        missing_sweeps=options.missing_sweeps,
        time_base=options.radar_time_base,
    )
    n = len(radar.points)
    points = np.zeros((layout.radar_capacity, len(RADAR_POINT_COLUMNS)), dtype=np.float32)
    points[:n] = radar.points
    row["radar/points"] = points  # CaR1's features are the loader's encoding of these (no stored copy)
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

    if layout.map_capacity is not None:
        row.update(map_rows(sample.token, sample.ego_to_global, maps[layout.scene_locations[scene]],
                            layout.map_capacity, layout.map_half_size))
    return row


def _pad(values: np.ndarray, rows: int, fill=0) -> np.ndarray:
    out = np.full((rows, *values.shape[1:]), fill, dtype=values.dtype)
    out[: len(values)] = values
    return out


# --------------------------------------------------------------------------- one shard

_TICKS = None  # per worker process: the queue that carries per-sample progress to the parent
_MAPS = None  # per worker process: the decoded map expansions, sent once when it starts (not with every shard)


def _init_worker(ticks, maps=None) -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would oversubscribe
    global _TICKS, _MAPS
    _TICKS, _MAPS = ticks, maps


def _write_shard_in_worker(shard: int, start: int, samples: Sequence[SampleInfo], options: PrepareOptions,
                           layout: StoreLayout) -> dict:
    return write_shard(shard, start, samples, options, layout, _MAPS)


def write_shard(shard: int, start: int, samples: Sequence[SampleInfo], options: PrepareOptions, layout: StoreLayout,
                maps: dict[str, MapExpansion] | None = None) -> dict:
    """Prepare ``samples`` (rows start..start+len) and write them as whole shards, then the
    shard's marker. Returns the marker's content.

    Each per-sample array's row is encoded (zstd, CRC32C) as soon as its sample is made and
    only the encoded chunks are kept; the small arrays are gathered whole. Every file is
    then written once, whole (``ArrayFileWriter``: the bytes zarr-python would write).

    A marker from an earlier attempt is removed first: a marker is only ever newer than
    every shard file it vouches for (what resuming and finalising rely on)."""
    marker_path = Path(layout.progress_dir) / f"shard-{shard:06d}.json"
    marker_path.unlink(missing_ok=True)
    specs = layout.specs()
    writers = {spec.name: ArrayFileWriter(layout.path, spec.name) for spec in specs}
    for spec in specs:  # an earlier attempt's file (perhaps damaged) and the temporary files of a
        # writer killed mid-write (NAME.<hex>.partial, as write_store_file and zarr-python name them)
        file = array_file(Path(layout.path) / spec.name, 1 + len(spec.sample_shape), shard)
        for stale in [file, *file.parent.glob(f"{file.name}.*.partial")]:
            stale.unlink(missing_ok=True)
    per_sample = [spec for spec in specs if writers[spec.name].sharded]
    # the small arrays: one chunk of a whole shard's rows (past the array's end: fill, as zarr pads it)
    small = {spec.name: np.zeros((writers[spec.name].rows_per_file, *spec.sample_shape), dtype=spec.dtype)
             for spec in specs if not writers[spec.name].sharded}
    chunks: dict[str, list[bytes]] = {spec.name: [] for spec in per_sample}
    nonzero_rows = dict.fromkeys(writers, 0)  # rows not all zero: the chunks a sharded file must index
    skipped = []
    radar_points = 0
    for k, sample in enumerate(samples):
        try:
            row = prepare_sample(sample, options, layout, maps)
        except (Car1InputError, RadarPcdError, FileNotFoundError) as err:
            if options.on_error == "fail":
                raise SampleError(sample.token, str(err)) from None
            skipped.append({"token": sample.token, "index": start + k, "error": str(err)})
            row = {"sample/token": encode_token(sample.token), "sample/timestamp": np.int64(sample.timestamp)}
        for name, block in small.items():
            if name in row:
                block[k] = row[name]
        for spec in per_sample:
            writer = writers[spec.name]
            chunk = writer.encode_chunk(row[spec.name]) if spec.name in row else writer.empty_chunk()
            chunks[spec.name].append(chunk)
            nonzero_rows[spec.name] += chunk != writer.empty_chunk()  # zstd is lossless: equal bytes, equal rows
        radar_points += int(row.get("radar/count", 0))
        if _TICKS is not None:
            _TICKS.put(1)
    for name, block in small.items():
        nonzero_rows[name] = int(block[: len(samples)].reshape(len(samples), -1).any(axis=1).sum())
        chunks[name] = [writers[name].encode_chunk(block)]
    # every file written, all-zero ones too (zarr-python would skip those by default): a missing file is then damage
    for name, writer in writers.items():
        writer.write_file(shard, chunks[name])
    marker = {"shard": shard, "start": start, "samples": len(samples), "skipped": skipped, "radar_points": radar_points,
              "options_hash": options.options_hash(), "nonzero_rows": nonzero_rows}
    write_text_atomically(marker_path, json.dumps(marker))  # a full disk: no marker, no temporary file
    return marker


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
    part: str | None = None  # "I/N" when only one part was prepared
    part_shards: int = 0

    def line(self) -> str:
        if self.part:
            return (f"{self.split} part {self.part}: {self.part_shards} shards, {self.samples} samples "
                    f"({self.resumed_shards} shards already there), {self.seconds:.1f} s -> {self.path}; once every part "
                    f"has finished, run the same command with --finalize instead of --part to mark the store complete")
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


def build_layout(index: NuScenesIndex, options: PrepareOptions, with_maps: bool = False) -> StoreLayout:
    if options.image_format == "original":
        w, h = IMAGE_WIDTH, IMAGE_HEIGHT
    else:
        w, h = stored_image_size(IMAGE_WIDTH, IMAGE_HEIGHT, options.image_scale)
    # half the raw size, for the dataroot's files too (nuScenes' are about 0.12 bytes a pixel): a
    # rule, not the split's largest file, so that a part agrees on the layout without a look at
    # every image of the split; a larger file stops the run before any work (check_shard_files)
    jpeg_capacity = -(-(w * h * 3 // 2) // 4096) * 4096
    columns = index.samples  # SampleColumns: whole-split questions answered from its columns
    wrong_size = np.argwhere((columns.camera_width != IMAGE_WIDTH) | (columns.camera_height != IMAGE_HEIGHT))
    if len(wrong_size):
        sample = columns[int(wrong_size[0, 0])]
        cam = sample.cameras[int(wrong_size[0, 1])]
        raise Car1InputError(f"sample {sample.token}: {cam.path} is {cam.width}x{cam.height}; car1 expects 1600x900 nuScenes images")
    max_boxes = int(columns.annotation_counts().max(initial=0))
    categories = columns.categories_present()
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
        scene_locations=tuple(s.location for s in index.scenes),
        map_capacity=MapCapacity() if with_maps else None,
        map_half_size=stored_map_half_size() if with_maps else 0.0,
    )


def store_attrs(index: NuScenesIndex, options: PrepareOptions, layout: StoreLayout,
                maps: dict[str, MapExpansion] | None = None) -> dict:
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
            "capacity": layout.radar_capacity,
            "velocities": "vx_comp, vy_comp, vx, vy rotated into ref with the full rotation of sensor_to_ref",
            "object_motion_compensation": options.object_motion_compensation,
            "time_base": options.radar_time_base,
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
        "map": map_attrs(layout.map_capacity, layout.map_half_size, maps) if layout.map_capacity else None,
        "skipped": [],
        "num_valid": None,
    }


def check_shard_files(index: NuScenesIndex, shards: Sequence[int], options: PrepareOptions, jpeg_capacity: int) -> int:
    """Fail before any work, naming the file, on a dataroot file of ``shards`` (those this run
    writes) that would stop the run later: with --missing-sweeps fail, a missing older radar
    sweep; with --image-format original and --on-error fail, a missing camera file or one
    larger than the store's ``jpeg_capacity``. Only these shards' files are looked up (one
    stat each, ``options.lookup_threads`` at a time, with progress): a part of N looks at 1/N
    of the split, a resumed run at the shards still to do. Returns the lookups made."""
    per, cameras = options.samples_per_shard, len(CAMERA_ORDER)
    lookups: list[tuple[str, int, str]] = []  # (what, sample, path)
    for k in shards:
        columns = index.samples.span(k * per, k * per + per)
        if options.missing_sweeps == "fail":
            lookups += [("sweep", k * per + s, path) for path, s in columns.older_sweep_paths(options.radar_sweeps)]
        if options.image_format == "original" and options.on_error == "fail":
            lookups += [("camera", k * per + i // cameras, path) for i, path in enumerate(columns.camera_paths())]

    def problem(lookup: tuple[str, int, str]) -> Car1InputError | None:
        what, sample, path = lookup
        try:
            size = os.stat(path).st_size
        except OSError as err:
            size, why = None, "not found" if isinstance(err, FileNotFoundError) else f"unreadable ({err.strerror})"
        token = lambda: index.samples.token[sample].decode()  # noqa: E731
        if what == "sweep":
            return None if size is not None else MissingSweepError(path, token())
        if size is None:
            return Car1InputError(f"sample {token()}: camera image {path} {why}; restore it and run the same command "
                                  f"again, or pass --on-error skip to leave such samples out")
        if size > jpeg_capacity:
            return Car1InputError(f"sample {token()}: camera image {path} has {size} bytes, more than the store's JPEG "
                                  f"capacity of {jpeg_capacity} (half the raw size of a {IMAGE_WIDTH}x{IMAGE_HEIGHT} "
                                  f"image: not a nuScenes camera JPEG?); pass --image-format jpeg to re-encode the "
                                  f"images, or --on-error skip to leave such samples out")
        return None

    with tqdm(total=len(lookups), desc="checking dataroot files", unit="file", disable=not options.progress or not lookups,
              dynamic_ncols=True) as bar:
        found = map_in_threads(problem, lookups, options.lookup_threads, bar, until=lambda err: err is not None)
    if found and found[-1] is not None:
        raise found[-1]
    return len(lookups)


def map_in_threads(fn, items: Sequence, threads: int, bar, until=None) -> list:
    """``[fn(item) for item in items]``, ``threads`` calls at a time, in batches, ``bar``
    advanced as they finish: for file lookups on a shared filesystem, where each one waits
    on a metadata server that answers many at once. With ``until``, stops at the first
    result (in order) for which it is true, the queued batches cancelled: the result ends there."""
    batch = 64
    pool = cf.ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="car1-lookup")
    results: list = []
    try:
        futures = [pool.submit(lambda part: [fn(item) for item in part], items[i:i + batch])
                   for i in range(0, len(items), batch)]
        for future in futures:
            part = future.result()
            bar.update(len(part))
            stop = next((j for j, result in enumerate(part) if until is not None and until(result)), None)
            if stop is not None:
                return results + part[: stop + 1]
            results += part
        return results
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _existing_store_state(path: Path, options: PrepareOptions) -> str:
    """'new', 'resume' or 'complete'; refuses a store made with other options."""
    if not path.exists():
        return "new"
    if options.overwrite:
        # markers first: markers without their store would only be ignored, a store without
        # its markers is merely redone
        shutil.rmtree(progress_path(options.out, options.split), ignore_errors=True)
        shutil.rmtree(path)
        return "new"
    try:
        meta = read_car1_attrs(path)
    except Car1InputError:
        raise Car1InputError(f"{path} exists and is not a car1 store; remove it or pass --overwrite") from None
    if meta.get("options_hash") != options.options_hash():
        theirs, ours = meta.get("options", {}), options.content_options()
        diff = ", ".join(f"{k}: {theirs.get(k)!r} there, {ours.get(k)!r} now" for k in {**ours, **theirs}
                         if theirs.get(k) != ours.get(k))
        state = "complete" if meta.get("complete") else "partial"
        raise Car1InputError(f"{path}: a {state} store prepared with other options ({diff}); pass --overwrite to replace it")
    return "complete" if meta.get("complete") else "resume"


def _create_store_once(path: Path, layout: StoreLayout, options: PrepareOptions, attrs: dict) -> bool:
    """Create the store's layout and attrs in a private sibling folder and rename it into
    place: whichever part gets there first wins, atomically (rename(2) of a folder onto an
    existing non-empty one fails). Returns False when another process won."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.creating-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        create_store(tmp, layout.num_samples, layout.specs(), options.samples_per_shard, attrs)
        os.rename(tmp, path)
        return True
    except OSError as err:
        if err.errno not in (errno.EEXIST, errno.ENOTEMPTY) or not path.exists():
            raise
        return False
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def part_shards(num_shards: int, part: tuple[int, int] | None) -> list[int]:
    """The shards part (I, N) writes: k with k % N == I (all of them without a part).
    Round-robin rather than contiguous ranges: consecutive shards are neighbouring samples
    of the same scenes, so every part gets a like mix of work."""
    if part is None:
        return list(range(num_shards))
    i, n = part
    return list(range(i, num_shards, n))


def parse_part(text: str) -> tuple[int, int]:
    """'I/N' -> (I, N), 0 <= I < N (Slurm: ``--part $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT``
    with ``--array=0-(N-1)``)."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise Car1InputError(f"--part {text}: give I/N, e.g. 0/4 for the first of 4 parts") from None
    if not 0 <= i < n:
        raise Car1InputError(f"--part {text}: I/N with 0 <= I < N (parts are numbered from 0)")
    return i, n


def prepare_split(index: NuScenesIndex, options: PrepareOptions,
                  maps: dict[str, MapExpansion] | None = None) -> PrepareSummary:
    """Write (or resume, or confirm) the store of one split, or only ``options.part`` of it
    (``maps``: the decoded map expansions when ``options.map`` is on)."""
    started = time.perf_counter()
    path = store_path(options.out, options.split)
    progress_dir = progress_path(options.out, options.split)
    state = "new" if options.overwrite else _existing_store_state(path, options)
    if state == "complete":
        return _complete_summary(path, options)
    layout = build_layout(index, options, with_maps=options.map == "on")
    per = options.samples_per_shard
    mine = part_shards(-(-len(index) // per), options.part)
    done: set[int] = set()
    if state == "resume":  # finished shards are trusted through their markers: their dataroot files are not looked at
        layout = replace(layout, jpeg_capacity=int(read_car1_attrs(path)["jpeg_capacity"]))  # a store of an older car1 too
        done = _finished_shards(ShardChecker(path, progress_dir), mine, options)
    check_shard_files(index, [k for k in mine if k not in done], options, layout.jpeg_capacity)
    if options.overwrite:  # the old store goes only once the files are known to be there
        _existing_store_state(path, options)
    if state == "new" and not _create_store_once(path, layout, options, store_attrs(index, options, layout, maps)):
        if _existing_store_state(path, options) == "complete":  # another part created it: same options?
            return _complete_summary(path, options)
    progress_dir.mkdir(parents=True, exist_ok=True)
    todo = [(k, k * per) for k in mine if k not in done]
    samples_of = lambda k: min(per, len(index) - k * per)  # noqa: E731
    desc = f"prepare {options.split}" + (f" part {options.part[0]}/{options.part[1]}" if options.part else "")
    bar = tqdm(total=sum(samples_of(k) for k in mine), initial=sum(samples_of(k) for k in done),
               desc=desc, unit="sample", disable=not options.progress, dynamic_ncols=True)
    try:
        _run_shards(todo, index, options, layout, bar, path, maps)
    finally:
        bar.close()
    if options.part is not None:
        return PrepareSummary(options.split, str(path), sum(samples_of(k) for k in mine), [],
                              directory_bytes(path), time.perf_counter() - started, len(done),
                              part=f"{options.part[0]}/{options.part[1]}", part_shards=len(mine))
    meta = finalize_store(path, progress_dir)
    return PrepareSummary(options.split, str(path), meta["num_valid"], meta["skipped"], directory_bytes(path),
                          time.perf_counter() - started, len(done))


def _finished_shards(checker: ShardChecker, shards: list[int], options: PrepareOptions) -> set[int]:
    """The shards of ``shards`` whose marker and store files check out (the store's files
    only, ``options.lookup_threads`` shards at a time)."""
    with tqdm(total=len(shards), desc="checking finished shards", unit="shard", disable=not options.progress,
              dynamic_ncols=True) as bar:
        problems = map_in_threads(checker.problem, shards, options.lookup_threads, bar)
    return {k for k, why in zip(shards, problems) if why is None}


def _complete_summary(path: Path, options: PrepareOptions) -> PrepareSummary:
    meta = read_car1_attrs(path)
    shutil.rmtree(progress_path(options.out, options.split), ignore_errors=True)
    return PrepareSummary(options.split, str(path), meta["num_valid"], meta["skipped"], directory_bytes(path),
                          0.0, 0, already_complete=True)


# --------------------------------------------------------------------------- fail fast


class PrepareAborted(Exception):
    """A worker (or the writing process) failed for a reason other than bad input: a full
    disk, no memory, a killed worker, a zarr write error. The message is one line; the
    command line exits with ``exit_code``."""

    exit_code = 3


def _resumable(path: Path, options: PrepareOptions) -> str:
    again = "run the same command again" + (" (the same --part)" if options.part else "")
    return f"the partial store {path} is resumable: {again}"


def _abort_error(err: BaseException, shard: int, path: Path, options: PrepareOptions) -> Exception:
    """One clear line for whatever stopped shard ``shard``."""
    if isinstance(err, SampleError):
        return Car1InputError(f"{err}; {_resumable(path, options)} once the file is fixed or restored, "
                              f"or pass --on-error skip to leave such samples out")
    if isinstance(err, Car1InputError):
        return Car1InputError(f"{err}; {_resumable(path, options)}")
    if isinstance(err, BrokenProcessPool):
        what = ("a worker process died while preparing shards (killed by a signal: the out-of-memory killer? "
                "try fewer --workers)")
    elif isinstance(err, MemoryError):
        what = f"out of memory preparing shard {shard} (try fewer --workers)"
    elif isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        where = f" writing {err.filename}" if err.filename else ""
        what = f"disk full{where} while preparing shard {shard} (free space under {path.parent})"
    elif isinstance(err, OSError):
        what = f"{err.strerror or err} {err.filename or ''} while preparing shard {shard} (OSError {err.errno})".replace("  ", " ")
    else:
        what = f"{type(err).__name__} while preparing shard {shard}: {' '.join(str(err).split())}"  # one line
    return PrepareAborted(f"{what}; queued shards were cancelled; {_resumable(path, options)}")


def _run_shards(todo, index: NuScenesIndex, options: PrepareOptions, layout: StoreLayout, bar, path: Path,
                maps: dict[str, MapExpansion] | None = None) -> None:
    """Write the shards ``todo`` [(k, start)]; the first error of any kind stops everything
    at once (queued shards cancelled, running workers terminated: their shards have no
    marker and are redone on resume) and is raised as one clear line."""
    per = options.samples_per_shard
    if options.workers == 1 or len(todo) <= 1:
        _init_worker(None)
        for k, start in todo:
            try:
                marker = write_shard(k, start, index.samples.span(start, start + per), options, layout, maps)
            except Exception as err:
                raise _abort_error(err, k, path, options) from None
            bar.update(marker["samples"])
        return
    context = mp.get_context("forkserver")  # workers start from a clean interpreter: no table columns inherited
    with context.Manager() as manager:
        ticks = manager.Queue()
        pool = cf.ProcessPoolExecutor(max_workers=min(options.workers, len(todo)), mp_context=context,
                                      initializer=_init_worker, initargs=(ticks, maps))
        try:
            # a shard's samples go as columns (SampleColumns.span): its SampleInfo are built in the worker
            shard_of = {pool.submit(_write_shard_in_worker, k, start, index.samples.span(start, start + per), options,
                                    layout): k
                        for k, start in todo}
            pending = set(shard_of)
            while pending:
                finished, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
                _drain(ticks, bar)
                for future in finished:
                    if future.exception() is not None:
                        raise _abort_error(future.exception(), shard_of[future], path, options) from None
            _drain(ticks, bar)
        except BaseException:
            _stop_now(pool)
            raise
        pool.shutdown(wait=True)


def _stop_now(pool: cf.ProcessPoolExecutor) -> None:
    """Cancel the queued shards and end the running ones now, rather than letting
    ``shutdown`` wait for every shard already handed to a worker."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=10)


def _drain(ticks, bar) -> None:
    while True:
        try:
            bar.update(ticks.get_nowait())
        except queue.Empty:
            return
        except (EOFError, OSError):  # the manager is gone (the parent is stopping)
            return


# --------------------------------------------------------------------------- present and whole

class ShardChecker:
    """Whether shard ``k`` (samples k*per .. k*per+per) of a store is present and whole in
    every array: its marker exists, was written with the store's options and is consistent
    (start, sample count, one entry per array), and each array's file k is present and whole
    (``ArrayReader.file_problem``: all-zero files are written too, so a missing one is
    damage) and indexes at least the marker's rows that are not all zero."""

    def __init__(self, path: Path, progress_dir: Path):
        self.path, self.progress_dir = Path(path), Path(progress_dir)
        self.meta = read_car1_attrs(path)
        self.num_samples = int(self.meta["num_samples"])
        self.per = int(self.meta["samples_per_shard"])
        self.num_shards = -(-self.num_samples // self.per)
        names = sorted(str(p.parent.relative_to(self.path)) for p in self.path.glob("*/*/zarr.json"))
        self.readers = {name: ArrayReader(self.path, name) for name in names}
        for name, reader in self.readers.items():
            if not reader.direct or reader.rows_per_file != self.per:
                raise RuntimeError(f"{path}/{name}: files of {reader.rows_per_file} samples; prepare writes one whole "
                                   f"shard of {self.per} samples per worker, so it needs files of {self.per}")

    def marker(self, k: int) -> dict | None:
        try:
            return json.loads((self.progress_dir / f"shard-{k:06d}.json").read_text())
        except (OSError, ValueError):
            return None

    def problem(self, k: int) -> str | None:
        """None when shard k is present and whole, else what is wrong."""
        marker = self.marker(k)
        rows = min(self.per, self.num_samples - k * self.per)
        if marker is None:
            return "no marker"
        if (marker.get("options_hash") != self.meta["options_hash"] or marker.get("start") != k * self.per
                or marker.get("samples") != rows or set(marker.get("nonzero_rows", ())) != set(self.readers)):
            return "marker of another attempt"
        for name, reader in self.readers.items():
            why = reader.file_problem(k, min_chunks=marker["nonzero_rows"][name])
            if why:
                return f"{name}: {why}"
        return None


def _shard_ranges(shards: list[int]) -> str:
    """[1, 2, 3, 7] -> '1-3, 7'."""
    out, run = [], []
    for k in shards:
        if run and k != run[-1] + 1:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
            run = []
        run.append(k)
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


def finalize_store(path: Path, progress_dir: Path) -> dict:
    """Check that every shard of every array is present and whole (``ShardChecker``), then
    mark the store complete (one atomic write of zarr.json) and drop the markers. Missing or
    damaged shards: Car1InputError naming them."""
    import zarr

    checker = ShardChecker(path, progress_dir)
    problems = {k: why for k in range(checker.num_shards) if (why := checker.problem(k))}
    if problems:
        first = next(iter(problems))
        raise Car1InputError(
            f"{path}: {len(problems)} of {checker.num_shards} shards missing or incomplete: "
            f"{_shard_ranges(sorted(problems))} (shard k holds samples k*{checker.per}.. and belongs to part k mod N; "
            f"shard {first}: {problems[first]}); run the parts that own them again, then --finalize")
    markers = [checker.marker(k) for k in range(checker.num_shards)]
    skipped = [s for m in markers for s in m["skipped"]]
    group = zarr.open_group(str(path), mode="r+")
    meta = dict(group.attrs["car1"])
    meta.update(complete=True, skipped=skipped, num_valid=checker.num_samples - len(skipped),
                radar_points_total=int(sum(m["radar_points"] for m in markers)))
    group.attrs["car1"] = meta  # zarr writes zarr.json to a temporary file and renames it: atomic
    shutil.rmtree(progress_dir, ignore_errors=True)
    return meta


def finalize_split(options: PrepareOptions) -> PrepareSummary:
    """``car1 prepare ... --finalize``: no devkit, no preparing; the store of every part
    checked and marked complete."""
    started = time.perf_counter()
    path = store_path(options.out, options.split)
    if options.map == "auto" and path.exists():  # auto is what the parts resolved it to
        options = replace(options, map="on" if stored_content_options(path).get("map") else "off")
    state = _existing_store_state(path, options)
    if state == "new":
        raise Car1InputError(f"{path}: no store to finalize; run the parts first (car1 prepare ... --part I/N)")
    if state == "complete":
        return _complete_summary(path, options)
    meta = finalize_store(path, progress_path(options.out, options.split))
    return PrepareSummary(options.split, str(path), meta["num_valid"], meta["skipped"], directory_bytes(path),
                          time.perf_counter() - started, 0)


def prepare(options: PrepareOptions, splits: list[str] | None = None) -> list[PrepareSummary]:
    """Prepare each split of ``options.split`` (comma-separated): the tables are read once,
    and let go before any worker starts."""
    options.validate()
    names = splits or [s.strip() for s in options.split.split(",") if s.strip()]
    if not names:
        raise Car1InputError("--split: give at least one split name")
    per_split = [PrepareOptions(**{**asdict(options), "split": name}) for name in names]
    if options.finalize:
        return [finalize_split(split_options) for split_options in per_split]
    indexes = _build_indexes(options, names)
    release_freed_memory()
    # the map expansions every split's scenes use, decoded once (before any store is touched)
    say = tqdm.write if options.progress else (lambda line: None)
    maps = resolve_maps(options.map, options.dataroot, [s.location for index in indexes for s in index.scenes], say)
    per_split = [replace(split_options, map="on" if maps is not None else "off") for split_options in per_split]
    return [prepare_split(index, split_options, maps) for index, split_options in zip(indexes, per_split)]


def release_freed_memory() -> None:
    """Free the tables and the decoder's records now, and give their pages back to the
    system, before any worker starts: freed, their memory would still count against the
    process (glibc keeps freed heap pages for reuse); malloc_trim returns them. The
    collector runs first for anything a cycle still holds."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the memory is free for this process only
        pass


def _build_indexes(options: PrepareOptions, names: list[str]) -> list[NuScenesIndex]:
    """The plain-data index of each split. The tables (about 1.3 GB of columns for trainval)
    live only in this function's frame: nothing returned refers to them."""
    with tqdm(total=table_bytes(options.dataroot, options.version), desc="reading tables", unit="B", unit_scale=True,
              disable=not options.progress, dynamic_ncols=True) as bar:
        tables = load_tables(options.dataroot, options.version, progress=bar.update)
    known = set(tables.category_name.tolist())
    unknown = sorted(set(options.vehicle_categories or ()) - known)
    if unknown:
        raise Car1InputError(f"--vehicle-categories: {', '.join(unknown)} not in this dataroot's category table "
                             f"(known: {', '.join(sorted(known))})")
    return [build_index(options.dataroot, options.version, name, radar_sweeps=options.radar_sweeps,
                        limit=options.limit, tables=tables) for name in names]
