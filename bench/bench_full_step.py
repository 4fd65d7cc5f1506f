"""The `full` preset really executed: one forward + backward + AdamW step on the CPU, fp32 and bf16.

    python -m bench.bench_full_step            # both precisions, writes docs/benchmarks.md
    python -m bench.bench_full_step --smoke    # tiny preset, small images: checks the script (seconds)

Each precision runs in a fresh subprocess (so each has its own peak resident memory, read from
``os.wait4``'s rusage of that child): build `full` (random init, as ``--image-weights none``),
one synthetic sample of 6 x 320 x 800 images and ~2,000 radar points, then forward + loss,
backward and an AdamW step, each timed. During the forward, saved-tensor hooks attribute every
tensor autograd keeps for the backward to the block that saved it (each storage counted once,
parameters left out): the activation memory per block. With the parameter, gradient and AdamW
state bytes this gives a memory model, projected to batch 2 on a GPU in bf16 (section
``full_step`` of docs/benchmarks.md).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FULL_IMAGE = (320, 800)
RADAR_POINTS = 2000
SMOKE_IMAGE = (64, 160)
SMOKE_POINTS = 200


def block_modules(model) -> list[tuple[str, object]]:
    """(label, module) of each block whose saved activations are counted apart."""
    blocks = []
    if model.camera is not None:
        blocks += [("image backbone (timm)", model.camera.backbone.backbone), ("neck", model.camera.backbone.fpn),
                   ("deformable attention", model.camera.deformable), ("view transform", model.camera.view)]
    if model.radar is not None:
        blocks += [("PTv3", model.radar.ptv3), ("radar neck", model.radar.neck)]
    blocks += [("fusion", model.fusion), ("Attention U-Net", model.decoder), ("head (200 grid)", model.head),
               ("aux head", model.aux_head)]
    return blocks


OTHER = "other (normalisation, scatter, loss)"


class SavedActivations:
    """Bytes autograd saves for the backward, by the block whose forward saved them."""

    def __init__(self, model, blocks: list[tuple[str, object]]) -> None:
        import torch

        self.bytes: dict[str, int] = {}
        self._stack: list[str] = []
        self._seen: set[int] = set()
        self._params = {p.untyped_storage().data_ptr() for p in model.parameters()}
        self._handles = []
        for label, module in blocks:
            self._handles.append(module.register_forward_pre_hook(lambda _m, _a, label=label: self._enter(label)))
            self._handles.append(module.register_forward_hook(lambda _m, _a, _o: self._leave()))
        self._saved_hooks = torch.autograd.graph.saved_tensors_hooks(self._pack, lambda t: t)

    def _enter(self, label: str) -> None:  # hooks return None: anything else would replace the module's input/output
        self._stack.append(label)

    def _leave(self) -> None:
        self._stack.pop()

    def _pack(self, tensor):
        storage = tensor.untyped_storage()
        key = storage.data_ptr()
        if key not in self._params and key not in self._seen and tensor.device.type != "meta":
            self._seen.add(key)
            label = self._stack[-1] if self._stack else OTHER
            self.bytes[label] = self.bytes.get(label, 0) + storage.nbytes()
        return tensor

    def __enter__(self):
        self._saved_hooks.__enter__()
        return self

    def __exit__(self, *exc):
        self._saved_hooks.__exit__(*exc)
        for handle in self._handles:
            handle.remove()


def max_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def run_step(precision: str, smoke: bool) -> dict:
    """One step of `full` (``smoke``: tiny) in this process; the figures as a dict."""
    import torch

    from car1_model import build_car1, car1_loss, count_parameters
    from car1_model.network.layers import cpu_has_bf16_units
    from car1_model.network.synthetic import synthetic_batch

    preset, image, points = ("tiny", SMOKE_IMAGE, SMOKE_POINTS) if smoke else ("full", FULL_IMAGE, RADAR_POINTS)
    torch.manual_seed(0)
    model = build_car1(preset, image={"weights": "none"}).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    batch = synthetic_batch(1, image, points, seed=0)
    rss_model = max_rss_bytes()
    amp = precision == "bf16"
    t0 = time.perf_counter()
    with SavedActivations(model, block_modules(model)) as saved:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            out = model(batch)
        loss = car1_loss(out, batch, model.cfg.loss)["total"]
    t1 = time.perf_counter()
    loss.backward()
    t2 = time.perf_counter()
    optimizer.step()
    t3 = time.perf_counter()
    n_params = count_parameters(model)
    state_bytes = sum(t.numel() * t.element_size() for s in optimizer.state.values() for t in s.values()
                      if torch.is_tensor(t) and t.dim() > 0)
    return {"precision": precision, "preset": preset, "image": list(image), "radar_points": points,
            "loss": float(loss.detach()), "finite": bool(torch.isfinite(loss.detach())), "threads": torch.get_num_threads(),
            "forward_s": t1 - t0, "backward_s": t2 - t1, "optimizer_s": t3 - t2,
            "parameters": n_params, "parameter_bytes": sum(p.numel() * p.element_size() for p in model.parameters()),
            "grad_bytes": sum(p.grad.numel() * p.grad.element_size() for p in model.parameters() if p.grad is not None),
            "adamw_state_bytes": state_bytes, "activation_bytes": saved.bytes, "rss_after_build_bytes": rss_model,
            "load_average": os.getloadavg()[1], "torch": torch.__version__, "cpu_bf16_units": cpu_has_bf16_units()}


def run_child(precision: str, smoke: bool) -> dict:
    """``run_step`` in a fresh interpreter; adds that child's peak resident memory."""
    with tempfile.TemporaryDirectory() as tmp:
        result = Path(tmp) / "result.json"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        command = [sys.executable, "-m", "bench.bench_full_step", "--child", precision, "--result", str(result)]
        proc = subprocess.Popen(command + (["--smoke"] if smoke else []), env=env, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise SystemExit(f"bench_full_step: the {precision} child failed (exit {proc.returncode})")
        data = json.loads(result.read_text())
    data["peak_rss_bytes"] = usage.ru_maxrss * 1024
    return data


GIB = 2**30


def gpu_projection(bf16: dict, batch: int = 2) -> dict[str, float]:
    """GiB on a GPU at ``batch`` samples, bf16 autocast: fp32 weights, grads and AdamW moments,
    autocast's bf16 weight copies, and the measured bf16 activations (batch 1) times ``batch``."""
    activations = sum(bf16["activation_bytes"].values())
    parts = {"parameters (fp32)": bf16["parameter_bytes"], "gradients (fp32)": bf16["parameter_bytes"],
             "AdamW moments (fp32)": bf16["adamw_state_bytes"], "bf16 weight copies (autocast cache)": bf16["parameter_bytes"] / 2,
             f"activations x {batch}": activations * batch}
    return {k: v / GIB for k, v in parts.items()}


def report(results: list[dict], smoke: bool) -> str:
    from bench.report import machine_line

    first = results[0]
    h, w = first["image"]
    lines = [
        "## The `full` preset, really executed on the CPU (bench/bench_full_step.py)",
        "",
        "`python -m bench.bench_full_step`. "
        f"{machine_line()}; torch {first['torch']}, {first['threads']} intra-op threads. The load average below says how "
        "busy the cores were; the step is the first (cold) one and is timed with the saved-tensor hooks that count "
        "activations on, so its times are an upper bound. " + ("**Smoke mode (tiny preset): not the real figures.** " if smoke else "")
        + f"One training step of `{first['preset']}` ({first['parameters'] / 1e6:.2f} M parameters, random init as "
        f"`--image-weights none`) on one synthetic sample: 6 x {h} x {w} images, {first['radar_points']} radar points; "
        "forward + loss, backward, AdamW step. Each precision ran in its own process; peak memory is that process's "
        "peak resident set (model build included)."
        + ("" if first.get("cpu_bf16_units", True) else
           " This CPU has no bf16 units (AVX512-BF16 / AMX): under bf16 autocast car1's convolutions run their bf16 "
           "arithmetic (bf16-rounded inputs, weights and results, float32 sums) through float32 kernels "
           "(`car1_model.network.layers.Conv2d`), since this torch's own bf16 convolution falls back to a scalar GEMM "
           "50-150x slower than fp32 there; linear layers and attention run torch's bf16 kernels."),
        "",
        "| precision | forward (s) | backward (s) | AdamW step (s) | step (s) | peak RSS (GiB) | RSS after build (GiB) | loss finite |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in results:
        step = r["forward_s"] + r["backward_s"] + r["optimizer_s"]
        lines.append(f"| {r['precision']} | {r['forward_s']:.1f} | {r['backward_s']:.1f} | {r['optimizer_s']:.2f} | {step:.1f} | "
                     f"{r['peak_rss_bytes'] / GIB:.1f} | {r['rss_after_build_bytes'] / GIB:.1f} | {r['finite']} |")
    loads = [f"{r['precision']} {r['load_average']:.1f}" for r in results if "load_average" in r]
    if loads:
        lines += ["", f"Load average (5 min) on the {os.cpu_count()} cores at the end of each step: {', '.join(loads)}."]
    labels = [label for label, _ in sorted(first["activation_bytes"].items(), key=lambda kv: -kv[1])]
    lines += ["", "Activations saved for the backward, per block, one sample (MiB; each storage counted once, parameters "
              "excluded; bf16 as CPU autocast casts them):", "",
              "| block | " + " | ".join(r["precision"] for r in results) + " |",
              "| --- |" + " ---: |" * len(results)]
    for label in labels:
        lines.append(f"| {label} | " + " | ".join(f"{r['activation_bytes'].get(label, 0) / 2**20:.0f}" for r in results) + " |")
    lines.append("| **total** | " + " | ".join(f"**{sum(r['activation_bytes'].values()) / 2**20:.0f}**" for r in results) + " |")
    bf16 = next((r for r in results if r["precision"] == "bf16"), None)
    if bf16 is not None:
        parts = gpu_projection(bf16)
        lines += ["", "Memory model projected to batch 2 on one GPU in bf16 (a lower bound: it leaves out the allocator's "
                  "fragmentation, cuDNN workspaces and the temporaries of the backward, and CUDA autocast keeps a few ops "
                  "in fp32 that CPU autocast runs in bf16 and vice versa):", "",
                  "| part | GiB |", "| --- | ---: |"]
        lines += [f"| {k} | {v:.2f} |" for k, v in parts.items()]
        lines.append(f"| **total** | **{sum(parts.values()):.1f}** |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--precision", default="fp32,bf16", help="comma-separated: fp32, bf16")
    parser.add_argument("--smoke", action="store_true", help="tiny preset at small images (checks the script)")
    parser.add_argument("--no-write", action="store_true", help="print the section, do not write docs/benchmarks.md")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        Path(args.result).write_text(json.dumps(run_step(args.child, args.smoke)))
        return ""
    results = []
    for precision in args.precision.split(","):
        if precision not in ("fp32", "bf16"):
            raise SystemExit(f"--precision {precision}: choose fp32 or bf16")
        results.append(run_child(precision, args.smoke))
        print(json.dumps(results[-1]), flush=True)
    from bench.report import publish

    return publish("full_step", report(results, args.smoke), write=not args.no_write)


if __name__ == "__main__":
    main()
