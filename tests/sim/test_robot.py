"""Command limits, bad commands, command timeout, emergency stops, contact events."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import mujoco
import numpy as np
import pytest

from stack.drivers.sim.config import (
    BaseConfig,
    CrowdConfig,
    LimitsConfig,
    RobotConfig,
    RouteConfig,
    SimConfig,
    StartConfig,
)
from stack.drivers.sim.robot import DiffDriveController
from stack.drivers.sim.simulator import Simulator, quat_to_mat
from stack.faults import STATIONARY_MPS
from tests.sim.conftest import robot, scenario


def _plaza_sim() -> Simulator:
    return Simulator(scenario("aggressive_turns", crowd=CrowdConfig(count=0)), robot(lidar=False))


@dataclass(frozen=True)
class BrakeRun:
    """One emergency stop on flat paving, sampled every physics step (sim time only)."""

    cruise_mps: float  # mean ground-truth forward speed over the last 0.5 s before the stop
    speed_at_stop_mps: float
    stop_s: float  # from the stop to below STATIONARY_MPS for good (base_link, as /odom)
    first_below_s: float  # from the stop to the first sample below it (what bench faults uses)
    com_stop_s: float  # the same as stop_s for the chassis' centre of mass
    peak_pitch_deg: float  # largest |pitch| during the stop
    wheel_airborne_s: float  # time during the stop in which a driven wheel had no ground contact
    events: int  # contact events (curb, obstacle) during the whole run: must be 0


def brake_run(
    v_mps: float,
    w_radps: float = 0.0,
    how: Literal["zero", "lost"] = "zero",
    robot_cfg: RobotConfig | None = None,
    watch_s: float = 1.0,
) -> BrakeRun:
    """Cruise at (v, w) in the middle of the empty plaza, then stop: a zero command every step
    (``"zero"``, what the planner's safety layer sends) or the command source's liveliness lost
    (``"lost"``, no command after it); watch ``watch_s`` of sim time after the stop."""
    sc = scenario(
        "aggressive_turns",
        crowd=CrowdConfig(count=0),
        route=RouteConfig(),
        start=StartConfig(xy_m=(22.0, 25.0), yaw_rad=0.0),
        sim=SimConfig(physics_dt_s=0.005, control_dt_s=0.005),
    )
    sim = Simulator(sc, robot_cfg if robot_cfg is not None else robot(lidar=False))
    m, d = sim.model, sim.data
    lim = sim.robot_cfg.limits
    dt_s = sim.dt_ns / 1e9
    wheels = sim._geom_ids("robot_wheel_l", "robot_wheel_r")
    base = sim._base_body
    vel6 = np.zeros(6)

    def sample() -> tuple[float, float, float, bool]:
        """(base_link forward speed, centre-of-mass forward speed, pitch, both wheels down)."""
        od = sim.odom()
        R = quat_to_mat(od.quat_wxyz)
        heading = np.array([R[0, 0], R[1, 0], 0.0])
        heading /= np.linalg.norm(heading)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, base, vel6, 0)
        touching = {g for c in d.contact[: d.ncon] for g in (c.geom1, c.geom2)} & wheels
        pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        return float(od.linear_mps[0]), float(vel6[3:] @ heading), pitch, touching == wheels

    cruise_n = round((v_mps / lim.max_accel_mps2 + 1.5) / dt_s)
    speeds = []
    for _ in range(cruise_n):
        sim.step((v_mps, w_radps))
        speeds.append(sample()[0])
    cruise = float(np.mean(speeds[-round(0.5 / dt_s) :]))
    if how == "lost":
        sim.controller.source_lost()
    rows = []
    for _ in range(round(watch_s / dt_s)):
        sim.step((0.0, 0.0) if how == "zero" else None)
        rows.append(sample())
    a = np.array(rows)
    t = dt_s * np.arange(1, len(a) + 1)

    def settled(v: np.ndarray) -> float:
        fast = np.flatnonzero(np.abs(v) >= STATIONARY_MPS)
        return 0.0 if len(fast) == 0 else float(t[fast[-1]]) + dt_s

    slow = np.flatnonzero(np.abs(a[:, 0]) < STATIONARY_MPS)
    sim.close()
    return BrakeRun(
        cruise_mps=cruise,
        speed_at_stop_mps=speeds[-1],
        stop_s=settled(a[:, 0]),
        first_below_s=float(t[slow[0]]) if len(slow) else math.inf,
        com_stop_s=settled(a[:, 1]),
        peak_pitch_deg=math.degrees(float(np.max(np.abs(a[:, 2])))),
        wheel_airborne_s=dt_s * int(np.sum(a[:, 3] == 0.0)),
        events=len(sim.events.log),
    )


def test_controller_refuses_and_clamps():
    c = DiffDriveController(LimitsConfig(), BaseConfig())
    assert not c.command(math.nan, 0.0, 0)
    assert not c.command(0.0, math.inf, 0)
    assert not c.command(1e6, 0.0, 0)
    assert c.command(3.0, -9.0, 0)
    assert (c.v_cmd, c.w_cmd) == (1.5, -1.5)
    s = c.stats
    assert (s.received, s.refused_nonfinite, s.refused_huge, s.clamped, s.accepted) == (
        4,
        2,
        1,
        1,
        1,
    )


def test_speed_never_exceeds_limits_under_bad_commands():
    sim = _plaza_sim()
    lim = sim.robot_cfg.limits
    v_max = w_max = 0.0
    for k in range(80):
        cmd = [(5.0, 4.0), (math.nan, 0.0), (1e9, -1e9), (3.0, -3.0)][k % 4]
        od = sim.step(cmd).odom
        v_max = max(v_max, abs(od.linear_mps[0]))
        w_max = max(w_max, abs(od.angular_radps[2]))
    st = sim.cmd_stats
    assert st.refused_nonfinite == 20 and st.refused_huge == 20 and st.clamped == 40
    assert v_max > 0.5 * lim.max_speed_mps  # it did move
    assert v_max <= lim.max_speed_mps * 1.03
    assert w_max <= lim.max_yaw_rate_radps * 1.05


def _cruise(sim: Simulator, v: float = 1.0) -> None:
    for _ in range(40):
        od = sim.step((v, 0.0)).odom
    assert od.linear_mps[0] > 0.9 * v


def _time_to_standstill(sim: Simulator, cmd: tuple[float, float] | None, v_eps: float) -> float:
    """Sim seconds from now until the ground-truth forward speed is below ``v_eps``."""
    t0 = sim.time_ns
    for _ in range(40):
        od = sim.step(cmd).odom
        if abs(od.linear_mps[0]) < v_eps:
            return (od.stamp_ns - t0) / 1e9
    return math.inf


def test_command_timeout_stops_the_robot():
    sim = _plaza_sim()
    lim = sim.robot_cfg.limits
    _cruise(sim)
    speeds = [abs(sim.step(None).odom.linear_mps[0]) for _ in range(30)]  # 1.5 s of silence
    n_before = int(lim.cmd_timeout_s / (sim.control_ns / 1e9)) - 1
    assert speeds[n_before - 1] > 0.8  # still driving within the timeout
    assert max(speeds[-6:]) < 0.02
    assert sim.cmd_stats.timeouts == 1
    p0 = sim.pose()[0]
    for _ in range(10):
        sim.step(None)
    assert np.linalg.norm(sim.pose()[0][:2] - p0[:2]) < 0.01


def test_zero_command_brakes_at_the_emergency_deceleration():
    lim = robot(lidar=False).limits
    v_eps = 0.05
    # the wheels' servos and tyres follow the emergency ramp: standstill from 1 m/s within the
    # ramp's time plus two control ticks of actuation lag
    ramp_s = (1.0 - v_eps) / lim.estop_decel_mps2
    sim = _plaza_sim()
    _cruise(sim)
    t_hard = _time_to_standstill(sim, (0.0, 0.0), v_eps)
    assert t_hard <= ramp_s + 2 * (sim.control_ns / 1e9)
    # a small non-zero command slows down at the comfortable deceleration: much later
    sim = _plaza_sim()
    _cruise(sim)
    t_soft = _time_to_standstill(sim, (0.01, 0.0), v_eps)
    assert t_soft >= (1.0 - v_eps) / lim.max_decel_mps2 - (sim.control_ns / 1e9)
    assert t_soft > 1.5 * t_hard


def test_lost_command_source_brakes_at_once():
    c = DiffDriveController(LimitsConfig(), BaseConfig())
    dt = 0.005
    for k in range(400):  # commands at 200 Hz: never timed out
        assert c.command(1.0, 0.5, k * 5_000_000)
        c.update(k * 5_000_000, dt)
    assert c.v_ref == 1.0 and not c.braking
    now = 400 * 5_000_000
    c.source_lost()  # well within the command timeout: only the lost token says stop
    assert c.stats.sources_lost == 1 and c.braking
    steps = 0
    while c.v_ref > 0.0:
        c.update(now + steps * 5_000_000, dt)
        steps += 1
    assert steps * dt == pytest.approx(1.0 / LimitsConfig().estop_decel_mps2, abs=dt)
    assert c.w_ref == 0.0
    assert c.command(0.5, 0.0, now + steps * 5_000_000) and not c.braking  # a new command


def test_curb_is_hit_and_logged():
    # start on the outer road south of block (0, 0), facing north into its curb
    sc = scenario("empty_street", crowd=CrowdConfig(count=0))
    sim0 = Simulator(sc, robot(lidar=False))
    x = (sim0.world.blocks[0].x0 + sim0.world.blocks[0].x1) / 2 + 3.0
    sc = scenario(
        "empty_street",
        crowd=CrowdConfig(count=0),
        start=StartConfig(xy_m=(x, -2.0), yaw_rad=math.pi / 2),
    )
    sim = Simulator(sc, robot(lidar=False))
    for _ in range(60):
        sim.step((0.8, 0.0))
    assert sim.events.counts["curb_contact"] >= 1
    ev = next(e for e in sim.events.log if e.kind == "curb_contact")
    assert ev.class_name == "curb" and abs(ev.xy_m[1]) < 0.3 and ev.stamp_ns > 0


@pytest.mark.parametrize("v_mps", [0.5, 0.8, 1.0, 1.2])
def test_emergency_stop_from_cruise_speeds(v_mps):
    # the faults target is "stationary within 0.3 s of the loss", one 50 ms control tick of it
    # for the planner to notice: from its cruise speeds (up to 1.2 m/s) the robot must be below
    # STATIONARY_MPS within the emergency ramp plus 50 ms of actuation lag, in sim time, and
    # stay there (no roll-back: the wheels must not still be braking when the ramp ends)
    lim = robot(lidar=False).limits
    r = brake_run(v_mps, 0.0, "lost")
    assert r.events == 0 and r.cruise_mps > 0.97 * v_mps
    assert r.stop_s <= v_mps / lim.estop_decel_mps2 + 0.05
    assert r.stop_s < 0.3 - 0.05
    assert r.com_stop_s <= r.stop_s + 0.05  # the chassis does not rock on after base_link stops
    assert r.peak_pitch_deg < 2.0  # the chassis decelerates instead of pitching onto its nose
    assert r.wheel_airborne_s <= 0.05
