"""2.5D traversability grid: LiDAR geometry fused with camera free space, curbs and cost.

The mapper accumulates registered LiDAR points (``map`` frame) into a grid of square cells
(0.1 m by default). Per cell it keeps running statistics: point weight, mean and variance of z,
the top surface, the number of scans that hit it, free-space log-odds (from the projected
free-space probability of each point), semantic curb log-odds (from points labelled curb) and a
decaying dynamic layer (points that belong to tracked agents, which stay out of the static
statistics).

Memory stays bounded: statistics live in fixed-size tiles. A dense float32 window of tiles
around the robot takes the updates (vectorised, no Python loop over points); when the robot
nears its edge the window's observed tiles are written back, compressed (float16 channels,
heights relative to the tile, only the observed cells of sparsely covered tiles, no transient
dynamic layer), to a tile store (the persistent global map) and the window is re-centred.

Moving things must not stay in the static statistics: a cell whose recent top surface falls
well below its long-run mean restarts from the current scan (what raised it has gone), and the
pipeline forgets the cells along the path of a tracked, moving agent (``clear_static``). Near
the robot neither helps where no ground return lands (the lowest beam of a Mid-360 meets the
ground only about 4 m away), so a walker who stood beside a waiting robot, untracked, would stay
an obstacle: with the sensor origin, the beams of each scan clear the cells they pass through
well below the cell's top surface (free space seen through where the walker was), unless the
scan also hit something within a cell of them (``ray_clear_range_m``). At any range, a cell the
LiDAR sees that has taken no high return for a few seconds forgets what once stood in it
(``gone_after_s``). Points higher than the robot could touch (``max_height_above_robot_m``) are
not mapped.

From the statistics the derived layers of ``GridLayers`` are computed for a local square around
the robot (or for the whole global map): elevation, step height, slope, roughness, curbs from
geometry (a 5-25 cm step over one or two cells), from semantics (curb labels, or a thin non-free
strip between free areas) and fused, a cost in [0, 1] (1 = untraversable, NaN = unknown) and
the signed distance to the nearest untraversable cell.

Fusion is a sum of log-odds per cell. Curbs: the geometric step evidence (signed, scaled by the
cell's point weight and roughness) plus the semantic curb evidence (labels, strips, and, for a
free-space-only source, evidence against a curb in firmly non-free cells) against a prior where
the semantic source labels curbs (a free-space-only source cannot see curbs: its silence is no
evidence against one, and it argues only through the veto). At a LiDAR shadow (a curb seen
from its upper side hides the ground below it) the drop to the lower ground counts as step
evidence when semantics calls both surfaces free, where geometry alone needs a wide, dense gap.
Cost: a geometric obstacle (a rise above the curb band, too steep or rough: the ground at a
wall's foot is not one, ``wall_foot_is_ground``) carries
``geometry_obstacle_logodds`` times its observation confidence; minus the free-space log-odds,
it must pass ``nonfree_logodds`` (the semantic threshold), so a sparsely hit leftover of a
passing pedestrian gives way to a clear free view while a well-observed obstacle stays;
non-free regions come from the free-space log-odds (3x3 smoothed).

Speed: the layers are recomputed over the local square after each update (a scan of a
Mid-360 touches about a tenth of its cells but more than four fifths of its 16 x 16 blocks, so
dirty-region bookkeeping would not pay); 3x3 maxima, minima, sums, Sobel and morphology run on
shifted views in float32 instead of scipy's per-line filters, the geometric layers are shared
by the three modes, and the inside of obstacles uses a clipped chessboard distance.

Two input failures are first-class: without free-space input the grid maps from geometry only
and says so (``UpdateResult.geometry_only``); with stale odometry the caller passes
``odometry_stale=True`` and the grid is frozen (``UpdateResult.frozen``), nothing is integrated.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field
from scipy import ndimage

from stack.config import Section

__all__ = [
    "CurbMode",
    "GridLayers",
    "StoredTile",
    "TraversabilityConfig",
    "TraversabilityMapper",
    "UpdateResult",
    "clearance_distance",
    "compute_layers",
    "compute_layers_reference",
    "geometry_layers",
    "pack_tile",
    "signed_distance",
    "standing_obstacles",
    "unpack_tile",
]

log = logging.getLogger(__name__)

CurbMode = Literal["geometry", "semantics", "fused"]

# Accumulator channels (one float32 plane each).
_W, _MEAN, _VAR, _TOP, _NFR, _FREE, _CURB, _DYN, _NSEM, _TALL, _HIT = range(11)
_NCH = 11


class TraversabilityConfig(Section):
    """Grid geometry, fusion gains and the thresholds that turn layers into cost."""

    resolution_m: float = Field(0.1, gt=0)
    tile_cells: int = Field(64, ge=8)
    window_tiles: int = Field(6, ge=3)
    local_size_m: float = Field(20.0, gt=0)
    max_range_m: float = Field(18.0, gt=0)
    # Points higher than this above the robot's base are not ground or obstacle for it (the
    # robot is 0.3 m tall, its LiDAR at 0.48 m): canopies, lintels and awnings it can drive
    # under stay out of the height statistics instead of raising the cells beneath them.
    max_height_above_robot_m: float = Field(1.2, gt=0)
    min_height_below_robot_m: float = Field(3.0, gt=0)
    # Running statistics forget: the point weight of a cell saturates here (exponential memory).
    max_point_weight: float = Field(60.0, gt=1)
    top_surface_gain: float = Field(0.3, gt=0, le=1)
    # Restart a cell's height statistics when its recent top surface falls this far below its
    # mean (the obstacle that was there moved away). None disables it.
    stale_surface_drop_m: float | None = Field(0.25, gt=0)
    # Free-space ray clearing: a LiDAR beam that passes through a cell well below the cell's
    # top surface (``ray_clear_margin_m``) is evidence that what raised the cell is gone (a
    # walker who stood there), where the top rises ``ray_clear_min_height_m`` above the
    # robot's ground. The first ``ray_clear_range_m`` of at most ``ray_clear_max_rays`` beams
    # (an even stride over the scan) are traced in steps of one cell; a cell crossed by at
    # least ``ray_clear_min_passes`` of them and with no return above the robot's ground within
    # one cell in this scan loses its height statistics (unknown to geometry until ground
    # returns fill it) and its non-free camera evidence (the walker's pixels are not free
    # space; free evidence stays). A post or wall is hit by the scan that passes it, so it
    # stays. Needs the sensor origin (``update``'s ``sensor_xyz_m``). None: off. 4 m, the
    # default, covers the ring round the robot where the lowest beam of a Mid-360 never meets
    # the ground (about 3.9 m), so nothing else clears it: without it walkers who passed a
    # waiting robot walled it in (the demo's red door was missed in 4 of 8 runs, "goal not
    # reachable from start"; with it reached in 2 of 2). Its price, on the held-out ground
    # truth (bench/mapper.py --sim), fused curb recall / precision / traversable IoU without ->
    # with: narrow_sidewalks 0.917 / 0.630 / 0.881 -> 0.945 / 0.393 / 0.871, campus_crowd
    # 0.800 / 0.856 / 0.908 -> 0.958 / 0.407 / 0.900, street_light_crowd unchanged. With the
    # previous robot model, ranges of 2.5 and 3 m, 4 passes or a 0.4 m minimum height gave
    # narrow_sidewalks precisions of 0.41-0.45 against 0.435 for the defaults.
    ray_clear_range_m: float | None = Field(4.0, gt=0)
    ray_clear_max_rays: int = Field(3000, ge=1)
    ray_clear_margin_m: float = Field(0.15, ge=0)
    ray_clear_min_height_m: float = Field(0.2, ge=0)
    ray_clear_min_passes: int = Field(2, ge=1)
    # Slow ray clearing, for what the margin above keeps: beams that pass through a cell below
    # its top by only ``ray_pass_margin_m`` (still where the top's return was) clear it too,
    # once nothing has been hit more than half ``ray_clear_min_height_m`` above the robot's
    # ground within one cell of it for ``ray_pass_after_s``. Round a Mid-360 at 0.48 m the
    # lowest beam passes 0.39 m up at 0.75 m, and a walker who stood there left leg returns at
    # 0.36-0.5 m, in cells no ground return ever reaches: they made the 5 x 5 cells round
    # them a step, and walled the robot in at its start in campus_dense and campus_crowd. A
    # solid obstacle there is hit by the beams that pass below its top, scan after scan; one
    # the beams pass over (a bollard lower than the lowest beam) is never passed below its top
    # and stays. Needs ``update``'s ``stamp_s`` (LiDAR scans). None: off.
    ray_pass_after_s: float | None = Field(3.0, gt=0)
    ray_pass_margin_m: float = Field(0.02, ge=0)
    # Obstacles gone from a cell in view: a cell that once took a return more than
    # ``gone_min_height_m`` above the robot's ground, and that the LiDAR now sees (this scan's
    # returns land in it) with none that high for ``gone_after_s``, held something that has
    # moved on, a walker the tracker missed: its height statistics go before the scan is
    # integrated, so the scan's returns make it again. The camera's evidence stays (the cell is
    # in view: the camera labels it again, and what it said of a lawn a walker crossed still
    # holds; clearing it cost 0.04 traversable IoU in campus_crowd). A wall, post or hedge in
    # view is hit high by the scan that sees its cell, and the height stays above the tallest
    # curb, so neither is forgotten. Beyond the ray clearing's reach nothing else clears such
    # cells but the slow restart above: a walker's leg returns mixed into ground ones leave a
    # rough cell that the next 60 ground returns only slowly smooth. In campus_dense the
    # crowd's traces on the sidewalk and on the door's walkway held the robot ("goal not
    # reachable from start"). Its price on the held-out ground truth (bench/mapper.py --sim,
    # fused curb precision / traversable IoU without -> with): narrow_sidewalks 0.658 / 0.846
    # -> 0.624 / 0.846, campus_crowd 0.810 / 0.929 -> 0.779 / 0.928 (a cleared cell beside the
    # trace's rest reads as a curb-sized step), street_light_crowd unchanged. Needs
    # ``update``'s ``stamp_s``. None: off.
    gone_after_s: float | None = Field(3.0, gt=0)
    gone_min_height_m: float = Field(0.4, gt=0)
    # Curbs from geometry.
    curb_min_step_m: float = Field(0.05, gt=0)
    curb_max_step_m: float = Field(0.25, gt=0)
    curb_step_softness_m: float = Field(0.03, gt=0)
    # A curb is a step between surfaces: a neighbour whose points spread more than this (a
    # cell holding a walker's leg returns among ground ones, 0.17-0.4 m in campus runs) is no
    # surface, and neither gives its smooth neighbours a curb step nor is a curb itself (its
    # roughness makes it an obstacle). A curb's riser spreads at most half the curb's height
    # (0.125 m for the tallest); a step taller than ``curb_max_step_m`` to such a cell still
    # makes an obstacle of its neighbours. None: every known neighbour counts.
    curb_neighbour_max_roughness_m: float | None = Field(0.15, gt=0)
    geometry_confidence_points: float = Field(10.0, gt=0)
    shadow_cells: int = Field(6, ge=0)
    rough_confidence_m: float = Field(0.05, gt=0)
    geometry_logodds: float = Field(4.0, gt=0)
    # Curbs and free space from semantics.
    free_gain: float = Field(0.5, gt=0)
    free_logodds_max: float = Field(4.0, gt=0)
    nonfree_logodds: float = Field(1.0, gt=0)
    fused_nonfree_logodds: float = Field(0.7, gt=0)
    curb_gain: float = Field(1.0, gt=0)
    curb_logodds_max: float = Field(3.0, gt=0)
    # The fused curb threshold (a prior against curbs) where the semantic source labels curbs
    # and observed the cell; where it gives no curb labels (a free-space-only source, such as
    # the student) its silence is no evidence against a curb, and the threshold is this one
    # (0: the geometric threshold; such a source argues only through the veto below).
    curb_prior_logodds: float = Field(1.2, ge=0)
    curb_prior_free_space_logodds: float = Field(0.0, ge=0)
    # Camera evidence for cells no LiDAR return landed on (the ground round the robot that the
    # LiDAR cannot see: ``integrate_ground_view``), as a fraction of a point's.
    ground_view_weight: float = Field(1.0, ge=0, le=1)
    strip_cells: int = Field(2, ge=1)
    strip_logodds: float = Field(1.5, ge=0)
    # Dynamic layer.
    dynamic_decay: float = Field(0.9, gt=0, le=1)
    # Cost.
    max_slope_rad: float = Field(0.35, gt=0)
    max_roughness_m: float = Field(0.08, gt=0)
    step_weight: float = Field(0.4, ge=0)
    # A wall's foot is ground: a cell is an obstacle by its step where it rises more than
    # ``curb_max_step_m`` above a neighbour (a wall's own cells, the edge above a drop), and
    # its slope is measured over its own surface (a neighbour that far above or below it, a
    # wall's face, is left out of the Sobel fit). The step either way and the slope across
    # the face made the ground cell in front of every wall lethal as well: in corridor_crowd
    # the planner's 1.8 m corridor was 1.4 m wide (walls' cells at +-0.8 m, lethal from
    # +-0.7 m), too narrow for the robot to keep right of walkers within the curb margin.
    # False: the step either way and the slope over every neighbour, as before.
    wall_foot_is_ground: bool = True
    slope_weight: float = Field(0.2, ge=0)
    roughness_weight: float = Field(0.1, ge=0)
    free_weight: float = Field(0.2, ge=0)
    dynamic_weight: float = Field(0.1, ge=0)
    unknown_is_untraversable: bool = False
    # Fused: where semantics are confidently free, a steep or rough cell next to a curb-sized
    # step (a 0.1 m Sobel slope across a curb edge) is not lethal; steps above the curb band
    # stay lethal. None disables the veto.
    free_vetoes_slope_logodds: float | None = 2.0
    # Fused, as log-odds: a geometric obstacle (a step above the curb band, too steep or rough)
    # carries this evidence of "not free" at full observation confidence (point weight >=
    # geometry_confidence_points, down to a fifth for a sparsely hit cell); it is summed with
    # the cell's semantic evidence (minus its free-space log-odds) and the cell is an obstacle
    # when the sum exceeds nonfree_logodds, the threshold semantics alone uses. So without an
    # obstacle the rule is the semantic one, without semantics the geometric one, and a weakly
    # observed obstacle (a passing pedestrian's few returns) gives way to a clear free view.
    # Semantic non-free regions mix each cell's log-odds with its 3x3 mean by
    # fused_free_smoothing (0 = per cell, 1 = smoothed; label flips).
    geometry_obstacle_logodds: float = Field(2.0, gt=0)
    fused_free_smoothing: float = Field(1.0, ge=0, le=1)
    # Fused curbs with a free-space-only semantic source (no curb labels in a cell): a curb is a
    # step between walkable surfaces, so firmly non-free cells (log-odds below
    # -nonfree_logodds) argue against one, with this gain per unit of log-odds.
    semantic_curb_veto_gain: float = Field(1.0, ge=0)
    # Fused curbs at a LiDAR shadow: seen from the upper side a curb hides the ground below it,
    # so its edge is a flat cell next to unobserved cells with lower ground beyond. Geometry
    # alone demands a wide, dense gap there (sparse far cells and grass edges look alike);
    # where the camera calls the edge cell (or labels it curb) and the lower ground beyond it
    # free (log-odds above this), the drop is a step between two walkable surfaces and counts
    # as step evidence. None disables it.
    fused_shadow_free_logodds: float | None = 0.0
    max_distance_m: float = Field(5.0, gt=0)
    inside_distance_clip_m: float = Field(1.0, gt=0)
    curb_mode: CurbMode = "fused"


@dataclass
class GridLayers:
    """Layers of a square grid, each a 2-D array indexed ``[iy, ix]``.

    ``origin_xy_m`` is the world (x, y) of the corner of cell ``[0, 0]``; cell ``[iy, ix]``
    covers ``origin + res * [ix, iy] .. origin + res * [ix + 1, iy + 1]``. Unknown cells hold
    NaN (float layers) or 0 (counts). ``curb`` and ``cost`` follow ``mode``; the geometric and
    semantic curb layers are kept beside them for evaluation and display.

    ``nonfree_ground`` marks the untraversable cells that are so only by the camera's word: flat
    ground the LiDAR sees (no step, slope or roughness to stop a wheel, no curb) that the
    semantics call non-free (lawn, flower beds). The planner keeps a smaller clearance from
    them than from curbs and obstacles, and the safety layer does not stop for them. ``None``
    (or all False) counts every untraversable cell as a hard one.
    """

    resolution_m: float
    origin_xy_m: np.ndarray
    elevation_m: np.ndarray
    step_height_m: np.ndarray
    slope_rad: np.ndarray
    roughness_m: np.ndarray
    free_space_logodds: np.ndarray
    observations: np.ndarray
    dynamic: np.ndarray
    curb: np.ndarray
    cost: np.ndarray
    signed_distance_m: np.ndarray
    curb_geometry: np.ndarray | None = None
    curb_semantics: np.ndarray | None = None
    mode: CurbMode = "fused"
    nonfree_ground: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) = (ny, nx)."""
        return self.elevation_m.shape  # type: ignore[return-value]

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(iy, ix) integer cell indices of world points (may be outside the grid)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        ij = np.floor((xy[:, :2] - self.origin_xy_m) / self.resolution_m).astype(np.int64)
        return ij[:, 1], ij[:, 0]

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (cols) and y (rows) of cell centres, as 1-D arrays."""
        ny, nx = self.shape
        r = self.resolution_m
        return (
            self.origin_xy_m[0] + r * (np.arange(nx) + 0.5),
            self.origin_xy_m[1] + r * (np.arange(ny) + 0.5),
        )

    def traversable(self) -> np.ndarray:
        """Known cells with cost below 1."""
        return np.isfinite(self.cost) & (self.cost < 1.0)


@dataclass(frozen=True)
class UpdateResult:
    """What one update did, for the node's diagnostics."""

    integrated: bool
    frozen: bool
    geometry_only: bool
    points_used: int
    points_dynamic: int
    window_moved: bool


def signed_distance(
    untraversable: np.ndarray,
    resolution_m: float,
    clip_m: float,
    inside_clip_m: float | None = None,
) -> np.ndarray:
    """Signed distance (m) from each cell centre to the traversable/untraversable boundary.

    Positive in traversable cells (distance to the nearest untraversable cell centre minus half a
    cell, so the zero level lies on the shared cell edge), negative inside untraversable cells.
    Clipped to ``[-clip_m, clip_m]``; a grid without untraversable cells is ``clip_m``
    everywhere. With ``inside_clip_m`` the depth inside untraversable regions is a chessboard
    distance clipped there (a cheap transform: inside an obstacle the planner only needs the
    sign and a push outwards); the traversable side stays exact Euclidean.
    """
    occ = np.asarray(untraversable, dtype=bool)
    half = 0.5 * resolution_m
    out = np.full(occ.shape, clip_m, dtype=np.float32)
    if occ.any():
        d_out = ndimage.distance_transform_edt(~occ) * resolution_m - half
        out[~occ] = d_out[~occ]
    if (~occ).any() and occ.any():
        if inside_clip_m is None:
            d_in = ndimage.distance_transform_edt(occ) * resolution_m - half
        else:
            d_in = ndimage.distance_transform_cdt(occ, "chessboard") * resolution_m - half
            d_in = np.minimum(d_in, inside_clip_m)
        out[occ] = -d_in[occ]
    elif occ.all():
        out[:] = -clip_m
    return np.clip(out, -clip_m, clip_m).astype(np.float32)


def clearance_distance(
    untraversable: np.ndarray,
    reliefs: Sequence[tuple[np.ndarray, float, np.ndarray | None]],
    resolution_m: float,
    clip_m: float,
    inside_clip_m: float | None = None,
) -> np.ndarray:
    """``signed_distance`` in which each set of relieved untraversable cells lies its relief
    farther: ``reliefs`` holds (mask, relief_m, where) entries, a cell in several masks
    counting in the first; with ``where`` (a mask of the grid; None: everywhere) the relief
    counts at those cells only, and elsewhere the set keeps its plain distance.

    A clearance of ``margin`` kept in this field keeps ``margin`` from every untraversable cell
    and only ``margin - relief_m`` from the relieved ones (flat ground the camera calls
    non-free, ``GridLayers.nonfree_ground``; what stands tall beside the way,
    ``standing_obstacles``). Inside any untraversable cell it stays negative.
    """
    occ = np.asarray(untraversable, dtype=bool)
    left = occ.copy()
    groups: list[tuple[np.ndarray, float, np.ndarray | None]] = []
    for mask, relief_m, where in reliefs:
        rel = np.asarray(mask, dtype=bool) & left
        if relief_m > 0 and rel.any():
            groups.append((rel, relief_m, where))
            left &= ~rel
    if not groups:
        return signed_distance(occ, resolution_m, clip_m, inside_clip_m)
    sd_hard = signed_distance(left, resolution_m, clip_m, inside_clip_m)
    out = sd_hard.copy()
    inside = sd_hard.copy()
    for rel, relief_m, where in groups:
        sd_rel = signed_distance(rel, resolution_m, clip_m, inside_clip_m)
        farther = sd_rel + np.float32(relief_m)
        if where is not None:
            farther = np.where(np.asarray(where, dtype=bool), farther, sd_rel)
        out = np.minimum(out, farther)
        inside = np.minimum(inside, sd_rel)
    relieved = occ & ~left
    out[relieved] = inside[relieved]
    return np.clip(out, -clip_m, clip_m).astype(np.float32)


def standing_obstacles(
    untraversable: np.ndarray,
    elevation_m: np.ndarray,
    ground: np.ndarray,
    resolution_m: float,
    min_height_m: float,
    reach_m: float,
) -> np.ndarray:
    """The untraversable cells that stand ``min_height_m`` or more above every ``ground`` cell
    within ``reach_m`` (a wall, a pole, a trunk, a person): whoever is beside one is below its
    top, not on an edge above a drop, so it can be bumped into but not rolled off. A drop's
    edge is level with the ground behind it, and a curb is lower than ``min_height_m``; cells
    without a height (seen by the camera alone) are never among them. Pure.
    """
    elev = np.asarray(elevation_m, dtype=np.float32)
    known = np.isfinite(elev)
    g = np.where(np.asarray(ground, dtype=bool) & known, elev, -np.inf)
    k = 2 * max(1, math.ceil(reach_m / resolution_m - 1e-9)) + 1
    top = ndimage.maximum_filter(g, size=k, mode="constant", cval=-np.inf)
    with np.errstate(invalid="ignore"):
        tall = elev - top >= min_height_m
    return np.asarray(untraversable, dtype=bool) & known & tall


def _max3_ref(a: np.ndarray) -> np.ndarray:
    return ndimage.maximum_filter(a, size=3, mode="nearest")


def _min3_ref(a: np.ndarray) -> np.ndarray:
    return ndimage.minimum_filter(a, size=3, mode="nearest")


# Fast 3x3 neighbourhood operators on shifted views. Each gives the same values as its scipy
# counterpart (maximum/minimum_filter mode "nearest", uniform_filter's sum, sobel mode "nearest",
# binary dilation/erosion with a zero border) for a fraction of the cost on a 200 x 200 window,
# where scipy's per-call and per-line overhead dominates.
def _shift_reduce3(a: np.ndarray, op: np.ufunc) -> np.ndarray:
    r = a.copy()
    if a.shape[1] > 1:
        op(r[:, 1:], a[:, :-1], out=r[:, 1:])
        op(r[:, :-1], a[:, 1:], out=r[:, :-1])
    c = r.copy()
    if a.shape[0] > 1:
        op(c[1:], r[:-1], out=c[1:])
        op(c[:-1], r[1:], out=c[:-1])
    return c


def _max3(a: np.ndarray) -> np.ndarray:
    """3x3 maximum, edges replicated (``maximum_filter(a, 3, mode="nearest")``)."""
    return _shift_reduce3(a, np.maximum)


def _min3(a: np.ndarray) -> np.ndarray:
    """3x3 minimum, edges replicated (``minimum_filter(a, 3, mode="nearest")``)."""
    return _shift_reduce3(a, np.minimum)


def _box3(a: np.ndarray) -> np.ndarray:
    """3x3 sum, edges replicated (9 x ``uniform_filter(a, 3)``, whose reflect mode is the same
    as replication for a 3-wide window)."""
    p = np.pad(a, 1, mode="edge")
    rows = p[:-2] + p[1:-1] + p[2:]
    return rows[:, :-2] + rows[:, 1:-1] + rows[:, 2:]


def _sobel_xy(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``ndimage.sobel`` along x (axis 1) and y (axis 0), mode "nearest", from one padding."""
    p = np.pad(a, 1, mode="edge")
    dx = p[:, 2:] - p[:, :-2]
    gx = dx[:-2] + 2 * dx[1:-1] + dx[2:]
    dy = p[2:] - p[:-2]
    gy = dy[:, :-2] + 2 * dy[:, 1:-1] + dy[:, 2:]
    return gx, gy


def _surface_sobel_xy(a: np.ndarray, max_step: float | None) -> tuple[np.ndarray, np.ndarray]:
    """``_sobel_xy`` with each neighbour more than ``max_step`` above or below the centre cell
    taken at the centre's value (the slope of the cell's own surface, not across a wall's
    face beside it); ``max_step`` None: ``_sobel_xy``."""
    if max_step is None:
        return _sobel_xy(a)
    ny, nx = a.shape
    p = np.pad(a, 1, mode="edge")
    lim = np.asarray(max_step, a.dtype)

    def nb(dy: int, dx: int) -> np.ndarray:
        v = p[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx]
        return np.where(np.abs(v - a) > lim, a, v)

    gx = (nb(-1, 1) - nb(-1, -1)) + 2 * (nb(0, 1) - nb(0, -1)) + (nb(1, 1) - nb(1, -1))
    gy = (nb(1, -1) - nb(-1, -1)) + 2 * (nb(1, 0) - nb(-1, 0)) + (nb(1, 1) - nb(-1, 1))
    return gx, gy


def _square_morph(mask: np.ndarray, r: int, dilate: bool) -> np.ndarray:
    """Binary dilation / erosion by a (2r+1)^2 square, outside the grid False (scipy's).

    Computed on a frame padded by ``r`` with False, so an eroded cell near the edge sees the
    outside as False, and cropped back.
    """
    ny, nx = mask.shape
    p = np.zeros((ny + 2 * r, nx + 2 * r), bool)
    p[r : r + ny, r : r + nx] = mask
    op = np.logical_or if dilate else np.logical_and
    q = p.copy()
    for s in range(1, r + 1):
        op(q[:, s:], p[:, :-s], out=q[:, s:])
        op(q[:, :-s], p[:, s:], out=q[:, :-s])
    out = q.copy()
    for s in range(1, r + 1):
        op(out[s:], q[:-s], out=out[s:])
        op(out[:-s], q[s:], out=out[:-s])
    return out[r : r + ny, r : r + nx]


def _binary_closing_square(mask: np.ndarray, k: int) -> np.ndarray:
    """``ndimage.binary_closing(mask, np.ones((k, k), bool))`` for odd ``k``."""
    r = k // 2
    return _square_morph(_square_morph(mask, r, True), r, False)


def _prior_threshold(cl: np.ndarray, sem: np.ndarray, cfg: TraversabilityConfig) -> np.ndarray:
    """The fused curb threshold per cell (float32): fused curb where the evidence exceeds it.

    Where semantics observed the cell with curb labels (``cl`` non-zero), a hair below
    ``curb_prior_logodds`` so evidence exactly at it counts as a curb (a full step seen by
    three points carries 4 x 0.3 = 1.2, the default prior); where it observed the cell without
    curb labels, ``curb_prior_free_space_logodds`` (likewise, or exactly 0); elsewhere 0, the
    geometric threshold.
    """
    f32 = np.float32

    def below(x: float) -> np.float32:
        return f32(x - 1e-4) if x > 0 else f32(0.0)

    fs = np.where(sem, below(cfg.curb_prior_free_space_logodds), f32(0.0))
    return np.where(sem & (cl != 0.0), below(cfg.curb_prior_logodds), fs).astype(f32)


def _geometry_obstacle_holds(
    w: np.ndarray, free_logodds: np.ndarray, sem: np.ndarray, cfg: TraversabilityConfig
) -> np.ndarray:
    """Fused: where a geometric obstacle, with the semantic evidence, makes the cell non-free.

    The obstacle's log-odds is ``geometry_obstacle_logodds`` scaled by how well the cell was
    observed (point weight over ``geometry_confidence_points``, clipped to [0.2, 1]). Where
    semantics observed the cell its free-space log-odds is subtracted (free evidence argues
    against the obstacle, non-free evidence for it) and the sum must pass ``nonfree_logodds``,
    the semantic non-free threshold; where semantics did not observe the cell, the obstacle
    holds.
    """
    f32 = np.float32
    conf = np.clip(w / f32(cfg.geometry_confidence_points), f32(0.2), f32(1.0))
    evidence = f32(cfg.geometry_obstacle_logodds) * conf - free_logodds
    return ~sem | (evidence > f32(cfg.nonfree_logodds))


def _semantic_shadow_logodds(
    acc: np.ndarray, sem: np.ndarray, edge: np.ndarray, scale: np.ndarray, cfg: TraversabilityConfig
) -> np.ndarray | None:
    """Fused curb evidence at a LiDAR shadow between two surfaces semantics calls free.

    ``edge``: flat, densely observed cells that border an unobserved cell (the upper side of a
    possible curb, ``geometry_layers``' ``shadow_edge``). Where such a cell is free by semantics
    (or labelled curb) and the lowest semantically free ground within ``shadow_cells`` lies a
    curb height (``curb_min_step_m``..``curb_max_step_m``) below it, the drop gives step
    evidence as a seen step would (``scale`` = ``geometry_logodds`` times the cell's positive
    confidence, times the soft step margin). Returns None when the rule is off or nothing
    qualifies, else the evidence (-inf elsewhere, to be combined with ``np.maximum``).
    """
    t = cfg.fused_shadow_free_logodds
    if t is None or cfg.shadow_cells < 1:
        return None
    f32 = np.float32
    fr = acc[_FREE]
    freeg = (acc[_W] > 0) & sem & (fr > f32(t))
    top = edge & (freeg | (sem & (acc[_CURB] > 0)))
    if not top.any():
        return None
    lo = np.where(freeg, acc[_MEAN], f32(np.inf))
    for _ in range(cfg.shadow_cells):
        lo = _min3(lo)
    with np.errstate(invalid="ignore"):
        drop = np.where(top, acc[_MEAN] - lo, f32(0.0))
    cmin, cmax = f32(cfg.curb_min_step_m), f32(cfg.curb_max_step_m)
    ok = top & (drop >= cmin) & (drop <= cmax)
    if not ok.any():
        return None
    g = np.clip((drop - cmin) * f32(1.0 / cfg.curb_step_softness_m), f32(-1.0), f32(1.0))
    return np.where(ok, scale * g, f32(-np.inf))


def _semantic_shadow_logodds_reference(
    acc: np.ndarray, sem: np.ndarray, edge: np.ndarray, scale: np.ndarray, cfg: TraversabilityConfig
) -> np.ndarray:
    """``_semantic_shadow_logodds`` with scipy's minimum filter, in float64 (the oracle)."""
    t = cfg.fused_shadow_free_logodds
    out = np.full(acc.shape[1:], -np.inf)
    if t is None or cfg.shadow_cells < 1:
        return out
    fr = acc[_FREE].astype(np.float64)
    freeg = (acc[_W] > 0) & sem & (fr > t)
    top = edge & (freeg | (sem & (acc[_CURB] > 0)))
    lo = ndimage.minimum_filter(
        np.where(freeg, acc[_MEAN].astype(np.float64), np.inf),
        size=2 * cfg.shadow_cells + 1,
        mode="nearest",
    )
    with np.errstate(invalid="ignore"):
        drop = np.where(top, acc[_MEAN] - lo, 0.0)
    ok = top & (drop >= cfg.curb_min_step_m) & (drop <= cfg.curb_max_step_m)
    g = np.clip((drop - cfg.curb_min_step_m) / cfg.curb_step_softness_m, -1.0, 1.0)
    return np.where(ok, scale * g, -np.inf)


def compute_layers_reference(
    acc: np.ndarray,
    origin_xy_m: np.ndarray,
    cfg: TraversabilityConfig,
    mode: CurbMode | None = None,
) -> GridLayers:
    """Derived layers from accumulator planes ``acc`` (10, ny, nx); a pure function.

    The straightforward version (float64 temporaries, two exact distance transforms). It is the
    oracle the fast ``compute_layers`` is tested against and the benchmark's baseline.
    """
    mode = mode or cfg.curb_mode
    res = cfg.resolution_m
    w = acc[_W]
    geo = w > 0
    sem = acc[_NSEM] > 0
    nan = np.float32(np.nan)
    elev = np.where(geo, acc[_MEAN], nan)
    rough = np.where(geo, np.sqrt(np.maximum(acc[_VAR], 0.0)), nan)

    # Step: largest height difference to a known cell within one (3x3) and two (5x5) cells;
    # unknown cells take part as -inf / +inf so they never make a step.
    e0 = np.where(geo, acc[_MEAN], np.float32(0.0))
    inf = np.float32(np.inf)
    hi3 = _max3_ref(np.where(geo, e0, -inf))
    lo3 = _min3_ref(np.where(geo, e0, inf))
    hi5 = _max3_ref(hi3)
    lo5 = _min3_ref(lo3)
    step3 = np.where(geo, np.maximum(hi3 - e0, e0 - lo3), nan)
    step5 = np.where(geo, np.maximum(hi5 - e0, e0 - lo5), nan)
    rise3 = np.where(geo, e0 - lo3, nan) if cfg.wall_foot_is_ground else step3

    # Slope: Sobel plane fit over 3x3; unknown neighbours take the mean of their known
    # neighbours (every neighbour of a known cell has at least one).
    nb = ndimage.uniform_filter(geo.astype(np.float32), size=3)
    mean_nb = ndimage.uniform_filter(e0, size=3) / np.maximum(nb, 1e-6)
    fill = np.where(geo, e0, mean_nb)
    if cfg.wall_foot_is_ground:
        gx, gy = _surface_sobel_xy(fill, cfg.curb_max_step_m)
    else:
        gx = ndimage.sobel(fill, axis=1, mode="nearest")
        gy = ndimage.sobel(fill, axis=0, mode="nearest")
    gx, gy = gx / np.float32(8.0 * res), gy / np.float32(8.0 * res)
    slope = np.where(geo, np.arctan(np.hypot(gx, gy)), nan)

    # Geometric curb: a 5-25 cm step over one or two cells, not beside a taller obstacle.
    # Seen from the upper side, a curb hides the ground behind it: a known cell on the edge of an
    # unobserved shadow that drops by a curb height to the known ground beyond it is a step too.
    cmin, cmax = cfg.curb_min_step_m, cfg.curb_max_step_m
    with np.errstate(invalid="ignore"):
        s = np.where(geo, step5, 0.0)
        s3 = np.where(geo, step3, 0.0)
        if cfg.curb_neighbour_max_roughness_m is not None:
            surf = geo & (np.where(geo, rough, 0.0) <= cfg.curb_neighbour_max_roughness_m)
            sh3 = _max3_ref(np.where(surf, e0, -inf))
            sl3 = _min3_ref(np.where(surf, e0, inf))
            sh5, sl5 = _max3_ref(sh3), _min3_ref(sl3)
            s3 = np.where(surf, np.maximum(np.maximum(sh3 - e0, e0 - sl3), 0.0), 0.0)
            s = np.where(surf, np.maximum(np.maximum(sh5 - e0, e0 - sl5), 0.0), 0.0)
        in_band = s3 >= 0.5 * cmin
        r = cfg.shadow_cells
        if r > 2:
            lo_ext = ndimage.minimum_filter(lo5, size=2 * r - 3, mode="nearest")
            gap = ndimage.uniform_filter(1.0 - nb, size=3) > 0.3
            flat_top = (hi5 - e0 < 0.5 * cmin) & (e0 - lo5 < 0.5 * cmin)
            dense_top = nb >= 0.45  # near the sensor, not a sparse far cell
            drop = np.where(geo & gap & flat_top & dense_top, e0 - lo_ext, 0.0)
            shadow = (drop >= cmin) & (drop <= cmax) & (s < cmin)
            s = np.where(shadow, drop, s)
            in_band |= shadow
        # Rough surfaces (grass, gravel) give weaker geometric evidence than a clean step.
        rmin = ndimage.minimum_filter(np.where(geo, rough, np.inf), size=3)
        conf_r = np.clip((cfg.rough_confidence_m - rmin) / cfg.rough_confidence_m * 2, 0.25, 1.0)
        curb_geo = geo & in_band & (s >= cmin) & (s <= cmax)
        # Geometric evidence (log-odds) for fusion, scaled by how well the cell is observed.
        g = np.clip((s - cmin) / cfg.curb_step_softness_m, -1.0, 1.0)
        g = np.where(s > cmax, -1.0, g)
        # No step of half a curb to a direct neighbour: clear evidence of flat ground.
        g = np.where(in_band, g, -1.0)
        conf_pos = np.clip(w / cfg.geometry_confidence_points, 0.2, 1.0) * conf_r
        conf_neg = np.clip(3.0 * w / cfg.geometry_confidence_points, 0.5, 1.0)
        conf = np.where(g > 0, conf_pos, conf_neg)
        lg = np.where(geo, cfg.geometry_logodds * g * conf, 0.0)
        flat = (hi5 - e0 < 0.5 * cmin) & (e0 - lo5 < 0.5 * cmin)
        edge = geo & (nb >= 0.45) & (nb < 1.0 - 1e-6) & flat

    # Semantic curb: curb labels, or a thin non-free strip between free areas.
    free_lo = np.where(sem, acc[_FREE], np.nan).astype(np.float32)
    curb_lo = np.where(sem, acc[_CURB], 0.0)
    free = sem & (acc[_FREE] > cfg.nonfree_logodds)
    nonfree = sem & (acc[_FREE] < -cfg.nonfree_logodds)
    k = 2 * cfg.strip_cells + 1
    strip = nonfree & (acc[_CURB] == 0.0)  # only where no curb labels were given
    if strip.any():
        strip &= ndimage.binary_closing(free, structure=np.ones((k, k), bool))
    ls = curb_lo + np.where(strip, cfg.strip_logodds + 1e-3, 0.0)
    curb_sem = sem & (ls > cfg.curb_prior_logodds)
    veto = np.minimum(0.0, acc[_FREE].astype(np.float64) + cfg.nonfree_logodds)
    lv = np.where(sem & (acc[_CURB] == 0.0), cfg.semantic_curb_veto_gain * veto, 0.0)
    if sem.any():
        shadow = _semantic_shadow_logodds_reference(
            acc, sem, edge, cfg.geometry_logodds * conf_pos, cfg
        )
        lg = np.maximum(lg, shadow)
    labelled = sem & (acc[_CURB] != 0.0)
    p_fs = cfg.curb_prior_free_space_logodds
    thr = np.where(sem, p_fs - 1e-4 if p_fs > 0 else 0.0, 0.0)
    thr = np.where(
        labelled, cfg.curb_prior_logodds - 1e-4 if cfg.curb_prior_logodds > 0 else 0, thr
    )
    curb_fused = (geo | sem) & (lg + ls + lv > thr)
    curb = {"geometry": curb_geo, "semantics": curb_sem, "fused": curb_fused}[mode]

    # Cost.
    dyn = acc[_DYN].astype(np.float32)
    ground_nonfree = np.zeros(w.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        soft = np.zeros(w.shape, dtype=np.float32)
        lethal = curb.copy()
        if mode != "semantics":
            st = np.where(geo, step3, 0.0)
            sl = np.where(geo, slope, 0.0)
            ro = np.where(geo, rough, 0.0)
            soft += cfg.step_weight * np.clip(st / cmax, 0, 1)
            soft += cfg.slope_weight * np.clip(sl / cfg.max_slope_rad, 0, 1)
            soft += cfg.roughness_weight * np.clip(ro / cfg.max_roughness_m, 0, 1)
            steep = geo & ((sl > cfg.max_slope_rad) | (ro > cfg.max_roughness_m))
            obstacle = geo & (rise3 > cmax)  # NaN (unknown) is no rise
            if mode == "fused" and sem.any():
                if cfg.free_vetoes_slope_logodds is not None:
                    steep &= ~(sem & (acc[_FREE] > cfg.free_vetoes_slope_logodds))
                conf = np.clip(w / cfg.geometry_confidence_points, 0.2, 1.0)
                evidence = cfg.geometry_obstacle_logodds * conf - acc[_FREE].astype(np.float64)
                held = ~sem | (evidence > cfg.nonfree_logodds)
                steep &= held
                obstacle &= held
            lethal |= obstacle | steep
        if mode != "geometry":
            p_free = 1.0 / (1.0 + np.exp(-np.where(sem, acc[_FREE], 0.0)))
            soft += cfg.free_weight * np.where(sem, 1.0 - p_free, 0.0)
            if mode == "semantics":
                lethal |= nonfree
            else:
                # Fused: an isolated non-free cell over known geometry is likely a label flip;
                # non-free regions (grass, beds) are walls. Smooth over 3x3 known cells.
                fl = np.where(sem, acc[_FREE], 0.0)
                nb = ndimage.uniform_filter(sem.astype(np.float32), size=3)
                smooth = ndimage.uniform_filter(fl, size=3) / np.maximum(nb, 1e-6)
                a = cfg.fused_free_smoothing
                mixed = (1.0 - a) * fl + a * smooth
                region = sem & (mixed < -cfg.fused_nonfree_logodds) & (acc[_FREE] < 0)
                hard = lethal | (nonfree & ~geo)
                ground_nonfree = region & geo & ~hard
                lethal = hard | region
        soft += cfg.dynamic_weight * dyn
        known = geo if mode == "geometry" else (sem if mode == "semantics" else geo | sem)
        cost = np.where(lethal, 1.0, np.minimum(soft, 0.99))
        cost = np.where(known, cost, np.nan).astype(np.float32)
    untrav = cost >= 1.0
    if cfg.unknown_is_untraversable:
        untrav |= ~known
    sd = signed_distance(untrav, res, cfg.max_distance_m)

    return GridLayers(
        resolution_m=res,
        origin_xy_m=np.asarray(origin_xy_m, dtype=np.float64).copy(),
        elevation_m=elev,
        step_height_m=step5.astype(np.float32),
        slope_rad=slope,
        roughness_m=rough,
        free_space_logodds=free_lo,
        observations=acc[_NFR].astype(np.int32),
        dynamic=dyn,
        curb=curb,
        cost=cost,
        signed_distance_m=sd,
        curb_geometry=curb_geo,
        curb_semantics=curb_sem,
        mode=mode,
        nonfree_ground=ground_nonfree & known,
    )


def geometry_layers(acc: np.ndarray, cfg: TraversabilityConfig) -> dict[str, np.ndarray]:
    """The geometric layers of accumulator planes ``acc`` (10, ny, nx), all float32.

    Elevation, roughness, step over one (``step3``) and two cells (``step5``), slope, the
    geometric curb mask and its fusion log-odds ``lg``. They depend only on the point
    statistics (weight, mean, variance). The same values as the reference, computed with the
    shifted-view operators above in float32 (about 30 array passes for a whole window).
    """
    f32 = np.float32
    res = cfg.resolution_m
    w = acc[_W]
    geo = w > 0
    mean = acc[_MEAN]
    nan, inf = f32(np.nan), f32(np.inf)
    e0 = np.where(geo, mean, f32(0.0))
    elev = np.where(geo, mean, nan)
    rough = np.where(geo, np.sqrt(np.maximum(acc[_VAR], f32(0.0))), nan)
    hi3 = _max3(np.where(geo, mean, -inf))
    lo3 = _min3(np.where(geo, mean, inf))
    hi5 = _max3(hi3)
    lo5 = _min3(lo3)
    with np.errstate(invalid="ignore"):
        up5, down5 = hi5 - e0, e0 - lo5
        s3 = np.where(geo, np.maximum(hi3 - e0, e0 - lo3), f32(0.0))
        s5 = np.where(geo, np.maximum(up5, down5), f32(0.0))
    # Known neighbours per 3x3 (an integer count: nb = cnt / 9 of the reference).
    cnt = _box3(geo.astype(f32))
    mean_nb = np.divide(_box3(e0), cnt, out=np.zeros_like(e0), where=cnt > 0)
    fill = np.where(geo, e0, mean_nb)
    gx, gy = _surface_sobel_xy(fill, cfg.curb_max_step_m if cfg.wall_foot_is_ground else None)
    k = f32(1.0 / (8.0 * res))
    slope0 = np.arctan(np.hypot(gx, gy) * k)
    slope0[~geo] = 0.0
    slope = np.where(geo, slope0, nan)
    rough0 = np.where(geo, rough, f32(0.0))

    cmin, cmax = f32(cfg.curb_min_step_m), f32(cfg.curb_max_step_m)
    half = f32(0.5) * cmin
    s = s5
    c3 = s3
    if cfg.curb_neighbour_max_roughness_m is not None:
        # the curb step counts surface neighbours only (see the config)
        surf = geo & (rough0 <= f32(cfg.curb_neighbour_max_roughness_m))
        sh3 = _max3(np.where(surf, mean, -inf))
        sl3 = _min3(np.where(surf, mean, inf))
        sh5, sl5 = _max3(sh3), _min3(sl3)
        with np.errstate(invalid="ignore"):
            zero = f32(0.0)
            c3 = np.where(surf, np.maximum(np.maximum(sh3 - e0, e0 - sl3), zero), zero)
            s = np.where(surf, np.maximum(np.maximum(sh5 - e0, e0 - sl5), zero), zero)
    in_band = c3 >= half
    r = cfg.shadow_cells
    with np.errstate(invalid="ignore"):
        if r > 2:
            # gap: uniform_filter(1 - nb) > 0.3  <=>  (81 - box3(cnt)) / 81 > 0.3
            gap = _box3(f32(9.0) - cnt) > f32(0.3 * 81.0)
            cand = geo & gap & (cnt >= f32(0.45 * 9.0)) & (up5 < half) & (down5 < half)
            if cand.any():
                lo_ext = lo5
                for _ in range(r - 2):  # a (2r - 3)-wide minimum as r - 2 3x3 minima
                    lo_ext = _min3(lo_ext)
                drop = np.where(cand, e0 - lo_ext, f32(0.0))
                shadow = (drop >= cmin) & (drop <= cmax) & (s < cmin)
                s = np.where(shadow, drop, s)
                in_band = in_band | shadow
        rmin = _min3(np.where(geo, rough, inf))
        rc = f32(cfg.rough_confidence_m)
        conf_r = np.clip((rc - rmin) * (f32(2.0) / rc), f32(0.25), f32(1.0))
        curb_geo = geo & in_band & (s >= cmin) & (s <= cmax)
        g = np.clip((s - cmin) * f32(1.0 / cfg.curb_step_softness_m), f32(-1.0), f32(1.0))
        g[(s > cmax) | ~in_band] = -1.0
        gc = f32(cfg.geometry_confidence_points)
        conf_pos = np.clip(w / gc, f32(0.2), f32(1.0)) * conf_r
        conf_neg = np.clip(f32(3.0) * w / gc, f32(0.5), f32(1.0))
        conf = np.where(g > 0, conf_pos, conf_neg)
        lg = np.where(geo, f32(cfg.geometry_logodds) * g * conf, f32(0.0))
        # The upper side of a possible curb shadow (for the fused rule): flat, dense, and
        # next to an unobserved cell.
        edge = geo & (cnt >= f32(0.45 * 9.0)) & (cnt < f32(9.0)) & (up5 < half) & (down5 < half)
    return {
        "elevation_m": elev,
        "roughness_m": rough,
        "step3": np.where(geo, s3, nan),
        "step_height_m": np.where(geo, s5, nan),
        "slope_rad": slope,
        "curb_geometry": curb_geo,
        "lg": lg.astype(f32),
        "shadow_edge": edge,
        "lg_pos_scale": (f32(cfg.geometry_logodds) * conf_pos).astype(f32),
        # Zero where unknown, for the cost (no NaN handling there).
        "step3_0": s3,
        "rise3_0": np.where(geo, np.maximum(e0 - lo3, f32(0.0)), f32(0.0))
        if cfg.wall_foot_is_ground
        else s3,
        "slope_0": slope0,
        "roughness_0": rough0,
    }


def compute_layers(
    acc: np.ndarray,
    origin_xy_m: np.ndarray,
    cfg: TraversabilityConfig,
    mode: CurbMode | None = None,
    geometry: dict[str, np.ndarray] | None = None,
) -> GridLayers:
    """Derived layers from accumulator planes ``acc`` (10, ny, nx); a pure function.

    The same layers as ``compute_layers_reference`` (cost and curbs identical), in float32 with
    fewer passes, and with the inside of untraversable regions measured by a chessboard distance
    clipped at ``cfg.inside_distance_clip_m`` (one exact transform instead of two).
    ``geometry`` may carry ``geometry_layers(acc, cfg)`` computed by the caller.
    """
    mode = mode or cfg.curb_mode
    f32 = np.float32
    res = cfg.resolution_m
    geo_l = geometry if geometry is not None else geometry_layers(acc, cfg)
    geo = acc[_W] > 0
    sem = acc[_NSEM] > 0
    nan = f32(np.nan)
    curb_geo = geo_l["curb_geometry"]
    fr = acc[_FREE]
    cl = acc[_CURB]
    any_sem = bool(sem.any())
    if any_sem:
        free_lo = np.where(sem, fr, nan)
        nonfree = sem & (fr < -cfg.nonfree_logodds)
        strip = nonfree & (cl == 0.0)
        if strip.any():
            k = 2 * cfg.strip_cells + 1
            free = sem & (fr > cfg.nonfree_logodds)
            strip &= _binary_closing_square(free, k)
        ls = np.where(sem, cl, f32(0.0))
        ls[strip] += f32(cfg.strip_logodds + 1e-3)
        curb_sem = sem & (ls > cfg.curb_prior_logodds)
        veto = np.minimum(f32(0.0), fr + f32(cfg.nonfree_logodds))
        lv = np.where(sem & (cl == 0.0), f32(cfg.semantic_curb_veto_gain) * veto, f32(0.0))
        lg = geo_l["lg"]
        edge, scale = geo_l["shadow_edge"], geo_l["lg_pos_scale"]
        shadow = _semantic_shadow_logodds(acc, sem, edge, scale, cfg)
        if shadow is not None:
            lg = np.maximum(lg, shadow)
        curb_fused = (geo | sem) & (lg + ls + lv > _prior_threshold(cl, sem, cfg))
    else:
        free_lo = np.full(fr.shape, nan, f32)
        nonfree = np.zeros(fr.shape, bool)
        curb_sem = nonfree
        curb_fused = geo & (geo_l["lg"] > 0)
    curb = {"geometry": curb_geo, "semantics": curb_sem, "fused": curb_fused}[mode]

    dyn = acc[_DYN].astype(f32, copy=True)
    cmax = f32(cfg.curb_max_step_m)
    soft = np.zeros(fr.shape, f32)
    lethal = curb.copy()
    ground_nonfree = np.zeros(fr.shape, bool)
    with np.errstate(invalid="ignore"):
        if mode != "semantics":
            st, sl, ro = geo_l["step3_0"], geo_l["slope_0"], geo_l["roughness_0"]
            soft += f32(cfg.step_weight) * np.clip(st / cmax, 0, 1)
            soft += f32(cfg.slope_weight) * np.clip(sl / f32(cfg.max_slope_rad), 0, 1)
            soft += f32(cfg.roughness_weight) * np.clip(ro / f32(cfg.max_roughness_m), 0, 1)
            steep = geo & ((sl > cfg.max_slope_rad) | (ro > cfg.max_roughness_m))
            obstacle = geo & (geo_l["rise3_0"] > cmax)
            if mode == "fused" and any_sem:
                if cfg.free_vetoes_slope_logodds is not None:
                    steep &= ~(sem & (fr > cfg.free_vetoes_slope_logodds))
                held = _geometry_obstacle_holds(acc[_W], fr, sem, cfg)
                steep &= held
                obstacle &= held
            lethal |= obstacle | steep
        if mode != "geometry" and any_sem:
            fl = np.where(sem, fr, f32(0.0))
            p_nonfree = f32(1.0) / (f32(1.0) + np.exp(fl))
            soft += f32(cfg.free_weight) * np.where(sem, p_nonfree, f32(0.0))
            if mode == "semantics":
                lethal |= nonfree
            else:
                nb = _box3(sem.astype(f32))
                smooth = np.divide(_box3(fl), nb, out=np.zeros_like(fl), where=nb > 0)
                a = f32(cfg.fused_free_smoothing)
                mixed = (f32(1.0) - a) * fl + a * smooth
                region = sem & (mixed < -cfg.fused_nonfree_logodds) & (fr < 0)
                lethal |= nonfree & ~geo
                ground_nonfree = region & geo & ~lethal
                lethal |= region
    soft += f32(cfg.dynamic_weight) * dyn
    known = geo if mode == "geometry" else (sem if mode == "semantics" else geo | sem)
    cost = np.where(lethal, f32(1.0), np.minimum(soft, f32(0.99)))
    cost[~known] = nan
    untrav = cost >= 1.0
    if cfg.unknown_is_untraversable:
        untrav |= ~known
    sd = signed_distance(untrav, res, cfg.max_distance_m, cfg.inside_distance_clip_m)
    return GridLayers(
        resolution_m=res,
        origin_xy_m=np.asarray(origin_xy_m, dtype=np.float64).copy(),
        elevation_m=geo_l["elevation_m"],
        step_height_m=geo_l["step_height_m"],
        slope_rad=geo_l["slope_rad"],
        roughness_m=geo_l["roughness_m"],
        free_space_logodds=free_lo,
        observations=acc[_NFR].astype(np.int32),
        dynamic=dyn,
        curb=curb,
        cost=cost,
        signed_distance_m=sd,
        curb_geometry=curb_geo,
        curb_semantics=curb_sem,
        mode=mode,
        nonfree_ground=ground_nonfree & known,
    )


# Channels kept in the persistent store (the dynamic layer is transient and not stored).
_STORED = np.array([_W, _MEAN, _VAR, _TOP, _NFR, _FREE, _CURB, _NSEM])
# _TALL holds when (s on the mapper's clock, which starts at 1 s) a cell last took a high
# return (``gone_after_s``), _HIT when a return above the robot's ground last landed in it
# (``ray_pass_after_s``); 0: never; this: some time before the cell was stored.
_TALL_UNKNOWN = -1.0
_F16_MAX_COUNT = 2048.0  # float16 counts are exact up to here; observation counts saturate


@dataclass(frozen=True)
class StoredTile:
    """One tile of the persistent map, compressed.

    Channels are float16 (heights relative to the tile's own reference height ``z_ref_m``,
    so a tile far above sea level keeps millimetre steps); a tile with few observed cells keeps
    only those cells (``index`` into the flattened tile), a well-covered tile is dense.
    """

    values: np.ndarray  # float16 (8, T*T) dense or (8, k) sparse
    index: np.ndarray | None  # uint16 (k,) for a sparse tile
    z_ref_m: float

    @property
    def nbytes(self) -> int:
        return int(self.values.nbytes + (0 if self.index is None else self.index.nbytes) + 8)


def _forget_raised(win: np.ndarray, cells: np.ndarray) -> None:
    """Forget what raised ``cells`` (flat window indices): their height statistics go (the
    next returns fill them), and so does the non-free camera evidence its points carried (a
    walker is not free space); free evidence stays."""
    win[np.ix_([_W, _MEAN, _VAR, _TOP, _TALL, _HIT], cells)] = 0.0
    win[_FREE, cells] = np.maximum(win[_FREE, cells], 0.0)


def pack_tile(block: np.ndarray, sparse_below: float = 0.5) -> StoredTile:
    """Compress accumulator planes (10, T, T) of one tile (see ``StoredTile``)."""
    flat = block.reshape(_NCH, -1)
    observed = (flat[_NFR] > 0) | (flat[_NSEM] > 0)
    geo = flat[_W] > 0
    z_ref = float(np.median(flat[_MEAN, geo])) if geo.any() else 0.0
    vals = flat[_STORED].astype(np.float32, copy=True)
    vals[1] = np.where(geo, vals[1] - z_ref, 0.0)
    vals[3] = np.where(geo, vals[3] - z_ref, 0.0)
    vals[4] = np.minimum(vals[4], _F16_MAX_COUNT)
    vals[7] = np.minimum(vals[7], _F16_MAX_COUNT)
    if observed.mean() < sparse_below:
        idx = np.flatnonzero(observed).astype(np.uint16)
        return StoredTile(vals[:, idx].astype(np.float16), idx, z_ref)
    return StoredTile(vals.astype(np.float16), None, z_ref)


def unpack_tile(tile: StoredTile, tile_cells: int) -> np.ndarray:
    """Accumulator planes (10, T, T) float32 of a stored tile (dynamic layer zero)."""
    n = tile_cells * tile_cells
    out = np.zeros((_NCH, n), dtype=np.float32)
    vals = tile.values.astype(np.float32)
    geo = vals[0] > 0
    vals[1] = np.where(geo, vals[1] + tile.z_ref_m, 0.0)
    vals[3] = np.where(geo, vals[3] + tile.z_ref_m, 0.0)
    if tile.index is None:
        out[_STORED] = vals
    else:
        out[np.ix_(_STORED, tile.index.astype(np.int64))] = vals
    # When a stored cell was last hit high is not kept: its clock starts when it is next seen
    # (``TraversabilityConfig.gone_after_s``).
    out[_TALL] = np.where(out[_W] > 0, _TALL_UNKNOWN, 0.0)
    out[_HIT] = out[_TALL]
    return out.reshape(_NCH, tile_cells, tile_cells)


class TraversabilityMapper:
    """Rolling dense window of tiles plus a sparse persistent tile store.

    ``update`` integrates one scan; ``local_layers`` gives the layers around the robot;
    ``global_layers`` the whole map; ``memory_bytes`` what the map holds.
    """

    def __init__(self, cfg: TraversabilityConfig | None = None) -> None:
        self.cfg = cfg or TraversabilityConfig()
        c = self.cfg
        self._T = c.tile_cells
        self._n = c.window_tiles * c.tile_cells
        self._win = np.zeros((_NCH, self._n, self._n), dtype=np.float32)
        self._tile0: tuple[int, int] | None = None  # (tx, ty) of the window's first tile
        self._store: dict[tuple[int, int], StoredTile] = {}
        self._robot_xy = np.zeros(2)
        self._cache: dict[str, GridLayers] = {}
        self._geometry_cache: tuple[tuple[int, int], dict[str, np.ndarray]] | None = None
        self.frames_integrated = 0
        self.frames_frozen = 0
        self.frames_geometry_only = 0
        self.cells_ray_cleared = 0
        self.cells_ground_cleared = 0  # by clear_seen_ground
        self.cells_gone = 0  # obstacles gone from cells in view (gone_after_s)
        self._clock_zero_s: float | None = None  # the stamp_s at which the mapper's clock is 1 s

    # ------------------------------------------------------------------ window management
    @property
    def window_origin_xy_m(self) -> np.ndarray:
        """World (x, y) of the dense window's corner."""
        assert self._tile0 is not None
        return np.array(self._tile0, dtype=np.float64) * self._T * self.cfg.resolution_m

    def _robot_tile(self, xy: np.ndarray) -> tuple[int, int]:
        t = np.floor(xy / (self._T * self.cfg.resolution_m)).astype(np.int64)
        return int(t[0]), int(t[1])

    def _recentre(self, xy: np.ndarray) -> bool:
        """Move the window (whole tiles) so the robot's local square stays inside it."""
        c = self.cfg
        tx, ty = self._robot_tile(xy)
        half = c.window_tiles // 2
        if self._tile0 is not None:
            o = self.window_origin_xy_m
            ext = self._n * c.resolution_m
            margin = max(c.local_size_m / 2.0, c.max_range_m) * 0.5
            lo, hi = xy - o, o + ext - xy
            if min(lo.min(), hi.min()) > margin:
                return False
            self._flush()
        self._tile0 = (tx - half, ty - half)
        T = self._T
        self._win[:] = 0.0
        for i in range(c.window_tiles):
            for j in range(c.window_tiles):
                tile = self._store.pop((self._tile0[0] + i, self._tile0[1] + j), None)
                if tile is not None:
                    self._win[:, j * T : (j + 1) * T, i * T : (i + 1) * T] = unpack_tile(tile, T)
        return True

    def _flush(self) -> None:
        """Write the window's non-empty tiles to the store."""
        assert self._tile0 is not None
        T = self._T
        for i in range(self.cfg.window_tiles):
            for j in range(self.cfg.window_tiles):
                block = self._win[:, j * T : (j + 1) * T, i * T : (i + 1) * T]
                if block[_NFR].any() or block[_NSEM].any():
                    self._store[(self._tile0[0] + i, self._tile0[1] + j)] = pack_tile(block)

    # ------------------------------------------------------------------ update
    def _window_keys(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each map-frame point's flat cell index in the window, and whether it is inside."""
        res, n = self.cfg.resolution_m, self._n
        o = self.window_origin_xy_m
        ix = np.floor((pts[:, 0] - o[0]) / res).astype(np.int64)
        iy = np.floor((pts[:, 1] - o[1]) / res).astype(np.int64)
        return iy * n + ix, (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)

    def _geometry_changed(self) -> None:
        """Drop the layers computed from the window's statistics (they are made again)."""
        self._cache.clear()
        self._geometry_cache = None

    def update(
        self,
        points_map: np.ndarray,
        T_map_base: np.ndarray,
        free_prob: np.ndarray | None = None,
        curb_label: np.ndarray | None = None,
        dynamic_mask: np.ndarray | None = None,
        odometry_stale: bool = False,
        sensor_xyz_m: np.ndarray | None = None,
        stamp_s: float | None = None,
    ) -> UpdateResult:
        """Integrate one registered scan.

        ``points_map`` (N, 3) in the map frame; ``T_map_base`` the robot pose at the scan stamp.
        ``free_prob`` (N,) free-space probability per point, NaN where the camera did not see
        it, or ``None`` without a camera (geometry only). ``curb_label`` (N,) bool/float: the
        point is labelled curb (only meaningful where ``free_prob`` is finite). ``dynamic_mask``
        (N,) bool: the point belongs to a tracked agent and goes only to the dynamic layer.
        ``odometry_stale``: freeze, integrate nothing. ``sensor_xyz_m`` (3,): the LiDAR origin
        in the map frame at the scan stamp; with it, beams clear the cells they pass through
        (``ray_clear_range_m``) before the scan is integrated. ``stamp_s``: the time (s, any
        epoch) of a LiDAR scan, whose returns show which cells are in view; with it, cells in
        view that no return has hit high for ``gone_after_s`` are forgotten first. (Not for a
        depth camera's points, cut at a height: they would show walls as low.)
        """
        c = self.cfg
        geometry_only = free_prob is None
        if odometry_stale:
            self.frames_frozen += 1
            return UpdateResult(False, True, geometry_only, 0, 0, False)
        T = np.asarray(T_map_base, dtype=np.float64)
        xy_r = T[:2, 3]
        self._robot_xy = xy_r.copy()
        moved = self._recentre(xy_r)
        self._geometry_changed()

        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        key, keep = self._window_keys(pts)
        dz = pts[:, 2] - T[2, 3]
        d2 = (pts[:, 0] - xy_r[0]) ** 2 + (pts[:, 1] - xy_r[1]) ** 2
        keep &= d2 <= c.max_range_m**2
        keep &= (dz <= c.max_height_above_robot_m) & (dz >= -c.min_height_below_robot_m)
        dyn = np.zeros(pts.shape[0], bool) if dynamic_mask is None else np.asarray(dynamic_mask)
        win = self._win.reshape(_NCH, -1)
        win[_DYN] *= c.dynamic_decay

        kd = keep & dyn
        if kd.any():
            win[_DYN, np.unique(key[kd])] = 1.0
        timed = stamp_s is not None and math.isfinite(stamp_s)
        if sensor_xyz_m is not None and c.ray_clear_range_m is not None:
            now = self._clock(stamp_s) if timed and c.ray_pass_after_s is not None else None
            self.cells_ray_cleared += self._clear_along_rays(
                win,
                pts,
                np.asarray(sensor_xyz_m, np.float64).reshape(3),
                float(T[2, 3]),
                keep,
                key,
                now,
            )
        ks = keep & ~dyn
        k = key[ks]
        z = pts[ks, 2]
        gone = (float(T[2, 3]), float(stamp_s)) if timed and c.gone_after_s is not None else None
        if k.size:
            self._integrate_geometry(win, k, z, gone)
            if free_prob is not None:
                fp = np.asarray(free_prob, dtype=np.float64)[ks]
                cl = None if curb_label is None else np.asarray(curb_label, np.float64)[ks]
                self._integrate_semantics(win, k, fp, cl)
        self.frames_integrated += 1
        self.frames_geometry_only += int(geometry_only)
        return UpdateResult(True, False, geometry_only, int(k.size), int(kd.sum()), moved)

    def _clear_along_rays(
        self,
        win: np.ndarray,
        pts: np.ndarray,
        origin: np.ndarray,
        ground_z: float,
        keep: np.ndarray,
        key: np.ndarray,
        now: np.float32 | None = None,
    ) -> int:
        """Forget the height statistics of cells the beams of this scan passed through.

        See ``TraversabilityConfig.ray_clear_range_m``. ``pts`` (N, 3) map-frame returns,
        ``origin`` the sensor, ``ground_z`` the robot's base height (its ground), ``keep`` the
        returns inside the window and the height band, ``key`` their window cells. ``now``
        (the mapper's clock, s): stamp the cells raised returns land in and clear slowly too
        (``ray_pass_after_s``). Returns the number of cells cleared.
        """
        c = self.cfg
        res = c.resolution_m
        n = self._n
        o = self.window_origin_xy_m
        hit = keep & (pts[:, 2] > ground_z + 0.5 * c.ray_clear_min_height_m)
        if now is not None and hit.any():
            win[_HIT, key[hit]] = now
        rel = pts - origin
        rng = np.linalg.norm(rel, axis=1)
        ok = np.isfinite(rng) & (rng > 2.0 * res)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return 0
        if idx.size > c.ray_clear_max_rays:
            idx = idx[:: int(np.ceil(idx.size / c.ray_clear_max_rays))]
        f32 = np.float32
        u = (rel[idx] / rng[idx, None]).astype(f32)
        # Trace up to one cell short of the return (the return's own cell is not passed).
        reach = np.minimum(rng[idx] - res, c.ray_clear_range_m).astype(f32)
        t = (np.arange(1, int(np.ceil(c.ray_clear_range_m / res)) + 1) * res).astype(f32)
        valid = t[None, :] <= reach[:, None]
        inv = f32(1.0 / res)
        gx = (origin[0] - o[0]) * inv + (u[:, 0] * inv)[:, None] * t[None, :]
        gx = np.floor(gx).astype(np.int32)
        gy = (origin[1] - o[1]) * inv + (u[:, 1] * inv)[:, None] * t[None, :]
        gy = np.floor(gy).astype(np.int32)
        valid &= (gx >= 0) & (gx < n) & (gy >= 0) & (gy < n)
        kk = (gy * n + gx)[valid]
        if kk.size == 0:
            return 0
        zr = (f32(origin[2]) + u[:, 2:3] * t[None, :])[valid]
        top = win[_TOP].take(kk)
        raised = (win[_W].take(kk) > 0) & (top > f32(ground_z + c.ray_clear_min_height_m))
        passed = raised & (zr < top - f32(c.ray_clear_margin_m))
        clear = np.bincount(kk[passed], minlength=n * n) >= c.ray_clear_min_passes
        if now is not None:
            grazed = raised & (zr < top - f32(c.ray_pass_margin_m))
            slow = np.bincount(kk[grazed], minlength=n * n) >= c.ray_clear_min_passes
            slow = np.flatnonzero(slow & ~clear)
            if slow.size:
                clear[slow[self._unhit_for(win, slow, now, c.ray_pass_after_s)]] = True
        if not clear.any():
            return 0
        # Cells within one cell of a return above the robot's ground in this scan stay.
        if hit.any():
            hx = np.floor((pts[hit, 0] - o[0]) / res).astype(np.int64)
            hy = np.floor((pts[hit, 1] - o[1]) / res).astype(np.int64)
            near = np.zeros((n, n), bool)
            near[hy, hx] = True
            clear &= ~_square_morph(near, 1, True).reshape(-1)
        cells = np.flatnonzero(clear)
        if cells.size == 0:
            return 0
        _forget_raised(win, cells)
        return int(cells.size)

    def _clock(self, stamp_s: float) -> np.float32:
        """``stamp_s`` on the mapper's clock (s; its first stamp is 1 s, so 0 means never)."""
        if self._clock_zero_s is None or stamp_s < self._clock_zero_s:
            self._clock_zero_s = stamp_s - 1.0
        return np.float32(stamp_s - self._clock_zero_s)

    def _unhit_for(
        self, win: np.ndarray, cells: np.ndarray, now: np.float32, after_s: float
    ) -> np.ndarray:
        """Which of ``cells`` (flat window indices) no raised return has landed in or next to
        (within one cell) for ``after_s``. A cell whose last hit is unknown (stored, or made
        before its hits were stamped) starts its clock now."""
        n = self._n
        cy, cx = np.divmod(cells, n)
        last = np.zeros(cells.size, np.float32)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                k = np.clip(cy + dy, 0, n - 1) * n + np.clip(cx + dx, 0, n - 1)
                h = win[_HIT, k]
                unknown = (h == _TALL_UNKNOWN) | ((h == 0) & (win[_W, k] > 0))
                if unknown.any():
                    win[_HIT, k[unknown]] = now
                    h = np.where(unknown, now, h)
                last = np.maximum(last, h)
        return now - last > np.float32(after_s)

    def _forget_gone(
        self, win: np.ndarray, cells: np.ndarray, top: np.ndarray, ground_z: float, stamp_s: float
    ) -> int:
        """Forget the cells this scan's static returns land in (window keys ``cells``, their
        highest return ``top``) with nothing high in them for ``gone_after_s`` since their last
        high return, and stamp the cells they hit high. Returns the number of cells
        forgotten."""
        c = self.cfg
        assert c.gone_after_s is not None
        now = self._clock(stamp_s)
        high = top > ground_z + c.gone_min_height_m
        last = win[_TALL, cells]
        last = np.where(last == _TALL_UNKNOWN, now, last)
        gone = ~high & (last > 0) & (now - last > np.float32(c.gone_after_s))
        win[_TALL, cells] = np.where(high, now, last)
        lost = cells[gone]
        if lost.size:
            # The camera's evidence stays: the cell is in view, so the camera labels it again,
            # and what it said of the ground there (a lawn a walker crossed) still holds.
            win[np.ix_([_W, _MEAN, _VAR, _TOP, _TALL], lost)] = 0.0
        return int(lost.size)

    def _integrate_geometry(
        self,
        win: np.ndarray,
        k: np.ndarray,
        z: np.ndarray,
        gone: tuple[float, float] | None = None,
    ) -> None:
        """Add returns (window keys ``k``, heights ``z``) to the height statistics. ``gone``
        (robot ground z, scan time s): first forget the cells they show empty
        (``gone_after_s``)."""
        c = self.cfg
        cells, inv, cnt = np.unique(k, return_inverse=True, return_counts=True)
        top = np.full(cells.size, -np.inf)
        np.maximum.at(top, inv, z)
        if gone is not None:
            self.cells_gone += self._forget_gone(win, cells, top, *gone)
        cnt = cnt.astype(np.float64)
        s = np.bincount(inv, weights=z)
        ss = np.bincount(inv, weights=z * z)
        mf = s / cnt
        vf = np.maximum(ss / cnt - mf * mf, 0.0)
        w0 = win[_W, cells].astype(np.float64)
        m0 = win[_MEAN, cells].astype(np.float64)
        v0 = win[_VAR, cells].astype(np.float64)
        n1 = w0 + cnt
        d = mf - m0
        m1 = m0 + d * cnt / n1
        v1 = (w0 * v0 + cnt * vf + w0 * cnt / n1 * d * d) / n1
        win[_W, cells] = np.minimum(n1, c.max_point_weight)
        win[_MEAN, cells] = m1
        win[_VAR, cells] = v1
        t0 = win[_TOP, cells]
        a = c.top_surface_gain
        t1 = np.where(w0 > 0, (1 - a) * t0 + a * top, top)
        win[_TOP, cells] = t1
        win[_NFR, cells] += 1.0
        if c.stale_surface_drop_m is not None:
            # The top surface follows the recent scans quickly, the mean slowly: when the recent
            # tops lie well below the long-run mean, what raised the mean has gone (a person
            # walked on) and the slow statistics restart from this scan.
            stale = (w0 > 0) & (t1 < m1 - c.stale_surface_drop_m)
            if stale.any():
                sc = cells[stale]
                win[_W, sc] = cnt[stale]
                win[_MEAN, sc] = mf[stale]
                win[_VAR, sc] = vf[stale]
                win[_TOP, sc] = top[stale]

    def _integrate_semantics(
        self,
        win: np.ndarray,
        k: np.ndarray,
        fp: np.ndarray,
        cl: np.ndarray | None,
        weight: float = 1.0,
    ) -> int:
        c = self.cfg
        seen = np.isfinite(fp)
        if not seen.any():
            return 0
        k = k[seen]
        p = np.clip(fp[seen], 0.02, 0.98)
        cells, inv, cnt = np.unique(k, return_inverse=True, return_counts=True)
        lo = np.bincount(inv, weights=np.log(p / (1 - p))) / cnt
        win[_FREE, cells] = np.clip(
            win[_FREE, cells] + weight * c.free_gain * lo, -c.free_logodds_max, c.free_logodds_max
        )
        if cl is not None:
            f = np.bincount(inv, weights=np.clip(cl[seen], 0, 1)) / cnt
            win[_CURB, cells] = np.clip(
                win[_CURB, cells] + weight * c.curb_gain * (2 * f - 1),
                -c.curb_logodds_max,
                c.curb_logodds_max,
            )
        win[_NSEM, cells] += 1.0
        return int(cells.size)

    # ------------------------------------------------------------------ the camera's ground
    def unobserved_cells(self, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Cells within ``radius_m`` of the robot that hold no LiDAR return.

        Returns their window keys and their centres (K, 2), for ``integrate_ground_view``.
        Around the robot these are the ground its LiDAR cannot see (within about 3.9 m of a
        Mid-360 at 0.48 m) and has not seen from an earlier pose.
        """
        if self._tile0 is None:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        res = self.cfg.resolution_m
        o = self.window_origin_xy_m
        n = self._n
        c = np.floor((self._robot_xy - o) / res).astype(np.int64)
        r = int(np.ceil(radius_m / res))
        ix = np.arange(max(c[0] - r, 0), min(c[0] + r + 1, n))
        iy = np.arange(max(c[1] - r, 0), min(c[1] + r + 1, n))
        gx, gy = np.meshgrid(ix, iy)
        xy = np.stack([o[0] + (gx + 0.5) * res, o[1] + (gy + 0.5) * res], axis=-1).reshape(-1, 2)
        keys = (gy * n + gx).reshape(-1)
        near = np.sum((xy - self._robot_xy) ** 2, axis=1) <= radius_m**2
        near &= self._win.reshape(_NCH, -1)[_W, keys] == 0
        return keys[near], xy[near]

    def integrate_ground_view(
        self, keys: np.ndarray, free_prob: np.ndarray, curb_label: np.ndarray | None = None
    ) -> int:
        """Camera evidence for cells no LiDAR return landed on (``unobserved_cells``).

        ``free_prob`` (K,) per cell, NaN where the camera did not see it
        (``planning.projection.label_ground``); ``curb_label`` (K,) bool. Integrated like
        points' labels, at ``ground_view_weight``, into cells that still hold no point
        statistics: such a cell is known to the fused and semantic layers (free ground, or
        curb and not-free, so lethal) and unknown to geometry until returns land on it.
        Returns the number of cells that took evidence.
        """
        k = np.asarray(keys, dtype=np.int64).reshape(-1)
        fp = np.asarray(free_prob, dtype=np.float64).reshape(-1)
        if k.size == 0 or self._tile0 is None:
            return 0
        win = self._win.reshape(_NCH, -1)
        ok = win[_W, k] == 0
        cl = None if curb_label is None else np.asarray(curb_label, np.float64).reshape(-1)[ok]
        n = self._integrate_semantics(win, k[ok], fp[ok], cl, self.cfg.ground_view_weight)
        if n:
            self._cache.clear()
        return n

    def clear_seen_ground(
        self,
        points_map: np.ndarray,
        ground_z_m: float,
        max_top_m: float,
        min_hits: int = 3,
        flat_m: float = 0.04,
        drop_m: float = 0.08,
    ) -> int:
        """Forget low raised cells where a view from above now sees only flat ground.

        For a depth camera's frame (``points_map`` (N, 3), all its points, unfiltered): a cell
        with at least ``min_hits`` points that span at most ``flat_m`` in height, whose stored
        surface (top or mean) stands more than ``drop_m`` above the highest of them and at most
        ``max_top_m`` above ``ground_z_m``, held something that is gone: a walker's feet, 0.1-0.25
        m of "step" the LiDAR beams, which pass higher, never clear. The cell loses its height
        statistics (the frame's points then fill it) and its non-free camera evidence, as a
        ray-cleared cell does. Taller things (a bench seat the camera sees under) are left to
        the LiDAR. Returns the number of cells cleared.
        """
        if self._tile0 is None:
            return 0
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if pts.shape[0] < min_hits:
            return 0
        key, ok = self._window_keys(pts)
        if np.count_nonzero(ok) < min_hits:
            return 0
        cells, inv, cnt = np.unique(key[ok], return_inverse=True, return_counts=True)
        z = pts[ok, 2]
        lo = np.full(cells.size, np.inf)
        hi = np.full(cells.size, -np.inf)
        np.minimum.at(lo, inv, z)
        np.maximum.at(hi, inv, z)
        win = self._win.reshape(_NCH, -1)
        surface = np.maximum(win[_TOP, cells], win[_MEAN, cells]).astype(np.float64)
        stale = (cnt >= min_hits) & (hi - lo <= flat_m) & (win[_W, cells] > 0)
        stale &= (surface > hi + drop_m) & (surface <= ground_z_m + max_top_m)
        gone = cells[stale]
        if gone.size == 0:
            return 0
        _forget_raised(win, gone)
        self._geometry_changed()
        self.cells_ground_cleared += int(gone.size)
        return int(gone.size)

    def clear_static(
        self, xy_m: np.ndarray, radius_m: float, raised_only_m: float | None = None
    ) -> int:
        """Replace the point statistics within ``radius_m`` of each (x, y) by the ground.

        For cells a moving agent passed through before it was tracked: its points went into
        the static statistics then. Each disk takes the ground height around it (the median
        mean height of the smooth, observed cells in a 0.3 m ring outside it) at the weight of
        a single point, so the next real returns overwrite it and the agent detector still
        sees known free ground there; a disk with no such ring becomes unknown to geometry.
        Semantics, counts and the dynamic layer stay. With ``raised_only_m``, only the cells
        whose highest point is more than that above the ring's ground change (and none of a
        disk without such a ring): a clearing repeated at every scan (the robot's footprint)
        then leaves the ground it has already made alone. Returns the number of cells changed;
        points outside the window are ignored.
        """
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        if self._tile0 is None or xy.shape[0] == 0:
            return 0
        res = self.cfg.resolution_m
        ring_m = 0.3
        r = int(np.ceil((radius_m + ring_m) / res))
        d = np.arange(-r, r + 1)
        dx, dy = np.meshgrid(d, d)
        rr = np.hypot(dx, dy) * res
        inner, ring = rr <= radius_m, (rr > radius_m) & (rr <= radius_m + ring_m)
        c = np.floor((xy - self.window_origin_xy_m) / res).astype(np.int64)
        win = self._win.reshape(_NCH, -1)
        n = self._n
        changed = 0
        for cx, cy in c:
            jx, jy = cx + dx, cy + dy
            ok = (jx >= 0) & (jx < n) & (jy >= 0) & (jy < n)
            k_in = (jy * n + jx)[inner & ok]
            k_in = k_in[win[_W, k_in] > 0]
            if k_in.size == 0:
                continue
            k_ring = (jy * n + jx)[ring & ok]
            smooth = (win[_W, k_ring] > 0) & (win[_VAR, k_ring] < 0.05**2)
            z = float(np.median(win[_MEAN, k_ring[smooth]])) if smooth.sum() >= 3 else None
            if raised_only_m is not None:
                if z is None:
                    continue
                k_in = k_in[win[_TOP, k_in] > z + raised_only_m]
                if k_in.size == 0:
                    continue
            if z is not None:
                win[_W, k_in] = 1.0
                win[_MEAN, k_in] = z
                win[_TOP, k_in] = z
                win[_VAR, k_in] = 0.0
                win[_TALL, k_in] = 0.0
            else:
                win[np.ix_([_W, _MEAN, _VAR, _TOP, _TALL], k_in)] = 0.0
            changed += int(k_in.size)
        if changed:
            self._geometry_changed()
        return changed

    # ------------------------------------------------------------------ queries
    def static_surface(
        self, points_xy: np.ndarray, pool_cells: int = 1
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per query point: static top surface z, mean z, z spread and scans observed.

        Pooled over the ``(2 * pool_cells + 1)^2`` cells around the point's cell (highest top,
        mean of the means, largest standard deviation, summed scans; NaN / 0 where unknown),
        since a single 0.1 m cell far from the sensor is hit
        only now and then. Used by the agent detector to tell a new object above a known
        surface from the static world. Points outside the window are unknown.
        """
        n = points_xy.shape[0]
        if self._tile0 is None or n == 0:
            nan = np.full(n, np.nan)
            return nan, nan.copy(), nan.copy(), np.zeros(n)
        o = self.window_origin_xy_m
        nw = self._n
        ix = np.floor((points_xy[:, 0] - o[0]) / self.cfg.resolution_m).astype(np.int64)
        iy = np.floor((points_xy[:, 1] - o[1]) / self.cfg.resolution_m).astype(np.int64)
        r = pool_cells
        if r == 0:  # each point's own cell: one gather, no pooling
            inside = (ix >= 0) & (ix < nw) & (iy >= 0) & (iy < nw)
            j = np.where(inside, iy * nw + ix, 0)
            win = self._win.reshape(_NCH, -1)
            known = inside & (win[_W, j] > 0)
            top = np.where(known, win[_TOP, j], np.nan).astype(np.float64)
            mean = np.where(known, win[_MEAN, j], np.nan).astype(np.float64)
            std = np.where(known, np.sqrt(np.maximum(win[_VAR, j], 0.0)), np.nan)
            return top, mean, std.astype(np.float64), np.where(known, win[_NFR, j], 0.0)
        # Points whose pooling square touches the window (a point just outside it still has
        # neighbours inside).
        inside = (ix >= -r) & (ix < nw + r) & (iy >= -r) & (iy < nw + r)
        # Pool once per distinct cell (a scan has several points per cell), then scatter back.
        span = nw + 2 * r
        cells, inv = np.unique((iy[inside] + r) * span + (ix[inside] + r), return_inverse=True)
        cy, cx = np.divmod(cells, span)
        d = np.arange(-r, r + 1)
        jx = (cx - r)[:, None] + np.tile(d, d.size)[None, :]
        jy = (cy - r)[:, None] + np.repeat(d, d.size)[None, :]
        ok = (jx >= 0) & (jx < nw) & (jy >= 0) & (jy < nw)
        j = np.where(ok, jy * nw + jx, 0)
        win = self._win.reshape(_NCH, -1)
        has = ok & (win[_W].take(j) > 0)
        top = np.where(has, win[_TOP].take(j), -np.inf).max(axis=1)
        msum = np.where(has, win[_MEAN].take(j), 0.0).sum(axis=1)
        var = np.where(has, win[_VAR].take(j), 0.0).max(axis=1)
        wsum = has.sum(axis=1)
        obs = np.where(has, win[_NFR].take(j), 0.0).sum(axis=1)
        known = wsum > 0
        out_top = np.full(n, np.nan)
        out_mean = np.full(n, np.nan)
        out_std = np.full(n, np.nan)
        out_obs = np.zeros(n)
        out_top[inside] = np.where(known, top, np.nan)[inv]
        out_mean[inside] = np.where(known, msum / np.maximum(wsum, 1), np.nan)[inv]
        out_std[inside] = np.where(known, np.sqrt(var), np.nan)[inv]
        out_obs[inside] = obs[inv]
        return out_top, out_mean, out_std, out_obs

    def local_layers(self, mode: CurbMode | None = None) -> GridLayers:
        """Layers of the ``local_size_m`` square centred on the robot's latest position."""
        mode = mode or self.cfg.curb_mode
        if mode in self._cache:
            return self._cache[mode]
        c = self.cfg
        if self._tile0 is None:
            self._recentre(self._robot_xy)
        m = round(c.local_size_m / c.resolution_m)
        o = self.window_origin_xy_m
        ci = np.floor((self._robot_xy - o) / c.resolution_m).astype(np.int64) - m // 2
        ci = np.clip(ci, 0, self._n - m)
        acc = self._win[:, ci[1] : ci[1] + m, ci[0] : ci[0] + m]
        # The geometric layers are shared by every mode: computed once per update.
        key = (int(ci[0]), int(ci[1]))
        if self._geometry_cache is None or self._geometry_cache[0] != key:
            self._geometry_cache = (key, geometry_layers(acc, c))
        layers = compute_layers(acc, o + ci * c.resolution_m, c, mode, self._geometry_cache[1])
        self._cache[mode] = layers
        return layers

    def global_accumulator(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense accumulator planes over the bounding box of all tiles, and its origin."""
        T = self._T
        tiles = {k: unpack_tile(t, T) for k, t in self._store.items()}
        if self._tile0 is not None:
            for i in range(self.cfg.window_tiles):
                for j in range(self.cfg.window_tiles):
                    block = self._win[:, j * T : (j + 1) * T, i * T : (i + 1) * T]
                    if block[_NFR].any() or block[_NSEM].any():
                        tiles[(self._tile0[0] + i, self._tile0[1] + j)] = block
        if not tiles:
            return np.zeros((_NCH, 0, 0), np.float32), np.zeros(2)
        keys = np.array(list(tiles))
        t0 = keys.min(axis=0)
        span = keys.max(axis=0) - t0 + 1
        acc = np.zeros((_NCH, span[1] * T, span[0] * T), dtype=np.float32)
        for (tx, ty), block in tiles.items():
            i, j = tx - t0[0], ty - t0[1]
            acc[:, j * T : (j + 1) * T, i * T : (i + 1) * T] = block
        return acc, t0.astype(np.float64) * T * self.cfg.resolution_m

    def global_layers(self, mode: CurbMode | None = None) -> GridLayers:
        """Layers of the whole persistent map (dense over its bounding box; for export)."""
        acc, origin = self.global_accumulator()
        return compute_layers(acc, origin, self.cfg, mode)

    def memory_bytes(self) -> int:
        """Bytes held by the map: the dense window plus every stored tile."""
        return int(self._win.nbytes + sum(t.nbytes for t in self._store.values()))

    @property
    def n_tiles(self) -> int:
        """Tiles in the persistent store plus the window's tiles."""
        return len(self._store) + self.cfg.window_tiles**2
