"""The colour of an object, measured from its pixels.

The teacher names colours through its region embedding, and it often leaves a door's colour
out ("door") or names one its pixels do not show. A basic colour name from the pixels under the
mask is a cheap second opinion: ``mask_colour`` bins each pixel by hue, saturation and value
into one of ``COLOUR_NAMES`` and returns the name most pixels share, when enough of them do.
``recolour_label`` then names the label's colour from it, where the vocabulary has that
coloured form of the label's kind. Pure functions on arrays.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
from scipy import ndimage

__all__ = ["COLOUR_NAMES", "mask_colour", "recolour_label", "split_colour"]

#: The names ``mask_colour`` can return (the basic colour terms, and teal).
COLOUR_NAMES: tuple[str, ...] = (
    "red",
    "orange",
    "brown",
    "yellow",
    "green",
    "blue",
    "purple",
    "teal",
    "white",
    "grey",
    "black",
)

# Hue bins (degrees, upper bounds) of the chromatic names; red wraps round 0.
# Brick (hue 14) and beige (hue 42) facades are orange and grey, not red and yellow doors.
# Blue-green (hue 180: the campus's glass doors and windows) is teal, neither green nor blue:
# read as blue, a teal glass door 7 m off was high_curbs_goal's "blue door", over the blue
# one (hue 227) 18 m off. Sky blue (hue 197) stays blue.
_HUE_BINS: tuple[tuple[float, str], ...] = (
    (10.0, "red"),
    (45.0, "orange"),
    (70.0, "yellow"),
    (160.0, "green"),
    (195.0, "teal"),
    (260.0, "blue"),
    (335.0, "purple"),
    (360.0, "red"),
)


def _names_per_pixel(
    rgb: np.ndarray, min_saturation: float, white_value: float, black_value: float
) -> np.ndarray:
    """Index into ``COLOUR_NAMES`` of each (N, 3) float RGB pixel in [0, 1]."""
    mx = rgb.max(axis=1)
    mn = rgb.min(axis=1)
    chroma = mx - mn
    sat = np.divide(chroma, mx, out=np.zeros_like(mx), where=mx > 1e-6)
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    safe = np.where(chroma > 1e-6, chroma, 1.0)
    hue = np.where(
        mx == r,
        ((g - b) / safe) % 6.0,
        np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    )
    hue = hue * 60.0
    idx = {n: i for i, n in enumerate(COLOUR_NAMES)}
    out = np.full(len(rgb), idx["grey"], np.int64)
    lo = 0.0
    for hi, name in _HUE_BINS:
        sel = (hue >= lo) & (hue < hi)
        out[sel] = idx[name]
        lo = hi
    # orange in shade is brown
    out[(out == idx["orange"]) & (mx < 0.6)] = idx["brown"]
    achromatic = sat < min_saturation
    out[achromatic] = idx["grey"]
    out[achromatic & (mx >= white_value)] = idx["white"]
    out[mx < black_value] = idx["black"]
    return out


def mask_colour(
    image: np.ndarray,
    mask: np.ndarray,
    min_pixels: int = 30,
    min_share: float = 0.5,
    min_saturation: float = 0.3,
    white_value: float = 0.7,
    black_value: float = 0.18,
) -> tuple[str | None, float]:
    """The basic colour name of the pixels of ``image`` (H, W, 3 uint8 RGB) under ``mask``
    (H, W bool), and the share of those pixels that have it.

    The mask is first eroded by one pixel (its rim mixes in the background). None when fewer
    than ``min_pixels`` remain or no name has ``min_share`` of them.
    """
    m = np.asarray(mask, dtype=bool)
    if m.shape != image.shape[:2]:
        raise ValueError(f"mask {m.shape} does not match the image {image.shape[:2]}")
    inner = ndimage.binary_erosion(m)
    if np.count_nonzero(inner) >= min_pixels:
        m = inner
    n = int(np.count_nonzero(m))
    if n < min_pixels:
        return None, 0.0
    rgb = image[m].astype(np.float32) / 255.0
    names = _names_per_pixel(rgb, min_saturation, white_value, black_value)
    counts = np.bincount(names, minlength=len(COLOUR_NAMES))
    best = int(np.argmax(counts))
    share = float(counts[best]) / n
    if share < min_share:
        return None, share
    return COLOUR_NAMES[best], share


def split_colour(label: str) -> tuple[str | None, str]:
    """(colour, kind) of a label: ``"red door"`` -> ``("red", "door")``, ``"door"`` ->
    ``(None, "door")``."""
    head, _, rest = label.strip().partition(" ")
    if rest and head in COLOUR_NAMES:
        return head, rest
    return None, label.strip()


def recolour_label(label: str, colour: str | None, vocabulary: Collection[str]) -> str:
    """``label`` with the colour measured from the pixels, as far as ``vocabulary`` names it.

    Only labels whose kind the vocabulary names in colours ("red door", "blue door") change:
    to "<colour> <kind>" when the vocabulary has it, else to the bare kind when the label named
    another colour (the pixels contradict it and the vocabulary cannot say theirs). With no
    measured colour the label stays.
    """
    if colour is None:
        return label
    named, kind = split_colour(label)
    coloured = {c for c in COLOUR_NAMES if f"{c} {kind}" in vocabulary}
    if not coloured:
        return label
    if colour in coloured:
        return f"{colour} {kind}"
    if named is not None and named != colour and kind in vocabulary:
        return kind
    return label
