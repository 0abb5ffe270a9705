"""People in the way are waited for, not taken for a blocked goal; in a narrow passage with
walkers near, the robot keeps to its right so that they can pass it.

corridor_crowd: in the 1.8 m corridor any walker between the robot and the second door cut the
way on the grid. The door's hold (which lasts until the pose itself is reachable) never ended,
and the goal failed after ``blocked_goal_timeout_s`` with the robot where it was asked.
"""

from __future__ import annotations

import numpy as np

from planning.messages import AgentsArrays
from planning.planner_node import PlannerNodeConfig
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
    cfg = PlannerNodeConfig()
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
    node.agents = walkers((2.2, 3.0))
    assert node._nav_target(goal, jam, here, 1 * S) is None
    assert node._nav_target(goal, jam, here, 3 * S) is None and goal.hold_since_ns == 1 * S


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
    # a curb on the right (a 0.15 m step), not a wall: the curb's clearance stays
    kerb = make_grid(occ)
    kerb.step_height_m[occ] = 2.5
    kerb.step_height_m[:21, :] = 0.15
    np.testing.assert_allclose(node._reference_path(path, kerb, here), path)
    off = PlannerNodeConfig(keep_right_m=None)
    node, _ = door_goal(resolver, off)
    node.agents = walkers((5.0, 3.4))
    assert node._reference_path(path, grid, here) is path
