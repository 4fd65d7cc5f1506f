"""The training step waits for the device only a fixed number of times.

On CUDA every call that needs a device value on the host (``.item()``, ``int(t)``,
``.tolist()``, a boolean mask, ``nonzero``/``unique`` and other ops whose output size depends on
the data, a tensor built from host values on the device, ``linalg.inv``'s error check) stalls the
host until the GPU has caught up, and the next kernels queue only after it. This machine has no
GPU, so the test counts those calls on CPU: :class:`HostSyncCounter` instruments the tensor
methods and torch functions that synchronise on CUDA, and one training step of ``tiny`` and one
of the ``full`` preset's PTv3 run under it.

The bound, per optimiser step (see docs/model.md):
- 2 at the step boundary (car1_model.training.train): ``agree_any``'s one read of the skip / save
  flags, and rank 0's one read of the logged loss parts and grad norm;
- 1 per micro-batch with radar points: PTv3's ``measure_levels`` reads every level's voxels
  per sample at once (the data-dependent sizes of the batch), reused by all blocks.
AdamW's step counters are host tensors on CUDA as well (``capturable=False``): reading them
is no device synchronisation, so the counter is told to leave them out.

What a CPU count cannot see: a ``.to("cpu")`` (on CPU the same call as ``.to(x.device)``) and
waits inside C++ ops; on a GPU, ``torch.cuda.set_sync_debug_mode("warn")`` reports those.
"""
from __future__ import annotations

import contextlib
import threading
import traceback
from typing import Any, Callable

import pytest
import torch

from car1_model import build_car1, car1_loss
from car1_model.network.config import preset
from car1_model.training.distributed import agree_any, seed_stochastic_layers
from car1_model.network.radar_bev import RadarBranch
from car1_model.network.synthetic import synthetic_batch
from car1_model.training.train import lr_factor, snapshot_buffers, to_device

STEP_BOUNDARY_SYNCS = 2  # agree_any + the logged values (car1_model/training/train.py)
PTV3_SYNCS_PER_BATCH = 1  # measure_levels


def _is_mask(index: Any) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in items)


def _to_device(kwargs: dict) -> bool:
    return kwargs.get("device") not in (None, "cpu")


def _repeat_interleave_syncs(args: tuple, kwargs: dict) -> bool:
    """Without output_size, repeats given as a tensor (or the repeats-only form) make the output
    length a device value."""
    if kwargs.get("output_size") is not None:
        return False
    if len(args) == 1 and "repeats" not in kwargs:
        return True
    repeats = args[1] if len(args) > 1 else kwargs.get("repeats")
    return isinstance(repeats, torch.Tensor)


# (owner, attribute, predicate(args, kwargs) -> synchronises on CUDA)
ALWAYS = lambda args, kwargs: True  # noqa: E731
SYNCHRONISING: list[tuple[Any, str, Callable[[tuple, dict], bool]]] = [
    *[(torch.Tensor, name, ALWAYS) for name in (
        "item", "tolist", "__bool__", "__int__", "__float__", "__index__", "cpu", "numpy", "nonzero", "argwhere",
        "unique", "unique_consecutive", "masked_select", "bincount")],
    (torch.Tensor, "__getitem__", lambda args, kwargs: _is_mask(args[1])),
    (torch.Tensor, "__setitem__", lambda args, kwargs: _is_mask(args[1])),
    (torch.Tensor, "masked_scatter", ALWAYS),
    (torch.Tensor, "repeat_interleave", _repeat_interleave_syncs),
    (torch.Tensor, "new_tensor", ALWAYS),
    *[(torch, name, ALWAYS) for name in (
        "nonzero", "argwhere", "unique", "unique_consecutive", "masked_select", "bincount", "equal", "allclose",
        "is_nonzero", "inverse")],
    (torch, "repeat_interleave", _repeat_interleave_syncs),
    (torch, "where", lambda args, kwargs: len(args) + len(kwargs) == 1),  # where(condition): nonzero
    # host values copied to the device with a blocking copy (device="cpu" written out names the
    # host: such a tensor stays there on a CUDA machine too, as AdamW's step counters do)
    (torch, "tensor", lambda args, kwargs: _to_device(kwargs)),
    (torch, "as_tensor", lambda args, kwargs: _to_device(kwargs) and not isinstance(args[0], torch.Tensor)),
    (torch.linalg, "inv", ALWAYS),  # reads its error flag on the host (inv_ex does not)
    (torch.linalg, "cholesky", ALWAYS),
]


class HostSyncCounter:
    """Counts (with where they came from) the calls that would wait for a CUDA device.

    ``exempt(tensor)`` leaves out calls on tensors that live on the host even on CUDA. Nested
    instrumented calls (``Tensor.unique`` calling ``torch.unique``) count once."""

    def __init__(self, exempt: Callable[[torch.Tensor], bool] = lambda t: False) -> None:
        self.exempt = exempt
        self.calls: list[str] = []
        self.exempted = 0
        self._depth = threading.local()

    @property
    def count(self) -> int:
        return len(self.calls)

    def _wrap(self, name: str, original: Callable, synchronises: Callable[[tuple, dict], bool]) -> Callable:
        counter = self

        def instrumented(*args, **kwargs):
            depth = getattr(counter._depth, "value", 0)
            if depth == 0 and synchronises(args, kwargs):
                if args and isinstance(args[0], torch.Tensor) and counter.exempt(args[0]):
                    counter.exempted += 1
                else:
                    frame = traceback.extract_stack(limit=2)[0]
                    counter.calls.append(f"{name} at {frame.filename.rsplit('/', 2)[-1]}:{frame.lineno} ({frame.name})")
            counter._depth.value = depth + 1
            try:
                return original(*args, **kwargs)
            finally:
                counter._depth.value = depth

        return instrumented

    @contextlib.contextmanager
    def active(self):
        saved = []
        for owner, attr, predicate in SYNCHRONISING:
            had_own = attr in vars(owner)
            original = getattr(owner, attr)
            saved.append((owner, attr, had_own, original))
            setattr(owner, attr, self._wrap(f"{getattr(owner, '__name__', owner)}.{attr}", original, predicate))
        try:
            yield self
        finally:
            for owner, attr, had_own, original in reversed(saved):
                if had_own:
                    setattr(owner, attr, original)
                else:
                    delattr(owner, attr)


def optimiser_steps_exempt(optimizer: torch.optim.Optimizer) -> Callable[[torch.Tensor], bool]:
    """AdamW's ``step`` counters: host tensors on CUDA too (capturable=False)."""
    return lambda t: any(t is state.get("step") for state in optimizer.state.values())


# one torch thread per test: the two cores are shared, and oversubscription makes CPU tests far slower
pytestmark = pytest.mark.usefixtures("one_thread")


def train_step(model: torch.nn.Module, loss_of: Callable, micro_batches: list[dict], counter: HostSyncCounter) -> dict:
    """One optimiser step the way car1_model.training.train.train takes it (one process): micro-batches
    to the device, forward, loss, backward, then at the boundary the grad clip, the one
    agree_any read, rank 0's one read of the logged values, AdamW and the schedule."""
    device = torch.device("cpu")
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, 10, 2))
    counter.exempt = optimiser_steps_exempt(optimizer)
    accumulation = len(micro_batches)
    model.train()
    with counter.active():
        finite = torch.ones((), dtype=torch.bool, device=device)
        parts: dict[str, torch.Tensor] = {}
        for micro, batch in enumerate(micro_batches):
            seed_stochastic_layers(0, 0, 0, micro)
            if micro == 0:
                snapshot_buffers(model)
            batch = to_device(batch, device)
            losses = loss_of(model, batch)
            (losses["total"] / accumulation).backward()
            finite &= torch.isfinite(losses["total"].detach())
            for name, value in losses.items():
                parts[name] = parts.get(name, 0.0) + value.detach().float() / accumulation
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        bad, save_now = agree_any([~(finite & torch.isfinite(grad_norm)), False], device, False)
        logged = {**parts, "grad_norm": grad_norm.detach().float()}
        values = dict(zip(logged, torch.stack(list(logged.values())).tolist()))
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        scheduler.step()
    assert not bad and not save_now
    return values


def car1_losses(model, batch):
    return car1_loss(model(batch), batch, model.cfg.loss)


def tiny_batches(count: int) -> list[dict]:
    """uint8 images, as the loader ships them (the model normalises them on its device)."""
    batches = []
    for seed in range(count):
        b = synthetic_batch(1, (32, 96), [120], seed=seed)
        b["images"] = (b["images"] * 40 + 128).clamp(0, 255).to(torch.uint8)
        batches.append(b)
    return batches


def test_tiny_training_step_syncs_only_at_the_step_boundary_and_once_per_radar_batch():
    torch.manual_seed(0)
    model = build_car1("tiny")  # fusion: both branches
    counter = HostSyncCounter()
    values = train_step(model, car1_losses, tiny_batches(2), counter)
    assert all(v == v for v in values.values()) and values["grad_norm"] > 0
    assert counter.count == STEP_BOUNDARY_SYNCS + 2 * PTV3_SYNCS_PER_BATCH, counter.calls
    assert sum("measure_levels" in c for c in counter.calls) == 2, counter.calls
    # AdamW read its host-side step counter once per parameter tensor: left out, but seen
    assert counter.exempted == sum(1 for _ in model.parameters())


def test_full_width_ptv3_training_step_reads_the_sizes_of_a_batch_once():
    """The full preset's PTv3 (5 levels, patches of 64, drop path) with the radar scatter into
    the 256 grid: the sizes of every level come in one read however many blocks use them."""
    cfg = preset("full")
    torch.manual_seed(0)
    branch = RadarBranch(cfg.ptv3, cfg.radar_bev)
    batch = synthetic_batch(2, (32, 96), [300, 180], seed=3)

    def point_losses(module, b):
        bev = module.point_bev(b["radar_points"], b["radar_features"], b["radar_offsets"])
        return {"total": bev.square().mean()}

    counter = HostSyncCounter()
    values = train_step(branch, point_losses, [batch], counter)
    assert values["grad_norm"] > 0
    assert counter.count == STEP_BOUNDARY_SYNCS + PTV3_SYNCS_PER_BATCH, counter.calls
    # far more users of those sizes than reads: 9 blocks with their patches, 4 poolings
    assert len([m for m in branch.ptv3.modules() if type(m).__name__ == "PTv3Block"]) == 9


def test_the_counter_sees_a_deliberate_sync_inside_forward():
    """A tiny step (radar mode: the cheapest) with one ``.item()`` in the U-Net's forward counts
    exactly one more."""
    torch.manual_seed(0)
    model = build_car1("tiny", mode="radar")
    model.decoder.register_forward_hook(lambda module, args, out: out.sum().item() and None)
    counter = HostSyncCounter()
    train_step(model, car1_losses, tiny_batches(1), counter)
    assert counter.count == STEP_BOUNDARY_SYNCS + PTV3_SYNCS_PER_BATCH + 1, counter.calls
    assert sum("Tensor.item" in c for c in counter.calls) == 1, counter.calls


x = torch.arange(6.0)
mask = x > 2
counts = torch.tensor([1, 2, 3])
matrix = torch.eye(3) * 2


def _set_masked():
    y = x.clone()
    y[mask] = 0.0


@pytest.mark.parametrize("call, syncs", [
    (lambda: x.sum().item(), 1), (lambda: int(x[2]), 1), (lambda: float(x[2]), 1), (lambda: bool(x[2]), 1),
    (lambda: x.tolist(), 1), (lambda: x.nonzero(), 1), (lambda: torch.nonzero(x), 1), (lambda: x.unique(), 1),
    (lambda: torch.unique(x, return_inverse=True), 1), (lambda: x[mask], 1), (_set_masked, 1),
    (lambda: torch.where(mask), 1), (lambda: torch.repeat_interleave(counts), 1),
    (lambda: torch.repeat_interleave(x[:3], counts), 1), (lambda: x[:3].repeat_interleave(counts), 1),
    (lambda: torch.bincount(counts), 1), (lambda: torch.tensor([1.0], device=x.device), 1), (lambda: x.cpu(), 1),
    (lambda: x.numpy(), 1), (lambda: torch.linalg.inv(matrix), 1), (lambda: torch.masked_select(x, mask), 1),
    (lambda: list(range(x.long()[3])), 1),
    # the sync-free forms the model uses instead
    (lambda: torch.repeat_interleave(x[:3], counts, output_size=6), 0), (lambda: x[counts], 0),
    (lambda: torch.where(mask, x, -x), 0), (lambda: torch.tensor([1.0]), 0), (lambda: torch.tensor(0.0, device="cpu"), 0), (lambda: torch.linalg.inv_ex(matrix), 0),
    (lambda: torch.full((), 3.0, device=x.device), 0), (lambda: x[1:] != x[:-1], 0),
])
def test_each_synchronising_call_is_counted_once(call, syncs):
    counter = HostSyncCounter()
    with counter.active():
        call()
    assert counter.count == syncs, counter.calls
    # and the instrumentation is gone afterwards
    assert "item" not in vars(torch.Tensor) and torch.where is not None and x[mask].shape == (3,)


def test_cuda_sync_counter_counts_the_warnings_of_sync_debug_mode():
    """CudaSyncCounter (what ``car1 train --count-cuda-syncs`` uses on CUDA): between start and
    stop the sync debug mode is "warn" and each of its warnings counts once, none shown; other
    warnings pass through; which steps count. CUDA's own warnings are stood in for here by
    warnings of the same text (the device is not here)."""
    import warnings

    from car1_model.training.profiling import CUDA_SYNC_WARNING, CudaSyncCounter

    modes = []
    counter = CudaSyncCounter(2, set_mode=modes.append)
    assert counter.stop() is None  # not started
    assert [counter.wanted(step, 10) for step in (0, 7, 8, 9)] == [False, False, True, True]
    assert not CudaSyncCounter(0).wanted(9, 10)
    with warnings.catch_warnings(record=True) as outside:
        warnings.simplefilter("always")
        counter.start()
        for _ in range(3):
            warnings.warn(CUDA_SYNC_WARNING, UserWarning)  # the same line thrice: each counts
        warnings.warn("something else", RuntimeWarning)
        assert counter.stop() == 3
    assert modes == ["warn", "default"]
    assert [str(w.message) for w in outside] == ["something else"]
