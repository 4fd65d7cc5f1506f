"""`full` preset training on one GPU from a prepared synthetic store: step time, samples/s, peak
memory, the share of each step spent waiting for data and model FLOP utilisation, without and
with ``--compile``; then ``car1 eval --timing`` (forward ms per sample, batch 1).

    python -m bench.bench_gpu_train                 # on one GPU: ~10 min on an H100
    python -m bench.bench_gpu_train --smoke         # CPU, tiny preset: checks the script (seconds)

GPU mode: ``car1 synth`` (4 scenes x 20 samples, 1 held out) and ``car1 prepare`` into --work
(reused when there), then ``car1 train --preset full --amp bf16 --batch-size 2 --max-steps N``
(image warp on the GPU, ``--image-weights none``: the GPU machine is offline) once plainly and once
with ``--compile`` (when this car1's trainer has it), reading each run's metrics.jsonl (per
optimiser step: step_s, data_wait_s, peak_memory_gib; the first --skip steps, cuDNN autotuning,
compilation and worker start, are left out). FLOPs of one training step (forward + backward at
batch 2, bf16) are counted with torch.utils.flop_counter.FlopCounterMode (matmul, conv and
attention; elementwise ops, grid_sample and scatters are not counted), and divided by the median
step time and the card's dense bf16 peak (model FLOP utilisation). Finally ``car1 eval --timing``
on the plain run's checkpoint. Writes section ``gpu_train`` of docs/benchmarks.md, with the card.

Smoke mode runs the CPU-testable parts only: argument parsing, the FLOP count of one `tiny`
step at small images, the metrics reading (of a step it times itself) and the report, printed
(``--write`` writes it); it needs no store and no GPU.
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
import torch

ROOT = Path(__file__).resolve().parents[1]
FULL_IMAGE = (320, 800)
RADAR_POINTS = 2000
SMOKE_IMAGE = (64, 160)

# Dense bf16 tensor-core peaks (TFLOP/s, no sparsity) from the vendors' data sheets; the first
# name contained in torch.cuda.get_device_name() wins. --peak-tflops overrides.
BF16_PEAK_TFLOPS = (("H200", 989.4), ("H100 PCIe", 756.0), ("H100", 989.4), ("A100", 312.0), ("L40S", 362.05),
                    ("RTX 4090", 165.2), ("CPU", None))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", default="/tmp/car1-gpu-train", help="world, cache and run folders")
    parser.add_argument("--steps", type=int, default=60, help="optimiser steps per training run")
    parser.add_argument("--skip", type=int, default=10, help="first steps left out of the figures")
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true", help="skip the --compile run")
    parser.add_argument("--timing-samples", type=int, default=50)
    parser.add_argument("--peak-tflops", type=float, default=None, help="the card's dense bf16 peak, if not in the table")
    parser.add_argument("--smoke", action="store_true", help="CPU, tiny preset: the script's own parts only")
    parser.add_argument("--write", action="store_true", help="smoke mode: write the section too (GPU mode always does)")
    args = parser.parse_args(argv)
    if args.steps <= args.skip:
        parser.error(f"--steps {args.steps} must exceed --skip {args.skip}")
    return args


def peak_flops(device_name: str, override_tflops: float | None) -> float | None:
    """The card's dense bf16 peak in FLOP/s, or None when unknown."""
    if override_tflops is not None:
        return override_tflops * 1e12
    for name, tflops in BF16_PEAK_TFLOPS:
        if name in device_name:
            return None if tflops is None else tflops * 1e12
    return None


def synthetic_device_batch(batch_size: int, image: tuple[int, int], device: torch.device) -> dict:
    from car1_model.synthetic import synthetic_batch

    batch = synthetic_batch(batch_size, image, [RADAR_POINTS] * batch_size, seed=1)
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def count_step_flops(preset: str, batch_size: int, image: tuple[int, int], device: torch.device,
                     amp: bool) -> tuple[float, float]:
    """(FLOPs of one training forward + backward of ``preset`` on ``device``, that step's seconds
    under the counter; the smoke mode's stand-in for a step time)."""
    from torch.utils.flop_counter import FlopCounterMode

    from car1_model import build_car1, car1_loss

    torch.manual_seed(0)
    model = build_car1(preset, image={"weights": "none"}).to(device).train()
    batch = synthetic_device_batch(batch_size, image, device)
    counter = FlopCounterMode(display=False)
    start = time.perf_counter()
    with counter:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(batch)
        car1_loss(out, batch, model.cfg.loss)["total"].backward()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return float(counter.get_total_flops()), time.perf_counter() - start


def step_figures(metrics_path: Path, skip: int, batch_size: int) -> dict[str, float]:
    """Median step time, samples/s, peak memory and data-wait share of a run's train rows after ``skip``."""
    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    steps = [r for r in rows if r["kind"] == "train"][skip:]
    if not steps:
        raise SystemExit(f"{metrics_path}: no training steps after the first {skip}")
    step_s = np.array([r["step_s"] for r in steps])
    wait = np.array([r["data_wait_s"] for r in steps])
    return {"steps": len(steps), "step_s": float(np.median(step_s)), "samples_per_s": batch_size / float(np.median(step_s)),
            "peak_gib": max(r.get("peak_memory_gib", float("nan")) for r in steps),
            "data_wait_share": float(wait.sum() / step_s.sum())}


def trainer_has_compile() -> bool:
    from car1_model.train import TrainConfig

    return "compile" in TrainConfig.__dataclass_fields__


def run(command: list[str]) -> None:
    print("+", " ".join(command), flush=True)
    subprocess.run(command, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)


def prepare_store(work: Path) -> Path:
    car1 = [sys.executable, "-m", "cli"]
    world, cache = work / "world", work / "cache"
    jobs = str(min(8, os.cpu_count() or 1))
    if not (world / "car1_synth_complete.json").exists():
        run([*car1, "synth", "--out", str(world), "--scenes", "4", "--samples", "20", "--val-scenes", "1",
             "--workers", jobs, "--overwrite"])
    if not (cache / "val.zarr").exists():
        run([*car1, "prepare", "--dataroot", str(world), "--version", "v1.0-trainval", "--split", "train,val",
             "--out", str(cache), "--workers", jobs])
    return cache


def train_run(cache: Path, out: Path, args: argparse.Namespace, compile_dense: bool) -> dict[str, float]:
    subprocess.run(["rm", "-rf", str(out)], check=True)
    run([sys.executable, "-m", "cli", "train", "--cache", str(cache), "--out", str(out), "--preset", "full",
         "--amp", "bf16", "--batch-size", str(args.batch_size), "--effective-batch", str(args.batch_size),
         "--workers", str(args.workers), "--epochs", "1000", "--max-steps", str(args.steps), "--limit-val", "4",
         "--image-weights", "none"]
        + (["--compile"] if compile_dense else []))
    return step_figures(out / "metrics.jsonl", args.skip, args.batch_size)


def eval_timing(cache: Path, checkpoint: Path, samples: int, out: Path) -> dict:
    run([sys.executable, "-m", "cli", "eval", "--cache", str(cache / "val.zarr"), "--checkpoint", str(checkpoint),
         "--out", str(out), "--limit", "8", "--timing", "--timing-samples", str(samples), "--timing-warmup", "10"])
    return json.loads(out.read_text())["timing"]


def report(card: str, machine: str, args: argparse.Namespace, runs: dict[str, dict | None], flops: float,
           peak: float | None, timing: dict | None, smoke: bool) -> str:
    lines = [
        "## `full` preset training on one GPU (bench/bench_gpu_train.py)",
        "",
        f"{card}; {machine}; torch {torch.__version__}. " + ("**Smoke mode (tiny preset on the CPU, one step timed by "
                                                               "the script): not the real figures.** " if smoke else "")
        + f"`car1 train --preset full --amp bf16 --batch-size {args.batch_size}`, {args.workers} loader workers, image warp "
        f"on the GPU, random init, a synthetic store (4 scenes x 20 samples, 7 radar sweeps); figures over the steps after "
        f"the first {args.skip} (of {args.steps}). FLOPs per step (forward + backward, counted by FlopCounterMode: "
        f"matmul/conv/attention only): {flops / 1e12:.3g} TFLOP; model FLOP utilisation = FLOPs per step / median step "
        "time / the card's dense bf16 peak" + (f" ({peak / 1e12:.0f} TFLOP/s)." if peak else " (peak unknown: n/a)."),
        "",
        "| run | step time (median, s) | samples/s | peak memory (GiB) | time waiting for data | model FLOP utilisation |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, fig in runs.items():
        if fig is None:
            lines.append(f"| {name} | not run (this car1's trainer has no --compile) | | | | |")
            continue
        mfu = f"{100 * flops / fig['step_s'] / peak:.1f} %" if peak else "n/a"
        lines.append(f"| {name} | {fig['step_s']:.3f} | {fig['samples_per_s']:.2f} | {fig['peak_gib']:.1f} | "
                     f"{100 * fig['data_wait_share']:.1f} % | {mfu} |")
    if timing:
        lines += ["", f"`car1 eval --timing`: **{timing['ms_per_sample']:.1f} ms/sample** ({timing['fps']:.1f} FPS; median "
                  f"{timing['ms_per_sample_median']:.1f} ms), forward only, batch 1, {timing['amp']}, {timing['samples']} "
                  f"samples after {timing['warmup']} warm-up, images {timing['image_size'][0]}x{timing['image_size'][1]}, "
                  f"on {timing['device']}. Literature (RTX 4090, batch 1): Simple-BEV 57.6 ms, GaussianCaR 75.6 ms, "
                  "BEVCar 245.6 ms."]
    return "\n".join(lines)


def smoke(args: argparse.Namespace) -> str:
    """The CPU-testable parts on tiny: FLOP count, a metrics file of the timed step, the report."""
    import tempfile

    from bench.report import machine_line
    from car1_model.evaluate import device_name

    device = torch.device("cpu")
    flops, seconds = count_step_flops("tiny", 1, SMOKE_IMAGE, device, amp=False)
    with tempfile.TemporaryDirectory() as tmp:
        metrics = Path(tmp) / "metrics.jsonl"
        rows = [{"kind": "train", "step": i + 1, "step_s": seconds, "data_wait_s": 0.0} for i in range(args.skip + 1)]
        metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
        figures = step_figures(metrics, args.skip, 1)
    name = device_name(device)
    markdown = report(name, machine_line(), args, {"plain (tiny, smoke)": figures, "--compile": None}, flops,
                      peak_flops(name, args.peak_tflops), None, smoke=True)
    return markdown


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    from bench.report import machine_line, write_section

    if args.smoke:
        markdown = smoke(args)
        print(markdown)
        if args.write:
            write_section("gpu_train", markdown)
        return markdown
    if not torch.cuda.is_available():
        raise SystemExit("bench_gpu_train: no CUDA device here; run it on a GPU machine (or --smoke on the CPU)")
    from car1_model.evaluate import device_name

    started = time.monotonic()
    work = Path(args.work)
    cache = prepare_store(work)
    runs: dict[str, dict | None] = {"plain": train_run(cache, work / "run", args, compile_dense=False)}
    compile_ok = trainer_has_compile() and not args.no_compile
    runs["--compile"] = train_run(cache, work / "run_compile", args, compile_dense=True) if compile_ok else None
    device = torch.device("cuda")
    flops, _ = count_step_flops("full", args.batch_size, FULL_IMAGE, device, amp=True)
    torch.cuda.empty_cache()  # the counted model is gone; car1 eval runs next
    timing = eval_timing(cache, work / "run" / "last.pt", args.timing_samples, work / "eval.json")
    card = device_name(device)
    markdown = report(card, machine_line(), args, runs, flops, peak_flops(card, args.peak_tflops), timing, smoke=False)
    markdown += f"\n\nWhole script: {(time.monotonic() - started) / 60:.1f} min."
    print(markdown)
    write_section("gpu_train", markdown)
    return markdown


if __name__ == "__main__":
    main()
