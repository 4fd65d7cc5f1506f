"""Train CaR1 on prepared stores. Readable top to bottom, in the manner of nanoGPT's train.py.

Single process:      car1 train --cache CACHE --preset tiny --out RUN
Several GPUs:        torchrun --nproc-per-node 2 -m cli train --cache CACHE --out RUN
                     (or: car1 train --nproc-per-node 2 ..., which launches torchrun itself)

CACHE holds <train_split>.zarr and <val_split>.zarr from ``car1 prepare``. RUN receives
last.pt / best.pt checkpoints, metrics.jsonl, curves.png and config.json — from rank 0 only.
``--task map`` / ``multitask`` add the map layers' heads and loss (the store must hold the map
layers: car1 prepare --map on); best.pt keeps the best val vehicle IoU (vehicle, multitask) or
map mIoU@0.5 (map).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from car1_data.conventions import GRID_200, GRID_256
from car1_data.errors import Car1InputError
from car1_data.files import save_figure_atomically, write_text_atomically
from car1_data.training.augment import BevAugConfig, ImageAugConfig, check_modality_dropout
from car1_data.training.dataset import Car1Dataset
from car1_data.training.device_images import finish_images
from car1_data.labels import LABEL_PROTOCOLS
from car1_data.training.loader import WORKER_TYPES, make_loader
from car1_data.store.layout import readable_store_attrs
from car1_data.training.radar_history import check_sweep_dropout

from car1_model.network.car1 import CaR1, count_parameters
from car1_model.network.config import MAP_LOSSES, TASKS, config_from_dict, config_to_dict, preset
from .distributed import agree_any, barrier, init_distributed, rank_device, seed_stochastic_layers
from .profiling import CudaSyncCounter
from car1_model.network.image_weights import resolve_image_weights
from .losses import car1_loss, task_loss
from .metrics import MapIoU, VehicleIoU
from .run_folder import (CHECKPOINT_FORMAT, MetricsLog, check_finite_state, checkpoint_to_resume, run_identity,
                         save_atomically, stored_setting)
from .sync_batchnorm import SYNC_BN_SCOPES, convert_sync_batchnorm


DEFAULT_LABEL_PROTOCOL = "bevradar"  # the CaR1 authors' labels: the default reproduces their run
# TrainConfig fields whose None means "follow the run": a resumed run's own value (a folder from
# before the option: run_folder.VALUES_BEFORE_THE_OPTION), else this one, the authors' recipe.
NEW_RUN_VALUES: dict[str, Any] = {"label_protocol": DEFAULT_LABEL_PROTOCOL, "bev_flip": False,
                                  "map_labels": "bevfusion", "map_loss": "bce"}
MAP_LABEL_PROTOCOLS: tuple[str, ...] = ("bevfusion", "exact")  # Car1Dataset's map_protocol (docs/conventions.md)
MAP_SETTINGS: tuple[str, ...] = ("map_labels", "map_loss")  # settings of the map tasks only (None for vehicle)
# The validation figure best.pt keeps the best of, per task: multitask keeps vehicles' (the
# benchmark CaR1 reports), with its map figures beside it in metrics.jsonl
BEST_BY_TASK: dict[str, str] = {"vehicle": "vehicle", "map": "mIoU@0.5", "multitask": "vehicle"}


@dataclass
class TrainConfig:
    cache: str
    out: str
    preset: str = "full"
    mode: str = "fusion"  # fusion | camera | radar
    task: str = "vehicle"  # vehicle | map (the map layers) | multitask (both heads, the losses added)
    # map tasks only (None for vehicle): the map labels' protocol (bevfusion: the devkit's
    # get_map_mask, every published map mIoU's; exact) and loss (bce: the authors'; focal:
    # BEVFusion's); None: bevfusion / bce for a new run, the folder's own for a resumed one
    map_labels: str | None = None
    map_loss: str | None = None
    image_weights: str = "auto"  # auto (the preset's timm ImageNet weights; tiny: random) | none | timm[:tag] | a file
    epochs: int = 40
    batch_size: int = 2  # per process
    effective_batch: int = 32  # batch_size * processes * accumulation
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_epochs: float = 1.0
    grad_clip: float = 1.0
    workers: int = 4
    seed: int = 0
    train_split: str = "train"
    val_split: str = "val"
    radar_filter: str = "devkit"
    # car1_data.labels.LABEL_PROTOCOLS; None: bevradar (the CaR1 authors' labels) for a new run, the
    # folder's own for a resumed one (a folder from before the option: exact)
    label_protocol: str | None = None
    modality_dropout: float = 0.0  # per training sample, the chance that camera or radar is dropped (fusion)
    # per training sample, the chance that every radar keeps only its newest k sweeps, k uniform in
    # 1..the store's sweeps (car1_data.training.radar_history); 0: the authors' recipe
    sweep_dropout: float = 0.0
    # BEV flips of x and y (p 0.5 each): True car1's flips, False none (the authors' recipe);
    # None: none for a new run, the folder's own for a resumed one (a folder from before the option: True)
    bev_flip: bool | None = None
    resume: str = "auto"  # auto (continue the run in `out` if there is one) | never | require
    checkpoint_every: float = 30.0  # minutes between last.pt saves inside an epoch (0: every step)
    max_bad_steps: int = 20  # stop after this many consecutive skipped (non-finite) optimiser steps
    collective_timeout: float = 15.0  # minutes a collective may wait for a peer before failing
    max_steps: int | None = None  # stop after this many optimiser steps (smoke runs, benchmarks)
    limit_train: int | None = None  # use only the first N training samples
    limit_val: int | None = None
    input_scale: float = 1.0  # network input size relative to CaR1's 320x800 crops (CPU demo: 0.4)
    image_warp: str = "auto"  # where images are warped: auto (device on CUDA, else cpu) | cpu | device
    loader: str = "process"  # loader workers: process (DataLoader worker processes) | thread (ThreadLoader)
    amp: str = "auto"  # auto (bf16 on CUDA) | bf16 | off
    compile: bool = False  # torch.compile the dense BEV blocks (not part of the run identity: same results)
    compile_backend: str = "inductor"  # torch.compile backend (aot_eager / eager: cheap, for tests)
    count_cuda_syncs: int = 0  # the last N optimiser steps count the host syncs CUDA reports (metrics: cuda_syncs)
    sync_bn: str = "bev"  # BatchNorms synchronised across ranks: bev (after the lifting) | all | none
    device: str = "auto"
    progress: bool = True


# --------------------------------------------------------------------------- schedule


def lr_factor(step: int, total_steps: int, warmup_steps: int) -> float:
    """One cycle: linear warm-up from 0 to 1 over ``warmup_steps``, then cosine down to 0."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


# --------------------------------------------------------------------------- data


def image_aug_for_input_scale(scale: float) -> ImageAugConfig:
    """CaR1's image augmentation with every size multiplied by ``scale`` (1.0 = the paper's
    320x800 crops). Crops stay multiples of 32 pixels, as the backbone's strides need."""
    base = ImageAugConfig()
    if scale == 1.0:
        return base
    w, h = (max(32, int(round(v * scale / 32)) * 32) for v in base.final_size)
    x0, y0 = (int(round(v * scale)) for v in base.eval_crop[:2])
    lo, hi = base.resize_range
    return ImageAugConfig(final_size=(w, h), resize_range=(lo * scale, hi * scale), flip_probability=base.flip_probability,
                          rotation_degrees=base.rotation_degrees, eval_resize=base.eval_resize * scale,
                          eval_crop=(x0, y0, x0 + w, y0 + h))


def bev_aug_for_flips(bev_flip: bool | None) -> BevAugConfig | None:
    """The authors' BEV augmentation, with car1's flips when ``bev_flip``; None while unknown."""
    if bev_flip is None:
        return None
    return BevAugConfig().with_flips() if bev_flip else BevAugConfig()


def sample_recipe(cfg: TrainConfig) -> dict[str, Any]:
    """The augmentation configs the training samples are drawn with (run_identity records every
    field of each)."""
    return {"image_aug": image_aug_for_input_scale(cfg.input_scale), "bev_aug": bev_aug_for_flips(cfg.bev_flip)}


def build_loader(path: Path, *, augment: bool, batch_size: int, shuffle: bool, drop_last: bool, workers: int,
                 seed: int, radar_filter: str, input_scale: float, limit: int | None = None, rank: int = 0,
                 world_size: int = 1, warp_on_device: bool = False, worker_type: str = "process",
                 label_protocol: str = "exact", extra_label_protocols: tuple[str, ...] = (),
                 sample_indices: list[int] | None = None, modality_dropout: float = 0.0, corruption=None,
                 radar_sweeps: int | None = None, sweep_dropout: float = 0.0, bev_aug: BevAugConfig = BevAugConfig(),
                 map_protocol: str | None = None, map_grids: tuple[str, ...] = (GRID_200.name, GRID_256.name)):
    """Dataset and loader over a store; ``limit`` keeps the first N valid samples (of
    ``sample_indices`` when given: positions among the store's valid samples). Images come as
    uint8 network inputs (the model normalises them on its device), or with ``warp_on_device``
    as the decoded stored images (``finish_images`` warps them there). Labels follow
    ``label_protocol`` (Car1Dataset); ``modality_dropout`` and ``corruption``: Car1Dataset's; ``radar_sweeps`` and
    ``sweep_dropout`` limit the radar history (Car1Dataset); ``bev_aug`` is drawn from when ``augment``;
    ``map_protocol``: samples carry the map layers under it on ``map_grids`` (map_200 / map_256; Car1Dataset)."""
    options = dict(augment=augment, image_aug=image_aug_for_input_scale(input_scale), bev_aug=bev_aug, radar_filter=radar_filter,
                   seed=seed, image_dtype="uint8", warp_images=not warp_on_device, label_protocol=label_protocol,
                   extra_label_protocols=extra_label_protocols, modality_dropout=modality_dropout,
                   corruption=corruption, radar_sweeps=radar_sweeps, sweep_dropout=sweep_dropout,
                   map_protocol=map_protocol, map_grids=map_grids)
    dataset = Car1Dataset(path, sample_indices=sample_indices, **options)
    if limit is not None and limit < len(dataset):
        kept = range(limit) if sample_indices is None else list(sample_indices)[:limit]
        dataset = Car1Dataset(path, sample_indices=kept, **options)
    return make_loader(dataset, batch_size, shuffle=shuffle, num_workers=workers, seed=seed, drop_last=drop_last,
                       num_replicas=world_size, rank=rank, worker_type=worker_type)


# --------------------------------------------------------------------------- helpers


def check_store_grids(path: Path) -> None:
    """Refuse a store prepared with other grids than the ones this car1 uses."""
    meta = readable_store_attrs(path)  # car1's own reading of the attrs (zarr-python trusts the file)
    grids = meta.get("grids") if isinstance(meta.get("grids"), dict) else {}
    for grid in (GRID_200, GRID_256):
        stored = grids.get(grid.name)
        stored = stored if isinstance(stored, dict) else None
        expect = grid.describe()
        if not stored or any(stored.get(k) != expect[k] for k in ("size", "resolution", "x0", "y0")):
            raise Car1InputError(f"{path}: prepared with BEV grid {stored} for '{grid.name}', car1 uses {expect}; prepare it again")


def resolve_image_warp(image_warp: str, device_type: str) -> bool:
    """True when the images are to be warped on the training device (``auto``: on CUDA)."""
    if image_warp not in ("auto", "cpu", "device"):
        raise Car1InputError(f"--image-warp {image_warp}: choose one of auto, cpu, device")
    return image_warp == "device" or (image_warp == "auto" and device_type == "cuda")


def to_device(batch: dict[str, Any], device: torch.device, final_size: tuple[int, int] | None = None) -> dict[str, Any]:
    """The batch on ``device``; decoded stored images (a loader with warp_on_device) are
    warped there to ``final_size`` network inputs."""
    moved = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
    if "stored_images" in moved:
        if final_size is None:
            raise ValueError("a batch of stored images needs the network input size (final_size)")
        moved = finish_images(moved, final_size)
    return moved


PLOT_EVERY_S = 600.0  # curves.png at an epoch end at most this often (a plot costs seconds), and at the end


def plot_curves(metrics_path: Path, png_path: Path) -> None:
    """Loss parts and learning rate per step, val IoU per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    steps = [r for r in rows if r["kind"] == "train"]
    vals = [r for r in rows if r["kind"] == "val"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for part in ("total", "bce", "dice", "aux_bce", "map_bce", "map_focal", "map_aux"):
        xs = [r["step"] for r in steps if part in r]
        if xs:
            axes[0].plot(xs, [r[part] for r in steps if part in r], label=part)
    axes[0].set(xlabel="optimiser step", ylabel="loss", title="training loss")
    axes[0].legend()
    axes[1].plot([r["step"] for r in steps], [r["lr"] for r in steps])
    axes[1].set(xlabel="optimiser step", ylabel="learning rate", title="schedule")
    for key, label in (("vehicle", "vehicle IoU"), ("mIoU@0.5", "map mIoU@0.5")):
        shown = [r for r in vals if key in r]
        if shown:
            axes[2].plot([r["epoch"] for r in shown], [r[key] for r in shown], marker="o", label=label)
            axes[2].legend()
    axes[2].set(xlabel="epoch", ylabel="IoU (%)", title="validation")
    fig.tight_layout()
    save_figure_atomically(fig, png_path, dpi=100)
    plt.close(fig)


@torch.no_grad()
def validate(model: torch.nn.Module, loader, device: torch.device, amp_dtype, distributed: bool,
             modality: str | None = None, progress: bool = False) -> dict[str, float]:
    """IoU summed over the loader's samples (all ranks' sums added before dividing): vehicle IoU
    (VehicleIoU's names) for a model with vehicle heads, map IoU (:func:`map_row`) for one with
    map heads.

    Pass the bare module, not its DDP wrapper: DDP's forward broadcasts buffers, a collective
    that ranks with fewer validation samples (ShardSampler does not pad) would not all join.
    Every rank evaluates rank 0's BatchNorm statistics, the ones its checkpoints hold."""
    if isinstance(model, DistributedDataParallel):
        raise TypeError("validate() takes the bare module (model.module), not the DDP wrapper")
    final_size = loader.dataset.image_aug.final_size
    if distributed:
        for buffer in model.buffers():
            dist.broadcast(buffer, 0)
    model.eval()
    metric = VehicleIoU() if model.cfg.predicts_vehicles else None
    map_metric = MapIoU() if model.cfg.predicts_map else None
    for batch in tqdm(loader, desc="val", unit="batch", disable=not progress, leave=False, dynamic_ncols=True):
        batch = to_device(batch, device, final_size)
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = model(batch, modality=modality) if modality else model(batch)
        if metric is not None:
            metric.update(out["logits_200"], batch["target_200"], batch["valid_200"])
        if map_metric is not None:
            map_metric.update(out["map_logits"], batch["map_200"])
    if distributed:
        metric, map_metric = all_ranks_counts(metric, map_metric, device)
    model.train()
    return {**(metric.results() if metric else {}), **(map_row(map_metric.results()) if map_metric else {})}


def all_ranks_counts(metric: VehicleIoU | None, map_metric: MapIoU | None, device: torch.device):
    """The metrics with every rank's counts added (one all-reduce each)."""
    if metric is not None:
        names = sorted(metric.counts())
        sums = torch.tensor([metric.counts()[n] for n in names], dtype=torch.float64, device=device)
        dist.all_reduce(sums)
        metric = VehicleIoU()
        metric.merge_counts({n: (float(i), float(u)) for n, (i, u) in zip(names, sums.tolist())})
    if map_metric is not None:
        counts = torch.as_tensor(map_metric.counts(), device=device)
        dist.all_reduce(counts)
        map_metric = MapIoU()
        map_metric.merge_counts(counts.cpu().numpy())
    return metric, map_metric


def map_row(results: dict[str, Any]) -> dict[str, float]:
    """MapIoU's results as flat numbers for a metrics.jsonl row (and TensorBoard): mIoU@0.5,
    mIoU@max and each class at 0.5 (``map_iou@0.5/CLASS``)."""
    return {"mIoU@0.5": results["mIoU@0.5"], "mIoU@max": results["mIoU@max"],
            **{f"map_iou@0.5/{name}": by_threshold["0.50"] for name, by_threshold in results["map_iou"].items()}}


# --------------------------------------------------------------------------- fault tolerance


class NonFiniteTrainingError(RuntimeError):
    """Too many optimiser steps in a row had a non-finite loss or gradient."""


def check_train_options(cfg: TrainConfig) -> None:
    """Refuse option values that cannot work, before anything is written."""
    if cfg.loader not in WORKER_TYPES:
        raise Car1InputError(f"--loader {cfg.loader}: choose one of {', '.join(WORKER_TYPES)}")
    if cfg.resume not in ("auto", "never", "require"):
        raise Car1InputError(f"--resume {cfg.resume}: choose one of auto, never, require")
    if cfg.checkpoint_every < 0:
        raise Car1InputError(f"--checkpoint-every {cfg.checkpoint_every}: minutes, 0 (every step) or more")
    if cfg.max_bad_steps < 1:
        raise Car1InputError(f"--max-bad-steps {cfg.max_bad_steps}: must be at least 1")
    if cfg.sync_bn not in SYNC_BN_SCOPES:
        raise Car1InputError(f"--sync-bn {cfg.sync_bn}: choose one of {', '.join(SYNC_BN_SCOPES)}")
    if cfg.compile and cfg.compile_backend not in torch._dynamo.list_backends(exclude_tags=()):
        raise Car1InputError(f"--compile-backend {cfg.compile_backend}: not a torch.compile backend here; use inductor "
                             "(the default), aot_eager or eager")
    if cfg.count_cuda_syncs < 0:
        raise Car1InputError(f"--count-cuda-syncs {cfg.count_cuda_syncs}: a number of steps, 0 or more")
    if cfg.task not in TASKS:
        raise Car1InputError(f"--task {cfg.task}: choose one of {', '.join(TASKS)}")
    if cfg.map_labels is not None and cfg.map_labels not in MAP_LABEL_PROTOCOLS:
        raise Car1InputError(f"--map-labels {cfg.map_labels}: choose one of {', '.join(MAP_LABEL_PROTOCOLS)}")
    if cfg.map_loss is not None and cfg.map_loss not in MAP_LOSSES:
        raise Car1InputError(f"--map-loss {cfg.map_loss}: choose one of {', '.join(MAP_LOSSES)}")
    if cfg.task == "vehicle" and (cfg.map_labels or cfg.map_loss):
        raise Car1InputError("--map-labels / --map-loss: for a map task only; add --task map or --task multitask")
    if cfg.label_protocol is not None and cfg.label_protocol not in LABEL_PROTOCOLS:
        raise Car1InputError(f"--labels {cfg.label_protocol}: choose one of {', '.join(LABEL_PROTOCOLS)}")
    check_modality_dropout(cfg.modality_dropout)
    if cfg.modality_dropout > 0 and cfg.mode != "fusion":
        raise Car1InputError(f"--modality-dropout {cfg.modality_dropout}: a {cfg.mode} model has one modality to drop; "
                             "use --mode fusion")
    check_sweep_dropout(cfg.sweep_dropout)
    if cfg.batch_size < 1 or cfg.effective_batch < 1:
        raise Car1InputError(f"--batch-size {cfg.batch_size} / --effective-batch {cfg.effective_batch}: must be at least 1")


def use_fast_cuda_kernels(model: CaR1, device: torch.device) -> bool:
    """On CUDA, what training and evaluation share (so ``car1 eval --timing`` times the kernels
    that trained): cuDNN autotuning for the fixed input sizes, and the dense BEV blocks in
    channels_last (NHWC, what the tensor-core convolutions want). CPU: nothing (NCHW is oneDNN's
    own choice). True when applied."""
    if device.type != "cuda":
        return False
    torch.backends.cudnn.benchmark = True
    model.bev_channels_last()
    return True


def reset_peak_memory(device: torch.device) -> None:
    """Start a step's peak-memory count (CUDA): each row's figure is then that step's own,
    not the run's so far (which the first steps' cuDNN autotuning would dominate)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def run_setting(name: str, asked: Any, checkpoint: dict[str, Any] | None) -> Any:
    """A NEW_RUN_VALUES setting of the run: ``asked`` when given (a resumed run of another value
    was refused already), else a resumed run's own (VALUES_BEFORE_THE_OPTION for a folder from
    before the option), else the new-run value."""
    if asked is not None:
        return asked
    if checkpoint is not None:
        return stored_setting(checkpoint["run_identity"], name)
    return NEW_RUN_VALUES[name]


def run_settings(cfg: TrainConfig, checkpoint: dict[str, Any] | None) -> TrainConfig:
    """``cfg`` with every NEW_RUN_VALUES setting resolved (:func:`run_setting`); a vehicle run has
    no map settings (None)."""
    values = {name: run_setting(name, getattr(cfg, name), checkpoint) for name in NEW_RUN_VALUES}
    if cfg.task == "vehicle":
        values.update(dict.fromkeys(MAP_SETTINGS))
    return replace(cfg, **values)


def run_label_protocol(asked: str | None, checkpoint: dict[str, Any] | None) -> str:
    """The run's label protocol: --labels, else a resumed run's own (exact for a folder from
    before --labels), else the authors' (bevradar) for a new run."""
    return run_setting("label_protocol", asked, checkpoint)


def snapshot_buffers(model: torch.nn.Module) -> list[torch.Tensor]:
    """The model's buffers (BatchNorm running statistics) before a step's forward passes: a
    skipped step puts them back, so a non-finite batch leaves no trace in them either."""
    return [b.detach().clone() for b in model.buffers()]


@torch.no_grad()
def restore_buffers(model: torch.nn.Module, snapshot: list[torch.Tensor]) -> None:
    for buffer, saved in zip(model.buffers(), snapshot):
        buffer.copy_(saved)


def accumulation_steps(effective_batch: int, batch_size: int, world: int) -> int:
    """Micro-batches per optimiser step; the effective batch must be reached exactly, so that
    a run resumed on another number of processes makes the same optimiser steps."""
    per_step = batch_size * world
    if effective_batch % per_step:
        raise Car1InputError(f"--effective-batch {effective_batch} is not a multiple of --batch-size {batch_size} x "
                             f"{world} process(es) = {per_step}; choose a batch size and process count that divide it")
    return effective_batch // per_step


def resumed_micro_position(checkpoint: dict[str, Any], batch_size: int, world: int) -> int:
    """The micro-batch of its epoch a resumed rank starts at. Checkpoints record the global
    sample position: with any batch x processes that divides the effective batch, the shuffled
    order is the same and each optimiser step covers the same samples."""
    samples = checkpoint["samples_done"]
    if samples % (batch_size * world):
        raise Car1InputError(f"resume: the checkpoint is {samples} samples into epoch {checkpoint['epoch']}, not a multiple "
                             f"of --batch-size {batch_size} x {world} process(es)")
    return samples // (batch_size * world)


# --------------------------------------------------------------------------- the steps


@dataclass
class RunPosition:
    """Where the run is: with the weights, optimiser and schedule, all that exact resume restores."""

    step: int = 0  # optimiser steps taken
    epoch: int = 0
    micro_done: int = 0  # this rank's micro-batches of the epoch trained on
    best_iou: float = -1.0
    skipped: int = 0  # steps skipped for a non-finite loss or gradient, in all
    bad_in_a_row: int = 0

    @classmethod
    def of_checkpoint(cls, checkpoint: dict[str, Any] | None, batch_size: int, world: int) -> "RunPosition":
        if checkpoint is None:
            return cls()
        return cls(step=checkpoint["step"], epoch=checkpoint["epoch"],
                   micro_done=resumed_micro_position(checkpoint, batch_size, world), best_iou=checkpoint["best_iou"],
                   skipped=checkpoint["skipped_steps"], bad_in_a_row=checkpoint["bad_steps_in_a_row"])


class StepTotals:
    """One optimiser step's totals over its micro-batches: the losses as tensors (no host sync
    before the step's end), whether all were finite, samples seen, time waited for data."""

    def __init__(self, device: torch.device, start: float | None = None):
        self.parts: dict[str, torch.Tensor] = {}
        self.finite = torch.ones((), dtype=torch.bool, device=device)
        self.samples, self.waited = 0, 0.0
        reset_peak_memory(device)
        self.start = time.perf_counter() if start is None else start

    def add(self, losses: dict[str, torch.Tensor], samples: int, accumulation: int) -> None:
        self.finite &= torch.isfinite(losses["total"].detach())
        for name, value in losses.items():
            self.parts[name] = self.parts.get(name, 0.0) + value.detach().float() / accumulation
        self.samples += samples

    def values(self, grad_norm: torch.Tensor) -> dict[str, float]:
        """The step's losses and gradient norm as numbers (one host read)."""
        logged = {**self.parts, "grad_norm": grad_norm.detach().float()}
        return dict(zip(logged, torch.stack(list(logged.values())).tolist()))


def forward_backward(net: torch.nn.Module, batch: dict[str, Any], loss_cfg, accumulation: int, *, no_sync: bool,
                     device_type: str, amp_dtype) -> dict[str, torch.Tensor]:
    """One micro-batch: forward, loss, backward of its share of the step's loss. Always
    backward (a rank that skipped it would hang DDP); ``no_sync``: gradients are not
    all-reduced yet (not the step's last micro-batch)."""
    with net.no_sync() if no_sync else contextlib.nullcontext():
        with torch.autocast(device_type, dtype=amp_dtype, enabled=amp_dtype is not None):
            outputs = net(batch)
        # vehicle heads only: car1_loss itself (what task_loss would compute; the fault tests patch it here)
        losses = task_loss(outputs, batch, loss_cfg) if "map_logits" in outputs else car1_loss(outputs, batch, loss_cfg)
        (losses["total"] / accumulation).backward()
    return losses


def take_step(optimizer: torch.optim.Optimizer, scheduler, run: RunPosition) -> float:
    """The optimiser and schedule step; the learning rate it used."""
    lr = scheduler.get_last_lr()[0]
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    scheduler.step()
    run.step, run.bad_in_a_row = run.step + 1, 0
    return lr


def skip_step(optimizer: torch.optim.Optimizer, model: torch.nn.Module, buffers: list[torch.Tensor], run: RunPosition,
              max_bad_steps: int, log: "MetricsLog | None", values: dict[str, float] | None, micro: int, out: Path) -> None:
    """A non-finite loss or gradient on some rank: no optimiser or scheduler update and the
    buffers put back, so the weights stay the last good ones; too many in a row stop the run."""
    optimizer.zero_grad(set_to_none=True)
    restore_buffers(model, buffers)
    run.skipped, run.bad_in_a_row = run.skipped + 1, run.bad_in_a_row + 1
    if log:
        log.write({"kind": "skipped", "step": run.step, "epoch": run.epoch, "micro": micro, **values,
                   "skipped_steps": run.skipped, "in_a_row": run.bad_in_a_row})
        tqdm.write(f"step {run.step + 1}: non-finite loss or gradient, step skipped ({run.bad_in_a_row} in a row, "
                   f"{run.skipped} in all)")
    if run.bad_in_a_row >= max_bad_steps:
        raise NonFiniteTrainingError(
            f"{run.bad_in_a_row} optimiser steps in a row had a non-finite loss or gradient (epoch {run.epoch}, "
            f"after step {run.step}); {out / 'last.pt'} holds the last good state. Check the data "
            "(car1 inspect --verify), lower --lr or use --amp off, then run the same command again")


def train_row(run: RunPosition, lr: float, values: dict[str, float], totals: StepTotals, now: float,
              device: torch.device, syncs: int | None) -> dict[str, Any]:
    """metrics.jsonl's row for a step taken."""
    row = {"kind": "train", "step": run.step, "epoch": run.epoch, "lr": lr, **values,
           "samples_per_s": totals.samples / max(now - totals.start, 1e-9),
           "data_wait_s": totals.waited, "step_s": now - totals.start}
    if device.type == "cuda":  # this step's peak (reset at each step's start)
        row["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    if syncs is not None:
        row["cuda_syncs"] = syncs
    return row


def checkpoint_payload(model: CaR1, cfg: TrainConfig, identity: dict[str, Any], image_weights: dict[str, Any],
                       optimizer: torch.optim.Optimizer, scheduler, run: RunPosition, per_step: int,
                       metrics_rows: int) -> dict[str, Any]:
    """Everything exact resume needs; the global RNG is not among it (see seed_stochastic_layers)."""
    check_finite_state(model)
    return {"format": CHECKPOINT_FORMAT, "model": model.state_dict(), "config": config_to_dict(model.cfg),
            "train_config": asdict(cfg), "run_identity": identity, "image_weights": image_weights,
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "step": run.step,
            "epoch": run.epoch, "samples_done": run.micro_done * per_step, "best_iou": run.best_iou,
            "skipped_steps": run.skipped, "bad_steps_in_a_row": run.bad_in_a_row, "metrics_rows": metrics_rows,
            "grids": {g.name: g.describe() for g in (GRID_200, GRID_256)}}


def record_validation(log: "MetricsLog | None", run: RunPosition, results: dict[str, float], task: str) -> bool:
    """The epoch's validation row and line; keeps the best of the task's BEST_BY_TASK figure
    (in ``run.best_iou``). True when it improved."""
    if log:
        log.write({"kind": "val", "step": run.step, "epoch": run.epoch, **results})
        said = [f"vehicle IoU {results['vehicle']:.2f}"] if "vehicle" in results else []
        said += [f"map mIoU@0.5 {results['mIoU@0.5']:.2f} (@max {results['mIoU@max']:.2f})"] if "mIoU@0.5" in results else []
        tqdm.write(f"epoch {run.epoch}: val " + ", ".join(said))
    best_by = BEST_BY_TASK[task]
    improved = results.get(best_by, -1.0) > run.best_iou
    if improved:
        run.best_iou = results[best_by]
    return improved


# --------------------------------------------------------------------------- training


def train(cfg: TrainConfig) -> dict[str, Any]:
    # ---- processes and devices
    device_type = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    check_train_options(cfg)
    warp_on_device = resolve_image_warp(cfg.image_warp, device_type)
    amp_dtype = torch.bfloat16 if (cfg.amp == "bf16" or (cfg.amp == "auto" and device_type == "cuda")) else None

    # ---- the run folder: continue the run in it, or start one (refusals before any writing)
    out = Path(cfg.out)
    cache = Path(cfg.cache)
    train_path, val_path = cache / f"{cfg.train_split}.zarr", cache / f"{cfg.val_split}.zarr"
    for path in (train_path, val_path):
        check_store_grids(path)
    # settings not given follow the run: compared where given, then resolved, then recorded whole
    checkpoint = checkpoint_to_resume(out, cfg.resume, run_identity(cfg, train_path, sample_recipe(cfg)))
    cfg = run_settings(cfg, checkpoint)
    recipe = sample_recipe(cfg)
    identity = run_identity(cfg, train_path, recipe)
    if checkpoint is None:
        image_weights = resolve_image_weights(cfg.image_weights, preset(cfg.preset).image).describe()
        model_cfg = preset(cfg.preset, mode=cfg.mode, task=cfg.task, loss={"map_loss": cfg.map_loss or "bce"},
                           image={"weights": image_weights["path"] or "none"})
    else:  # the image weights are in the checkpoint
        image_weights = checkpoint["image_weights"]
        model_cfg = config_from_dict({**checkpoint["config"], "image": {**checkpoint["config"]["image"], "weights": "none"}})

    rank, world, local_rank = init_distributed(device_type, cfg.collective_timeout)
    distributed = world > 1
    master = rank == 0
    device = rank_device(device_type, local_rank)  # current already (init_distributed)
    accumulation = accumulation_steps(cfg.effective_batch, cfg.batch_size, world)
    run = RunPosition.of_checkpoint(checkpoint, cfg.batch_size, world)

    # ---- data: each rank its share of the training set, re-shuffled each epoch (a store
    # without the map layers a map task needs is refused here, before anything is written)
    common = dict(workers=cfg.workers, seed=cfg.seed, radar_filter=cfg.radar_filter, input_scale=cfg.input_scale,
                  label_protocol=cfg.label_protocol, rank=rank, world_size=world, warp_on_device=warp_on_device,
                  worker_type=cfg.loader, map_protocol=cfg.map_labels, map_grids=model_cfg.head_grids)
    train_loader = build_loader(train_path, augment=True, batch_size=cfg.batch_size, shuffle=True, drop_last=True,
                                limit=cfg.limit_train, modality_dropout=cfg.modality_dropout,
                                sweep_dropout=cfg.sweep_dropout, bev_aug=recipe["bev_aug"], **common)
    val_loader = build_loader(val_path, augment=False, batch_size=1, shuffle=False, drop_last=False,
                              limit=cfg.limit_val, **common)
    per_step = cfg.batch_size * world
    batches_per_epoch = len(train_loader)
    if batches_per_epoch < accumulation:
        raise Car1InputError(f"{train_path}: {batches_per_epoch * per_step} training samples per epoch, fewer than one "
                             f"effective batch of {accumulation * per_step}; lower --effective-batch")
    steps_per_epoch = batches_per_epoch // accumulation  # = samples // effective batch, for any split of it
    total_steps = steps_per_epoch * cfg.epochs
    # the schedule spans all epochs; --max-steps only stops early (so a resumed run is the same run)
    stop_at = total_steps if cfg.max_steps is None else min(total_steps, cfg.max_steps)
    micro_per_epoch = steps_per_epoch * accumulation  # a partial accumulation at an epoch's end is not run
    warmup_steps = max(1, round(cfg.warmup_epochs * steps_per_epoch))
    if master:
        out.mkdir(parents=True, exist_ok=True)
        # how the run is trained, readable without car1: the options, everything that makes its
        # samples (run_identity: augmentation fields, store options, task) and the network's config
        write_text_atomically(out / "config.json", json.dumps({**asdict(cfg), "image_weights_used": image_weights,
                                                               "run_identity": identity, "model": config_to_dict(model_cfg)}, indent=2))

    # ---- model, optimiser, schedule
    torch.manual_seed(cfg.seed)  # the initial weights (every rank the same; DDP also broadcasts rank 0's)
    model = CaR1(model_cfg).to(device)
    if distributed:  # the BEV side sees only batch_size samples per rank: statistics over all ranks' (--sync-bn)
        model = convert_sync_batchnorm(model, cfg.sync_bn)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, total_steps, warmup_steps))
    first_step_tokens: list[str] = []  # what this rank trained on in its first step (tests: ranks differ)
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
    use_fast_cuda_kernels(model, device)
    if cfg.compile:
        model.compile_bev(backend=cfg.compile_backend)
    # broadcast_buffers=False: the buffers are constants or BatchNorm statistics; rank 0's (those
    # its checkpoints hold) are its own either way, SyncBatchNorm's agree on every rank, and
    # validation broadcasts rank 0's first, so hundreds of buffers need not move every micro-step
    net = DistributedDataParallel(model, device_ids=[local_rank] if device_type == "cuda" else None,
                                  broadcast_buffers=False) if distributed else model
    if master:
        print(f"car1 train: {cfg.preset}/{cfg.mode}, task {cfg.task}"
              + (f" ({cfg.map_labels} map labels, {cfg.map_loss} map loss)" if cfg.map_labels else "")
              + f", {count_parameters(model) / 1e6:.2f} M parameters, image weights "
              f"{image_weights['name']}, {world} process(es) on {device_type}, batch {cfg.batch_size} x {world} x "
              f"{accumulation} accumulation = {per_step * accumulation}, {steps_per_epoch} steps/epoch, {total_steps} steps"
              + (f" (stopping at {stop_at})" if stop_at < total_steps else "")
              + (f", radar sweep dropout {cfg.sweep_dropout:g}" if cfg.sweep_dropout else ""))
        if checkpoint is not None:
            print(f"resuming {out / 'last.pt'}: step {run.step}, epoch {run.epoch}, {checkpoint['samples_done']} samples "
                  "into the epoch")

    log = MetricsLog(out, keep_rows=checkpoint["metrics_rows"] if checkpoint else 0,
                     purge_step=run.step + 1 if checkpoint else None) if master else None
    if log and checkpoint is not None:
        log.write({"kind": "resume", "step": run.step, "epoch": run.epoch, "samples_done": checkpoint["samples_done"],
                   "processes": world, "restart": int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"))})

    def save(name: str) -> None:
        if master:
            save_atomically(checkpoint_payload(model, cfg, identity, image_weights, optimizer, scheduler, run, per_step,
                                               log.rows), out / name)

    sync_counter = CudaSyncCounter(cfg.count_cuda_syncs if device_type == "cuda" else 0)
    bar = tqdm(total=stop_at, initial=run.step, desc="train", unit="step", disable=not (master and cfg.progress),
               dynamic_ncols=True)
    final_size = train_loader.dataset.image_aug.final_size
    last_save = last_plot = time.monotonic()

    # ---- the loop
    model.train()
    while run.step < stop_at and run.epoch < cfg.epochs:
        train_loader.set_epoch(run.epoch)
        if run.micro_done:  # resuming mid-epoch: skip what was trained on, without loading it
            train_loader.sampler.skip_first(run.micro_done * cfg.batch_size)
        totals = StepTotals(device)
        t_last = totals.start
        for micro, batch in enumerate(train_loader, start=run.micro_done):
            totals.waited += time.perf_counter() - t_last
            seed_stochastic_layers(cfg.seed, rank, run.epoch, micro)
            if micro % accumulation == 0:
                buffers = snapshot_buffers(model)
                if sync_counter.wanted(run.step, stop_at):
                    sync_counter.start()
            batch = to_device(batch, device, final_size)
            boundary = (micro + 1) % accumulation == 0
            losses = forward_backward(net, batch, model_cfg.loss, accumulation, no_sync=distributed and not boundary,
                                      device_type=device_type, amp_dtype=amp_dtype)
            totals.add(losses, len(batch["token"]) * world, accumulation)
            if run.epoch == 0 and micro < accumulation and checkpoint is None:
                first_step_tokens.extend(batch["token"])
            run.micro_done = micro + 1
            if boundary:
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                due = master and (time.monotonic() - last_save >= 60 * cfg.checkpoint_every)
                # host syncs at the step's end only: every rank learns whether any rank saw a
                # non-finite value (and whether rank 0 wants a checkpoint); rank 0 reads the values it logs
                bad, save_now = agree_any([~(totals.finite & torch.isfinite(grad_norm)), due], device, distributed)
                values = totals.values(grad_norm) if master else None
                now, syncs = time.perf_counter(), sync_counter.stop()
                if bad:
                    skip_step(optimizer, model, buffers, run, cfg.max_bad_steps, log, values, micro, out)
                else:
                    lr = take_step(optimizer, scheduler, run)
                    if master:
                        log.write(train_row(run, lr, values, totals, now, device, syncs))
                        bar.set_postfix(loss=f"{values['total']:.3f}", lr=f"{lr:.2e}")
                        bar.update(1)
                if save_now and run.micro_done != micro_per_epoch and run.step < stop_at:  # else saved below
                    save("last.pt")
                    last_save = time.monotonic()
                totals = StepTotals(device, start=now)
            t_last = time.perf_counter()
            if run.micro_done == micro_per_epoch or (boundary and run.step >= stop_at):
                break
        if run.micro_done == micro_per_epoch:
            run.epoch, run.micro_done = run.epoch + 1, 0
        # ---- validation and checkpoints at each epoch end (and at the final step)
        improved = record_validation(log, run, validate(model, val_loader, device, amp_dtype, distributed), cfg.task)
        save("last.pt")
        last_save = time.monotonic()
        if improved:
            save("best.pt")
        if master and time.monotonic() - last_plot >= PLOT_EVERY_S:
            plot_curves(out / "metrics.jsonl", out / "curves.png")
            last_plot = time.monotonic()
    bar.close()
    if master:
        plot_curves(out / "metrics.jsonl", out / "curves.png")
    if log:
        log.close()
    if distributed:
        barrier(device)
        dist.destroy_process_group()
    return {"step": run.step, "epoch": run.epoch, "best_iou": run.best_iou, "best_by": BEST_BY_TASK[cfg.task], "out": str(out), "rank": rank,
            "skipped_steps": run.skipped, "first_step_tokens": first_step_tokens}
