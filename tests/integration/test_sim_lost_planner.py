"""The simulator in lockstep when its planner disappears: it brakes at once and steps on.

This test is the planner: it answers each /clock with 1 m/s, then its /cmd_vel publisher goes
away mid-run (the liveliness token is dropped, as when a planner is killed). The simulator must
brake at its emergency deceleration right away (not after the command timeout) and keep the
world going instead of waiting for commands that cannot come.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from stack import msgs
from stack.bus import Bus, BusConfig
from stack.drivers.sim.config import load_robot
from tests.integration.sim_helpers import watch_sim_diagnostics

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def test_lockstep_sim_brakes_when_the_planner_is_lost(router_endpoint: str) -> None:
    odom: list[tuple[float, float]] = []
    last_cmd_s = [0.0]
    stop_at_s = 3.0
    with Bus("fake_planner", BusConfig(connect=[router_endpoint])) as bus:
        diag = watch_sim_diagnostics(bus)
        cmd = bus.publisher("/cmd_vel")
        gone = threading.Event()

        def on_clock(item) -> None:
            t = msgs.stamp_to_ns(item.message.clock)
            if gone.is_set():
                return
            if t / 1e9 >= stop_at_s:
                gone.set()
                return
            last_cmd_s[0] = t / 1e9
            cmd.publish(
                msgs.from_dict(
                    "geometry_msgs/msg/TwistStamped",
                    {
                        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}},
                        "twist": {"linear": {"x": 1.0}},
                    },
                )
            )

        def on_odom(item) -> None:
            od = msgs.from_odometry(item.message)
            odom.append((od.stamp_ns / 1e9, float(od.linear[0])))

        bus.subscriber("/clock", on_clock)
        bus.subscriber("/sim/ground_truth/odom", on_odom)
        time.sleep(0.3)
        proc = subprocess.Popen(
            [sys.executable, "-m", "stack.cli", "run", "sim", "--scenario", "empty_street",
             "--clock", "lockstep", "--no-camera", "--duration", "5", "--connect",
             router_endpoint],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        try:
            assert gone.wait(180.0), "the simulator never reached the stop time"
            cmd.close()  # the planner is gone: its token with it
            _, err = proc.communicate(timeout=120)
        finally:
            proc.kill()
        time.sleep(0.5)
    assert proc.returncode == 0, err[-2000:]
    o = np.array(odom)
    assert o[-1, 0] == pytest.approx(5.0, abs=0.06)  # the world went on without a planner
    cruising = o[(o[:, 0] > last_cmd_s[0] - 0.5) & (o[:, 0] <= last_cmd_s[0])]
    assert np.all(cruising[:, 1] > 0.9)
    after = o[o[:, 0] > last_cmd_s[0]]
    still = after[np.abs(after[:, 1]) < 0.05]
    assert len(still)
    # the emergency ramp from 1 m/s takes 0.19 s; the planner's token takes a tick or two to
    # drop; the command timeout alone (0.2 s, then the same ramp) would stop it 0.39 s after
    lim = load_robot().limits
    assert still[0, 0] - last_cmd_s[0] <= 1.0 / lim.estop_decel_mps2 + 0.15
    assert np.all(np.abs(after[after[:, 0] >= still[0, 0], 1]) < 0.05)
    assert diag["cmd sources_lost"] == "1"
    assert diag["lockstep_timeouts"] == "0"
