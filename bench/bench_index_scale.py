"""Indexing a dataroot at v1.0-trainval scale: car1's own table reader against the devkit.

The tables are the real slice's (../shared/nuscenes-real: 2 scenes, 81 samples, every
sample_data and ego_pose record of its sweeps) copied N times with fresh tokens (every quoted
32-hex token gets the copy's number as its first 4 hex digits; scene names get the copy's
number), made trainval-like in every table's rows per sample (``replicate_tables``): each copy
keeps 153 of the slice's 250 instances and their 2,754 of its 5,049 annotations (trainval:
34.1 annotations and 1.9 instances per sample); 68 logs over all copies, the 2 map records
and the 4 small tables (sensor, category, attribute, visibility) once. ``--copies 422`` is
34,182 samples (trainval 34,149), 2,652,270 sample_data and ego_pose rows (2,631,083),
1,162,188 annotations (1,166,187), 64,566 instances (64,386), 10,128 calibrated_sensor rows
(10,200), 844 scenes (850), 68 logs, 2 maps (4).

Each measurement runs in a fresh process, phase by phase, each phase's peak RSS above the
interpreter's start (``VmHWM``, reset between phases through /proc/self/clear_refs): the
tables read; the index of every sample built (``--split all``, 7 radar sweeps); the RSS of
the index alone once the tables are dropped; then, car1 only, a SampleInfo built for every
sample (what a whole prepare asks of the index, one shard at a time) and for the samples of
part 0 of 16 (what one ``--part 0/16`` asks). car1 runs at several sizes (the slope and the
fixed cost), the devkit (``NuScenes`` opened + the index built through it,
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
SAMPLES_PER_SHARD = 32  # car1 prepare's default
PARTS = 16  # the part whose samples the probe builds: 0 of 16
TOKEN = re.compile(rb'"[0-9a-f]{4}([0-9a-f]{28})"')

_PROBE = r"""
import gc, json, sys, time
impl, dataroot, version, samples_per_shard, parts = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
if impl == "devkit":
    from nuscenes.nuscenes import NuScenes
    from car1_data.nuscenes.index import resolve_split
    from tests.devkit_index import devkit_index
else:
    from car1_data.nuscenes.index import build_index
    from car1_data.nuscenes.tables import load_tables
from car1_data.store.prepare import part_shards, release_freed_memory

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024

def peak_since_reset():
    peak = status("VmHWM:")
    with open("/proc/self/clear_refs", "w") as f:  # "5": reset the peak RSS to the current RSS
        f.write("5")
    return (peak - start) / 1e9

gc.collect()
start = status("VmRSS:")
peak_since_reset()
t0 = time.perf_counter()
if impl == "devkit":
    tables = NuScenes(version=version, dataroot=dataroot, verbose=False)
else:
    tables = load_tables(dataroot, version)
t1 = time.perf_counter()
tables_peak, tables_rss = peak_since_reset(), (status("VmRSS:") - start) / 1e9
if impl == "devkit":
    names = resolve_split("all", [s["name"] for s in tables.scene], dataroot, version)
    index = devkit_index(tables, names, "all", radar_sweeps=7)
else:
    index = build_index(dataroot, version, "all", radar_sweeps=7, tables=tables)
t2 = time.perf_counter()
index_peak = peak_since_reset()
del tables
release_freed_memory()
out = {"impl": impl, "samples": len(index), "tables_s": t1 - t0, "index_s": t2 - t1, "total_s": t2 - t0,
       "tables_peak_gb": tables_peak, "tables_gb": tables_rss, "index_peak_gb": index_peak,
       "peak_gb": max(tables_peak, index_peak), "index_gb": (status("VmRSS:") - start) / 1e9}
if impl == "car1":
    shards = -(-len(index) // samples_per_shard)
    t3 = time.perf_counter()  # SampleInfo built and let go, as prepare's workers do shard by shard
    part = [len(s.annotations) for k in part_shards(shards, (0, parts))
            for s in index.samples.span(k * samples_per_shard, (k + 1) * samples_per_shard)]
    t4 = time.perf_counter()
    sweeps = annotations = 0
    for s in index.samples:
        sweeps += sum(len(c) for c in s.radars)
        annotations += len(s.annotations)
    t5 = time.perf_counter()
    out.update(part_samples=len(part), part_samples_s=t4 - t3, every_sample_s=t5 - t4, sweeps=sweeps, annotations=annotations)
print(json.dumps(out))
"""


# v1.0-trainval's row counts (the devkit prints them when it opens the version)
TRAINVAL_ROWS = {"sample": 34_149, "sample_data": 2_631_083, "ego_pose": 2_631_083, "sample_annotation": 1_166_187,
                 "instance": 64_386, "calibrated_sensor": 10_200, "scene": 850, "log": 68, "map": 4, "sensor": 12,
                 "category": 23, "attribute": 8, "visibility": 4}
SHARED_TABLES = ("attribute", "category", "sensor", "visibility")  # one copy: trainval has the slice's rows
LOG_GROUPS = TRAINVAL_ROWS["log"] // 2  # copy k's scenes use the logs of group k mod 34: 68 logs, as trainval


PLACEHOLDER = b'"\0\0\0\0'  # a token's first 4 hex digits, to become the copy's number (JSON text holds no NUL)


def _template(text: bytes, token: re.Pattern = TOKEN) -> bytes:
    """``text`` with the first 4 hex digits of every token of ``token`` replaced by PLACEHOLDER."""
    return token.sub(PLACEHOLDER + rb"\1" + b'"', text)


def _copy(template: bytes, k: int) -> bytes:
    return template.replace(PLACEHOLDER, f'"{k:04x}'.encode())


def _token_pattern(kept: set[str]) -> re.Pattern:
    """TOKEN, but not the tokens of ``kept`` (the tables written once, and what refers to them)."""
    return re.compile(rb'"(?!(?:' + b"|".join(t.encode() for t in sorted(kept)) + rb')")[0-9a-f]{4}([0-9a-f]{28})"')


def _body(records: list) -> bytes:
    """The records as the files hold them (indent 2), without the enclosing brackets."""
    return json.dumps(records, indent=2).encode()[1:-1].strip()


def kept_instances(instances: list[dict], samples: int) -> set[str]:
    """The instances each copy keeps: trainval's instances per sample (64,386 / 34,149) with
    as close to its annotations per sample (1,166,187 / 34,149) as a run of instances sorted
    by annotation count gives; whole instances, so every kept annotation's prev / next exist."""
    n = round(TRAINVAL_ROWS["instance"] / TRAINVAL_ROWS["sample"] * samples)
    target = TRAINVAL_ROWS["sample_annotation"] / TRAINVAL_ROWS["sample"] * samples
    ranked = sorted(instances, key=lambda r: (r["nbr_annotations"], r["token"]))
    counts = [r["nbr_annotations"] for r in ranked]
    start = min(range(len(ranked) - n + 1), key=lambda a: abs(sum(counts[a:a + n]) - target))
    return {r["token"] for r in ranked[start:start + n]}


def replicate_tables(source: Path, version: str, target: Path, copies: int) -> dict[str, int]:
    """A dataroot whose tables are ``copies`` copies of ``source``'s with fresh tokens,
    trainval-like in every table's rows per sample: the instances of ``kept_instances`` and
    their annotations only, 68 logs over all copies (34 groups of the slice's 2), the 2 map
    records once (listing every log), the 4 small tables once. Returns the rows written per table."""
    (target / version).mkdir(parents=True, exist_ok=True)
    (target / "maps").symlink_to(source / "maps")  # the devkit opens the map masks the map table names
    tables = {p.stem: json.loads(p.read_bytes()) for p in sorted((source / version).glob("*.json"))}
    keep = kept_instances(tables["instance"], len(tables["sample"]))
    tables["instance"] = [r for r in tables["instance"] if r["token"] in keep]
    tables["sample_annotation"] = [r for r in tables["sample_annotation"] if r["instance_token"] in keep]
    groups = min(copies, LOG_GROUPS)
    token = _token_pattern({r["token"] for name in SHARED_TABLES for r in tables[name]})
    for record in tables["map"]:
        record["log_tokens"] = [f"{j:04x}{t[4:]}" for j in range(groups) for t in record["log_tokens"]]
    written = {}
    for name, records in tables.items():
        with open(target / version / f"{name}.json", "wb") as out:
            if name in SHARED_TABLES or name == "map":  # the map records' log tokens are the copies' already
                out.write(b"[" + _body(records) + b"]")
                written[name] = len(records)
                continue
            out.write(b"[")
            template = _template(_body(records), token)
            written[name] = len(records) * (groups if name == "log" else copies)
            for k in range(groups if name == "log" else copies):
                if name == "scene":  # names unique per copy; the log of the copy's group
                    renamed = [{**r, "name": f"{r['name']}-copy{k:04d}"} for r in json.loads(b"[" + _copy(template, k) + b"]")]
                    for r, original in zip(renamed, records):
                        r["log_token"] = f"{k % LOG_GROUPS:04x}{original['log_token'][4:]}"
                    text = _body(renamed)
                else:
                    text = _copy(template, k)
                out.write((b",\n" if k else b"") + text)
            out.write(b"]")
    return written


def probe(impl: str, dataroot: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]),
           "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", _PROBE, impl, str(dataroot), VERSION, str(SAMPLES_PER_SHARD), str(PARTS)],
                         capture_output=True, text=True,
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
            root = work / f"copies-{n}"
            written = replicate_tables(REAL_DATAROOT, VERSION, root, n)
            size = sum(p.stat().st_size for p in (root / VERSION).glob("*.json"))
            for impl in ("car1", "devkit"):
                if n in (car1_copies if impl == "car1" else devkit_copies):
                    row = {**probe(impl, root), "copies": n, "json_gb": size / 1e9, "rows": written}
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

    largest = max(rows, key=lambda r: r["samples"])
    lines = [
        "## Indexing at v1.0-trainval scale: car1's table reader against the devkit",
        "",
        "`bench/bench_index_scale.py`: the real slice's 13 tables copied N times with fresh tokens, trainval-like in every "
        "table's rows per sample (each copy keeps 153 of the slice's 250 instances and their annotations; 68 logs; the "
        "small tables once); every sample indexed with 7 radar sweeps (`--split all`), each run in a fresh process; "
        "each phase's peak RSS above the interpreter's start (the build's peak includes the tables it reads from). "
        f"{machine_line()}, {load}.",
        "",
        f"Rows at {largest['copies']} copies against v1.0-trainval's: "
        + ", ".join(f"{name} {largest['rows'][name]:,} ({TRAINVAL_ROWS[name]:,})" for name in TRAINVAL_ROWS) + ".",
        "",
        "| implementation | samples | JSON (GB) | read tables (s) | its peak (GB) | build index (s) | its peak (GB) | "
        "total (s) | the index alone (GB) | a SampleInfo for every sample (s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        every = f"{r['every_sample_s']:.2f}" if "every_sample_s" in r else "in the build"
        lines.append(f"| {r['impl']} | {r['samples']:,} | {r['json_gb']:.2f} | {r['tables_s']:.2f} | {r['tables_peak_gb']:.2f} | "
                     f"{r['index_s']:.2f} | {r['index_peak_gb']:.2f} | {r['total_s']:.2f} | {r['index_gb']:.2f} | {every} |")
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
    if "car1" in projected and "every_sample_s" in largest:
        scale = TRAINVAL_SAMPLES / largest["samples"]
        fixed, every = projected["car1"], largest["every_sample_s"] * scale
        lines += [
            "",
            f"What `car1 prepare --part I/N` pays for the index at 34,149 samples: every part reads the tables and builds the "
            f"columns of its whole split ({fixed:.0f} s, before its workers start: the store's layout needs the whole split's "
            f"sample count, box capacity and categories, and a part finds its samples by their shard number); each shard "
            f"goes to a worker as columns (`SampleColumns.span`), and the worker builds the SampleInfo of its samples "
            f"({every:.1f} s of CPU for all 34,149, so about {every:.1f}/N s a part, spread over its workers; measured for "
            f"part 0/{PARTS}: {largest['part_samples']:,} samples in {largest['part_samples_s']:.2f} s).",
            "",
            "| parts N | before the workers start, per part (s) | SampleInfo in the workers, per part (CPU s) | all parts (CPU s) |",
            "| ---: | ---: | ---: | ---: |",
        ]
        for parts in (1, 4, 16, 64):
            lines.append(f"| {parts} | {fixed:.0f} | {every / parts:.1f} | {parts * fixed + every:,.0f} |")
    if len(projected) == 2:
        lines += ["", f"car1 reads the tables and builds the index of trainval {projected['devkit'] / projected['car1']:.0f}x "
                  f"faster than the devkit path ({projected['car1']:.0f} s against {projected['devkit']:.0f} s)."]
    return lines


if __name__ == "__main__":
    main()
