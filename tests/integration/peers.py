"""Test processes for the integration tests (run by the launcher as ``python -m``).

talker    publishes seeded payloads (120k-point cloud, 640x480 rgb8 image, Imu) and serves
          /goal/text by echoing the request text
listener  receives them, checks each is bit-identical to the seeded original, calls the
          service, writes a JSON report and exits 0
sleeper   a plain Node that stays up until signalled
crasher   exits with status 3 after a short while
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from stack import msgs
from stack.bus import Bus, add_bus_arguments, bus_config_from_args
from stack.node import Node, setup_logging


def payloads() -> dict[str, tuple[str, object]]:
    rng = np.random.default_rng(1234)
    xyz = rng.normal(scale=10.0, size=(120_000, 3)).astype(np.float32)
    pts = msgs.points_array(
        xyz, rng.random(120_000, dtype=np.float32), np.linspace(0, 0.1, 120_000)
    )
    img = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    return {
        "/lidar/points": ("sensor_msgs/msg/PointCloud2", msgs.to_pointcloud2(pts, 10**9, "lidar")),
        "/camera/image_raw": (
            "sensor_msgs/msg/Image",
            msgs.to_image(img, 10**9, "camera_optical", "rgb8"),
        ),
        "/imu/data": (
            "sensor_msgs/msg/Imu",
            msgs.to_imu(10**9, "imu", np.array([0.1, -0.2, 9.81]), np.array([0.01, 0.02, -0.03])),
        ),
    }


def digest(message: object, typename: str) -> str:
    return hashlib.sha256(bytes(msgs.encode(message, typename))).hexdigest()


def talker(bus: Bus, args: argparse.Namespace) -> int:
    data = payloads()
    pubs = {t: bus.publisher(t) for t in data}
    R = msgs.msg_class("curbside_msgs/srv/TextGoal_Response")
    bus.service(
        "/goal/text",
        lambda req: R(
            accepted=True,
            reason=req.text,
            goal_id=1,
            intent="go",
            label="echo",
            position=msgs.Point(x=1.0, y=2.0, z=3.0),
            score=0.5,
            candidates=[req.text],
        ),
    )
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        for t, (_typ, m) in data.items():
            pubs[t].publish(m)
        time.sleep(0.1)
    return 0


def listener(bus: Bus, args: argparse.Namespace) -> int:
    data = payloads()
    subs = {t: bus.subscriber(t) for t in data}
    report: dict[str, object] = {}
    deadline = time.monotonic() + args.seconds
    for t, (typ, m) in data.items():
        item = subs[t].recv(timeout_s=max(0.1, deadline - time.monotonic()))
        report[t] = (
            None
            if item is None
            else {
                "bit_identical": digest(item.message, typ) == digest(m, typ),
                "bytes": len(msgs.encode(item.message, typ)),
            }
        )
    if t := "/lidar/points":
        item_pts = msgs.from_pointcloud2(subs[t].recv(timeout_s=5.0).message)
        orig = msgs.from_pointcloud2(data[t][1])
        report["points_equal"] = bool(item_pts.tobytes() == orig.tobytes())
    cl = bus.client("/goal/text")
    resp = cl.call(cl.request(text="go to the red door"), timeout_s=5.0)
    report["service"] = {"reason": resp.reason, "candidates": list(resp.candidates)}
    Path(args.report).write_text(json.dumps(report))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["talker", "listener", "sleeper", "crasher"])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--report", default="report.json")
    p.add_argument("--out", default=None)
    add_bus_arguments(p)
    args = p.parse_args(argv)
    setup_logging(args.role)
    if args.role == "crasher":
        time.sleep(0.3)
        return 3
    cfg = bus_config_from_args(args)
    if args.role == "sleeper":
        node = Node("sleeper", cfg)
        try:
            node.spin()
        finally:
            node.close()
        return 0
    with Bus(args.role, cfg) as bus:
        return talker(bus, args) if args.role == "talker" else listener(bus, args)


if __name__ == "__main__":
    sys.exit(main())
