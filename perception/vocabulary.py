"""The words perception names by default: one list for the perception process and the planner.

Kept free of heavy imports (no torch) so the planner can read it without loading perception.
"""

from __future__ import annotations

#: Colours the default vocabulary names doors by.
DOOR_COLOURS: tuple[str, ...] = ("red", "blue", "green", "yellow", "white")

#: Colour-free kinds of thing the default vocabulary names (what a text goal can ask for).
OBJECT_KINDS: tuple[str, ...] = (
    "door",
    "building",
    "window",
    "parking barrier",
    "safety barrier",
    "bollard",
    "sign",
    "bench",
    "tree",
    "lamp post",
    "person",
)

#: The kinds that stand apart from what is behind them (not set in a wall, as doors and
#: windows are): the mapper's wall-patch test and the goal resolver's shared-place test.
FREE_STANDING_KINDS: tuple[str, ...] = (
    "tree",
    "lamp post",
    "bollard",
    "sign",
    "bench",
    "safety barrier",
    "parking barrier",
)

#: Ground surfaces: places rather than objects.
GROUND_WORDS: tuple[str, ...] = ("road", "sidewalk", "curb", "grass")

#: The perception process's default vocabulary, in its prompt order.
DEFAULT_VOCABULARY: tuple[str, ...] = (
    "door",
    *(f"{c} door" for c in DOOR_COLOURS),
    *OBJECT_KINDS[1:],
    *GROUND_WORDS,
)

#: Labels that are places or structure, never published as objects.
NOT_OBJECTS: frozenset[str] = frozenset({*GROUND_WORDS, "walkway", "curb line", "sky", "building"})
