"""People in the way are no blocked goal: the robot goes on among them (or, with that off,
waits for them); in a narrow passage with walkers near, it keeps to its right so that they can
pass it.

corridor_crowd: in the 1.8 m corridor any walker between the robot and the second door cut the
way on the grid. The door's hold (which lasts until the pose itself is reachable) never ended,
and the goal failed after ``blocked_goal_timeout_s`` with the robot where it was asked.
"""

from __future__ import annotations

import numpy as np

from planning.messages import AgentsArrays
from planning.planner_node import GoalStatus, PlannerNodeConfig, among_walkers
from tests.planning.test_crossing_nonfree import _text_node
from tests.planning.test_goals import make_grid, make_object

S = 10**9  # ns per second


def corridor_with(block_cols: tuple[int, int] | None) -> np.ndarray:
    """A 1.8 m corridor (floor y 2.1-3.9 m) 16 m long, closed at x = 0.3 m, with something
    across it over ``block_cols`` (0.1 m cells)."""
    occ = np.zeros((60, 160), bool)
    occ[:21, :] = occ[39:, :] = True
    occ[:, :3] = True
    if block_cols is not None:
        occ[21:39, block_cols[0] : block_cols[1]] = True
    return occ


def walkers(*xy: tuple[float, float]) -> AgentsArrays:
    n = len(xy)
    return AgentsArrays(
        ids=np.arange(n),
        positions_xy=np.array(xy, float).reshape(-1, 2),
        velocities_xy=np.zeros((n, 2)),
        radii_m=np.full(n, 0.25),
        predictions_xy=np.zeros((n, 0, 2)),
        prediction_dt_s=0.1,
    )


def door_goal(resolver, cfg: PlannerNodeConfig):
    door = make_object(1, "door", 10.5, 2.1, seen=10, views=10)  # on the right-hand wall
    node = _text_node(cfg, resolver, make_grid(corridor_with(None)), [1.2, 3.0, 0.0], [door])
    res = node._handle_text("go to the door")
    assert res.accepted, res.reason
    return node, node.goal


def test_a_hold_that_walkers_cause_goes_on_as_soon_as_the_map_lets_it(resolver) -> None:
    cfg = PlannerNodeConfig()
    node, goal = door_goal(resolver, cfg)
    here = np.array([1.2, 3.0, 0.0])
    jam = make_grid(corridor_with((20, 25)))  # a walker 0.8 m ahead, mapped across the way
    assert node._nav_target(goal, jam, here, 1 * S) is None and goal.holding
    assert goal.hold_since_ns == 1 * S
    on = make_grid(corridor_with((30, 35)))  # it has walked on a metre
    # nothing tracked there: the map is what blocks, and the hold lasts until the pose
    # itself is reachable (a noisy map's nearest points are where it is wrong)
    assert node._nav_target(goal, on, here, 3 * S) is None and goal.holding
    assert goal.hold_since_ns == 1 * S
    # the same block, a walker tracked on it: people in the way, the robot goes on behind
    node.agents = walkers((3.2, 3.0))
    wp = node._nav_target(goal, on, here, 5 * S)
    assert wp is not None and not goal.holding and 2.0 < wp[0] < 3.0
    assert goal.hold_since_ns == 0


def test_waiting_for_walkers_is_no_blocked_goal(resolver) -> None:
    cfg = PlannerNodeConfig(among_walkers_clear_m=None)  # waits, not goes on among them
    node, goal = door_goal(resolver, cfg)
    here = np.array([1.2, 3.0, 0.0])
    jam = make_grid(corridor_with((20, 25)))
    node.agents = walkers((2.2, 3.0))
    assert node._nav_target(goal, jam, here, 1 * S) is None and goal.holding
    assert any("people in the way" in line for line in node.log.lines)
    # at each refresh the hold's time starts again while people are what blocks ...
    for t in (3, 40, 80):
        assert node._nav_target(goal, jam, here, t * S) is None
        assert goal.hold_since_ns == t * S
    # ... not once the walker is gone and what is left blocks the way (a wall, a stale trace)
    node.agents = walkers((9.0, 3.5))
    assert node._nav_target(goal, jam, here, 82 * S) is None
    assert goal.hold_since_ns == 80 * S
    # and with the option off, walkers are map like the rest
    node, goal = door_goal(resolver, PlannerNodeConfig(walker_clear_m=None))
    assert not goal.among_walkers
    node.agents = walkers((2.2, 3.0))
    assert node._nav_target(goal, jam, here, 1 * S) is None
    assert node._nav_target(goal, jam, here, 3 * S) is None and goal.hold_since_ns == 1 * S


def walker_in(occ: np.ndarray, xy: tuple[float, float], radius_m: float) -> np.ndarray:
    """``occ`` with the 0.1 m cells within ``radius_m`` of ``xy`` untraversable: a walker's
    body as the map holds it."""
    ys, xs = np.mgrid[: occ.shape[0], : occ.shape[1]]
    body = ((xs + 0.5) * 0.1 - xy[0]) ** 2 + ((ys + 0.5) * 0.1 - xy[1]) ** 2 <= radius_m**2
    return occ | body


def test_among_walkers_frees_their_cells_and_keeps_the_walls() -> None:
    occ = walker_in(corridor_with(None), (3.0, 3.0), 0.3)
    grid = make_grid(occ)
    among = among_walkers(grid, np.array([[3.0, 3.1]]), np.array([0.45]), 0.5)
    body = occ & ~corridor_with(None)
    assert np.all(among.cost[body] == np.float32(0.5))  # his cells: passable, at a cost
    assert np.all(among.cost[corridor_with(None)] == 1.0)  # the walls stay lethal
    assert np.all(among.cost[~occ] == grid.cost[~occ])
    # the signed distance is made again from what is left: the walls' only, where he stood
    sd, sd_walls = among.signed_distance_m, make_grid(corridor_with(None)).signed_distance_m
    free = ~corridor_with(None)
    np.testing.assert_allclose(sd[free], sd_walls[free], atol=1e-6)
    assert grid.signed_distance_m[30, 30] < 0 < 0.45 < sd[30, 30]
    # nothing to free: the grid itself
    assert among_walkers(grid, np.zeros((0, 2)), np.zeros(0), 0.5) is grid
    assert among_walkers(grid, np.array([[8.0, 3.0]]), np.array([0.45]), 0.5) is grid
    # a walker brushing the wall frees only the wall's cells within his radius
    brush = among_walkers(grid, np.array([[6.0, 2.35]]), np.array([0.4]), 0.5)
    freed = (brush.cost < 1.0) & corridor_with(None)
    assert freed.any() and np.all(np.abs(np.nonzero(freed)[1] * 0.1 + 0.05 - 6.0) < 0.4)


#: Where the robot stands, as near as the map lets it come to a walker on the corridor's
#: axis 0.8 m ahead, mapped as he stands (the 0.6 m left each side of him is narrower than
#: the robot's margin allows), and that walker as tracked (0.07 m off).
JAM_HERE = np.array([2.3, 2.7, 0.0])
JAM_WALKER = walkers((3.05, 2.95))


def jam_grid():
    return make_grid(walker_in(corridor_with(None), (3.0, 3.0), 0.3))


def test_a_hold_people_cause_goes_on_among_them(resolver) -> None:
    cfg = PlannerNodeConfig()
    node, goal = door_goal(resolver, cfg)
    here, jam = JAM_HERE, jam_grid()
    off = PlannerNodeConfig(among_walkers_clear_m=None)
    node_off, goal_off = door_goal(resolver, off)
    node_off.agents = node.agents = JAM_WALKER
    assert node_off._nav_target(goal_off, jam, here, 1 * S) is None and goal_off.holding
    target = node._nav_target(goal, jam, here, 1 * S)
    assert target is not None and not goal.holding and goal.among_walkers
    np.testing.assert_allclose(target, goal.pose[:2])  # on the map without him, the pose
    assert any("going on among them" in line for line in node.log.lines)
    # between refreshes it keeps that way; the control tick plans on the map without him
    np.testing.assert_allclose(node._nav_target(goal, jam, here, 1 * S + 10**8), target)
    assert goal.among_walkers
    among = node._among_walkers_grid(jam)
    assert among is node._among_walkers_grid(jam)  # made once per grid and walkers
    plan = node.replanner.planner.plan(
        among.cost, among.signed_distance_m, 0.1, among.origin_xy_m, here[:2], target
    )
    assert plan.ok
    # once he has gone and the map as it is gives the way, the robot plans on that map
    node.agents = walkers((12.0, 3.0))
    clear = make_grid(corridor_with(None))
    assert node._nav_target(goal, clear, here, 5 * S) is not None and not goal.among_walkers
    # with nobody tracked there, the map is what blocks: it holds
    node, goal = door_goal(resolver, cfg)
    assert node._nav_target(goal, jam, here, 1 * S) is None and goal.holding
    assert not goal.among_walkers


def test_stuck_among_walkers_the_robot_waits_for_them_not_fails(resolver) -> None:
    node, goal = door_goal(resolver, PlannerNodeConfig())
    here, jam = JAM_HERE, jam_grid()
    node.agents = JAM_WALKER
    assert node._nav_target(goal, jam, here, 1 * S) is not None and goal.among_walkers
    node.safety.recoveries = node.safety.cfg.max_recoveries  # backed up, and backed up again
    node._wait_for_people(goal, "stuck: recoveries exhausted", 2 * S)
    assert goal.status == GoalStatus.ACTIVE and goal.holding and not goal.among_walkers
    assert goal.hold_since_ns == 2 * S and node.safety.recoveries == 0
    assert any("among people: waiting for them" in line for line in node.log.lines)
    assert node._nav_target(goal, jam, here, 2 * S + 10**8) is None  # waits ...
    target = node._nav_target(goal, jam, here, 3 * S)  # ... and at the next refresh goes on
    assert target is not None and goal.among_walkers


def test_the_mpc_keeps_right_in_a_narrow_passage_only_with_walkers_near(resolver) -> None:
    cfg = PlannerNodeConfig()
    node, _ = door_goal(resolver, cfg)
    occ = corridor_with(None)
    grid = make_grid(occ)
    grid.step_height_m[occ] = 2.5  # the corridor's walls
    path = np.c_[np.arange(1.2, 12.0, 0.1), np.full(108, 3.0)]
    here = np.array([1.2, 3.0, 0.0])
    assert node._reference_path(path, grid, here) is path  # nobody about
    node.agents = walkers((12.0, 3.0))  # 10.8 m off
    assert node._reference_path(path, grid, here) is path
    node.agents = walkers((5.0, 3.4))  # oncoming, 3.8 m ahead
    ref = node._reference_path(path, grid, here)
    mid = ref[(path[:, 0] > 3.0) & (path[:, 0] < 9.0)]
    assert np.all(mid[:, 1] < 3.0 - 0.25)  # to the right, leaving the left to the walker
    np.testing.assert_allclose(ref[-1], path[-1])
    # led into that lane from where the robot stands, on the axis (``keep_right_ramp_in_m``)
    assert abs(ref[0, 1] - 3.0) < 1e-6 and ref[10, 1] < 3.0 - 0.05
    # a search's path (not one towards a pose) keeps the lane to its end
    short = path[path[:, 0] <= 4.0]
    on = node._reference_path(short, grid, here, to_pose=False)
    assert on[-1, 1] < 3.0 - 0.25 and abs(on[0, 1] - 3.0) < 1e-6
    np.testing.assert_allclose(node._reference_path(short, grid, here)[-1], short[-1])
    # a curb on the right (a 0.15 m step), not a wall: the curb's clearance stays
    kerb = make_grid(occ)
    kerb.step_height_m[occ] = 2.5
    kerb.step_height_m[:21, :] = 0.15
    np.testing.assert_allclose(node._reference_path(path, kerb, here), path)
    off = PlannerNodeConfig(keep_right_m=None)
    node, _ = door_goal(resolver, off)
    node.agents = walkers((5.0, 3.4))
    assert node._reference_path(path, grid, here) is path
