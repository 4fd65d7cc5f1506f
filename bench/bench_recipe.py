"""What the authors' recipe changes on the learnability world: BEV flips and PTv3's BatchNorm.

    .venv/bin/python -m bench.bench_recipe [--work /work/learn/e6] [--runs run-fusion,run-27-flip-bn,run-27-authors]
        [--val /work/learn/cache/val.zarr] [--eval-dir /tmp/car1-recipe-evals]

Reads finished (or still running) ``car1 train`` folders of the tiny fusion model trained with
bench_learnability's settings on one world, and reports, from each folder alone, how it was
trained (its config.json, or the values a folder from before the options had) next to what it
reached: the validation IoU the trainer logged after every epoch (metrics.jsonl; the same val
store, protocol and threshold as ``car1 eval``), and ``car1 eval`` of its best.pt (written to
``EVAL_DIR/eval-<run>.json``, never into the run folder). Runs differ in one setting each:
a row pair that differs in only the flips (or only the BatchNorm) measures that one. Writes
section ``recipe`` of docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from bench.report import machine_line, publish

ROOT = Path(__file__).resolve().parents[1]


def how_trained(run: Path) -> dict:
    """The run's flips and PTv3 BatchNorm settings, from its folder alone."""
    from car1_model.network.config import config_from_dict
    from car1_model.training.run_folder import stored_setting

    config = json.loads((run / "config.json").read_text())
    checkpoint = torch.load(run / "best.pt", map_location="cpu", weights_only=True)
    ptv3 = config_from_dict(checkpoint["config"]).ptv3  # a config from before the fields: torch's values
    flips = stored_setting(checkpoint["run_identity"], "bev_flip")  # a folder from before the option: on
    return {"flips": flips, "bn": (ptv3.bn_eps, ptv3.bn_momentum), "epochs": config["epochs"],
            "best_epoch": checkpoint["epoch"], "step": checkpoint["step"]}


def val_curve(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return {r["epoch"]: r["vehicle"] for r in rows if r["kind"] == "val"}


def evaluate(run: Path, val: Path, out: Path) -> dict:
    """``car1 eval`` of the run's best.pt, reused while best.pt has not changed since."""
    if not out.exists() or out.stat().st_mtime < (run / "best.pt").stat().st_mtime:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, "-m", "cli", "eval", "--cache", str(val), "--checkpoint", str(run / "best.pt"),
                        "--out", str(out), "--gallery", str(out.with_suffix(".png")), "--workers", "1"],
                       check=True, env=env, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--work", default="/work/learn/e6")
    parser.add_argument("--runs", default="run-fusion,run-27-flip-bn,run-27-authors",
                        help="run folders under --work, the baseline first")
    parser.add_argument("--val", default="/work/learn/cache/val.zarr", help="the val store the runs validated on")
    parser.add_argument("--eval-dir", default="/tmp/car1-recipe-evals", help="where car1 eval writes its results")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    work, val, eval_dir = Path(args.work), Path(args.val), Path(args.eval_dir)
    eval_dir.mkdir(parents=True, exist_ok=True)
    names = [n for n in args.runs.split(",") if (work / n / "best.pt").exists()]
    missing = [n for n in args.runs.split(",") if n and n not in names]
    if not names:
        raise SystemExit(f"no run of {args.runs} under {work} has a best.pt yet: train them first (see the module doc)")
    runs = {n: how_trained(work / n) for n in names}
    curves = {n: val_curve(work / n) for n in names}
    evals = {n: evaluate(work / n, val, eval_dir / f"eval-{n}.json") for n in names}
    first = json.loads((work / names[0] / "config.json").read_text())

    def label(n: str) -> str:
        r = runs[n]
        return f"`{n}`: flips {'on' if r['flips'] else 'off'}, BN {r['bn'][0]:g} / {r['bn'][1]:g}"

    done = {n: len(c) for n, c in curves.items()}
    epochs = sorted(set().union(*curves.values()))
    header = "| epoch | " + " | ".join(label(n) for n in names) + " |\n| --- |" + " --- |" * len(names) + "\n"
    rows = "\n".join(f"| {e} | " + " | ".join(f"{curves[n][e]:.1f}" if e in curves[n] else "" for n in names) + " |"
                     for e in epochs)
    final = "\n".join(
        f"| {label(n)} | {done[n]} of {runs[n]['epochs']} | {runs[n]['best_epoch']} | {evals[n]['iou']['vehicle']:.1f} | "
        f"{evals[n]['iou']['vehicle_all']:.1f} | {evals[n]['iou'].get('vehicle@0-20m', float('nan')):.1f} |"
        for n in names)
    common = [e for e in epochs if all(e in curves[n] for n in names)]
    last = common[-1] if common else None

    def delta(a: str, b: str) -> str:
        return f"{curves[b][last] - curves[a][last]:+.1f}" if last else "n/a"

    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra, rb = runs[a], runs[b]
            if ra["flips"] != rb["flips"] and ra["bn"] == rb["bn"]:
                pairs.append(f"flips {'on' if rb['flips'] else 'off'} instead of {'on' if ra['flips'] else 'off'} "
                             f"(`{b}` − `{a}`): {delta(a, b)}")
            if ra["bn"] != rb["bn"] and ra["flips"] == rb["flips"]:
                pairs.append(f"BN {rb['bn'][0]:g} / {rb['bn'][1]:g} instead of {ra['bn'][0]:g} / {ra['bn'][1]:g} "
                             f"(`{b}` − `{a}`): {delta(a, b)}")
    table = (
        "## The authors' recipe on the learnability world: BEV flips and PTv3 BatchNorm (tiny fusion)\n\n"
        f"`bench/bench_recipe.py`: tiny fusion runs on the learnability world (`car1 synth` 6 scenes x 16 samples, 2 "
        f"held out; bench_learnability's settings at {first['epochs']} epochs: lr {first['lr']:g}, effective batch "
        f"{first['effective_batch']}, input scale {first['input_scale']:g}, `--labels {first['label_protocol']}`, seed "
        f"{first['seed']}, CPU, one thread each), differing in one setting at a time; how each was trained is read from "
        "its folder (config.json and best.pt; a folder from before `--bev-flip` trained with flips, one from before the "
        f"BatchNorm fields with torch's 1e-5 / 0.1). {machine_line()}.\n\n"
        "Validation IoU after each epoch (metrics.jsonl, vehicles of visibility >= 2, summed over the 32 val samples):\n\n"
        + header + rows
        + "\n\n`car1 eval` of each best.pt:\n\n"
        "| run | epochs done | best epoch | vehicle IoU (vis >= 2) | all vehicles | 0-20 m |\n| --- | --- | --- | --- | --- | --- |\n"
        + final
        + f"\n\nAt epoch {last} (the last all runs reached): " + "; ".join(pairs) + " IoU points."
        + (f" Not trained yet: {', '.join(missing)}." if missing else "")
    )
    publish("recipe", table, write=not args.no_write)


if __name__ == "__main__":
    main()
