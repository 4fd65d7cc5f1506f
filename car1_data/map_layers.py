"""A sample's map: the map expansion's geometry near it (:func:`local_map`, plain arrays that the
store keeps) and its rasterisation into car1's BEV cells under the two map protocols of
docs/conventions.md ("Map protocols"), for the sample as stored or augmented (:class:`MapView`).

- ``bevfusion`` (:func:`rasterise_bevfusion`): nuscenes-devkit 1.2.0's
  ``NuScenesMapExplorer.get_map_mask`` (map_api.py) as BEVFusion's ``LoadBEVSegmentation`` and
  the CaR1 authors' copy of it call it: patch centre (x, y), patch angle = the view's yaw in
  degrees, patch = the grid's extent (divided by the view's scale), canvas = the grid's cells;
  transposed to car1's ``[i, j]``; divider = road_divider ∪ lane_divider. The devkit's
  chain on the same geometry (clipped to a square first, which changes no cell): clip to the
  rotated patch, rotate by −angle about the centre, move to the origin, clip to the
  axis-aligned patch, shift by half the patch, scale to the canvas; done faster where that
  draws the same cells (a divider segment by segment, a polygon that crosses the patch
  boundary cut in the patch's frame: rasterise_bevfusion, _polygon_pixels); polygons:
  vertices rounded half to even to int32, per record piece one ``cv2.fillPoly(1)`` with all its
  exteriors then one ``cv2.fillPoly(0)`` with its holes, in map order; lines: coordinates
  truncated to int32, ``cv2.polylines(closed=False, color=1, thickness=2)``, every piece of a
  line the patch cuts in several drawn (the devkit under Shapely 2 raises there instead:
  ``TypeError: 'MultiLineString' object is not iterable`` in ``mask_for_lines``).
- ``exact`` (:func:`rasterise_exact`): a polygon class holds the cells whose centre lies inside
  one of the class's polygons and outside that polygon's holes (the records ``bevfusion`` draws);
  divider holds the cells whose centre lies within MAP_DIVIDER_HALF_WIDTH (0.5 m on the ground:
  the map's metres, so a BEV scale s widens the band to 0.5 s in the augmented frame) of a
  divider line. Plain numpy (a scan-line winding count, a segment distance), so shapely is its
  independent reference in the tests.

Both give (6, n, n) uint8 in MAP_CLASSES order, indexed ``[class, i, j]`` as ``target_*``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from car1_data.conventions import MAP_CLASS_LAYERS, MAP_CLASSES, MAP_DIVIDER_HALF_WIDTH, MAP_LAYERS, MAP_LINE_LAYERS, BevGrid
from car1_data.errors import Car1InputError
from car1_data.nuscenes.map_expansion import MapExpansion, gather_rings, polygons_from_rings, vertex_ranges

# columns of LocalMap.rings
RING_COLUMNS: tuple[str, ...] = ("layer", "piece", "part", "kind", "first", "count")
RING_EXTERIOR, RING_HOLE, RING_LINE = 0, 1, 2  # values of the ``kind`` column
_LINE_LAYER_IDS = tuple(MAP_LAYERS.index(name) for name in MAP_LINE_LAYERS)
_CLASS_LAYER_IDS = tuple(tuple(MAP_LAYERS.index(layer) for layer in MAP_CLASS_LAYERS[c]) for c in MAP_CLASSES)
_LAYER_CLASS = np.array([next(c for c, ids in enumerate(_CLASS_LAYER_IDS) if k in ids) for k in range(len(MAP_LAYERS))])
_POLYGON, _LINESTRING = 3, 1  # shapely type ids


# --------------------------------------------------------------------------- local geometry


@dataclass(frozen=True)
class LocalMap:
    """The map expansion's geometry clipped to the square of half-size ``half_size`` about
    (x, y) (global frame, metres; ``half_size`` inf: not clipped).

    ``vertices`` (V, 2) float64: x, y in the global frame, metres.
    ``rings`` (R, 6) int32, columns RING_COLUMNS:
      ``layer``: index into MAP_LAYERS;
      ``piece``: the record piece (item of the MapExpansion) the ring comes from; rings are in
      map order (by piece), which is the devkit's drawing order within a layer;
      ``part``: the polygon or line part of the clipped piece (a clip may cut a piece into
      several), numbered 0, 1, ... over the LocalMap; a hole's part is its exterior's;
      ``kind``: RING_EXTERIOR, RING_HOLE (after its exterior) or RING_LINE;
      ``first``, ``count``: its vertices ``vertices[first:first + count]``; polygon rings are
      closed (the first vertex repeated last), lines are not.
    """

    x: float
    y: float
    half_size: float
    vertices: np.ndarray
    rings: np.ndarray

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_rings(self) -> int:
        return len(self.rings)


def reach_half_size(extent: float, min_scale: float = 1.0, max_shift: float = 0.0) -> float:
    """Half-size of the square about the ego that holds every view a BEV augmentation can reach
    on a grid of ``extent`` metres: a patch of extent / scale rotated by any angle (its corner at
    √2 times its half-size), its centre moved by up to ``max_shift`` / scale metres (the
    augmentation's translation), plus the divider band (``exact``) and 0.5 m to spare."""
    return (extent / 2.0 * math.sqrt(2.0) + max_shift) / min_scale + MAP_DIVIDER_HALF_WIDTH + 0.5


TRANSLATION_REACH_SIGMAS = 8  # a Gaussian translation past 8 standard deviations: probability below 1e-15


def bev_augmentation_reach(extent: float, min_scale: float, translation_std_xy: tuple[float, float]) -> float:
    """:func:`reach_half_size` of a BEV augmentation of any rotation, scale down to ``min_scale``
    and a Gaussian translation of these standard deviations (x, y, metres), taken as reaching
    TRANSLATION_REACH_SIGMAS of them: what prepare stores and what the loader checks against it."""
    return reach_half_size(extent, min_scale, TRANSLATION_REACH_SIGMAS * math.hypot(*translation_std_xy))


def local_map(expansion: MapExpansion, x: float, y: float, half_size: float | None) -> LocalMap:
    """The records whose geometry meets the axis-aligned square of half-size ``half_size``
    metres about global (x, y), clipped to it (shapely ``intersection``, as the devkit clips);
    ``half_size`` None: every record, unclipped. Polygons of layers other than drivable_area that
    shapely finds invalid are left out, as the devkit leaves them out; the clipped polygons are
    all valid (the overlay's output: checked). What the clip leaves of
    lower dimension (a point where a line touches the square) is dropped."""
    if half_size is None or not math.isfinite(half_size):
        items = np.arange(expansion.num_items, dtype=np.int64)
        square = None
        half_size = math.inf
    else:
        items = expansion.items_near(x - half_size, y - half_size, x + half_size, y + half_size)
        square = shapely.box(x - half_size, y - half_size, x + half_size, y + half_size)
    drawn = expansion.item_valid[items] | (expansion.item_layer[items] == MAP_LAYERS.index("drivable_area"))
    items = items[drawn]  # the devkit's choice: invalid polygons skipped, except drivable_area's
    is_line = np.isin(expansion.item_layer[items], _LINE_LAYER_IDS)
    pieces = np.empty(len(items), dtype=object)
    for wanted, build in ((~is_line, _item_polygons), (is_line, _item_lines)):
        if wanted.any():
            pieces[wanted] = build(expansion, items[wanted])
    if square is not None and len(items):
        try:
            pieces = shapely.intersection(pieces, square)
        except shapely.errors.GEOSException as err:
            bad = _first_failing(pieces, square)
            raise Car1InputError(
                f"{expansion.path}: {MAP_LAYERS[expansion.item_layer[items[bad]]]} record "
                f"{expansion.item_token[items[bad]].decode()} cannot be clipped ({err}); the record's polygon is broken: "
                "re-download the map expansion v1.3") from None
        # GEOS's overlay returns valid polygons whenever it succeeds, even from invalid input;
        # the loader relies on it (_bevfusion_geometry), so a clip that did not is refused here
        drivable = np.flatnonzero(expansion.item_layer[items] == MAP_LAYERS.index("drivable_area"))
        invalid = drivable[~shapely.is_valid(pieces[drivable])]
        if len(invalid):
            raise Car1InputError(
                f"{expansion.path}: drivable_area record {expansion.item_token[items[invalid[0]]].decode()}: its clip to "
                f"the square about ({x:.1f}, {y:.1f}) is not a valid polygon; the record's polygon is broken: "
                "re-download the map expansion v1.3")
    vertices, rings = _ring_table(pieces, expansion.item_layer[items], items)
    return LocalMap(float(x), float(y), float(half_size), vertices, rings)


def _item_polygons(expansion: MapExpansion, items: np.ndarray) -> np.ndarray:
    rings = np.concatenate([np.arange(expansion.item_rings[k], expansion.item_rings[k + 1]) for k in items])
    owner = np.repeat(np.arange(len(items)), np.diff(expansion.item_rings)[items])
    return polygons_from_rings(expansion.vertices, expansion.ring_vertices, rings, owner)


def _item_lines(expansion: MapExpansion, items: np.ndarray) -> np.ndarray:
    idx, owner = gather_rings(expansion.ring_vertices, expansion.item_rings[items])  # a line item has one ring
    return shapely.linestrings(expansion.vertices[idx], indices=owner)


def _first_failing(pieces: np.ndarray, square) -> int:
    for k, piece in enumerate(pieces):
        try:
            shapely.intersection(piece, square)
        except shapely.errors.GEOSException:
            return k
    return 0


def _ring_table(pieces: np.ndarray, layers: np.ndarray, piece_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, rings) of the polygon parts of polygon pieces and the line parts of line pieces."""
    parts, owner = shapely.get_parts(pieces, return_index=True)
    types = shapely.get_type_id(parts)
    line_piece = np.isin(layers[owner], _LINE_LAYER_IDS)
    keep = np.where(line_piece, types == _LINESTRING, types == _POLYGON) & ~shapely.is_empty(parts)
    parts, owner, line_piece = parts[keep], owner[keep], line_piece[keep]
    part_no = np.arange(len(parts))
    # polygon parts: their rings (exterior first); line parts: themselves
    polygon_rings, ring_part = shapely.get_rings(parts[~line_piece], return_index=True)
    ring_part = part_no[~line_piece][ring_part]
    is_exterior = np.ones(len(ring_part), dtype=bool)
    is_exterior[1:] = ring_part[1:] != ring_part[:-1]
    all_rings = np.concatenate([polygon_rings, parts[line_piece]])
    ring_part = np.concatenate([ring_part, part_no[line_piece]])
    kind = np.concatenate([np.where(is_exterior, RING_EXTERIOR, RING_HOLE), np.full(int(line_piece.sum()), RING_LINE)])
    order = np.argsort(ring_part, kind="stable")  # back into map order (polygon pieces precede line pieces anyway)
    all_rings, ring_part, kind = all_rings[order], ring_part[order], kind[order]
    vertices, ring_of_vertex = shapely.get_coordinates(all_rings, return_index=True)
    count = np.bincount(ring_of_vertex, minlength=len(all_rings))
    first = np.cumsum(count) - count
    piece = owner[ring_part]
    rings = np.stack([layers[piece], piece_ids[piece], ring_part, kind, first, count], axis=1).astype(np.int32)
    return np.ascontiguousarray(vertices, dtype=np.float64), rings.reshape(-1, len(RING_COLUMNS))


def local_map_counts(local: LocalMap) -> dict[str, int]:
    """The sizes of :func:`local_map_to_arrays`'s variable-length arrays (for store capacities)."""
    return {"vertices": local.num_vertices, "rings": local.num_rings}


def local_map_to_arrays(local: LocalMap) -> dict[str, np.ndarray]:
    """The LocalMap as three arrays: ``map_square`` (3,) float64 = x, y, half_size (metres,
    global; half_size inf: unclipped), ``map_vertices`` (V, 2) float64 (global, metres) and
    ``map_rings`` (R, 6) int32 (columns RING_COLUMNS; ``first`` indexes map_vertices)."""
    return {
        "map_square": np.array([local.x, local.y, local.half_size], dtype=np.float64),
        "map_vertices": np.ascontiguousarray(local.vertices, dtype=np.float64).reshape(-1, 2),
        "map_rings": np.ascontiguousarray(local.rings, dtype=np.int32).reshape(-1, len(RING_COLUMNS)),
    }


def local_map_from_arrays(arrays: dict[str, np.ndarray]) -> LocalMap:
    """The LocalMap that :func:`local_map_to_arrays` gave these arrays (read back from a store:
    a ring pointing past the vertices is refused)."""
    square = np.asarray(arrays["map_square"], dtype=np.float64).reshape(3)
    vertices = np.asarray(arrays["map_vertices"], dtype=np.float64).reshape(-1, 2)
    rings = np.asarray(arrays["map_rings"], dtype=np.int32).reshape(-1, len(RING_COLUMNS))
    if len(rings) and (rings[:, 4].min() < 0 or (rings[:, 4].astype(np.int64) + rings[:, 5]).max() > len(vertices)):
        raise ValueError("map_rings points past map_vertices: the arrays are not one LocalMap")
    if len(rings) and rings[:, 5].min() < 2:
        raise ValueError("map_rings has a ring of fewer than 2 vertices: the arrays are not one LocalMap")
    return LocalMap(float(square[0]), float(square[1]), float(square[2]), vertices, rings)


# --------------------------------------------------------------------------- views


@dataclass(frozen=True)
class MapView:
    """Where a BEV grid lies on the map: its centre (x, y) in the global frame (metres), the yaw
    (radians, counter-clockwise from global x) of its x axis (cell index i), its BEV scale (the
    grid covers extent / scale metres of ground: a scale above 1 zooms in) and mirror flips of
    i (``flip_x``) and j (``flip_y``), applied to the unflipped raster (exact on car1's grids,
    which are centred on the view)."""

    x: float
    y: float
    yaw: float
    scale: float = 1.0
    flip_x: bool = False
    flip_y: bool = False

    @property
    def angle_degrees(self) -> float:
        """The devkit's patch angle, computed as BEVFusion computes it (yaw / π · 180)."""
        return self.yaw / np.pi * 180

    def patch_size(self, grid: BevGrid) -> float:
        """The devkit's patch height and width for ``grid``: metres of ground the grid covers."""
        return grid.extent / self.scale


def _rotation2(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def map_view(ego_to_global: np.ndarray, bev_transform: np.ndarray | None = None,
             flips: tuple[bool, bool] | None = None) -> MapView:
    """The view of a sample whose ref frame is ``ego_to_global`` (4x4) after the BEV augmentation
    ``bev_transform`` M (4x4, car1_data.training.augment.bev_transform: translation · rotation ·
    isotropic scale · flips; None: the identity), as BEVFusion's LoadBEVSegmentation finds its
    patch: A = ego_to_global · M⁻¹; centre = A's translation (x, y); yaw = the heading of A's
    image of the view's x axis (M's flips undone first; pitch and roll enter only through that
    heading); scale = √|det| of M's xy part. On a level pose the grid's cell at augmented q then
    shows the map at global ``ego_to_global · M⁻¹ · q``. ``flips`` (flip_x, flip_y): the flips M
    was built with; None: none where M keeps orientation, flip_x where it mirrors (a y flip is an
    x flip and a half turn, and the devkit's rounding is not symmetric under a half turn, so pass
    the flips that were drawn)."""
    E = np.asarray(ego_to_global, dtype=np.float64)
    M = np.eye(4) if bev_transform is None else np.asarray(bev_transform, dtype=np.float64)
    linear = M[:2, :2]
    det = float(np.linalg.det(linear))
    if flips is None:
        flips = (det < 0, False)
    flip = np.diag([-1.0 if flips[0] else 1.0, -1.0 if flips[1] else 1.0])
    rotation_scale = linear @ flip  # M = T · R(φ) · s · F: this is R(φ) · s
    scale = math.sqrt(abs(det))
    phi = math.atan2(rotation_scale[1, 0], rotation_scale[0, 0])
    if scale == 0 or not np.allclose(rotation_scale / scale, _rotation2(phi), atol=1e-9):
        raise ValueError(f"bev transform {M[:2].tolist()}: its xy part is not a rotation, isotropic scale and the flips {flips}")
    A = E @ np.linalg.inv(M)
    axis = A[:3, :3] @ np.array([flip[0, 0], 0.0, 0.0])  # where the view's (unflipped) x axis points
    return MapView(float(A[0, 3]), float(A[1, 3]), math.atan2(axis[1], axis[0]), scale, bool(flips[0]), bool(flips[1]))


def _check_grid(grid: BevGrid) -> None:
    half = grid.extent / 2.0
    if abs(grid.x0 + half) > 1e-9 or abs(grid.y0 + half) > 1e-9:
        raise ValueError(f"grid {grid.name}: map rasterisation needs a grid centred on the view (x0 = y0 = -extent / 2)")


def _flipped(masks: np.ndarray, view: MapView) -> np.ndarray:
    """(C, n, n) masks mirrored along i (flip_x) and / or j (flip_y), in place (cv2: fast)."""
    code = {(True, False): 0, (False, True): 1, (True, True): -1}.get((view.flip_x, view.flip_y))
    if code is not None:
        for mask in masks:
            cv2.flip(mask.copy(), code, dst=mask)
    return masks


# --------------------------------------------------------------------------- bevfusion


def _affine_coords(coords: np.ndarray, a: float, b: float, d: float, e: float, xoff: float, yoff: float) -> np.ndarray:
    """x' = a x + b y + xoff, y' = d x + e y + yoff on (N, 2) coordinates, in the order of
    operations of shapely.affinity.affine_transform (so the same doubles come out)."""
    x, y = coords[:, 0], coords[:, 1]
    out = np.empty((len(coords), 2))
    out[:, 0] = a * x + b * y + xoff
    out[:, 1] = d * x + e * y + yoff
    return out


def _affine(geoms: np.ndarray, *matrix: float) -> np.ndarray:
    """:func:`_affine_coords` on every coordinate of ``geoms``."""
    return shapely.transform(geoms, lambda coords: _affine_coords(coords, *matrix))


def _rotation_about(angle_degrees: float, x0: float, y0: float) -> tuple[float, ...]:
    """The matrix of shapely.affinity.rotate(·, angle_degrees, origin=(x0, y0)), built as it builds it."""
    angle = angle_degrees * math.pi / 180.0
    c, s = math.cos(angle), math.sin(angle)
    c = 0.0 if abs(c) < 2.5e-16 else c
    s = 0.0 if abs(s) < 2.5e-16 else s
    return c, -s, s, c, x0 - x0 * c + y0 * s, y0 - x0 * s - y0 * c


def _rotate_about(geoms: np.ndarray, angle_degrees: float, x0: float, y0: float) -> np.ndarray:
    """shapely.affinity.rotate(geoms, angle_degrees, origin=(x0, y0))."""
    return _affine(geoms, *_rotation_about(angle_degrees, x0, y0))


def _canvas_coords(coords: np.ndarray, view: MapView, patch: float, canvas: int) -> np.ndarray:
    """The devkit's chain from global coordinates to canvas pixels for points inside the patch
    (which its clips leave as they are): rotate by −angle about the centre, move to the
    origin, shift by half the patch, scale to the canvas; the same operations as
    :func:`_to_canvas`, so the same doubles."""
    return _patch_to_canvas(_to_patch_origin(coords, view), patch, canvas)


def _to_patch_origin(coords: np.ndarray, view: MapView) -> np.ndarray:
    """The devkit's rotation by −angle about the view's centre, then its move to the origin,
    fused: its second step's matrix is the identity, so ``1.0 x + 0.0 y + xoff`` is ``x + xoff``
    exactly (the same doubles as the two steps of :func:`_affine_coords`)."""
    a, b, d, e, xoff, yoff = _rotation_about(-view.angle_degrees, view.x, view.y)
    x, y = coords[:, 0], coords[:, 1]
    out = np.empty((len(coords), 2))
    u, v = out[:, 0], out[:, 1]
    np.multiply(x, a, out=u)
    u += b * y
    u += xoff
    u += -view.x
    np.multiply(x, d, out=v)
    v += e * y
    v += yoff
    v += -view.y
    return out


def _patch_to_canvas(coords: np.ndarray, patch, canvas) -> np.ndarray:
    """The devkit's shift by half the patch, then its scale to the canvas, fused as
    :func:`_to_patch_origin` (``k x + 0.0 y + 0.0`` is ``k x`` exactly); ``patch`` and ``canvas``
    scalars or (N, 1) arrays, one per coordinate."""
    out = coords + (-0.0 + patch / 2.0)
    out *= canvas / patch
    return out


def _pieces(local: LocalMap, polygon: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(geometries, layer, piece id) of the LocalMap's polygon or line pieces, one
    MultiPolygon / MultiLineString per piece, in map order."""
    rings = local.rings
    sel = rings[:, 3] != RING_LINE if polygon else rings[:, 3] == RING_LINE
    rings = rings[sel]
    if not len(rings):
        return np.empty(0, dtype=object), np.zeros(0, np.int32), np.zeros(0, np.int32)
    idx, ring_of_vertex = _ring_vertex_index(rings)
    piece_start = np.flatnonzero(np.append(True, rings[1:, 1] != rings[:-1, 1]))
    piece_of_ring = np.cumsum(np.append(True, rings[1:, 1] != rings[:-1, 1])) - 1
    if polygon:
        part_of_ring = np.cumsum(np.append(True, rings[1:, 2] != rings[:-1, 2])) - 1
        linear = shapely.linearrings(local.vertices[idx], indices=ring_of_vertex)
        parts = shapely.polygons(linear, indices=part_of_ring)
        part_first_ring = np.flatnonzero(np.append(True, rings[1:, 2] != rings[:-1, 2]))
        geoms = shapely.multipolygons(parts, indices=piece_of_ring[part_first_ring])
    else:
        parts = shapely.linestrings(local.vertices[idx], indices=ring_of_vertex)
        geoms = shapely.multilinestrings(parts, indices=piece_of_ring)
    return geoms, rings[piece_start, 0], rings[piece_start, 1]


def _ring_vertex_index(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertex indices, ring of each) of LocalMap rings."""
    return vertex_ranges(rings[:, 4], rings[:, 5])


@dataclass(frozen=True)
class _BevfusionGeometry:
    """A LocalMap as ``bevfusion`` draws it, built once for every grid of a sample: the polygon
    pieces as shapely geometry (one MultiPolygon per record piece, map order) with their layer
    and bounds, and the divider lines as plain segments (``line_points`` (V, 2) global; segment k
    runs from ``line_points[segment_start[k]]`` to the next point)."""

    polygons: np.ndarray
    polygon_layers: np.ndarray
    polygon_bounds: np.ndarray
    polygon_valid: np.ndarray  # shapely's is_valid (drivable_area's unclipped; the other layers' invalid polygons are not kept)
    line_points: np.ndarray
    segment_start: np.ndarray


def _bevfusion_geometry(local: LocalMap) -> _BevfusionGeometry:
    polygons, layers, _ = _pieces(local, polygon=True)
    lines = local.rings[local.rings[:, 3] == RING_LINE]
    idx, ring = _ring_vertex_index(lines)
    valid = np.ones(len(polygons), dtype=bool)
    drivable = layers == MAP_LAYERS.index("drivable_area")
    if drivable.any() and not math.isfinite(local.half_size):  # a clipped LocalMap's polygons are valid (local_map)
        valid[drivable] = shapely.is_valid(polygons[drivable])
    return _BevfusionGeometry(polygons, layers, shapely.bounds(polygons).reshape(-1, 4), valid, local.vertices[idx],
                              np.flatnonzero(ring[:-1] == ring[1:]))


@dataclass(frozen=True)
class _Patches:
    """The devkit's patch of each grid rasterised at one view: its side (metres, ``sides``), its
    canvas (cells), and the patch rotated by the view's angle about its centre (``rotated``,
    prepared), one entry per grid."""

    sides: np.ndarray
    canvases: np.ndarray
    rotated: np.ndarray


def _patches(view: MapView, grids: tuple[BevGrid, ...]) -> _Patches:
    sides = np.array([view.patch_size(grid) for grid in grids], dtype=np.float64)
    rotated = np.empty(len(grids), dtype=object)
    rotated[:] = [_rotated_patch(view, float(side)) for side in sides]
    return _Patches(sides, np.array([grid.size for grid in grids], dtype=np.int64), rotated)


def _transform_each(geoms: np.ndarray, grid_of: np.ndarray, transformation) -> np.ndarray:
    """shapely.transform of ``geoms`` with ``transformation(coords, grid of each coordinate)``:
    one call for the geometries of every grid (the same doubles as one call per grid)."""
    out = np.array(geoms, dtype=object)  # set_coordinates writes into this copy
    coords, which = shapely.get_coordinates(out, return_index=True)
    return shapely.set_coordinates(out, transformation(coords, grid_of[which]))


def _patch_to_canvas_each(coords: np.ndarray, patches: _Patches, grid_of_coord: np.ndarray) -> np.ndarray:
    """:func:`_patch_to_canvas` with each coordinate's own grid (its operations, elementwise)."""
    return _patch_to_canvas(coords, patches.sides[grid_of_coord, None], patches.canvases[grid_of_coord, None])


def _to_canvas(geoms: np.ndarray, grid_of: np.ndarray, view: MapView, patches: _Patches) -> tuple[np.ndarray, np.ndarray]:
    """The devkit's chain from global geometry to canvas pixels, geometry k on grid
    ``grid_of[k]``, every grid in the same shapely calls; returns (geometries, which of the
    inputs they are), the empty ones dropped where the devkit drops them."""
    # a piece in the patch's interior is its own intersection with it (no edge crosses, so the
    # overlay gives its very vertices back): the overlay, the slow step, only where an edge crosses
    clipped = np.array(geoms, dtype=object)
    rotated = patches.rotated[grid_of]
    crossing = ~shapely.contains_properly(rotated, geoms)
    clipped[crossing] = shapely.intersection(geoms[crossing], rotated[crossing])
    kept = np.flatnonzero(~shapely.is_empty(clipped))
    # each shapely.transform call rebuilds every geometry: the devkit's steps applied in turn
    # within one call give the same doubles
    local = shapely.transform(clipped[kept], lambda coords: _to_patch_origin(coords, view))
    half = patches.sides[grid_of[kept]] / 2.0
    bounds = shapely.bounds(local)  # likewise for the devkit's second clip, to the axis-aligned patch
    crossing = (bounds[:, 0] < -half) | (bounds[:, 1] < -half) | (bounds[:, 2] > half) | (bounds[:, 3] > half)
    if crossing.any():
        h = half[crossing]
        local[crossing] = shapely.intersection(local[crossing], shapely.box(-h, -h, h, h))
    again = ~shapely.is_empty(local)
    local, kept = local[again], kept[again]
    return _transform_each(local, grid_of[kept], lambda coords, g: _patch_to_canvas_each(coords, patches, g)), kept


# a point this far (metres) inside the patch is inside it for shapely too (its rotation errs by ~1e-13 m)
_INSIDE_MARGIN = 1e-6


def _split_segments(geometry: _BevfusionGeometry, view: MapView, patch: float) -> tuple[np.ndarray, np.ndarray]:
    """(inside, crossing): the divider segments strictly inside the rotated patch and those that
    may meet its boundary (indices into segment_start); the rest lie beyond one of its sides."""
    d = geometry.line_points - np.array([view.x, view.y])
    c, s = math.cos(view.yaw), math.sin(view.yaw)
    u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c  # the patch's own axes
    half = patch / 2.0
    inside_point = (np.abs(u) < half - _INSIDE_MARGIN) & (np.abs(v) < half - _INSIDE_MARGIN)
    a, b = geometry.segment_start, geometry.segment_start + 1
    inside = inside_point[a] & inside_point[b]
    beyond = ((np.minimum(u[a], u[b]) > half + _INSIDE_MARGIN) | (np.maximum(u[a], u[b]) < -half - _INSIDE_MARGIN)
              | (np.minimum(v[a], v[b]) > half + _INSIDE_MARGIN) | (np.maximum(v[a], v[b]) < -half - _INSIDE_MARGIN))
    return np.flatnonzero(inside), np.flatnonzero(~inside & ~beyond)


def _inside_runs(geometry: _BevfusionGeometry, inside: np.ndarray, view: MapView, patch: float, canvas: int) -> list[np.ndarray]:
    """The runs of consecutive divider segments strictly inside the patch as canvas polylines
    (int32, truncated as the devkit truncates), through the devkit's arithmetic as plain coordinates."""
    if not len(inside):
        return []
    starts = geometry.segment_start[inside]
    breaks = np.flatnonzero(np.diff(starts) != 1) + 1  # consecutive segments chain into runs
    run_first = starts[np.append(0, breaks)]
    run_points = np.diff(np.append(np.append(0, breaks), len(starts))) + 1
    idx, _ = vertex_ranges(run_first, run_points)
    pixels = _canvas_coords(geometry.line_points[idx], view, patch, canvas).astype(np.int32)
    return np.split(pixels, np.cumsum(run_points)[:-1])


def _crossing_lines(geometry: _BevfusionGeometry, crossing: list[np.ndarray], view: MapView,
                    patches: _Patches) -> list[list[np.ndarray]]:
    """Per grid, the canvas polylines (int32, truncated) of the divider segments that may meet
    its patch's boundary (``crossing[g]``, indices into segment_start), each a 2-point line
    through the devkit's clips, every grid in the same shapely calls."""
    lines: list[list[np.ndarray]] = [[] for _ in crossing]
    ends = geometry.segment_start[np.concatenate(crossing)]
    if not len(ends):
        return lines
    grid_of = np.repeat(np.arange(len(crossing)), [len(c) for c in crossing])
    segments = shapely.linestrings(np.stack([geometry.line_points[ends], geometry.line_points[ends + 1]], axis=1))
    pixels, kept = _to_canvas(segments, grid_of, view, patches)
    parts, part_of = shapely.get_parts(pixels, return_index=True)
    keep = (shapely.get_type_id(parts) == _LINESTRING) & ~shapely.is_empty(parts)
    parts, part_grid = parts[keep], grid_of[kept[part_of[keep]]]
    coords, line_of_coord = shapely.get_coordinates(parts, return_index=True)
    for line, grid in zip(np.split(coords.astype(np.int32), np.cumsum(np.bincount(line_of_coord, minlength=len(parts)))[:-1]),
                          part_grid.tolist()):
        lines[grid].append(line)
    return lines


def _polygons_meeting(geometry: _BevfusionGeometry, view: MapView, patch: float) -> np.ndarray:
    """The polygon pieces whose bounds meet those of the rotated patch (the others' intersection is empty)."""
    lo, hi = geometry.polygon_bounds[:, :2], geometry.polygon_bounds[:, 2:]
    reach = patch / 2.0 * (abs(math.cos(view.yaw)) + abs(math.sin(view.yaw))) + 1e-6
    return np.flatnonzero((lo[:, 0] <= view.x + reach) & (hi[:, 0] >= view.x - reach)
                          & (lo[:, 1] <= view.y + reach) & (hi[:, 1] >= view.y - reach))


def rasterise_bevfusion(local: LocalMap, view: MapView, grid: BevGrid) -> np.ndarray:
    """(6, n, n) uint8 in MAP_CLASSES order, ``[class, i, j]``: the devkit's get_map_mask at
    ``view`` on ``grid`` (module docstring), transposed to car1's cells, then flipped as the view
    says (:func:`rasterise_bevfusion_grids` on one grid)."""
    return rasterise_bevfusion_grids(local, view, (grid,))[0]


def rasterise_bevfusion_grids(local: LocalMap, view: MapView, grids: tuple[BevGrid, ...]) -> list[np.ndarray]:
    """:func:`rasterise_bevfusion` on each of ``grids``, the shapely work of every grid done in
    the same calls (the sample's geometry built once, each shapely call's fixed cost paid once).

    Dividers: the segments that may meet the patch's boundary go through the devkit's clips (one
    shapely call per operation; a segment as a 2-point line), the segments strictly inside it
    through the same arithmetic as plain coordinates. That draws the devkit's cells: its clip of
    a line is segment by segment (the overlay keeps every vertex inside the patch and computes a
    crossing point from the one segment and patch edge it lies on), and cv2.polylines of a line
    draws the union of what it draws for its pieces (each segment a 2-pixel band with a round cap
    at both of its vertices). Polygons: see :func:`_polygon_pixels`."""
    for grid in grids:
        _check_grid(grid)
    geometry = _bevfusion_geometry(local)
    patches = _patches(view, grids)
    fills = _polygon_pixels(geometry, view, patches)
    split = [_split_segments(geometry, view, float(side)) for side in patches.sides]
    crossing_lines = _crossing_lines(geometry, [crossing for _, crossing in split], view, patches)
    out = []
    for g, grid in enumerate(grids):
        n = grid.size
        canvas = np.zeros((len(MAP_CLASSES), n, n), dtype=np.uint8)  # the devkit's [class, row = local y, col = local x]
        for piece in sorted(fills[g]):  # per record piece, in map order: its exteriors filled with 1 in one call, then its holes with 0
            mask = canvas[_LAYER_CLASS[geometry.polygon_layers[piece]]]
            exteriors, holes = fills[g][piece]
            if exteriors:
                cv2.fillPoly(mask, exteriors, 1)
            if holes:
                cv2.fillPoly(mask, holes, 0)
        lines = _inside_runs(geometry, split[g][0], view, float(patches.sides[g]), n) + crossing_lines[g]
        if lines:  # every divider piece 2 px wide, from truncated coordinates (the union: one call)
            cv2.polylines(canvas[MAP_CLASSES.index("divider")], lines, False, 1, 2)
        raster = np.empty_like(canvas)
        for c in range(len(MAP_CLASSES)):
            cv2.transpose(canvas[c], dst=raster[c])  # [row = local y, col = local x] -> car1's [i = x, j = y]
        out.append(_flipped(raster, view))
    return out


def _polygon_pixels(geometry: _BevfusionGeometry, view: MapView, patches: _Patches) -> list[dict[int, tuple[list, list]]]:
    """Per grid, piece -> (exterior rings, hole rings) in canvas pixels (int32, rounded half to
    even as the devkit's np.array(coords).round()) of the polygon pieces its patch meets.

    Pieces inside the patch and invalid ones (drivable_area's, which the devkit draws) take the
    devkit's chain as it is (:func:`_to_canvas`). A valid piece that crosses the patch's boundary
    is moved into the patch's frame first and cut there by shapely.clip_by_rect (GEOS's
    rectangle clipper, ~20x faster than its overlay, which costs ~1 µs a vertex): P ∩ C is the
    same region; its vertices inside the patch are the same doubles (the same rotation applied
    to them); the crossing points lie on the same patch sides, computed in the rotated frame
    rather than before the rotation (they differ in the last bits: a cell changes only where one
    lies within ~1e-12 px of a rounding boundary, x.5); corners round to the canvas corners
    either way; and the fill does not see the rest: cv2.fillPoly's cells are a function of the
    edges one call receives (each drawn as a line normalised left to right, the fill even-odd
    between the edges met on a row), not of how they chain into rings, their direction or first
    vertex, and both clippers keep as holes exactly P's holes inside the patch untouched. The
    devkit's second clip, to the axis-aligned patch after the rotation, then has nothing to cut."""
    near = [_polygons_meeting(geometry, view, float(side)) for side in patches.sides]
    pieces = np.concatenate(near)
    fills: list[dict[int, tuple[list, list]]] = [{} for _ in near]
    if not len(pieces):
        return fills
    grid_of = np.repeat(np.arange(len(near)), [len(k) for k in near])
    polygons = geometry.polygons[pieces]
    crossing = ~shapely.contains_properly(patches.rotated[grid_of], polygons) & geometry.polygon_valid[pieces]
    pixels, piece_of, piece_grid = [], [], []
    if (~crossing).any():
        drawn, kept = _to_canvas(polygons[~crossing], grid_of[~crossing], view, patches)
        pixels.append(drawn)
        piece_of.append(pieces[~crossing][kept])
        piece_grid.append(grid_of[~crossing][kept])
    if crossing.any():
        # the rotation into the patch's frame is the same for every grid: done once per piece
        cut, cut_of = np.unique(pieces[crossing], return_inverse=True)
        local = shapely.transform(geometry.polygons[cut], lambda coords: _to_patch_origin(coords, view))[cut_of.ravel()]
        cut_grid = grid_of[crossing]
        clipped = np.empty(len(local), dtype=object)
        for g, side in enumerate(patches.sides.tolist()):
            on = cut_grid == g
            if on.any():
                clipped[on] = shapely.clip_by_rect(local[on], -side / 2.0, -side / 2.0, side / 2.0, side / 2.0)
        kept = np.flatnonzero(~shapely.is_empty(clipped))
        pixels.append(_transform_each(clipped[kept], cut_grid[kept], lambda coords, g: _patch_to_canvas_each(coords, patches, g)))
        piece_of.append(pieces[crossing][kept])
        piece_grid.append(cut_grid[kept])
    _rings_in_pixels(np.concatenate(pixels), np.concatenate(piece_of), np.concatenate(piece_grid), fills)
    return fills


def _rotated_patch(view: MapView, patch: float):
    """The devkit's patch: the square of side ``patch`` about the view's centre, rotated by its angle (prepared)."""
    x, y, w = view.x, view.y, patch
    rotated = _rotate_about(np.array([shapely.box(x - w / 2.0, y - w / 2.0, x + w / 2.0, y + w / 2.0)]), view.angle_degrees, x, y)[0]
    shapely.prepare(rotated)
    return rotated


def _rings_in_pixels(pixels: np.ndarray, piece_of: np.ndarray, grid_of: np.ndarray,
                     fills: list[dict[int, tuple[list, list]]]) -> None:
    """Into ``fills[grid]``: piece -> (exterior rings, hole rings) of canvas-pixel geometries
    (``pixels``, of the pieces ``piece_of`` on the grids ``grid_of``), their polygon parts'
    vertices rounded half to even to int32."""
    parts, part_of = shapely.get_parts(pixels, return_index=True)
    keep = (shapely.get_type_id(parts) == _POLYGON) & ~shapely.is_empty(parts)
    parts, part_piece, part_grid = parts[keep], piece_of[part_of[keep]], grid_of[part_of[keep]]
    rings, ring_part = shapely.get_rings(parts, return_index=True)
    coords, ring_of_coord = shapely.get_coordinates(rings, return_index=True)
    points = np.round(coords).astype(np.int32)
    ring_points = np.split(points, np.cumsum(np.bincount(ring_of_coord, minlength=len(rings)))[:-1])
    is_exterior = np.append(True, ring_part[1:] != ring_part[:-1])
    for r, (piece, grid) in enumerate(zip(part_piece[ring_part].tolist(), part_grid[ring_part].tolist())):
        fills[grid].setdefault(piece, ([], []))[0 if is_exterior[r] else 1].append(ring_points[r])


# --------------------------------------------------------------------------- exact


def _index_space(local: LocalMap, view: MapView, grid: BevGrid) -> np.ndarray:
    """The LocalMap's vertices in the view's continuous cell index (a, b) (unflipped): cell
    (i, j)'s centre is (i, j)."""
    d = local.vertices - np.array([view.x, view.y])
    c, s = math.cos(view.yaw), math.sin(view.yaw)
    u = d[:, 0] * c + d[:, 1] * s  # metres along the view's x axis
    v = -d[:, 0] * s + d[:, 1] * c
    k = view.scale / grid.resolution
    offset = grid.size / 2.0 - 0.5
    return np.stack([u * k + offset, v * k + offset], axis=1)


def _ring_edges(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start vertex, ring) of every edge between consecutive vertices of the rings."""
    idx, ring = _ring_vertex_index(rings)
    same = ring[:-1] == ring[1:]
    return idx[:-1][same], ring[:-1][same]


def _polygon_cells(points: np.ndarray, rings: np.ndarray, ring_class: np.ndarray, classes: int, n: int) -> np.ndarray:
    """(classes, n, n) bool: cell centres (i, j) inside the union of the class's polygons
    (exterior minus its holes). A winding count down each column j: an edge crossing column j
    adds ±1 (its direction times its ring's orientation, negated for a hole) to the cells below
    the crossing (i greater), summed by one cumulative sum along i (contiguous rows: fast)."""
    if not len(rings):
        return np.zeros((classes, n, n), dtype=bool)
    start, ring = _ring_edges(rings)
    a1, b1 = points[start, 0], points[start, 1]
    a2, b2 = points[start + 1, 0], points[start + 1, 1]
    area = np.bincount(ring, weights=a1 * b2 - a2 * b1, minlength=len(rings))  # twice the signed area
    sign = np.sign(area) * np.where(rings[:, 3] == RING_HOLE, -1.0, 1.0)
    weight = (-np.sign(b2 - b1) * sign[ring]).astype(np.int32)
    col_lo = np.clip(np.ceil(np.minimum(b1, b2)), 0, n).astype(np.int64)  # columns k with min <= k < max
    col_hi = np.clip(np.ceil(np.maximum(b1, b2)), 0, n).astype(np.int64)
    cols_per_edge = np.maximum(col_hi - col_lo, 0) * (weight != 0)
    col, edge = vertex_ranges(col_lo, cols_per_edge)
    a = a1[edge] + (col - b1[edge]) * (a2[edge] - a1[edge]) / (b2[edge] - b1[edge])
    first_cell = np.clip(np.floor(a) + 1, 0, n).astype(np.int64)  # cells i > a
    # laid out [i, class, j] so that the sum down i adds whole contiguous rows (numpy's cumsum
    # along a middle axis is several times slower)
    winding = np.zeros((n + 1, classes, n), dtype=np.int32)
    np.add.at(winding.reshape(-1), (first_cell * classes + ring_class[ring[edge]]) * n + col, weight[edge])
    for i in range(int(first_cell.min(initial=n)) + 1, n):
        np.add(winding[i], winding[i - 1], out=winding[i])
    return (winding[:n] > 0).transpose(1, 0, 2)


def _near_line_cells(points: np.ndarray, rings: np.ndarray, n: int, radius: float) -> np.ndarray:
    """(n, n) bool: cell centres (i, j) within ``radius`` (index units) of a line segment. Each
    segment's candidates are, row by row, the cells within ``radius`` of the segment's span over
    that row's slab |a - i| <= radius; then the exact point-segment distance."""
    out = np.zeros((n, n), dtype=bool)
    if not len(rings):
        return out
    start, _ = _ring_edges(rings)
    a1, b1 = points[start, 0], points[start, 1]
    da, db = points[start + 1, 0] - a1, points[start + 1, 1] - b1
    pad = radius + 1e-9
    row_lo = np.clip(np.ceil(np.minimum(a1, a1 + da) - pad), 0, n).astype(np.int64)
    row_hi = np.clip(np.floor(np.maximum(a1, a1 + da) + pad) + 1, 0, n).astype(np.int64)
    count = np.maximum(row_hi - row_lo, 0)
    row, seg = vertex_ranges(row_lo, count)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a = (row - pad - a1[seg]) / da[seg]
        t_b = (row + pad - a1[seg]) / da[seg]
    flat = da[seg] == 0
    t0 = np.where(flat, 0.0, np.clip(np.minimum(t_a, t_b), 0.0, 1.0))
    t1 = np.where(flat, 1.0, np.clip(np.maximum(t_a, t_b), 0.0, 1.0))
    span0, span1 = b1[seg] + t0 * db[seg], b1[seg] + t1 * db[seg]
    col_lo = np.clip(np.ceil(np.minimum(span0, span1) - pad), 0, n).astype(np.int64)
    col_hi = np.clip(np.floor(np.maximum(span0, span1) + pad) + 1, 0, n).astype(np.int64)
    cols = np.maximum(col_hi - col_lo, 0)
    col, pair = vertex_ranges(col_lo, cols)
    s, i = seg[pair], row[pair].astype(np.float64)
    length2 = da[s] ** 2 + db[s] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(length2 > 0, np.clip(((i - a1[s]) * da[s] + (col - b1[s]) * db[s]) / length2, 0.0, 1.0), 0.0)
    distance2 = (i - a1[s] - t * da[s]) ** 2 + (col - b1[s] - t * db[s]) ** 2
    near = distance2 <= radius * radius
    out[row[pair][near], col[near]] = True
    return out


def rasterise_exact(local: LocalMap, view: MapView, grid: BevGrid) -> np.ndarray:
    """(6, n, n) uint8 in MAP_CLASSES order, ``[class, i, j]``: polygon classes = cells whose
    centre lies inside a polygon of the class (not in its holes), divider = cells whose centre
    lies within MAP_DIVIDER_HALF_WIDTH metres on the ground of a road or lane divider; then
    flipped as the view says. A centre exactly on a polygon edge (measure zero under real poses)
    may count either way."""
    _check_grid(grid)
    n = grid.size
    points = _index_space(local, view, grid)
    out = np.empty((len(MAP_CLASSES), n, n), dtype=np.uint8)
    rings = local.rings
    ring_class = _LAYER_CLASS[rings[:, 0]]
    polygonal = rings[:, 3] != RING_LINE
    divider = MAP_CLASSES.index("divider")
    out[:divider] = _polygon_cells(points, rings[polygonal], ring_class[polygonal], divider, n)
    radius = MAP_DIVIDER_HALF_WIDTH * view.scale / grid.resolution
    out[divider] = _near_line_cells(points, rings[~polygonal & (ring_class == divider)], n, radius)
    return _flipped(out, view)


MAP_RASTERISERS = {"bevfusion": rasterise_bevfusion, "exact": rasterise_exact}


def rasterise_map(local: LocalMap, view: MapView, grid: BevGrid, protocol: str) -> np.ndarray:
    """The LocalMap on ``grid`` at ``view`` under ``protocol`` (MAP_PROTOCOLS)."""
    return rasterise_map_grids(local, view, (grid,), protocol)[0]


def rasterise_map_grids(local: LocalMap, view: MapView, grids: tuple[BevGrid, ...], protocol: str) -> list[np.ndarray]:
    """The LocalMap on each of ``grids`` at ``view`` under ``protocol``; ``bevfusion`` does the
    shapely work of all of them at once (:func:`rasterise_bevfusion_grids`)."""
    if protocol not in MAP_RASTERISERS:
        raise Car1InputError(f"map protocol {protocol!r}: known protocols are {', '.join(MAP_RASTERISERS)}")
    if protocol == "bevfusion":
        return rasterise_bevfusion_grids(local, view, grids)
    return [MAP_RASTERISERS[protocol](local, view, grid) for grid in grids]


def view_cell_centres(view: MapView, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """Global (x, y) of every cell centre of ``grid`` at ``view``, each (n, n) indexed [i, j]
    (after the view's flips): where ``exact`` looks."""
    X, Y = grid.cell_centers()
    u, v = X / view.scale, Y / view.scale
    if view.flip_x:
        u = -u
    if view.flip_y:
        v = -v
    c, s = math.cos(view.yaw), math.sin(view.yaw)
    return view.x + c * u - s * v, view.y + s * u + c * v
