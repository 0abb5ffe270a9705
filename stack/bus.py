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
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import logging
import os
import secrets
import struct
import threading
import time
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


class Publisher:
    """Publishes one registry topic. ``publish`` serialises once and hands the bytes to Zenoh."""

    def __init__(self, bus: Bus, spec: msgs.TopicSpec, entity_id: int) -> None:
        self.spec = spec
        self.type_hash = msgs.ros_type_hash(spec.type)
        self.key = data_key(bus.domain_id, spec.name, spec.type, self.type_hash)
        self.gid = secrets.token_bytes(16)
        self._seq = itertools.count(1)
        reliable = spec.qos.reliability is msgs.Reliability.RELIABLE
        self._pub = bus.session.declare_publisher(
            self.key,
            # reliable topics wait for the link rather than lose samples; best effort drops
            congestion_control=zenoh.CongestionControl.BLOCK
            if reliable
            else zenoh.CongestionControl.DROP,
            express=spec.qos.ring,
        )
        self.token_key = bus.entity_token(entity_id, "MP", spec)
        self._token = bus.session.liveliness().declare_token(self.token_key)
        self.count = 0
        self._fault = fault_for(spec.name)  # None unless CURBSIDE_FAULTS arms this topic

    def publish(self, message: Any, source_ts_ns: int | None = None) -> None:
        payload = msgs.encode(message, self.spec.type).obj
        self.publish_raw(payload, source_ts_ns)

    def publish_loan(self, loan: msgs.Loan, source_ts_ns: int | None = None) -> None:
        """Publish a message serialised in place (``msgs.loan_*``): no copy on our side."""
        if loan.typename != self.spec.type:
            raise TypeError(f"{self.spec.name} carries {self.spec.type}, not {loan.typename}")
        self.publish_raw(loan.buffer, source_ts_ns)

    def publish_raw(self, payload: bytes | bytearray, source_ts_ns: int | None = None) -> None:
        """Publish already-serialised CDR bytes (replay, benchmarks, fault injection)."""
        ts = time.time_ns() if source_ts_ns is None else source_ts_ns
        if self._fault is not None and self._fault.intercept(self._put, payload, ts):
            return
        self._put(payload, ts)

    def _put(self, payload: bytes | bytearray, ts: int) -> None:
        self._pub.put(payload, attachment=attachment(next(self._seq), ts, self.gid))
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
        self.counters = Counters()
        self._bad = _BadInput(self.counters, f"{bus.node_name} {spec.name}")
        self._callback = callback
        self._ring = spec.qos.ring
        self._depth = depth or (spec.qos.depth if self._ring else 1000)
        self._queue: collections.deque[Received] = collections.deque()
        self._cond = threading.Condition()
        self.last_receive_ns: int | None = None
        # The wildcard on type and hash lets samples of another type on this topic be seen and
        # counted as such rather than silently missed.
        pattern = f"{bus.domain_id}/{spec.name.strip('/')}/*/*"
        self._sub = bus.session.declare_subscriber(pattern, self._on_sample)
        self.token_key = bus.entity_token(entity_id, "MS", spec)
        self._token = bus.session.liveliness().declare_token(self.token_key)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._handle(sample)
        except Exception as exc:  # never let a callback kill Zenoh's thread
            self._bad("unexpected", f"{type(exc).__name__}: {exc}")

    def _handle(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        type_part, hash_part = key.rsplit("/", 2)[-2:]
        if "::dds_::" not in type_part:
            return  # another topic whose name merely extends ours
        self.counters.received += 1
        if type_part != self._dds_type or hash_part != self.type_hash:
            self._bad("wrong-type", f"got {type_part}/{hash_part}")
            return
        try:
            seq, ts, gid = parse_attachment(
                sample.attachment.to_bytes() if sample.attachment is not None else None
            )
        except ValueError as exc:
            self._bad("no-attachment", str(exc))
            return
        raw = sample.payload.to_bytes()
        try:
            message = msgs.decode(raw, self.spec.type)
        except Exception as exc:
            self._bad("undecodable", f"{type(exc).__name__}: {exc}")
            return
        now = time.time_ns()
        item = Received(message, seq, ts, gid, now)
        self.last_receive_ns = now
        if self._callback is not None:
            self.counters.delivered += 1
            self._callback(item)
            return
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
        self._sub.undeclare()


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
        self.session = zenoh.open(zenoh_config(cfg))
        self.zid = str(self.session.zid())
        self._ids = itertools.count(0)
        self.node_id = next(self._ids)
        self._entities: list[Any] = []
        self.node_token_key = liveliness_token(
            self.domain_id, self.zid, self.node_id, self.node_id, "NN", self.namespace, node_name
        )
        self._node_token = self.session.liveliness().declare_token(self.node_token_key)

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
