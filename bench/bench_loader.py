"""The training loader (car1_data.training.loader) against a devkit on-the-fly loader and the JPEG bound.

    .venv/bin/python -m bench.bench_loader [--samples 24] [--batch-size 2] [--rss-epochs 6]

Side by side in one run, on the same samples and the same augmentation draws (each sample's
generator from car1's dataset), on two stores: the first ``--samples`` of nuscenes-real's
v1.0-mini val (1 radar sweep: the slice has no sweep files) and of a synthetic world with 7
sweeps per radar (as CaR1 trains), both prepared under the temp dir:

1. car1's loader, train augmentations: decoded stored images with the warp left to the GPU
   (what car1 train does on CUDA), warped uint8 images (what it does on a CPU), warped float32
   normalised images; 0 / 1 / 2 workers (best of 3 epochs after a warm-up);
2. a devkit on-the-fly loader making the same sample from the raw dataroot the way
   SimpleBEV- / bevradar-style projects do: PIL decode of the 1600x900 JPEG, resize, crop,
   flip, rotate; ``RadarPointCloud.from_file_multisweep`` per radar; ``get_boxes`` moved to
   the ego frame; labels rasterised (0 and 2 workers);
3. the bound: decoding the sample's 6 stored JPEGs alone (bytes already in memory, one core),
   with car1's decoder and with cv2.imdecode.

Also worker RSS after each of ``--rss-epochs`` epochs (2 persistent workers). Writes its
section of docs/benchmarks.md; timings come from this machine only.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from bench.report import machine_line, write_section
from car1_data.training.augment import (
    bev_transform,
    check_bev_transform,
    image_pixel_transform,
    sample_bev_augmentation,
    sample_image_augmentation,
    transform_footprints,
    transform_radar,
    bev_labels,
)
from car1_data.conventions import (
    CAMERA_ORDER,
    GRID_200,
    GRID_256,
    IMAGENET_MEAN,
    IMAGENET_STD,
    RADAR_ORDER,
    REF_CHANNEL,
    transform_from_record,
)
from car1_data.training.dataset import Car1Dataset
from car1_data.training.loader import collate, make_loader, worker_init

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the devkit loader


class DevkitOnTheFlyDataset(torch.utils.data.Dataset):
    """The same sample as car1's (same augmentation draws) from the raw dataroot via the devkit."""

    def __init__(self, nusc, reference: Car1Dataset, epoch: int, sweeps: int = 1):
        self.nusc = nusc
        self.reference = reference
        self.epoch = epoch
        self.sweeps = sweeps

    def __len__(self) -> int:
        return len(self.reference)

    def __getitem__(self, index: int) -> dict:
        from nuscenes.utils.data_classes import RadarPointCloud
        from PIL import Image
        from pyquaternion import Quaternion

        nusc, ref = self.nusc, self.reference
        rng = ref.rng(index, self.epoch)  # the very draws car1's dataset makes for this sample
        M = check_bev_transform(bev_transform(sample_bev_augmentation(rng, ref.bev_aug)))
        params = [sample_image_augmentation(rng, ref.image_aug) for _ in CAMERA_ORDER]
        sample = nusc.get("sample", ref.token(index))
        lidar = nusc.get("sample_data", sample["data"][REF_CHANNEL])
        ego_pose = nusc.get("ego_pose", lidar["ego_pose_token"])
        lidar_to_ego = transform_from_record(nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"]))
        fw, fh = ref.image_aug.final_size
        images = np.empty((6, 3, fh, fw), np.float32)
        intrinsics, transforms = np.empty((6, 3, 3)), np.empty((6, 3, 3))
        for k, (cam, p) in enumerate(zip(CAMERA_ORDER, params)):
            sd = nusc.get("sample_data", sample["data"][cam])
            calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            img = Image.open(os.path.join(nusc.dataroot, sd["filename"]))
            img = img.resize((int(img.width * p.resize), int(img.height * p.resize)))
            img = img.crop(p.crop)
            if p.flip:
                img = img.transpose(Image.FLIP_LEFT_RIGHT)
            img = img.rotate(np.rad2deg(-p.rotation))
            images[k] = ((np.asarray(img, np.float32) / 255 - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)
            intrinsics[k] = np.asarray(calib["camera_intrinsic"])
            transforms[k] = image_pixel_transform(p, (1600, 900))
        points = []
        for channel in RADAR_ORDER:
            cloud, _times = RadarPointCloud.from_file_multisweep(nusc, sample, channel, REF_CHANNEL, nsweeps=self.sweeps)
            xyz = (lidar_to_ego[:3, :3] @ cloud.points[:3] + lidar_to_ego[:3, 3:]).T
            points.append(np.column_stack([xyz, cloud.points[3:].T]))
        radar = np.concatenate(points).astype(np.float32)
        columns = np.zeros((len(radar), 20), np.float32)  # devkit column order, not car1's: the work is what is timed
        columns[:, : radar.shape[1]] = radar
        radar_points, _ = transform_radar(columns, np.zeros((len(radar), 42), np.float32), M)
        footprints, visibility, vehicle = [], [], []
        for box in nusc.get_boxes(lidar["token"]):
            ann = nusc.get("sample_annotation", box.token)
            box.translate(-np.asarray(ego_pose["translation"]))
            box.rotate(Quaternion(ego_pose["rotation"]).inverse)
            footprints.append(box.bottom_corners()[:2].T)
            visibility.append(int(ann["visibility_token"]))
            vehicle.append(box.name.startswith("vehicle."))
        out = {"images": images, "intrinsics": intrinsics.astype(np.float32), "image_transform": transforms.astype(np.float32),
               "cam_to_ref": np.zeros((6, 4, 4), np.float32), "bev_transform": M.astype(np.float32),
               "radar_points": radar_points, "radar_features": np.zeros((len(radar_points), 42), np.float32),
               "token": sample["token"]}
        moved = transform_footprints(np.asarray(footprints).reshape(-1, 4, 2), M)
        for grid in (GRID_200, GRID_256):
            target, valid = bev_labels(moved, np.asarray(visibility), np.asarray(vehicle, bool), grid)
            out[f"target_{grid.name}"], out[f"valid_{grid.name}"] = target[None], valid[None]
        return out


# --------------------------------------------------------------------------- measuring


def epoch_seconds(loader, epoch: int) -> float:
    if hasattr(loader, "set_epoch"):
        loader.set_epoch(epoch)
    start = time.perf_counter()
    for _ in loader:
        pass
    return time.perf_counter() - start


def children_rss_mb() -> float:
    total = 0.0
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        for pid in (task / "children").read_text().split():
            status = Path(f"/proc/{pid}/status").read_text()
            total += int(next(l for l in status.splitlines() if l.startswith("VmRSS")).split()[1]) / 1024
    return total


def jpeg_bound_seconds(dataset: Car1Dataset, decoder: str, repeats: int = 2) -> float:
    """Seconds to decode every sample's 6 stored JPEGs, bytes already in memory: with car1's
    decoder (simplejpeg into a reused buffer, at the DCT scale the GPU-warp path decodes at)
    or with cv2.imdecode (full size)."""
    import simplejpeg

    jpeg = dataset._array("camera/jpeg")
    blobs = []
    for row in dataset.rows:
        sizes = dataset.tables.jpeg_size[row]
        data = np.asarray(jpeg[int(row), :, : int(sizes.max())])
        blobs.append([data[k, : sizes[k]].copy() for k in range(6)])
    w, h = dataset.decoded_size(int(dataset.rows[0]), 0, dataset.device_eighths)
    buffer = np.empty((h, w, 3), np.uint8)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for sample in blobs:
            for blob in sample:
                if decoder == "car1":
                    simplejpeg.decode_jpeg(blob, "RGB", min_width=w, min_height=h, buffer=buffer)
                else:
                    cv2.imdecode(blob, cv2.IMREAD_COLOR)
        best = min(best, time.perf_counter() - start)
    return best


IMAGE_FORMATS = ("original", "jpeg")


def real_stores() -> tuple[dict, str, str]:
    """({image format: store}, dataroot, version): the v1.0-mini val split of nuscenes-real,
    1 radar sweep (the slice has no sweep files), prepared once per format under the temp dir."""
    from car1_data.store.prepare import PrepareOptions, prepare

    dataroot = str((REPO / ".." / "shared" / "nuscenes-real").resolve())
    stores = {}
    for image_format in IMAGE_FORMATS:
        out = Path(tempfile.gettempdir()) / f"car1_bench_loader_{image_format}"
        prepare(PrepareOptions(dataroot=dataroot, version="v1.0-mini", split="val", out=str(out), radar_sweeps=1,
                               image_format=image_format, progress=False))
        stores[image_format] = out / "val.zarr"
    return stores, dataroot, "v1.0-mini"


def synthetic_stores() -> tuple[dict, str, str]:
    """({image format: store}, dataroot, version): a car1 synth world (1600x900 camera JPEGs,
    7 radar sweeps) prepared with CaR1's 7 sweeps, once per format under the temp dir."""
    from car1_data.store.prepare import PrepareOptions, prepare
    from car1_data.synth import SynthConfig, generate_world

    root = Path(tempfile.gettempdir()) / "car1_bench_loader_synth32"
    world = root / "world"
    if not (world / "car1_synth_complete.json").exists():
        generate_world(world, SynthConfig(scenes=2, samples_per_scene=16), overwrite=True)
    stores = {}
    for image_format in IMAGE_FORMATS:
        out = root / f"cache_{image_format}"
        prepare(PrepareOptions(dataroot=str(world), version="v1.0-trainval", split="all", out=str(out),
                               radar_sweeps=7, image_format=image_format, progress=False))
        stores[image_format] = out / "all.zarr"
    return stores, str(world), "v1.0-trainval"


CAR1_RUNS = (("stored", 0), ("stored", 1), ("stored", 2), ("stored", "2 threads"), ("uint8", 0), ("uint8", 1),
             ("uint8", 2), ("uint8", "2 threads"), ("float32", 0), ("float32", 2))


def car1_rates(datasets: dict, n: int, batch_size: int) -> dict:
    rates = {}
    for name, workers in CAR1_RUNS:
        threads = isinstance(workers, str)
        loader = make_loader(datasets[name], batch_size, shuffle=False, num_workers=2 if threads else workers,
                             pin_memory=False, worker_type="thread" if threads else "process")
        epoch_seconds(loader, 0)  # warm-up: worker start, page cache
        rates[name, workers] = n / min(epoch_seconds(loader, epoch) for epoch in (1, 2, 3))
        if threads:
            loader.close()
        del loader
    return rates


def bound_rates(dataset: Car1Dataset, n: int) -> dict:
    return {("bound", 0): n / jpeg_bound_seconds(dataset, "car1", repeats=3),
            ("bound cv2", 0): n / jpeg_bound_seconds(dataset, "cv2", repeats=3)}


def devkit_rates(nusc, dataset: Car1Dataset, n: int, batch_size: int, sweeps: int) -> dict:
    rates = {}
    for workers in (0, 2):
        devkit_set = DevkitOnTheFlyDataset(nusc, dataset, epoch=1, sweeps=sweeps)
        extra = dict(persistent_workers=True, worker_init_fn=worker_init) if workers else {}
        loader = DataLoader(devkit_set, batch_size=batch_size, num_workers=workers, collate_fn=collate, **extra)
        epoch_seconds(loader, 0)  # warm-up as for car1: worker start, the raw files in the page cache
        rates["devkit", workers] = n / min(epoch_seconds(loader, 1), epoch_seconds(loader, 1))
        del loader
    return rates


def measure(stores: dict, dataroot: str, version: str, sweeps: int, samples: int, batch_size: int,
            rss_epochs: int, rounds: int) -> dict:
    """Every contender on the first ``samples`` samples of each format's store (the same
    samples, the same draws): samples/s by format and row name (the devkit's once), the best
    of ``rounds`` rounds that each measure every contender once (the VM's speed drifts;
    interleaving keeps a slow phase from landing on one contender only)."""
    configs = {"uint8": dict(image_dtype="uint8"), "float32": dict(image_dtype="float32"),
               "stored": dict(warp_images=False)}
    per_format = {fmt: {name: Car1Dataset(store, augment=True, seed=0, sample_indices=range(samples), **options)
                        for name, options in configs.items()} for fmt, store in stores.items()}
    reference = next(iter(per_format.values()))["uint8"]
    n = len(reference)

    # before the devkit is loaded: workers forked from a process holding its tables would
    # show copy-on-write growth that is the devkit's, not the loader's
    rss = {}
    for fmt, datasets in per_format.items():
        if rss_epochs:
            loader = make_loader(datasets["uint8"], batch_size, num_workers=2, pin_memory=False)
            rss[fmt] = []
            for epoch in range(rss_epochs):
                epoch_seconds(loader, epoch)
                rss[fmt].append(children_rss_mb())
            del loader

    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    rates: dict = {fmt: {} for fmt in per_format}
    devkit: dict = {}
    for _ in range(rounds):
        for fmt, datasets in per_format.items():
            for key, rate in {**car1_rates(datasets, n, batch_size), **bound_rates(datasets["stored"], n)}.items():
                rates[fmt][key] = max(rates[fmt].get(key, 0.0), rate)
        for key, rate in devkit_rates(nusc, reference, n, batch_size, sweeps).items():
            devkit[key] = max(devkit.get(key, 0.0), rate)
    for fmt in rates:
        rates[fmt].update(devkit)
    # the loaders make the same images: mean |difference| (0..255) on the first sample
    devkit_images = DevkitOnTheFlyDataset(nusc, reference, epoch=1, sweeps=sweeps)[0]["images"]
    std = np.asarray(IMAGENET_STD)[:, None, None]
    difference = {fmt: float(np.mean(np.abs(d["float32"][(1, 0)]["images"] - devkit_images) * std)) * 255
                  for fmt, d in per_format.items()}
    first, second = (d["float32"][(1, 0)]["images"] for d in per_format.values())
    between = float(np.mean(np.abs(first - second) * std)) * 255
    points = np.mean([len(reference[(1, i)]["radar_points"]) for i in range(min(n, 4))])
    sizes = {fmt: (tuple(int(v) for v in d["stored"].tables.image_size[d["stored"].rows[0], 0]),
                   d["stored"].decoded_size(int(d["stored"].rows[0]), 0, d["stored"].device_eighths),
                   d["stored"].device_eighths) for fmt, d in per_format.items()}
    return {"rates": rates, "rss": rss, "difference": difference, "between": between, "n": n, "points": points,
            "sizes": sizes}


ROWS = (
    (("stored", 0), "car1, image warp on the GPU (`car1 train` on CUDA), 0 workers"),
    (("stored", 1), "car1, image warp on the GPU, 1 worker"),
    (("stored", 2), "car1, image warp on the GPU, 2 workers"),
    (("stored", "2 threads"), "car1, image warp on the GPU, 2 loader threads (`--loader thread`)"),
    (("uint8", 0), "car1, warped uint8 images (`car1 train` on CPU), 0 workers"),
    (("uint8", 1), "car1, warped uint8 images, 1 worker"),
    (("uint8", 2), "car1, warped uint8 images, 2 workers"),
    (("uint8", "2 threads"), "car1, warped uint8 images, 2 loader threads"),
    (("float32", 0), "car1, warped float32 normalised images, 0 workers"),
    (("float32", 2), "car1, warped float32 normalised images, 2 workers"),
    (("devkit", 0), "devkit on-the-fly (float32 normalised), 0 workers"),
    (("devkit", 2), "devkit on-the-fly (float32 normalised), 2 workers"),
    (("bound", 0), "bound: decode the 6 stored JPEGs only, car1's decoder at the GPU-warp path's scale (1 core)"),
    (("bound cv2", 0), "bound: the same, full size, with cv2.imdecode (1 core)"),
)


def report(title: str, m: dict) -> str:
    formats = list(m["rates"])
    head = " | ".join(f"{fmt}: samples/s | {fmt}: vs devkit, 0 workers" for fmt in formats)
    table = "\n".join(
        f"| {name} | " + " | ".join(f"{m['rates'][fmt][key]:.2f} | {m['rates'][fmt][key] / m['rates'][fmt]['devkit', 0]:.1f}x"
                                    for fmt in formats) + " |"
        for key, name in ROWS)
    lines = [f"### {title}", "", f"| loader | {head} |", "| --- |" + " --- | --- |" * len(formats), table, ""]
    for fmt in formats:
        r = m["rates"][fmt]
        stored, decoded, eighths = m["sizes"][fmt]
        lines += [
            f"- `{fmt}` (stored {stored[0]}x{stored[1]}; the GPU-warp path decodes at {eighths}/8: {decoded[0]}x{decoded[1]}): "
            f"vs the devkit loader at the same parallelism (in process / 2 worker processes / car1's 2 loader threads "
            f"vs the devkit's 2 worker processes): GPU warp {r['stored', 0] / r['devkit', 0]:.1f}x / "
            f"{r['stored', 2] / r['devkit', 2]:.1f}x / {r['stored', '2 threads'] / r['devkit', 2]:.1f}x; warped uint8 "
            f"{r['uint8', 0] / r['devkit', 0]:.1f}x / {r['uint8', 2] / r['devkit', 2]:.1f}x / "
            f"{r['uint8', '2 threads'] / r['devkit', 2]:.1f}x; warped float32 {r['float32', 0] / r['devkit', 0]:.1f}x / "
            f"{r['float32', 2] / r['devkit', 2]:.1f}x (goal: at least 10x). Time per sample in one process vs the decode "
            f"bound on one core: GPU warp {r['bound', 0] / r['stored', 0]:.2f}x, warped uint8 {r['bound', 0] / r['uint8', 0]:.2f}x, "
            f"warped float32 {r['bound', 0] / r['float32', 0]:.2f}x (goal: within 2x); its first sample's network images "
            f"differ from the devkit loader's by {m['difference'][fmt]:.1f} grey levels on average (PIL bicubic resize + "
            f"separate rotate vs one bilinear warp).",
        ]
        if m["rss"].get(fmt):
            lines.append(f"- `{fmt}`: worker RSS (2 persistent workers, summed, MB) after each of {len(m['rss'][fmt])} "
                         f"epochs: {', '.join(f'{v:.0f}' for v in m['rss'][fmt])}.")
    lines.append(f"- {m['points']:.0f} radar points per sample (after the devkit filter); the first sample's network "
                 f"images of the two formats differ by {m['between']:.2f} grey levels on average.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=32)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--rss-epochs", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)  # in-process runs use one core, as each worker does
    torch.set_num_threads(1)
    real = measure(*real_stores(), sweeps=1, samples=args.samples, batch_size=args.batch_size, rss_epochs=args.rss_epochs,
                   rounds=args.rounds)
    synthetic = measure(*synthetic_stores(), sweeps=7, samples=args.samples, batch_size=args.batch_size, rss_epochs=0,
                        rounds=args.rounds)
    load = os.getloadavg()[0]
    markdown = (
        "## Training loader vs a devkit on-the-fly loader\n\n"
        f"`bench/bench_loader.py`, one run: {args.samples} samples of each store, train augmentations (CaR1's: resize "
        "0.47-0.625, crop 320x800, flip, ±5.4°; BEV ±45°, 0.9-1.1, flips, N(0, 0.5 m)), batch "
        f"{args.batch_size}; both loaders make the same samples with the same augmentation draws; after a warm-up "
        f"epoch, car1 best of 3 epochs, devkit best of 2, bound best of 3 passes, each the best of {args.rounds} rounds "
        "that measure every contender in turn (this VM's speed drifts by up to ~30 % between runs: read the ratios). "
        f"{machine_line()}; load average "
        f"{load:.1f} at the end.\n\n"
        "The devkit loader makes each sample from the raw dataroot as SimpleBEV- / bevradar-style projects do: PIL "
        "decode of the 1600x900 JPEG, resize, crop, flip, rotate, normalise; `RadarPointCloud.from_file_multisweep` "
        "per radar; `get_boxes` moved to the ego frame; labels rasterised. car1 reads the prepared store, one per image format on the same samples: "
        "`--image-format original` (the dataroot's JPEG files unchanged; the loader decodes each at the smallest "
        "libjpeg-turbo scale M/8 that covers the drawn resize, 5/8 = 1000x563 for the GPU-warp path) and `jpeg` "
        "(decoded at 5/8 by prepare and re-encoded at q95: 1000x563, decoded whole). The CPU-warp paths decode per camera "
        "at libjpeg-turbo's SIMD scales only (1/2 of an original file for a resize below 0.5, else whole). "
        "Three car1 image paths: the decoded stored images with the warp (one `grid_sample` per batch) and the "
        "normalisation left to the GPU, which is what `car1 train` and `car1 eval` do on CUDA (`--image-warp auto`); "
        "warped uint8 images, normalised by the model (what they do on a CPU); warped float32 normalised images "
        "(`Car1Dataset`'s default, for other consumers). The GPU's share of the first (a bilinear resampling of "
        "6 x 320 x 800 pixels per sample) is not in these CPU figures. Workers are DataLoader processes (the "
        "default) or, with `--loader thread`, threads of the training process (`ThreadLoader`: the decode, warp and "
        "zstd release the GIL; no batch is copied through shared memory, which costs ~1 ms per MB of fresh "
        "shared memory here).\n\n"
        + report("nuScenes-real, v1.0-mini val (1 radar sweep: the slice has no sweep files)", real)
        + "\n\n"
        + report("Synthetic world (`car1 synth`, 1600x900 JPEGs), 7 radar sweeps per radar as CaR1 trains", synthetic)
        + "\n\nPer sample car1 makes 2 reads straight from the shard files (the 6 JPEGs in one chunk, the radar "
        "points; features are encoded from them), decodes (libjpeg-turbo via simplejpeg, the same pixels as "
        "cv2.imdecode) into reused per-process buffers or straight into the batch; labels are re-rasterised from the "
        "footprints held in memory."
    )
    print(markdown)
    write_section("loader", markdown)
    return {"real": real, "synthetic": synthetic}


if __name__ == "__main__":
    main()
