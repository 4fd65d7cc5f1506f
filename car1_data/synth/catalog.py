"""What objects exist in the synthetic world: nuScenes categories at real sizes, their
attributes, colours and radar cross-sections."""
from __future__ import annotations

from dataclasses import dataclass

# nuScenes sizes are (width, length, height) in metres; means of real annotations.
@dataclass(frozen=True)
class CategorySpec:
    name: str
    size: tuple[float, float, float]
    rcs_dbsm: tuple[float, float]  # (mean, std) of the radar cross-section of one return
    returns_per_sweep: float  # mean radar returns per sweep at 40 m with one face in view
    speed: tuple[float, float]  # range of moving speeds, m/s (0, 0: never moves)
    windows: bool  # draw a window band on the side faces


VEHICLE_CATEGORIES: tuple[CategorySpec, ...] = (
    CategorySpec("vehicle.car", (1.87, 4.57, 1.64), (8.0, 4.0), 1.6, (4.0, 13.0), True),
    CategorySpec("vehicle.truck", (2.40, 6.30, 2.69), (14.0, 4.0), 2.4, (4.0, 11.0), True),
    CategorySpec("vehicle.bus.rigid", (2.89, 12.19, 3.48), (17.0, 4.0), 3.2, (4.0, 10.0), True),
    CategorySpec("vehicle.bus.bendy", (2.90, 9.00, 3.40), (17.0, 4.0), 3.0, (4.0, 10.0), True),
    CategorySpec("vehicle.trailer", (2.74, 12.00, 3.90), (18.0, 4.0), 3.0, (0.0, 0.0), False),
    CategorySpec("vehicle.construction", (3.09, 7.50, 3.40), (15.0, 4.0), 2.6, (2.0, 5.0), True),
    CategorySpec("vehicle.emergency.ambulance", (2.35, 6.30, 2.60), (13.0, 4.0), 2.2, (5.0, 13.0), True),
    CategorySpec("vehicle.emergency.police", (1.92, 4.92, 1.75), (8.0, 4.0), 1.6, (5.0, 13.0), True),
    CategorySpec("vehicle.motorcycle", (0.70, 2.06, 1.40), (3.0, 3.0), 0.8, (4.0, 12.0), False),
    CategorySpec("vehicle.bicycle", (0.55, 1.70, 1.26), (0.0, 3.0), 0.6, (2.5, 5.5), False),
)
# Relative frequencies of the vehicle categories (cars dominate, as in nuScenes).
VEHICLE_WEIGHTS: tuple[float, ...] = (0.58, 0.12, 0.05, 0.02, 0.04, 0.04, 0.015, 0.025, 0.05, 0.05)

PEDESTRIAN_CATEGORIES: tuple[CategorySpec, ...] = (
    CategorySpec("human.pedestrian.adult", (0.66, 0.75, 1.73), (-3.0, 3.0), 0.5, (0.8, 1.7), False),
    CategorySpec("human.pedestrian.child", (0.50, 0.55, 1.30), (-5.0, 3.0), 0.4, (0.8, 1.5), False),
    CategorySpec("human.pedestrian.construction_worker", (0.72, 0.70, 1.78), (-3.0, 3.0), 0.5, (0.6, 1.2), False),
)
PEDESTRIAN_WEIGHTS: tuple[float, ...] = (0.85, 0.07, 0.08)

BARRIER = CategorySpec("movable_object.barrier", (2.50, 0.60, 0.98), (2.0, 3.0), 0.8, (0.0, 0.0), False)
TRAFFIC_CONE = CategorySpec("movable_object.trafficcone", (0.45, 0.45, 1.05), (-4.0, 3.0), 0.35, (0.0, 0.0), False)

ALL_CATEGORIES: tuple[CategorySpec, ...] = VEHICLE_CATEGORIES + PEDESTRIAN_CATEGORIES + (BARRIER, TRAFFIC_CONE)
CATEGORY_BY_NAME: dict[str, CategorySpec] = {c.name: c for c in ALL_CATEGORIES}

# The full nuScenes category table (names and descriptions are the public schema); objects
# of the categories not listed above never occur in the synthetic world.
CATEGORY_DESCRIPTIONS: dict[str, str] = {
    "human.pedestrian.adult": "Adult subcategory.",
    "human.pedestrian.child": "Child subcategory.",
    "human.pedestrian.wheelchair": "Wheelchairs.",
    "human.pedestrian.stroller": "Strollers.",
    "human.pedestrian.personal_mobility": "Skateboards, segways, scooters.",
    "human.pedestrian.police_officer": "Police officer.",
    "human.pedestrian.construction_worker": "Construction worker.",
    "animal": "All animals.",
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.motorcycle": "Gasoline or electric powered 2-wheeled vehicle.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle.",
    "vehicle.bus.bendy": "Bendy bus subcategory.",
    "vehicle.bus.rigid": "Rigid bus subcategory.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.construction": "Vehicles primarily designed for construction.",
    "vehicle.emergency.ambulance": "All types of ambulances.",
    "vehicle.emergency.police": "All types of police vehicles.",
    "vehicle.trailer": "Any vehicle trailer.",
    "movable_object.barrier": "Temporary road barrier.",
    "movable_object.trafficcone": "All types of traffic cones.",
    "movable_object.pushable_pullable": "Objects that a pedestrian may push or pull.",
    "movable_object.debris": "Movable object that is left on the driveable surface.",
    "static_object.bicycle_rack": "Area or device intended to park or secure bicycles.",
}

ATTRIBUTE_DESCRIPTIONS: dict[str, str] = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}

VISIBILITY_LEVELS: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)


def visibility_token(fraction: float) -> str:
    """nuScenes visibility token of a visible fraction in [0, 1]."""
    if fraction < 0.4:
        return "1"
    if fraction < 0.6:
        return "2"
    if fraction < 0.8:
        return "3"
    return "4"


def attributes_for(category: str, moving: bool, rng) -> list[str]:
    """Attribute names of one object (constant over its track)."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return ["cycle.with_rider"] if moving else ["cycle.without_rider"]
    if category.startswith("vehicle."):
        if moving:
            return ["vehicle.moving"]
        return ["vehicle.stopped"] if rng.random() < 0.05 else ["vehicle.parked"]
    if category.startswith("human.pedestrian"):
        return ["pedestrian.moving"] if moving else ["pedestrian.standing"]
    return []


# Body colours (RGB, 0-255), chosen to stay distinct from asphalt, pavement and grass.
VEHICLE_COLOURS: tuple[tuple[int, int, int], ...] = (
    (235, 235, 232), (20, 20, 24), (190, 30, 30), (30, 60, 160), (215, 185, 40),
    (40, 120, 60), (120, 20, 30), (40, 150, 160), (230, 110, 20), (60, 30, 90),
)
BUS_COLOURS = ((200, 40, 40), (240, 190, 30), (30, 90, 170), (235, 235, 230))
PEDESTRIAN_COLOURS = ((200, 60, 60), (40, 70, 150), (230, 200, 60), (40, 140, 90), (20, 20, 20), (220, 120, 180))
BARRIER_COLOUR = (235, 235, 235)
CONE_COLOUR = (250, 110, 10)
