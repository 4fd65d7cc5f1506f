"""The training loader with map layers on against the same loader with them off (issue 25's goal:
at least 90 % of the samples/s with maps on).

    .venv/bin/python -m bench.bench_loader_map [--samples 24] [--rounds 3] [--write]

One run, one process, one core (OMP_NUM_THREADS=1, cv2 one thread), on one store: a synthetic
world (1 scene, 7 radar sweeps, images at --image-scale 0.625 as CaR1 trains) with a map
expansion of real density written about its ego path (tests/map_crafting.write_city_map: city
blocks of 120 m, 20 m roads, dividers with a node every metre), prepared with ``--map on``.
Car1Dataset with the training augmentations (every sample re-rasterised at its augmented view
from the stored geometry) under map_protocol None, ``bevfusion`` and ``exact``, each on the grids
`car1 train` loads for the `full` preset (the goal's case) and on both grids; the
same samples and draws each time; samples per CPU second of the process (what a loader worker
spends), best of ``--rounds`` passes taken in turns, after a warm-up pass. Writes its
section of docs/benchmarks.md with --write.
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

    with tempfile.TemporaryDirectory() as tmp:
        store = build_store(Path(tmp), args.samples)
        vertices = read_whole_array(store, "map/vertex_count")
        rings = read_whole_array(store, "map/ring_count")
        grids = preset("full").head_grids  # what `car1 train` loads for the authors' network
        variants = {(None, ()): dict(map_protocol=None)}
        for protocol in ("bevfusion", "exact"):
            variants[(protocol, grids)] = dict(map_protocol=protocol, map_grids=grids)
            variants[(protocol, ("200", "256"))] = dict(map_protocol=protocol, map_grids=("200", "256"))
        per_second = rates({key: Car1Dataset(store, augment=True, image_dtype="uint8", seed=1, **options)
                            for key, options in variants.items()}, args.samples, args.rounds)
    base = per_second[(None, ())]
    lines = [
        "## Loader with map layers (bench/bench_loader_map.py)",
        "",
        f"{machine_line()}; one process, one thread; a synthetic world of {args.samples} samples (7 sweeps, images "
        f"at 0.625) with a map of real density about its path (city blocks; per sample {vertices.mean():.0f} vertices, "
        f"{rings.mean():.0f} rings of geometry within the stored 87.7 m), training augmentations (each sample's map "
        f"rasterised at its augmented view on the grids it carries); samples per CPU second, best of {args.rounds} "
        f"passes taken in turns. `car1 train` carries the map on the grids the model's heads predict on: "
        f"{' and '.join(grids)} for `full` and `tiny` (main and aux heads on the 200 grid, as the authors'); a model "
        "with a 256-grid aux head carries both.",
        "",
        "| map layers | grids | samples/s | vs maps off | goal |",
        "| --- | --- | --- | --- | --- |",
        f"| off | | {base:.2f} | 1.00x | |",
    ]
    for (name, on), rate in per_second.items():
        if name is None:
            continue
        ratio = rate / base
        goal = f">= 0.90x: {'met' if ratio >= 0.9 else 'NOT met'}" if on == grids else "(a 256-grid aux head)"
        lines.append(f"| `{name}` | {', '.join(on)} | {rate:.2f} | {ratio:.2f}x | {goal} |")
    publish("loader_map", "\n".join(lines), args.write)
    return {"rates": {f"{name}@{'+'.join(on)}" if name else "off": rate for (name, on), rate in per_second.items()}}


if __name__ == "__main__":
    main()
