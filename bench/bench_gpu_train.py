"""`full` preset training on one GPU from a prepared synthetic store: step time, samples/s, peak
memory, the share of each step spent waiting for data, model FLOP utilisation and the host
syncs CUDA reports per step, without and with ``--compile``; ``car1 eval --timing`` (forward ms
per sample, batch 1); the FLOPs of one step.

    python -m bench.bench_gpu_train --out $OUT      # one GPU: ends inside 8 minutes on an H100
    python -m bench.bench_gpu_train --only compile  # one variant
    python -m bench.bench_gpu_train --smoke --cache CACHE --out DIR   # CPU, tiny: the same path, small

Variants, in this order, each in its own ``try`` (and, but for ``flops``, its own process):
``plain`` (``car1 train --preset full --amp bf16 --batch-size 2``), ``eval`` (``car1 eval
--timing`` on plain's last.pt, or on a random-init checkpoint when plain left none), ``flops``
(FlopCounterMode over one training forward + backward: matmul, conv and attention; elementwise
ops, grid_sample and scatters are not counted) and ``compile`` (plain with ``--compile``, last:
the slowest and the likeliest to fail). Each result is a JSON line appended to
``--out DIR/results.jsonl`` the moment it is measured (``ok`` false with the error when it
failed; the others still run), each child's output goes to ``DIR/<variant>.log``, and the run
ends with one summary table (also ``DIR/summary.md``; GPU mode writes section ``gpu_train`` of
docs/benchmarks.md, and ``--record DIR`` writes it here from a summary.md brought back). Every child gets the time left of ``--budget-min`` (default 8) at most;
a training child stopped at its limit still gives the figures of the steps it logged.

Training figures come from the run's metrics.jsonl: the first ``--skip`` steps (cuDNN
autotuning, compilation, worker start) are left out, and so are the last ``--sync-steps``,
which run with ``torch.cuda.set_sync_debug_mode("warn")`` and count the synchronisations CUDA
reports (``--count-cuda-syncs``). Each step's peak memory is its own (the trainer resets the
peak at each step's start), so the first steps' autotuning workspaces are not in the figure.
One epoch of the synthetic store (4 scenes x 20 samples, 1 held out: 30 steps at batch 2) is
the whole run, so its one validation (2 samples) and checkpoint come after the timed steps.

On another machine (Python 3.12, torch 2.11, numpy 2.x): a plain PyTorch image (torch,
numpy, opencv-python-headless, timm, typer, tqdm, matplotlib, scikit-learn, pillow, pyyaml)
needs only these added, e.g. as wheels installed with ``pip install --no-deps --target DIR``
and ``DIR`` on PYTHONPATH (kept for every child: this script prepends the checkout to it)::

    zarr==3.1.6 numcodecs==0.16.6 donfig==0.8.1.post1 google-crc32c==1.9.1 simplejpeg==1.9.0 msgspec==0.23.0

(car1 reads the nuScenes tables itself: no nuscenes-devkit, whose wheel pins numpy<2.)
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
FULL_IMAGE = (320, 800)
RADAR_POINTS = 2000
SMOKE_IMAGE = (64, 160)
VARIANTS = ("plain", "eval", "flops", "compile")  # the order they run in
MINIMAL_PACKAGES = ("zarr==3.1.6", "numcodecs==0.16.6", "donfig==0.8.1.post1", "google-crc32c==1.9.1",
                    "simplejpeg==1.9.0", "msgspec==0.23.0")

# Dense bf16 tensor-core peaks (TFLOP/s, no sparsity) from the vendors' data sheets; the first
# name contained in torch.cuda.get_device_name() wins. --peak-tflops overrides.
BF16_PEAK_TFLOPS = (("H200", 989.4), ("H100 PCIe", 756.0), ("H100", 989.4), ("A100", 312.0), ("L40S", 362.05),
                    ("RTX 4090", 165.2), ("CPU", None))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", default="/tmp/car1-gpu-train", help="world, cache and run folders")
    parser.add_argument("--out", default=None, help="results.jsonl, the children's logs, summary.md (default WORK/results)")
    parser.add_argument("--cache", default=None, help="a prepared cache (train.zarr, val.zarr) instead of the synthetic one")
    parser.add_argument("--only", choices=VARIANTS, action="append", help="run this variant only (repeatable)")
    parser.add_argument("--steps", type=int, default=30, help="optimiser steps per training run")
    parser.add_argument("--skip", type=int, default=8, help="first steps left out of the figures")
    parser.add_argument("--sync-steps", type=int, default=3, help="last steps counting CUDA's syncs (left out of timings)")
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--timing-samples", type=int, default=50)
    parser.add_argument("--budget-min", type=float, default=8.0, help="the whole run's wall-clock limit")
    parser.add_argument("--peak-tflops", type=float, default=None, help="the card's dense bf16 peak, if not in the table")
    parser.add_argument("--smoke", action="store_true", help="CPU, tiny preset, a few steps: the same path, small")
    parser.add_argument("--write", action="store_true", help="smoke mode: write the docs section too (GPU mode always does)")
    parser.add_argument("--record", metavar="DIR", default=None,
                        help="run nothing: write the docs section from DIR/summary.md of a GPU run made elsewhere")
    args = parser.parse_args(argv)
    if args.smoke:  # what the CPU can do in seconds; the defaults above are the GPU run's
        for name, value in (("steps", 2), ("skip", 1), ("sync_steps", 0), ("workers", 0), ("batch_size", 1),
                            ("timing_samples", 1)):
            if getattr(args, name) == parser.get_default(name):
                setattr(args, name, value)
    if args.steps <= args.skip + args.sync_steps:
        parser.error(f"--steps {args.steps} must exceed --skip {args.skip} + --sync-steps {args.sync_steps}")
    args.out = args.out or str(Path(args.work) / "results")
    return args


def peak_flops(device_name: str, override_tflops: float | None) -> float | None:
    """The card's dense bf16 peak in FLOP/s, or None when unknown."""
    if override_tflops is not None:
        return override_tflops * 1e12
    for name, tflops in BF16_PEAK_TFLOPS:
        if name in device_name:
            return None if tflops is None else tflops * 1e12
    return None


def child_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The children's environment: this checkout first on PYTHONPATH, what was there kept
    (packages installed with ``pip --target`` on a machine whose image lacks them)."""
    environ = dict(os.environ if environ is None else environ)
    kept = environ.get("PYTHONPATH", "")
    environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([kept] if kept else []))
    return environ


# --------------------------------------------------------------------------- results


class Results:
    """results.jsonl in the output folder: one line per variant, written (and synced) the
    moment it is known, so a run cut short keeps every figure measured before."""

    def __init__(self, out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.path = out / "results.jsonl"
        self.records: list[dict[str, Any]] = []

    def write(self, record: dict[str, Any]) -> None:
        self.records.append(record)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def get(self, variant: str) -> dict[str, Any] | None:
        found = [r for r in self.records if r["variant"] == variant and r["ok"]]
        return found[-1] if found else None


def run_variant(results: Results, name: str, measure: Callable[[], dict[str, Any]], deadline: float) -> dict[str, Any]:
    """``measure()`` in its own try: its figures, or its error, as one record written at once."""
    started = time.monotonic()
    try:
        if started >= deadline:
            raise TimeoutError("not started: no time left in --budget-min")
        record = {"variant": name, "ok": True, **measure()}
    except Exception as err:  # recorded, and the next variant runs
        record = {"variant": name, "ok": False, "error": f"{type(err).__name__}: {err}"[:4000],
                  "traceback": traceback.format_exc()[-4000:]}
    record["wall_s"] = time.monotonic() - started
    results.write(record)
    status = "ok" if record["ok"] else f"FAILED: {record['error'].splitlines()[0][:300]}"
    print(f"[bench_gpu_train] {name}: {status} ({record['wall_s']:.0f} s)", flush=True)
    return record


class ChildFailed(RuntimeError):
    """A child command exited non-zero or ran out of time; the message ends with its log's tail."""


def run_child(command: list[str], log: Path, timeout_s: float) -> None:
    """``command`` in its own process group (its loader workers go with it on a timeout), its
    output into ``log``; ChildFailed when it fails or outlives ``timeout_s``."""
    print("+", " ".join(command), flush=True)
    if timeout_s <= 0:
        raise ChildFailed("no time left in --budget-min")
    with open(log, "a") as f:
        f.write("+ " + " ".join(command) + "\n")
        f.flush()
        child = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, env=child_env(), cwd=ROOT,
                                 start_new_session=True)
        try:
            code = child.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
            raise ChildFailed(f"stopped after {timeout_s:.0f} s (--budget-min); {log}: {_tail(log)}") from None
    if code:
        raise ChildFailed(f"exit {code}; {log}: {_tail(log)}")


def _tail(log: Path, lines: int = 6) -> str:
    return " | ".join(line.strip() for line in log.read_text(errors="replace").splitlines()[-lines:])


# --------------------------------------------------------------------------- the variants


def step_figures(metrics_path: Path, skip: int, batch_size: int) -> dict[str, Any]:
    """Median step time, samples/s, peak memory and data-wait share of a run's train rows after
    ``skip``, leaving out the steps that counted syncs; their median sync count, if any."""
    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    train_rows = [r for r in rows if r["kind"] == "train"][skip:]
    steps = [r for r in train_rows if "cuda_syncs" not in r]
    if not steps:
        raise ValueError(f"{metrics_path}: no training steps after the first {skip}")
    step_s = np.array([r["step_s"] for r in steps])
    wait = np.array([r["data_wait_s"] for r in steps])
    peaks = [r["peak_memory_gib"] for r in steps if "peak_memory_gib" in r]  # CUDA only
    figures = {"steps": len(steps), "step_s": float(np.median(step_s)), "samples_per_s": batch_size / float(np.median(step_s)),
               "peak_gib": max(peaks) if peaks else None, "data_wait_share": float(wait.sum() / step_s.sum())}
    syncs = [r["cuda_syncs"] for r in train_rows if "cuda_syncs" in r]
    if syncs:
        figures["cuda_syncs_per_step"] = float(np.median(syncs))
        figures["cuda_syncs_counted"] = syncs
    return figures


def train_variant(cache: Path, run: Path, args: argparse.Namespace, compile_dense: bool, deadline: float) -> dict[str, Any]:
    subprocess.run(["rm", "-rf", str(run)], check=True)
    command = [sys.executable, "-m", "cli", "train", "--cache", str(cache), "--out", str(run),
               "--batch-size", str(args.batch_size), "--effective-batch", str(args.batch_size), "--workers", str(args.workers),
               "--epochs", "1000", "--max-steps", str(args.steps), "--limit-val", "1" if args.smoke else "2", "--checkpoint-every", "1000",
               "--image-weights", "none", "--count-cuda-syncs", str(args.sync_steps)]
    if args.smoke:
        command += ["--preset", "tiny", "--amp", "off", "--device", "cpu", "--input-scale", "0.2", "--limit-train", "4"]
    else:
        command += ["--preset", "full", "--amp", "bf16"]
    if compile_dense:
        command += ["--compile"] + (["--compile-backend", "eager"] if args.smoke else [])
    name = "compile" if compile_dense else "plain"
    try:
        run_child(command, Path(args.out) / f"{name}.log", deadline - time.monotonic())
    except ChildFailed as err:  # the steps logged before a timeout still count
        if "stopped after" not in str(err) or not (run / "metrics.jsonl").exists():
            raise
        try:
            return {**step_figures(run / "metrics.jsonl", args.skip, args.batch_size), "cut_short": str(err)[:500]}
        except ValueError:
            raise err from None
    return step_figures(run / "metrics.jsonl", args.skip, args.batch_size)


def eval_variant(cache: Path, work: Path, args: argparse.Namespace, deadline: float) -> dict[str, Any]:
    """``car1 eval --timing`` on plain's last.pt, or a random-init checkpoint of the same preset."""
    checkpoint = work / "run_plain" / "last.pt"
    if not checkpoint.is_file():
        from car1_model import build_car1, save_checkpoint

        preset_name = "tiny" if args.smoke else "full"
        checkpoint = work / "random_init.pt"
        torch.manual_seed(0)
        save_checkpoint(build_car1(preset_name, image={"weights": "none"}), checkpoint,
                        train_config={"preset": preset_name, "input_scale": 0.2 if args.smoke else 1.0})
    result = work / "eval.json"
    command = [sys.executable, "-m", "cli", "eval", "--cache", str(cache / "val.zarr"), "--checkpoint", str(checkpoint),
               "--out", str(result), "--limit", "1" if args.smoke else "8", "--workers", "0" if args.smoke else "2",
               "--timing", "--timing-samples", str(args.timing_samples), "--timing-warmup", "0" if args.smoke else "10"]
    if args.smoke:
        command += ["--device", "cpu"]
    run_child(command, Path(args.out) / "eval.log", deadline - time.monotonic())
    return {"checkpoint": str(checkpoint), **json.loads(result.read_text())["timing"]}


def synthetic_device_batch(batch_size: int, image: tuple[int, int], device: torch.device) -> dict:
    from car1_model.network.synthetic import synthetic_batch

    batch = synthetic_batch(batch_size, image, [RADAR_POINTS] * batch_size, seed=1)
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def count_step_flops(preset: str, batch_size: int, image: tuple[int, int], device: torch.device,
                     amp: bool) -> dict[str, Any]:
    """FLOPs of one training forward + backward of ``preset`` on ``device`` (in this process)."""
    from torch.utils.flop_counter import FlopCounterMode

    from car1_model import build_car1, car1_loss

    torch.manual_seed(0)
    model = build_car1(preset, image={"weights": "none"}).to(device).train()
    batch = synthetic_device_batch(batch_size, image, device)
    counter = FlopCounterMode(display=False)
    with counter:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(batch)
        car1_loss(out, batch, model.cfg.loss)["total"].backward()
    del model, batch, out
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.empty_cache()  # the next child gets the memory back
    return {"flops_per_step": float(counter.get_total_flops()), "preset": preset, "batch_size": batch_size,
            "image": list(image)}


def prepare_store(work: Path, args: argparse.Namespace, deadline: float) -> dict[str, Any]:
    """``car1 synth`` + ``car1 prepare`` into WORK (reused when complete)."""
    car1 = [sys.executable, "-m", "cli"]
    world, cache = work / "world", work / "cache"
    jobs = str(min(16, os.cpu_count() or 1))
    scenes, samples = ("2", "3") if args.smoke else ("4", "20")
    log = Path(args.out) / "store.log"
    if not (world / "car1_synth_complete.json").exists():
        run_child([*car1, "synth", "--out", str(world), "--scenes", scenes, "--samples", samples, "--val-scenes", "1",
                   "--workers", jobs, "--overwrite"], log, deadline - time.monotonic())
    if not (cache / "val.zarr").exists():
        run_child([*car1, "prepare", "--dataroot", str(world), "--version", "v1.0-trainval", "--split", "train,val",
                   "--out", str(cache), "--workers", jobs], log, deadline - time.monotonic())
    return {"cache": str(cache)}


# --------------------------------------------------------------------------- the summary


def _fmt(value: Any, spec: str, suffix: str = "") -> str:
    return "" if value is None else f"{value:{spec}}{suffix}"


def summary_table(results: Results, peak: float | None) -> str:
    """One table of every variant: figures, or what failed."""
    flops = (results.get("flops") or {}).get("flops_per_step")
    lines = ["| variant | status | step time (median, s) | samples/s | peak memory after warm-up (GiB) | time waiting "
             "for data | model FLOP utilisation | CUDA syncs per step | eval ms/sample (FPS) |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for record in results.records:
        name = record["variant"]
        if not record["ok"]:
            error = record["error"].splitlines()[0].replace("|", "/")[:200]
            lines.append(f"| {name} | **failed**: {error} | | | | | | | |")
            continue
        status = "cut short: partial" if record.get("cut_short") else "ok"
        step_s = record.get("step_s")
        mfu = f"{100 * flops / step_s / peak:.1f} %" if (step_s and flops and peak) else ("n/a" if step_s else "")
        eval_cell = (f"{record['ms_per_sample']:.1f} ({record['fps']:.1f})" if "ms_per_sample" in record else "")
        if name == "flops":
            status = f"ok: {record['flops_per_step'] / 1e12:.3g} TFLOP per step (batch {record['batch_size']})"
        lines.append(f"| {name} | {status} | {_fmt(step_s, '.3f')} | {_fmt(record.get('samples_per_s'), '.2f')} | "
                     f"{_fmt(record.get('peak_gib'), '.1f')} | {_fmt(record.get('data_wait_share'), '.1%')} | "
                     f"{mfu} | {_fmt(record.get('cuda_syncs_per_step'), '.0f')} | {eval_cell} |")
    return "\n".join(lines)


def report(card: str, machine: str, args: argparse.Namespace, results: Results, peak: float | None,
           minutes: float) -> str:
    preset_text = "tiny (input scale 0.2, CPU)" if args.smoke else "full, bf16"
    lines = [
        "## `full` preset training on one GPU (bench/bench_gpu_train.py)",
        "",
        (f"{card}; {machine}; torch {torch.__version__}, numpy {np.__version__}. "
         + ("**Smoke mode (tiny preset on the CPU, a few steps): checks the script, not the real figures.** "
            if args.smoke else "")
         + f"`car1 train` {preset_text}, batch {args.batch_size}, {args.workers} loader workers, random init; figures "
         f"over steps {args.skip + 1}..{args.steps - args.sync_steps} of {args.steps} (the last {args.sync_steps} count "
         "CUDA's syncs with set_sync_debug_mode('warn')); peak memory per step after warm-up; model FLOP utilisation = "
         "FLOPs per step (FlopCounterMode: matmul/conv/attention only) / median step time / the card's dense bf16 peak"
         + (f" ({peak / 1e12:.0f} TFLOP/s)." if peak else " (unknown here: n/a).")
         + f" Whole run: {minutes:.1f} min; per-variant records: results.jsonl."),
        "",
        summary_table(results, peak),
    ]
    if not args.smoke:
        lines += ["", "Forward time per sample in the literature (RTX 4090, batch 1): Simple-BEV 57.6 ms, GaussianCaR "
                  "75.6 ms, BEVCar 245.6 ms."]
    return "\n".join(lines)


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    from bench.report import machine_line, write_section
    from car1_model.training.evaluate import device_name

    if args.record:  # the GPU machine's docs/ stay there; its summary.md comes back
        markdown = (Path(args.record) / "summary.md").read_text()
        if "Smoke mode" in markdown:
            raise SystemExit(f"{args.record}/summary.md is a smoke run's: not the GPU figures")
        write_section("gpu_train", markdown)
        return markdown

    if not args.smoke and not torch.cuda.is_available():
        raise SystemExit("bench_gpu_train: no CUDA device here; run it on a GPU machine (or --smoke on the CPU)")
    started = time.monotonic()
    deadline = started + 60 * args.budget_min
    work, out = Path(args.work), Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    results = Results(out)
    device = torch.device("cpu" if args.smoke else "cuda")
    wanted = args.only or list(VARIANTS)
    cache = Path(args.cache) if args.cache else None
    if cache is None and any(v != "flops" for v in wanted):
        store = run_variant(results, "store", lambda: prepare_store(work, args, deadline), deadline)
        cache = Path(store["cache"]) if store["ok"] else None

    def needs_store() -> Path:
        if cache is None:
            raise RuntimeError("no store: see the store record")
        return cache

    measures = {
        "plain": lambda: train_variant(needs_store(), work / "run_plain", args, False, deadline),
        "eval": lambda: eval_variant(needs_store(), work, args, deadline),
        "flops": lambda: count_step_flops("tiny" if args.smoke else "full", args.batch_size,
                                          SMOKE_IMAGE if args.smoke else FULL_IMAGE, device, amp=not args.smoke),
        "compile": lambda: train_variant(needs_store(), work / "run_compile", args, True, deadline),
    }
    for name in VARIANTS:
        if name in wanted:
            run_variant(results, name, measures[name], deadline)
    card = device_name(device)
    markdown = report(card, machine_line(), args, results, peak_flops(card, args.peak_tflops),
                      (time.monotonic() - started) / 60)
    (out / "summary.md").write_text(markdown + "\n")
    print(markdown)
    if not args.smoke or args.write:
        write_section("gpu_train", markdown)
    return markdown


if __name__ == "__main__":
    main()
