"""Replay (``stack.drivers.bag``): MCAP from the recorder's writer, ROS 1 and ROS 2 bags.

Payloads must reach a fresh subscriber bit for bit, ``/clock`` must be published (the
recorded one, or one made from the recorded timestamps), foreign topics skipped, and
undecodable messages counted.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from stack import msgs
from stack.bus import Bus, BusConfig
from stack.drivers.bag import ReplayConfig, Replayer
from stack.record import McapSink

REPO = Path(__file__).resolve().parents[2]
T0 = 1_700_000_000 * 10**9  # recorded wall-clock time
Q = np.array([0.0, 0.0, 0.0, 1.0])
Clock = msgs.msg_class("rosgraph_msgs/msg/Clock")


def _capture(bus: Bus, topics: list[str]) -> dict[str, list[bytes]]:
    """Raw payloads per topic, at the Zenoh level (what really went over the wire)."""
    got: dict[str, list[bytes]] = {t: [] for t in topics}
    for t in topics:

        def cb(sample, t: str = t) -> None:
            got[t].append(sample.payload.to_bytes())

        bus._entities.append(
            _Undeclare(bus.session.declare_subscriber(f"0/{t.strip('/')}/*/*", cb))
        )
    return got


class _Undeclare:
    def __init__(self, sub) -> None:
        self.sub = sub

    def close(self) -> None:
        self.sub.undeclare()


def _recording(n: int) -> dict[str, list[tuple[int, bytes]]]:
    """(log time, CDR payload) per topic: 50 Hz IMU and odom, 10 Hz clouds, 100 Hz /clock."""
    rng = np.random.default_rng(0)
    out: dict[str, list[tuple[int, bytes]]] = {"/imu/data": [], "/odom": [], "/lidar/points": []}
    out["/clock"] = []
    for i in range(n):
        t = T0 + i * 20_000_000
        sim = 5 * 10**9 + i * 20_000_000
        out["/imu/data"].append(
            (
                t,
                bytes(
                    msgs.encode(
                        msgs.to_imu(sim, "imu", rng.normal(size=3), rng.normal(size=3)),
                        "sensor_msgs/msg/Imu",
                    )
                ),
            )
        )
        odom = msgs.to_odometry(sim, "map", "base_link", np.array([0.01 * i, 0, 0]), Q)
        out["/odom"].append((t + 1, bytes(msgs.encode(odom, "nav_msgs/msg/Odometry"))))
        out["/clock"].append(
            (
                t + 2,
                bytes(msgs.encode(Clock(clock=msgs.ns_to_stamp(sim)), "rosgraph_msgs/msg/Clock")),
            )
        )
        if i % 5 == 0:
            pts = msgs.points_array(rng.normal(size=(3000, 3)).astype(np.float32))
            cloud = msgs.to_pointcloud2(pts, sim, "lidar")
            out["/lidar/points"].append(
                (t + 3, bytes(msgs.encode(cloud, "sensor_msgs/msg/PointCloud2")))
            )
    return out


@pytest.mark.integration
def test_mcap_from_recorder_writer_replays_bit_for_bit(
    router_endpoint: str, tmp_path: Path
) -> None:
    rec = _recording(50)  # 1 s of data
    path = tmp_path / "raw.mcap"
    sink = McapSink(path, [msgs.topic(t) for t in rec])
    for topic, items in rec.items():
        for t, payload in items:
            sink.write(topic, payload, t)
    assert sink.close() == path and path.is_file()
    with Bus("listener", BusConfig(connect=[router_endpoint])) as bus:
        got = _capture(bus, list(rec))
        time.sleep(0.3)
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "stack.drivers.bag",
                str(path),
                "--rate",
                "2",
                "-e",
                router_endpoint,
                "--log-level",
                "WARNING",
                "--no-progress",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        time.sleep(0.3)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for topic, items in rec.items():
        sent = [p for _, p in items]
        # the transport may lose best-effort samples under load (3 of 50 /clock samples in one
        # run on 2 cores); whatever arrives is exact
        assert got[topic] and all(p in sent for p in got[topic]), topic
        lost = max(2, len(sent) // 10)
        assert len(got[topic]) >= len(sent) - lost, (topic, len(got[topic]), len(sent))
    assert got["/odom"] == [p for _, p in rec["/odom"]]  # reliable: all of it, in order
    # the recorded /clock is the one played, not one made from the log times
    stamps = [
        msgs.stamp_to_ns(msgs.decode(p, "rosgraph_msgs/msg/Clock").clock) for p in got["/clock"]
    ]
    assert stamps[0] < 10**11 and stamps == sorted(stamps)


def _ros1_imu(ts1, stamp_ns: int, seq: int, az: float):
    T = ts1.types
    sec, nsec = divmod(stamp_ns, 10**9)
    V = T["geometry_msgs/msg/Vector3"]
    return T["sensor_msgs/msg/Imu"](
        header=T["std_msgs/msg/Header"](
            seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="imu"
        ),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9),
        angular_velocity=V(x=0.0, y=0.0, z=0.1),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V(x=0.0, y=0.0, z=az),
        linear_acceleration_covariance=np.zeros(9),
    )


def _write_bag(kind: str, path: Path, n: int) -> list[bytes]:
    """A bag with /imu/data, a foreign topic and one corrupt IMU message; the CDR we expect."""
    expected = []
    if kind == "ros1":
        ts1 = get_typestore(Stores.ROS1_NOETIC)
        w = Writer1(path)
        w.open()
        imu = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts1)
        other = w.add_connection("/rosout_agg_foreign", "std_msgs/msg/String", typestore=ts1)
        for i in range(n):
            t = T0 + i * 10_000_000
            w.write(
                imu,
                t,
                ts1.serialize_ros1(_ros1_imu(ts1, t, i, 9.8 + i * 1e-3), "sensor_msgs/msg/Imu"),
            )
            w.write(
                other,
                t + 1,
                ts1.serialize_ros1(
                    ts1.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"
                ),
            )
            if i == n // 2:
                w.write(imu, t + 2, b"\x01\x02\x03")
        w.close()
    else:
        w2 = Writer2(path, version=9, storage_plugin=StoragePlugin.SQLITE3)
        w2.open()
        imu = w2.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=msgs.TYPESTORE)
        other = w2.add_connection(
            "/rosout_foreign", "std_msgs/msg/String", typestore=msgs.TYPESTORE
        )
    for i in range(n):
        t = T0 + i * 10_000_000
        m = msgs.to_imu(
            t, "imu", np.array([0.0, 0.0, 9.8 + i * 1e-3]), np.array([0.0, 0.0, 0.1]), Q
        )
        cdr = bytes(msgs.encode(m, "sensor_msgs/msg/Imu"))
        expected.append(cdr)
        if kind == "ros2":
            w2.write(imu, t, cdr)
            w2.write(
                other,
                t + 1,
                bytes(
                    msgs.encode(
                        msgs.msg_class("std_msgs/msg/String")(data="x"), "std_msgs/msg/String"
                    )
                ),
            )
            if i == n // 2:
                w2.write(imu, t + 2, b"\x00\x01\x00\x00\x01")
    if kind == "ros2":
        w2.close()
    return expected


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["ros1", "ros2"])
def test_bag_replay_converts_skips_counts_and_makes_clock(
    kind: str, router_endpoint: str, tmp_path: Path
) -> None:
    path = tmp_path / ("run.bag" if kind == "ros1" else "run_bag2")
    n = 40
    expected = _write_bag(kind, path, n)
    cfg = BusConfig(connect=[router_endpoint])
    with Bus("listener", cfg) as bus:
        got = _capture(bus, ["/imu/data", "/clock"])
        player = Replayer(
            ReplayConfig(rate=4.0, start_delay_s=0.4, clock_rate_hz=200.0),
            path,
            cfg,
            progress=False,
        )
        try:
            plan = player.play_once()
            time.sleep(0.3)
        finally:
            player.close()
    assert set(plan.streams) == {"/imu/data"}
    assert any(t.endswith("foreign") for t in plan.skipped)
    assert player.bad == {"/imu/data": 1}
    assert player.published == {"/imu/data": n}
    # ROS 1 messages arrive as the CDR a ROS 2 node would have sent (header seq dropped)
    assert got["/imu/data"] == expected or (
        len(got["/imu/data"]) >= n - 2 and all(p in expected for p in got["/imu/data"])
    )
    clock = [
        msgs.stamp_to_ns(msgs.decode(p, "rosgraph_msgs/msg/Clock").clock) for p in got["/clock"]
    ]
    assert clock and clock == sorted(clock)
    assert clock[0] >= T0 and clock[-1] <= T0 + n * 10_000_000
    assert clock[-1] >= T0 + (n - 5) * 10_000_000


def test_missing_file_is_a_clean_error(tmp_path: Path) -> None:
    from stack.drivers.bag import main

    assert main([str(tmp_path / "nope.mcap"), "-e", "tcp/127.0.0.1:1"]) == 2


def test_loop_plays_again(router_endpoint: str, tmp_path: Path) -> None:
    path = tmp_path / "run.bag"
    _write_bag("ros1", path, 10)
    cfg = BusConfig(connect=[router_endpoint])
    player = Replayer(
        ReplayConfig(rate=10.0, start_delay_s=0.0, loop=True), path, cfg, progress=False
    )
    t = threading.Thread(target=player.spin, daemon=True)
    try:
        t.start()
        deadline = time.monotonic() + 20
        while player.published.get("/imu/data", 0) < 25 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert player.published.get("/imu/data", 0) >= 25  # more than two passes of 10
    finally:
        player.shutdown()
        t.join(timeout=10)
        player.close()
