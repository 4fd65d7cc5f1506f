"""``car1 demo``: the whole pipeline on an embedded default, on CPU, in a few minutes.

synthesise a small world (with its map expansion) -> prepare train and val stores (with the map
layers) -> train the tiny preset (``--task``: vehicles, the map, or both) -> evaluate on the
held-out scenes -> print the IoU tables and where the pictures are.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import typer
from tqdm import tqdm

from cli.app import app
from cli.common import input_errors_exit_2

DEMO_VERSION = "v1.0-trainval"


@app.command("demo")
@input_errors_exit_2
def demo(
    out: Path = typer.Option(Path("car1-demo"), "--out", help="Work folder: world/, cache/, run/, pictures."),
    scenes: int = typer.Option(5, "--scenes", help="Synthetic scenes (one held out for evaluation)."),
    samples: int = typer.Option(12, "--samples", help="Key frames per scene."),
    epochs: int = typer.Option(4, "--epochs", help="Training epochs of the tiny preset."),
    mode: str = typer.Option("fusion", "--mode", help="fusion, camera or radar."),
    task: str = typer.Option("vehicle", "--task", help="vehicle, map or multitask (vehicles and the map layers the synthetic world's map expansion gives)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the world, the model and the augmentations."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start again in a non-empty --out."),
) -> None:
    """Synthesise a world, prepare it, train the tiny preset, evaluate, print the IoU table."""
    from car1_data.errors import Car1InputError
    from car1_data.store.prepare import PrepareOptions, prepare
    from car1_data.synth import SynthConfig, generate_world
    from car1_data.training.visualize import save_sample_png
    from car1_model.training.evaluate import evaluate, format_table, save_results
    from car1_model.training.train import TrainConfig, train

    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise Car1InputError(f"--out {out}: folder exists and is not empty; pass --overwrite or choose another folder")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = max(1, min(2, os.cpu_count() or 1))
    started = time.perf_counter()

    print(f"[1/4] synthesising {scenes} scenes x {samples} samples (1 scene held out) ...")
    synth_config = SynthConfig(seed=seed, scenes=scenes, samples_per_scene=samples, val_scenes=1, workers=workers,
                               version=DEMO_VERSION)
    with tqdm(total=scenes * samples, unit="sample", desc="synth", dynamic_ncols=True) as bar:
        world = generate_world(out / "world", synth_config, progress=bar.update)

    print("[2/4] preparing train and val stores (7 radar sweeps, images at 0.3 scale for a CPU run) ...")
    summaries = prepare(PrepareOptions(dataroot=str(world), version=DEMO_VERSION, split="train,val", out=str(out / "cache"),
                                       image_scale=0.3, workers=workers))
    for summary in summaries:
        print("      " + summary.line())

    print(f"[3/4] training the tiny preset ({mode}, task {task}) for {epochs} epochs on CPU ...")
    result = train(TrainConfig(cache=str(out / "cache"), out=str(out / "run"), preset="tiny", mode=mode, epochs=epochs,
                               batch_size=2, effective_batch=4, lr=1e-3, workers=1, seed=seed, input_scale=0.4,
                               label_protocol="exact",  # the figures README and benchmarks quote are on exact labels
                               task=task))

    print("[4/4] evaluating on the held-out scene ...")
    results = evaluate(Path(result["out"]) / "best.pt", out / "cache" / "val.zarr", workers=1,
                       gallery=out / "predictions.png")
    save_results(results, out / "eval.json")
    sample_png = save_sample_png(out / "cache" / "val.zarr", 0, out / "val_sample0.png")

    print()
    print(format_table(results))
    print()
    print(f"done in {(time.perf_counter() - started) / 60:.1f} min. Pictures:")
    print(f"  {sample_png}  (a prepared sample: 6 cameras, BEV labels, radar)")
    print(f"  {out / 'predictions.png'}  (predictions against ground truth: the held-out scene's first key frame, "
          "1 radar sweep, beside a sample with full radar history, each titled with its sweep count)")
    if results.get("map_gallery"):
        print(f"  {results['map_gallery']}  (map layers: predicted against true, per class)")
    print(f"  {Path(result['out']) / 'curves.png'}  (training curves)")
    print(f"results: {out / 'eval.json'}; checkpoint: {Path(result['out']) / 'best.pt'}")
