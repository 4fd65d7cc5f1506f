"""Which ``--image-format`` is car1 prepare's default: bench_prepare and bench_loader in one
run, then the rule applied to their figures.

    .venv/bin/python -m bench.bench_image_format [--samples 24] [--rounds 1]

The rule (issue 13): the format with the faster prepare (samples per CPU second per worker,
from bench_prepare's slope, on every data set measured), provided its GPU-warp loader path stays at least 10x the devkit on-the-fly
loader on every data set; the ratio is taken at the same parallelism (in process vs in
process, 2 worker processes vs 2, car1's 2 loader threads vs the devkit's 2 processes) and the
best of those three counts. Writes its own section of docs/benchmarks.md; bench_prepare and
bench_loader write theirs.
"""
from __future__ import annotations

import argparse

import numpy as np

from bench import bench_loader, bench_prepare
from bench.report import machine_line, write_section

GOAL = 10.0


def gpu_warp_ratio(rates: dict) -> float:
    """The GPU-warp loader vs the devkit loader at the same parallelism, best of three."""
    return max(rates["stored", 0] / rates["devkit", 0], rates["stored", 2] / rates["devkit", 2],
               rates["stored", "2 threads"] / rates["devkit", 2])


def choose(prepare_results: list[dict], loader_results: dict) -> tuple[str, str, list[str]]:
    """(format, why, table rows)."""
    formats = list(prepare_results[0]["formats"])
    rate = {fmt: [r["formats"][fmt]["car1_rate"] for r in prepare_results] for fmt in formats}
    ratio = {fmt: [gpu_warp_ratio(m["rates"][fmt]) for m in loader_results.values()] for fmt in formats}
    # faster prepare first: on every data set, else by the product of the per-data-set rates
    ranked = sorted(formats, key=lambda f: -float(np.prod(rate[f])))
    lines = []
    for fmt in formats:
        lines.append(f"| `{fmt}` | " + " / ".join(f"{v:.2f}" for v in rate[fmt]) + " | "
                     + " / ".join(f"{v:.1f}x" for v in ratio[fmt]) + f" | {'yes' if min(ratio[fmt]) >= GOAL else 'no'} |")
    for fmt in ranked:
        if min(ratio[fmt]) >= GOAL:
            why = "the faster prepare" + (" that meets the loader goal" if fmt != ranked[0] else ", and it meets the loader goal")
            return fmt, why, lines
    best = max(formats, key=lambda f: min(ratio[f]))
    return best, f"neither meets the {GOAL:.0f}x loader goal on every data set here, so the one whose loader comes closest", lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    prepare_results = bench_prepare.main([])
    loader_results = bench_loader.main(["--samples", str(args.samples), "--rounds", str(args.rounds), "--rss-epochs", "0"])
    chosen, why, rows = choose(prepare_results, loader_results)
    names = " / ".join(r["name"].split(" (")[0] for r in prepare_results)
    markdown = "\n".join([
        "## Default image format (`car1 prepare --image-format`)",
        "",
        f"`bench/bench_image_format.py`: bench_prepare and bench_loader in one run (their sections above hold every "
        f"figure). Rule: the format with the faster prepare, provided its GPU-warp loader path stays at least "
        f"{GOAL:.0f}x the devkit on-the-fly loader on every data set (at the same parallelism, the best of in "
        f"process / 2 processes / 2 loader threads vs 2 processes). {machine_line()}.",
        "",
        f"| format | prepare samples per CPU s per worker, 1 / slope ({names}) | GPU-warp loader vs devkit ({' / '.join(loader_results)}) | >= {GOAL:.0f}x |",
        "| --- | --- | --- | --- |",
        *rows,
        "",
        f"Chosen default: **`{chosen}`** ({why}).",
    ])
    write_section("image_format", markdown)
    print(markdown)


if __name__ == "__main__":
    main()
