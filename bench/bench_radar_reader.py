"""Radar PCD reader against nuscenes-devkit on the real radar files.

    .venv/bin/python -m bench.bench_radar_reader [--dataroot ../shared/nuscenes-real] [--repeats 3]

Both read every real file (filters disabled, so both decode every point); the best of
``repeats`` full passes is reported. Writes its section of docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from nuscenes.utils.data_classes import RadarPointCloud

from bench.report import machine_line, write_section
from car1_data.nuscenes.radar_pcd import radar_points_to_matrix, read_radar_pcd

DEVKIT_DISABLED = dict(invalid_states=list(range(18)), dynprop_states=list(range(8)), ambig_states=list(range(5)))


def best_pass(read, files, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for path in files:
            read(path)
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataroot", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "nuscenes-real"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    files = sorted(str(p) for p in Path(args.dataroot).glob("samples/RADAR_*/*.pcd"))
    if not files:
        raise SystemExit(f"no radar files under {args.dataroot}/samples/RADAR_*")
    points = sum(len(read_radar_pcd(p)) for p in files)
    for p in files[:3]:  # warm the page cache and imports for both
        RadarPointCloud.from_file(p, **DEVKIT_DISABLED)
    ours = best_pass(read_radar_pcd, files, args.repeats)
    ours_matrix = best_pass(lambda p: radar_points_to_matrix(read_radar_pcd(p)), files, args.repeats)
    devkit = best_pass(lambda p: RadarPointCloud.from_file(p, **DEVKIT_DISABLED), files, args.repeats)
    n = len(files)
    table = (
        f"## Radar PCD reader vs nuscenes-devkit\n\n"
        f"`bench/bench_radar_reader.py`: {n} real radar files ({points} points) from nuscenes-real, "
        f"best of {args.repeats} passes, filters disabled, same run. {machine_line()}.\n\n"
        "| reader | ms / file | speed-up vs devkit |\n| --- | --- | --- |\n"
        f"| nuscenes-devkit `RadarPointCloud.from_file` | {devkit / n * 1e3:.3f} | 1.0x |\n"
        f"| car1 `read_radar_pcd` (structured array) | {ours / n * 1e3:.3f} | {devkit / ours:.1f}x |\n"
        f"| car1 `read_radar_pcd` + (18, N) float64 matrix as the devkit returns | {ours_matrix / n * 1e3:.3f} | {devkit / ours_matrix:.1f}x |\n\n"
        "Values are bit-for-bit equal (tests/test_radar_pcd.py)."
    )
    print(table)
    write_section("radar_reader", table)


if __name__ == "__main__":
    main()
