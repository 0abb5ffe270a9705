"""The planner's per-tick odometry gate: a slow stream is waited for, a stopped one is late."""

from __future__ import annotations

import threading
import time

from planning.odom_gate import OdomGate, OdomGateConfig

TICK = 50_000_000  # ns
T0 = 10 * 10**9


def _gate(wait_s: float = 0.05, **kw: float) -> OdomGate:
    return OdomGate(OdomGateConfig(odom_wait_s=wait_s, **kw))


IMU = 5_000_000  # ns between IMU-rate odometry stamps


def _imu(g: OdomGate, t_from: int, t_to: int) -> None:
    """IMU-rate odometry stamped from ``t_from`` to ``t_to``."""
    for t in range(t_from, t_to + 1, IMU):
        g.note(t)


def _track(g: OdomGate) -> None:
    """An IMU-rate stream keeping up, up to the tick at T0."""
    _imu(g, T0 - 2 * TICK, T0)
    assert g.tracking(T0, alive=True)
    assert g.wait_for_tick(T0, alive=True)
    assert g.waits == 0 and not g.late


def test_no_opinion_before_the_first_fresh_tick() -> None:
    g = _gate()
    assert g.wait_for_tick(T0, alive=True) and not g.late and g.waits == 0
    g.note(T0 - 5 * TICK)  # an old pose only: the age limit decides, no waiting
    assert g.wait_for_tick(T0, alive=True) and g.waits == 0


def test_fresh_then_stopped_is_late_until_odometry_is_back() -> None:
    g = _gate(wait_s=0.05)
    _track(g)
    t = time.monotonic()
    assert not g.wait_for_tick(T0 + TICK, alive=True)  # nothing for this tick
    assert time.monotonic() - t >= 0.04  # it did wait, bounded
    assert g.late and g.late_ticks == 1
    assert not g.wait_for_tick(T0 + 2 * TICK, alive=True) and g.late  # latched
    g.note(T0 + 3 * TICK)
    assert g.wait_for_tick(T0 + 3 * TICK, alive=True) and not g.late


def test_a_slow_stream_is_waited_for() -> None:
    g = _gate(wait_s=2.0)
    _track(g)
    threading.Timer(0.05, g.note, args=(T0 + TICK,)).start()
    assert g.wait_for_tick(T0 + TICK, alive=True) and not g.late
    assert g.waits == 1 and 0.03 <= g.waited_s_max < 1.9


def test_a_pose_within_the_fresh_window_counts_for_the_tick() -> None:
    g = _gate(odom_fresh_s=0.03)
    _track(g)
    _imu(g, T0 + IMU, T0 + TICK - 20_000_000)  # up to 20 ms before the tick: this tick's
    assert g.wait_for_tick(T0 + TICK, alive=True) and g.waits == 0
    _imu(g, T0 + TICK - 15_000_000, T0 + 2 * TICK - 40_000_000)  # 40 ms before: the last tick's
    assert not g.wait_for_tick(T0 + 2 * TICK, alive=True) and g.late


def test_a_lagging_stream_is_waited_for_and_catches_up() -> None:
    """Under load slam falls behind: the gate waits while it catches up (in lockstep)."""
    g = _gate(wait_s=2.0)
    _imu(g, T0 - 5 * TICK, T0 - 160_000_000)  # 160 ms behind the tick at T0
    assert g.tracking(T0, alive=True)
    catch_up = threading.Thread(target=_imu, args=(g, T0 - 155_000_000, T0), daemon=True)
    threading.Timer(0.05, catch_up.start).start()
    assert g.wait_for_tick(T0, alive=True) and not g.late and g.waits == 1


def test_no_wait_for_a_dead_publisher_or_a_long_lost_stream() -> None:
    g = _gate(wait_s=5.0, odom_track_s=1.0)
    _track(g)
    t = time.monotonic()
    assert g.wait_for_tick(T0 + TICK, alive=False) and not g.late  # the age (inf) decides
    assert g.wait_for_tick(T0 + 30 * TICK, alive=True) and not g.late  # 1.5 s: not tracking
    assert time.monotonic() - t < 1.0 and g.waits == 0


def test_stop_event_ends_a_wait() -> None:
    g = _gate(wait_s=5.0)
    _track(g)
    stop = threading.Event()
    threading.Timer(0.05, stop.set).start()
    t = time.monotonic()
    assert not g.wait_for_tick(T0 + TICK, alive=True, stop=stop)
    assert time.monotonic() - t < 2.0


def test_disabled_gate_never_waits() -> None:
    g = OdomGate(OdomGateConfig(enabled=False, odom_wait_s=5.0))
    _track(g)
    assert g.wait_for_tick(T0 + 10 * TICK, alive=True) and g.waits == 0 and not g.late


def test_a_moving_clock_ends_the_wait_with_no_opinion() -> None:
    """Real time: the world does not wait for the tick, so neither does the gate."""
    g = _gate(wait_s=5.0, odom_fresh_s=0.03)
    _track(g)
    t_wall = time.monotonic()
    now = T0 + TICK

    def clock() -> int:  # sim time running at wall speed
        return now + int((time.monotonic() - t_wall) * 1e9)

    assert g.wait_for_tick(now, alive=True, clock=clock) and not g.late
    assert time.monotonic() - t_wall < 1.0 and g.clock_moved == 1
    frozen = _gate(wait_s=0.1)  # lockstep: the clock stands while the planner waits
    _track(frozen)
    assert not frozen.wait_for_tick(now, alive=True, clock=lambda: now) and frozen.late


def test_a_scan_rate_stream_is_not_tracked() -> None:
    """Odometry every other tick (slam initialising, or LiDAR only): no waits, no late ticks."""
    g = _gate(wait_s=5.0)
    for k in range(20):
        if k % 2 == 0:
            g.note(T0 + k * TICK)
        assert g.wait_for_tick(T0 + k * TICK, alive=True)
    assert g.waits == 0 and g.late_ticks == 0


def test_late_for_too_long_stops_waiting() -> None:
    """A stream stopped for longer than odom_track_s: the age limit alone decides from then."""
    g = _gate(wait_s=0.02, odom_track_s=0.2)
    _track(g)
    assert not g.wait_for_tick(T0 + TICK, alive=True)
    assert not g.wait_for_tick(T0 + 4 * TICK, alive=True)  # still within 0.2 s: late, waited
    waits = g.waits
    assert g.wait_for_tick(T0 + 5 * TICK, alive=True) and not g.late  # 0.25 s: no opinion
    assert g.waits == waits
