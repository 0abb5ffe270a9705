"""The recorder: every registry type logged to Rerun, read back with rerun's own reader.

The process test runs ``python -m stack.record`` for real against an in-process router,
publishes synthetic traffic of many types (plus malformed samples), stops it with SIGTERM, and
reads the ``.rrd`` back with ``rerun.chunk.RrdReader`` and the raw ``.mcap`` with rosbags.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from stack import msgs
from stack.bus import Bus, BusConfig, graph
from stack.record import RecorderConfig, RerunLogger, _diag_plot_path

REPO = Path(__file__).resolve().parents[2]
T0 = 50 * 10**9  # sim time of the first message


def _msg(typename: str, **fields: Any) -> Any:
    return msgs.msg_class(typename)(**fields)


def _detections(stamp: int) -> Any:
    mask = msgs.to_image(np.full((20, 30), 255, np.uint8), stamp, "camera_optical", "mono8")
    det = _msg(
        "curbside_msgs/msg/ObjectDetection",
        id=1,
        label="red door",
        score=0.9,
        x_min=10,
        y_min=20,
        x_max=40,
        y_max=40,
        mask=mask,
        embedding=np.zeros(0, np.float32),
    )
    return _msg(
        "curbside_msgs/msg/ObjectDetectionArray",
        header=msgs.header(stamp, "camera_optical"),
        detections=[det],
        vocabulary=["red door"],
    )


def _agents(stamp: int) -> Any:
    P, V = msgs.Point, msgs.Vector3
    agent = _msg(
        "curbside_msgs/msg/TrackedAgent",
        id=3,
        position=P(x=2.0, y=1.0, z=0.0),
        velocity=V(x=0.5, y=0.0, z=0.0),
        radius=0.3,
        prediction_dt=0.5,
        prediction=[P(x=2.25, y=1.0, z=0.0), P(x=2.5, y=1.0, z=0.0)],
    )
    return _msg(
        "curbside_msgs/msg/TrackedAgentArray", header=msgs.header(stamp, "map"), agents=[agent]
    )


def synthetic(stamp: int, i: int) -> dict[str, Any]:
    """One message of each topic the test drives, at sim time ``stamp``."""
    rng = np.random.default_rng(i)
    xyz = rng.normal(size=(2000, 3)).astype(np.float32)
    pts = msgs.points_array(xyz)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    k = np.array([50.0, 0, 32, 0, 50.0, 24, 0, 0, 1])
    info = _msg(
        "sensor_msgs/msg/CameraInfo",
        header=msgs.header(stamp, "camera_optical"),
        height=48,
        width=64,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=k,
        r=np.eye(3).ravel(),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=_msg(
            "sensor_msgs/msg/RegionOfInterest",
            x_offset=0,
            y_offset=0,
            height=0,
            width=0,
            do_rectify=False,
        ),
    )
    q = np.array([0.0, 0.0, 0.0, 1.0])
    layers = {"cost": rng.random((20, 30)), "elevation": rng.normal(size=(20, 30))}
    obj = _msg(
        "curbside_msgs/msg/SemanticObject",
        id=1,
        label="red door",
        score=0.8,
        position=msgs.Point(x=5.0, y=2.0, z=1.0),
        extent=msgs.Vector3(x=1.0, y=0.2, z=2.0),
        embedding=np.zeros(0, np.float32),
        n_observations=4,
        n_views=6,
        last_seen=msgs.ns_to_stamp(stamp),
    )
    KV = msgs.msg_class("diagnostic_msgs/msg/KeyValue")
    status = _msg(
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=0,
        name="planner",
        message="",
        hardware_id="",
        values=[
            KV(key="/odom rate_hz", value="199.5"),
            KV(key="mpc min_curb_distance_m", value="0.42"),
            KV(key="mpc solve_ms", value="12.5"),
            KV(key="plan", value="ok"),
        ],
    )
    goal = _msg(
        "curbside_msgs/msg/GoalStatus",
        header=msgs.header(stamp, "map"),
        goal_id=1,
        text="go to the red door",
        status=1,
        reason="",
        target_label="red door",
        target_pose=msgs.Pose(position=msgs.Point(x=5.0, y=2.0, z=0.0), orientation=msgs._quat(q)),
        progress=min(1.0, i / 30),
        distance_remaining_m=5.0 - i * 0.1,
    )
    return {
        "/lidar/points": msgs.to_pointcloud2(pts, stamp, "lidar"),
        "/imu/data": msgs.to_imu(stamp, "imu", np.array([0, 0, 9.8]), np.zeros(3)),
        "/camera/image_raw": msgs.to_image(img, stamp, "camera_optical", "rgb8"),
        "/camera/camera_info": info,
        "/tf_static": msgs.to_tf(
            [
                ("base_link", "lidar", np.array([0.1, 0, 0.5]), q),
                ("base_link", "camera_optical", np.array([0.2, 0, 0.4]), q),
            ],
            stamp,
        ),
        "/odom": msgs.to_odometry(stamp, "map", "base_link", np.array([0.1 * i, 0, 0]), q),
        "/sim/ground_truth/odom": msgs.to_odometry(
            stamp, "map", "base_link", np.array([0.1 * i, 0.01, 0]), q
        ),
        "/sim/agents": _agents(stamp),
        "/slam/cloud_registered": msgs.to_pointcloud2(pts, stamp, "map"),
        "/slam/map": msgs.to_pointcloud2(pts, stamp, "map"),
        "/perception/free_space": msgs.to_image(
            rng.integers(0, 255, (48, 64), dtype=np.uint8), stamp, "camera_optical", "mono8"
        ),
        "/perception/objects": _detections(stamp),
        "/map/traversability": msgs.to_grid_map(layers, 0.2, np.array([-3.0, -2.0]), stamp, "map"),
        "/map/costmap": msgs.to_occupancy_grid(
            layers["cost"], 0.2, np.array([-3.0, -2.0]), stamp, "map"
        ),
        "/map/objects": _msg(
            "curbside_msgs/msg/SemanticObjectArray",
            header=msgs.header(stamp, "map"),
            objects=[obj],
        ),
        "/map/agents": _agents(stamp),
        "/plan/global": msgs.to_path(stamp, "map", np.array([[0, 0, 0], [2, 1, 0], [5, 2, 0]])),
        "/plan/local": msgs.to_path(stamp, "map", np.array([[0, 0, 0], [0.5, 0.1, 0.1]])),
        "/goal/status": goal,
        "/diagnostics": _msg(
            "diagnostic_msgs/msg/DiagnosticArray",
            header=msgs.header(stamp, ""),
            status=[status],
        ),
        "/cmd_vel": msgs.from_dict(
            "geometry_msgs/msg/TwistStamped", {"twist": {"linear": {"x": 0.5 + 0.01 * i}}}
        ),
    }


# Entities that each topic above must produce.
EXPECTED = {
    "/world/robot/lidar/points": "Points3D:positions",
    "/world/robot/lidar": "Transform3D:translation",
    "/world/robot/camera": "Pinhole:image_from_camera",
    "/world/robot/camera/image": "Image:buffer",
    "/world/robot/camera/free_space": "SegmentationImage:buffer",
    "/world/robot/camera/objects/boxes": "Boxes2D:half_sizes",
    "/world/robot/camera/objects/masks": "SegmentationImage:buffer",
    "/world/robot": "Transform3D:translation",
    "/world/ground_truth/robot": "Transform3D:translation",
    "/world/ground_truth/agents": "Points3D:positions",
    "/world/ground_truth/agents/velocity": "Arrows3D:vectors",
    "/world/map/cloud_registered": "Points3D:positions",
    "/world/map/slam_map": "Points3D:positions",
    "/world/map/traversability/cost": "GridMap:data",
    "/world/map/traversability/elevation": "GridMap:data",
    "/world/map/costmap": "GridMap:data",
    "/world/map/objects": "Boxes3D:half_sizes",
    "/world/map/pedestrians": "Points3D:positions",
    "/world/map/pedestrians/velocity": "Arrows3D:vectors",
    "/world/map/pedestrians/prediction": "LineStrips3D:strips",
    "/world/map/plan/global": "LineStrips3D:strips",
    "/world/map/plan/local": "LineStrips3D:strips",
    "/goal/status": "TextLog:text",
    "/plots/planner/planner/mpc_min_curb_distance_m": "Scalars:scalars",
    "/plots/planner/planner/mpc_solve_ms": "Scalars:scalars",
    "/plots/rates/planner/odom": "Scalars:scalars",
    "/plots/motion/imu/accel_mps2": "Scalars:scalars",
    "/plots/motion/cmd_vel/linear_mps": "Scalars:scalars",
}
STATIC = {"/world/robot/lidar", "/world/robot/camera"}


def read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """Per entity: its components, row count, static flag and each timeline's [min, max]."""
    out: dict[str, dict[str, Any]] = defaultdict(
        lambda: {"components": set(), "rows": 0, "static": False, "times": {}}
    )
    for chunk in RrdReader(path).stream():
        e = out[chunk.entity_path]
        rb = chunk.to_record_batch()
        e["rows"] += chunk.num_rows
        e["static"] |= chunk.is_static
        e["components"] |= {n for n in rb.schema.names if ":" in n}
        for tl in chunk.timeline_names:
            col = rb.column(tl).cast(pa.int64()).to_numpy(zero_copy_only=False)
            lo, hi = e["times"].get(tl, (math.inf, -math.inf))
            e["times"][tl] = (min(lo, int(col.min())), max(hi, int(col.max())))
    return dict(out)


def _check_entities(ents: dict[str, dict[str, Any]]) -> None:
    for path, component in EXPECTED.items():
        assert path in ents, (path, sorted(ents))
        assert component in ents[path]["components"], (path, ents[path]["components"])
        assert ents[path]["rows"] > 0
        if path in STATIC:
            assert ents[path]["static"], path


def test_logger_core_every_topic_and_bad_input(tmp_path: Path) -> None:
    rrd = tmp_path / "core.rrd"
    rec = rr.RecordingStream("curbside_test", recording_id="core")
    rec.save(str(rrd))
    logger = RerunLogger(rec, RecorderConfig(map_max_points=500))
    for i in range(3):
        stamp = T0 + i * 100_000_000
        for topic, m in synthetic(stamp, i).items():
            assert logger.log(topic, m, time.time_ns()), topic
    bad = msgs.to_image(np.zeros((4, 4), np.uint8), T0, "camera_optical", "mono8")
    bad.height = 9  # inconsistent size: refused, the caller counts it
    with pytest.raises(ValueError):
        logger.log("/camera/image_raw", bad, time.time_ns())
    assert not logger.log("/no/such/topic", bad, time.time_ns())
    rec.flush()
    rec.disconnect()
    ents = read_rrd(rrd)
    _check_entities(ents)
    sim = ents["/world/robot/lidar/points"]["times"]["sim_time"]
    assert sim == (T0, T0 + 200_000_000)
    # the 2000-point map is strided to at most 500 points
    rows = [
        c.to_record_batch().column("Points3D:positions")[0]
        for c in RrdReader(rrd).stream()
        if c.entity_path == "/world/map/slam_map"
    ]
    assert 0 < len(rows[0]) <= 500


def test_diagnostics_plot_paths() -> None:
    assert _diag_plot_path("planner", "mpc min_curb_distance_m").startswith("plots/planner/")
    assert _diag_plot_path("slam", "/odom rate_hz").startswith("plots/rates/slam/")
    assert _diag_plot_path("slam", "timer x lag_ms_p50") is None  # no unit suffix at the end
    assert _diag_plot_path("slam", "/odom alive") is None


def _wait_for_node(bus: Bus, name: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(e.kind == "MS" and e.node == name for e in graph(bus, timeout_s=0.5)):
            time.sleep(0.5)  # the rest of its subscribers
            return
        time.sleep(0.2)
    raise AssertionError(f"{name} did not come up")


@pytest.mark.integration
def test_recorder_process_rrd_and_mcap(router_endpoint: str, tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    out = tmp_path / "run"
    mcap = out / "raw.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stack.record",
            "-e",
            router_endpoint,
            "--out",
            str(out),
            "--mcap",
            str(mcap),
            "--log-level",
            "WARNING",
        ],
        cwd=REPO,
        stderr=subprocess.PIPE,
        text=True,
    )
    sent: dict[str, list[bytes]] = defaultdict(list)
    try:
        with Bus("driver", BusConfig(connect=[router_endpoint])) as bus:
            _wait_for_node(bus, "recorder", 30)
            pubs = {t: bus.publisher(t) for t in synthetic(T0, 0)}
            diag_sub = bus.subscriber("/diagnostics", depth=100)
            time.sleep(0.5)
            wall0 = time.time_ns()
            n = 25
            for i in range(n):
                stamp = T0 + i * 100_000_000
                for topic, m in synthetic(stamp, i).items():
                    payload = bytes(msgs.encode(m, msgs.topic(topic).type))
                    pubs[topic].publish_raw(payload)
                    sent[topic].append(payload)
                    time.sleep(0.002)  # a burst of express samples can overflow zenoh's tx queue
                if i == 10:  # malformed samples: counted, never fatal
                    pubs["/odom"].publish_raw(b"\x00\x01\x00\x00garbage")
                    pubs["/camera/image_raw"].publish_raw(b"\x00\x01\x00\x00" + b"\xff" * 40)
                time.sleep(0.05)
            wall1 = time.time_ns()
            time.sleep(2.2)
            recorder_diag = [
                {kv.key: kv.value for kv in s.values}
                for it in diag_sub.drain()
                for s in it.message.status
                if s.name == "recorder"
            ]
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err[-3000:]
    assert recorder_diag, "the recorder published no diagnostics"
    last = recorder_diag[-1]
    assert int(last["/odom malformed"]) >= 1

    def lost(topic: str) -> int:  # best-effort samples the transport lost, seen as seq gaps
        return int(last.get(f"{topic} lost_count", 0))

    ents = read_rrd(out / "run.rrd")
    _check_entities(ents)
    lidar = ents["/world/robot/lidar/points"]
    # every LiDAR frame that reached the recorder is logged; any loss is counted and reported
    first = (lidar["times"]["sim_time"][0] - T0) // 100_000_000  # frames it never saw begin
    assert 0 <= first <= 2
    assert lidar["rows"] == n - first - int(last["recorder lidar_dropped_count"])
    assert int(last["recorder lidar_dropped_count"]) == lost("/lidar/points") <= 2
    assert lidar["times"]["sim_time"][1] == T0 + (n - 1) * 100_000_000
    lo, hi = lidar["times"]["wall_time"]
    assert wall0 <= lo and hi <= wall1 + 2 * 10**9 and hi - lo > 10**9
    assert (out / "recorder.yaml").exists()

    # the raw MCAP holds the payloads bit for bit and in order, the malformed ones included
    with AnyReader([mcap]) as reader:
        got: dict[str, list[bytes]] = defaultdict(list)
        for conn, _t, raw in reader.messages():
            got[conn.topic].append(bytes(raw))
    extra = {"/odom": 1, "/camera/image_raw": 1}
    for topic, payloads in sent.items():
        index = {p: k for k, p in enumerate(payloads)}
        kept = [index[p] for p in got[topic] if p in index]
        assert kept == sorted(set(kept)), topic  # in order, no duplicates
        if topic == "/diagnostics":  # the recorder's own status shares the topic
            continue
        # a sample sent before the recorder's subscription reached the publisher is one it
        # never saw begin: no gap in the sequence counts it (at most the first two; the first
        # /perception/objects went so once, on a loaded machine)
        assert kept and kept[0] <= 2, (topic, kept[:3])
        assert len(kept) == n - kept[0] - lost(topic), (topic, len(kept), last)
        assert len(got[topic]) == len(kept) + extra.get(topic, 0), topic
