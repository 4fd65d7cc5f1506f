"""A torch Dataset over a prepared store: CaR1 training samples, augmented exactly.

Memory: everything small (tokens, calibration, counts, box footprints, visibility, vehicle
flags) is read once, when the dataset is made (shards decoded directly: zarr's per-chunk
cost would take minutes on trainval), into a few flat numpy arrays
(``StoreTables``): no per-sample Python objects, so forked DataLoader workers share those
pages and never copy them (refcount writes touch only the few array headers). The zarr group
itself is opened lazily in each process (a handle opened before a fork is not reused).

Per sample the store is read twice: the 6 JPEGs (one call, sliced to the longest) and the
radar points (rows ``[:count]``; features are encoded from them, as prepare stored them);
the stored label maps are read (2 more calls) only when the BEV transform is the identity,
otherwise targets are re-rasterised from the footprints held in memory.

Randomness: each sample draws from its own generator seeded by (seed, epoch, index), so the
same seed, epoch and index give the same sample whichever worker (or how many) loads it.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import simplejpeg
from torch.utils.data import Dataset

from car1_data.augment import (
    BevAugConfig,
    ImageAugConfig,
    ImageAugParams,
    bev_labels,
    bev_transform,
    check_bev_transform,
    decode_eighths,
    eval_image_augmentation,
    image_pixel_transform,
    labels_from_visibility_map,
    normalise_rgb_into,
    planes_into,
    sample_bev_augmentation,
    sample_image_augmentation,
    transform_cameras,
    transform_footprints,
    transform_radar,
    warp_image,
)
from car1_data.conventions import CAMERA_ORDER, GRID_200, GRID_256, IMAGE_HEIGHT, IMAGE_WIDTH, RADAR_POINT_COLUMNS, BevGrid
from car1_data.errors import Car1InputError
from car1_data.images import dct_scaled_size, scale_matrix
from car1_data.radar_accumulate import encode_radar_features
from car1_data.radar_pcd import RadarFilter, radar_filter_by_name, radar_keep_mask
from car1_data.store import decode_token, open_store, read_car1_attrs

LABEL_GRIDS: tuple[BevGrid, ...] = (GRID_200, GRID_256)
# "float32": ImageNet-normalised RGB, ready for the network; "uint8": RGB 0..255, 4x fewer
# bytes to collate, pin and copy; the network normalises it on its device (CaR1.forward).
IMAGE_DTYPES: tuple[str, ...] = ("float32", "uint8")
_COLUMN = {name: k for k, name in enumerate(RADAR_POINT_COLUMNS)}


def read_whole_array(store_path: str | Path, name: str, array: Any) -> np.ndarray:
    """All of a store array, decoding its shards directly when they have the layout prepare
    writes (sharded, one sample per inner chunk, bytes-zstd-crc32c, index at the end);
    zarr otherwise. zarr-python spends ~0.5-1 ms per inner chunk, i.e. minutes for the
    small arrays of a trainval store; this reads each shard file once and decodes its chunks
    in a loop (checksums verified)."""
    try:
        return _read_shards(Path(store_path) / name, array)
    except _LayoutNotHandled:
        return np.asarray(array[:])


class ShardRowReader:
    """One sample (row) of a store array per call, read straight from its shard file: a
    pread of the chunk, its CRC32C checked, zstd-decoded. zarr-python's async machinery costs
    several ms per call; this is what the loader's per-sample reads need. Shard indexes are
    cached per process. Arrays not in prepare's layout fall back to zarr."""

    def __init__(self, store_path: str | Path, name: str, array: Any):
        self.path = Path(store_path) / name
        self.array = array
        self.indexes: dict[int, np.ndarray] = {}
        try:
            _check_layout(array)
            self.direct = True
        except _LayoutNotHandled:
            self.direct = False
        meta = array.metadata
        self.shape = tuple(meta.shape)
        self.per_shard = tuple(meta.chunk_grid.chunk_shape)[0]
        self.dtype = np.dtype(meta.dtype.to_native_dtype())
        self.fill = meta.fill_value

    def _file(self, shard: int) -> Path:
        return self.path.joinpath("c", str(shard), *(["0"] * (len(self.shape) - 1)))

    def _index(self, shard: int) -> np.ndarray:
        import google_crc32c

        index = self.indexes.get(shard)
        if index is None:
            file = self._file(shard)
            try:
                with open(file, "rb") as f:
                    f.seek(-(16 * self.per_shard + 4), os.SEEK_END)
                    raw = f.read()
            except FileNotFoundError:
                raise Car1InputError(f"{file}: shard file missing (store damaged); prepare the store again") from None
            if google_crc32c.value(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                raise Car1InputError(f"{file}: shard index checksum mismatch (corrupt store)")
            index = self.indexes[shard] = np.frombuffer(raw[:-4], dtype="<u8").reshape(self.per_shard, 2)
        return index

    def row(self, row: int) -> np.ndarray:
        if not self.direct:
            return np.asarray(self.array[row])
        import google_crc32c
        from numcodecs import Zstd

        shard, k = divmod(int(row), self.per_shard)
        offset, nbytes = (int(v) for v in self._index(shard)[k])
        if offset == 2**64 - 1:
            return np.full(self.shape[1:], self.fill, dtype=self.dtype)
        file = self._file(shard)
        with open(file, "rb") as f:
            chunk = os.pread(f.fileno(), nbytes, offset)
        if google_crc32c.value(chunk[:-4]) != int.from_bytes(chunk[-4:], "little"):
            raise Car1InputError(f"{file}: chunk {k} checksum mismatch (corrupt store)")
        return np.frombuffer(Zstd().decode(chunk[:-4]), dtype=self.dtype.newbyteorder("<")).reshape(self.shape[1:])


class _LayoutNotHandled(Exception):
    pass


def _check_layout(array: Any) -> None:
    """Raise _LayoutNotHandled unless the array has the layout prepare writes."""
    from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec

    meta = array.metadata
    shape = tuple(meta.shape)
    codecs = tuple(getattr(meta, "codecs", ()))
    if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec) or not shape:
        raise _LayoutNotHandled
    sharding = codecs[0]
    inner = tuple(type(c) for c in sharding.codecs)
    shard_shape = tuple(meta.chunk_grid.chunk_shape)
    if (inner != (BytesCodec, ZstdCodec, Crc32cCodec) or tuple(type(c) for c in sharding.index_codecs) != (BytesCodec, Crc32cCodec)
            or sharding.index_location.value != "end" or tuple(sharding.chunk_shape) != (1, *shape[1:])
            or shard_shape[1:] != shape[1:] or getattr(meta.chunk_key_encoding, "separator", None) != "/"
            or np.dtype(meta.dtype.to_native_dtype()).byteorder == ">"):
        raise _LayoutNotHandled


def _read_shards(path: Path, array: Any) -> np.ndarray:
    import google_crc32c
    from numcodecs import Zstd

    _check_layout(array)
    meta = array.metadata
    shape = tuple(meta.shape)
    shard_shape = tuple(meta.chunk_grid.chunk_shape)
    dtype = np.dtype(meta.dtype.to_native_dtype())
    out = np.full(shape, meta.fill_value, dtype=dtype)
    per_shard = shard_shape[0]
    zstd = Zstd()
    empty = np.uint64(2**64 - 1)
    for shard in range(-(-shape[0] // per_shard)):
        file = path.joinpath("c", str(shard), *(["0"] * (len(shape) - 1)))
        if not file.exists():  # prepare writes every shard whole: a missing one is lost data
            raise Car1InputError(f"{file}: shard file missing (store damaged); prepare the store again")
        blob = file.read_bytes()
        index_bytes = blob[-(16 * per_shard + 4):]
        if google_crc32c.value(index_bytes[:-4]) != int.from_bytes(index_bytes[-4:], "little"):
            raise Car1InputError(f"{file}: shard index checksum mismatch (corrupt store)")
        index = np.frombuffer(index_bytes[:-4], dtype="<u8").reshape(per_shard, 2)
        for k, (offset, nbytes) in enumerate(index):
            row = shard * per_shard + k
            if row >= shape[0] or offset == empty:
                continue
            chunk = blob[int(offset): int(offset) + int(nbytes)]
            if google_crc32c.value(chunk[:-4]) != int.from_bytes(chunk[-4:], "little"):
                raise Car1InputError(f"{file}: chunk {k} checksum mismatch (corrupt store)")
            out[row] = np.frombuffer(zstd.decode(chunk[:-4]), dtype=dtype.newbyteorder("<")).reshape(shape[1:])
    return out


_PROCESS_STATE_LOCK = threading.Lock()


class _ProcessState:
    """What a process opens of a store: the zarr group, one ShardRowReader per array (their
    shard indexes cached), and scratch buffers per thread (loader threads share the rest)."""

    def __init__(self, store_path: str):
        self.pid = os.getpid()
        self.store_path = store_path
        self.group = open_store(store_path)
        self.readers: dict[str, ShardRowReader] = {}
        self.lock = threading.Lock()
        self.scratch = threading.local()

    def reader(self, name: str) -> ShardRowReader:
        reader = self.readers.get(name)
        if reader is None:
            with self.lock:
                reader = self.readers.get(name)
                if reader is None:
                    reader = self.readers[name] = ShardRowReader(self.store_path, name, self.group[name])
        return reader


@dataclass(frozen=True)
class StoreTables:
    """The small per-sample arrays of a store, as flat numpy (indexed by store row).

    Boxes are packed without padding: sample row r owns ``box_offsets[r]:box_offsets[r+1]``.
    """

    num_rows: int
    valid_rows: np.ndarray  # int64 store rows with sample/valid == 1
    tokens: np.ndarray  # (rows,) fixed-width bytes "S32"
    intrinsics: np.ndarray  # (rows, 6, 3, 3) float64
    cam_to_ego: np.ndarray  # (rows, 6, 4, 4) float64
    image_size: np.ndarray  # (rows, 6, 2) int32 (w, h)
    jpeg_size: np.ndarray  # (rows, 6) int32
    radar_count: np.ndarray  # (rows,) int32
    box_offsets: np.ndarray  # (rows + 1,) int64
    footprints: np.ndarray  # (boxes, 4, 2) float32, as stored
    visibility: np.ndarray  # (boxes,) uint8
    is_vehicle: np.ndarray  # (boxes,) bool

    @classmethod
    def read(cls, group: Any, store_path: str | Path) -> "StoreTables":
        def whole(name: str) -> np.ndarray:
            return read_whole_array(store_path, name, group[name])

        meta = group.attrs["car1"]
        categories = list(meta["categories"])
        vehicle_index = np.array([c in set(meta["vehicle_categories"]) for c in categories] + [False], dtype=bool)
        box_count = whole("boxes/count").astype(np.int64)
        keep = np.arange(group["boxes/footprint"].shape[1])[None, :] < box_count[:, None]  # drop padding rows
        category = whole("boxes/category")[keep]
        tokens = whole("sample/token").astype(np.uint8)
        return cls(
            num_rows=len(box_count),
            valid_rows=np.flatnonzero(whole("sample/valid") == 1).astype(np.int64),
            tokens=np.array([decode_token(t) for t in tokens], dtype="S32"),
            intrinsics=whole("camera/intrinsics").astype(np.float64),
            cam_to_ego=whole("camera/cam_to_ego").astype(np.float64),
            image_size=whole("camera/image_size").astype(np.int32),
            jpeg_size=whole("camera/jpeg_size").astype(np.int32),
            radar_count=whole("radar/count").astype(np.int32),
            box_offsets=np.concatenate([[0], np.cumsum(box_count)]).astype(np.int64),
            footprints=whole("boxes/footprint").astype(np.float32)[keep],
            visibility=whole("boxes/visibility").astype(np.uint8)[keep],
            is_vehicle=vehicle_index[category],  # category -1 (padding) never survives `keep`
        )

    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray))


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
    and ``car1_data.device_images.finish_images`` warps them with ``image_transform`` there
    (what the trainer does on a GPU: the decode is then the loader's only image work).

    An index is a position (int) or an ``(epoch, position)`` pair; the loader's sampler sends
    pairs so persistent workers see the current epoch without being told.
    """

    def __init__(self, store_path: str | Path, augment: bool = False, *, image_aug: ImageAugConfig = ImageAugConfig(),
                 bev_aug: BevAugConfig = BevAugConfig(), radar_filter: str | RadarFilter = "devkit",
                 max_radar_points: int | None = None, seed: int = 0, sample_indices: Sequence[int] | None = None,
                 image_dtype: str = "float32", warp_images: bool = True):
        self.store_path = str(store_path)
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
        self.seed = int(seed)
        self.epoch = 0
        self.tables = StoreTables.read(open_store(self.store_path), self.store_path)
        self.image_scale = stored_image_scale(read_car1_attrs(self.store_path))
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
        self._process: _ProcessState | None = None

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

    def _state(self) -> "_ProcessState":
        """This process's handles, made on first use (and again after a fork)."""
        state = self._process
        if state is None or state.pid != os.getpid():
            with _PROCESS_STATE_LOCK:  # loader threads may arrive together
                state = self._process
                if state is None or state.pid != os.getpid():
                    state = self._process = _ProcessState(self.store_path)
        return state

    def _array(self, name: str) -> Any:
        """A zarr array of the store, opened once per process (each open reads metadata: ~ms)."""
        return self._state().reader(name).array

    def _row(self, name: str, row: int) -> np.ndarray:
        """One sample of a store array, read directly from its shard (see ShardRowReader)."""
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
            buffer = self._buffer(f"decoded {w}x{h}", (h, w, 3)) if out is None else out
            image = simplejpeg.decode_jpeg(blob, "RGB", min_width=w, min_height=h, buffer=buffer)
            if image.shape != (h, w, 3):
                raise ValueError(f"decoded size {image.shape[1]}x{image.shape[0]} at {eighths}/8, camera/image_size "
                                 f"{tuple(self.tables.image_size[row, cam])} gives {w}x{h}")
            return image
        except ValueError as err:
            raise Car1InputError(f"{self.store_path}: camera/jpeg row {row} camera {CAMERA_ORDER[cam]} "
                                 f"cannot be decoded ({err}); run car1 inspect --verify on the store") from None

    def rng(self, index: int, epoch: int) -> np.random.Generator:
        """The sample's own generator: depends only on (seed, epoch, index)."""
        return np.random.default_rng([self.seed, int(epoch), int(index)])

    def token(self, index: int) -> str:
        return self.tables.tokens[self.rows[index]].decode("ascii")

    # ------------------------------------------------------------------ a sample

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        return self._sample(key)

    def __getitems__(self, keys: Sequence[int | tuple[int, int]]) -> list[dict[str, Any]]:
        """A batch's samples (torch's fetcher calls this). Without the warp, their decoded
        images are decoded straight into one (B, 6, h, w, 3) array that ``collate`` passes on
        without stacking (a 10-MB copy per sample saved)."""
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
            M = bev_transform(sample_bev_augmentation(rng, self.bev_aug))
            image_params = [sample_image_augmentation(rng, self.image_aug) for _ in CAMERA_ORDER]
        else:
            M = np.eye(4)
            image_params = [eval_image_augmentation(self.image_aug)] * len(CAMERA_ORDER)
        return self.load(int(index), M, image_params, rng, stored_out)

    def load(self, index: int, M: np.ndarray, image_params: Sequence[ImageAugParams],
             rng: np.random.Generator | None = None, stored_out: np.ndarray | None = None) -> dict[str, Any]:
        """Sample ``index`` under a given BEV transform M and per-camera image augmentations
        (``stored_out``: where to decode the stored images when not warping)."""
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
                transforms[cam] = image_pixel_transform(params, (w, h), image_scale=self.decoded_scale(eighths))
                decode_scales[cam] = eighths / 8
        else:
            images = np.empty((len(CAMERA_ORDER), 3, fh, fw), dtype=self.image_dtype)
            warped = self._buffer("warped", (fh, fw, 3))
            for cam, params in enumerate(image_params):
                # the cheapest decode that still covers this camera's resize: 1/2 of an original file for
                # resize < 0.5, else whole (libjpeg-turbo's 5/8..7/8 decode slower than the full size)
                eighths = decode_eighths(params.resize, self.image_scale, fastest=True)
                stored = self.decode_image(blobs[cam, : sizes[cam]], row, cam, eighths=eighths)
                transforms[cam] = image_pixel_transform(params, (stored.shape[1], stored.shape[0]),
                                                        image_scale=self.decoded_scale(eighths))
                decode_scales[cam] = eighths / 8
                warp_image(stored, transforms[cam], (fw, fh), out=warped)
                if self.image_dtype == "uint8":
                    planes_into(warped, images[cam])
                else:
                    normalise_rgb_into(warped, images[cam])

        points, features = self.radar(row, rng)
        points, features = transform_radar(points, features, M)
        sample: dict[str, Any] = {
            "images" if self.warp_images else "stored_images": images,
            # K and A of the image as decoded (the stored K scaled by M/8, exactly: see images.py);
            # A·K, all the network uses, is the same whatever the decode scale
            "intrinsics": (decoded_intrinsics(tables.intrinsics[row], decode_scales)).astype(np.float32),
            "image_transform": transforms.astype(np.float32),
            "cam_to_ego": transform_cameras(tables.cam_to_ego[row], M).astype(np.float32),
            "bev_transform": M.astype(np.float32),
            "radar_points": points,
            "radar_features": features,
            "token": tables.tokens[row].decode("ascii"),
        }
        identity = np.array_equal(M, np.eye(4))
        for grid in LABEL_GRIDS:
            if identity:  # the stored maps are these labels exactly; reading is one call
                target, valid = labels_from_visibility_map(self._row(f"bev/visibility_{grid.name}", row))
            else:
                target, valid = self.rasterise_labels(row, M, grid)
            sample[f"target_{grid.name}"] = target[None]
            sample[f"valid_{grid.name}"] = valid[None]
        return sample

    def radar(self, row: int, rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """(points, features) of a store row after the radar filter and the point cap.

        Features are encoded from the kept points with prepare's own ``encode_radar_features``
        (the stored radar/features are exactly that; tests check it): cheaper than a second
        read per sample."""
        count = int(self.tables.radar_count[row])
        points = self._row("radar/points", row)[:count]
        keep = radar_keep_mask(points[:, _COLUMN["invalid_state"]], points[:, _COLUMN["dyn_prop"]],
                               points[:, _COLUMN["ambig_state"]], self.radar_filter)
        points = points[keep]
        cap = self.max_radar_points
        if cap is not None and len(points) > cap:
            rng = rng if rng is not None else np.random.default_rng([self.seed, row])
            points = points[np.sort(rng.choice(len(points), cap, replace=False))]  # sorted: keeps sensor/sweep order
        return points, encode_radar_features(points)

    def boxes(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(footprints float32 (n, 4, 2) as stored, visibility, is_vehicle) of a store row."""
        lo, hi = self.tables.box_offsets[row], self.tables.box_offsets[row + 1]
        return self.tables.footprints[lo:hi], self.tables.visibility[lo:hi], self.tables.is_vehicle[lo:hi]

    def rasterise_labels(self, row: int, M: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
        """(target, valid) of a store row on ``grid``, re-rasterised from footprints moved by M."""
        footprints, visibility, is_vehicle = self.boxes(row)
        return bev_labels(transform_footprints(footprints, M), visibility, is_vehicle, grid)


def stored_image_scale(meta: dict) -> tuple[float, float]:
    """(sx, sy): a store's images are the original 1600x900 scaled by these about the image
    edges (attrs ``stored_image_scale``; a store written before that attr: its image_size
    over 1600x900, which is what its resize was)."""
    if "stored_image_scale" in meta:
        sx, sy = meta["stored_image_scale"]
        return float(sx), float(sy)
    w, h = meta["image_size"]
    return w / IMAGE_WIDTH, h / IMAGE_HEIGHT


def decoded_intrinsics(intrinsics: np.ndarray, decode_scales: np.ndarray) -> np.ndarray:
    """(6, 3, 3) K of the stored images decoded at ``decode_scales`` (M/8 each): S(M/8) K."""
    out = np.empty_like(intrinsics, dtype=np.float64)
    for cam, scale in enumerate(decode_scales):
        out[cam] = scale_matrix(scale, scale) @ intrinsics[cam]
    return out
