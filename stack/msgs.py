"""Message types, the topic registry, and numpy <-> message converters.

All types live in one rosbags typestore (ROS 2 Jazzy) extended at import with the
``curbside_msgs`` and ``grid_map_msgs`` definitions in ``stack/msg/``. The registry ``TOPICS`` is
the only place topic names, types, rates and QoS are written; nodes refer to entries of it.

Converters avoid copies: an outgoing PointCloud2 or Image carries a byte view of the caller's
array (serialisation is the one copy), and an incoming one is decoded as a view of the payload.
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

__all__ = [
    "TOPICS",
    "QoS",
    "TopicSpec",
    "decode",
    "encode",
    "msg_class",
    "ros_type_hash",
    "topic",
]

MSG_DIR = Path(__file__).parent / "msg"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_EMPTY_U8 = np.zeros(0, np.uint8)
_U8 = _EMPTY_U8.dtype


def _parse_srv(text: str, name: str) -> dict[str, Any]:
    """Register a .srv as ROS 2 does: ``_Request``, ``_Response``, ``_Event`` and the service."""
    request, response = text.split("\n---\n", 1)
    pkg, _, srv = name.split("/")
    base = f"{pkg}/srv/{srv}"
    types: dict[str, Any] = {}
    types.update(get_types_from_msg(request, f"{base}_Request"))
    types.update(get_types_from_msg(response, f"{base}_Response"))
    event = (
        "service_msgs/ServiceEventInfo info\n"
        f"{base}_Request[<=1] request\n"
        f"{base}_Response[<=1] response\n"
    )
    types.update(get_types_from_msg(event, f"{base}_Event"))
    service = (
        f"{base}_Request request_message\n"
        f"{base}_Response response_message\n"
        f"{base}_Event event_message\n"
    )
    types.update(get_types_from_msg(service, base))
    # rosbags files every parsed type under "<pkg>/msg/"; services live under "<pkg>/srv/".
    return {k.replace("/srv/msg/", "/srv/"): _rename(v) for k, v in types.items()}


def _rename(value: Any) -> Any:
    if isinstance(value, str):
        return value.replace("/srv/msg/", "/srv/")
    if isinstance(value, tuple | list):
        return type(value)(_rename(v) for v in value)
    return value


def _register_package_types() -> None:
    types: dict[str, Any] = {}
    for path in sorted(MSG_DIR.glob("*.msg")):
        pkg = "grid_map_msgs" if path.stem.startswith("GridMap") else "curbside_msgs"
        types.update(get_types_from_msg(path.read_text(), f"{pkg}/msg/{path.stem}"))
    for path in sorted(MSG_DIR.glob("*.srv")):
        types.update(_parse_srv(path.read_text(), f"curbside_msgs/srv/{path.stem}"))
    TYPESTORE.register(types)


_register_package_types()


def msg_class(typename: str) -> Any:
    """The generated dataclass of a ROS type, e.g. ``msg_class('sensor_msgs/msg/Imu')``."""
    return TYPESTORE.types[typename]


def ros_type_hash(typename: str) -> str:
    """The RIHS01 type hash of a message or service type (REP-2011)."""
    return TYPESTORE.hash_rihs01(typename)


# Types whose bulk is one uint8[] ``data`` field followed only by ``suffix_fields``: for them
# the bulk is copied exactly once, straight into the output, with no zero-filled staging buffer.
_BLOB_TYPES = {"sensor_msgs/msg/Image": (), "sensor_msgs/msg/PointCloud2": ("is_dense",)}
# Serialised layouts (everything but the stamp and the bulk) of recent blob messages: a stream
# repeats its frame, sizes and fields, so a send costs a key, two small copies and the bulk.
_LAYOUTS: dict[tuple, tuple[bytes, bytes]] = {}
_LAYOUTS_MAX = 64


def encode(message: Any, typename: str) -> memoryview:
    """CDR bytes with the 4-byte encapsulation header, as ROS 2 puts them on the wire."""
    if typename in _BLOB_TYPES and hasattr(message, "data"):
        return _encode_blob(message, typename)
    return TYPESTORE.serialize_cdr(message, typename)


def _layout_key(message: Any, typename: str) -> tuple:
    """What the serialised bytes other than stamp and bulk depend on.

    Integers go through ``operator.index``, so that a float where the type wants an integer
    raises ``TypeError`` here (and then the generic serialiser's error) instead of matching an
    integer's layout.
    """
    ix = operator.index
    h = message.header
    m = message
    if typename == "sensor_msgs/msg/Image":
        return (
            typename,
            h.frame_id,
            ix(m.height),
            ix(m.width),
            m.encoding,
            ix(m.is_bigendian),
            ix(m.step),
        )
    fields = tuple((f.name, ix(f.offset), ix(f.datatype), ix(f.count)) for f in m.fields)
    return (
        typename,
        h.frame_id,
        ix(m.height),
        ix(m.width),
        fields,
        m.is_bigendian,
        ix(m.point_step),
        ix(m.row_step),
        m.is_dense,
    )


def _blob_layout(message: Any, typename: str) -> tuple[bytes, bytes]:
    """(bytes before the data length, bytes after the data) of ``message``, stamp zeroed."""
    try:
        key: tuple | None = _layout_key(message, typename)
        hit = _LAYOUTS.get(key)  # type: ignore[arg-type]
    except TypeError:  # unusual field values: serialise them without remembering
        key, hit = None, None
    if hit is not None:
        return hit
    head = replace(message.header, stamp=Time(sec=0, nanosec=0))
    empty = TYPESTORE.serialize_cdr(replace(message, header=head, data=_EMPTY_U8), typename)
    split = len(empty) - len(_BLOB_TYPES[typename])  # suffix fields are single bytes (bool)
    hit = (bytes(empty[: split - 4]), bytes(empty[split:]))
    if key is not None:
        if len(_LAYOUTS) >= _LAYOUTS_MAX:
            _LAYOUTS.clear()
        _LAYOUTS[key] = hit
    return hit


def _encode_blob(message: Any, typename: str) -> memoryview:
    data = np.ascontiguousarray(message.data, dtype=np.uint8).reshape(-1)
    stamp = message.header.stamp
    stamp_bytes = _STAMP.pack(stamp.sec, stamp.nanosec)  # int32, uint32, checked as rosbags does
    head, tail = _blob_layout(message, typename)
    # one allocation, one copy of the bulk
    parts = (head[:4], stamp_bytes, head[12:], _U32.pack(len(data)), data.data, tail)
    return memoryview(bytearray().join(parts)).toreadonly()


@dataclass
class Loan:
    """A message serialised in place: ``array`` is a view of the bulk inside ``buffer``.

    The producer writes its points or pixels straight into ``array`` (no staging copy), sets
    the stamp, and publishes ``buffer`` as it is (``Publisher.publish_loan``), like ROS 2's
    loaned messages. ``buffer`` is the complete CDR payload.
    """

    typename: str
    buffer: bytearray
    array: np.ndarray

    def set_stamp(self, stamp_ns: int) -> None:
        # header is the first field; stamp (int32 sec, uint32 nanosec) follows the 4-byte
        # encapsulation header.
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self.buffer[4:12] = struct.pack("<iI", sec, nsec)


def _loan(message: Any, typename: str, nbytes: int, view_dtype: np.dtype, shape: tuple) -> Loan:
    empty = TYPESTORE.serialize_cdr(replace(message, data=_EMPTY_U8), typename)
    n_suffix = len(_BLOB_TYPES[typename])
    split = len(empty) - n_suffix
    buf = bytearray(len(empty) + nbytes)
    head = split - 4
    buf[:head] = empty[:head]
    buf[head:split] = nbytes.to_bytes(4, "little")
    buf[split + nbytes :] = empty[split:]
    arr = np.frombuffer(buf, dtype=view_dtype, count=nbytes // view_dtype.itemsize, offset=split)
    return Loan(typename, buf, arr.reshape(shape))


def loan_pointcloud2(
    n_points: int, stamp_ns: int, frame_id: str, dtype: np.dtype | None = None
) -> Loan:
    """A PointCloud2 of ``n_points`` (of ``dtype``, ``POINT_DTYPE`` unless told) serialised in
    place; fill ``loan.array``."""
    dtype = POINT_DTYPE if dtype is None else np.dtype(dtype)
    proto = to_pointcloud2(np.zeros(0, dtype), stamp_ns, frame_id)
    step = dtype.itemsize
    proto = replace(proto, width=n_points, row_step=step * n_points)
    return _loan(proto, "sensor_msgs/msg/PointCloud2", n_points * step, dtype, (n_points,))


def loan_image(height: int, width: int, stamp_ns: int, frame_id: str, encoding: str) -> Loan:
    """An Image serialised in place; fill ``loan.array`` (HxW or HxWxC)."""
    dtype, channels = _ENCODINGS[encoding]
    dt = np.dtype(dtype)
    proto = Image(
        header=header(stamp_ns, frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * channels * dt.itemsize,
        data=_EMPTY_U8,
    )
    shape = (height, width, channels) if channels > 1 else (height, width)
    return _loan(proto, "sensor_msgs/msg/Image", height * width * channels * dt.itemsize, dt, shape)


def decode(payload: bytes | memoryview, typename: str) -> Any:
    """Decode CDR bytes; raises on a truncated or malformed payload.

    Arrays in the result (point and pixel data) are views of ``payload``: it is wrapped in a
    memoryview so that the decoder's slicing does not copy it.
    """
    return TYPESTORE.deserialize_cdr(memoryview(payload), typename)


def decoder(typename: str) -> Callable[[bytes], Any]:
    """The receive path's decoder of ``typename``: ``decoder(t)(payload) == decode(payload, t)``.

    Image and PointCloud2 get a hand-written little-endian decoder (``_BlobDecoder``): a
    subscriber runs it once per sample, right after the payload copy has flushed the CPU caches,
    where the generic per-field code costs a hundred microseconds or more for a cloud. It
    accepts only what the generic decoder accepts; anything else (big-endian, malformed,
    truncated) goes to ``decode``, which returns the same message or raises its own error.
    Each call returns a new decoder with its own layout memory (one per subscriber).
    """
    if typename in _FAST_DECODERS:
        return _BlobDecoder(typename)
    return lambda payload: decode(payload, typename)


_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")  # header.stamp.sec, .nanosec
_U32X2 = struct.Struct("<II")
_U32X3 = struct.Struct("<III")
_POINTFIELD_TAIL = struct.Struct("<IB")  # offset, datatype (count follows, aligned)
_CDR_LE = b"\x00\x01"
_META = 12  # where a header's frame_id starts: after encapsulation (4) and stamp (8)


def _string(raw: bytes, pos: int) -> tuple[str, int]:
    """The CDR string at ``pos`` (aligned), strict as rosbags is, and the offset after it."""
    (n,) = _U32.unpack_from(raw, pos)
    end = pos + 4 + n
    if n < 1 or end > len(raw) or raw[end - 1] != 0:
        raise ValueError("bad string")
    return raw[pos + 4 : end - 1].decode(), end


def _image_layout(raw: bytes) -> tuple[int, tuple]:
    """An Image's fields from frame_id to the data length: (offset of the data, values)."""
    frame, pos = _string(raw, _META)
    pos = (pos + 3) & -4
    height, width = _U32X2.unpack_from(raw, pos)
    encoding, pos = _string(raw, pos + 8)
    is_bigendian = raw[pos]
    pos = (pos + 4) & -4
    step, n = _U32X2.unpack_from(raw, pos)
    return pos + 8, (frame, height, width, encoding, is_bigendian, step, n)


def _image(values: tuple, stamp: Any, data: np.ndarray, raw: bytes, end: int) -> Any:
    frame, height, width, encoding, is_bigendian, step, _n = values
    if end + 3 < len(raw):  # rosbags allows up to 3 bytes of trailing padding
        raise ValueError("size mismatch")
    return Image(
        header=Header(stamp=stamp, frame_id=frame),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=is_bigendian,
        step=step,
        data=data,
    )


def _cloud_layout(raw: bytes) -> tuple[int, tuple]:
    """A PointCloud2's fields from frame_id to the data length: (offset of the data, values)."""
    frame, pos = _string(raw, _META)
    pos = (pos + 3) & -4
    height, width, count = _U32X3.unpack_from(raw, pos)
    pos += 12
    if pos + count > len(raw):
        raise ValueError("bad sequence length")
    fields = []
    for _ in range(count):
        pos = (pos + 3) & -4
        name, pos = _string(raw, pos)
        pos = (pos + 3) & -4
        offset, datatype = _POINTFIELD_TAIL.unpack_from(raw, pos)
        pos = (pos + 8) & -4
        (cnt,) = _U32.unpack_from(raw, pos)
        pos += 4
        fields.append(PointField(name=name, offset=offset, datatype=datatype, count=cnt))
    is_bigendian = raw[pos] != 0
    pos = (pos + 4) & -4
    point_step, row_step, n = _U32X3.unpack_from(raw, pos)
    return pos + 12, (frame, height, width, fields, is_bigendian, point_step, row_step, n)


def _cloud(values: tuple, stamp: Any, data: np.ndarray, raw: bytes, end: int) -> Any:
    frame, height, width, fields, is_bigendian, point_step, row_step, _n = values
    is_dense = raw[end] != 0
    if end + 1 + 3 < len(raw):
        raise ValueError("size mismatch")
    return PointCloud2(
        header=Header(stamp=stamp, frame_id=frame),
        height=height,
        width=width,
        fields=list(fields),
        is_bigendian=is_bigendian,
        point_step=point_step,
        row_step=row_step,
        data=data,
        is_dense=is_dense,
    )


class _BlobDecoder:
    """Decodes one blob type (Image, PointCloud2), remembering the last layout it parsed.

    Consecutive messages of a stream differ only in the stamp and the bulk: everything from
    ``frame_id`` to the data length (encoding, sizes, point fields) repeats byte for byte. When
    it does, the parsed values are reused after one ``bytes.startswith`` check, and a message
    costs a stamp read, a ``numpy.frombuffer`` view and the message objects. PointField objects
    of a repeated layout are shared between messages (treat them as read-only):
    ``pointcloud2_view`` then finds the layout's dtype by their identity.
    """

    def __init__(self, typename: str) -> None:
        self.typename = typename
        self._layout, self._build = _FAST_DECODERS[typename]
        self._last: tuple[bytes, int, tuple] = (b"", 0, ())

    def __call__(self, raw: bytes) -> Any:
        try:
            return self.fast(raw)
        except Exception:  # not the common case: let the generic decoder decide
            return decode(raw, self.typename)

    def fast(self, raw: bytes) -> Any:
        """The hand-written path alone; raises on anything it does not take."""
        if raw[:2] != _CDR_LE:
            raise ValueError("not little-endian CDR")
        sec, nsec = _STAMP.unpack_from(raw, 4)
        meta, start, values = self._last
        if not meta or not raw.startswith(meta, _META):
            start, values = self._layout(raw)
            meta = raw[_META:start]
            self._last = (meta, start, values)
        n = values[-1]
        end = start + n
        if end > len(raw):
            raise ValueError("bad sequence length")
        data = np.frombuffer(raw, np.uint8, n, start)
        return self._build(values, Time(sec=sec, nanosec=nsec), data, raw, end)


_FAST_DECODERS: dict[str, tuple[Callable, Callable]] = {
    "sensor_msgs/msg/Image": (_image_layout, _image),
    "sensor_msgs/msg/PointCloud2": (_cloud_layout, _cloud),
}


# ---------------------------------------------------------------------------------------------
# QoS and the topic registry


class Reliability(Enum):
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(Enum):
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


@dataclass(frozen=True)
class QoS:
    """The subset of ROS 2 QoS that the wire and our queues use."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    depth: int = 10
    #: latest-wins ring (sensor streams) rather than a FIFO (commands, events)
    ring: bool = False

    def liveliness_string(self) -> str:
        """rmw_zenoh's compact QoS encoding: ``rel:dur:hist,depth:dl:ls:liv,lease``.

        History is KEEP_LAST (1); deadline, lifespan and lease are unset (empty).
        """
        return f"{self.reliability.value}:{self.durability.value}:1,{self.depth}:,:,:,,"


SENSOR_QOS = QoS(Reliability.BEST_EFFORT, Durability.VOLATILE, depth=5, ring=True)
#: high-rate inertial data: every sample matters to the IMU preintegration, so it is reliable
IMU_QOS = QoS(Reliability.RELIABLE, Durability.VOLATILE, depth=400, ring=True)
STATE_QOS = QoS(Reliability.RELIABLE, Durability.VOLATILE, depth=10, ring=True)
COMMAND_QOS = QoS(Reliability.RELIABLE, Durability.VOLATILE, depth=10, ring=False)
LATCHED_QOS = QoS(Reliability.RELIABLE, Durability.TRANSIENT_LOCAL, depth=1, ring=True)


@dataclass(frozen=True)
class TopicSpec:
    """One entry of the registry: a topic (or service) name, its ROS type and expectations."""

    name: str
    type: str
    rate_hz: float | None = None
    qos: QoS = STATE_QOS
    service: bool = False

    @property
    def period_s(self) -> float | None:
        return None if not self.rate_hz else 1.0 / self.rate_hz


_T = TopicSpec
_REGISTRY: list[TopicSpec] = [
    # drivers
    _T("/lidar/points", "sensor_msgs/msg/PointCloud2", 10.0, SENSOR_QOS),
    _T("/imu/data", "sensor_msgs/msg/Imu", 200.0, IMU_QOS),
    _T("/camera/image_raw", "sensor_msgs/msg/Image", 10.0, SENSOR_QOS),
    _T("/camera/camera_info", "sensor_msgs/msg/CameraInfo", 10.0, SENSOR_QOS),
    # stereo depth registered to /camera/image_raw (its camera_info and frame), 32FC1 metres
    _T("/camera/depth/image_raw", "sensor_msgs/msg/Image", 10.0, SENSOR_QOS),
    _T("/tf_static", "tf2_msgs/msg/TFMessage", None, LATCHED_QOS),
    _T("/tf", "tf2_msgs/msg/TFMessage", None, STATE_QOS),
    _T("/clock", "rosgraph_msgs/msg/Clock", None, SENSOR_QOS),
    _T("/cmd_vel", "geometry_msgs/msg/TwistStamped", 20.0, COMMAND_QOS),
    _T("/safety/estop", "std_msgs/msg/Bool", None, COMMAND_QOS),
    # simulator ground truth
    _T("/sim/ground_truth/odom", "nav_msgs/msg/Odometry", 20.0, STATE_QOS),
    _T("/sim/ground_truth/semantic", "sensor_msgs/msg/Image", 10.0, SENSOR_QOS),
    _T("/sim/ground_truth/depth", "sensor_msgs/msg/Image", 10.0, SENSOR_QOS),
    _T("/sim/agents", "curbside_msgs/msg/TrackedAgentArray", 20.0, STATE_QOS),
    _T("/sim/events", "curbside_msgs/msg/SimEvent", None, COMMAND_QOS),
    # slam
    _T("/odom", "nav_msgs/msg/Odometry", 200.0, STATE_QOS),
    _T("/slam/cloud_registered", "sensor_msgs/msg/PointCloud2", 10.0, SENSOR_QOS),
    _T("/slam/map", "sensor_msgs/msg/PointCloud2", 1.0, LATCHED_QOS),
    # perception
    _T("/perception/free_space", "sensor_msgs/msg/Image", 10.0, SENSOR_QOS),
    _T("/perception/objects", "curbside_msgs/msg/ObjectDetectionArray", 10.0, SENSOR_QOS),
    # mapper
    _T("/map/traversability", "grid_map_msgs/msg/GridMap", 10.0, STATE_QOS),
    _T("/map/costmap", "nav_msgs/msg/OccupancyGrid", 10.0, STATE_QOS),
    _T("/map/objects", "curbside_msgs/msg/SemanticObjectArray", 10.0, STATE_QOS),
    _T("/map/agents", "curbside_msgs/msg/TrackedAgentArray", 10.0, STATE_QOS),
    # planner
    _T("/plan/global", "nav_msgs/msg/Path", None, STATE_QOS),
    _T("/plan/local", "nav_msgs/msg/Path", 20.0, STATE_QOS),
    _T("/goal/status", "curbside_msgs/msg/GoalStatus", None, COMMAND_QOS),
    _T("/goal/text", "curbside_msgs/srv/TextGoal", None, COMMAND_QOS, service=True),
    # every node
    _T("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", 1.0, COMMAND_QOS),
]

TOPICS: dict[str, TopicSpec] = {spec.name: spec for spec in _REGISTRY}


def topic(name: str) -> TopicSpec:
    """Look up a registry entry; an unknown name is an error that lists close names."""
    try:
        return TOPICS[name]
    except KeyError:
        import difflib

        close = difflib.get_close_matches(name, list(TOPICS), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise KeyError(f"unknown topic '{name}'{hint}") from None


# ---------------------------------------------------------------------------------------------
# Headers and time

Time = msg_class("builtin_interfaces/msg/Time")
Header = msg_class("std_msgs/msg/Header")


def stamp_to_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Any:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def header(stamp_ns: int, frame_id: str) -> Any:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


# ---------------------------------------------------------------------------------------------
# PointCloud2 (x y z intensity t)

PointField = msg_class("sensor_msgs/msg/PointField")
PointCloud2 = msg_class("sensor_msgs/msg/PointCloud2")
_FLOAT32 = 7
POINT_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<f4")]
)
_POINT_FIELDS = [
    PointField(name=n, offset=POINT_DTYPE.fields[n][1], datatype=_FLOAT32, count=1)
    for n in POINT_DTYPE.names
]
_NP_OF_POINTFIELD = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def points_array(
    xyz: np.ndarray, intensity: np.ndarray | None = None, t: np.ndarray | None = None
) -> np.ndarray:
    """Pack columns into the structured (x y z intensity t) point layout."""
    pts = np.empty(len(xyz), POINT_DTYPE)
    pts["x"], pts["y"], pts["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    pts["intensity"] = 0.0 if intensity is None else intensity
    pts["t"] = 0.0 if t is None else t
    return pts


#: KITTI's Velodyne layout (x, y, z, reflectance as float32; 16 bytes a point), which many ROS
#: LiDAR drivers publish too: 120k points make the ~1.9 MB cloud of a 64-beam sweep.
XYZI_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
_POINTFIELD_OF_NP = {np.dtype(f"<{t}"): code for code, t in _NP_OF_POINTFIELD.items()}


def point_fields(dtype: np.dtype) -> list[Any]:
    """The PointField list describing a structured point dtype (scalar fields, little-endian).

    Raises ``TypeError`` for a dtype PointCloud2 cannot describe (not structured, a nested or
    array field, a type without a PointField datatype, big-endian).
    """
    if dtype == POINT_DTYPE:
        return _POINT_FIELDS
    if dtype.names is None:
        raise TypeError(f"points must have a structured dtype, got {dtype}")
    out = []
    for name in dtype.names:
        fdt, offset = dtype.fields[name][:2]
        code = _POINTFIELD_OF_NP.get(fdt.newbyteorder("<") if fdt.byteorder == "=" else fdt)
        if code is None or fdt.shape:
            raise TypeError(f"point field {name!r} has type {fdt}, which PointCloud2 cannot carry")
        out.append(PointField(name=name, offset=offset, datatype=code, count=1))
    return out


def to_pointcloud2(points: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """A PointCloud2 whose data is a byte view of ``points``, a structured array.

    The stack's own layout is ``POINT_DTYPE`` (x y z intensity t); any other layout of scalar
    little-endian fields (e.g. ``XYZI_DTYPE``) is described by its own PointFields.
    """
    fields = point_fields(points.dtype)
    points = np.ascontiguousarray(points)
    step = points.dtype.itemsize
    return PointCloud2(
        header=header(stamp_ns, frame_id),
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=step,
        row_step=step * len(points),
        data=points.view(np.uint8).reshape(-1),
        is_dense=True,
    )


_NATIVE_FIELDS = tuple((name, POINT_DTYPE.fields[name][1]) for name in POINT_DTYPE.names)


def _has_native_layout(fields: Any, step: int, big_endian: bool) -> bool:
    """Whether a cloud's fields are exactly ours, in order: the cheap check on the hot path."""
    if big_endian or step != POINT_DTYPE.itemsize or len(fields) != len(_NATIVE_FIELDS):
        return False
    return all(
        f.name == name and f.offset == offset and f.datatype == _FLOAT32 and f.count == 1
        for f, (name, offset) in zip(fields, _NATIVE_FIELDS, strict=True)
    )


def from_pointcloud2(msg: Any) -> np.ndarray:
    """The points of a PointCloud2 in the stack's layout, ``POINT_DTYPE``: a view when the
    cloud's layout is ours, else a converted copy.

    Clouds with other field layouts (e.g. from a ROS driver) are converted: missing
    ``intensity`` or ``t`` become 0 (``time`` stands in for a missing ``t``). Raises
    ``ValueError`` on inconsistent sizes, a missing coordinate or a big-endian cloud.
    """
    src = pointcloud2_view(msg)
    if src.dtype == POINT_DTYPE:
        return src
    names = src.dtype.names
    for name in ("x", "y", "z"):
        if name not in names:
            raise ValueError(f"PointCloud2 has no '{name}' field")
    fields = src.dtype.fields
    if src.dtype.itemsize == POINT_DTYPE.itemsize and all(
        n in fields and fields[n][0] == np.float32 and fields[n][1] == POINT_DTYPE.fields[n][1]
        for n in POINT_DTYPE.names
    ):  # our fields, listed in another order or with extras over them
        return np.asarray(msg.data, dtype=np.uint8).view(POINT_DTYPE)
    out = np.zeros(len(src), POINT_DTYPE)
    for name in POINT_DTYPE.names:
        if name in names:
            out[name] = src[name]
    if "t" not in names and "time" in names:
        out["t"] = src["time"]
    return out


#: numpy dtypes of the foreign cloud layouts seen, by (point_step, (name, offset, type, count)...):
#: building one costs more than the rest of a view, and a stream repeats its layout.
_VIEW_DTYPES: dict[tuple, np.dtype] = {}
#: the last (ids of the PointFields, point_step, is_bigendian, dtype, the PointFields) that
#: ``pointcloud2_view`` resolved
_LAST_VIEW: tuple[tuple, Any, Any, np.dtype, tuple] = ((), -1, None, POINT_DTYPE, ())


def _view_dtype(key: tuple) -> np.dtype:
    step, *fields = key
    layout = [(name, off, _NP_OF_POINTFIELD.get(dt), c) for name, off, dt, c in fields]
    layout = [(name, off, t, c) for name, off, t, c in layout if t]
    try:
        return np.dtype(
            {
                "names": [name for name, *_ in layout],
                "formats": [("<" + t) if c == 1 else (f"<{t}", (c,)) for _, _, t, c in layout],
                "offsets": [off for _, off, _, _ in layout],
                "itemsize": step,
            }
        )
    except (ValueError, TypeError) as exc:
        raise ValueError(f"PointCloud2 fields do not form a point layout: {exc}") from None


def pointcloud2_view(msg: Any) -> np.ndarray:
    """The points of a PointCloud2 as a structured view in the message's own layout (no copy).

    Where ``from_pointcloud2`` converts other layouts to ``POINT_DTYPE``, this keeps the sender's
    fields as they are: for a consumer that knows the layout it wants, or reads fields by name.
    Fields of a datatype numpy has no type for are left out. Raises ``ValueError`` on
    inconsistent sizes, overlapping fields or a big-endian cloud.
    """
    global _LAST_VIEW
    n = msg.width * msg.height
    step = msg.point_step
    data = msg.data
    if type(data) is not np.ndarray or data.dtype is not _U8:
        data = np.asarray(data, dtype=np.uint8)
    if n * step != data.size:
        raise ValueError(f"PointCloud2 data has {data.size} bytes, expected {n}x{step}")
    fields = msg.fields
    ids = tuple(map(id, fields))
    last_ids, last_step, last_big, dtype, _held = _LAST_VIEW
    if ids != last_ids or step != last_step or msg.is_bigendian != last_big:
        dtype = _view_dtype_of(fields, int(step), bool(msg.is_bigendian))
        # A subscriber's decoder shares the PointField objects between the messages of a
        # repeated layout: the next message of the stream is then found by their identities
        # (held here, so that no other object can take an id over).
        _LAST_VIEW = (ids, step, msg.is_bigendian, dtype, tuple(fields))
    return data.view(dtype) if n else np.zeros(0, dtype)


def _view_dtype_of(fields: Any, step: int, big_endian: bool) -> np.dtype:
    """The numpy dtype of a cloud's points (``POINT_DTYPE`` for our layout)."""
    if _has_native_layout(fields, step, big_endian):
        return POINT_DTYPE
    if big_endian:
        raise ValueError("big-endian PointCloud2 is not supported")
    key = (step, *((f.name, int(f.offset), int(f.datatype), int(f.count)) for f in fields))
    dtype = _VIEW_DTYPES.get(key)
    if dtype is None:
        dtype = _view_dtype(key)
        if len(_VIEW_DTYPES) >= 64:  # a stream keeps one layout; bound it against odd senders
            _VIEW_DTYPES.clear()
        _VIEW_DTYPES[key] = dtype
    return dtype


# ---------------------------------------------------------------------------------------------
# Image

Image = msg_class("sensor_msgs/msg/Image")
_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "mono8": ("u1", 1),
    "mono16": ("<u2", 1),
    "16UC1": ("<u2", 1),
    "32FC1": ("<f4", 1),
    "8UC1": ("u1", 1),
}


_ENCODING_DTYPES = {enc: (np.dtype(t), c) for enc, (t, c) in _ENCODINGS.items()}


def to_image(array: np.ndarray, stamp_ns: int, frame_id: str, encoding: str) -> Any:
    """An Image whose data is a byte view of ``array`` (HxW or HxWxC, C-contiguous)."""
    if encoding not in _ENCODINGS:
        raise ValueError(f"unsupported image encoding '{encoding}'")
    dtype, channels = _ENCODINGS[encoding]
    array = np.ascontiguousarray(array, dtype=np.dtype(dtype))
    h, w = array.shape[:2]
    if (array.shape[2] if array.ndim == 3 else 1) != channels:
        raise ValueError(f"{encoding} needs {channels} channels, got shape {array.shape}")
    return Image(
        header=header(stamp_ns, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * channels * array.itemsize,
        data=array.view(np.uint8).reshape(-1),
    )


def from_image(msg: Any) -> np.ndarray:
    """A view of an Image's pixels, HxW or HxWxC; raises ``ValueError`` when inconsistent."""
    spec = _ENCODING_DTYPES.get(msg.encoding)
    if spec is None:
        raise ValueError(f"unsupported image encoding '{msg.encoding}'")
    dtype, channels = spec
    h, w, step = msg.height, msg.width, msg.step
    row_bytes = w * channels * dtype.itemsize
    data = msg.data
    if type(data) is not np.ndarray or data.dtype is not _U8:
        data = np.asarray(data, dtype=np.uint8)
    if step < row_bytes or data.size != h * step:
        raise ValueError(f"image data has {data.size} bytes, expected {h} rows of {step}")
    if step == row_bytes:
        arr = data if dtype is _U8 else data.view(dtype)  # a subscriber's common case: 1 call
    else:
        arr = np.ascontiguousarray(data.reshape(h, step)[:, :row_bytes]).view(dtype)
    return arr.reshape((h, w, channels) if channels > 1 else (h, w))


def from_depth_image(msg: Any) -> np.ndarray:
    """A depth Image as float32 metres (a new array), NaN where there is no depth (REP-118:
    32FC1 metres with NaN or inf, or 16UC1 millimetres with 0); ``ValueError`` otherwise."""
    arr = from_image(msg)
    if arr.ndim != 2 or msg.encoding not in ("32FC1", "16UC1"):
        raise ValueError(f"depth image must be 32FC1 (m) or 16UC1 (mm), got {msg.encoding}")
    if arr.dtype == np.uint16:
        return np.where(arr > 0, arr.astype(np.float32) * np.float32(1e-3), np.float32(np.nan))
    return arr.astype(np.float32, copy=True)


# ---------------------------------------------------------------------------------------------
# Imu, Odometry, Path, TF

Imu = msg_class("sensor_msgs/msg/Imu")
Vector3 = msg_class("geometry_msgs/msg/Vector3")
Point = msg_class("geometry_msgs/msg/Point")
Quaternion = msg_class("geometry_msgs/msg/Quaternion")
Pose = msg_class("geometry_msgs/msg/Pose")
Odometry = msg_class("nav_msgs/msg/Odometry")
PoseWithCovariance = msg_class("geometry_msgs/msg/PoseWithCovariance")
TwistWithCovariance = msg_class("geometry_msgs/msg/TwistWithCovariance")
Twist = msg_class("geometry_msgs/msg/Twist")
TwistStamped = msg_class("geometry_msgs/msg/TwistStamped")
PoseStamped = msg_class("geometry_msgs/msg/PoseStamped")
Path_ = msg_class("nav_msgs/msg/Path")
TransformStamped = msg_class("geometry_msgs/msg/TransformStamped")
Transform = msg_class("geometry_msgs/msg/Transform")
TFMessage = msg_class("tf2_msgs/msg/TFMessage")
_ZERO9 = np.zeros(9)
_ZERO36 = np.zeros(36)


def _v3(v: np.ndarray) -> Any:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(q_xyzw: np.ndarray) -> Any:
    return Quaternion(
        x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]), w=float(q_xyzw[3])
    )


def to_pose(position: np.ndarray, q_xyzw: np.ndarray) -> Any:
    p = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
    return Pose(position=p, orientation=_quat(q_xyzw))


def to_imu(
    stamp_ns: int,
    frame_id: str,
    accel: np.ndarray,
    gyro: np.ndarray,
    q_xyzw: np.ndarray | None = None,
) -> Any:
    """An Imu message; orientation covariance[0] = -1 when no orientation is given."""
    ocov = _ZERO9.copy()
    if q_xyzw is None:
        q_xyzw = np.array([0.0, 0.0, 0.0, 1.0])
        ocov[0] = -1.0
    return Imu(
        header=header(stamp_ns, frame_id),
        orientation=_quat(q_xyzw),
        orientation_covariance=ocov,
        angular_velocity=_v3(gyro),
        angular_velocity_covariance=_ZERO9.copy(),
        linear_acceleration=_v3(accel),
        linear_acceleration_covariance=_ZERO9.copy(),
    )


def from_imu(msg: Any) -> tuple[int, np.ndarray, np.ndarray]:
    """(stamp_ns, accel m/s^2, gyro rad/s)."""
    a, g = msg.linear_acceleration, msg.angular_velocity
    return (
        stamp_to_ns(msg.header.stamp),
        np.array([a.x, a.y, a.z], dtype=np.float64),
        np.array([g.x, g.y, g.z], dtype=np.float64),
    )


def to_odometry(
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    position: np.ndarray,
    q_xyzw: np.ndarray,
    linear: np.ndarray | None = None,
    angular: np.ndarray | None = None,
    pose_covariance: np.ndarray | None = None,
) -> Any:
    lin = np.zeros(3) if linear is None else linear
    ang = np.zeros(3) if angular is None else angular
    pcov = _ZERO36.copy() if pose_covariance is None else np.asarray(pose_covariance, float).ravel()
    return Odometry(
        header=header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=PoseWithCovariance(pose=to_pose(position, q_xyzw), covariance=pcov),
        twist=TwistWithCovariance(
            twist=Twist(linear=_v3(lin), angular=_v3(ang)), covariance=_ZERO36.copy()
        ),
    )


@dataclass
class OdometryState:
    stamp_ns: int
    frame_id: str
    child_frame_id: str
    position: np.ndarray
    q_xyzw: np.ndarray
    linear: np.ndarray
    angular: np.ndarray
    pose_covariance: np.ndarray


def from_odometry(msg: Any) -> OdometryState:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    tl, ta = msg.twist.twist.linear, msg.twist.twist.angular
    return OdometryState(
        stamp_to_ns(msg.header.stamp),
        msg.header.frame_id,
        msg.child_frame_id,
        np.array([p.x, p.y, p.z]),
        np.array([q.x, q.y, q.z, q.w]),
        np.array([tl.x, tl.y, tl.z]),
        np.array([ta.x, ta.y, ta.z]),
        np.asarray(msg.pose.covariance, float).reshape(6, 6),
    )


def to_path(stamp_ns: int, frame_id: str, xy_yaw: np.ndarray, z: float = 0.0) -> Any:
    """A Path from an (N, 3) array of x, y, yaw."""
    poses = []
    for x, y, yaw in np.asarray(xy_yaw, float).reshape(-1, 3):
        q = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        poses.append(PoseStamped(header=header(stamp_ns, frame_id), pose=to_pose([x, y, z], q)))
    return Path_(header=header(stamp_ns, frame_id), poses=poses)


def from_path(msg: Any) -> np.ndarray:
    """(N, 3) x, y, yaw."""
    out = np.empty((len(msg.poses), 3))
    for i, ps in enumerate(msg.poses):
        q = ps.pose.orientation
        out[i] = (
            ps.pose.position.x,
            ps.pose.position.y,
            math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z)),
        )
    return out


def to_tf(transforms: list[tuple[str, str, np.ndarray, np.ndarray]], stamp_ns: int) -> Any:
    """A TFMessage from (parent, child, translation, q_xyzw) tuples."""
    out = []
    for parent, child, t, q in transforms:
        out.append(
            TransformStamped(
                header=header(stamp_ns, parent),
                child_frame_id=child,
                transform=Transform(translation=_v3(t), rotation=_quat(q)),
            )
        )
    return TFMessage(transforms=out)


def from_tf(msg: Any) -> list[tuple[str, str, np.ndarray, np.ndarray, int]]:
    """(parent, child, translation, q_xyzw, stamp_ns) per transform."""
    out = []
    for ts in msg.transforms:
        t, q = ts.transform.translation, ts.transform.rotation
        out.append(
            (
                ts.header.frame_id,
                ts.child_frame_id,
                np.array([t.x, t.y, t.z]),
                np.array([q.x, q.y, q.z, q.w]),
                stamp_to_ns(ts.header.stamp),
            )
        )
    return out


# ---------------------------------------------------------------------------------------------
# OccupancyGrid and GridMap

OccupancyGrid = msg_class("nav_msgs/msg/OccupancyGrid")
MapMetaData = msg_class("nav_msgs/msg/MapMetaData")
GridMap = msg_class("grid_map_msgs/msg/GridMap")
GridMapInfo = msg_class("grid_map_msgs/msg/GridMapInfo")
Float32MultiArray = msg_class("std_msgs/msg/Float32MultiArray")
MultiArrayLayout = msg_class("std_msgs/msg/MultiArrayLayout")
MultiArrayDimension = msg_class("std_msgs/msg/MultiArrayDimension")
_IDENTITY_Q = np.array([0.0, 0.0, 0.0, 1.0])


def to_occupancy_grid(
    cost: np.ndarray, resolution_m: float, origin_xy_m: np.ndarray, stamp_ns: int, frame_id: str
) -> Any:
    """An OccupancyGrid from a cost array [iy, ix] in 0..1 (NaN = unknown -> -1)."""
    cost = np.asarray(cost, float)
    data = np.where(np.isnan(cost), -1, np.clip(np.round(cost * 100), 0, 100)).astype(np.int8)
    h, w = cost.shape
    info = MapMetaData(
        map_load_time=ns_to_stamp(stamp_ns),
        resolution=float(resolution_m),
        width=w,
        height=h,
        origin=to_pose([origin_xy_m[0], origin_xy_m[1], 0.0], _IDENTITY_Q),
    )
    return OccupancyGrid(header=header(stamp_ns, frame_id), info=info, data=data.ravel())


def from_occupancy_grid(msg: Any) -> tuple[np.ndarray, float, np.ndarray]:
    """(cost [iy, ix] in 0..1 with NaN unknown, resolution_m, origin_xy_m)."""
    h, w = int(msg.info.height), int(msg.info.width)
    raw = np.asarray(msg.data, np.int8)
    if raw.size != h * w:
        raise ValueError(f"OccupancyGrid has {raw.size} cells, expected {h}x{w}")
    cost = np.where(raw < 0, np.nan, raw / 100.0).reshape(h, w)
    o = msg.info.origin.position
    return cost, float(msg.info.resolution), np.array([o.x, o.y])


def to_grid_map(
    layers: dict[str, np.ndarray],
    resolution_m: float,
    origin_xy_m: np.ndarray,
    stamp_ns: int,
    frame_id: str,
) -> Any:
    """A GridMap from layers indexed [iy, ix] with cell [0, 0] at ``origin_xy_m`` (its corner).

    grid_map stores column-major with index (0, 0) at the +x,+y corner of the map; each layer
    is written in that convention so that grid_map tools display it correctly.
    """
    names = list(layers)
    if not names:
        raise ValueError("a GridMap needs at least one layer")
    h, w = layers[names[0]].shape
    length_x, length_y = w * resolution_m, h * resolution_m
    center = np.array([origin_xy_m[0] + length_x / 2, origin_xy_m[1] + length_y / 2, 0.0])
    info = GridMapInfo(
        resolution=float(resolution_m),
        length_x=float(length_x),
        length_y=float(length_y),
        pose=to_pose(center, _IDENTITY_Q),
    )
    data = []
    for name in names:
        arr = np.asarray(layers[name], np.float32)
        if arr.shape != (h, w):
            raise ValueError(f"layer '{name}' has shape {arr.shape}, expected {(h, w)}")
        # grid_map's Eigen matrix M[i, j] has i along -x and j along -y, stored column-major:
        # that storage order is exactly our [iy, ix] array flipped on both axes, row-major.
        layout = MultiArrayLayout(
            dim=[
                MultiArrayDimension(label="column_index", size=h, stride=h * w),
                MultiArrayDimension(label="row_index", size=w, stride=w),
            ],
            data_offset=0,
        )
        data.append(
            Float32MultiArray(layout=layout, data=np.ascontiguousarray(arr[::-1, ::-1]).ravel())
        )
    return GridMap(
        header=header(stamp_ns, frame_id),
        info=info,
        layers=names,
        basic_layers=[],
        data=data,
        outer_start_index=0,
        inner_start_index=0,
    )


def from_grid_map(msg: Any) -> tuple[dict[str, np.ndarray], float, np.ndarray]:
    """(layers [iy, ix], resolution_m, origin_xy_m): the inverse of ``to_grid_map``."""
    res = float(msg.info.resolution)
    lx, ly = float(msg.info.length_x), float(msg.info.length_y)
    if not (math.isfinite(res) and res > 0 and math.isfinite(lx) and math.isfinite(ly)):
        raise ValueError(f"GridMap has invalid geometry: resolution {res}, length {lx} x {ly}")
    if lx < 0 or ly < 0 or lx / res > 1e6 or ly / res > 1e6:
        raise ValueError(f"GridMap size {lx} x {ly} m at {res} m is out of range")
    w = round(lx / res)
    h = round(ly / res)
    c = msg.info.pose.position
    origin = np.array([c.x - w * res / 2, c.y - h * res / 2])
    if int(msg.outer_start_index) or int(msg.inner_start_index):
        raise ValueError("circular-buffer GridMap (non-zero start index) is not supported")
    layers = {}
    for name, arr in zip(msg.layers, msg.data, strict=True):
        flat = np.asarray(arr.data, np.float32)
        if flat.size != h * w:
            raise ValueError(f"GridMap layer '{name}' has {flat.size} cells, expected {h}x{w}")
        layers[name] = flat.reshape(h, w)[::-1, ::-1]
    return layers, res, origin


# ---------------------------------------------------------------------------------------------
# Generic message <-> dict (for `curbside topic pub/echo`)

_NUMPY_OF_BASE = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "int16": np.int16,
    "int32": np.int32,
    "int64": np.int64,
    "uint8": np.uint8,
    "uint16": np.uint16,
    "uint32": np.uint32,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def _default_base(base: str) -> Any:
    if base == "string":
        return ""
    if base == "bool":
        return False
    return 0.0 if base.startswith("float") else 0


def _value_from(desc: Any, data: Any, where: str) -> Any:
    from rosbags.interfaces import Nodetype

    kind, rest = desc
    if kind == Nodetype.NAME:
        return from_dict(rest, data, where)
    if kind == Nodetype.BASE:
        base = rest[0]
        if data is None:
            return _default_base(base)
        if base == "string":
            if not isinstance(data, str):
                raise ValueError(f"{where}: expected a string, got {data!r}")
            return data
        if base == "bool":
            if isinstance(data, bool) or data in (0, 1):
                return bool(data)
            raise ValueError(f"{where}: expected true or false, got {data!r}")
        if not isinstance(data, int | float) or isinstance(data, bool):
            raise ValueError(f"{where}: expected a number, got {data!r}")
        if base.startswith("float"):
            try:
                value = float(data)
            except OverflowError:
                raise ValueError(f"{where}: {data!r} is out of range for {base}") from None
            if base == "float32" and math.isfinite(value) and abs(value) > 3.4028234663852886e38:
                raise ValueError(f"{where}: {data!r} is out of range for float32")
            return value
        if isinstance(data, float) and not data.is_integer():
            raise ValueError(f"{where}: expected an integer, got {data!r}")
        info = np.iinfo(_NUMPY_OF_BASE[base])
        if not info.min <= int(data) <= info.max:
            raise ValueError(f"{where}: {data!r} is out of range for {base}")
        return int(data)
    (sub, count) = rest
    items = [] if data is None else data
    if not isinstance(items, list):
        raise ValueError(f"{where}: expected a list, got {data!r}")
    if kind == Nodetype.ARRAY and data is None:
        items = [None] * count
    if kind == Nodetype.ARRAY and len(items) != count:
        raise ValueError(f"{where}: expected {count} items, got {len(items)}")
    if sub[0] == Nodetype.BASE and sub[1][0] in _NUMPY_OF_BASE:
        vals = [_value_from(sub, v, f"{where}[{i}]") for i, v in enumerate(items)]
        return np.array(vals, dtype=_NUMPY_OF_BASE[sub[1][0]])
    return [_value_from(sub, v, f"{where}[{i}]") for i, v in enumerate(items)]


def from_dict(typename: str, data: dict[str, Any] | None, where: str = "") -> Any:
    """Build a message from a (partial) mapping, like ``ros2 topic pub``; missing fields default.

    Unknown fields and wrong value types raise ``ValueError`` naming the field.
    """
    if typename not in TYPESTORE.fielddefs:
        raise ValueError(f"unknown message type '{typename}'")
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ValueError(f"{where or typename}: expected a mapping, got {data!r}")
    fields = TYPESTORE.fielddefs[typename][1]
    names = {name for name, _ in fields}
    unknown = set(data) - names
    if unknown:
        raise ValueError(
            f"{where or typename}: unknown field(s) {sorted(unknown)}; fields are {sorted(names)}"
        )
    kwargs = {
        name: _value_from(desc, data.get(name), f"{where}.{name}" if where else name)
        for name, desc in fields
    }
    return msg_class(typename)(**kwargs)


def to_dict(message: Any, max_array: int = 16) -> Any:
    """A plain mapping of a message; long arrays are summarised (for echo)."""
    if hasattr(message, "__msgtype__"):
        return {
            k: to_dict(getattr(message, k), max_array)
            for k in message.__dataclass_fields__
            if k != "__msgtype__"
        }
    if isinstance(message, np.ndarray):
        if message.size > max_array:
            return f"<{message.size} x {message.dtype}>"
        return message.tolist()
    if isinstance(message, list):
        if len(message) > max_array:
            return [to_dict(m, max_array) for m in message[:max_array]] + [
                f"... {len(message) - max_array} more"
            ]
        return [to_dict(m, max_array) for m in message]
    return message
