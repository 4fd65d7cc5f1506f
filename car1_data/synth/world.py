"""The synthetic scene: a curved multi-lane road, a moving and turning ego vehicle, and
parked and moving objects, all as smooth functions of time (seconds from the scene's first
key frame). Everything lies on the flat ground plane z = 0 of the global frame.

Road layout, as lateral offsets d (metres, + = left of the ego's direction of travel) from
the centre line of the ego's lane:

    -12.0 .. -8.8  right pavement (pedestrians)        +12.3 .. +15.5 left pavement
    -7.6           right parking strip                 +10.8          left parking strip
    -5.9           bike lane (same direction)          +7.2, +3.6     oncoming lanes
    -3.6, 0.0      lanes in the ego's direction
Buildings (radar clutter only, not drawn) stand behind the pavements.

Along the road where the cameras look (``Street``): zebra crossings with stop lines before
them in both directions, a median island on the centre line (a hole in the drivable area) and
a car park behind one pavement, reached by a driveway through it. ``streetmap`` turns these
into the map's polygons and lines; the images are painted from the same geometry.

Scenes come two by two from each of the four nuScenes locations, and ``place_apart`` puts the
scenes of one location side by side in its global frame, so one map serves them all.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from car1_data.conventions import make_transform, rotation_from_euler
from car1_data.synth import catalog
from car1_data.synth.catalog import CategorySpec

DS = 0.5  # road centre-line sampling, metres

LANE_SAME = (0.0, -3.6)
LANE_ONCOMING = (3.6, 7.2)
BIKE_LANE = -5.9
PARKING = (-7.6, 10.8)
ROAD_EDGES = (-8.8, 12.3)
PAVEMENTS = ((-12.0, -8.8), (12.3, 15.5))
BUILDING_LINES = (-14.5, 18.0)
# Painted lines: (d, dashed); the solid one at +1.8 is the yellow road divider.
MARKINGS = ((-1.8, True), (1.8, False), (5.4, True), (-5.3, False))
ROAD_DIVIDER = 1.8
LANE_EDGES_SAME = (-5.3, -1.8, 1.8)  # right to left: bike-lane line, lane line, road divider
LANE_EDGES_ONCOMING = (1.8, 5.4, 9.0)  # the oncoming lanes' outer edge (9.0) has no paint
BIKE_LANE_EDGE = -6.5  # the bike lane spans -6.5 .. -5.3
# Street features (``Street``), in road coordinates.
ISLAND_D = (1.45, 2.15)  # the median island straddles the centre line, between the lanes' traffic
ISLAND_LENGTH = 14.0
CROSSING_WIDTH = 4.0  # along the road
STOP_GAP, STOP_DEPTH = 0.5, 2.0  # a stop-line area ends 0.5 m before the crossing, 2 m deep
CARPARK_DEPTH, CARPARK_LENGTH, DRIVEWAY_WIDTH = 12.0, 36.0, 6.0
LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage")
SCENES_PER_LOCATION_RUN = 2  # consecutive scenes share a location (and so a map), as logs do


@dataclass
class Road:
    """Centre line of the ego's lane, sampled every DS metres of arc length s."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray

    @classmethod
    def generate(cls, rng: np.random.Generator, s_min: float, s_max: float, ego_span: tuple[float, float]) -> "Road":
        s = np.arange(s_min, s_max + DS, DS)
        kappa = np.zeros_like(s)
        # Random segments of constant curvature, plus one clear turn where the ego drives.
        pos = s_min
        while pos < s_max:
            length = rng.uniform(25.0, 70.0)
            if rng.random() < 0.45:
                kappa[(s >= pos) & (s < pos + length)] = rng.choice([-1, 1]) / rng.uniform(60.0, 200.0)
            pos += length
        if rng.random() < 0.8:
            a, b = ego_span
            start = a + rng.uniform(0.0, 0.4) * max(b - a, 1.0)
            length = max(b - a, 20.0) * rng.uniform(0.6, 1.2)
            kappa[(s >= start) & (s < start + length)] = rng.choice([-1, 1]) / rng.uniform(35.0, 90.0)
        heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * DS)])
        heading += rng.uniform(-np.pi, np.pi) - np.interp(0.0, s, heading)
        x = np.concatenate([[0.0], np.cumsum(np.cos(0.5 * (heading[1:] + heading[:-1])) * DS)])
        y = np.concatenate([[0.0], np.cumsum(np.sin(0.5 * (heading[1:] + heading[:-1])) * DS)])
        return cls(s, x, y, heading)

    def shift(self, dx: float, dy: float) -> None:
        self.x = self.x + dx
        self.y = self.y + dy

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) of the centre line at arc length s (arrays)."""
        s = np.asarray(s, dtype=np.float64)
        h = np.interp(s, self.s, np.unwrap(self.heading))
        return np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), h

    def point(self, s, d) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading of the road) at arc length s and lateral offset d."""
        x, y, h = self.frame(s)
        d = np.asarray(d, dtype=np.float64)
        return x - d * np.sin(h), y + d * np.cos(h), h

    def band_polygon(self, d0: float, d1: float, s0: float | None = None, s1: float | None = None) -> np.ndarray:
        """(K, 2) outline of the band d0 <= d <= d1 (between s0 and s1)."""
        m = np.ones_like(self.s, dtype=bool)
        if s0 is not None:
            m &= (self.s >= s0) & (self.s <= s1)
        s = self.s[m]
        xa, ya, _ = self.point(s, d0)
        xb, yb, _ = self.point(s, d1)
        return np.concatenate([np.stack([xa, ya], 1), np.stack([xb, yb], 1)[::-1]])


@dataclass(frozen=True)
class Street:
    """Where the street's features lie along the road (arc lengths s, metres)."""

    crossings: tuple[float, ...]  # centre of each zebra crossing
    islands: tuple[tuple[float, float], ...]  # s ranges of the median islands
    carpark_side: float  # +1: behind the left pavement, -1: behind the right one
    carpark: tuple[float, float]  # s range of the lot
    driveway: tuple[float, float]  # s range of its driveway through the pavement

    @classmethod
    def plan(cls, rng: np.random.Generator, road: Road, s_lo: float, s_hi: float) -> "Street":
        """Features in [s_lo, s_hi] (where the cameras look), in a random order with random gaps."""
        span = s_hi - s_lo
        n_cross = int(rng.integers(1, 3)) + int(span // 150)
        n_island = 1 + int(span // 200)
        kinds = np.array([0] * n_cross + [1] * n_island)[rng.permutation(n_cross + n_island)]
        lengths = np.where(kinds == 0, 2 * (CROSSING_WIDTH / 2 + STOP_GAP + STOP_DEPTH) + 3.0, ISLAND_LENGTH + 6.0)
        gaps = rng.dirichlet(np.ones(len(kinds) + 1)) * max(span - lengths.sum(), 0.0)
        crossings, islands = [], []
        pos = s_lo
        for kind, length, gap in zip(kinds, lengths, gaps):
            pos += gap
            centre = pos + length / 2
            if kind == 0:
                crossings.append(round(float(centre), 2))
            else:
                islands.append((round(float(centre - ISLAND_LENGTH / 2), 2), round(float(centre + ISLAND_LENGTH / 2), 2)))
            pos += length
        # The car park: on a random side, unless the road curves so tightly that its far edge
        # would fold over on the inside of the bend (then on the outside).
        c0 = float(rng.uniform(s_lo, max(s_hi - CARPARK_LENGTH, s_lo)))
        c1 = c0 + CARPARK_LENGTH
        side = float(rng.choice([-1.0, 1.0]))
        kappa = np.gradient(np.unwrap(road.heading), road.s)
        near = (road.s >= c0) & (road.s <= c1)
        if (kappa[near] * side * (PAVEMENTS[1][1] + CARPARK_DEPTH)).max(initial=0.0) > 0.6:
            side = -side
        zones = [cls.crossing_zone(c) for c in crossings]
        starts = c0 + 3.0 + rng.permutation(np.arange(0.0, CARPARK_LENGTH - DRIVEWAY_WIDTH - 6.0 + 1e-9, 3.0))
        d0 = float(starts[0])
        for s in starts:  # a driveway clear of the crossings if one fits
            if all(s + DRIVEWAY_WIDTH < a - 1.0 or s > b + 1.0 for a, b in zones):
                d0 = float(s)
                break
        return cls(tuple(crossings), tuple(islands), side, (round(c0, 2), round(c1, 2)),
                   (round(d0, 2), round(d0 + DRIVEWAY_WIDTH, 2)))

    @staticmethod
    def crossing_zone(c: float) -> tuple[float, float]:
        """The s range of a crossing and its stop-line areas on both sides."""
        half = CROSSING_WIDTH / 2 + STOP_GAP + STOP_DEPTH
        return c - half, c + half


@dataclass
class EgoMotion:
    """Ego arc length along the road and small body motions, tabulated on a fine time grid."""

    t: np.ndarray
    s: np.ndarray
    d_amp: float
    d_freq: float
    pitch_amp: float
    roll_amp: float
    phase: float

    @classmethod
    def generate(cls, rng: np.random.Generator, t0: float, t1: float) -> "EgoMotion":
        t = np.arange(t0, t1 + 0.005, 0.005)
        if rng.random() < 0.15:
            v0, acc = rng.uniform(0.5, 3.0), rng.uniform(-0.3, 0.3)  # crawling in traffic
        else:
            v0, acc = rng.uniform(4.0, 11.0), rng.uniform(-0.8, 0.8)
        v = np.clip(v0 + acc * (t - t0), 0.5, 14.0)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        s -= np.interp(0.0, t, s)
        return cls(t, s, rng.uniform(0.0, 0.15), rng.uniform(0.05, 0.2), np.radians(rng.uniform(0.05, 0.4)),
                   np.radians(rng.uniform(0.05, 0.3)), rng.uniform(0, 2 * np.pi))

    def s_at(self, t) -> np.ndarray:
        return np.interp(t, self.t, self.s)


@dataclass
class Objects:
    """All objects of a scene, as parameter arrays (one row per object).

    kind 0 static at (s, d); kind 1 lane traffic s = s0 + v t; kind 2 follows the ego,
    s = s_ego(t) + s0. The object's yaw is the road heading at s plus ``yaw_offset``.
    """

    category: list[str]
    size: np.ndarray  # (N, 3) width, length, height
    colour: np.ndarray  # (N, 3) uint8 RGB
    kind: np.ndarray  # (N,)
    s0: np.ndarray
    v: np.ndarray  # signed speed along s, m/s
    d: np.ndarray
    yaw_offset: np.ndarray
    attributes: list[list[str]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.category)

    @property
    def moving(self) -> np.ndarray:
        return self.kind != 0


@dataclass
class Scene:
    index: int
    name: str
    rng_seed: int
    road: Road
    ego: EgoMotion
    objects: Objects
    reflectors: np.ndarray  # (M, 3): global x, y, rcs of static clutter (building fronts, poles)
    night: bool
    rain: bool
    description: str
    location: str
    sun: np.ndarray  # unit vector towards the sun, global frame
    street: Street | None = None
    offset: tuple[float, float] = (0.0, 0.0)  # where ``place`` moved the scene in its location's frame

    def place(self, offset: tuple[float, float]) -> None:
        """Move the whole scene (road, hence ego and objects, and clutter) by ``offset``."""
        self.road.shift(*offset)
        self.reflectors[:, :2] += offset
        self.offset = (self.offset[0] + offset[0], self.offset[1] + offset[1])

    # ------------------------------------------------------------------ ego
    def ego_pose(self, t: float) -> np.ndarray:
        """ego_to_global (4x4) at time t."""
        e = self.ego
        s = e.s_at(t)
        d = e.d_amp * np.sin(2 * np.pi * e.d_freq * t + e.phase)
        x, y, h = self.road.point(s, d)
        # Heading follows the lateral wobble's slope; pitch and roll are small oscillations.
        ds = max(float(np.interp(t + 0.05, e.t, e.s) - np.interp(t - 0.05, e.t, e.s)), 1e-3)
        dd = e.d_amp * (np.sin(2 * np.pi * e.d_freq * (t + 0.05) + e.phase) - np.sin(2 * np.pi * e.d_freq * (t - 0.05) + e.phase))
        yaw = float(h) + float(np.arctan2(dd, ds))
        pitch = e.pitch_amp * np.sin(1.3 * t + e.phase)
        roll = e.roll_amp * np.sin(0.9 * t + 2 * e.phase)
        return make_transform(rotation_from_euler(yaw, pitch, roll), [float(x), float(y), 0.0])

    def sensor_velocity(self, t: float, sensor_to_ego: np.ndarray) -> np.ndarray:
        """Global xy velocity of a sensor origin (lever arm included), m/s."""
        h = 0.01
        p1 = (self.ego_pose(t + h) @ sensor_to_ego)[:2, 3]
        p0 = (self.ego_pose(t - h) @ sensor_to_ego)[:2, 3]
        return (p1 - p0) / (2 * h)

    # ------------------------------------------------------------------ objects
    def object_s(self, t: float) -> np.ndarray:
        o = self.objects
        s = o.s0 + o.v * t
        follow = o.kind == 2
        if follow.any():
            s = np.where(follow, o.s0 + self.ego.s_at(t), s)
        return s

    def object_states(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (N, 3), yaws (N,) and global xy velocities (N, 2) of all objects at t."""
        def pose(tt):
            x, y, h = self.road.point(self.object_s(tt), self.objects.d)
            return x, y, h
        x, y, h = pose(t)
        centres = np.stack([x, y, self.objects.size[:, 2] / 2], axis=1)
        yaw = h + self.objects.yaw_offset
        dt = 0.01
        x1, y1, _ = pose(t + dt)
        x0, y0, _ = pose(t - dt)
        vel = np.stack([x1 - x0, y1 - y0], axis=1) / (2 * dt)
        vel[~self.objects.moving] = 0.0
        return centres, yaw, vel


# ---------------------------------------------------------------------- generation

def _pick(rng, specs: tuple[CategorySpec, ...], weights) -> CategorySpec:
    w = np.asarray(weights, dtype=np.float64)
    return specs[int(rng.choice(len(specs), p=w / w.sum()))]


def _jitter_size(rng, spec: CategorySpec) -> tuple[float, float, float]:
    w, l, h = spec.size
    f = rng.normal(1.0, 0.06, 3).clip(0.85, 1.15)
    return (round(w * f[0], 3), round(l * f[1], 3), round(h * f[2], 3))


def _colour(rng, spec: CategorySpec) -> tuple[int, int, int]:
    name = spec.name
    if name.startswith("vehicle.bus"):
        return catalog.BUS_COLOURS[rng.integers(len(catalog.BUS_COLOURS))]
    if name == "vehicle.emergency.ambulance":
        return (240, 240, 235)
    if name == "vehicle.emergency.police":
        return (30, 40, 110)
    if name == "vehicle.construction":
        return (235, 170, 20)
    if name.startswith("vehicle."):
        return catalog.VEHICLE_COLOURS[rng.integers(len(catalog.VEHICLE_COLOURS))]
    if name.startswith("human."):
        return catalog.PEDESTRIAN_COLOURS[rng.integers(len(catalog.PEDESTRIAN_COLOURS))]
    if name == catalog.BARRIER.name:
        return catalog.BARRIER_COLOUR
    return catalog.CONE_COLOUR


class _Builder:
    def __init__(self, rng):
        self.rng = rng
        self.rows: list[dict] = []

    def add(self, spec, kind, s0, v, d, yaw_offset=0.0, moving=None):
        size = _jitter_size(self.rng, spec)
        moving = kind != 0 if moving is None else moving
        self.rows.append(dict(category=spec.name, size=size, colour=_colour(self.rng, spec), kind=kind, s0=s0, v=v, d=d,
                              yaw_offset=yaw_offset, attributes=catalog.attributes_for(spec.name, moving, self.rng)))
        return size

    def build(self) -> Objects:
        r = self.rows
        return Objects(
            category=[x["category"] for x in r],
            size=np.array([x["size"] for x in r], dtype=np.float64).reshape(-1, 3),
            colour=np.array([x["colour"] for x in r], dtype=np.uint8).reshape(-1, 3),
            kind=np.array([x["kind"] for x in r], dtype=np.int64),
            s0=np.array([x["s0"] for x in r], dtype=np.float64),
            v=np.array([x["v"] for x in r], dtype=np.float64),
            d=np.array([x["d"] for x in r], dtype=np.float64),
            yaw_offset=np.array([x["yaw_offset"] for x in r], dtype=np.float64),
            attributes=[x["attributes"] for x in r],
        )


def _groups(rng, total: int, lo: int, hi: int) -> list[int]:
    """Split ``total`` items into groups of lo..hi-1 (the last may be smaller)."""
    out = []
    while total > 0:
        k = int(min(total, rng.integers(lo, hi)))
        out.append(k)
        total -= k
    return out


def _place_along(rng, count, lo, hi, lengths, gap):
    """Sorted centre positions for ``count`` items of the given lengths in [lo, hi] with
    random gaps of at least ``gap``; fewer if they do not fit."""
    out = []
    pos = lo + rng.uniform(0.0, 6.0)
    for length in lengths[:count]:
        centre = pos + length / 2
        if centre + length / 2 > hi:
            break
        out.append(centre)
        pos = centre + length / 2 + gap + rng.exponential(gap * 2)
    return out


def generate_scene(index: int, seed: int, n_samples: int, n_objects: int, forced_vehicles: list[str]) -> Scene:
    rng = np.random.default_rng([seed, index, 0x5C3E])
    duration = (n_samples - 1) * 0.5 + 0.2
    ego = EgoMotion.generate(rng, -1.0, duration + 1.0)
    s_end = float(ego.s_at(duration))
    lo, hi = -45.0, s_end + 65.0  # where objects are when the ego passes
    reach = 13.0 * (duration + 1.0) + 20.0
    road = Road.generate(rng, lo - reach - 10.0, hi + reach + 10.0, (0.0, s_end))
    b = _Builder(rng)

    n_vehicles = int(round(n_objects * 0.55))
    n_peds = int(round(n_objects * 0.2))
    n_barriers = int(round(n_objects * 0.12))
    n_cones = max(0, n_objects - n_vehicles - n_peds - n_barriers)

    vehicle_specs = [catalog.CATEGORY_BY_NAME[c] for c in forced_vehicles]
    while len(vehicle_specs) < n_vehicles:
        vehicle_specs.append(_pick(rng, catalog.VEHICLE_CATEGORIES, catalog.VEHICLE_WEIGHTS))
    vehicle_specs = vehicle_specs[:max(n_vehicles, len(forced_vehicles))]
    order = rng.permutation(len(vehicle_specs))
    vehicle_specs = [vehicle_specs[i] for i in order]

    cycles = [v for v in vehicle_specs if v.name == "vehicle.bicycle"]
    never_moves = [v for v in vehicle_specs if v.speed == (0.0, 0.0)]
    others = [v for v in vehicle_specs if v not in cycles and v not in never_moves]
    n_moving = int(round(len(others) * 0.5))
    movers, parked = others[:n_moving], others[n_moving:] + never_moves
    moving_cycles = cycles[: (len(cycles) + 1) // 2]
    parked += cycles[len(moving_cycles):]

    # Moving traffic: same-direction lane, two oncoming lanes, ego lane followers; one speed per lane.
    lanes = [(LANE_SAME[1], +1.0), (LANE_ONCOMING[0], -1.0), (LANE_ONCOMING[1], -1.0), (LANE_SAME[0], 0.0)]
    per_lane: list[list[CategorySpec]] = [[] for _ in lanes]
    for i, spec in enumerate(movers):
        per_lane[int(rng.choice(len(lanes), p=[0.3, 0.3, 0.25, 0.15]))].append(spec)
    t_mid = duration / 2
    for (d, direction), specs in zip(lanes, per_lane):
        if not specs:
            continue
        if direction == 0.0:  # ahead of and behind the ego, at the ego's speed
            gaps = [rng.uniform(10.0, 30.0), -rng.uniform(9.0, 25.0)]
            for spec, g in zip(specs[:2], gaps):
                g = g + np.sign(g) * (spec.size[1] / 2 + 2.5)
                b.add(spec, 2, g, 0.0, d + rng.normal(0.0, 0.1))
            continue
        speed = rng.uniform(5.0, 12.0)
        lengths = [s.size[1] for s in specs]
        centres = _place_along(rng, len(specs), lo - 20.0, hi + 20.0, lengths, 6.0)
        for spec, c in zip(specs, centres):
            v = direction * speed
            b.add(spec, 1, c - v * t_mid, v, d + rng.normal(0.0, 0.15), np.pi if direction < 0 else 0.0)
    if moving_cycles:
        speed = rng.uniform(3.0, 5.5)
        centres = _place_along(rng, len(moving_cycles), lo, hi, [c.size[1] for c in moving_cycles], 4.0)
        for spec, c in zip(moving_cycles, centres):
            b.add(spec, 1, c - speed * t_mid, speed, BIKE_LANE + rng.normal(0.0, 0.1))

    # Parking strips: parked vehicles interleaved with barrier rows and cone groups.
    strips = {PARKING[0]: [], PARKING[1]: []}
    for spec in parked:
        strips[PARKING[int(rng.random() < 0.45)]].append(("vehicle", spec))
    barrier_groups = _groups(rng, n_barriers, 2, 5)
    cone_groups = _groups(rng, n_cones, 3, 7)
    for k in barrier_groups:
        strips[PARKING[int(rng.random() < 0.5)]].append(("barrier", k))
    for k in cone_groups:
        strips[PARKING[int(rng.random() < 0.5)]].append(("cone", k))
    for d_strip, items in strips.items():
        order = rng.permutation(len(items))
        items = [items[i] for i in order]
        lengths = []
        for kind, what in items:
            if kind == "vehicle":
                lengths.append(what.size[1])
            elif kind == "barrier":
                lengths.append(what * catalog.BARRIER.size[0])
            else:
                lengths.append(what * 1.6)
        centres = _place_along(rng, len(items), lo, hi, lengths, 0.8)
        for (kind, what), c, length in zip(items, centres, lengths):
            if kind == "vehicle":
                flip = np.pi if rng.random() < (0.5 if d_strip > 0 else 0.1) else 0.0
                w = what.size[0]
                # Cycles park on the pavement edge; cars against the kerb.
                dd = d_strip + (0.0 if what.size[0] > 1.2 else np.sign(d_strip) * 0.4)
                b.add(what, 0, c, 0.0, dd + rng.normal(0.0, 0.08) - np.sign(d_strip) * max(0.0, w - 2.0) / 2,
                      flip + rng.normal(0.0, 0.03))
            elif kind == "barrier":
                start = c - length / 2
                for j in range(what):
                    b.add(catalog.BARRIER, 0, start + (j + 0.5) * catalog.BARRIER.size[0] * 1.02, 0.0,
                          d_strip + rng.normal(0.0, 0.05), np.pi / 2 + rng.normal(0.0, 0.03))
            else:
                start = c - length / 2
                dd = d_strip + rng.uniform(-0.4, 0.4)
                for j in range(what):
                    b.add(catalog.TRAFFIC_CONE, 0, start + (j + 0.5) * 1.6, 0.0, dd + rng.normal(0.0, 0.1),
                          rng.uniform(-np.pi, np.pi))

    # Pedestrians on the pavements: walking slots (one speed per slot) and standers at the kerb.
    slots = []
    for (a, bnd) in PAVEMENTS:
        width = bnd - a
        for k, direction in enumerate((+1.0, +1.0, -1.0, -1.0)):
            slots.append((a + width * (k + 1.0) / 5.0, direction * rng.uniform(0.9, 1.6)))
    per_slot: dict[int, list] = {}
    standers = []
    for _ in range(n_peds):
        spec = _pick(rng, catalog.PEDESTRIAN_CATEGORIES, catalog.PEDESTRIAN_WEIGHTS)
        if rng.random() < 0.65:
            per_slot.setdefault(int(rng.integers(len(slots))), []).append(spec)
        else:
            standers.append(spec)
    for k, specs in per_slot.items():
        d, v = slots[k]
        centres = _place_along(rng, len(specs), lo, hi, [1.0] * len(specs), 1.5)
        for spec, c in zip(specs, centres):
            b.add(spec, 1, c - v * t_mid, v, d, 0.0 if v > 0 else np.pi)
    side = [PAVEMENTS[0][1] - 0.4, PAVEMENTS[1][0] + 0.4]
    for j, group in enumerate((standers[0::2], standers[1::2])):
        centres = _place_along(rng, len(group), lo, hi, [0.8] * len(group), 1.0)
        for spec, c in zip(group, centres):
            b.add(spec, 0, c, 0.0, side[j], rng.uniform(-np.pi, np.pi), moving=False)

    objects = b.build()

    # Static radar clutter: building fronts behind the pavements, and street poles.
    s_ref = np.arange(road.s[0] + 5, road.s[-1] - 5, 1.2)
    refl = []
    for d_line in BUILDING_LINES:
        keep = rng.random(len(s_ref)) < 0.7
        ss = s_ref[keep] + rng.uniform(-0.6, 0.6, keep.sum())
        dd = d_line + np.sign(d_line) * rng.exponential(1.0, keep.sum())
        x, y, _ = road.point(ss, dd)
        refl.append(np.stack([x, y, rng.normal(6.0, 5.0, len(ss))], 1))
    poles = np.arange(road.s[0] + rng.uniform(0, 25), road.s[-1], 25.0)
    for d_pole in (PAVEMENTS[0][0] + 0.5, PAVEMENTS[1][1] - 0.5):
        x, y, _ = road.point(poles, d_pole)
        refl.append(np.stack([x, y, rng.normal(10.0, 3.0, len(poles))], 1))
    # Trees, signs and fences scattered beyond the buildings.
    n_scatter = int((road.s[-1] - road.s[0]) * 4.0)
    ss = rng.uniform(road.s[0], road.s[-1], n_scatter)
    dd = rng.choice([-1.0, 1.0], n_scatter) * rng.uniform(20.0, 120.0, n_scatter) + 2.0
    x, y, _ = road.point(ss, dd)
    refl.append(np.stack([x, y, rng.normal(3.0, 5.0, n_scatter)], 1))
    reflectors = np.concatenate(refl)

    u = rng.random()
    night, rain = u < 0.15, 0.15 <= u < 0.3
    sun_az, sun_el = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(25.0, 65.0))
    sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    location = LOCATIONS[(index // SCENES_PER_LOCATION_RUN) % len(LOCATIONS)]
    # The street's features draw from their own generator: the objects, clutter and weather
    # above are those of worlds made before the map existed.
    street = Street.plan(np.random.default_rng([seed, index, 0x57EE7]), road, -25.0, s_end + 35.0)
    scene = Scene(index, f"scene-{index + 1:04d}", seed, road, ego, objects, reflectors, night, rain, "", location, sun,
                  street)
    scene.description = describe(scene, rng)
    return scene


def describe(scene: Scene, rng) -> str:
    cats = scene.objects.category
    parts = []
    if scene.night:
        parts.append("Night")
    if scene.rain:
        parts.append("Rain")
    moving = scene.objects.moving
    if any(c == "vehicle.car" and not m for c, m in zip(cats, moving)):
        parts.append("parked cars")
    for name, word in (("vehicle.bus.rigid", "bus"), ("vehicle.truck", "truck"), ("vehicle.bus.bendy", "bendy bus"),
                       ("vehicle.construction", "construction vehicle"), ("vehicle.trailer", "trailer")):
        if name in cats:
            parts.append(word)
    if any(c.startswith("human.") for c in cats):
        parts.append("peds")
    if "movable_object.trafficcone" in cats or "movable_object.barrier" in cats:
        parts.append("cones and barriers")
    turn = np.unwrap(scene.road.heading)
    a = np.interp(scene.ego.s[-1], scene.road.s, turn) - np.interp(0.0, scene.road.s, turn)
    if abs(a) > 0.25:
        parts.append("turn left" if a > 0 else "turn right")
    text = ", ".join(parts) if parts else "Empty street"
    return text[0].upper() + text[1:]


MAP_RESOLUTION = 0.1  # metres per pixel of the semantic-prior map PNG (the devkit's default)
MAP_MARGIN = 25.0  # metres of verge around each scene's footprint, and between scenes


def place_apart(locations: list[str], footprints: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple[float, float]]:
    """Offsets (whole metres) that put each scene's footprint (lo, hi corners of its map
    geometry) in the positive quadrant of its location's frame, the scenes of one location in
    rows side by side, ``MAP_MARGIN`` apart, so their maps never overlap."""
    offsets: list[tuple[float, float]] = [(0.0, 0.0)] * len(locations)
    for loc in dict.fromkeys(locations):
        members = [i for i, name in enumerate(locations) if name == loc]
        per_row = int(np.ceil(np.sqrt(len(members))))
        y = MAP_MARGIN
        for r in range(0, len(members), per_row):
            row = members[r:r + per_row]
            x = MAP_MARGIN
            for i in row:
                lo, hi = footprints[i]
                offsets[i] = (float(np.ceil(x - lo[0])), float(np.ceil(y - lo[1])))
                x = offsets[i][0] + hi[0] + MAP_MARGIN
            y = max(offsets[i][1] + footprints[i][1][1] for i in row) + MAP_MARGIN
    return offsets
