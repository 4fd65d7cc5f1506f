"""car1 prepare's time per sample with the map layers on against off (issue 25): the slope of a
line fitted to end-to-end CPU time against samples, as bench/bench_prepare.py fits it.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_prepare_map [--write]

One synthetic world (1 scene of 64 key frames, 7 radar sweeps) with a map expansion of real
density about its ego path (bench/bench_loader_map.world_with_city_map: city blocks of 120 m,
20 m roads, dividers with a node every metre), prepared by one worker at 32 and 64 samples
(whole shards), ``--map off`` and ``--map on`` one after the other at each size, the fastest of
``--repeats`` tries counting (the machine is shared). With maps on, the slope holds the map's
per-sample work (its geometry cut from the map, both protocols rasterised on both grids, the
map arrays written) and the intercept the map expansion's one decode; ``map_rows`` is the map
part of ``prepare_sample`` timed inside the same runs. Writes its section of docs/benchmarks.md
with --write.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from bench.bench_loader_map import world_with_city_map
from bench.bench_prepare import SYNTH_SWEEPS, car1_prepare, fit_line, warm_file_cache
from bench.report import machine_line, publish

SIZES = (32, 64)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from car1_data.synth import SynthConfig

    config = SynthConfig(seed=5, scenes=1, samples_per_scene=max(SIZES), objects_per_scene=40, workers=1)
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as tmp:
        world = world_with_city_map(Path(tmp), config)
        warm_file_cache(world)
        for size in SIZES:
            tries: dict[str, list[dict]] = {"off": [], "on": []}
            for k in range(args.repeats):
                for mode in ("off", "on"):
                    out = Path(tmp) / f"cache-{mode}-{size}-{k}"
                    tries[mode].append(car1_prepare(world, config.version, "all", size, SYNTH_SWEEPS, out, map_mode=mode))
                    shutil.rmtree(out, ignore_errors=True)
            for mode in runs:
                runs[mode].append(min(tries[mode], key=lambda r: r["seconds"]))
    lines_of = {mode: fit_line(SIZES, [r["seconds"] for r in runs[mode]]) for mode in runs}
    map_rows = fit_line(SIZES, [r["map_rows"] for r in runs["on"]])[0]
    sample = {mode: fit_line(SIZES, [r["prepare_sample"] for r in runs[mode]])[0] for mode in runs}
    bytes_per = {mode: (runs[mode][-1]["bytes"] - runs[mode][0]["bytes"]) / (SIZES[-1] - SIZES[0]) for mode in runs}
    off, on = lines_of["off"], lines_of["on"]
    lines = [
        "## Prepare with map layers (bench/bench_prepare_map.py)",
        "",
        f"{machine_line()}; one worker, CPU time; a synthetic world (1 scene, {SYNTH_SWEEPS} sweeps) with a map of real "
        f"density about its path (city blocks, dividers with a node every metre), prepared at {' and '.join(map(str, SIZES))} "
        f"samples, `--map off` and `--map on` one after the other, fastest of {args.repeats}. Slope: a line fitted to "
        "end-to-end CPU seconds against samples; `map_rows`: the map's part of `prepare_sample` (geometry cut from the "
        "map, both protocols on both grids), timed inside the same runs.",
        "",
        "| `--map` | ms per sample (slope) | fixed s (intercept) | of the slope: prepare_sample | of which map_rows | store KB per sample |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| off | {off[0] * 1e3:.1f} | {off[1]:.2f} | {sample['off'] * 1e3:.1f} | | {bytes_per['off'] / 1024:.0f} |",
        f"| on | {on[0] * 1e3:.1f} | {on[1]:.2f} | {sample['on'] * 1e3:.1f} | {map_rows * 1e3:.1f} | {bytes_per['on'] / 1024:.0f} |",
        "",
        f"Slope with maps / without: **{on[0] / off[0]:.2f}x** ({(on[0] - off[0]) * 1e3:+.1f} ms per sample).",
    ]
    if min(off[1], on[1]) < 0:
        lines += ["", "A negative intercept: the shared machine was busier during one size's runs than the other's, so "
                  "the slopes are not to be trusted; run it again."]
    publish("prepare_map", "\n".join(lines), args.write)
    return {"runs": runs, "slope_ratio": on[0] / off[0]}


if __name__ == "__main__":
    main()
