"""Batches and the DataLoader: collate to the network's batch contract, epoch-aware sampling,
worker set-up.

The sampler yields ``(epoch, index)`` pairs. Sampling runs in the main process, so
``loader.set_epoch(e)`` reaches persistent workers through the indices they receive, and a
sample's randomness (seeded by seed, epoch, index in the dataset) does not depend on which
worker, or how many, load it. Shuffling and sharding are torch's DistributedSampler, with
one replica when not distributed, seeded by (seed, epoch).
"""
from __future__ import annotations

import functools
import os
import sys
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from itertools import islice
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, DistributedSampler, Sampler, default_collate

from car1_data.training.dataset import LABEL_GRIDS, Car1Dataset
from car1_data.errors import Car1InputError

BATCH_KEYS_STACKED = ("intrinsics", "image_transform", "cam_to_ref", "bev_transform") + tuple(
    f"{kind}_{grid.name}" for grid in LABEL_GRIDS for kind in ("target", "valid")
)
# stacked when the samples carry them (Car1Dataset): modality dropout, the map layers (B, 6, n, n)
OPTIONAL_KEYS_STACKED = ("modality_present", "map_200", "map_256")
IMAGE_KEYS = ("images", "stored_images")  # network inputs, or decoded stored images for the device warp
EXTRA_LABEL_KEY_MARK = "@"  # target_200@NAME / valid_200@NAME: labels of other protocols (Car1Dataset)


def _rows_of_one_array(arrays: Sequence[np.ndarray]) -> np.ndarray | None:
    """The (B, ...) array whose rows ``arrays`` are, in order, if they are exactly that (as
    ``Car1Dataset.__getitems__`` decodes a batch's images); else None."""
    base = arrays[0].base
    if (base is None or not base.flags.c_contiguous or base.shape != (len(arrays), *arrays[0].shape)
            or base.dtype != arrays[0].dtype):
        return None
    if any(a.base is not base or a.ctypes.data != base[i].ctypes.data for i, a in enumerate(arrays)):
        return None
    return base


def collate(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The batch contract: stacked tensors, radar concatenated with per-sample end offsets
    (Pointcept's ``offset``: sample b owns rows offsets[b-1]:offsets[b]), tokens as a list; other
    protocols' labels (``target_200@NAME`` ...) stacked when the samples carry them."""
    keys = (BATCH_KEYS_STACKED + tuple(k for k in IMAGE_KEYS + OPTIONAL_KEYS_STACKED if k in samples[0])
            + tuple(k for k in samples[0] if EXTRA_LABEL_KEY_MARK in k))
    in_worker_process = torch.utils.data.get_worker_info() is not None
    batch: dict[str, Any] = {}
    for key in keys:
        arrays = [s[key] for s in samples]
        whole = None if in_worker_process else _rows_of_one_array(arrays)
        # in a worker process torch's default_collate stacks straight into shared memory, so
        # handing the batch over costs no further copy; in process, rows of one array need none
        batch[key] = torch.from_numpy(whole) if whole is not None else default_collate([torch.from_numpy(a) for a in arrays])
    batch["radar_points"] = torch.from_numpy(np.concatenate([s["radar_points"] for s in samples]))
    batch["radar_features"] = torch.from_numpy(np.concatenate([s["radar_features"] for s in samples]))
    batch["radar_offsets"] = torch.from_numpy(np.cumsum([len(s["radar_points"]) for s in samples]).astype(np.int64))
    batch["token"] = [s["token"] for s in samples]
    return batch


class EpochSampler(Sampler):
    """Wraps a DistributedSampler; yields (epoch, index) so workers know the epoch."""

    def __init__(self, base: Sampler):
        self.base = base
        self.epoch = 0
        self.skip = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self.skip = 0
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(int(epoch))

    def skip_first(self, count: int) -> None:
        """Leave out the first ``count`` indices of this epoch (a run resumed mid-epoch)."""
        self.skip = int(count)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.epoch
        for position, index in enumerate(self.base):
            if position >= self.skip:
                yield (epoch, int(index))

    def __len__(self) -> int:
        return len(self.base) - self.skip


class ShardSampler(Sampler):
    """Every rank a strided share of the samples in order, without the padding that
    DistributedSampler adds: evaluation sums over each sample exactly once."""

    def __init__(self, size: int, num_replicas: int, rank: int):
        self.indices = list(range(rank, size, num_replicas))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


@functools.cache
def idle_opencv_threads_across_forks() -> None:
    """Before each fork of this process, OpenCV's thread pool is stopped (setNumThreads(1)) and
    restarted after it in the parent. A forked child inherits the pool's state without its
    threads, and the child's ``cv2.setNumThreads`` (worker_init) then waits for them forever:
    measured here with OpenCV 4.11 and 5.1, `car1 eval` hung at its first batch once the parent
    had used OpenCV's pool. Registered once per process (os.register_at_fork cannot be undone)."""
    import cv2

    threads: list[int] = []
    os.register_at_fork(before=lambda: (threads.append(cv2.getNumThreads()), cv2.setNumThreads(1)),
                        after_in_parent=lambda: cv2.setNumThreads(threads.pop()))


def worker_init(worker_id: int) -> None:
    """One process per core: OpenCV's and torch's own thread pools would oversubscribe.
    No seeding here: every sample seeds itself from (seed, epoch, index)."""
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


class Car1Loader(DataLoader):
    """A DataLoader with ``set_epoch`` (reshuffles and re-seeds the augmentations); a bad-input
    error of a worker process arrives as its own one line (torch re-raises it with the
    worker's traceback folded into the message)."""

    def set_epoch(self, epoch: int) -> None:
        self.sampler.set_epoch(epoch)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        batches = super().__iter__()
        while True:
            try:
                batch = next(batches)
            except StopIteration:
                return
            except Car1InputError as err:
                raise Car1InputError(worker_error_line(str(err))) from None
            yield batch


def worker_error_line(message: str) -> str:
    """The worker's own message out of torch's re-raised one ("Caught X in DataLoader worker
    process N.\nOriginal Traceback ...\nmodule.X: the message"); any other message unchanged."""
    first, _, rest = message.partition("\n")
    if not (first.startswith("Caught ") and "DataLoader worker process" in first and rest):
        return message
    return rest.rstrip().splitlines()[-1].partition(": ")[2] or message


class ThreadLoader:
    """Batches made by a pool of threads in this process: no worker processes, so a batch
    is never copied into shared memory and back (on a few cores that copy, ~1 ms per MB of
    fresh shared memory, costs more than the decode it moves). The work that matters
    releases the GIL (libjpeg-turbo, OpenCV, zstd), so threads scale with cores. Same
    batches, in the same order, as the process loader; ``set_epoch``, ``sampler``, ``dataset``
    and ``len`` as on a DataLoader. The pool persists across epochs."""

    def __init__(self, dataset: Car1Dataset, batch_size: int, sampler: "EpochSampler", threads: int,
                 drop_last: bool, pin_memory: bool, prefetch_factor: int = 2):
        self.dataset = dataset
        self.sampler = sampler
        self.batch_size = batch_size
        self.drop_last = drop_last
        self.threads = threads
        self.pin_memory = pin_memory
        self.prefetch = max(1, threads * prefetch_factor)
        self._pool: ThreadPoolExecutor | None = None

    def set_epoch(self, epoch: int) -> None:
        self.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        return len(BatchSampler(self.sampler, self.batch_size, self.drop_last))

    def _batch(self, indices: list) -> dict[str, Any]:
        batch = collate(self.dataset.__getitems__(indices))
        if self.pin_memory:
            batch = {k: v.pin_memory() if torch.is_tensor(v) else v for k, v in batch.items()}
        return batch

    def __iter__(self) -> Iterator[dict[str, Any]]:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="car1-loader")
        batches = iter(BatchSampler(self.sampler, self.batch_size, self.drop_last))
        pending = deque(self._pool.submit(self._batch, b) for b in islice(batches, self.prefetch))
        try:
            while pending:
                batch = pending.popleft().result()  # a worker's exception is raised here
                pending.extend(self._pool.submit(self._batch, b) for b in islice(batches, 1))
                yield batch
        finally:  # an epoch left early: drop what was queued
            for future in pending:
                future.cancel()

    def close(self, wait: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None

    def __del__(self) -> None:
        # the last reference can go in one of the pool's own threads (a failed batch's traceback
        # holds it), which cannot join itself: let the threads finish on their own
        self.close(wait=False)


WORKER_TYPES: tuple[str, ...] = ("process", "thread")
SHARED_MEMORY = "/dev/shm"


def shared_memory_free(path: str = SHARED_MEMORY) -> int | None:
    """Bytes free in the shared-memory file system (None where there is none to read)."""
    try:
        stat = os.statvfs(path)
    except OSError:
        return None
    return stat.f_bavail * stat.f_frsize


def shared_memory_need(sample: dict[str, Any], batch_size: int, num_workers: int, prefetch_factor: int,
                       processes_on_node: int) -> int:
    """Bytes of shared memory the worker processes hold at most: every worker's prefetched
    batches plus the one being consumed, per loading process (ranks on a node share it)."""
    batch_bytes = batch_size * sum(v.nbytes for v in sample.values() if isinstance(v, np.ndarray))
    return processes_on_node * (num_workers * prefetch_factor + 1) * batch_bytes


def worker_type_for_shared_memory(dataset: Car1Dataset, batch_size: int, num_workers: int, prefetch_factor: int,
                                  free: int | None) -> str:
    """"process" when the worker processes' batches fit in ``free`` bytes of /dev/shm, else
    "thread" (no shared memory), with one warning line saying what to enlarge. A container's
    default /dev/shm is 64 MB: a worker then dies with a bus error in the middle of a run."""
    if free is None or len(dataset) == 0:
        return "process"
    processes = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    need = shared_memory_need(dataset[0], batch_size, num_workers, prefetch_factor, processes)
    if need <= free:
        return "process"
    print(f"car1: warning: {SHARED_MEMORY} has {free / 2**20:.0f} MiB free; {processes} process(es) x {num_workers} loader "
          f"workers x {prefetch_factor + 1} batches of {batch_size} samples need ~{need / 2**20:.0f} MiB: loading with "
          f"threads instead (--loader thread, the same batches); enlarge {SHARED_MEMORY} (docker run --shm-size) to use "
          "worker processes", file=sys.stderr)
    return "thread"


def make_loader(dataset: Car1Dataset, batch_size: int, *, shuffle: bool = True, num_workers: int = 2,
                seed: int | None = None, drop_last: bool = False, num_replicas: int | None = None,
                rank: int | None = None, pin_memory: bool | None = None, persistent_workers: bool = True,
                prefetch_factor: int = 2, multiprocessing_context: str | None = None,
                worker_type: str = "process") -> Car1Loader | ThreadLoader:
    """A loader over ``dataset`` producing the batch contract of ``collate``.

    ``worker_type``: ``"process"`` (torch DataLoader worker processes: isolates the loader
    from the training loop's GIL) or ``"thread"`` (``ThreadLoader``: no inter-process copies;
    faster on few cores). ``num_workers=0`` loads in the calling thread either way.

    Distributed: pass ``num_replicas`` and ``rank`` (or leave them None to take them from an
    initialised torch.distributed process group, else one replica). ``seed`` defaults to the
    dataset's seed; the shuffle order depends on (seed, epoch) only. ``pin_memory`` defaults
    to CUDA being available.
    """
    if batch_size < 1:
        raise Car1InputError(f"batch_size {batch_size}: must be at least 1")
    if num_workers < 0:
        raise Car1InputError(f"num_workers {num_workers}: must be >= 0")
    if worker_type not in WORKER_TYPES:
        raise Car1InputError(f"worker_type {worker_type!r}: choose one of {', '.join(WORKER_TYPES)}")
    if num_replicas is None:
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        num_replicas = torch.distributed.get_world_size() if distributed else 1
        rank = torch.distributed.get_rank() if distributed and rank is None else (rank or 0)
    rank = 0 if rank is None else rank
    seed = dataset.seed if seed is None else int(seed)
    if shuffle or drop_last:
        base = DistributedSampler(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=drop_last)
    else:  # evaluation order: no shuffle, no padding with repeated samples
        base = ShardSampler(len(dataset), num_replicas, rank)
    pin = torch.cuda.is_available() if pin_memory is None else pin_memory
    if worker_type == "process" and num_workers > 0:
        worker_type = worker_type_for_shared_memory(dataset, batch_size, num_workers, prefetch_factor, shared_memory_free())
    if worker_type == "thread" and num_workers > 0:
        return ThreadLoader(dataset, batch_size, EpochSampler(base), num_workers, drop_last, pin, prefetch_factor)
    extra = {}
    if num_workers > 0:
        if multiprocessing_context in (None, "fork"):
            idle_opencv_threads_across_forks()
        extra = dict(persistent_workers=persistent_workers, prefetch_factor=prefetch_factor,
                     multiprocessing_context=multiprocessing_context)
    return Car1Loader(dataset, batch_size=batch_size, sampler=EpochSampler(base), num_workers=num_workers,
                      collate_fn=collate, pin_memory=pin,
                      drop_last=drop_last, worker_init_fn=worker_init, **extra)
