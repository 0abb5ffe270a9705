"""The last layer between the planner and the wheels: stops, slow-downs, recovery and limits.

``SafetyMonitor.step`` takes the MPC's command and everything the robot knows about its own
health this tick (input ages, e-stop, the robot's pose and velocity, nearby obstacles and
pedestrians) and returns the command to publish. It is pure: time comes in as ``stamp_ns`` and
ages, never from a clock, so a recording replays to the same commands.

Priority, highest first:

1. e-stop, stale ``/odom`` or map, a non-finite input, or a live obstacle point or a
   pedestrian's body inside the footprint: command zero at once (the drive brakes; this is
   the one case that is not acceleration limited, so an e-stop acts within one control tick);
2. an obstacle inside the footprint plus ``stop_margin_m`` (a walker's body: plus
   ``pedestrian_margin_m``), or a lethal map cell on the footprint's edge (one wholly under
   the robot, old traces it stands on, holds nothing): no translation towards it and no
   rotation (at once, not acceleration limited);
3. stuck (commanded to move, but not moving for ``stuck_time_s``; every solution rejected for
   as long; held back by this layer for ``held_timeout_s``; or given no motion it may take,
   for any mix of reasons, for ``wedged_timeout_s``): recovery backs up for ``backup_time_s``
   if the space behind is clear, or, where the ground behind was never seen, retraces the
   poses it last moved through (``retrace_max_m``: map cells under its own footprints there
   hold it not, walkers do), then asks for a replan;
4. ground no sensor has seen within ``unseen_behind_m`` behind the footprint: no reversing,
   the MPC's or a recovery's (at once; a recovery asks for a replan instead). The LiDAR does
   not see the ground behind the robot, and what the planner assumes there (its
   ``blind_zone_m`` fill) may hide a curb;
5. pedestrians within ``slow_distance_m``: the speed is capped, linearly down to
   ``slow_speed_mps``;
6. always: the command is clamped to the speed and yaw-rate limits and, except for emergency
   stops, to the acceleration limits from the previous command; NaN never leaves this module.

A pedestrian is a disc, never a point: every distance to one is to its body's edge (the
tracked centre less its radius), so the stop margin keeps a gap to the body itself.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from stack.config import Section

__all__ = [
    "STILL_COMMAND",
    "SafetyConfig",
    "SafetyInputs",
    "SafetyMonitor",
    "SafetyOutput",
    "SafetyState",
    "clamp_command",
    "footprint_distance",
]

log = logging.getLogger(__name__)

STILL_COMMAND = 1e-3  # |v| (m/s) and |omega| (rad/s) at most this: no motion


class SafetyConfig(Section):
    """Timeouts, footprint, limits and recovery of the safety layer."""

    rate_hz: float = Field(20.0, gt=0)
    # slam publishes /odom at IMU rate (200 Hz): 0.15 s is 30 missed samples, three control
    # ticks. 0.1 s stopped the robot ~1/s on a loaded 2-core machine, where slam's /odom lags
    # the simulator by up to 0.15 s in normal running (a dead slam is caught by its liveliness
    # token at once, whatever this is).
    odom_timeout_s: float = Field(0.15, gt=0)
    map_timeout_s: float = Field(1.0, gt=0)
    footprint_length_m: float = Field(0.7, gt=0)
    footprint_width_m: float = Field(0.55, gt=0)
    footprint_offset_x_m: float = 0.0
    stop_margin_m: float = Field(0.1, ge=0)
    # A turn on the spot sweeps the footprint's circumscribed circle: an obstacle in the margin
    # band but farther than that circle's radius plus this from the centre cannot be hit by
    # it, and does not stop the rotation (beside a front corner, turning away is what frees
    # the robot; forbidding it left the robot facing a walker's traces for good).
    rotation_clearance_m: float = Field(0.05, ge=0)
    # A turn on the spot with obstacles (not walkers) inside that circle is still allowed
    # when, turned this far in the commanded direction (in steps of a third of it), the
    # footprint comes no nearer any of them than it is, and lets none that is outside the stop
    # margin into it: the turn away from a curb the robot faces. Forbidding every turn there
    # wedged the robot for good: campus_crowd's robot, stopped 0.45 m from the curb with its
    # nose turned 22 deg towards it, could neither turn back, nor back onto unseen ground, nor
    # go on (all three goals lost, twice in eight full runs). None: no turn at all there.
    turn_away_check_rad: float | None = Field(0.15, gt=0)
    lethal_cost: float = Field(1.0, gt=0, le=1)
    max_speed_mps: float = Field(1.2, gt=0)
    min_speed_mps: float = Field(-0.3, le=0)
    max_yaw_rate_radps: float = Field(1.5, gt=0)
    max_accel_mps2: float = Field(1.0, gt=0)
    max_yaw_accel_radps2: float = Field(3.0, gt=0)
    # distances from the footprint to a pedestrian's body edge (the centre less its radius)
    slow_distance_m: float = Field(1.25, gt=0)
    near_distance_m: float = Field(0.55, gt=0)
    # A pedestrian's radius where the tracker gives none (or a non-finite one): a person's
    # half-width. Measured to the centre, a 0.25 m walker's body was 0.15 m inside the margin
    # before it held the robot, and in campus_dense the front corner touched one at 0.3 m/s.
    pedestrian_radius_m: float = Field(0.25, ge=0)
    # The stop margin to a walker's body. The tracked centre is the centroid of the side the
    # LiDAR sees, some 0.1 m nearer than the walker's centre, so the body's edge it gives is
    # that much nearer too. The crowd's walkers keep 0.85 m from the robot's centre; with the
    # obstacles' 0.1 m, one standing there diagonally held the robot, and each waited for the
    # other (campus_dense timed out).
    pedestrian_margin_m: float = Field(0.05, ge=0)
    slow_speed_mps: float = Field(0.3, ge=0)
    stuck_time_s: float = Field(3.0, gt=0)
    # Held back by something ahead within the stop margin (a walker in the way) is waiting, not
    # stuck, for this long; after it the robot counts as stuck (backs up, replans), which also
    # gives a walker who wants to pass through where the robot stands the room to.
    held_timeout_s: float = Field(10.0, gt=0)
    # Given no motion it may take for this long (``SafetyInputs.wedged_s``: its plans failing
    # and its solutions rejected, or this layer holding back what it was asked, in any mix),
    # the robot counts as stuck and backs up and replans, as when held. Each of those has a
    # timer of its own that the others reset: in corridor_crowd the robot stood facing a wall
    # it had turned to, and in campus_crowd 0.8 m from its start, for 110 s and more without
    # one recovery, its plan failing ("goal not reachable from start") every few ticks between
    # rejected solutions, or the MPC asking what this layer would not let it do.
    wedged_timeout_s: float = Field(10.0, gt=0)
    stuck_distance_m: float = Field(0.1, gt=0)
    stuck_yaw_rad: float = Field(0.2, gt=0)
    stuck_min_command_mps: float = Field(0.1, gt=0)
    backup_speed_mps: float = Field(-0.2, lt=0)
    backup_time_s: float = Field(1.5, gt=0)
    # A recovery whose straight back-up the unseen ground behind would refuse retraces instead:
    # the robot drives back through the poses it last moved through, its own commands
    # reversed (slowed to the reversing limit), for up to ``retrace_max_s`` of them and
    # ``retrace_max_m`` of travel. Where it stood a moment ago is ground it knows: map cells
    # under those poses' footprints (a wall's face mapped a few cm into the corridor, a
    # walker's traces) do not hold it back; every other cell and every walker do, and one in
    # the way ends the retrace as they end a back-up. In corridor_crowd the robot, turned to
    # the wall it had edged up to, could neither go on, nor turn (the wall in the swept
    # circle), nor back onto the ground beside its start, which no sensor had seen: it stood
    # there for good. None: back-ups only.
    retrace_max_s: float | None = Field(4.0, gt=0)
    retrace_max_m: float = Field(0.5, gt=0)
    max_recoveries: int = Field(3, ge=0)
    # No reversing (the MPC's, or a recovery's) while a cell this far behind the footprint, and
    # within its width plus the stop margin, was never observed (``SafetyInputs.grid_unseen``).
    # At the start the ground behind the robot is unseen (the LiDAR meets the ground 3.9 m
    # out); with the LiDAR pitched down to see the walk ahead (which made slam slide along the
    # featureless corridor) the MPC backed 0.6 m onto a curb there (narrow_sidewalks). 0: off.
    unseen_behind_m: float = Field(0.4, ge=0)


class SafetyState(enum.StrEnum):
    """What the monitor did to the command this tick."""

    OK = "ok"
    SLOW = "slow"
    STOP = "stop"
    RECOVERING = "recovering"
    FAILED = "failed"


@dataclass
class SafetyInputs:
    """Everything the monitor needs for one tick.

    Points are in ``base_link`` (x forward, y left). ``grid_*`` is an optional cost grid in the
    map frame, checked under the footprint placed at ``pose``.
    """

    stamp_ns: int
    command: np.ndarray  # (v_mps, omega_radps) from the MPC
    odom_age_s: float
    map_age_s: float
    estop: bool = False
    # this tick's odometry did not come within the planner's bounded wait (planning/odom_gate.py):
    # the stream stopped, whatever the age of the last pose says
    odom_late: bool = False
    pose: np.ndarray | None = None  # (x, y, yaw) map frame
    velocity: np.ndarray | None = None  # measured (v, omega)
    obstacles_xy: np.ndarray | None = None  # (K, 2) base_link
    pedestrians_xy: np.ndarray | None = None  # (P, 2) base_link centres
    # (P,) their radii (the tracker's); None: ``SafetyConfig.pedestrian_radius_m`` each
    pedestrian_radii_m: np.ndarray | None = None
    grid_cost: np.ndarray | None = None
    # cells of ``grid_cost``'s grid that hold no observation (the planner fills some of them
    # in as assumed ground): None when not known
    grid_unseen: np.ndarray | None = None
    grid_resolution_m: float = 0.1
    grid_origin_xy_m: np.ndarray | None = None
    # how long the controller has found no motion it may take towards an active goal (the MPC
    # braking because every solution breaks the clearance): from ``stuck_time_s`` on this is
    # stuck too, and the robot backs up and replans (a robot wedged inside the margin of a
    # cell ahead brakes at 0 m/s, which the command-based test never sees)
    motion_blocked_s: float = 0.0
    # how long an active goal's robot has been given no motion it may take, whatever the
    # cause (the planner's ``StandstillClock``): from ``wedged_timeout_s`` on, stuck
    wedged_s: float = 0.0


@dataclass
class SafetyOutput:
    """The command to publish, the state, why, and whether the planner must replan."""

    command: np.ndarray
    state: SafetyState
    reasons: list[str] = field(default_factory=list)
    replan: bool = False
    min_obstacle_distance_m: float = math.inf
    min_pedestrian_distance_m: float = math.inf


def footprint_distance(
    points_xy: np.ndarray, length_m: float, width_m: float, offset_x_m: float = 0.0
) -> np.ndarray:
    """Distance (m) from base_link points (K,2) to a rectangular footprint; 0 inside it."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    dx = np.maximum(np.abs(p[:, 0] - offset_x_m) - 0.5 * length_m, 0.0)
    dy = np.maximum(np.abs(p[:, 1]) - 0.5 * width_m, 0.0)
    return np.hypot(dx, dy)


def turn_distances(
    points_xy: np.ndarray,
    angle_rad: float,
    length_m: float,
    width_m: float,
    offset_x_m: float = 0.0,
) -> np.ndarray:
    """Signed distance (m) of base_link points (K, 2) to the footprint once the robot has
    turned on the spot by ``angle_rad`` (left positive): ``footprint_distance`` outside it,
    less the depth to its nearest edge inside it."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)
    turned = np.c_[ca * p[:, 0] + sa * p[:, 1], -sa * p[:, 0] + ca * p[:, 1]]
    depth = np.minimum(
        0.5 * length_m - np.abs(turned[:, 0] - offset_x_m), 0.5 * width_m - np.abs(turned[:, 1])
    )
    return np.where(depth > 0.0, -depth, footprint_distance(turned, length_m, width_m, offset_x_m))


def clamp_command(
    command: np.ndarray,
    cfg: SafetyConfig,
    previous: np.ndarray | None = None,
    dt_s: float | None = None,
) -> np.ndarray:
    """Clamp (v, omega) to the limits, and to the acceleration limits from ``previous``.

    Non-finite components become 0. The result is always finite and within limits.
    """
    cmd = np.asarray(command, dtype=np.float64).reshape(-1)
    v = float(cmd[0]) if cmd.size > 0 and math.isfinite(cmd[0]) else 0.0
    w = float(cmd[1]) if cmd.size > 1 and math.isfinite(cmd[1]) else 0.0
    if previous is not None and dt_s is not None and dt_s > 0:
        pv, pw = float(previous[0]), float(previous[1])
        if math.isfinite(pv) and math.isfinite(pw):
            dv = cfg.max_accel_mps2 * dt_s
            dw = cfg.max_yaw_accel_radps2 * dt_s
            v = min(max(v, pv - dv), pv + dv)
            w = min(max(w, pw - dw), pw + dw)
    v = min(max(v, cfg.min_speed_mps), cfg.max_speed_mps)
    w = min(max(w, -cfg.max_yaw_rate_radps), cfg.max_yaw_rate_radps)
    return np.array([v, w])


def _finite_points(p: np.ndarray | None) -> np.ndarray:
    """(K, 2) rows of ``p`` that are finite (none for None)."""
    if p is None:
        return np.zeros((0, 2))
    arr = np.asarray(p, dtype=np.float64).reshape(-1, 2)
    return arr[np.all(np.isfinite(arr), axis=1)]


class SafetyMonitor:
    """Stateful (previous command, motion history, recovery) but clock-free safety layer."""

    def __init__(self, cfg: SafetyConfig | None = None) -> None:
        self.cfg = cfg or SafetyConfig()
        c = self.cfg
        # the footprint's farthest corner from the centre (what a turn on the spot sweeps)
        self._swept_radius_m = math.hypot(
            abs(c.footprint_offset_x_m) + 0.5 * c.footprint_length_m, 0.5 * c.footprint_width_m
        )
        self._prev = np.zeros(2)
        self._prev_ns: int | None = None
        self._history: deque[tuple[int, float, float, float, float]] = deque()
        self._backup_until_ns: int | None = None
        # the poses it last moved through on its own, oldest first (a retrace's way back)
        self._trace: deque[np.ndarray] = deque()
        # a retrace under way: the poses it goes back through, from where it started (their
        # footprints are ground it knows), the last one reached, and when it gives up
        self._retrace: np.ndarray | None = None
        self._retrace_at = 0
        self._retrace_until_ns = 0
        self.retraces = 0
        self._held_since_ns: int | None = None  # since when something ahead holds it back
        self.recoveries = 0
        # recoveries not counted: a walker behind stopped them, or they could not move it
        self.recoveries_given_back = 0
        self._recovery_commanded = False  # the recovery under way has commanded motion
        self._recovery_open = False  # a recovery is under way (counted, not yet over)
        self._odom_stale = False
        self._stale_max_age_s = 0.0
        self.stale_odom_episodes = 0  # times /odom went stale (each logged once)

    def reset(self) -> None:
        """Forget history and recovery (new goal); where it last moved is kept."""
        self._history.clear()
        self._backup_until_ns = None
        self._retrace = None
        self._recovery_open = self._recovery_commanded = False
        self._held_since_ns = None
        self.recoveries = 0

    # ------------------------------------------------------------------------------ checks
    def _pedestrians(self, inp: SafetyInputs) -> tuple[np.ndarray, np.ndarray]:
        """The finite pedestrian centres (P, 2) and their radii (P,): the tracker's where it
        gives a finite one for each, else ``pedestrian_radius_m``."""
        default = self.cfg.pedestrian_radius_m
        if inp.pedestrians_xy is None:
            return np.zeros((0, 2)), np.zeros(0)
        p = np.asarray(inp.pedestrians_xy, dtype=np.float64).reshape(-1, 2)
        r = np.full(len(p), default)
        if inp.pedestrian_radii_m is not None:
            given = np.asarray(inp.pedestrian_radii_m, dtype=np.float64).reshape(-1)
            if len(given) == len(p):
                r = np.where(np.isfinite(given) & (given >= 0.0), given, default)
            else:
                log.warning(
                    "%d pedestrian radii for %d pedestrians: using %.2f m for each",
                    len(given),
                    len(p),
                    default,
                )
        ok = np.all(np.isfinite(p), axis=1)
        return p[ok], r[ok]

    def _grid_obstacles(self, inp: SafetyInputs) -> np.ndarray:
        """Lethal grid cells near the robot, as base_link points."""
        if inp.grid_cost is None:
            return np.zeros((0, 2))
        lethal_cost = self.cfg.lethal_cost
        return self._grid_cells(
            inp, inp.grid_cost, lambda w: np.isfinite(w) & (w >= lethal_cost), 0.0
        )

    def _unseen_behind(self, inp: SafetyInputs) -> bool:
        """Whether a never-observed cell lies in the band behind the footprint."""
        c = self.cfg
        if c.unseen_behind_m <= 0 or inp.grid_unseen is None or inp.grid_cost is None:
            return False
        if np.shape(inp.grid_unseen) != np.shape(inp.grid_cost):
            return True  # not this grid's: what is behind is not known
        pts = self._grid_cells(inp, inp.grid_unseen, lambda w: w, c.unseen_behind_m)
        if len(pts) == 0:
            return False
        rear = c.footprint_offset_x_m - 0.5 * c.footprint_length_m
        band = (pts[:, 0] < rear) & (pts[:, 0] >= rear - c.unseen_behind_m)
        band &= np.abs(pts[:, 1]) <= 0.5 * c.footprint_width_m + c.stop_margin_m
        return bool(np.any(band))

    def _grid_cells(
        self,
        inp: SafetyInputs,
        layer: np.ndarray,
        select: Callable[[np.ndarray], np.ndarray],
        extra_reach_m: float,
    ) -> np.ndarray:
        """Cells of ``layer`` (the grid of ``grid_cost``) near the robot where ``select`` of
        the window is True, as base_link points pulled half a cell towards the robot."""
        c = self.cfg
        if inp.pose is None or inp.grid_origin_xy_m is None:
            return np.zeros((0, 2))
        pose = np.asarray(inp.pose, dtype=np.float64)
        if not np.all(np.isfinite(pose)):
            return np.zeros((0, 2))
        res = float(inp.grid_resolution_m)
        reach = math.hypot(c.footprint_length_m, c.footprint_width_m) + c.stop_margin_m + res
        reach += extra_reach_m
        org = np.asarray(inp.grid_origin_xy_m, dtype=np.float64)
        ny, nx = np.shape(layer)
        lo = np.floor((pose[:2] - reach - org) / res).astype(int)
        hi = np.ceil((pose[:2] + reach - org) / res).astype(int)
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], nx), min(hi[1], ny)
        if x0 >= x1 or y0 >= y1:
            return np.zeros((0, 2))
        iy, ix = np.nonzero(select(np.asarray(layer)[y0:y1, x0:x1]))
        if len(ix) == 0:
            return np.zeros((0, 2))
        wx = org[0] + (ix + x0 + 0.5) * res - pose[0]
        wy = org[1] + (iy + y0 + 0.5) * res - pose[1]
        cs, sn = math.cos(pose[2]), math.sin(pose[2])
        # cell centres, pulled half a cell towards the robot so the cell's near edge counts
        bx = cs * wx + sn * wy
        by = -sn * wx + cs * wy
        pts = np.stack([bx, by], axis=1)
        norm = np.linalg.norm(pts, axis=1, keepdims=True)
        return pts - 0.5 * res * pts / np.maximum(norm, 1e-9)

    def _stuck(self, inp: SafetyInputs, cmd_v: float) -> bool:
        c = self.cfg
        if inp.pose is None or not np.all(np.isfinite(inp.pose)):
            self._history.clear()
            return False
        x, y, yaw = (float(a) for a in inp.pose)
        self._history.append((inp.stamp_ns, x, y, yaw, abs(cmd_v)))
        horizon_ns = int(c.stuck_time_s * 1e9)
        while self._history and inp.stamp_ns - self._history[0][0] > horizon_ns:
            self._history.popleft()
        if not self._history or inp.stamp_ns - self._history[0][0] < 0.95 * horizon_ns:
            return False
        if min(h[4] for h in self._history) < c.stuck_min_command_mps:
            return False
        _t0, x0, y0, yaw0, _ = self._history[0]
        moved = math.hypot(x - x0, y - y0)
        turned = abs(math.atan2(math.sin(yaw - yaw0), math.cos(yaw - yaw0)))
        return moved < c.stuck_distance_m and turned < c.stuck_yaw_rad

    # -------------------------------------------------------------------------------- step
    def _turn_brings_nothing_nearer(
        self, pts: np.ndarray, margin_m: np.ndarray, walker: np.ndarray, rate_radps: float
    ) -> bool:
        """Whether a turn on the spot at ``rate_radps`` may go on with ``pts`` (K, 2, inside
        the swept circle; ``margin_m`` each one's stop margin) about: never beside a walker,
        else ``turn_away_check_rad`` of it brings the footprint no nearer any of them than it
        is (none on its edge deeper in), nor any into its margin that is not already."""
        c = self.cfg
        if c.turn_away_check_rad is None or np.any(walker):
            return False
        fp = (c.footprint_length_m, c.footprint_width_m, c.footprint_offset_x_m)
        floor = np.minimum(turn_distances(pts, 0.0, *fp), margin_m) - 1e-3
        for k in (1, 2, 3):
            a = math.copysign(c.turn_away_check_rad * k / 3.0, rate_radps)
            if np.any(turn_distances(pts, a, *fp) < floor):
                return False
        return True

    def step(self, inp: SafetyInputs) -> SafetyOutput:
        """One control tick: the command to publish."""
        c = self.cfg
        dt = 1.0 / c.rate_hz
        if self._prev_ns is not None and inp.stamp_ns > self._prev_ns:
            dt = min((inp.stamp_ns - self._prev_ns) * 1e-9, 1.0)
        self._prev_ns = inp.stamp_ns
        reasons: list[str] = []
        raw = np.asarray(inp.command, dtype=np.float64).reshape(-1)
        if raw.size < 2 or not np.all(np.isfinite(raw[:2])):
            reasons.append("non-finite command")
        if inp.estop:
            reasons.append("e-stop")
        too_old = not (math.isfinite(inp.odom_age_s) and 0.0 <= inp.odom_age_s <= c.odom_timeout_s)
        stale_odom = too_old or inp.odom_late
        if stale_odom:
            reasons.append(
                f"stale odom ({inp.odom_age_s:.3f} s{', late' if inp.odom_late else ''})"
            )
            age = inp.odom_age_s if math.isfinite(inp.odom_age_s) else math.inf
            self._stale_max_age_s = max(self._stale_max_age_s, age) if self._odom_stale else age
            if not self._odom_stale:
                self.stale_odom_episodes += 1
                why = (
                    f"{inp.odom_age_s:.3f} s > {c.odom_timeout_s:.3f} s"
                    if too_old
                    else f"{inp.odom_age_s:.3f} s, late: none for this tick"
                )
                log.warning("stale odom (%s) at %.3f s: stopping", why, inp.stamp_ns / 1e9)
        elif self._odom_stale:
            log.info(
                "odom fresh again at %.3f s (oldest age seen %.3f s)",
                inp.stamp_ns / 1e9,
                self._stale_max_age_s,
            )
        self._odom_stale = stale_odom
        if not (math.isfinite(inp.map_age_s) and 0.0 <= inp.map_age_s <= c.map_timeout_s):
            reasons.append(f"stale map ({inp.map_age_s:.3f} s)")
        live = _finite_points(inp.obstacles_xy)
        cells = self._grid_obstacles(inp)
        if self._retrace is not None and len(cells):
            cells = cells[~self._under_retraced(cells, inp.pose)]
        obstacles = np.vstack([live, cells])
        peds, radii = self._pedestrians(inp)
        fp = (c.footprint_length_m, c.footprint_width_m, c.footprint_offset_x_m)
        d_obs = footprint_distance(obstacles, *fp) if len(obstacles) else np.zeros(0)
        # to the body's edge: inside the footprint (<= 0) once the body overlaps it
        d_ped = footprint_distance(peds, *fp) - radii if len(peds) else np.zeros(0)
        min_obs = float(np.min(d_obs)) if len(d_obs) else math.inf
        min_ped = float(np.min(d_ped)) if len(d_ped) else math.inf
        both = np.concatenate([d_obs, d_ped])
        pts = np.vstack([obstacles, peds])
        # A map cell inside the footprint is under the robot: what it stands on, or what was
        # mapped there and is not (a walker's traces beside the robot, which the LiDAR cannot
        # see again from so close). One wholly inside cannot be driven or turned into, and
        # holds nothing; one on the footprint's edge (it may be a thing the robot touches)
        # holds the robot like a cell in the margin band (no motion towards it, no rotation),
        # so the robot can still back away from it and the held timeout makes that a
        # recovery. A stop for either, as for a live point or a walker inside the footprint,
        # held the robot for good.
        mapped = np.zeros(len(both), bool)
        mapped[len(live) : len(d_obs)] = True
        inside = both <= 0.0
        if np.any(inside & ~mapped):
            reasons.append("obstacle inside footprint")
        if reasons:
            return self._emit_stop(reasons, min_obs, min_ped)
        under = inside & mapped
        if np.any(under):
            reasons.append("map cells under footprint")
            depth = np.minimum(
                0.5 * c.footprint_length_m - np.abs(pts[:, 0] - c.footprint_offset_x_m),
                0.5 * c.footprint_width_m - np.abs(pts[:, 1]),
            )
            # wholly inside (at least a cell in): ignored; on the edge it stays, at distance 0
            both = np.where(under & (depth >= float(inp.grid_resolution_m)), np.inf, both)
        # what holds the robot: the margin band, and map cells on the footprint's edge
        margin = np.r_[
            np.full(len(d_obs), c.stop_margin_m), np.full(len(d_ped), c.pedestrian_margin_m)
        ]
        if self._retrace is not None:
            # the way back lies under its own footprints, which no cell left here touches:
            # one holds it only where the footprint, off its way by a tracking error, does
            margin[len(live) : len(d_obs)] = 0.0
        band = both <= margin
        ahead_all = pts[:, 0] >= c.footprint_offset_x_m
        is_ped = np.r_[np.zeros(len(d_obs), bool), np.ones(len(d_ped), bool)]

        cmd = np.array([float(raw[0]), float(raw[1])])
        state = SafetyState.OK
        replan = False
        # held back by this layer (something ahead within the stop margin) is not stuck: a
        # robot waiting behind a pedestrian must not back up and give the goal up
        waited = False
        held = bool(np.any(band & ahead_all))
        if not held:
            self._held_since_ns = None
        elif self._held_since_ns is None:
            self._held_since_ns = inp.stamp_ns
        elif (inp.stamp_ns - self._held_since_ns) / 1e9 >= c.held_timeout_s:
            held = False  # waited long enough: what holds it back does not move
            # asked on all the same, it is stuck however slowly it is asked: the command test
            # wants stuck_min_command_mps throughout its window, and the demo's robot, held
            # 35 s beside a walker's traces, never met it
            waited = cmd[0] > 0.0
        # recovery in progress: back up while the space behind is clear
        retracing = False
        if self._backup_until_ns is not None:
            if inp.stamp_ns < self._backup_until_ns:
                cmd = np.array([c.backup_speed_mps, 0.0])
                state = SafetyState.RECOVERING
                reasons.append("recovery: backing up")
            else:
                self._end_recovery()
                self._history.clear()
                replan = True
                reasons.append("recovery: replan")
        elif self._retrace is not None:
            step = self._retrace_command(inp.pose, inp.stamp_ns)
            if step is None:
                # a retrace with nowhere to go is given back (``_end_recovery``)
                self._end_recovery(given_back=not self._recovery_commanded)
                self._history.clear()
                replan = True
                reasons.append("recovery: replan")
            else:
                cmd = step
                retracing = True
                state = SafetyState.RECOVERING
                reasons.append("recovery: retracing")
        elif (
            self._stuck(inp, 0.0 if (held and cmd[0] > 0) else float(cmd[0]))
            or inp.motion_blocked_s >= c.stuck_time_s
            or inp.wedged_s >= c.wedged_timeout_s
            or waited
        ):
            self._history.clear()
            self._held_since_ns = None  # a hold after the back-up is timed anew
            if self.recoveries >= c.max_recoveries:
                out = self._emit_stop(["stuck: recoveries exhausted"], min_obs, min_ped)
                out.state = SafetyState.FAILED
                return out
            self.recoveries += 1
            self._prev = np.zeros(2)  # not moving: the back-up starts from standstill
            self._recovery_open, self._recovery_commanded = True, False
            state = SafetyState.RECOVERING
            if self._unseen_behind(inp) and self._start_retrace(inp.pose, inp.stamp_ns):
                # from the next tick, with the cells it goes back over known
                cmd = np.zeros(2)
                reasons.append(f"stuck: recovery {self.recoveries} (retracing)")
            else:
                self._trace.clear()  # the back-up is a way back of its own
                self._backup_until_ns = inp.stamp_ns + int(c.backup_time_s * 1e9)
                cmd = np.array([c.backup_speed_mps, 0.0])
                reasons.append(f"stuck: recovery {self.recoveries}")

        # obstacles in the margin band: nothing towards them, no rotation
        immediate = no_turn = False
        if np.any(band):
            ahead = ahead_all[band]
            if cmd[0] > 0 and np.any(ahead):
                cmd[0] = 0.0
                reasons.append("obstacle ahead within margin")
                if retracing:
                    self._end_recovery()
                    replan = True
            if cmd[0] < 0 and np.any(~ahead):
                cmd[0] = 0.0
                reasons.append("obstacle behind within margin")
                if state == SafetyState.RECOVERING:
                    # a walker behind stops the back-up: the robot waits among people, which
                    # is no failed recovery. Counted, corridor_crowd's robot, facing a wall
                    # with the crowd round it, gave its goal up ("recoveries exhausted") 57 s
                    # in; the corridor cleared later.
                    self._end_recovery(given_back=bool(np.any(~ahead & is_ped[band])))
                    replan = True
            # (a walker by its centre: the walkers of a crowd keep to about the swept circle,
            # and by their bodies' edge they held every turn in campus_dense)
            swept = np.linalg.norm(pts, axis=1) <= self._swept_radius_m + c.rotation_clearance_m
            swept &= np.isfinite(both)  # not the map cells wholly under the robot (ignored)
            if (
                cmd[1] != 0.0
                and np.any(band & swept)
                and not self._turn_brings_nothing_nearer(
                    pts[swept], margin[swept], is_ped[swept], float(cmd[1])
                )
            ):
                cmd[1] = 0.0
                no_turn = True
                reasons.append("no rotation near obstacle")
                if retracing:  # it cannot go back the way it came
                    self._end_recovery()
                    replan = True
            immediate = cmd[0] == 0.0
            if state == SafetyState.OK:
                state = SafetyState.STOP if cmd[0] == 0.0 else SafetyState.SLOW

        # never backwards onto ground no sensor has seen (a retrace goes back over the ground
        # it stood on)
        if cmd[0] < 0 and not retracing and self._unseen_behind(inp):
            cmd[0] = 0.0
            reasons.append("unseen ground behind")
            immediate = True
            if state == SafetyState.RECOVERING:
                # a back-up refused before it moved is given back (``_end_recovery``)
                self._end_recovery(given_back=not self._recovery_commanded)
                replan = True
            elif state == SafetyState.OK:
                state = SafetyState.STOP if cmd[1] == 0.0 else SafetyState.SLOW

        # slow down near pedestrians
        if math.isfinite(min_ped) and min_ped < c.slow_distance_m:
            span = max(c.slow_distance_m - c.near_distance_m, 1e-6)
            frac = min(max((min_ped - c.near_distance_m) / span, 0.0), 1.0)
            cap = c.slow_speed_mps + frac * (c.max_speed_mps - c.slow_speed_mps)
            if abs(cmd[0]) > cap:
                cmd[0] = math.copysign(cap, cmd[0])
                reasons.append(f"pedestrian at {min_ped:.2f} m: speed cap {cap:.2f} m/s")
                if state == SafetyState.OK:
                    state = SafetyState.SLOW

        # a stop for an obstacle in the margin acts at once, like the emergency stops; what it
        # leaves (a turn away from it) keeps the acceleration limits
        out_cmd = clamp_command(cmd, c, self._prev, dt)
        if immediate:
            out_cmd[0] = 0.0
        if no_turn:
            out_cmd[1] = 0.0
        self._prev = out_cmd
        if state == SafetyState.RECOVERING and np.any(np.abs(out_cmd) > STILL_COMMAND):
            self._recovery_commanded = True
        self._note_motion(inp.pose, state)
        return SafetyOutput(out_cmd, state, reasons, replan, min_obs, min_ped)

    def _end_recovery(self, given_back: bool = False) -> None:
        """The recovery under way ends: its back-up or retrace stops (the caller asks for a
        replan). One ``given_back`` is not counted against ``max_recoveries``: a walker behind
        stopped it, or the unseen ground kept it from commanding any motion (its back-up
        refused at once, a retrace with nowhere to go): such a wedge holds until the map
        changes (the ground seen, a walker's traces cleared) or the goal times out, as it did
        before the wedge timeout made it a recovery. Counted, campus_dense's robot, beside
        walkers' traces with unseen ground behind, spent its three in 30 s and failed a goal
        it had always reached. One that a mapped obstacle refused, or that commanded motion
        the robot did not make, counts: it is stuck."""
        self._backup_until_ns = None
        self._retrace = None
        if given_back and self._recovery_open and self.recoveries:
            self.recoveries -= 1
            self.recoveries_given_back += 1
        self._recovery_open = False

    # ---------------------------------------------------------------------------- retrace
    def _note_motion(self, pose: np.ndarray | None, state: str) -> None:
        """Keep the poses it moved through on its own (not recovering), a pose each tick it
        moved, up to ``retrace_max_s`` of ticks: where it was, not what it was asked."""
        c = self.cfg
        if c.retrace_max_s is None or state == SafetyState.RECOVERING or pose is None:
            return
        p = np.asarray(pose, dtype=np.float64).reshape(-1)[:3]
        if p.size < 3 or not np.all(np.isfinite(p)):
            return
        if self._trace:
            last = self._trace[-1]
            moved = float(np.hypot(*(p[:2] - last[:2])))
            turned = abs(math.remainder(float(p[2] - last[2]), math.tau))
            if moved > 0.3:
                self._trace.clear()  # a jump in the pose: the way back is not known
            elif moved < 1e-3 and turned < 1e-3:
                return
        self._trace.append(p.copy())
        while len(self._trace) > round(c.retrace_max_s * c.rate_hz):
            self._trace.popleft()

    def _start_retrace(self, pose: np.ndarray | None, stamp_ns: int) -> bool:
        """Take the poses it last moved through, newest first and up to ``retrace_max_m`` of
        travel, as the way back (False: no way back known)."""
        c = self.cfg
        if c.retrace_max_s is None or not self._trace or pose is None:
            return False
        here = np.asarray(pose, dtype=np.float64).reshape(-1)[:3]
        if not np.all(np.isfinite(here)):
            return False
        poses = [here]
        travel = 0.0
        for back in reversed(self._trace):
            if travel >= c.retrace_max_m:
                break
            travel += float(np.hypot(*(back[:2] - poses[-1][:2])))
            poses.append(back)
        self._trace.clear()
        self._retrace = np.array(poses)
        self._retrace_at = 0
        self._retrace_until_ns = stamp_ns + int(3.0 * c.retrace_max_s * 1e9)
        self.retraces += 1
        return True

    def _retrace_command(self, pose: np.ndarray | None, stamp_ns: int) -> np.ndarray | None:
        """The command that takes it on back along the retrace (None: back, or given up).

        It steers for the pose some 0.15 m on along the way back (a radian of turn counting
        as 0.3 m), turning on the spot where that pose is a turn away, at most the reversing
        speed either way."""
        c = self.cfg
        way = self._retrace
        if way is None or pose is None or stamp_ns > self._retrace_until_ns:
            return None
        p = np.asarray(pose, dtype=np.float64).reshape(-1)[:3]
        if not np.all(np.isfinite(p)):
            return None
        cs, sn = math.cos(p[2]), math.sin(p[2])

        def offset(q: np.ndarray) -> tuple[float, float, float]:
            d = q[:2] - p[:2]
            turn = math.remainder(float(q[2] - p[2]), math.tau)
            return cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], turn

        def near(q: np.ndarray) -> bool:
            dx, dy, turn = offset(q)
            return math.hypot(dx, dy) < 0.04 and abs(turn) < 0.08

        last = len(way) - 1
        while self._retrace_at < last and near(way[self._retrace_at + 1]):
            self._retrace_at += 1
        if self._retrace_at >= last or near(way[last]):
            return None

        def turn_only(k: int) -> bool:  # the step from pose k to k + 1 turns on the spot
            d = way[k + 1] - way[k]
            return (
                math.hypot(d[0], d[1]) < 0.01 and abs(math.remainder(float(d[2]), math.tau)) > 0.01
            )

        # steps of one kind only: a turn on the spot is undone where it was made
        j, run = self._retrace_at, 0.0
        kind = turn_only(j)
        while j < last and run < 0.15 and turn_only(j) == kind:
            d = way[j + 1] - way[j]
            run += math.hypot(d[0], d[1]) + 0.3 * abs(math.remainder(float(d[2]), math.tau))
            j += 1
        dx, dy, turn = offset(way[j])
        w = float(np.clip(2.0 * turn, -1.0, 1.0))
        if math.hypot(dx, dy) < 0.05 and abs(turn) > 0.1:
            return np.array([0.0, w])  # a turn on the spot, undone
        speed = -c.min_speed_mps
        return np.array([float(np.clip(2.0 * dx, -speed, speed)), w])

    def _under_retraced(self, pts: np.ndarray, pose: np.ndarray | None) -> np.ndarray:
        """Which base_link points (K, 2) lie under the footprint at a pose the retrace goes
        back through (ground the robot stood on a moment ago)."""
        c = self.cfg
        inside = np.zeros(len(pts), bool)
        if pose is None or self._retrace is None:
            return inside
        x, y, yaw = (float(a) for a in np.asarray(pose, dtype=np.float64).reshape(-1)[:3])
        cs, sn = math.cos(yaw), math.sin(yaw)
        world = np.c_[x + cs * pts[:, 0] - sn * pts[:, 1], y + sn * pts[:, 0] + cs * pts[:, 1]]
        for px, py, pyaw in self._retrace:
            d = world - (px, py)
            ca, sa = math.cos(pyaw), math.sin(pyaw)
            lx, ly = ca * d[:, 0] + sa * d[:, 1], -sa * d[:, 0] + ca * d[:, 1]
            inside |= (np.abs(lx - c.footprint_offset_x_m) <= 0.5 * c.footprint_length_m) & (
                np.abs(ly) <= 0.5 * c.footprint_width_m
            )
        return inside

    def _emit_stop(self, reasons: list[str], min_obs: float, min_ped: float) -> SafetyOutput:
        self._prev = np.zeros(2)
        self._history.clear()
        self._backup_until_ns = None
        self._retrace = None
        log.debug("safety stop: %s", "; ".join(reasons))
        return SafetyOutput(np.zeros(2), SafetyState.STOP, reasons, False, min_obs, min_ped)
