"""``car1 synth``: write a synthetic nuScenes world (a complete dataroot with known truth)."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer
from tqdm import tqdm

from car1_data.synth import SynthConfig, generate_world
from cli.app import app
from cli.common import input_errors_exit_2


@app.command("synth")
@input_errors_exit_2
def synth(
    out: Path = typer.Option(..., "--out", help="Folder to write the dataroot to (must be new or empty, or see --overwrite)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed and options give the same world, byte for byte."),
    scenes: int = typer.Option(4, "--scenes", min=1,
                               help="Number of scenes (one log each; two by two they share a location and its map)."),
    samples: int = typer.Option(10, "--samples", min=2, help="Key frames per scene, 2 Hz (real scenes have about 40)."),
    objects: int = typer.Option(40, "--objects", min=0,
                                help="Objects per scene: about 55% vehicles, 20% pedestrians, 25% barriers and cones."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Name of the version folder holding the tables."),
    val_scenes: Optional[int] = typer.Option(None, "--val-scenes", min=0,
                                             help="Scenes held out as the 'val' split in splits.json "
                                                  "(default: a quarter, at least 1 when there are 2+ scenes)."),
    workers: int = typer.Option(2, "--workers", min=1,
                                help="Processes generating scenes in parallel (the world does not depend on it)."),
    jpeg_quality: int = typer.Option(90, "--jpeg-quality", min=1, max=100, help="JPEG quality of the camera images."),
    map_expansion: bool = typer.Option(True, "--map/--no-map",
                                       help="Write the nuScenes map expansion maps/expansion/<location>.json "
                                            "(the street is in the images either way)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists (swapped in only once complete)."),
) -> None:
    """Write a synthetic nuScenes world to --out, in the exact nuScenes layout.

    All 13 tables, map PNGs and the map expansion (v1.3: drivable area, lanes, dividers,
    crossings, stop lines, walkways, car parks), 6 rendered cameras, 5 radars with ~13 Hz sweeps (so 7-sweep
    histories exist), LIDAR_TOP key frames, visibility from real occlusion, and
    <version>/splits.json with train/val scene lists (val held out): open it with
    nuscenes-devkit or any car1 command (--split train|val). The world is built in a
    temporary sibling folder and renamed into place when complete; the file
    car1_synth_complete.json marks a finished world. See docs/synthetic-world.md.
    """
    config = SynthConfig(seed=seed, scenes=scenes, samples_per_scene=samples, objects_per_scene=objects,
                         version=version, val_scenes=val_scenes, workers=workers, jpeg_quality=jpeg_quality,
                         map=map_expansion)
    config.validate()
    start = time.perf_counter()
    with tqdm(total=scenes * samples, unit="sample", desc="car1 synth", dynamic_ncols=True,
              bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}]") as bar:
        path = generate_world(out, config, overwrite=overwrite, progress=bar.update)
    print(f"wrote {scenes} scenes x {samples} samples to {path} ({version}) in {time.perf_counter() - start:.1f} s")
