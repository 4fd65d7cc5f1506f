"""``car1 train`` and ``car1 eval``."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import typer

from cli.app import app
from cli.common import AGAIN, input_errors_exit_2, write_failure


@app.command("train", context_settings={"allow_extra_args": False})
@input_errors_exit_2
def train_command(
    cache: Path = typer.Option(..., "--cache", help="Folder with <train-split>.zarr and <val-split>.zarr from car1 prepare."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints, metrics.jsonl, curves.png."),
    preset: str = typer.Option("full", "--preset", help="Model preset: full (the CaR1 authors' network), tiny (the same blocks, small), full_v1 or tiny_v1 (car1's previous network)."),
    mode: str = typer.Option("fusion", "--mode", help="fusion, camera or radar."),
    task: str = typer.Option("vehicle", "--task", help="vehicle (vehicle segmentation, as before this option), map (the six map layers of BEVFusion's benchmark: a map head and aux map head) or multitask (both; the losses added). A map task needs a store with the map layers (car1 prepare --map on). best.pt: by val vehicle IoU (vehicle, multitask) or map mIoU@0.5 (map)."),
    map_labels: str = typer.Option(None, "--map-labels", help="Map tasks: the map layers' protocol, bevfusion (default for a new run: the devkit's get_map_mask, every published map mIoU's) or exact (cell centres in the polygons, within 0.5 m of a divider); docs/conventions.md. A resumed run keeps its own."),
    map_loss: str = typer.Option(None, "--map-loss", help="Map tasks: bce (default for a new run: the CaR1 authors' per-class BCE averaged) or focal (BEVFusion's per-class sigmoid focal loss, gamma 2, no alpha, summed over the classes); either + 0.4 x the aux map head's. A resumed run keeps its own."),
    image_weights: str = typer.Option("auto", "--image-weights", help="Image backbone weights: auto (full: timm's ImageNet efficientvit_l2.r384_in1k from the Hugging Face cache, downloaded when online; tiny: random init, as no pretrained tiny backbone exists), none (random init), timm or timm:TAG (timm's pretrained weights), or a local weight file."),
    epochs: int = typer.Option(40, "--epochs", help="Epochs."),
    batch_size: int = typer.Option(2, "--batch-size", help="Samples per process per micro-batch."),
    effective_batch: int = typer.Option(32, "--effective-batch", help="batch-size x processes x gradient accumulation."),
    lr: float = typer.Option(3e-4, "--lr", help="Peak learning rate (AdamW, one-cycle cosine)."),
    weight_decay: float = typer.Option(0.01, "--weight-decay", help="AdamW weight decay."),
    warmup_epochs: float = typer.Option(1.0, "--warmup-epochs", help="Linear warm-up length in epochs."),
    grad_clip: float = typer.Option(1.0, "--grad-clip", help="Gradient norm clip."),
    workers: int = typer.Option(4, "--workers", help="DataLoader workers per process."),
    seed: int = typer.Option(0, "--seed", help="Seed of model init, shuffling and augmentation."),
    train_split: str = typer.Option("train", "--train-split", help="Store name of the training split."),
    val_split: str = typer.Option("val", "--val-split", help="Store name of the validation split."),
    radar_filter: str = typer.Option("devkit", "--radar-filter", help="devkit (the devkit's default keep-lists, as CaR1) or none."),
    labels: str = typer.Option(None, "--labels", help="Label protocol of the training targets and of the loss's ignored cells: bevradar (default for a new run: the CaR1 authors' labels, to reproduce their run), simplebev (SimpleBEV / BEVCar's) or exact (cells whose centre lies in a box); docs/conventions.md defines them. A resumed run keeps its own (a run folder from before this option: exact)."),
    modality_dropout: float = typer.Option(0.0, "--modality-dropout", help="Fusion: per training sample, the probability P that one modality is dropped, camera or radar with equal chance, as car1 eval --drop drops it (default 0: the authors' recipe). Drawn from the sample order, so a resumed run stays exact; part of the run identity."),
    sweep_dropout: float = typer.Option(0.0, "--sweep-dropout", help="Per training sample, the chance P that every radar keeps only its newest k sweeps, k uniform in 1..the store's sweeps: a model for samples with less radar history (a scene's first key frame has 1 sweep). 0: the CaR1 authors' recipe."),
    bev_flip: bool = typer.Option(None, "--bev-flip/--no-bev-flip", help="BEV flips of x and of y, each with probability 0.5 (car1's augmentation before issue 27). Default for a new run: none, as the CaR1 authors' GlobalRotScaleTrans (rotation, scale, translation only). A resumed run keeps its own (a run folder from before this option: flips on)."),
    resume: str = typer.Option("auto", "--resume", help="auto: continue the run in --out exactly where its last.pt stopped when it is this run (same settings), else start one; never: refuse a folder with a run; require: refuse a folder without one."),
    checkpoint_every: float = typer.Option(30.0, "--checkpoint-every", help="Minutes between last.pt saves inside an epoch (also saved at each epoch end); 0: after every optimiser step."),
    max_bad_steps: int = typer.Option(20, "--max-bad-steps", help="Optimiser steps with a non-finite loss or gradient are skipped; stop after this many in a row."),
    max_steps: int = typer.Option(None, "--max-steps", help="Stop after this many optimiser steps."),
    limit_train: int = typer.Option(None, "--limit-train", help="Use only the first N training samples."),
    limit_val: int = typer.Option(None, "--limit-val", help="Use only the first N validation samples."),
    input_scale: float = typer.Option(1.0, "--input-scale", help="Network input size relative to CaR1's 320x800 crops (the CPU demo uses 0.4)."),
    loader: str = typer.Option("process", "--loader", help="Loader workers: process (DataLoader worker processes) or thread (threads of the training process: no inter-process copies, faster on few cores)."),
    image_warp: str = typer.Option("auto", "--image-warp", help="Where images are resized/cropped/rotated: auto (the GPU on CUDA, else the loader), cpu or device."),
    amp: str = typer.Option("auto", "--amp", help="auto (bf16 on CUDA), bf16 or off."),
    compile_bev: bool = typer.Option(False, "--compile/--no-compile", help="torch.compile the dense BEV blocks (radar neck, fusion, U-Net, heads): faster steps on a GPU after a compile of minutes; off by default."),
    compile_backend: str = typer.Option("inductor", "--compile-backend", help="torch.compile backend for --compile: inductor (fast kernels), or aot_eager / eager (no code generation: checks, tests)."),
    count_cuda_syncs: int = typer.Option(0, "--count-cuda-syncs", help="CUDA: the last N optimiser steps count the host synchronisations CUDA reports (sync debug mode 'warn'), written as cuda_syncs in metrics.jsonl; such steps run slower."),
    sync_bn: str = typer.Option("bev", "--sync-bn", help="BatchNorm statistics over every rank's samples (several processes): bev (the BEV side after the lifting: 2 samples per GPU), all (also the image backbone, 12 images per GPU), none (per rank). PTv3's point norms always stay per rank."),
    device: str = typer.Option("auto", "--device", help="auto, cuda or cpu."),
    collective_timeout: float = typer.Option(15.0, "--collective-timeout", help="Minutes a rank waits in a collective for a peer before failing."),
    nproc_per_node: int = typer.Option(1, "--nproc-per-node", help="Processes (GPUs) on this node: >1 launches torchrun itself."),
    max_restarts: int = typer.Option(0, "--max-restarts", help="torchrun restarts of all ranks after a worker failure; each restart resumes from last.pt."),
    nnodes: int = typer.Option(1, "--nnodes", help="Nodes; run the same command on each (with --rdzv-endpoint)."),
    rdzv_endpoint: str = typer.Option(None, "--rdzv-endpoint", help="HOST:PORT of the c10d rendezvous for several nodes (any node's address)."),
    rdzv_id: str = typer.Option(None, "--rdzv-id", help="Rendezvous id shared by the nodes of one job (default: from --out)."),
) -> None:
    """Train CaR1 (DDP under torchrun; bf16 on CUDA; BEV-side BatchNorm synchronised). A crashed or pre-empted
    run continues from its last checkpoint when the same command runs again."""
    from cli.common import fail

    for name, value, allowed in (("--mode", mode, ("fusion", "camera", "radar")), ("--task", task, ("vehicle", "map", "multitask")),
                                 ("--map-labels", map_labels or "bevfusion", ("bevfusion", "exact")),
                                 ("--map-loss", map_loss or "bce", ("bce", "focal")), ("--preset", preset, ("full", "tiny", "full_v1", "tiny_v1")),
                                 ("--amp", amp, ("auto", "bf16", "off")), ("--resume", resume, ("auto", "never", "require")),
                                 ("--image-warp", image_warp, ("auto", "cpu", "device")), ("--loader", loader, ("process", "thread")),
                                 ("--radar-filter", radar_filter, ("devkit", "none")), ("--sync-bn", sync_bn, ("bev", "all", "none"))):
        if value not in allowed:
            raise fail(f"{name} {value}: choose one of {', '.join(allowed)}")
    launcher = torchrun_command(sys.argv[1:], nproc_per_node, max_restarts, nnodes, rdzv_endpoint, rdzv_id, out)
    if launcher is not None and "LOCAL_RANK" not in os.environ:
        # restarted workers must not reuse the previous attempt's store addresses (pytorch#135712:
        # with the agent's store shared, gloo restarts hang or are refused)
        env = {"TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1", **os.environ}
        raise typer.Exit(subprocess.call(launcher, env=env))
    from car1_model.training.train import NonFiniteTrainingError, TrainConfig, train

    config = TrainConfig(
        cache=str(cache), out=str(out), preset=preset, mode=mode, task=task, map_labels=map_labels, map_loss=map_loss, image_weights=image_weights, epochs=epochs,
        batch_size=batch_size, effective_batch=effective_batch, lr=lr, weight_decay=weight_decay,
        warmup_epochs=warmup_epochs, grad_clip=grad_clip, workers=workers, seed=seed, train_split=train_split,
        val_split=val_split, radar_filter=radar_filter, label_protocol=labels, modality_dropout=modality_dropout, sweep_dropout=sweep_dropout, bev_flip=bev_flip, resume=resume, max_steps=max_steps, limit_train=limit_train,
        limit_val=limit_val, input_scale=input_scale, image_warp=image_warp, loader=loader, amp=amp, compile=compile_bev, compile_backend=compile_backend, count_cuda_syncs=count_cuda_syncs, sync_bn=sync_bn, device=device,
        checkpoint_every=checkpoint_every, max_bad_steps=max_bad_steps, collective_timeout=collective_timeout)
    try:
        result = train(config)
    except NonFiniteTrainingError as err:
        print(f"car1: error: {err}", file=sys.stderr)
        raise typer.Exit(code=1) from None
    except OSError as err:  # a full disk at a checkpoint, metrics row or plot: what was saved before is whole
        last = out / "last.pt"
        err.filename = err.filename or str(out)  # a metrics row's append names no file
        again = f"{AGAIN}: it continues from {last} (kept whole)" if last.is_file() else AGAIN
        failure = write_failure(err, again)
        if failure is None:
            raise
        raise failure from None
    if int(os.environ.get("RANK", "0")) == 0:
        best = "vehicle IoU" if result["best_by"] == "vehicle" else f"map {result['best_by']}"
        print(f"done: {result['step']} steps, best val {best} {result['best_iou']:.2f}, run folder {result['out']}")


LAUNCHER_OPTIONS = ("--nproc-per-node", "--max-restarts", "--nnodes", "--rdzv-endpoint", "--rdzv-id")


def torchrun_command(args: list[str], nproc_per_node: int, max_restarts: int, nnodes: int, rdzv_endpoint: str | None,
                     rdzv_id: str | None, out: Path) -> list[str] | None:
    """The torchrun command that runs ``car1 train`` (``args`` less the launcher options) on
    this node, or None when one plain process will do. One node: --standalone; several: a
    c10d rendezvous at ``rdzv_endpoint``, which assigns the ranks."""
    from cli.common import fail

    if nproc_per_node < 1 or nnodes < 1 or max_restarts < 0:
        raise fail("--nproc-per-node and --nnodes must be at least 1, --max-restarts at least 0")
    if nproc_per_node == 1 and nnodes == 1 and max_restarts == 0:
        return None
    for name in LAUNCHER_OPTIONS:
        args = _without_option(args, name)
    command = [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={nproc_per_node}",
               f"--max-restarts={max_restarts}"]
    if nnodes == 1 and rdzv_endpoint is None:
        command.append("--standalone")
    else:
        if rdzv_endpoint is None:
            raise fail(f"--nnodes {nnodes}: several nodes need --rdzv-endpoint HOST:PORT (the same on every node)")
        job = rdzv_id or "car1-" + hashlib.sha256(str(out.resolve()).encode()).hexdigest()[:12]
        command += [f"--nnodes={nnodes}", "--rdzv-backend=c10d", f"--rdzv-endpoint={rdzv_endpoint}", f"--rdzv-id={job}"]
    return [*command, "-m", "cli", *args]


def _without_option(args: list[str], name: str) -> list[str]:
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
            continue
        if a == name:
            skip = True
            continue
        if a.startswith(name + "="):
            continue
        out.append(a)
    return out


@app.command("eval")
@input_errors_exit_2
def eval_command(
    cache: Path = typer.Option(..., "--cache", help="A prepared store, e.g. CACHE/val.zarr."),
    checkpoint: Path = typer.Option(..., "--checkpoint", help="A checkpoint from car1 train (best.pt or last.pt)."),
    drop: str = typer.Option(None, "--drop", help="Sensor failure: camera or radar (the model runs on the other one)."),
    preset: str = typer.Option(None, "--preset", help="Refuse a checkpoint of another preset."),
    out: Path = typer.Option(None, "--out", help="Write results JSON here (default: next to the checkpoint)."),
    gallery: Path = typer.Option(None, "--gallery", help="PNG gallery of predictions vs ground truth (default: next to the JSON)."),
    workers: int = typer.Option(2, "--workers", help="DataLoader workers."),
    limit: int = typer.Option(None, "--limit", help="Evaluate only the first N samples."),
    device: str = typer.Option("auto", "--device", help="auto, cuda or cpu."),
    timing: bool = typer.Option(False, "--timing", help="Also time the forward as the field reports FPS: ms per sample, batch 1, inputs on the device, after warm-up (synchronised on CUDA)."),
    timing_samples: int = typer.Option(50, "--timing-samples", help="Timed forwards for --timing (cycling through the first samples)."),
    timing_warmup: int = typer.Option(10, "--timing-warmup", help="Untimed forwards before --timing measures."),
    labels: str = typer.Option(None, "--labels", help="Label protocol of the headline IoU, its distance bands and conditions: exact, simplebev or bevradar (default: the run's own; exact for a checkpoint from before car1 train --labels). Every protocol is reported whatever this is."),
    corruptions: str = typer.Option(None, "--corruptions", help="Also score the model under sensor corruptions: all, or comma-separated names among camera_crash, frame_lost, motion_blur, low_light (RoboBEV's), radar_points_missing, radar_spurious_points, radar_point_shift, radar_velocity_noise, radar_lost (after RobuRCDet), camera, radar (the modality dropped); JSON robustness[NAME][SEVERITY], mRR; docs/robustness.md."),
    severities: str = typer.Option("1,2,3", "--severities", help="Severities of --corruptions, among 1,2,3."),
    radar_sweeps: int = typer.Option(None, "--radar-sweeps", help="Evaluate on each radar's newest K sweeps only (K at most the store's --radar-sweeps): what the model does with less radar history. Every eval also reports IoU by the history each sample has (1, 2-6, 7 sweeps)."),
    skip_scene_start: int = typer.Option(0, "--skip-scene-start", help="Leave out the first N samples of every scene; 2 evaluates the samples the CaR1 authors' loader evaluates (docs/reproduce.md)."),
    map_labels: str = typer.Option(None, "--map-labels", help="A checkpoint with map heads (car1 train --task map or multitask): the map layers' protocol to score against, bevfusion or exact (default: the run's own --map-labels)."),
) -> None:
    """Vehicle IoU (summed over the split, threshold 0.5, batch size 1) under every label protocol, by
    distance, condition and radar history, and at thresholds 0.40 / 0.45 / 0.50; --timing: forward ms per sample and FPS.
    A checkpoint with map heads: map IoU per class at 0.35..0.65, mIoU@0.5 and mIoU@max (each class at its best
    threshold chosen on this split: BEVFusion's headline), by distance band, and a gallery of the layers."""
    from car1_data.files import check_writable
    from car1_data.training.corruptions import parse_corruptions, parse_severities
    from car1_model.training.evaluate import evaluate, format_table, save_results
    from car1_model.training.robustness import format_robustness

    suite = parse_corruptions(corruptions) if corruptions else ()
    levels = parse_severities(severities)

    suffix = (f"_drop-{drop}" if drop else ("_robustness" if suite else "")) + (f"_sweeps-{radar_sweeps}" if radar_sweeps is not None else "")
    out = out or checkpoint.parent / f"eval_{cache.stem}{suffix}.json"
    gallery = gallery or out.with_suffix(".png")
    for folder in {out.parent, gallery.parent}:  # a read-only folder: one line now, not after the evaluation
        check_writable(folder)
    results = evaluate(checkpoint, cache, drop=drop, workers=workers, limit=limit, device=device,
                       expect_preset=preset, gallery=gallery, timing=timing, timing_samples=timing_samples,
                       timing_warmup=timing_warmup, label_protocol=labels, skip_scene_start=skip_scene_start,
                       corruptions=suite, severities=levels, radar_sweeps=radar_sweeps, map_labels=map_labels)
    save_results(results, out)
    print(format_table(results))
    if suite:
        print(format_robustness(results))
    print(f"results: {out}\ngallery: {results.get('gallery')}"
          + (f"\nmap gallery: {results['map_gallery']}" if "map_gallery" in results else ""))
