"""Standoff poses that stay reachable, and the planner's approach to a blocked goal.

Pure cores on small synthetic grids: ``standoff_pose`` (clearance preference, reachability
through unknown cells, a blocked pose moved), ``GlobalPlanner.approach`` (plan to the goal,
to the nearest reachable point, or hold), and the planner node's hold-then-fail logic on
those cores.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from planning.global_planner import (
    GlobalPlanner,
    PlannerConfig,
    Replanner,
    escape_cell,
    fill_blind_zone,
    mark_unknown_steps,
)
from planning.goals import GoalConfig, arrived_in_front, standoff_distance, standoff_pose
from planning.objects import ObjectInstance
from planning.planner_node import ActiveGoal, PlannerNode, PlannerNodeConfig
from planning.traversability import GridLayers, signed_distance
from tests.planning.test_global_planner import sidewalk_grid
from tests.planning.test_goals import make_grid

RES = 0.1


def make_object(x: float, y: float, size: float = 0.4, label: str = "door") -> ObjectInstance:
    return ObjectInstance(
        id=1,
        label=label,
        score=1.0,
        position_m=np.array([x, y, 1.0]),
        extent_m=np.array([size, size, 2.0]),
        embedding=np.zeros(384, np.float32),
        n_observations=10,
        last_seen_ns=0,
    )


def cell_sd(grid: GridLayers, xy: np.ndarray) -> float:
    ix, iy = (np.floor(np.asarray(xy)[:2] / RES)).astype(int)
    return float(grid.signed_distance_m[iy, ix])


def test_standoff_prefers_a_pose_clear_of_the_margin_edge():
    # a 1.3 m walkway (y in [1.0, 2.3]) towards a door at its end: cells with sd >= 0.45
    # exist only in a 0.4 m strip, and one side of the walkway sits right on the margin
    untrav = np.ones((40, 100), dtype=bool)
    untrav[10:23, :80] = False
    grid = make_grid(untrav)
    cfg = GoalConfig()
    door = make_object(8.3, 1.65)
    pose = standoff_pose(door, np.array([1.0, 1.65]), grid, cfg)
    assert pose is not None
    assert cell_sd(grid, pose) >= cfg.curb_margin_m + cfg.pose_clearance_m - 1e-6
    assert cfg.standoff_m <= standoff_distance(door, pose[:2]) <= cfg.max_standoff_m
    # without the preference the nearest band wins even on the margin's edge
    edge = standoff_pose(
        door, np.array([1.0, 1.65]), grid, cfg.model_copy(update={"pose_clearance_m": 0.0})
    )
    assert edge is not None
    assert cell_sd(grid, edge) >= cfg.curb_margin_m


def test_standoff_reachable_through_unknown_cells_as_the_planner_plans():
    # open ground; a 1 m band of unknown cells between the robot and the object's side
    untrav = np.zeros((60, 120), dtype=bool)
    untrav[:, :2] = untrav[:, -2:] = True
    unknown = np.zeros_like(untrav)
    unknown[:, 40:50] = True
    grid = make_grid(untrav, unknown=unknown)
    obj = make_object(9.0, 3.0)
    robot = np.array([1.0, 3.0])
    cfg = GoalConfig()
    pose = standoff_pose(obj, robot, grid, cfg)
    assert pose is not None
    # the global planner does reach it
    gp = GlobalPlanner(PlannerConfig())
    res = gp.plan(grid.cost, grid.signed_distance_m, RES, grid.origin_xy_m, robot, pose[:2])
    assert res.ok, res.reason
    # the pose itself is a known cell; with unknown cells not linking, it is cut off
    ix, iy = (np.floor(pose[:2] / RES)).astype(int)
    assert np.isfinite(grid.cost[iy, ix])
    strict = cfg.model_copy(update={"connect_through_unknown": False})
    far_side = standoff_pose(obj, robot, grid, strict)
    assert far_side is None or far_side[0] < 4.0  # only a pose on the robot's side of the gap


def test_blocked_pose_is_moved_while_the_band_has_another_reachable_pose():
    untrav = np.zeros((60, 120), dtype=bool)
    untrav[:5, :] = untrav[55:, :] = True
    obj = make_object(6.0, 3.0)
    robot = np.array([1.0, 3.0])
    cfg = GoalConfig()
    grid = make_grid(untrav)
    first = standoff_pose(obj, robot, grid, cfg)
    assert first is not None
    # a crowd (lethal blob) now stands on the first pose and all around it
    blocked = untrav.copy()
    cx, cy = np.floor(first[:2] / RES).astype(int)
    blocked[cy - 6 : cy + 7, cx - 6 : cx + 7] = True
    grid2 = make_grid(blocked)
    second = standoff_pose(obj, robot, grid2, cfg)
    assert second is not None
    assert np.hypot(*(second[:2] - first[:2])) > 0.5
    assert cell_sd(grid2, second) >= cfg.curb_margin_m
    gp = GlobalPlanner(PlannerConfig())
    res = gp.plan(grid2.cost, grid2.signed_distance_m, RES, grid2.origin_xy_m, robot, second[:2])
    assert res.ok, res.reason
    # the object walled in on every side: no pose, and the caller is told so (None)
    walled = untrav.copy()
    walled[10:50, 35:85] = True
    walled[14:46, 39:81] = False
    assert standoff_pose(obj, robot, make_grid(walled), cfg) is None


def test_approach_plans_direct_heads_nearest_or_holds():
    untrav = np.zeros((40, 120), dtype=bool)
    untrav[:, 70:74] = True  # a wall across the walkway at x = 7.0 .. 7.4
    grid = make_grid(untrav)
    gp = GlobalPlanner(PlannerConfig())
    args = (grid.cost, grid.signed_distance_m, RES, grid.origin_xy_m)
    direct = gp.approach(*args, np.array([1.0, 2.0]), np.array([5.0, 2.0]))
    assert direct.direct and np.allclose(direct.target_xy, [5.0, 2.0])
    # beyond the wall: cut off; the nearest reachable point lies in front of the wall
    cut = gp.approach(*args, np.array([1.0, 2.0]), np.array([9.0, 2.0]))
    assert not cut.direct and cut.reason == "goal not reachable from start"
    assert cut.target_xy is not None
    assert 6.3 <= cut.target_xy[0] <= 6.6 and abs(cut.target_xy[1] - 2.0) < 0.2
    # inside the wall's margin: blocked, same nearest point
    blk = gp.approach(*args, np.array([1.0, 2.0]), np.array([7.2, 2.0]))
    assert not blk.direct and blk.reason == "goal inside the curb margin or blocked"
    # the robot already at that point: nothing nearer, hold
    hold = gp.approach(*args, cut.target_xy, np.array([9.0, 2.0]))
    assert not hold.direct and hold.target_xy is None


class _Log:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def info(self, msg: str, *args: object) -> None:
        self.lines.append(msg % args)


def _node(cfg: PlannerNodeConfig) -> PlannerNode:
    """The planner node's goal logic without a bus: only the attributes it uses."""
    node = PlannerNode.__new__(PlannerNode)
    node.cfg = cfg
    node.replanner = Replanner(GlobalPlanner(cfg.global_planner))
    node.log = _Log()  # type: ignore[assignment]
    node.objects, node.agents = [], None
    node._crossing = node._among = None
    node.trail, node.visited = [], []
    return node


def test_node_holds_at_the_nearest_point_then_resumes_when_the_pose_clears():
    logging.getLogger("planning").setLevel(logging.WARNING)
    cfg = PlannerNodeConfig()
    node = _node(cfg)
    untrav = np.zeros((40, 120), dtype=bool)
    untrav[:, 70:74] = True
    grid = make_grid(untrav)
    goal = ActiveGoal(1, "go to the door", "door", np.array([9.0, 2.0, 0.0]), 0)
    robot = np.array([1.0, 2.0, 0.0])
    t = 1_000_000_000
    # between refreshes a passable pose is planned to directly; the plan's failure
    # ("goal not reachable from start") makes the next tick approach it
    goal.last_approach_ns = t
    assert np.allclose(node._nav_target(goal, grid, robot, t), goal.pose[:2])
    goal.blocked_reason = "goal not reachable from start"
    wp = node._nav_target(goal, grid, robot, t)
    assert wp is not None and 6.3 <= wp[0] <= 6.6 and not goal.holding
    assert goal.blocked_reason == "goal not reachable from start"
    # at the nearest point: hold, and say why
    at = np.r_[wp, 0.0]
    goal.last_refresh_ns = 2 * t
    assert node._nav_target(goal, grid, at, 2 * t) is None
    assert goal.holding and goal.hold_since_ns == 2 * t
    assert any("holding" in line for line in node.log.lines)
    # holding, it turns to look: here the pose lies straight ahead, so first not at all, then
    # the sweep turns it left (a quarter period on, the look direction is 40 deg left)
    assert node._look_rate(goal, at, 2 * t) == 0.0
    quarter = 2 * t + int(cfg.hold_look_period_s / 4 * 1e9)
    assert node._look_rate(goal, at, quarter) == pytest.approx(cfg.hold_look_yaw_rate_radps)
    # the wall opens (the crowd walked on): the next refresh plans to the pose again
    grid_open = make_grid(np.zeros_like(untrav))
    goal.last_refresh_ns = 3 * t
    target = node._nav_target(goal, grid_open, at, 3 * t)
    assert target is not None and np.allclose(target, goal.pose[:2])
    assert not goal.holding and goal.hold_since_ns == 0 and goal.blocked_reason == ""


def test_a_hold_for_a_pose_not_checked_on_the_map_goes_on_as_the_map_lets_it():
    # a 1.8 m corridor (walls beyond y = +-0.9); the door's pose is still the guess made from
    # its bearing, 0.3 m from the wall (inside the curb margin), beyond a patch that blocks
    # the corridor. Held at the patch, the robot goes on once the patch lies further on: a
    # checked pose waits to be reachable itself, a guess does not
    logging.getLogger("planning").setLevel(logging.WARNING)
    node = _node(PlannerNodeConfig())
    walls = np.zeros((40, 120), dtype=bool)
    walls[:11, :] = True
    walls[29:, :] = True
    blocked = walls.copy()
    blocked[:, 28:31] = True  # x 2.8-3.1
    further = walls.copy()
    further[:, 58:61] = True  # x 5.8-6.1
    here = np.array([2.2, 0.0, 0.0])
    t = 1_000_000_000
    for checked in (False, True):
        goal = ActiveGoal(1, "go to the second door", "door", np.array([7.4, -0.6, 0.0]), 0)
        goal.object_id, goal.pose_checked = 5, checked
        goal.last_refresh_ns = t
        grid = make_grid(blocked, origin=(0.0, -2.0))
        assert node._nav_target(goal, grid, here, t) is None and goal.holding
        goal.last_refresh_ns = 2 * t
        wp = node._nav_target(goal, make_grid(further, origin=(0.0, -2.0)), here, 2 * t)
        if checked:
            assert wp is None and goal.holding
        else:
            assert wp is not None and 5.0 < wp[0] < 5.9 and not goal.holding


def test_start_escape_skips_specks_and_standoff_agrees_with_the_planner():
    # the robot stands inside the margin at the end of a walkway strip; a two-cell passable
    # speck lies nearer to it than the strip: the escape must take the strip
    free = np.zeros((21, 41), dtype=bool)
    free[10, 0:15] = True  # the strip, ending 5 cells west of the robot
    free[9:11, 14] = True
    free[11, 22] = free[12, 23] = True  # a speck 2-3 cells away
    s = np.array([20, 10])
    esc = escape_cell(free, s, 10)
    assert esc is not None and esc[0] == 14
    # only the speck near: it is taken rather than nothing
    only = np.zeros_like(free)
    only[11, 22] = True
    assert np.array_equal(escape_cell(only, s, 10), [22, 11])
    assert escape_cell(np.zeros_like(free), s, 10) is None


def test_unknown_cells_across_a_step_become_untraversable():
    # sidewalk (z = 0.12) above y = 2.0, road (z = 0) below y = 1.6; the curb's face between
    # them is a LiDAR shadow (unknown); an unseen patch on the level sidewalk stays unknown
    cost = np.full((40, 60), 0.1)
    elev = np.zeros((40, 60))
    elev[20:, :] = 0.12
    cost[16:20, :] = np.nan
    cost[30:33, 10:13] = np.nan
    elev[np.isnan(cost)] = np.nan
    out, mark = mark_unknown_steps(cost, elev, RES, 0.07, 0.3)
    # the shadow is closed along its whole length (its middle rows see both levels)
    assert mark[16:20, :].any(axis=0).all() and np.all(out[mark] == 1.0)
    assert not mark[np.isfinite(cost)].any()  # observed cells are left as they were
    assert not mark[30:33, 10:13].any() and np.isnan(out[30:33, 10:13]).all()
    # the planner no longer plans from the sidewalk over the curb to the road
    untrav = np.isfinite(out) & (out >= 1.0)
    sd = signed_distance(untrav, RES, 5.0)
    gp = GlobalPlanner(PlannerConfig())
    res = gp.plan(out, sd, RES, np.zeros(2), np.array([3.0, 3.0]), np.array([3.0, 0.5]))
    assert not res.ok
    flat = gp.plan(
        cost,
        signed_distance(cost >= 1.0, RES, 5.0),
        RES,
        np.zeros(2),
        np.array([3.0, 3.0]),
        np.array([3.0, 0.5]),
    )
    assert flat.ok  # without the marking the same query crosses the shadow
    # the kerbstone: the sidewalk's edge beside the shadow, 0.15 m of it, is marked too (the
    # step the shadow stands for is the stone's outer face), and nothing on the road side
    stone, smark = mark_unknown_steps(cost, elev, RES, 0.07, 0.3, stone_m=0.15)
    assert (smark & ~mark)[20:22, :].all() and not (smark & ~mark)[22:, :].any()
    assert not (smark & ~mark)[:16, :].any() and np.all(stone[smark] == 1.0)
    assert not smark[30:33, 10:13].any()


def test_a_walkers_foot_is_no_level_for_a_curb_shadow():
    # a level sidewalk (z = 0) with unknown cells round a foot mapped as ground 0.11 m up
    # (2 x 2 cells): without the level rule the unknown cells between them are a curb's
    # shadow; with it the foot is no surface, and the real curb shadow is still closed
    cost = np.full((40, 60), 0.1)
    elev = np.zeros((40, 60))
    elev[:10, :] = -0.12  # the road below y = 1.0
    cost[10:13, :] = np.nan  # the curb's shadow
    cost[22:30, 20:30] = np.nan  # unseen sidewalk round the foot
    cost[25:27, 24:26] = 0.1
    elev[25:27, 24:26] = 0.11
    elev[np.isnan(cost)] = np.nan
    _, loose = mark_unknown_steps(cost, elev, RES, 0.07, 0.3)
    assert loose[22:30, 20:30].any()
    _, level = mark_unknown_steps(cost, elev, RES, 0.07, 0.3, min_level_cells=6)
    assert not level[22:30, 20:30].any()
    assert level[10:13, :].any(axis=0).all()
    assert np.array_equal(level[10:13, :], loose[10:13, :])


def test_a_wall_face_is_no_level_for_a_curb_shadow():
    # a corridor floor (z = 0) below y = 2.0 and a wall's face above y = 2.4, whose cells the
    # camera's free view of the floor kept traversable: their returns, 0.4-1.2 m up, spread
    # 0.25 m round a 0.75 m mean. The unknown strip between them is no curb's shadow: the
    # face is no surface. A real curb's shadow (smooth levels) is still closed.
    cost = np.full((40, 60), 0.1)
    elev = np.zeros((40, 60))
    rough = np.full((40, 60), 0.01)
    cost[20:24, :30] = np.nan  # between the floor and the wall's face
    elev[24:, :30] = 0.75
    rough[24:, :30] = 0.25
    cost[20:24, 30:] = np.nan  # a curb's shadow, its sidewalk 0.12 m up
    elev[24:, 30:] = 0.12
    elev[np.isnan(cost)] = np.nan
    _, loose = mark_unknown_steps(cost, elev, RES, 0.07, 0.3, min_level_cells=6)
    assert loose[20:24, :26].any(axis=0).all()
    _, smooth = mark_unknown_steps(
        cost, elev, RES, 0.07, 0.3, min_level_cells=6, roughness_m=rough, max_roughness_m=0.15
    )
    assert not smooth[:, :26].any()
    assert smooth[20:24, 34:].any(axis=0).all()
    assert np.array_equal(smooth[:, 34:], loose[:, 34:])
    # unknown spread (NaN) counts as smooth
    _, unknown = mark_unknown_steps(
        cost, elev, RES, 0.07, 0.3, roughness_m=np.full((40, 60), np.nan), max_roughness_m=0.15
    )
    assert np.array_equal(unknown, mark_unknown_steps(cost, elev, RES, 0.07, 0.3)[1])


def test_standoff_prefers_the_robots_level_over_the_road():
    # the robot on a sidewalk (z = 0.12, y >= 3.2); a post on the road below it (z = 0, its
    # curb not mapped): the nearest band around the post lies on the road, off the robot's
    # level; given the robot's ground height, the pose is on the sidewalk
    grid = make_grid(np.zeros((60, 120), dtype=bool))
    elev = np.zeros(grid.cost.shape, np.float32)
    elev[32:, :] = 0.12
    grid.elevation_m = elev
    post = make_object(6.0, 2.0, size=0.2, label="lamp post")
    robot = np.array([1.0, 4.0])
    cfg = GoalConfig()
    anywhere = standoff_pose(post, robot, grid, cfg)
    assert anywhere is not None and anywhere[1] < 3.2
    on_level = standoff_pose(post, robot, grid, cfg, ground_z_m=0.12)
    assert on_level is not None and on_level[1] >= 3.2
    assert standoff_distance(post, on_level[:2]) <= cfg.max_standoff_m


def test_blind_zone_continues_a_curb_seen_only_ahead():
    # a curb strip at y = -0.8 seen only ahead of the robot (x > 3.6): flagged as curb it is
    # continued through the disc; an unflagged wall seen the same way is not
    res, origin, cost, cx, cy = sidewalk_grid()
    strip = (cy >= -0.9) & (cy < -0.7)
    ahead = cx > 3.6
    cost[np.ix_(strip, ahead)] = 1.0
    blind = np.hypot(cx[None, :], cy[:, None]) <= 3.5
    cost[blind] = np.nan
    cost[np.ix_(np.ones(120, bool), cx < -3.6)] = np.nan  # nothing seen behind the robot
    curb = np.zeros(cost.shape, dtype=bool)
    curb[np.ix_(strip, ahead)] = True
    flagged, _ = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3, curb_mask=curb)
    plain, _ = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3)
    near = np.abs(cx) < 3.0
    assert np.all(flagged[np.ix_(strip, near)] >= 1.0)
    assert np.all(plain[np.ix_(strip, near)] < 1.0)


def test_a_flagged_trail_on_level_ground_is_no_curb_to_continue():
    # campus_crowd: walkers' feet along the sidewalk left a thin line of flagged "step" cells
    # 4-6 m ahead, on level ground; continued as a curb through the blind disc it ran 0.2 m
    # behind the robot, which then stood inside its margin with no way out. A curb parts two
    # ground levels: the same line with the road 0.12 m lower on one side is continued.
    res, origin, cost, cx, cy = sidewalk_grid()
    line = (cx >= -0.1) & (cx < 0.1)
    ahead = (cy > 3.6) & (cy < 5.8)
    cost[np.ix_(ahead, line)] = 1.0
    flags = np.zeros(cost.shape, dtype=bool)
    flags[np.ix_(ahead, line)] = True
    blind = np.hypot(cx[None, :], cy[:, None]) <= 3.5
    cost[blind] = np.nan
    level = np.where(np.isfinite(cost), 0.0, np.nan)
    stepped = np.where(np.isfinite(cost) & (cx[None, :] < -0.1), -0.12, level)
    beside = np.abs(cy) < 3.0
    for elevation, continued in ((level, False), (stepped, True)):
        out, _ = fill_blind_zone(
            cost,
            res,
            origin,
            np.zeros(2),
            3.5,
            0.3,
            curb_mask=flags,
            elevation_m=elevation,
            min_curb_step_m=0.07,
        )
        assert np.all(out[np.ix_(beside & (np.abs(cy) > 0.7), line)] >= 1.0) == continued
    # no elevation given: flagged cells are a curb, as before
    out, _ = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3, curb_mask=flags)
    assert np.all(out[np.ix_(beside & (np.abs(cy) > 0.7), line)] >= 1.0)


def test_arrived_in_front_inside_the_band_near_the_pose():
    # a lamp post (0.2 x 0.7 m) at (10.9, 2.1); the chosen pose 0.9 m north-west of it
    post = make_object(10.9, 2.1)
    post.extent_m = np.array([0.2, 0.7, 4.5])
    cfg = GoalConfig()
    pose = np.array([9.95, 2.75])
    # held 0.37 m short of the pose, 0.88 m from the footprint: arrived
    assert arrived_in_front(post, np.array([10.16, 3.05]), pose, 0.7, cfg)
    assert abs(standoff_distance(post, np.array([10.16, 3.05])) - 0.88) < 0.01
    # as near the pose, but inside the band's inner edge (0.8 m): not yet in front
    assert not arrived_in_front(post, np.array([10.5, 2.9]), pose, 0.7, cfg)
    # in the band, but on another side of the post than the pose
    assert not arrived_in_front(post, np.array([11.9, 2.1]), pose, 0.7, cfg)
    # beyond the band
    far = np.array([9.95, 2.75]) + np.array([-2.5, 0.0])
    assert not arrived_in_front(post, far, far, 0.7, cfg)


def test_a_walk_between_lawns_keeps_the_lawn_margin_and_the_safety_layer_drives_on() -> None:
    """Flat ground the camera calls non-free (``nonfree_ground``: lawn) keeps the robot's centre
    ``nonfree_ground_margin_m`` (0.32 m) away, walls and curbs the full 0.45 m. A 0.8 m walk
    between lawns has no path with the full margin and one with the lawn's; beside the lawn the
    safety layer drives on, where beside a wall in the same place it stops."""
    import dataclasses

    from planning.planner_node import safety_cost, with_relief
    from planning.safety import SafetyMonitor
    from tests.planning.test_safety import inputs as safety_inputs

    n = 60
    lawn = np.zeros((n, n), bool)
    lawn[:, :20] = True
    lawn[:, 28:] = True  # walk: x 2.0..2.8 m
    grid = dataclasses.replace(
        make_grid(lawn), curb=np.zeros((n, n), np.float32), nonfree_ground=lawn
    )
    cfg = PlannerNodeConfig()
    assert cfg.nonfree_ground_relief_m == pytest.approx(0.13)
    view = with_relief(grid, cfg.relief)
    gp = GlobalPlanner(cfg.global_planner)
    args = (RES, np.zeros(2), np.array([2.4, 0.5]), np.array([2.4, 5.5]))
    assert not gp.plan(grid.cost, grid.signed_distance_m, *args).ok
    path = gp.plan(view.cost, view.signed_distance_m, *args)
    assert path.ok
    assert np.all(np.abs(path.path_xy[:, 0] - 2.4) <= 0.1)
    # a wall where the left lawn was: no path again
    walled = dataclasses.replace(grid, nonfree_ground=lawn & (np.arange(n)[None, :] >= 28))
    walled = with_relief(walled, cfg.relief)
    assert not gp.plan(walled.cost, walled.signed_distance_m, *args).ok
    # the robot's centre 0.30 m from the left edge, its side 2.5 cm from it, driving along
    assert np.all(safety_cost(view)[:, :20] < 1.0) and np.all(safety_cost(view)[:, 28:] < 1.0)
    assert np.all(safety_cost(walled)[:, :20] >= 1.0)
    for cost, moves in ((safety_cost(view), True), (safety_cost(walled), False)):
        mon = SafetyMonitor(cfg.safety)
        out = None
        for k in range(30):
            out = mon.step(
                safety_inputs(
                    k,
                    cmd=(0.5, 0.0),
                    pose=np.array([2.30, 1.0 + 0.025 * k, np.pi / 2]),
                    grid_cost=cost,
                    grid_resolution_m=RES,
                    grid_origin_xy_m=np.zeros(2),
                )
            )
        assert (out.command[0] > 0.0) == moves, out.reasons


def test_a_lawn_margin_above_the_curb_margin_is_refused() -> None:
    from stack.config import ConfigError, parse_section

    with pytest.raises(ConfigError, match="nonfree_ground_margin_m"):
        parse_section(PlannerNodeConfig, {"nonfree_ground_margin_m": 0.6}, "planner.yaml")


def test_a_holding_robot_turns_to_face_the_pose_and_sweeps_about_it() -> None:
    """The look rate turns the robot toward the bearing of the pose it waits for (the short
    way round), bounded, still within 3 degrees, and sweeps to both sides over a period."""
    from planning.planner_node import look_yaw_rate

    sweep, period, w = np.radians(40.0), 8.0, 0.5
    # facing away: the short way round, at the bound
    assert look_yaw_rate(0.0, np.radians(170.0), 0.0, sweep, period, w) == pytest.approx(w)
    assert look_yaw_rate(0.0, np.radians(-170.0), 0.0, sweep, period, w) == pytest.approx(-w)
    assert look_yaw_rate(np.pi - 0.1, -np.pi + 0.1, 0.0, sweep, period, w) == pytest.approx(
        0.3, abs=1e-9
    )  # across +-pi: 0.2 rad to the left, times the gain
    assert look_yaw_rate(0.3, 0.3 + np.radians(2.0), 0.0, sweep, period, w) == 0.0
    # simulated in place, the yaw follows the look direction through a whole sweep
    yaw, dt, seen = 0.0, 0.05, []
    for k in range(int(2 * period / dt)):
        yaw += dt * look_yaw_rate(yaw, 0.0, k * dt, sweep, period, w)
        seen.append(yaw)
    assert max(seen) > np.radians(30.0) and min(seen) < -np.radians(30.0)
    assert all(abs(y) <= sweep + 1e-6 for y in seen)


def test_node_remembers_where_the_objects_of_reached_goals_are():
    node = _node(PlannerNodeConfig())
    post = make_object(9.7, 1.2, label="lamp post")
    node.objects = [post]
    goal = ActiveGoal(1, "go to the lamp post", "lamp post", np.array([8.5, 1.2, 0.0]), 0)
    goal.object_id, goal.object_xy = post.id, np.array([9.5, 1.0])
    node._note_visited(goal)  # where the map has the object now, not where it was at first
    goal.object_id = post.id + 1  # an object the map no longer holds: where it was last
    node._note_visited(goal)
    start = ActiveGoal(2, "come back", "start", np.zeros(3), 0)
    node._note_visited(start)  # the start is no object to go back to
    trail, visited = node._whereabouts()
    assert trail.shape == (0, 2)
    np.testing.assert_allclose(visited, [[9.7, 1.2], [9.5, 1.0]])


def test_node_switches_to_a_later_nearer_match_once_and_does_not_flip_back(resolver):
    # narrow_sidewalks: two trees about as near swapped places among the best matches as
    # their scores flickered; each swap by the nearer rule moved the goal across the map
    from planning.goals import parse_command

    cfg = PlannerNodeConfig()
    node = _node(cfg)
    node.resolver = resolver
    far, near = make_object(20.0, 2.0, label="tree"), make_object(9.0, 2.0, label="tree")
    near.id = 2
    goal = ActiveGoal(1, "go to the tree", "tree", np.array([19.0, 2.0, 0.0]), 0)
    goal.object_id, goal.object_xy = 1, far.position_m[:2].copy()
    goal.phrase = parse_command("go to the tree").target
    goal.origin_xy, goal.origin_yaw, goal.known_ids = np.zeros(2), 0.0, frozenset({1})
    node.objects = [far, near]
    node._save_goal = lambda: None  # type: ignore[method-assign]
    robot = np.array([1.0, 2.0, 0.0])
    node._rematch_goal(goal, None, robot)  # the tree 11 m nearer, matched only now
    assert goal.object_id == 2 and goal.known_ids == {1, 2}
    node.objects = [far]  # the nearer one drops out: the far one again, by the old rule
    node._rematch_goal(goal, None, robot)
    assert goal.object_id == 1
    node.objects = [far, near]  # back among the matches, but known: no switch back
    node._rematch_goal(goal, None, robot)
    assert goal.object_id == 1
    # nor to the same place under a new id (the mapper made the dropped one anew)
    np.testing.assert_allclose(goal.left_xy, [[20.0, 2.0], [9.0, 2.0]])
    anew = make_object(9.3, 2.1, label="tree")
    anew.id = 3
    node.objects = [far, anew]
    node._rematch_goal(goal, None, robot)
    assert goal.object_id == 1


def test_node_keeps_a_goals_object_whose_label_lost_the_colour_asked_for(resolver, encoder):
    # narrow_sidewalks: the goal took the "white door"; read as a plain "door" a second later,
    # it was left for a plain "door" 19 m on whose colour was only guessed white
    from planning.goals import parse_command

    node = _node(PlannerNodeConfig())
    node.resolver = resolver
    taken, far = make_object(7.1, 4.7, size=1.0), make_object(25.9, 4.8, size=1.0)
    taken.id, far.id = 15, 34
    taken.embedding[:] = encoder.encode(["brown door"])[0]
    far.embedding[:] = encoder.encode(["white door"])[0]
    goal = ActiveGoal(1, "go to the white door", "white door", np.array([6.2, 4.0, 0.6]), 0)
    goal.object_id, goal.object_xy = 15, taken.position_m[:2].copy()
    goal.phrase = parse_command("go to the white door").target
    goal.origin_xy, goal.origin_yaw, goal.known_ids = np.zeros(2), 0.0, frozenset({15})
    node.objects = [taken, far]
    node._save_goal = lambda: None  # type: ignore[method-assign]
    node._rematch_goal(goal, None, np.array([1.0, 0.5, 0.0]))
    assert goal.object_id == 15
    goal.label = "door"  # taken as a plain door: nothing to keep, the guessed white one wins
    node._rematch_goal(goal, None, np.array([1.0, 0.5, 0.0]))
    assert goal.object_id == 34
