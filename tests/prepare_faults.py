"""Fault injection and recording for ``car1 prepare`` in every process a test starts (the
command, its forkserver and the pool workers forked from it): a ``sitecustomize.py`` that
calls ``install_from_env`` reads ``CAR1_PREPARE_FAULTS`` (JSON) at interpreter start.

spec keys (``record`` required, the rest optional):
``record``: a folder; every process appends one JSON line per shard it starts (shard, time,
    pid, live NuScenes objects) and the command one line when its shards start;
``fail_shard`` and ``fail``: shard ``fail_shard`` fails with ``fail``: "MemoryError",
    "crash" (the worker kills itself with SIGKILL) or "ENOSPC" (the shard's first file,
    sample/token's, raises a full disk when written, as a real full disk would);
``sleep``: seconds every other shard waits before it starts working;
``slow_key``: a store key prefix whose file write first sleeps ``slow_seconds`` (for kill -9).
"""
from __future__ import annotations

import errno
import functools
import gc
import json
import os
import signal
import time
from pathlib import Path

ENV = "CAR1_PREPARE_FAULTS"
SITECUSTOMIZE = "import tests.prepare_faults\ntests.prepare_faults.install_from_env()\n"


def subprocess_env(tmp: Path, root: Path, spec: dict | None) -> dict[str, str]:
    """The training tests' subprocess environment (tests/faults.py), with this module's
    sitecustomize in its site folder instead, and ``spec`` installed at interpreter start."""
    from tests import faults

    env = faults.subprocess_env(tmp, root)
    (tmp / "site" / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env.pop(ENV, None)
    if spec:
        env[ENV] = json.dumps(spec)
    return env


def live_table_objects() -> int:
    gc.collect()
    return sum(type(o).__name__ in ("NuScenes", "NuScenesTables") for o in gc.get_objects())  # the devkit or car1's tables


def _append(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def read_rows(folder: Path, prefix: str) -> list[dict]:
    return [json.loads(line) for p in sorted(folder.glob(f"{prefix}-*.jsonl")) for line in p.read_text().splitlines()]


def install_from_env() -> None:
    if not os.environ.get(ENV):
        return
    spec = json.loads(os.environ[ENV])
    record = Path(spec["record"])
    import car1_data.store.layout as layout
    import car1_data.store.prepare as prepare

    write_shard, run_shards, write_file = prepare.write_shard, prepare._run_shards, layout.write_store_file

    @functools.wraps(write_shard)  # same name and module: the pool pickles it by reference
    def faulty_write_shard(shard, *args, **kwargs):
        _append(record / f"starts-{os.getpid()}.jsonl",
                {"shard": shard, "t": time.time(), "pid": os.getpid(), "table_objects": live_table_objects()})
        if shard == spec.get("fail_shard"):
            _append(record / f"failures-{os.getpid()}.jsonl", {"shard": shard, "t": time.time(), "fail": spec["fail"]})
            if spec["fail"] == "MemoryError":
                raise MemoryError()
            if spec["fail"] == "crash":
                os.kill(os.getpid(), signal.SIGKILL)
        elif spec.get("sleep"):
            time.sleep(spec["sleep"])
        return write_shard(shard, *args, **kwargs)

    @functools.wraps(run_shards)
    def recording_run_shards(*args, **kwargs):
        _append(record / f"parent-{os.getpid()}.jsonl", {"t": time.time(), "table_objects": live_table_objects()})
        return run_shards(*args, **kwargs)

    def faulty_write_file(path, buffers):
        key = Path(path).as_posix()
        if spec.get("fail") == "ENOSPC" and f".zarr/sample/token/c/{spec['fail_shard']}/" in key:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        if spec.get("slow_key") and f".zarr/{spec['slow_key']}" in key:
            time.sleep(spec["slow_seconds"])
        return write_file(path, buffers)

    prepare.write_shard, prepare._run_shards, layout.write_store_file = faulty_write_shard, recording_run_shards, faulty_write_file
