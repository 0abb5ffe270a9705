"""The bus: typed ROS 2 publishers, subscribers and services over Zenoh, in rmw_zenoh's format.

A ``Bus`` is one Zenoh session plus one ROS node identity. Everything it declares follows the
wire format of DESIGN §3 (the format rmw_zenoh_cpp uses on Jazzy and newer), so ROS 2 tools on
the same router see our nodes and topics and exchange messages with us:

- data key ``<domain>/<topic>/<pkg>::msg::dds_::<Msg>_/<RIHS01 hash>``;
- CDR payload with its encapsulation header (rosbags typestore);
- a 33-byte attachment ``<qqB16s``: sequence number, source timestamp (ns), 16, publisher gid;
- liveliness tokens under ``@ros2_lv`` for the node and each publisher, subscriber and service.

Receiving never raises on bad input: a sample without a valid attachment, a payload that does not
decode, or a sample of another type on the same topic is counted per kind, logged once per kind,
and skipped. Sensor streams queue in a ring (latest wins); commands in a FIFO.

Latency: samples are checked and decoded in Zenoh's callback, with no thread hand-off (a
callback subscriber gets the message on that thread; a queue subscriber's ``recv`` wakes on it).
Payloads of ``BusConfig.shm_threshold_bytes`` (64 KiB) or more are published through Zenoh shared
memory when the session has it enabled, so a subscriber on the same host maps the bytes rather
than reading them through a socket; without it, or for a remote peer, the same bytes go as usual.
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import itertools
import json
import logging
import os
import re
import secrets
import struct
import threading
import time
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from pydantic import Field

from stack import msgs
from stack.config import ConfigError, Section
from stack.faults import fault_for
from stack.paths import CONFIG_DIR

__all__ = [
    "Bus",
    "BusConfig",
    "Client",
    "GraphEntity",
    "Publisher",
    "PublisherWatch",
    "Service",
    "ServiceError",
    "Subscriber",
    "attachment",
    "data_key",
    "dds_type_name",
    "graph",
    "liveliness_token",
    "parse_attachment",
]

log = logging.getLogger(__name__)

ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_SIZE = ATTACHMENT.size
_unpack_attachment = ATTACHMENT.unpack
ADMIN_SPACE = "@ros2_lv"
DEFAULT_ZENOH_CONFIG = CONFIG_DIR / "zenoh.json5"


class BusConfig(Section):
    """How a process joins the bus. Defaults: a peer connecting to a router on loopback."""

    config_path: str | None = None  # zenoh json5; None -> config/zenoh.json5
    connect: list[str] = Field(default_factory=list)  # overrides connect/endpoints when set
    listen: list[str] = Field(default_factory=list)  # overrides listen/endpoints when set
    mode: str | None = Field(None, pattern="^(peer|client|router)$")
    domain_id: int = Field(0, ge=0, le=232)
    namespace: str = ""
    # Payloads of at least shm_threshold_bytes are published through Zenoh shared memory when
    # the session has it enabled (transport/shared_memory/enabled): one copy into the pool,
    # none through the socket. Peers without it (another host, no shm) get the bytes as usual.
    shm: bool = True
    shm_threshold_bytes: int = Field(64 * 1024, ge=0)
    shm_pool_bytes: int = Field(32 * 1024 * 1024, gt=0)


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The zenoh Config of ``cfg``: the json5 file, then the command-line overrides."""
    path = Path(cfg.config_path) if cfg.config_path else DEFAULT_ZENOH_CONFIG
    if not path.exists():
        raise ConfigError(f"{path}: zenoh config file not found")
    try:
        conf = zenoh.Config.from_file(str(path))
        if cfg.mode:
            conf.insert_json5("mode", json.dumps(cfg.mode))
        if cfg.connect:
            conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
        if cfg.listen:
            conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    except zenoh.ZError as exc:
        raise ConfigError(f"{path}: invalid zenoh config: {exc}") from exc
    return conf


def add_bus_arguments(parser: Any) -> None:
    """The zenoh examples' flags: --connect, --listen, --config, --mode."""
    g = parser.add_argument_group("bus")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT")
    g.add_argument("-c", "--config", dest="zenoh_config", default=None, metavar="FILE")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], default=None)
    g.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")))


def bus_config_from_args(args: Any) -> BusConfig:
    from stack.config import parse_section

    return parse_section(
        BusConfig,
        {
            "config_path": args.zenoh_config,
            "connect": args.connect,
            "listen": args.listen,
            "mode": args.mode,
            "domain_id": args.domain_id,
        },
        "command line",
    )


# ---------------------------------------------------------------------------------------------
# Wire format (pure functions, tested against DESIGN §3)


def dds_type_name(typename: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_``."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def _mangle(name: str) -> str:
    """rmw_zenoh writes '/' inside names as '%', and an empty part as '%'."""
    return name.replace("/", "%") or "%"


def data_key(domain_id: int, topic: str, typename: str, type_hash: str) -> str:
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash}"


def liveliness_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    topic: str | None = None,
    typename: str | None = None,
    type_hash: str | None = None,
    qos: str | None = None,
) -> str:
    """A graph liveliness key; ``kind`` NN (node), MP, MS, SS or SC."""
    parts = [
        ADMIN_SPACE,
        str(domain_id),
        zid,
        str(node_id),
        str(entity_id),
        kind,
        "%",  # enclave
        _mangle(namespace),
        node,
    ]
    if kind != "NN":
        assert topic and typename and type_hash and qos
        parts += [_mangle(topic), dds_type_name(typename), type_hash, qos]
    return "/".join(parts)


def publisher_tokens_key(domain_id: int, topic: str) -> str:
    """The liveliness key expression matching every publisher token (``MP``) of ``topic``."""
    return f"{ADMIN_SPACE}/{domain_id}/*/*/*/MP/*/*/*/{_mangle(topic)}/**"


def attachment(seq: int, source_ts_ns: int, gid: bytes) -> bytes:
    return ATTACHMENT.pack(seq, source_ts_ns, 16, gid)


def parse_attachment(raw: bytes | None) -> tuple[int, int, bytes]:
    """(seq, source_ts_ns, gid); raises ``ValueError`` when absent or malformed."""
    if raw is None:
        raise ValueError("no attachment")
    if len(raw) != ATTACHMENT.size:
        raise ValueError(f"attachment is {len(raw)} bytes, expected {ATTACHMENT.size}")
    seq, ts, n, gid = ATTACHMENT.unpack(raw)
    if n != 16:
        raise ValueError(f"attachment gid length {n}, expected 16")
    return seq, ts, gid


# ---------------------------------------------------------------------------------------------
# Counters shared by subscribers and services


@dataclass
class Counters:
    received: int = 0
    delivered: int = 0
    dropped: int = 0  # ring/FIFO overflow
    malformed: dict[str, int] = field(default_factory=dict)  # by kind

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())


class _BadInput:
    """Counts bad input by kind and logs the first of each kind (DESIGN §7)."""

    def __init__(self, counters: Counters, what: str) -> None:
        self.counters = counters
        self.what = what
        self._lock = threading.Lock()

    def __call__(self, kind: str, detail: str) -> None:
        with self._lock:
            n = self.counters.malformed.get(kind, 0) + 1
            self.counters.malformed[kind] = n
        if n == 1:
            log.warning(
                "%s: skipping %s sample (%s); further ones are counted", self.what, kind, detail
            )


# ---------------------------------------------------------------------------------------------
# Entities


def publisher_options(qos: msgs.QoS) -> dict[str, Any]:
    """The zenoh publisher options of a topic's QoS (also the bench's raw baseline).

    Reliable topics wait for the link rather than lose samples; best-effort ones drop. Sensor
    streams (ring QoS) are ``express``: sent at once, not held back for batching.
    """
    reliable = qos.reliability is msgs.Reliability.RELIABLE
    return {
        "congestion_control": zenoh.CongestionControl.BLOCK
        if reliable
        else zenoh.CongestionControl.DROP,
        "express": qos.ring,
    }


class _ShmPool:
    """One bus's Zenoh shared-memory pool for large payloads, created on first use.

    A payload is copied once into a pool buffer and published as that buffer: a subscriber on
    the same host maps it instead of reading it through the socket. Whenever shared memory
    cannot serve (no ``zenoh.shm`` in the wheel, a failed pool, a full pool, a payload larger
    than the pool) ``copy_in`` returns None and the caller publishes the bytes as usual.
    """

    def __init__(self, pool_bytes: int) -> None:
        self.pool_bytes = pool_bytes
        self.used = 0  # samples published from the pool
        self.fallbacks = 0  # large samples that went the normal way
        self._provider: Any = None
        self._policy: Any = None
        self._broken = False
        self._lock = threading.Lock()

    def _open(self) -> bool:
        with self._lock:
            if self._provider is None and not self._broken:
                try:
                    import zenoh.shm as zshm

                    self._provider = zshm.ShmProvider.default_backend(self.pool_bytes)
                    # collect buffers the subscribers have released, then defragment, then fail
                    self._policy = zshm.GarbageCollect(zshm.JustAlloc(), zshm.Defragment())
                except Exception as exc:
                    self._broken = True
                    log.info("no zenoh shared memory (%s); large payloads use the socket", exc)
            return self._provider is not None

    def copy_in(self, payload: bytes | bytearray) -> Any:
        """A ``zenoh.shm.ZShmMut`` holding ``payload``, or None when shared memory cannot."""
        if (self._provider is None and not self._open()) or len(payload) > self.pool_bytes:
            self.fallbacks += 1
            return None
        try:
            buf = self._provider.alloc(len(payload), self._policy)
        except zenoh.ZError:
            self.fallbacks += 1  # pool full: subscribers still hold its buffers
            return None
        buf[:] = payload
        self.used += 1
        return buf


class Publisher:
    """Publishes one registry topic. ``publish`` serialises once and hands the bytes to Zenoh.

    Payloads of at least ``BusConfig.shm_threshold_bytes`` go through the bus's shared-memory
    pool when it has one (see ``_ShmPool``); the wire bytes are the same either way.
    """

    def __init__(self, bus: Bus, spec: msgs.TopicSpec, entity_id: int) -> None:
        self.spec = spec
        self.type_hash = msgs.ros_type_hash(spec.type)
        self.key = data_key(bus.domain_id, spec.name, spec.type, self.type_hash)
        self.gid = secrets.token_bytes(16)
        self._seq = itertools.count(1)
        self.options = publisher_options(spec.qos)
        self._pub = bus.session.declare_publisher(self.key, **self.options)
        self._shm = bus.shm
        self._shm_min = bus.cfg.shm_threshold_bytes
        self.token_key = bus.entity_token(entity_id, "MP", spec)
        self._token = bus.session.liveliness().declare_token(self.token_key)
        self.count = 0
        self._fault = fault_for(spec.name)  # None unless CURBSIDE_FAULTS arms this topic

    def publish(self, message: Any, source_ts_ns: int | None = None) -> None:
        payload = msgs.encode(message, self.spec.type).obj
        self.publish_raw(payload, source_ts_ns)

    def publish_loan(self, loan: msgs.Loan, source_ts_ns: int | None = None) -> None:
        """Publish a message serialised in place (``msgs.loan_*``): no copy on our side.

        With shared memory the buffer is copied once into the pool (zenoh-python's pool buffers
        cannot be written through numpy, so the loan cannot live there); without, Zenoh copies
        it into its own send buffers.
        """
        if loan.typename != self.spec.type:
            raise TypeError(f"{self.spec.name} carries {self.spec.type}, not {loan.typename}")
        if self._fault is not None or source_ts_ns is None:
            self.publish_raw(loan.buffer, source_ts_ns)
        else:
            self._put(loan.buffer, source_ts_ns)

    def publish_raw(self, payload: bytes | bytearray, source_ts_ns: int | None = None) -> None:
        """Publish already-serialised CDR bytes (replay, benchmarks, fault injection)."""
        ts = time.time_ns() if source_ts_ns is None else source_ts_ns
        if self._fault is not None and self._fault.intercept(self._put, payload, ts):
            return
        self._put(payload, ts)

    def _put(self, payload: bytes | bytearray, ts: int) -> None:
        att = ATTACHMENT.pack(next(self._seq), ts, 16, self.gid)
        if self._shm is not None and len(payload) >= self._shm_min:
            buf = self._shm.copy_in(payload)
            if buf is not None:
                self._pub.put(buf, attachment=att)
                self.count += 1
                return
        self._pub.put(payload, attachment=att)
        self.count += 1

    def close(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


@dataclass
class Received:
    """A decoded sample with its wire metadata."""

    message: Any
    seq: int
    source_ts_ns: int
    gid: bytes
    receive_ns: int


class Subscriber:
    """Receives one registry topic, decoded.

    With ``callback`` each good sample is delivered on Zenoh's thread as it arrives. Without,
    samples queue: a ring of ``depth`` (latest wins) for sensor/state QoS, a FIFO otherwise, and
    ``recv``/``try_recv``/``drain`` take them. Bad samples are counted and skipped either way.
    """

    def __init__(
        self,
        bus: Bus,
        spec: msgs.TopicSpec,
        entity_id: int,
        callback: Callable[[Received], None] | None = None,
        depth: int | None = None,
    ) -> None:
        self.spec = spec
        self.type_hash = msgs.ros_type_hash(spec.type)
        self.key = data_key(bus.domain_id, spec.name, spec.type, self.type_hash)
        self._dds_type = dds_type_name(spec.type)
        self._decode = msgs.decoder(spec.type)
        self.counters = Counters()
        self._bad = _BadInput(self.counters, f"{bus.node_name} {spec.name}")
        self._callback = callback
        self._ring = spec.qos.ring
        self._depth = depth or (spec.qos.depth if self._ring else 1000)
        self._queue: collections.deque[Received] = collections.deque()
        self._cond = threading.Condition()
        self.last_receive_ns: int | None = None
        # Exactly our key, as rmw_zenoh subscribes: samples of another type never match it, and
        # the hot path needs no key check. Publishers of another type on this topic are found
        # by their liveliness tokens instead: while one is alive its key is subscribed too, and
        # its samples are counted as wrong-type rather than missed silently.
        self._sub = bus.session.declare_subscriber(self.key, self._on_sample)
        self._foreign = _ForeignPublishers(bus, spec, self._dds_type, self.type_hash)
        self._foreign.on_sample = self._on_foreign
        self.token_key = bus.entity_token(entity_id, "MS", spec)
        self._token = bus.session.liveliness().declare_token(self.token_key)

    @property
    def foreign_publishers(self) -> int:
        """Live publishers of another type (or type hash) on this topic."""
        return self._foreign.alive

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # The hot path, run on Zenoh's thread for every sample: one key comparison, one
        # attachment read, one decode, the delivery inline. It runs with cold caches (a sample
        # every 10-100 ms), where each Python call and lookup costs microseconds.
        try:
            self.counters.received += 1
            att = sample.attachment
            raw_att = att.to_bytes() if att is not None else None
            if raw_att is None or len(raw_att) != ATTACHMENT_SIZE:
                self._bad_attachment(raw_att)
                return
            seq, ts, n, gid = _unpack_attachment(raw_att)
            if n != 16:
                self._bad_attachment(raw_att)
                return
            try:
                message = self._decode(sample.payload.to_bytes())
            except Exception as exc:
                self._bad("undecodable", f"{type(exc).__name__}: {exc}")
                return
            now = time.time_ns()
            item = Received(message, seq, ts, gid, now)
            self.last_receive_ns = now
            if self._callback is not None:
                self.counters.delivered += 1
                self._callback(item)
            else:
                self._enqueue(item)
        except Exception as exc:  # never let a callback kill Zenoh's thread
            self._bad("unexpected", f"{type(exc).__name__}: {exc}")

    def _on_foreign(self, sample: zenoh.Sample) -> None:
        """A sample of a publisher of another type on this topic: counted, never decoded."""
        try:
            self.counters.received += 1
            type_part, hash_part = str(sample.key_expr).rsplit("/", 2)[-2:]
            self._bad("wrong-type", f"got {type_part}/{hash_part}, expected {self._dds_type}")
        except Exception as exc:
            self._bad("unexpected", f"{type(exc).__name__}: {exc}")

    def _bad_attachment(self, raw: bytes | None) -> None:
        try:
            parse_attachment(raw)
            detail = "malformed attachment"
        except ValueError as exc:
            detail = str(exc)
        self._bad("no-attachment", detail)

    def _enqueue(self, item: Received) -> None:
        with self._cond:
            if len(self._queue) >= self._depth:
                self._queue.popleft()
                self.counters.dropped += 1
            self._queue.append(item)
            self._cond.notify()

    def recv(self, timeout_s: float | None = None) -> Received | None:
        """The oldest queued sample, waiting up to ``timeout_s``; None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._queue, timeout=timeout_s):
                return None
            self.counters.delivered += 1
            return self._queue.popleft()

    def try_recv(self) -> Received | None:
        return self.recv(timeout_s=0)

    def latest(self) -> Received | None:
        """The newest queued sample, discarding older ones."""
        with self._cond:
            if not self._queue:
                return None
            item = self._queue.pop()
            self.counters.dropped += len(self._queue)
            self._queue.clear()
            self.counters.delivered += 1
            return item

    def drain(self) -> Iterator[Received]:
        while (item := self.try_recv()) is not None:
            yield item

    def close(self) -> None:
        self._token.undeclare()
        self._foreign.close()
        self._sub.undeclare()


_TOKEN_TYPE = re.compile(r"[A-Za-z0-9_]+::[A-Za-z0-9_]+::dds_::[A-Za-z0-9_]+_")
_TOKEN_HASH = re.compile(r"[A-Za-z0-9_]+")


class _ForeignPublishers:
    """Publishers of another type on one topic, from their liveliness tokens; their keys are
    subscribed while they live, so a subscriber can count their samples (``on_sample``).

    A token names the type and type hash its publisher puts under; anything in those parts
    that is not a plain type name or hash (a wildcard, say) is ignored, never subscribed.
    """

    def __init__(self, bus: Bus, spec: msgs.TopicSpec, dds_type: str, type_hash: str) -> None:
        self._session = bus.session
        self._what = f"{bus.node_name} {spec.name}"
        self._prefix = f"{bus.domain_id}/{spec.name.strip('/')}"
        self._ours = (dds_type, type_hash)
        self.on_sample: Callable[[zenoh.Sample], None] = lambda sample: None
        self._lock = threading.Lock()
        self._subs: dict[str, tuple[Any, set[str]]] = {}  # data key -> (subscriber, tokens)
        self._closed = False
        key = publisher_tokens_key(bus.domain_id, spec.name)
        self._watch = self._session.liveliness().declare_subscriber(
            key, self._on_token, history=True
        )

    @property
    def alive(self) -> int:
        with self._lock:
            return sum(len(tokens) for _, tokens in self._subs.values())

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            token = str(sample.key_expr)
            parts = token.split("/")
            if len(parts) < 13:
                return
            type_part, hash_part = parts[10], parts[11]
            if (type_part, hash_part) == self._ours:
                return
            if not (_TOKEN_TYPE.fullmatch(type_part) and _TOKEN_HASH.fullmatch(hash_part)):
                log.warning(
                    "%s: ignoring a publisher token with an odd type: %s", self._what, token
                )
                return
            key = f"{self._prefix}/{type_part}/{hash_part}"
            if sample.kind == zenoh.SampleKind.PUT:
                self._add(key, token, type_part)
            else:
                self._remove(key, token)
        except Exception as exc:  # never let a token kill Zenoh's thread
            log.warning("%s: bad publisher token (%s: %s)", self._what, type(exc).__name__, exc)

    def _add(self, key: str, token: str, type_part: str) -> None:
        with self._lock:
            if self._closed:
                return
            if key not in self._subs:
                log.warning(
                    "%s: a publisher of %s appeared on this topic; its samples are counted as "
                    "wrong-type, never delivered",
                    self._what,
                    type_part,
                )
                sub = self._session.declare_subscriber(key, lambda s: self.on_sample(s))
                self._subs[key] = (sub, set())
            self._subs[key][1].add(token)

    def _remove(self, key: str, token: str) -> None:
        with self._lock:
            entry = self._subs.get(key)
            if entry is None:
                return
            entry[1].discard(token)
            if not entry[1]:
                del self._subs[key]
                with contextlib.suppress(Exception):
                    entry[0].undeclare()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            subs = [sub for sub, _ in self._subs.values()]
            self._subs.clear()
        for sub in [self._watch, *subs]:
            with contextlib.suppress(Exception):
                sub.undeclare()


class ServiceError(RuntimeError):
    """A service call failed: no server, a timeout, or an error reply."""


class Service:
    """Serves one registry service as a Zenoh queryable; ``handler(request) -> response``."""

    def __init__(
        self, bus: Bus, spec: msgs.TopicSpec, entity_id: int, handler: Callable[[Any], Any]
    ) -> None:
        self.spec = spec
        self.type_hash = msgs.ros_type_hash(spec.type)
        self.key = data_key(bus.domain_id, spec.name, spec.type, self.type_hash)
        self.counters = Counters()
        self._bad = _BadInput(self.counters, f"{bus.node_name} {spec.name}")
        self._handler = handler
        self._q = bus.session.declare_queryable(self.key, self._on_query, complete=True)
        self.token_key = bus.entity_token(entity_id, "SS", spec)
        self._token = bus.session.liveliness().declare_token(self.token_key)

    def _on_query(self, query: zenoh.Query) -> None:
        self.counters.received += 1
        try:
            seq, _ts, gid = parse_attachment(
                query.attachment.to_bytes() if query.attachment is not None else None
            )
        except ValueError as exc:
            self._bad("no-attachment", str(exc))
            query.reply_err(f"bad request attachment: {exc}")
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = msgs.decode(payload, f"{self.spec.type}_Request")
        except Exception as exc:
            self._bad("undecodable", f"{type(exc).__name__}: {exc}")
            query.reply_err(f"undecodable request: {type(exc).__name__}")
            return
        try:
            response = self._handler(request)
            out = msgs.encode(response, f"{self.spec.type}_Response").obj
        except Exception as exc:
            self._bad("handler-error", f"{type(exc).__name__}: {exc}")
            query.reply_err(f"service error: {type(exc).__name__}: {exc}")
            return
        self.counters.delivered += 1
        query.reply(self.key, out, attachment=attachment(seq, time.time_ns(), gid))

    def close(self) -> None:
        self._token.undeclare()
        self._q.undeclare()


class Client:
    """Calls one registry service."""

    def __init__(self, bus: Bus, spec: msgs.TopicSpec, entity_id: int) -> None:
        self.spec = spec
        self.type_hash = msgs.ros_type_hash(spec.type)
        self.key = data_key(bus.domain_id, spec.name, spec.type, self.type_hash)
        self._session = bus.session
        self._gid = secrets.token_bytes(16)
        self._seq = itertools.count(1)
        self.token_key = bus.entity_token(entity_id, "SC", spec)
        self._token = bus.session.liveliness().declare_token(self.token_key)

    def request(self, **fields: Any) -> Any:
        return msgs.msg_class(f"{self.spec.type}_Request")(**fields)

    def call(self, request: Any, timeout_s: float = 5.0) -> Any:
        payload = msgs.encode(request, f"{self.spec.type}_Request").obj
        seq = next(self._seq)
        replies = self._session.get(
            self.key,
            payload=payload,
            attachment=attachment(seq, time.time_ns(), self._gid),
            timeout=timeout_s,
            target=zenoh.QueryTarget.ALL_COMPLETE,
        )
        for reply in replies:
            if reply.ok is None:
                raise ServiceError(f"{self.spec.name}: {reply.err.payload.to_string()}")
            return msgs.decode(reply.ok.payload.to_bytes(), f"{self.spec.type}_Response")
        raise ServiceError(f"{self.spec.name}: no reply within {timeout_s:g} s (is a server up?)")

    def close(self) -> None:
        self._token.undeclare()


# ---------------------------------------------------------------------------------------------
# The bus


class Bus:
    """One Zenoh session with one ROS node identity. Use as a context manager."""

    def __init__(self, node_name: str, cfg: BusConfig | None = None) -> None:
        cfg = cfg or BusConfig()
        self.cfg = cfg
        self.node_name = node_name
        self.domain_id = cfg.domain_id
        self.namespace = cfg.namespace
        conf = zenoh_config(cfg)
        self.shm = _ShmPool(cfg.shm_pool_bytes) if cfg.shm and _shm_enabled(conf) else None
        self.session = zenoh.open(conf)
        self.zid = str(self.session.zid())
        self._ids = itertools.count(0)
        self.node_id = next(self._ids)
        self._entities: list[Any] = []
        self.node_token_key = liveliness_token(
            self.domain_id, self.zid, self.node_id, self.node_id, "NN", self.namespace, node_name
        )
        self._node_token = self.session.liveliness().declare_token(self.node_token_key)
        self._closed = False
        _OPEN_BUSES.add(self)

    def entity_token(self, entity_id: int, kind: str, spec: msgs.TopicSpec) -> str:
        return liveliness_token(
            self.domain_id,
            self.zid,
            self.node_id,
            entity_id,
            kind,
            self.namespace,
            self.node_name,
            spec.name,
            spec.type,
            msgs.ros_type_hash(spec.type),
            spec.qos.liveliness_string(),
        )

    def _add(self, entity: Any) -> Any:
        self._entities.append(entity)
        return entity

    def publisher(self, spec: msgs.TopicSpec | str) -> Publisher:
        return self._add(Publisher(self, _spec(spec), next(self._ids)))

    def subscriber(
        self,
        spec: msgs.TopicSpec | str,
        callback: Callable[[Received], None] | None = None,
        depth: int | None = None,
    ) -> Subscriber:
        return self._add(Subscriber(self, _spec(spec), next(self._ids), callback, depth))

    def service(self, spec: msgs.TopicSpec | str, handler: Callable[[Any], Any]) -> Service:
        return self._add(Service(self, _spec(spec), next(self._ids), handler))

    def client(self, spec: msgs.TopicSpec | str) -> Client:
        return self._add(Client(self, _spec(spec), next(self._ids)))

    def close(self) -> None:
        """Undeclare everything and close the session; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        _OPEN_BUSES.discard(self)
        for entity in reversed(self._entities):
            with contextlib.suppress(Exception):
                entity.close()
        self._entities.clear()
        with contextlib.suppress(Exception):
            self._node_token.undeclare()
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# Sessions still open when the interpreter exits. zenoh-python runs each Python callback on a
# thread of its own that is not a daemon, and that thread ends only when its subscriber is
# undeclared: a session left open (an uncaught error anywhere in a process, a failed test)
# would hang the interpreter's exit for good, waiting on those threads. So open sessions are
# closed at exit, before the interpreter joins its threads (``threading._register_atexit``
# runs there; ``atexit`` would run after the join, too late).
_OPEN_BUSES: weakref.WeakSet[Bus] = weakref.WeakSet()


def _close_open_buses() -> None:
    for bus in list(_OPEN_BUSES):
        try:
            bus.close()
        except Exception as exc:  # exiting anyway: say so, and close the rest
            log.warning("closing bus %s at exit: %s: %s", bus.node_name, type(exc).__name__, exc)


_register_at_exit = getattr(threading, "_register_atexit", atexit.register)
_register_at_exit(_close_open_buses)


def _shm_enabled(conf: zenoh.Config) -> bool:
    """Whether a session of ``conf`` exchanges shared memory (zenoh's default: yes)."""
    try:
        raw = conf.get_json("transport/shared_memory/enabled")
    except zenoh.ZError:
        return False
    return bool(json.loads(raw)) if raw else False


def _spec(spec: msgs.TopicSpec | str) -> msgs.TopicSpec:
    return msgs.topic(spec) if isinstance(spec, str) else spec


# ---------------------------------------------------------------------------------------------
# The ROS graph, from liveliness tokens


@dataclass(frozen=True)
class GraphEntity:
    kind: str  # NN, MP, MS, SS, SC
    zid: str
    node: str
    namespace: str
    topic: str | None = None
    type: str | None = None


def parse_token(key: str) -> GraphEntity | None:
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE:
        return None
    kind, ns, node = parts[5], parts[7], parts[8]
    ns = "" if ns == "%" else ns.replace("%", "/")
    if kind == "NN":
        return GraphEntity(kind, parts[2], node, ns)
    if len(parts) < 13:
        return None
    topic = parts[9].replace("%", "/")
    t = parts[10]
    with contextlib.suppress(ValueError):
        pkg, kindpart, _dds, name = t.split("::")
        t = f"{pkg}/{kindpart}/{name.rstrip('_')}"
    return GraphEntity(kind, parts[2], node, ns, topic, t)


def graph(bus: Bus, domain_id: int | None = None, timeout_s: float = 1.0) -> list[GraphEntity]:
    """Every node and endpoint that has a liveliness token on the bus."""
    dom = bus.domain_id if domain_id is None else domain_id
    out = []
    for reply in bus.session.liveliness().get(f"{ADMIN_SPACE}/{dom}/**", timeout=timeout_s):
        if reply.ok is not None:
            ent = parse_token(str(reply.ok.key_expr))
            if ent is not None:
                out.append(ent)
    return out


class PublisherWatch:
    """The live publishers of one topic, from their liveliness tokens.

    A process that dies (even by ``kill -9``) loses its session, and the router drops its tokens
    at once; a subscriber learns that here in milliseconds, long before its input goes stale.
    ``on_change(alive)`` runs on the session's thread with the new count. ``lost`` is true once
    a publisher was seen and none is left. Closed with its bus.
    """

    def __init__(
        self, bus: Bus, topic: str, on_change: Callable[[int], None] | None = None
    ) -> None:
        self.topic = topic
        self._keys: set[str] = set()
        self._lock = threading.Lock()
        self._on_change = on_change
        self.seen = False
        self.losses = 0
        key = publisher_tokens_key(bus.domain_id, topic)
        self._sub = bus.session.liveliness().declare_subscriber(key, self._on_token, history=True)
        bus._add(self)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            before = len(self._keys)
            if sample.kind == zenoh.SampleKind.PUT:
                self._keys.add(key)
                self.seen = True
            else:
                self._keys.discard(key)
            alive = len(self._keys)
            if before and not alive:
                self.losses += 1
        if alive != before and self._on_change is not None:
            self._on_change(alive)

    @property
    def alive(self) -> int:
        return len(self._keys)

    @property
    def lost(self) -> bool:
        return self.seen and not self._keys

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
