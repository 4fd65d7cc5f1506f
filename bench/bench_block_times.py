"""Where a training step's time goes, block by block, on the CPU (one thread, best of N).

    python -m bench.bench_block_times            # writes section block_times of docs/benchmarks.md
    python -m bench.bench_block_times --smoke    # checks the script (seconds, small shapes)

1. ``tiny`` against ``tiny_v1`` (the previous network at its tiny widths): one training step
   (forward + loss + backward) of batch 2 at the learnability bench's and demo's shapes (6 x 128 x 320
   images, ~1,000 radar points per sample), then every block alone, forward + backward, on the
   inputs that step gave it.
2. The ``full`` preset's blocks alone in fp32 and under CPU bf16 autocast, batch 1: the LSS lifting,
   fpa and PTv3 at their full-size shapes, the backbone on one of the six 320 x 800 images, and the
   dense BEV blocks at full widths on a ``--crop`` x ``--crop`` piece of the 256 grid (their cost is
   proportional to the cells, so x (256 / crop)² for the whole grid).
"""
from __future__ import annotations

import argparse
import time
from typing import Any, Callable

import torch

from bench.report import machine_line, publish

TINY_BLOCKS = ("camera.backbone", "camera.deformable", "camera.view", "radar.ptv3", "radar.neck", "fusion", "decoder",
               "head", "aux_head")


def _tensors(x: Any) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, (list, tuple)):
        return [t for e in x for t in _tensors(e)]
    return []


def _fresh(x: Any) -> Any:
    """The inputs again, as new leaves (floating tensors requiring grad)."""
    if isinstance(x, torch.Tensor):
        return x.detach().requires_grad_(x.is_floating_point())
    if isinstance(x, (list, tuple)):
        return type(x)(_fresh(e) for e in x)
    return x


def forward_backward(module: torch.nn.Module, make_args: Callable[[], tuple], reps: int, bf16: bool = False) -> tuple[float, float]:
    """Best (forward s, backward s) of ``reps`` runs of module(*args), backward of the sum of its outputs."""
    best_f = best_b = float("inf")
    for _ in range(reps):
        args = make_args()
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = module(*args)
        t1 = time.perf_counter()
        sum(o.float().sum() for o in _tensors(out) if o.requires_grad).backward()
        t2 = time.perf_counter()
        best_f, best_b = min(best_f, t1 - t0), min(best_b, t2 - t1)
    return best_f, best_b


def tiny_step(preset: str, image: tuple[int, int], points: int, reps: int) -> dict[str, Any]:
    from car1_model import build_car1, car1_loss
    from car1_model.network.synthetic import synthetic_batch

    torch.manual_seed(0)
    model = build_car1(preset).train()
    batch = synthetic_batch(2, image, points, seed=0)
    modules = dict(model.named_modules())
    inputs: dict[str, Any] = {}
    hooks = [modules[n].register_forward_hook(lambda _m, a, _o, n=n: inputs.__setitem__(n, _fresh(a))) for n in TINY_BLOCKS]

    def step() -> None:
        car1_loss(model(batch), batch, model.cfg.loss)["total"].backward()

    step()
    for hook in hooks:
        hook.remove()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    blocks = {n: forward_backward(modules[n], lambda n=n: _fresh(inputs[n]), reps) for n in TINY_BLOCKS}
    return {"step": min(times), "blocks": blocks}


def full_blocks(crop: int, reps: int, smoke: bool) -> dict[str, tuple[tuple[float, float], tuple[float, float]]]:
    """label -> ((fp32 fwd, bwd), (bf16 fwd, bwd))."""
    from car1_model import build_car1
    from car1_model.network.config import preset
    from car1_model.network.deformable_attention import build_deformable
    from car1_model.network.fusion import build_fusion
    from car1_model.network.heads import LogitHead
    from car1_model.network.lss import LSSTransform
    from car1_model.network.radar_bev import build_radar_neck
    from car1_model.network.synthetic import synthetic_batch
    from car1_model.network.unet import build_decoder

    name = "tiny" if smoke else "full"
    cfg = preset(name)
    h, w = (64, 160) if smoke else (320, 800)
    c_img, c_view, c_ptv3, c_fused = cfg.image.fpn_channels, cfg.view.out_channels, cfg.ptv3.out_channels, cfg.fusion.channels
    rand = lambda *shape: (lambda: (torch.randn(*shape, requires_grad=True),))  # noqa: E731
    cams = synthetic_batch(1, (h, w), 2000 if not smoke else 100, seed=0)
    camera_model = build_car1(name, mode="camera")
    radar = build_car1(name, mode="radar").radar

    class PointBev(torch.nn.Module):  # PTv3 + the scatter, without the neck
        def __init__(self) -> None:
            super().__init__()
            self.radar = radar

        def forward(self, *args):
            return self.radar.point_bev(*args)

    cases = {
        "backbone + neck (1 image)": (camera_model.camera.backbone, rand(1, 3, h, w)),
        "fpa (6 images, 2 levels)": (build_deformable(c_img, cfg.deformable, levels=2),
                                     lambda: ([torch.randn(6, c_img, h // 8, w // 8, requires_grad=True),
                                               torch.randn(6, c_img, h // 16, w // 16, requires_grad=True)],)),
        "LSS lifting (6 images)": (LSSTransform(c_img, cfg.view),
                                   lambda: (torch.randn(6, c_img, h // 8, w // 8, requires_grad=True), cams["intrinsics"],
                                            cams["image_transform"], cams["cam_to_ref"], (h, w))),
        f"PTv3 + scatter ({cams['radar_points'].shape[0]} points)": (
            PointBev(), lambda: (cams["radar_points"], cams["radar_features"].clone().requires_grad_(), cams["radar_offsets"])),
        f"radar neck, {crop}x{crop} cells": (build_radar_neck(c_ptv3, cfg.radar_bev), rand(1, c_ptv3, crop, crop)),
        f"gated fusion, {crop}x{crop} cells": (build_fusion(c_view, cfg.radar_bev.out_channels, cfg.fusion),
                                               lambda: (torch.randn(1, c_view, crop, crop, requires_grad=True),
                                                        torch.randn(1, cfg.radar_bev.out_channels, crop, crop, requires_grad=True))),
        f"U-Net, {crop}x{crop} cells": (build_decoder(c_fused, cfg.unet), rand(1, c_fused, crop, crop)),
        f"head convs, {crop}x{crop} cells": (LogitHead(cfg.unet.out_channels, cfg.head.channels, 0.02, cfg.head.convs),
                                             rand(1, cfg.unet.out_channels, crop, crop)),
    }
    out = {}
    for label, (module, make_args) in cases.items():
        module.train()
        out[label] = (forward_backward(module, make_args, reps), forward_backward(module, make_args, reps, bf16=True))
        print(label, out[label], flush=True)
    return out


def report(tiny: dict[str, dict], full: dict, args: argparse.Namespace) -> str:
    from car1_model.network.layers import cpu_has_bf16_units

    ms = lambda s: f"{1000 * s:.0f}"  # noqa: E731
    names = list(tiny)
    lines = [
        "## Where a training step's time goes, block by block (bench/bench_block_times.py)",
        "",
        f"`python -m bench.bench_block_times`. {machine_line()}; torch {torch.__version__}, one thread, best of {args.reps}; "
        f"full blocks one run each; CPU bf16 units: {'yes' if cpu_has_bf16_units() else 'no'}." + (" **Smoke mode: not the real figures.**" if args.smoke else ""),
        "",
        f"Training step (forward + loss + backward), batch 2, 6 x {args.image[0]} x {args.image[1]} images, "
        f"{args.points} radar points per sample, fp32; then each block alone (forward + backward, ms) on the inputs the step gave it:",
        "",
        "| block | " + " | ".join(f"{n} fwd | {n} bwd" for n in names) + " |",
        "| --- |" + " ---: | ---: |" * len(names),
    ]
    for block in TINY_BLOCKS:
        lines.append(f"| {block} | " + " | ".join(f"{ms(tiny[n]['blocks'][block][0])} | {ms(tiny[n]['blocks'][block][1])}" for n in names) + " |")
    lines.append("| **whole step (s)** | " + " | ".join(f"**{tiny[n]['step']:.2f}** | " for n in names) + " |")
    lines += ["", f"`{'tiny' if args.smoke else 'full'}` blocks alone, batch 1, forward + backward (s), fp32 and under "
              f"`torch.autocast('cpu', dtype=torch.bfloat16)`; the dense BEV blocks on {args.crop} x {args.crop} of the "
              f"256 x 256 cells (x {(256 // args.crop) ** 2} for the whole grid), the backbone on one of the six images:", "",
              "| block | fp32 fwd | fp32 bwd | bf16 fwd | bf16 bwd | bf16 / fp32 |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, ((f32f, f32b), (bff, bfb)) in full.items():
        lines.append(f"| {label} | {f32f:.2f} | {f32b:.2f} | {bff:.2f} | {bfb:.2f} | {(bff + bfb) / (f32f + f32b):.1f}x |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--points", type=int, default=1000, help="radar points per sample in the tiny step")
    parser.add_argument("--crop", type=int, default=32, help="cells per side of the full-width dense BEV blocks' input")
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.image = (64, 160) if args.smoke else (128, 320)
    if args.smoke:
        args.reps, args.points, args.crop = 1, 100, 16
    tiny = {name: tiny_step(name, args.image, args.points, args.reps) for name in ("tiny", "tiny_v1")}
    full = full_blocks(args.crop, 1, args.smoke)  # one run each: a bf16 block can take minutes
    return publish("block_times", report(tiny, full, args), write=not args.no_write)


if __name__ == "__main__":
    main()
