"""The publisher-side fault hook: armed by CURBSIDE_FAULTS, started by SIGUSR2."""

from __future__ import annotations

import json
import time

import numpy as np

from stack import faults, msgs
from stack.bus import Bus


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
