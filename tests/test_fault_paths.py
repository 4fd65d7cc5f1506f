"""Every fault path tried for real (README, "When things go wrong"): a full disk (a small tmpfs
the test mounts, sized or filled so that it is full where the test wants), a read-only --out
(a tmpfs mounted read-only: root writes through file modes), a corrupt shard, a store deleted
or replaced under a running loader. Each ends in one line with its documented exit code, no
traceback, nothing marked complete that is not, and no temporary file left behind; where the
work can go on (prepare, train), the same command continues once the fault is gone."""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from car1_data.store.layout import read_car1_attrs
from car1_data.store.prepare import PrepareOptions, ShardChecker, prepare, progress_path
from tests.test_prepare_parts import _assert_stores_equal
from tests.test_store_tools import flip_byte

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 600  # a hang guard per command, far above what one takes
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


# --------------------------------------------------------------------------- the faults


@contextlib.contextmanager
def tmpfs(folder: Path, size_kib: int, read_only: bool = False):
    """A tmpfs of ``size_kib`` mounted at ``folder`` for the block, unmounted after it."""
    if os.geteuid() != 0:
        pytest.skip("not root: a full disk is made by mounting a small tmpfs, which needs root (CI runs the tests as root)")
    folder.mkdir(parents=True, exist_ok=True)
    options = f"size={size_kib}k" + (",ro" if read_only else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)], capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip()}): a full disk is made on a real tmpfs")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


@contextlib.contextmanager
def read_only_folder(folder: Path):
    """A folder this process cannot write: a read-only tmpfs (root writes through file
    modes), or without root a folder of mode 555."""
    if os.geteuid() == 0:
        with tmpfs(folder, 1024, read_only=True):
            yield folder
        return
    folder.mkdir(parents=True)
    folder.chmod(0o555)
    try:
        yield folder
    finally:
        folder.chmod(0o755)


def resize(mount: Path, size_kib: int) -> None:
    """Free space (or take it away: not below what is used) without touching the files."""
    subprocess.run(["mount", "-o", f"remount,size={size_kib}k", str(mount)], check=True)


def used_kib(mount: Path) -> int:
    stat = os.statvfs(mount)
    return (stat.f_blocks - stat.f_bfree) * stat.f_frsize // 1024


@contextlib.contextmanager
def filled(mount: Path):
    """The tmpfs at ``mount`` full for the block: a filler file takes every free byte."""
    filler = mount / "filler"
    with open(filler, "wb", buffering=0) as f:  # unbuffered: nothing left to flush at close
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError as err:
            assert err.errno == errno.ENOSPC
    try:
        yield
    finally:
        filler.unlink()


def temporaries(folder: Path) -> list[Path]:
    """What a write in progress leaves: car1's .NAME.tmp, zarr's and the store writer's
    NAME.<hex>.partial, a store being created."""
    return [p for p in folder.rglob("*") if p.name.endswith((".tmp", ".partial")) or ".creating-" in p.name]


def car1(*args) -> subprocess.CompletedProcess:
    """``car1 ARGS`` in its own interpreter: what a user sees, tracebacks included."""
    return subprocess.run([sys.executable, "-m", "cli", *map(str, args)], capture_output=True, text=True, env=ENV,
                          cwd=ROOT, timeout=TIMEOUT)


def car1_here(*args):
    """``car1 ARGS`` in this process (quicker): an exception escaping the command shows in
    ``result.exception`` as anything but SystemExit."""
    from cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def one_error_line(result, code: int) -> str:
    """The run ended with ``code`` and exactly one error line, no traceback; returns the line."""
    stderr = result.stderr
    returncode = getattr(result, "returncode", getattr(result, "exit_code", None))
    lines = [line[line.index("car1: error:"):] for line in stderr.splitlines() if "car1: error:" in line]
    assert returncode == code and len(lines) == 1 and "Traceback" not in stderr, (returncode, stderr[-3000:])
    if hasattr(result, "exception") and result.exception is not None:
        assert isinstance(result.exception, SystemExit), result.exception
    return lines[0]


# --------------------------------------------------------------------------- prepare


def _prepare_args(world, out: Path, *extra) -> list[str]:
    return ["prepare", "--dataroot", world.dataroot, "--version", world.version, "--split", "train", "--out", out,
            "--samples-per-shard", "1", "--image-scale", "0.125", "--radar-sweeps", "1", *extra]


def _prepare_options(world, out: Path, **kw) -> PrepareOptions:
    return PrepareOptions(dataroot=str(world.dataroot), version=world.version, split="train", out=str(out),
                          samples_per_shard=1, image_scale=0.125, radar_sweeps=1, workers=1, progress=False, **kw)


@pytest.fixture(scope="module")
def reference(synth_world, tmp_path_factory) -> Path:
    """The train split (8 samples, a shard each), prepared uninterrupted in one process."""
    out = tmp_path_factory.mktemp("fault_reference")
    prepare(_prepare_options(synth_world, out))
    return out / "train.zarr"


def _allocated_kib(folder: Path) -> int:
    return sum(-(-p.stat().st_size // 4096) * 4 for p in folder.rglob("*") if p.is_file())


def _assert_markers_vouch_for_whole_shards(out: Path) -> set[int]:
    checker = ShardChecker(out / "train.zarr", progress_path(out, "train"))
    marked = {int(p.stem.split("-")[1]) for p in progress_path(out, "train").glob("shard-*.json")}
    assert all(checker.problem(k) is None for k in marked)
    return marked


@pytest.mark.parametrize("workers", [1, 2])
def test_prepare_on_a_full_disk_then_resumed_after_freeing_space_equals_an_uninterrupted_run(
        synth_world, reference, tmp_path, workers):
    """The disk fills about half-way through the store: one line naming the full disk, exit 3,
    the store not complete, no temporary file, every marker vouching for a whole shard; with
    space freed, the same command finishes a store equal to the uninterrupted one."""
    with tmpfs(tmp_path / "disk", _allocated_kib(reference) // 2) as disk:
        out = disk / "out"
        result = car1(*_prepare_args(synth_world, out, "--workers", workers))
        line = one_error_line(result, 3)
        assert "disk full" in line and f"{out / 'train.zarr'} is resumable: run the same command again" in line
        assert not read_car1_attrs(out / "train.zarr")["complete"] and not temporaries(disk)
        assert len(_assert_markers_vouch_for_whole_shards(out)) < 8
        resize(disk, 16 * 1024)
        again = car1(*_prepare_args(synth_world, out, "--workers", workers))
        assert again.returncode == 0, again.stderr[-3000:]
        _assert_stores_equal(reference, out / "train.zarr")
        assert not temporaries(disk) and not progress_path(out, "train").exists()


def test_finalize_on_a_full_disk_then_again_after_freeing_space(synth_world, reference, tmp_path):
    """Both parts written, then the disk full when --finalize rewrites zarr.json: one line,
    exit 3, the store still incomplete (zarr writes zarr.json whole), nothing temporary; with
    space freed, --finalize marks it complete, equal to the uninterrupted run."""
    with tmpfs(tmp_path / "disk", 16 * 1024) as disk:
        out = disk / "out"
        for i in range(2):
            prepare(_prepare_options(synth_world, out, part=(i, 2)))
        with filled(disk):
            line = one_error_line(car1(*_prepare_args(synth_world, out, "--finalize")), 3)
            assert "disk full writing" in line and str(out) in line
            assert not read_car1_attrs(out / "train.zarr")["complete"] and not temporaries(disk)
            assert len(_assert_markers_vouch_for_whole_shards(out)) == 8
        again = car1(*_prepare_args(synth_world, out, "--finalize"))
        assert again.returncode == 0, again.stderr[-3000:]
        _assert_stores_equal(reference, out / "train.zarr")


# --------------------------------------------------------------------------- train


def _train_args(cache: Path, out: Path, *extra) -> list[str]:
    """tests/test_train_faults' tiny radar run: 4 samples, 2 epochs of 2 steps, last.pt after every step."""
    return ["train", "--cache", cache, "--out", out, "--preset", "tiny", "--mode", "radar", "--epochs", "2",
            "--batch-size", "1", "--effective-batch", "2", "--workers", "1", "--limit-train", "4", "--limit-val", "2",
            "--input-scale", "0.2", "--seed", "3", "--checkpoint-every", "0", *extra]


@pytest.fixture(scope="module")
def first_epoch(train_cache, tmp_path_factory) -> Path:
    """The run folder after the first epoch (2 steps) of that run, made here: last.pt and best.pt."""
    from car1_model.training.train import train
    from tests.test_train_faults import _config

    out = tmp_path_factory.mktemp("first_epoch") / "run"
    train(_config(train_cache, out, max_steps=2, checkpoint_every=0))
    return out


def _checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_a_checkpoint_save_on_a_full_disk_keeps_last_and_best_then_the_run_continues(train_cache, first_epoch, tmp_path):
    """The run folder on a disk with room for half a checkpoint more: step 3's save of last.pt
    fails. One line naming last.pt, exit 3, no 'done' line; its temporary file is removed and
    last.pt (step 2) and best.pt load as they were. With space freed the same command
    continues from last.pt to the end."""
    checkpoint_kib = (first_epoch / "last.pt").stat().st_size // 1024
    with tmpfs(tmp_path / "disk", 64 * 1024) as disk:
        run = disk / "run"
        shutil.copytree(first_epoch, run)
        before = {name: (run / name).read_bytes() for name in ("last.pt", "best.pt")}
        resize(disk, used_kib(disk) + checkpoint_kib // 2)
        result = car1(*_train_args(train_cache, run))
        line = one_error_line(result, 3)
        assert f"disk full writing {run / 'last.pt'}" in line and "it continues from" in line
        assert "done:" not in result.stdout and not temporaries(disk)
        for name, blob in before.items():
            assert (run / name).read_bytes() == blob
            assert _checkpoint(run / name)["step"] == 2
        resize(disk, 64 * 1024)
        again = car1(*_train_args(train_cache, run))
        assert again.returncode == 0 and "done: 4 steps" in again.stdout, again.stderr[-3000:]
        assert _checkpoint(run / "last.pt")["step"] == 4 and not temporaries(disk)


@pytest.mark.parametrize("fault, loader", [("deleted", "process"), ("replaced", "thread")])
def test_a_store_deleted_or_replaced_while_train_reads_it(train_cache, tmp_path, fault, loader):
    """Once step 1 is logged the training store is deleted (or replaced by the val store):
    one line naming the store, exit 2, for worker processes and threads alike, and the last
    checkpoint still loads. Replaced reads would otherwise go on, mixing two stores' samples."""
    cache = tmp_path / "cache"
    shutil.copytree(train_cache, cache)
    run = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "cli", *map(str, _train_args(cache, run, "--loader", loader))],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    deadline = time.monotonic() + TIMEOUT
    while not _logged_a_step(run):
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[1][-3000:]
        time.sleep(0.02)
    shutil.rmtree(cache / "train.zarr")
    if fault == "replaced":
        shutil.copytree(cache / "val.zarr", cache / "train.zarr")
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    result = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    line = one_error_line(result, 2)
    assert f"{cache / 'train.zarr'}: deleted, replaced or rewritten while being read" in line
    assert "done:" not in stdout and _checkpoint(run / "last.pt")["step"] >= 1


def _logged_a_step(run: Path) -> bool:
    try:
        return any(json.loads(row)["kind"] == "train" for row in (run / "metrics.jsonl").read_text().splitlines())
    except (FileNotFoundError, json.JSONDecodeError):  # not written yet, or a row half-written
        return False


# --------------------------------------------------------------------------- eval and show


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from car1_model import build_car1, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("fault_checkpoint") / "model.pt"
    save_checkpoint(build_car1("tiny", mode="radar").eval(), path,
                    train_config={"preset": "tiny", "input_scale": 0.2, "radar_filter": "devkit"})
    return path


def _eval_args(cache: Path, checkpoint: Path, *extra) -> list:
    return ["eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint, "--limit", "2", "--workers", "0",
            "--device", "cpu", *extra]


@pytest.mark.parametrize("full", ["json", "gallery"])
def test_eval_on_a_full_disk_writes_no_half_file(train_cache, checkpoint, tmp_path, full):
    """The results JSON (the gallery elsewhere), or the gallery PNG (written first), on a full
    disk: one line naming the file, exit 3, and neither a half-written file nor a temporary one."""
    elsewhere = tmp_path / "elsewhere"
    with tmpfs(tmp_path / "disk", 1024) as disk, filled(disk):
        json_path, png = (disk / "eval.json", elsewhere / "eval.png") if full == "json" else (elsewhere / "eval.json", disk / "eval.png")
        result = car1_here(*_eval_args(train_cache, checkpoint, "--out", json_path, "--gallery", png))
        line = one_error_line(result, 3)
        assert f"disk full writing {json_path if full == 'json' else png}" in line
        assert not json_path.exists() and not temporaries(disk)
        assert png.is_file() if full == "json" else not png.exists()  # the gallery is written first


def test_show_on_a_full_disk_writes_no_half_png(train_cache, tmp_path):
    with tmpfs(tmp_path / "disk", 1024) as disk, filled(disk):
        line = one_error_line(car1_here("show", train_cache / "val.zarr", "--out", disk / "sample.png"), 3)
        assert f"disk full writing {disk / 'sample.png'}" in line
        assert not (disk / "sample.png").exists() and not temporaries(disk)


# --------------------------------------------------------------------------- a read-only --out


def test_a_read_only_out_is_one_line_exit_2_for_every_command(synth_world, train_cache, checkpoint, tmp_path):
    """synth, prepare, train, eval (before it evaluates), show and demo, each given an --out in a
    folder it cannot write (the folder itself or one to be made in it)."""
    with read_only_folder(tmp_path / "ro") as ro:
        commands = {
            "synth": ["synth", "--out", ro / "world", "--scenes", "1", "--samples", "2"],
            "prepare": _prepare_args(synth_world, ro),
            "train": _train_args(train_cache, ro / "run"),
            "eval": _eval_args(train_cache, checkpoint, "--out", ro / "eval.json"),
            "show": ["show", train_cache / "val.zarr", "--out", ro / "sample.png"],
            "demo": ["demo", "--out", ro / "demo"],
        }
        for name, args in commands.items():
            line = one_error_line(car1_here(*args), 2)
            why = "Read-only file system" if os.geteuid() == 0 else "Permission denied"
            assert f"cannot write {ro}" in line and why in line, (name, line)
        assert not any(ro.iterdir())


# --------------------------------------------------------------------------- a corrupt shard


def test_a_corrupt_shard_stops_train_and_eval_with_one_line_naming_it(train_cache, checkpoint, tmp_path):
    """A flipped byte in sample 1's camera chunk of the train and the val store (car1 inspect
    --verify's finding: tests/test_store_tools.py): train and eval, whose loader worker
    processes meet it, stop with one line naming the file and the checksum, exit 2; no
    results JSON is written."""
    from car1_data.store.layout import ArrayReader

    cache = tmp_path / "cache"
    shutil.copytree(train_cache, cache)
    files = {}
    for split in ("train", "val"):
        reader = ArrayReader(cache / f"{split}.zarr", "camera/jpeg")
        files[split] = reader.file(0)
        flip_byte(files[split], at=int(reader._index(0)[1, 0]) + 10)  # inside sample 1's chunk
    line = one_error_line(car1_here(*_train_args(cache, tmp_path / "run")), 2)
    assert f"{files['train']}: chunk 1 checksum mismatch" in line
    out = tmp_path / "eval.json"
    line = one_error_line(car1_here(*_eval_args(cache, checkpoint, "--out", out, "--workers", "1")), 2)
    assert f"{files['val']}: chunk 1 checksum mismatch" in line and not out.exists()
