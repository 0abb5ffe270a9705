"""Safety layer: stops, slow-down, recovery, limits, NaN."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.planner_node import StandstillClock
from planning.safety import (
    SafetyConfig,
    SafetyInputs,
    SafetyMonitor,
    SafetyOutput,
    SafetyState,
    clamp_command,
    footprint_distance,
)

TICK_NS = 50_000_000


def inputs(k: int, cmd=(0.8, 0.2), **kw) -> SafetyInputs:
    base = dict(
        stamp_ns=k * TICK_NS,
        command=np.array(cmd, dtype=float),
        odom_age_s=0.02,
        map_age_s=0.1,
        pose=np.array([0.0, 0.0, 0.0]),
    )
    base.update(kw)
    return SafetyInputs(**base)


def warm(mon: SafetyMonitor, n: int = 20) -> None:
    for k in range(n):
        mon.step(inputs(k, pose=np.array([0.04 * k, 0.0, 0.0])))


def test_normal_command_passes_within_limits():
    mon = SafetyMonitor()
    warm(mon)
    out = mon.step(inputs(20, pose=np.array([0.8, 0.0, 0.0])))
    assert out.state == SafetyState.OK
    np.testing.assert_allclose(out.command, [0.8, 0.2])


@pytest.mark.parametrize(
    "kw",
    [
        {"estop": True},
        {"odom_age_s": 0.25},
        {"map_age_s": 1.5},
        {"odom_age_s": float("nan")},
        {"map_age_s": -1.0},
        {"command": np.array([np.nan, 0.0])},
        {"obstacles_xy": np.array([[0.2, 0.1]])},
    ],
)
def test_stop_conditions_zero_at_once(kw):
    mon = SafetyMonitor()
    warm(mon)
    out = mon.step(inputs(20, **kw))
    assert out.state == SafetyState.STOP
    np.testing.assert_array_equal(out.command, [0.0, 0.0])
    assert out.reasons


def test_obstacle_ahead_within_margin_blocks_forward_only():
    cfg = SafetyConfig()
    mon = SafetyMonitor(cfg)
    warm(mon)
    ahead = np.array([[cfg.footprint_length_m / 2 + 0.05, 0.0]])
    out = mon.step(inputs(20, obstacles_xy=ahead))
    assert out.command[0] == 0.0 and out.command[1] == 0.0
    behind = np.array([[-cfg.footprint_length_m / 2 - 0.05, 0.0]])
    out = mon.step(inputs(21, cmd=(0.5, 0.0), obstacles_xy=behind))
    assert out.command[0] > 0.0


def test_a_turn_on_the_spot_is_held_only_by_what_it_could_sweep():
    """An obstacle in the margin band beside a front corner, but outside the circle the
    footprint sweeps turning on the spot, stops the robot driving on, not turning away; one
    beside the robot's flank, inside that circle, stops the turn too. The turn left over keeps
    the acceleration limit."""
    cfg = SafetyConfig()
    corner = np.array([[cfg.footprint_length_m / 2 + 0.05, -cfg.footprint_width_m / 2 - 0.065]])
    assert np.linalg.norm(corner) > 0.5  # the swept radius is 0.445 m
    mon = SafetyMonitor(cfg)
    warm(mon)
    outs = [mon.step(inputs(20 + k, cmd=(0.4, 0.8), obstacles_xy=corner)) for k in range(10)]
    assert all(o.command[0] == 0.0 for o in outs)
    assert all("obstacle ahead within margin" in o.reasons for o in outs)
    assert not any("no rotation near obstacle" in o.reasons for o in outs)
    assert outs[-1].command[1] == pytest.approx(0.8)
    steps = np.diff([0.2] + [o.command[1] for o in outs])  # the warm-up turned at 0.2 rad/s
    assert np.all(np.abs(steps) <= cfg.max_yaw_accel_radps2 * TICK_NS * 1e-9 + 1e-9)
    flank = np.array([[-0.05, -cfg.footprint_width_m / 2 - 0.05]])
    mon = SafetyMonitor(cfg)
    warm(mon)
    out = mon.step(inputs(20, cmd=(0.4, 0.8), obstacles_xy=flank))
    assert out.command[1] == 0.0 and "no rotation near obstacle" in out.reasons
    assert out.command[0] > 0.0  # beside the rear half: driving on is not towards it


def test_a_robot_turned_towards_a_curb_may_turn_away_from_it_not_towards_it():
    """campus_crowd: stopped 0.45 m from the curb with its nose turned 22 deg towards it,
    the robot could neither turn (its front corner 0.06 m from the curb), nor back onto
    unseen ground, nor go on, and its recoveries ran out. The turn that brings the footprint
    nowhere nearer (the nose away from the curb) is allowed; the other way, and any turn
    with a walker in the swept circle, is not (``SafetyConfig.turn_away_check_rad``)."""
    yaw = -0.38
    xs = np.arange(-1.0, 1.0, 0.05)
    curb_w = np.c_[xs, np.full_like(xs, -0.45)]  # the curb's edge, in the map at y -0.45 m
    c, s_ = np.cos(yaw), np.sin(yaw)
    curb = np.c_[c * curb_w[:, 0] + s_ * curb_w[:, 1], -s_ * curb_w[:, 0] + c * curb_w[:, 1]]
    cfg = SafetyConfig()
    d = footprint_distance(curb, cfg.footprint_length_m, cfg.footprint_width_m)
    assert 0.0 < d.min() <= cfg.stop_margin_m  # in the margin band, by the front corner

    def turn(rate: float, config: SafetyConfig = cfg, **kw) -> SafetyOutput:
        mon = SafetyMonitor(config)
        warm(mon)
        return mon.step(inputs(20, cmd=(0.0, rate), obstacles_xy=curb, **kw))

    assert turn(0.5).command[1] > 0.0  # left: the nose away from the curb
    out = turn(-0.5)
    assert out.command[1] == 0.0 and "no rotation near obstacle" in out.reasons
    off = SafetyConfig(turn_away_check_rad=None)
    assert turn(0.5, off).command[1] == 0.0  # the rule before: no turn at all
    walker = np.array([[-0.2, 0.4]])  # a walker by the left flank, in the swept circle
    out = turn(0.5, pedestrians_xy=walker, pedestrian_radii_m=np.array([0.05]))
    assert out.command[1] == 0.0 and "no rotation near obstacle" in out.reasons


def test_a_turn_is_checked_by_how_near_the_turned_footprint_comes():
    from planning.safety import turn_distances

    cfg = SafetyConfig()
    fp = (cfg.footprint_length_m, cfg.footprint_width_m)
    pts = np.array([[0.35, -0.05], [0.0, 0.0], [1.0, 0.0]])
    d0 = turn_distances(pts, 0.0, *fp)
    np.testing.assert_allclose(d0, [0.0, -0.275, 0.65], atol=1e-12)
    # turned left: the point on the front edge's right half goes in, the centre stays, and
    # the point 1 m ahead comes nearer (to the front's rotated edge)
    d = turn_distances(pts, 0.1, *fp)
    assert d[0] < 0.0 and d[1] == pytest.approx(-0.275) and 0.6 < d[2] < 0.65


def test_grid_obstacle_in_footprint_holds_the_robot_but_lets_it_back_away():
    """A lethal map cell on the footprint's edge (it may be a thing the robot touches, or a
    walker's traces beside it that the LiDAR cannot see again) stops motion towards it and
    any rotation, at once; backing away from it is allowed, and held that long the robot
    counts as stuck and backs up. One wholly under the robot holds nothing. A pedestrian or
    a live point inside the footprint stops it outright."""
    cost = np.zeros((40, 40), dtype=np.float32)
    cost[19:21, 23] = 1.0  # lethal cells 0.35 m ahead of a robot at (2, 2): its front edge
    cfg = SafetyConfig(held_timeout_s=1.0, stuck_time_s=1.0)
    mon = SafetyMonitor(cfg)
    warm(mon)
    kw = dict(grid_cost=cost, grid_resolution_m=0.1, grid_origin_xy_m=np.zeros(2))
    at = np.array([2.0, 2.0, 0.0])
    out = mon.step(inputs(20, pose=at, **kw))
    assert out.state == SafetyState.STOP and np.all(out.command == 0.0)
    assert "map cells under footprint" in out.reasons
    assert "obstacle ahead within margin" in out.reasons
    assert "no rotation near obstacle" in out.reasons
    out = mon.step(inputs(21, cmd=(-0.2, 0.3), pose=at, **kw))
    assert out.command[0] < 0.0 and out.command[1] == 0.0
    # commanded on towards them and never moving, it gives up waiting and backs up
    later = [mon.step(inputs(22 + k, cmd=(0.5, 0.0), pose=at, **kw)) for k in range(60)]
    first = next(i for i, o in enumerate(later) if o.state == SafetyState.RECOVERING)
    assert 15 <= first <= 45 and later[first].command[0] < 0.0
    # half a metre back, the cells are outside footprint + margin
    mon = SafetyMonitor(cfg)
    warm(mon)
    out = mon.step(inputs(20, pose=np.array([1.5, 2.0, 0.0]), **kw))
    assert out.command[0] > 0.0
    # cells wholly under the robot (0.15 m ahead of its centre) hold nothing
    deep = np.zeros_like(cost)
    deep[19:21, 21] = 1.0
    mon = SafetyMonitor(cfg)
    warm(mon)
    kw["grid_cost"] = deep
    out = mon.step(inputs(20, pose=at, **kw))
    assert out.state == SafetyState.OK and out.command[0] > 0.0 and out.command[1] != 0.0
    assert "map cells under footprint" in out.reasons
    # a walker inside the footprint is no map cell: a stop at once
    mon = SafetyMonitor()
    warm(mon)
    out = mon.step(inputs(20, pose=at, pedestrians_xy=np.array([[0.2, 0.0]])))
    assert out.state == SafetyState.STOP and "obstacle inside footprint" in out.reasons


def test_slow_near_pedestrians():
    cfg = SafetyConfig()
    mon = SafetyMonitor(cfg)
    warm(mon)
    # the body's edge (the centre less the default radius) at the near distance
    peds = np.array(
        [[cfg.footprint_length_m / 2 + cfg.pedestrian_radius_m + cfg.near_distance_m, 0.0]]
    )
    for k in range(20, 40):
        out = mon.step(inputs(k, cmd=(1.0, 0.0), pedestrians_xy=peds))
        assert out.state == SafetyState.SLOW
    assert out.command[0] == pytest.approx(cfg.slow_speed_mps, abs=1e-9)
    far = np.array([[10.0, 0.0]])
    mon2 = SafetyMonitor(cfg)
    warm(mon2)
    out2 = mon2.step(inputs(20, cmd=(0.8, 0.0), pedestrians_xy=far))
    assert out2.state == SafetyState.OK


def test_stuck_backs_up_then_replans():
    cfg = SafetyConfig(stuck_time_s=1.0, backup_time_s=0.5)
    mon = SafetyMonitor(cfg)
    states, replans = [], []
    for k in range(60):  # commanded forward, pose never changes
        out = mon.step(inputs(k, cmd=(0.5, 0.0)))
        states.append(out.state)
        replans.append(out.replan)
        if out.state == SafetyState.RECOVERING:
            assert out.command[0] < 0.0
    assert SafetyState.RECOVERING in states
    first = states.index(SafetyState.RECOVERING)
    assert first * TICK_NS * 1e-9 == pytest.approx(1.0, abs=0.1)
    assert any(replans[first:])
    assert mon.recoveries >= 1


def test_a_controller_blocked_at_standstill_backs_up_too():
    """The MPC braking on the clearance commands 0 m/s, which the command-based stuck test
    never sees: blocked that long, the robot backs up and replans all the same; blocked for
    less, it waits."""
    cfg = SafetyConfig(stuck_time_s=1.0, backup_time_s=0.5)
    mon = SafetyMonitor(cfg)
    warm(mon)
    out = mon.step(
        inputs(20, cmd=(0.0, 0.0), pose=np.array([0.76, 0.0, 0.0]), motion_blocked_s=0.9)
    )
    assert out.state == SafetyState.OK and mon.recoveries == 0  # braking from 0.8 m/s
    out = mon.step(
        inputs(21, cmd=(0.0, 0.0), pose=np.array([0.76, 0.0, 0.0]), motion_blocked_s=1.0)
    )
    assert out.state == SafetyState.RECOVERING and out.command[0] < 0.0
    assert mon.recoveries == 1
    later = [
        mon.step(inputs(k, cmd=(0.0, 0.0), pose=np.array([0.76, 0.0, 0.0]))) for k in range(22, 40)
    ]
    assert any(o.replan for o in later)


def test_a_robot_given_no_motion_for_any_mix_of_reasons_backs_up_at_the_wedge_timeout():
    """``wedged_s`` (the planner's ``StandstillClock``: failed plans, rejected solutions and
    commands this layer held back, in any mix) makes the robot stuck at ``wedged_timeout_s``,
    where none of the single-cause timers would ever run out; before it, the robot waits."""
    cfg = SafetyConfig(stuck_time_s=1.0, backup_time_s=0.5, wedged_timeout_s=4.0)
    mon = SafetyMonitor(cfg)
    warm(mon)
    still = np.array([0.76, 0.0, 0.0])
    for k, blocked_s in ((20, 0.0), (21, 0.9), (22, 3.9)):  # each single timer under 1 s
        out = mon.step(
            inputs(k, cmd=(0.0, 0.0), pose=still, motion_blocked_s=0.5, wedged_s=blocked_s)
        )
        assert out.state != SafetyState.RECOVERING and mon.recoveries == 0
    out = mon.step(inputs(23, cmd=(0.0, 0.0), pose=still, motion_blocked_s=0.5, wedged_s=4.0))
    assert out.state == SafetyState.RECOVERING and out.command[0] < 0.0
    assert "stuck: recovery 1" in out.reasons and mon.recoveries == 1


def test_the_standstill_clock_runs_through_every_cause_and_stops_on_motion_or_by_choice():
    """corridor_crowd's robot, facing a wall it had turned to, stood 110 s: its plan failed
    every few ticks between rejected solutions, and each reset the other's timer. The clock
    runs on through such a mix, and stops when the robot moves or stands by choice."""
    clock = StandstillClock()
    s = 1_000_000_000
    clock.tick(0, moved=False, blocked=True)  # a failed plan
    clock.tick(1 * s, moved=False, blocked=True)  # a rejected solution
    clock.tick(5 * s, moved=False, blocked=True)  # a command the safety layer held back
    assert clock.seconds(12 * s) == pytest.approx(12.0)
    clock.tick(13 * s, moved=True, blocked=False)
    assert clock.seconds(14 * s) == 0.0
    clock.tick(15 * s, moved=False, blocked=True)
    clock.tick(16 * s, moved=False, blocked=False)  # the MPC chose to stand (or a hold)
    assert clock.seconds(20 * s) == 0.0


def test_held_behind_a_walker_waits_then_counts_as_stuck():
    """A walker whose body stands just ahead of the footprint holds the robot back: it waits (no
    recovery) for ``held_timeout_s``, then backs up as when stuck, however slowly the
    controller asks it on (0.05 m/s is under the stuck test's command floor; the demo's
    robot, held 35 s beside a walker's traces, never recovered)."""
    cfg = SafetyConfig(stuck_time_s=1.0, backup_time_s=0.5, held_timeout_s=2.0)
    edge = cfg.footprint_length_m / 2 + cfg.pedestrian_radius_m
    walker = np.array([[edge + 0.5 * cfg.pedestrian_margin_m, 0.0]])
    for v in (0.5, 0.05):
        mon = SafetyMonitor(cfg)
        states = [
            mon.step(inputs(k, cmd=(v, 0.0), pedestrians_xy=walker)).state for k in range(120)
        ]
        first = states.index(SafetyState.RECOVERING)
        assert first * TICK_NS * 1e-9 == pytest.approx(2.0, abs=0.15)
        assert SafetyState.STOP in states[:first]
        # the next hold after the back-up is timed anew: no second recovery at once
        again = [i for i, x in enumerate(states) if x == SafetyState.RECOVERING and i > first + 12]
        assert not again or (again[0] - first) * TICK_NS * 1e-9 >= 2.0
    # not asked on (the controller holds the robot itself), it waits
    mon = SafetyMonitor(cfg)
    states = [mon.step(inputs(k, cmd=(0.0, 0.0), pedestrians_xy=walker)).state for k in range(80)]
    assert SafetyState.RECOVERING not in states


def test_recoveries_exhausted_fail():
    cfg = SafetyConfig(stuck_time_s=0.5, backup_time_s=0.2, max_recoveries=1)
    mon = SafetyMonitor(cfg)
    states = [mon.step(inputs(k, cmd=(0.5, 0.0))).state for k in range(80)]
    assert SafetyState.FAILED in states


@pytest.mark.parametrize("behind", ["walker", "map cell", "nothing"])
def test_a_back_up_a_walker_stops_is_no_failed_recovery(behind: str) -> None:
    """Held by a wall ahead (a lethal map cell in the margin) and asked on, the robot counts
    as stuck and backs up. A walker just behind it stops the back-up at once: it waits among
    people, and however often that happens its goal is not given up. A map cell behind it,
    or a back-up that goes, counts as before, and the recoveries run out."""
    cfg = SafetyConfig(stuck_time_s=0.5, backup_time_s=0.2, held_timeout_s=1.0, max_recoveries=2)
    res = 0.1
    cost = np.zeros((40, 40), np.float32)
    org = np.array([-2.0, -2.0])
    ahead = cfg.footprint_length_m / 2 + 0.05  # the wall's cell within the stop margin
    cost[20, int((ahead - org[0]) / res)] = 1.0
    back = -(cfg.footprint_length_m / 2 + 0.05)
    walker = None
    if behind == "walker":
        walker = np.array([[back - cfg.pedestrian_radius_m, 0.0]])
    elif behind == "map cell":
        cost[20, int((back - org[0]) / res)] = 1.0
    mon = SafetyMonitor(cfg)
    states = [
        mon.step(
            inputs(
                k,
                cmd=(0.3, 0.0),
                pedestrians_xy=walker,
                grid_cost=cost,
                grid_resolution_m=res,
                grid_origin_xy_m=org,
            )
        ).state
        for k in range(400)
    ]
    assert SafetyState.RECOVERING in states
    assert (SafetyState.FAILED in states) == (behind != "walker"), behind
    assert (mon.recoveries_given_back > 0) == (behind == "walker")


def test_footprint_distance():
    d = footprint_distance(np.array([[0.0, 0.0], [1.0, 0.0], [0.35, 0.5]]), 0.7, 0.5)
    np.testing.assert_allclose(d, [0.0, 0.65, 0.25])


@settings(max_examples=200, deadline=None)
@given(
    v=st.floats(allow_nan=True, allow_infinity=True),
    w=st.floats(allow_nan=True, allow_infinity=True),
    pv=st.floats(-2, 2),
    pw=st.floats(-3, 3),
)
def test_clamp_never_exceeds_limits(v, w, pv, pw):
    cfg = SafetyConfig()
    out = clamp_command(np.array([v, w]), cfg, np.array([pv, pw]), 0.05)
    assert np.all(np.isfinite(out))
    assert cfg.min_speed_mps <= out[0] <= cfg.max_speed_mps
    assert abs(out[1]) <= cfg.max_yaw_rate_radps


@settings(max_examples=100, deadline=None)
@given(
    cmds=st.lists(
        st.tuples(
            st.floats(allow_nan=True, allow_infinity=True, width=32),
            st.floats(allow_nan=True, allow_infinity=True, width=32),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_monitor_output_always_within_limits(cmds):
    cfg = SafetyConfig()
    mon = SafetyMonitor(cfg)
    prev = np.zeros(2)
    for k, c in enumerate(cmds):
        out = mon.step(inputs(k, cmd=c))
        assert np.all(np.isfinite(out.command))
        assert cfg.min_speed_mps <= out.command[0] <= cfg.max_speed_mps
        assert abs(out.command[1]) <= cfg.max_yaw_rate_radps
        if out.state != SafetyState.STOP:
            assert abs(out.command[0] - prev[0]) <= cfg.max_accel_mps2 * 0.05 + 1e-9
        prev = out.command


def test_stale_odom_stops_within_two_ticks_of_the_last_sample():
    """/odom at 200 Hz: a stall is caught by the tick after 0.1 s, each episode counted once."""
    cfg = SafetyConfig()
    mon = SafetyMonitor(cfg)
    warm(mon)
    last_odom_ns = 20 * TICK_NS
    stopped_at = None
    for k in range(20, 30):
        age = (k * TICK_NS - last_odom_ns) / 1e9
        out = mon.step(inputs(k, odom_age_s=age, pose=np.array([0.8, 0.0, 0.0])))
        if out.state == SafetyState.STOP and stopped_at is None:
            stopped_at = k * TICK_NS
            np.testing.assert_array_equal(out.command, [0.0, 0.0])
    assert stopped_at is not None
    assert stopped_at - last_odom_ns <= cfg.odom_timeout_s * 1e9 + TICK_NS
    assert mon.stale_odom_episodes == 1
    out = mon.step(inputs(30, odom_age_s=0.0, pose=np.array([0.8, 0.0, 0.0])))
    assert out.state != SafetyState.STOP
    mon.step(inputs(31, odom_age_s=float("inf")))  # lost again: a second episode
    assert mon.stale_odom_episodes == 2


def test_late_odom_stops_at_once_whatever_its_age(caplog):
    """The planner's gate found no /odom for this tick: stop now, though the pose is young."""
    cfg = SafetyConfig()
    mon = SafetyMonitor(cfg)
    warm(mon)
    young = 0.05  # one tick: well inside odom_timeout_s
    assert young < cfg.odom_timeout_s
    out = mon.step(inputs(20, odom_age_s=young, pose=np.array([0.8, 0.0, 0.0])))
    assert out.state != SafetyState.STOP and out.command[0] > 0.0
    with caplog.at_level("WARNING", logger="planning.safety"):
        out = mon.step(inputs(21, odom_age_s=young, pose=np.array([0.8, 0.0, 0.0]), odom_late=True))
    assert out.state == SafetyState.STOP
    np.testing.assert_array_equal(out.command, [0.0, 0.0])
    assert any("late" in r for r in out.reasons)
    assert mon.stale_odom_episodes == 1
    assert "stale odom (0.050 s, late: none for this tick) at 1.050 s" in caplog.text
    out = mon.step(inputs(22, odom_age_s=0.0, pose=np.array([0.8, 0.0, 0.0])))
    assert out.state != SafetyState.STOP


def test_waiting_behind_a_pedestrian_is_not_stuck():
    # the planner keeps commanding forward; a pedestrian stands just ahead within the stop
    # margin for longer than the stuck time: the layer holds the robot, it does not back up
    cfg = SafetyConfig(stuck_time_s=0.5, backup_time_s=0.2, max_recoveries=1)
    mon = SafetyMonitor(cfg)
    ped = np.array(
        [
            [
                0.5 * cfg.footprint_length_m
                + cfg.pedestrian_radius_m
                + 0.5 * cfg.pedestrian_margin_m,
                0.0,
            ]
        ]
    )
    outs = [mon.step(inputs(k, cmd=(0.5, 0.0), pedestrians_xy=ped)) for k in range(80)]
    assert all(o.state not in (SafetyState.RECOVERING, SafetyState.FAILED) for o in outs)
    assert all(o.command[0] == 0.0 for o in outs)
    assert mon.recoveries == 0
    # once the pedestrian has gone and the robot still does not move, it is stuck again
    later = [mon.step(inputs(80 + k, cmd=(0.5, 0.0))).state for k in range(40)]
    assert SafetyState.RECOVERING in later


def test_it_never_backs_onto_ground_no_sensor_has_seen():
    """Reversing, the MPC's or a recovery's, stops where the band behind the footprint holds
    a cell no sensor has observed (the planner assumes ground there; a curb may hide in it)."""
    cost = np.zeros((40, 40), dtype=np.float32)
    unseen = np.zeros((40, 40), dtype=bool)
    unseen[15:25, 14:16] = True  # 0.45-0.6 m behind a robot at (2, 2) facing +x
    kw = dict(grid_cost=cost, grid_resolution_m=0.1, grid_origin_xy_m=np.zeros(2))
    pose = np.array([2.0, 2.0, 0.0])

    def reverse(mask):
        mon = SafetyMonitor()
        return [
            mon.step(inputs(k, (-0.2, 0.0), pose=pose, grid_unseen=mask, **kw)) for k in range(5)
        ]

    blocked = reverse(unseen)
    assert all(o.command[0] == 0.0 for o in blocked)
    assert all("unseen ground behind" in o.reasons for o in blocked)
    assert blocked[-1].state == SafetyState.STOP
    assert reverse(np.zeros_like(unseen))[-1].command[0] < 0.0  # all seen: it backs up
    assert reverse(None)[-1].command[0] < 0.0  # nothing known about it: not held
    # facing the other way the unseen cells are ahead: backing up is fine, and driving
    # forward onto them too (the LiDAR sees them before the robot gets there)
    mon = SafetyMonitor()
    turned = np.array([2.0, 2.0, np.pi])
    out = [
        mon.step(inputs(k, (-0.2, 0.0), pose=turned, grid_unseen=unseen, **kw)) for k in range(5)
    ]
    assert out[-1].command[0] < 0.0
    # a grid whose mask does not match is treated as unseen behind
    mon = SafetyMonitor()
    out = mon.step(inputs(0, (-0.2, 0.0), pose=pose, grid_unseen=unseen[:10], **kw))
    assert out.command[0] == 0.0
    # a stuck robot's recovery does not back onto it either: it asks for a replan instead,
    # and, having commanded no motion at all (nothing to retrace), is given back: the robot
    # waits for the map to change, it does not give its goal up
    cfg = SafetyConfig(stuck_time_s=0.5, backup_time_s=0.5)
    mon = SafetyMonitor(cfg)
    outs = [mon.step(inputs(k, (0.5, 0.0), pose=pose, grid_unseen=unseen, **kw)) for k in range(60)]
    assert mon.recoveries == 0 and mon.recoveries_given_back >= 2
    assert all(o.command[0] >= 0.0 for o in outs)
    assert any(o.replan for o in outs)
    assert all(o.state != SafetyState.FAILED for o in outs)


def test_the_ground_it_stood_on_is_ground_it_may_back_onto():
    """The LiDAR never sees the ground behind the robot, but the robot knows the ground it
    has stood on (``planning.planner_node.stood_on_mask``, within the footprint's half width
    plus the stop margin of where it stood): having driven 0.8 m forward over
    never-seen ground, it may back onto it; turned a quarter left there, the band behind it
    is ground it never stood on, and it may not."""
    from planning.planner_node import stood_on_mask

    cost = np.zeros((40, 40), dtype=np.float32)
    unseen = np.ones((40, 40), dtype=bool)
    kw = dict(grid_cost=cost, grid_resolution_m=0.1, grid_origin_xy_m=np.zeros(2))
    stood = np.column_stack([np.arange(1.2, 2.001, 0.05), np.full(17, 2.0)])
    sc = SafetyConfig()
    half_width = 0.5 * sc.footprint_width_m + sc.stop_margin_m  # the band the check looks at
    known = stood_on_mask(unseen.shape, np.zeros(2), 0.1, stood, half_width, stood[-1], 1.5)
    assert known[20, 14] and known[20, 19] and not known[20, 7] and not known[24, 15]

    def reverse(pose, mask):
        mon = SafetyMonitor()
        return [
            mon.step(inputs(k, (-0.2, 0.0), pose=pose, grid_unseen=mask, **kw)) for k in range(5)
        ]

    ahead = np.array([2.0, 2.0, 0.0])
    assert reverse(ahead, unseen)[-1].command[0] == 0.0  # all never seen
    assert reverse(ahead, unseen & ~known)[-1].command[0] < 0.0
    left = np.array([2.0, 2.0, np.pi / 2])
    out = reverse(left, unseen & ~known)[-1]
    assert out.command[0] == 0.0 and "unseen ground behind" in out.reasons
    # nothing stood on near the robot: nothing known
    far = stood_on_mask(
        unseen.shape, np.zeros(2), 0.1, stood, half_width, np.array([0.3, 0.3]), 0.5
    )
    assert not far.any()


def test_a_pedestrian_is_a_body_not_a_point():
    """Distances to a walker are to its body's edge: the tracked centre less its radius. A
    walker whose centre is 0.27 m ahead of the footprint, farther than the obstacles' stop
    margin, holds the robot by its 0.25 m body (within the walkers' margin); one whose body
    overlaps the footprint stops it at once. A missing or non-finite radius is the configured
    one, and a thin one holds nothing."""
    cfg = SafetyConfig()
    front = 0.5 * cfg.footprint_length_m
    centre = np.array([[front + 0.27, 0.0]])

    def first(**kw) -> SafetyOutput:
        mon = SafetyMonitor(cfg)
        warm(mon)
        return mon.step(inputs(20, pose=np.array([0.8, 0.0, 0.0]), **kw))

    for radii in (None, np.array([0.25]), np.array([np.nan])):
        out = first(cmd=(0.8, 0.0), pedestrians_xy=centre, pedestrian_radii_m=radii)
        assert out.command[0] == 0.0 and "obstacle ahead within margin" in out.reasons
        assert out.min_pedestrian_distance_m == pytest.approx(0.02)
    # a turn on the spot is held by a walker's centre inside the swept circle, not its edge
    out = first(cmd=(0.0, 0.5), pedestrians_xy=centre)
    assert out.command[1] != 0.0
    thin = {"pedestrian_radii_m": np.array([0.05])}  # its body 0.035 m beside the footprint
    out = first(cmd=(0.0, 0.5), pedestrians_xy=np.array([[0.0, 0.36]]), **thin)
    assert out.command[1] == 0.0 and "no rotation near obstacle" in out.reasons
    # a thinner tracked walker at the same centre leaves the margin free
    out = first(cmd=(0.8, 0.0), pedestrians_xy=centre, pedestrian_radii_m=np.array([0.1]))
    assert out.command[0] > 0.0 and "obstacle ahead within margin" not in out.reasons
    # a body over the footprint's edge (its centre outside it) is an emergency stop
    out = first(cmd=(0.8, 0.0), pedestrians_xy=np.array([[front + 0.2, 0.0]]))
    assert out.state == SafetyState.STOP and "obstacle inside footprint" in out.reasons
    np.testing.assert_array_equal(out.command, [0.0, 0.0])
    # radii that do not match the walkers are the configured radius for each (and logged)
    out = first(cmd=(0.8, 0.0), pedestrians_xy=centre, pedestrian_radii_m=np.array([0.1, 0.1]))
    assert out.command[0] == 0.0


def _wedged_before_a_wall(walker_behind: bool = False):
    """A robot that drove 0.6 m along +x, turned on the spot to face +y and edged 0.1 m up to
    a wall mapped on its footprint's front edge, all ground off its own way unseen: it can
    neither go on, nor turn (the wall in the swept circle), nor back straight up. Returns the
    monitor, the step function (integrating each command into the pose) and the pose."""
    cfg = SafetyConfig(backup_time_s=0.5)
    mon = SafetyMonitor(cfg)
    cost = np.zeros((60, 60), dtype=np.float32)
    cost[34, 12:20] = 1.0  # cells 3.4-3.5 m up, x 1.2-2.0 m: the nose is at 3.45 m
    grid = dict(
        grid_cost=cost,
        grid_unseen=np.ones_like(cost, dtype=bool),
        grid_resolution_m=0.1,
        grid_origin_xy_m=np.zeros(2),
    )
    k = 0
    path = [np.array([1.0 + 0.05 * i, 3.0, 0.0]) for i in range(13)]
    path += [np.array([1.6, 3.0, np.pi / 2 * i / 10]) for i in range(1, 11)]
    path += [np.array([1.6, 3.0 + 0.025 * i, np.pi / 2]) for i in range(1, 5)]
    for pose in path:
        mon.step(inputs(k, (0.3, 0.0), pose=pose, **grid))
        k += 1
    pose = path[-1].copy()

    def step(cmd=(0.3, 0.0), **kw):
        nonlocal k, pose
        extra = {}
        if walker_behind:  # a walker standing 0.7 m along its way, in the robot's frame now
            c, s = np.cos(pose[2]), np.sin(pose[2])
            w = np.array([0.7, 3.0]) - pose[:2]
            extra["pedestrians_xy"] = np.array([[c * w[0] + s * w[1], -s * w[0] + c * w[1]]])
            extra["pedestrian_radii_m"] = np.array([0.25])
        out = mon.step(inputs(k, cmd, pose=pose.copy(), **grid, **extra, **kw))
        k += 1
        v, om = out.command
        pose = pose + np.array([v * np.cos(pose[2]), v * np.sin(pose[2]), om]) * TICK_NS * 1e-9
        return out

    return mon, step, lambda: pose


def test_a_wedged_robot_retraces_the_way_it_came_over_the_ground_it_stood_on():
    """corridor_crowd's robot stood for good facing the wall it had turned to: no way on, no
    turn, and the ground behind never seen. Stuck, it goes back through the poses it moved
    through (the turn undone, then 0.5 m back along its way), and the wall's cells under its
    own footprint do not hold it."""
    mon, step, pose = _wedged_before_a_wall()
    held = step()
    assert held.command[0] == 0.0 and "map cells under footprint" in held.reasons
    first = step(wedged_s=20.0)
    assert first.state == SafetyState.RECOVERING and "stuck: recovery 1 (retracing)" in (
        first.reasons
    )
    outs = [step() for _ in range(200)]
    done = next(i for i, o in enumerate(outs) if o.state != SafetyState.RECOVERING)
    assert all("recovery: retracing" in o.reasons for o in outs[:done])
    assert outs[done].replan and mon.retraces == 1 and mon.recoveries == 1
    end = pose()
    # back past the turn and along its way: the 0.1 m edged, the quarter turn, 0.4 m back
    assert end[0] == pytest.approx(1.2, abs=0.06) and end[1] == pytest.approx(3.0, abs=0.03)
    assert end[2] == pytest.approx(0.0, abs=0.08)
    # a straight back-up (nothing to retrace) is refused there, as before
    plain = SafetyMonitor(SafetyConfig(backup_time_s=0.5, retrace_max_s=None))
    grid = dict(
        grid_cost=np.zeros((60, 60), np.float32),
        grid_unseen=np.ones((60, 60), bool),
        grid_resolution_m=0.1,
        grid_origin_xy_m=np.zeros(2),
    )
    here = np.array([1.6, 3.1, np.pi / 2])
    plain.step(inputs(0, (0.0, 0.0), pose=here, **grid))
    outs = [plain.step(inputs(k, (0.0, 0.0), pose=here, wedged_s=20.0, **grid)) for k in (1, 2)]
    assert all(o.command[0] == 0.0 for o in outs) and "unseen ground behind" in outs[1].reasons


def test_a_walker_behind_ends_a_retrace_as_it_ends_a_back_up():
    """A walker standing in the way back (0.7 m along, where it drove past 0.9 m earlier)
    stops the retrace, and the recovery is given back: the robot waits among people."""
    mon, step, pose = _wedged_before_a_wall(walker_behind=True)
    step()
    step(wedged_s=20.0)
    outs = [step() for _ in range(200)]
    assert any("obstacle behind within margin" in o.reasons for o in outs)
    assert mon.recoveries == 0 and mon.recoveries_given_back == 1
    # the quarter turn undone, it backed up to the walker's margin and no nearer: its rear
    # 0.05 m from the body's edge (0.95 m along)
    assert pose()[2] == pytest.approx(0.0, abs=0.1) and 1.3 <= pose()[0] <= 1.45
