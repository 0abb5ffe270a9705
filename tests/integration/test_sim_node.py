"""The simulator process in lockstep, driven over the bus by this test acting as the planner."""

from __future__ import annotations

import itertools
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
from tests.integration.sim_helpers import (
    lockstep_camera_sim,
    watch_sim_diagnostics,
    zero_command_on_clock,
)

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def test_lockstep_sim_follows_commands_and_refuses_bad_ones(router_endpoint: str) -> None:
    counts = {"/lidar/points": 0, "/imu/data": 0, "/camera/image_raw": 0}
    odom: list[np.ndarray] = []
    lock = threading.Lock()
    with Bus("fake_planner", BusConfig(connect=[router_endpoint])) as bus:
        diag = watch_sim_diagnostics(bus)
        cmd = bus.publisher("/cmd_vel")
        ticks = [0]

        def on_clock(item) -> None:
            t = msgs.stamp_to_ns(item.message.clock)
            ticks[0] += 1
            if ticks[0] == 1:
                return  # as if the first /clock were lost: the sim sends it again
            # every 10th command is garbage: NaN speed, then an absurd one
            v = float("nan") if ticks[0] % 10 == 3 else (1e6 if ticks[0] % 10 == 7 else 0.5)
            cmd.publish(
                msgs.from_dict(
                    "geometry_msgs/msg/TwistStamped",
                    {
                        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}},
                        "twist": {"linear": {"x": v}},
                    },
                )
            )

        def counter(topic):
            def cb(_item) -> None:
                with lock:
                    counts[topic] += 1

            return cb

        def on_odom(item) -> None:
            od = msgs.from_odometry(item.message)
            odom.append(np.r_[od.stamp_ns / 1e9, od.position, od.linear])

        bus.subscriber("/clock", on_clock)
        for t in counts:
            bus.subscriber(t, counter(t))
        bus.subscriber("/sim/ground_truth/odom", on_odom)
        time.sleep(0.3)
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "stack.cli",
                "run",
                "sim",
                "--scenario",
                "empty_street",
                "--clock",
                "lockstep",
                "--camera-rate",
                "2",
                "--duration",
                "4",
                "--connect",
                router_endpoint,
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=240,
        )
        time.sleep(0.5)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # 4 s of sim time: LiDAR 10 Hz, IMU 200 Hz, camera at the configured 2 Hz. The LiDAR and
    # the camera are best effort (SENSOR_QOS): on a loaded machine a sample may be dropped
    # (a fresh-clone run of the whole suite got 7 of the 8 images), the IMU is reliable
    assert counts["/lidar/points"] in range(38, 41), counts
    assert counts["/imu/data"] == 800, counts
    assert counts["/camera/image_raw"] in range(7, 9), counts
    o = np.array(odom)
    assert len(o) == 80
    # the robot accelerates to 0.5 m/s (huge commands refused, not obeyed) within its limits
    limit = load_robot().limits.max_speed_mps
    assert np.max(np.abs(o[:, 4])) <= min(limit, 0.5 * 1.05)
    assert o[-1, 4] == pytest.approx(0.5, abs=0.02)
    assert float(diag["cmd refused_nonfinite"]) >= 7 and float(diag["cmd refused_huge"]) >= 7
    # a /clock left unanswered is sent again, not waited out
    assert int(diag["clock resends"]) >= 1
    assert diag["lockstep_timeouts"] == "0"


def test_lockstep_camera_frames_wait_for_perception(router_endpoint: str) -> None:
    """In lockstep a slow perception slows the world down instead of falling behind it."""
    delay_s = 0.6
    frames: list[tuple[int, float]] = []  # (stamp, wall time received)
    answers: list[tuple[int, float]] = []  # (stamp, wall time answered)
    with Bus("fake_stack", BusConfig(connect=[router_endpoint])) as bus:
        diag = watch_sim_diagnostics(bus)
        cmd = bus.publisher("/cmd_vel")
        free = bus.publisher("/perception/free_space")

        def answer(stamp: int) -> None:
            time.sleep(delay_s)  # a slow perception
            answers.append((stamp, time.monotonic()))
            free.publish(msgs.to_image(np.ones((12, 16), np.float32), stamp, "camera", "32FC1"))

        def on_image(item) -> None:
            stamp = msgs.stamp_to_ns(item.message.header.stamp)
            frames.append((stamp, time.monotonic()))
            threading.Thread(target=answer, args=(stamp,), daemon=True).start()

        bus.subscriber("/clock", zero_command_on_clock(cmd))
        bus.subscriber("/camera/image_raw", on_image)
        time.sleep(0.3)
        proc = subprocess.run(
            lockstep_camera_sim(router_endpoint),
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=240,
        )
        time.sleep(delay_s + 0.3)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(frames) >= 5, frames
    answered = dict(answers)
    for (prev, _), (_, got) in itertools.pairwise(frames):
        # each frame went out only after the one before it had been answered
        assert got >= answered[prev], (prev, got, answered[prev])
    assert int(diag["perception waits"]) >= 1 and diag["perception timeouts"] == "0", diag


def test_lockstep_does_not_wait_for_frames_sent_before_perception_appeared(
    router_endpoint: str,
) -> None:
    """A perception that starts (or is restarted) mid-run never got the frame sent last: the
    world must not stand for ``lockstep_timeout_s`` waiting for its answer to it."""
    frames: list[int] = []
    answered: list[int] = []
    first, starting, up = threading.Event(), threading.Event(), threading.Event()
    with Bus("fake_stack", BusConfig(connect=[router_endpoint])) as bus:
        diag = watch_sim_diagnostics(bus)
        cmd = bus.publisher("/cmd_vel")
        free: list = []  # the perception publisher, declared after the first frame

        def on_image(item) -> None:
            stamp = msgs.stamp_to_ns(item.message.header.stamp)
            frames.append(stamp)
            first.set()
            # a perception at work answers every frame it receives (from its publisher's start)
            if starting.is_set() and up.wait(10.0):
                free[0].publish(
                    msgs.to_image(np.ones((12, 16), np.float32), stamp, "camera", "32FC1")
                )
                answered.append(stamp)

        bus.subscriber("/clock", zero_command_on_clock(cmd))
        bus.subscriber("/camera/image_raw", on_image)
        time.sleep(0.3)
        proc = subprocess.Popen(
            lockstep_camera_sim(router_endpoint),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert first.wait(180), "no camera frame"
            # perception comes up now: camera subscribed first (it has been), then its publisher
            starting.set()
            free.append(bus.publisher("/perception/free_space"))
            up.set()
            _out, err = proc.communicate(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        time.sleep(0.3)
    assert proc.returncode == 0, err[-2000:]
    assert len(frames) >= 5 and answered, (frames, answered)
    assert frames[0] not in answered  # sent before the publisher existed: never answered
    # ... and not waited for (the world stood lockstep_timeout_s for it, then stepped on)
    assert diag["perception timeouts"] == "0", diag
