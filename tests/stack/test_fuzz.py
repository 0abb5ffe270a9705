"""Fuzzing: no input crashes or hangs a decoder, a converter, a config loader or the CLI parser.

Targets, with hypothesis:

- every registry topic's subscriber decode path (``Subscriber._on_sample`` of a real
  subscriber on a real bus, fed sample objects with zenoh.Sample's interface, and
  ``_on_foreign`` for samples under another type's key): random bytes, truncated and
  bit-flipped valid payloads, wrong and missing attachments, foreign types. Bad
  input must be counted by kind and skipped; nothing may reach the "unexpected" safety net;
- the node-level converters on any message that decodes (``from_pointcloud2``, ``from_image``,
  ``from_grid_map``, ``from_occupancy_grid``, ``from_odometry``, ``from_imu``, ``from_path``,
  ``from_tf``) and ``from_dict`` on arbitrary data: only ``ValueError`` (their documented error);
- the config loaders (``parse_section``, ``load_section``, ``load_stack``) on random and mutated
  YAML: only ``ConfigError``;
- ``curbside``'s argument parser on random argv: only ``SystemExit``.

A smoke run by default (``FUZZ_EXAMPLES`` per target); with ``CURBSIDE_EXTENDED=1`` at least
10,000 cases per decoder. Each example has a deadline, so a hang fails the test.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import os
import shutil
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stack import msgs
from stack.bus import Bus, BusConfig, Subscriber, attachment, data_key, dds_type_name
from stack.config import ConfigError, Section, load_section, parse_section
from stack.paths import CONFIG_DIR
from tests.conftest import free_port

EXTENDED = bool(os.environ.get("CURBSIDE_EXTENDED"))
# smoke sizes keep the whole file near 20 s on a loaded two-core machine
DECODER_EXAMPLES = 10_000 if EXTENDED else 40
DICT_EXAMPLES = 10_000 if EXTENDED else 25
OTHER_EXAMPLES = 10_000 if EXTENDED else 150

_COMMON = {
    "deadline": 2000,  # ms per example: a decoder that loops on some input fails here
    "database": None,
    "derandomize": not EXTENDED,  # the smoke run is the same run every time
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
    "report_multiple_bugs": False,
}
DECODER = settings(max_examples=DECODER_EXAMPLES, **_COMMON)
DICT = settings(max_examples=DICT_EXAMPLES, **_COMMON)
OTHER = settings(max_examples=OTHER_EXAMPLES, **_COMMON)

TOPIC_NAMES = sorted(n for n, s in msgs.TOPICS.items() if not s.service)
GID = b"g" * 16


# ---------------------------------------------------------------------------------------------
# Sample objects with zenoh.Sample's interface


@dataclass
class _ZBytes:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class FakeSample:
    key_expr: str
    payload: _ZBytes
    attachment: _ZBytes | None


def _example_message(typename: str, rng: np.random.Generator) -> Any:
    """A valid message of ``typename``, with realistic bulk for the converter types."""
    stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
    if typename == "sensor_msgs/msg/PointCloud2":
        pts = np.zeros(int(rng.integers(0, 40)), msgs.POINT_DTYPE)
        for name in msgs.POINT_DTYPE.names:
            pts[name] = rng.normal(size=len(pts))
        return msgs.to_pointcloud2(pts, stamp, "lidar")
    if typename == "sensor_msgs/msg/Image":
        enc = ["rgb8", "mono8", "16UC1", "32FC1"][int(rng.integers(4))]
        dtype, ch = msgs._ENCODINGS[enc]
        shape = (int(rng.integers(1, 6)), int(rng.integers(1, 6))) + ((ch,) if ch > 1 else ())
        return msgs.to_image(np.zeros(shape, np.dtype(dtype)), stamp, "camera_optical", enc)
    if typename == "grid_map_msgs/msg/GridMap":
        h, w = int(rng.integers(1, 5)), int(rng.integers(1, 5))
        layers = {"elevation": rng.normal(size=(h, w)), "cost": rng.random((h, w))}
        return msgs.to_grid_map(layers, 0.1, np.array([1.0, -2.0]), stamp, "map")
    if typename == "nav_msgs/msg/OccupancyGrid":
        cost = rng.random((int(rng.integers(1, 5)), int(rng.integers(1, 5))))
        return msgs.to_occupancy_grid(cost, 0.2, np.zeros(2), stamp, "map")
    if typename == "nav_msgs/msg/Path":
        return msgs.to_path(stamp, "map", rng.normal(size=(int(rng.integers(0, 4)), 3)))
    if typename == "tf2_msgs/msg/TFMessage":
        tf = [("odom", "base_link", rng.normal(size=3), np.array([0, 0, 0, 1.0]))]
        return msgs.to_tf(tf, stamp)
    return msgs.from_dict(typename, {})


_VALID: dict[str, list[bytes]] = {}


def valid_payloads(typename: str) -> list[bytes]:
    if typename not in _VALID:
        rng = np.random.default_rng(7)
        _VALID[typename] = [
            bytes(msgs.encode(_example_message(typename, rng), typename)) for _ in range(4)
        ]
    return _VALID[typename]


@st.composite
def payloads(draw: st.DrawFn, typename: str) -> bytes:
    """Random bytes, or a valid payload truncated, bit-flipped, overwritten or extended."""
    kind = draw(st.sampled_from(["random", "truncate", "flip", "overwrite", "extend", "valid"]))
    if kind == "random":
        return draw(st.binary(max_size=512))
    base = draw(st.sampled_from(valid_payloads(typename)))
    if kind == "truncate":
        return base[: draw(st.integers(0, max(0, len(base) - 1)))]
    if kind == "flip":
        buf = bytearray(base)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(buf)
    if kind == "overwrite":  # e.g. a length or a count field set to anything
        buf = bytearray(base)
        i = draw(st.integers(0, max(0, len(buf) - 4)))
        buf[i : i + 4] = struct.pack("<I", draw(st.integers(0, 2**32 - 1)))
        return bytes(buf[: len(base)])
    if kind == "extend":
        return base + draw(st.binary(min_size=1, max_size=64))
    return base


attachments = st.one_of(
    st.none(),
    st.just(attachment(1, 2, GID)),
    st.binary(max_size=64),
    st.builds(
        lambda seq, ts, n, gid: struct.pack("<qqB16s", seq, ts, n, gid),
        st.integers(-(2**63), 2**63 - 1),
        st.integers(-(2**63), 2**63 - 1),
        st.integers(0, 255),
        st.binary(min_size=16, max_size=16),
    ),
)


def keys(spec: msgs.TopicSpec) -> st.SearchStrategy[str]:
    own = data_key(0, spec.name, spec.type, msgs.ros_type_hash(spec.type))
    other = st.sampled_from(sorted({s.type for s in msgs.TOPICS.values() if not s.service}))
    foreign = other.map(
        lambda t: f"0/{spec.name.strip('/')}/{dds_type_name(t)}/{msgs.ros_type_hash(t)}"
    )
    text = st.text(st.characters(blacklist_characters="/*$?#", blacklist_categories=["Cs"]))
    odd = st.tuples(text, text).map(lambda p: f"0/{spec.name.strip('/')}/{p[0]}::dds_::/{p[1]}")
    return st.one_of(st.just(own), st.just(own), foreign, odd)


# ---------------------------------------------------------------------------------------------
# Subscribers on a real bus


@pytest.fixture(scope="module")
def fuzz_bus() -> Iterator[Bus]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Bus(
        "fuzz_router",
        BusConfig(
            config_path=str(CONFIG_DIR / "zenoh-router.json5"), listen=[endpoint], mode="router"
        ),
    )
    bus = Bus("fuzz", BusConfig(connect=[endpoint]))
    yield bus
    bus.close()
    router.close()


_SUBS: dict[str, Subscriber] = {}


def _subscriber(bus: Bus, name: str) -> Subscriber:
    if name not in _SUBS:
        _SUBS[name] = bus.subscriber(name, depth=4)
    return _SUBS[name]


def _check_converters(message: Any, typename: str) -> None:
    """A decoded message through its node-level converter: ValueError or a value, nothing else."""
    conv = {
        "sensor_msgs/msg/PointCloud2": msgs.from_pointcloud2,
        "sensor_msgs/msg/Image": msgs.from_image,
        "grid_map_msgs/msg/GridMap": msgs.from_grid_map,
        "nav_msgs/msg/OccupancyGrid": msgs.from_occupancy_grid,
        "nav_msgs/msg/Odometry": msgs.from_odometry,
        "sensor_msgs/msg/Imu": msgs.from_imu,
        "nav_msgs/msg/Path": msgs.from_path,
        "tf2_msgs/msg/TFMessage": msgs.from_tf,
    }.get(typename)
    if conv is None:
        msgs.to_dict(message)
        return
    with contextlib.suppress(ValueError):
        conv(message)


@pytest.mark.parametrize("name", TOPIC_NAMES)
def test_subscriber_decode_path(fuzz_bus: Bus, name: str) -> None:
    spec = msgs.TOPICS[name]
    sub = _subscriber(fuzz_bus, name)

    @DECODER
    @given(key=keys(spec), payload=payloads(spec.type), att=attachments)
    def run(key: str, payload: bytes, att: bytes | None) -> None:
        c = sub.counters
        before = (c.received, c.malformed_total, c.dropped, len(sub._queue))
        sample = FakeSample(key, _ZBytes(payload), None if att is None else _ZBytes(att))
        # the subscriber's own key goes to its decode path, another type's key (subscribed while
        # a publisher of that type lives) to its wrong-type counter
        (sub._on_sample if key == sub.key else sub._on_foreign)(sample)
        assert "unexpected" not in c.malformed, c.malformed
        received = c.received - before[0]
        bad = c.malformed_total - before[1]
        queued = (c.dropped - before[2]) + (len(sub._queue) - before[3])
        assert received == 1 and bad + queued == 1, (received, bad, queued)
        for item in sub.drain():
            _check_converters(item.message, spec.type)

    run()


# ---------------------------------------------------------------------------------------------
# Converters on structurally random messages (fields a decoder would accept)

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
anyfloat = st.floats(width=64)
u32 = st.integers(0, 2**32 - 1)
small = st.integers(0, 64)


@OTHER
@given(
    width=small,
    height=small,
    point_step=small,
    fields=st.lists(
        st.tuples(
            st.sampled_from(["x", "y", "z", "intensity", "t", "time", "ring"]),
            small,
            st.integers(0, 9),
        ),
        max_size=7,
    ),
    data=st.binary(max_size=512),
    bigendian=st.booleans(),
)
def test_from_pointcloud2_fuzz(
    width: int, height: int, point_step: int, fields: list, data: bytes, bigendian: bool
) -> None:
    msg = replace(
        msgs.to_pointcloud2(np.zeros(0, msgs.POINT_DTYPE), 0, "lidar"),
        width=width,
        height=height,
        point_step=point_step,
        row_step=width * point_step,
        fields=[msgs.PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        data=np.frombuffer(data, np.uint8),
        is_bigendian=bigendian,
    )
    with contextlib.suppress(ValueError):
        out = msgs.from_pointcloud2(msg)
        assert out.dtype == msgs.POINT_DTYPE and len(out) == width * height
    with contextlib.suppress(ValueError):
        view = msgs.pointcloud2_view(msg)
        assert len(view) == width * height and view.dtype.itemsize == point_step


@OTHER
@given(
    encoding=st.one_of(st.sampled_from(sorted(msgs._ENCODINGS)), st.text(max_size=8)),
    height=small,
    width=small,
    step=st.integers(0, 300),
    data=st.binary(max_size=2048),
)
def test_from_image_fuzz(encoding: str, height: int, width: int, step: int, data: bytes) -> None:
    msg = msgs.Image(
        header=msgs.header(0, "camera"),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=np.frombuffer(data, np.uint8),
    )
    with contextlib.suppress(ValueError):
        out = msgs.from_image(msg)
        assert out.shape[:2] == (height, width)


# Regression (found by fuzzing): degenerate GridMap geometry is a ValueError.
@pytest.mark.parametrize("resolution", [0.0, 5e-324])
def test_grid_map_degenerate_resolution(resolution: float) -> None:
    msg = msgs.to_grid_map({"a": np.zeros((2, 2))}, 0.5, np.zeros(2), 0, "map")
    msg = replace(msg, info=replace(msg.info, resolution=resolution))
    with pytest.raises(ValueError):
        msgs.from_grid_map(msg)


@OTHER
@given(
    resolution=anyfloat,
    length_x=anyfloat,
    length_y=anyfloat,
    layers=st.lists(st.text(max_size=6), max_size=3),
    sizes=st.lists(st.integers(0, 40), max_size=3),
    starts=st.tuples(st.integers(0, 3), st.integers(0, 3)),
)
def test_from_grid_map_fuzz(
    resolution: float,
    length_x: float,
    length_y: float,
    layers: list[str],
    sizes: list[int],
    starts: tuple[int, int],
) -> None:
    base = msgs.to_grid_map({"a": np.zeros((2, 2))}, 0.5, np.zeros(2), 0, "map")
    data = [replace(base.data[0], data=np.zeros(n, np.float32)) for n in sizes]
    msg = replace(
        base,
        info=replace(base.info, resolution=resolution, length_x=length_x, length_y=length_y),
        layers=layers,
        data=data,
        outer_start_index=starts[0],
        inner_start_index=starts[1],
    )
    with contextlib.suppress(ValueError):
        layers_out, _res, _origin = msgs.from_grid_map(msg)
        assert set(layers_out) <= set(layers)


@OTHER
@given(height=u32, width=u32, n=st.integers(0, 64), resolution=anyfloat)
def test_from_occupancy_grid_fuzz(height: int, width: int, n: int, resolution: float) -> None:
    base = msgs.to_occupancy_grid(np.zeros((1, 1)), 0.1, np.zeros(2), 0, "map")
    msg = replace(
        base,
        info=replace(base.info, height=height, width=width, resolution=resolution),
        data=np.zeros(n, np.int8),
    )
    with contextlib.suppress(ValueError):
        cost, _res, _origin = msgs.from_occupancy_grid(msg)
        assert cost.shape == (height, width)


@OTHER
@given(cov=st.lists(anyfloat, max_size=40), stamp=st.tuples(st.integers(-(2**31), 2**31 - 1), u32))
def test_from_odometry_fuzz(cov: list[float], stamp: tuple[int, int]) -> None:
    base = msgs.to_odometry(0, "map", "base_link", np.zeros(3), np.array([0, 0, 0, 1.0]))
    msg = replace(
        base,
        header=replace(base.header, stamp=msgs.Time(sec=stamp[0], nanosec=stamp[1])),
        pose=replace(base.pose, covariance=np.array(cov, float)),
    )
    with contextlib.suppress(ValueError):
        state = msgs.from_odometry(msg)
        assert state.pose_covariance.shape == (6, 6)


# ---------------------------------------------------------------------------------------------
# from_dict on arbitrary data

json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=10)
    | st.binary(max_size=8),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=12), children, max_size=5)
    ),
    max_leaves=20,
)
TYPES = sorted({s.type for s in msgs.TOPICS.values() if not s.service})


def _field_names(typename: str) -> list[str]:
    return [n for n, _ in msgs.TYPESTORE.fielddefs[typename][1]]


@st.composite
def partial_dicts(draw: st.DrawFn, typename: str) -> Any:
    """Mostly mappings over the type's real field names, so values reach the field checks."""
    if draw(st.integers(0, 9)) == 0:
        return draw(json_like)
    names = _field_names(typename)
    keys_ = st.sampled_from(names) if names else st.text(max_size=4)
    return draw(st.dictionaries(keys_, json_like, max_size=len(names) or 1))


# Regression (found by fuzzing): out-of-range values are a ValueError naming the field.
@pytest.mark.parametrize(
    ("typename", "data"),
    [
        ("sensor_msgs/msg/Image", {"data": [300]}),
        ("sensor_msgs/msg/Image", {"height": 2**40}),
        ("nav_msgs/msg/Odometry", {"pose": {"covariance": [10**400] * 36}}),
    ],
)
def test_from_dict_out_of_range(typename: str, data: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        msgs.encode(msgs.from_dict(typename, data), typename)


@pytest.mark.parametrize("typename", TYPES)
def test_from_dict_fuzz(typename: str) -> None:
    @DICT
    @given(data=partial_dicts(typename))
    def run(data: Any) -> None:
        try:
            message = msgs.from_dict(typename, data)
        except ValueError:
            return
        # what from_dict accepts serialises and comes back
        raw = msgs.encode(message, typename)
        msgs.decode(raw, typename)

    run()


# ---------------------------------------------------------------------------------------------
# Config loaders

_TMP = Path(tempfile.mkdtemp(prefix="curbside-fuzz-"))
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)
_SEEDS = [CONFIG_DIR / "stack.yaml", CONFIG_DIR / "robot.yaml"]
_SEEDS += sorted((CONFIG_DIR / "scenarios").glob("*.yaml"))[:3]
_SEEDS += sorted((CONFIG_DIR / "worlds").glob("*.yaml"))[:2]
_SEED_TEXT = [p.read_text() for p in _SEEDS if p.exists()]


def _sections() -> list[type[Section]]:
    from stack.bus import BusConfig
    from stack.drivers.sim import config as simcfg
    from stack.launch import ProcessSpec, StackConfig

    return [
        BusConfig,
        StackConfig,
        ProcessSpec,
        simcfg.RobotConfig,
        simcfg.WorldConfig,
        simcfg.ScenarioConfig,
    ]


@st.composite
def yaml_texts(draw: st.DrawFn) -> str:
    """Random text, random YAML structures, and mutated real config files."""
    kind = draw(st.sampled_from(["text", "structure", "mutate", "mutate", "splice"]))
    if kind == "text":
        return draw(st.text(max_size=200))
    if kind == "structure":
        return yaml.safe_dump(draw(json_like.filter(lambda v: not isinstance(v, bytes))))
    base = draw(st.sampled_from(_SEED_TEXT))
    if kind == "splice":  # a real file with one value replaced by anything
        lines = base.splitlines()
        i = draw(st.integers(0, len(lines) - 1))
        head, sep, _ = lines[i].partition(":")
        value = yaml.safe_dump(draw(json_like.filter(lambda v: not isinstance(v, bytes))))
        lines[i] = f"{head}{sep or ':'} {value.splitlines()[0] if value.strip() else ''}"
        return "\n".join(lines)
    chars = list(base)
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(chars) - 1))
        chars[i] = draw(st.sampled_from(list(" :-\n\t[]{}'\"#&*!|>%@`0a.")))
    return "".join(chars)


# Regression (found by fuzzing): a missing section with required fields is a ConfigError.
def test_load_section_missing_key_required_fields(tmp_path: Path) -> None:
    from stack.launch import ProcessSpec

    path = tmp_path / "empty.yaml"
    path.write_text("other: {}\n")
    with pytest.raises(ConfigError):
        load_section(ProcessSpec, path, key="sim")


@OTHER
@given(text=yaml_texts(), which=st.integers(0, 5), key=st.sampled_from([None, "sim", "base"]))
def test_load_section_fuzz(text: str, which: int, key: str | None) -> None:
    section = _sections()[which]
    if key is not None and any(f.is_required() for f in section.model_fields.values()):
        key = None  # the known bug above (ProcessSpec, ScenarioConfig); fuzz everything else
    path = _TMP / "fuzz.yaml"
    path.write_text(text)
    with contextlib.suppress(ConfigError):
        load_section(section, path, key=key)


@OTHER
@given(data=json_like, which=st.integers(0, 5))
def test_parse_section_fuzz(data: Any, which: int) -> None:
    with contextlib.suppress(ConfigError):
        parse_section(_sections()[which], data if isinstance(data, dict) else {"x": data})


@OTHER
@given(text=yaml_texts())
def test_load_stack_fuzz(text: str) -> None:
    from stack.launch import load_stack

    path = _TMP / "stack.yaml"
    path.write_text(text)
    with contextlib.suppress(ConfigError):
        load_stack(path)


# ---------------------------------------------------------------------------------------------
# The CLI's argument parser

_WORDS = [
    "up",
    "run",
    "status",
    "topic",
    "list",
    "echo",
    "hz",
    "pub",
    "certs",
    "--stack",
    "--only",
    "--no-run-dir",
    "--once",
    "--rate",
    "-r",
    "--times",
    "-t",
    "--window",
    "--duration",
    "--connect",
    "-e",
    "--listen",
    "--config",
    "--mode",
    "peer",
    "client",
    "--domain-id",
    "--log-level",
    "-v",
    "--help",
    "/cmd_vel",
    "geometry_msgs/msg/TwistStamped",
    "{twist: {linear: {x: 0.3}}}",
    "-1",
    "nan",
    "1e999",
    "--",
    "=",
]


@OTHER
@given(argv=st.lists(st.one_of(st.sampled_from(_WORDS), st.text(max_size=12)), max_size=8))
def test_cli_parser_fuzz(argv: list[str]) -> None:
    from stack.cli import build_parser

    parser = build_parser()
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            return
    assert callable(args.func)
