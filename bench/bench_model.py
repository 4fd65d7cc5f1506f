"""CaR1 network benchmark: parameters and forward GFLOPs of `full` per block, CPU step time of
`tiny`, and (where CUDA is available) a bf16 forward/backward of `full` at batch 1 and 2.

Run: ``python -m bench.bench_model`` (``--skip-cpu-step`` for the counts only). Results go into
the "model" section of docs/benchmarks.md through bench.report.write_section.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.report import machine_line, write_section
from car1_model import build_car1, car1_loss, count_parameters
from car1_model.training.profiling import meta_model, split_forward
from car1_model.network.synthetic import synthetic_batch

FULL_IMAGE = (320, 800)  # CaR1's network input (bottom crop of the resized 1600x900 image)
RADAR_POINTS = 2000  # about 5 radars x 7 sweeps after the devkit filter
TINY_IMAGE = (128, 352)


def block_parameters(model) -> list[tuple[str, int]]:
    rows = []
    if model.camera is not None:
        rows += [
            ("image backbone (timm)", count_parameters(model.camera.backbone.backbone)),
            ("neck", count_parameters(model.camera.backbone.fpn)),
            ("deformable attention", count_parameters(model.camera.deformable)),
            ("view transform", count_parameters(model.camera.view)),
        ]
    if model.radar is not None:
        rows += [("PTv3", count_parameters(model.radar.ptv3)), ("radar neck", count_parameters(model.radar.neck))]
    rows += [
        ("fusion", count_parameters(model.fusion)),
        ("Attention U-Net", count_parameters(model.decoder)),
        ("head (200 grid)", count_parameters(model.head)),
        ("aux head", count_parameters(model.aux_head)),
    ]
    return rows


# FlopCounterMode names the modules by class (the stages are called as methods).
CAMERA_FLOP_BLOCKS = [
    ("image backbone (timm)", "CameraBranch.backbone.backbone"),
    ("neck", "CameraBranch.backbone.fpn"),
    ("deformable attention", "CameraBranch.deformable"),
    ("view transform", "CameraBranch.view"),
]
BEV_FLOP_LABELS = ("radar neck", "fusion", "Attention U-Net", "heads (main + aux)")


def flop_blocks(model) -> list[tuple[str, str]]:
    """(label, FlopCounterMode key) per block; both heads are one class when the aux head is at
    the 200 grid, so they are counted together."""
    heads = [("heads (main + aux)", type(model.head).__name__)]
    if type(model.aux_head) is not type(model.head):
        heads.append(("heads (main + aux)", type(model.aux_head).__name__))
    return CAMERA_FLOP_BLOCKS + [("PTv3", "PointTransformerV3"), ("radar neck", type(model.radar.neck).__name__),
                                 ("fusion", type(model.fusion).__name__), ("Attention U-Net", type(model.decoder).__name__)] + heads


def full_flops(model) -> tuple[dict[str, float], float]:
    """GFLOPs per block of one forward sample (dense parts on the meta device, PTv3 real)."""
    batch = synthetic_batch(1, FULL_IMAGE, RADAR_POINTS, seed=0)
    counter = FlopCounterMode(display=False, depth=3)
    with counter:
        split_forward(model, meta_model(model), batch)
    counts = counter.get_flop_counts()
    per_block: dict[str, float] = {}
    for label, key in flop_blocks(model):
        per_block[label] = per_block.get(label, 0.0) + sum(counts.get(key, {}).values()) / 1e9
    return per_block, counter.get_total_flops() / 1e9


def cpu_step_times(batch_size: int, steps: int = 3) -> tuple[float, float]:
    """Median seconds of a tiny train step (forward, loss, backward, AdamW) and of an eval forward."""
    torch.manual_seed(0)
    model = build_car1("tiny").train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    batch = synthetic_batch(batch_size, TINY_IMAGE, RADAR_POINTS, seed=1)
    times = []
    for step in range(steps + 1):
        t0 = time.perf_counter()
        loss = car1_loss(model(batch), batch)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step:  # the first step warms up oneDNN and the allocator
            times.append(time.perf_counter() - t0)
    model.eval()
    fwd = []
    with torch.no_grad():
        for _ in range(steps):
            t0 = time.perf_counter()
            model(batch)
            fwd.append(time.perf_counter() - t0)
    return statistics.median(times), statistics.median(fwd)


def gpu_full_bf16(batch_size: int, steps: int = 5) -> dict[str, float]:
    device = torch.device("cuda")
    torch.manual_seed(0)
    model = build_car1("full").to(device).train()
    batch = synthetic_batch(batch_size, FULL_IMAGE, [RADAR_POINTS] * batch_size, seed=1)
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    torch.cuda.reset_peak_memory_stats()
    times = []
    for step in range(steps + 2):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = model(batch)
        loss = car1_loss(out, batch)["total"]
        loss.backward()
        model.zero_grad(set_to_none=True)
        torch.cuda.synchronize()
        if step >= 2:
            times.append(time.perf_counter() - t0)
    seconds = statistics.median(times)
    return {"step_s": seconds, "samples_per_s": batch_size / seconds, "peak_gib": torch.cuda.max_memory_allocated() / 2**30}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-cpu-step", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads on CPU (default 1: see below)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    full = build_car1("full").eval()
    tiny = build_car1("tiny")
    params = block_parameters(full)
    tiny_params = dict(block_parameters(tiny))
    flops, total_flops = full_flops(full)

    lines = [
        "## Model (bench/bench_model.py)",
        "",
        f"Machine: {machine_line()}; torch {torch.__version__}.",
        "",
        f"Parameters per block and forward GFLOPs of `full` for one sample ({FULL_IMAGE[0]}x{FULL_IMAGE[1]} images x 6, "
        f"{RADAR_POINTS} radar points), counted by torch.utils.flop_counter (matmul/conv/attention; grid_sample, "
        "scatter and elementwise ops are not counted). `tiny` parameters for comparison.",
        "",
        "| block | full params (M) | full GFLOPs / sample | tiny params (M) |",
        "| --- | ---: | ---: | ---: |",
    ]
    for label, n in params:
        lines.append(f"| {label} | {n / 1e6:.2f} | {flops.get(label, 0.0):.1f} | {tiny_params.get(label, 0) / 1e6:.3f} |")
    lines.append(f"| **total** | **{count_parameters(full) / 1e6:.2f}** | **{total_flops:.1f}** | **{count_parameters(tiny) / 1e6:.3f}** |")
    bev = sum(flops[k] for k in BEV_FLOP_LABELS)
    lines += ["", f"The 256x256 BEV part (radar neck, fusion, U-Net, heads) is {100 * bev / total_flops:.0f} % of the forward FLOPs."]

    if not args.skip_cpu_step:
        lines += [
            "",
            f"CPU step time of `tiny` ({TINY_IMAGE[0]}x{TINY_IMAGE[1]} images x 6, {RADAR_POINTS} radar points per sample; "
            f"median of 3 after one warm-up; train step = forward + loss + backward + AdamW; torch threads: {args.threads}). "
            "The two cores are shared with other work: with 2 intra-op threads under that contention the same forward "
            "was 10-20x slower, so the default is 1 thread. Treat these as rough.",
            "",
            "| batch | train step (s) | eval forward (s) |",
            "| ---: | ---: | ---: |",
        ]
        for bs in (1, 2):
            step, fwd = cpu_step_times(bs)
            lines.append(f"| {bs} | {step:.2f} | {fwd:.2f} |")

    lines.append("")
    if torch.cuda.is_available():
        lines += [
            f"GPU ({torch.cuda.get_device_name()}): `full`, bf16 autocast, forward + backward, {FULL_IMAGE[0]}x{FULL_IMAGE[1]}.",
            "",
            "| batch | step (s) | samples/s | peak memory (GiB) |",
            "| ---: | ---: | ---: | ---: |",
        ]
        for bs in (1, 2):
            r = gpu_full_bf16(bs)
            lines.append(f"| {bs} | {r['step_s']:.3f} | {r['samples_per_s']:.2f} | {r['peak_gib']:.1f} |")
    else:
        lines.append("GPU: no CUDA device in this run, so the bf16 forward/backward of `full` was not measured.")
    markdown = "\n".join(lines)
    print(markdown)
    write_section("model", markdown)


if __name__ == "__main__":
    main()
