"""Our keys, attachments and liveliness tokens equal rmw_zenoh's format (DESIGN §3).

The expected strings are written out from the specification, not built with our helpers.
"""

from __future__ import annotations

import struct
import time

from stack import msgs
from stack.bus import Bus


def test_data_key_and_tokens_match_rmw_zenoh(bus_pair: tuple[Bus, Bus]) -> None:
    a, _ = bus_pair
    h = msgs.ros_type_hash("nav_msgs/msg/Odometry")
    # Jazzy's published hash for nav_msgs/msg/Odometry.
    assert h == "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    pub = a.publisher("/odom")
    assert pub.key == f"0/odom/nav_msgs::msg::dds_::Odometry_/{h}"
    zid = str(a.session.zid())
    assert a.node_token_key == f"@ros2_lv/0/{zid}/0/0/NN/%/%/node_a"
    # Reliable (1), volatile (2), keep-last (1) depth 10; deadline, lifespan, liveliness unset.
    assert pub.token_key == (
        f"@ros2_lv/0/{zid}/0/1/MP/%/%/node_a/%odom/nav_msgs::msg::dds_::Odometry_/{h}/1:2:1,10:,:,:,,"
    )
    sub = a.subscriber("/lidar/points")
    hp = msgs.ros_type_hash("sensor_msgs/msg/PointCloud2")
    assert sub.token_key == (
        f"@ros2_lv/0/{zid}/0/2/MS/%/%/node_a/%lidar%points/"
        f"sensor_msgs::msg::dds_::PointCloud2_/{hp}/2:2:1,5:,:,:,,"
    )
    srv = a.service("/goal/text", lambda r: None)
    hs = msgs.ros_type_hash("curbside_msgs/srv/TextGoal")
    assert srv.key == f"0/goal/text/curbside_msgs::srv::dds_::TextGoal_/{hs}"
    assert "/SS/%/%/node_a/%goal%text/curbside_msgs::srv::dds_::TextGoal_/" in srv.token_key


def test_attachment_bytes(bus_pair: tuple[Bus, Bus]) -> None:
    a, b = bus_pair
    got = []
    key = "0/imu/data/*/*"
    zsub = b.session.declare_subscriber(key, lambda s: got.append(s.attachment.to_bytes()))
    pub = a.publisher("/imu/data")
    time.sleep(0.3)
    imu = msgs.to_imu(5, "imu", [0, 0, 9.81], [0, 0, 0])
    pub.publish(imu, source_ts_ns=1234)
    pub.publish(imu, source_ts_ns=5678)
    deadline = time.monotonic() + 3
    while len(got) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    zsub.undeclare()
    assert len(got) == 2
    assert all(len(g) == 33 for g in got)
    assert got[0] == struct.pack("<qqB16s", 1, 1234, 16, pub.gid)
    assert got[1] == struct.pack("<qqB16s", 2, 5678, 16, pub.gid)


def test_service_type_hash_covers_request_response_and_event() -> None:
    # REP-2011: a service's description has request_message, response_message, event_message.
    fields = [f for f, _ in msgs.TYPESTORE.fielddefs["curbside_msgs/srv/TextGoal"][1]]
    assert fields == ["request_message", "response_message", "event_message"]
    ev = [f for f, _ in msgs.TYPESTORE.fielddefs["curbside_msgs/srv/TextGoal_Event"][1]]
    assert ev == ["info", "request", "response"]
