"""Colour names from an object's pixels, and the labels they give doors."""

from __future__ import annotations

import numpy as np
import pytest

from perception.colour import mask_colour, recolour_label, split_colour
from perception.vocabulary import DEFAULT_VOCABULARY
from stack.drivers.sim.world import PALETTE


def _patch(rgb: tuple[float, float, float], shade: float, size: int = 40) -> np.ndarray:
    """A door-sized patch of one material colour under ``shade`` of full light, with a little
    per-pixel noise, framed by a wall of another colour."""
    rng = np.random.default_rng(0)
    img = np.empty((size + 20, size + 20, 3), np.float32)
    img[:] = np.array(PALETTE["light grey"]) * shade
    door = np.array(rgb, np.float32) * shade
    img[10:-10, 10:-10] = door + rng.normal(0.0, 0.02, (size, size, 3))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _door_mask(size: int = 40, spill: int = 0) -> np.ndarray:
    m = np.zeros((size + 20, size + 20), bool)
    m[10 - spill : size + 10 + spill, 10 - spill : size + 10 + spill] = True
    return m


# shaded, white reads grey and orange brown (names the vocabulary has no door in): not listed
_LIT = [(n, 1.0) for n in ("red", "blue", "green", "yellow", "white", "brown", "orange", "teal")]
_SHADED = [(n, 0.75) for n in ("red", "blue", "green", "yellow", "brown", "teal")]


@pytest.mark.parametrize(("name", "shade"), _LIT + _SHADED)
def test_a_door_of_each_colour_is_named_from_its_pixels_in_light_and_shade(name, shade) -> None:
    # a mask that spills two pixels onto the wall still reads the door's colour
    colour, share = mask_colour(_patch(PALETTE[name], shade), _door_mask(spill=2))
    assert colour == name and share > 0.6


@pytest.mark.parametrize("facade", ["brick", "beige", "sand", "light grey"])
def test_facades_the_teacher_calls_doors_are_not_named_as_a_door_colour(facade) -> None:
    colour, _ = mask_colour(_patch(PALETTE[facade], 1.0), _door_mask())
    assert colour not in ("red", "yellow", "blue", "green")


def test_too_few_pixels_or_no_majority_names_nothing() -> None:
    img = _patch(PALETTE["red"], 1.0)
    tiny = np.zeros(img.shape[:2], bool)
    tiny[20:24, 20:24] = True
    assert mask_colour(img, tiny) == (None, 0.0)
    half = img.copy()
    half[:, 23:] = (np.array(PALETTE["blue"]) * 255).astype(np.uint8)
    third = half.copy()
    third[:, 36:] = (np.array(PALETTE["green"]) * 255).astype(np.uint8)  # red, blue, green
    colour, share = mask_colour(third, _door_mask())
    assert colour is None and share < 0.5
    with pytest.raises(ValueError, match="does not match"):
        mask_colour(img, tiny[:-1])


def test_labels_take_the_measured_colour_where_the_vocabulary_names_it() -> None:
    vocab = DEFAULT_VOCABULARY
    assert split_colour("red door") == ("red", "door")
    assert split_colour("lamp post") == (None, "lamp post")
    assert recolour_label("door", "blue", vocab) == "blue door"
    assert recolour_label("green door", "white", vocab) == "white door"
    # a colour the vocabulary has no door of: the teacher's colour goes, the kind stays
    assert recolour_label("green door", "brown", vocab) == "door"
    assert recolour_label("door", "brown", vocab) == "door"
    # a teal glass door the teacher calls blue is a door of no colour the vocabulary has
    assert recolour_label("blue door", "teal", vocab) == "door"
    # nothing measured, or a kind the vocabulary never names in colours: unchanged
    assert recolour_label("green door", None, vocab) == "green door"
    assert recolour_label("bench", "red", vocab) == "bench"
