"""`full` preset training on one GPU from a prepared synthetic store: step time, samples/s,
peak memory and whether the loader kept up (the share of each step spent waiting for data).

    .venv/bin/python -m bench.bench_gpu_train [--steps 300 --workers 8 --batch-size 2]

Needs CUDA (exits with a message otherwise). Runs `car1 synth`, `car1 prepare` and
`car1 train --preset full --max-steps N` (image warp on the GPU, bf16), then reads the run's
metrics.jsonl (per optimiser step: step_s, data_wait_s, samples_per_s, peak_memory_gib) and
writes its section of docs/benchmarks.md. The first 10 steps (cuDNN autotuning, worker start)
are left out of the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from bench.report import machine_line, write_section

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", default="/tmp/car1-gpu-train")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=2)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("bench_gpu_train: no CUDA device here; run it on a GPU machine")
    work = Path(args.work)
    car1 = [sys.executable, "-m", "cli"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    world, cache, run = work / "world", work / "cache", work / "run"
    if not (world / "car1_synth_complete.json").exists():
        subprocess.run([*car1, "synth", "--out", str(world), "--scenes", "4", "--samples", "20", "--val-scenes", "1",
                        "--workers", str(min(8, os.cpu_count() or 1)), "--overwrite"], check=True, env=env)
    subprocess.run([*car1, "prepare", "--dataroot", str(world), "--version", "v1.0-trainval", "--split", "train,val",
                    "--out", str(cache), "--workers", str(min(8, os.cpu_count() or 1))], check=True, env=env)
    subprocess.run(["rm", "-rf", str(run)], check=True)
    epochs = 1000  # the schedule's length only; --max-steps stops the run
    subprocess.run([*car1, "train", "--cache", str(cache), "--out", str(run), "--preset", "full",
                    "--batch-size", str(args.batch_size), "--effective-batch", str(args.batch_size),
                    "--workers", str(args.workers), "--epochs", str(epochs), "--max-steps", str(args.steps),
                    "--limit-val", "4",
                    "--image-weights", "none"],  # timing only; the GPU machine is offline
                   check=True, env=env)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    steps = [r for r in rows if r["kind"] == "train"][10:]
    step_s = np.array([r["step_s"] for r in steps])
    wait = np.array([r["data_wait_s"] for r in steps])
    peak = max(r.get("peak_memory_gib", float("nan")) for r in steps)
    markdown = (
        "## `full` preset training on one GPU\n\n"
        f"`bench/bench_gpu_train.py`: {torch.cuda.get_device_name()}, {machine_line()}; `car1 train --preset full`, "
        f"batch {args.batch_size}, {args.workers} loader workers, bf16, image warp on the GPU, {len(steps)} steps "
        "after 10 warm-up steps, a synthetic store (4 scenes x 20 samples, 7 radar sweeps).\n\n"
        "| step time (median, s) | samples/s | peak memory (GiB) | time waiting for data |\n| --- | --- | --- | --- |\n"
        f"| {np.median(step_s):.3f} | {args.batch_size / np.median(step_s):.2f} | {peak:.1f} | "
        f"{100 * wait.sum() / step_s.sum():.1f} % |\n"
    )
    print(markdown)
    write_section("gpu_train", markdown)


if __name__ == "__main__":
    main()
