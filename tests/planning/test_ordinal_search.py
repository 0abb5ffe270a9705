"""A go-to counted ahead with too few such objects known ahead is a search, never a guess.

"Now go to the second door" with one door known ahead: the planner drives ahead along the
heading the command was given in (``PlannerNodeConfig.ordinal_search_m``), counts the phrase
again from where it was asked, and heads for the door once it is counted; at the search's end
without it, the goal fails saying how far it looked and what it found.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from planning.goal_state import load_goal, save_goal
from planning.planner_node import PlannerNodeConfig
from tests.planning.test_crossing_nonfree import _text_node
from tests.planning.test_goals import make_grid, make_object


def _corridor_node(cfg: PlannerNodeConfig, resolver, objects, pose=(1.0, 4.0, 0.0)):
    return _text_node(cfg, resolver, make_grid(np.zeros((80, 160), bool)), list(pose), objects)


def test_the_second_door_with_one_known_ahead_starts_a_search_ahead(resolver) -> None:
    cfg = PlannerNodeConfig()
    first = make_object(1, "door", 3.0, 4.9)  # 2 m ahead, on the left
    behind = make_object(2, "door", 0.2, 3.1)  # behind the start: not counted
    node = _corridor_node(cfg, resolver, [first, behind])
    res = node._handle_text("now go to the second door")
    assert res.accepted, res.reason
    assert res.reason == (
        "asked for 'second door' but only 1 door known ahead: searching up to 12 m ahead"
    )
    goal = node.goal
    assert goal is not None and goal.searching and goal.object_id is None
    assert goal.label == "second door" and not goal.pose_checked
    np.testing.assert_allclose(goal.pose, [13.0, 4.0, 0.0])  # 12 m along the heading
    assert res.position.x == pytest.approx(13.0) and res.goal_id == goal.goal_id
    np.testing.assert_allclose(goal.origin_xy, [1.0, 4.0])
    assert goal.origin_yaw == 0.0
    # a heading other than +x: the search runs along it
    square = make_grid(np.zeros((300, 300), bool))
    node = _text_node(cfg, resolver, square, [4.0, 1.0, math.pi / 2], [first])
    assert node._handle_text("go to the third door").accepted
    np.testing.assert_allclose(node.goal.pose[:2], [4.0, 13.0], atol=1e-9)


def test_a_search_heads_for_the_door_once_it_is_counted_from_where_it_was_asked(
    resolver,
) -> None:
    cfg = PlannerNodeConfig()
    first = make_object(1, "door", 3.0, 4.9)
    node = _corridor_node(cfg, resolver, [first])
    assert node._handle_text("now go to the second door").accepted
    goal, grid = node.goal, node.grid_view.grid
    on_way = np.array([5.0, 4.0, 0.0])  # the robot has driven 4 m
    node._search(goal, grid, on_way)
    assert goal.searching  # still one door
    # a door seen beside the start's back wall is behind where it was asked: not counted
    node.objects = [first, make_object(3, "door", 0.1, 3.1)]
    node._search(goal, grid, on_way)
    assert goal.searching
    # the brown door 9.5 m on is the second counted from the start, though from where the
    # robot is now the first door is behind it and the brown one is the first
    brown = make_object(4, "door", 10.5, 3.1, seen=5, views=5)
    node.objects = [first, brown]
    node._search(goal, grid, on_way)
    # ... taken once its views admit it (``GoalConfig.view_admit_odds``): a passer-by read as
    # a door 3 times in 5 views was corridor_crowd's "second door"
    assert goal.searching and goal.search_why == (
        "the second door counted would be door #4, not certain yet: detected on 5 of the 5 "
        "frames that had it in view"
    )
    brown = make_object(4, "door", 10.5, 3.1, seen=8, views=8)
    node.objects = [first, brown]
    node._search(goal, grid, on_way)
    assert not goal.searching and goal.object_id == 4 and goal.label == "door"
    assert goal.pose_checked and abs(goal.pose[0] - 10.5) < 2.6
    assert any("found the second door after 4.0 m" in line for line in node.log.lines)
    # the third door, asked where only the first is known, is not the brown door
    node = _corridor_node(cfg, resolver, [first])
    assert node._handle_text("go to the third door").accepted
    node.objects = [first, brown]
    node._search(node.goal, grid, on_way)
    assert node.goal.searching
    assert node.goal.search_why == "asked for 'third door' but only 2 door known ahead"
    assert node._search_failed(node.goal, on_way) == (
        "searched 4.0 m ahead: asked for 'third door' but only 2 door known ahead"
    )


def test_what_is_not_counted_ahead_is_refused_as_before(resolver) -> None:
    cfg = PlannerNodeConfig()
    first = make_object(1, "door", 3.0, 4.9)
    node = _corridor_node(cfg, resolver, [first])
    # a superlative counts all round: the nearest door is the one known
    assert node._handle_text("go to the nearest door").accepted
    assert not node.goal.searching and node.goal.object_id == 1
    for text, why in (
        ("go to the second moon", "nothing known matches 'moon'"),
        ("go to the second bench", "nothing known matches 'bench'"),
        ("go to the last door", None),  # the last known one ahead is the first
    ):
        node = _corridor_node(cfg, resolver, [first])
        res = node._handle_text(text)
        if why is None:
            assert res.accepted and not node.goal.searching
        else:
            assert not res.accepted and res.reason.startswith(why), res.reason
            assert node.goal is None
    # with the search off, the count refuses as before (and the robot looks ahead)
    off = PlannerNodeConfig(ordinal_search_m=None)
    node = _corridor_node(off, resolver, [first])
    res = node._handle_text("now go to the second door")
    assert not res.accepted and "only 1 door known ahead" in res.reason
    assert node.goal is None


def test_where_its_last_goal_ended_a_count_ahead_keeps_the_heading(resolver) -> None:
    # corridor_crowd: "go to the door" ended at the start; counted all round, "the second
    # door" was the first door, with a patch of the end wall behind the start read as a door
    cfg = PlannerNodeConfig()
    first = make_object(1, "door", 3.0, 4.9)
    behind = make_object(2, "door", 0.0, 3.1)
    node = _corridor_node(cfg, resolver, [first, behind])
    node.arrived_xy = np.array([1.0, 4.0])
    res = node._handle_text("now go to the second door")
    assert res.accepted and node.goal.searching, res.reason  # not door #1
    # with the heading that goal was given in known, the count and the search run along it,
    # not along where the robot faces now: corridor_crowd's robot had turned 116 deg to look
    # at a door for its first goal, and searched for the second into the side wall
    node = _corridor_node(cfg, resolver, [first, behind], pose=(1.0, 4.0, 2.02))
    node.arrived_xy, node.arrived_yaw = np.array([1.0, 4.0]), 0.0
    res = node._handle_text("now go to the second door")
    assert res.accepted and node.goal.searching, res.reason
    assert node.goal.origin_yaw == 0.0 and node.goal.pose[0] > 10.0
    node = _corridor_node(cfg, resolver, [first, behind], pose=(1.0, 4.0, 2.02))
    node.arrived_xy = np.array([1.0, 4.0])  # that heading unknown: its own, never all round
    res = node._handle_text("now go to the second door")
    assert res.accepted and node.goal.searching, res.reason
    assert node.goal.origin_yaw == pytest.approx(2.02)
    # a plain go-to there still ranks by plain distance (``arrived_here_m``)
    node = _corridor_node(cfg, resolver, [first, behind])
    node.arrived_xy = np.array([1.0, 4.0])
    assert node._handle_text("go to the door").accepted
    assert node.goal.object_id == 2 and node.goal.origin_yaw is None


def test_a_search_is_saved_and_resumed_as_a_search(resolver, tmp_path) -> None:
    cfg = PlannerNodeConfig()
    node = _corridor_node(cfg, resolver, [make_object(1, "door", 3.0, 4.9)])
    node.state_path = tmp_path / "planner_state.json"
    assert node._handle_text("now go to the second door").accepted
    saved = load_goal(node.state_path, node.state_path.stat().st_mtime, 60.0)
    assert saved is not None and saved.searching and saved.active
    assert saved.origin_xy == (1.0, 4.0) and saved.origin_yaw == 0.0
    # a restarted planner takes it up as a search, its phrase parsed again
    again = _corridor_node(cfg, resolver, [make_object(1, "door", 3.0, 4.9)])
    again.state_path = node.state_path
    again.cfg = PlannerNodeConfig(resume_max_age_s=1e9)
    again.goal, again.start_pose = None, None
    again.log.warning = again.log.info  # type: ignore[attr-defined]
    again._resume()
    goal = again.goal
    assert goal is not None and goal.searching and goal.phrase is None
    again.objects.append(make_object(4, "door", 10.5, 3.1))
    again._search(goal, again.grid_view.grid, np.array([5.0, 4.0, 0.0]))
    assert goal.object_id == 4 and goal.phrase is not None and goal.phrase.ordinal == 2
    # a saved file with a bad origin is refused whole
    bad = node.state_path.read_text().replace('"origin_yaw": 0.0', '"origin_yaw": NaN')
    node.state_path.write_text(bad)
    assert load_goal(node.state_path, node.state_path.stat().st_mtime, 60.0) is None
    ended = dict(saved.__dict__, searching=False, origin_xy=None, origin_yaw=None)
    save_goal(node.state_path, type(saved)(**ended))
    assert not load_goal(node.state_path, node.state_path.stat().st_mtime, 60.0).searching


def test_a_search_facing_the_corridor_wall_goes_along_the_corridor(resolver) -> None:
    # corridor_crowd: the robot faced 55 deg off the corridor's axis (it had turned to look
    # for its first door); searching along that heading it held at once, facing the wall
    from planning.planner_node import GridView, search_heading

    walls = np.zeros((40, 200), bool)  # 20 x 4 m; a 1.8 m corridor along x at y 1.1-2.9 m
    walls[:11, :] = walls[29:, :] = True
    walls[:, :2] = True  # the end wall behind the start
    behind_walls = np.zeros_like(walls)  # the sensors see the walls' faces, nothing past them
    behind_walls[:10, :] = behind_walls[30:, :] = True
    cfg = PlannerNodeConfig()
    first = make_object(1, "door", 3.0, 2.9)
    node = _text_node(cfg, resolver, make_grid(walls), [1.5, 2.0, np.radians(55)], [first])
    node.grid_view = GridView(node.grid_view.grid, behind_walls, node.grid_view.safety_cost)
    res = node._handle_text("now go to the second door")
    assert res.accepted, res.reason
    assert abs(node.goal.pose[2]) < 1e-9  # along the corridor
    np.testing.assert_allclose(node.goal.pose[:2], [13.5, 2.0], atol=1e-9)
    assert node.goal.origin_yaw == pytest.approx(np.radians(55))  # counted as asked
    # the blind zone's fill beyond the wall (passable on the grid, never observed) is not
    # ground to search: only a thin wall line stands between it and the robot, boxed in
    thin = np.zeros((60, 200), bool)  # the corridor at y 2.1-3.9 m, walls 0.2 m thick
    thin[19:21, :] = thin[39:41, :] = True
    thin[:, 22:25] = True  # and walkers standing across it 0.7 m ahead
    unseen = np.zeros_like(thin)
    unseen[:19, :] = unseen[41:, :] = True
    node = _text_node(cfg, resolver, make_grid(thin), [1.5, 3.0, np.radians(55)], [first])
    node.grid_view = GridView(node.grid_view.grid, unseen, node.grid_view.safety_cost)
    first_up = make_object(1, "door", 3.0, 3.9)
    node.objects = [first_up]
    assert node._handle_text("now go to the second door").accepted
    assert abs(node.goal.pose[2]) < np.radians(10)  # along the corridor (a ray along it at 5
    # deg meets its wall's face within the reach only)
    # with the corridor ahead unseen too (the crowd hides it), no way is seen farther than
    # another: the heading stays near the one asked for
    unseen[:, 25:] = True
    node = _text_node(cfg, resolver, make_grid(thin), [1.5, 3.0, np.radians(55)], [first_up])
    node.grid_view = GridView(node.grid_view.grid, unseen, node.grid_view.safety_cost)
    assert node._handle_text("now go to the second door").accepted
    assert node.goal.pose[2] > np.radians(30)
    # facing 80 deg off, it goes along the corridor too
    grid = make_grid(walls)
    passable = node.replanner.planner.passable(grid.cost, grid.signed_distance_m)
    yaw = search_heading(passable, 0.1, np.zeros(2), np.array([1.5, 2.0]), np.radians(80), 12)
    assert abs(yaw) < 1e-9
    # boxed in by walkers standing across the corridor 1 m ahead: still along it
    boxed = walls.copy()
    boxed[:, 25:28] = True
    passable = node.replanner.planner.passable(
        make_grid(boxed).cost, make_grid(boxed).signed_distance_m
    )
    yaw = search_heading(passable, 0.1, np.zeros(2), np.array([1.5, 2.0]), np.radians(55), 12)
    assert abs(yaw) < 1e-9
    # open ground: straight ahead, whatever the reach
    open_ = np.ones((300, 300), bool)  # 30 x 30 m, all mapped and passable
    for heading in (0.0, 1.0, -2.5):
        got = search_heading(open_, 0.1, np.zeros(2), np.array([15.0, 15.0]), heading, 12.0)
        assert got == pytest.approx(heading)


def test_a_search_boxed_in_takes_its_way_from_the_newer_map_and_goes_on(resolver) -> None:
    # corridor_crowd: walkers mapped as obstacles boxed the robot in, and the corridor ahead
    # was unseen; the search held facing the wall, and never went on once the crowd moved
    from planning.planner_node import GridView

    cfg = PlannerNodeConfig()
    walls = np.zeros((60, 100), bool)  # the corridor at y 2.1-3.9 m, mapped 10 m of it
    walls[19:21, :] = walls[39:41, :] = True
    boxed = walls.copy()
    boxed[:, 19:22] = True  # walkers across it 0.4 m ahead
    boxed[:, 9:12] = True  # and behind it
    unseen = np.zeros_like(walls)
    unseen[:19, :] = unseen[41:, :] = True
    unseen[:, 22:] = True  # beyond them nothing is seen
    first = make_object(1, "door", 2.5, 3.9)
    node = _text_node(cfg, resolver, make_grid(boxed), [1.5, 3.0, np.radians(55)], [first])
    node.grid_view = GridView(node.grid_view.grid, unseen, node.grid_view.safety_cost)
    assert node._handle_text("now go to the second door").accepted
    goal = node.goal
    assert goal.pose[2] > 0.3  # not along the corridor: little of it is seen
    here = np.array([1.5, 3.0, np.radians(55)])
    grid = node.grid_view.grid
    assert node._nav_target(goal, grid, here, 10**9) is None and goal.holding
    # the crowd moves on: the corridor is seen (to its walls' faces), and free
    open_grid = make_grid(walls)
    beyond = np.zeros_like(walls)
    beyond[:19, :] = beyond[41:, :] = True
    node.grid_view = GridView(open_grid, beyond, open_grid.cost)
    node._search(goal, open_grid, here)
    along = goal.pose[2]
    assert abs(along) < np.radians(10)  # along the corridor now
    assert any(re.search(r"searching along -?\d deg now", line) for line in node.log.lines)
    # the crowd closes in again: little to choose between the ways, and the way stays
    boxed_view = GridView(grid, unseen, grid.cost)
    node.grid_view = boxed_view
    node._search(goal, grid, here)
    assert goal.pose[2] == along
    node.grid_view = GridView(open_grid, beyond, open_grid.cost)
    wp = node._nav_target(goal, open_grid, here, 3 * 10**9)
    assert wp is not None and not goal.holding and wp[0] > 9.0  # a search's hold ends
    # once on its way, the way stays
    on = np.array([4.0, 3.0, 0.0])
    goal.pose = np.r_[goal.pose[:2], 0.3]
    node._search(goal, open_grid, on)
    assert goal.pose[2] == pytest.approx(0.3)


def test_a_search_way_a_few_degrees_off_a_corridor_runs_along_its_walls() -> None:
    # corridor_crowd: the way chosen in 5-degree steps from the robot's heading ran 10 deg off
    # the corridor's axis; its end, 12 m along it, lay 1.2 m beyond the left wall, and the
    # robot turned to that wall 1 m in
    import math

    from planning.planner_node import passage_heading

    res, origin = 0.1, np.array([-10.0, -10.0])
    xs = origin[0] + (np.arange(200) + 0.5) * res
    X, Y = np.meshgrid(xs, xs)
    axis = math.radians(3.0)
    across = -X * math.sin(axis) + Y * math.cos(axis)
    walls = np.abs(np.abs(across) - 0.9) < 0.1  # a 1.8 m corridor along 3 deg, 20 m of it
    here = np.array([0.0, 0.1])
    for asked in (10.0, -12.0, 0.0, 26.0, -40.0):
        got = passage_heading(walls, res, origin, here, math.radians(asked))
        assert math.degrees(got) == pytest.approx(3.0, abs=0.3)
        end = here + 12.0 * np.array([math.cos(got), math.sin(got)])
        assert abs(-end[0] * math.sin(axis) + end[1] * math.cos(axis)) < 0.9  # inside
    # a way 60 deg off the walls crosses the corridor: it is left as it is
    assert passage_heading(walls, res, origin, here, math.radians(60.0)) == math.radians(60.0)
    # no line of cells (a walker's blob, open ground): the way asked for
    blob = np.zeros_like(walls)
    blob[95:105, 110:118] = True
    assert passage_heading(blob, res, origin, here, 0.2) == 0.2
    assert passage_heading(np.zeros_like(walls), res, origin, here, -0.4) == -0.4
    # a wall seen only beyond the reach does not turn it
    far = np.zeros_like(walls)
    far[:, 160] = True  # a wall along y at x = 6 m
    assert passage_heading(far, res, origin, here, math.radians(80.0)) == math.radians(80.0)


def test_a_search_that_would_end_in_a_walls_margin_turns_to_end_in_the_open() -> None:
    # corridor_crowd: re-aimed along 5 deg, the search ended at y 0.99 m, the walls at 0.9 m
    from planning.planner_node import heading_ending_in_the_open
    from planning.traversability import signed_distance

    occ = np.zeros((40, 200), bool)  # y 0-4 m, the corridor's floor y 1.1-2.9 m
    occ[:11, :] = occ[29:, :] = True
    sd = signed_distance(occ, 0.1, 5.0)
    here = np.array([0.5, 1.7])
    five = np.radians(5.0)
    new = heading_ending_in_the_open(here, five, 12.0, sd, 0.1, np.zeros(2), 0.55)
    end_y = here[1] + 12.0 * np.sin(new)
    assert 0.0 < new < five and 1.1 + 0.55 <= end_y <= 2.9 - 0.55  # the nearest heading
    assert new >= np.radians(3.0) - 1e-9  # that ends in the open: turned no further
    # ending in the open already, or on unseen ground: as it was
    assert heading_ending_in_the_open(here, 0.0, 12.0, sd, 0.1, np.zeros(2), 0.55) == 0.0
    unseen = sd.copy()
    unseen[:, 100:] = np.nan
    assert heading_ending_in_the_open(here, five, 12.0, unseen, 0.1, np.zeros(2), 0.55) == five
    # nowhere within the turn: as it was
    assert heading_ending_in_the_open(here, 1.2, 12.0, sd, 0.1, np.zeros(2), 0.55) == 1.2
