"""Label protocols: how many cells each protocol labels against ``exact``, and what the protocol
does to one model's IoU.

    .venv/bin/python -m bench.bench_label_protocols [--store S.zarr] [--model] [--smoke]

Areas: every valid sample of a store (default: the real slice ../shared/nuscenes-real, prepared
here into --work), target cells of each protocol and variant summed over the split, as a ratio
to ``exact``'s (the same variant), on both grids.

``--model``: a synthetic world (``car1 synth`` + ``car1 prepare``, as ``car1 demo``), the tiny
preset trained once per protocol (``car1 train --labels NAME``), each checkpoint evaluated
under every protocol by one ``car1 eval`` (``iou_protocols``). The ``exact`` row is the demo's
recipe (same world, settings and seed; 2 epochs here, the demo runs 4). ``--smoke``: the areas of the first 4 samples of
--store, nothing written. Writes its section of docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.report import machine_line, write_section

ROOT = Path(__file__).resolve().parents[1]
REAL_DATAROOT = ROOT.parent / "shared" / "nuscenes-real"


def label_areas(store: Path, limit: int | None = None) -> dict[str, dict]:
    """protocol -> {grid -> {variant -> target cells}}, and the ignored (valid 0) cells of vis40."""
    from car1_data.conventions import GRID_200, GRID_256
    from car1_data.labels import LABEL_PROTOCOLS, protocol_boxes, protocol_by_name, protocol_cover, protocol_labels
    from car1_data.store.layout import StoreTables

    tables = StoreTables.read(store)
    names = np.asarray(tables.category_names + ("",))[tables.category]
    rows = tables.valid_rows[:limit]
    out: dict[str, dict] = {}
    for name in LABEL_PROTOCOLS:
        protocol = protocol_by_name(name)
        selected = protocol_boxes(protocol, names, tables.lidar_radar_points, tables.is_vehicle)
        counts = {g.name: {"vis40": 0, "all": 0, "ignored": 0} for g in (GRID_200, GRID_256)}
        for row in rows:
            lo, hi = tables.box_offsets[row], tables.box_offsets[row + 1]
            for grid in (GRID_200, GRID_256):
                cover = protocol_cover(protocol, tables.footprints[lo:hi], tables.visibility[lo:hi], selected[lo:hi], grid)
                for variant in ("vis40", "all"):
                    target, valid = protocol_labels(protocol, *cover, variant=variant)
                    counts[grid.name][variant] += int(target.sum())
                    if variant == "vis40":
                        counts[grid.name]["ignored"] += int((valid == 0).sum())
        out[name] = counts
    return {"samples": len(rows), "counts": out}


def areas_markdown(areas: dict, store_name: str) -> str:
    counts = areas["counts"]
    lines = ["| protocol | grid | target cells, vis40 | ratio to exact | ignored cells | target cells, all | ratio to exact |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, by_grid in counts.items():
        for grid, c in by_grid.items():
            base = counts["exact"][grid]
            lines.append(f"| {name} | {grid} | {c['vis40']} | {c['vis40'] / max(base['vis40'], 1):.3f}x | {c['ignored']} | "
                         f"{c['all']} | {c['all'] / max(base['all'], 1):.3f}x |")
    return (f"Label areas on {areas['samples']} samples of {store_name}: target cells summed over the split "
            "(vis40: vehicles of visibility token >= 2, the protocol's ignored cells counted apart; all: every "
            "vehicle the protocol selects).\n\n" + "\n".join(lines))


def real_store(work: Path) -> Path:
    """The real slice's val split (both scenes, 81 samples), prepared once into ``work``."""
    from car1_data.store.prepare import PrepareOptions, prepare

    store = work / "real" / "val.zarr"
    if not store.exists():
        if not (REAL_DATAROOT / "v1.0-mini").is_dir():
            raise SystemExit(f"no real slice at {REAL_DATAROOT}; pass --store")
        prepare(PrepareOptions(dataroot=str(REAL_DATAROOT), version="v1.0-mini", split="val", out=str(work / "real"),
                               radar_sweeps=1, image_scale=0.3, workers=1, progress=False))
    return store


def train_and_evaluate(work: Path, args) -> tuple[dict[str, dict], float, float]:
    """protocol trained with -> its car1 eval JSON; minutes for the data and for training."""
    from car1_data.labels import LABEL_PROTOCOLS

    car1 = [sys.executable, "-m", "cli"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    world, cache = work / "world", work / "cache"
    data_timing = work / "data-minutes.json"  # written when this run made the world and the stores
    made_data = not (world / "car1_synth_complete.json").exists() or not (cache / "val.zarr").exists()
    if not (world / "car1_synth_complete.json").exists():
        subprocess.run([*car1, "synth", "--out", str(world), "--scenes", str(args.scenes), "--samples", str(args.samples),
                        "--val-scenes", "1", "--seed", str(args.seed), "--overwrite"], check=True, env=env)
    if not (cache / "val.zarr").exists():
        subprocess.run([*car1, "prepare", "--dataroot", str(world), "--version", "v1.0-trainval", "--split", "train,val",
                        "--out", str(cache), "--image-scale", "0.3"], check=True, env=env)
    if made_data:
        data_timing.write_text(json.dumps({"minutes": (time.perf_counter() - started) / 60}))
    t_data = json.loads(data_timing.read_text())["minutes"] * 60 if data_timing.exists() else float("nan")
    started = time.perf_counter()
    timing = work / "train-minutes.json"  # kept for --skip-train reports
    pending, running = ([] if args.skip_train else list(LABEL_PROTOCOLS)), []
    while pending or running:
        while pending and len(running) < args.parallel:
            name = pending.pop(0)
            run = work / f"run-{name}"
            subprocess.run(["rm", "-rf", str(run)], check=True)
            command = [*car1, "train", "--cache", str(cache), "--out", str(run), "--preset", "tiny", "--labels", name,
                       "--epochs", str(args.epochs), "--batch-size", "2", "--effective-batch", "4", "--lr", "1e-3",
                       "--workers", "1", "--seed", str(args.seed), "--input-scale", "0.4"]
            log = open(work / f"train-{name}.log", "w")
            running.append((name, subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)))
        time.sleep(2)
        for name, process in list(running):
            if process.poll() is not None:
                running.remove((name, process))
                if process.returncode != 0:
                    raise SystemExit(f"training with --labels {name} failed: see {work / f'train-{name}.log'}")
    if not args.skip_train:
        timing.write_text(json.dumps({"minutes": (time.perf_counter() - started) / 60}))
    t_train = json.loads(timing.read_text())["minutes"]
    results = {}
    for name in LABEL_PROTOCOLS:
        out = work / f"eval-{name}.json"
        subprocess.run([*car1, "eval", "--cache", str(cache / "val.zarr"), "--checkpoint", str(work / f"run-{name}" / "best.pt"),
                        "--out", str(out), "--workers", "1"], check=True, env=env)
        results[name] = json.loads(out.read_text())
    return results, t_data / 60, t_train


def model_markdown(results: dict[str, dict], args, t_data: float, t_train: float) -> str:
    names = list(next(iter(results.values()))["iou_protocols"])
    header = "| trained with | " + " | ".join(f"{n} vis40 | {n} all" for n in names) + " |"
    lines = [header, "| --- |" + " --- |" * (2 * len(names))]
    for trained, r in results.items():
        cells = " | ".join(f"{r['iou_protocols'][n]['vis40']:.1f} | {r['iou_protocols'][n]['all']:.1f}" for n in names)
        lines.append(f"| `--labels {trained}` | {cells} |")
    samples = next(iter(results.values()))["samples"]
    return (
        f"One model under every protocol: `car1 synth` {args.scenes} scenes x {args.samples} samples (seed {args.seed}, "
        f"1 scene held out: {samples} val samples), the tiny preset trained as `car1 demo` does ({args.epochs} epochs, "
        "batch 2, effective batch 4, lr 1e-3, input scale 0.4, CPU) once per `--labels`, best.pt of each evaluated by "
        f"one `car1 eval` (IoU %, summed over the split, threshold 0.5). "
        + (f"Data {t_data:.1f} min, " if t_data == t_data else "Data from an earlier run of the script, ")
        + f"training {t_train:.1f} min "
        f"({args.parallel} runs at once, one thread each).\n\n" + "\n".join(lines) +
        "\n\nRead a row for one model under every protocol (the `--labels exact` row: `car1 demo`'s recipe, which "
        f"trains on exact labels, at {args.epochs} epochs; the demo runs 4), a column for the models trained on each "
        "protocol under one. One seed each and a few dozen steps: the spread between seeds was not measured, so "
        "differences between rows of a few points may be noise. The paper comparisons: SimpleBEV's 55.7 is a "
        "`simplebev vis40` figure, CaR1's 57.6 a `bevradar all` one (docs/reproduce.md)."
    )


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--work", default="/tmp/car1-label-protocols")
    parser.add_argument("--store", help="a prepared store for the areas (default: the real slice, prepared into --work)")
    parser.add_argument("--model", action="store_true", help="also train the tiny preset once per protocol (minutes)")
    parser.add_argument("--scenes", type=int, default=5)
    parser.add_argument("--samples", type=int, default=12)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parallel", type=int, default=3, help="trainings at once (one thread each)")
    parser.add_argument("--skip-train", action="store_true", help="--model: evaluate the run-<protocol> folders already there")
    parser.add_argument("--smoke", action="store_true", help="areas of 4 samples of --store; nothing written")
    args = parser.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.smoke and not args.store:
        parser.error("--smoke needs --store")
    store = Path(args.store) if args.store else real_store(work)
    store_name = "the real nuScenes slice (scene-0523 and scene-0916)" if not args.store else store.name
    markdown = "## Label protocols\n\n`bench/bench_label_protocols.py`. " + machine_line() + ".\n\n"
    markdown += areas_markdown(label_areas(store, limit=4 if args.smoke else None), store_name)
    if args.model and not args.smoke:
        results, t_data, t_train = train_and_evaluate(work, args)
        markdown += "\n\n" + model_markdown(results, args, t_data, t_train)
    if args.smoke:
        markdown += "\n\nSmoke mode: nothing written."
    else:
        write_section("label_protocols", markdown)
    print(markdown)
    return markdown


if __name__ == "__main__":
    main()
