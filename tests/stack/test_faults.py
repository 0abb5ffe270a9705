"""The publisher-side fault hook: armed by CURBSIDE_FAULTS, started by SIGUSR2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from stack import faults, msgs
from stack.bus import Bus, BusConfig
from tests.conftest import free_port


def test_drop_then_delay_window(monkeypatch, bus_pair: tuple[Bus, Bus]) -> None:
    a, b = bus_pair
    monkeypatch.setenv(
        faults.ENV,
        json.dumps(
            [
                {"topic": "/imu/data", "kind": "drop", "duration_s": 0.5},
                {"topic": "/cmd_vel", "kind": "delay", "duration_s": 0.5, "delay_s": 0.3},
            ]
        ),
    )
    monkeypatch.setattr(faults, "_ARMED", None)
    imu_pub, cmd_pub = a.publisher("/imu/data"), a.publisher("/cmd_vel")
    imu_sub, cmd_sub = b.subscriber("/imu/data", depth=100), b.subscriber("/cmd_vel")
    time.sleep(0.3)
    imu = msgs.to_imu(1, "imu", np.zeros(3), np.zeros(3))
    cmd = msgs.from_dict("geometry_msgs/msg/TwistStamped", {})
    imu_pub.publish(imu)  # armed but not started: delivered
    assert imu_sub.recv(timeout_s=2.0) is not None
    faults._trigger()
    for _ in range(5):
        imu_pub.publish(imu)
    t0 = time.monotonic()
    cmd_pub.publish(cmd)
    got = cmd_sub.recv(timeout_s=3.0)
    assert got is not None and time.monotonic() - t0 >= 0.25  # held back by the delay
    assert imu_sub.recv(timeout_s=0.3) is None  # all five dropped
    assert imu_pub._fault.dropped == 5 and cmd_pub._fault.delayed == 1
    time.sleep(0.6)  # the window is over
    imu_pub.publish(imu)
    assert imu_sub.recv(timeout_s=2.0) is not None


def test_invalid_plan_arms_nothing(monkeypatch) -> None:
    monkeypatch.setenv(faults.ENV, json.dumps([{"topic": "/odom", "kind": "explode"}]))
    monkeypatch.setattr(faults, "_ARMED", None)
    assert faults.fault_for("/odom") is None


# ---------------------------------------------------------------------------------------------
# Network partition (root and network namespaces needed; skipped otherwise)

_NS_CHILD = """
import sys, time
import numpy as np
from stack import msgs
from stack.bus import Bus, BusConfig
bus = Bus("cut_off", BusConfig(connect=[sys.argv[1]], listen=[sys.argv[2]]))
pub = bus.publisher("/imu/data")
print("ready", flush=True)
k = 0
while True:
    k += 1
    pub.publish(msgs.to_imu(k, "imu", np.zeros(3), np.zeros(3)))
    time.sleep(0.01)
"""


def _needs_netns() -> None:
    why = faults.netns_unavailable()
    if why is not None:
        pytest.skip(f"network namespaces unavailable here: {why}")


def test_partition_cuts_and_restores_a_process_in_its_namespace() -> None:
    _needs_netns()
    port = free_port()
    part = faults.NetnsPartition(tag=os.getpid() % 50_000 + 200_000)
    arrivals: list[tuple[float, int]] = []  # (monotonic s, source wall ns)
    with part:
        assert part.exists()
        router = Bus(
            "test_router",
            BusConfig(
                config_path="config/zenoh-router.json5",
                listen=[f"tcp/127.0.0.1:{port}", f"tcp/{part.host_ip}:{port}"],
                mode="router",
            ),
        )
        child = subprocess.Popen(
            ["ip", "netns", "exec", part.ns, sys.executable, "-c", _NS_CHILD,
             f"tcp/{part.host_ip}:{port}", f"tcp/{part.ns_ip}:0"],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            assert part.pids() == [child.pid]  # `ip netns exec` execs: the pid is the child's
            with Bus("host", BusConfig(connect=[f"tcp/127.0.0.1:{port}"])) as host:
                host.subscriber(
                    "/imu/data",
                    lambda it: arrivals.append((time.monotonic(), it.source_ts_ns)),
                )
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline and len(arrivals) < 20:
                    time.sleep(0.05)
                assert len(arrivals) >= 20  # flows through the pair
                part.cut()
                time.sleep(0.3)  # what was in flight lands
                n_cut, t_cut = len(arrivals), time.monotonic()
                time.sleep(1.0)
                assert len(arrivals) == n_cut  # nothing gets through while cut
                t_up_ns, t_up = time.time_ns(), time.monotonic()
                part.restore()
                deadline = t_up + 20.0
                while time.monotonic() < deadline and not any(
                    ts >= t_up_ns for _, ts in arrivals[n_cut:]
                ):
                    time.sleep(0.02)
                fresh = [t for t, ts in arrivals[n_cut:] if ts >= t_up_ns]
                assert fresh, "no sample published after the link came back arrived"
                assert fresh[0] > t_cut
        finally:
            router.close()
    assert child.wait(5.0) is not None  # killed by the clean-up
    assert not part.exists()


def test_partition_cleans_up_when_opening_fails() -> None:
    _needs_netns()
    part = faults.NetnsPartition(tag=os.getpid() % 50_000 + 250_000)
    # an interface of that name already exists: the pair cannot be made
    other = f"cbz{os.getpid() % 50_000}"
    subprocess.run(
        ["ip", "link", "add", part.host_if, "type", "veth", "peer", "name", other], check=True
    )
    try:
        with pytest.raises(faults.NetnsError, match="ip link add"):
            part.open()
        assert not part.exists()  # the namespace made before the failure is gone
        out = subprocess.run(["ip", "link", "show", part.host_if], capture_output=True)
        assert out.returncode == 0  # and what was not ours is untouched
    finally:
        subprocess.run(["ip", "link", "del", part.host_if], check=False)


def test_standstill_and_false_stops_definitions(tmp_path) -> None:
    # t, x, y, yaw, v, curb, ped: 1 m/s until 1.0 s, then braking at 5 m/s^2
    t = np.round(np.arange(0.0, 2.0, 0.05), 3)
    v = np.where(t <= 1.0, 1.0, np.maximum(1.0 - 5.0 * (t - 1.0), 0.0))
    track = np.c_[t, np.zeros((len(t), 3)), v, np.ones((len(t), 2))]
    # stationary below 0.05 m/s: 1.0 + 0.95 / 5 = 1.19 -> the 1.20 s row
    assert faults.standstill_after(track, 1.0) == pytest.approx(0.20)
    assert faults.standstill_after(track, 1.9) == 0.0  # already stationary
    assert faults.standstill_after(track, 0.5) == pytest.approx(0.70)
    log = tmp_path / "planner.log"
    assert faults.false_stops(log, 1.0, 2.0, 1.0) == -1  # no log: unknown, not zero
    log.write_text(
        "x WARNING planning.safety: stale odom (inf s > 0.100 s) at 0.000 s: stopping\n"
        "x WARNING planning.safety: stale odom (0.150 s > 0.100 s) at 0.700 s: stopping\n"
        "x WARNING planning.safety: stale odom (0.150 s > 0.100 s) at 1.500 s: stopping\n"
        "x WARNING planning.safety: stale odom (0.150 s > 0.100 s) at 3.500 s: stopping\n"
        "x WARNING planning.safety: stale odom (0.200 s > 0.100 s) at 4.200 s: stopping\n"
        "x WARNING planning.safety: stale odom (0.050 s, late: none for this tick) at 1.050 s: "
        "stopping\n"
        "x WARNING planning.safety: stale odom (0.050 s, late: none for this tick) at 5.050 s: "
        "stopping\n"
    )
    # 0.7, 4.2 and the late one at 5.05; the inf one is startup, the late one at 1.05 the fault
    assert faults.false_stops(log, 1.0, 2.0, 2.0) == 3


def test_partition_run_puts_its_target_in_the_namespace() -> None:
    import argparse

    from stack.launch import Supervisor

    part = faults.NetnsPartition(tag=4242)  # not opened: only its names and addresses
    args = argparse.Namespace(stack=None)
    cfg = faults._stack_for("partition", "slam", args, part)
    port = cfg.router.endpoint.rsplit(":", 1)[1]
    assert cfg.router.endpoint.startswith("tcp/127.0.0.1:")  # a port of its own, not 7447
    assert cfg.router.listen_extra == [f"tcp/{part.host_ip}:{port}"]
    sup = Supervisor(cfg)
    by_name = {m.spec.name: sup._command(m) for m in sup.procs}
    slam = by_name["slam"]
    assert slam[:4] == ["ip", "netns", "exec", part.ns]
    assert slam[slam.index("--connect") + 1] == f"tcp/{part.host_ip}:{port}"
    assert slam[slam.index("--listen") + 1] == f"tcp/{part.ns_ip}:0"
    others = [c for n, c in by_name.items() if n != "slam"]
    assert others and all(c[0] == sys.executable and "netns" not in c for c in others)
    assert all(c[c.index("--connect") + 1] == cfg.router.endpoint for c in others)


def test_false_stops_inside_goal_windows_only(tmp_path) -> None:
    log = tmp_path / "planner.log"
    log.write_text(
        "x WARNING planning.safety: stale odom (0.050 s, late: none for this tick) at 0.350 s: "
        "stopping\n"
        "x WARNING planning.safety: stale odom (0.050 s, late: none for this tick) at 4.100 s: "
        "stopping\n"
        "x WARNING planning.safety: stale odom (0.200 s > 0.150 s) at 6.000 s: stopping\n"
        "x WARNING planning.safety: stale odom (0.050 s, late: none for this tick) at 9.500 s: "
        "stopping\n"
    )
    # fault 5.0-5.5 (+ 1 s grace): 6.0 is inside it; the goal ran 3.0-9.0; 0.35 is start-up
    assert faults.false_stops(log, 5.0, 5.5, 1.0) == 3
    assert faults.false_stops(log, 5.0, 5.5, 1.0, [(3.0, 9.0)]) == 1  # only 4.1
    assert faults.false_stops(log, 5.0, 5.5, 1.0, []) == 0


class _FakeSim:
    """A sim clock that steps 50 ms per poll and a ground-truth speed profile over it."""

    def __init__(self, profile) -> None:
        self.t_ns = 0
        self.profile = profile
        self.speed = faults.GroundSpeed()

    def sleep(self, _s: float) -> None:
        self.t_ns += 50_000_000
        self.speed.v_mps = self.profile(self.t_ns / 1e9)


def test_wait_driving_counts_from_the_first_tick_at_speed() -> None:
    sim = _FakeSim(lambda t: 0.0 if t < 2.0 else 0.8)
    ok = faults.wait_driving(
        sim.speed, lambda: sim.t_ns, lambda: True, 0.3, 0.5, 30.0, 60.0, sim.sleep
    )
    assert ok and sim.t_ns / 1e9 == pytest.approx(2.5, abs=0.051)


def test_wait_driving_waits_for_speed_again_and_gives_up() -> None:
    # at speed 1-1.2 s, held by a pedestrian 1.2-3 s, then driving again: injects at 3.0 s
    sim = _FakeSim(lambda t: 0.8 if 1.0 <= t < 1.2 or t >= 3.0 else 0.1)
    assert faults.wait_driving(
        sim.speed, lambda: sim.t_ns, lambda: True, 0.3, 0.5, 30.0, 60.0, sim.sleep
    )
    assert sim.t_ns / 1e9 == pytest.approx(3.0, abs=0.051)
    never = _FakeSim(lambda t: 0.0)  # never drives: False after max_wait_sim_s
    assert not faults.wait_driving(
        never.speed, lambda: never.t_ns, lambda: True, 0.3, 0.5, 2.0, 60.0, never.sleep
    )
    assert never.t_ns / 1e9 == pytest.approx(2.0, abs=0.11)
    ended = _FakeSim(lambda t: 1.0)  # the goal is over: no waiting at all
    assert not faults.wait_driving(
        ended.speed, lambda: ended.t_ns, lambda: False, 0.3, 0.5, 2.0, 60.0, ended.sleep
    )


def test_new_publisher_is_one_not_seen_before_the_kill() -> None:
    import types

    run = types.SimpleNamespace(sim_time_ns=7_000_000_000)
    w = faults.NewPublisher()
    old, new = types.SimpleNamespace(gid=b"a" * 16), types.SimpleNamespace(gid=b"b" * 16)
    w.on_sample(old, run)
    w.arm()
    w.on_sample(old, run)  # the dying process's last samples are not "back"
    assert not w.back.is_set()
    run.sim_time_ns = 7_400_000_000
    w.on_sample(new, run)
    assert w.back.is_set() and w.at_sim_s == pytest.approx(7.4)
