"""A torch Dataset over a prepared store: CaR1 training samples, augmented exactly.

Memory: everything small (tokens, calibration, counts, box footprints, visibility, vehicle
flags) is read once, when the dataset is made, into a few flat numpy arrays
(``car1_data.store.layout.StoreTables``): no per-sample Python objects, so forked DataLoader workers
share those pages and never copy them (refcount writes touch only the few array headers). The
store's readers are made lazily in each process (nothing opened before a fork is reused).

Per sample the store is read twice: the 6 JPEGs (one call, sliced to the longest) and the
radar points (rows ``[:count]``; CaR1's features are encoded from the kept points);
the stored label maps are read (2 more calls) only when the BEV transform is the identity and
the label protocol is ``exact``, otherwise targets are rasterised from the footprints held in memory.

Randomness: each sample draws from its own generator seeded by (seed, epoch, index), so the
same seed, epoch and index give the same sample whichever worker (or how many) loads it.
"""
from __future__ import annotations

import contextlib
import math
import os
import threading
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import simplejpeg
from torch.utils.data import Dataset

from car1_data.training.augment import (
    BevAugConfig,
    ImageAugConfig,
    ImageAugParams,
    bev_labels,
    bev_transform,
    check_bev_transform,
    check_modality_dropout,
    decode_eighths,
    draw_modality_dropout,
    eval_image_augmentation,
    image_pixel_transform,
    normalise_rgb_into,
    planes_into,
    sample_bev_augmentation,
    sample_image_augmentation,
    transform_cameras,
    transform_footprints,
    transform_radar,
    warp_image,
)
from car1_data.training.corruptions import Corruption
from car1_data.conventions import CAMERA_ORDER, GRID_200, GRID_256, MAP_DIVIDER_HALF_WIDTH, MAP_PROTOCOLS, RADAR_POINT_COLUMNS, BevGrid
from car1_data.errors import Car1InputError
from car1_data.nuscenes.images import dct_scaled_size, scale_matrix
from car1_data.labels import (LabelProtocol, cover_from_visibility_map, protocol_boxes, protocol_by_name, protocol_cover,
                              protocol_labels)
from car1_data.nuscenes.radar_accumulate import encode_radar_features
from car1_data.nuscenes.radar_pcd import RadarFilter, radar_filter_by_name, radar_keep_mask
from car1_data.training import radar_history
from car1_data.store.layout import ProcessReaders, StoreTables, read_car1_attrs
from car1_data.map_layers import local_map_from_arrays, map_view, rasterise_map_grids, bev_augmentation_reach

LABEL_GRIDS: tuple[BevGrid, ...] = (GRID_200, GRID_256)
# "float32": ImageNet-normalised RGB, ready for the network; "uint8": RGB 0..255, 4x fewer
# bytes to collate, pin and copy; the network normalises it on its device (CaR1.forward).
IMAGE_DTYPES: tuple[str, ...] = ("float32", "uint8")
_COLUMN = {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}
_PROCESS_STATE_LOCK = threading.Lock()


class Car1Dataset(Dataset):
    """Samples of a prepared store as dicts of numpy arrays (``collate`` makes batches).

    ``augment`` turns on CaR1's image and BEV augmentations (train); off, images get the
    fixed eval resize and crop and M is the identity. ``radar_filter`` is ``"devkit"``
    (CaR1's default) or ``"none"`` or a RadarFilter; ``max_radar_points`` caps the points
    per sample (a random subset, drawn from the sample's generator). ``sample_indices``
    restricts the dataset to these positions among the store's valid samples.

    ``image_dtype`` is ``"float32"`` (ImageNet-normalised, the network's input) or ``"uint8"``
    (RGB 0..255; the network normalises it on its device: what the trainer uses on the CPU).
    ``warp_images=False`` leaves the image warp to the training device: samples carry
    ``stored_images`` (6, h, w, 3) uint8 RGB, the decoded stored JPEGs, instead of ``images``,
    and ``car1_data.training.device_images.finish_images`` warps them with ``image_transform`` there
    (what the trainer does on a GPU: the decode is then the loader's only image work).

    ``modality_dropout`` P > 0: each sample carries ``modality_present`` (2,) bool [camera,
    radar], one of them dropped with probability P (augment.draw_modality_dropout; the model
    then runs that sample without it).

    ``corruption`` (car1_data.training.corruptions): applied to every sample's decoded images
    and its radar points before their features are encoded (``car1 eval --corruptions``).

    ``radar_sweeps`` keeps each radar's newest K sweeps only (``car1 eval --radar-sweeps``);
    ``sweep_dropout`` P: with probability P a sample's radars keep only their newest k sweeps, k
    uniform in 1..the store's sweeps, from a generator of its own (car1_data.training.radar_history).

    ``map_protocol`` "bevfusion" | "exact": samples carry the map layers ``map_200`` /
    ``map_256`` (6, n, n) uint8 in MAP_CLASSES order, in the cells of ``target_*``: the store's
    rasters for a sample as stored, else rasterised from its stored map geometry at the
    augmented view (a store prepared without map layers is refused, naming ``--map on``);
    None: no map layers. ``map_grids``: the grids whose map layers samples carry (names of
    GRID_200 / GRID_256; the trainer asks only for those its model's heads predict on: an
    augmented sample's rasterisation is a per-grid cost).

    An index is a position (int) or an ``(epoch, position)`` pair; the loader's sampler sends
    pairs so persistent workers see the current epoch without being told.
    """

    def __init__(self, store_path: str | Path, augment: bool = False, *, image_aug: ImageAugConfig = ImageAugConfig(),
                 bev_aug: BevAugConfig = BevAugConfig(), radar_filter: str | RadarFilter = "devkit",
                 max_radar_points: int | None = None, seed: int = 0, sample_indices: Sequence[int] | None = None,
                 image_dtype: str = "float32", warp_images: bool = True, label_protocol: str = "exact",
                 extra_label_protocols: Sequence[str] = (), modality_dropout: float = 0.0,
                 corruption: Corruption | None = None, radar_sweeps: int | None = None,
                 sweep_dropout: float = 0.0, map_protocol: str | None = None,
                 map_grids: Sequence[str] = (GRID_200.name, GRID_256.name)):
        self.store_path = str(store_path)
        self.modality_dropout = check_modality_dropout(modality_dropout)
        self.corruption = corruption
        self.warp_images = bool(warp_images)
        if image_dtype not in IMAGE_DTYPES:
            raise Car1InputError(f"image_dtype {image_dtype!r}: choose one of {', '.join(IMAGE_DTYPES)}")
        self.image_dtype = image_dtype
        self.augment = bool(augment)
        image_aug.validate()
        bev_aug.validate()
        self.image_aug = image_aug
        self.bev_aug = bev_aug
        if isinstance(radar_filter, str):
            try:
                radar_filter = radar_filter_by_name(radar_filter)
            except ValueError as err:
                raise Car1InputError(f"radar_filter: {err}") from None
        self.radar_filter = radar_filter
        if max_radar_points is not None and max_radar_points < 1:
            raise Car1InputError(f"max_radar_points {max_radar_points}: must be at least 1 (or None for no cap)")
        self.max_radar_points = max_radar_points
        # each radar's newest radar_sweeps sweeps only (None: all); sweep_dropout: see radar_history
        self.radar_sweeps = radar_history.check_radar_sweeps(radar_sweeps, self.store_path)
        self.sweep_dropout = radar_history.check_sweep_dropout(sweep_dropout)
        self.stored_sweeps = radar_history.stored_sweeps(self.store_path)
        self.seed = int(seed)
        self.epoch = 0
        self.store_identity = store_identity(self.store_path)
        self.tables = StoreTables.read(self.store_path)
        # map layers (map_200, map_256) under this protocol; None: none
        self.map_protocol = check_map_protocol(map_protocol, self.store_path, bev_aug if self.augment else None)
        self.map_grids = check_map_grids(map_grids)
        try:
            self.label_protocol = protocol_by_name(label_protocol)
            self.extra_label_protocols = tuple(protocol_by_name(name) for name in extra_label_protocols)
        except ValueError as err:
            raise Car1InputError(f"label_protocol: {err}") from None
        # per protocol, which of the store's boxes it labels (one bool per box, shared by forked workers)
        names = np.asarray(self.tables.category_names + ("",))[self.tables.category]
        self.protocol_boxes = {p.name: protocol_boxes(p, names, self.tables.lidar_radar_points, self.tables.is_vehicle)
                               for p in (self.label_protocol, *self.extra_label_protocols)}
        # the original 1600x900 -> stored image scaling (about the image edges), per axis
        self.image_scale = stored_image_scale_attr(self.store_path)
        # the GPU-warp path ships one decoded size per store: the decode scale that covers the
        # largest resize the augmentation may draw (the CPU warp picks one per camera)
        largest = image_aug.resize_range[1] if self.augment else image_aug.eval_resize
        self.device_eighths = decode_eighths(largest, self.image_scale)
        rows = self.tables.valid_rows
        if sample_indices is not None:
            positions = np.asarray(sample_indices, dtype=np.int64)
            if positions.size and (positions.min() < 0 or positions.max() >= len(rows)):
                raise Car1InputError(f"sample_indices: positions must be in 0..{len(rows) - 1} (the store's valid samples)")
            rows = rows[positions]
        self.rows = rows
        self._process: ProcessReaders | None = None

    # ------------------------------------------------------------------ plumbing

    def __len__(self) -> int:
        return len(self.rows)

    def set_epoch(self, epoch: int) -> None:
        """Epoch used for plain int indices (the loader passes (epoch, index) pairs instead)."""
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_process"] = None  # zarr handles, readers and scratch buffers never cross processes
        return state

    def _state(self) -> ProcessReaders:
        """This process's handles, made on first use (and again after a fork)."""
        state = self._process
        if state is None or state.pid != os.getpid():
            with _PROCESS_STATE_LOCK:  # loader threads may arrive together
                state = self._process
                if state is None or state.pid != os.getpid():
                    state = self._process = ProcessReaders(self.store_path)
        return state

    def _array(self, name: str) -> Any:
        """A zarr array of the store (for tools; samples are read with ``_row``)."""
        return self._state().reader(name).zarr_array()

    def _row(self, name: str, row: int) -> np.ndarray:
        """One sample of a store array, read directly from its shard (see store.ArrayReader)."""
        return self._state().reader(name).row(row)

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A uint8 scratch array of this thread, reused from sample to sample: a fresh
        multi-MB array costs its page faults on every sample (a third of a warp's time)."""
        scratch = self._state().scratch.__dict__
        buffer = scratch.get(name)
        if buffer is None or buffer.shape != shape:
            buffer = scratch[name] = np.empty(shape, dtype=np.uint8)
        return buffer

    def decoded_size(self, row: int, cam: int, eighths: int = 8) -> tuple[int, int]:
        """(w, h) of a stored image decoded at eighths/8 (rounded up, as libjpeg-turbo does)."""
        return dct_scaled_size(tuple(int(v) for v in self.tables.image_size[row, cam]), eighths)

    def decoded_scale(self, eighths: int) -> tuple[float, float]:
        """(sx, sy) of a stored image decoded at eighths/8, relative to the original 1600x900."""
        return self.image_scale[0] * eighths / 8, self.image_scale[1] * eighths / 8

    def decode_image(self, blob: np.ndarray, row: int, cam: int, out: np.ndarray | None = None,
                     eighths: int = 8) -> np.ndarray:
        """A stored JPEG -> RGB uint8 decoded at eighths/8 of the stored size (libjpeg-turbo's
        DCT-scaled decode: exactly that scaling about the image edges, rounded-up size), into
        ``out`` or else this process's scratch buffer (valid until the next call). At 8/8 the
        same pixels as cv2.imdecode, straight into a given buffer and in RGB."""
        w, h = self.decoded_size(row, cam, eighths)
        try:
            # the file's own size first: libjpeg-turbo sizes its buffers by it (a crafted header: gigabytes)
            height, width, _, _ = simplejpeg.decode_jpeg_header(blob)
            if (width, height) != tuple(int(v) for v in self.tables.image_size[row, cam]):
                raise ValueError(f"a {width}x{height} JPEG, camera/image_size says "
                                 f"{'x'.join(str(int(v)) for v in self.tables.image_size[row, cam])}")
            buffer = self._buffer(f"decoded {w}x{h}", (h, w, 3)) if out is None else out
            image = simplejpeg.decode_jpeg(blob, "RGB", min_width=w, min_height=h, buffer=buffer)
            if image.shape != (h, w, 3):
                raise ValueError(f"decoded size {image.shape[1]}x{image.shape[0]} at {eighths}/8, camera/image_size "
                                 f"{tuple(self.tables.image_size[row, cam])} gives {w}x{h}")
            return image
        except ValueError as err:
            reader = self._state().reader("camera/jpeg")
            k, j = divmod(row, reader.rows_per_file)
            raise Car1InputError(f"{reader.file(k)}: chunk {j} (camera/jpeg row {row}) camera {CAMERA_ORDER[cam]} "
                                 f"cannot be decoded ({err}); run car1 inspect --verify on the store") from None

    def rng(self, index: int, epoch: int) -> np.random.Generator:
        """The sample's own generator: depends only on (seed, epoch, index)."""
        return np.random.default_rng([self.seed, int(epoch), int(index)])

    def token(self, index: int) -> str:
        return self.tables.tokens[self.rows[index]].decode("ascii")

    # ------------------------------------------------------------------ a sample

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        with self._reading_the_store():
            return self._sample(key)

    def __getitems__(self, keys: Sequence[int | tuple[int, int]]) -> list[dict[str, Any]]:
        """A batch's samples (torch's fetcher calls this)."""
        with self._reading_the_store():
            return self._samples(keys)

    @contextlib.contextmanager
    def _reading_the_store(self):
        """Samples come only from the store this dataset opened: one deleted, replaced or
        rewritten under a running loader stops it with one line naming the store (checked
        after each read, so no batch mixes two stores), and a store file gone missing is
        named (a complete store's zarr.json is never rewritten: any change is from outside)."""
        try:
            yield
        except (Car1InputError, OSError) as err:
            self._check_store_unchanged()  # a read failed because the store went away: say that
            if isinstance(err, FileNotFoundError):
                raise Car1InputError(f"{err.filename}: a file of the store is missing (store damaged); "
                                     f"car1 inspect {self.store_path} --verify lists what is lost") from None
            raise
        self._check_store_unchanged()

    def _check_store_unchanged(self) -> None:
        if store_identity(self.store_path) != self.store_identity:
            raise Car1InputError(f"{self.store_path}: deleted, replaced or rewritten while being read (its zarr.json changed); "
                                 "put the store back (or prepare it again) and run the same command again")

    def _samples(self, keys: Sequence[int | tuple[int, int]]) -> list[dict[str, Any]]:
        """Without the warp, a batch's decoded images are decoded straight into one (B, 6, h, w, 3)
        array that ``collate`` passes on without stacking (a 10-MB copy per sample saved)."""
        positions = [int(k[1] if isinstance(k, tuple) else k) for k in keys]
        sizes = self.tables.image_size[self.rows[positions]]  # (B, 6, 2) stored (w, h)
        if self.warp_images or not positions or (sizes != sizes[0, 0]).any():
            return [self._sample(k) for k in keys]
        w, h = dct_scaled_size(tuple(int(v) for v in sizes[0, 0]), self.device_eighths)
        batch_images = np.empty((len(keys), len(CAMERA_ORDER), h, w, 3), dtype=np.uint8)
        return [self._sample(k, batch_images[i]) for i, k in enumerate(keys)]

    def _sample(self, key: int | tuple[int, int], stored_out: np.ndarray | None = None) -> dict[str, Any]:
        epoch, index = (key if isinstance(key, tuple) else (self.epoch, key))
        if not 0 <= int(index) < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        rng = self.rng(index, epoch)
        if self.augment:
            # draw order is fixed (BEV, then cameras in CAMERA_ORDER): part of the seeding contract
            bev = sample_bev_augmentation(rng, self.bev_aug)
            M, flips = bev_transform(bev), (bev.flip_x, bev.flip_y)
            image_params = [sample_image_augmentation(rng, self.image_aug) for _ in CAMERA_ORDER]
        else:
            M, flips = np.eye(4), (False, False)
            image_params = [eval_image_augmentation(self.image_aug)] * len(CAMERA_ORDER)
        dropped_to = radar_history.sweep_dropout_keep(self.seed, epoch, index, self.sweep_dropout, self.stored_sweeps)
        sample = self.load(int(index), M, image_params, rng, stored_out, sweeps=dropped_to, bev_flips=flips)
        if self.modality_dropout > 0:
            sample["modality_present"] = draw_modality_dropout(self.seed, epoch, index, self.modality_dropout)
        return sample

    def load(self, index: int, M: np.ndarray, image_params: Sequence[ImageAugParams],
             rng: np.random.Generator | None = None, stored_out: np.ndarray | None = None,
             sweeps: int | None = None, bev_flips: tuple[bool, bool] | None = None) -> dict[str, Any]:
        """Sample ``index`` under a given BEV transform M and per-camera image augmentations
        (``stored_out``: where to decode the stored images when not warping; ``sweeps``: each
        radar's newest so many sweeps only, besides the dataset's ``radar_sweeps``; ``bev_flips``:
        the flips M was built with, for the map layers: see map_layers.map_view)."""
        M = check_bev_transform(M)
        row = int(self.rows[index])
        tables = self.tables
        fw, fh = self.image_aug.final_size

        # images: one read for all six, sliced to the longest JPEG of this sample
        sizes = tables.jpeg_size[row]
        blobs = self._row("camera/jpeg", row)
        transforms = np.empty((len(CAMERA_ORDER), 3, 3), dtype=np.float64)
        decode_scales = np.empty(len(CAMERA_ORDER), dtype=np.float64)  # M/8 of each camera's decode
        if not self.warp_images:  # decoded straight into the sample (one size for all); the device warps
            if (tables.image_size[row] != tables.image_size[row, 0]).any():
                raise Car1InputError(f"{self.store_path}: row {row} has cameras of different stored sizes; "
                                     "use warp_images=True")
            eighths = self.device_eighths
            w, h = self.decoded_size(row, 0, eighths)
            shape = (len(CAMERA_ORDER), h, w, 3)
            images = stored_out if stored_out is not None and stored_out.shape == shape else np.empty(shape, np.uint8)
            for cam, params in enumerate(image_params):
                self.decode_image(blobs[cam, : sizes[cam]], row, cam, out=images[cam], eighths=eighths)
                self._corrupt_image(images[cam], row, cam, eighths)
                transforms[cam] = image_pixel_transform(params, (w, h), image_scale=self.decoded_scale(eighths))
                decode_scales[cam] = eighths / 8
        else:
            images = np.empty((len(CAMERA_ORDER), 3, fh, fw), dtype=self.image_dtype)
            warped = self._buffer("warped", (fh, fw, 3))
            for cam, params in enumerate(image_params):
                # the cheapest decode that still covers this camera's resize: 1/2 of an original file for
                # resize < 0.5, else whole (libjpeg-turbo's 5/8..7/8 decode slower than the full size)
                eighths = decode_eighths(params.resize, self.image_scale, fastest=True)
                stored = self._corrupt_image(self.decode_image(blobs[cam, : sizes[cam]], row, cam, eighths=eighths),
                                             row, cam, eighths)
                transforms[cam] = image_pixel_transform(params, (stored.shape[1], stored.shape[0]),
                                                        image_scale=self.decoded_scale(eighths))
                decode_scales[cam] = eighths / 8
                warp_image(stored, transforms[cam], (fw, fh), out=warped)
                if self.image_dtype == "uint8":
                    planes_into(warped, images[cam])
                else:
                    normalise_rgb_into(warped, images[cam])

        points, features = self.radar(row, rng, sweeps)
        points, features = transform_radar(points, features, M)
        sample: dict[str, Any] = {
            "images" if self.warp_images else "stored_images": images,
            # K and A of the image as decoded (the stored K scaled by M/8, exactly: see images.py);
            # A·K, all the network uses, is the same whatever the decode scale
            "intrinsics": (decoded_intrinsics(tables.intrinsics[row], decode_scales)).astype(np.float32),
            "image_transform": transforms.astype(np.float32),
            "cam_to_ref": transform_cameras(tables.cam_to_ref[row], M).astype(np.float32),
            "bev_transform": M.astype(np.float32),
            "radar_points": points,
            "radar_features": features,
            "token": tables.tokens[row].decode("ascii"),
        }
        covers: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        for grid in LABEL_GRIDS:
            covers[self.label_protocol.name, grid.name] = self.label_cover(row, M, grid, self.label_protocol)
            target, valid = protocol_labels(self.label_protocol, *covers[self.label_protocol.name, grid.name])
            sample[f"target_{grid.name}"] = target[None]
            sample[f"valid_{grid.name}"] = valid[None]
        for protocol in self.extra_label_protocols:
            cover = covers.get((protocol.name, GRID_200.name)) or self.label_cover(row, M, GRID_200, protocol)
            target, valid = protocol_labels(protocol, *cover, variant="vis40")
            sample[f"target_200@{protocol.name}"] = target[None]
            sample[f"valid_200@{protocol.name}"] = valid[None]
        if self.map_protocol is not None:
            sample.update(self.map_layers(row, M, bev_flips))
        return sample

    def radar(self, row: int, rng: np.random.Generator | None, sweeps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(points, features) of a store row: each radar's newest ``sweeps`` (and at most the
        dataset's ``radar_sweeps``) sweeps, after the radar filter and the point cap.

        Features are CaR1's encoding of the kept points (``encode_radar_features``); the store
        holds no features: encoding costs about what reading them would (docs/cache-format.md)."""
        count = int(self.tables.radar_count[row])
        points = self._row("radar/points", row)[:count]
        newest = radar_history.sweeps_kept(self.radar_sweeps, sweeps)
        if newest is not None:
            points = points[radar_history.newest_sweeps_mask(points, newest)]
        keep = radar_keep_mask(points[:, _COLUMN["invalid_state"]], points[:, _COLUMN["dyn_prop"]],
                               points[:, _COLUMN["ambig_state"]], self.radar_filter)
        points = points[keep]
        cap = self.max_radar_points
        if cap is not None and len(points) > cap:
            rng = rng if rng is not None else np.random.default_rng([self.seed, row])
            points = points[np.sort(rng.choice(len(points), cap, replace=False))]  # sorted: keeps sensor/sweep order
        if self.corruption is not None:
            points = self.corruption.radar(points, self.tables.tokens[row].decode("ascii"))
        return points, encode_radar_features(points)

    def _corrupt_image(self, image: np.ndarray, row: int, cam: int, eighths: int) -> np.ndarray:
        """A decoded image under the dataset's corruption (in place), or as it is."""
        if self.corruption is not None:
            scale = sum(self.decoded_scale(eighths)) / 2  # decoded pixels per original pixel
            self.corruption.image(image, self.tables.tokens[row].decode("ascii"), cam, len(CAMERA_ORDER), scale)
        return image

    def boxes(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(footprints float32 (n, 4, 2) as stored, visibility, is_vehicle) of a store row."""
        lo, hi = self.tables.box_offsets[row], self.tables.box_offsets[row + 1]
        return self.tables.footprints[lo:hi], self.tables.visibility[lo:hi], self.tables.is_vehicle[lo:hi]

    def rasterise_labels(self, row: int, M: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
        """(target, valid) of a store row on ``grid``, exact protocol, re-rasterised from footprints moved by M."""
        footprints, visibility, is_vehicle = self.boxes(row)
        return bev_labels(transform_footprints(footprints, M), visibility, is_vehicle, grid)

    def label_cover(self, row: int, M: np.ndarray, grid: BevGrid, protocol: LabelProtocol) -> tuple[np.ndarray, np.ndarray]:
        """(visible, faint) cover maps of a store row under ``protocol`` (labels.protocol_cover), from
        the footprints moved by M; exact under the identity reads the stored map (one call)."""
        if protocol.name == "exact" and np.array_equal(M, np.eye(4)):
            return cover_from_visibility_map(self._row(f"bev/visibility_{grid.name}", row))
        lo, hi = self.tables.box_offsets[row], self.tables.box_offsets[row + 1]
        footprints = transform_footprints(self.tables.footprints[lo:hi], M)
        return protocol_cover(protocol, footprints, self.tables.visibility[lo:hi],
                              self.protocol_boxes[protocol.name][lo:hi], grid)


    def map_layers(self, row: int, M: np.ndarray, flips: tuple[bool, bool] | None = None) -> dict[str, np.ndarray]:
        """``map_<grid>`` (6, n, n) uint8 of a store row on each of the dataset's map grids under
        its map protocol, in the cells of ``target_*``: as stored under the identity, else
        rasterised from the stored geometry at the view M gives (``flips``: those M was built with)."""
        protocol = self.map_protocol
        grids = tuple(grid for grid in (GRID_200, GRID_256) if grid.name in self.map_grids)
        if np.array_equal(M, np.eye(4)) and not any(flips or ()):
            return {f"map_{grid.name}": self._row(f"map/{protocol}_{grid.name}", row) for grid in grids}
        vertex_count, ring_count = int(self.tables.map_vertex_count[row]), int(self.tables.map_ring_count[row])
        square = self.tables.map_square[row]
        try:
            local = local_map_from_arrays({"map_square": square, "map_vertices": self._row("map/vertices", row)[:vertex_count],
                                           "map_rings": self._row("map/rings", row)[:ring_count]})
        except ValueError as err:
            raise Car1InputError(f"{self.store_path}: row {row} of map/rings: {err} (damaged store); prepare it again") from None
        view = map_view(self.tables.ego_to_global[row], M, flips)
        # every cell the view shows must lie in the square the geometry was clipped to
        reach = (math.hypot(view.x - square[0], view.y - square[1]) + GRID_256.extent / view.scale * math.sqrt(0.5)
                 + MAP_DIVIDER_HALF_WIDTH)
        if reach > square[2]:
            raise Car1InputError(f"{self.store_path}: row {row}: this BEV augmentation reaches {reach:.1f} m from the "
                                 f"ego, the store's map geometry {square[2]:.1f} m; use smaller BEV augmentation ranges")
        return {f"map_{grid.name}": layers for grid, layers in zip(grids, rasterise_map_grids(local, view, grids, protocol))}


def check_map_grids(map_grids: Sequence[str]) -> tuple[str, ...]:
    """``map_grids`` as a tuple of grid names, refused in one line unless a non-empty subset of
    the 200 and 256 grids."""
    names = (GRID_200.name, GRID_256.name)
    grids = tuple(str(name) for name in map_grids)
    if not grids or any(name not in names for name in grids) or len(set(grids)) < len(grids):
        raise Car1InputError(f"map_grids {list(map_grids)}: choose one or both of {', '.join(names)}")
    return grids


def check_map_protocol(map_protocol: str | None, store_path: str, bev_aug: BevAugConfig | None) -> str | None:
    """``map_protocol`` when the store holds map layers that serve it under ``bev_aug`` (None:
    not augmented); a one-line Car1InputError otherwise."""
    if map_protocol is None:
        return None
    if map_protocol not in MAP_PROTOCOLS:
        raise Car1InputError(f"map protocol {map_protocol!r}: choose one of {', '.join(MAP_PROTOCOLS)}")
    meta = read_car1_attrs(store_path).get("map")
    if not isinstance(meta, dict):
        raise Car1InputError(f"{store_path}: this store has no map layers; prepare it again with car1 prepare --map on "
                             "(it needs <dataroot>/maps/expansion/<location>.json, the nuScenes map expansion v1.3)")
    if bev_aug is not None:
        needed = bev_augmentation_reach(GRID_256.extent, bev_aug.scale_range[0], bev_aug.translation_std[:2])
        if needed > float(meta.get("half_size", 0.0)) + 1e-9:
            raise Car1InputError(f"{store_path}: its map geometry covers {meta.get('half_size')} m about the ego; the BEV "
                                 f"augmentation (scale from {bev_aug.scale_range[0]}, translation sd "
                                 f"{bev_aug.translation_std[:2]}) reaches {needed:.1f} m: use smaller ranges")
    return map_protocol


def stored_image_scale_attr(store_path: str) -> tuple[float, float]:
    """attrs car1.stored_image_scale: (sx, sy) in (0, 1], the stored image's scale of 1600x900."""
    value = read_car1_attrs(store_path).get("stored_image_scale")
    try:
        scale = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        scale = ()
    if len(scale) != 2 or not all(0 < s <= 1 for s in scale):
        raise Car1InputError(f"{store_path}: attrs car1.stored_image_scale {value!r} is no image scale (two numbers in "
                             "(0, 1]; damaged zarr.json); prepare the store again")
    return scale  # type: ignore[return-value]


def store_identity(store_path: str | Path) -> tuple[int, ...] | None:
    """What changes when a store is deleted, replaced or rewritten: its zarr.json's device,
    inode, size and modification time (None: gone)."""
    try:
        stat = os.stat(Path(store_path) / "zarr.json")
    except FileNotFoundError:
        return None
    return stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns


def decoded_intrinsics(intrinsics: np.ndarray, decode_scales: np.ndarray) -> np.ndarray:
    """(6, 3, 3) K of the stored images decoded at ``decode_scales`` (M/8 each): S(M/8) K."""
    out = np.empty_like(intrinsics, dtype=np.float64)
    for cam, scale in enumerate(decode_scales):
        out[cam] = scale_matrix(scale, scale) @ intrinsics[cam]
    return out
