"""MPC: limits, curb margin in a corridor, pedestrian clearance, warm start, fallback."""

from __future__ import annotations

import numpy as np
import pytest

from planning.mpc import MpcConfig, MpcController, bilinear_sample, reference_from_path
from planning.traversability import signed_distance

RES = 0.1
ORIGIN = np.array([-2.0, -3.0])


def corridor(half_width_m: float = 1.2, length_m: float = 30.0):
    """A straight walkway along x, |y| < half_width, curbs on both sides."""
    ny = int(6.0 / RES)
    nx = int((length_m + 4.0) / RES)
    y = ORIGIN[1] + (np.arange(ny) + 0.5) * RES
    untrav = np.repeat((np.abs(y) >= half_width_m)[:, None], nx, axis=1)
    return signed_distance(untrav, RES, 5.0).astype(np.float64)


def step(pose: np.ndarray, cmd: np.ndarray, dt: float) -> np.ndarray:
    th = pose[2] + 0.5 * dt * cmd[1]
    return np.array(
        [
            pose[0] + dt * cmd[0] * np.cos(th),
            pose[1] + dt * cmd[0] * np.sin(th),
            pose[2] + dt * cmd[1],
        ]
    )


def run(mpc, sd, path, pose, steps, peds_fn=None):
    vel = np.zeros(2)
    log = []
    for k in range(steps):
        peds = peds_fn(k) if peds_fn else None
        r = mpc.solve(pose, vel, path, sd, RES, ORIGIN, peds)
        log.append((pose.copy(), r))
        vel = r.command
        pose = step(pose, vel, mpc.cfg.dt_s)
    return pose, log


def test_bilinear_matches_linear_field():
    y = ORIGIN[1] + (np.arange(50) + 0.5) * RES
    x = ORIGIN[0] + (np.arange(40) + 0.5) * RES
    field = 2.0 * x[None, :] - 0.5 * y[:, None]
    pts = np.array([[0.3, 0.1], [1.05, -1.2]])
    v, g = bilinear_sample(field, RES, ORIGIN, pts)
    np.testing.assert_allclose(v, 2.0 * pts[:, 0] - 0.5 * pts[:, 1], atol=1e-9)
    np.testing.assert_allclose(g, [[2.0, -0.5], [2.0, -0.5]], atol=1e-9)


def test_reference_slows_to_goal():
    path = np.stack([np.linspace(0, 1.0, 11), np.zeros(11)], axis=1)
    ref, yaw, end = reference_from_path(path, np.array([0.0, 0.0]), 20, 0.1, 1.0, 0.5)
    assert end
    assert np.all(np.diff(ref[:, 0]) >= -1e-12)
    assert ref[-1, 0] == pytest.approx(1.0)
    np.testing.assert_allclose(yaw, 0.0)


def test_limits_respected():
    cfg = MpcConfig(max_pedestrians=0)
    mpc = MpcController(cfg)
    sd = corridor(3.0)
    path = np.stack([np.linspace(0, 20, 201), np.zeros(201)], axis=1)
    pose = np.array([0.0, 0.0, 1.2])  # facing well off the path: needs to turn hard
    vel_prev = np.zeros(2)
    _, log = run(mpc, sd, path, pose, 40)
    for _, r in log:
        assert r.ok, r.status
        st = r.states
        assert np.all(st[:, 3] <= cfg.max_speed_mps + 1e-6)
        assert np.all(st[:, 3] >= cfg.min_speed_mps - 1e-6)
        assert np.all(np.abs(st[:, 4]) <= cfg.max_yaw_rate_radps + 1e-6)
        assert np.all(np.abs(np.diff(st[:, 3])) <= cfg.max_accel_mps2 * cfg.dt_s + 1e-6)
        assert np.all(np.abs(np.diff(st[:, 4])) <= cfg.max_yaw_accel_radps2 * cfg.dt_s + 1e-6)
        dv = abs(r.command[0] - vel_prev[0])
        assert dv <= cfg.max_accel_mps2 * cfg.dt_s + 1e-6
        vel_prev = r.command
    assert max(abs(r.command[0]) for _, r in log) > 0.5  # it does drive


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_corridor_keeps_curb_margin(solver):
    # the reference hugs the left curb (0.2 m from it); the margin is 0.45 m
    cfg = MpcConfig(solver=solver, max_pedestrians=0, curb_margin_m=0.45)
    mpc = MpcController(cfg)
    sd = corridor(1.2)
    xs = np.linspace(0, 25, 251)
    path = np.stack([xs, np.full_like(xs, 1.0)], axis=1)
    pose, log = run(mpc, sd, path, np.array([0.0, 0.0, 0.0]), 60)
    poses = np.array([p for p, _ in log] + [pose])
    true_sd, _ = bilinear_sample(sd, RES, ORIGIN, poses[:, :2])
    assert np.min(true_sd[1:]) >= cfg.curb_margin_m - 0.03
    assert all(r.ok for _, r in log)
    assert pose[0] > 3.0  # progress along the corridor
    # it does ride as close to the reference as the margin allows
    assert np.max(poses[:, 1]) > 1.2 - cfg.curb_margin_m - 0.1


def test_interpolant_model_keeps_margin():
    cfg = MpcConfig(curb_model="interpolant", max_pedestrians=0, curb_margin_m=0.45)
    mpc = MpcController(cfg)
    sd = corridor(1.2)
    xs = np.linspace(0, 25, 251)
    path = np.stack([xs, np.full_like(xs, 1.0)], axis=1)
    pose, log = run(mpc, sd, path, np.array([0.0, 0.0, 0.0]), 30)
    poses = np.array([p for p, _ in log] + [pose])
    true_sd, _ = bilinear_sample(sd, RES, ORIGIN, poses[:, :2])
    assert np.min(true_sd[1:]) >= cfg.curb_margin_m - 0.03
    assert pose[0] > 1.5


def test_pedestrian_clearance_kept():
    cfg = MpcConfig(max_pedestrians=4)
    mpc = MpcController(cfg)
    sd = corridor(2.5)
    xs = np.linspace(0, 20, 201)
    path = np.stack([xs, np.zeros_like(xs)], axis=1)
    N = cfg.horizon_steps

    def peds(k):
        # one standing on the path, one walking towards the robot beside it
        t = (k + 1 + np.arange(N)) * cfg.dt_s
        a = np.repeat(np.array([[4.0, 0.1]]), N, axis=0)
        b = np.stack([9.0 - 0.6 * t, np.full(N, -1.0)], axis=1)
        return np.stack([a, b])

    pose, log = run(mpc, sd, path, np.array([0.0, 0.0, 0.0]), 80, peds)
    need = cfg.robot_radius_m + cfg.pedestrian_radius_m + cfg.pedestrian_margin_m
    for k, (p, r) in enumerate(log):
        assert r.ok, r.status
        cur = peds(k - 1)[:, 0] if k else peds(0)[:, 0]
        assert np.min(np.linalg.norm(cur - p[:2], axis=1)) >= need - 0.05
    assert pose[0] > 5.0  # it got past the standing pedestrian


def test_crowd_stays_feasible():
    # a pedestrian predicted right on top of the robot cannot make the problem infeasible
    cfg = MpcConfig(max_pedestrians=3)
    mpc = MpcController(cfg)
    sd = corridor(2.0)
    path = np.stack([np.linspace(0, 10, 101), np.zeros(101)], axis=1)
    peds = np.array([[0.2, 0.0], [0.5, 0.3], [0.5, -0.3]])
    r = mpc.solve(np.zeros(3), np.zeros(2), path, sd, RES, ORIGIN, peds)
    assert r.ok, r.status
    assert r.max_pedestrian_violation_m > 0.0  # soft: violated, but solved


def test_warm_start_reduces_iterations():
    cfg = MpcConfig(max_pedestrians=2)
    mpc = MpcController(cfg)
    sd = corridor(1.5)
    path = np.stack([np.linspace(0, 20, 201), np.full(201, 0.5)], axis=1)
    peds = np.array([[5.0, 0.4], [7.0, -0.5]])
    pose = np.array([0.0, 0.0, 0.0])
    vel = np.zeros(2)
    for _ in range(10):  # converge into a steady closed loop
        r = mpc.solve(pose, vel, path, sd, RES, ORIGIN, peds)
        vel = r.command
        pose = step(pose, vel, cfg.dt_s)
    warm = mpc.solve(pose, vel, path, sd, RES, ORIGIN, peds)
    mpc.reset()
    cold = mpc.solve(pose, vel, path, sd, RES, ORIGIN, peds)
    assert warm.ok and cold.ok
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.command, cold.command, atol=0.05)


@pytest.mark.parametrize("max_iter", [1, 60])
def test_fallback_brakes_on_failure(max_iter):
    # driving at the curb too fast to stop or turn within the margin: no solve can keep it
    # (the rollout cold start makes even one iteration dynamically feasible, so the failure
    # comes from the verification of the curb on the true grid)
    cfg = MpcConfig(max_iter=max_iter, max_pedestrians=0, curb_relinearise_iters=0)
    mpc = MpcController(cfg)
    sd = corridor(1.5)
    path = np.stack([np.linspace(0, 20, 201), np.full(201, 0.8)], axis=1)
    r = mpc.solve(np.array([0.0, 0.8, 1.2]), np.array([1.0, 0.5]), path, sd, RES, ORIGIN)
    assert not r.ok
    assert r.command[0] == pytest.approx(1.0 - cfg.brake_decel_mps2 * cfg.dt_s)
    assert abs(r.command[1]) < 0.5
    nan = MpcController(MpcConfig(max_pedestrians=0)).solve(
        np.array([np.nan, 0.0, 0.0]), np.zeros(2), path, sd, RES, ORIGIN
    )
    assert not nan.ok and np.all(np.isfinite(nan.command))


def _side_walk_scene():
    """Four people standing in a row beside the path, on its right: the robot moves left."""
    sd = corridor(2.5)
    xs = np.linspace(0, 20, 201)
    path = np.stack([xs, np.zeros_like(xs)], axis=1)
    peds = np.array([[2.0, -0.6], [2.8, -0.5], [3.6, -0.6], [4.4, -0.5]])
    pose = np.array([0.5, 0.0, 0.0])
    vel = np.array([0.8, 0.0])
    return sd, path, peds, pose, vel


@pytest.mark.parametrize(
    "reference",
    [
        {"solver": "fatrop"},
        {"solver": "ipopt", "ipopt_defaults": True},
    ],
)
def test_slots_give_the_full_formulation_solution(reference):
    # the tuned NLP (2 slots per step, one shared slack) against the full one (every
    # pedestrian at every step, one slack each): same problem, same solution
    sd, path, peds, pose, vel = _side_walk_scene()
    tuned = MpcController(MpcConfig(max_pedestrians=4, pedestrian_slots=2))
    full = MpcController(
        MpcConfig(max_pedestrians=4, pedestrian_slots=4, pedestrian_slack="per_slot", **reference)
    )
    a = tuned.solve(pose, vel, path, sd, RES, ORIGIN, peds)
    b = full.solve(pose, vel, path, sd, RES, ORIGIN, peds)
    assert a.ok and b.ok, (a.status, b.status)
    need = tuned.cfg.robot_radius_m + tuned.cfg.pedestrian_radius_m
    need += tuned.cfg.pedestrian_margin_m
    d = np.linalg.norm(a.states[1:, None, :2] - peds[None], axis=2)
    assert np.min(d) >= need - 0.03  # every one of the four is kept clear, not only the slots
    assert a.max_pedestrian_violation_m <= 0.03
    assert np.max(a.states[:, 1]) > 0.3  # it did move aside for them
    np.testing.assert_allclose(a.states[:, :2], b.states[:, :2], atol=0.05)
    np.testing.assert_allclose(a.command, b.command, atol=0.05)
    assert a.task_cost == pytest.approx(b.task_cost, rel=0.02, abs=1e-3)


def test_unreachable_pedestrians_are_dropped_exactly():
    # a pedestrian the robot cannot reach within the horizon leaves the NLP unchanged
    sd, path, _, pose, vel = _side_walk_scene()
    cfg = MpcConfig(max_pedestrians=4, pedestrian_slots=2)
    reach = cfg.max_speed_mps * cfg.horizon_steps * cfg.dt_s
    far = np.array([[pose[0], pose[1] + reach + 1.5]])  # beyond reach plus clearance
    near = np.array([[pose[0] + 1.5, 0.3]])
    none = MpcController(cfg).solve(pose, vel, path, sd, RES, ORIGIN, None)
    with_far = MpcController(cfg).solve(pose, vel, path, sd, RES, ORIGIN, far)
    with_near = MpcController(cfg).solve(pose, vel, path, sd, RES, ORIGIN, near)
    assert none.ok and with_far.ok and with_near.ok
    np.testing.assert_allclose(with_far.states, none.states, atol=1e-12)
    assert np.max(np.abs(with_near.states[:, :2] - none.states[:, :2])) > 0.05


def test_cold_start_rollout_respects_limits():
    cfg = MpcConfig(max_pedestrians=0)
    mpc = MpcController(cfg)
    path = np.stack([np.linspace(0, 20, 201), np.full(201, 1.0)], axis=1)
    x0 = np.array([0.0, 0.0, 0.5, 0.3, 0.0])
    ref, _, _ = reference_from_path(path, x0[:2], cfg.horizon_steps, cfg.dt_s, 1.0, 0.5)
    w = mpc._initial_guess(x0, ref)
    st, ct = w[mpc._ix_state], w[mpc._ix_ctrl]
    assert mpc._dynamics_ok(x0, st, ct)
    assert np.all(np.abs(ct[:, 0]) <= cfg.max_accel_mps2 + 1e-9)
    assert np.all(np.abs(ct[:, 1]) <= cfg.max_yaw_accel_radps2 + 1e-9)
    assert np.all(st[:, 3] <= cfg.max_speed_mps + 1e-9)
    assert np.all(np.abs(st[:, 4]) <= cfg.max_yaw_rate_radps + 1e-9)
    # it heads for the reference: closer to it at the end than standing still
    assert np.linalg.norm(st[-1, :2] - ref[-1]) < np.linalg.norm(x0[:2] - ref[-1])


def test_unconverged_iterate_is_rolled_out_through_the_model():
    # a warm start whose headings are off leaves the iterate of a 2-iteration solve with
    # dynamics gaps; its controls are rolled out, verified and followed instead of braking
    sd = corridor(2.0)
    path = np.stack([np.linspace(0, 20, 201), np.full(201, 0.5)], axis=1)
    peds = np.array([[2.0, 0.4], [3.0, -0.5]])
    ref = MpcController(MpcConfig(max_pedestrians=4))
    r = ref.solve(np.array([0.0, 0.0, 0.3]), np.array([0.8, 0.2]), path, sd, RES, ORIGIN, peds)
    assert r.ok and "rolled out" not in r.status
    cfg = MpcConfig(max_pedestrians=4, max_iter=2)
    mpc = MpcController(cfg)
    warm = np.zeros(mpc._nw)
    warm[mpc._ix_state] = r.states
    warm[mpc._ix_state[:, 2]] += 0.5
    warm[mpc._ix_ctrl] = r.controls
    mpc._warm = warm
    pose, vel = r.states[1, :3], r.states[1, 3:]
    out = mpc.solve(pose, vel, path, sd, RES, ORIGIN, peds)
    assert out.ok, out.status
    assert "rolled out" in out.status
    x0 = np.concatenate([pose, vel])
    assert mpc._dynamics_ok(x0, out.states, out.controls)
    assert np.max(np.abs(out.states - mpc._rollout(x0, out.controls))) < 1e-12
    assert np.all(np.abs(out.controls[:, 0]) <= cfg.max_accel_mps2 + 1e-4)
    assert np.all(out.states[:, 3] <= cfg.max_speed_mps + 1e-4)
    assert out.min_curb_distance_m >= cfg.curb_margin_m - cfg.constraint_tol_m


def test_a_path_behind_the_robot_is_turned_to_on_the_spot_then_driven_forwards():
    """A 2 s horizon sees reversing make progress and a half turn none: without the turn-first
    rule the robot backs along a path behind it at ``min_speed_mps``. With it, it turns on the
    spot (translation braked, yaw rate within its limits) until it faces the path, then drives
    it forwards; the last ``turn_min_path_m`` of a path is left to the MPC."""
    from planning.mpc import TURNING, path_bearing_error

    sd = corridor()
    path = np.column_stack([np.linspace(0.0, 12.0, 121), np.zeros(121)])
    start = np.array([0.0, 0.0, np.pi])  # facing away from the whole path
    err, left = path_bearing_error(path, start, 1.0)
    assert abs(err) == pytest.approx(np.pi) and left == pytest.approx(12.0)
    cfg = MpcConfig()
    pose, log = run(MpcController(cfg), sd, path, start.copy(), 60)
    statuses = [r.status for _, r in log]
    assert statuses[0] == TURNING
    first_drive = statuses.index(next(s for s in statuses if s != TURNING))
    turning = [r for _, r in log[:first_drive]]
    assert all(abs(r.command[0]) < 1e-9 for r in turning)
    assert all(abs(r.command[1]) <= cfg.max_yaw_rate_radps + 1e-9 for r in turning)
    assert np.all(np.abs(np.diff([0.0] + [r.command[1] for r in turning])) <= 0.3 + 1e-9)
    facing = log[first_drive][0]
    assert abs(np.remainder(facing[2] + np.pi, 2 * np.pi) - np.pi) <= np.radians(20.0) + 0.05
    # then forwards along the path, never backwards
    assert all(r.command[0] >= -1e-6 for _, r in log[first_drive:])
    assert TURNING not in statuses[first_drive:]
    assert pose[0] > 2.0 and abs(pose[1]) < 0.5
    # without the rule the MPC backs along it instead
    _, log_off = run(MpcController(MpcConfig(turn_in_place_above_deg=None)), sd, path, start, 30)
    assert min(r.command[0] for _, r in log_off) < -0.1


def test_the_last_metre_of_a_path_is_not_turned_to():
    from planning.mpc import TURNING

    sd = corridor()
    path = np.array([[0.0, 0.0], [0.6, 0.0]])  # the goal 0.6 m behind the robot
    r = MpcController(MpcConfig()).solve(
        np.array([0.0, 0.0, np.pi]), np.zeros(2), path, sd, RES, ORIGIN
    )
    assert r.status != TURNING


def test_a_turn_that_would_stop_before_it_starts_is_refused():
    from stack.config import ConfigError, parse_section

    with pytest.raises(ConfigError, match="turn_until_deg"):
        parse_section(MpcConfig, {"turn_until_deg": 120.0}, "planner.yaml")


def test_a_turn_the_safety_layer_holds_gives_way_to_the_mpc():
    """Beside an obstacle the safety layer forbids turning on the spot (a robot at the lamp
    post it was sent to, its next goal behind it). Held ``turn_held_timeout_s``, the planner
    node ends the MPC's turns on the spot for the goal: the MPC then solves the tick (backing
    along the path where it must) instead of standing still turning nowhere."""
    from planning.mpc import TURNING
    from planning.planner_node import PlannerNodeConfig
    from tests.planning.test_standoff import _node

    cfg = PlannerNodeConfig()
    node = _node(cfg)
    node.mpc = MpcController(cfg.mpc)
    node.turn_held_since_ns = None
    sd = corridor()
    path = np.column_stack([np.linspace(0.0, 12.0, 121), np.zeros(121)])
    pose = np.array([0.0, 0.0, np.pi])
    tick = int(cfg.mpc.dt_s * 1e9)
    held_ticks = 0
    for k in range(40):
        r = node.mpc.solve(pose, np.zeros(2), path, sd, RES, ORIGIN)
        if r.status != TURNING:
            break
        held_ticks += 1
        node._watch_turn(True, r.command, np.zeros(2), k * tick)  # the safety layer: no turn
    assert not node.mpc.turn_allowed and r.status != TURNING
    assert held_ticks == pytest.approx(cfg.turn_held_timeout_s / cfg.mpc.dt_s + 1, abs=1)
    assert any("held by the safety layer" in line for line in node.log.lines)
    # a turn the safety layer lets through is never counted as held
    node.mpc.turn_allowed = True
    for k in range(40):
        node._watch_turn(True, np.array([0.0, 0.5]), np.array([0.0, 0.3]), k * tick)
    assert node.mpc.turn_allowed and node.turn_held_since_ns is None


def test_rolled_out_controls_keep_the_speed_and_yaw_rate_limits():
    # campus_dense: iterates stopped at the iteration limit accelerated on at the speed
    # limit; rolled out, they broke the bounds and every such tick braked instead
    cfg = MpcConfig()
    mpc = MpcController(cfg)
    x0 = np.array([0.0, 0.0, 0.0, cfg.max_speed_mps - 0.05, cfg.max_yaw_rate_radps - 0.1])
    push = np.tile([cfg.max_accel_mps2 * 2, cfg.max_yaw_accel_radps2], (mpc.N, 1))
    assert np.max(mpc._rollout(x0, push)[:, 3]) > cfg.max_speed_mps + 0.1  # unsaturated
    u = mpc._saturate(x0, push)
    st = mpc._rollout(x0, u)
    assert np.all(st[:, 3] <= cfg.max_speed_mps + 1e-12)
    assert np.all(np.abs(st[:, 4]) <= cfg.max_yaw_rate_radps + 1e-12)
    assert np.all(np.abs(u[:, 0]) <= cfg.max_accel_mps2)
    assert u[0, 0] == pytest.approx(0.05 / cfg.dt_s) and u[-1, 0] == pytest.approx(0.0)
    # braking to the reverse limit and back: within the limits nothing changes
    x1 = np.array([0.0, 0.0, 0.0, 0.3, 0.0])
    calm = np.tile([-0.5, 0.2], (mpc.N, 1))
    calm[mpc.N // 2 :] = [0.5, -0.2]
    np.testing.assert_array_equal(mpc._saturate(x1, calm), calm)
    down = mpc._rollout(x1, mpc._saturate(x1, np.tile([-cfg.max_accel_mps2, 0.0], (mpc.N, 1))))
    assert np.min(down[:, 3]) >= cfg.min_speed_mps - 1e-12


@pytest.mark.parametrize("passive", [True, False])
def test_a_walker_inside_the_clearance_is_waited_for_not_fled(passive):
    # corridor_crowd: walkers stop 0.85 m from the robot's centre, inside the 0.95 m the MPC
    # keeps; asked for the whole clearance it backed and spun away from them, across the
    # corridor. Passively safe, it comes no nearer than standing still would leave it, and
    # with no room to go round (a 1.8 m corridor) it waits where it is.
    cfg = MpcConfig(max_pedestrians=4, passive_pedestrian_clearance=passive)
    mpc = MpcController(cfg)
    sd = corridor(0.9)
    path = np.stack([np.linspace(0, 12, 121), np.zeros(121)], axis=1)
    walker = np.array([[0.85, 0.0]])  # waiting on the axis, 0.85 m ahead
    need = cfg.robot_radius_m + cfg.pedestrian_radius_m + cfg.pedestrian_margin_m
    assert need > 0.85
    _, log = run(mpc, sd, path, np.array([0.0, 0.0, 0.0]), 30, lambda k: walker)
    assert all(r.ok for _, r in log)
    d = np.array([np.linalg.norm(p[:2] - walker[0]) for p, _ in log])
    assert np.min(d) >= 0.85 - 0.02  # never nearer, either way
    if passive:
        assert np.max(d) < 0.88  # it stays put
        assert max(abs(r.command[0]) for _, r in log) < 0.08
    else:
        assert np.max(d) > need - 0.03  # it backs away to the whole clearance
    # one walking at it (0.3 m off its path, 1 m/s) is still gone round, either way
    sd = corridor(2.0)
    N = cfg.horizon_steps

    def coming(k):
        t = (k + np.arange(N)) * cfg.dt_s
        return np.stack([np.stack([3.0 - 1.0 * t, np.full(N, 0.3)], axis=1)])

    mpc = MpcController(cfg)
    pose, log = run(mpc, sd, path, np.array([0.0, 0.0, 0.0]), 50, coming)
    d = [np.linalg.norm(p[:2] - coming(k)[0, 0]) for k, (p, _) in enumerate(log)]
    assert min(d) >= need - 0.05
    assert pose[0] > 4.0


def test_led_into_a_lane_the_mpc_turns_less_and_still_reaches_it():
    """keep_right's lead-in (``ramp_in_m``): from a 1.8 m corridor's axis into the lane 0.4 m
    to its right, the MPC tracking the lane from the path's first point turned the robot up
    to 17 deg off the corridor; led in over 2 m, 10 deg, and it is in the lane as soon."""
    from planning.global_planner import keep_right

    ny, nx = int(6.0 / RES), int(22.0 / RES)
    y = ORIGIN[1] + (np.arange(ny) + 0.5) * RES
    walls = np.repeat((np.abs(y) > 0.9)[:, None], nx, axis=1)
    cost = np.where(walls, 1.0, 0.1).astype(np.float32)
    sd = signed_distance(walls, RES, 5.0)
    path = np.c_[np.arange(-0.5, 18.0, RES), np.zeros(185)]
    turned, lateral = {}, {}
    for ramp in (0.0, 2.0):
        mpc, pose, vel = MpcController(MpcConfig()), np.zeros(3), np.zeros(2)
        yaw, ys = [], []
        for _ in range(60):  # 6 s
            ref = keep_right(
                path, cost, sd, RES, ORIGIN, offset_m=1.0, clearance_m=0.5, below_width_m=2.6,
                taper_m=1.5, robot_xy=pose[:2], ramp_in_m=ramp,
            )  # fmt: skip
            r = mpc.solve(pose, vel, ref, sd, RES, ORIGIN)
            assert r.ok, r.status
            vel = r.command
            pose = step(pose, vel, mpc.cfg.dt_s)
            yaw.append(abs(pose[2]))
            ys.append(-pose[1])
        turned[ramp], lateral[ramp] = np.degrees(max(yaw)), ys
    assert turned[2.0] < 12.0 < turned[0.0]
    assert lateral[2.0][-1] > 0.3 and abs(lateral[2.0][-1] - lateral[0.0][-1]) < 0.05
