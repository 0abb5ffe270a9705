"""The recorder: every topic of the registry, logged to Rerun, and optionally raw to MCAP.

Consumes every topic in ``msgs.TOPICS`` (services excepted). Produces a Rerun recording (an
``.rrd`` file, a stream to a viewer with ``--viewer-url``, or a served web viewer with
``--serve``), an optional MCAP file of the raw CDR payloads exactly as they came off the wire
(``--mcap``; ROS 2 tools and ``curbside replay`` open it), and its own ``/diagnostics``.

Why: a run is only understood once it is seen. Entity paths follow the frame tree
(``world/map``, ``world/robot``, ``world/robot/lidar``, ``world/robot/camera``,
``world/ground_truth``); calibration (``/tf_static``, camera intrinsics) is logged static;
every message is placed on two timelines, ``sim_time`` (its header stamp) and ``wall_time``
(when it arrived). The layout is code (``stack.blueprint``).

Bad input never stops it: a message that fails to decode or to log is counted by topic and
kind and skipped. LiDAR frames lost on the way (gaps in the publishers' sequence numbers) and
frames dropped here are counted and published in ``/diagnostics``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import math
import re
import shutil
import threading
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from pydantic import Field

from stack import msgs
from stack.blueprint import blueprint
from stack.bus import BusConfig, Received, dds_type_name
from stack.config import Section
from stack.node import Input, Node, exit_process, node_main
from stack.paths import REPO_ROOT

__all__ = [
    "FRAME_PATHS",
    "McapSink",
    "Recorder",
    "RecorderConfig",
    "RerunLogger",
    "main",
    "view_main",
]

log = logging.getLogger(__name__)

NODE_NAME = "recorder"

#: REP-105 frames -> entity paths. ``world`` is the map frame; odom is drawn in it.
FRAME_PATHS: dict[str, str] = {
    "map": "world",
    "odom": "world",
    "world": "world",
    "base_link": "world/robot",
    "base_footprint": "world/robot",
    "lidar": "world/robot/lidar",
    "imu": "world/robot/imu",
    "camera_link": "world/robot/camera_link",
    "camera_optical": "world/robot/camera",
}
CAMERA = "world/robot/camera"
_EPOCH_STAMP_NS = 10**18  # stamps after 2001-09 are wall clock (a real robot or a bag)
_GOAL_STATUS = {
    0: "PENDING",
    1: "ACTIVE",
    2: "SUCCEEDED",
    3: "FAILED",
    4: "CANCELLED",
    5: "REFUSED",
}
_GOAL_LEVEL = {0: "DEBUG", 1: "INFO", 2: "INFO", 3: "ERROR", 4: "WARN", 5: "WARN"}
_DIAG_LEVEL = {0: "INFO", 1: "WARN", 2: "ERROR", 3: "WARN"}
_UNIT_SUFFIXES = ("_hz", "_ms", "_m", "_s", "_mps", "_radps", "_pct", "_mib", "_count")
_FREE_SPACE_COLORS = [(0, (0, 0, 0, 0)), (1, (40, 220, 90, 110))]


class RecorderConfig(Section):
    """What the recorder logs and how much of the heavy streams it keeps."""

    application_id: str = "curbside"
    map_max_points: int = Field(150_000, gt=0)  # /slam/map is strided down to this
    cloud_max_points: int = Field(200_000, gt=0)  # per LiDAR / registered cloud
    point_radius_m: float = Field(0.02, gt=0)
    log_imu: bool = True
    log_ground_truth_images: bool = True  # /sim/ground_truth/semantic and depth
    free_space_threshold: float = Field(0.5, ge=0, le=1)  # probability -> overlay
    grid_layers: list[str] = Field(default_factory=list)  # GridMap layers to draw; [] = all
    queue_per_topic: int = Field(20, gt=0)  # samples waiting to be logged, per topic


# ---------------------------------------------------------------------------------------------
# The core: one decoded message -> Rerun entities


def _xyz(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _xyzw(q: Any) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def _stamp_ns(message: Any) -> int:
    hdr = getattr(message, "header", None)
    if hdr is not None:
        return msgs.stamp_to_ns(hdr.stamp)
    if hasattr(message, "clock"):
        return msgs.stamp_to_ns(message.clock)
    transforms = getattr(message, "transforms", None)
    if transforms:
        return msgs.stamp_to_ns(transforms[0].header.stamp)
    return 0


def _frame_path(frame_id: str, default: str = "world") -> str:
    frame = frame_id.lstrip("/")
    return FRAME_PATHS.get(frame, default if not frame else f"world/frames/{frame}")


def _to_u8(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Scale a float layer to 0..254 for a colormap; NaN (unknown) becomes 255."""
    finite = np.isfinite(values)
    if not finite.any():
        return np.full(values.shape, 255, np.uint8)
    lo = float(np.min(values[finite])) if lo is None else lo
    hi = float(np.max(values[finite])) if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    scaled = np.clip((np.nan_to_num(values, nan=lo) - lo) / span, 0.0, 1.0) * 254.0
    out = scaled.astype(np.uint8)
    out[~finite] = 255
    return out


class RerunLogger:
    """Turns decoded registry messages into Rerun entities on one ``RecordingStream``.

    ``log(topic, message, receive_ns)`` sets both timelines and logs; it raises on a message
    it cannot interpret (the caller counts and skips). Not thread-safe: call it from one thread
    at a time (the recorder node serialises its handlers).
    """

    def __init__(self, rec: rr.RecordingStream, cfg: RecorderConfig | None = None) -> None:
        self.rec = rec
        self.cfg = cfg or RecorderConfig()
        self.sim_time_is_epoch: bool | None = None  # fixed by the first stamped message
        self.sim_range_ns: list[int] = []  # [first, last] sim stamp logged
        self._camera_info_key: tuple | None = None
        self._camera_size: tuple[int, int] | None = None  # (h, w)
        self._labels: dict[str, int] = {}
        self._estop: bool | None = None
        self._handlers: dict[str, Callable[[Any], None]] = {
            "/lidar/points": self._lidar,
            "/imu/data": self._imu,
            "/camera/image_raw": self._image,
            "/camera/camera_info": self._camera_info,
            "/camera/depth/image_raw": self._depth,
            "/tf_static": self._tf_static,
            "/tf": self._tf,
            "/clock": lambda m: None,  # the sim_time timeline already carries it
            "/cmd_vel": self._cmd_vel,
            "/safety/estop": self._estop_msg,
            "/sim/ground_truth/odom": self._gt_odom,
            "/sim/ground_truth/semantic": self._gt_semantic,
            "/sim/ground_truth/depth": self._gt_depth,
            "/sim/agents": lambda m: self._agents(m, "world/ground_truth/agents"),
            "/sim/events": self._sim_event,
            "/odom": self._odom,
            "/slam/cloud_registered": self._cloud_registered,
            "/slam/map": self._slam_map,
            "/perception/free_space": self._free_space,
            "/perception/objects": self._detections,
            "/map/traversability": self._grid_map,
            "/map/costmap": self._costmap,
            "/map/objects": self._objects,
            "/map/agents": lambda m: self._agents(m, "world/map/pedestrians"),
            "/plan/global": lambda m: self._path(m, "world/map/plan/global", (80, 160, 255)),
            "/plan/local": lambda m: self._path(m, "world/map/plan/local", (255, 140, 0)),
            "/goal/status": self._goal_status,
            "/diagnostics": self._diagnostics,
        }
        self._log_static_context()

    @property
    def topics(self) -> list[str]:
        return list(self._handlers)

    def _log_static_context(self) -> None:
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log(
            f"{CAMERA}/free_space",
            rr.AnnotationContext(
                [
                    rr.AnnotationInfo(id=i, label=n, color=c)
                    for (i, c), n in zip(_FREE_SPACE_COLORS, ("other", "free space"), strict=True)
                ]
            ),
            static=True,
        )

    # -- time ---------------------------------------------------------------------------------
    def set_time(self, stamp_ns: int, receive_ns: int) -> None:
        """Both timelines for the next entities; a zero stamp leaves sim_time unset."""
        self.rec.reset_time()
        self.rec.set_time("wall_time", timestamp=np.datetime64(int(receive_ns), "ns"))
        if stamp_ns <= 0:
            return
        if self.sim_time_is_epoch is None:
            self.sim_time_is_epoch = stamp_ns >= _EPOCH_STAMP_NS
        if self.sim_time_is_epoch:
            self.rec.set_time("sim_time", timestamp=np.datetime64(int(stamp_ns), "ns"))
        else:
            self.rec.set_time("sim_time", duration=np.timedelta64(int(stamp_ns), "ns"))
        if not self.sim_range_ns:
            self.sim_range_ns = [stamp_ns, stamp_ns]
        else:
            self.sim_range_ns[0] = min(self.sim_range_ns[0], stamp_ns)
            self.sim_range_ns[1] = max(self.sim_range_ns[1], stamp_ns)

    def log(self, topic: str, message: Any, receive_ns: int) -> bool:
        """Log one message; False when the topic has no handler. Raises on a bad message."""
        handler = self._handlers.get(topic)
        if handler is None:
            return False
        self.set_time(_stamp_ns(message), receive_ns)
        handler(message)
        return True

    # -- sensors ------------------------------------------------------------------------------
    def _points(self, path: str, message: Any, max_points: int, color: Any = None) -> None:
        pts = msgs.from_pointcloud2(message)
        stride = max(1, math.ceil(len(pts) / max_points))
        if pts.dtype == msgs.POINT_DTYPE and pts.flags.c_contiguous:
            xyz = pts.view(np.float32).reshape(-1, 5)[::stride, :3]  # a strided view, no copy
        else:
            flat = pts[::stride]
            xyz = np.stack([flat["x"], flat["y"], flat["z"]], axis=1)
        self.rec.log(path, rr.Points3D(xyz, radii=self.cfg.point_radius_m, colors=color))

    def _lidar(self, m: Any) -> None:
        self._points(
            f"{_frame_path(m.header.frame_id, 'world/robot/lidar')}/points",
            m,
            self.cfg.cloud_max_points,
        )

    def _imu(self, m: Any) -> None:
        if not self.cfg.log_imu:
            return
        a, g = m.linear_acceleration, m.angular_velocity
        self.rec.log("plots/motion/imu/accel_mps2", rr.Scalars([a.x, a.y, a.z]))
        self.rec.log("plots/motion/imu/gyro_radps", rr.Scalars([g.x, g.y, g.z]))

    def _image(self, m: Any) -> None:
        arr = msgs.from_image(m)
        self._camera_size = arr.shape[:2]
        if m.encoding == "bgr8":
            self.rec.log(f"{CAMERA}/image", rr.Image(arr, color_model="BGR"))
        else:
            self.rec.log(f"{CAMERA}/image", rr.Image(arr))

    def _camera_info(self, m: Any) -> None:
        k = np.asarray(m.k, float).reshape(3, 3)
        key = (int(m.width), int(m.height), *k.ravel().tolist())
        if key == self._camera_info_key:
            return
        if not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"camera matrix is not usable: {k.ravel().tolist()}")
        self._camera_info_key = key
        self.rec.log(
            CAMERA,
            rr.Pinhole(
                image_from_camera=k,
                resolution=[int(m.width), int(m.height)],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=1.0,
            ),
            static=True,
        )

    def _transforms(self, m: Any, static: bool) -> None:
        for parent, child, t, q, _stamp in msgs.from_tf(m):
            path = _frame_path(child)
            if path in ("world", "world/robot") and not static:
                continue  # the robot's pose comes from /odom
            if path == "world":
                continue
            parent_path = _frame_path(parent)
            if not path.startswith(parent_path + "/") and path.startswith("world/frames/"):
                path = f"{parent_path}/{child.lstrip('/')}"
            self.rec.log(
                path,
                rr.Transform3D(translation=t, quaternion=rr.Quaternion(xyzw=q)),
                static=static,
            )

    def _tf_static(self, m: Any) -> None:
        self._transforms(m, static=True)

    def _tf(self, m: Any) -> None:
        self._transforms(m, static=False)

    def _cmd_vel(self, m: Any) -> None:
        self.rec.log("plots/motion/cmd_vel/linear_mps", rr.Scalars(float(m.twist.linear.x)))
        self.rec.log("plots/motion/cmd_vel/angular_radps", rr.Scalars(float(m.twist.angular.z)))

    def _estop_msg(self, m: Any) -> None:
        on = bool(m.data)
        if on != self._estop:
            self._estop = on
            self.rec.log("log/safety", rr.TextLog(f"e-stop {'ON' if on else 'off'}", level="WARN"))

    # -- ground truth ------------------------------------------------------------------------
    def _gt_odom(self, m: Any) -> None:
        p = _xyz(m.pose.pose.position)
        self.rec.log(
            "world/ground_truth/robot",
            rr.Transform3D(
                translation=p, quaternion=rr.Quaternion(xyzw=_xyzw(m.pose.pose.orientation))
            ),
        )
        self.rec.log(
            "world/ground_truth/trajectory", rr.Points3D([p], radii=0.04, colors=(255, 255, 255))
        )

    def _gt_semantic(self, m: Any) -> None:
        if self.cfg.log_ground_truth_images:
            self.rec.log(f"{CAMERA}/gt_semantic", rr.SegmentationImage(msgs.from_image(m)))

    def _depth(self, m: Any) -> None:
        self.rec.log(f"{CAMERA}/depth", rr.DepthImage(msgs.from_depth_image(m), meter=1.0))

    def _gt_depth(self, m: Any) -> None:
        if not self.cfg.log_ground_truth_images:
            return
        arr = msgs.from_image(m)
        meter = 1.0 if arr.dtype == np.float32 else 1000.0
        self.rec.log(f"{CAMERA}/gt_depth", rr.DepthImage(arr, meter=meter))

    def _agents(self, m: Any, path: str) -> None:
        n = len(m.agents)
        pos = np.array([_xyz(a.position) for a in m.agents], np.float32).reshape(n, 3)
        vel = np.array([_xyz(a.velocity) for a in m.agents], np.float32).reshape(n, 3)
        radii = np.array([float(a.radius) or 0.3 for a in m.agents], np.float32)
        ids = [int(a.id) for a in m.agents]
        self.rec.log(
            path,
            rr.Points3D(
                pos, radii=radii, class_ids=ids, labels=[f"#{i}" for i in ids], show_labels=False
            ),
        )
        self.rec.log(f"{path}/velocity", rr.Arrows3D(origins=pos, vectors=vel))
        strips = [[_xyz(p) for p in a.prediction] for a in m.agents if len(a.prediction)]
        self.rec.log(f"{path}/prediction", rr.LineStrips3D(strips, radii=0.02))

    def _sim_event(self, m: Any) -> None:
        text = f"{m.kind}: {m.detail} (count {int(m.count)})"
        self.rec.log("log/sim_events", rr.TextLog(text, level="WARN"))
        self.rec.log(
            "world/ground_truth/events",
            rr.Points3D([_xyz(m.position)], radii=0.15, colors=(255, 0, 0), labels=[m.kind]),
        )

    # -- slam ---------------------------------------------------------------------------------
    def _odom(self, m: Any) -> None:
        pose = m.pose.pose
        self.rec.log(
            "world/robot",
            rr.Transform3D(
                translation=_xyz(pose.position),
                quaternion=rr.Quaternion(xyzw=_xyzw(pose.orientation)),
            ),
        )
        v = m.twist.twist.linear
        self.rec.log("plots/motion/odom/speed_mps", rr.Scalars(math.hypot(v.x, v.y)))

    def _cloud_registered(self, m: Any) -> None:
        self._points("world/map/cloud_registered", m, self.cfg.cloud_max_points, (255, 200, 0))

    def _slam_map(self, m: Any) -> None:
        self._points("world/map/slam_map", m, self.cfg.map_max_points, (150, 150, 150))

    # -- perception ---------------------------------------------------------------------------
    def _free_space(self, m: Any) -> None:
        arr = msgs.from_image(m)
        if arr.ndim != 2:
            raise ValueError(f"free space must be one channel, got shape {arr.shape}")
        thr = self.cfg.free_space_threshold
        level = (
            thr * 255 if arr.dtype == np.uint8 else (thr * 65535 if arr.dtype == np.uint16 else thr)
        )
        self.rec.log(
            f"{CAMERA}/free_space",
            rr.SegmentationImage((arr >= level).astype(np.uint8), opacity=0.45, draw_order=2.0),
        )

    def _label_id(self, label: str) -> int:
        i = self._labels.get(label)
        if i is None:
            i = self._labels[label] = len(self._labels) + 1
            self.rec.log(
                f"{CAMERA}/objects",
                rr.AnnotationContext(
                    [rr.AnnotationInfo(id=v, label=k) for k, v in self._labels.items()]
                ),
                static=True,
            )
        return i

    def _detections(self, m: Any) -> None:
        boxes, labels, ids = [], [], []
        for d in m.detections:
            boxes.append([d.x_min, d.y_min, d.x_max, d.y_max])
            labels.append(f"{d.label} {d.score:.2f}")
            ids.append(self._label_id(d.label))
        self.rec.log(
            f"{CAMERA}/objects/boxes",
            rr.Boxes2D(
                array=np.array(boxes, np.float32).reshape(-1, 4),
                array_format=rr.Box2DFormat.XYXY,
                labels=labels,
                class_ids=ids,
            ),
        )
        size = self._camera_size or (
            max([int(d.y_max) for d in m.detections], default=0),
            max([int(d.x_max) for d in m.detections], default=0),
        )
        mask = np.zeros(size, np.uint16)
        for d, cid in zip(m.detections, ids, strict=True):
            if not d.mask.height or not d.mask.width:
                continue
            crop = msgs.from_image(d.mask)
            y0, x0 = int(d.y_min), int(d.x_min)
            y1, x1 = min(y0 + crop.shape[0], size[0]), min(x0 + crop.shape[1], size[1])
            if y1 <= y0 or x1 <= x0 or y0 < 0 or x0 < 0:
                continue
            region = mask[y0:y1, x0:x1]
            region[crop[: y1 - y0, : x1 - x0] > 0] = cid
        self.rec.log(
            f"{CAMERA}/objects/masks", rr.SegmentationImage(mask, opacity=0.5, draw_order=3.0)
        )

    # -- mapper -------------------------------------------------------------------------------
    def _grid(
        self, path: str, cells: np.ndarray, res: float, origin: np.ndarray, colormap: Any
    ) -> None:
        h, w = cells.shape
        self.rec.log(
            path,
            rr.GridMap(
                data=np.ascontiguousarray(cells).tobytes(),
                format=rr.components.ImageFormat(
                    width=w, height=h, color_model="L", channel_datatype="U8"
                ),
                cell_size=float(res),
                translation=[float(origin[0]), float(origin[1]), 0.0],
                colormap=colormap,
                opacity=0.7,
            ),
        )

    def _grid_map(self, m: Any) -> None:
        layers, res, origin = msgs.from_grid_map(m)
        wanted = self.cfg.grid_layers or list(layers)
        for name in wanted:
            if name not in layers:
                continue
            values = layers[name]
            unit = (0.0, 1.0) if np.nanmax(np.abs(values), initial=0.0) <= 1.0 else (None, None)
            self._grid(
                f"world/map/traversability/{_part(name)}",
                _to_u8(values, *unit),
                res,
                origin,
                rr.components.Colormap.Turbo,
            )

    def _costmap(self, m: Any) -> None:
        h, w = int(m.info.height), int(m.info.width)
        raw = np.asarray(m.data, np.int8)
        if raw.size != h * w:
            raise ValueError(f"OccupancyGrid has {raw.size} cells, expected {h}x{w}")
        o = m.info.origin.position
        self._grid(
            "world/map/costmap",
            raw.view(np.uint8).reshape(h, w),
            m.info.resolution,
            np.array([o.x, o.y]),
            rr.components.Colormap.RvizCostmap,
        )

    def _objects(self, m: Any) -> None:
        objs = m.objects
        centers = np.array([_xyz(o.position) for o in objs], np.float32).reshape(-1, 3)
        half = np.array([_xyz(o.extent) for o in objs], np.float32).reshape(-1, 3) / 2
        self.rec.log(
            "world/map/objects",
            rr.Boxes3D(
                centers=centers,
                half_sizes=half,
                labels=[f"{o.label} ({o.score:.2f})" for o in objs],
                class_ids=[self._label_id(o.label) for o in objs],
            ),
        )

    # -- planner ------------------------------------------------------------------------------
    def _path(self, m: Any, path: str, color: tuple[int, int, int]) -> None:
        pts = [_xyz(p.pose.position) for p in m.poses]
        self.rec.log(path, rr.LineStrips3D([pts] if pts else [], radii=0.05, colors=color))

    def _goal_status(self, m: Any) -> None:
        status = _GOAL_STATUS.get(int(m.status), str(m.status))
        text = f"goal {m.goal_id} '{m.text}': {status}"
        if m.target_label:
            text += f" -> {m.target_label}"
        if m.reason:
            text += f" ({m.reason})"
        if math.isfinite(m.distance_remaining_m):
            text += f", {m.distance_remaining_m:.1f} m to go"
        self.rec.log("goal/status", rr.TextLog(text, level=_GOAL_LEVEL.get(int(m.status), "INFO")))
        self.rec.log("plots/planner/goal/progress", rr.Scalars(float(m.progress)))

    def _diagnostics(self, m: Any) -> None:
        for st in m.status:
            node = "/".join(_part(p) for p in (st.name or "unnamed").strip("/").split("/"))
            if int(st.level) != 0 and st.message:
                self.rec.log(
                    f"log/diagnostics/{node}",
                    rr.TextLog(st.message, level=_DIAG_LEVEL.get(int(st.level), "WARN")),
                )
            for kv in st.values:
                path = _diag_plot_path(node, kv.key)
                if path is None:
                    continue
                try:
                    value = float(kv.value)
                except ValueError:
                    continue
                if math.isfinite(value):
                    self.rec.log(path, rr.Scalars(value))


def _part(text: str) -> str:
    """A readable entity path part: runs of anything but [A-Za-z0-9_.-] become '_'."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", text).strip("_") or "_"


def _diag_plot_path(node: str, key: str) -> str | None:
    """Where a numeric diagnostics value is plotted, or None when it is not a plotted unit."""
    if not key.endswith(_UNIT_SUFFIXES):
        return None
    if key.endswith(" rate_hz"):
        topic = "/".join(_part(p) for p in key[: -len(" rate_hz")].strip("/").split("/"))
        return f"plots/rates/{node}/{topic}"
    part = _part(key)
    if key.startswith(("mpc", "plan", "safety")) or "curb" in key or "solve" in key:
        return f"plots/planner/{node}/{part}"
    if key.startswith("timer ") or "latency" in key or "lag" in key:
        return f"plots/latency/{node}/{part}"
    return f"plots/diagnostics/{node}/{part}"


# ---------------------------------------------------------------------------------------------
# Raw MCAP


class McapSink:
    """Raw CDR payloads to MCAP through rosbags' rosbag2 writer (ros2msg schemas, cdr encoding).

    ``path`` ending in ``.mcap`` gives that single file (the rosbag2 metadata is embedded in it,
    so ``ros2 bag info/play`` and the MCAP tools open it); any other path gives a rosbag2
    directory with storage ``mcap``. Thread-safe.
    """

    def __init__(self, path: Path, topics: list[msgs.TopicSpec]) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        self.single_file = self.path.suffix == ".mcap"
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already; not overwriting")
        self._dir = (
            self.path.with_name(self.path.name + ".partial") if self.single_file else self.path
        )
        if self._dir.exists():
            shutil.rmtree(self._dir)
        self._dir.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self._dir, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._lock = threading.Lock()
        self._conns = {}
        for spec in topics:
            self._conns[spec.name] = self._writer.add_connection(
                spec.name,
                spec.type,
                typestore=msgs.TYPESTORE,
                offered_qos_profiles=[_rosbag_qos(spec.qos)],
            )
        self.count = 0
        self.bytes = 0
        self._closed = False

    def write(self, topic: str, payload: bytes | memoryview, log_time_ns: int) -> None:
        conn = self._conns[topic]
        with self._lock:
            if self._closed:
                return
            self._writer.write(conn, log_time_ns, payload)
            self.count += 1
            self.bytes += len(payload)

    def close(self) -> Path:
        """Finish the file (index, summary, metadata); returns where it is."""
        with self._lock:
            if self._closed:
                return self.path
            self._closed = True
            self._writer.close()
        if self.single_file:
            inner = self._dir / f"{self._dir.name}.mcap"
            inner.replace(self.path)
            shutil.rmtree(self._dir, ignore_errors=True)
        return self.path


def _rosbag_qos(qos: msgs.QoS) -> Any:
    from rosbags.rosbag2.metadata import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST,
        qos.depth,
        QosReliability.RELIABLE
        if qos.reliability is msgs.Reliability.RELIABLE
        else QosReliability.BEST_EFFORT,
        QosDurability.TRANSIENT_LOCAL
        if qos.durability is msgs.Durability.TRANSIENT_LOCAL
        else QosDurability.VOLATILE,
        zero,
        zero,
        QosLiveliness.AUTOMATIC,
        zero,
        False,
    )


# ---------------------------------------------------------------------------------------------
# The process


class _SeqTracker:
    """Frames lost between a publisher and us: gaps in its attachment sequence numbers."""

    def __init__(self) -> None:
        self.last: dict[bytes, int] = {}
        self.lost = 0

    def note(self, gid: bytes, seq: int) -> None:
        prev = self.last.get(gid)
        if prev is not None and seq > prev + 1:
            self.lost += seq - prev - 1
        if prev is None or seq > prev:
            self.last[gid] = seq


class Recorder(Node):
    """Subscribes to every registry topic and records it; see the module docstring."""

    def __init__(
        self,
        cfg: RecorderConfig,
        bus_cfg: BusConfig | None = None,
        rrd: Path | None = None,
        viewer_url: str | None = None,
        serve: bool = False,
        web_port: int | None = None,
        grpc_port: int = 9876,
        mcap: Path | None = None,
        use_sim_time: bool = False,
    ) -> None:
        super().__init__(NODE_NAME, bus_cfg, use_sim_time=use_sim_time)
        self.cfg = cfg
        self.rrd = rrd
        self.rec = rr.RecordingStream(cfg.application_id, make_default=False)
        sinks: list[Any] = []
        if rrd is not None:
            rrd.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(rrd)))
        if viewer_url:
            sinks.append(rr.GrpcSink(viewer_url))
        self.serve_uri: str | None = None
        if serve:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port)
            sinks.append(server)
            self.serve_uri = server.uri
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        if serve and self.serve_uri:
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.serve_uri)
            self.log.info("web viewer on port %s, data at %s", web_port or 9090, self.serve_uri)
        self.logger = RerunLogger(self.rec, cfg)
        specs = [s for s in msgs.TOPICS.values() if not s.service]
        self.mcap = McapSink(mcap, specs) if mcap is not None else None
        self.logged: dict[str, int] = {}
        self.log_errors: dict[str, int] = {}
        self.seq: dict[str, _SeqTracker] = {}
        self.raw_wrong_type = 0
        self._raw_subs: list[Any] = []
        self.pending: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self._queue: collections.deque[tuple[str, Received]] = collections.deque()
        self._qcond = threading.Condition()
        self._log_lock = threading.Lock()
        self._log_stop = False
        self._log_thread = threading.Thread(target=self._log_loop, name="rerun-log", daemon=True)
        self._log_thread.start()
        self._started_ns = time.time_ns()
        for spec in specs:
            self._subscribe(spec)
            if self.mcap is not None:
                self._subscribe_raw(spec)
        self.every(1.0, self._update_status, name="status")

    # -- decoded path (Rerun) -----------------------------------------------------------------
    def _subscribe(self, spec: msgs.TopicSpec) -> None:
        """Zenoh's thread only notes and queues a sample; the log thread does the Rerun work."""
        max_age_s = 5.0 * spec.period_s if spec.period_s else 2.0
        inp = Input(spec, max_age_s=max_age_s)
        tracker = self.seq[spec.name] = _SeqTracker()
        topic = spec.name
        limit = max(spec.qos.depth, self.cfg.queue_per_topic)
        self.pending[topic] = 0
        self.dropped[topic] = 0

        def on_sample(item: Received) -> None:
            tracker.note(item.gid, item.seq)
            inp.note(self.now_ns(), item.message)
            with self._qcond:
                if self.pending[topic] >= limit:
                    self.dropped[topic] += 1  # the log thread is behind: counted, never blocks
                    return
                self.pending[topic] += 1
                self._queue.append((topic, item))
                self._qcond.notify()

        inp.sub = self.bus.subscriber(spec, on_sample)
        self.inputs[topic] = inp

    def _log_loop(self) -> None:
        while True:
            with self._qcond:
                self._qcond.wait_for(lambda: self._queue or self._log_stop, timeout=0.5)
                if not self._queue:
                    if self._log_stop:
                        return
                    continue
                topic, item = self._queue.popleft()
                self.pending[topic] -= 1
            with self._log_lock:
                self._log_one(topic, item)

    def _log_one(self, topic: str, item: Received) -> None:
        try:
            self.logger.log(topic, item.message, item.receive_ns)
            self.logged[topic] = self.logged.get(topic, 0) + 1
        except Exception as exc:
            self.inputs[topic].invalid += 1
            kind = f"{topic}:{type(exc).__name__}"
            n = self.log_errors[kind] = self.log_errors.get(kind, 0) + 1
            if n == 1:
                self.log.warning("cannot log a %s message (%s); counting", topic, exc)

    # -- raw path (MCAP) ----------------------------------------------------------------------
    def _subscribe_raw(self, spec: msgs.TopicSpec) -> None:
        assert self.mcap is not None
        want = f"{dds_type_name(spec.type)}/{msgs.ros_type_hash(spec.type)}"
        key = f"{self.bus.domain_id}/{spec.name.strip('/')}/*/*"
        sink, topic = self.mcap, spec.name

        def on_raw(sample: Any) -> None:
            k = str(sample.key_expr)
            if not k.endswith(want) or k.count("/") != key.count("/"):
                if "::dds_::" in k.rsplit("/", 2)[-2]:
                    self.raw_wrong_type += 1
                return
            try:
                sink.write(topic, sample.payload.to_bytes(), time.time_ns())
            except Exception as exc:  # never let a callback kill Zenoh's thread
                self.log.warning("mcap write failed on %s: %s", topic, exc)

        self._raw_subs.append(self.bus.session.declare_subscriber(key, on_raw))

    # -- status -------------------------------------------------------------------------------
    def lidar_lost(self) -> int:
        """LiDAR frames lost in transport plus those dropped here."""
        return self.lost("/lidar/points") + self.dropped["/lidar/points"]

    def lost(self, topic: str) -> int:
        """Sequence gaps on ``topic``, less the samples that arrived but did not decode."""
        sub = self.inputs[topic].sub
        undecodable = sub.counters.malformed.get("undecodable", 0) if sub else 0
        return max(0, self.seq[topic].lost - undecodable)

    def _update_status(self) -> None:
        self.status["recorder lidar_dropped_count"] = self.lidar_lost()
        self.status["recorder logged_count"] = sum(self.logged.values())
        self.status["recorder log_errors_count"] = sum(self.log_errors.values())
        self.status["recorder queue_count"] = len(self._queue)
        for topic in self.seq:
            if lost := self.lost(topic):
                self.status[f"{topic} lost_count"] = lost
            if self.dropped.get(topic):
                self.status[f"{topic} recorder_dropped_count"] = self.dropped[topic]
        if self.mcap is not None:
            self.status["recorder mcap_messages_count"] = self.mcap.count
            self.status["recorder mcap_mib"] = f"{self.mcap.bytes / 2**20:.1f}"
            self.status["recorder mcap_wrong_type_count"] = self.raw_wrong_type

    def summary(self) -> dict[str, Any]:
        return {
            "logged": dict(self.logged),
            "log_errors": dict(self.log_errors),
            "lidar_dropped": self.lidar_lost(),
            "malformed": {
                t: i.sub.counters.malformed_total
                for t, i in self.inputs.items()
                if i.sub and i.sub.counters.malformed_total
            },
            "mcap_messages": self.mcap.count if self.mcap else None,
        }

    def on_close(self) -> None:
        for s in self._raw_subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with self._qcond:
            self._log_stop = True
            self._qcond.notify_all()
        self._log_thread.join(timeout=30)  # logs what is still queued
        with self._log_lock:
            self._update_status()
            summary = self.summary()
            try:
                self.rec.flush(timeout_sec=10.0)
            except Exception as exc:  # e.g. a viewer that never answered; the file is written
                self.log.warning("rerun flush: %s", exc)
            with contextlib.suppress(Exception):
                self.rec.disconnect()
        if self.mcap is not None:
            self.log.info("mcap: %d messages -> %s", self.mcap.count, self.mcap.close())
        self.log.info(
            "recorded %d messages (%d log errors, %d LiDAR frames dropped)%s",
            sum(summary["logged"].values()),
            sum(summary["log_errors"].values()),
            summary["lidar_dropped"],
            f" -> {self.rrd}" if self.rrd else "",
        )


# ---------------------------------------------------------------------------------------------
# main and the CLI


def _add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recording")
    g.add_argument(
        "--rrd",
        type=Path,
        default=None,
        help="Rerun file (default: <out>/run.rrd, else runs/<stamp>/run.rrd)",
    )
    g.add_argument("--no-rrd", action="store_true", help="do not write an .rrd file")
    g.add_argument(
        "--viewer-url",
        default=None,
        help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    g.add_argument("--serve", action="store_true", help="serve the web viewer")
    g.add_argument("--web-port", type=int, default=None, help="web viewer HTTP port")
    g.add_argument("--grpc-port", type=int, default=9876, help="gRPC port the web viewer reads")
    g.add_argument(
        "--mcap",
        type=Path,
        default=None,
        help="also write the raw topics: FILE.mcap, or a rosbag2 directory",
    )


def _rrd_path(args: argparse.Namespace) -> Path | None:
    if args.no_rrd:
        return None
    if args.rrd is not None:
        return args.rrd
    if args.out is not None:
        return args.out / "run.rrd"
    return REPO_ROOT / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S") / "run.rrd"


def _build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Recorder:
    assert isinstance(cfg, RecorderConfig)
    return Recorder(
        cfg,
        bus_cfg,
        rrd=_rrd_path(args),
        viewer_url=args.viewer_url,
        serve=args.serve,
        web_port=args.web_port,
        grpc_port=args.grpc_port,
        mcap=args.mcap,
        use_sim_time=args.use_sim_time,
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m stack.record [--rrd F] [--mcap F] [--viewer-url U] [--serve] [bus flags]``."""
    return node_main(NODE_NAME, RecorderConfig, _build, argv, __doc__, _add_arguments)


def view_main(argv: list[str] | None = None) -> int:
    """``curbside view RUN.rrd [--web]``: open a recording in the Rerun viewer."""
    p = argparse.ArgumentParser(prog="curbside view", description=view_main.__doc__)
    p.add_argument("rrd", help="a .rrd file, e.g. runs/<stamp>/run.rrd")
    p.add_argument("--web", action="store_true", help="serve the web viewer instead")
    args = p.parse_args(argv)
    import subprocess
    import sys

    path = Path(args.rrd)
    if not path.exists():
        print(f"curbside view: {path}: no such file", file=sys.stderr)
        return 2
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe) if exe.exists() else "rerun", str(path)]
    if args.web:
        cmd.append("--web-viewer")
    return subprocess.call(cmd)


if __name__ == "__main__":
    exit_process(main())
