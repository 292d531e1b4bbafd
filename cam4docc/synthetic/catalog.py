"""What the synthetic world is made of: object kinds with their nuScenes category, their
OpenOccupancy class id, realistic sizes and speeds, and the colours the renderer paints them.

Sizes are (w, l, h) metres (nuScenes order); speeds are metres per second. Colours are sRGB
0..1 and well separated in chromaticity, so a pixel's hue tells its class even after shading.
"""

from __future__ import annotations

import dataclasses

#: OpenOccupancy / nuScenes-Occupancy class ids (see REFERENCE-FACTS.md).
NOISE, BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, TRAFFIC_CONE = range(9)
TRAILER, TRUCK, DRIVEABLE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = range(9, 17)
MOVABLE_CLASSES = (BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, TRAILER, TRUCK)


@dataclasses.dataclass(frozen=True)
class Kind:
    """One kind of object: how it is annotated, labelled, sized, moved and painted."""

    name: str
    category: str | None  # nuScenes category name; None = not annotated (buildings, trees)
    occupancy_class: int
    size: tuple[float, float, float]  # mean (w, l, h), metres
    size_jitter: float  # relative standard deviation of each dimension
    speed: tuple[float, float]  # cruise speed range when moving, m/s
    colour: tuple[float, float, float]
    reflectivity: float  # LiDAR intensity scale, 0..1
    moving_attribute: str | None = None
    still_attribute: str | None = None


KINDS: dict[str, Kind] = {
    kind.name: kind
    for kind in [
        Kind("car", "vehicle.car", CAR, (1.95, 4.62, 1.73), 0.07, (6.0, 13.0), (0.86, 0.13, 0.13), 0.55,
             "vehicle.moving", "vehicle.parked"),
        Kind("bus", "vehicle.bus.rigid", BUS, (2.95, 11.2, 3.45), 0.05, (5.0, 10.0), (0.93, 0.80, 0.08), 0.6,
             "vehicle.moving", "vehicle.stopped"),
        Kind("truck", "vehicle.truck", TRUCK, (2.5, 6.9, 2.85), 0.10, (5.0, 11.0), (0.12, 0.30, 0.92), 0.6,
             "vehicle.moving", "vehicle.parked"),
        Kind("trailer", "vehicle.trailer", TRAILER, (2.9, 10.5, 3.6), 0.08, (5.0, 11.0), (0.52, 0.18, 0.82), 0.5,
             "vehicle.moving", "vehicle.parked"),
        Kind("construction", "vehicle.construction", CONSTRUCTION, (2.85, 6.4, 3.2), 0.10, (0.5, 2.5),
             (0.95, 0.52, 0.05), 0.6, "vehicle.moving", "vehicle.parked"),
        Kind("bicycle", "vehicle.bicycle", BICYCLE, (0.6, 1.7, 1.3), 0.06, (3.0, 6.5), (0.08, 0.80, 0.85), 0.45,
             "cycle.with_rider", "cycle.without_rider"),
        Kind("motorcycle", "vehicle.motorcycle", MOTORCYCLE, (0.77, 2.1, 1.47), 0.06, (6.0, 13.0),
             (0.88, 0.12, 0.75), 0.5, "cycle.with_rider", "cycle.without_rider"),
        Kind("pedestrian", "human.pedestrian.adult", PEDESTRIAN, (0.67, 0.73, 1.76), 0.06, (0.8, 1.8),
             (0.15, 0.80, 0.20), 0.35, "pedestrian.moving", "pedestrian.standing"),
        Kind("child", "human.pedestrian.child", PEDESTRIAN, (0.5, 0.5, 1.3), 0.08, (0.8, 1.6),
             (0.15, 0.80, 0.20), 0.35, "pedestrian.moving", "pedestrian.standing"),
        Kind("worker", "human.pedestrian.construction_worker", PEDESTRIAN, (0.7, 0.72, 1.78), 0.05, (0.5, 1.2),
             (0.15, 0.80, 0.20), 0.35, "pedestrian.moving", "pedestrian.standing"),
        Kind("barrier", "movable_object.barrier", BARRIER, (0.5, 2.5, 1.0), 0.05, (0.0, 0.0), (0.90, 0.90, 0.86), 0.8),
        Kind("cone", "movable_object.trafficcone", TRAFFIC_CONE, (0.41, 0.41, 1.05), 0.05, (0.0, 0.0),
             (1.00, 0.33, 0.45), 0.9),
        Kind("building", None, MANMADE, (12.0, 18.0, 9.0), 0.35, (0.0, 0.0), (0.58, 0.52, 0.47), 0.3),
        Kind("pole", None, MANMADE, (0.3, 0.3, 6.0), 0.1, (0.0, 0.0), (0.50, 0.50, 0.52), 0.5),
        Kind("tree", None, VEGETATION, (3.0, 3.0, 6.5), 0.25, (0.0, 0.0), (0.24, 0.45, 0.16), 0.25),
        Kind("hedge", None, VEGETATION, (1.2, 6.0, 1.4), 0.2, (0.0, 0.0), (0.24, 0.45, 0.16), 0.25),
    ]
}

#: Colours of the ground classes and the sky (sRGB 0..1).
GROUND_COLOURS = {DRIVEABLE: (0.36, 0.36, 0.38), SIDEWALK: (0.68, 0.66, 0.60), TERRAIN: (0.45, 0.52, 0.28),
                  OTHER_FLAT: (0.42, 0.40, 0.44)}
GROUND_REFLECTIVITY = {DRIVEABLE: 0.15, SIDEWALK: 0.3, TERRAIN: 0.2, OTHER_FLAT: 0.2}
SKY_COLOUR = (0.62, 0.74, 0.90)
#: The eight GMO kinds every scene contains at least one of.
GMO_KINDS = ("car", "bus", "truck", "trailer", "construction", "bicycle", "motorcycle", "pedestrian")

#: nuScenes v1.0 category names (all 23) with short descriptions.
CATEGORIES = [
    ("human.pedestrian.adult", "Adult subcategory."), ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs."), ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.personal_mobility", "Personal mobility devices."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."), ("animal", "Animals."),
    ("vehicle.car", "Vehicle designed primarily for personal use."), ("vehicle.motorcycle", "Motorcycles."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle."), ("vehicle.bus.bendy", "Bendy bus."),
    ("vehicle.bus.rigid", "Rigid bus."), ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.trailer", "Any vehicle trailer."), ("movable_object.barrier", "Temporary road barrier."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles."),
]

ATTRIBUTES = [
    ("vehicle.moving", "Vehicle is moving."), ("vehicle.stopped", "Vehicle, with a driver, is not moving."),
    ("vehicle.parked", "Vehicle is stationary with no driver."),
    ("cycle.with_rider", "There is someone on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is nobody on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."), ("pedestrian.moving", "The human is moving."),
]

VISIBILITY_LEVELS = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
                     ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
                     ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
                     ("4", "v80-100", "visibility of whole object is between 80 and 100%")]


def visibility_token(fraction: float) -> str:
    """Visible fraction 0..1 of an object in the six cameras -> nuScenes visibility token."""
    if fraction <= 0.4:
        return "1"
    if fraction <= 0.6:
        return "2"
    if fraction <= 0.8:
        return "3"
    return "4"
