"""Small DDP helpers for ``car1 train``: the process group, decisions every rank takes together,
and per-rank randomness of the stochastic layers."""
from __future__ import annotations

import os
from datetime import timedelta

import numpy as np
import torch
import torch.distributed as dist


def rank_device(device_type: str, local_rank: int) -> torch.device:
    """This rank's device: its local GPU on CUDA, else the CPU."""
    return torch.device("cuda", local_rank) if device_type == "cuda" else torch.device(device_type)


def init_distributed(device_type: str, timeout_minutes: float) -> tuple[int, int, int]:
    """(rank, world size, local rank); joins the process group when launched by torchrun.

    On CUDA the rank's GPU is made current before the group exists and is named to it
    (``device_id``): NCCL then binds its communicator to that GPU at once, rather than guessing
    one (GPU 0 for every rank) at the first collective. ``timeout_minutes`` bounds every
    collective: a rank whose peer died outside torchrun's watch (which tears the group down
    itself) fails after it rather than waiting for ever."""
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = rank_device(device_type, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1, 0
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo", timeout=timedelta(minutes=timeout_minutes),
                            device_id=device if device.type == "cuda" else None)
    return dist.get_rank(), dist.get_world_size(), local_rank


def barrier(device: torch.device) -> None:
    """Every rank waits for the others; on CUDA naming this rank's GPU (NCCL would otherwise
    pick the device by its own guess and warn)."""
    dist.barrier(device_ids=[device.index]) if device.type == "cuda" else dist.barrier()


def agree_any(flags: list[torch.Tensor | bool], device: torch.device, distributed: bool) -> list[bool]:
    """For each flag: true on any rank. One all-reduce and one host sync for all of them, so
    every rank takes the same decision (skip a step, save a checkpoint) at the same step."""
    # host flags filled on the device (torch.as_tensor would be one more synchronising copy)
    local = torch.stack([f.to(device, torch.float32).reshape(()) if torch.is_tensor(f) else
                         torch.full((), float(f), device=device) for f in flags])
    if distributed:
        dist.all_reduce(local, op=dist.ReduceOp.MAX)
    return [bool(v) for v in local.tolist()]


def seed_stochastic_layers(seed: int, rank: int, epoch: int, micro: int) -> None:
    """Seed torch's global generator (DropPath, PTv3's order shuffles) from the micro-step's
    place in the run. The draws are then a function of (seed, rank, epoch, micro): a resumed
    run draws what the uninterrupted run drew, whatever else took numbers from the generator
    before (loader iterators, validation), and each rank draws its own."""
    state = np.random.SeedSequence([seed, rank, epoch, micro]).generate_state(2, dtype=np.uint32)
    torch.manual_seed(int(state[0]) << 32 | int(state[1]))
