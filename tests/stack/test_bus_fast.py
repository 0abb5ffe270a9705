"""The bus's fast paths: the blob decoders and shared-memory publishing, with their fallbacks.

The fast decoders must give exactly what the generic rosbags decoder gives, and refuse exactly
what it refuses. Shared memory must carry large payloads bit for bit, and every case it cannot
serve (off, a pool too small, a payload under the threshold) must take the normal path.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stack import msgs
from stack.bus import Bus, BusConfig
from tests.waiting import wait_until

IMAGE = "sensor_msgs/msg/Image"
CLOUD = "sensor_msgs/msg/PointCloud2"
FUZZ = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)


def _same(a: Any, b: Any) -> bool:
    """Structural equality of decoded messages: same types, fields, array dtypes and bytes."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and a == b


def _verdict(fn: Any, raw: bytes) -> tuple[bool, Any]:
    try:
        return True, fn(raw)
    except Exception as exc:
        return False, exc


def _image(seed: int, h: int, w: int, encoding: str, frame: str) -> bytes:
    rng = np.random.default_rng(seed)
    dtype, ch = msgs._ENCODINGS[encoding]
    shape = (h, w, ch) if ch > 1 else (h, w)
    arr = rng.integers(0, 255, shape).astype(np.dtype(dtype))
    return bytes(msgs.encode(msgs.to_image(arr, seed * 1_000_003, frame, encoding), IMAGE))


def _cloud(seed: int, n: int, frame: str) -> bytes:
    rng = np.random.default_rng(seed)
    pts = msgs.points_array(rng.normal(size=(n, 3)).astype(np.float32), rng.random(n))
    return bytes(msgs.encode(msgs.to_pointcloud2(pts, seed * 7, frame), CLOUD))


frames = st.text(max_size=12)
encodings = st.sampled_from(sorted(msgs._ENCODINGS))


@FUZZ
@given(
    seed=st.integers(0, 10_000),
    h=st.integers(0, 9),
    w=st.integers(0, 9),
    encoding=encodings,
    frame=frames,
)
def test_image_decoder_equals_generic(seed: int, h: int, w: int, encoding: str, frame: str) -> None:
    raw = _image(seed, h, w, encoding, frame)
    fast = msgs.decoder(IMAGE)
    for _ in range(2):  # the second call reuses the remembered layout
        assert _same(fast(raw), msgs.decode(raw, IMAGE))


@FUZZ
@given(seed=st.integers(0, 10_000), n=st.integers(0, 50), frame=frames)
def test_cloud_decoder_equals_generic(seed: int, n: int, frame: str) -> None:
    raw = _cloud(seed, n, frame)
    fast = msgs.decoder(CLOUD)
    for _ in range(2):
        assert _same(fast(raw), msgs.decode(raw, CLOUD))


def test_cloud_with_foreign_layout_decodes_like_generic() -> None:
    # a ROS driver's cloud: other fields, padding, big point step
    fields = [
        msgs.PointField(name="x", offset=0, datatype=7, count=1),
        msgs.PointField(name="y", offset=4, datatype=7, count=1),
        msgs.PointField(name="z", offset=8, datatype=7, count=1),
        msgs.PointField(name="ring", offset=16, datatype=4, count=1),
        msgs.PointField(name="time", offset=20, datatype=8, count=1),
    ]
    data = np.arange(3 * 28, dtype=np.uint8)
    m = msgs.PointCloud2(
        header=msgs.header(5, "velodyne"),
        height=1,
        width=3,
        fields=fields,
        is_bigendian=False,
        point_step=28,
        row_step=84,
        data=data,
        is_dense=False,
    )
    raw = bytes(msgs.encode(m, CLOUD))
    fast = msgs.decoder(CLOUD)
    assert _same(fast(raw), msgs.decode(raw, CLOUD))
    assert _same(fast(raw), msgs.decode(raw, CLOUD))


def test_pointcloud2_view_follows_each_message_layout() -> None:
    """The view's dtype is cached by the PointFields' identities: alternating streams of two
    layouts, and a PointField replaced in a message's list, each get their own dtype."""
    native = np.zeros(4, msgs.POINT_DTYPE)
    native["x"] = np.arange(4)
    kitti = np.zeros(4, msgs.XYZI_DTYPE)
    kitti["intensity"] = 7
    raws = [bytes(msgs.encode(msgs.to_pointcloud2(p, 1, "l"), CLOUD)) for p in (native, kitti)]
    decoders = [msgs.decoder(CLOUD), msgs.decoder(CLOUD)]
    for _ in range(3):
        a, b = (dec(raw) for dec, raw in zip(decoders, raws, strict=True))
        assert msgs.pointcloud2_view(a).dtype == msgs.POINT_DTYPE
        assert list(msgs.pointcloud2_view(a)["x"]) == [0, 1, 2, 3]
        assert msgs.pointcloud2_view(b).dtype.names == msgs.XYZI_DTYPE.names
        assert list(msgs.pointcloud2_view(b)["intensity"]) == [7] * 4
    a = decoders[0](raws[0])
    msgs.pointcloud2_view(a)
    a.fields[4] = msgs.PointField(name="time", offset=16, datatype=7, count=1)
    assert msgs.pointcloud2_view(a).dtype.names == ("x", "y", "z", "intensity", "time")


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    which=st.sampled_from([IMAGE, CLOUD]),
    cut=st.integers(0, 400),
    flips=st.lists(st.tuples(st.integers(0, 160), st.integers(0, 255)), max_size=3),
    junk=st.binary(max_size=6),
)
def test_fast_decoders_refuse_what_generic_refuses(
    which: str, cut: int, flips: list[tuple[int, int]], junk: bytes
) -> None:
    good = _image(3, 4, 5, "rgb8", "cam") if which == IMAGE else _cloud(3, 6, "lidar")
    fast = msgs.decoder(which)
    fast(good)  # remember the good layout, so that damaged ones are checked against it
    raw = bytearray(good[: max(0, len(good) - cut)] + junk)
    for i, v in flips:
        if i < len(raw):
            raw[i] = v
    raw = bytes(raw)
    ok_fast, got_fast = _verdict(fast, raw)
    ok_gen, got_gen = _verdict(lambda r: msgs.decode(r, which), raw)
    assert ok_fast == ok_gen, (got_fast, got_gen)
    if ok_gen:
        assert _same(got_fast, got_gen)
    # and the raw hand-written decoder alone never accepts what the generic one refuses
    ok_raw, got_raw = _verdict(msgs._BlobDecoder(which).fast, raw)
    if ok_raw:
        assert ok_gen and _same(got_raw, got_gen)


def test_big_endian_goes_to_the_generic_decoder() -> None:
    raw = _image(1, 2, 2, "mono8", "cam")
    with pytest.raises(ValueError):
        msgs._BlobDecoder(IMAGE).fast(b"\x00\x00" + raw[2:])
    # the public decoder answers as the generic one does (here: it decodes as big-endian)
    ok_gen, got_gen = _verdict(lambda r: msgs.decode(r, IMAGE), b"\x00\x00" + raw[2:])
    ok_fast, got_fast = _verdict(msgs.decoder(IMAGE), b"\x00\x00" + raw[2:])
    assert ok_fast == ok_gen
    if ok_gen:
        assert _same(got_fast, got_gen)


# ---------------------------------------------------------------------------------------------
# Shared memory


def _loan_cloud(n: int, seed: int) -> msgs.Loan:
    loan = msgs.loan_pointcloud2(n, 123_456_789, "lidar")
    rng = np.random.default_rng(seed)
    loan.array[:] = msgs.points_array(rng.normal(size=(n, 3)).astype(np.float32), rng.random(n))
    return loan


def _exchange(
    endpoint: str, cfg_a: dict[str, Any], payload_of: Any, n_msgs: int = 3
) -> tuple[Any, list[tuple[bytes, bool]], list[Any]]:
    """Publish clouds from bus A to bus B; (A's pool, raw samples seen, decoded items)."""
    raw_seen: list[tuple[bytes, bool]] = []
    items: list[Any] = []
    with (
        Bus("shm_a", BusConfig(connect=[endpoint], **cfg_a)) as a,
        Bus("shm_b", BusConfig(connect=[endpoint])) as b,
    ):
        pub = a.publisher("/lidar/points")
        b.subscriber("/lidar/points", items.append)

        def on_raw(s: zenoh.Sample) -> None:
            raw_seen.append((s.payload.to_bytes(), s.payload.as_shm() is not None))

        zsub = b.session.declare_subscriber(pub.key, on_raw)
        assert wait_until(lambda: pub._pub.matching_status)
        time.sleep(0.3)
        sent = []
        for i in range(n_msgs):
            loan = _loan_cloud(2000 + i, i)
            sent.append(bytes(loan.buffer))
            payload_of(pub, loan)
            time.sleep(0.1)  # best effort (sensor QoS) may drop a sample sent into a full queue
        assert wait_until(lambda: len(items) >= n_msgs and len(raw_seen) >= n_msgs)
        zsub.undeclare()
        for (got, _), want in zip(raw_seen, sent, strict=False):
            assert got == want  # bit for bit
        for item, want in zip(items, sent, strict=False):
            assert _same(item.message, msgs.decode(want, CLOUD))
        return a.shm, raw_seen, items


def test_large_payloads_go_through_shared_memory(router_endpoint: str) -> None:
    pool, raw_seen, _ = _exchange(
        router_endpoint, {"shm_threshold_bytes": 1024}, lambda p, ln: p.publish_loan(ln)
    )
    assert pool is not None and pool.used == 3 and pool.fallbacks == 0
    assert all(shm for _, shm in raw_seen)


def test_payloads_under_the_threshold_skip_shared_memory(router_endpoint: str) -> None:
    pool, _, items = _exchange(
        router_endpoint, {"shm_threshold_bytes": 10**7}, lambda p, ln: p.publish_raw(ln.buffer)
    )
    assert pool is not None and pool.used == 0 and pool.fallbacks == 0 and len(items) == 3


def test_pool_too_small_falls_back(router_endpoint: str) -> None:
    pool, raw_seen, _ = _exchange(
        router_endpoint,
        {"shm_threshold_bytes": 1024, "shm_pool_bytes": 4096},
        lambda p, ln: p.publish_loan(ln),
    )
    assert pool is not None and pool.used == 0 and pool.fallbacks == 3
    assert len(raw_seen) == 3


def test_shm_off_has_no_pool(router_endpoint: str) -> None:
    pool, _, items = _exchange(router_endpoint, {"shm": False}, lambda p, ln: p.publish_loan(ln))
    assert pool is None and len(items) == 3


def test_session_without_shared_memory_has_no_pool(tmp_path: Any) -> None:
    conf = tmp_path / "noshm.json5"
    conf.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: false } },'
        " transport: { shared_memory: { enabled: false } } }"
    )
    with Bus("noshm", BusConfig(config_path=str(conf))) as bus:
        assert bus.shm is None


# ---------------------------------------------------------------------------------------------
# The blob encoder (remembered layouts) against the generic serialiser


@FUZZ
@given(
    seed=st.integers(0, 10_000),
    h=st.integers(0, 6),
    w=st.integers(0, 6),
    encoding=encodings,
    frame=frames,
    stamp_ns=st.integers(0, 2**31 * 10**9 - 1),
)
def test_image_encoder_equals_generic(
    seed: int, h: int, w: int, encoding: str, frame: str, stamp_ns: int
) -> None:
    dtype, ch = msgs._ENCODINGS[encoding]
    shape = (h, w, ch) if ch > 1 else (h, w)
    arr = np.random.default_rng(seed).integers(0, 255, shape).astype(np.dtype(dtype))
    m = msgs.to_image(arr, stamp_ns, frame, encoding)
    for _ in range(2):  # the second encode reuses the remembered layout
        assert bytes(msgs.encode(m, IMAGE)) == bytes(msgs.TYPESTORE.serialize_cdr(m, IMAGE))
        m = dataclasses.replace(m, header=msgs.header(stamp_ns // 3, frame))


@FUZZ
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(0, 40),
    frame=frames,
    dense=st.booleans(),
    stamp_ns=st.integers(0, 2**31 * 10**9 - 1),
)
def test_cloud_encoder_equals_generic(
    seed: int, n: int, frame: str, dense: bool, stamp_ns: int
) -> None:
    rng = np.random.default_rng(seed)
    pts = msgs.points_array(rng.normal(size=(n, 3)).astype(np.float32))
    m = dataclasses.replace(msgs.to_pointcloud2(pts, stamp_ns, frame), is_dense=dense)
    for _ in range(2):
        assert bytes(msgs.encode(m, CLOUD)) == bytes(msgs.TYPESTORE.serialize_cdr(m, CLOUD))
        m = dataclasses.replace(m, header=msgs.header(stamp_ns // 7, frame))


def test_encoder_refuses_what_generic_refuses() -> None:
    m = msgs.to_image(np.zeros((2, 2), np.uint8), 5, "cam", "mono8")
    msgs.encode(m, IMAGE)  # remember the good layout
    for bad in (
        dataclasses.replace(m, height=2.0),  # a float where uint32 is due
        dataclasses.replace(m, width=-1),
        dataclasses.replace(
            m, header=msgs.Header(stamp=msgs.Time(sec=2**31, nanosec=0), frame_id="c")
        ),
    ):
        with pytest.raises(Exception):  # noqa: B017 - the generic serialiser's own error
            msgs.TYPESTORE.serialize_cdr(bad, IMAGE)
        with pytest.raises(Exception):  # noqa: B017
            msgs.encode(bad, IMAGE)
