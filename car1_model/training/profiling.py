"""Run the network for shapes and FLOPs without computing the dense parts; count the host
synchronisations CUDA reports during training steps.

The dense blocks (image branch, view transform, radar neck, fusion, U-Net, heads) run on the
``meta`` device, which only propagates shapes; PTv3 has data-dependent sizes (unique voxels,
neighbour tables) and runs for real on the given model's device. Used by the full-preset shape
test and by bench/bench_model.py (with ``torch.utils.flop_counter.FlopCounterMode``).
"""
from __future__ import annotations

import copy
import warnings
from typing import Any, Callable

import torch

from car1_model.network.car1 import CaR1


def to_meta(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v.to("meta") if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def meta_model(model: CaR1) -> CaR1:
    """A shape-only twin of ``model`` (parameters and buffers on the meta device)."""
    return copy.deepcopy(model).to("meta")


def split_forward(model: CaR1, meta: CaR1, batch: dict[str, Any], on_point_bev=None) -> dict[str, torch.Tensor]:
    """Forward with the dense parts on ``meta`` and PTv3 + the scatter on ``model``.

    ``on_point_bev`` (optional) is called around the real part, e.g. to pause a FLOP counter.
    """
    meta_batch = to_meta(batch)
    camera = meta.encode_camera(meta_batch) if meta.camera is not None else None
    radar = None
    if model.radar is not None:
        with torch.no_grad():
            point_bev = model.radar.point_bev(batch["radar_points"], batch["radar_features"], batch["radar_offsets"])
        radar = meta.radar.neck(point_bev.to("meta"))
    return meta.decode(camera, radar)


CUDA_SYNC_WARNING = "called a synchronizing CUDA operation"  # what sync debug mode "warn" says, per sync


class CudaSyncCounter:
    """The host synchronisations CUDA itself reports in a training step: between ``start`` and
    ``stop``, ``torch.cuda.set_sync_debug_mode("warn")`` makes every synchronising CUDA call
    warn; the warnings are caught (not printed) and counted. ``last_steps``: how many of a
    run's final optimiser steps count (0: none). Counting slows a step (each warning captures
    a stack), so counted steps are left out of timings. ``set_mode`` is for tests."""

    def __init__(self, last_steps: int, set_mode: Callable[[str], None] | None = None) -> None:
        self.last_steps = last_steps
        self._set_mode = set_mode
        self._window: warnings.catch_warnings | None = None
        self._caught: list[warnings.WarningMessage] = []

    def wanted(self, step: int, stop_at: int) -> bool:
        """Count the optimiser step after ``step``?"""
        return self.last_steps > 0 and step >= stop_at - self.last_steps

    def start(self) -> None:
        self._window = warnings.catch_warnings(record=True)
        self._caught = self._window.__enter__()
        warnings.simplefilter("always")  # every sync warns, not only the first from a line
        (self._set_mode or torch.cuda.set_sync_debug_mode)("warn")

    def stop(self) -> int | None:
        """The syncs since ``start``, or None when not counting. Other warnings are shown."""
        if self._window is None:
            return None
        (self._set_mode or torch.cuda.set_sync_debug_mode)("default")
        self._window.__exit__(None, None, None)
        self._window = None
        syncs = 0
        for caught in self._caught:
            if CUDA_SYNC_WARNING in str(caught.message):
                syncs += 1
            else:
                warnings.warn_explicit(caught.message, caught.category, caught.filename, caught.lineno)
        return syncs
