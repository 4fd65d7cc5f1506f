"""The nuScenes map expansion (schema v1.3) of one location of a synthetic world:
``maps/expansion/<location>.json``, as nuscenes-devkit's ``NuScenesMap`` reads it.

Every scene of the location adds its street (``streetmap.StreetMap``): node / line / polygon
records for the geometry, and the semantic layers pointing at them. Per scene:

    drivable_area   1 record, 2 polygons: the carriageway (median islands as holes) and the
                    car park with its driveway
    road_segment    the carriageway polygon's twin; road_block: the two directions' halves
    lane            4 (2 each way), left/right_lane_divider_segments along their painted lines
    ped_crossing    one per zebra crossing; stop_line: 2 per crossing (PED_CROSSING)
    walkway         the pavements, cut by the driveway; carpark_area: the lot
    road_divider    the yellow centre line, in pieces (cut at crossings and islands)
    lane_divider    the white lane lines (dashed) and the bike-lane line (solid), in pieces

No traffic lights, lane connectors (no junctions), arcline paths or connectivity: those keys
are present and empty. Tokens are 32-hex from the scene's own generator (deterministic).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from car1_data.synth.streetmap import Area, StreetMap
from car1_data.synth.tables import Tokens

VERSION = "1.3"
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")
POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
                  "carpark_area", "lane_connector")
SEGMENT_TYPES = {("white", True): "DOUBLE_DASHED_WHITE", ("white", False): "SINGLE_SOLID_WHITE",
                 ("yellow", False): "SINGLE_SOLID_YELLOW"}


def empty_expansion(canvas_edge: tuple[float, float]) -> dict:
    out: dict = {"version": VERSION, "canvas_edge": [float(canvas_edge[0]), float(canvas_edge[1])],
                 "node": [], "line": [], "polygon": []}
    for name in POLYGON_LAYERS + LINE_LAYERS:
        out[name] = []
    out["arcline_path_3"] = {}
    out["connectivity"] = {}
    return out


class _Writer:
    """Appends one scene's records to an expansion dict."""

    def __init__(self, out: dict, tok: Tokens):
        self.out, self.tok = out, tok

    def nodes(self, xy: np.ndarray) -> list[str]:
        tokens = self.tok.many(len(xy))
        self.out["node"].extend({"token": t, "x": float(x), "y": float(y)} for t, (x, y) in zip(tokens, xy))
        return tokens

    def line(self, xy: np.ndarray) -> tuple[str, list[str]]:
        token, nodes = self.tok(), self.nodes(xy)
        self.out["line"].append({"token": token, "node_tokens": nodes})
        return token, nodes

    def polygon(self, area: Area) -> str:
        token = self.tok()
        ring = area.exterior[:-1] if np.array_equal(area.exterior[0], area.exterior[-1]) else area.exterior
        self.out["polygon"].append({"token": token, "exterior_node_tokens": self.nodes(ring),
                                    "holes": [{"node_tokens": self.nodes(h)} for h in area.holes]})
        return token

    def record(self, layer: str, **fields) -> str:
        token = self.tok()
        self.out[layer].append({"token": token, **fields})
        return token

    def edge_line(self, area: Area, at_start: bool) -> str:
        """A two-node line across a band at its first (or last) arc length."""
        return self.line(area.ends[0 if at_start else 1])[0]


def add_street(out: dict, street: StreetMap, tok: Tokens) -> None:
    """Append one scene's street to a location's expansion."""
    w = _Writer(out, tok)
    drivable = w.record("drivable_area", polygon_tokens=[w.polygon(street.road), w.polygon(street.carpark_drivable)])
    segment = w.record("road_segment", polygon_token=w.polygon(street.road), is_intersection=False,
                       drivable_area_token=drivable)
    blocks = [w.record("road_block", polygon_token=w.polygon(b), from_edge_line_token=w.edge_line(b, True),
                       to_edge_line_token=w.edge_line(b, False), road_segment_token=segment) for b in street.road_blocks]

    divider_nodes: list[list[list[str]]] = []  # per divider, per piece: node tokens
    for dv in street.dividers:
        pieces = []
        for xy in dv.pieces:
            line, nodes = w.line(xy)
            pieces.append(nodes)
            if dv.road_divider:
                w.record("road_divider", line_token=line, road_segment_token=segment)
            else:
                kind = SEGMENT_TYPES[(dv.colour, dv.dashed)]
                w.record("lane_divider", line_token=line,
                         lane_divider_segments=[{"node_token": n, "segment_type": kind} for n in nodes])
        divider_nodes.append(pieces)

    def segments(index: int | None, travel: float) -> list[dict]:
        if index is None:
            return []
        dv = street.dividers[index]
        kind = SEGMENT_TYPES[(dv.colour, dv.dashed)]
        nodes = [n for piece in divider_nodes[index] for n in piece]
        return [{"node_token": n, "segment_type": kind} for n in (nodes if travel > 0 else nodes[::-1])]

    for lane in street.lanes:
        start, end = (True, False) if lane.travel > 0 else (False, True)
        w.record("lane", polygon_token=w.polygon(lane.area), lane_type="CAR",
                 from_edge_line_token=w.edge_line(lane.area, start), to_edge_line_token=w.edge_line(lane.area, end),
                 left_lane_divider_segments=segments(lane.left, lane.travel),
                 right_lane_divider_segments=segments(lane.right, lane.travel))

    crossings = [w.record("ped_crossing", polygon_token=w.polygon(c), road_segment_token=segment)
                 for c in street.crossings]
    for stop in street.stop_lines:
        w.record("stop_line", polygon_token=w.polygon(stop.area), stop_line_type="PED_CROSSING",
                 ped_crossing_tokens=[crossings[stop.crossing]], traffic_light_tokens=[],
                 road_block_token=blocks[0 if stop.travel > 0 else 1])
    for walk in street.walkways:
        w.record("walkway", polygon_token=w.polygon(walk))
    w.record("carpark_area", polygon_token=w.polygon(street.carpark), orientation=street.road_heading_at_carpark,
             road_block_token=blocks[0 if street.carpark_side < 0 else 1])


def write_expansion(path: Path, expansion: dict) -> None:
    """Write atomically (a temporary sibling renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(json.dumps(expansion, separators=(",", ":")))  # dumps: the C encoder (dump streams in Python)
    os.replace(tmp, path)
