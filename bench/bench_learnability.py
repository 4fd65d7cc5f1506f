"""Learnability: the tiny preset trained on a synthetic world's train scenes, evaluated on its
held-out val scenes, in fusion, camera-only and radar-only modes, against trivial predictors
(all background; the mean-occupancy map of the training set thresholded at its best value).

    .venv/bin/python -m bench.bench_learnability [--scenes 6 --samples 16 --epochs 8 --parallel 2]

Camera-only well above the trivial predictors is the end-to-end proof that the camera
geometry (intrinsics, A·K, cam_to_ref, lifting, labels) is right. Writes its section of
docs/benchmarks.md and a PNG of the validation curves.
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

from bench.report import machine_line, write_section

ROOT = Path(__file__).resolve().parents[1]


def trivial_baselines(train_store: Path, val_store: Path) -> dict[str, float]:
    """IoU (visible-vehicle protocol) of all-background and of the training mean-occupancy map."""
    from car1_data.training.augment import labels_from_visibility_map
    from car1_data.store.layout import open_store
    from car1_model.training.metrics import trivial_iou

    def targets(path: Path):
        store = open_store(path)
        valid_rows = np.flatnonzero(store["sample/valid"][:])
        vis = store["bev/visibility_200"][:][valid_rows]
        pairs = [labels_from_visibility_map(v) for v in vis]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    train_t, _ = targets(train_store)
    val_t, val_v = targets(val_store)
    occupancy = train_t.mean(axis=0)
    best = max(trivial_iou(val_t, val_v, occupancy >= q) for q in np.linspace(0.02, 0.9, 45))
    return {"all background": trivial_iou(val_t, val_v, np.zeros_like(occupancy)),
            "mean occupancy (best threshold, chosen on val)": best}


def geometry_probe(cache: Path, input_scale: float, steps: int = 300) -> dict[str, float]:
    """Val IoU of a 3-layer conv on *raw image colours* lifted into BEV by the model's own
    lifting with the loader's matrices (A, K, cam_to_ref): right geometry, and the same with
    each image lifted through another camera's extrinsics. No learned image features: what it
    finds, the geometry put there."""
    import torch

    from car1_data.conventions import GRID_256
    from car1_model.network.geometry import ref_to_pixel_matrices, voxel_centres
    from car1_model.network.image_backbone import normalise_images
    from car1_model.training.train import build_loader
    from car1_model.network.view_transform import lift_to_voxels

    z_bins = 8
    voxels = voxel_centres(GRID_256, (-3.0, 5.0), z_bins)

    def lifted(split: str, wrong: bool):
        loader = build_loader(cache / f"{split}.zarr", augment=False, batch_size=1, shuffle=False, drop_last=False,
                              workers=0, seed=0, radar_filter="devkit", input_scale=input_scale)
        xs, ys, vs = [], [], []
        for batch in loader:
            images = normalise_images(batch["images"][0])
            colours = torch.nn.functional.avg_pool2d(images, 4).unsqueeze(0)
            cam_to_ref = batch["cam_to_ref"][:, [1, 2, 3, 4, 5, 0]] if wrong else batch["cam_to_ref"]
            ref_to_cam, pixel = ref_to_pixel_matrices(batch["intrinsics"], batch["image_transform"], cam_to_ref)
            volume = lift_to_voxels(colours, voxels, ref_to_cam, pixel, tuple(images.shape[-2:]), (1.0, 60.0))
            xs.append(volume.view(3 * z_bins, GRID_256.size, GRID_256.size))
            ys.append(batch["target_256"][0])
            vs.append(batch["valid_256"][0])
        return torch.stack(xs), torch.stack(ys), torch.stack(vs)

    out = {}
    for wrong in (False, True):
        torch.manual_seed(0)
        x_train, y_train, v_train = lifted("train", wrong)
        x_val, y_val, v_val = lifted("val", wrong)
        net = torch.nn.Sequential(torch.nn.Conv2d(3 * z_bins, 32, 3, padding=1), torch.nn.ReLU(),
                                  torch.nn.Conv2d(32, 32, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(32, 1, 3, padding=1))
        optimizer = torch.optim.Adam(net.parameters(), 3e-3)
        for _ in range(steps):
            pick = torch.randint(0, len(x_train), (8,))
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                net(x_train[pick]), y_train[pick], reduction="none", pos_weight=torch.tensor(5.0))
            optimizer.zero_grad()
            (loss * v_train[pick]).mean().backward()
            optimizer.step()
        with torch.no_grad():
            pred, target, valid = torch.sigmoid(net(x_val)) > 0.5, y_val > 0.5, v_val > 0.5
            union = float(((pred | target) & valid).sum())
            iou = 100.0 * float((pred & target & valid).sum()) / union if union else float("nan")
        out["geometry probe: lifted raw colours, " + ("extrinsics of the wrong cameras" if wrong else "right geometry")] = iou
    return out


def synth_and_prepare(work: Path, args, car1: list[str], env: dict, prepare_options: tuple[str, ...] = ()) -> Path:
    """The learnability world (``car1 synth``, kept when already there) and its train and val
    stores (images at 0.3): the cache folder."""
    world = work / "world"
    if not (world / "car1_synth_complete.json").exists():
        subprocess.run([*car1, "synth", "--out", str(world), "--scenes", str(args.scenes), "--samples", str(args.samples),
                        "--val-scenes", str(args.val_scenes), "--overwrite"], check=True, env=env)
    cache = work / "cache"
    subprocess.run([*car1, "prepare", "--dataroot", str(world), "--version", "v1.0-trainval", "--split", "train,val",
                    "--out", str(cache), "--image-scale", "0.3", *prepare_options], check=True, env=env)
    return cache


def train_modes(work: Path, cache: Path, modes: list[str], args, car1: list[str], env: dict,
                train_options: tuple[str, ...] = ()) -> None:
    """``car1 train`` of the tiny preset in each mode (run-<mode> under ``work``, logs beside),
    ``args.parallel`` at a time, the learnability settings plus ``train_options``."""
    pending, running = list(modes), []
    while pending or running:
        while pending and len(running) < args.parallel:
            mode = pending.pop(0)
            run = work / f"run-{mode}"
            subprocess.run(["rm", "-rf", str(run)], check=True)
            command = [*car1, "train", "--cache", str(cache), "--out", str(run), "--preset", "tiny", "--mode", mode,
                       "--epochs", str(args.epochs), "--batch-size", "2", "--effective-batch", str(args.effective_batch),
                       "--lr", str(args.lr), "--workers", "1", "--input-scale", str(args.input_scale),
                       "--labels", "exact", *train_options]
            log = open(work / f"train-{mode}.log", "w")
            running.append((mode, subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)))
        time.sleep(2)
        for mode, process in list(running):
            if process.poll() is not None:
                running.remove((mode, process))
                if process.returncode != 0:
                    raise SystemExit(f"training {mode} failed: see {work / f'train-{mode}.log'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--work", default="/tmp/car1-learnability")
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--val-scenes", type=int, default=2)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--effective-batch", type=int, default=4)
    parser.add_argument("--input-scale", type=float, default=0.4)
    parser.add_argument("--parallel", type=int, default=2, help="modes trained at once (one core each)")
    parser.add_argument("--modes", default="fusion,camera,radar")
    parser.add_argument("--skip-train", action="store_true", help="evaluate the run-<mode> folders already there")
    args = parser.parse_args()
    work = Path(args.work)
    car1 = [sys.executable, "-m", "cli"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    cache = synth_and_prepare(work, args, car1, env)
    t_data = time.perf_counter() - started

    modes = [m for m in args.modes.split(",") if m]
    if not args.skip_train:  # the trivial baselines are on the stored (exact) maps: --labels exact
        train_modes(work, cache, modes, args, car1, env)
    timing = work / "train-minutes.json"  # kept for --skip-train reports
    if not args.skip_train:
        timing.write_text(json.dumps({"minutes": (time.perf_counter() - started - t_data) / 60, "parallel": args.parallel}))
    trained = json.loads(timing.read_text()) if timing.exists() else None
    results: dict[str, dict] = {}
    for mode in modes:
        out = work / f"eval-{mode}.json"
        subprocess.run([*car1, "eval", "--cache", str(cache / "val.zarr"), "--checkpoint", str(work / f"run-{mode}" / "best.pt"),
                        "--out", str(out), "--workers", "1"], check=True, env=env)
        results[mode] = json.loads(out.read_text())
    dropped: dict[str, dict] = {}
    if "fusion" in modes:  # sensor failure: the fusion model with one sensor dropped
        for drop in ("camera", "radar"):
            out = work / f"eval-fusion-drop-{drop}.json"
            subprocess.run([*car1, "eval", "--cache", str(cache / "val.zarr"), "--checkpoint",
                            str(work / "run-fusion" / "best.pt"), "--out", str(out), "--workers", "1", "--drop", drop],
                           check=True, env=env)
            dropped[drop] = json.loads(out.read_text())
    trivial = trivial_baselines(cache / "train.zarr", cache / "val.zarr")
    best_trivial = max(trivial.values())
    probe = geometry_probe(cache, args.input_scale)

    def settings(mode: str) -> str:
        c = json.loads((work / f"run-{mode}" / "config.json").read_text())
        flips = c.get("bev_flip", True)  # a run from before --bev-flip trained with flips
        return f"{c['epochs']} epochs, lr {c['lr']:g}, eff. batch {c['effective_batch']}, BEV flips {'on' if flips else 'off'}"

    rows = [f"| tiny, {mode} ({settings(mode)}) | {r['iou']['vehicle']:.1f} | {r['iou']['vehicle_all']:.1f} | "
            f"{r['iou'].get('vehicle@0-20m', float('nan')):.1f} | {r['iou']['vehicle'] / max(best_trivial, 1e-9):.1f}x |"
            for mode, r in results.items()]
    rows += [f"| tiny, fusion model evaluated with --drop {drop} | {r['iou']['vehicle']:.1f} | {r['iou']['vehicle_all']:.1f} | "
             f"{r['iou'].get('vehicle@0-20m', float('nan')):.1f} | {r['iou']['vehicle'] / max(best_trivial, 1e-9):.1f}x |"
             for drop, r in dropped.items()]
    rows += [f"| {name} | {value:.1f} | | | {value / max(best_trivial, 1e-9):.1f}x |" for name, value in probe.items()]
    rows += [f"| trivial: {name} | {value:.1f} | | | |" for name, value in trivial.items()]
    val_samples = results[modes[0]]["samples"]
    table = (
        "## Learnability on a synthetic world (tiny preset)\n\n"
        f"`bench/bench_learnability.py`: `car1 synth` {args.scenes} scenes x {args.samples} samples "
        f"({args.val_scenes} scenes held out as val, {val_samples} val samples), prepared with 7 radar sweeps; "
        f"tiny preset trained with `car1 train` (settings per row, from each run's config.json), input scale "
        f"{args.input_scale} ({int(320 * args.input_scale)}x{int(800 * args.input_scale)} crops), CPU, no pretrained weights. "
        f"Data {t_data / 60:.1f} min" + (f", training {trained['minutes']:.1f} min ({trained['parallel']} modes at once, one thread each)" if trained else "") + ". "
        f"{machine_line()}.\n\n"
        "| model | vehicle IoU (vis >= 2) | all vehicles | 0-20 m | vs best trivial |\n| --- | --- | --- | --- | --- |\n"
        + "\n".join(rows)
        + "\n\nIoU summed over the val split, threshold 0.5, batch size 1. The mean-occupancy threshold is chosen on val "
        "(an optimistic baseline). The geometry probe lifts the network-input images themselves (ImageNet-normalised "
        "colours, 4x4 average-pooled) with the model's `lift_to_voxels` and the loader's A, K and cam_to_ref into the "
        "256 grid x 8 height bins, then fits a 3-layer 3x3 conv for 300 Adam steps on the train scenes (BCE, "
        "pos_weight 5) and is scored on the val scenes at the 256 grid; the second row lifts each image through "
        "another camera's extrinsics. Curves: each run's `curves.png` under the work folder."
    )
    print(table)
    write_section("learnability", table)


if __name__ == "__main__":
    main()
