"""The long run's faults: non-finite steps, kill -9 and restarts (one process and under
torchrun), another number of processes on resume, several nodes, per-rank DropPath.

Every exactness claim here is checked with one torch thread per process, where two
uninterrupted runs are bit-identical."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from car1_data.errors import Car1InputError
from car1_model.training.train import TrainConfig, train
from tests import faults
from tests.test_train import _config as tiny_run_config

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 600  # a hang guard for each launch, far above what a launch takes


@pytest.fixture(scope="module")
def cache(train_cache) -> Path:
    return train_cache


def _config(cache: Path, out: Path, **kw) -> TrainConfig:
    """test_train's tiny run in radar mode (PTv3's order shuffles and DropPath draw random
    numbers; the cheapest mode): 4 training samples, 2 epochs of 2 steps of 2 micro-steps."""
    return tiny_run_config(cache, out, **{"mode": "radar", **kw})


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def _assert_same_state(a: Path, b: Path) -> None:
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys() and len(sa) > 50
    for name in sa:
        torch.testing.assert_close(sa[name], sb[name], rtol=0, atol=0, msg=name)


def _rows(run: Path, kind: str | None = None) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if kind is None or r["kind"] == kind]


def _skip_samples_in_checkpoint(path: Path, samples: int, samples_per_epoch: int) -> None:
    """Move a checkpoint's data position on, as if those samples' steps never happened."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    position = checkpoint["samples_done"] + samples
    checkpoint["epoch"] += position // samples_per_epoch
    checkpoint["samples_done"] = position % samples_per_epoch
    torch.save(checkpoint, path)


def _step_samples(records: dict, micro_per_step: int) -> dict[tuple[int, int], list[str]]:
    """(epoch, optimiser step in the epoch) -> the sorted tokens of all ranks' micro-steps."""
    steps: dict[tuple[int, int], list[str]] = {}
    for (_, epoch, micro), row in records.items():
        steps.setdefault((epoch, micro // micro_per_step), []).extend(row["tokens"])
    return {k: sorted(v) for k, v in steps.items()}


def _cli(cache: Path, out: Path, **options) -> list[str]:
    args = {"--cache": cache, "--out": out, "--preset": "tiny", "--mode": "radar", "--epochs": 2, "--batch-size": 1,
            "--effective-batch": 2, "--workers": 1, "--limit-train": 4, "--limit-val": 2, "--input-scale": 0.2,
            "--seed": 3, "--checkpoint-every": 0, **options}
    return [sys.executable, "-m", "cli", "train", *[str(x) for kv in args.items() for x in kv]]


def _wait_for_step(run: Path, step: int, process: subprocess.Popen, timeout: float = TIMEOUT) -> None:
    """Return once metrics.jsonl has a train row of ``step`` (the process still running)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, f"the run ended (code {process.returncode}) before step {step}"
        try:
            if any(r["kind"] == "train" and r["step"] >= step for r in _rows(run)):
                return
        except (FileNotFoundError, json.JSONDecodeError):  # not written yet, or a line half-written
            pass
        time.sleep(0.02)
    raise AssertionError(f"no step {step} within {timeout} s")


def kill_9_at_step(command: list[str], env: dict, run: Path, step: int) -> None:
    """Start ``command`` and kill -9 it once ``run`` logged optimiser step ``step``."""
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_step(run, step, process)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL


def _worker_pid(tag: str, rank: int) -> int:
    """The pid of torchrun's worker of ``rank`` among the processes started with ``tag``."""
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"CAR1_TEST_TAG={tag}".encode() in env and f"RANK={rank}".encode() in env and b"LOCAL_RANK=" + str(rank).encode() in env:
            return int(pid)
    raise AssertionError(f"no worker of rank {rank}")


# --------------------------------------------------------------------------- non-finite steps


@pytest.fixture(scope="module")
def one_step_run(cache, tmp_path_factory) -> Path:
    """The run folder of the tiny radar run stopped after its first optimiser step."""
    out = tmp_path_factory.mktemp("one_step") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(_config(cache, out, max_steps=1))
    finally:
        torch.set_num_threads(threads)
    return out


def test_non_finite_steps_never_reach_the_weights(cache, tmp_path, one_thread, one_step_run):
    """A NaN loss in one micro-step and an inf in one gradient: both optimiser steps are
    skipped, and the weights equal a run in which those two steps never happened."""
    run = _config(cache, tmp_path / "faulty", epochs=2)  # 2 steps of 2 micro-steps per epoch
    undo = faults.install({"nan_loss": [[0, 0, 2]], "inf_grad": [[0, 1, 1]]})  # epoch 0 step 2, epoch 1 step 1
    try:
        result = train(run)
    finally:
        undo()
    assert result["skipped_steps"] == 2 and result["step"] == 2
    skipped = _rows(tmp_path / "faulty", "skipped")
    assert [(r["epoch"], r["micro"]) for r in skipped] == [(0, 3), (1, 1)]
    assert [r["step"] for r in _rows(tmp_path / "faulty", "train")] == [1, 2]

    # the reference: stop before the faulty steps, move the data position past them, resume
    ref = tmp_path / "reference"
    shutil.copytree(one_step_run, ref)
    _skip_samples_in_checkpoint(ref / "last.pt", 4, 4)
    assert train(_config(cache, ref, epochs=2))["step"] == 2
    _assert_same_state(tmp_path / "faulty" / "last.pt", ref / "last.pt")
    lrs = lambda run: [r["lr"] for r in _rows(run, "train")]  # noqa: E731
    assert lrs(tmp_path / "faulty") == lrs(ref)  # the schedule moved on only with good steps


def test_consecutive_non_finite_steps_stop_the_run_with_a_good_last_checkpoint(cache, tmp_path, one_thread, one_step_run):
    every_loss_from_step_2 = [[0, e, m] for e in range(2) for m in range(4) if (e, m) >= (0, 2)]
    from typer.testing import CliRunner

    from cli.main import app

    undo = faults.install({"nan_loss": every_loss_from_step_2})
    try:  # car1 train, in this process: the run stops with one error line and exit code 1
        command = _cli(cache, tmp_path / "diverged", **{"--workers": 0, "--max-bad-steps": 3})[3:]
        result = CliRunner().invoke(app, command)
    finally:
        undo()
    assert result.exit_code == 1, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("car1: error:")]
    assert len(errors) == 1 and "3 optimiser steps in a row had a non-finite loss" in errors[0], result.output
    assert [r["in_a_row"] for r in _rows(tmp_path / "diverged", "skipped")] == [1, 2, 3]
    _assert_same_state(tmp_path / "diverged" / "last.pt", one_step_run / "last.pt")
    assert all(torch.isfinite(t).all() for t in _state(tmp_path / "diverged" / "last.pt").values() if t.is_floating_point())


def test_non_finite_steps_under_ddp_every_rank_skips(cache, tmp_path):
    """2 gloo ranks: rank 1's loss is NaN in a micro-step inside no_sync (epoch 1); in epoch 2
    only rank 0 sees an inf gradient. Every rank skips both steps; the weights (BatchNorm
    buffers included) equal the same 2-rank run stopped after its first step."""
    common = {"--epochs": 3, "--effective-batch": 4, "--workers": 0, "--checkpoint-every": 30,
              "--nproc-per-node": 2}  # 4 samples / (2 ranks x 1 x 2 accumulation): 1 step per epoch
    spec = {"nan_loss": [[1, 1, 0]], "inf_grad": [[0, 2, 1]]}
    faulty, ref = tmp_path / "faulty", tmp_path / "reference"
    done = subprocess.run(_cli(cache, faulty, **common), env=faults.subprocess_env(tmp_path, ROOT, spec),
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("non-finite loss or gradient, step skipped") == 2  # rank 0 reports, once each
    assert [(r["epoch"], r["step"]) for r in _rows(faulty, "skipped")] == [(1, 1), (2, 1)]
    assert [r["step"] for r in _rows(faulty, "train")] == [1] and [r["epoch"] for r in _rows(faulty, "val")] == [1, 2, 3]
    done = subprocess.run(_cli(cache, ref, **common, **{"--max-steps": 1}), env=faults.subprocess_env(tmp_path, ROOT),
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    _assert_same_state(faulty / "last.pt", ref / "last.pt")


# --------------------------------------------------------------------------- kill -9 and restarts


def test_kill_9_mid_epoch_then_the_same_command_continues_exactly(cache, tmp_path, one_thread):
    """One process, a loader worker process, PTv3's order shuffles drawing random numbers:
    kill -9 one step into epoch 2, run the same command again."""
    straight = train(_config(cache, tmp_path / "straight", workers=1, checkpoint_every=0))
    assert straight["step"] == 4
    run = tmp_path / "killed"
    command = _cli(cache, run)
    env = faults.subprocess_env(tmp_path, ROOT)
    kill_9_at_step(command, env, run, 3)
    killed_at = max(r["step"] for r in _rows(run, "train"))
    assert 3 <= killed_at < 4
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resuming" in done.stdout
    _assert_same_state(tmp_path / "straight" / "last.pt", run / "last.pt")
    train_rows = _rows(run, "train")
    assert [r["step"] for r in train_rows] == [1, 2, 3, 4]  # no duplicate rows of the redone steps
    assert [r["total"] for r in train_rows] == [r["total"] for r in _rows(tmp_path / "straight", "train")]
    assert [r["epoch"] for r in _rows(run, "val")] == [1, 2]
    assert len(_rows(run, "resume")) == 1
    # TensorBoard sees one value per step too (the resumed writer purged the killed run's tail)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/total")] == [1, 2, 3, 4]
    # a finished run: the same settings again do nothing more
    same = dict(workers=1, checkpoint_every=0)
    again = train(_config(cache, run, **same))
    assert again["step"] == 4 and [r["step"] for r in _rows(run, "train")] == [1, 2, 3, 4]
    _assert_same_state(tmp_path / "straight" / "last.pt", run / "last.pt")
    # what a run folder holds: a row per step with the loss parts, the warm-up, val per epoch
    rows = _rows(tmp_path / "straight", "train")
    assert {"total", "bce", "dice", "aux_bce", "lr", "grad_norm", "samples_per_s", "data_wait_s", "step_s"} <= set(rows[0])
    assert rows[0]["lr"] == pytest.approx(3e-4 * 0.5)  # warm-up: 2 steps per epoch
    assert [r["epoch"] for r in _rows(tmp_path / "straight", "val")] == [1, 2]
    assert (tmp_path / "straight" / "curves.png").stat().st_size > 1000 and (tmp_path / "straight" / "best.pt").exists()
    # --resume: refusals before anything is written
    with pytest.raises(Car1InputError, match="holds a run already"):
        train(_config(cache, run, **same, resume="never"))
    with pytest.raises(Car1InputError, match=r"holds a run already with other settings \(epochs 2 there, 3 here\)"):
        train(_config(cache, run, **{**same, "epochs": 3}))
    with pytest.raises(Car1InputError, match="mode 'radar' there, 'camera' here"):
        train(_config(cache, run, **{**same, "mode": "camera"}))
    with pytest.raises(Car1InputError, match="--resume require: no checkpoint"):
        train(_config(cache, tmp_path / "new", resume="require"))
    assert not (tmp_path / "new").exists()


DDP = {"--nproc-per-node": 2, "--workers": 0}  # in-process loading: the loader-worker case is tested above


@pytest.fixture(scope="module")
def ddp_straight(cache, tmp_path_factory):
    """An uninterrupted 2-rank run (gloo), with DropPath on and every micro-step recorded."""
    tmp = tmp_path_factory.mktemp("ddp_straight")
    record = tmp / "record"
    record.mkdir()
    spec = {"drop_path": 0.3, "record": str(record)}
    done = subprocess.run(_cli(cache, tmp / "run", **DDP), env=faults.subprocess_env(tmp, ROOT, spec),
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    # car1 train --nproc-per-node 2 launched torchrun; rank 0 alone reports and writes
    assert "2 process(es)" in done.stdout and "batch 1 x 2 x 1 accumulation = 2" in done.stdout
    assert done.stdout.count("done: 4 steps") == 1
    assert sorted(p.name for p in (tmp / "run").iterdir()) == ["best.pt", "config.json", "curves.png", "last.pt",
                                                              "metrics.jsonl", "tensorboard"]
    return tmp / "run", faults.read_records(record)


def test_ranks_draw_their_own_drop_path_masks_reproducibly(ddp_straight):
    _, records = ddp_straight
    positions = sorted({(e, m) for _, e, m in records})
    assert len(positions) == 4  # 2 epochs x 2 micro-steps per rank
    assert all(records[(r, e, m)]["drop_path_masks"] for r in (0, 1) for e, m in positions)
    differ = [(e, m) for e, m in positions if records[(0, e, m)]["drop_path_masks"] != records[(1, e, m)]["drop_path_masks"]]
    assert differ == positions  # every step: rank 0 and rank 1 drew different masks
    tokens = [records[(r, e, m)]["tokens"] for r in (0, 1) for e, m in positions]
    assert tokens[0] != tokens[len(positions)]  # and trained on different samples


def test_kill_9_one_rank_under_torchrun_restarts_and_continues_exactly(cache, tmp_path, ddp_straight):
    """car1 train --nproc-per-node 2 --max-restarts 1: kill -9 rank 1 one step into epoch 2;
    torchrun restarts both ranks, which continue from last.pt to the uninterrupted weights."""
    straight, straight_records = ddp_straight
    record = tmp_path / "record"
    record.mkdir()
    env = faults.subprocess_env(tmp_path, ROOT, {"drop_path": 0.3, "record": str(record)})
    env["CAR1_TEST_TAG"] = tag = f"kill-{os.getpid()}-{time.monotonic_ns()}"
    run = tmp_path / "run"
    process = subprocess.Popen(_cli(cache, run, **DDP, **{"--max-restarts": 1}), env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_step(run, 3, process)
        os.kill(_worker_pid(tag, 1), signal.SIGKILL)
        stdout, stderr = process.communicate(timeout=TIMEOUT)
    finally:
        process.kill()
    assert process.returncode == 0, stderr[-3000:]
    resumes = _rows(run, "resume")
    assert len(resumes) == 1 and resumes[0]["restart"] == 1 and resumes[0]["step"] >= 2
    _assert_same_state(straight / "last.pt", run / "last.pt")
    assert [r["step"] for r in _rows(run, "train")] == [1, 2, 3, 4]
    assert [r["total"] for r in _rows(run, "train")] == [r["total"] for r in _rows(straight, "train")]
    records = faults.read_records(record)
    assert records.keys() == straight_records.keys()
    for key, row in records.items():  # the redone micro-steps drew the same masks, on the same samples
        assert (row["tokens"], row["drop_path_masks"]) == (straight_records[key]["tokens"], straight_records[key]["drop_path_masks"])
    assert any(row["restart"] == 1 for row in records.values())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- another number of processes


def test_resume_on_two_nodes_keeps_the_global_sample_order(cache, tmp_path, one_thread):
    """1 process x batch 1 x accumulation 2 stopped after step 1, resumed as 2 nodes x 1
    process x batch 1 (two car1 train launches, c10d rendezvous on 127.0.0.1): every optimiser
    step trains on the samples of the one-replica shuffled order (DistributedSampler, seed,
    epoch), 2 consecutive positions per step, whoever runs it."""
    from torch.utils.data import DistributedSampler

    from car1_data.training.dataset import Car1Dataset

    dataset = Car1Dataset(cache / "train.zarr", sample_indices=range(4))
    expected = {}
    for epoch in range(2):
        order = DistributedSampler(dataset, num_replicas=1, rank=0, shuffle=True, seed=3, drop_last=True)
        order.set_epoch(epoch)
        positions = list(order)
        for step in range(2):
            expected[(epoch, step)] = sorted(dataset.token(i) for i in positions[2 * step:2 * step + 2])
    run, first, resumed = tmp_path / "run", tmp_path / "record_first", tmp_path / "record_resumed"
    first.mkdir()
    resumed.mkdir()
    undo = faults.install({"record": str(first)})
    try:
        train(_config(cache, run, max_steps=1))
    finally:
        undo()
    env = faults.subprocess_env(tmp_path, ROOT, {"record": str(resumed)})
    nodes = {**DDP, "--nnodes": 2, "--nproc-per-node": 1, "--rdzv-endpoint": f"127.0.0.1:{_free_port()}"}
    launches = [subprocess.Popen(_cli(cache, run, **nodes), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=TIMEOUT) for p in launches]
    for p, (_, err) in zip(launches, outputs):
        assert p.returncode == 0, err[-3000:]
    reports = [out for out, _ in outputs if "process(es)" in out]
    assert len(reports) == 1  # the node holding rank 0 reports
    assert "2 process(es)" in reports[0] and "batch 1 x 2 x 1 accumulation = 2" in reports[0] and "resuming" in reports[0]
    trained = {**_step_samples(faults.read_records(first), 2), **_step_samples(faults.read_records(resumed), 1)}
    assert trained == expected
    assert [r["step"] for r in _rows(run, "train")] == [1, 2, 3, 4]
    # a split of the effective batch that does not divide it is refused
    with pytest.raises(Car1InputError, match="--effective-batch 2 is not a multiple of --batch-size 3"):
        train(_config(cache, run, batch_size=3))
    with pytest.raises(Car1InputError, match="effective_batch 2 there, 4 here"):
        train(_config(cache, run, effective_batch=4))
