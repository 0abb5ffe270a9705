"""Global planner: clearance kept, paths found, blocked goals refused, replanning triggers."""

from __future__ import annotations

import numpy as np
import pytest

from planning.global_planner import (
    GlobalPlanner,
    PlannerConfig,
    Replanner,
    cell_of,
    fill_blind_zone,
    keep_right,
    without_walkers,
)
from planning.traversability import signed_distance

RES = 0.1


def layers(untrav: np.ndarray, rng: np.random.Generator | None = None):
    cost = np.where(untrav, 1.0, 0.05).astype(np.float32)
    if rng is not None:
        cost = np.where(untrav, 1.0, rng.uniform(0.0, 0.3, untrav.shape)).astype(np.float32)
    return cost, signed_distance(untrav, RES, 5.0)


def sd_along(path: np.ndarray, sd: np.ndarray) -> np.ndarray:
    c = cell_of(path, RES, np.zeros(2))
    return sd[c[:, 1], c[:, 0]]


def random_world(seed: int, n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    occ = np.zeros((n, n), dtype=bool)
    for _ in range(25):
        x, y = rng.integers(0, n, 2)
        w, h = rng.integers(5, 30, 2)
        occ[y : y + h, x : x + w] = True
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    occ[5:20, 5:20] = False
    occ[-20:-5, -20:-5] = False
    return occ


def test_corridor_path_keeps_margin_and_reaches_goal():
    occ = np.zeros((60, 200), dtype=bool)
    occ[:15, :] = True  # curb below y = 1.5
    occ[45:, :] = True  # curb above y = 4.5
    occ[15:25, 80:120] = True  # a bite out of the walkway, must be passed above
    cost, sd = layers(occ)
    p = GlobalPlanner(PlannerConfig(curb_margin_m=0.45))
    r = p.plan(cost, sd, RES, np.zeros(2), np.array([1.0, 3.0]), np.array([19.0, 3.0]))
    assert r.ok, r.reason
    np.testing.assert_allclose(r.path_xy[0], [1.0, 3.0])
    np.testing.assert_allclose(r.path_xy[-1], [19.0, 3.0])
    assert np.min(sd_along(r.path_xy, sd)) >= 0.45 - 1e-6
    steps = np.linalg.norm(np.diff(r.path_xy, axis=0), axis=1)
    assert np.max(steps) <= p.cfg.path_spacing_m + 1e-9
    # the path goes around the bite, above y = 2.5 + margin
    mid = r.path_xy[(r.path_xy[:, 0] > 8.5) & (r.path_xy[:, 0] < 11.5)]
    assert np.all(mid[:, 1] >= 2.5 + 0.45 - RES)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_astar_and_dijkstra_agree_on_cost(seed):
    occ = random_world(seed)
    cost, sd = layers(occ, np.random.default_rng(seed))
    start, goal = np.array([1.2, 1.2]), np.array([18.7, 18.7])
    res = {}
    for search in ("astar", "dijkstra"):
        p = GlobalPlanner(PlannerConfig(search=search, shortcut=False))
        res[search] = p.plan(cost, sd, RES, np.zeros(2), start, goal)
    assert res["astar"].ok == res["dijkstra"].ok
    if res["astar"].ok:
        assert res["astar"].cost == pytest.approx(res["dijkstra"].cost, rel=1e-9)
        for r in res.values():
            assert np.min(sd_along(r.path_xy, sd)) >= 0.45 - 1e-6


def test_shortcut_never_costs_more_and_keeps_margin():
    occ = random_world(3)
    cost, sd = layers(occ, np.random.default_rng(3))
    start, goal = np.array([1.2, 1.2]), np.array([18.7, 18.7])
    raw = GlobalPlanner(PlannerConfig(shortcut=False))
    short = GlobalPlanner(PlannerConfig(shortcut=True))
    a = raw.plan(cost, sd, RES, np.zeros(2), start, goal)
    b = short.plan(cost, sd, RES, np.zeros(2), start, goal)
    assert a.ok and b.ok
    assert np.min(sd_along(b.path_xy, sd)) >= 0.45 - 1e-6
    la = np.sum(np.linalg.norm(np.diff(a.path_xy, axis=0), axis=1))
    lb = np.sum(np.linalg.norm(np.diff(b.path_xy, axis=0), axis=1))
    assert lb <= la + 1e-6


def test_blocked_goal_refused():
    occ = np.zeros((60, 200), dtype=bool)
    occ[:, 100:103] = True  # a wall across the walkway
    cost, sd = layers(occ)
    p = GlobalPlanner()
    r = p.plan(cost, sd, RES, np.zeros(2), np.array([1.0, 3.0]), np.array([19.0, 3.0]))
    assert not r.ok and "not reachable" in r.reason
    # a goal inside the margin of a curb is refused too
    r2 = p.plan(cost, sd, RES, np.zeros(2), np.array([1.0, 3.0]), np.array([9.8, 3.0]))
    assert not r2.ok and "margin" in r2.reason
    r3 = p.plan(cost, sd, RES, np.zeros(2), np.array([1.0, 3.0]), np.array([50.0, 3.0]))
    assert not r3.ok and "outside" in r3.reason


def test_gap_narrower_than_margin_is_not_used():
    occ = np.zeros((60, 200), dtype=bool)
    occ[:, 100:103] = True
    occ[28:34, 100:103] = False  # 0.6 m gap: the centre has < 0.45 m clearance
    cost, sd = layers(occ)
    r = GlobalPlanner().plan(
        cost, sd, RES, np.zeros(2), np.array([1.0, 3.0]), np.array([19.0, 3.0])
    )
    assert not r.ok
    occ[20:42, 100:103] = False  # 2.2 m gap
    cost, sd = layers(occ)
    r = GlobalPlanner().plan(
        cost, sd, RES, np.zeros(2), np.array([1.0, 3.0]), np.array([19.0, 3.0])
    )
    assert r.ok


def test_start_inside_margin_escapes():
    occ = np.zeros((60, 200), dtype=bool)
    occ[:15, :] = True
    cost, sd = layers(occ)
    r = GlobalPlanner().plan(
        cost, sd, RES, np.zeros(2), np.array([2.0, 1.7]), np.array([15.0, 3.0])
    )
    assert r.ok
    assert np.min(sd_along(r.path_xy[3:], sd)) >= 0.45 - 1e-6


def test_replanner_triggers():
    occ = np.zeros((60, 200), dtype=bool)
    occ[:10, :] = True
    cost, sd = layers(occ)
    rp = Replanner()
    start, goal = np.array([1.0, 3.0]), np.array([19.0, 3.0])
    res, dec = rp.update(cost, sd, RES, np.zeros(2), start, goal)
    assert res.ok and dec.replan and rp.replans == 1
    res, dec = rp.update(cost, sd, RES, np.zeros(2), start + np.array([1.0, 0.0]), goal)
    assert not dec.replan and rp.replans == 1
    # an obstacle appears on the path
    occ2 = occ.copy()
    occ2[25:35, 120:125] = True
    cost2, sd2 = layers(occ2)
    res, dec = rp.update(cost2, sd2, RES, np.zeros(2), start + np.array([1.0, 0.0]), goal)
    assert dec.replan and dec.reason == "blocked"
    assert res.ok and np.min(sd_along(res.path_xy[1:], sd2)) >= 0.45 - 1e-6
    # the robot leaves the path
    _, dec = rp.update(cost2, sd2, RES, np.zeros(2), np.array([2.0, 5.5]), goal)
    assert dec.replan and dec.reason == "off_path"
    # the goal moves
    _, dec = rp.update(
        cost2, sd2, RES, np.zeros(2), np.array([2.0, 5.5]), goal + np.array([0.0, 1.0])
    )
    assert dec.replan and dec.reason == "goal"
    # costs rise along the path (e.g. a crowd in the dynamic layer)
    cost3 = np.where(occ2, 1.0, 0.9).astype(np.float32)
    _, dec = rp.update(cost3, sd2, RES, np.zeros(2), rp.path[0], goal + np.array([0.0, 1.0]))
    assert dec.replan and dec.reason == "map_changed"


def test_periodic_replan_takes_ground_that_cleared():
    # a 6 m walkway with a wall across its middle but for a gap at its north side: the path
    # detours through the gap; then the wall goes (traces forgotten) and the straight way opens
    occ = np.zeros((60, 200), dtype=bool)
    occ[:2, :] = True
    occ[58:, :] = True
    wall = occ.copy()
    wall[:48, 95:100] = True
    cost, sd = layers(wall)
    open_cost, open_sd = layers(occ)
    rp = Replanner()
    start, goal = np.array([7.0, 1.0]), np.array([13.0, 1.0])
    res, dec = rp.update(cost, sd, RES, np.zeros(2), start, goal, stamp_s=10.0)
    assert res.ok and dec.replan and rp.replans == 1
    detour = rp.path.copy()
    assert detour[:, 1].max() > 4.5  # through the gap
    # the detour is still passable: kept, and not planned again before the period
    res, dec = rp.update(open_cost, open_sd, RES, np.zeros(2), start, goal, stamp_s=11.0)
    assert not dec.replan and rp.replans == 1 and res.path_xy is rp.path
    # without a clock it is never planned again
    res, dec = rp.update(open_cost, open_sd, RES, np.zeros(2), start, goal)
    assert not dec.replan and rp.replans == 1
    # at the period: planned again, and the straight way, far cheaper, replaces it
    res, dec = rp.update(open_cost, open_sd, RES, np.zeros(2), start, goal, stamp_s=12.0)
    assert dec.replan and dec.reason == "cheaper" and rp.switches == 1
    assert res.ok and rp.path[:, 1].max() < 2.0
    # a plan that is no cheaper than the path it would replace keeps it
    res, dec = rp.update(open_cost, open_sd, RES, np.zeros(2), start, goal, stamp_s=14.5)
    assert not dec.replan and rp.replans == 3 and rp.switches == 1
    # off: never planned again while the path is passable
    off = Replanner(GlobalPlanner(PlannerConfig(periodic_replan_s=None)))
    off.update(cost, sd, RES, np.zeros(2), start, goal, stamp_s=10.0)
    _, dec = off.update(open_cost, open_sd, RES, np.zeros(2), start, goal, stamp_s=30.0)
    assert not dec.replan and off.replans == 1
    np.testing.assert_allclose(off.path, detour)


def test_reachable_toward_a_goal_beyond_the_map():
    # a 6 m walkway between curbs, 20 m long; the goal lies 10 m beyond the map's east edge
    occ = np.zeros((60, 200), dtype=bool)
    occ[:10, :] = True
    occ[50:, :] = True
    cost, sd = layers(occ)
    p = GlobalPlanner()
    start, far = np.array([1.0, 3.0]), np.array([30.0, 3.0])
    wp = p.reachable_toward(cost, sd, RES, np.zeros(2), start, far)
    assert wp is not None
    assert wp[0] > 19.5 and abs(wp[1] - 3.0) < 0.2  # the map's edge, straight ahead
    r = p.plan(cost, sd, RES, np.zeros(2), start, wp)
    assert r.ok and np.min(sd_along(r.path_xy, sd)) >= 0.45 - 1e-6
    # a goal inside the map and reachable is returned as it is
    near = np.array([12.0, 2.5])
    np.testing.assert_allclose(p.reachable_toward(cost, sd, RES, np.zeros(2), start, near), near)
    # a goal across the curb (inside the margin): the nearest point that keeps the margin
    wp2 = p.reachable_toward(cost, sd, RES, np.zeros(2), start, np.array([12.0, 0.5]))
    i = cell_of(wp2, RES, np.zeros(2))
    assert sd[i[1], i[0]] >= 0.45 and abs(wp2[0] - 12.0) < 0.2 and wp2[1] < 1.6


def sidewalk_grid() -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 16 x 12 m grid at 0.1 m around the robot at (0, 0), all walkway (cost 0.1).

    Returns (resolution, origin, cost, cell centres' x, cell centres' y).
    """
    res = 0.1
    origin = np.array([-8.0, -6.0])
    cost = np.full((120, 160), 0.1)
    cx = origin[0] + (np.arange(160) + 0.5) * res
    cy = origin[1] + (np.arange(120) + 0.5) * res
    return res, origin, cost, cx, cy


def test_blind_zone_continues_a_curb_line_but_not_regions_or_specks():
    # 16 x 12 m grid at 0.1 m; walkway cost 0.1; a 0.2 m curb strip at y = -0.8 (road below);
    # a lawn (a region, 3 m deep) above y = 3; a noise speck at (2, 1.5); the robot at (0, 0)
    # has never seen the ground within 3.5 m of it
    res, origin, cost, cx, cy = sidewalk_grid()
    curb = (cy >= -0.9) & (cy < -0.7)
    cost[curb, :] = 1.0
    cost[cy >= 3.0, :] = 1.0
    cost[int((1.5 - origin[1]) / res), int((2.0 - origin[0]) / res)] = 1.0
    blind = np.hypot(cx[None, :], cy[:, None]) <= 3.5
    cost[blind] = np.nan
    new, filled = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3)
    assert np.array_equal(filled, blind)
    assert np.all(np.isfinite(new[blind]))
    # the curb is continued through the blind disc, where the robot never saw it
    ix = np.nonzero(np.abs(cx) < 3.0)[0]
    assert np.all(new[np.ix_(curb, ix)] >= 1.0)
    # the robot's walkway stays ground, and nothing but the curb's line became lethal
    walk = blind & (cy[:, None] > -0.5) & (cy[:, None] < 2.9)
    assert np.all(new[walk] == pytest.approx(0.3))
    # cells the mapper did observe are left as they were
    np.testing.assert_array_equal(new[~blind], cost[~blind])
    # a path from the robot cannot cross the curb to the road any more
    planner = GlobalPlanner(PlannerConfig())
    sd = signed_distance(new >= 1.0, res, 5.0, 1.0)
    res_plan = planner.plan(new, sd, res, origin, np.zeros(2), np.array([2.0, -3.0]))
    assert not res_plan.ok
    # without the continuation the same query finds a path over the curb
    flat = np.where(blind, 0.3, cost)
    sd_flat = signed_distance(flat >= 1.0, res, 5.0, 1.0)
    assert planner.plan(flat, sd_flat, res, origin, np.zeros(2), np.array([2.0, -3.0])).ok


def test_blind_zone_does_not_extend_walls_that_end_beside_the_robot():
    # a sidewalk along x (curb at y = -0.8); a 1.5 m passage opens onto it from the north,
    # its walls (x = -0.8 and x = +0.8) ending at y = 1.1, right beside the robot at (0, 0)
    res, origin, cost, cx, cy = sidewalk_grid()
    curb = (cy >= -0.9) & (cy < -0.7)
    cost[curb, :] = 1.0
    north = cy >= 1.1
    for wx in (-0.8, 0.8):
        col = np.abs(cx - wx) < 0.1
        cost[np.ix_(north, col)] = 1.0
    blind = np.hypot(cx[None, :], cy[:, None]) <= 3.5
    cost[blind] = np.nan
    new, _ = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3)
    # the curb still runs through the disc; the walls are not continued across the sidewalk
    ix = np.nonzero(np.abs(cx) < 3.0)[0]
    assert np.all(new[np.ix_(curb, ix)] >= 1.0)
    side = blind & (cy[:, None] > -0.5) & (cy[:, None] < 1.0)
    assert np.all(new[side] < 1.0)
    # the robot can drive along the sidewalk past the passage
    planner = GlobalPlanner(PlannerConfig())
    sd = signed_distance(new >= 1.0, res, 5.0, 1.0)
    assert planner.plan(new, sd, res, origin, np.zeros(2), np.array([-5.0, 0.0])).ok
    assert planner.plan(new, sd, res, origin, np.zeros(2), np.array([5.0, 0.0])).ok


def test_a_blind_zone_guess_leaves_the_robot_room_to_turn():
    # a curb strip 0.5-0.7 m to the right of the robot at (0, 0), seen only beyond its blind
    # disc: the guess continues it, but not within the footprint's turning circle plus margin
    from planning.planner_node import PlannerNodeConfig, blind_zone_keep_free_m
    from planning.safety import SafetyInputs, SafetyMonitor

    res, origin, cost, cx, cy = sidewalk_grid()
    curb = (cy >= -0.7) & (cy < -0.5)
    cost[curb, :] = 1.0
    blind = np.hypot(cx[None, :], cy[:, None]) <= 3.5
    cost[blind] = np.nan
    cfg = PlannerNodeConfig()
    keep = blind_zone_keep_free_m(cfg, res)
    assert keep == pytest.approx(np.hypot(0.35, 0.275) + 0.1 + 0.1)
    r = np.hypot(cx[None, :], cy[:, None])

    def turn(grid: np.ndarray, safety=cfg.safety) -> SafetyMonitor:
        mon = SafetyMonitor(safety)
        for k in range(3):  # turning in place, half-way round towards the curb
            out = mon.step(
                SafetyInputs(
                    stamp_ns=k * 50_000_000,
                    command=np.array([0.0, 0.5]),
                    odom_age_s=0.02,
                    map_age_s=0.1,
                    pose=np.array([0.0, 0.0, -0.8]),
                    grid_cost=grid,
                    grid_resolution_m=res,
                    grid_origin_xy_m=origin,
                )
            )
        return out

    near, _ = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3)  # the old 0.4 m
    assert np.any((near >= 1.0) & (r < keep))
    # a monitor that keeps the whole stop margin round the circle a turn sweeps is held by it
    strict = cfg.safety.model_copy(update={"rotation_clearance_m": cfg.safety.stop_margin_m})
    assert turn(near, strict).command[1] == 0.0
    new, _ = fill_blind_zone(cost, res, origin, np.zeros(2), 3.5, 0.3, keep_free_m=keep)
    assert not np.any((new >= 1.0) & (r <= keep))
    ix = np.nonzero(np.abs(cx) > 1.0)[0]
    assert np.all(new[np.ix_(curb & (np.abs(cy) < 3.0), ix)] >= 1.0)  # still a curb beyond
    for safety in (cfg.safety, strict):
        out = turn(new, safety)
        assert out.command[1] > 0.0, out.reasons
    # and a path still cannot slip through the gap left beside the robot onto the road
    planner = GlobalPlanner(PlannerConfig())
    sd = signed_distance(new >= 1.0, res, 5.0, 1.0)
    assert not planner.plan(new, sd, res, origin, np.zeros(2), np.array([0.5, -3.0])).ok


def corridor(width_m: float, length_m: float = 20.0) -> np.ndarray:
    """Walls along x with ``width_m`` of floor between them, centred on y = 3 m."""
    n_y, n_x = 60, round(length_m / RES)
    y = (np.arange(n_y) + 0.5) * RES
    occ = np.zeros((n_y, n_x), dtype=bool)
    occ[np.abs(y - 3.0) > width_m / 2, :] = True
    return occ


def keep(path: np.ndarray, occ: np.ndarray, **kw) -> np.ndarray:
    cost, sd = layers(occ)
    args = dict(offset_m=0.5, clearance_m=0.55, below_width_m=2.6, taper_m=1.5)
    return keep_right(path, cost, sd, RES, np.zeros(2), **{**args, **kw})


def straight(x0: float, x1: float, y: float = 3.0) -> np.ndarray:
    xs = np.arange(x0, x1 + 1e-9, RES) if x1 > x0 else np.arange(x0, x1 - 1e-9, -RES)
    return np.c_[xs, np.full(len(xs), y)]


def test_keep_right_in_a_narrow_corridor_leaves_the_other_side_free():
    occ = corridor(1.8)
    _, sd = layers(occ)
    path = straight(1.0, 15.0)
    out = keep(path, occ)
    mid = out[(path[:, 0] > 3.0) & (path[:, 0] < 12.0)]
    # heading +x, the right is -y: as far as the 0.55 m clearance allows (0.9 - 0.55 m)
    assert np.all(mid[:, 1] < 3.0 - 0.25)
    assert np.all(mid[:, 1] > 3.0 - 0.9 + 0.55 - RES)
    assert np.min(sd_along(out, sd)) >= 0.55 - 1e-6
    np.testing.assert_allclose(out[-1], path[-1])  # the goal stays the goal
    np.testing.assert_allclose(out[:, 0], path[:, 0], atol=1e-9)  # moved across only
    assert np.max(np.abs(np.diff(out[:, 1]))) < 0.1  # ramped in and out, no step
    back = keep(path[::-1], occ)  # the other way along, the right is +y
    assert np.all(back[(path[::-1, 0] > 3.0) & (path[::-1, 0] < 12.0), 1] > 3.0 + 0.25)


def test_keep_right_leads_the_robot_into_the_lane_from_where_it_is():
    occ = corridor(1.8)
    path = straight(1.0, 15.0)
    lane = keep(path, occ)
    # on the axis at the path's start: the lane begins at the robot and is reached 2 m on
    out = keep(path, occ, robot_xy=np.array([2.0, 3.0]), ramp_in_m=2.0)
    at = lambda x: out[np.argmin(np.abs(path[:, 0] - x)), 1]  # noqa: E731
    shift = 3.0 - float(np.median(lane[(path[:, 0] > 3.0) & (path[:, 0] < 12.0), 1]))
    assert shift > 0.25
    assert abs(at(2.0) - 3.0) < 1e-9
    assert abs(at(3.0) - (3.0 - shift / 2)) < 1e-6  # half way in
    np.testing.assert_allclose(out[path[:, 0] >= 4.0], lane[path[:, 0] >= 4.0])
    # no steeper than the ramp: the lane's offset across over 2 m of path
    ahead = out[(path[:, 0] >= 2.0) & (path[:, 0] <= 4.0)]
    assert np.max(np.abs(np.diff(ahead[:, 1])) / RES) <= shift / 2.0 + 1e-6
    # already in the lane: it stays there
    inside = keep(path, occ, robot_xy=np.array([2.0, 3.0 - shift]), ramp_in_m=2.0)
    kept = inside[(path[:, 0] >= 2.0) & (path[:, 0] < 12.0), 1]
    assert np.all(np.abs(kept - (3.0 - shift)) < 1e-6)
    # without the robot's position, or with no ramp: the lane from the first point on
    np.testing.assert_allclose(keep(path, occ, robot_xy=np.array([2.0, 3.0])), lane)


def test_keep_right_leaves_wide_ground_and_tight_passages_alone():
    path = straight(1.0, 15.0)
    np.testing.assert_allclose(keep(path, corridor(4.0)), path)  # room to pass anyway
    # 1.2 m wide: 0.55 m of clearance leaves the centre a cell of room at most
    tight = keep(path, corridor(1.2))
    assert np.max(np.abs(tight[:, 1] - 3.0)) <= RES + 1e-6
    np.testing.assert_allclose(keep(path, corridor(1.8), offset_m=0.0), path)


def test_keep_right_never_moves_a_point_past_an_obstacle():
    occ = corridor(1.8)
    occ[22:25, 60:80] = True  # a standing walker's trace on the right side, x 6-8 m
    _, sd = layers(occ)
    path = straight(1.0, 15.0)
    out = keep(path, occ)
    assert np.all(sd_along(out, sd) >= np.minimum(sd_along(path, sd), 0.55) - 1e-6)
    beside = out[(path[:, 0] > 6.0) & (path[:, 0] < 8.0)]
    assert np.all(beside[:, 1] >= 3.0 - 1e-9)  # no room to its right there: on the axis


def test_without_walkers_opens_the_ground_they_stand_on_and_nothing_else():
    occ = corridor(1.8)
    occ[25:35, 60:65] = True  # a walker's body and feet across the corridor at x 6.0-6.5
    cost, sd = layers(occ)
    p = GlobalPlanner(PlannerConfig(curb_margin_m=0.45))
    start, goal = np.array([1.0, 3.0]), np.array([15.0, 3.0])
    assert not p.plan(cost, sd, RES, np.zeros(2), start, goal).ok
    walker = np.array([[6.25, 3.0]])
    c2, s2 = without_walkers(cost, sd, RES, np.zeros(2), walker, 1.0, 0.45)
    r = p.plan(c2, s2, RES, np.zeros(2), start, goal)
    assert r.ok, r.reason
    assert np.array_equal(cost, layers(occ)[0]) and np.array_equal(sd, layers(occ)[1])
    near = np.hypot(*(np.argwhere(np.ones_like(occ))[:, ::-1] * RES + RES / 2 - walker[0]).T)
    far = (near > 1.0).reshape(occ.shape)
    assert np.array_equal(c2[far], cost[far]) and np.array_equal(s2[far], sd[far])
    assert np.all(c2[occ & far] == 1.0)  # the walls stay walls
    # a walker beside the way, not on it, opens nothing that was shut
    aside = without_walkers(cost, sd, RES, np.zeros(2), np.array([[12.0, 3.0]]), 1.0, 0.45)
    assert not p.plan(*aside, RES, np.zeros(2), start, goal).ok
    # no walkers, or unusable ones: the layers as they were
    for pts, r_m in ((np.zeros((0, 2)), 1.0), (np.array([[np.nan, 3.0]]), 1.0), (walker, 0.0)):
        c3, s3 = without_walkers(cost, sd, RES, np.zeros(2), pts, r_m, 0.45)
        assert np.array_equal(c3, cost) and np.array_equal(s3, sd)
