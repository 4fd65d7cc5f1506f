"""Indexing a dataroot at v1.0-trainval scale: car1's own table reader against the devkit.

The tables are the real slice's (../shared/nuscenes-real: 2 scenes, 81 samples, every
sample_data and ego_pose record of its sweeps, 5,049 annotations) copied N times with fresh
tokens (every quoted 32-hex token gets the copy's number as its first 4 hex digits; scene
names get the copy's number), so rows per sample are real ones: sample_data and ego_pose
78 per sample, 62 annotations per sample (trainval: 77 and 34). ``--copies 422`` is 34,182
samples, about trainval's 34,149.

Each measurement runs in a fresh process: the tables read and the index of every sample
built (``--split all``, 7 radar sweeps), wall time and peak RSS above the interpreter's start
(``VmHWM``), the RSS left after the tables are dropped. car1 runs at several sizes (the
slope and the fixed cost), the devkit (``NuScenes`` opened + the index built through it,
tests/devkit_index.py) at the small ones, as the baseline of the same run.

Run: ``.venv/bin/python -m bench.bench_index_scale [--copies 8,32,422] [--devkit-copies 8,32]``;
results go to docs/benchmarks.md. ``--smoke``: 1 and 2 copies, no report written.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.report import machine_line, write_section

REPO = Path(__file__).resolve().parents[1]
REAL_DATAROOT = (REPO / ".." / "shared" / "nuscenes-real").resolve()
VERSION = "v1.0-mini"
TRAINVAL_SAMPLES = 34_149
TOKEN = re.compile(rb'"[0-9a-f]{4}([0-9a-f]{28})"')

_PROBE = r"""
import gc, json, sys, time
impl, dataroot, version = sys.argv[1:4]
if impl == "devkit":
    from nuscenes.nuscenes import NuScenes
    from car1_data.nuscenes.index import resolve_split
    from tests.devkit_index import devkit_index
else:
    from car1_data.nuscenes.index import build_index
    from car1_data.nuscenes.tables import load_tables
from car1_data.store.prepare import release_freed_memory

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024

gc.collect()
start = status("VmRSS:")
t0 = time.perf_counter()
if impl == "devkit":
    tables = NuScenes(version=version, dataroot=dataroot, verbose=False)
    t1 = time.perf_counter()
    names = resolve_split("all", [s["name"] for s in tables.scene], dataroot, version)
    index = devkit_index(tables, names, "all", radar_sweeps=7)
else:
    tables = load_tables(dataroot, version)
    t1 = time.perf_counter()
    index = build_index(dataroot, version, "all", radar_sweeps=7, progress=False, tables=tables)
t2 = time.perf_counter()
peak = status("VmHWM:")
del tables
release_freed_memory()
print(json.dumps({"impl": impl, "samples": len(index), "tables_s": t1 - t0, "index_s": t2 - t1, "total_s": t2 - t0,
                  "peak_gb": (peak - start) / 1e9, "after_gb": (status("VmRSS:") - start) / 1e9,
                  "sweeps": sum(len(c) for s in index.samples for c in s.radars),
                  "annotations": sum(len(s.annotations) for s in index.samples)}))
"""


def replicate_tables(source: Path, version: str, target: Path, copies: int) -> Path:
    """A dataroot whose tables are ``copies`` copies of ``source``'s with fresh tokens."""
    (target / version).mkdir(parents=True, exist_ok=True)
    (target / "maps").symlink_to(source / "maps")  # the devkit opens the map masks the map table names
    for path in sorted((source / version).glob("*.json")):
        text = path.read_bytes()
        if path.stem == "scene":
            records = json.loads(text)
        with open(target / version / path.name, "wb") as out:
            out.write(b"[")
            for k in range(copies):
                prefix = f'"{k:04x}'.encode()
                if path.stem == "scene":
                    renamed = [{**r, "name": f"{r['name']}-copy{k:04d}"} for r in records]
                    body = json.dumps(renamed).encode()[1:-1]
                else:
                    body = text.strip()[1:-1]
                out.write((b"," if k else b"") + TOKEN.sub(prefix + rb"\1" + b'"', body))
            out.write(b"]")
    return target


def probe(impl: str, dataroot: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]),
           "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", _PROBE, impl, str(dataroot), VERSION], capture_output=True, text=True,
                         env=env, cwd=REPO)
    if run.returncode != 0:
        raise RuntimeError(f"{impl} probe failed: {run.stderr[-2000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def fit(samples: list[int], values: list[float]) -> tuple[float, float]:
    """a + b * samples, least squares (exact through two points)."""
    b, a = np.polyfit(np.asarray(samples, float), np.asarray(values, float), 1)
    return float(a), float(b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--copies", default="8,32,422", help="sizes for car1, in copies of the real slice (81 samples each)")
    parser.add_argument("--devkit-copies", default="8,32", help="sizes for the devkit baseline")
    parser.add_argument("--smoke", action="store_true", help="1 and 2 copies, no report")
    args = parser.parse_args()
    if args.smoke:
        args.copies, args.devkit_copies = "1,2", "1,2"
    if not (REAL_DATAROOT / VERSION).is_dir():
        raise SystemExit(f"bench_index_scale: the real slice is not at {REAL_DATAROOT}")
    copies = sorted({int(c) for c in args.copies.split(",")} | {int(c) for c in args.devkit_copies.split(",")})
    devkit_copies = {int(c) for c in args.devkit_copies.split(",")}
    car1_copies = {int(c) for c in args.copies.split(",")}
    work = Path(tempfile.mkdtemp(prefix="car1-bench-index-"))
    load_before = os.getloadavg()[0]
    rows = []
    try:
        for n in copies:
            root = replicate_tables(REAL_DATAROOT, VERSION, work / f"copies-{n}", n)
            size = sum(p.stat().st_size for p in (root / VERSION).glob("*.json"))
            for impl in ("car1", "devkit"):
                if n in (car1_copies if impl == "car1" else devkit_copies):
                    row = {**probe(impl, root), "copies": n, "json_gb": size / 1e9}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
            shutil.rmtree(root)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    load = f"load average {load_before:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    lines = report(rows, load)
    print("\n".join(lines))
    if not args.smoke:
        write_section("index-scale", "\n".join(lines))


def report(rows: list[dict], load: str) -> list[str]:
    def series(impl: str, key: str) -> tuple[list[int], list[float]]:
        chosen = [r for r in rows if r["impl"] == impl]
        return [r["samples"] for r in chosen], [r[key] for r in chosen]

    lines = [
        "## Indexing at v1.0-trainval scale: car1's table reader against the devkit",
        "",
        "`bench/bench_index_scale.py`: the real slice's 13 tables copied N times with fresh tokens (real rows per "
        "sample: 78 sample_data and ego_pose, 62 annotations; trainval has 77 and 34), every sample indexed with 7 "
        f"radar sweeps (`--split all`), each run in a fresh process; peak RSS above the interpreter's start. "
        f"{machine_line()}, {load}.",
        "",
        "| implementation | samples | JSON (GB) | read tables (s) | build index (s) | total (s) | peak RSS (GB) | RSS after the tables are dropped (GB) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(f"| {r['impl']} | {r['samples']:,} | {r['json_gb']:.2f} | {r['tables_s']:.2f} | {r['index_s']:.2f} | "
                     f"{r['total_s']:.2f} | {r['peak_gb']:.2f} | {r['after_gb']:.2f} |")
    lines += ["", "| implementation | fixed cost (s) | per 1,000 samples (s) | at 34,149 samples (s) | peak RSS at 34,149 samples (GB) |",
              "| --- | ---: | ---: | ---: | ---: |"]
    projected = {}
    for impl in ("car1", "devkit"):
        n, total = series(impl, "total_s")
        if len(n) < 2:
            continue
        a, b = fit(n, total)
        _, peak = series(impl, "peak_gb")
        pa, pb = fit(n, peak)
        measured = max(n) >= TRAINVAL_SAMPLES
        projected[impl] = a + b * TRAINVAL_SAMPLES
        lines.append(f"| {impl} | {a:.2f} | {b * 1e3:.2f} | {projected[impl]:.1f}{'' if measured else ' (projected)'} | "
                     f"{pa + pb * TRAINVAL_SAMPLES:.2f}{'' if measured else ' (projected)'} |")
    if len(projected) == 2:
        lines += ["", f"car1 indexes trainval {projected['devkit'] / projected['car1']:.0f}x faster than the devkit path "
                  f"({projected['car1']:.0f} s against {projected['devkit']:.0f} s). Every `car1 prepare --part I/N` "
                  f"reads the tables and indexes its splits itself: N parts cost N x {projected['car1']:.0f} s of CPU in "
                  f"all, {projected['car1']:.0f} s of wall time each, before their workers start."]
    return lines


if __name__ == "__main__":
    main()
