"""DDP never hangs: faults one rank meets alone, under 2 gloo ranks on CPU (torchrun).

Each test launches ``python -m torch.distributed.run --standalone --nproc-per-node=2`` on a
small script that injects the fault on rank 1 by monkeypatching (the fix itself lives in the
library) and runs ``train()``. A run must either finish or end every rank with one clear
error, in bounded time. Hang guards, outermost first: the subprocess timeout; a faulthandler
watchdog in every rank that dumps all stacks and exits (a hang then fails with tracebacks);
and the elapsed time, asserted well below both.
"""
from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from car1_data.errors import Car1InputError

ROOT = Path(__file__).resolve().parents[1]
HANG_GUARD_S = 300  # subprocess timeout
WATCHDOG_S = 240  # each rank dumps its stacks and exits after this long
BOUND_S = 150  # a healthy launch of tiny takes ~20-40 s on two cores

RANK_SCRIPT = textwrap.dedent(
    """
    import faulthandler, json, os, sys
    faulthandler.dump_traceback_later(float(os.environ["CAR1_TEST_WATCHDOG_S"]), exit=True)
    import torch
    import car1_model.training.train as train_module
    from car1_data.training.dataset import Car1Dataset
    from car1_data.errors import Car1InputError

    config, report_dir, faults = json.loads(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    rank = int(os.environ["RANK"])
    report = {"rank": rank, "pid": os.getpid(), "radar_points_fed": []}

    def write_report():
        with open(os.path.join(report_dir, f"rank{rank}.json"), "w") as f:
            json.dump(report, f)

    write_report()
    real_to_device = train_module.to_device

    def to_device(batch, *args, **kwargs):  # every batch the model is fed, training and validation
        if rank == 1 and faults.get("no_radar_on_rank1"):
            batch = dict(batch, radar_points=batch["radar_points"][:0], radar_features=batch["radar_features"][:0],
                         radar_offsets=torch.zeros_like(batch["radar_offsets"]))
        report["radar_points_fed"].append(len(batch["radar_points"]))
        write_report()
        return real_to_device(batch, *args, **kwargs)

    train_module.to_device = to_device
    fail_at = faults.get("rank1_loader_raises_at_batch")
    if rank == 1 and fail_at:
        real_getitems, calls = Car1Dataset.__getitems__, []

        def getitems(self, keys):
            if self.augment:  # the training set
                calls.append(keys)
                if len(calls) == fail_at:  # the message store.ArrayReader gives a damaged chunk
                    raise Car1InputError(f"{self.store_path}/camera/jpeg/c/0/0/0: chunk 1 checksum mismatch (corrupt store)")
            return real_getitems(self, keys)

        Car1Dataset.__getitems__ = getitems
    if faults.get("iou_threshold") is not None:
        import functools
        train_module.VehicleIoU = functools.partial(train_module.VehicleIoU, threshold=faults["iou_threshold"])
    report["result"] = train_module.train(train_module.TrainConfig(**config))
    write_report()
    """
)


@pytest.fixture(scope="module")
def cache(train_cache) -> Path:
    return train_cache


def _config(cache: Path, out: Path, **kw) -> dict:
    base = dict(cache=str(cache), out=str(out), preset="tiny", mode="camera", epochs=1, batch_size=1, effective_batch=2,
                workers=0, limit_train=2, limit_val=2, input_scale=0.2, progress=False, seed=3, max_steps=1)
    base.update(kw)
    return base


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")  # a zombie has ended


def _launch(tmp_path: Path, config: dict, faults: dict, watchdog_s: float = WATCHDOG_S, launcher_args: tuple = ()):
    """torchrun, 2 gloo ranks; returns (exit code, stdout + stderr, seconds, per-rank reports)."""
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    reports = tmp_path / "reports"
    reports.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "CAR1_TEST_WATCHDOG_S": str(watchdog_s)}
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
                           *launcher_args, str(script), json.dumps(config), str(reports), json.dumps(faults)],
                          env=env, capture_output=True, text=True, timeout=HANG_GUARD_S)
    elapsed = time.monotonic() - start
    ranks = {int(p.stem.removeprefix("rank")): json.loads(p.read_text()) for p in reports.glob("rank*.json")}
    assert sorted(ranks) == [0, 1], (sorted(ranks), done.stderr[-3000:])
    assert not any(_alive(r["pid"]) for r in ranks.values()), "a rank outlived torchrun"
    return done.returncode, done.stdout + done.stderr, elapsed, ranks


def _rows(out: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines()) if r["kind"] == kind]


def test_a_rank_without_validation_samples_nor_radar_points_fusion(cache, tmp_path, monkeypatch):
    """Two faults rank 1 meets alone, in one launch (fusion, 2 steps, limit_val=1), with the
    dense BEV blocks compiled (``--compile``, backend aot_eager: dynamo and AOT autograd without
    code generation) around the synchronised BatchNorms, whose all-reduces run outside the graphs:
    - its batches hold no radar points (an empty sweep): PTv3 still gets a (zero) gradient on
      that rank, so DDP's all-reduce completes and both steps are taken;
    - it has no validation sample: its sums are zeros under the same counter names, and the
      val row equals one process evaluating the saved weights on that one sample. At
      threshold 0.5 the IoU of tiny after two steps is 0 (it predicts the prior everywhere),
      which any sum would give; predicting every cell (threshold -1) makes each IoU a
      non-zero function of the sample's cells, so a wrong sum shows."""
    from car1_model import load_checkpoint
    from car1_model.training import train as train_module
    from car1_model.training.metrics import FIXED_COUNTERS, VehicleIoU

    out = tmp_path / "run"
    config = _config(cache, out, mode="fusion", limit_train=4, max_steps=2, limit_val=1, compile=True,
                     compile_backend="aot_eager")
    code, log, elapsed, ranks = _launch(tmp_path, config, {"no_radar_on_rank1": True, "iou_threshold": -1.0})
    assert code == 0, log[-3000:]
    assert elapsed < BOUND_S, elapsed
    assert [r["result"]["step"] for r in (ranks[0], ranks[1])] == [2, 2]
    # two training batches each, then the one validation batch on rank 0 and none on rank 1
    assert len(ranks[0]["radar_points_fed"]) == 3 and min(ranks[0]["radar_points_fed"]) > 0
    assert ranks[1]["radar_points_fed"] == [0, 0]
    assert [r["step"] for r in _rows(out, "train")] == [1, 2]
    assert all(math.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 for r in _rows(out, "train"))
    (row,) = _rows(out, "val")
    ddp_iou = {k: v for k, v in row.items() if k.startswith("vehicle")}
    assert sorted(ddp_iou) == sorted(FIXED_COUNTERS)
    assert all(math.isfinite(v) and v > 0 for v in ddp_iou.values()), ddp_iou
    # one process, not compiled, the checkpoint's weights (rank 0's) on the first validation sample
    model, _ = load_checkpoint(out / "last.pt")
    loader = train_module.build_loader(cache / "val.zarr", augment=False, batch_size=1, shuffle=False, drop_last=False,
                                       workers=0, seed=3, radar_filter="devkit", input_scale=0.2, limit=1,
                                       label_protocol=train_module.DEFAULT_LABEL_PROTOCOL)  # the run's (a new run's default)
    monkeypatch.setattr(train_module, "VehicleIoU", functools.partial(VehicleIoU, threshold=-1.0))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single = train_module.validate(model, loader, torch.device("cpu"), None, distributed=False)
    finally:
        torch.set_num_threads(threads)
    assert ddp_iou == single


def test_radar_mode_without_radar_points_then_a_loader_error(cache, tmp_path):
    """Two faults on rank 1, one after the other (one launch, to keep the file quick).
    Radar mode, rank 1's batches hold no radar points: its first step must complete (rank 0
    logs step 1 only once the gradient all-reduce, which needs every bucket from rank 1, is
    done). Then rank 1's loader raises a Car1InputError naming a shard file at its 2nd batch,
    while rank 0 waits in that step's collectives: torchrun must stop every rank and exit
    non-zero, in bounded time, with the error line in its output."""
    out = tmp_path / "run"
    code, log, elapsed, ranks = _launch(tmp_path, _config(cache, out, mode="radar", limit_train=4, max_steps=2),
                                        {"no_radar_on_rank1": True, "rank1_loader_raises_at_batch": 2})
    assert [r["step"] for r in _rows(out, "train")] == [1], log[-3000:]  # the empty-radar step went through
    assert set(ranks[1]["radar_points_fed"]) == {0} and len(ranks[1]["radar_points_fed"]) == 1
    assert code != 0 and elapsed < BOUND_S, (code, elapsed, log[-3000:])
    line = f"{Car1InputError.__module__}.Car1InputError: {cache}/train.zarr/camera/jpeg/c/0/0/0: chunk 1 checksum mismatch (corrupt store)"
    assert line in log, log[-3000:]
    assert "result" not in ranks[0] and "result" not in ranks[1]  # neither rank went on as if nothing happened
