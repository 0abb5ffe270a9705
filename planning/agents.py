"""Moving agents (pedestrians, other robots): detect, cluster, track and predict.

1. Moving points: a point that stands clearly above the static top surface of a cell the map has
   seen empty for several scans is new in a known free place, so it moves (the static map comes
   from ``TraversabilityMapper.static_surface``). Points near the predicted position of a
   confirmed track count as moving too, so a person who stops stays out of the static map.
2. Clusters: moving points are binned into a 2-D grid and grouped by connected components
   (``scipy.ndimage.label``), a DBSCAN-like grid clustering with no Python loop over points.
3. Tracks: a constant-velocity Kalman filter per agent; detections are associated to the
   predicted tracks by the Hungarian method (``linear_sum_assignment``) on Mahalanobis distance
   with a chi-square gate. Tracks are confirmed after a few hits and dropped after misses.
4. Output: id, position, velocity, radius, and a constant-velocity prediction (3 s at 0.1 s by
   default) with its growing position uncertainty, for the planner's clearance constraints.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import Field
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from stack.config import Section

__all__ = [
    "Agent",
    "AgentCluster",
    "AgentTracker",
    "AgentTrackerConfig",
    "cluster_points",
    "free_ground_mask",
    "moving_point_mask",
    "near_tracks",
    "person_shaped_mask",
    "track_capture_mask",
    "wall_piece",
]

log = logging.getLogger(__name__)


class AgentTrackerConfig(Section):
    """Moving-point test, clustering and tracking parameters."""

    min_height_above_surface_m: float = Field(0.25, gt=0)
    max_height_above_surface_m: float = Field(2.2, gt=0)
    min_static_observations: int = Field(2, ge=1)
    track_capture_radius_m: float = Field(0.6, gt=0)
    # A track's walker is its own points whatever the map holds under them
    # (``track_capture_mask``), for tentative tracks too: without it the walker's returns over
    # cells its own earlier returns raised (a crowd round a waiting robot, where the LiDAR
    # sees no ground) were not "above free ground", so they went on raising them. In
    # campus_crowd with the robot at its start 75 % of the returns off walkers within 2 m of
    # it, and 63 % of a tracked walker's own, reached the static map; and a walker coming
    # straight at the robot was lost after its first scan, whose edge returns raised the
    # cells its next ones landed on. Captured points only leave the static map for that scan
    # (its cells keep what they held): they do not join the track's cluster, so a wall or post
    # beside a walker keeps its cells, and a tentative track that finds no cluster dies as
    # before (``max_misses``).
    capture_over_static: bool = True
    cluster_cell_m: float = Field(0.15, gt=0)
    min_cluster_points: int = Field(5, ge=1)
    max_cluster_radius_m: float = Field(1.2, gt=0)
    min_radius_m: float = Field(0.2, gt=0)
    # People stand on the ground: a cluster whose lowest point is higher than this above the
    # static surface (a tree canopy over a lawn seen empty before) is not an agent.
    max_cluster_base_m: float | None = Field(0.8, gt=0)
    # The LiDAR sees the side of a walker that faces it: the centroid of those returns lies
    # nearer the sensor than the body's centre. Given the sensor's position, a cluster's
    # centre is moved away from it by that offset for a body of this radius
    # (``seen_side_offset_m``): its rays, at even steps of azimuth, meet the facing side
    # densest where it is nearest, and the offset is pi r / 4 far off (0.196 m for 0.25 m),
    # 0.221 m at 0.75 m. Uncorrected, a walker standing at the crowd's 0.85 m from the
    # robot's centre was tracked 0.6 m off, so that his body (the track less its radius)
    # touched the footprint, and the safety layer stopped the robot for good in
    # corridor_crowd's jam; moved 2 r / pi (0.16 m, the centroid of a half circle's arc), the
    # walkers within 1.2 m of a robot standing in that jam were still tracked 0.07 m nearer
    # it than they were (median; 0.21 m for one in ten: ``bench/mapper.py --sim``).
    # None: the centroid.
    seen_body_radius_m: float | None = Field(0.25, gt=0)
    # A cluster as thin as a wall (the standard deviation of its returns across their main
    # axis at most ``wall_thickness_m`` and ``wall_aspect`` of that along it, over at least
    # ``wall_min_points`` returns: a vertical plane, where a walker's returns curve round the
    # body, 0.03-0.08 m across) whose line runs on, within ``wall_reach_m`` beyond either of
    # its ends, into cells the static map holds as structure (not free ground) is a piece of
    # that wall, not a walker. A walker who brushes a wall has its track's path cleared
    # there (``MapperConfig.clear_track_motion_m``), wall cells included; their returns,
    # over cells now unknown and beside the track, are "moving" and keep the track, and the
    # cells, so (``moving_point_mask``): in corridor_crowd, tracks stood on both walls beside
    # the robot for 100 s after the walkers had gone, "people in the way". None: off.
    wall_thickness_m: float | None = Field(0.025, gt=0)
    wall_aspect: float = Field(0.2, gt=0, le=1)
    wall_min_points: int = Field(20, ge=3)
    wall_reach_m: float = Field(0.5, gt=0)
    # A walker over ground the map never saw free is found by its shape: a packed corridor's
    # floor under its crowd is never seen, and the walkers' own returns raised the cells they
    # stood on, so that none of them stood "above free ground": in corridor_crowd 1 walker in
    # 60 was tracked (MOTA 0.005 over 10 s), the rest went into the static map as obstacles,
    # and the planner saw a blocked corridor where there was a crowd. Among a scan's
    # returns, a connected group (``cluster_cell_m``) whose top stands between
    # ``person_min_height_m`` and ``person_max_height_m`` above the robot's ground, whose
    # lowest return is within ``person_max_base_m`` of it, whose returns lie within
    # ``person_max_radius_m`` (RMS) of their centre, and whose cells hold no return in the
    # ``person_clear_above_m`` over that height within ``person_clear_radius_m`` (a wall, a
    # post goes on up, a tree's crown spreads over its trunk; a ceiling, higher, does not
    # count) is a person, unless its returns lie within ``person_min_radius_m`` (RMS) of
    # their centre (a pole). Bollards, benches and barriers (to 1.15 m) are lower; lamp
    # posts, trees, walls and signs taller, wider or thinner. None: off.
    person_min_height_m: float | None = Field(1.3, gt=0)
    person_max_height_m: float = Field(2.05, gt=0)
    person_max_base_m: float = Field(0.5, gt=0)
    person_max_radius_m: float = Field(0.4, gt=0)
    person_clear_above_m: float = Field(0.7, gt=0)
    # ... over the group's cells and this far round them: a wall, a post, a crown stands on
    # up over its own cells. Looked for within 0.45 m, a corridor's 3 m wall 0.2-0.45 m beside
    # a walker's body went on up "over" him: with the robot standing in corridor_crowd's jam,
    # half the walkers' positions within 1.5 m of it went untracked, into the static map,
    # where the safety layer stops for them (recall 0.49; 0.83 with 0.15 m, ``python
    # bench/mapper.py --sim --sim-still --sim-scenarios corridor_crowd``).
    person_clear_radius_m: float = Field(0.15, ge=0)
    person_min_radius_m: float = Field(0.14, ge=0)
    # ... within this of the sensor (beyond it, a wall's corner or end, few returns from far
    # off, passed: campus_crowd's 2 m perimeter wall 16-23 m away)
    person_max_range_m: float = Field(10.0, gt=0)
    accel_noise_mps2: float = Field(1.5, gt=0)
    measurement_noise_m: float = Field(0.1, gt=0)
    initial_speed_std_mps: float = Field(1.5, gt=0)
    gate_chi2: float = Field(13.8, gt=0)  # 99.9 % for 2 dof
    max_gate_m: float = Field(1.5, gt=0)
    confirm_hits: int = Field(3, ge=1)
    max_misses: int = Field(5, ge=1)
    prediction_horizon_s: float = Field(3.0, gt=0)
    prediction_step_s: float = Field(0.1, gt=0)


@dataclass(frozen=True)
class AgentCluster:
    """One detection: centroid (x, y), radius (m), number of points, and its point indices."""

    position_m: np.ndarray
    radius_m: float
    n_points: int
    point_index: np.ndarray


@dataclass(frozen=True)
class Agent:
    """A tracked agent as published on /map/agents (map frame)."""

    id: int
    position_m: np.ndarray  # (2,)
    velocity_mps: np.ndarray  # (2,)
    radius_m: float
    covariance: np.ndarray  # (4, 4) of x, y, vx, vy
    prediction_m: np.ndarray  # (K, 2) positions at prediction_step_s, 2 * step_s, ...
    prediction_std_m: np.ndarray  # (K,) position standard deviation along the prediction
    stamp_ns: int
    confirmed: bool


def free_ground_mask(
    surface_top_m: np.ndarray,
    surface_mean_m: np.ndarray,
    surface_std_m: np.ndarray,
    cfg: AgentTrackerConfig,
) -> np.ndarray:
    """Where the static surface is free ground: its top within ``min_height_above_surface_m``
    of its mean and its spread under half that (no wall, post or bench); unknown (NaN): no."""
    lo = cfg.min_height_above_surface_m
    with np.errstate(invalid="ignore"):
        return ((surface_top_m - surface_mean_m) < lo) & (surface_std_m < 0.5 * lo)


def moving_point_mask(
    points: np.ndarray,
    surface_top_m: np.ndarray,
    surface_mean_m: np.ndarray,
    surface_std_m: np.ndarray,
    observations: np.ndarray,
    cfg: AgentTrackerConfig,
    track_positions_m: np.ndarray | None = None,
) -> np.ndarray:
    """Points that move: above known free ground, or beside a confirmed track.

    Per point: the static top surface, mean height and height spread around its cell and how
    many scans saw it (``TraversabilityMapper.static_surface``). A cell is free ground when its
    top surface is within ``min_height_above_surface_m`` of its mean and its spread is small
    (no wall, post or bench there); a point
    between ``min_`` and ``max_height_above_surface_m`` above such ground, seen there at least
    ``min_static_observations`` times, is new in a free place. Unknown cells are not moving
    unless near a track.
    """
    z = points[:, 2]
    with np.errstate(invalid="ignore"):
        free_ground = free_ground_mask(surface_top_m, surface_mean_m, surface_std_m, cfg)
        known = (observations >= cfg.min_static_observations) & free_ground
        h = z - surface_top_m
        lo, hi = cfg.min_height_above_surface_m, cfg.max_height_above_surface_m
        new = known & (h > lo) & (h < hi)
        if track_positions_m is not None and len(track_positions_m):
            base = np.where(np.isfinite(surface_mean_m), surface_mean_m, np.nan)
            if np.isnan(base).any():  # unknown cells: the lowest point near the track
                base = np.where(np.isnan(base), np.nanmin(z) if z.size else 0.0, base)
            hg = z - base
            near = near_tracks(points, track_positions_m, cfg.track_capture_radius_m)
            new |= near & (hg > lo) & (hg < hi) & (free_ground | ~np.isfinite(surface_top_m))
    return new


def _cell_components(ij: np.ndarray, pad: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """8-connected components of the occupied cells ``ij`` (K, 2) (x, y cell indices): the
    label raster [y, x] (0 empty) over their bounding box grown by ``pad`` cells, each
    cell's label (K,), and the raster's corner cell (2,)."""
    lo = ij.min(axis=0) - pad
    rel = ij - lo
    occ = np.zeros(tuple(rel.max(axis=0) + 1 + pad)[::-1], dtype=bool)
    occ[rel[:, 1], rel[:, 0]] = True
    lab, _ = ndimage.label(occ, structure=np.ones((3, 3), bool))
    return lab, lab[rel[:, 1], rel[:, 0]], lo


def person_shaped_mask(
    points: np.ndarray,
    ground_z_m: float,
    cfg: AgentTrackerConfig,
    surface_top_m: np.ndarray | None = None,
    sensor_xy: np.ndarray | None = None,
    candidates: np.ndarray | None = None,
) -> np.ndarray:
    """Points (N,) bool of the person-shaped groups (``AgentTrackerConfig.person_min_height_m``)
    among the ``points`` (or the ``candidates`` (N,) bool of them), heights measured from
    ``ground_z_m``: those in and next to a group's cells, whatever their height under its top.
    With ``surface_top_m`` (N,), the static map's top surface under each point (NaN
    unknown), a group over cells the map holds taller than a person (a lamp post whose pole
    this scan hit only low down) is none either; with ``sensor_xy`` (2,), only returns within
    ``person_max_range_m`` of it count."""
    out = np.zeros(points.shape[0], bool)
    if cfg.person_min_height_m is None or not points.shape[0]:
        return out
    c = cfg.cluster_cell_m
    r = max(1, int(np.ceil(cfg.person_clear_radius_m / c)))  # cells round a group looked over
    top_h = cfg.person_max_height_m
    # the returns low enough to be a person's or what stands over one, in range (and a few
    # cells beyond it, for what stands over one at its edge)
    with np.errstate(invalid="ignore"):
        keep = points[:, 2] <= float(ground_z_m) + top_h + cfg.person_clear_above_m
    if candidates is not None:
        keep &= candidates
    if sensor_xy is not None:
        sx, sy = (float(v) for v in np.asarray(sensor_xy, dtype=np.float64)[:2])
        d2 = (points[:, 0] - sx) ** 2 + (points[:, 1] - sy) ** 2
        keep &= d2 <= (cfg.person_max_range_m + (r + 1) * c) ** 2
        sub = np.flatnonzero(keep)
        in_range = d2[sub] <= cfg.person_max_range_m**2
    else:
        sub = np.flatnonzero(keep)
        in_range = np.ones(sub.size, bool)
    p = points[sub]
    h = p[:, 2] - float(ground_z_m)
    with np.errstate(invalid="ignore"):
        band = in_range & (h > cfg.min_height_above_surface_m) & (h <= top_h)
    if np.count_nonzero(band) < cfg.min_cluster_points:
        return out
    ij_all = np.floor(p[:, :2] * (1.0 / c)).astype(np.int64)
    lab, pl, lo = _cell_components(ij_all[band], pad=r)
    n = int(lab.max())
    counts = np.bincount(pl, minlength=n + 1).astype(np.float64)
    x, y, z = p[band, 0], p[band, 1], h[band]
    with np.errstate(invalid="ignore", divide="ignore"):
        mx = np.bincount(pl, weights=x, minlength=n + 1) / counts
        my = np.bincount(pl, weights=y, minlength=n + 1) / counts
        vxx = np.bincount(pl, weights=x * x, minlength=n + 1) / counts - mx**2
        vyy = np.bincount(pl, weights=y * y, minlength=n + 1) / counts - my**2
        vxy = np.bincount(pl, weights=x * y, minlength=n + 1) / counts - mx * my
        rms = np.sqrt(np.maximum(vxx + vyy, 0.0))
        # the spread across the group's main axis: a wall's returns lie on a line
        thin = np.sqrt(np.maximum(0.5 * (vxx + vyy) - np.hypot(0.5 * (vxx - vyy), vxy), 0.0))
    top = np.full(n + 1, -np.inf)
    np.maximum.at(top, pl, z)
    base = np.full(n + 1, np.inf)
    np.minimum.at(base, pl, z)
    ok = (
        (counts >= cfg.min_cluster_points)
        & (top >= cfg.person_min_height_m)
        & (base <= cfg.person_max_base_m)
        & (rms <= cfg.person_max_radius_m)
        & (rms >= cfg.person_min_radius_m)
    )
    if cfg.wall_thickness_m is not None:
        ok &= thin > cfg.wall_thickness_m
    ok[0] = False
    if surface_top_m is not None and ok.any():
        st = np.asarray(surface_top_m, dtype=np.float64)[sub[band]] - float(ground_z_m)
        high = np.full(n + 1, -np.inf)
        np.maximum.at(high, pl, np.where(np.isfinite(st), st, -np.inf))
        ok &= high <= top_h + cfg.person_clear_above_m
    if not ok.any():
        return out
    # what goes on up over a group's cells or beside them (``person_clear_above_m``), and
    # the group's cells and those round them whole, down to the ground: a walker's feet and
    # edges, left static where no ground had been seen, raised the cells he stood on by a
    # step too low to be forgotten once he had gone. Both on the groups' bounding box only.
    cells = np.argwhere(ok[lab])
    y0, x0 = np.maximum(cells.min(axis=0) - r, 0)
    y1, x1 = np.minimum(cells.max(axis=0) + r + 1, lab.shape)
    box = lab[y0:y1, x0:x1]
    rel = ij_all - lo - np.array([x0, y0])
    inside = np.all((rel >= 0) & (rel < np.array([x1 - x0, y1 - y0])), axis=1)
    with np.errstate(invalid="ignore"):
        above = inside & (h > top_h) & (h <= top_h + cfg.person_clear_above_m)
    if above.any():
        tall = np.zeros(box.shape, bool)
        tall[rel[above, 1], rel[above, 0]] = True
        disk = np.hypot(*np.mgrid[-r : r + 1, -r : r + 1]) <= r + 1e-9
        tall = ndimage.binary_dilation(tall, disk)
        ok[np.unique(box[tall & (box > 0)])] = False
        ok[0] = False
    person = ndimage.binary_dilation(ok[box], np.ones((3, 3), bool))
    with np.errstate(invalid="ignore"):
        low = inside & (h <= top_h)
    out[sub[low]] = person[rel[low, 1], rel[low, 0]]
    return out


def track_capture_mask(
    points: np.ndarray,
    surface_mean_m: np.ndarray,
    ground_z_m: float,
    track_positions_m: np.ndarray | None,
    cfg: AgentTrackerConfig,
) -> np.ndarray:
    """Points of the walkers of tracks, whatever the static map holds under them.

    Within ``track_capture_radius_m`` of a track (``track_positions_m`` (K, 2)), a point
    between ``min_`` and ``max_height_above_surface_m`` above the lower of its cell's mean
    height (``surface_mean_m`` (N,), NaN unknown) and the robot's ground ``ground_z_m`` is the
    walker's. The cell's mean alone would not do: where the walker's own earlier returns
    raised it, they are the surface.
    """
    out = np.zeros(points.shape[0], bool)
    if track_positions_m is None or not len(track_positions_m) or not points.shape[0]:
        return out
    near = near_tracks(points, np.asarray(track_positions_m), cfg.track_capture_radius_m)
    if not near.any():
        return out
    base = np.fmin(surface_mean_m[near], ground_z_m)
    h = points[near, 2] - base
    out[near] = (h > cfg.min_height_above_surface_m) & (h < cfg.max_height_above_surface_m)
    return out


def near_tracks(points: np.ndarray, tracks: np.ndarray, radius_m: float) -> np.ndarray:
    """(N,) whether each of ``points`` (N, >=2) lies within ``radius_m`` (in xy) of one of
    ``tracks`` (K, >=2)."""
    near = np.zeros(len(points), bool)
    r2 = radius_m**2
    for t in tracks:  # few tracks: one pass each, no (N, K) array
        near |= ((points[:, 0] - t[0]) ** 2 + (points[:, 1] - t[1]) ** 2) <= r2
    return near


def seen_side_offset_m(distance_m: float, radius_m: float, samples: int = 64) -> float:
    """How far the centroid of a LiDAR's returns off a vertical cylinder of ``radius_m``
    lies in front of its axis, seen from ``distance_m`` (sensor to axis, in the plane): the
    mean, over rays at even steps of azimuth across the cylinder, of how much nearer the
    sensor than the axis each meets it. pi r / 4 far off; more up close, where the rays
    meet the facing side over less of it. Pure."""
    r = float(radius_m)
    d = max(float(distance_m), 1.0001 * r)
    edge = math.asin(r / d)
    phi = ((np.arange(samples) + 0.5) / samples * 2.0 - 1.0) * edge
    hit = d * np.cos(phi) - np.sqrt(np.maximum(r * r - (d * np.sin(phi)) ** 2, 0.0))
    return float(np.mean(d - hit * np.cos(phi)))


def cluster_points(
    points: np.ndarray,
    mask: np.ndarray,
    cfg: AgentTrackerConfig,
    surface_m: np.ndarray | None = None,
    sensor_xy: np.ndarray | None = None,
) -> list[AgentCluster]:
    """Grid connected-component clustering of the masked points (8-connected cells).

    With ``surface_m`` (N,) (the static surface height under each point, NaN unknown), a
    cluster whose lowest point stands more than ``max_cluster_base_m`` above the surface is
    dropped: it floats (foliage, an awning), it does not walk. With ``sensor_xy`` (2,), the
    sensor's position, each centre is moved away from it by ``seen_side_offset_m`` of a body
    of ``seen_body_radius_m`` (the returns are off the body's near side).
    """
    idx = np.flatnonzero(mask)
    if idx.size < cfg.min_cluster_points:
        return []
    xy = points[idx, :2]
    ij = np.floor(xy / cfg.cluster_cell_m).astype(np.int64)
    lab, pl, _ = _cell_components(ij)
    n = int(lab.max())
    counts = np.bincount(pl, minlength=n + 1)
    sx = np.bincount(pl, weights=xy[:, 0], minlength=n + 1)
    sy = np.bincount(pl, weights=xy[:, 1], minlength=n + 1)
    order = np.argsort(pl, kind="stable")
    bounds = np.cumsum(counts)
    out: list[AgentCluster] = []
    for k in range(1, n + 1):
        if counts[k] < cfg.min_cluster_points:
            continue
        cen = np.array([sx[k], sy[k]]) / counts[k]
        members = order[bounds[k - 1] : bounds[k]]
        r = float(np.percentile(np.linalg.norm(xy[members] - cen, axis=1), 90))
        if sensor_xy is not None and cfg.seen_body_radius_m:
            away = cen - np.asarray(sensor_xy, dtype=np.float64)[:2]
            norm = float(np.hypot(*away))
            if norm > 1e-6:
                body = cfg.seen_body_radius_m
                off = seen_side_offset_m(norm + 0.25 * math.pi * body, body)
                cen = cen + off * away / norm
        if r > cfg.max_cluster_radius_m:
            continue
        if surface_m is not None and cfg.max_cluster_base_m is not None:
            h = points[idx[members], 2] - surface_m[idx[members]]
            if np.isfinite(h).any() and np.nanmin(h) > cfg.max_cluster_base_m:
                continue
        out.append(AgentCluster(cen, max(r, cfg.min_radius_m), int(counts[k]), idx[members]))
    return out


def wall_piece(
    points_xy: np.ndarray,
    is_structure: Callable[[np.ndarray], np.ndarray],
    cfg: AgentTrackerConfig,
    step_m: float,
) -> bool:
    """Whether a cluster's returns (``points_xy``, (K, 2)) are a piece of a wall
    (``AgentTrackerConfig.wall_thickness_m``): thin across their main axis, with
    ``is_structure`` ((M, 2) points -> (M,) bool, the static map's structure cells) True at
    a point on that axis within ``wall_reach_m`` beyond either end (sampled every
    ``step_m``). Fewer than ``wall_min_points`` returns (a far walker's few, whose spread
    says little) are no line: False."""
    if cfg.wall_thickness_m is None or len(points_xy) < cfg.wall_min_points:
        return False
    xy = np.asarray(points_xy, dtype=np.float64)
    mean = xy.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((xy - mean).T))
    thin, along = np.sqrt(np.maximum(evals, 0.0))
    if thin > cfg.wall_thickness_m or thin > cfg.wall_aspect * along:
        return False
    u = evecs[:, 1]
    s = (xy - mean) @ u
    d = np.arange(1, int(np.ceil(cfg.wall_reach_m / step_m)) + 1) * step_m
    probes = np.concatenate([s.max() + d, s.min() - d])
    return bool(np.any(is_structure(mean + probes[:, None] * u)))


@dataclass
class _Track:
    id: int
    x: np.ndarray  # (4,) x y vx vy
    P: np.ndarray  # (4, 4)
    radius: float
    hits: int
    misses: int
    confirmed: bool
    stamp_ns: int


class AgentTracker:
    """Constant-velocity Kalman tracks with gated Hungarian association."""

    def __init__(self, cfg: AgentTrackerConfig | None = None) -> None:
        self.cfg = cfg or AgentTrackerConfig()
        self._tracks: list[_Track] = []
        self._next_id = 1
        self._stamp_ns: int | None = None
        self.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        self.R = np.eye(2) * self.cfg.measurement_noise_m**2

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self.cfg.accel_noise_mps2**2
        g = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * q
        Q = np.zeros((4, 4))
        Q[np.ix_([0, 2], [0, 2])] = g
        Q[np.ix_([1, 3], [1, 3])] = g
        return F, Q

    def predicted_positions(self, stamp_ns: int, confirmed_only: bool = True) -> np.ndarray:
        """(M, 2) positions of the tracks predicted to ``stamp_ns`` (no state change)."""
        out = []
        for t in self._tracks:
            if confirmed_only and not t.confirmed:
                continue
            dt = max(0.0, (stamp_ns - t.stamp_ns) * 1e-9)
            out.append(t.x[:2] + dt * t.x[2:])
        return np.array(out).reshape(-1, 2)

    def update(self, clusters: list[AgentCluster], stamp_ns: int) -> list[Agent]:
        """Predict all tracks to ``stamp_ns``, associate the clusters, update, manage tracks."""
        c = self.cfg
        dt = 0.0 if self._stamp_ns is None else max(0.0, (stamp_ns - self._stamp_ns) * 1e-9)
        self._stamp_ns = stamp_ns
        F, Q = self._transition(dt)
        for t in self._tracks:
            t.x = F @ t.x
            t.P = F @ t.P @ F.T + Q
            t.stamp_ns = stamp_ns
        z = np.array([cl.position_m for cl in clusters]).reshape(-1, 2)
        nt, nd = len(self._tracks), len(clusters)
        assigned_t: set[int] = set()
        assigned_d: set[int] = set()
        if nt and nd:
            cost = np.full((nt, nd), 1e6)
            for i, t in enumerate(self._tracks):
                S = self.H @ t.P @ self.H.T + self.R
                Si = np.linalg.inv(S)
                d = z - t.x[:2]
                m2 = np.einsum("ij,jk,ik->i", d, Si, d)
                eu = np.linalg.norm(d, axis=1)
                ok = (m2 <= c.gate_chi2) & (eu <= c.max_gate_m)
                cost[i, ok] = m2[ok]
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] >= 1e6:
                    continue
                self._correct(self._tracks[i], z[j], clusters[j].radius_m)
                assigned_t.add(i)
                assigned_d.add(j)
        for i, t in enumerate(self._tracks):
            if i not in assigned_t:
                t.misses += 1
        self._tracks = [t for t in self._tracks if t.misses <= c.max_misses]
        for j in range(nd):
            if j not in assigned_d:
                self._spawn(clusters[j], stamp_ns)
        return self.agents()

    def _correct(self, t: _Track, z: np.ndarray, radius: float) -> None:
        S = self.H @ t.P @ self.H.T + self.R
        K = t.P @ self.H.T @ np.linalg.inv(S)
        t.x = t.x + K @ (z - t.x[:2])
        t.P = (np.eye(4) - K @ self.H) @ t.P
        t.radius = 0.7 * t.radius + 0.3 * radius
        t.hits += 1
        t.misses = 0
        t.confirmed |= t.hits >= self.cfg.confirm_hits

    def _spawn(self, cl: AgentCluster, stamp_ns: int) -> None:
        c = self.cfg
        P = np.diag([c.measurement_noise_m**2] * 2 + [c.initial_speed_std_mps**2] * 2)
        x = np.array([cl.position_m[0], cl.position_m[1], 0.0, 0.0])
        self._tracks.append(
            _Track(self._next_id, x, P, cl.radius_m, 1, 0, c.confirm_hits <= 1, stamp_ns)
        )
        self._next_id += 1

    def agents(self, confirmed_only: bool = True) -> list[Agent]:
        """Current tracks with their constant-velocity predictions."""
        c = self.cfg
        k = round(c.prediction_horizon_s / c.prediction_step_s)
        ts = c.prediction_step_s * np.arange(1, k + 1)
        out = []
        for t in self._tracks:
            if confirmed_only and not t.confirmed:
                continue
            pred = t.x[:2][None, :] + ts[:, None] * t.x[2:][None, :]
            var = np.trace(t.P[:2, :2]) / 2
            vv = np.trace(t.P[2:, 2:]) / 2
            std = np.sqrt(var + ts**2 * vv + 0.25 * c.accel_noise_mps2**2 * ts**4)
            out.append(
                Agent(
                    id=t.id,
                    position_m=t.x[:2].copy(),
                    velocity_mps=t.x[2:].copy(),
                    radius_m=float(t.radius),
                    covariance=t.P.copy(),
                    prediction_m=pred,
                    prediction_std_m=std,
                    stamp_ns=t.stamp_ns,
                    confirmed=t.confirmed,
                )
            )
        return out
