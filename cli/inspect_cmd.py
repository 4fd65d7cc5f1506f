"""``car1 inspect``: index a split and report what a prepare run would find."""
from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import typer

from car1_data.conventions import MIN_TARGET_VISIBILITY, VEHICLE_CATEGORY_PREFIX
from car1_data.nuscenes_index import NuScenesIndex, build_index
from cli.common import input_errors_exit_2
from cli.app import app


def summarise_index(index: NuScenesIndex) -> dict:
    """Counts a user checks before a long prepare run: samples, boxes, files on disk."""
    categories: Counter = Counter()
    visibility: Counter = Counter()
    missing_cameras = missing_key_radar = missing_sweeps = sweeps = 0
    first_missing_sweep = None
    for sample in index.samples:
        anns = sample.annotations
        categories.update(anns.category.tolist())
        vehicles = [c.startswith(VEHICLE_CATEGORY_PREFIX) for c in anns.category]
        visibility.update(int(v) for v, is_vehicle in zip(anns.visibility, vehicles) if is_vehicle)
        missing_cameras += sum(not os.path.exists(c.path) for c in sample.cameras)
        for chain in sample.radars:
            missing_key_radar += not os.path.exists(chain[0].path)
            for sweep in chain[1:]:
                sweeps += 1
                if not os.path.exists(sweep.path):
                    missing_sweeps += 1
                    first_missing_sweep = first_missing_sweep or sweep.path
    vehicles_total = sum(visibility.values())
    return {
        "dataroot": index.dataroot,
        "version": index.version,
        "split": index.split,
        "scenes": [s.name for s in index.scenes],
        "samples": len(index),
        "annotations": sum(categories.values()),
        "vehicle_annotations": vehicles_total,
        "vehicle_visibility_tokens": {str(k): visibility[k] for k in sorted(visibility)},
        "vehicle_targets": sum(n for k, n in visibility.items() if k >= MIN_TARGET_VISIBILITY),
        "categories": dict(sorted(categories.items())),
        "missing_camera_images": missing_cameras,
        "missing_radar_key_frames": missing_key_radar,
        "radar_sweeps_before_key_frames": sweeps,
        "missing_radar_sweeps": missing_sweeps,
        "first_missing_radar_sweep": first_missing_sweep,
    }


@app.command("inspect")
@input_errors_exit_2
def inspect(
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes dataroot (holds the version folder, samples/, sweeps/)."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Version folder, e.g. v1.0-trainval, v1.0-mini."),
    split: str = typer.Option("val", "--split", help="Split: train, val, test, mini_train, mini_val, ..., 'all', or a name from <version>/splits.json."),
    radar_sweeps: int = typer.Option(7, "--radar-sweeps", help="Radar sweeps per radar to follow back from each key frame."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Index a split (devkit opened once) and report samples, boxes and missing files."""
    index = build_index(dataroot, version, split, radar_sweeps=radar_sweeps)
    summary = summarise_index(index)
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    print(f"{summary['version']} {summary['split']}: {len(summary['scenes'])} scenes, {summary['samples']} samples")
    print(f"annotations: {summary['annotations']}  vehicles: {summary['vehicle_annotations']}  "
          f"vehicle targets (visibility >= {MIN_TARGET_VISIBILITY}): {summary['vehicle_targets']}")
    print("vehicle visibility tokens: " + ", ".join(f"{k}: {n}" for k, n in summary["vehicle_visibility_tokens"].items()))
    print(f"missing camera images: {summary['missing_camera_images']}  missing radar key frames: {summary['missing_radar_key_frames']}")
    print(f"radar sweeps before key frames: {summary['radar_sweeps_before_key_frames']}  missing: {summary['missing_radar_sweeps']}")
    if summary["first_missing_radar_sweep"]:
        print(f"first missing sweep: {summary['first_missing_radar_sweep']}")
