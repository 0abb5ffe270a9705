"""The last resort of a goal the walkways do not reach: crossing flat non-free ground.

Synthetic 8 x 8 m grids: a walkway (x < 1.5 m), a lawn the camera calls non-free (1.5 <= x < 4.5 m,
``nonfree_ground``), a wall beyond it. ``crossing_nonfree_ground`` makes the lawn passable and
keeps the wall lethal; the resolver refuses a door across the lawn on the plain grid and takes
it on the crossing one; the planner node's goal falls back to crossing once it would hold.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planning.global_planner import GlobalPlanner
from planning.goals import GoalAccepted, GoalConfig, GoalRefused, standoff_search
from planning.planner_node import (
    ActiveGoal,
    PlannerNodeConfig,
    crossing_nonfree_ground,
    with_relief,
)
from tests.planning.test_goals import make_grid, make_object
from tests.planning.test_standoff import _node

RES = 0.1


def lawn_grid(cfg: PlannerNodeConfig):
    """80 x 80 cells: walkway x < 1.5 m, lawn 1.5-4.5 m, wall beyond; as the planner sees it."""
    lawn = np.zeros((80, 80), bool)
    lawn[:, 15:45] = True
    wall = np.zeros_like(lawn)
    wall[:, 45:] = True
    grid = dataclasses.replace(
        make_grid(lawn | wall), curb=np.zeros(lawn.shape, np.float32), nonfree_ground=lawn
    )
    return with_relief(grid, cfg.relief), lawn, wall


def test_crossing_makes_the_lawn_passable_and_keeps_the_wall_lethal() -> None:
    cfg = PlannerNodeConfig()
    grid, lawn, wall = lawn_grid(cfg)
    cross = crossing_nonfree_ground(grid, 0.95)
    assert np.all(cross.cost[lawn] == pytest.approx(0.95)) and np.all(cross.cost[wall] >= 1.0)
    assert not cross.nonfree_ground.any() and grid.nonfree_ground.any()  # the input is kept
    assert np.all(cross.cost[~(lawn | wall)] == grid.cost[~(lawn | wall)])
    # the signed distance counts from the wall only: 3 m of clearance mid-lawn, none at the wall
    assert cross.signed_distance_m[40, 15] == pytest.approx(3.0, abs=0.11)
    assert cross.signed_distance_m[40, 44] == pytest.approx(0.05, abs=0.06)
    assert grid.signed_distance_m[40, 30] < 0  # on the plain grid the lawn is untraversable
    gp = GlobalPlanner(cfg.global_planner)
    args = (RES, np.zeros(2), np.array([0.7, 4.0]), np.array([3.5, 4.0]))
    assert not gp.plan(grid.cost, grid.signed_distance_m, *args).ok
    path = gp.plan(cross.cost, cross.signed_distance_m, *args)
    assert path.ok and np.all(path.path_xy[:, 0] <= 4.5 - cfg.global_planner.curb_margin_m)
    # a grid without non-free ground is returned as it is
    plain = make_grid(wall)
    assert crossing_nonfree_ground(plain, 0.95) is plain


def test_a_door_across_the_lawn_has_a_pose_only_on_the_crossing_grid(resolver) -> None:
    cfg = PlannerNodeConfig()
    grid, _, _ = lawn_grid(cfg)
    door = make_object(1, "door", 4.6, 4.0)  # on the wall's face
    robot = np.array([0.7, 4.0, 0.0])
    refused = resolver.resolve(_door_phrase(), [door], robot, grid)
    assert isinstance(refused, GoalRefused) and refused.no_pose
    assert "no reachable pose in front of door #1" in refused.reason
    accepted = resolver.resolve(_door_phrase(), [door], robot, crossing_nonfree_ground(grid, 0.95))
    assert isinstance(accepted, GoalAccepted) and accepted.pose_checked
    assert 1.5 <= accepted.pose[0] <= 4.5 - cfg.global_planner.curb_margin_m  # on the lawn
    # a refusal for want of a match is no "no pose" refusal
    other = resolver.resolve(_door_phrase("bench"), [door], robot, grid)
    assert isinstance(other, GoalRefused) and not other.no_pose


def _door_phrase(noun: str = "door"):
    from planning.goals import parse_command

    cmd = parse_command(f"go to the {noun}", GoalConfig())
    return cmd.target


def test_a_holding_goal_falls_back_to_crossing_and_plans_over_the_lawn() -> None:
    cfg = PlannerNodeConfig()
    grid, _, _ = lawn_grid(cfg)
    node = _node(cfg)
    t = 1_000_000_000
    goal = ActiveGoal(1, "go to the door", "door", np.array([3.5, 4.0, 0.0]), 0)
    at_edge = np.array([1.15, 4.0, 0.0])  # the walkway's point nearest the pose
    goal.last_refresh_ns = t
    assert node._nav_target(goal, grid, at_edge, t) is None and goal.holding
    assert node._fall_back_to_crossing(goal, grid, at_edge)
    assert goal.over_nonfree_ground and not goal.holding and goal.hold_since_ns == 0
    assert any("crossing flat ground" in line for line in node.log.lines)
    cross = node._goal_grid(goal, grid)
    assert cross is not grid and node._goal_grid(goal, grid) is cross  # made once per grid
    target = node._nav_target(goal, cross, at_edge, 2 * t)
    assert target is not None and np.allclose(target, goal.pose[:2])
    assert not node._fall_back_to_crossing(goal, grid, at_edge)  # once per goal
    # the pose the crossing grid gives is one a standoff search there accepts too
    pose, why = standoff_search(make_object(1, "door", 4.6, 4.0), at_edge[:2], cross, cfg.goals)
    assert pose is not None, why


def test_without_the_fallback_a_holding_goal_keeps_holding() -> None:
    cfg = PlannerNodeConfig(nonfree_ground_fallback_cost=None)
    grid, _, _ = lawn_grid(cfg)
    node = _node(cfg)
    goal = ActiveGoal(1, "go to the door", "door", np.array([3.5, 4.0, 0.0]), 0)
    goal.last_refresh_ns = 1
    assert node._nav_target(goal, grid, np.array([1.15, 4.0, 0.0]), 1) is None
    assert not node._fall_back_to_crossing(goal, grid, np.array([1.15, 4.0, 0.0]))
    assert not goal.over_nonfree_ground and node._goal_grid(goal, grid) is grid


def _text_node(cfg: PlannerNodeConfig, resolver, grid, pose, objects):
    """The planner node's goal logic without a bus, at ``pose`` among ``objects``."""
    from planning.global_planner import Replanner
    from planning.mpc import MpcController
    from planning.planner_node import GridView, PlannerNode
    from planning.safety import SafetyMonitor

    node = PlannerNode.__new__(PlannerNode)
    node.cfg, node.resolver = cfg, resolver
    node.replanner = Replanner(GlobalPlanner(cfg.global_planner))
    node.mpc, node.safety = MpcController(cfg.mpc), SafetyMonitor(cfg.safety)
    node.log, node._crossing, node._among = _node(cfg).log, None, None
    node.objects = objects
    node.pose, node.start_pose, node.trail, node.visited = np.asarray(pose), None, [], []
    node.arrived_xy, node.arrived_yaw, node.agents = None, None, None
    node.look_from_yaw = node.look_from_xy = None
    node.grid_view = GridView(grid, np.zeros(grid.cost.shape, bool), grid.cost)
    node.goal, node._next_goal_id, node.state_path, node._told = None, 1, None, {}
    node.look_until_ns = node.paused_until_ns = 0
    node._forget_glances()
    node.look_text, node.looking_round, node.looked_round_for = None, False, None
    node.now_ns = lambda: 0  # type: ignore[method-assign]
    node.publish_status = lambda: None  # type: ignore[method-assign]
    node._look_round = lambda *_: False  # type: ignore[method-assign]
    return node


def test_the_node_answers_a_door_across_the_lawn_with_a_goal_that_crosses_it(resolver) -> None:
    """``/goal/text`` for the door beyond the lawn: accepted, saying it crosses, with the goal
    on the crossing grid; with the fallback off the same text is refused for want of a pose."""
    for cost in (0.95, None):
        cfg = PlannerNodeConfig(nonfree_ground_fallback_cost=cost)
        grid, _, _ = lawn_grid(cfg)
        door = make_object(1, "door", 4.6, 4.0)
        node = _text_node(cfg, resolver, grid, [0.7, 4.0, 0.0], [door])
        res = node._handle_text("go to the door")
        if cost is None:
            assert not res.accepted and "no reachable pose in front of door #1" in res.reason
            assert node.goal is None
        else:
            assert res.accepted and res.reason.endswith(
                "across flat ground the camera calls non-free"
            )
            assert node.goal is not None and node.goal.over_nonfree_ground
            assert 1.5 <= node.goal.pose[0] <= 4.5


def test_a_robot_left_on_the_lawn_starts_its_next_goal_across_it() -> None:
    # campus_crowd: the robot crossed the lawn to its door; sent back to the lamp post, its
    # grid let it neither plan nor move from where it stood, and its recoveries ran out
    cfg = PlannerNodeConfig()
    grid, _, _ = lawn_grid(cfg)
    node = _node(cfg)
    assert node._stranded_on_nonfree_ground(grid, np.array([3.0, 4.0]))
    assert not node._stranded_on_nonfree_ground(grid, np.array([0.7, 4.0]))  # on the walkway
    # beside the wall the crossing grid does not free it either: nothing to gain
    assert not node._stranded_on_nonfree_ground(grid, np.array([4.4, 4.0]))
    off = _node(PlannerNodeConfig(nonfree_ground_fallback_cost=None))
    assert not off._stranded_on_nonfree_ground(grid, np.array([3.0, 4.0]))


def test_a_goal_given_on_the_lawn_is_accepted_across_it(resolver) -> None:
    cfg = PlannerNodeConfig()
    grid, _, _ = lawn_grid(cfg)
    bench = make_object(1, "bench", 0.5, 6.0)
    for pose, crossing in (([3.0, 4.0, 3.1], True), ([0.7, 4.0, 0.0], False)):
        node = _text_node(cfg, resolver, grid, pose, [bench])
        res = node._handle_text("go to the bench")
        assert res.accepted, res.reason
        assert node.goal is not None and node.goal.over_nonfree_ground == crossing


def test_a_robot_stranded_on_the_lawn_takes_the_near_match_across_it(resolver) -> None:
    # narrow_sidewalks: standing on the lawn where the white door's goal ended, "go to the
    # tree" found no pose the walkways reach for the tree 7 m off, and went to one beyond the
    # map (11 m off, its ground unmapped, so its pose unchecked)
    cfg = PlannerNodeConfig()
    grid, _, _ = lawn_grid(cfg)
    near = make_object(1, "tree", 4.1, 6.5)  # on the lawn, 2.7 m off, no walkway in reach
    far = make_object(2, "tree", 3.0, 20.0)  # beyond the map
    node = _text_node(cfg, resolver, grid, [3.0, 4.0, 0.0], [near, far])
    assert node._stranded_on_nonfree_ground(grid, np.array([3.0, 4.0]))
    res = node._handle_text("go to the tree")
    assert res.accepted, res.reason
    assert node.goal is not None and node.goal.object_id == 1
    assert node.goal.over_nonfree_ground


def test_a_goal_given_during_or_after_a_look_counts_ahead_from_where_it_faced_before(
    resolver,
) -> None:
    # narrow_sidewalks: "go to the tree", given while the robot turned round after a refusal,
    # went to the tree to the left of the start (14.0 m) over the one ahead (14.7 m)
    cfg = PlannerNodeConfig()
    grid = make_grid(np.zeros((80, 80), bool))
    ahead = make_object(1, "tree", 6.5, 1.5)  # 5.5 m along the heading it had
    left = make_object(2, "tree", 1.3, 6.3)  # 5.3 m to its left, which it faces mid-turn
    node = _text_node(cfg, resolver, grid, [1.0, 1.0, np.pi / 2], [ahead, left])
    assert node._handle_text("go to the tree").accepted
    assert node.goal is not None and node.goal.object_id == 2  # facing it: the one ahead
    node = _text_node(cfg, resolver, grid, [1.0, 1.0, np.pi / 2], [ahead, left])
    node.look_until_ns, node.look_from_yaw = 10**12, 0.0  # turning since it faced +x
    assert node._handle_text("go to the tree").accepted
    assert node.goal is not None and node.goal.object_id == 1
    assert node.goal.origin_yaw == 0.0
    # the look over, facing what it looked at ("go to the white door", refused, had the robot
    # look round, then turn 38 deg to the door; taken facing it, "the tree" was counted from
    # there): the heading before the look counts while it stands where it looked from
    for xy, want in (([1.0, 1.0], 1), ([1.0, 2.0], 2)):  # still there, or 1 m on
        node = _text_node(cfg, resolver, grid, [*xy, np.pi / 2], [ahead, left])
        node.look_from_yaw, node.look_from_xy = 0.0, np.array([1.0, 1.0])
        assert node._handle_text("go to the tree").accepted
        assert node.goal is not None and node.goal.object_id == want
        assert node.look_from_yaw is None and node.look_from_xy is None  # a goal ends it


def test_where_its_last_goal_ended_the_nearest_match_wins_whatever_it_faces(resolver) -> None:
    # narrow_sidewalks: at the white door, which the robot faced, "go to the tree" took the
    # tree "ahead" of the door (10.3 m off) over the one 6.6 m off along the walk
    cfg = PlannerNodeConfig()
    grid = make_grid(np.zeros((80, 80), bool))
    beside = make_object(1, "tree", 6.0, 1.0)  # 4 m off, abeam
    faced = make_object(2, "tree", 2.0, 6.0)  # 5 m off, where it faces
    at = [2.0, 1.0, np.pi / 2]
    node = _text_node(cfg, resolver, grid, at, [beside, faced])
    assert node._handle_text("go to the tree").accepted
    assert node.goal is not None and node.goal.object_id == 2  # on its way: the one ahead
    for arrived, want in (([2.1, 1.2], 1), ([2.0, 2.0], 2)):  # where a goal ended, or 1 m on
        node = _text_node(cfg, resolver, grid, at, [beside, faced])
        node.arrived_xy = np.array(arrived)
        assert node._handle_text("go to the tree").accepted
        assert node.goal is not None and node.goal.object_id == want
        assert (node.goal.origin_yaw is None) == (want == 1)
    off = PlannerNodeConfig(arrived_here_m=None)
    node = _text_node(off, resolver, grid, at, [beside, faced])
    node.arrived_xy = np.array([2.0, 1.0])
    assert node._handle_text("go to the tree").accepted
    assert node.goal is not None and node.goal.object_id == 2


def test_where_its_last_goal_ended_the_heading_that_goal_was_given_in_counts(resolver) -> None:
    # narrow_sidewalks: at the white door, "go to the tree" took the tree beyond the
    # building's side, 8.63 m off by the plain distance, over the one ahead along the walk as
    # the goals were given (8.72 m)
    cfg = PlannerNodeConfig()
    grid = make_grid(np.zeros((80, 80), bool))
    along = make_object(1, "tree", 6.6, 1.0)  # 4.6 m off along the walk (+x)
    side = make_object(2, "tree", 1.8, 5.3)  # 4.3 m off, to the left of the walk
    at = [2.0, 1.0, 0.6]  # facing the door it reached
    node = _text_node(cfg, resolver, grid, at, [along, side])
    node.arrived_xy = np.array(at[:2])
    assert node._handle_text("go to the tree").accepted
    assert node.goal is not None and node.goal.object_id == 2  # no heading known: the nearest
    node = _text_node(cfg, resolver, grid, at, [along, side])
    node.arrived_xy, node.arrived_yaw = np.array(at[:2]), 0.0
    assert node._handle_text("go to the tree").accepted
    assert node.goal is not None and node.goal.object_id == 1
    assert node.goal.origin_yaw == 0.0  # the heading this goal is given in, in its turn


def test_a_command_refused_again_after_its_look_round_does_not_turn_the_robot_again(
    resolver,
) -> None:
    cfg = PlannerNodeConfig()
    node = _text_node(cfg, resolver, make_grid(np.zeros((80, 80), bool)), [1.0, 1.0, 0.0], [])
    del node._look_round  # the node's own, not the helper's stand-in
    node.look_from_yaw = node.look_text = None
    t = [0]
    node.now_ns = lambda: t[0]  # type: ignore[method-assign]
    res = node._handle_text("go to the bench")
    assert not res.accepted and res.reason.endswith("; looking round"), res.reason
    turn_ns = node.look_until_ns  # its time limit
    assert turn_ns == int(cfg.refused_look_time_factor * _look_s(cfg) * 1e9)
    t[0] = turn_ns // 2
    assert node._handle_text("go to the bench").reason.endswith("; looking round")
    assert node.look_until_ns == turn_ns  # repeated mid-turn: not extended
    t[0] = turn_ns + 10**9  # the turn is over: the same command again does not turn it
    assert not node._handle_text("go to the bench").reason.endswith("; looking round")
    assert node.look_until_ns == turn_ns
    # another command does, and so does the same one once refused_look_again_s has passed
    assert node._handle_text("go to the lamp post").reason.endswith("; looking round")
    t[0] = 2 * turn_ns + int((cfg.refused_look_again_s + 1) * 1e9)
    assert node._handle_text("go to the lamp post").reason.endswith("; looking round")


def _look_s(cfg: PlannerNodeConfig) -> float:
    """A full look round's time at the look's yaw rate."""
    return cfg.refused_look_turns * 2 * np.pi / cfg.hold_look_yaw_rate_radps


def _turn(node, yaw: float, t_ns: int, rate_share: float, dt_s: float = 0.05):
    """Step the node's look as the robot turns at ``rate_share`` of each command; the
    headings passed and the time the look ended (None: still turning)."""
    yaws = [yaw]
    for _ in range(4000):
        rate = node._look_yaw_rate(yaw, t_ns)
        if rate is None:
            return yaws, t_ns
        y = yaw + rate * rate_share * dt_s
        yaw = float(np.arctan2(np.sin(y), np.cos(y)))
        yaws.append(yaw)
        t_ns += int(dt_s * 1e9)
    return yaws, None


def test_a_look_round_slowed_by_walkers_turns_all_the_way_round(resolver) -> None:
    # corridor_crowd: a look round timed at 12.6 s, slowed beside walkers, stopped after 205
    # deg, facing back down the corridor; it now ends when the robot has turned through it
    cfg = PlannerNodeConfig()
    node = _text_node(cfg, resolver, make_grid(np.zeros((80, 80), bool)), [1.0, 1.0, 0.3], [])
    del node._look_round
    node.look_from_yaw = node.look_text = None
    res = node._handle_text("go to the bench")
    assert not res.accepted and res.reason.endswith("; looking round"), res.reason
    yaws, t_end = _turn(node, 0.3, 0, rate_share=0.5)
    assert t_end is not None and t_end / 1e9 == pytest.approx(2 * _look_s(cfg), abs=0.5)
    turned = np.sum(np.abs(np.angle(np.exp(1j * np.diff(yaws)))))
    assert turned == pytest.approx(2 * np.pi, abs=0.1)
    assert abs(yaws[-1] - 0.3) < 0.06  # facing where it faced
    assert node.look_until_ns == t_end  # over: the same command again waits its time
    node.now_ns = lambda: t_end + 10**9  # type: ignore[method-assign]
    assert not node._handle_text("go to the bench").reason.endswith("; looking round")
    # a robot that cannot turn at all gives up at the time limit
    node = _text_node(cfg, resolver, make_grid(np.zeros((80, 80), bool)), [1.0, 1.0, 0.3], [])
    del node._look_round
    node.look_from_yaw = node.look_text = None
    node._handle_text("go to the bench")
    assert node._look_yaw_rate(0.3, 0) > 0
    assert node.look_until_ns == int(cfg.refused_look_time_factor * _look_s(cfg) * 1e9)


def _looked_round(node) -> list[int]:
    """Refuse "go to the door" on ``node`` facing 0 rad, turn it all the way round, and step
    its clock 1 s past the look's end: the clock (a one-item list, ns) for the caller."""
    del node._look_round
    node.look_from_yaw = node.look_text = None
    t = [0]
    node.now_ns = lambda: t[0]  # type: ignore[method-assign]
    assert node._handle_text("go to the door").reason.endswith("; looking round")
    _, t_end = _turn(node, 0.0, 0, rate_share=1.0)
    assert t_end is not None
    t[0] = t_end + 10**9
    return t


def test_refused_again_after_its_look_round_the_robot_faces_what_it_glimpsed(resolver) -> None:
    # narrow_sidewalks: the white double door, 8 m off at the left edge of the first frame, was
    # mapped as a 0.1 m strip at its edge, seen twice; facing ahead after its look round, the
    # robot was refused for 80 s
    cfg = PlannerNodeConfig(glance_first_deg=None)  # glancing first: the test below
    strip = make_object(1, "door", 5.9, 4.7, extent=(0.1, 0.05, 1.5), seen=2)  # too narrow
    once = make_object(2, "door", 8.1, 1.2, seen=1)  # a door seen once
    far = make_object(3, "door", 20.0, 1.0, seen=1)  # beyond the glance's range
    post = make_object(4, "lamp post", 3.0, 1.0)
    here = [1.0, 1.0, 0.0]
    grid = make_grid(np.zeros((80, 80), bool))
    refused = resolver.resolve(_door_phrase(), [far, post, once, strip], np.array(here), grid)
    assert isinstance(refused, GoalRefused) and refused.unseen_kind
    assert np.allclose(refused.glimpsed_m[:, :2], [[5.9, 4.7], [8.1, 1.2], [20.0, 1.0]])
    node = _text_node(cfg, resolver, grid, here, [far, post, once, strip])
    t = _looked_round(node)
    res = node._handle_text("go to the door")
    assert not res.accepted and res.reason.endswith("; looking closer at [5.9, 4.7]"), res.reason
    yaws, t_end = _turn(node, 0.0, t[0], rate_share=1.0)
    assert yaws[-1] == pytest.approx(np.arctan2(3.7, 4.9), abs=0.06)  # facing the strip
    turned_s = (len(yaws) - 1) * 0.05
    held = [y for y in yaws if abs(y - yaws[-1]) < 1e-9]
    assert (len(held) - 1) * 0.05 == pytest.approx(cfg.glance_hold_s, abs=0.11)  # held there
    assert t_end is not None and (t_end - t[0]) / 1e9 > turned_s - 0.1
    assert "looking round" not in node._handle_text("go to the door").reason  # asked mid-glance
    # the next refusal looks at the next one, then none is left in range
    t[0] = t_end + 10**9
    node.pose = np.array([1.0, 1.0, yaws[-1]])
    assert node._handle_text("go to the door").reason.endswith("; looking closer at [8.1, 1.2]")
    _, t_end = _turn(node, yaws[-1], t[0], rate_share=1.0)
    t[0] = t_end + 10**9
    assert "looking" not in node._handle_text("go to the door").reason
    # another command looks round first; with the glance off, a refusal after the look is all
    off = PlannerNodeConfig(glance_range_m=None)
    node = _text_node(off, resolver, grid, here, [far, post, once, strip])
    del node._look_round
    node.look_from_yaw = node.look_text = None
    node.now_ns = lambda: t[0]  # type: ignore[method-assign]
    assert node._handle_text("go to the door").reason.endswith("; looking round")
    t[0] = node.look_until_ns + 10**9  # the look's time is up
    assert "looking" not in node._handle_text("go to the door").reason


def test_the_robot_glances_first_at_what_it_glimpsed_ahead(resolver) -> None:
    # narrow_sidewalks' start: glancing nearest first, the robot faced three phantom "door"s
    # (one 7.9 m off to its right across the road, one on the walk ahead) and its glances ran
    # out before the white door 8.6 m off ahead-left, seen once, came to be looked at
    cfg = PlannerNodeConfig(glance_first_deg=None)  # the order of glances after a look round
    right = make_object(1, "door", 1.6, -6.9, seen=1)  # 7.9 m off, 86 deg to the right
    walk = make_object(2, "door", 11.4, 1.2, extent=(0.05, 0.2, 0.9), seen=1)  # 10.4 m ahead
    left = make_object(3, "door", 8.2, 5.7, seen=1)  # 8.6 m off, 33 deg to the left
    here = [1.0, 1.0, 0.0]
    grid = make_grid(np.zeros((80, 80), bool))
    objects = [right, walk, left]
    refused = resolver.resolve(_door_phrase(), objects, np.array(here), grid)
    assert isinstance(refused, GoalRefused)
    assert np.allclose(refused.glimpsed_m[:, :2], [[8.2, 5.7], [11.4, 1.2], [1.6, -6.9]])
    # with no heading the plain distance orders them
    plain = resolver.resolve(_door_phrase(), objects, np.array(here[:2]), grid)
    assert np.allclose(plain.glimpsed_m[:, :2], [[1.6, -6.9], [8.2, 5.7], [11.4, 1.2]])
    node = _text_node(cfg, resolver, grid, here, objects)
    _looked_round(node)
    res = node._handle_text("go to the door")
    assert res.reason.endswith("; looking closer at [8.2, 5.7]"), res.reason


def test_a_first_refusal_holds_facing_what_it_glimpsed_ahead_before_it_looks_round(
    resolver,
) -> None:
    # high_curbs_goal: the safety barrier 7 m ahead was seen twice when the goal was given;
    # turning away at once to look round, the robot lost it from the map and took a "safety
    # barrier" read on the wall behind it
    cfg = PlannerNodeConfig()
    ahead = make_object(1, "door", 8.0, 0.3, seen=2)  # 7 m off, 6 deg to the left
    side = make_object(2, "door", 1.0, 7.0, seen=1)  # 6 m off, 90 deg to the left
    here = [1.0, 1.0, 0.0]
    grid = make_grid(np.zeros((80, 80), bool))
    node = _text_node(cfg, resolver, grid, here, [ahead, side])
    del node._look_round
    t = [0]
    node.now_ns = lambda: t[0]  # type: ignore[method-assign]
    res = node._handle_text("go to the door")
    assert not res.accepted and res.reason.endswith("; looking closer at [8.0, 0.3]"), res.reason
    yaws, t_end = _turn(node, 0.0, 0, rate_share=1.0)
    assert yaws[-1] == pytest.approx(np.arctan2(-0.7, 7.0), abs=0.06)  # faced it ...
    held = [y for y in yaws if abs(y - yaws[-1]) < 1e-9]
    assert (len(held) - 1) * 0.05 == pytest.approx(cfg.glance_hold_s, abs=0.11)  # ... and held
    assert node._still_at(node.pose, node.look_from_xy) and node.look_from_yaw == 0.0
    # refused again once the glance is over: it looks round, then at the one it has not faced
    t[0] = t_end + 10**9
    node.pose = np.array([1.0, 1.0, yaws[-1]])
    assert node._handle_text("go to the door").reason.endswith("; looking round")
    assert node._handle_text("go to the door").reason.endswith("; looking round")  # under way
    _, t_end = _turn(node, yaws[-1], t[0], rate_share=1.0)
    t[0] = t_end + 10**9
    assert node._handle_text("go to the door").reason.endswith("; looking closer at [1.0, 7.0]")
    assert node.look_from_yaw == 0.0  # the heading it was asked in still ranks the matches
    # nothing glimpsed within the angle, or the glance first off: it looks round first
    for first_deg, objects in ((40.0, [side]), (None, [ahead, side])):
        cfg = PlannerNodeConfig(glance_first_deg=first_deg)
        node = _text_node(cfg, resolver, grid, here, objects)
        del node._look_round
        node.now_ns = lambda: 0  # type: ignore[method-assign]
        assert node._handle_text("go to the door").reason.endswith("; looking round")


def test_too_few_known_ahead_sweeps_ahead_and_ends_facing_there(resolver) -> None:
    # with the search ahead off (``ordinal_search_m``; tests/planning/test_ordinal_search.py)
    cfg = PlannerNodeConfig(ordinal_search_m=None)
    door = make_object(1, "door", 3.0, 1.8)
    node = _text_node(cfg, resolver, make_grid(np.zeros((80, 80), bool)), [1.0, 1.0, 0.0], [door])
    del node._look_round
    node.look_from_yaw = node.look_text = None
    res = node._handle_text("now go to the second door")
    assert not res.accepted and res.reason.endswith("; looking ahead"), res.reason
    yaws, t_end = _turn(node, 0.0, 0, rate_share=1.0)
    sweep = np.radians(cfg.refused_look_ahead_deg)
    assert max(yaws) == pytest.approx(sweep, abs=0.06)
    assert min(yaws) == pytest.approx(-sweep, abs=0.06)
    assert abs(yaws[-1]) < 0.06 and t_end is not None
    # off: it stays facing ahead
    off = PlannerNodeConfig(refused_look_ahead_deg=0.0, ordinal_search_m=None)
    node = _text_node(off, resolver, make_grid(np.zeros((80, 80), bool)), [1.0, 1.0, 0.0], [door])
    del node._look_round
    node.look_from_yaw = node.look_text = None
    res = node._handle_text("now go to the second door")
    assert not res.accepted and "looking" not in res.reason, res.reason


def test_a_look_turns_through_its_headings_in_steps_of_one_way_round() -> None:
    from planning.planner_node import look_headings

    deg = np.radians
    sweep = look_headings(0.2, deg(30), True)
    np.testing.assert_allclose(sweep, [0.2 + deg(30), 0.2 - deg(30), 0.2])
    wide = look_headings(0.0, deg(90), True)  # 180 deg from left to right: two steps
    np.testing.assert_allclose(wide, deg(np.array([90.0, 0.0, -90.0, 0.0])), atol=1e-12)
    turn = look_headings(3.0, 2 * np.pi, False)
    steps = np.angle(np.exp(1j * np.diff([3.0, *turn])))
    np.testing.assert_allclose(steps, 2 * np.pi / 3)
    assert abs(np.angle(np.exp(1j * (turn[-1] - 3.0)))) < 1e-9
