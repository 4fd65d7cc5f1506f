"""The training loader with map layers on against the same loader with them off (issue 25's goal:
at least 90 % of the samples/s with maps on).

    .venv/bin/python -m bench.bench_loader_map [--samples 24] [--rounds 3] [--write]

One run, one process, one core (OMP_NUM_THREADS=1, cv2 one thread), on two stores, each with a
map expansion of real density written about its ego path (tests/map_crafting.write_city_map:
city blocks of 120 m, 20 m roads, dividers with a node every metre) and prepared with
``--map on``: a synthetic world (1 scene, 7 radar sweeps, images at --image-scale 0.625 as CaR1
trains) and nuscenes-real's v1.0-mini val (real JPEGs and radar; skipped when the slice is
absent). Car1Dataset with the training augmentations (every sample re-rasterised at its
augmented view from the stored geometry), with the images as `car1 train` loads them on CUDA
(decoded: the warp runs on the GPU) and on a CPU (warped), under map_protocol None,
``bevfusion`` and ``exact``, each on the grids `car1 train` loads for the `full` preset (the
goal's case) and on both grids; the same samples and draws each time; samples per CPU second of
the process (what a loader worker spends), best of ``--rounds`` passes taken in turns, after a
warm-up pass. Writes its section of docs/benchmarks.md with --write.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.report import machine_line, publish

REPO = Path(__file__).resolve().parents[1]


def world_with_city_map(root: Path, config) -> Path:
    """A synthetic world (``generate_world(root / "world", config)``) with a map expansion of real
    density (tests/map_crafting.write_city_map) about its ego path, 300 m past it on every side,
    for every location its logs name."""
    from car1_data.synth import generate_world
    from tests.map_crafting import write_city_map

    world = generate_world(root / "world", config)
    tables = {name: json.loads((world / config.version / f"{name}.json").read_text()) for name in ("log", "ego_pose")}
    xy = np.array([p["translation"][:2] for p in tables["ego_pose"]])
    lo = xy.min(axis=0) - 300.0
    span = xy.max(axis=0) + 300.0 - lo
    blocks = tuple(int(np.ceil(s / 140.0)) for s in span)
    for location in {log["location"] for log in tables["log"]}:
        write_city_map(world / "maps" / "expansion" / f"{location}.json", blocks, origin=tuple(lo))
    return world


def build_store(root: Path, samples: int) -> Path:
    from car1_data.store.prepare import PrepareOptions, prepare
    from car1_data.synth import SynthConfig

    config = SynthConfig(seed=5, scenes=1, samples_per_scene=samples, objects_per_scene=40, workers=1)
    world = world_with_city_map(root, config)
    prepare(PrepareOptions(dataroot=str(world), version=config.version, split="all", out=str(root / "cache"),
                           workers=1, progress=False, map="on"))
    return root / "cache" / "all.zarr"


def rates(datasets: dict, n: int, rounds: int) -> dict:
    """Samples per CPU second of each dataset over its first ``n`` samples (epoch 0: the same
    draws each pass), best of ``rounds`` passes, the datasets taking turns within each round (so
    a busy spell of the shared machine falls on all of them)."""
    for dataset in datasets.values():  # warm-up: readers, caches
        for index in range(n):
            dataset[(0, index)]
    best = {name: float("inf") for name in datasets}
    for _ in range(rounds):
        for name, dataset in datasets.items():
            start = time.process_time()
            for index in range(n):
                dataset[(0, index)]
            best[name] = min(best[name], time.process_time() - start)
    return {name: n / seconds for name, seconds in best.items()}


def real_slice_store(root: Path, samples: int) -> Path | None:
    """The real nuScenes slice (../shared/nuscenes-real, or CAR1_NUSCENES_REAL; None when
    absent) with a map expansion of real density about its ego path for each of its locations
    (the slice has none: city blocks as :func:`world_with_city_map` writes them), in a dataroot
    of links to its files, prepared as a user prepares it (the default image format; 1 radar
    sweep: the slice has no sweep files), its first ``samples`` key frames."""
    from car1_data.store.prepare import PrepareOptions, prepare
    from tests.map_crafting import write_city_map

    real = Path(os.environ.get("CAR1_NUSCENES_REAL", REPO / ".." / "shared" / "nuscenes-real")).resolve()
    if not (real / "v1.0-mini").is_dir():
        return None
    dataroot = root / "real"
    (dataroot / "maps" / "expansion").mkdir(parents=True)
    for entry in real.iterdir():
        if entry.name != "maps":
            (dataroot / entry.name).symlink_to(entry)
    for entry in (real / "maps").iterdir():
        (dataroot / "maps" / entry.name).symlink_to(entry)
    table = lambda name: json.loads((real / "v1.0-mini" / f"{name}.json").read_text())  # noqa: E731
    location_of_log = {log["token"]: log["location"] for log in table("log")}
    location_of_scene = {scene["token"]: location_of_log[scene["log_token"]] for scene in table("scene")}
    location_of_sample = {sample["token"]: location_of_scene[sample["scene_token"]] for sample in table("sample")}
    pose_xy = {pose["token"]: pose["translation"][:2] for pose in table("ego_pose")}
    xy_of_location: dict[str, list] = {}
    for record in table("sample_data"):
        if record["is_key_frame"]:
            xy_of_location.setdefault(location_of_sample[record["sample_token"]], []).append(pose_xy[record["ego_pose_token"]])
    for location, points in xy_of_location.items():
        xy = np.array(points)
        lo = xy.min(axis=0) - 300.0
        span = xy.max(axis=0) + 300.0 - lo
        write_city_map(dataroot / "maps" / "expansion" / f"{location}.json",
                       tuple(int(np.ceil(v / 140.0)) for v in span), origin=tuple(lo))
    prepare(PrepareOptions(dataroot=str(dataroot), version="v1.0-mini", split="val", out=str(root / "real-cache"),
                           radar_sweeps=1, workers=1, progress=False, map="on", limit=samples))
    return root / "real-cache" / "val.zarr"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    from car1_data.store.layout import read_whole_array
    from car1_data.training.dataset import Car1Dataset
    from car1_model.network.config import preset

    grids = preset("full").head_grids  # what `car1 train` loads for the authors' network
    variants = {(None, ()): dict(map_protocol=None)}
    for protocol in ("bevfusion", "exact"):
        variants[(protocol, grids)] = dict(map_protocol=protocol, map_grids=grids)
        variants[(protocol, ("200", "256"))] = dict(map_protocol=protocol, map_grids=("200", "256"))
    # (store, image path): the GPU-warp path decodes only (`car1 train` on CUDA), the CPU path
    # also warps the images (`car1 train` on a CPU)
    paths = {"decoded images (`car1 train` on CUDA: the warp on the GPU)": dict(warp_images=False),
             "warped uint8 images (`car1 train` on a CPU)": dict(warp_images=True)}
    results, described = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        stores = {"synthetic world": build_store(Path(tmp) / "synthetic", args.samples)}
        real = real_slice_store(Path(tmp), args.samples)
        if real is not None:
            stores["nuscenes-real"] = real
        for world, store in stores.items():
            described[world] = (read_whole_array(store, "map/vertex_count").mean(), read_whole_array(store, "map/ring_count").mean())
            for path, path_options in paths.items():
                results[(world, path)] = rates({key: Car1Dataset(store, augment=True, image_dtype="uint8", seed=1, **path_options,
                                                                 **options) for key, options in variants.items()},
                                               args.samples, args.rounds)
    lines = [
        "## Loader with map layers (bench/bench_loader_map.py)",
        "",
        f"{machine_line()}; one process, one thread; {args.samples} samples of each store, training augmentations "
        "(each sample's map rasterised at its augmented view on the grids it carries); samples per CPU second, best "
        f"of {args.rounds} passes taken in turns. Stores: a synthetic world (1 scene, 7 sweeps, images at 0.625) and "
        "nuscenes-real's v1.0-mini val (its real JPEGs and radar, 1 sweep: the slice has no sweep files), each with "
        "a map expansion of real density written about its ego path (city blocks: "
        + "; ".join(f"{world}: per sample {v:.0f} vertices, {r:.0f} rings within the stored 87.7 m" for world, (v, r) in described.items())
        + "), prepared with `--map on`. `car1 train` carries the map on the grids the model's heads predict on: "
        f"{' and '.join(grids)} for `full` and `tiny` (main and aux heads on the 200 grid, as the authors'); a model "
        "with a 256-grid aux head carries both. Goal: at least 0.90x of the samples/s with maps off.",
        "",
        "| store | images | map layers | grids | samples/s | vs maps off |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for (world, path), per_second in results.items():
        base = per_second[(None, ())]
        for (name, on), rate in per_second.items():
            label = "off" if name is None else f"`{name}`"
            mark = "" if name is None or on != grids else (" (met)" if rate / base >= 0.9 else " (NOT met)")
            lines.append(f"| {world} | {path} | {label} | {', '.join(on)} | {rate:.2f} | {rate / base:.3f}x{mark} |")
    publish("loader_map", "\n".join(lines), args.write)
    return {"rates": {f"{world}/{path}/{name or 'off'}@{'+'.join(on)}": rate
                      for (world, path), per_second in results.items() for (name, on), rate in per_second.items()}}


if __name__ == "__main__":
    main()
