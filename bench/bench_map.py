"""Map layers on synthetic v1.3 map expansions (the real slice has none): rasterisation per sample
against nuscenes-devkit's ``get_map_mask``, and the map expansion reader's time and memory
against the devkit's ``NuScenesMap`` on a file of real size.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_map [--blocks 24x20] [--views 4] [--smoke]

Maps: ``small``, the tests' random map (tests/map_crafting.random_map: ~60 records over a disc of
110 m, the size of the map the issue measured the devkit on) and ``city``, a grid of city blocks
(tests/map_crafting.write_city_map, --blocks) whose file is the size of a real one, with the
layers car1 skips (lane, road_segment, road_block, arcline_path_3) as real files have them.

Rasterisation: the same views (random ego poses on the map, random yaw) for both; the devkit
queries the 7 layers per grid (its MultiLineString loop patched as in tests/test_map_layers.py;
unpatched it raises on these views); car1 cuts the sample's geometry once (``local_map``, what
prepare stores) and rasterises both protocols from it on both grids; every bevfusion raster is
checked equal to the devkit's, cell for cell. Per sample = both grids. Reader: each in a fresh
process, wall time and peak resident memory above the process after its imports.
Writes its section of docs/benchmarks.md (not with --smoke).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.report import machine_line, write_section

ROOT = Path(__file__).resolve().parents[1]
LOCATION = "boston-seaport"

_MEMORY_PROBE = """
import json, resource, sys, time
sys.path.insert(0, {root!r})
{imports}
before = int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize() // 1024  # resident now, KiB
start = time.perf_counter()
{read}
elapsed = time.perf_counter() - start
# the high-water mark of this process image (ru_maxrss would carry the forking parent's across exec)
peak = int(next(ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:")).split()[1])
print(json.dumps({{"seconds": elapsed, "peak_above_imports_mb": (peak - before) / 1024}}))
"""


def read_probe(dataroot: Path, reader: str) -> dict:
    """Time and peak memory of one read of the map in a fresh process."""
    if reader == "car1":
        imports = "from car1_data.nuscenes.map_expansion import read_map_expansion"
        read = f"m = read_map_expansion({str(dataroot)!r}, {LOCATION!r})"
    else:
        imports = "from nuscenes.map_expansion.map_api import NuScenesMap"
        read = f"m = NuScenesMap(dataroot={str(dataroot)!r}, map_name={LOCATION!r})"
    code = _MEMORY_PROBE.format(root=str(ROOT), imports=imports, read=read)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    return json.loads(done.stdout.strip().splitlines()[-1])


def patched_devkit_map(dataroot: Path):
    """The devkit's NuScenesMap with mask_for_lines iterating ``.geoms`` (see tests/test_map_layers.devkit_map)."""
    import cv2
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

    def mask_for_lines(lines, mask):
        for line in (lines.geoms if lines.geom_type == "MultiLineString" else [lines]):
            cv2.polylines(mask, [np.asarray(list(line.coords), np.int32).reshape((-1, 2))], False, 1, 2)
        return mask

    NuScenesMapExplorer.mask_for_lines = staticmethod(mask_for_lines)
    return NuScenesMap(dataroot=str(dataroot), map_name=LOCATION)


def rasterisation(dataroot: Path, views: int, seed: int = 0) -> dict:
    """Mean ms per sample (both grids) of the devkit and of car1, with every bevfusion raster checked."""
    from car1_data.conventions import GRID_200, GRID_256, MAP_LAYERS
    from car1_data.map_layers import MapView, local_map, rasterise_bevfusion, rasterise_exact, reach_half_size
    from car1_data.nuscenes.map_expansion import read_map_expansion

    expansion = read_map_expansion(dataroot, LOCATION)
    nusc_map = patched_devkit_map(dataroot)
    rng = np.random.default_rng(seed)
    lo, hi = expansion.item_bounds[:, :2].min(axis=0), expansion.item_bounds[:, 2:].max(axis=0)
    reach = reach_half_size(GRID_256.extent, min_scale=0.9, max_shift=2.0)
    totals = {"devkit": 0.0, "local_map": 0.0, "bevfusion": 0.0, "exact": 0.0}
    cells = 0
    for _ in range(views):
        x, y = (float(v) for v in rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo)))
        view = MapView(x, y, float(rng.uniform(-math.pi, math.pi)))
        start = time.perf_counter()
        local = local_map(expansion, x, y, reach)
        totals["local_map"] += time.perf_counter() - start
        for grid in (GRID_200, GRID_256):
            patch = view.patch_size(grid)
            start = time.perf_counter()
            masks = nusc_map.explorer.get_map_mask((x, y, patch, patch), view.angle_degrees, list(MAP_LAYERS), (grid.size, grid.size))
            totals["devkit"] += time.perf_counter() - start
            start = time.perf_counter()
            ours = rasterise_bevfusion(local, view, grid)
            totals["bevfusion"] += time.perf_counter() - start
            start = time.perf_counter()
            rasterise_exact(local, view, grid)
            totals["exact"] += time.perf_counter() - start
            theirs = np.concatenate([masks[:5], (masks[5] | masks[6])[None]]).transpose(0, 2, 1)
            if not np.array_equal(ours, theirs):
                raise AssertionError(f"bevfusion differs from the devkit at {view} on grid {grid.name}")
            cells += int(theirs.sum())
    out = {name: 1e3 * t / views for name, t in totals.items()}
    out.update(views=views, items=expansion.num_items, local_items=int(len(np.unique(local.rings[:, 1]))) if local.num_rings else 0,
               drawn_cells=cells)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--blocks", default="24x20", help="the city map's blocks (120 m + a 20 m road each), x by y")
    parser.add_argument("--views", type=int, default=4, help="sample views per map (the devkit takes seconds each on the city map)")
    parser.add_argument("--work", default="/tmp/car1-bench-map")
    parser.add_argument("--smoke", action="store_true", help="a 3x3-block city, 2 views, nothing written")
    args = parser.parse_args()
    from tests.map_crafting import random_map, write_city_map

    blocks = (3, 3) if args.smoke else tuple(int(v) for v in args.blocks.split("x"))
    views = 2 if args.smoke else args.views
    work = Path(args.work)
    small_root, city_root = work / "small", work / f"city-{blocks[0]}x{blocks[1]}"
    random_map(np.random.default_rng(11)).write(small_root)
    city_file = city_root / "maps" / "expansion" / f"{LOCATION}.json"
    if not city_file.exists():
        start = time.perf_counter()
        counts = write_city_map(city_file, blocks)
        print(f"city map written in {time.perf_counter() - start:.1f} s: {counts}", flush=True)
    size_mb = city_file.stat().st_size / 1e6

    rows = {}
    for name, root, n in (("small", small_root, 4 * views), ("city", city_root, views)):
        rows[name] = rasterisation(root, n)
        print(name, rows[name], flush=True)
    reads = {reader: read_probe(city_root, reader) for reader in ("car1", "devkit")}
    print(reads, flush=True)

    small_file = small_root / "maps" / "expansion" / f"{LOCATION}.json"
    load = os.getloadavg()[0]
    lines = [
        "## Map layers: rasterisation against the devkit's get_map_mask, and the map expansion reader (bench/bench_map.py)",
        "",
        f"{machine_line()}, OMP_NUM_THREADS=1, load average {load:.1f} at the end (the cores are shared: compare "
        "within a row), nuscenes-devkit's get_map_mask with its MultiLineString loop patched. Synthetic "
        f"v1.3 maps (the real slice has no map expansion): `small` ({small_file.stat().st_size / 1e3:.0f} KB, "
        f"{rows['small']['items']} record pieces) and `city` ({blocks[0]}x{blocks[1]} blocks, {size_mb:.0f} MB, "
        f"{rows['city']['items']} record pieces of the 7 layers plus the lanes, road segments, road blocks and "
        "arcline paths car1 skips). Milliseconds per sample (both grids, 200 @ 0.5 m and 256 @ 0.4 m), the mean over random "
        "ego poses; every bevfusion raster was equal to the devkit's, cell for cell. car1 cuts a sample's geometry once "
        "(`local_map`, prepare's step; the loader then rasterises augmented samples from it) and rasterises from it.",
        "",
        "| map | samples | devkit get_map_mask, 2 grids | car1 local_map | car1 bevfusion, 2 grids | car1 exact, 2 grids | "
        "devkit / bevfusion | devkit / (local_map + bevfusion + exact) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['views']} | {r['devkit']:.1f} | {r['local_map']:.2f} | {r['bevfusion']:.2f} | {r['exact']:.2f} | "
                     f"**{r['devkit'] / r['bevfusion']:.0f}x** | {r['devkit'] / (r['local_map'] + r['bevfusion'] + r['exact']):.0f}x |")
    lines += [
        "",
        f"Reading the `city` file ({size_mb:.0f} MB), each in a fresh process (peak resident memory above the process after "
        "its imports):",
        "",
        "| reader | seconds | peak memory, MB | peak / file size |",
        "| --- | --- | --- | --- |",
    ]
    for reader, label in (("car1", "car1 read_map_expansion (7 layers, arrays + index)"), ("devkit", "devkit NuScenesMap (json.load + shortcuts)")):
        r = reads[reader]
        lines.append(f"| {label} | {r['seconds']:.1f} | {r['peak_above_imports_mb']:.0f} | {r['peak_above_imports_mb'] / size_mb:.2f} |")
    lines += ["", f"car1 reads {reads['devkit']['seconds'] / reads['car1']['seconds']:.1f}x faster in "
              f"{reads['devkit']['peak_above_imports_mb'] / max(reads['car1']['peak_above_imports_mb'], 1):.1f}x less memory."]
    markdown = "\n".join(lines)
    print(markdown)
    if not args.smoke:
        write_section("map", markdown)


if __name__ == "__main__":
    main()
