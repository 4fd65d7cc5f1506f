"""How indexing and preparing grow with the dataroot, projected to v1.0-trainval.

Synthetic worlds (``car1 synth``, 7-sweep radar histories, 1600x900 cameras) of growing size,
each measured in fresh processes:

- index: the tables read (``load_tables``, car1's own reader) and ``build_index`` run for
  every sample (what ``car1 prepare`` does before any worker starts): wall time and peak RSS;
  the RSS left once the tables are dropped; the pickled size of the plain-data index (what the
  parent keeps, and what the workers receive shard by shard). bench_index_scale measures the
  index at trainval size.
- prepare: the whole ``car1 prepare`` command (``--image-scale 0.25`` to keep it short:
  image work is per sample and measured by bench_prepare), with the RSS of every process of
  the command polled: the command itself, the largest worker, all together.

Each quantity is fitted as a + b * samples (least squares) and projected to v1.0-trainval's
34,149 samples. Run: ``.venv/bin/python -m bench.bench_prepare_scale``; results go to
docs/benchmarks.md.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.report import machine_line, write_section

REPO = Path(__file__).resolve().parents[1]
TRAINVAL_SAMPLES = 34_149
SCENES = (1, 3, 9)
SAMPLES_PER_SCENE = 8
WORKERS = 2
IMAGE_SCALE = 0.25
SAMPLES_PER_SHARD = 4  # several shards even in the smallest world, so the workers run

_INDEX_PROBE = r"""
import gc, json, pickle, sys, time
from car1_data.nuscenes.index import build_index  # imported before the clock and the RSS baseline start
from car1_data.nuscenes.tables import load_tables
from car1_data.store.prepare import release_freed_memory

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024

dataroot, version = sys.argv[1], sys.argv[2]
before = status("VmRSS:")
t0 = time.perf_counter()
tables = load_tables(dataroot, version)
t1 = time.perf_counter()
rows = {"sample": tables.num_samples, "sample_data": len(tables.data_sample), "sample_annotation": len(tables.annotation_sample),
        "ego_pose": len(tables.pose_rotation)}
tables_peak = status("VmHWM:")
index = build_index(dataroot, version, "all", radar_sweeps=7, tables=tables)
t2 = time.perf_counter()
del tables
gc.collect()
after_del = status("VmRSS:")
release_freed_memory()
print(json.dumps({"rss_after_trim": status("VmRSS:"), "samples": len(index), "open_s": t1 - t0, "index_s": t2 - t1, "rss_start": before,
                  "tables_peak": tables_peak, "index_peak": status("VmHWM:"), "rss_after_del": after_del,
                  "index_bytes": len(pickle.dumps(index)), "rows": rows}))
"""


def _rss(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, []))
    return out


def run_polled(cmd: list[str], env: dict) -> dict:
    """Run ``cmd``; poll the RSS of it and all its descendants every 0.1 s."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    peak = {"command": 0, "worker": 0, "total": 0, "command_with_workers": 0}

    def poll():
        while p.poll() is None:
            pids = _descendants(p.pid)
            sizes = {pid: _rss(pid) for pid in pids}
            peak["command"] = max(peak["command"], sizes.get(p.pid, 0))
            peak["worker"] = max([peak["worker"]] + [v for k, v in sizes.items() if k != p.pid])
            peak["total"] = max(peak["total"], sum(sizes.values()))
            if len(pids) > 2:  # the forkserver and its workers exist: indexing is over
                peak["command_with_workers"] = max(peak["command_with_workers"], sizes.get(p.pid, 0))
            time.sleep(0.1)

    thread = threading.Thread(target=poll, daemon=True)
    started = time.perf_counter()
    thread.start()
    out, err = p.communicate()
    thread.join()
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {err[-2000:]}")
    return {**peak, "wall_s": time.perf_counter() - started, "stdout": out}


def fit(samples: list[int], values: list[float]) -> tuple[float, float]:
    """a + b * samples, least squares."""
    b, a = np.polyfit(np.asarray(samples, float), np.asarray(values, float), 1)
    return float(a), float(b)


def measure(work: Path, scenes: int, env: dict) -> dict:
    world = work / f"world-{scenes}"
    cmd = [sys.executable, "-m", "cli", "synth", "--out", str(world), "--seed", "3", "--scenes", str(scenes),
           "--samples", str(SAMPLES_PER_SCENE), "--objects", "30", "--workers", str(WORKERS)]
    subprocess.run(cmd, check=True, capture_output=True, env=env, cwd=REPO)
    probe = subprocess.run([sys.executable, "-c", _INDEX_PROBE, str(world), "v1.0-trainval"], check=True,
                           capture_output=True, text=True, env=env, cwd=REPO)
    index = json.loads(probe.stdout.strip().splitlines()[-1])
    out = work / f"out-{scenes}"
    prep = run_polled([sys.executable, "-m", "cli", "prepare", "--dataroot", str(world), "--version", "v1.0-trainval",
                       "--split", "all", "--out", str(out), "--workers", str(WORKERS), "--image-scale", str(IMAGE_SCALE),
                       "--samples-per-shard", str(SAMPLES_PER_SHARD)],
                      env)
    # "all: N samples, ..., X s -> path": the command's own time for preparing (after indexing)
    prepare_s = float(prep["stdout"].split(" s -> ")[0].rsplit(", ", 1)[1])
    shutil.rmtree(world, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    return {"scenes": scenes, **index, "prepare": {k: v for k, v in prep.items() if k != "stdout"}, "prepare_s": prepare_s}


def main() -> None:
    """Measure every world, or (``--report LOG``) write the section again from the JSON lines
    an earlier run printed."""
    if len(sys.argv) == 3 and sys.argv[1] == "--report":
        rows = [json.loads(line) for line in Path(sys.argv[2]).read_text().splitlines() if line.startswith("{")]
        return report(rows[:-1], rows[-1]["load"])
    work = Path(tempfile.mkdtemp(prefix="car1-bench-scale-"))
    load_before = os.getloadavg()[0]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    try:
        results = []
        for scenes in SCENES:
            results.append(measure(work, scenes, env))
            print(json.dumps(results[-1]), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load = f"load average {load_before:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    print(json.dumps({"load": load}), flush=True)
    report(results, load)


def report(results: list[dict], load: str) -> None:
    n = [r["samples"] for r in results]
    gb, mb = 1e9, 1e6
    series = {
        "tables read (s)": ([r["open_s"] for r in results], 1, "{:.2f}"),
        "build_index (s)": ([r["index_s"] for r in results], 1, "{:.2f}"),
        "tables peak RSS (GB)": ([r["tables_peak"] - r["rss_start"] for r in results], gb, "{:.3f}"),
        "indexing peak RSS (GB)": ([r["index_peak"] - r["rss_start"] for r in results], gb, "{:.3f}"),
        "RSS after the tables are collected (GB)": ([r["rss_after_del"] - r["rss_start"] for r in results], gb, "{:.3f}"),
        "RSS after malloc_trim too, as prepare does (GB)": ([r["rss_after_trim"] - r["rss_start"] for r in results], gb, "{:.3f}"),
        "pickled index (MB)": ([r["index_bytes"] for r in results], mb, "{:.2f}"),
        f"prepare, {WORKERS} workers (s)": ([r["prepare_s"] for r in results], 1, "{:.1f}"),
        "prepare command peak RSS (GB)": ([r["prepare"]["command"] for r in results], gb, "{:.3f}"),
        "prepare command RSS while workers run (GB)": ([r["prepare"]["command_with_workers"] for r in results], gb, "{:.3f}"),
        "largest worker peak RSS (GB)": ([r["prepare"]["worker"] for r in results], gb, "{:.3f}"),
        "all processes peak RSS (GB)": ([r["prepare"]["total"] for r in results], gb, "{:.3f}"),
    }
    head = " | ".join(f"{s} samples" for s in n)
    lines = [
        "## car1 prepare as the dataroot grows, projected to v1.0-trainval",
        "",
        f"`bench/bench_prepare_scale.py`: synthetic worlds (`car1 synth`, {SAMPLES_PER_SCENE} samples per scene, 7-sweep "
        f"radar, 6 cameras at 1600x900) of {', '.join(map(str, SCENES))} scenes, every sample (`--split all`), each stage in "
        f"fresh processes. Index: tables read (car1's reader) + `build_index`, RSS above the interpreter's start. Prepare: the whole "
        f"command with `--workers {WORKERS} --image-scale {IMAGE_SCALE} --samples-per-shard {SAMPLES_PER_SHARD}`, RSS of its processes polled every 0.1 s. "
        f"Projection: a + b x samples fitted to the three worlds, at {TRAINVAL_SAMPLES:,} samples; the small worlds "
        f"make the memory slopes rough (a few MB of growth, extrapolated 500-fold). {machine_line()}, {load} "
        f"(a machine shared with other jobs: times are upper bounds).",
        "",
        f"| quantity | {head} | per 1,000 samples (b) | projected to v1.0-trainval |",
        "| --- | " + " | ".join("---" for _ in n) + " | --- | --- |",
    ]
    projected = {}
    for name, (values, unit, form) in series.items():
        a, b = fit(n, values)
        projected[name] = (a + b * TRAINVAL_SAMPLES) / unit
        cells = " | ".join(form.format(v / unit) for v in values)
        if name.startswith("largest worker"):  # holds one shard: its size does not depend on the dataroot
            lines.append(f"| {name} | {cells} | (one shard each) | not projected: {form.format(max(values) / unit)} measured |")
        else:
            lines.append(f"| {name} | {cells} | {form.format(b * 1000 / unit)} | {form.format(projected[name])} |")
    seconds_per_sample = fit(n, [r["prepare_s"] for r in results])[1]
    rows = results[-1]["rows"]
    per = {k: v / results[-1]["samples"] for k, v in rows.items()}
    lines += [
        "",
        f"Table rows per sample in the largest world: sample_data {per['sample_data']:.0f}, sample_annotation "
        f"{per['sample_annotation']:.1f}, ego_pose {per['ego_pose']:.0f}; the index at trainval size, on real rows, is "
        "bench_index_scale's section. The tables live only while the index is built (`_build_indexes`); "
        "`release_freed_memory` then runs the cycle collector and glibc's `malloc_trim` before the first shard "
        "starts (tests/test_prepare_parts.py checks with a weak reference that they are gone, and that no worker "
        "and no command holds them while shards are written). Workers start from a forkserver. A worker holds one "
        "shard: its RSS does not grow with the dataroot. The index the command keeps is plain data, "
        f"{fit(n, [r['index_bytes'] for r in results])[1] / 1e3:.1f} KB per sample pickled.",
        f"Prepare time at this scale is dominated by starting the workers (forkserver, imports): "
        f"{seconds_per_sample:.2f} s per sample fitted with {WORKERS} workers at --image-scale {IMAGE_SCALE}; "
        "bench_prepare gives the per-worker rate at the defaults, which sets the trainval time.",
    ]
    write_section("prepare-scale", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
