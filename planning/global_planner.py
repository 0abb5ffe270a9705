"""Global path planning on the traversability grid: A* with the curb margin as hard clearance.

The search runs on the mapper's cost layer (0..1, 1 = untraversable, NaN = unknown) with every
cell whose signed distance to the nearest untraversable cell is below ``curb_margin_m`` removed
from the graph: the path keeps the margin by construction, the MPC then only has to keep it.
The graph is 8-connected; a step costs its length times ``1 + cost_weight * mean cell cost``,
so the octile distance is an admissible heuristic.

Work that numpy can do is done in numpy: the clearance mask, the per-cell multipliers and a
connected-component check that refuses an unreachable goal before any search starts (so a
blocked goal costs milliseconds, not a full expansion). The A* loop itself is a tight heapq loop
over flat arrays padded with a blocked border (no bounds checks). On textured cost maps a
pure-Python loop expands too many cells for a 400x400 grid in well under 100 ms, so the default
``search`` runs the same 8-connected search with the same edge cost in compiled code
(scikit-image's minimum-cost-path Dijkstra); ``astar`` stays available and gives paths of equal
cost (the tests check it).

The raw cell path is shortcut (line-of-sight segments that keep the clearance and do not cost
more than the cells they replace) and resampled at ``path_spacing_m`` for the MPC.
``Replanner`` keeps the current path and decides when to plan again: the goal moved, the path
became blocked, the map changed along it, or the robot left it.
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field
from scipy import ndimage
from skimage.graph import MCP_Geometric

from stack.config import Section

__all__ = [
    "Approach",
    "GlobalPlanner",
    "PlanResult",
    "PlannerConfig",
    "ReplanDecision",
    "Replanner",
    "cell_centre",
    "cell_of",
    "escape_cell",
    "fill_blind_zone",
    "keep_right",
    "layer_at",
    "level_support",
    "mark_unknown_steps",
    "room_to_the_right_m",
    "walker_discs",
    "without_walkers",
]

log = logging.getLogger(__name__)

_SQ2 = math.sqrt(2.0)


class PlannerConfig(Section):
    """Clearance, costs and smoothing of the global planner."""

    curb_margin_m: float = Field(0.45, ge=0)
    cost_weight: float = Field(4.0, ge=0)
    lethal_cost: float = Field(1.0, gt=0, le=1)
    unknown_cost: float = Field(0.6, ge=0, le=1)
    allow_unknown: bool = True
    max_start_escape_m: float = Field(1.0, ge=0)
    path_spacing_m: float = Field(0.1, gt=0)
    shortcut: bool = True
    shortcut_max_m: float = Field(8.0, gt=0)
    replan_deviation_m: float = Field(1.0, gt=0)
    replan_cost_change: float = Field(0.3, gt=0)
    replan_lookahead_m: float = Field(15.0, gt=0)
    goal_tolerance_m: float = Field(0.2, ge=0)
    search: Literal["dijkstra", "astar"] = "dijkstra"
    # A path that stays passable is still planned again every ``periodic_replan_s`` (with the
    # caller's clock), and the new one replaces it when it costs less than
    # ``switch_cost_ratio`` of what is left of it: ground that cleared after the path was made
    # (walkers' traces forgotten, a gap in a crowd) is used. Without it campus_crowd's robot,
    # sent round the west end of a curb through unseen ground while traces blocked the
    # sidewalk, kept that detour for 35 s after the sidewalk had cleared. None: never.
    periodic_replan_s: float | None = Field(2.0, gt=0)
    switch_cost_ratio: float = Field(0.8, gt=0, le=1)


@dataclass
class PlanResult:
    """A planned path (``path_xy`` (M,2) world metres, start to goal) or why there is none."""

    ok: bool
    path_xy: np.ndarray
    cost: float
    reason: str = ""
    expanded: int = 0


@dataclass
class Approach:
    """Where to head for a goal on the current layers (``GlobalPlanner.approach``).

    ``direct``: the goal itself is passable and reachable, plan to it. Otherwise
    ``target_xy`` is the reachable point nearest the goal, or None when no reachable point is
    nearer the goal than where the robot already is (the robot should hold, not wander);
    ``reason`` says why the goal itself cannot be planned to.
    """

    direct: bool
    target_xy: np.ndarray | None
    reason: str = ""


@dataclass
class ReplanDecision:
    """Whether to plan again, and why (``goal``, ``blocked``, ``map_changed``, ``off_path``,
    or ``cheaper``: the periodic plan beat the current path)."""

    replan: bool
    reason: str = ""


def cell_of(xy: np.ndarray, resolution_m: float, origin_xy_m: np.ndarray) -> np.ndarray:
    """Integer cell (ix, iy) of world points (..., 2)."""
    return np.floor((np.asarray(xy) - origin_xy_m) / resolution_m).astype(np.int64)


def layer_at(
    xy: np.ndarray, layer: np.ndarray, resolution_m: float, origin_xy_m: np.ndarray, fill: float
) -> np.ndarray:
    """A layer's values at world points (..., 2), ``fill`` off the grid, in the layer's own
    precision (or float32)."""
    layer = np.asarray(layer)
    h, w = layer.shape
    ix, iy = np.moveaxis(cell_of(xy, resolution_m, origin_xy_m), -1, 0)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    out = np.full(ix.shape, fill, dtype=np.result_type(layer.dtype, np.float32))
    out[inside] = layer[iy[inside], ix[inside]]
    return out


def cell_centre(ixy: np.ndarray, resolution_m: float, origin_xy_m: np.ndarray) -> np.ndarray:
    """World centre of cells (..., 2) given as (ix, iy)."""
    return (np.asarray(ixy, dtype=np.float64) + 0.5) * resolution_m + origin_xy_m


#: A start escape avoids passable specks smaller than this (cells): a robot standing inside
#: the margin beside a noisy patch would otherwise escape into a two-cell island and find
#: every goal "not reachable".
MIN_ESCAPE_COMPONENT_CELLS = 6


def escape_cell(free: np.ndarray, s: np.ndarray, radius_cells: int) -> np.ndarray | None:
    """The passable cell (ix, iy) nearest ``s`` within ``radius_cells``, or None.

    Cells of passable components of at least ``MIN_ESCAPE_COMPONENT_CELLS`` cells (counted
    inside the search window) win over specks; a speck is taken only when nothing else is
    near. The global planner's start escape and ``planning.goals.standoff_pose`` both use
    it, so a pose the goal logic calls reachable is one the planner reaches.
    """
    ny, nx = free.shape
    r = int(radius_cells)
    x0, x1 = max(0, s[0] - r), min(nx, s[0] + r + 1)
    y0, y1 = max(0, s[1] - r), min(ny, s[1] + r + 1)
    win = free[y0:y1, x0:x1]
    if not win.any():
        return None
    lab, n = ndimage.label(win, structure=np.ones((3, 3), dtype=bool))
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    iy, ix = np.nonzero(win)
    d2 = (ix + x0 - s[0]) ** 2 + (iy + y0 - s[1]) ** 2
    ok = d2 <= r * r
    if not ok.any():
        return None
    big = ok & (sizes[lab[iy, ix]] >= MIN_ESCAPE_COMPONENT_CELLS)
    pick = big if big.any() else ok
    k = int(np.flatnonzero(pick)[np.argmin(d2[pick])])
    return np.array([ix[k] + x0, iy[k] + y0])


def level_support(
    elevation_m: np.ndarray, ground: np.ndarray, resolution_m: float, radius_m: float, tol_m: float
) -> np.ndarray:
    """For each ``ground`` cell, how many ground cells within ``radius_m`` (a square window,
    itself included) lie within ``tol_m`` of its elevation; 0 elsewhere."""
    elev = np.where(ground, np.asarray(elevation_m, dtype=np.float64), np.nan)
    r = max(0, round(radius_m / resolution_m))
    ny, nx = elev.shape
    padded = np.pad(elev, r, constant_values=np.nan)
    count = np.zeros(elev.shape, dtype=np.int32)
    with np.errstate(invalid="ignore"):
        for dy in range(2 * r + 1):
            for dx in range(2 * r + 1):
                count += np.abs(padded[dy : dy + ny, dx : dx + nx] - elev) <= tol_m
    return np.where(ground, count, 0)


def mark_unknown_steps(
    cost: np.ndarray,
    elevation_m: np.ndarray,
    resolution_m: float,
    min_step_m: float = 0.07,
    radius_m: float = 0.3,
    lethal_cost: float = 1.0,
    stone_m: float = 0.0,
    min_level_cells: int = 0,
    level_radius_m: float = 0.2,
    roughness_m: np.ndarray | None = None,
    max_roughness_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unknown cells between observed ground at different heights become untraversable.

    A curb seen from the sidewalk hides the foot of its face (a LiDAR shadow): the map shows a
    strip of unknown cells between the sidewalk and the road, and a planner that plans through
    unknown cells would drive off the curb there. An unknown cell whose neighbourhood
    (``radius_m``) holds known traversable cells whose elevations differ by at least
    ``min_step_m`` lies across such a step and is marked lethal; unknown cells on level ground
    (beyond the map, or unseen patches of one surface) stay unknown. Such a shadow begins at
    the curb's outer face: the kerbstone's top, on the upper side, is level with the sidewalk
    and looks like it to geometry. So with ``stone_m`` > 0 the observed ground within
    ``stone_m`` of a marked cell on the upper side (at least ``min_step_m`` above the lowest
    ground near it) is marked too, and the margin counts from the stone's inner edge, as it
    does where the camera labels the stone.

    A level is a surface: with ``min_level_cells`` > 0, only ground cells with at least that
    many ground cells (themselves included) within ``level_radius_m`` at their height (within
    half of ``min_step_m``) count. A walker's foot mapped as a patch of "ground" 0.1 m up,
    among the unknown cells a crowd leaves around the robot, otherwise made the unknown cells
    between it and the sidewalk a curb's shadow: a wall of steps across the sidewalk.

    A level is smooth, too: with ``roughness_m`` (the cells' height spread) and
    ``max_roughness_m``, a cell whose returns spread more than that is no ground (unknown
    spread counts as smooth). A wall's face, returns from 0.4 to 1.2 m up (a 0.25 m spread),
    whose obstacle the camera's free view of the floor at its foot had vetoed, otherwise made
    "ground" 0.75 m up beside the floor: the unknown cells between them, 0.3 m into a corridor
    and beside the robot, a curb's shadow that held its turns.

    Returns the new cost layer and the mask of cells marked.
    """
    cost = np.asarray(cost)
    unknown = ~np.isfinite(cost)
    if not unknown.any():
        return cost, np.zeros(cost.shape, dtype=bool)
    elev = np.asarray(elevation_m, dtype=np.float64)
    ground = np.isfinite(cost) & (cost < lethal_cost) & np.isfinite(elev)
    if roughness_m is not None and max_roughness_m is not None:
        with np.errstate(invalid="ignore"):
            ground &= ~(np.asarray(roughness_m, dtype=np.float64) > max_roughness_m)
    if min_level_cells > 1:
        ground &= level_support(elev, ground, resolution_m, level_radius_m, min_step_m / 2) >= (
            min_level_cells
        )
    r = max(1, round(radius_m / resolution_m))
    size = 2 * r + 1
    hi = ndimage.maximum_filter(
        np.where(ground, elev, -np.inf), size=size, mode="constant", cval=-np.inf
    )
    lo = ndimage.minimum_filter(
        np.where(ground, elev, np.inf), size=size, mode="constant", cval=np.inf
    )
    with np.errstate(invalid="ignore"):
        mark = unknown & np.isfinite(hi) & np.isfinite(lo) & (hi - lo >= min_step_m)
    if not mark.any():
        return cost, mark
    k = max(0, math.ceil(stone_m / resolution_m - 1e-9))
    if k > 0:
        # ground within the stone's width of the shadow, on its upper side: higher than the
        # lower side as the marked cells saw it (their neighbourhood's lowest ground)
        by_shadow = ndimage.binary_dilation(unknown, structure=np.ones((2 * k + 1,) * 2, bool))
        low = ndimage.minimum_filter(
            np.where(mark, lo, np.inf), size=2 * (r + k) + 1, mode="constant", cval=np.inf
        )
        with np.errstate(invalid="ignore"):
            mark |= ground & by_shadow & np.isfinite(low) & (elev - low >= min_step_m)
    out = cost.copy()
    out[mark] = lethal_cost
    return out, mark


def fill_blind_zone(
    cost: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    robot_xy: np.ndarray,
    radius_m: float,
    fill_cost: float,
    lethal_cost: float = 1.0,
    min_structure_m: float = 1.0,
    max_thickness_m: float = 0.45,
    keep_free_m: float = 0.4,
    curb_mask: np.ndarray | None = None,
    elevation_m: np.ndarray | None = None,
    min_curb_step_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Unobserved cells near the robot become ground, with observed curb lines continued.

    The LiDAR cannot see the ground within a few metres of the robot, so the unobserved
    cells there are taken as the ground the robot stands on (traversable at ``fill_cost``).
    But a robot that starts beside a curb never observes the stretch of curb next to it:
    plain ground there lets a path run straight over the curb. So a thin, straight
    untraversable structure seen around the blind disc (a curb strip or a wall: a connected
    lethal region at least ``min_structure_m`` long and at most ``max_thickness_m`` thick by
    its principal axes) is continued through the disc where it is seen on both sides of the
    robot along its line (one structure, or two collinear ones the disc cut apart), between
    the ends seen, about a cell either side of the line. A structure that ends beside the
    robot (the walls of a passage that opens onto the sidewalk) is not continued: extended,
    it would wall the robot in. A curb (a structure whose cells are mostly in ``curb_mask``,
    the mapper's curb layer) is the exception: sidewalks run on along their curbs, and a curb
    seen only ahead of a robot that starts beside it is continued through the whole disc.
    A curb parts two ground levels: with ``elevation_m`` and ``min_curb_step_m`` > 0, a
    flagged structure with observed ground on both sides whose levels differ by less than
    that is no curb (the trail a walker's feet leave along a sidewalk, flagged where it was
    mapped as steps) and is continued only as any other structure is. Regions (a lawn, a
    building) and isolated specks (LiDAR noise, pedestrians' traces) are not extended. Cells
    within ``keep_free_m`` of the robot stay traversable: the robot stands on them.

    Returns the new cost layer and the mask of cells that were filled.
    """
    cost = np.asarray(cost)
    origin = np.asarray(origin_xy_m, dtype=np.float64)
    rxy = np.asarray(robot_xy, dtype=np.float64)[:2]
    ny, nx = cost.shape
    cx = origin[0] + (np.arange(nx) + 0.5) * resolution_m
    cy = origin[1] + (np.arange(ny) + 0.5) * resolution_m
    dx, dy = cx[None, :] - rxy[0], cy[:, None] - rxy[1]
    r2 = dx**2 + dy**2
    unknown = ~np.isfinite(cost)
    fill = unknown & (r2 <= radius_m**2)
    if not fill.any():
        return cost, fill
    out = cost.copy()
    out[fill] = fill_cost
    # lethal structures near the disc (within 2 m of its rim)
    reach = radius_m + 2.0
    lethal = ~unknown & (cost >= lethal_cost) & (r2 <= reach**2)
    if not lethal.any():
        return out, fill
    labels, _ = ndimage.label(lethal, structure=np.ones((3, 3), dtype=bool))
    # the observed ground beside a flagged line tells a curb (two levels) from a trail
    use_levels = elevation_m is not None and min_curb_step_m > 0
    ground = None
    if use_levels:
        ground = ~unknown & (cost < lethal_cost) & np.isfinite(np.asarray(elevation_m))
    # the thin straight structures: (centre, direction u, normal, thickness, along-line extent
    # [s0, s1] measured from the robot's projection onto the line)
    lines: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]] = []
    curbs: list[bool] = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        iy, ix = np.nonzero(labels[sl] == k)
        if len(iy) * resolution_m < min_structure_m:  # fewer cells than a line that long
            continue
        pts = np.stack([cx[ix + sl[1].start], cy[iy + sl[0].start]], axis=1)
        mean = pts.mean(axis=0)
        _, evecs = np.linalg.eigh(np.cov((pts - mean).T) + 1e-12 * np.eye(2))
        u, nrm = evecs[:, 1], evecs[:, 0]  # principal direction and its normal
        along = (pts - mean) @ u
        across = (pts - mean) @ nrm
        length = float(along.max() - along.min()) + resolution_m
        thick = float(across.max() - across.min()) + resolution_m
        is_curb = False
        if curb_mask is not None:
            is_curb = float(np.mean(curb_mask[iy + sl[0].start, ix + sl[1].start])) >= 0.5
        if is_curb and ground is not None:
            is_curb = _parts_levels(
                elevation_m,
                ground,
                cx,
                cy,
                mean,
                u,
                nrm,
                (float(along.min()), float(along.max())),
                0.5 * thick,
                min_curb_step_m,
            )
        # a curb seen in patches merges with the flagged cells beside it into a wider band:
        # still a curb while it is at least twice as long (within reach) as it is wide
        wide_curb = is_curb and thick <= 2.0 * max_thickness_m and length >= 2.0 * thick
        if length < min_structure_m or (thick > max_thickness_m and not wide_curb):
            continue
        base = float((rxy - mean) @ u)
        lines.append((mean, u, nrm, thick, float(along.min()) - base, float(along.max()) - base))
        curbs.append(is_curb)
    # A structure is continued only across the gap the blind disc cut into it: where it is
    # seen on both sides of the robot along its line (itself, or a collinear structure on the
    # other side), and only between the ends seen. A wall that ends beside the robot (a
    # corridor's mouth onto a sidewalk) is not extended across the sidewalk.
    wall = np.zeros_like(fill)
    cos_max = math.cos(math.radians(15.0))
    for a, (mean, u, nrm, thick, s0, s1) in enumerate(lines):
        half = max(0.5 * thick, resolution_m)
        gaps = []
        if curbs[a] or (s0 < -keep_free_m and s1 > keep_free_m):
            # a curb, or one structure seen on both sides: the whole disc's part of its line
            gaps.append((-math.inf, math.inf))
        for b, (mean_b, u_b, _, thick_b, s0_b, s1_b) in enumerate(lines):
            if b == a or abs(float(u @ u_b)) < cos_max:
                continue
            if abs(float((mean_b - mean) @ nrm)) > half + max(0.5 * thick_b, resolution_m):
                continue  # parallel but not on this line
            # its extent along this line (collinear: the same measure, or its reverse)
            b0, b1 = (s0_b, s1_b) if float(u @ u_b) > 0 else (-s1_b, -s0_b)
            if s1 < 0.0 < b0:
                gaps.append((s1, b0))
            elif b1 < 0.0 < s0:
                gaps.append((b1, s0))
        if not gaps:
            continue
        base = float((rxy - mean) @ u)
        s_cell = (cx[None, :] - mean[0]) * u[0] + (cy[:, None] - mean[1]) * u[1] - base
        d_line = np.abs((cx[None, :] - mean[0]) * nrm[0] + (cy[:, None] - mean[1]) * nrm[1])
        on_line = fill & (d_line <= half)
        for g0, g1 in gaps:
            wall |= on_line & (s_cell >= g0 - resolution_m) & (s_cell <= g1 + resolution_m)
    wall &= r2 > keep_free_m**2
    out[wall] = 1.0
    return out, fill


def _parts_levels(
    elevation_m: np.ndarray,
    ground: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    mean: np.ndarray,
    u: np.ndarray,
    nrm: np.ndarray,
    extent: tuple[float, float],
    half_thick_m: float,
    min_step_m: float,
    side_m: float = 0.6,
    min_cells: int = 5,
) -> bool:
    """Whether the ground beside a line structure lies at two levels ``min_step_m`` apart.

    The observed ground cells (``ground``: known, traversable, with a finite elevation) within
    ``side_m`` of the structure's either face, along its extent, are compared by their median
    heights. Too few cells on a side (a face never seen, a wall's far side) cannot tell: True.
    """
    dx, dy = cx[None, :] - mean[0], cy[:, None] - mean[1]
    s = dx * u[0] + dy * u[1]
    n = dx * nrm[0] + dy * nrm[1]
    near = ground & (s >= extent[0] - side_m) & (s <= extent[1] + side_m)
    out = np.abs(n) - half_thick_m
    near &= (out > 0.0) & (out <= side_m)
    pos, neg = near & (n > 0), near & (n < 0)
    if np.count_nonzero(pos) < min_cells or np.count_nonzero(neg) < min_cells:
        return True
    step = abs(float(np.median(elevation_m[pos])) - float(np.median(elevation_m[neg])))
    return step >= min_step_m


def _nearest_cell(
    comp: np.ndarray, xy: np.ndarray, resolution_m: float, origin: np.ndarray
) -> tuple[np.ndarray, float]:
    """The centre of the cell of ``comp`` nearest ``xy``, and its distance to ``xy``."""
    iy, ix = np.nonzero(comp)
    centres = cell_centre(np.stack([ix, iy], axis=1), resolution_m, origin)
    d = np.linalg.norm(centres - np.asarray(xy, dtype=np.float64)[:2], axis=1)
    k = int(np.argmin(d))
    return centres[k], float(d[k])


class GlobalPlanner:
    """A* on a cost grid with a hard clearance; pure (arrays in, path out)."""

    def __init__(self, cfg: PlannerConfig | None = None) -> None:
        self.cfg = cfg or PlannerConfig()

    # -------------------------------------------------------------------------- grid layers
    def passable(self, cost: np.ndarray, signed_distance_m: np.ndarray) -> np.ndarray:
        """Boolean [iy, ix] mask of cells the path may use (clearance and cost)."""
        c = self.cfg
        known = np.isfinite(cost)
        ok = np.where(known, cost < c.lethal_cost, c.allow_unknown)
        sd = np.asarray(signed_distance_m)
        sd_ok = np.where(np.isfinite(sd), sd >= c.curb_margin_m, c.allow_unknown)
        return ok & sd_ok

    def multipliers(self, cost: np.ndarray) -> np.ndarray:
        """Per-cell step multiplier ``1 + cost_weight * cost`` (unknown cells: ``unknown_cost``)."""
        c = self.cfg
        cc = np.where(np.isfinite(cost), np.clip(cost, 0.0, 1.0), c.unknown_cost)
        return 1.0 + c.cost_weight * cc

    # ------------------------------------------------------------------------------ planning
    def plan(
        self,
        cost: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        start_xy: np.ndarray,
        goal_xy: np.ndarray,
    ) -> PlanResult:
        """Plan from ``start_xy`` to ``goal_xy`` (world metres) on [iy, ix] layers.

        A start inside the clearance (the robot drifted close to a curb) is connected to the
        nearest passable cell within ``max_start_escape_m``; a goal inside it is refused.
        """
        c = self.cfg
        origin = np.asarray(origin_xy_m, dtype=np.float64)
        cost = np.asarray(cost, dtype=np.float64)
        ny, nx = cost.shape
        free = self.passable(cost, signed_distance_m)
        empty = np.zeros((0, 2))
        s = cell_of(start_xy, resolution_m, origin)
        gcell = cell_of(goal_xy, resolution_m, origin)
        for name, cell in (("start", s), ("goal", gcell)):
            if not (0 <= cell[0] < nx and 0 <= cell[1] < ny):
                return PlanResult(False, empty, math.inf, f"{name} outside the map")
        if not free[gcell[1], gcell[0]]:
            return PlanResult(False, empty, math.inf, "goal inside the curb margin or blocked")
        prefix = []
        if not free[s[1], s[0]]:
            esc = self._escape(free, s, resolution_m)
            if esc is None:
                return PlanResult(False, empty, math.inf, "start blocked, no free cell near")
            prefix = [np.asarray(start_xy, dtype=np.float64)]
            s = esc
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))
        if labels[s[1], s[0]] != labels[gcell[1], gcell[0]]:
            return PlanResult(False, empty, math.inf, "goal not reachable from start")
        mult = self.multipliers(cost)
        if c.search == "astar":
            cells, total, expanded = self._astar(free, mult, s, gcell)
        else:
            cells, total, expanded = self._dijkstra(free, mult, s, gcell)
        if cells is None:
            return PlanResult(False, empty, math.inf, "no path", expanded)
        if c.shortcut:
            window = max(2, int(c.shortcut_max_m / resolution_m))
            cells = self._shortcut(cells, free, mult, window)
        pts = cell_centre(cells, resolution_m, origin)
        pts[0] = np.asarray(start_xy, dtype=np.float64) if not prefix else pts[0]
        pts[-1] = np.asarray(goal_xy, dtype=np.float64)
        if prefix:
            pts = np.vstack([prefix[0][None], pts])
        path = _resample(pts, c.path_spacing_m)
        return PlanResult(True, path, total * resolution_m, "", expanded)

    def reachable_toward(
        self,
        cost: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        start_xy: np.ndarray,
        goal_xy: np.ndarray,
    ) -> np.ndarray | None:
        """The point nearest ``goal_xy`` that a path from ``start_xy`` can reach on these layers.

        ``goal_xy`` itself when it is passable and connected to the start; else the centre of
        the closest cell of the start's passable component (a goal beyond the local map, or one
        the map now shows blocked, is approached as far as the map allows). None when the start
        has no passable cell near it.
        """
        reach = self._reach(cost, signed_distance_m, resolution_m, origin_xy_m, start_xy)
        if isinstance(reach, str):
            return None
        free, comp = reach
        origin = np.asarray(origin_xy_m, dtype=np.float64)
        ny, nx = free.shape
        g = cell_of(goal_xy, resolution_m, origin)
        if 0 <= g[0] < nx and 0 <= g[1] < ny and comp[g[1], g[0]]:
            return np.asarray(goal_xy, dtype=np.float64).copy()
        centre, _ = _nearest_cell(comp, goal_xy, resolution_m, origin)
        return centre

    def approach(
        self,
        cost: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        start_xy: np.ndarray,
        goal_xy: np.ndarray,
        min_progress_m: float = 0.5,
    ) -> Approach:
        """Whether to plan to ``goal_xy``, to the reachable point nearest it, or to hold.

        A goal the map shows blocked (inside the curb margin, on an untraversable cell) or cut
        off from the robot's passable component is approached through the nearest cell of
        that component; when that cell is within ``min_progress_m`` of the robot, nothing
        on this map brings it nearer: ``target_xy`` is None and the caller holds (a robot
        that plans to an unreachable goal only fails; one that holds lets the map, or the
        pedestrians in front of the goal, change).
        """
        goal = np.asarray(goal_xy, dtype=np.float64)[:2]
        start = np.asarray(start_xy, dtype=np.float64)[:2]
        reach = self._reach(cost, signed_distance_m, resolution_m, origin_xy_m, start)
        if isinstance(reach, str):
            return Approach(False, None, reach)
        free, comp = reach
        origin = np.asarray(origin_xy_m, dtype=np.float64)
        ny, nx = free.shape
        g = cell_of(goal, resolution_m, origin)
        g_in = 0 <= g[0] < nx and 0 <= g[1] < ny
        if g_in and comp[g[1], g[0]]:
            return Approach(True, goal.copy(), "")
        if not g_in:
            reason = "goal outside the map"
        elif free[g[1], g[0]]:
            reason = "goal not reachable from start"
        else:
            reason = "goal inside the curb margin or blocked"
        centre, d_goal = _nearest_cell(comp, goal, resolution_m, origin)
        here = float(np.linalg.norm(start - goal))
        if float(np.linalg.norm(centre - start)) < min_progress_m or d_goal >= here:
            return Approach(False, None, reason)
        return Approach(False, centre, reason)

    def _reach(
        self,
        cost: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        start_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray] | str:
        """(passable cells, the start's passable component), or why the start has none.

        A start inside the clearance is connected through ``_escape`` first.
        """
        origin = np.asarray(origin_xy_m, dtype=np.float64)
        free = self.passable(np.asarray(cost, dtype=np.float64), signed_distance_m)
        ny, nx = free.shape
        s = cell_of(start_xy, resolution_m, origin)
        if not (0 <= s[0] < nx and 0 <= s[1] < ny):
            return "start outside the map"
        if not free[s[1], s[0]]:
            esc = self._escape(free, s, resolution_m)
            if esc is None:
                return "start blocked, no free cell near"
            s = esc
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))
        return free, labels == labels[s[1], s[0]]

    def _escape(self, free: np.ndarray, s: np.ndarray, res: float) -> np.ndarray | None:
        """The nearest passable cell to ``s`` within ``max_start_escape_m`` (``escape_cell``)."""
        return escape_cell(free, s, math.ceil(self.cfg.max_start_escape_m / res))

    def _dijkstra(
        self, free: np.ndarray, mult: np.ndarray, s: np.ndarray, g: np.ndarray
    ) -> tuple[np.ndarray | None, float, int]:
        """The same 8-connected search and edge cost as ``_astar`` in compiled code.

        scikit-image's minimum-cost-path search charges a step ``length * (m_a + m_b) / 2``,
        exactly the A* edge cost, and stops when the goal is settled, so both return paths of
        equal (optimal) cost; this one runs in C, about 10x faster on textured cost maps.
        """
        m = np.where(free, mult, np.inf)
        mcp = MCP_Geometric(m, fully_connected=True)
        cum, _ = mcp.find_costs([(int(s[1]), int(s[0]))], [(int(g[1]), int(g[0]))])
        total = float(cum[g[1], g[0]])
        if not math.isfinite(total):
            return None, math.inf, 0
        rc = np.array(mcp.traceback((int(g[1]), int(g[0]))), dtype=np.int64)
        return rc[:, ::-1].copy(), total, int(np.count_nonzero(np.isfinite(cum)))

    def _astar(
        self, free: np.ndarray, mult: np.ndarray, s: np.ndarray, g: np.ndarray
    ) -> tuple[np.ndarray | None, float, int]:
        """8-connected A* in cell units; returns (cells (K,2) as ix,iy, cost, expanded)."""
        ny, nx = free.shape
        W = nx + 2
        pad_free = np.zeros((ny + 2, nx + 2), dtype=bool)
        pad_free[1:-1, 1:-1] = free
        pad_mult = np.ones((ny + 2, nx + 2))
        pad_mult[1:-1, 1:-1] = mult
        # half-multipliers so that a step costs len * (m_a + m_b) / 2
        half = (0.5 * pad_mult).ravel().tolist()
        blocked = (~pad_free).ravel().tolist()
        start = int((s[1] + 1) * W + s[0] + 1)
        goal = int((g[1] + 1) * W + g[0] + 1)
        gx, gy = goal % W, goal // W
        steps = [
            (1, 1.0),
            (-1, 1.0),
            (W, 1.0),
            (-W, 1.0),
            (W + 1, _SQ2),
            (W - 1, _SQ2),
            (-W + 1, _SQ2),
            (-W - 1, _SQ2),
        ]
        n = len(half)
        gcost = [math.inf] * n
        parent = [-1] * n
        closed = bytearray(n)
        gcost[start] = 0.0
        dsq = _SQ2 - 2.0
        sx, sy = start % W, start // W
        dx, dy = abs(sx - gx), abs(sy - gy)
        h0 = dx + dy + dsq * min(dx, dy)
        heap = [(h0, 0.0, start)]
        push, pop = heapq.heappush, heapq.heappop
        expanded = 0
        while heap:
            _, gc, cur = pop(heap)
            if closed[cur]:
                continue
            if cur == goal:
                break
            closed[cur] = 1
            expanded += 1
            hc = half[cur]
            for off, length in steps:
                nb = cur + off
                if blocked[nb] or closed[nb]:
                    continue
                ng = gc + length * (hc + half[nb])
                if ng < gcost[nb]:
                    gcost[nb] = ng
                    parent[nb] = cur
                    ex = nb % W - gx
                    ey = nb // W - gy
                    ex = -ex if ex < 0 else ex
                    ey = -ey if ey < 0 else ey
                    h = ex + ey + dsq * (ex if ex < ey else ey)
                    push(heap, (ng + h, ng, nb))
        else:
            return None, math.inf, expanded
        out = []
        cur = goal
        while cur != -1:
            out.append((cur % W - 1, cur // W - 1))
            cur = parent[cur]
        out.reverse()
        return np.array(out, dtype=np.int64), gcost[goal], expanded

    def _segment_cells(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Cells (ix, iy) swept by the segment between cell centres ``a`` and ``b``."""
        d = b - a
        n = int(np.max(np.abs(d))) * 3 + 1
        t = np.linspace(0.0, 1.0, n + 1)
        pts = a[None] + t[:, None] * d[None]
        return np.floor(pts + 0.5).astype(np.int64)

    def _shortcut(
        self, cells: np.ndarray, free: np.ndarray, mult: np.ndarray, window: int
    ) -> np.ndarray:
        """Greedy line-of-sight shortcutting that keeps clearance and never adds cost."""
        if len(cells) <= 2:
            return cells
        steps = np.linalg.norm(np.diff(cells, axis=0), axis=1)
        m = mult[cells[:, 1], cells[:, 0]]
        seg_cost = steps * 0.5 * (m[:-1] + m[1:])
        cum = np.concatenate([[0.0], np.cumsum(seg_cost)])
        out = [cells[0]]
        i = 0
        last = len(cells) - 1
        while i < last:
            j = min(last, i + window)
            # try far targets first, stepping back in coarse then fine strides
            best = i + 1
            lo = i + 1
            while j > lo:
                sc = self._segment_cells(cells[i].astype(float), cells[j].astype(float))
                if np.all(free[sc[:, 1], sc[:, 0]]):
                    length = float(np.linalg.norm(cells[j] - cells[i]))
                    line_cost = length * float(np.mean(mult[sc[:, 1], sc[:, 0]]))
                    if line_cost <= cum[j] - cum[i] + 1e-9:
                        best = j
                        break
                j -= max(1, (j - lo) // 4)
            out.append(cells[best])
            i = best
        return np.array(out)


def _resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Points along a polyline every ``spacing`` metres, keeping both ends."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    if len(pts) == 1:
        return pts.copy()
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, math.ceil(cum[-1] / spacing) + 1)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)


def walker_discs(
    shape: tuple[int, int],
    resolution_m: float,
    origin_xy_m: np.ndarray,
    walkers_xy: np.ndarray,
    radii_m: np.ndarray | float,
) -> np.ndarray:
    """The cells of a grid of ``shape`` (ny, nx) whose centres lie within ``radii_m`` of a
    walker at ``walkers_xy`` (K, 2): a bool mask. Walkers with a non-finite position or radius,
    or none, mark nothing. Pure."""
    pts = np.asarray(walkers_xy, dtype=np.float64).reshape(-1, 2)
    radii = np.broadcast_to(np.asarray(radii_m, dtype=np.float64), (len(pts),))
    out = np.zeros(shape, bool)
    ny, nx = shape
    res = float(resolution_m)
    origin = np.asarray(origin_xy_m, dtype=np.float64)
    for p, r in zip(pts, radii, strict=True):
        if not (np.all(np.isfinite(p)) and math.isfinite(r) and r > 0):
            continue
        lo = np.maximum(cell_of(p - r, res, origin), 0)
        hi = np.minimum(cell_of(p + r, res, origin) + 1, [nx, ny])
        if np.any(hi <= lo):
            continue
        xs = cell_centre(np.arange(lo[0], hi[0])[None, :], res, origin[:1])
        ys = cell_centre(np.arange(lo[1], hi[1])[:, None], res, origin[1:])
        win = (slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        out[win] |= (xs - p[0]) ** 2 + (ys - p[1]) ** 2 <= r * r
    return out


def without_walkers(
    cost: np.ndarray,
    signed_distance_m: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    walkers_xy: np.ndarray,
    clear_m: np.ndarray | float,
    clearance_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(cost, signed distance) with the ground within ``clear_m`` of each walker passable.

    The cells there are given cost 0 and at least ``clearance_m`` of signed distance: the
    grid as it would be were the walkers (their bodies, their margin and the traces of their
    feet) gone. Planning on it says whether what blocks a way is people, who move on, or
    the map. Pure: new arrays, the inputs untouched.
    """
    cost = np.array(cost, dtype=np.float32, copy=True)
    sd = np.array(signed_distance_m, dtype=np.float32, copy=True)
    inside = walker_discs(cost.shape, resolution_m, origin_xy_m, walkers_xy, clear_m)
    cost[inside] = 0.0
    sd[inside] = np.fmax(sd[inside], np.float32(clearance_m))
    return cost, sd


def room_to_the_right_m(
    pts_xy: np.ndarray,
    right: np.ndarray,
    cost: np.ndarray,
    signed_distance_m: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    *,
    offset_m: float,
    clearance_m: float,
    below_width_m: float,
    lethal_cost: float = 1.0,
    step_height_m: np.ndarray | None = None,
    min_height_m: float = 0.0,
) -> np.ndarray:
    """(N,) how far (m, at most ``offset_m``, in cells) each point may move along its unit
    vector ``right`` (N, 2) with every point on the way keeping ``clearance_m`` of signed
    distance on passable ground (unseen ground counts as passable, an unknown distance does
    not); 0 where the point itself lacks that clearance, where the free width across it
    (obstacle to obstacle along ``right``) is ``below_width_m`` or more, and, given the
    grid's ``step_height_m``, where the first obstacle to the right stands less than
    ``min_height_m`` high (a curb, a lawn's edge, unknown: only a wall is closed in on)."""
    pts = np.asarray(pts_xy, dtype=np.float64).reshape(-1, 2)
    right = np.asarray(right, dtype=np.float64).reshape(-1, 2)
    res = float(resolution_m)
    cost = np.asarray(cost)
    sd = np.asarray(signed_distance_m)
    reach = np.arange(1, math.ceil(below_width_m / res) + 1) * res  # (K,)

    # the layers are read at the probes only (this runs at the control rate, on a few
    # thousand cells of a grid of 10^5), compared in the layer's own precision
    def at(xy: np.ndarray, layer: np.ndarray, fill: float) -> np.ndarray:
        return layer_at(xy, layer, res, origin_xy_m, fill)

    def passable(xy: np.ndarray) -> np.ndarray:  # off the grid: no distance, not passable
        c, d = at(xy, cost, np.nan), at(xy, sd, np.nan)
        known_ok = np.where(np.isfinite(c), c < lethal_cost, True)
        return known_ok & np.where(np.isfinite(d), d >= clearance_m, False)

    def first_obstacle(probe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = at(probe, sd, np.inf)
        hit = np.where(np.isfinite(d), d, np.inf) <= 0.0
        first = np.argmax(hit, axis=1)
        return np.where(hit.any(axis=1), reach[first], np.inf), first

    to_right = pts[:, None, :] + reach[None, :, None] * right[:, None, :]  # (N, K, 2)
    to_left = pts[:, None, :] - reach[None, :, None] * right[:, None, :]
    right_m, right_k = first_obstacle(to_right)
    width = right_m + first_obstacle(to_left)[0]
    walled = np.ones(len(pts), bool)
    if step_height_m is not None and min_height_m > 0:
        tall = at(to_right[np.arange(len(pts)), right_k], np.asarray(step_height_m), np.nan)
        walled = np.isfinite(right_m) & (np.nan_to_num(tall, nan=-np.inf) >= min_height_m)
    ok0 = passable(pts)
    steps = reach <= offset_m + 1e-9
    run = passable(to_right[:, steps])
    free_run = np.cumprod(run, axis=1).sum(axis=1)  # samples clear, counted from the path out
    return np.where(ok0 & walled & (width < below_width_m), free_run * res, 0.0)


def keep_right(
    path_xy: np.ndarray,
    cost: np.ndarray,
    signed_distance_m: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    *,
    offset_m: float,
    clearance_m: float,
    below_width_m: float,
    taper_m: float,
    lethal_cost: float = 1.0,
    step_height_m: np.ndarray | None = None,
    min_height_m: float = 0.0,
    robot_xy: np.ndarray | None = None,
    ramp_in_m: float = 0.0,
) -> np.ndarray:
    """``path_xy`` moved up to ``offset_m`` to its right where the passage is narrow (and,
    given ``step_height_m``, walled on the right: ``room_to_the_right_m``).

    Where the free width across the path (from the obstacle on its left to the one on its
    right, along the path's normal) is less than ``below_width_m``, each point moves right as
    far as it can while every point between it and the path keeps ``clearance_m`` of signed
    distance on passable ground; the offsets ramp in and out over a metre (never beyond what
    a point allows) and taper to none over the path's last ``taper_m``, so the path still ends
    at its goal. Keeping right in a passage leaves the other side to the people walking the
    other way, who keep to their own right as they pass (a robot on the axis of a 1.8 m
    corridor left no walker room to pass it). Given ``robot_xy``, the offsets ahead of the
    robot's nearest path point start from the robot's own offset to the path there and reach
    theirs over ``ramp_in_m`` of path: the robot is led into the lane, not asked to be in it
    at once (into a lane 0.4 m right of a 1.8 m corridor's axis, with nobody about, the MPC
    turned the robot up to 17 deg off the corridor from the axis, 10 deg with a 2 m ramp).
    Pure: arrays in, a new path out.
    """
    pts = np.asarray(path_xy, dtype=np.float64)
    if len(pts) < 2 or offset_m <= 0:
        return pts.copy()
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None]
    right = np.c_[tangent[:, 1], -tangent[:, 0]]
    allowed = room_to_the_right_m(
        pts,
        right,
        cost,
        signed_distance_m,
        resolution_m,
        origin_xy_m,
        offset_m=offset_m,
        clearance_m=clearance_m,
        below_width_m=below_width_m,
        lethal_cost=lethal_cost,
        step_height_m=step_height_m,
        min_height_m=min_height_m,
    )
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    spacing = max(float(np.median(seg)), 1e-6)
    k = max(1, round(1.0 / spacing))
    size = 2 * (k // 2) + 1  # a minimum then a mean over the same window: never beyond
    shift = ndimage.uniform_filter1d(  # what a point allows, and without steps
        ndimage.minimum_filter1d(allowed, size=size, mode="nearest"), size=size, mode="nearest"
    )
    if taper_m > 0:
        shift *= np.clip((along[-1] - along) / taper_m, 0.0, 1.0)
    if robot_xy is not None and ramp_in_m > 0:
        r = np.asarray(robot_xy, dtype=np.float64)[:2]
        i0 = int(np.argmin(np.linalg.norm(pts - r, axis=1)))
        start = float(np.dot(r - pts[i0], right[i0]))  # the robot's own offset to its right
        w = np.clip((along - along[i0]) / ramp_in_m, 0.0, 1.0)
        shift = start + (shift - start) * w
    return pts + shift[:, None] * right


class Replanner:
    """Holds the current global path and replans only when needed.

    Call ``update`` every planner tick with the latest layers, the robot position and the goal;
    it returns the path to follow and the reason for any replan.
    """

    def __init__(self, planner: GlobalPlanner | None = None) -> None:
        self.planner = planner or GlobalPlanner()
        self.path: np.ndarray | None = None
        self.goal: np.ndarray | None = None
        self._costs: np.ndarray | None = None
        self._planned_s: float | None = None  # when the last plan was made (caller's clock)
        self.replans = 0
        self.switches = 0  # periodic plans that replaced a passable path

    def reset(self) -> None:
        """Drop the current path (goal cancelled or reached)."""
        self.path = None
        self.goal = None
        self._costs = None
        self._planned_s = None

    def check(
        self,
        cost: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        robot_xy: np.ndarray,
        goal_xy: np.ndarray,
    ) -> ReplanDecision:
        """Decide whether the current path is still good on the given layers."""
        c = self.planner.cfg
        if self.path is None or self.goal is None:
            return ReplanDecision(True, "no path")
        if np.linalg.norm(np.asarray(goal_xy) - self.goal) > c.goal_tolerance_m:
            return ReplanDecision(True, "goal")
        d = np.linalg.norm(self.path - np.asarray(robot_xy), axis=1)
        i = int(np.argmin(d))
        if d[i] > c.replan_deviation_m:
            return ReplanDecision(True, "off_path")
        ahead = self.path[i:]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ahead, axis=0), axis=1))])
        ahead = ahead[s <= c.replan_lookahead_m]
        cells = cell_of(ahead, resolution_m, np.asarray(origin_xy_m, dtype=np.float64))
        ny, nx = cost.shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny)
        if not np.all(inside):
            return ReplanDecision(True, "map_changed")
        cells = cells[1:] if len(cells) > 1 else cells  # the robot's own cell may be in margin
        free = self.planner.passable(
            cost[cells[:, 1], cells[:, 0]], signed_distance_m[cells[:, 1], cells[:, 0]]
        )
        if not np.all(free):
            return ReplanDecision(True, "blocked")
        now = self.planner.multipliers(cost[cells[:, 1], cells[:, 0]])
        if self._costs is not None:
            before = self._costs[i + 1 : i + 1 + len(now)] if len(cells) else now
            n = min(len(before), len(now))
            if n and np.mean(np.abs(now[:n] - before[:n])) > c.replan_cost_change * c.cost_weight:
                return ReplanDecision(True, "map_changed")
        return ReplanDecision(False, "")

    def path_cost(
        self, path_xy: np.ndarray, cost: np.ndarray, resolution_m: float, origin_xy_m: np.ndarray
    ) -> float:
        """What driving ``path_xy`` (M, 2) costs on ``cost``: its length, each stretch weighted
        by the cells' step multipliers (``GlobalPlanner.multipliers``), sampled every half
        cell; a path leaving the map costs inf."""
        pts = _resample(np.asarray(path_xy, dtype=np.float64), 0.5 * resolution_m)
        if len(pts) < 2:
            return 0.0
        cells = cell_of(pts, resolution_m, np.asarray(origin_xy_m, dtype=np.float64))
        ny, nx = cost.shape
        if np.any((cells < 0) | (cells >= [nx, ny])):
            return math.inf
        mult = self.planner.multipliers(cost[cells[:, 1], cells[:, 0]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        return float(np.sum(seg * 0.5 * (mult[:-1] + mult[1:])))

    def update(
        self,
        cost: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        robot_xy: np.ndarray,
        goal_xy: np.ndarray,
        stamp_s: float | None = None,
    ) -> tuple[PlanResult, ReplanDecision]:
        """Keep or replace the current path; returns (the path to follow, the decision).

        ``stamp_s`` (s, any clock): with it, a path kept for ``periodic_replan_s`` is planned
        again and replaced when the new one is cheaper by ``switch_cost_ratio``.
        """
        c = self.planner.cfg
        decision = self.check(cost, signed_distance_m, resolution_m, origin_xy_m, robot_xy, goal_xy)
        periodic = False
        if not decision.replan and self.path is not None:
            due = (
                stamp_s is not None
                and math.isfinite(stamp_s)
                and c.periodic_replan_s is not None
                and (self._planned_s is None or stamp_s - self._planned_s >= c.periodic_replan_s)
            )
            if not due:
                return PlanResult(True, self.path, math.nan), decision
            periodic = True
        res = self.planner.plan(
            cost, signed_distance_m, resolution_m, origin_xy_m, robot_xy, goal_xy
        )
        self.replans += 1
        self._planned_s = stamp_s
        if periodic:
            kept = PlanResult(True, self.path, math.nan)
            if not res.ok:
                return kept, decision
            args = (cost, resolution_m, origin_xy_m)
            i = int(np.argmin(np.linalg.norm(self.path - np.asarray(robot_xy)[:2], axis=1)))
            left = np.vstack([np.asarray(robot_xy, dtype=np.float64)[:2], self.path[i:]])
            if not self.path_cost(res.path_xy, *args) < c.switch_cost_ratio * self.path_cost(
                left, *args
            ):
                return kept, decision
            self.switches += 1
            decision = ReplanDecision(True, "cheaper")
        if res.ok:
            self.path = res.path_xy
            self.goal = np.asarray(goal_xy, dtype=np.float64).copy()
            cells = cell_of(self.path, resolution_m, np.asarray(origin_xy_m, dtype=np.float64))
            ny, nx = cost.shape
            cells[:, 0] = np.clip(cells[:, 0], 0, nx - 1)
            cells[:, 1] = np.clip(cells[:, 1], 0, ny - 1)
            self._costs = self.planner.multipliers(cost[cells[:, 1], cells[:, 0]])
        else:
            self.reset()
        return res, decision
