"""Bad samples are counted and skipped; the subscriber keeps receiving good ones."""

from __future__ import annotations

import struct
import time

import numpy as np

from stack import msgs
from stack.bus import Bus
from tests.waiting import wait_until


def test_garbage_missing_attachment_wrong_type(bus_pair: tuple[Bus, Bus]) -> None:
    a, b = bus_pair
    sub = b.subscriber("/imu/data", depth=100)
    pub = a.publisher("/imu/data")
    time.sleep(0.3)
    good = msgs.to_imu(1, "imu", np.array([0, 0, 9.81]), np.zeros(3))
    raw = bytes(msgs.encode(good, "sensor_msgs/msg/Imu"))
    att = struct.pack("<qqB16s", 99, 0, 16, b"x" * 16)
    s = a.session
    s.put(pub.key, raw[: len(raw) // 2], attachment=att)  # truncated CDR
    s.put(pub.key, b"\x00\x01\x00\x00" + b"\xff" * 7, attachment=att)  # garbage
    s.put(pub.key, raw)  # no attachment
    s.put(pub.key, raw, attachment=b"short")  # malformed attachment
    # A publisher of another type on the same topic (its own key, with its liveliness token):
    # the subscriber learns of it from the graph and counts its samples, decoding none.
    odom = msgs.to_odometry(0, "map", "base_link", np.zeros(3), np.array([0, 0, 0, 1.0]))
    wrong = a.publisher(msgs.TopicSpec("/imu/data", "nav_msgs/msg/Odometry"))
    assert wait_until(lambda: sub.foreign_publishers == 1)
    wrong.publish(odom)
    pub.publish(good)
    assert wait_until(lambda: sub.counters.received >= 6)
    got = sub.recv(timeout_s=2.0)
    assert got is not None and got.message.linear_acceleration.z == 9.81
    m = sub.counters.malformed
    assert m.get("undecodable") == 2, m
    assert m.get("no-attachment") == 2, m
    assert m.get("wrong-type") == 1, m
    # and it goes on receiving
    pub.publish(good)
    assert sub.recv(timeout_s=2.0) is not None


def test_ring_keeps_latest_fifo_keeps_all(bus_pair: tuple[Bus, Bus]) -> None:
    a, b = bus_pair
    ring = b.subscriber("/imu/data", depth=2)  # sensor QoS: ring
    fifo = b.subscriber("/cmd_vel")  # command QoS: FIFO
    p_imu, p_cmd = a.publisher("/imu/data"), a.publisher("/cmd_vel")
    time.sleep(0.3)
    for i in range(5):
        p_imu.publish(msgs.to_imu(i, "imu", np.zeros(3), np.zeros(3)))
        p_cmd.publish(
            msgs.from_dict("geometry_msgs/msg/TwistStamped", {"twist": {"linear": {"x": float(i)}}})
        )
    assert wait_until(lambda: ring.counters.received == 5 and fifo.counters.received == 5)
    stamps = [msgs.stamp_to_ns(r.message.header.stamp) for r in ring.drain()]
    assert stamps == [3, 4] and ring.counters.dropped == 3
    assert [r.message.twist.linear.x for r in fifo.drain()] == [0, 1, 2, 3, 4]


def test_service_error_reply_and_bad_request(bus_pair: tuple[Bus, Bus]) -> None:
    import pytest

    from stack.bus import ServiceError

    a, b = bus_pair

    def handler(req):
        if req.text == "boom":
            raise RuntimeError("handler failed")
        R = msgs.msg_class("curbside_msgs/srv/TextGoal_Response")
        return R(
            accepted=True,
            reason="",
            goal_id=7,
            intent="go",
            label=req.text,
            position=msgs.Point(x=0.0, y=0.0, z=0.0),
            score=1.0,
            candidates=[],
        )

    srv = b.service("/goal/text", handler)
    cl = a.client("/goal/text")
    time.sleep(0.3)
    assert cl.call(cl.request(text="door")).goal_id == 7
    with pytest.raises(ServiceError, match="handler failed"):
        cl.call(cl.request(text="boom"))
    replies = list(a.session.get(srv.key, payload=b"\x00\x01\x00\x00\xff", timeout=2.0))
    assert replies and replies[0].ok is None  # no attachment -> refused, server lives on
    assert cl.call(cl.request(text="bench")).label == "bench"
    assert srv.counters.malformed == {"handler-error": 1, "no-attachment": 1}


def test_foreign_publisher_is_tracked_by_its_token(bus_pair: tuple[Bus, Bus]) -> None:
    a, b = bus_pair
    sub = b.subscriber("/odom", depth=10)
    own = a.publisher("/odom")  # the subscriber's own type: not foreign
    wrong = a.publisher(msgs.TopicSpec("/odom", "sensor_msgs/msg/Imu"))
    assert wait_until(lambda: sub.foreign_publishers == 1)

    def counted() -> bool:
        # the subscription on the foreign key reaches the publisher's session through the
        # router a moment after the token reached ours: a put before then goes nowhere
        wrong.publish(msgs.to_imu(1, "imu", np.zeros(3), np.zeros(3)))
        return sub.counters.malformed.get("wrong-type", 0) >= 1

    assert wait_until(counted, poll_s=0.05)
    wrong.close()  # its token goes, and with it the subscription on its key
    assert wait_until(lambda: sub.foreign_publishers == 0)
    n_wrong = sub.counters.malformed["wrong-type"]  # the subscription is gone: no more come
    # a put under a foreign key without a publisher token never reaches the subscriber, as in
    # rmw_zenoh: nothing subscribes that key any more
    a.session.put(wrong.key, b"\x00\x01\x00\x00", attachment=b"x" * 33)
    own.publish(msgs.to_odometry(5, "map", "base_link", np.zeros(3), np.array([0, 0, 0, 1.0])))
    got = sub.recv(timeout_s=2.0)
    assert got is not None and got.message.header.stamp.nanosec == 5
    assert sub.counters.malformed == {"wrong-type": n_wrong}, sub.counters.malformed
