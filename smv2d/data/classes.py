"""The class set of each dataset format: nuScenes' 10 detection classes and the 26 categories of Argoverse 2's
detection evaluation (the paper's Table III), their names in the annotations, and the paper's palette.

A label (``GroundTruth.labels``, ``Detections.labels``) indexes the class set of its dataset's format; the
synthetic world's objects are of the 10 nuScenes classes and carry the matching AV2 category in AV2 format."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ClassInfo:
    name: str
    """nuScenes detection name."""
    category: str
    """nuScenes category (sample_annotation) name that the devkit maps to ``name``."""
    av2_category: str
    """The matching Argoverse 2 category."""
    size_wlh: tuple[float, float, float]
    """Typical size (width, length, height) in metres."""
    moving_speed: tuple[float, float]
    """Speed range (m/s) when the object moves; (0, 0) for classes that never move."""
    color: tuple[int, int, int]
    """The paper's palette (``\\definecolor`` at the top of the tex)."""


CLASSES: tuple[ClassInfo, ...] = (
    ClassInfo("car", "vehicle.car", "REGULAR_VEHICLE", (1.95, 4.6, 1.7), (3.0, 12.0), (0, 134, 207)),
    ClassInfo("truck", "vehicle.truck", "TRUCK", (2.5, 7.0, 3.0), (3.0, 10.0), (160, 89, 255)),
    ClassInfo("trailer", "vehicle.trailer", "VEHICULAR_TRAILER", (2.6, 11.0, 3.7), (3.0, 9.0), (109, 58, 0)),
    ClassInfo("bus", "vehicle.bus.rigid", "BUS", (2.9, 11.5, 3.4), (3.0, 9.0), (255, 255, 79)),
    ClassInfo(
        "construction_vehicle", "vehicle.construction", "LARGE_VEHICLE", (2.8, 6.5, 3.2), (0.0, 0.0), (0, 222, 222)
    ),
    ClassInfo("bicycle", "vehicle.bicycle", "BICYCLE", (0.6, 1.75, 1.3), (2.0, 6.0), (237, 186, 191)),
    ClassInfo("motorcycle", "vehicle.motorcycle", "MOTORCYCLE", (0.8, 2.1, 1.5), (3.0, 10.0), (161, 141, 0)),
    ClassInfo("pedestrian", "human.pedestrian.adult", "PEDESTRIAN", (0.65, 0.7, 1.75), (0.8, 1.8), (230, 32, 20)),
    ClassInfo(
        "traffic_cone",
        "movable_object.trafficcone",
        "CONSTRUCTION_CONE",
        (0.45, 0.45, 0.8),
        (0.0, 0.0),
        (218, 207, 125),
    ),
    ClassInfo("barrier", "movable_object.barrier", "CONSTRUCTION_BARREL", (2.4, 0.5, 1.0), (0.0, 0.0), (242, 122, 52)),
)

CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
CLASS_INDEX: dict[str, int] = {c.name: i for i, c in enumerate(CLASSES)}
CATEGORY_TO_CLASS: dict[str, int] = {c.category: i for i, c in enumerate(CLASSES)}

# av2.evaluation.SensorCompetitionCategories, in av2's order (a test checks it against the installed av2).
AV2_CLASS_NAMES: tuple[str, ...] = (
    "ARTICULATED_BUS",
    "BICYCLE",
    "BICYCLIST",
    "BOLLARD",
    "BOX_TRUCK",
    "BUS",
    "CONSTRUCTION_BARREL",
    "CONSTRUCTION_CONE",
    "DOG",
    "LARGE_VEHICLE",
    "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN",
    "MOTORCYCLE",
    "MOTORCYCLIST",
    "PEDESTRIAN",
    "REGULAR_VEHICLE",
    "SCHOOL_BUS",
    "SIGN",
    "STOP_SIGN",
    "STROLLER",
    "TRUCK",
    "TRUCK_CAB",
    "VEHICULAR_TRAILER",
    "WHEELCHAIR",
    "WHEELED_DEVICE",
    "WHEELED_RIDER",
)
AV2_CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(AV2_CLASS_NAMES)}
FORMATS = ("nuscenes", "av2")


def class_names(fmt: str) -> tuple[str, ...]:
    """The class set of a dataset format: its labels' names, in label order (the head's outputs)."""
    if fmt == "nuscenes":
        return CLASS_NAMES
    if fmt == "av2":
        return AV2_CLASS_NAMES
    raise ValueError(f"unknown dataset format {fmt!r}; valid: {', '.join(FORMATS)}")


def palette(fmt: str) -> dict[str, tuple[float, float, float]]:
    """RGB in 0..1 per class name: the paper's colours for the nuScenes classes and the AV2 categories that
    match them; the other AV2 categories take matplotlib's tab20 colours in order."""
    paper = {c.name: c.color for c in CLASSES} if fmt == "nuscenes" else {c.av2_category: c.color for c in CLASSES}
    out = {name: tuple(v / 255 for v in rgb) for name, rgb in paper.items()}
    others = [n for n in class_names(fmt) if n not in out]
    if others:
        from matplotlib import colormaps

        tab20 = colormaps["tab20"]
        out.update({name: tuple(tab20(i % 20)[:3]) for i, name in enumerate(others)})
    return {name: out[name] for name in class_names(fmt)}


# nuScenes attributes, and the default attribute of a detection given its speed (m/s).
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VEHICLES = {"car", "truck", "trailer", "bus", "construction_vehicle"}
CYCLES = {"bicycle", "motorcycle"}


def attribute_for(name: str, speed: float, parked: bool = True) -> str:
    """The nuScenes attribute consistent with a box's class and speed ('' for cones and barriers)."""
    moving = speed > 0.2
    if name in VEHICLES:
        return "vehicle.moving" if moving else ("vehicle.parked" if parked else "vehicle.stopped")
    if name in CYCLES:
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""
