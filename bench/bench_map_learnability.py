"""Map learnability: the tiny preset trained with ``--task multitask`` on a synthetic world with its
map expansion (``car1 synth`` paints the map on the ground the cameras see), evaluated on its
held-out val scenes, in fusion, camera-only and radar-only modes, per map class next to a
per-class mean-occupancy baseline (the training set's mean of each class per cell, thresholded
at the best of the thresholds on val: an optimistic baseline).

    .venv/bin/python -m bench.bench_map_learnability [--scenes 6 --samples 16 --epochs 6 --parallel 1]

Writes its section of docs/benchmarks.md (with --write).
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

from bench.bench_learnability import synth_and_prepare, train_modes
from bench.report import machine_line, publish

ROOT = Path(__file__).resolve().parents[1]


def mean_occupancy_baseline(train_store: Path, val_store: Path, protocol: str = "bevfusion") -> dict[str, float]:
    """Per map class: IoU (%) on val of the training set's per-cell mean occupancy, at the best
    of car1 eval's map thresholds (chosen on val itself)."""
    from car1_data.conventions import MAP_CLASSES
    from car1_data.store.layout import read_whole_array
    from car1_model.training.metrics import MAP_THRESHOLDS

    def layers(path: Path) -> np.ndarray:
        valid = read_whole_array(path, "sample/valid") == 1
        return read_whole_array(path, f"map/{protocol}_200")[valid].astype(bool)

    prior = layers(train_store).mean(axis=0)  # (6, 200, 200)
    truth = layers(val_store)
    out = {}
    for c, name in enumerate(MAP_CLASSES):
        best = 0.0
        for threshold in MAP_THRESHOLDS:
            predicted = np.broadcast_to(prior[c] >= threshold, truth[:, c].shape)
            tp = float((predicted & truth[:, c]).sum())
            fp, fn = float((predicted & ~truth[:, c]).sum()), float((~predicted & truth[:, c]).sum())
            best = max(best, 100.0 * tp / (tp + fp + fn + 1e-7))
        out[name] = best
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/car1-map-learnability")
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--val-scenes", type=int, default=2)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--effective-batch", type=int, default=4)
    parser.add_argument("--input-scale", type=float, default=0.4)
    parser.add_argument("--parallel", type=int, default=1, help="modes trained at once (one core each)")
    parser.add_argument("--modes", default="fusion,camera,radar")
    parser.add_argument("--skip-train", action="store_true", help="evaluate the run-<mode> folders already there")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args(argv)
    from car1_data.conventions import MAP_CLASSES

    work = Path(args.work)
    car1 = [sys.executable, "-m", "cli"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    cache = synth_and_prepare(work, args, car1, env, ("--map", "on"))
    t_data = time.perf_counter() - started
    modes = [m for m in args.modes.split(",") if m]
    if not args.skip_train:
        train_modes(work, cache, modes, args, car1, env, ("--task", "multitask"))
    t_train = time.perf_counter() - started - t_data
    results: dict[str, dict] = {}
    for mode in modes:
        out = work / f"eval-{mode}.json"
        subprocess.run([*car1, "eval", "--cache", str(cache / "val.zarr"), "--checkpoint", str(work / f"run-{mode}" / "best.pt"),
                        "--out", str(out), "--workers", "1"], check=True, env=env)
        results[mode] = json.loads(out.read_text())
    baseline = mean_occupancy_baseline(cache / "train.zarr", cache / "val.zarr")

    header = "| model | " + " | ".join(MAP_CLASSES) + " | mIoU@0.5 | mIoU@max | vehicle IoU |"
    rows = [header, "| --- " * (len(MAP_CLASSES) + 4) + "|"]
    for mode, r in results.items():
        per = [f"{r['map_iou'][c]['0.50']:.1f}" for c in MAP_CLASSES]
        rows.append(f"| tiny, {mode} | " + " | ".join(per) + f" | {r['mIoU@0.5']:.1f} | {r['mIoU@max']:.1f} | "
                    f"{r['iou']['vehicle']:.1f} |")
    rows.append("| mean occupancy (best threshold on val) | " + " | ".join(f"{baseline[c]:.1f}" for c in MAP_CLASSES)
                + f" | | {np.mean(list(baseline.values())):.1f} | |")
    val_samples = results[modes[0]]["samples"]
    text = "\n".join([
        "## Map learnability on a synthetic world (tiny preset, --task multitask)",
        "",
        f"`bench/bench_map_learnability.py`: `car1 synth` {args.scenes} scenes x {args.samples} samples "
        f"({args.val_scenes} held out, {val_samples} val samples) with its map expansion, prepared with `--map on` "
        f"(bevfusion labels), 7 radar sweeps, images at 0.3; tiny trained with `car1 train --task multitask` "
        f"({args.epochs} epochs, lr {args.lr:g}, effective batch {args.effective_batch}, input scale {args.input_scale}, "
        f"vehicle labels exact), CPU, no pretrained weights; data {t_data / 60:.1f} min, training {t_train / 60:.1f} min "
        f"({args.parallel} at once). {machine_line()}.",
        "",
        "Map IoU per class at threshold 0.5 (%), intersections and unions summed over the val split; mIoU@max takes "
        "each class at its best threshold of 0.35..0.65 chosen on this split itself (BEVFusion's headline); the "
        "baseline's threshold is chosen on val too.",
        "",
        *rows,
    ])
    publish("map_learnability", text, args.write)
    return {"results": results, "baseline": baseline}


if __name__ == "__main__":
    main()
