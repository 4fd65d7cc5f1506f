"""The synthetic street as map geometry in the global frame: the polygons and lines the map
expansion holds (``expansion``) and the paint the cameras see (``render``), both from here, so
the images and the map agree by construction.

Everything is built in road coordinates (s along the ego's lane centre, d to its left, see
``world``) as outlines in (s, d), densified every ``STEP`` metres along s and mapped to the
global frame with ``Road.point``; coordinates are rounded to 0.1 mm once, here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from car1_data.synth import world as W

STEP = 1.0  # metres between outline vertices along the road (chord error < 4 mm on the tightest bend)
PAINT_WIDTH = 0.15  # painted lines
DASH, DASH_PERIOD = 3.0, 9.0  # lane lines: 3 m painted, 6 m gap
STOP_BAR = 0.4  # the painted bar at the crossing side of a stop-line area
STRIPE, STRIPE_PERIOD = 0.5, 1.0  # zebra stripes across the road (each runs along it)
MARKING, YELLOW = "white", "yellow"


@dataclass
class Area:
    """One polygon: exterior (K, 2) and holes, global x, y in metres."""

    exterior: np.ndarray
    holes: list[np.ndarray] = field(default_factory=list)
    ends: tuple[np.ndarray, np.ndarray] | None = None  # a band's (2, 2) edges across it at its first and last s


@dataclass
class Lane:
    area: Area
    travel: float  # +1: the ego's direction (increasing s), -1: oncoming
    left: int | None  # index into StreetMap.dividers of the line on the lane's left (None: no paint)
    right: int | None


@dataclass
class Divider:
    """A painted line along the road: ``pieces`` are its continuous runs (between crossings
    and islands), each a (K, 2) polyline in the ego's direction of travel."""

    d: float
    dashed: bool
    colour: str
    road_divider: bool  # the centre line between the two directions (else a lane divider)
    pieces: list[np.ndarray]
    s_ranges: list[tuple[float, float]]


@dataclass
class StopLine:
    area: Area
    crossing: int  # index into StreetMap.crossings
    travel: float  # the direction of the traffic that stops there


@dataclass
class StreetMap:
    road: Area  # the carriageway kerb to kerb, islands as holes (drivable, and the road segment)
    carpark_drivable: Area  # the lot and its driveway through the pavement (drivable)
    carpark: Area  # the lot alone
    carpark_side: float
    road_blocks: list[Area]  # the ego's half and the oncoming half
    lanes: list[Lane]
    dividers: list[Divider]
    crossings: list[Area]
    stop_lines: list[StopLine]
    walkways: list[Area]
    islands: list[Area]
    paint: list[tuple[np.ndarray, str]]  # painted polygons and their colour
    road_heading_at_carpark: float

    def footprint(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners of everything on the map."""
        pts = np.concatenate([self.road.exterior, self.carpark.exterior] + [w.exterior for w in self.walkways])
        return pts.min(0), pts.max(0)


def _to_xy(road: W.Road, s: np.ndarray, d: np.ndarray) -> np.ndarray:
    x, y, _ = road.point(s, d)
    return np.round(np.stack([x, y], axis=1), 4)


def _outline(road: W.Road, vertices: list[tuple[float, float]], closed: bool = True) -> np.ndarray:
    """Global polyline through (s, d) vertices, each leg densified along s (d linear in s)."""
    pts = list(vertices) + ([vertices[0]] if closed else [])
    s_all, d_all = [], []
    for (sa, da), (sb, db) in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.ceil(abs(sb - sa) / STEP)))
        f = np.arange(n) / n
        s_all.append(sa + (sb - sa) * f)
        d_all.append(da + (db - da) * f)
    if not closed:
        s_all.append(np.array([pts[-1][0]]))
        d_all.append(np.array([pts[-1][1]]))
    return _to_xy(road, np.concatenate(s_all), np.concatenate(d_all))


def _edge(s0: float, s1: float, d: float, notches: list[tuple[float, float, float]]) -> list[tuple[float, float]]:
    """(s, d) vertices of a lateral edge at d from s0 to s1, stepping to d_notch over each
    notch (a, b, d_notch) (sorted, inside (s0, s1))."""
    out = [(s0, d)]
    for a, b, dn in notches:
        out += [(a, d), (a, dn), (b, dn), (b, d)]
    return out + [(s1, d)]


def _band(road, s0, s1, d0, d1, notches0=(), notches1=()) -> Area:
    """The region d0 <= d <= d1, s0 <= s <= s1 (edges notched as in ``_edge``)."""
    right = _edge(s0, s1, d0, list(notches0))
    left = _edge(s0, s1, d1, list(notches1))
    ends = tuple(_to_xy(road, np.array([s, s]), np.array([d0, d1])) for s in (s0, s1))
    return Area(_outline(road, right + left[::-1]), ends=ends)


def _minus(s0: float, s1: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[s0, s1] without the (sorted, possibly overlapping) cut ranges."""
    out, pos = [], s0
    for a, b in sorted(cuts):
        if a > pos:
            out.append((pos, min(a, s1)))
        pos = max(pos, b)
    if pos < s1:
        out.append((pos, s1))
    return [(a, b) for a, b in out if b - a > 0.5]


def build_street_map(scene: W.Scene) -> StreetMap:
    road, st = scene.road, scene.street
    s0, s1 = float(road.s[0]), float(road.s[-1])
    edge_r, edge_l = W.ROAD_EDGES
    isl_lo, isl_hi = W.ISLAND_D
    islands = [Area(_outline(road, [(a, isl_lo), (b, isl_lo), (b, isl_hi), (a, isl_hi)])) for a, b in st.islands]
    road_area = _band(road, s0, s1, edge_r, edge_l)
    road_area.holes = [i.exterior for i in islands]

    # The car park behind one pavement and its driveway (one drivable polygon touching the kerb).
    side = st.carpark_side
    kerb, back = (edge_l, W.PAVEMENTS[1][1]) if side > 0 else (edge_r, W.PAVEMENTS[0][0])
    far = back + side * W.CARPARK_DEPTH
    (c0, c1), (w0, w1) = st.carpark, st.driveway
    carpark_drivable = Area(_outline(road, [(w0, kerb), (w1, kerb), (w1, back), (c1, back), (c1, far), (c0, far),
                                            (c0, back), (w0, back)]))
    carpark = _band(road, c0, c1, min(back, far), max(back, far))

    walkways = []
    for a, b in W.PAVEMENTS:
        on_carpark_side = (a > 0) == (side > 0)
        for u, v in _minus(s0, s1, [(w0, w1)] if on_carpark_side else []):
            walkways.append(_band(road, u, v, a, b))

    notch_left = [(a, b, isl_lo) for a, b in st.islands]  # lanes and blocks left of the island
    notch_right = [(a, b, isl_hi) for a, b in st.islands]
    road_blocks = [_band(road, s0, s1, edge_r, W.ROAD_DIVIDER, notches1=notch_left),
                   _band(road, s0, s1, W.ROAD_DIVIDER, edge_l, notches0=notch_right)]

    # Painted lines, cut at the crossings (and the centre line at the islands).
    zones = [W.Street.crossing_zone(c) for c in st.crossings]
    cut_zones = [(a + W.STOP_DEPTH, b - W.STOP_DEPTH) for a, b in zones]  # lines run up to the stop bars
    dividers = []
    for d, dashed in W.MARKINGS:
        centre = d == W.ROAD_DIVIDER
        cuts = cut_zones + (list(st.islands) if centre else [])
        ranges = _minus(s0, s1, cuts)
        pieces = [_outline(road, [(a, d), (b, d)], closed=False) for a, b in ranges]
        dividers.append(Divider(d, dashed, YELLOW if centre else MARKING, centre, pieces, ranges))
    index_at = {dv.d: i for i, dv in enumerate(dividers)}

    # Lanes: the ego's direction right to left, then the oncoming ones; left/right as their drivers see it.
    lanes = []
    same, onc = W.LANE_EDGES_SAME, W.LANE_EDGES_ONCOMING
    lanes.append(Lane(_band(road, s0, s1, same[0], same[1]), 1.0, index_at.get(same[1]), index_at.get(same[0])))
    lanes.append(Lane(_band(road, s0, s1, same[1], same[2], notches1=notch_left), 1.0, index_at.get(same[2]),
                      index_at.get(same[1])))
    lanes.append(Lane(_band(road, s0, s1, onc[0], onc[1], notches0=notch_right), -1.0, index_at.get(onc[0]),
                      index_at.get(onc[1])))
    lanes.append(Lane(_band(road, s0, s1, onc[1], onc[2]), -1.0, index_at.get(onc[1]), None))

    crossings, stop_lines, paint = [], [], []
    half = W.CROSSING_WIDTH / 2
    for k, c in enumerate(st.crossings):
        crossings.append(_band(road, c - half, c + half, edge_r, edge_l))
        near, far_ = c - half - W.STOP_GAP, c - half - W.STOP_GAP - W.STOP_DEPTH
        stop_lines.append(StopLine(_band(road, far_, near, W.BIKE_LANE_EDGE, W.ROAD_DIVIDER), k, 1.0))
        paint.append((_band(road, near - STOP_BAR, near, W.BIKE_LANE_EDGE, W.ROAD_DIVIDER).exterior, MARKING))
        near, far_ = c + half + W.STOP_GAP, c + half + W.STOP_GAP + W.STOP_DEPTH
        stop_lines.append(StopLine(_band(road, near, far_, W.ROAD_DIVIDER, onc[2]), k, -1.0))
        paint.append((_band(road, near, near + STOP_BAR, W.ROAD_DIVIDER, onc[2]).exterior, MARKING))
        for d in np.arange(edge_r + 0.25, edge_l - STRIPE, STRIPE_PERIOD):
            paint.append((_band(road, c - half + 0.2, c + half - 0.2, d, d + STRIPE).exterior, MARKING))
    for dv in dividers:
        w = PAINT_WIDTH / 2
        for a, b in dv.s_ranges:
            runs = [(a, b)]
            if dv.dashed:
                starts = s0 + DASH_PERIOD * np.arange(np.floor((a - s0) / DASH_PERIOD), np.ceil((b - s0) / DASH_PERIOD))
                runs = [(max(u, a), min(u + DASH, b)) for u in starts if min(u + DASH, b) - max(u, a) > 0.2]
            paint += [(_band(road, u, v, dv.d - w, dv.d + w).exterior, dv.colour) for u, v in runs]
    _, _, h = road.frame(np.array([(c0 + c1) / 2]))
    return StreetMap(road_area, carpark_drivable, carpark, side, road_blocks, lanes, dividers, crossings, stop_lines,
                     walkways, islands, paint, float(h[0]))
