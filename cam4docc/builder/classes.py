"""Which dataset categories are GMO, and as which of the paper's eight classes
(``cam4docc.tasks.GMO_CATEGORIES``, where their label ids are)."""

from __future__ import annotations

# nuScenes category names (and Lyft's, which are bare class names) -> GMO class.
_EXACT = {
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
    # Lyft Level 5
    "bicycle": "bicycle",
    "bus": "bus",
    "car": "car",
    "motorcycle": "motorcycle",
    "truck": "truck",
    "pedestrian": "pedestrian",
    "other_vehicle": "truck",  # Lyft's vans, RVs and work vehicles: closest in size
}
_EMERGENCY = {
    "vehicle.emergency.police": "car",
    "vehicle.emergency.ambulance": "truck",
    "emergency_vehicle": "car",
}


def gmo_class(category: str, include_emergency: bool = True) -> str | None:
    """The GMO class of a dataset category name (``"vehicle.car"`` -> ``"car"``), or None when
    the category is not a general movable object (barriers, cones, animals, ...)."""
    if category in _EXACT:
        return _EXACT[category]
    if category.startswith("human.pedestrian."):
        return "pedestrian"
    if category in _EMERGENCY:
        return _EMERGENCY[category] if include_emergency else None
    return None
