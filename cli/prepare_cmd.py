"""``car1 prepare``: nuScenes dataroot -> one sharded zarr store per split."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from car1_data.store.cpus import usable_cpus
from car1_data.store.prepare import PrepareAborted, PrepareOptions, parse_part, prepare
from cli.app import app
from cli.common import AGAIN, fail, input_errors_exit_2, write_failure


@app.command("prepare")
@input_errors_exit_2
def prepare_command(
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes dataroot (holds the version folder, samples/, sweeps/)."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Version folder, e.g. v1.0-trainval, v1.0-mini."),
    split: str = typer.Option("train,val", "--split", help="Split(s), comma-separated: train, val, mini_val, all, or a name from <version>/splits.json. One store each."),
    out: Path = typer.Option(..., "--out", help="Output folder; writes OUT/<split>.zarr."),
    radar_sweeps: int = typer.Option(7, "--radar-sweeps", help="Sweeps accumulated per radar (key frame and older ones)."),
    radar_min_distance: float = typer.Option(1.0, "--radar-min-distance", help="Drop returns with |x| and |y| below this (m, sensor frame), the devkit's square rule."),
    object_motion_compensation: bool = typer.Option(True, "--object-motion-compensation/--no-object-motion-compensation", help="Move each return to t_ref: x, y += v_comp * dt."),
    radar_time_base: str = typer.Option("lidar", "--radar-time-base", help="Time base of each return's dt (a network feature) and of its motion compensation: lidar (t_ref - t_sweep against the LIDAR_TOP key frame, the devkit's) or radar (against each radar's own key sweep, the CaR1 authors')."),
    image_format: str = typer.Option(PrepareOptions.image_format, "--image-format", help="original: store the dataroot's JPEG files unchanged (no decode, no generation loss; the loader decodes them at a reduced scale); jpeg: decode at --image-scale and re-encode at --jpeg-quality."),
    image_scale: float = typer.Option(0.625, "--image-scale", help="--image-format jpeg: stored size relative to 1600x900; multiples of 1/8 decode straight to it (0.625 = 5/8: 1000x563, the top of CaR1's zoom range)."),
    jpeg_quality: int = typer.Option(95, "--jpeg-quality", help="--image-format jpeg: JPEG quality of stored images."),
    samples_per_shard: int = typer.Option(32, "--samples-per-shard", help="Samples per shard file (one worker writes a whole shard)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Worker processes (default: the CPUs this process may use: scheduler affinity and cgroup quota)."),
    on_error: str = typer.Option("fail", "--on-error", help="fail: stop at a bad file (store stays resumable); skip: leave the sample out and list it."),
    missing_sweeps: str = typer.Option("fail", "--missing-sweeps", help="fail: stop at a missing radar sweep file; skip: use the sweeps that exist."),
    limit: int = typer.Option(None, "--limit", help="Only the first N samples of each split."),
    vehicle_categories: str = typer.Option(None, "--vehicle-categories", help="Comma-separated nuScenes categories that count as vehicles (default: every vehicle.* category)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing store (complete, partial or with other options)."),
    part: Optional[str] = typer.Option(None, "--part", help="I/N: prepare only the shards k with k % N == I (parts numbered from 0), e.g. one per Slurm array task on a shared filesystem; then --finalize."),
    lookup_threads: int = typer.Option(PrepareOptions.lookup_threads, "--lookup-threads", help="File lookups in flight when checking the dataroot files of the shards to write before any work (a shared filesystem's metadata server answers many at once)."),
    map_layers: str = typer.Option(PrepareOptions.map, "--map", help="The map layers (BEVFusion's six classes, rasterised under the bevfusion and exact protocols, and each sample's map geometry): auto (stored when every location the split uses has <dataroot>/maps/expansion/<location>.json; prepare says which it found), on (a missing or broken file stops prepare), off."),
    finalize: bool = typer.Option(False, "--finalize", help="After every --part has finished: check that every shard of every array is present and whole, and mark the store complete (no devkit, no preparing)."),
) -> None:
    """Accumulate radar sweeps, rasterise BEV labels, store images and calibration into OUT/<split>.zarr.

    Interrupted? Run the same command again: finished shards are kept. Exit codes: 2 bad
    input (a file or option, named), 3 the machine failed (disk full, out of memory, a
    killed worker), 130 interrupted; the store stays resumable in every case.
    """
    options = PrepareOptions(
        dataroot=str(dataroot), version=version, split=split, out=str(out), radar_sweeps=radar_sweeps,
        radar_min_distance=radar_min_distance, object_motion_compensation=object_motion_compensation,
        radar_time_base=radar_time_base,
        image_format=image_format, image_scale=image_scale, jpeg_quality=jpeg_quality, samples_per_shard=samples_per_shard,
        workers=workers if workers is not None else usable_cpus(), on_error=on_error, missing_sweeps=missing_sweeps,
        limit=limit, overwrite=overwrite, part=parse_part(part) if part else None, finalize=finalize,
        lookup_threads=lookup_threads, map=map_layers,
        vehicle_categories=tuple(c.strip() for c in vehicle_categories.split(",") if c.strip()) if vehicle_categories else None,
    )
    try:
        summaries = prepare(options)
    except PrepareAborted as err:
        raise fail(str(err), err.exit_code) from None
    except OSError as err:  # the command's own writes (creating the store, finalising): a full disk, a read-only --out
        err.filename = err.filename or str(out)
        failure = write_failure(err, f"{AGAIN} (finished shards are kept)")
        if failure is None:
            raise
        raise failure from None
    except KeyboardInterrupt:
        raise fail("interrupted; the partial store is resumable: run the same command again", 130) from None
    for summary in summaries:
        print(summary.line())
        for item in summary.skipped:
            print(f"  skipped sample {item['token']}: {item['error']}")
