"""The map layers ``car1 prepare --map`` stores per sample: which map expansion files a split
needs, read once per prepare (the workers get the decoded arrays), and each sample's rows: its
geometry near the ego and its rasters under both map protocols on both grids.

The geometry is clipped to a square about the ego that holds every view the loader's BEV
augmentation can reach (:func:`stored_map_half_size`), so an augmented sample is rasterised
from the store alone, without the JSON or the devkit.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from car1_data.conventions import GRID_200, GRID_256, MAP_CLASSES, MAP_LAYERS, MAP_PROTOCOLS
from car1_data.errors import Car1InputError
from car1_data.map_layers import RING_COLUMNS, local_map, local_map_to_arrays, map_view, rasterise_map_grids, TRANSLATION_REACH_SIGMAS, bev_augmentation_reach
from car1_data.nuscenes.map_expansion import MapExpansion, map_expansion_path, read_map_expansion
from car1_data.store.layout import MapCapacity

MAP_MODES = ("auto", "on", "off")
# The BEV augmentation the stored geometry must serve (car1_data.training.augment.BevAugConfig's
# defaults, the CaR1 authors' GlobalRotScaleTrans): any rotation, scale down to 0.9, a Gaussian
# translation of 0.5 m on each axis (map_layers.bev_augmentation_reach: to 8 standard deviations).
# The loader refuses a BEV augmentation that could reach further.
MAP_REACH_MIN_SCALE = 0.9
MAP_REACH_TRANSLATION_STD = (0.5, 0.5)


def stored_map_half_size() -> float:
    """Half-size (m) of the square about the ego that a sample's stored geometry covers: every
    view of the larger grid (256, 102.4 m) that the augmentation above can reach."""
    return bev_augmentation_reach(max(GRID_200.extent, GRID_256.extent), MAP_REACH_MIN_SCALE, MAP_REACH_TRANSLATION_STD)


def resolve_maps(mode: str, dataroot: str | Path, locations: Sequence[str], say=print) -> dict[str, MapExpansion] | None:
    """The decoded map expansions of ``locations`` (the locations the splits' scenes use), or
    None when the store is made without map layers. ``auto``: with them when every location has
    its file (saying which it found); ``on``: a missing or broken file stops prepare before
    anything is written (Car1InputError naming it); ``off``: without."""
    if mode not in MAP_MODES:
        raise Car1InputError(f"--map {mode}: choose one of {', '.join(MAP_MODES)}")
    if mode == "off":
        return None
    wanted = sorted(set(locations))
    paths = {location: map_expansion_path(dataroot, location) for location in wanted}
    missing = [location for location, path in paths.items() if not path.is_file()]
    if mode == "auto" and (missing or not wanted):
        found = [str(paths[loc]) for loc in wanted if loc not in missing]
        say(f"map layers: not stored (--map auto): {', '.join(str(paths[loc]) for loc in missing) or 'no location'} "
            f"missing{'; found ' + ', '.join(found) if found else ''}; --map on requires them")
        return None
    if missing:
        raise Car1InputError(f"{paths[missing[0]]}: map expansion not found (--map on); download the nuScenes map "
                             "expansion v1.3 and unpack it into <dataroot>/maps/, or pass --map off")
    expansions = {location: read_map_expansion(dataroot, location) for location in wanted}
    say(f"map layers: stored, from {', '.join(str(p) for p in paths.values())}")
    return expansions


def map_attrs(capacity: MapCapacity, half_size: float, expansions: dict[str, MapExpansion]) -> dict:
    """attrs car1.map of a store with map layers."""
    return {
        "classes": list(MAP_CLASSES),
        "protocols": list(MAP_PROTOCOLS),
        "layers": list(MAP_LAYERS),
        "ring_columns": list(RING_COLUMNS),
        "vertex_capacity": capacity.vertices,
        "ring_capacity": capacity.rings,
        "half_size": half_size,
        "reach": {"min_scale": MAP_REACH_MIN_SCALE, "max_shift": TRANSLATION_REACH_SIGMAS * math.hypot(*MAP_REACH_TRANSLATION_STD)},
        "files": {location: str(expansion.path) for location, expansion in sorted(expansions.items())},
        "view": "patch centre = ego x, y at t_ref; patch angle = yaw of the ego x axis; patch = the grid's extent",
    }


def map_rows(token: str, ego_to_global: np.ndarray, expansion: MapExpansion, capacity: MapCapacity,
             half_size: float) -> dict[str, np.ndarray]:
    """The map arrays' rows of one sample (layout.map_arrays)."""
    local = local_map(expansion, float(ego_to_global[0, 3]), float(ego_to_global[1, 3]), half_size)
    if local.num_vertices > capacity.vertices or local.num_rings > capacity.rings:
        raise Car1InputError(f"sample {token}: its map geometry within {half_size:.1f} m has {local.num_vertices} vertices "
                             f"and {local.num_rings} rings, more than the store holds ({capacity.vertices}, "
                             f"{capacity.rings}); prepare with --map off, or report it")
    arrays = local_map_to_arrays(local)
    vertices = np.zeros((capacity.vertices, 2), dtype=np.float64)
    vertices[: local.num_vertices] = arrays["map_vertices"]
    rings = np.zeros((capacity.rings, len(RING_COLUMNS)), dtype=np.int32)
    rings[: local.num_rings] = arrays["map_rings"]
    row = {"map/square": arrays["map_square"], "map/vertices": vertices, "map/rings": rings,
           "map/vertex_count": np.int32(local.num_vertices), "map/ring_count": np.int32(local.num_rings)}
    view = map_view(ego_to_global)
    for protocol in MAP_PROTOCOLS:
        grids = (GRID_200, GRID_256)
        for grid, layers in zip(grids, rasterise_map_grids(local, view, grids, protocol)):
            row[f"map/{protocol}_{grid.name}"] = layers
    return row
