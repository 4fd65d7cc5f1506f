"""car1 prepare's orchestration: fail fast on any worker error, --workers from what the
process may use, the tables let go before workers start, and --part I/N + --finalize on
one shared store. Reference: an uninterrupted single-process run of the same options."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import weakref
from pathlib import Path

import numpy as np
import pytest
import zarr

from car1_data.store import prepare as prepare_module
from car1_data.store.cpus import cgroup_cpu_quota, usable_cpus
from car1_data.errors import Car1InputError
from car1_data.store.prepare import PrepareOptions, parse_part, part_shards, prepare, progress_path
from car1_data.store.layout import open_store, read_car1_attrs
from tests.prepare_faults import read_rows, subprocess_env

REPO = Path(__file__).resolve().parents[1]
SHARDS = 8  # the synthetic world's train split: 8 samples, one per shard


# --------------------------------------------------------------------------- usable CPUs


def _fake_cgroups(tmp_path: Path, proc: str, files: dict[str, str]) -> tuple[Path, Path]:
    root = tmp_path / "cgroup"
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    (tmp_path / "proc_cgroup").write_text(proc)
    return tmp_path / "proc_cgroup", root


def test_usable_cpus_from_affinity_and_cgroup_quota(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))
    # cgroup v2: the job's own cpu.max is 3.5 CPUs, its parent's 2: the tighter one wins
    proc, root = _fake_cgroups(tmp_path / "v2", "0::/slurm/job7\n",
                               {"cpu.max": "max 100000\n", "slurm/cpu.max": "200000 100000\n",
                                "slurm/job7/cpu.max": "350000 100000\n"})
    assert cgroup_cpu_quota(proc, root) == 2.0 and usable_cpus(proc, root) == 2
    proc, root = _fake_cgroups(tmp_path / "v2b", "0::/k8s/pod\n", {"k8s/pod/cpu.max": "250000 100000\n"})
    assert usable_cpus(proc, root) == 3  # 2.5 CPUs of quota: 3 processes keep it busy
    proc, root = _fake_cgroups(tmp_path / "v2max", "0::/\n", {"cpu.max": "max 100000\n"})
    assert cgroup_cpu_quota(proc, root) is None and usable_cpus(proc, root) == 8
    # cgroup v1 (inside a container the process's cgroup path is not under the mount: the mount's own quota)
    proc, root = _fake_cgroups(tmp_path / "v1", "4:cpu,cpuacct:/docker/abc\n3:memory:/docker/abc\n",
                               {"cpu,cpuacct/cpu.cfs_quota_us": "150000\n", "cpu,cpuacct/cpu.cfs_period_us": "100000\n"})
    assert cgroup_cpu_quota(proc, root) == 1.5 and usable_cpus(proc, root) == 2
    proc, root = _fake_cgroups(tmp_path / "v1none", "4:cpu:/\n",
                               {"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"})
    assert usable_cpus(proc, root) == 8
    # affinity narrower than the quota; no cgroup filesystem at all
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    assert usable_cpus(proc, root) == 1 and usable_cpus(tmp_path / "absent", tmp_path / "absent") == 1
    assert PrepareOptions(dataroot="d", version="v", split="s", out="o").workers == usable_cpus()


def test_part_option():
    assert parse_part("2/3") == (2, 3) and part_shards(8, (2, 3)) == [2, 5] and part_shards(3, None) == [0, 1, 2]
    assert sorted(k for i in range(3) for k in part_shards(8, (i, 3))) == list(range(8))
    for text in ("3/3", "a/b", "1"):
        with pytest.raises(Car1InputError, match=f"--part {text}"):
            parse_part(text)
    with pytest.raises(Car1InputError, match="--overwrite with --part"):
        PrepareOptions(dataroot="d", version="v", split="s", out="o", part=(0, 2), overwrite=True).validate()


# --------------------------------------------------------------------------- reference and helpers


def _args(world, out: Path, *extra: str) -> list[str]:
    return ["--dataroot", str(world.dataroot), "--version", world.version, "--split", "train", "--out", str(out),
            "--samples-per-shard", "1", "--image-scale", "0.125", *extra]


def _options(world, out: Path, **kw) -> PrepareOptions:
    base = dict(dataroot=str(world.dataroot), version=world.version, split="train", out=str(out),
                samples_per_shard=1, image_scale=0.125, workers=1, progress=False)
    return PrepareOptions(**{**base, **kw})


@pytest.fixture(scope="module")
def reference(synth_world, tmp_path_factory) -> Path:
    """The train split of the synthetic world, prepared uninterrupted in one process; the
    run also records whether the tables were still alive when shards started."""
    out = tmp_path_factory.mktemp("reference")
    refs, alive = [], []
    load_tables, run_shards = prepare_module.load_tables, prepare_module._run_shards

    def tracked_load(*args, **kwargs):
        tables = load_tables(*args, **kwargs)
        refs.append(weakref.ref(tables))
        return tables

    def checked_run_shards(*args, **kwargs):
        alive.append(refs[0]() is not None)  # no gc pass here: prepare itself must have freed it
        return run_shards(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(prepare_module, "load_tables", tracked_load)
        patch.setattr(prepare_module, "_run_shards", checked_run_shards)
        prepare(_options(synth_world, out))
    TABLES_ALIVE_AT_SHARDS.extend(alive)
    return out / "train.zarr"


TABLES_ALIVE_AT_SHARDS: list[bool] = []


def _assert_stores_equal(a: Path, b: Path) -> None:
    za, zb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    assert dict(za.attrs["car1"]) == dict(zb.attrs["car1"])
    names = sorted(n for n, m in za.members(max_depth=None) if isinstance(m, zarr.Array))
    assert names == sorted(n for n, m in zb.members(max_depth=None) if isinstance(m, zarr.Array)) and len(names) > 20
    for name in names:
        np.testing.assert_array_equal(za[name][:], zb[name][:], err_msg=name)


def _cli(args: list[str], env: dict, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cli", "prepare", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO, **kw)


def _finish(p: subprocess.Popen) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=300)
    return p.returncode, out, err


def _markers(out: Path) -> set[int]:
    return {int(p.stem.split("-")[1]) for p in progress_path(out, "train").glob("shard-*.json")}


# --------------------------------------------------------------------------- fail fast


def test_tables_let_go_before_shards_are_written(reference):
    """No reference to the tables (about 1 GB of columns for trainval) survives indexing: they are gone before
    the first shard starts (the worker side: test_worker_failures_stop_at_once_then_resume)."""
    assert TABLES_ALIVE_AT_SHARDS == [False]


def test_worker_failures_stop_at_once_then_resume(synth_world, reference, tmp_path):
    """A full disk inside a zarr write and a killed worker, each with 2 workers: one line, exit 3, the queued shards never started, the store not complete;
    then the same command finishes it, equal to the uninterrupted run. Workers and the
    command hold no table object while shards are written."""
    out = tmp_path / "out"
    args = _args(synth_world, out, "--workers", "2")
    runs = [("ENOSPC", 1, "disk full writing"), ("crash", 4, "a worker process died")]
    for fail, shard, message in runs:
        record = tmp_path / f"record-{fail}"
        record.mkdir()
        done_before = _markers(out)
        # every other shard takes 0.6 s more: longer than the command needs to react
        spec = {"record": str(record), "fail_shard": shard, "fail": fail, "sleep": 0.6}
        rc, _, err = _finish(_cli(args, subprocess_env(tmp_path, REPO, spec)))
        lines = [line for line in err.splitlines() if "car1: error:" in line]
        assert rc == 3 and len(lines) == 1 and "Traceback" not in err, err
        assert message in lines[0] and "queued shards were cancelled" in lines[0]
        assert f"{out / 'train.zarr'} is resumable: run the same command again" in lines[0]
        starts = read_rows(record, "starts")
        failed_at = read_rows(record, "failures")[0]["t"]
        todo = [k for k in range(SHARDS) if k not in done_before]
        started = [row["shard"] for row in starts]
        # workers took the failing shard and at most the 2 next ones (one each, plus the
        # pool's one prefetched call); the others never started, and nothing after the failure
        assert shard in started and set(started) <= set(todo[: todo.index(shard) + 3]), (started, todo)
        assert all(row["t"] < failed_at + 0.5 for row in starts)
        assert _markers(out) - done_before <= set(todo[: todo.index(shard)])  # running shards were ended, not awaited
        assert not read_car1_attrs(out / "train.zarr")["complete"]
        assert all(row["table_objects"] == 0 for row in starts + read_rows(record, "parent"))
        assert len(read_rows(record, "parent")) == 1 and os.getpid() not in {row["pid"] for row in starts}
    record = tmp_path / "record-resume"
    record.mkdir()
    left = set(range(SHARDS)) - _markers(out)
    rc, stdout, err = _finish(_cli(args, subprocess_env(tmp_path, REPO, {"record": str(record)})))
    assert rc == 0, err
    assert sorted(row["shard"] for row in read_rows(record, "starts")) == sorted(left)  # finished shards kept
    _assert_stores_equal(reference, out / "train.zarr")
    assert all(row["table_objects"] == 0 for row in read_rows(record, "starts") + read_rows(record, "parent"))


def test_abort_lines_name_what_happened(tmp_path):
    """The one line for each kind of failure (the CLI runs above cover two of them end to end)."""
    import errno
    from concurrent.futures.process import BrokenProcessPool

    from car1_data.store.prepare import PrepareAborted, SampleError, _abort_error

    store = tmp_path / "train.zarr"
    opts = PrepareOptions(dataroot="d", version="v", split="train", out=str(tmp_path), part=(1, 4))
    cases = [(MemoryError(), PrepareAborted, "out of memory preparing shard 7 (try fewer --workers)"),
             (OSError(errno.EDQUOT, "Disk quota exceeded", "/x/c/7/0"), PrepareAborted, "disk full writing /x/c/7/0"),
             (OSError(errno.EIO, "Input/output error", "/x"), PrepareAborted, "Input/output error /x while preparing shard 7"),
             (BrokenProcessPool("gone"), PrepareAborted, "a worker process died"),
             (ValueError("zarr: bad chunk"), PrepareAborted, "ValueError while preparing shard 7: zarr: bad chunk"),
             (SampleError("tok", "x.jpg: truncated"), Car1InputError, "sample tok: x.jpg: truncated")]
    for err, kind, message in cases:
        line = _abort_error(err, 7, store, opts)
        assert type(line) is kind and message in str(line) and "\n" not in str(line)
        assert f"{store} is resumable: run the same command again (the same --part)" in str(line)
    assert PrepareAborted.exit_code == 3


# --------------------------------------------------------------------------- parts


def test_three_concurrent_parts_kill_9_then_finalize_equal_single_run(synth_world, reference, tmp_path):
    """Three parts start at once on one new store (all race to create it); part 2 is killed
    with SIGKILL in the middle of its second shard's writes. --finalize then names the
    missing shard; part 2 run again redoes only that shard; --finalize marks the store
    complete, equal to the single-process run."""
    out = tmp_path / "shared"
    record = tmp_path / "record"
    record.mkdir()
    slow = {"record": str(record), "slow_key": "radar/points/c/5/", "slow_seconds": 120}
    plain = subprocess_env(tmp_path, REPO, {"record": str(record)})
    parts = [_cli(_args(synth_world, out, "--part", f"{i}/3", "--workers", "1"),
                  subprocess_env(tmp_path, REPO, slow) if i == 2 else plain, start_new_session=(i == 2))
             for i in range(3)]
    for p in parts[:2]:
        rc, stdout, err = _finish(p)
        assert rc == 0 and "--finalize" in stdout, err
    deadline = time.time() + 120
    while 2 not in _markers(out) or 5 not in {r["shard"] for r in read_rows(record, "starts")}:
        assert time.time() < deadline and parts[2].poll() is None
        time.sleep(0.1)
    time.sleep(1.0)  # shard 5: sample/* and camera/* written, radar/points blocked
    os.killpg(parts[2].pid, signal.SIGKILL)
    parts[2].communicate()
    assert (out / "train.zarr" / "sample" / "token" / "c" / "5").exists()
    assert not list(out.glob(".train.zarr.creating-*"))  # the losers of the creation race cleaned up

    with pytest.raises(Car1InputError, match=r"1 of 8 shards missing or incomplete: 5 \(.*shard 5: no marker\)"):
        prepare(_options(synth_world, out, finalize=True))
    assert not read_car1_attrs(out / "train.zarr")["complete"]
    with pytest.raises(Car1InputError, match="incomplete"):
        open_store(out / "train.zarr")

    rerun = tmp_path / "record-rerun"
    rerun.mkdir()
    rc, stdout, err = _finish(_cli(_args(synth_world, out, "--part", "2/3", "--workers", "1"),
                                   subprocess_env(tmp_path, REPO, {"record": str(rerun)})))
    assert rc == 0 and "1 shards already there" in stdout, err
    assert [row["shard"] for row in read_rows(rerun, "starts")] == [5]
    [summary] = prepare(_options(synth_world, out, finalize=True))
    assert summary.samples == SHARDS and not progress_path(out, "train").exists()
    _assert_stores_equal(reference, out / "train.zarr")
    [again] = prepare(_options(synth_world, out, finalize=True))
    assert again.already_complete


def test_finalize_detects_a_lost_or_damaged_shard_file(synth_world, reference, tmp_path):
    """Markers present, but a shard file deleted or its index corrupted: finalize refuses,
    naming the shard and the file; the same command (no part) then redoes only those shards
    (and drops a killed writer's temporary file)."""
    out = tmp_path / "out"
    prepare(_options(synth_world, out, part=(0, 1)))  # every shard, not finalised
    lost = out / "train.zarr" / "radar" / "points" / "c" / "3" / "0" / "0"
    lost.unlink()
    leftover = lost.with_name("0.0123abcd.partial")  # what zarr leaves of a writer killed mid-file
    leftover.write_bytes(b"half a shard")
    damaged = out / "train.zarr" / "camera" / "jpeg" / "c" / "6" / "0" / "0"
    blob = bytearray(damaged.read_bytes())
    blob[-10] ^= 0xFF
    damaged.write_bytes(bytes(blob))
    with pytest.raises(Car1InputError, match=r"2 of 8 shards missing or incomplete: 3, 6 .*radar/points/c/3/0/0 missing"):
        prepare(_options(synth_world, out, finalize=True))
    checker = prepare_module.ShardChecker(out / "train.zarr", progress_path(out, "train"))
    assert "shard index checksum mismatch" in checker.problem(6)
    [summary] = prepare(_options(synth_world, out))
    assert summary.resumed_shards == SHARDS - 2 and not leftover.exists()
    _assert_stores_equal(reference, out / "train.zarr")


# --------------------------------------------------------------------------- the files themselves


def test_shard_files_are_the_bytes_zarr_python_writes(synth_world, tmp_path):
    """car1's own file encoder (ArrayFileWriter) against zarr-python: the train split prepared
    with 3 samples per shard (8 samples: the last shard partial), every array's values written
    again by zarr-python (``write_empty_chunks``) into a copy of the store's metadata; every
    chunk and shard file equal byte for byte. Then rows zarr-python writes in its own way: an
    all-zero row (a skipped sample's) inside a shard, through ArrayFileWriter's cached empty
    chunk."""
    from car1_data.store.layout import ArrayFileWriter

    [summary] = prepare(_options(synth_world, tmp_path / "car1", samples_per_shard=3))
    ours, theirs = Path(summary.path), tmp_path / "zarr" / "train.zarr"

    def files(root: Path) -> dict:
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file() and p.name != "zarr.json"}

    shutil.copytree(ours, theirs, ignore=lambda folder, names: [n for n in names if n == "c"])  # metadata only
    mine = files(ours)
    arrays = 36 if zarr.open_group(str(ours), mode="r").attrs["car1"]["map"] else 27  # the 9 map arrays: a world with its map
    assert not files(theirs) and len(mine) == 3 * arrays  # 3 files of each array
    a = zarr.open_group(str(ours), mode="r")
    names = sorted(n for n, m in a.members(max_depth=None) if isinstance(m, zarr.Array))
    with zarr.config.set({"array.write_empty_chunks": True}):
        b = zarr.open_group(str(theirs), mode="r+")
        for name in names:
            b[name][:] = a[name][:]
    assert files(theirs).keys() == mine.keys()
    for key, blob in files(theirs).items():
        assert mine[key] == blob, key

    name = "radar/points"
    rows = np.asarray(a[name][0:3])
    rows[1] = 0
    writer = ArrayFileWriter(ours, name)
    writer.write_file(0, [writer.encode_chunk(rows[0]), writer.empty_chunk(), writer.encode_chunk(rows[2])])
    with zarr.config.set({"array.write_empty_chunks": True}):
        zarr.open_group(str(theirs), mode="r+")[name][0:3] = rows
    file = f"{name}/c/0/0/0"
    assert files(ours)[file] == files(theirs)[file]
    np.testing.assert_array_equal(zarr.open_group(str(ours), mode="r")[name][0:3], rows)


# --------------------------------------------------------------------------- the other stack

OTHER_PYTHON = os.environ.get("CAR1_OTHER_PYTHON")


@pytest.mark.skipif(not OTHER_PYTHON, reason="CAR1_OTHER_PYTHON is not set: .ci/run sets it to the other stack's python "
                                              "(the numpy-1 + devkit environment, for the run on numpy 2)")
def test_a_store_written_on_the_other_stack_reads_identically(synth_world, reference, tmp_path):
    """The same prepare on the other stack (numpy 1 + zarr 3.1.5 against numpy 2 + the newest
    zarr): the same attrs and every array equal, read here; and this stack's loader gives the
    same samples from either store."""
    from car1_data.training.dataset import Car1Dataset

    other = subprocess.run([OTHER_PYTHON, "-c", "import numpy, zarr; print(numpy.__version__, zarr.__version__)"],
                           capture_output=True, text=True, check=True).stdout.split()
    assert other != [np.__version__, zarr.__version__], f"CAR1_OTHER_PYTHON runs the same stack ({other})"
    out = tmp_path / "other"
    run = subprocess.run([OTHER_PYTHON, "-m", "cli", "prepare", *_args(synth_world, out, "--workers", "1")],
                         capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stderr[-2000:]
    _assert_stores_equal(reference, out / "train.zarr")
    here, there = Car1Dataset(reference), Car1Dataset(out / "train.zarr")
    for k in (0, len(here) - 1):
        a, b = here[k], there[k]
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], np.ndarray) or hasattr(a[key], "numpy"):
                np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
            else:
                assert a[key] == b[key], key
