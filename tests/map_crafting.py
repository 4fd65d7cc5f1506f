"""Synthetic nuScenes map expansions (schema v1.3) for the map tests and bench/bench_map.py:
every key the devkit's NuScenesMap loads, with the seven layers car1 reads filled by hand or at
random (star-shaped polygons with holes, multi-polygon drivable areas, a bow-tie, winding
dividers)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

DEVKIT_LIST_KEYS = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                    "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light", "lane_connector")


class MapBuilder:
    """A map expansion document built record by record; tokens are 32 hex digits."""

    def __init__(self) -> None:
        self.doc: dict = {key: [] for key in DEVKIT_LIST_KEYS}
        self.doc.update(version="1.3", canvas_edge=[3000.0, 3000.0], arcline_path_3={}, connectivity={})
        self._count = 0

    def token(self) -> str:
        self._count += 1
        return f"{self._count:032x}"

    def nodes(self, points) -> list[str]:
        tokens = []
        for x, y in np.asarray(points, dtype=np.float64).reshape(-1, 2):
            tokens.append(self.token())
            self.doc["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
        return tokens

    def polygon(self, exterior, holes=()) -> str:
        token = self.token()
        self.doc["polygon"].append({"token": token, "exterior_node_tokens": self.nodes(exterior),
                                    "holes": [{"node_tokens": self.nodes(h)} for h in holes]})
        return token

    def line(self, points) -> str:
        token = self.token()
        self.doc["line"].append({"token": token, "node_tokens": self.nodes(points)})
        return token

    def drivable_area(self, polygons) -> str:
        """One drivable_area record of several polygons, each (exterior, holes)."""
        token = self.token()
        self.doc["drivable_area"].append({"token": token, "polygon_tokens": [self.polygon(e, h) for e, h in polygons]})
        return token

    def area(self, layer: str, exterior, holes=()) -> str:
        token = self.token()
        record = {"token": token, "polygon_token": self.polygon(exterior, holes)}
        if layer == "stop_line":
            record.update(stop_line_type="STOP_SIGN", ped_crossing_tokens=[], traffic_light_tokens=[])
        self.doc[layer].append(record)
        return token

    def divider(self, layer: str, points) -> str:
        token = self.token()
        self.doc[layer].append({"token": token, "line_token": self.line(points)})
        return token

    def write(self, dataroot: Path, location: str = "boston-seaport") -> Path:
        path = Path(dataroot) / "maps" / "expansion" / f"{location}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.doc))
        return path


def star(rng: np.random.Generator, centre, r_min: float, r_max: float, k: int) -> np.ndarray:
    """A star-shaped simple polygon about ``centre`` (k vertices, radii in [r_min, r_max]), CCW."""
    angles = np.sort(rng.uniform(0, 2 * math.pi, k))
    radii = rng.uniform(r_min, r_max, k)
    return np.asarray(centre) + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)


def rectangle(centre, length: float, width: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [length, width]
    return np.asarray(centre) + corners @ np.array([[c, s], [-s, c]])


def winding_line(rng: np.random.Generator, start, heading: float, length: float, step: float = 7.0) -> np.ndarray:
    """A polyline that turns as it goes (so a patch cuts it into several pieces)."""
    points = [np.asarray(start, dtype=np.float64)]
    for _ in range(int(length / step)):
        heading += rng.normal(0.0, 0.35)
        points.append(points[-1] + step * np.array([math.cos(heading), math.sin(heading)]))
    return np.array(points)


def random_map(rng: np.random.Generator, centre=(600.0, 1700.0), radius: float = 110.0, scale: int = 1) -> MapBuilder:
    """Every feature the protocols must get right, scattered over a disc of ``radius`` metres
    about ``centre``: drivable_area records of several star polygons with holes (overlapping
    each other), ped crossings (one of them a bow-tie, invalid), walkways with holes, stop
    lines, car parks, and road / lane dividers that wind through the disc. ``scale``
    multiplies the counts."""
    b = MapBuilder()
    c = np.asarray(centre, dtype=np.float64)

    def somewhere(spread: float = radius) -> np.ndarray:
        return c + rng.uniform(-spread, spread, 2)

    for _ in range(3 * scale):
        polygons = []
        for _ in range(int(rng.integers(2, 4))):
            p = somewhere()
            outer = star(rng, p, 25.0, 45.0, int(rng.integers(8, 20)))
            holes = [star(rng, p + rng.uniform(-4, 4, 2), 3.0, 12.0, int(rng.integers(5, 9)))] if rng.uniform() < 0.7 else []
            polygons.append((outer, holes))
        b.drivable_area(polygons)
    for _ in range(6 * scale):
        b.area("ped_crossing", rectangle(somewhere(), rng.uniform(6, 14), rng.uniform(3, 5), rng.uniform(0, math.pi)))
    p = somewhere(radius * 0.3)
    b.area("ped_crossing", p + np.array([[0.0, 0.0], [12.0, 9.0], [12.0, 0.0], [0.0, 9.0]]))  # a bow-tie: invalid
    for _ in range(4 * scale):
        p = somewhere()
        b.area("walkway", star(rng, p, 10.0, 20.0, 12), [star(rng, p, 2.0, 6.0, 6)])
    for _ in range(4 * scale):
        b.area("stop_line", rectangle(somewhere(), rng.uniform(3, 8), rng.uniform(0.4, 1.2), rng.uniform(0, math.pi)))
    for _ in range(2 * scale):
        p = somewhere()
        b.area("carpark_area", star(rng, p, 8.0, 22.0, 10), [star(rng, p, 1.5, 4.0, 5)] if rng.uniform() < 0.5 else [])
    for layer in ("road_divider", "lane_divider"):
        for _ in range(4 * scale):
            b.divider(layer, winding_line(rng, somewhere(), rng.uniform(0, 2 * math.pi), rng.uniform(100, 260)))
    return b


def write_city_map(path: Path, blocks: tuple[int, int], seed: int = 0, origin=(300.0, 300.0)) -> dict[str, int]:
    """A map expansion the size of a real one, streamed to ``path`` (never held as Python
    objects): a grid of city blocks of 120 m with 20 m roads. Per block: a drivable road ring
    around it (4 ring polygons to a drivable_area record), a walkway ring with its hole, 4 ped
    crossings, 4 stop lines, a car park every third block, 2 road and 4 lane dividers with a node
    every metre; and what real files hold besides (lane, road_segment and road_block polygons,
    arcline_path_3 entries) for the reader to skip. Nodes have UUID tokens, as the real files.
    Returns the record counts."""
    rng = np.random.default_rng(seed)
    counter = iter(range(1 << 62))
    block, road = 120.0, 20.0
    pitch = block + road
    out = {key: [] for key in DEVKIT_LIST_KEYS}  # each a list of JSON texts of one block, joined per block
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts = {key: 0 for key in DEVKIT_LIST_KEYS}

    def token() -> str:
        h = f"{next(counter):032x}"
        return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"

    node_texts: list[str] = []

    def nodes(points: np.ndarray) -> list[str]:
        tokens = [token() for _ in range(len(points))]
        node_texts.extend(f'{{"token": "{t}", "x": {x!r}, "y": {y!r}}}' for t, (x, y) in zip(tokens, points.tolist()))
        return tokens

    def polygon(exterior: np.ndarray, holes=()) -> str:
        t = token()
        hole_text = ", ".join(f'{{"node_tokens": {json.dumps(nodes(h))}}}' for h in holes)
        out["polygon"].append(f'{{"token": "{t}", "exterior_node_tokens": {json.dumps(nodes(exterior))}, "holes": [{hole_text}]}}')
        return t

    def line(points: np.ndarray) -> str:
        t = token()
        out["line"].append(f'{{"token": "{t}", "node_tokens": {json.dumps(nodes(points))}}}')
        return t

    def square_ring(cx: float, cy: float, half: float, step: float) -> np.ndarray:
        k = max(1, int(2 * half / step))
        s = np.linspace(-half, half, k, endpoint=False)
        edges = [np.stack([s, np.full(k, -half)], 1), np.stack([np.full(k, half), s], 1),
                 np.stack([-s, np.full(k, half)], 1), np.stack([np.full(k, -half), -s], 1)]
        return np.concatenate(edges) + [cx, cy] + rng.normal(0, 0.05, (4 * k, 2))

    with open(path, "w") as f:
        f.write('{"version": "1.3", "canvas_edge": [3000.0, 3000.0], "connectivity": {}, "arcline_path_3": {')
        first_arc = True
        drivable_pieces: list[str] = []
        for bx in range(blocks[0]):
            for by in range(blocks[1]):
                cx, cy = origin[0] + bx * pitch, origin[1] + by * pitch
                drivable_pieces.append(polygon(square_ring(cx, cy, pitch / 2 + 0.5, 2.0), [square_ring(cx, cy, block / 2, 2.0)]))
                if len(drivable_pieces) == 4:
                    out["drivable_area"].append(f'{{"token": "{token()}", "polygon_tokens": {json.dumps(drivable_pieces)}}}')
                    drivable_pieces = []
                out["walkway"].append(f'{{"token": "{token()}", "polygon_token": "{polygon(square_ring(cx, cy, block / 2, 1.0), [square_ring(cx, cy, block / 2 - 4, 1.0)])}"}}')
                for k in range(4):
                    yaw = k * math.pi / 2
                    direction = np.array([math.cos(yaw), math.sin(yaw)])
                    at = np.array([cx, cy]) + direction * (block / 2 + 10)
                    out["ped_crossing"].append(f'{{"token": "{token()}", "polygon_token": "{polygon(rectangle(at, 16.0, 4.0, yaw + math.pi / 2))}"}}')
                    stop = rectangle(at - direction * 4, 8.0, 0.6, yaw + math.pi / 2)
                    out["stop_line"].append(f'{{"token": "{token()}", "polygon_token": "{polygon(stop)}", "stop_line_type": "STOP_SIGN", '
                                            '"ped_crossing_tokens": [], "traffic_light_tokens": []}')
                if (bx + by) % 3 == 0:
                    out["carpark_area"].append(f'{{"token": "{token()}", "polygon_token": "{polygon(star(rng, (cx, cy), 20.0, 40.0, 40))}"}}')
                along = np.linspace(-pitch / 2, pitch / 2, int(pitch) + 1)
                for offset, layer in ((0.0, "road_divider"), (-5.0, "lane_divider"), (5.0, "lane_divider")):
                    for vertical in (False, True):
                        if layer == "road_divider" or offset != 0.0:
                            x = cx + pitch / 2 + offset + rng.normal(0, 0.03, len(along))
                            pts = np.stack([x, cy + along], 1) if vertical else np.stack([cx + along, cy + pitch / 2 + offset + rng.normal(0, 0.03, len(along))], 1)
                            out[layer].append(f'{{"token": "{token()}", "line_token": "{line(pts)}"}}')
                for k in range(8):  # what the reader skips: lanes (+ their arclines), road segments and blocks
                    t = token()
                    out["lane"].append(f'{{"token": "{t}", "polygon_token": "{polygon(star(rng, (cx, cy), 50.0, 70.0, 60))}", '
                                       '"lane_type": "CAR", "from_edge_line_token": null, "to_edge_line_token": null, '
                                       '"left_lane_divider_segments": [], "right_lane_divider_segments": []}')
                    pose = [round(float(v), 6) for v in rng.uniform(0, 3000, 3)]
                    arc = ", ".join(f'{{"start_pose": {pose}, "end_pose": {pose}, "shape": "LSR", "radius": 999.0, '
                                    f'"segment_length": [0.1, 20.5, 0.2]}}' for _ in range(3))
                    f.write(("" if first_arc else ", ") + f'"{t}": [{arc}]')
                    first_arc = False
                for _ in range(2):
                    out["road_segment"].append(f'{{"token": "{token()}", "polygon_token": "{polygon(star(rng, (cx, cy), 50.0, 70.0, 40))}", '
                                               '"is_intersection": false, "drivable_area_token": ""}')
                for _ in range(4):
                    out["road_block"].append(f'{{"token": "{token()}", "polygon_token": "{polygon(star(rng, (cx, cy), 30.0, 60.0, 20))}", '
                                             '"from_edge_line_token": null, "to_edge_line_token": null, "road_segment_token": ""}')
        if drivable_pieces:
            out["drivable_area"].append(f'{{"token": "{token()}", "polygon_tokens": {json.dumps(drivable_pieces)}}}')
        f.write("}")
        out["node"] = node_texts
        for key in DEVKIT_LIST_KEYS:
            f.write(f', "{key}": [')
            f.write(", ".join(out[key]))
            f.write("]")
            counts[key] = len(out[key])
        f.write("}")
    return counts
