"""The planner process: text goals, global path, MPC and the safety layer.

Consumes ``/odom`` (map -> base_link pose and twist), ``/map/traversability`` (GridMap with the
cost and signed-distance layers), ``/map/objects``, ``/map/agents`` and ``/safety/estop``; serves
``/goal/text`` (``curbside go``). Produces ``/cmd_vel`` on every control tick (also when idle:
in lockstep the simulator waits for it), ``/plan/global``, ``/plan/local`` (the MPC prediction)
and ``/goal/status``.

Why it is shaped this way: goal resolution, planning, control and safety are pure cores in
``planning/``; this node only turns messages into their inputs, keeps the goal's state machine,
and makes sure that whatever happens (stale inputs, solver failure, a bad message) the command
it publishes is one the safety layer let through.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import math
import re
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pydantic import Field, model_validator

from planning.agents import near_tracks
from planning.encoder_loader import BackgroundEncoder, EncoderNotReadyError
from planning.global_planner import (
    GlobalPlanner,
    PlannerConfig,
    PlanResult,
    Replanner,
    cell_centre,
    cell_of,
    fill_blind_zone,
    keep_right,
    layer_at,
    mark_unknown_steps,
    walker_discs,
    without_walkers,
)
from planning.goal_state import SavedGoal, load_goal, save_goal
from planning.goals import (
    GoalAccepted,
    GoalCommand,
    GoalConfig,
    GoalRefused,
    GoalResolver,
    Intent,
    TargetPhrase,
    arrived_in_front,
    parse_command,
    standoff_distance,
    standoff_pose,
    standoff_search,
    view_odds_admit,
)
from planning.messages import agents_from_msg, grid_from_msg, objects_from_msg
from planning.mpc import TURNING, MpcConfig, MpcController
from planning.odom_gate import OdomGate, OdomGateConfig
from planning.safety import (
    STILL_COMMAND,
    SafetyConfig,
    SafetyInputs,
    SafetyMonitor,
    SafetyState,
)
from planning.traversability import (
    TraversabilityConfig,
    clearance_distance,
    standing_obstacles,
)
from stack import msgs
from stack.bus import BusConfig, PublisherWatch
from stack.config import Section
from stack.node import WARN, Node, exit_process, node_main

GoalStatus = msgs.msg_class("curbside_msgs/msg/GoalStatus")
#: the mapper's signed-distance clipping, for a signed distance made again after a blind fill
BLIND_ZONE_SD_CLIP_M = TraversabilityConfig().max_distance_m
BLIND_ZONE_SD_INSIDE_CLIP_M = TraversabilityConfig().inside_distance_clip_m
#: A goal going on among walkers chooses its way again on coming this near its point.
AMONG_WALKERS_REACHED_M = 0.5
TextGoalResponse = msgs.msg_class("curbside_msgs/srv/TextGoal_Response")
#: control conditions that change faster than this are logged at debug level (``_tell``)
TELL_MIN_INTERVAL_S = 1.0
# A look's heading is reached within this (a control tick turns 0.025 rad at 0.5 rad/s).
LOOK_YAW_TOLERANCE_RAD = 0.05
#: Glimpsed objects this close together are one place to look at (``_glance``).
GLANCE_SAME_M = 0.5
#: The robot's trail, for "go back to the ...": a point each time it has moved this far, at
#: most TRAIL_MAX_POINTS (the oldest half is thinned out when full).
TRAIL_STEP_M = 0.5
TRAIL_MAX_POINTS = 20000
#: the reached goals' objects kept for "go back to the ..." (the oldest go first when full)
VISITED_MAX = 256


#: A search ahead (``PlannerNodeConfig.ordinal_search_m``) goes along the heading within 90 deg
#: of the robot's along which the most of the grid is observed, less this much per radian turned.
SEARCH_TURN_COST_M_PER_RAD = 1.0
SEARCH_FAN_RAD = math.pi / 2
SEARCH_FAN_STEP_RAD = math.radians(5.0)
#: ... and is chosen again on newer maps, when another scores SEARCH_REAIM_GAIN_M more than the
#: one it has, until the robot has gone SEARCH_REAIM_M along it
SEARCH_REAIM_M = 1.0
SEARCH_REAIM_GAIN_M = 1.0


def search_scores(
    seen: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    xy: np.ndarray,
    yaw: float,
    reach_m: float,
    offsets_rad: np.ndarray,
) -> np.ndarray:
    """For each heading ``yaw + offsets_rad``: how much of the ``seen`` cells ([iy, ix]) lies
    along it from ``xy`` within ``reach_m`` (m), less ``SEARCH_TURN_COST_M_PER_RAD`` per
    radian of its offset. Off the grid counts as not seen."""
    ny, nx = seen.shape
    offs = np.asarray(offsets_rad, np.float64).reshape(-1)
    step = 0.5 * resolution_m
    ranges = np.arange(step, reach_m + 1e-9, step)
    ang = yaw + offs
    px = xy[0] + np.cos(ang)[:, None] * ranges[None, :]
    py = xy[1] + np.sin(ang)[:, None] * ranges[None, :]
    ix = np.floor((px - origin_xy_m[0]) / resolution_m).astype(int)
    iy = np.floor((py - origin_xy_m[1]) / resolution_m).astype(int)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    hit = np.zeros(ix.shape, bool)
    hit[inside] = seen[iy[inside], ix[inside]]
    offs_wrapped = np.abs(np.remainder(offs + math.pi, 2.0 * math.pi) - math.pi)
    return step * hit.sum(axis=1) - SEARCH_TURN_COST_M_PER_RAD * offs_wrapped


def search_heading(
    seen: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    xy: np.ndarray,
    yaw: float,
    reach_m: float,
) -> float:
    """The heading a search ahead from ``xy`` takes: of those within ``SEARCH_FAN_RAD`` of
    ``yaw``, the one with the best ``search_scores``: along which the sensors have seen the
    most of the ground (``seen``: the grid's observed cells, walkers and walls included).

    Along a corridor the LiDAR sees far, past the walkers in it; into its wall it sees the
    floor up to it and no farther. A robot whose last goal ended facing a door on a
    corridor's wall thus searches along the corridor: corridor_crowd's robot faced 55 deg off
    the corridor's axis after it turned to look for its first door, and held there facing
    the wall until the search failed. Counted as passable ground only, the corridor boxed in
    by its crowd (walkers mapped as obstacles, the floor behind them unseen) was no better
    than the way into the wall, and the search kept the heading it was given in two runs.
    The blind zone's fill, which runs on past a corridor's wall, is not observed.
    """
    n = round(SEARCH_FAN_RAD / SEARCH_FAN_STEP_RAD)
    offs = np.arange(-n, n + 1) * SEARCH_FAN_STEP_RAD
    score = search_scores(seen, resolution_m, origin_xy_m, xy, yaw, reach_m, offs)
    return float(math.remainder(yaw + float(offs[int(np.argmax(score))]), 2.0 * math.pi))


#: ... and then turned onto the line of the straight structure (a wall, a curb) seen within
#: SEARCH_SNAP_REACH_M of the robot whose line runs within SEARCH_SNAP_RAD of it, where at
#: least SEARCH_SNAP_MIN_LINE_M of cells lie on one line
SEARCH_SNAP_RAD = math.radians(45.0)
SEARCH_SNAP_STEP_RAD = math.radians(0.5)
SEARCH_SNAP_REACH_M = 4.0
SEARCH_SNAP_MIN_LINE_M = 2.0


def passage_heading(
    structure: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    xy: np.ndarray,
    heading: float,
    reach_m: float = SEARCH_SNAP_REACH_M,
    max_turn_rad: float = SEARCH_SNAP_RAD,
    min_line_m: float = SEARCH_SNAP_MIN_LINE_M,
) -> float:
    """``heading`` turned onto the line of the straightest structure beside the way.

    ``structure`` ([iy, ix] bool): the observed untraversable cells. Of the directions within
    ``max_turn_rad`` of ``heading``, the one along which the most of those cells within
    ``reach_m`` of ``xy`` line up (in one ``resolution_m`` band across it, a line of cells
    at least ``min_line_m`` long): a corridor's or a sidewalk's way runs along its walls or
    its curbs. ``heading`` itself when no such line is seen (open ground, a crowd's blobs),
    or when the best lies at the edge of that range (the line itself lies beyond it: its
    cells still line up best the nearer the direction comes to it).

    A search's way is chosen in steps of 5 deg from the way the robot faces, and its end lies
    12 m along it: in corridor_crowd's 1.8 m corridor a way 5-10 deg off the axis ended 1-2 m
    beyond a wall (y 1.0-2.1 m, the walls at 0.9 m), and the path to it left the corridor
    through the unseen stretch of a wall, or turned the robot to the wall 1 m in. Turned
    within 20 deg only, a way 26 deg off was turned to 6 deg (the edge of that range) and
    re-aimed in steps of a degree as the robot went on, its end 1.4 m beyond the wall again.
    """
    iy, ix = np.nonzero(np.asarray(structure, bool))
    if iy.size == 0:
        return heading
    res = float(resolution_m)
    pts = cell_centre(np.column_stack([ix, iy]), res, np.asarray(origin_xy_m, float))
    pts -= np.asarray(xy, float)[:2]
    pts = pts[np.einsum("ij,ij->i", pts, pts) <= reach_m * reach_m]
    if len(pts) * res < min_line_m:
        return heading
    n = round(max_turn_rad / SEARCH_SNAP_STEP_RAD)
    offs = np.arange(-n, n + 1) * SEARCH_SNAP_STEP_RAD
    ang = heading + offs
    # each cell's offset across each direction, in bands one cell wide
    across = pts[:, 1:2] * np.cos(ang)[None, :] - pts[:, 0:1] * np.sin(ang)[None, :]
    band = np.floor(across / res).astype(np.int64)
    band -= band.min()
    width = int(band.max()) + 1
    flat = band + np.arange(len(ang))[None, :] * width
    counts = np.bincount(flat.ravel(), minlength=len(ang) * width).reshape(len(ang), width)
    peak = counts.max(axis=1)
    tied = np.flatnonzero(peak == peak.max())
    best = int(tied[np.argmin(np.abs(offs[tied]))])  # of equal lines, the least turn
    if peak[best] * res < min_line_m or peak[0] == peak[best] or peak[-1] == peak[best]:
        return heading
    return float(math.remainder(float(ang[best]), 2.0 * math.pi))


#: a search's way is turned by up to this, in steps of SEARCH_SNAP_STEP_RAD, to end in the open
SEARCH_END_TURN_RAD = math.radians(15.0)


def heading_ending_in_the_open(
    from_xy: np.ndarray,
    heading_rad: float,
    reach_m: float,
    signed_distance_m: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    clearance_m: float,
    max_turn_rad: float = SEARCH_END_TURN_RAD,
) -> float:
    """``heading_rad``, or the heading nearest it within ``max_turn_rad`` whose end
    ``reach_m`` on from ``from_xy`` keeps ``clearance_m`` of signed distance (an unknown
    distance counts: unseen ground, which the global planner may cross) when its own end lies
    inside that margin on the grid; itself when none does. A way a few degrees off a
    corridor's axis ends beyond its wall 12 m on: corridor_crowd's search, re-aimed along 5
    deg, ended at y 0.99 m (the walls at 0.9 m), in the wall's margin, and no path led there
    for the rest of the goal. Pure."""
    n = round(max_turn_rad / SEARCH_SNAP_STEP_RAD)
    k = np.arange(1, n + 1)
    offs = np.concatenate([[0.0], np.ravel(np.column_stack([k, -k]))]) * SEARCH_SNAP_STEP_RAD
    ang = heading_rad + offs
    ends = np.asarray(from_xy, dtype=np.float64)[:2] + reach_m * np.column_stack(
        [np.cos(ang), np.sin(ang)]
    )
    d = layer_at(ends, signed_distance_m, float(resolution_m), origin_xy_m, np.nan)
    ok = np.flatnonzero(~np.isfinite(d) | (d >= clearance_m))
    if not ok.size or ok[0] == 0:
        return float(heading_rad)
    return float(math.remainder(float(ang[ok[0]]), 2.0 * math.pi))


def look_headings(yaw0: float, angle_rad: float, sweep: bool) -> list[float]:
    """The headings a look from ``yaw0`` turns through, in order.

    ``sweep``: ``angle_rad`` to the left and to the right of ``yaw0`` and back to it; else
    ``angle_rad`` round to the left (a full turn ends at ``yaw0``). Each step is at most a
    third of a turn, so that each has one way round.
    """

    def steps(a: float, b: float) -> list[float]:
        n = max(1, math.ceil(abs(b - a) / (2.0 * math.pi / 3.0) - 1e-9))
        return [a + (b - a) * k / n for k in range(1, n + 1)]

    if sweep:
        out = steps(0.0, angle_rad) + steps(angle_rad, -angle_rad) + steps(-angle_rad, 0.0)
    else:
        out = steps(0.0, angle_rad)
    return [math.remainder(yaw0 + y, 2.0 * math.pi) for y in out]


def _evidence(obj: Any) -> str:
    """How well an object was seen, for the log: detections over the views that had it."""
    views = int(getattr(obj, "n_views", 0))
    n = int(getattr(obj, "n_observations", 0))
    return f"seen {n} times" + (f" in {views} views" if views else "")


class PlannerNodeConfig(Section):
    rate_hz: float = Field(20.0, gt=0)
    goal_tolerance_m: float = Field(0.35, gt=0)
    # An object goal is also reached within this distance of its (checked) standoff pose when
    # the robot is inside the object's standoff band (``goals.arrived_in_front``): a robot held
    # 0.37 m from its pose, 0.9 m in front of a lamp post, waited out the goal's time otherwise.
    arrive_near_pose_m: float = Field(0.7, ge=0)
    no_path_timeout_s: float = Field(10.0, gt=0)
    # A goal whose standoff band the map shows blocked or cut off (a pedestrian standing in
    # front of the door, a noisy patch of map) is approached as far as the map allows; there
    # the robot holds while the pose is chosen again at each refresh, and the goal fails only
    # after this long with no reachable pose (a standing crowd can take a minute to clear).
    blocked_goal_timeout_s: float = Field(30.0, gt=0)
    # While it holds, the robot turns in place to look: to face the pose, then sweeping this far
    # to either side of it once every ``hold_look_period_s``, at most ``hold_look_yaw_rate_radps``
    # (0 deg: it holds still). What blocks it is often what a walker's feet left on the ground
    # (``MapperConfig.depth_clear_seen_ground``): the depth camera clears those only where it
    # looks, and a robot that held facing elsewhere saw them for its whole 30 s.
    hold_look_sweep_deg: float = Field(40.0, ge=0, le=180)
    hold_look_period_s: float = Field(8.0, gt=0)
    hold_look_yaw_rate_radps: float = Field(0.5, gt=0)
    # A turn on the spot to the path (``MpcConfig.turn_in_place_above_deg``) that the safety
    # layer holds this long (no rotation beside an obstacle: a robot that has just reached a
    # lamp post, its next goal behind it) ends: until the goal ends or the robot recovers, the
    # MPC drives the path as it solves it (backing along it where it must).
    turn_held_timeout_s: float = Field(2.0, gt=0)
    # A go-to refused because the object map holds nothing of a kind the perception can see
    # ("go to the white door" with no white door mapped yet) turns the robot in place this
    # many full turns at ``hold_look_yaw_rate_radps`` (when no goal is under way), so that
    # the camera sees round it and the same command can succeed when given again. The
    # refusal says so. 0: it stays still. A stop, cancel or new goal ends the turn.
    refused_look_turns: float = Field(1.0, ge=0, le=3)
    # A go-to refused for too few such objects known ahead ("the second door" with one door
    # known ahead) sweeps this far left and right of where the robot faces instead, and ends
    # facing there: the objects counted are ahead. A full turn, cut short, left
    # corridor_crowd's robot facing back down the corridor, where no second door lay ahead.
    # A wider sweep there shows the walls close by, where patches read as doors. 0: it stays
    # facing ahead.
    refused_look_ahead_deg: float = Field(30.0, ge=0, le=120)
    # A look ends when the robot has turned through it (the safety layer slows a turn beside
    # walkers), or after this many times its time at ``hold_look_yaw_rate_radps``.
    refused_look_time_factor: float = Field(3.0, ge=1)
    # The same command refused again within this long after its turn ended does not turn the
    # robot again: one turn has shown all round, and a robot turning on and on while a user
    # repeats the command faces where it was going a fraction of the time (corridor_crowd's
    # second door, 9.5 m ahead, can only be seen looking along the corridor).
    refused_look_again_s: float = Field(60.0, ge=0)
    # Refused again once it has looked round, for objects of the kind asked for that the map
    # holds only in part (``GoalRefused.glimpsed_m``: too narrow, or seen too few times), the
    # robot turns to face the nearest such one within ``glance_range_m`` that it has not yet
    # faced for this command, and holds that heading ``glance_hold_s`` (detections come at
    # 2 Hz), at most ``glance_max`` per command. narrow_sidewalks' white double door, 8 m
    # off at the left edge of the first frame, was mapped as a 0.1 m strip at its edge (seen
    # twice); the robot, facing ahead after its look round, was refused for 80 s. None: off.
    glance_range_m: float | None = Field(12.0, gt=0)
    glance_hold_s: float = Field(3.0, ge=0)
    glance_max: int = Field(3, ge=1)
    # Refused the first time with such an object glimpsed within this of the way the robot
    # faces (and ``glance_range_m``), the robot holds facing it (a glance, counted in
    # ``glance_max``) before it looks round: turning away at once left the detections it
    # had of it at that. high_curbs_goal's safety barrier 7 m ahead was seen twice when
    # the goal was given; during the look round it left the map, and the robot took a
    # "safety barrier" read on the perimeter wall 16 m behind it. The camera sees some
    # 37 deg either side. None: it looks round first.
    glance_first_deg: float | None = Field(40.0, gt=0, le=180)
    # A robot still standing within this of where its last goal ended faces that goal's
    # object, which says nothing of the way on: a go-to given there ranks its matches as
    # from the heading that goal was given in (``GoalConfig.behind_distance_factor``; the
    # plain distance when it had none). After narrow_sidewalks' white door, "go to the tree"
    # took the tree "ahead" of the door, 10.3 m off beyond the building, over the one 6.6 m
    # off along the walk; by the plain distance, the one beyond the building's side (8.63 m
    # to its mapped edge) over the one ahead along the walk as the goals were given (8.72 m).
    # The same holds where the robot turned to look (round, or at an object glimpsed) for a
    # command it refused, until it leaves the place: the heading it had before the look
    # counts (narrow_sidewalks' white door was given facing along the walk, and taken once
    # the robot had turned 38 deg to look at it). None: off.
    arrived_here_m: float | None = Field(0.5, gt=0)
    # A go-to counted ahead ("the second door", "the next bench") for which the object map
    # holds too few such objects ahead is taken as a search: the robot drives up to this far
    # ahead (``search_heading``: along the way within 90 deg of where it faces along which its
    # sensors have seen the most, so along a corridor, not into its wall), counting again
    # from where it was asked at each goal refresh, and heads for the object once it is
    # counted; it fails, with what it found, when it gets that far (or as far as the map lets
    # it) without. Nothing is guessed:
    # the goal's object is always one the map holds and the phrase counts. corridor_crowd's
    # brown door, 9.5 m ahead on the side wall through a crowd of 40, spans a few pixels from
    # the start and was refused in six of seven runs. None: refuse, and look ahead instead
    # (``refused_look_ahead_deg``).
    ordinal_search_m: float | None = Field(12.0, gt=0)
    goal_timeout_s: float = Field(300.0, gt=0)
    # In a passage narrower than ``keep_right_below_width_m``, with a walker within
    # ``keep_right_walkers_within_m``, the MPC tracks the path moved up to this far to its
    # right (``global_planner.keep_right``), keeping ``keep_right_clearance_m`` of signed
    # distance, and back onto it over the last ``keep_right_taper_m`` before the goal. People
    # walking the other way pass on the side left to them, keeping to their own right. On the
    # axis of corridor_crowd's 1.8 m corridor the robot left no walker room to pass it (the
    # crowd keeps 0.85 m from its centre; a walker's centre can be 0.65 m off the axis at
    # most): they piled up round it, and the grid mapped them as obstacles all round. The
    # crowd model alone (``bench/crowd_lane.py``) lets a robot through only some 0.3 m right of
    # the axis: the offset reaches (1 m) past wherever the global path lies, and the clearance
    # (0.5 m, of the signed distance with the walls' relief: ``standing_margin_m``) is what
    # decides how far right the robot goes. None: the robot tracks the path itself.
    keep_right_m: float | None = Field(1.0, gt=0)
    keep_right_below_width_m: float = Field(2.6, gt=0)
    keep_right_clearance_m: float = Field(0.5, ge=0)
    keep_right_walkers_within_m: float = Field(6.0, gt=0)
    keep_right_taper_m: float = Field(1.5, ge=0)
    # ... led into from where the robot is over this much of the path ahead of it
    # (``keep_right``'s ``ramp_in_m``); 0: the lane from the path's first point on.
    keep_right_ramp_in_m: float = Field(2.0, ge=0)
    # ... only where what is to the right stands at least this high (a wall, not a curb or a
    # lawn's edge: the curb's clearance is not given up to make room). In campus_crowd the
    # robot, kept right beside a curb as it came to the lamp post there, stood 0.17 m from
    # the curb for 8 s (the least of all runs before: 0.19 m). 0: any obstacle.
    keep_right_wall_height_m: float = Field(0.3, ge=0)
    # A hold that the tracked walkers cause (with the ground within their radius, the curb
    # margin and this of each one passable, the robot could get nearer its pose) is waiting
    # for people: the robot goes on as soon as the map lets it nearer, even on an object goal
    # (whose hold otherwise lasts until its pose itself is reachable), and the hold's
    # ``blocked_goal_timeout_s`` starts again at each goal refresh. In corridor_crowd's 1.8 m
    # corridor any walker between the robot and the second door cut the way, so that hold
    # never ended, and the goal failed after 30 s with the robot where it was asked. None:
    # walkers are no different from the rest of the map.
    walker_clear_m: float | None = Field(0.3, ge=0)
    # A goal held by people in the way (as above) goes on among them rather than wait for the
    # map to open: it plans, and the MPC keeps its curb margin, on the map with the
    # untraversable cells within each tracked walker's radius (at most
    # ``among_walkers_max_radius_m``) and ``among_walkers_clear_m`` of him passable at
    # ``among_walkers_cost`` and the signed distance made again (``among_walkers``), until the
    # map as it is gives a way to the pose. The MPC keeps its clearance to the walkers
    # themselves (passive: never nearer one than standing still would leave it), and the
    # safety layer checks the map as it is. Held, the robot stood where it was asked, on the
    # axis of corridor_crowd's 1.8 m corridor, where no walker can pass it (the crowd keeps
    # 0.85 m from its centre), and kept right only along a path it had: the crowd model alone
    # lets a robot that steps on in a lane 0.45 m right of that axis, wherever the step leaves
    # 0.8-0.95 m to every walker or takes it nearer none, through in 15-39 s (median,
    # ``bench/crowd_lane.py``). None: it holds.
    among_walkers_clear_m: float | None = Field(0.15, ge=0)
    among_walkers_max_radius_m: float = Field(0.4, gt=0)
    among_walkers_cost: float = Field(0.5, ge=0, lt=1)
    status_rate_hz: float = Field(2.0, gt=0)
    # The LiDAR cannot see the ground close around the robot (the Mid-360 looks down 7 degrees
    # at most): unobserved cells this close to the robot are taken as the ground it stands on.
    blind_zone_m: float = Field(3.5, ge=0)
    blind_zone_cost: float = Field(0.3, ge=0, lt=1)
    # The ground the robot has stood on is ground it knows: cells within half the footprint's
    # width plus the stop margin (the band that check looks at) and a cell of each place it
    # stood (a point every ``stood_on_step_m`` of its last ``stood_on_points``) count as seen
    # for the safety layer's check of the ground behind (``SafetyConfig.unseen_behind_m``),
    # which the LiDAR never sees: the robot may back the way it came. In corridor_crowd the
    # robot, its nose to the wall 0.4 m from where it had stood for 22 s, could neither turn
    # (the wall in the swept circle) nor back away ("unseen ground behind") for the last 120 s
    # of the scenario. None: only what the sensors saw.
    stood_on_step_m: float | None = Field(0.05, gt=0)
    stood_on_points: int = Field(400, ge=1)
    # Within this radius the blind-zone guess draws no curb or wall line (the robot stands
    # there, and must be free to turn in place, where its camera then sees what is there).
    # None: the safety footprint's swept radius plus its stop margin and one cell (0.65 m):
    # a line guessed closer (a curb seen 4 m away, continued at an angle a few degrees off)
    # stopped the robot as "obstacle inside footprint" once it had turned.
    blind_zone_keep_free_m: float | None = Field(None, ge=0)
    # Unknown cells between observed ground this much apart in height (a curb's LiDAR shadow
    # between sidewalk and road) are untraversable for planning; 0 disables it.
    unknown_step_m: float = Field(0.07, ge=0)
    # ... and the kerbstone's top beside such a shadow, this wide (``mark_unknown_steps``): the
    # geometry of depth sees the step at the curb's outer face; counted from there the margin
    # left the robot 0.07 m, once 0.00 m, from a campus_crowd kerbstone (15 cm wide).
    curb_stone_m: float = Field(0.15, ge=0)
    # ... where each level is a surface: ground cells with at least this many at their height
    # within 0.2 m (a 5x5 window); a walker's foot mapped 0.1 m up is no sidewalk. 0: off.
    unknown_step_min_level_cells: int = Field(6, ge=0, le=25)
    # ... and smooth: ground cells whose returns spread more than this are no level (the
    # mapper's ``curb_neighbour_max_roughness_m``: a curb's riser spreads half its height at
    # most). A corridor wall's face, vetoed as an obstacle by the camera, was "ground" 0.75 m
    # up: the step guessed between it and the floor lay 0.3 m into the corridor, and in
    # corridor_crowd held the robot's turns ("no rotation near obstacle") for 100 s of an
    # empty corridor. None: off.
    unknown_step_max_roughness_m: float | None = Field(0.15, gt=0)
    # Clearance of the robot's centre from flat ground the camera calls non-free (a lawn's
    # edge: ``GridLayers.nonfree_ground``), where the global planner's ``curb_margin_m`` holds
    # for curbs and obstacles. Half the robot's width (0.275 m) and a little: a wheel may
    # brush the grass, never a curb. With the curb margin from lawns, campus walkways 1.2 m
    # wide between ragged lawn edges left no cell for the robot's centre. The safety layer
    # does not stop for such cells (the MPC and the planner keep this clearance).
    nonfree_ground_margin_m: float = Field(0.32, ge=0)
    # Clearance of the robot's centre from what stands tall beside the way: untraversable
    # cells at least ``standing_min_height_m`` above all ground within
    # ``standing_ground_reach_m`` (a wall, a pole, a trunk, a person seen by the LiDAR:
    # ``traversability.standing_obstacles``), where the curb margin holds for curbs, drop
    # edges and what has no height. The robot cannot roll off a wall: its half-width
    # (0.275 m) and a little keep its side off one, and the safety layer stops before its
    # footprint touches. With the curb margin from the walls of corridor_crowd's 1.8 m
    # corridor (their cells lethal from about +-0.75 m), the robot's centre had to stay within
    # 0.3 m of the axis, in the way of the walkers of both directions. None: the curb margin.
    standing_margin_m: float | None = Field(0.35, ge=0)
    standing_min_height_m: float = Field(0.3, gt=0)
    standing_ground_reach_m: float = Field(0.3, gt=0)
    # The last resort of a goal the walkways do not reach: crossing that flat non-free ground.
    # When a goal finds no reachable pose in front of its object, or its robot would hold with
    # no point nearer the pose, the goal plans (and its MPC keeps its margins) on the grid with
    # those cells passable at this cost (``crossing_nonfree_ground``; the global planner's
    # ``cost_weight`` makes a metre of it count as 1 + cost_weight * cost metres of walkway),
    # and does so until it ends. Curbs and obstacles stay lethal. The camera's word alone made
    # those cells untraversable, and it is wrong on narrow paths seen from the side: on
    # high_curbs_goal's 1.1 m path across the lawn to the blue door the trimmed student gave
    # 0.12 of the path's pixels more than 0.5 free where the teacher gave 1.00, and the robot
    # held on the sidewalk until the goal failed. None: never (such goals fail as before).
    nonfree_ground_fallback_cost: float | None = Field(0.95, gt=0, lt=1)
    # how often the goal pose is checked against the refined object and the current map
    goal_refresh_s: float = Field(1.0, gt=0)
    # a restarted planner resumes the active goal it saved (at the status rate) in its run
    # folder this recently; generous, as a restart on a loaded machine can take a minute
    resume_max_age_s: float = Field(120.0, ge=0)
    # a text goal that comes while the encoder still loads waits this long (in the service's
    # thread, outside the node lock), then is refused with "still loading; try again"
    encoder_wait_s: float = Field(0.5, ge=0)
    goals: GoalConfig = GoalConfig()
    global_planner: PlannerConfig = PlannerConfig()
    mpc: MpcConfig = MpcConfig()
    safety: SafetyConfig = SafetyConfig()
    odom_gate: OdomGateConfig = OdomGateConfig()

    @model_validator(mode="after")
    def _walking_counted_as_planned(self) -> PlannerNodeConfig:
        g, p = self.goals, self.global_planner
        for mine, theirs in (
            ("walk_cost_weight", "cost_weight"),
            ("walk_unknown_cost", "unknown_cost"),
        ):
            if getattr(g, mine) != getattr(p, theirs):
                raise ValueError(
                    f"goals.{mine} = {getattr(g, mine)} differs from global_planner.{theirs} = "
                    f"{getattr(p, theirs)}: goals are ranked by the way as the planner counts it"
                )
        return self

    @model_validator(mode="after")
    def _ground_margin_within_curb_margin(self) -> PlannerNodeConfig:
        curb = self.global_planner.curb_margin_m
        if self.nonfree_ground_margin_m > curb:
            raise ValueError(
                f"nonfree_ground_margin_m = {self.nonfree_ground_margin_m} is more than "
                f"global_planner.curb_margin_m = {curb}: the clearance from lawns is the "
                "smaller one"
            )
        if self.standing_margin_m is not None and self.standing_margin_m > curb:
            raise ValueError(
                f"standing_margin_m = {self.standing_margin_m} is more than "
                f"global_planner.curb_margin_m = {curb}: the clearance from walls is the "
                "smaller one"
            )
        return self

    @property
    def nonfree_ground_relief_m(self) -> float:
        """How much farther flat non-free ground counts in the planner's signed distance."""
        return self.global_planner.curb_margin_m - self.nonfree_ground_margin_m

    @property
    def relief(self) -> Relief:
        """How much farther lawns and standing obstacles count in the planner's signed
        distance."""
        curb = self.global_planner.curb_margin_m
        standing = 0.0 if self.standing_margin_m is None else curb - self.standing_margin_m
        return Relief(
            self.nonfree_ground_relief_m,
            standing,
            self.standing_min_height_m,
            self.standing_ground_reach_m,
        )


class Relief(NamedTuple):
    """How much nearer the planner's signed distance lets the robot's centre come to lawns and
    to what stands tall than to curbs (``PlannerNodeConfig.relief``); zeros: none."""

    nonfree_ground_m: float = 0.0
    standing_m: float = 0.0
    standing_min_height_m: float = 0.3
    standing_ground_reach_m: float = 0.3


NO_RELIEF = Relief()


class GridView(NamedTuple):
    """The grid as the planner uses it, with what the control tick needs beside it."""

    grid: Any  # blind zone filled, signed distance with the lawn and wall relief
    unseen: np.ndarray  # cells no sensor had observed, before the blind zone was filled
    safety_cost: np.ndarray  # the cost the safety layer checks (``safety_cost``)


@dataclass
class StandstillClock:
    """Since when an active goal's robot has been given no motion it may take.

    Each control tick says whether the robot was sent motion (``moved``) and, when it was
    not, whether it stood for want of a way (``blocked``: its plan failed, its MPC solution
    was rejected, or the safety layer held back what it was asked) or otherwise (a solution
    that stands still, a hold, which has a timeout of its own: the clock stops). Blocked
    ticks of any mix of reasons run the clock on; the safety layer counts a robot stuck from
    ``SafetyConfig.wedged_timeout_s`` on (``SafetyInputs.wedged_s``). Pure: time comes in.
    """

    since_ns: int | None = None

    def tick(self, now_ns: int, *, moved: bool, blocked: bool) -> None:
        if moved or not blocked:
            self.since_ns = None
        elif self.since_ns is None:
            self.since_ns = now_ns

    def seconds(self, now_ns: int) -> float:
        """How long it has been blocked at ``now_ns`` (0 when it is not)."""
        return 0.0 if self.since_ns is None else max(0.0, (now_ns - self.since_ns) / 1e9)

    def reset(self) -> None:
        self.since_ns = None


@dataclass
class ActiveGoal:
    goal_id: int
    text: str
    label: str
    pose: np.ndarray  # (x, y, yaw)
    started_ns: int
    status: int = GoalStatus.ACTIVE
    reason: str = ""
    last_path_ns: int = 0
    object_id: int | None = None  # the object map's id of the target (None: the start)
    object_xy: np.ndarray | None = None  # where the target was when the pose was made
    last_refresh_ns: int = 0
    pose_checked: bool = True  # False: made before the ground in front of the object was mapped
    waypoint: np.ndarray | None = None  # where to head while the pose is beyond the map
    holding: bool = False  # no reachable point is nearer the pose than the robot: hold
    hold_since_ns: int = 0  # when the robot began to hold (0: not holding)
    blocked_reason: str = ""  # why the pose itself cannot be planned to (empty: it can)
    no_pose_why: str = ""  # why the last search found no pose in the band (empty: it found one)
    last_approach_ns: int = 0  # when the approach (goal, nearest point or hold) was chosen
    phrase: TargetPhrase | None = None  # the parsed target, to match again on newer maps
    origin_xy: np.ndarray | None = None  # where the command was given (ordinals count from it)
    origin_yaw: float | None = None  # the heading then ("the tree" ahead of it, not behind)
    # ids of the objects the phrase has matched so far (``GoalResolver.reresolve``)
    known_ids: frozenset[int] = frozenset()
    # where the objects the goal switched away from were (``GoalResolver.reresolve``)
    left_xy: list[np.ndarray] = field(default_factory=list)
    # planned over flat non-free ground as a last resort (``nonfree_ground_fallback_cost``)
    over_nonfree_ground: bool = False
    # searching ahead for an object counted ahead (``ordinal_search_m``): ``pose`` is where
    # the search ends, ``search_why`` why the phrase is not matched yet
    searching: bool = False
    search_why: str = ""
    # held by people in the way, going on among them (``among_walkers_clear_m``)
    among_walkers: bool = False


def look_yaw_rate(
    yaw: float,
    bearing: float,
    held_s: float,
    sweep_rad: float,
    period_s: float,
    max_rate_radps: float,
    gain: float = 1.5,
) -> float:
    """The in-place yaw rate of a holding robot: towards ``bearing`` (the pose it waits for),
    swept ``sweep_rad`` to either side of it, one sweep every ``period_s``. Within 3 degrees of
    the look direction it keeps still."""
    look = bearing + sweep_rad * math.sin(2.0 * math.pi * max(held_s, 0.0) / period_s)
    err = math.remainder(look - yaw, 2.0 * math.pi)
    if abs(err) < math.radians(3.0):
        return 0.0
    return float(np.clip(gain * err, -max_rate_radps, max_rate_radps))


def _yaw(q: np.ndarray) -> float:
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def blind_zone_keep_free_m(cfg: PlannerNodeConfig, resolution_m: float) -> float:
    """How near the robot a blind-zone guess may draw a line (``blind_zone_keep_free_m``): by
    default the radius the safety footprint sweeps turning in place about base_link, plus the
    stop margin and one cell, so a guess never stops the robot turning."""
    if cfg.blind_zone_keep_free_m is not None:
        return cfg.blind_zone_keep_free_m
    s = cfg.safety
    half_length = 0.5 * s.footprint_length_m + abs(s.footprint_offset_x_m)
    swept = math.hypot(half_length, 0.5 * s.footprint_width_m)
    return swept + s.stop_margin_m + float(resolution_m)


def _moved_on(points: Any, pose: np.ndarray, step_m: float) -> bool:
    """Whether ``pose`` lies ``step_m`` or more from the last of ``points`` (or there is none)."""
    if not points:
        return True
    last = points[-1]
    return math.hypot(pose[0] - last[0], pose[1] - last[1]) >= step_m


def stood_on_mask(
    shape: tuple[int, int],
    origin_xy_m: np.ndarray,
    resolution_m: float,
    stood_xy_m: np.ndarray,
    radius_m: float,
    centre_xy_m: np.ndarray,
    reach_m: float,
) -> np.ndarray:
    """Cells of a grid (``shape`` [iy, ix], corner ``origin_xy_m``) whose centres lie within
    ``radius_m`` of a place the robot stood (``stood_xy_m`` (K, 2)), looked for within
    ``reach_m`` of ``centre_xy_m`` only. A footprint at least as long as it is wide, centred on
    base_link, covers a disc of half its width whatever the heading."""
    mask = np.zeros(shape, bool)
    pts = np.asarray(stood_xy_m, np.float64).reshape(-1, 2)
    centre = np.asarray(centre_xy_m, np.float64)[:2]
    pts = pts[np.hypot(*(pts - centre).T) <= reach_m + radius_m]
    org = np.asarray(origin_xy_m, np.float64)
    lo = np.maximum(cell_of(centre - reach_m, resolution_m, org), 0)
    hi = np.minimum(cell_of(centre + reach_m, resolution_m, org) + 1, [shape[1], shape[0]])
    if not len(pts) or np.any(hi <= lo):
        return mask
    iy, ix = np.mgrid[lo[1] : hi[1], lo[0] : hi[0]]
    cells = cell_centre(np.stack([ix.ravel(), iy.ravel()], axis=1), resolution_m, org)
    mask[lo[1] : hi[1], lo[0] : hi[0]] = near_tracks(cells, pts, radius_m).reshape(ix.shape)
    return mask


def curb_mask(grid: Any) -> np.ndarray:
    """The grid's curb cells (its curb layer at 0.5 or more; unknown: none)."""
    return np.nan_to_num(np.asarray(grid.curb, dtype=np.float64), nan=0.0) >= 0.5


def assume_blind_zone(
    grid: Any,
    xy: np.ndarray,
    radius_m: float,
    cost: float,
    unknown_step_m: float = 0.0,
    keep_free_m: float = 0.4,
    stone_m: float = 0.0,
    relief: Relief = NO_RELIEF,
    min_level_cells: int = 0,
    max_level_roughness_m: float | None = None,
) -> Any:
    """Unobserved cells within ``radius_m`` of ``xy`` filled from their nearest observed cell.

    Ground becomes traversable at ``cost``; a blind cell next to an observed curb or wall
    continues it (``planning.global_planner.fill_blind_zone``, curbs from the grid's curb
    layer), and the signed distance is made again so that the global planner and the MPC
    keep the margin from it too. With ``unknown_step_m`` > 0, unknown cells first become
    untraversable where they lie between observed ground at heights that differ by that much
    (``mark_unknown_steps``: a curb's LiDAR shadow, and ``stone_m`` of kerbstone beside it;
    levels of at least ``min_level_cells``, none spreading more than
    ``max_level_roughness_m``), anywhere on the grid. No continued line comes
    within ``keep_free_m`` of ``xy``. The signed distance is made again with the lawns and the
    standing obstacles ``relief`` farther (``with_relief``).
    """
    base = np.asarray(grid.cost)
    steps = np.zeros(base.shape, dtype=bool)
    if unknown_step_m > 0:
        base, steps = mark_unknown_steps(
            base,
            grid.elevation_m,
            grid.resolution_m,
            unknown_step_m,
            stone_m=stone_m,
            min_level_cells=min_level_cells,
            roughness_m=grid.roughness_m,
            max_roughness_m=max_level_roughness_m,
        )
    curb = curb_mask(grid)
    new_cost, fill = fill_blind_zone(
        base,
        grid.resolution_m,
        grid.origin_xy_m,
        np.asarray(xy)[:2],
        radius_m,
        cost,
        keep_free_m=keep_free_m,
        curb_mask=curb | steps,
        elevation_m=grid.elevation_m,
        min_curb_step_m=unknown_step_m,
    )
    if not fill.any() and not steps.any():
        return with_relief(grid, relief)
    if steps.any() or np.any(fill & (new_cost >= 1.0)):
        return with_relief(dataclasses.replace(grid, cost=new_cost), relief, True)
    return with_relief(dataclasses.replace(grid, cost=new_cost), relief)


def with_relief(grid: Any, relief: Relief, cost_changed: bool = False) -> Any:
    """``grid`` with its signed distance made from its cost, flat non-free ground
    (``grid.nonfree_ground``) counted ``relief.nonfree_ground_m`` farther and what stands tall
    beside the way (``standing_obstacles``) ``relief.standing_m`` farther
    (``clearance_distance``).

    Unchanged when there is nothing to relieve and its cost is the one the signed distance was
    made from (``cost_changed`` False).
    """
    cost = np.asarray(grid.cost)
    untrav = np.isfinite(cost) & (cost >= 1.0)
    reliefs: list[tuple[np.ndarray, float, np.ndarray | None]] = []
    soft = grid.nonfree_ground
    if relief.nonfree_ground_m > 0 and soft is not None and np.any(soft):
        reliefs.append((np.asarray(soft, dtype=bool), relief.nonfree_ground_m, None))
    if relief.standing_m > 0 and np.any(untrav):
        curb = curb_mask(grid)
        ground = np.isfinite(cost) & ~untrav
        standing = standing_obstacles(
            untrav & ~curb,
            grid.elevation_m,
            ground,
            grid.resolution_m,
            relief.standing_min_height_m,
            relief.standing_ground_reach_m,
        )
        if standing.any():
            # on observed ground only: a gap the sensors have not seen in a wall stays as
            # narrow to the planner as without the relief (corridor_crowd's walls, hidden
            # behind walkers, opened a way out through the unknown beyond them)
            reliefs.append((standing, relief.standing_m, np.isfinite(cost)))
    if not reliefs and not cost_changed:
        return grid
    sd = clearance_distance(
        untrav,
        reliefs,
        grid.resolution_m,
        BLIND_ZONE_SD_CLIP_M,
        BLIND_ZONE_SD_INSIDE_CLIP_M,
    )
    return dataclasses.replace(grid, signed_distance_m=sd)


def crossing_nonfree_ground(grid: Any, cost: float, relief: Relief = NO_RELIEF) -> Any:
    """``grid`` with its flat non-free ground (``grid.nonfree_ground``) passable at ``cost``.

    Those cells leave the untraversable set, and the signed distance is made again from what
    is left (curbs, obstacles and other lethal cells, the standing ones ``relief.standing_m``
    farther): the global planner may cross them at that cost and the MPC keeps its margin
    from the rest only. Unchanged without such cells.
    """
    soft = grid.nonfree_ground
    if soft is None or not np.any(soft):
        return grid
    c = np.asarray(grid.cost)
    crossed = np.where(soft, np.asarray(cost, c.dtype), c)
    g = dataclasses.replace(grid, cost=crossed, nonfree_ground=np.zeros_like(soft))
    return with_relief(g, relief._replace(nonfree_ground_m=0.0), cost_changed=True)


def among_walkers(
    grid: Any,
    walkers_xy: np.ndarray,
    radii_m: np.ndarray,
    cost: float,
    relief: Relief = NO_RELIEF,
) -> Any:
    """``grid`` with the untraversable cells within ``radii_m`` of each walker at
    ``walkers_xy`` (map frame) passable at ``cost``, and its signed distance made again from
    what is left: the map a robot plans on that goes on among people, who step aside, where
    the cells their bodies and feet left on the map would hold it. Walls and curbs farther
    from a walker than his radius keep their margin. Unchanged without such cells.
    """
    c = np.asarray(grid.cost)
    lethal = np.isfinite(c) & (c >= 1.0)
    if not lethal.any():
        return grid
    clear = lethal & walker_discs(c.shape, grid.resolution_m, grid.origin_xy_m, walkers_xy, radii_m)
    if not clear.any():
        return grid
    g = dataclasses.replace(grid, cost=np.where(clear, np.asarray(cost, c.dtype), c))
    return with_relief(g, relief, cost_changed=True)


def safety_cost(grid: Any) -> np.ndarray:
    """The cost the safety layer checks the footprint against: flat non-free ground (a lawn)
    is no obstacle to stop for, every other untraversable cell is."""
    cost = np.asarray(grid.cost)
    soft = grid.nonfree_ground
    if soft is None or not np.any(soft):
        return cost
    return np.where(soft, np.minimum(cost, np.float32(0.99)), cost)


def twist(stamp_ns: int, v: float, w: float) -> Any:
    return msgs.TwistStamped(
        header=msgs.header(stamp_ns, "base_link"),
        twist=msgs.Twist(
            linear=msgs.Vector3(x=float(v), y=0.0, z=0.0),
            angular=msgs.Vector3(x=0.0, y=0.0, z=float(w)),
        ),
    )


class PlannerNode(Node):
    def __init__(
        self,
        cfg: PlannerNodeConfig,
        bus_cfg: BusConfig,
        use_sim_time: bool,
        encoder: Any = None,
        state_path: Path | None = None,
    ) -> None:
        super().__init__("planner", bus_cfg, use_sim_time)
        self.cfg = cfg
        if encoder is None:  # loaded in a thread: control starts now (planning/encoder_loader.py)
            encoder = BackgroundEncoder(_load_text_encoder).start()
        self.resolver = GoalResolver(encoder, cfg.goals)
        self.replanner = Replanner(GlobalPlanner(cfg.global_planner))
        self.mpc = MpcController(cfg.mpc)
        self.safety = SafetyMonitor(cfg.safety)
        self.odom_gate = OdomGate(cfg.odom_gate)  # each tick waits (bounded) for its /odom
        self.goal: ActiveGoal | None = None
        self._next_goal_id = 1
        self.paused_until_ns = 0
        self.look_until_ns = 0  # turning in place after a refusal until then
        self.look_from_yaw: float | None = None  # the heading the robot had when it began
        self.look_from_xy: np.ndarray | None = None  # ... and where it stood
        self.look_yaws: list[float] = []  # the headings it turns through, in order
        self.look_text: str | None = None  # the command whose refusal began it
        self.look_hold_s = 0.0  # a glance holds its heading this long once there
        self.look_hold_until_ns = 0  # ... until then
        self.glanced_xy: list[np.ndarray] = []  # what the robot faced for ``look_text``
        self.looking_round = False  # the look under way is a look round (not a glance)
        self.looked_round_for: str | None = None  # the command it last looked round for
        self.turn_held_since_ns: int | None = None  # the MPC's turn on the spot held since
        self.estop = False
        self.start_pose: np.ndarray | None = None
        self.grid_view: GridView | None = None
        self._crossing: tuple[Any, Any] | None = None  # (grid, it with non-free ground passable)
        # (grid, walkers, the grid with their cells passable: ``_among_walkers_grid``)
        self._among: tuple[Any, Any, Any] | None = None
        self.mpc_blocked_since_ns: int | None = None  # since when every MPC solution is rejected
        self.standstill = StandstillClock()  # since when no motion it may take (any cause)
        self.objects: list = []
        self.agents = None
        self.last_command = np.zeros(2)
        # the last state of each control condition (plan, mpc, safety) and when it began
        self._told: dict[str, tuple[str, int]] = {}
        self.odom = self.subscribe("/odom", self._on_odom, max_age_s=cfg.safety.odom_timeout_s)
        # slam's /odom publisher token: a dead slam stops the robot now, not when /odom is stale
        self.odom_source = PublisherWatch(self.bus, "/odom", self._on_odom_source)
        self.odom_stamp_ns: int | None = None  # header stamp of the latest /odom
        self.map_in = self.subscribe(
            "/map/traversability", self._on_grid, max_age_s=cfg.safety.map_timeout_s
        )
        self.subscribe("/map/objects", self._on_objects, max_age_s=5.0)
        self.subscribe("/map/agents", self._on_agents, max_age_s=1.0)
        self.subscribe("/safety/estop", self._on_estop, max_age_s=math.inf)
        self.cmd_pub = self.publisher("/cmd_vel")
        self.global_pub = self.publisher("/plan/global")
        self.local_pub = self.publisher("/plan/local")
        self.status_pub = self.publisher("/goal/status")
        self.bus.service("/goal/text", self._on_text_goal)
        self._control_timer = self.every(cfg.rate_hz, self.control, name="control")
        self.every(cfg.status_rate_hz, self.publish_status, name="status")
        self.pose: np.ndarray | None = None
        # where the robot has driven, a point every TRAIL_STEP_M ("go back to the bench")
        self.trail: list[tuple[float, float]] = []
        # where it has stood lately, a point every ``stood_on_step_m`` (ground it knows)
        self.stood_on: deque[tuple[float, float]] = deque(maxlen=cfg.stood_on_points)
        # where the objects of the goals it reached were ("go back to the lamp post")
        self.visited: deque[tuple[float, float]] = deque(maxlen=VISITED_MAX)
        self.arrived_xy: np.ndarray | None = None  # where the last goal reached ended
        self.arrived_yaw: float | None = None  # the heading that goal was given in
        self.ground_z_m: float | None = None  # base_link height: the ground it stands on
        self.velocity = np.zeros(2)
        self.state_path = state_path
        self._resume()

    # -- inputs ---------------------------------------------------------------------------
    def _on_odom(self, m: Any) -> None:
        od = msgs.from_odometry(m)
        pose = np.array([od.position[0], od.position[1], _yaw(od.q_xyzw)])
        if not np.all(np.isfinite(pose)):
            raise ValueError("non-finite pose")
        self.pose = pose
        self.ground_z_m = float(od.position[2]) if math.isfinite(od.position[2]) else None
        self.odom_stamp_ns = int(od.stamp_ns)
        self.odom_gate.note(self.odom_stamp_ns)
        self.velocity = np.array([od.linear[0], od.angular[2]])
        if self.start_pose is None:
            self.start_pose = pose.copy()
        if _moved_on(self.trail, pose, TRAIL_STEP_M):
            if len(self.trail) >= TRAIL_MAX_POINTS:
                del self.trail[: TRAIL_MAX_POINTS // 2 : 2]  # thin the oldest half
            self.trail.append((float(pose[0]), float(pose[1])))
        step = self.cfg.stood_on_step_m
        if step is not None and _moved_on(self.stood_on, pose, step):
            self.stood_on.append((float(pose[0]), float(pose[1])))

    def _on_grid(self, m: Any) -> None:
        grid = grid_from_msg(m)
        unseen = ~np.isfinite(np.asarray(grid.cost))  # before the blind zone is filled in
        if self.stood_on and self.pose is not None:
            s = self.cfg.safety
            reach = math.hypot(s.footprint_length_m, s.footprint_width_m) + s.unseen_behind_m
            unseen &= ~stood_on_mask(
                unseen.shape,
                grid.origin_xy_m,
                grid.resolution_m,
                np.asarray(self.stood_on),
                0.5 * s.footprint_width_m + s.stop_margin_m + grid.resolution_m,
                self.pose[:2],
                reach,
            )
        relief = self.cfg.relief
        if self.pose is not None and self.cfg.blind_zone_m > 0:
            keep = blind_zone_keep_free_m(self.cfg, grid.resolution_m)
            grid = assume_blind_zone(
                grid,
                self.pose[:2],
                self.cfg.blind_zone_m,
                self.cfg.blind_zone_cost,
                self.cfg.unknown_step_m,
                keep,
                self.cfg.curb_stone_m,
                relief,
                self.cfg.unknown_step_min_level_cells,
                self.cfg.unknown_step_max_roughness_m,
            )
        else:
            grid = with_relief(grid, relief)
        # one reference: the control tick reads all three at once
        self.grid_view = GridView(grid, unseen, safety_cost(grid))

    @property
    def grid(self) -> Any:
        """The traversability grid as planned on (blind zone filled in), or None."""
        return None if self.grid_view is None else self.grid_view[0]

    def _crossing_grid(self, grid: Any) -> Any | None:
        """``grid`` with its flat non-free ground passable (``crossing_nonfree_ground``), made
        once per grid; None when the fallback is off or the grid holds no such ground."""
        cost = self.cfg.nonfree_ground_fallback_cost
        if cost is None or grid is None:
            return None
        if self._crossing is None or self._crossing[0] is not grid:
            self._crossing = (grid, crossing_nonfree_ground(grid, cost, self.cfg.relief))
        crossing = self._crossing[1]
        return None if crossing is grid else crossing

    def _goal_grid(self, goal: ActiveGoal | None, grid: Any) -> Any:
        """The grid a goal plans on: ``grid``, or it with non-free ground passable once the
        goal has fallen back to crossing it."""
        if goal is not None and goal.over_nonfree_ground:
            crossing = self._crossing_grid(grid)
            if crossing is not None:
                return crossing
        return grid

    def _stranded_on_nonfree_ground(self, grid: Any, xy: np.ndarray) -> bool:
        """Whether the robot at ``xy`` stands where only the crossing grid lets it move: on
        flat non-free ground (a cell under its footprint's circle), its own cell impassable on
        ``grid`` and passable once that ground is (the lawn its last goal crossed)."""
        crossing = self._crossing_grid(grid)
        if crossing is None or grid.nonfree_ground is None:
            return False
        sc = self.cfg.safety
        r = 0.5 * math.hypot(sc.footprint_length_m, sc.footprint_width_m)
        res = grid.resolution_m
        c = np.floor((np.asarray(xy)[:2] - grid.origin_xy_m) / res).astype(int)
        k = math.ceil(r / res)
        ny, nx = grid.nonfree_ground.shape
        y0, y1, x0, x1 = (
            max(c[1] - k, 0),
            min(c[1] + k + 1, ny),
            max(c[0] - k, 0),
            min(c[0] + k + 1, nx),
        )
        if y0 >= y1 or x0 >= x1 or not np.any(grid.nonfree_ground[y0:y1, x0:x1]):
            return False
        return not self._passable_at(grid, xy) and self._passable_at(crossing, xy)

    def _fall_back_to_crossing(self, goal: ActiveGoal, grid: Any, pose: np.ndarray) -> bool:
        """Let a goal that would hold (nothing on the walkways nearer its pose) cross flat
        non-free ground from now on; True when it now may (the next tick plans on that grid)."""
        if goal.over_nonfree_ground or self._crossing_grid(grid) is None:
            return False
        goal.over_nonfree_ground = True
        # choose the pose and the approach again at once, on the new grid
        goal.holding, goal.hold_since_ns, goal.waypoint = False, 0, None
        goal.last_refresh_ns = goal.last_approach_ns = 0
        self.log.info(
            "goal %d: no way on ground the camera calls free from %s to the pose %s (%s): "
            "crossing flat ground it calls non-free, at cost %.2f",
            goal.goal_id,
            np.round(pose[:2], 2).tolist(),
            np.round(goal.pose[:2], 2).tolist(),
            goal.blocked_reason or goal.no_pose_why or "blocked",
            self.cfg.nonfree_ground_fallback_cost,
        )
        return True

    def _on_objects(self, m: Any) -> None:
        self.objects = objects_from_msg(m)

    def _on_agents(self, m: Any) -> None:
        self.agents = agents_from_msg(m)

    def _odom_age_s(self, now: int) -> float:
        """How old the pose is: since it arrived, or since it was measured if that is longer
        (delayed odometry arrives steadily but old); infinite once slam's publisher is gone."""
        if self.odom_source.lost:
            return math.inf
        age = self.odom.age_s(now)
        if self.odom_stamp_ns is not None:
            age = max(age, (now - self.odom_stamp_ns) / 1e9)
        return age

    def _on_odom_source(self, alive: int) -> None:
        if alive == 0:
            with self.lock:
                self._publish_command(0.0, 0.0)
            self.log.warning("localisation lost: no /odom publisher left; stopping")

    def run_due_timers(self) -> int:
        """Before a control tick, its /odom (bounded wait, no lock held: planning/odom_gate.py)."""
        t, now = self._control_timer, self.now_ns()
        if t.next_ns == 0 or now >= t.next_ns:
            self.odom_gate.wait_for_tick(
                now, not self.odom_source.lost, self.stop_event, self.now_ns
            )
            g = self.odom_gate
            self.status["odom late_ticks"] = g.late_ticks
            self.status["odom waits"] = g.waits
            self.status["odom wait_ms_max"] = f"{g.waited_s_max * 1e3:.1f}"
        return super().run_due_timers()

    # -- the goal across restarts -----------------------------------------------------------
    def _save_goal(self) -> None:
        g = self.goal
        if self.state_path is None or g is None:
            return
        sp, oxy = self.start_pose, g.object_xy
        saved = SavedGoal(
            goal_id=g.goal_id,
            next_goal_id=self._next_goal_id,
            text=g.text,
            label=g.label,
            pose=(float(g.pose[0]), float(g.pose[1]), float(g.pose[2])),
            started_ns=int(g.started_ns),
            active=g.status == GoalStatus.ACTIVE,
            saved_wall_s=time.time(),
            start_pose=None if sp is None else (float(sp[0]), float(sp[1]), float(sp[2])),
            object_id=g.object_id,
            object_xy=None if oxy is None else (float(oxy[0]), float(oxy[1])),
            pose_checked=g.pose_checked,
            searching=g.searching,
            origin_xy=None
            if g.origin_xy is None
            else (float(g.origin_xy[0]), float(g.origin_xy[1])),
            origin_yaw=g.origin_yaw,
        )
        try:
            save_goal(self.state_path, saved)
        except OSError as exc:
            self.log.warning("could not save the goal to %s: %s", self.state_path, exc)

    def _resume(self) -> None:
        if self.state_path is None:
            return
        saved = load_goal(self.state_path, time.time(), self.cfg.resume_max_age_s)
        if saved is None:
            return
        self._next_goal_id = max(self._next_goal_id, saved.next_goal_id)
        if saved.start_pose is not None:
            self.start_pose = np.array(saved.start_pose)
        if saved.active:
            self.goal = ActiveGoal(
                saved.goal_id, saved.text, saved.label, np.array(saved.pose), saved.started_ns
            )
            self.goal.object_id = saved.object_id
            self.goal.object_xy = None if saved.object_xy is None else np.array(saved.object_xy)
            self.goal.pose_checked = saved.pose_checked
            if saved.searching and saved.origin_xy is not None:
                # a search counts from where it was asked (its phrase is parsed again)
                self.goal.searching = True
                self.goal.origin_xy = np.array(saved.origin_xy)
                self.goal.origin_yaw = saved.origin_yaw
            self.log.warning("resumed goal %d %r -> %s", saved.goal_id, saved.text, saved.label)

    def _on_estop(self, m: Any) -> None:
        self.estop = bool(m.data)
        if self.estop:  # act within this tick, not the next control period
            self._publish_command(0.0, 0.0)
            self.log.warning("e-stop engaged")

    # -- the goal service -----------------------------------------------------------------
    def _log_object_map(self) -> None:
        """One line with every object a goal could name: id, label, position and extent
        (x, y, z: the tests on a kind's width, depth and height read them), and detections
        over views."""
        self.log.info(
            "object map: %s",
            [
                f"#{o.id} {o.label} at {np.round(o.position_m[:3], 1).tolist()}"
                f" ext {np.round(o.extent_m[:3], 1).tolist()} n={o.n_observations}"
                f"/{o.n_views}"
                for o in self.objects
            ],
        )

    def _response(self, accepted: bool, reason: str, intent: str = "", **kw: Any) -> Any:
        pos = kw.pop("position", np.zeros(3))
        return TextGoalResponse(
            accepted=accepted,
            reason=reason,
            goal_id=kw.pop("goal_id", 0),
            intent=intent,
            label=kw.pop("label", ""),
            position=msgs.Point(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
            score=float(kw.pop("score", 0.0)),
            candidates=kw.pop("candidates", []),
        )

    def _on_text_goal(self, req: Any) -> Any:
        enc = self.resolver.encoder
        if isinstance(enc, BackgroundEncoder) and not enc.ready:
            enc.wait(self.cfg.encoder_wait_s)  # outside the lock: control goes on meanwhile
        with self.lock:
            try:
                return self._handle_text(str(req.text))
            except EncoderNotReadyError as exc:
                self.log.info("text goal %r before the encoder was ready: %s", req.text, exc)
                return self._response(False, f"{exc}; try again in a few seconds")

    def _handle_text(self, text: str) -> Any:
        if self.pose is None:
            return self._response(False, "no localisation yet (no /odom); try again shortly")
        trail, visited = self._whereabouts()
        pose = self.pose
        parsed = parse_command(text, self.cfg.goals)
        counted_ahead = (
            isinstance(parsed, GoalCommand)
            and parsed.target is not None
            and parsed.target.ahead
            and parsed.target.ordinal is not None
        )
        if self._still_at(pose, self.arrived_xy) and (
            not counted_ahead or self.arrived_yaw is not None
        ):
            # facing the object it reached: the heading that goal was given in, or none
            # (``arrived_here_m``). An ordinal counted ahead is counted from that heading,
            # or the robot's own where it is unknown, never all round: counted all round,
            # corridor_crowd's "second door" was the first door, with a patch of the end
            # wall behind the start read as a door; counted from its own heading, facing
            # 116 deg to the left where it had turned to look at a door for the first goal,
            # it searched for the second into the side wall
            yaw = self.arrived_yaw
            pose = pose[:2] if yaw is None else np.array([pose[0], pose[1], yaw])
        elif self.look_from_yaw is not None and (
            self.now_ns() < self.look_until_ns or self._still_at(pose, self.look_from_xy)
        ):
            # a robot turning to look faces nowhere in particular, and one that has looked
            # faces what it looked at: "the tree" is the one ahead of where it faced before
            # (narrow_sidewalks' "go to the tree", given mid-turn, went to a tree to the left
            # of the one ahead)
            pose = np.array([pose[0], pose[1], self.look_from_yaw])
        # standing on the lawn its last goal crossed, where the walkways' grid lets it neither
        # move nor plan, it also looks for poses across that ground: on the walkways' grid
        # every mapped match was out of reach, and narrow_sidewalks' "go to the tree" went to
        # one beyond the map, 11 m off, past the one 7 m off
        stranded = self.grid is not None and self._stranded_on_nonfree_ground(self.grid, self.pose)
        cmd, outcome = self.resolver.handle(
            text,
            self.objects,
            pose,
            self._crossing_grid(self.grid) if stranded else self.grid,
            start_pose=self.start_pose,
            trail_xy=trail,
            visited_xy=visited,
        )
        crossing = False
        if isinstance(outcome, GoalRefused) and outcome.no_pose and not stranded:
            # no pose the walkways reach (only a go-to's match is refused so): one across flat
            # non-free ground, as a last resort
            assert cmd is not None and cmd.target is not None
            grid = self._crossing_grid(self.grid)
            again = (
                None
                if grid is None
                else self.resolver.resolve(cmd.target, self.objects, pose, grid, trail, visited)
            )
            if isinstance(again, GoalAccepted):
                self.log.info(
                    "%r: %s; crossing flat ground the camera calls non-free", text, outcome.reason
                )
                outcome, crossing = again, True
        if isinstance(outcome, GoalAccepted) and stranded:
            # this goal starts across that ground too
            self.log.info(
                "%r: the robot stands at %s on flat ground the camera calls non-free; crossing it",
                text,
                np.round(self.pose[:2], 2).tolist(),
            )
            crossing = True
        if isinstance(outcome, GoalRefused):
            cands = [f"{c.label} ({c.score:.2f})" for c in outcome.candidates]
            self.log.info("refused %r: %s (candidates: %s)", text, outcome.reason, cands)
            self._log_object_map()
            reason = outcome.reason
            if (
                outcome.ahead_only
                and self.cfg.ordinal_search_m is not None
                and cmd is not None
                and cmd.target is not None
                and (cmd.target.ordinal or 0) >= 1
                and len(pose) > 2
            ):
                return self._start_search(text, cmd.target, outcome, pose, cands)
            first = None
            if outcome.unseen_kind and not outcome.ahead_only:
                first = self._glance(text, outcome.glimpsed_m, first=True)
            if first is not None:
                reason += f"; looking closer at {np.round(first, 1).tolist()}"
            elif outcome.unseen_kind and self._look_round(text, outcome.ahead_only):
                reason += "; looking ahead" if outcome.ahead_only else "; looking round"
            elif outcome.unseen_kind and not outcome.ahead_only:
                at = self._glance(text, outcome.glimpsed_m)
                if at is not None:
                    reason += f"; looking closer at {np.round(at, 1).tolist()}"
            return self._response(False, reason, candidates=cands)
        assert cmd is not None
        self.look_until_ns, self.look_text = 0, None  # any accepted command ends a look round
        self.looking_round, self.looked_round_for = False, None
        self.look_from_yaw = self.look_from_xy = None
        self._forget_glances()
        if cmd.intent in (Intent.STOP, Intent.CANCEL):
            had = self.goal is not None
            self._end_goal(GoalStatus.CANCELLED, f"{cmd.intent.value} requested")
            return self._response(True, "stopped" if had else "no active goal", cmd.intent.value)
        if cmd.intent == Intent.WAIT:
            secs = float(cmd.wait_s or self.cfg.goals.default_wait_s)
            self.paused_until_ns = self.now_ns() + int(secs * 1e9)
            return self._response(True, f"waiting {secs:g} s", cmd.intent.value)
        assert isinstance(outcome, GoalAccepted)
        obj = outcome.object
        label = obj.label if obj is not None else "start"
        goal = self._new_goal(text, label, np.asarray(outcome.pose, float))
        gid = goal.goal_id
        goal.over_nonfree_ground = crossing
        if obj is not None:
            goal.object_id = int(obj.id)
            goal.object_xy = np.asarray(obj.position_m, float)[:2].copy()
            goal.pose_checked = bool(outcome.pose_checked)
            goal.phrase = cmd.target
            goal.origin_xy = self.pose[:2].copy()
            goal.origin_yaw = float(pose[2]) if len(pose) > 2 else None
            goal.known_ids = outcome.match_ids
        self._save_goal()
        pos = obj.position_m if obj is not None else np.r_[outcome.pose[:2], 0.0]
        self.log.info(
            "goal %d %r -> %s at %s (pose %s)%s",
            gid,
            text,
            label,
            np.round(pos[:2], 2).tolist(),
            np.round(outcome.pose, 2).tolist(),
            f": #{obj.id} {_evidence(obj)}" if obj is not None else "",
        )
        if outcome.ranking:
            self.log.info(
                "goal %d: equally good matches, nearest first by the way there (m, weighted "
                "by the bearing from %s): %s",
                gid,
                "no heading" if len(pose) < 3 else f"{math.degrees(float(pose[2])):.0f} deg",
                ", ".join(f"#{i} {k:.1f}" for i, k in outcome.ranking),
            )
        if outcome.passed_over:
            self.log.info(
                "goal %d: passed over first, no pose to stop at: %s",
                gid,
                "; ".join(outcome.passed_over),
            )
        self._log_object_map()  # what the choice was made among
        self.publish_status()
        return self._response(
            True,
            (outcome.description or f"going to the {label}")
            + ("; across flat ground the camera calls non-free" if crossing else ""),
            cmd.intent.value,
            goal_id=gid,
            label=label,
            position=pos,
            score=outcome.score,
        )

    def _new_goal(self, text: str, label: str, pose: np.ndarray) -> ActiveGoal:
        """Make ``text``'s goal the active one (replacing any under way), with fresh control."""
        if self.goal is not None:
            self._end_goal(GoalStatus.CANCELLED, "replaced by a new goal")
        gid = self._next_goal_id
        self._next_goal_id += 1
        self.goal = ActiveGoal(gid, text, label, pose, self.now_ns())
        self.replanner.reset()
        self.mpc.reset()
        self.safety.reset()  # a new goal starts with its own stuck-recovery budget
        self._told.clear()  # each goal's log says how its control began
        self.paused_until_ns = 0
        return self.goal

    def _start_search(
        self,
        text: str,
        phrase: TargetPhrase,
        refused: GoalRefused,
        pose: np.ndarray,
        cands: list[str],
    ) -> Any:
        """Take ``text``, refused for too few objects counted ahead, as a search ahead
        (``ordinal_search_m``): the goal's pose is where the search ends."""
        assert self.pose is not None
        yaw = float(pose[2])
        far = float(self.cfg.ordinal_search_m or 0.0)
        end = self._search_end(self.pose[:2], yaw)
        heading = float(end[2])
        goal = self._new_goal(text, phrase.describe(), end)
        goal.searching, goal.search_why = True, refused.reason
        goal.phrase, goal.pose_checked = phrase, False
        goal.origin_xy, goal.origin_yaw = self.pose[:2].copy(), yaw
        self._save_goal()
        self.log.info(
            "goal %d %r: %s; searching up to %g m ahead, to %s (%.0f deg, facing %.0f deg) "
            "(candidates: %s)",
            goal.goal_id,
            text,
            refused.reason,
            far,
            np.round(end[:2], 2).tolist(),
            math.degrees(heading),
            math.degrees(yaw),
            cands,
        )
        self.publish_status()
        return self._response(
            True,
            f"{refused.reason}: searching up to {far:g} m ahead",
            Intent.GO_TO.value,
            goal_id=goal.goal_id,
            label=goal.label,
            position=np.r_[end[:2], 0.0],
            candidates=cands,
        )

    def _search_ground(self) -> tuple[np.ndarray, float, np.ndarray] | None:
        """(observed cells, resolution, origin) of the current grid for a search's way
        (``search_heading``)."""
        view = self.grid_view
        if view is None:
            return None
        g = view.grid
        return (
            ~np.asarray(view.unseen, bool),
            float(g.resolution_m),
            np.asarray(g.origin_xy_m, float),
        )

    def _search_end(
        self,
        xy: np.ndarray,
        yaw: float,
        ground: tuple[np.ndarray, float, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Where a search from ``xy``, asked facing ``yaw``, ends (x, y, heading): up to
        ``ordinal_search_m`` along ``search_heading`` on ``ground`` (``_search_ground``;
        None: the current grid's)."""
        far = float(self.cfg.ordinal_search_m or 0.0)
        heading = yaw
        ground = ground if ground is not None else self._search_ground()
        if ground is not None:
            heading = search_heading(*ground, np.asarray(xy, float)[:2], yaw, far)
            view = self.grid_view
            if view is not None:
                cost = np.asarray(view.grid.cost)
                with np.errstate(invalid="ignore"):
                    structure = (cost >= self.cfg.global_planner.lethal_cost) & ~view.unseen
                heading = passage_heading(structure, ground[1], ground[2], xy, heading)
                grid = view.grid
                heading = heading_ending_in_the_open(
                    xy,
                    heading,
                    far,
                    grid.signed_distance_m,
                    grid.resolution_m,
                    grid.origin_xy_m,
                    self.cfg.global_planner.curb_margin_m + grid.resolution_m,
                )
        return np.r_[
            np.asarray(xy, float)[:2] + far * np.array([math.cos(heading), math.sin(heading)]),
            heading,
        ]

    def _search(self, goal: ActiveGoal, grid: Any, pose: np.ndarray) -> None:
        """Count the search's phrase again from where it was asked; on a match the goal heads
        for that object as any go-to does. Until the robot has gone ``SEARCH_REAIM_M`` on its
        way, the way is chosen again on the newer map: the ground ahead of a robot boxed in by
        a crowd is unseen when it is asked (corridor_crowd), and is mapped as the crowd moves.
        """
        phrase = self._goal_phrase(goal)
        if phrase is None or goal.origin_xy is None:
            return
        ground = self._search_ground()
        if (
            goal.origin_yaw is not None
            and ground is not None
            and self._searched_m(goal, pose) < SEARCH_REAIM_M
        ):
            end = self._search_end(goal.origin_xy, goal.origin_yaw, ground)
            # scored from the way it has (the turn to the new one costs): no flip-flop
            offs = np.array([math.remainder(float(end[2] - goal.pose[2]), 2.0 * math.pi), 0.0])
            new, old = search_scores(
                *ground, goal.origin_xy, float(goal.pose[2]), float(self.cfg.ordinal_search_m), offs
            )
            if new - old > SEARCH_REAIM_GAIN_M:
                self.log.info(
                    "goal %d: searching along %.0f deg now (was %.0f deg), to %s",
                    goal.goal_id,
                    math.degrees(end[2]),
                    math.degrees(goal.pose[2]),
                    np.round(end[:2], 2).tolist(),
                )
                goal.pose, goal.waypoint, goal.blocked_reason = end, None, ""
        origin = np.r_[goal.origin_xy, math.nan if goal.origin_yaw is None else goal.origin_yaw]
        trail, visited = self._whereabouts()
        try:
            out = self.resolver.resolve(
                phrase, self.objects, pose, grid, trail, visited, count_from=origin
            )
        except EncoderNotReadyError:  # a resumed search before the encoder loaded: next time
            return
        if isinstance(out, GoalRefused):
            if out.reason != goal.search_why:
                self.log.info("goal %d: still searching: %s", goal.goal_id, out.reason)
            goal.search_why = out.reason
            return
        obj = out.object
        if not view_odds_admit(obj, self.cfg.goals):
            # what a search finds is taken only once its views admit it: passers-by and wall
            # patches read as doors 3 times in 5 views were corridor_crowd's "second door"
            why = (
                f"the {goal.label} counted would be {obj.label} #{obj.id}, not certain yet: "
                f"detected on {int(getattr(obj, 'n_observations', 0))} of the "
                f"{int(getattr(obj, 'n_views', 0))} "
                "frames that had it in view"
            )
            if why != goal.search_why:
                self.log.info("goal %d: still searching: %s", goal.goal_id, why)
            goal.search_why = why
            return
        self.log.info(
            "goal %d: found the %s after %.1f m: %s #%d at %s (pose %s), %s",
            goal.goal_id,
            goal.label,
            self._searched_m(goal, pose),
            obj.label,
            int(obj.id),
            np.round(np.asarray(obj.position_m)[:2], 2).tolist(),
            np.round(out.pose, 2).tolist(),
            _evidence(obj),
        )
        self._log_object_map()
        goal.searching, goal.search_why = False, ""
        goal.object_id, goal.label = int(obj.id), str(obj.label)
        goal.object_xy = np.asarray(obj.position_m, float)[:2].copy()
        goal.pose, goal.pose_checked = np.asarray(out.pose, float), bool(out.pose_checked)
        goal.known_ids = out.match_ids
        goal.waypoint, goal.blocked_reason, goal.holding, goal.hold_since_ns = None, "", False, 0
        self.replanner.reset()
        self._save_goal()

    @staticmethod
    def _searched_m(goal: ActiveGoal, pose: np.ndarray) -> float:
        """How far along its way (to ``goal.pose``) a search has taken the robot."""
        if goal.origin_xy is None:
            return 0.0
        fwd = np.array([math.cos(goal.pose[2]), math.sin(goal.pose[2])])
        return max(0.0, float((pose[:2] - goal.origin_xy) @ fwd))

    def _goal_phrase(self, goal: ActiveGoal) -> TargetPhrase | None:
        """The goal's parsed target (a resumed goal's text parsed again)."""
        if goal.phrase is None:
            cmd = parse_command(goal.text, self.cfg.goals)
            if not isinstance(cmd, GoalCommand) or cmd.target is None:
                return None
            goal.phrase = cmd.target
        return goal.phrase

    def _look_round(self, text: str, ahead: bool = False) -> bool:
        """Start turning in place to look after ``text`` was refused: ``refused_look_turns``
        full turns, or with ``ahead`` a sweep of ``refused_look_ahead_deg`` either side and
        back; whether it is turning."""
        c = self.cfg
        now = self.now_ns()
        sweep = math.radians(c.refused_look_ahead_deg) if ahead else 0.0
        if self.goal is not None or self.pose is None:
            return False
        if (ahead and sweep <= 0) or (not ahead and c.refused_look_turns <= 0):
            return False
        if now < self.look_until_ns:
            # already turning: a command repeated does not extend it (a glance answers for
            # itself)
            return self.looking_round
        recent = (now - self.look_until_ns) / 1e9 < c.refused_look_again_s
        if text == self.looked_round_for and recent:
            return False  # it has looked round for this command: it stays facing ahead
        y0 = float(self.pose[2])
        if text != self.look_text:
            self._forget_glances()
            self.look_from_yaw = None
        else:  # after a glance for it: what it faced stays faced, its heading before counts
            self.look_hold_s, self.look_hold_until_ns = 0.0, 0
        self._keep_look_origin()
        self.look_yaws = look_headings(
            y0, sweep if ahead else c.refused_look_turns * 2.0 * math.pi, ahead
        )
        self.look_text = self.looked_round_for = text
        self.looking_round = True
        yaws = [y0, *self.look_yaws]
        angle = sum(abs(math.remainder(b - a, 2.0 * math.pi)) for a, b in itertools.pairwise(yaws))
        turn_s = angle / c.hold_look_yaw_rate_radps
        self.look_until_ns = now + int(c.refused_look_time_factor * turn_s * 1e9)
        self.log.info(
            "%s: turning through %.0f deg (%.1f s)",
            "too few of the kind asked for are known ahead: looking ahead"
            if ahead
            else "nothing of the kind asked for is mapped: looking round",
            math.degrees(angle),
            turn_s,
        )
        return True

    def _still_at(self, pose: np.ndarray, at: np.ndarray | None) -> bool:
        """Whether the robot at ``pose`` stands within ``arrived_here_m`` of ``at`` (where its
        last goal ended, or where its last look for a refused command began)."""
        here = self.cfg.arrived_here_m
        return (
            here is not None
            and at is not None
            and float(np.hypot(*(np.asarray(pose)[:2] - at))) <= here
        )

    def _keep_look_origin(self) -> None:
        """Where a look starts, the heading and place the robot has count as those it was
        asked from (``look_from_yaw``), unless a look for the command began here already."""
        assert self.pose is not None
        if self.look_from_yaw is None or not self._still_at(self.pose, self.look_from_xy):
            self.look_from_yaw, self.look_from_xy = float(self.pose[2]), self.pose[:2].copy()

    def _forget_glances(self) -> None:
        """No glance under way or made: a new look round, or a command taken, starts afresh."""
        self.look_hold_s, self.look_hold_until_ns, self.glanced_xy = 0.0, 0, []

    def _glance(self, text: str, glimpsed_m: np.ndarray, first: bool = False) -> np.ndarray | None:
        """Start turning to face the first object of ``glimpsed_m`` (the resolver's order:
        the nearest, weighted by the heading) within ``glance_range_m`` not yet faced for
        ``text``; its position (x, y), or None: no glance. ``first``: only on a command's
        first refusal, and only one within ``glance_first_deg`` of the way the robot faces;
        else only once it has looked round for the command."""
        c = self.cfg
        now = self.now_ns()
        if c.glance_range_m is None or self.goal is not None or self.pose is None:
            return None
        y0 = float(self.pose[2])
        if first:
            if c.glance_first_deg is None or text == self.look_text:
                return None
            if now < self.look_until_ns:
                return None  # another command's look under way: that one goes on
        elif text != self.look_text:
            return None  # it glances only where it has looked round for this command
        elif now < self.look_until_ns:  # under way
            return self.glanced_xy[-1] if self.glanced_xy and not self.looking_round else None
        elif len(self.glanced_xy) >= c.glance_max:
            return None
        here = self.pose[:2]
        faced = [] if first else self.glanced_xy
        for p in np.asarray(glimpsed_m, dtype=np.float64).reshape(-1, 3)[:, :2]:
            if not np.all(np.isfinite(p)) or float(np.hypot(*(p - here))) > c.glance_range_m:
                continue
            if any(float(np.hypot(*(p - q))) < GLANCE_SAME_M for q in faced):
                continue
            yaw = math.atan2(p[1] - here[1], p[0] - here[0])
            turn = math.remainder(yaw - y0, 2.0 * math.pi)
            if first and abs(turn) > math.radians(float(c.glance_first_deg)):
                continue
            break
        else:
            return None
        if first:
            self._forget_glances()
            self.look_text, self.look_from_yaw, self.look_from_xy = text, None, None
        self.looking_round = False
        self.look_yaws = [yaw]
        self._keep_look_origin()
        self.glanced_xy.append(p.copy())
        self.look_hold_s, self.look_hold_until_ns = c.glance_hold_s, 0
        turn_s = abs(turn) / c.hold_look_yaw_rate_radps
        self.look_until_ns = now + int(
            (c.refused_look_time_factor * turn_s + c.glance_hold_s + 1.0) * 1e9
        )
        self.log.info(
            "%r: refused with what the map holds only in part: turning %.0f deg to look at "
            "%s, for %.1f s",
            text,
            math.degrees(turn),
            np.round(p, 2).tolist(),
            c.glance_hold_s,
        )
        return p

    def _look_yaw_rate(self, yaw: float, now: int) -> float | None:
        """The in-place yaw rate of a look under way toward its next heading (0 while a glance
        holds its heading); None (and the look ended) once the robot has turned through them
        all."""
        while self.look_yaws:
            err = math.remainder(self.look_yaws[0] - yaw, 2.0 * math.pi)
            if abs(err) > LOOK_YAW_TOLERANCE_RAD:
                return math.copysign(self.cfg.hold_look_yaw_rate_radps, err)
            self.look_yaws.pop(0)
        if self.look_hold_s > 0:
            self.look_hold_until_ns = now + int(self.look_hold_s * 1e9)
            self.look_hold_s = 0.0
        if now < self.look_hold_until_ns:
            return 0.0
        self.look_until_ns = now
        self.log.info("the look is over: facing %.0f deg", math.degrees(yaw))
        return None

    def _whereabouts(self) -> tuple[np.ndarray, np.ndarray]:
        """The trail and the reached objects' places, (M, 2) and (K, 2), for the resolver."""
        trail = np.array(self.trail[:], dtype=np.float64).reshape(-1, 2)
        return trail, np.array(list(self.visited), dtype=np.float64).reshape(-1, 2)

    def _note_visited(self, goal: ActiveGoal) -> None:
        """Remember where a reached goal's object is (as mapped now), for "go back to"."""
        if goal.object_id is None:
            return  # the start pose: "come back" has its own intent
        obj = self._goal_object(goal)
        xy = obj.position_m[:2] if obj is not None else goal.object_xy
        if xy is not None:
            self.visited.append((float(xy[0]), float(xy[1])))

    def _end_goal(self, status: int, reason: str) -> None:
        self.mpc_blocked_since_ns = None
        self.standstill.reset()
        self.turn_held_since_ns = None
        self.mpc.turn_allowed = True
        if self.goal is None:
            return
        self.goal.status, self.goal.reason = status, reason
        self._save_goal()
        self.publish_status()
        self.log.info("goal %d ended: %s", self.goal.goal_id, reason)
        self.goal = None
        self.replanner.reset()

    # -- control --------------------------------------------------------------------------
    def _tell(self, what: str, state: str) -> None:
        """Log ``what``'s ``state`` when it changes (not at every tick): why a robot holds.

        A change within ``TELL_MIN_INTERVAL_S`` of the previous one of the same ``what`` (a
        condition flapping tick to tick) goes to the debug log, so the log stays readable.
        """
        last = self._told.get(what)
        if last is not None and last[0] == state:
            return
        now = self.now_ns()
        quick = last is not None and (now - last[1]) / 1e9 < TELL_MIN_INTERVAL_S
        self._told[what] = (state, now)
        self.log.log(
            logging.DEBUG if quick else logging.INFO,
            "%s: %s at %.2f s",
            what,
            state or "ok",
            now / 1e9,
        )

    def _publish_command(self, v: float, w: float) -> None:
        self.last_command = np.array([v, w])
        self.cmd_pub.publish(twist(self.now_ns(), v, w))

    def _pedestrians(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        a = self.agents
        if a is None or len(a.ids) == 0:
            return None, None
        n = self.cfg.mpc.horizon_steps
        if a.predictions_xy.shape[1] == 0:
            pred = np.repeat(a.positions_xy[:, None, :], n, axis=1)
        else:
            k = a.predictions_xy.shape[1]
            idx = np.minimum(np.arange(n), k - 1)
            pred = a.predictions_xy[:, idx, :]
        return pred, a.radii_m

    def control(self) -> None:
        now = self.now_ns()
        command = np.zeros(2)
        turning = False  # this tick's command is the MPC's turn on the spot to the path
        plan: PlanResult | None = None
        mpc_ok = True  # no MPC solution was rejected this tick
        goal = self.goal
        pose, view = self.pose, self.grid_view
        grid, unseen, grid_safety_cost = view if view is not None else (None, None, None)
        active = (
            goal is not None
            and pose is not None
            and grid is not None
            and now >= self.paused_until_ns
        )
        looking = not active and goal is None and pose is not None and now < self.look_until_ns
        if looking:
            assert pose is not None
            rate = self._look_yaw_rate(float(pose[2]), now)
            looking = rate is not None
            command = np.array([0.0, rate or 0.0])
        if active:
            assert goal is not None and pose is not None and grid is not None
            grid = self._goal_grid(goal, grid)
            if goal.searching and (now - goal.last_refresh_ns) / 1e9 >= self.cfg.goal_refresh_s:
                goal.last_refresh_ns = now
                self._search(goal, grid, pose)
            dist = float(np.hypot(*(goal.pose[:2] - pose[:2])))
            reached = dist <= self.cfg.goal_tolerance_m
            if reached and goal.searching:
                self._publish_command(0.0, 0.0)
                self._end_goal(GoalStatus.FAILED, self._search_failed(goal, pose))
                return
            if goal.object_id is not None and not goal.pose_checked:
                reached = False  # a provisional pose is never the goal: wait for the real one
            elif not reached and goal.object_id is not None:
                obj = self._goal_object(goal)
                reached = obj is not None and arrived_in_front(
                    obj, pose[:2], goal.pose[:2], self.cfg.arrive_near_pose_m, self.cfg.goals
                )
            if reached:
                self._publish_command(0.0, 0.0)
                self._note_visited(goal)
                self.arrived_xy = pose[:2].copy()
                self.arrived_yaw = goal.origin_yaw
                self._end_goal(GoalStatus.SUCCEEDED, f"reached the {goal.label}")
                return
            if (now - goal.started_ns) / 1e9 > self.cfg.goal_timeout_s:
                self._publish_command(0.0, 0.0)
                self._end_goal(
                    GoalStatus.FAILED,
                    "timed out"
                    + (f": {self._search_failed(goal, pose)}" if goal.searching else ""),
                )
                return
            self._refresh_goal_pose(goal, grid, pose, now)
            target = self._nav_target(goal, grid, pose, now)
            if target is None and self._fall_back_to_crossing(goal, grid, pose):
                grid = self._goal_grid(goal, grid)
                self._refresh_goal_pose(goal, grid, pose, now)
                target = self._nav_target(goal, grid, pose, now)
            if target is None:  # nothing on this map is nearer the pose: hold, let it change
                goal.last_path_ns = now
                self.status["plan"] = f"holding: {goal.blocked_reason}"
                self._tell("plan", self.status["plan"])
                if (now - goal.hold_since_ns) / 1e9 > self.cfg.blocked_goal_timeout_s:
                    self._publish_command(0.0, 0.0)
                    self._end_goal(
                        GoalStatus.FAILED,
                        f"no way on ({goal.blocked_reason}): {self._search_failed(goal, pose)}"
                        if goal.searching
                        else f"no reachable pose in front of the {goal.label}: "
                        f"{goal.blocked_reason}"
                        + (f" ({goal.no_pose_why})" if goal.no_pose_why else ""),
                    )
                    return
                plan = None
                if self.cfg.hold_look_sweep_deg > 0:
                    command = np.array([0.0, self._look_rate(goal, pose, now)])
            else:
                if goal.among_walkers:  # plan on, and keep the margin of, the map without them
                    grid = self._among_walkers_grid(grid)
                plan, decision = self.replanner.update(
                    grid.cost,
                    grid.signed_distance_m,
                    grid.resolution_m,
                    grid.origin_xy_m,
                    pose[:2],
                    target,
                    stamp_s=now / 1e9,
                )
            if plan is None or not plan.ok:
                self.mpc_blocked_since_ns = None  # holding, or no path: timed apart
            if plan is None:
                self.replanner.reset()
            elif plan.ok:
                self._tell("plan", "")
                goal.last_path_ns = now
                if decision.replan:
                    if decision.reason == "cheaper":
                        self.log.info(
                            "goal %d: a cheaper path than the one kept (periodic replan)",
                            goal.goal_id,
                        )
                    yaw = np.zeros(len(plan.path_xy))
                    self.global_pub.publish(msgs.to_path(now, "map", np.c_[plan.path_xy, yaw]))
                peds, radii = self._pedestrians()
                t_solve = time.perf_counter()
                res = self.mpc.solve(
                    pose,
                    self.velocity,
                    self._reference_path(
                        plan.path_xy,
                        grid,
                        pose,
                        to_pose=not goal.searching,
                    ),
                    grid.signed_distance_m,
                    grid.resolution_m,
                    grid.origin_xy_m,
                    peds,
                    radii,
                )
                command = res.command
                mpc_ok = res.ok
                turning = res.status == TURNING
                if res.ok:
                    self.mpc_blocked_since_ns = None
                elif self.mpc_blocked_since_ns is None:
                    self.mpc_blocked_since_ns = now
                told = "" if res.ok else f"braking ({res.status})"
                self._tell("mpc", res.status if turning else told)
                self.status["mpc solve_ms"] = f"{(time.perf_counter() - t_solve) * 1e3:.2f}"
                self.status["mpc status"] = res.status
                self.status["mpc min_curb_distance_m"] = f"{res.min_curb_distance_m:.3f}"
                st = res.states
                self.local_pub.publish(msgs.to_path(now, "map", st[:, :3]))
            else:
                self.status["plan"] = plan.reason
                self._tell("plan", plan.reason)
                if plan.reason == "goal not reachable from start":
                    goal.blocked_reason = plan.reason  # approach it next tick (_nav_target)
                if goal.last_path_ns == 0:
                    goal.last_path_ns = now
                if (now - goal.last_path_ns) / 1e9 > self.cfg.no_path_timeout_s:
                    self._publish_command(0.0, 0.0)
                    self._end_goal(GoalStatus.FAILED, f"no path: {plan.reason}")
                    return
        peds_bl = peds_r = None
        if self.agents is not None and len(self.agents.ids) and pose is not None:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            d = self.agents.positions_xy - pose[:2]
            peds_bl = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]
            peds_r = self.agents.radii_m
        out = self.safety.step(
            SafetyInputs(
                stamp_ns=now,
                command=command,
                odom_age_s=self._odom_age_s(now),
                # no /odom this tick, or no slam at all (its publisher token gone: a killed
                # slam stops the robot at every tick until a new one publishes, not only once)
                odom_late=self.odom_gate.late or self.odom_source.lost,
                map_age_s=self.map_in.age_s(now) if (active or looking) else 0.0,
                estop=self.estop,
                pose=pose,
                velocity=self.velocity,
                pedestrians_xy=peds_bl,
                pedestrian_radii_m=peds_r,
                grid_cost=grid_safety_cost if (grid is not None and (active or looking)) else None,
                grid_unseen=unseen if (active or looking) else None,
                grid_resolution_m=grid.resolution_m if grid is not None else 0.1,
                grid_origin_xy_m=grid.origin_xy_m if grid is not None else None,
                motion_blocked_s=(
                    (now - self.mpc_blocked_since_ns) / 1e9
                    if active and self.mpc_blocked_since_ns is not None
                    else 0.0
                ),
                wedged_s=self.standstill.seconds(now) if active else 0.0,
            )
        )
        moved = bool(np.any(np.abs(out.command) > STILL_COMMAND))
        held_back = bool(np.any(np.abs(command) > STILL_COMMAND)) and not moved
        self.standstill.tick(
            now,
            moved=moved,
            # with a plan to follow (a hold is timed apart): the plan failed, its solution was
            # rejected, or what it asked was held back by the safety layer
            blocked=active and plan is not None and (not plan.ok or not mpc_ok or held_back),
        )
        if out.state == SafetyState.RECOVERING or out.replan:
            self.mpc_blocked_since_ns = None  # backing up: the next wedge is timed anew
            self.standstill.reset()
            self.mpc.turn_allowed = True  # and, having moved, it may turn again
        self._watch_turn(turning, command, out.command, now)
        self.status["safety"] = out.state.value if hasattr(out.state, "value") else out.state
        self.level = WARN if out.state in (SafetyState.STOP, SafetyState.FAILED) else 0
        self.message = ", ".join(out.reasons)
        if active:  # numbers stripped: a pedestrian's distance changing is not news
            held = re.sub(r"[-+]?\d+(\.\d+)?", "#", self.message)
            self._tell("safety", f"{out.state.value} ({held})" if out.reasons else "")
        if out.replan:
            self.replanner.reset()
        if out.state == SafetyState.FAILED and self.goal is not None:
            # the reason says it: "stuck: recoveries exhausted" (not "stuck: stuck: ...")
            if self.goal.among_walkers:
                self._wait_for_people(self.goal, ", ".join(out.reasons), now)
            else:
                self._end_goal(GoalStatus.FAILED, ", ".join(out.reasons))
        self._publish_command(float(out.command[0]), float(out.command[1]))

    def _walker_radii(self, agents: Any) -> np.ndarray:
        """The tracked walkers' radii, ``SafetyConfig.pedestrian_radius_m`` where the tracker
        gives none (or a non-finite one)."""
        r = agents.radii_m
        return np.where(np.isfinite(r) & (r > 0), r, self.cfg.safety.pedestrian_radius_m)

    def _people_in_the_way(self, grid: Any, pose: np.ndarray, goal_xy: np.ndarray) -> bool:
        """Whether, with the tracked walkers gone from the grid (``without_walkers``), the
        robot could get nearer ``goal_xy`` than it is (``walker_clear_m``)."""
        a, c = self.agents, self.cfg
        if c.walker_clear_m is None or a is None or not len(a.ids):
            return False
        radii = self._walker_radii(a)
        margin = c.global_planner.curb_margin_m
        cost, sd = without_walkers(
            grid.cost,
            grid.signed_distance_m,
            grid.resolution_m,
            grid.origin_xy_m,
            a.positions_xy,
            radii + margin + c.walker_clear_m,
            margin,
        )
        ap = self.replanner.planner.approach(
            cost, sd, grid.resolution_m, grid.origin_xy_m, pose[:2], goal_xy
        )
        return ap.direct or ap.target_xy is not None

    def _among_walkers_grid(self, grid: Any) -> Any:
        """``grid`` with the tracked walkers' cells passable (``among_walkers``), made once
        per grid and walkers' message; ``grid`` itself with no walker tracked, or with
        ``among_walkers_clear_m`` None."""
        a, c = self.agents, self.cfg
        if c.among_walkers_clear_m is None or a is None or not len(a.ids):
            return grid
        if self._among is not None and self._among[0] is grid and self._among[1] is a:
            return self._among[2]
        radii = np.minimum(self._walker_radii(a), c.among_walkers_max_radius_m)
        radii = radii + c.among_walkers_clear_m
        among = among_walkers(grid, a.positions_xy, radii, c.among_walkers_cost, c.relief)
        self._among = (grid, a, among)
        return among

    def _approach_among_walkers(
        self, goal: ActiveGoal, grid: Any, pose: np.ndarray
    ) -> np.ndarray | None:
        """Where a goal held by people in the way heads on among them: its pose, or the point
        nearest it that the map without the walkers' cells lets the robot reach
        (``_among_walkers_grid``); None (the goal holds) when that map gives none either."""
        among = self._among_walkers_grid(grid)
        if among is grid:  # nobody tracked, nothing of theirs on the map, or the option off
            return None
        ap = self.replanner.planner.approach(
            among.cost,
            among.signed_distance_m,
            among.resolution_m,
            among.origin_xy_m,
            pose[:2],
            goal.pose[:2],
        )
        if not ap.direct and ap.target_xy is None:
            return None
        if not goal.among_walkers:
            self.log.info(
                "goal %d: people in the way at %s: going on among them%s",
                goal.goal_id,
                np.round(pose[:2], 2).tolist(),
                "" if ap.direct else f", towards {np.round(ap.target_xy, 2).tolist()}",
            )
        goal.among_walkers = True
        goal.waypoint = None if ap.direct else ap.target_xy
        goal.holding, goal.hold_since_ns = False, 0
        return goal.pose[:2] if ap.direct else ap.target_xy

    def _wait_for_people(self, goal: ActiveGoal, why: str, now: int) -> None:
        """A goal that went on among walkers and is stuck there ("recoveries exhausted") waits
        for them where it is, as a hold for people in the way does, rather than fail: it goes
        on again once the map, or the map without them, lets it nearer (the goal's own time
        limit still ends it). Among corridor_crowd's jam the robot backed up three times and
        the goal failed 88 and 110 s into its 120, in two runs."""
        self.log.info("goal %d: %s among people: waiting for them", goal.goal_id, why)
        self.safety.reset()
        goal.among_walkers, goal.waypoint = False, None
        goal.holding, goal.hold_since_ns = True, now
        goal.last_refresh_ns = goal.last_approach_ns = now

    def _walkers_near(self, pose: np.ndarray) -> bool:
        """Whether a tracked walker is within ``keep_right_walkers_within_m`` (False with
        ``keep_right_m`` None)."""
        a, c = self.agents, self.cfg
        if c.keep_right_m is None or a is None or not len(a.ids):
            return False
        d = np.hypot(*(a.positions_xy - pose[:2]).T)
        return bool(np.any(d <= c.keep_right_walkers_within_m))

    def _reference_path(
        self, path_xy: np.ndarray, grid: Any, pose: np.ndarray, to_pose: bool = True
    ) -> np.ndarray:
        """The path the MPC tracks: the plan, kept to its right in a narrow passage with a
        walker near (``keep_right_m``). A path towards a pose (``to_pose``) comes back onto
        the plan over its end; a search's keeps the lane to its end, where the next path goes
        on: its end is no place to be but the way on (in corridor_crowd's jam those paths, to
        the point nearest the search's end that the map let the robot reach, were a metre or
        two long, their taper and the lead-in took up all of them, and the robot kept no
        lane)."""
        c = self.cfg
        if not self._walkers_near(pose):
            return path_xy
        return keep_right(
            path_xy,
            grid.cost,
            grid.signed_distance_m,
            grid.resolution_m,
            grid.origin_xy_m,
            offset_m=c.keep_right_m,
            clearance_m=max(c.keep_right_clearance_m, c.global_planner.curb_margin_m),
            below_width_m=c.keep_right_below_width_m,
            taper_m=c.keep_right_taper_m if to_pose else 0.0,
            lethal_cost=c.global_planner.lethal_cost,
            step_height_m=grid.step_height_m,
            min_height_m=c.keep_right_wall_height_m,
            robot_xy=pose[:2],
            ramp_in_m=c.keep_right_ramp_in_m,
        )

    def _search_failed(self, goal: ActiveGoal, pose: np.ndarray) -> str:
        """Why a search ended without its object: how far it looked, and what it found."""
        return f"searched {self._searched_m(goal, pose):.1f} m ahead: {goal.search_why}"

    def _watch_turn(self, turning: bool, wanted: np.ndarray, sent: np.ndarray, now: int) -> None:
        """End the MPC's turns on the spot for this goal once the safety layer has held one
        for ``turn_held_timeout_s`` (``MpcController.turn_allowed``)."""
        held = turning and abs(float(wanted[1])) > 1e-3 and abs(float(sent[1])) < 1e-3
        if not held:
            self.turn_held_since_ns = None
            return
        if self.turn_held_since_ns is None:
            self.turn_held_since_ns = now
        elif (now - self.turn_held_since_ns) / 1e9 >= self.cfg.turn_held_timeout_s:
            self.turn_held_since_ns = None
            self.mpc.turn_allowed = False
            self.mpc.reset()
            self.log.info(
                "turn on the spot to the path held by the safety layer for %.1f s: the MPC "
                "drives the path as it solves it",
                self.cfg.turn_held_timeout_s,
            )

    def _look_rate(self, goal: ActiveGoal, pose: np.ndarray, now: int) -> float:
        """In-place yaw rate while holding (``hold_look_sweep_deg``)."""
        c = self.cfg
        d = goal.pose[:2] - pose[:2]
        bearing = math.atan2(float(d[1]), float(d[0])) if np.hypot(*d) > 0.05 else pose[2]
        return look_yaw_rate(
            float(pose[2]),
            bearing,
            (now - goal.hold_since_ns) / 1e9,
            math.radians(c.hold_look_sweep_deg),
            c.hold_look_period_s,
            c.hold_look_yaw_rate_radps,
        )

    def _nav_target(
        self, goal: ActiveGoal, grid: Any, pose: np.ndarray, now: int
    ) -> np.ndarray | None:
        """Where the global planner plans to: the goal, the reachable point nearest it, or None.

        A goal beyond the local map (a provisional pose, or a far one), one the map now shows
        blocked, or one cut off from the robot's passable component is approached through the
        point of that component nearest to it (``GlobalPlanner.approach``), chosen again at
        each goal refresh or when the robot comes within 1.5 m of it. None when no point is
        nearer the goal than the robot already is: the robot holds there (the caller times
        the hold) while ``_refresh_goal_pose`` looks for another pose in the band.
        """
        gp = self.replanner.planner
        refresh = goal.last_refresh_ns == now or (
            (now - goal.last_approach_ns) / 1e9 >= self.cfg.goal_refresh_s
        )
        if not refresh and not goal.blocked_reason and self._passable_at(grid, goal.pose[:2]):
            return goal.pose[:2]
        wp = goal.waypoint
        to_wp = math.inf if wp is None else float(np.hypot(*(wp - pose[:2])))
        near = to_wp < 1.5
        # going on among walkers, the way is chosen again at each refresh, or on reaching
        # its point: each tick within 1.5 m of it, as a waypoint is, it went back and forth
        # between that and a hold as the walkers tracked changed (corridor_crowd)
        if goal.among_walkers and not refresh and to_wp >= AMONG_WALKERS_REACHED_M:
            return goal.pose[:2] if wp is None else wp
        if refresh or near or (wp is None and not goal.holding):
            goal.last_approach_ns = now
            ap = gp.approach(
                grid.cost,
                grid.signed_distance_m,
                grid.resolution_m,
                grid.origin_xy_m,
                pose[:2],
                goal.pose[:2],
            )
            if ap.direct:
                goal.waypoint, goal.holding, goal.hold_since_ns = None, False, 0
                goal.blocked_reason = ""
                goal.among_walkers = False
                return goal.pose[:2]
            goal.blocked_reason = ap.reason
            # only a hold asks who blocks (this runs each tick near a waypoint)
            people = (
                goal.holding or goal.among_walkers or ap.target_xy is None
            ) and self._people_in_the_way(grid, pose, goal.pose[:2])
            if people:
                way = self._approach_among_walkers(goal, grid, pose)
                if way is not None:
                    return way
            goal.among_walkers = False
            if goal.holding and not goal.searching and goal.pose_checked and not people:
                # a hold ends only when the pose itself (or a new one) is reachable: a robot
                # that wanders to each new "nearest point" of a noisy map drives into the
                # parts of it that are wrong (a blind start area beside a curb). A search's
                # end lies beyond the map, a pose not yet checked on the map is a guess from
                # the object's bearing (along a wall, often inside the margin: corridor_crowd's
                # second door), and people move on: it goes on as soon as the map lets it
                # nearer
                return None
            goal.waypoint = ap.target_xy
            if ap.target_xy is None:
                if not goal.holding:
                    self.log.info(
                        "goal %d: holding at %s, nothing nearer the pose %s on this map (%s)%s",
                        goal.goal_id,
                        np.round(pose[:2], 2).tolist(),
                        np.round(goal.pose[:2], 2).tolist(),
                        ap.reason,
                        ": people in the way" if people else "",
                    )
                if not goal.holding or people:  # waiting for people is not a blocked goal
                    goal.hold_since_ns = now
            goal.holding = ap.target_xy is None
            if not goal.holding:
                goal.hold_since_ns = 0
        return None if goal.holding else goal.waypoint

    def _level_of(self, grid: Any, xy: np.ndarray, ground_z_m: float) -> bool:
        """Whether the ground under ``xy`` is on the robot's level (unknown height: yes)."""
        cell = np.floor((np.asarray(xy)[:2] - grid.origin_xy_m) / grid.resolution_m).astype(int)
        ny, nx = grid.cost.shape
        if not (0 <= cell[0] < nx and 0 <= cell[1] < ny):
            return True
        z = float(grid.elevation_m[cell[1], cell[0]])
        return not math.isfinite(z) or abs(z - ground_z_m) <= self.cfg.goals.level_step_m

    def _goal_object(self, goal: ActiveGoal) -> Any | None:
        """The object map's current instance of the goal's object, if it still holds it."""
        if goal.object_id is None:
            return None
        return next((o for o in self.objects if int(o.id) == goal.object_id), None)

    def _passable_at(self, grid: Any, xy: np.ndarray) -> bool:
        """Whether the cell under ``xy`` is one the global planner may use (False off the map)."""
        cell = np.floor((np.asarray(xy)[:2] - grid.origin_xy_m) / grid.resolution_m).astype(int)
        ny, nx = grid.cost.shape
        if not (0 <= cell[0] < nx and 0 <= cell[1] < ny):
            return False
        return bool(
            self.replanner.planner.passable(
                grid.cost[cell[1], cell[0]], grid.signed_distance_m[cell[1], cell[0]]
            )
        )

    def _refresh_goal_pose(self, goal: ActiveGoal, grid: Any, pose: np.ndarray, now: int) -> None:
        """Move the standoff pose when the target's estimate moved, the pose became blocked, or
        the current map holds a pose nearer the object (``GoalConfig.closer_pose_m``).

        The object map refines an object's position as the robot comes closer, and the
        traversability map fills in around the goal: a pose made from the first sighting can end
        up inside the curb margin or in front of where the object is not. At most once per
        ``goal_refresh_s``, the pose is made again for the same object on the current map.
        """
        if goal.object_id is None or (now - goal.last_refresh_ns) / 1e9 < self.cfg.goal_refresh_s:
            return
        goal.last_refresh_ns = now
        self._rematch_goal(goal, grid, pose)
        obj = self._goal_object(goal)
        if obj is None:
            return
        xy = np.asarray(obj.position_m, float)[:2]
        moved = goal.object_xy is None or float(np.hypot(*(xy - goal.object_xy))) > 0.3
        # blocked: on a cell the planner may not use, or cut off from the robot (last approach)
        blocked = not self._passable_at(grid, goal.pose[:2]) or goal.blocked_reason == (
            "goal not reachable from start"
        )
        gz = getattr(self, "ground_z_m", None)
        new, goal.no_pose_why = standoff_search(obj, pose[:2], grid, self.cfg.goals, gz)
        # a pose on another level than the robot (the road below the curb) is replaced by one
        # on its own level as soon as there is one
        level = new is not None and gz is not None and self._level_of(grid, new, gz)
        off_level = level and not self._level_of(grid, goal.pose, gz)
        closer = (
            new is not None
            and goal.pose_checked
            and standoff_distance(obj, new[:2])
            < standoff_distance(obj, goal.pose[:2]) - self.cfg.goals.closer_pose_m
        )
        if not (moved or blocked or closer or off_level or not goal.pose_checked):
            return
        if new is None:
            if not goal.pose_checked and float(np.hypot(*(xy - goal.object_xy))) > 0.3:
                # still unmapped, but the object's estimate moved: head for where it is now
                nominal = standoff_pose(obj, pose[:2], None, self.cfg.goals)
                if nominal is not None:
                    goal.pose, goal.object_xy = nominal, xy.copy()
            return
        if not goal.pose_checked:
            self.log.info("goal %d: pose checked on the map", goal.goal_id)
        goal.pose_checked = True
        goal.object_xy = xy.copy()
        if blocked or closer or off_level or float(np.hypot(*(new[:2] - goal.pose[:2]))) > 0.2:
            why = (
                "blocked"
                if blocked
                else "closer"
                if closer
                else "another level"
                if off_level
                else "target moved"
            )
            self.log.info("goal %d: new pose %s (%s)", goal.goal_id, np.round(new, 2).tolist(), why)
            goal.pose = new
            goal.waypoint, goal.blocked_reason = None, ""

    def _rematch_goal(self, goal: ActiveGoal, grid: Any, pose: np.ndarray) -> None:
        """Switch the goal to a better object when the object map has changed its mind.

        The first match was made on a map from a few frames far away; ``reresolve`` keeps the
        current object while it is still among the best matches of the phrase.
        """
        phrase = self._goal_phrase(goal)  # a resumed goal: its text parsed again
        if phrase is None:
            return
        origin = goal.origin_xy if goal.origin_xy is not None else pose[:2]
        try:
            trail, visited = self._whereabouts()
            new = self.resolver.reresolve(
                phrase,
                self.objects,
                origin,
                pose[:2],
                goal.object_id,
                grid,
                trail,
                visited,
                goal.origin_yaw,
                goal.known_ids if goal.origin_xy is not None else None,
                np.array(goal.left_xy).reshape(-1, 2),
                goal.label,
            )
        except EncoderNotReadyError:  # a resumed goal before the encoder loaded: next time
            return
        if new is None or new.object is None:
            return
        obj = new.object
        self.log.info(
            "goal %d: target now %s #%d at %s (was #%s), pose %s, %s",
            goal.goal_id,
            obj.label,
            int(obj.id),
            np.round(np.asarray(obj.position_m)[:2], 2).tolist(),
            goal.object_id,
            np.round(new.pose, 2).tolist(),
            _evidence(obj),
        )
        goal.known_ids |= new.match_ids
        if goal.object_xy is not None:
            goal.left_xy.append(goal.object_xy.copy())
        goal.object_id = int(obj.id)
        goal.label = str(obj.label)
        goal.object_xy = np.asarray(obj.position_m, float)[:2].copy()
        goal.pose = np.asarray(new.pose, float)
        goal.pose_checked = bool(new.pose_checked)
        goal.waypoint = None
        self._save_goal()

    def publish_status(self) -> None:
        g = self.goal
        if g is None:
            return
        self._save_goal()  # at the status rate: the saved time says "still active as of"
        dist = float("nan")
        if self.pose is not None:
            dist = float(np.hypot(*(g.pose[:2] - self.pose[:2])))
        q = np.array([0.0, 0.0, math.sin(g.pose[2] / 2), math.cos(g.pose[2] / 2)])
        self.status_pub.publish(
            GoalStatus(
                header=msgs.header(self.now_ns(), "map"),
                goal_id=g.goal_id,
                text=g.text,
                status=g.status,
                reason=g.reason,
                target_label=g.label,
                target_pose=msgs.to_pose(np.r_[g.pose[:2], 0.0], q),
                progress=0.0,
                distance_remaining_m=dist,
            )
        )


def _load_text_encoder() -> Any:
    from perception.text import load_text_encoder

    return load_text_encoder()


def main(argv: list[str] | None = None) -> int:
    def build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Node:
        assert isinstance(cfg, PlannerNodeConfig)
        state = args.out / "planner_state.json" if args.out else None
        return PlannerNode(cfg, bus_cfg, args.use_sim_time, state_path=state)

    return node_main("planner", PlannerNodeConfig, build, argv, __doc__)


if __name__ == "__main__":
    exit_process(main())
