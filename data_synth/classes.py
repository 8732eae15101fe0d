"""The shared semantic class table of sam4d-lite.

Every label in the kit (camera semantic maps, LiDAR point labels, boxes, pseudo-labels) uses
these ids. Class 0 means "unlabeled": the sky, and the ego's own body where a camera sees it.

Two flags per class:

- ``movable``: the object can move and gets a 3D box in every frame (cars, pedestrians,
  cyclists, traffic cones; parked cars and cones are movable but static in a sequence).
- ``thing``: a countable object (panoptic "thing" class). The generator instances *every*
  class anyway: each building, each tree and each pole is its own instance, the road is one
  instance, each sidewalk one, so stuff can be prompted and tracked like things.

Colours are for visualisation only (Rerun annotation contexts, snapshots); the rendered RGB
images use their own shaded, varied palette.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SemanticClass:
    """One row of the class table."""

    id: int
    name: str
    color: tuple[int, int, int]
    movable: bool = False
    thing: bool = False


CLASSES: tuple[SemanticClass, ...] = (
    SemanticClass(0, "unlabeled", (0, 0, 0)),
    SemanticClass(1, "car", (0, 0, 230), movable=True, thing=True),
    SemanticClass(2, "pedestrian", (220, 20, 60), movable=True, thing=True),
    SemanticClass(3, "cyclist", (255, 0, 255), movable=True, thing=True),
    SemanticClass(4, "traffic_cone", (255, 140, 0), movable=True, thing=True),
    SemanticClass(5, "road", (128, 64, 128)),
    SemanticClass(6, "lane_marking", (255, 255, 255)),
    SemanticClass(7, "sidewalk", (244, 35, 232)),
    SemanticClass(8, "curb", (196, 196, 0)),
    SemanticClass(9, "building", (70, 70, 70)),
    SemanticClass(10, "vegetation", (107, 142, 35)),
    SemanticClass(11, "pole", (153, 153, 153), thing=True),
    SemanticClass(12, "terrain", (152, 251, 152)),
)

#: name -> id, e.g. ``CLASS_IDS["car"] == 1``.
CLASS_IDS: dict[str, int] = {c.name: c.id for c in CLASSES}
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
NUM_CLASSES = len(CLASSES)
MOVABLE_CLASS_IDS: tuple[int, ...] = tuple(c.id for c in CLASSES if c.movable)
THING_CLASS_IDS: tuple[int, ...] = tuple(c.id for c in CLASSES if c.thing)

UNLABELED = 0
CAR = CLASS_IDS["car"]
PEDESTRIAN = CLASS_IDS["pedestrian"]
CYCLIST = CLASS_IDS["cyclist"]
TRAFFIC_CONE = CLASS_IDS["traffic_cone"]
ROAD = CLASS_IDS["road"]
LANE_MARKING = CLASS_IDS["lane_marking"]
SIDEWALK = CLASS_IDS["sidewalk"]
CURB = CLASS_IDS["curb"]
BUILDING = CLASS_IDS["building"]
VEGETATION = CLASS_IDS["vegetation"]
POLE = CLASS_IDS["pole"]
TERRAIN = CLASS_IDS["terrain"]


def class_colors() -> list[tuple[int, int, int]]:
    """Visualisation colour per class id, as a list indexed by id."""
    return [c.color for c in CLASSES]


def color_lut():
    """(NUM_CLASSES, 3) uint8 array: ``color_lut()[semantic_map]`` colours a label image."""
    import numpy as np

    return np.array(class_colors(), dtype=np.uint8)
