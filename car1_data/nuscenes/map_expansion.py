"""The nuScenes map expansion (``<dataroot>/maps/expansion/<location>.json``, schema v1.3), read
without nuscenes-devkit into plain numpy arrays.

Only what BEVFusion's six map classes need is decoded: ``version``, ``node``, ``line``,
``polygon`` and the layers of ``car1_data.conventions.MAP_LAYERS`` (drivable_area with
``polygon_tokens``; ped_crossing, walkway, stop_line, carpark_area with ``polygon_token``;
road_divider, lane_divider with ``line_token``). The other keys (lane, road_segment,
arcline_path_3, ...: most of a real file) are skipped by the decoder, never built. The top level
is decoded with each key as ``msgspec.Raw`` (a slice of the file's bytes); ``node`` (every node of
every layer, the bulk of the file) is then decoded a piece of about CHUNK_BYTES at a time into
columns, and the polygons' and lines' node lists only for the records the seven layers use. A
token reference becomes a row by the hash join of car1_data.nuscenes.tables (``TokenRows``).

The result, :class:`MapExpansion`, is one flat set of arrays (no shapely objects, no Python
records: it pickles as a few buffers, so prepare decodes it once and sends it to its workers):
*items* are the devkit's record pieces in the devkit's drawing order (layer by layer in
MAP_LAYERS order, records in file order, a drivable_area record's polygons in its
``polygon_tokens`` order); a polygon item has rings (exterior, then its non-empty holes, as
the devkit's ``extract_polygon``), a line item one ring (its nodes). A uniform grid over the
items' bounding boxes (:class:`GridIndex`) finds the items near a point.

Bad input is one line naming the file (and the record) and what to do: ``Car1InputError``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path

import msgspec
import numpy as np
import shapely

from car1_data.conventions import MAP_LAYERS, MAP_LINE_LAYERS, MAP_POLYGON_LAYERS
from car1_data.errors import Car1InputError
from car1_data.nuscenes.tables import NO_ROW, TokenRows, bytes_column

MAP_LOCATIONS: tuple[str, ...] = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
MIN_MAP_VERSION = (1, 3)
CHUNK_BYTES = 1 << 20  # node records decoded this much JSON at a time
INDEX_CELL_METRES = 64.0  # the spatial index's cell: about a quarter of a sample's reach
_DOWNLOAD = "download the nuScenes map expansion v1.3 (nuScenes-map-expansion-v1.3.zip) and unpack it into <dataroot>/maps/"


def map_expansion_path(dataroot: str | Path, location: str) -> Path:
    """``<dataroot>/maps/expansion/<location>.json``; ``location`` must be one of MAP_LOCATIONS."""
    if location not in MAP_LOCATIONS:
        raise Car1InputError(f"map location {location!r} is not a nuScenes map; known: {', '.join(MAP_LOCATIONS)}")
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


# --------------------------------------------------------------------------- records as decoded


class _File(msgspec.Struct, gc=False):
    node: msgspec.Raw
    line: msgspec.Raw
    polygon: msgspec.Raw
    drivable_area: msgspec.Raw
    ped_crossing: msgspec.Raw
    walkway: msgspec.Raw
    stop_line: msgspec.Raw
    carpark_area: msgspec.Raw
    road_divider: msgspec.Raw
    lane_divider: msgspec.Raw
    version: str = "1.0"  # the devkit's default for a file without one


class _Node(msgspec.Struct, gc=False):
    token: str
    x: float
    y: float


class _Polygon(msgspec.Struct, gc=False):
    token: str
    exterior_node_tokens: msgspec.Raw
    holes: msgspec.Raw


class _Hole(msgspec.Struct, gc=False):
    node_tokens: list[str]


class _Line(msgspec.Struct, gc=False):
    token: str
    node_tokens: msgspec.Raw


class _AreaRecord(msgspec.Struct, gc=False):  # drivable_area
    token: str
    polygon_tokens: list[str]


class _PolygonRecord(msgspec.Struct, gc=False):
    token: str
    polygon_token: str


class _LineRecord(msgspec.Struct, gc=False):
    token: str
    line_token: str


# --------------------------------------------------------------------------- the result


@dataclass(frozen=True)
class GridIndex:
    """Items by the cells of a uniform grid their bounding boxes touch (CSR): cell (cx, cy), its
    flat number ``cx * shape[1] + cy``, holds ``items[start[c]:start[c + 1]]``. Cell (cx, cy)
    covers x in [origin_x + cx * cell, ...), likewise y; metres in the map's frame."""

    origin: np.ndarray  # (2,) float64
    cell: float
    shape: tuple[int, int]
    start: np.ndarray  # (cells + 1,) int64
    items: np.ndarray  # int32

    @classmethod
    def build(cls, bounds: np.ndarray, cell: float = INDEX_CELL_METRES) -> "GridIndex":
        if len(bounds) == 0:
            return cls(np.zeros(2), cell, (1, 1), np.zeros(2, dtype=np.int64), np.zeros(0, dtype=np.int32))
        origin = bounds[:, :2].min(axis=0)
        shape = tuple(int(v) for v in np.floor((bounds[:, 2:].max(axis=0) - origin) / cell).astype(np.int64) + 1)
        lo = np.floor((bounds[:, :2] - origin) / cell).astype(np.int64)
        hi = np.floor((bounds[:, 2:] - origin) / cell).astype(np.int64)
        nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
        count = nx * ny
        k, item = vertex_ranges(np.zeros(len(count), dtype=np.int64), count)  # the k-th cell of its item
        cx = lo[item, 0] + k // ny[item]
        cy = lo[item, 1] + k % ny[item]
        flat = cx * shape[1] + cy
        order = np.argsort(flat, kind="stable")  # within a cell, items stay in map order
        start = np.zeros(shape[0] * shape[1] + 1, dtype=np.int64)
        np.cumsum(np.bincount(flat, minlength=shape[0] * shape[1]), out=start[1:])
        return cls(origin, float(cell), shape, start, item[order].astype(np.int32))

    def query(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
        """Sorted unique items whose cells meet the box (a superset of those whose bounds do)."""
        lo = np.floor((np.array([xmin, ymin]) - self.origin) / self.cell).astype(np.int64)
        hi = np.floor((np.array([xmax, ymax]) - self.origin) / self.cell).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, np.array(self.shape) - 1)
        if (hi < lo).any():
            return np.zeros(0, dtype=np.int32)
        parts = [self.items[self.start[cx * self.shape[1] + lo[1]]:self.start[cx * self.shape[1] + hi[1] + 1]]
                 for cx in range(lo[0], hi[0] + 1)]
        return np.unique(np.concatenate(parts))


@dataclass(frozen=True)
class MapExpansion:
    """The seven layers of one map expansion file as flat arrays, global frame, metres.

    Items (record pieces) in the devkit's drawing order:
      ``item_layer`` (I,) int8: index into MAP_LAYERS;
      ``item_record`` (I,) int32: the record's row in its layer's list in the file;
      ``item_token`` (I,) bytes: the record's token (for messages);
      ``item_rings`` (I + 1,) int64: item k has rings ``item_rings[k]:item_rings[k + 1]``
      (a polygon: its exterior, then its holes; a line: one ring, its nodes);
      ``item_bounds`` (I, 4) float64: xmin, ymin, xmax, ymax;
      ``item_valid`` (I,) bool: shapely's ``is_valid`` of a polygon item, True for lines. The
      devkit skips invalid polygons of the layers other than drivable_area and draws invalid
      drivable_area polygons, where GEOS may fail to clip them (:meth:`invalid_drivable_area`).
    Rings: ``ring_vertices`` (R + 1,) int64: ring r is ``vertices[ring_vertices[r]:ring_vertices[r + 1]]``,
    the nodes in file order, not closed (the last vertex is not the first repeated).
    ``vertices`` (V, 2) float64: x, y.
    """

    path: str
    location: str
    version: str
    vertices: np.ndarray
    ring_vertices: np.ndarray
    item_rings: np.ndarray
    item_layer: np.ndarray
    item_record: np.ndarray
    item_token: np.ndarray
    item_bounds: np.ndarray
    item_valid: np.ndarray
    index: GridIndex

    @property
    def num_items(self) -> int:
        return len(self.item_layer)

    def invalid_drivable_area(self) -> list[str]:
        """Tokens of the drivable_area records with a polygon shapely finds invalid (a sample whose
        square such a polygon crosses cannot be clipped: local_map says which record)."""
        bad = (self.item_layer == MAP_LAYERS.index("drivable_area")) & ~self.item_valid
        return sorted({t.decode() for t in self.item_token[bad]})

    def items_near(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
        """Items whose bounding boxes meet the box [xmin, xmax] x [ymin, ymax], in map order (int64)."""
        candidates = self.index.query(xmin, ymin, xmax, ymax)
        b = self.item_bounds[candidates]
        keep = (b[:, 0] <= xmax) & (b[:, 2] >= xmin) & (b[:, 1] <= ymax) & (b[:, 3] >= ymin)
        return candidates[keep].astype(np.int64)


def gather_rings(ring_vertices: np.ndarray, rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertex indices, position in ``rings`` of each) of the rings ``rings``, where ring r has
    vertices ``ring_vertices[r]:ring_vertices[r + 1]``."""
    rings = np.asarray(rings, dtype=np.int64)
    return vertex_ranges(ring_vertices[rings], ring_vertices[rings + 1] - ring_vertices[rings])


def vertex_ranges(first: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(indices, range of each) of the ranges ``first[k]:first[k] + count[k]``, concatenated."""
    first, count = np.asarray(first, dtype=np.int64), np.asarray(count, dtype=np.int64)
    idx = np.repeat(first - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
    return idx, np.repeat(np.arange(len(first)), count)


# --------------------------------------------------------------------------- reading


def _fail(path: Path, what: str, fix: str = f"the file is broken: {_DOWNLOAD}") -> Car1InputError:
    return Car1InputError(f"{path}: {what}; {fix}")


def _decode(path: Path, raw, record_type, where: str):
    try:
        return msgspec.json.decode(raw, type=record_type)
    except (msgspec.ValidationError, msgspec.DecodeError) as err:
        raise _fail(path, f"{where}: not a nuScenes map expansion layer ({err})") from None


_RECORD_END = re.compile(rb"\}\s*,")


def _node_columns(path: Path, raw: msgspec.Raw) -> tuple[np.ndarray, np.ndarray]:
    """(tokens, (N, 2) float64 xy) of the node list, decoded a piece of about CHUNK_BYTES at a
    time (node records are flat objects, so a ``},`` ends one); a piece that does not decode is
    decoded again with the whole list, whose error names the record."""
    view = memoryview(raw)
    decoder = msgspec.json.Decoder(list[_Node])
    tokens, xy = [], []
    opening = re.compile(rb"\s*\[").match(view)
    if opening is None:
        _decode(path, view, list[_Node], "node")
    start, end_of_list = opening.end(), len(view) - 1  # the closing bracket (msgspec checked the list)
    while end_of_list > 0 and view[end_of_list] != ord("]"):
        end_of_list -= 1
    while start < end_of_list:
        cut = _RECORD_END.search(view, min(start + CHUNK_BYTES, end_of_list))
        end = cut.start() + 1 if cut else end_of_list
        piece = bytearray(b"[")
        piece += view[start:end]
        piece += b"]"
        try:
            records = decoder.decode(piece)
        except (msgspec.ValidationError, msgspec.DecodeError) as err:
            _decode(path, view, list[_Node], "node")
            raise _fail(path, f"node: the list decodes whole but not from record {len(np.concatenate(tokens)) if tokens else 0} ({err})") from None
        tokens.append(bytes_column(list(map(attrgetter("token"), records))))
        xy.append(np.stack([np.fromiter(map(attrgetter(axis), records), dtype=np.float64, count=len(records)) for axis in "xy"], axis=1))
        del records, piece
        start = cut.end() if cut else end_of_list
    if not tokens:
        return np.zeros(0, "S32"), np.zeros((0, 2))
    return np.concatenate(tokens), np.concatenate(xy)


def _token_lists(path: Path, raws: list, where: str) -> list[list[str]]:
    decoder = msgspec.json.Decoder(list[str])
    try:
        return [decoder.decode(r) for r in raws]
    except (msgspec.ValidationError, msgspec.DecodeError) as err:
        raise _fail(path, f"{where}: a node list is not a list of tokens ({err})") from None


def _check_version(path: Path, version: str) -> None:
    try:
        parsed = tuple(int(v) for v in version.split(".")[:2])
    except ValueError:
        parsed = (0,)
    if parsed < MIN_MAP_VERSION:
        raise _fail(path, f"map version {version!r} is older than 1.3 (the devkit refuses it too)", f"the file is outdated: {_DOWNLOAD}")


def read_map_expansion(dataroot: str | Path, location: str, index_cell: float = INDEX_CELL_METRES) -> MapExpansion:
    """Read ``<dataroot>/maps/expansion/<location>.json`` into a :class:`MapExpansion`."""
    path = map_expansion_path(dataroot, location)
    if not path.is_file():
        raise Car1InputError(f"{path}: map expansion not found; {_DOWNLOAD}")
    data = path.read_bytes()
    try:
        top = msgspec.json.decode(data, type=_File)
    except msgspec.ValidationError as err:
        raise _fail(path, f"not a nuScenes map expansion ({err})") from None
    except msgspec.DecodeError as err:
        raise _fail(path, f"not valid JSON ({err})") from None
    del data  # the Raw fields are views of it (zero-copy): it lives as long as they do
    _check_version(path, top.version)

    polygons = _decode(path, top.polygon, list[_Polygon], "polygon")
    polygon_rows = TokenRows(bytes_column([p.token for p in polygons]))
    lines = _decode(path, top.line, list[_Line], "line")
    line_rows = TokenRows(bytes_column([ln.token for ln in lines]))

    # items: (layer, record row, record token, polygon or line row)
    item_layer, item_record, item_token, item_source = [], [], [], []
    for layer_index, layer in enumerate(MAP_LAYERS):
        raw = getattr(top, layer)
        if layer == "drivable_area":
            records = _decode(path, raw, list[_AreaRecord], layer)
            refs = [(row, r.token, t) for row, r in enumerate(records) for t in r.polygon_tokens]
        elif layer in MAP_POLYGON_LAYERS:
            records = _decode(path, raw, list[_PolygonRecord], layer)
            refs = [(row, r.token, r.polygon_token) for row, r in enumerate(records)]
        else:
            records = _decode(path, raw, list[_LineRecord], layer)
            refs = [(row, r.token, r.line_token) for row, r in enumerate(records)]
        target, table = (line_rows, "line") if layer in MAP_LINE_LAYERS else (polygon_rows, "polygon")
        wanted = bytes_column([ref for _, _, ref in refs])
        rows = target.rows(wanted, layer, strict=False)
        if (rows == NO_ROW).any():
            k = int(np.flatnonzero(rows == NO_ROW)[0])
            raise _fail(path, f"{layer} record {refs[k][1]} refers to {table} {refs[k][2]}, which is not in the file's {table} list",
                        f"the file is inconsistent: {_DOWNLOAD}")
        item_layer.append(np.full(len(refs), layer_index, dtype=np.int8))
        item_record.append(np.array([row for row, _, _ in refs], dtype=np.int32))
        item_token.append(bytes_column([token for _, token, _ in refs]))
        item_source.append(rows)
    item_layer = np.concatenate(item_layer)
    item_record = np.concatenate(item_record)
    item_token = np.concatenate([t.astype(f"S{max(t.dtype.itemsize for t in item_token)}") for t in item_token])
    item_source = np.concatenate(item_source)
    is_line = np.isin(item_layer, [MAP_LAYERS.index(n) for n in MAP_LINE_LAYERS])
    node_raw, top_version = top.node, top.version
    del top

    # rings: each polygon item's exterior and non-empty holes, each line item's nodes
    ring_tokens: list[list[str]] = []
    ring_item: list[int] = []
    decode_holes = msgspec.json.Decoder(list[_Hole])
    for item in range(len(item_layer)):
        source = int(item_source[item])
        if is_line[item]:
            nodes = _token_lists(path, [lines[source].node_tokens], f"line {lines[source].token}")[0]
            ring_tokens.append(nodes)
            ring_item.append(item)
            continue
        polygon = polygons[source]
        exterior = _token_lists(path, [polygon.exterior_node_tokens], f"polygon {polygon.token}")[0]
        try:
            holes = [h.node_tokens for h in decode_holes.decode(polygon.holes)]
        except (msgspec.ValidationError, msgspec.DecodeError) as err:
            raise _fail(path, f"polygon {polygon.token}: holes are not lists of node tokens ({err})") from None
        ring_tokens.append(exterior)
        ring_item.append(item)
        for hole in holes:
            if hole:  # the devkit adds only non-empty holes
                ring_tokens.append(hole)
                ring_item.append(item)
    del polygons, lines
    ring_item = np.asarray(ring_item, dtype=np.int64)
    ring_count = np.array([len(t) for t in ring_tokens], dtype=np.int64)

    # a line without nodes is skipped (as the devkit does); a ring too short for shapely is broken
    empty_line = (ring_count == 0) & is_line[ring_item]
    short = ((ring_count < 3) & ~is_line[ring_item]) | ((ring_count == 1) & is_line[ring_item])
    if short.any():
        r = int(np.flatnonzero(short)[0])
        item = int(ring_item[r])
        need = "2 nodes" if is_line[item] else "3 nodes"
        raise _fail(path, f"{MAP_LAYERS[item_layer[item]]} record {item_token[item].decode()} has a ring of "
                          f"{ring_count[r]} node(s); a {'line' if is_line[item] else 'polygon ring'} needs at least {need}")
    if empty_line.any():
        keep_items = np.setdiff1d(np.arange(len(item_layer)), ring_item[empty_line])
        keep_rings = ~empty_line
        ring_tokens = [t for t, k in zip(ring_tokens, keep_rings) if k]
        remap = np.full(len(item_layer), -1, dtype=np.int64)
        remap[keep_items] = np.arange(len(keep_items))
        ring_item, ring_count = remap[ring_item[keep_rings]], ring_count[keep_rings]
        item_layer, item_record, item_token, is_line = (a[keep_items] for a in (item_layer, item_record, item_token, is_line))

    node_tokens, node_xy = _node_columns(path, node_raw)
    flat = bytes_column([t for tokens in ring_tokens for t in tokens])
    del ring_tokens
    node_rows = TokenRows(node_tokens).rows(flat, "node", strict=False)
    if (node_rows == NO_ROW).any():
        k = int(np.flatnonzero(node_rows == NO_ROW)[0])
        item = int(np.repeat(ring_item, ring_count)[k])
        raise _fail(path, f"{MAP_LAYERS[item_layer[item]]} record {item_token[item].decode()} uses node {flat[k].decode()}, "
                          "which is not in the file's node list", f"the file is inconsistent: {_DOWNLOAD}")
    vertices = node_xy[node_rows]
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise _fail(path, f"node {flat[k].decode()} has a coordinate that is not finite ({vertices[k].tolist()})")
    del node_tokens, node_xy, node_raw
    return _assemble(path, location, top_version, vertices, ring_item, ring_count, item_layer, item_record, item_token, index_cell)


def _assemble(path: Path, location: str, version: str, vertices: np.ndarray, ring_item: np.ndarray, ring_count: np.ndarray,
              item_layer: np.ndarray, item_record: np.ndarray, item_token: np.ndarray, index_cell: float) -> MapExpansion:
    """The offsets, bounds, validity and index of the decoded rings."""
    ring_vertices = np.zeros(len(ring_count) + 1, dtype=np.int64)
    np.cumsum(ring_count, out=ring_vertices[1:])
    item_rings = np.searchsorted(ring_item, np.arange(len(item_layer) + 1)).astype(np.int64)
    first_vertex = ring_vertices[item_rings[:-1]]
    if len(item_layer):
        bounds = np.concatenate([np.minimum.reduceat(vertices, first_vertex), np.maximum.reduceat(vertices, first_vertex)], axis=1)
    else:
        bounds = np.zeros((0, 4))
    valid = np.ones(len(item_layer), dtype=bool)
    checked = np.flatnonzero(np.isin(item_layer, [MAP_LAYERS.index(n) for n in MAP_POLYGON_LAYERS]))
    if len(checked):
        rings = np.concatenate([np.arange(item_rings[k], item_rings[k + 1]) for k in checked])
        polygons = polygons_from_rings(vertices, ring_vertices, rings, np.repeat(np.arange(len(checked)), np.diff(item_rings)[checked]))
        valid[checked] = shapely.is_valid(polygons)
    return MapExpansion(str(path), location, version, vertices, ring_vertices, item_rings, item_layer, item_record,
                        item_token, bounds, valid, GridIndex.build(bounds, index_cell))


def polygons_from_rings(vertices: np.ndarray, ring_vertices: np.ndarray, rings: np.ndarray, polygon_of_ring: np.ndarray):
    """shapely Polygons, in bulk, from rings ``rings`` (row numbers into ``ring_vertices``) of which
    ring k belongs to polygon ``polygon_of_ring[k]`` (non-decreasing; each polygon's exterior
    first, then its holes). Rings are closed where they are not."""
    idx, ring_of_vertex = gather_rings(ring_vertices, rings)
    linear_rings = shapely.linearrings(vertices[idx], indices=ring_of_vertex)
    return shapely.polygons(linear_rings, indices=polygon_of_ring)
