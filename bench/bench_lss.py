"""LSS splat: car1's depth-chunked ``index_add_`` against the naive materialised outer product,
forward + backward, at the full-size shapes of one sample (6 cameras, 40 x 100 stride-8
features of 320 x 800 images, 118 depth bins, 80 context channels).

    python -m bench.bench_lss            # full size, each variant in its own process (~2 GB peak for naive)
    python -m bench.bench_lss --smoke    # small shapes in this process: checks the script (seconds)

Each variant gets the same inputs: softmaxed random depth logits (D, P), random context (P, C)
and the cells of the synthetic nuScenes-like rig (``LSSTransform.cells``, about half the
frustum points inside the grid). Naive: ``probs[:, :, None] * context[None]`` held whole (the
0.9 GB tensor), one ``index_add_``. car1: ``lss.splat`` with ``chunk`` depth bins at a time.
Time: median of --repeats forward and backward passes (backward of sum(out * upstream)). Peak
memory: the process's peak RSS (``ru_maxrss``) during one forward + backward minus its RSS just
before, in a fresh process per variant (full mode); in smoke mode all variants share this
process, so only the first is meaningful. Agreement: output and gradients of every variant
against naive's (float32, relative max error). Writes section ``lss`` of docs/benchmarks.md
(full mode, or --write).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from bench.report import machine_line, write_section

ROOT = Path(__file__).resolve().parents[1]
FULL = {"cameras": 6, "image": (320, 800), "bins": 118, "channels": 80}
SMOKE = {"cameras": 6, "image": (64, 160), "bins": 118, "channels": 16}
VARIANTS = ("naive", "chunk 1", "chunk 4", "chunk 16")
MIB = 2**20


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def inputs(shape: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """(logits (D, P), context (P, C), cells (D, P), n_cells) of one sample."""
    from car1_model.network.config import ViewTransformConfig
    from car1_model.network.lss import LSSTransform
    from car1_model.network.synthetic import synthetic_batch

    h, w = shape["image"]
    batch = synthetic_batch(1, (h, w), 0)
    cfg = ViewTransformConfig(out_channels=shape["channels"])
    assert cfg.depth_bins == shape["bins"]
    module = LSSTransform(8, cfg)
    cells = module.cells(batch["intrinsics"], batch["image_transform"], batch["cam_to_ref"], (h, w), (h // 8, w // 8))
    gen = torch.Generator().manual_seed(0)
    p = cells.shape[1]
    logits = torch.randn(shape["bins"], p, generator=gen)
    context = torch.randn(p, shape["channels"], generator=gen)
    return logits, context, cells, module.grid.size**2


def run_variant(variant: str, logits, context, cells, n_cells: int):
    from car1_model.network.lss import splat

    probs = logits.softmax(0).requires_grad_()
    ctx = context.clone().requires_grad_()
    if variant == "naive":
        outer = probs[:, :, None] * ctx[None]  # (D, P, C) held whole
        total = ctx.new_zeros((n_cells + 1, ctx.shape[1]))
        total.index_add_(0, cells.reshape(-1), outer.reshape(-1, ctx.shape[1]))
        del outer
        out = total[:n_cells]
    else:
        out = splat(probs, ctx, cells, n_cells, chunk=int(variant.split()[1]))
    return probs, ctx, out


def measure(variant: str, shape: dict, repeats: int, save: str | None = None) -> dict:
    torch.manual_seed(0)
    logits, context, cells, n_cells = inputs(shape)
    upstream = torch.randn(n_cells, shape["channels"], generator=torch.Generator().manual_seed(1))
    forward, backward = [], []
    before = rss_bytes()
    peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    for _ in range(repeats):
        t0 = time.perf_counter()
        probs, ctx, out = run_variant(variant, logits, context, cells, n_cells)
        t1 = time.perf_counter()
        (out * upstream).sum().backward()
        t2 = time.perf_counter()
        forward.append(t1 - t0)
        backward.append(t2 - t1)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if save:
        torch.save({"out": out.detach(), "probs_grad": probs.grad, "context_grad": ctx.grad}, save)
    return {"variant": variant, "forward_s": statistics.median(forward), "backward_s": statistics.median(backward),
            "peak_extra_bytes": peak - before, "peak_before_bytes": peak_before, "rss_before_bytes": before,
            "points": int(cells.numel()), "kept_share": float((cells < n_cells).float().mean())}


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def report(rows: list[dict], errors: dict[str, float], shape: dict, threads: int, smoke: bool) -> str:
    naive = next(r for r in rows if r["variant"] == "naive")
    d, c = shape["bins"], shape["channels"]
    outer_mib = naive["points"] * c * 4 / MIB
    h, w = shape["image"]
    lines = [
        "## LSS splat: depth-chunked index_add vs the materialised outer product",
        "",
        f"{machine_line()}, torch {torch.__version__}, {threads} thread(s). `python -m bench.bench_lss`"
        + (" --smoke (small shapes, one process: memory figures not comparable)." if smoke else "."),
        "",
        f"One sample: {shape['cameras']} cameras, {h // 8} x {w // 8} features ({h} x {w} images), {d} depth bins, "
        f"{c} context channels: {naive['points']:,} frustum points, {100 * naive['kept_share']:.0f} % inside the grid "
        f"(synthetic rig); the outer product is {outer_mib:.0f} MiB in float32. Forward and backward (of sum(out * g)) "
        "are medians; peak memory is the peak RSS over one forward + backward minus the RSS before, each variant in its "
        "own process. Error: max |variant - naive| / max |naive| over the output and both gradients (float32).",
        "",
        "| variant | forward (s) | backward (s) | time vs naive | peak extra memory (MiB) | memory vs naive | error vs naive |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    naive_time = naive["forward_s"] + naive["backward_s"]
    for r in rows:
        t = r["forward_s"] + r["backward_s"]
        lines.append(
            f"| {r['variant']} | {r['forward_s']:.3f} | {r['backward_s']:.3f} | {t / naive_time:.2f}x | "
            f"{r['peak_extra_bytes'] / MIB:.0f} | {r['peak_extra_bytes'] / max(naive['peak_extra_bytes'], 1):.2f}x | "
            f"{errors.get(r['variant'], 0.0):.1e} |"
        )
    from car1_model.network.lss import SPLAT_CHUNK_ELEMENTS, depth_chunk

    lines += ["", f"car1's lifting splats `lss.depth_chunk` = {depth_chunk(naive['points'] // d, c)} depth bin(s) at a time "
              f"at these shapes (as many as keep the products within {SPLAT_CHUNK_ELEMENTS:,} values)."]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--smoke", action="store_true", help="small shapes, this process: the script's own check")
    parser.add_argument("--write", action="store_true", help="smoke mode: write the section too (full mode always does)")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # internal: one variant, JSON to stdout
    parser.add_argument("--save", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> str:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    shape = SMOKE if args.smoke else FULL
    if args.child:
        print(json.dumps(measure(args.child, shape, args.repeats, args.save)))
        return ""
    rows, results = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for variant in VARIANTS:
            save = str(Path(tmp) / f"{variant.replace(' ', '_')}.pt")
            if args.smoke:
                rows.append(measure(variant, shape, args.repeats, save))
            else:
                cmd = [sys.executable, "-m", "bench.bench_lss", "--child", variant, "--save", save,
                       "--repeats", str(args.repeats), "--threads", str(args.threads)]
                out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
                rows.append(json.loads(out.strip().splitlines()[-1]))
            results[variant] = torch.load(save)
    errors = {v: max(relative_error(results[v][k], results["naive"][k]) for k in results["naive"]) for v in VARIANTS}
    markdown = report(rows, errors, shape, args.threads, args.smoke)
    print(markdown)
    if not args.smoke or args.write:
        write_section("lss", markdown)
    return markdown


if __name__ == "__main__":
    main()
