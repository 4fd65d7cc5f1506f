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


def _patch_to_canvas(coords: np.ndarray, patch: float, canvas: int) -> np.ndarray:
    """The devkit's shift by half the patch, then its scale to the canvas, fused as
    :func:`_to_patch_origin` (``k x + 0.0 y + 0.0`` is ``k x`` exactly)."""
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


def _bevfusion_geometry(local: LocalMap, with_polygons: bool = True) -> _BevfusionGeometry:
    """The LocalMap as ``bevfusion`` draws it; ``with_polygons`` False: the polygon pieces' layers
    only (their shapely geometry, bounds and validity empty: what the numpy clip does without)."""
    lines = local.rings[local.rings[:, 3] == RING_LINE]
    idx, ring = _ring_vertex_index(lines)
    line_points, segment_start = local.vertices[idx], np.flatnonzero(ring[:-1] == ring[1:])
    if not with_polygons:
        rings, piece_of_ring = _polygon_ring_table(local)
        layers = rings[np.flatnonzero(np.append(True, np.diff(piece_of_ring) != 0)), 0] if len(rings) else np.zeros(0, np.int32)
        none = np.empty(0, dtype=object)
        return _BevfusionGeometry(none, layers, np.zeros((0, 4)), np.zeros(0, dtype=bool), line_points, segment_start)
    polygons, layers, _ = _pieces(local, polygon=True)
    valid = np.ones(len(polygons), dtype=bool)
    drivable = layers == MAP_LAYERS.index("drivable_area")
    if drivable.any() and not math.isfinite(local.half_size):  # a clipped LocalMap's polygons are valid (local_map)
        valid[drivable] = shapely.is_valid(polygons[drivable])
    return _BevfusionGeometry(polygons, layers, shapely.bounds(polygons).reshape(-1, 4), valid, line_points, segment_start)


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
    """:func:`_patch_to_canvas` with each coordinate's own grid (the same operations elementwise)."""
    if len(patches.sides) == 1:
        return _patch_to_canvas(coords, float(patches.sides[0]), int(patches.canvases[0]))
    side, canvas = patches.sides[grid_of_coord, None], patches.canvases[grid_of_coord, None]
    out = coords + (-0.0 + side / 2.0)
    out *= canvas / side
    return out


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


# the patch's sides in the patch frame, counter-clockwise from its corner (-h, -h): bottom (v = -h),
# right (u = h), top (v = h), left (u = -h); a point on side s lies at perimeter position
# 2h s + (distance from the side's first corner)
_BOTTOM, _RIGHT, _TOP, _LEFT = 0, 1, 2, 3
_CORNER_STEPS = np.arange(1, 8)  # corner k (k = 1..7) at perimeter 2h k: the one after side (k - 1) mod 4


def _liang_barsky(a: np.ndarray, d: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t0, t1, s0, s1): segments a + t d, t in [0, 1] (patch frame), cut to the square
    [-h, h]²: the part inside is t0 < t < t1 (none where t0 >= t1); s0 / s1 the side it
    enters / leaves through (_BOTTOM.._LEFT; -1 where it starts / ends inside)."""
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    s0, s1 = np.full(len(a), -1), np.full(len(a), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, q, side in ((-d[:, 1], a[:, 1] + h, _BOTTOM), (d[:, 0], h - a[:, 0], _RIGHT),
                           (d[:, 1], h - a[:, 1], _TOP), (-d[:, 0], a[:, 0] + h, _LEFT)):
            r = q / p
            enter = (p < 0) & (r > t0)
            t0, s0 = np.where(enter, r, t0), np.where(enter, side, s0)
            leave = (p > 0) & (r < t1)
            t1, s1 = np.where(leave, r, t1), np.where(leave, side, s1)
            t1 = np.where((p == 0) & (q < 0), -1.0, t1)  # parallel to a side and beyond it
    return t0, t1, s0, s1


def _near_side_lines(geometry: _BevfusionGeometry, crossing: np.ndarray, view: MapView, side: float,
                     canvas: int) -> tuple[list[np.ndarray], np.ndarray]:
    """(canvas polylines, the rest): the divider segments of ``crossing`` (indices into
    segment_start) that meet the patch's boundary only on its sides at canvas 0 (u = -h: column
    0; v = -h: row 0), clipped in numpy, and those left to the devkit's clips.

    Truncating such a crossing point's coordinate across the side gives 0 whatever its last bits
    (the devkit's value lies within ~1e-12 px of 0, on either side: int32 truncates toward
    zero), and its coordinate along the side changes a cell only within ~1e-12 px of an integer;
    a vertex inside the patch is the devkit's very double. On the far sides (canvas n) one ulp
    decides between n - 1 and n, so those crossings keep GEOS's arithmetic."""
    h = side / 2.0
    a = _to_patch_origin(geometry.line_points[geometry.segment_start[crossing]], view)
    b = _to_patch_origin(geometry.line_points[geometry.segment_start[crossing] + 1], view)
    d = b - a
    t0, t1, s0, s1 = _liang_barsky(a, d, h)
    start = np.where(s0[:, None] >= 0, a + t0[:, None] * d, a)
    end = np.where(s1[:, None] >= 0, a + t1[:, None] * d, b)
    near_side = lambda s: (s == -1) | (s == _LEFT) | (s == _BOTTOM)  # noqa: E731
    margin = _INSIDE_MARGIN
    inside = lambda p: (np.abs(p[:, 0]) < h - margin) & (np.abs(p[:, 1]) < h - margin)  # noqa: E731
    on_side = lambda p, s: np.where(s == _LEFT, np.abs(p[:, 1]) < h - margin,  # noqa: E731
                                    np.where(s == _BOTTOM, np.abs(p[:, 0]) < h - margin, inside(p)))
    numpy = (t0 < t1) & near_side(s0) & near_side(s1) & on_side(start, s0) & on_side(end, s1)
    start[s0 == _LEFT, 0] = start[s0 == _BOTTOM, 1] = -h  # a crossing on the side itself
    end[s1 == _LEFT, 0] = end[s1 == _BOTTOM, 1] = -h
    ends = _patch_to_canvas(np.stack([start[numpy], end[numpy]], axis=1).reshape(-1, 2), side, canvas).astype(np.int32)
    return list(ends.reshape(-1, 2, 2)), crossing[~numpy]


def _crossing_lines(geometry: _BevfusionGeometry, crossing: list[np.ndarray], view: MapView,
                    patches: _Patches) -> list[list[np.ndarray]]:
    """Per grid, the canvas polylines (int32, truncated) of the divider segments that may meet
    its patch's boundary (``crossing[g]``, indices into segment_start), each a 2-point line:
    those that meet only its near sides clipped in numpy (:func:`_near_side_lines`), the others
    through the devkit's clips, every grid in the same shapely calls."""
    lines: list[list[np.ndarray]] = []
    far = []
    for g, selected in enumerate(crossing):
        near, rest = _near_side_lines(geometry, selected, view, float(patches.sides[g]), int(patches.canvases[g]))
        lines.append(near)
        far.append(rest)
    ends = geometry.segment_start[np.concatenate(far)]
    if not len(ends):
        return lines
    grid_of = np.repeat(np.arange(len(far)), [len(c) for c in far])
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
    patches = _patches(view, grids)
    if math.isfinite(local.half_size):  # clipped: valid polygons, cut to each patch in numpy
        geometry = _bevfusion_geometry(local, with_polygons=False)
        edges = _polygon_edges(local, _to_patch_origin(local.vertices, view))
        fills, failed = [], set()
        for side, canvas in zip(patches.sides.tolist(), patches.canvases.tolist()):
            grid_fills, grid_failed = _numpy_polygon_fills(edges, side / 2.0, canvas)
            fills.append(grid_fills)
            failed |= grid_failed
        if failed:  # a piece the numpy clip could not walk (a degenerate crossing): GEOS's clipper
            geometry = _bevfusion_geometry(local)
            for grid_fills, redone in zip(fills, _polygon_pixels(geometry, view, patches, only=sorted(failed))):
                for piece in failed:
                    grid_fills.pop(piece, None)
                grid_fills.update(redone)
    else:
        geometry = _bevfusion_geometry(local)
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


def _polygon_pixels(geometry: _BevfusionGeometry, view: MapView, patches: _Patches,
                    only: list[int] | None = None) -> list[dict[int, tuple[list, list]]]:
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
    devkit's second clip, to the axis-aligned patch after the rotation, then has nothing to cut.
    ``only``: these pieces alone. A clipped LocalMap's pieces take :func:`_numpy_polygon_fills`
    instead, which builds the same edges without shapely."""
    near = [_polygons_meeting(geometry, view, float(side)) for side in patches.sides]
    if only is not None:
        near = [k[np.isin(k, only)] for k in near]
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


# --------------------------------------------------------------------------- bevfusion polygons in numpy


def _polygon_ring_table(local: LocalMap) -> tuple[np.ndarray, np.ndarray]:
    """(polygon rings of ``local``, the piece of each: its index in _pieces' order)."""
    rings = local.rings[local.rings[:, 3] != RING_LINE]
    if not len(rings):
        return rings, np.zeros(0, np.int64)
    return rings, np.cumsum(np.append(True, rings[1:, 1] != rings[:-1, 1])) - 1


@dataclass(frozen=True)
class _PolygonEdges:
    """A clipped LocalMap's polygon rings as edges in the patch frame of one view, built once for
    every grid: each ring turned so that its polygon lies to its left (exteriors
    counter-clockwise, holes clockwise: what the boundary walk of :func:`_numpy_polygon_fills`
    assumes); edge k of ring r runs from ``A[k]`` to ``B[k]``, the ring's edges from
    ``ring_edge_lo[r]`` on; ``points`` (P, 2) every ring's vertices in turn (ring r's from
    ``ring_start[r]``: ``count[r]`` of them, closed)."""

    rings: np.ndarray
    piece_of_ring: np.ndarray
    count: np.ndarray
    ring_start: np.ndarray
    points: np.ndarray
    A: np.ndarray
    B: np.ndarray
    edge_ring: np.ndarray
    ring_edge_lo: np.ndarray


def _polygon_edges(local: LocalMap, Q: np.ndarray) -> _PolygonEdges:
    """:class:`_PolygonEdges` of ``local``, ``Q`` its vertices in the patch frame (:func:`_to_patch_origin`)."""
    rings, piece_of_ring = _polygon_ring_table(local)
    count = np.asarray(rings[:, 5], dtype=np.int64)
    ring_start = np.cumsum(count) - count
    idx, ring = _ring_vertex_index(rings)
    points = Q[idx]
    same = ring[:-1] == ring[1:]
    cross = points[:-1, 0] * points[1:, 1] - points[1:, 0] * points[:-1, 1]
    area = np.bincount(ring[:-1][same], weights=cross[same], minlength=len(rings))
    turn = (area < 0) != (rings[:, 3] == RING_HOLE)
    if turn.any():
        position = np.arange(len(idx)) - ring_start[ring]
        points = points[np.where(turn[ring], ring_start[ring] + count[ring] - 1 - position, np.arange(len(idx)))]
    starts = np.flatnonzero(same)
    return _PolygonEdges(rings, piece_of_ring, count, ring_start, points, points[starts], points[starts + 1], ring[starts],
                         ring_start - np.arange(len(rings)))


def _numpy_polygon_fills(edges: _PolygonEdges, half: float, canvas: int) -> tuple[dict[int, tuple[list, list]], set[int]]:
    """piece -> (exterior rings, hole rings) in canvas pixels of the valid polygon pieces of a
    clipped LocalMap (``edges``) clipped to the patch [-half, half]², as :func:`_polygon_pixels`'
    clip_by_rect path gives them, in numpy; and the pieces it could not clip (left to that path).

    cv2.fillPoly's cells are a function of the edges one call receives (_polygon_pixels), so
    this builds the edges of P ∩ C rather than GEOS's rings: each ring edge cut to the patch
    (Liang-Barsky; a crossing point on a side gets the side's coordinate exactly, as the
    rectangle clipper gives it), and the patch's boundary where it runs inside P, walked
    counter-clockwise from each point where a ring leaves the patch to the next point where one
    enters (every ring turned to have P on its left), through the corners it passes. Holes
    entirely inside the patch stay holes; rings that cross it join the exteriors; a piece that
    no ring crosses and that holds the patch's corner holds the whole patch. Rounded half to
    even to int32 as the devkit rounds."""
    fills: dict[int, tuple[list, list]] = {}
    failed: set[int] = set()
    e = edges
    if not len(e.rings):
        return fills, failed
    h = half
    to_pixels = lambda points: np.round(_patch_to_canvas(points, 2.0 * h, canvas)).astype(np.int32)  # noqa: E731
    # only the edges with an end outside the patch that do not lie beyond one of its sides can cross it
    A, B = e.A, e.B
    outside_a = (np.abs(A[:, 0]) >= h) | (np.abs(A[:, 1]) >= h)
    outside_b = (np.abs(B[:, 0]) >= h) | (np.abs(B[:, 1]) >= h)
    beyond = (((A[:, 0] <= -h) & (B[:, 0] <= -h)) | ((A[:, 0] >= h) & (B[:, 0] >= h))
              | ((A[:, 1] <= -h) & (B[:, 1] <= -h)) | ((A[:, 1] >= h) & (B[:, 1] >= h)))
    k = np.flatnonzero((outside_a | outside_b) & ~beyond)
    a, d = A[k], B[k] - A[k]
    t0, t1, s0, s1 = _liang_barsky(a, d, h)
    kept = t0 < t1
    is_in, is_out = kept & (s0 >= 0), kept & (s1 >= 0)
    in_k, out_k = k[is_in], k[is_out]
    crossed = (np.bincount(e.edge_ring[in_k], minlength=len(e.rings))
               + np.bincount(e.edge_ring[out_k], minlength=len(e.rings)))

    # rings that no edge crosses: wholly inside the patch (their first vertex inside) or out of it
    first = e.points[e.ring_start]
    whole = np.flatnonzero((crossed == 0) & (np.abs(first[:, 0]) < h) & (np.abs(first[:, 1]) < h))
    if len(whole):
        at, _ = vertex_ranges(e.ring_start[whole], e.count[whole])
        pixels = to_pixels(e.points[at])
        ends = np.cumsum(e.count[whole])
        for r, lo, hi in zip(whole.tolist(), (ends - e.count[whole]).tolist(), ends.tolist()):
            fills.setdefault(int(e.piece_of_ring[r]), ([], []))[1 if e.rings[r, 3] == RING_HOLE else 0].append(pixels[lo:hi])

    if len(in_k) or len(out_k):
        # crossing points (a side's coordinate exact) and their perimeter positions
        def crossing(t, s, selected):
            point = a[selected] + t[selected, None] * d[selected]
            side = s[selected]
            point[:, 0] = np.where(side == _RIGHT, h, np.where(side == _LEFT, -h, point[:, 0]))
            point[:, 1] = np.where(side == _TOP, h, np.where(side == _BOTTOM, -h, point[:, 1]))
            along = np.choose(side, [point[:, 0] + h, point[:, 1] + h, h - point[:, 0], h - point[:, 1]])
            return point, 2.0 * h * side + along

        in_point, in_at = crossing(t0, s0, is_in)
        out_point, out_at = crossing(t1, s1, is_out)
        # the chains of edges inside the patch, from each entry along its ring to the next exit
        # (a ring that starts outside the patch begins with an exit, which closes its last chain);
        # every ring must alternate entry, exit, ...: a ring that does not, and those after it in
        # this order, are left to GEOS with their pieces (the others then still alternate)
        ev_edge = np.concatenate([in_k, out_k])
        ev_kind = np.concatenate([np.zeros(len(in_k), np.int64), np.ones(len(out_k), np.int64)])
        ev_ring = e.edge_ring[ev_edge]
        local_edge = ev_edge - e.ring_edge_lo[ev_ring]
        order = np.lexsort((ev_kind, local_edge, ev_ring))
        lead = order[np.append(True, ev_ring[order][1:] != ev_ring[order][:-1]) & (ev_kind[order] == 1)]
        local_edge[lead] += e.count[ev_ring[lead]]  # after the ring's last edge
        order = np.lexsort((ev_kind, local_edge, ev_ring))
        bad = np.union1d(ev_ring[order][ev_kind[order] != np.arange(len(order)) % 2],
                         np.flatnonzero(np.bincount(ev_ring, minlength=len(e.rings)) % 2))
        if len(bad):
            failed = set(e.piece_of_ring[bad].tolist())
            order = order[~np.isin(e.piece_of_ring[ev_ring[order]], sorted(failed))]
        chain_in, chain_out = order[0::2], order[1::2] - len(in_k)  # into in_k / out_k
        ki, mo = in_k[chain_in], out_k[chain_out]
        chain_ring = e.edge_ring[ki]
        lo_edge = e.ring_edge_lo[chain_ring]
        hi_edge = lo_edge + e.count[chain_ring] - 1
        # a chain's vertices between its crossings: the start points of edges ki+1 .. mo, wrapping
        # past the ring's last edge; the edges' start points are points[edge + ring]
        wrap = mo < ki
        n = len(ki)
        seg_chain = np.concatenate([np.arange(n), np.flatnonzero(wrap)])
        seg_first = np.concatenate([ki + 1, lo_edge[wrap]])
        seg_count = np.concatenate([np.where(wrap, hi_edge - ki - 1, mo - ki), mo[wrap] - lo_edge[wrap] + 1])
        seg_order = np.argsort(seg_chain, kind="stable")
        inner, inner_seg = vertex_ranges(seg_first[seg_order], seg_count[seg_order])
        inner_count = np.bincount(seg_chain[seg_order][inner_seg], minlength=n)
        sizes = inner_count + 2
        chain_lo = np.cumsum(sizes) - sizes
        slots = np.ones(int(sizes.sum()), dtype=bool)
        slots[chain_lo] = slots[chain_lo + sizes - 1] = False
        points = np.empty((len(slots), 2))
        points[chain_lo] = in_point[chain_in]
        points[chain_lo + sizes - 1] = out_point[chain_out]
        points[slots] = e.points[inner + e.edge_ring[inner]]
        pixels = to_pixels(points)

        # link each exit to the crossing that follows it counter-clockwise on its piece's
        # perimeter, which must be an entry; the corners between join the loop
        chain_piece = e.piece_of_ring[chain_ring]
        at = np.concatenate([in_at[chain_in], out_at[chain_out]])
        piece_at = np.concatenate([chain_piece, chain_piece])
        by_position = np.lexsort((at, piece_at))
        grouped = piece_at[by_position]
        group_start = np.append(True, grouped[1:] != grouped[:-1])
        group_end = np.append(group_start[1:], True)
        first_in_group = np.maximum.accumulate(np.where(group_start, np.arange(len(at)), 0))
        after = np.append(by_position[1:], by_position[:1])
        after[group_end] = by_position[first_in_group[group_end]]
        following = np.empty(len(at), dtype=np.int64)
        following[by_position] = after
        next_of_exit = following[n:]
        failed |= set(chain_piece[next_of_exit >= n].tolist())  # an exit followed by an exit
        t_out, t_in = at[n:], at[next_of_exit]
        end = np.where(t_in > t_out, t_in, t_in + 8.0 * h)  # the walk, unwrapped
        corner_at = _CORNER_STEPS * 2.0 * h
        passes = (corner_at[None, :] > t_out[:, None]) & (corner_at[None, :] < end[:, None])
        corner_pixels = np.array([[canvas, 0], [canvas, canvas], [0, canvas], [0, 0]], dtype=np.int32)  # after each side
        pieces_list, next_list = chain_piece.tolist(), next_of_exit.tolist()
        lo_list, size_list = chain_lo.tolist(), sizes.tolist()
        walks = {c: corner_pixels[(_CORNER_STEPS[passes[c]] - 1) % 4] for c in np.flatnonzero(passes.any(axis=1)).tolist()}
        seen = [False] * n
        for start in range(n):
            piece = pieces_list[start]
            if seen[start] or piece in failed:
                continue
            loop, c = [], start
            while not seen[c]:
                seen[c] = True
                loop.append(pixels[lo_list[c]:lo_list[c] + size_list[c]])
                if c in walks:
                    loop.append(walks[c])
                c = next_list[c]
            if c != start:
                failed.add(piece)
                continue
            fills.setdefault(piece, ([], []))[0].append(np.concatenate(loop))

    # pieces that no ring crosses and that hold the patch's corner (-h, -h) hold the whole patch
    pieces = int(e.piece_of_ring.max()) + 1
    untouched = np.bincount(e.piece_of_ring, weights=crossed, minlength=pieces) == 0
    if untouched.any():
        ray = (A[:, 1] > -h) != (B[:, 1] > -h)
        with np.errstate(divide="ignore", invalid="ignore"):
            u_at = A[:, 0] + (-h - A[:, 1]) * (B[:, 0] - A[:, 0]) / (B[:, 1] - A[:, 1])
        hits = np.bincount(e.piece_of_ring[e.edge_ring[ray & (u_at > -h)]], minlength=pieces)
        square = np.array([[0, 0], [canvas, 0], [canvas, canvas], [0, canvas]], dtype=np.int32)
        for piece in np.flatnonzero(untouched & (hits % 2 == 1)).tolist():
            fills.setdefault(piece, ([], []))[0].append(square.copy())
    for piece in failed:
        fills.pop(piece, None)
    return fills, failed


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
