"""The training loader (car1_data.loader) against a devkit on-the-fly loader and the JPEG bound.

    .venv/bin/python -m bench.bench_loader [--dataroot ../shared/nuscenes-real] [--store DIR/val.zarr]
                                           [--samples 24] [--batch-size 2] [--rss-epochs 6]

Side by side in one run, on the same samples (the first ``--samples`` of the v1.0-mini val
store, prepared with --radar-sweeps 1 when --store is not given) and the same augmentation
draws (each sample's generator from car1's dataset):

1. car1's loader, train augmentations, uint8 images (what car1 train loads) with 0 / 1 / 2
   workers and float32 normalised images with 0 / 2 workers (best of 2 epochs after a warm-up);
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
from car1_data.augment import (
    BevAugConfig,
    ImageAugConfig,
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
from car1_data.dataset import IMAGE_DTYPES, Car1Dataset
from car1_data.loader import collate, make_loader, worker_init

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the devkit loader


class DevkitOnTheFlyDataset(torch.utils.data.Dataset):
    """The same sample as car1's (same augmentation draws) from the raw dataroot via the devkit."""

    def __init__(self, nusc, reference: Car1Dataset, epoch: int):
        self.nusc = nusc
        self.reference = reference
        self.epoch = epoch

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
            cloud, _times = RadarPointCloud.from_file_multisweep(nusc, sample, channel, REF_CHANNEL, nsweeps=1)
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
               "cam_to_ego": np.zeros((6, 4, 4), np.float32), "bev_transform": M.astype(np.float32),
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
    decoder (simplejpeg into a reused buffer) or with cv2.imdecode."""
    import simplejpeg

    jpeg = dataset._array("camera/jpeg")
    blobs = []
    for row in dataset.rows:
        sizes = dataset.tables.jpeg_size[row]
        data = np.asarray(jpeg[int(row), :, : int(sizes.max())])
        blobs.append([data[k, : sizes[k]].copy() for k in range(6)])
    w, h = (int(v) for v in dataset.tables.image_size[dataset.rows[0], 0])
    buffer = np.empty((h, w, 3), np.uint8)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for sample in blobs:
            for blob in sample:
                if decoder == "car1":
                    simplejpeg.decode_jpeg(blob, "RGB", buffer=buffer)
                else:
                    cv2.imdecode(blob, cv2.IMREAD_COLOR)
        best = min(best, time.perf_counter() - start)
    return best


def ensure_store(dataroot: str, store: str | None) -> Path:
    if store:
        return Path(store)
    from car1_data.prepare import PrepareOptions, prepare

    out = Path(tempfile.gettempdir()) / "car1_bench_loader"
    prepare(PrepareOptions(dataroot=dataroot, version="v1.0-mini", split="val", out=str(out), radar_sweeps=1,
                           progress=False))
    return out / "val.zarr"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", default=str((REPO / ".." / "shared" / "nuscenes-real").resolve()))
    parser.add_argument("--store", default=None, help="a prepared val.zarr (default: prepare one under the temp dir)")
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--rss-epochs", type=int, default=6)
    args = parser.parse_args()
    cv2.setNumThreads(1)  # in-process runs use one core, as each worker does
    torch.set_num_threads(1)
    store = ensure_store(args.dataroot, args.store)
    datasets = {dtype: Car1Dataset(store, augment=True, seed=0, sample_indices=range(args.samples), image_dtype=dtype)
                for dtype in IMAGE_DTYPES}
    dataset = datasets["uint8"]  # the trainer's format
    n = len(dataset)

    ours: dict[tuple[str, int], float] = {}
    for dtype, workers in (("uint8", 0), ("uint8", 1), ("uint8", 2), ("float32", 0), ("float32", 2)):
        loader = make_loader(datasets[dtype], args.batch_size, shuffle=False, num_workers=workers, pin_memory=False)
        epoch_seconds(loader, 0)  # warm-up: worker start, page cache
        ours[dtype, workers] = n / min(epoch_seconds(loader, 1), epoch_seconds(loader, 2))
        del loader

    # before the devkit is loaded: workers forked from a process holding its tables would
    # show copy-on-write growth that is the devkit's, not the loader's
    rss = []
    loader = make_loader(dataset, args.batch_size, num_workers=2, pin_memory=False)
    for epoch in range(args.rss_epochs):
        epoch_seconds(loader, epoch)
        rss.append(children_rss_mb())
    del loader

    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=args.dataroot, verbose=False)
    devkit = {}
    for workers in (0, 2):
        devkit_set = DevkitOnTheFlyDataset(nusc, dataset, epoch=1)
        extra = dict(persistent_workers=True, worker_init_fn=worker_init) if workers else {}
        loader = DataLoader(devkit_set, batch_size=args.batch_size, num_workers=workers, collate_fn=collate, **extra)
        epoch_seconds(loader, 0)  # warm-up as for car1: worker start, the raw files in the page cache
        devkit[workers] = n / epoch_seconds(loader, 1)
        del loader

    bound = n / jpeg_bound_seconds(dataset, "car1")
    bound_cv2 = n / jpeg_bound_seconds(dataset, "cv2")
    # the two loaders make the same images: mean |difference| (0..255) on the first sample
    ours_images = datasets["float32"][(1, 0)]["images"]
    devkit_images = DevkitOnTheFlyDataset(nusc, dataset, epoch=1)[0]["images"]
    image_difference = float(np.mean(np.abs(ours_images - devkit_images) * np.asarray(IMAGENET_STD)[:, None, None])) * 255

    load = os.getloadavg()[0]
    rows = [
        ("car1 loader, uint8 images, 0 workers (in process)", ours["uint8", 0]),
        ("car1 loader, uint8 images, 1 worker", ours["uint8", 1]),
        ("car1 loader, uint8 images, 2 workers", ours["uint8", 2]),
        ("car1 loader, float32 normalised images, 0 workers", ours["float32", 0]),
        ("car1 loader, float32 normalised images, 2 workers", ours["float32", 2]),
        ("devkit on-the-fly (float32 normalised), 0 workers", devkit[0]),
        ("devkit on-the-fly (float32 normalised), 2 workers", devkit[2]),
        ("bound: decode the 6 stored JPEGs only, car1's decoder (1 core)", bound),
        ("bound: the same with cv2.imdecode (1 core)", bound_cv2),
    ]
    table = "\n".join(f"| {name} | {rate:.2f} | {1e3 / rate:.0f} | {rate / devkit[0]:.1f}x |" for name, rate in rows)
    markdown = (
        "## Training loader vs a devkit on-the-fly loader\n\n"
        f"`bench/bench_loader.py`: the first {n} samples of the v1.0-mini val store (--radar-sweeps 1, images stored "
        f"at 0.625, 1000x562), train augmentations (CaR1's: resize 0.47-0.625, crop 320x800, flip, ±5.4°; BEV ±45°, "
        f"0.9-1.1, flips, N(0, 0.5 m)), batch {args.batch_size}; both loaders make the same samples with the same "
        f"augmentation draws; after a warm-up epoch, car1 best of 2 epochs, devkit 1 epoch, bound best of 2 passes. "
        f"{machine_line()}; load average {load:.1f} at the end (figures are from one run, read the ratios).\n\n"
        "| loader | samples/s | ms/sample | vs devkit, 0 workers |\n| --- | --- | --- | --- |\n"
        f"{table}\n\n"
        f"- car1 (uint8, as `car1 train` loads) vs devkit at the same worker count: {ours['uint8', 0] / devkit[0]:.1f}x "
        f"(0 workers), {ours['uint8', 2] / devkit[2]:.1f}x (2 workers) (goal: at least 10x). With float32 normalised "
        f"images made on the CPU: {ours['float32', 0] / devkit[0]:.1f}x and {ours['float32', 2] / devkit[2]:.1f}x.\n"
        f"- car1 in one process vs the JPEG bound on one core: {bound / ours['uint8', 0]:.2f}x the bound's time per "
        f"sample with uint8 images, {bound / ours['float32', 0]:.2f}x with float32 (goal: within 2x). The bound "
        "decodes with car1's own decoder (libjpeg-turbo via simplejpeg, into a reused buffer), the tightest one here; "
        f"against cv2.imdecode the ratios are {bound_cv2 / ours['uint8', 0]:.2f}x and {bound_cv2 / ours['float32', 0]:.2f}x.\n"
        "- uint8 images are what `car1 train` and `car1 eval` load: the model normalises them on its device "
        "(`normalise_images`, equal to the CPU normalisation within 2e-6, tested), and a batch is 4x smaller to "
        "collate, pass between processes, pin and copy.\n"
        f"- Worker RSS (2 persistent workers, summed, MB) after each of {args.rss_epochs} epochs: "
        f"{', '.join(f'{v:.0f}' for v in rss)}.\n"
        f"- Same samples: the first sample's network images from the two loaders differ by {image_difference:.1f} "
        "grey levels on average (PIL bicubic resize + separate rotate vs one bilinear warp from the stored image).\n"
        "- Per sample car1 makes 2 reads straight from the shard files (the 6 JPEGs in one chunk, the radar points; "
        "features are encoded from them), decodes and warps each image into reused per-process buffers; labels are "
        "re-rasterised from the footprints held in memory."
    )
    print(markdown)
    write_section("loader", markdown)


if __name__ == "__main__":
    main()
