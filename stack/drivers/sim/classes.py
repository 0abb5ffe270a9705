"""The semantic class table of the simulated campus.

One table, read by the world generator (every geom carries one of these ids), by the dataset
export (``classes.json``) and by the open vocabulary of perception and planning. Ids are stable:
append new classes at the end, never renumber.

``free_space`` marks surfaces the robot should drive on (the walkway free space the student
network learns); ``traversable`` marks surfaces it physically can drive on (grass is traversable
but not free space; a curb edge is neither).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "CLASSES",
    "CURB_ID",
    "FREE_SPACE_IDS",
    "GROUND_IDS",
    "SKY_ID",
    "TRAVERSABLE_IDS",
    "SemanticClass",
    "class_by_id",
    "class_by_name",
    "class_id",
]


@dataclass(frozen=True)
class SemanticClass:
    """One semantic class: stable id, canonical name, synonyms for captions and queries."""

    id: int
    name: str
    synonyms: tuple[str, ...]
    free_space: bool
    traversable: bool


CLASSES: list[SemanticClass] = [
    SemanticClass(0, "unlabelled", (), False, False),
    SemanticClass(1, "road", ("street", "asphalt", "carriageway"), True, True),
    SemanticClass(2, "sidewalk", ("walkway", "pavement", "footpath", "path"), True, True),
    SemanticClass(3, "crossing", ("crosswalk", "zebra crossing", "curb ramp"), True, True),
    SemanticClass(4, "curb", ("curb line", "kerb", "curb edge", "curbstone"), False, False),
    SemanticClass(5, "grass", ("lawn", "turf", "verge"), False, True),
    SemanticClass(6, "building", ("house", "hall", "facade"), False, False),
    SemanticClass(7, "wall", ("corridor wall", "fence wall"), False, False),
    SemanticClass(8, "door", ("entrance", "doorway", "gate"), False, False),
    SemanticClass(9, "window", ("glass pane", "shop window"), False, False),
    SemanticClass(10, "parking barrier", ("boom barrier", "parking gate"), False, False),
    SemanticClass(11, "safety barrier", ("barricade", "construction barrier"), False, False),
    SemanticClass(12, "bollard", ("post", "traffic post"), False, False),
    SemanticClass(13, "sign", ("signpost", "notice board", "placard"), False, False),
    SemanticClass(14, "bench", ("seat", "park bench"), False, False),
    SemanticClass(15, "tree", ("plant",), False, False),
    SemanticClass(16, "lamp post", ("street light", "light pole", "lamp"), False, False),
    SemanticClass(17, "pedestrian", ("person", "people", "walker"), False, False),
    SemanticClass(18, "robot", ("delivery robot",), False, False),
    SemanticClass(19, "sky", (), False, False),
]

_BY_ID = {c.id: c for c in CLASSES}
_BY_NAME: dict[str, SemanticClass] = {}
for _c in CLASSES:
    _BY_NAME[_c.name] = _c
    _BY_NAME[_c.name.replace(" ", "_")] = _c
for _c in CLASSES:
    for _s in _c.synonyms:
        _BY_NAME.setdefault(_s, _c)


def class_by_id(class_id: int) -> SemanticClass:
    """The class with this id; ``KeyError`` for an unknown id."""
    return _BY_ID[int(class_id)]


def class_by_name(name: str) -> SemanticClass:
    """The class with this name (or underscore form, or synonym); ``KeyError`` if unknown."""
    key = name.strip().lower()
    if key not in _BY_NAME:
        raise KeyError(f"unknown semantic class {name!r}; known: {[c.name for c in CLASSES]}")
    return _BY_NAME[key]


def class_id(name: str) -> int:
    """Shorthand for ``class_by_name(name).id``."""
    return class_by_name(name).id


FREE_SPACE_IDS: frozenset[int] = frozenset(c.id for c in CLASSES if c.free_space)
TRAVERSABLE_IDS: frozenset[int] = frozenset(c.id for c in CLASSES if c.traversable)
GROUND_IDS: frozenset[int] = frozenset(
    class_id(n) for n in ("road", "sidewalk", "crossing", "grass")
)
CURB_ID: int = class_id("curb")
SKY_ID: int = class_id("sky")
