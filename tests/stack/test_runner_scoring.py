"""Scoring a navigation goal from the simulator's ground-truth track and event log."""

from __future__ import annotations

import types

import numpy as np
import pytest

from stack.runner import (
    TARGET_TOLERANCE_M,
    GoalResult,
    StackRun,
    distance_to_box,
    score_goal,
)


def _track(end_xy: tuple[float, float]) -> np.ndarray:
    """A straight drive from the origin to end_xy over 10 s: t, x, y, yaw, v, curb, ped."""
    t = np.linspace(0.0, 10.0, 101)
    xy = np.outer(t / 10.0, end_xy)
    return np.column_stack(
        [t, xy, np.zeros_like(t), np.ones_like(t), np.full_like(t, 1.5), np.full_like(t, 3.0)]
    )


def test_distance_to_box_is_zero_inside_and_euclidean_outside() -> None:
    box = (0.0, 0.0, 2.0, 1.0)
    assert distance_to_box(np.array([1.0, 0.5]), box) == 0.0
    assert distance_to_box(np.array([3.0, 0.5]), box) == pytest.approx(1.0)
    assert distance_to_box(np.array([5.0, 5.0]), box) == pytest.approx(5.0)


@pytest.mark.parametrize(
    ("end_x", "ok"),
    [(8.0, True), (10.0 - 1.0 - TARGET_TOLERANCE_M + 0.1, True), (4.0, False)],
)
def test_success_is_measured_to_the_target_footprint(end_x: float, ok: bool) -> None:
    # a 2 m wide bench centred at x=10: stopping 2.5 m from its near edge is 3.5 m from its
    # centre, and still at the bench
    g = GoalResult(
        "go to the bench", accepted=True, outcome="succeeded", t_start_s=0.0, t_end_s=10.0
    )
    g.gt_target_xy_m, g.gt_target_footprint_m = (10.0, 0.0), (9.0, -0.3, 11.0, 0.3)
    score_goal(g, _track((end_x, 0.0)), [])
    assert g.gt_target_error_m == pytest.approx(9.0 - end_x)
    assert g.succeeded is ok


def test_a_curb_contact_or_collision_in_the_goal_window_fails_it() -> None:
    g = GoalResult(
        "go to the bench", accepted=True, outcome="succeeded", t_start_s=0.0, t_end_s=10.0
    )
    g.gt_target_xy_m, g.gt_target_footprint_m = (10.0, 0.0), (9.0, -0.3, 11.0, 0.3)
    events = [{"t_s": 4.0, "kind": "curb_contact"}, {"t_s": 12.0, "kind": "pedestrian_collision"}]
    score_goal(g, _track((8.0, 0.0)), events)
    assert g.curb_violations == 1 and g.collisions == 0  # the collision is after the window
    assert not g.succeeded
    assert g.path_length_m == pytest.approx(8.0)


@pytest.mark.parametrize(("target_x", "ok"), [(2.0, True), (9.5, False)])
def test_a_goal_that_ends_at_once_is_scored_where_the_robot_stands(
    target_x: float, ok: bool
) -> None:
    # "go to the door" said 2 m from a door ends at once and has reached it; "the second
    # door" ending at once 9.5 m from the second door has not, whatever the planner says
    g = GoalResult("go to the door", accepted=True, outcome="succeeded", t_start_s=0.0)
    g.t_end_s = 0.0
    g.gt_target_footprint_m = (target_x - 0.5, 0.83, target_x + 0.5, 0.91)
    score_goal(g, _track((8.0, 0.0)), [])
    assert g.gt_target_error_m == pytest.approx(np.hypot(target_x - 0.5, 0.83))
    assert g.succeeded is ok
    assert g.time_to_goal_s == 0.0 and np.isnan(g.path_over_shortest)


def _refusing_run(answer):
    """A ``StackRun`` without processes whose planner answers ``answer(sim_s)``."""
    run = StackRun.__new__(StackRun)
    run.sim_time_ns, calls = 0, []

    class Client:
        def request(self, text):
            return types.SimpleNamespace(text=text)

        def call(self, req, timeout_s):
            calls.append(run.sim_time_ns / 1e9)
            return types.SimpleNamespace(accepted=False, reason=answer(run.sim_time_ns / 1e9))

    def wait(seconds, wall_timeout_s):
        run.sim_time_ns += int(seconds * 1e9)
        return True

    run.client, run.wait_sim_time = Client(), wait
    return run, calls


def test_a_refused_goal_is_asked_again_until_the_robot_has_looked() -> None:
    # refused while the robot turns to look for 30 s: asked again for 20 s after that
    run, calls = _refusing_run(
        lambda t: "no door known; looking round" if t < 30 else "only 1 door known ahead"
    )
    g = run.run_goal("go to the second door", 60.0, 600.0, retry_for_sim_s=20.0)
    assert g.outcome == "refused" and g.reason == "only 1 door known ahead"
    assert calls[-1] == pytest.approx(48.0)  # the last look answer at 28 s, and 20 s more
    # refused without a look: asked again for 20 s only
    run, calls = _refusing_run(lambda t: "only 1 door known ahead")
    g = run.run_goal("go to the second door", 60.0, 600.0, retry_for_sim_s=20.0)
    assert g.outcome == "refused" and calls[-1] == pytest.approx(20.0, abs=0.1)


def test_a_refused_goal_is_asked_again_while_the_robot_looks_closer() -> None:
    # a glance at what the map holds only in part counts as a look too
    run, calls = _refusing_run(
        lambda t: (
            "'door' only glimpsed so far: door #11 seen 2 times (< 3); looking closer at [5.9, 4.7]"
            if t < 10
            else "'door' only glimpsed so far: door #11 seen 2 times (< 3)"
        )
    )
    g = run.run_goal("go to the white door", 60.0, 600.0, retry_for_sim_s=20.0)
    assert g.outcome == "refused" and "looking closer" not in g.reason
    assert calls[-1] == pytest.approx(28.0)  # the last glance answer at 8 s, and 20 s more
