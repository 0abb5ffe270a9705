"""Replay of recorded data onto the bus: ROS 1 bags, ROS 2 bags (sqlite3 or mcap), MCAP files.

Consumes a recording (``curbside replay FILE``). Produces the registry topics it holds, as the
drivers would, paced by the recorded timestamps at a rate factor, and ``/clock``: the recorded
``/clock`` when the file has one (a simulator run), otherwise one made from the recorded
timestamps. That is how the whole stack runs on recorded real data with ``--use-sim-time``.

With ``--wait-for-slam`` a LiDAR frame goes out only once slam has answered the one before it
(slam publishes one ``/slam/cloud_registered`` per frame, empty when it skipped it), and the
end of the file waits for the last; each wait is at most ``wait_for_slam_timeout_s``, and the
pace of the rest shifts by it. Waiting before the next frame rather than after this one lets
the IMU samples recorded in between, which slam waits for to cover a frame's end, go out
first. Slam keeps only the newest frame (latest wins), so on a machine slower than the
recording a paced replay loses frames; this one loses none, as the simulator's
``--lockstep-on slam`` does. Frames not answered in time are counted and logged.

Reading is rosbags' ``AnyReader``. ROS 2 payloads whose types match ours go out byte for byte;
ROS 1 messages are converted to CDR (``ros1_to_cdr``, or a field migration where the ROS 1 and
ROS 2 definitions differ, as rosbags' converter does). Topics outside the registry, or of
another type, are skipped with one log line each; a message that does not convert or decode
is counted and skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import Field

from stack import msgs
from stack.bus import BusConfig, Publisher
from stack.config import ConfigError, Section
from stack.node import Node, exit_process, node_main

__all__ = ["BagPlan", "ReplayConfig", "Replayer", "main", "open_plan"]

log = logging.getLogger(__name__)

NODE_NAME = "replay"
Clock = msgs.msg_class("rosgraph_msgs/msg/Clock")


class ReplayConfig(Section):
    """How a recording is played."""

    rate: float = Field(1.0, gt=0)  # 2.0 plays twice as fast as recorded
    loop: bool = False
    topics: list[str] = Field(default_factory=list)  # [] = every registry topic in the file
    clock_rate_hz: float = Field(100.0, gt=0)  # /clock when the file has none
    start_delay_s: float = Field(0.5, ge=0)  # lets subscribers' routes settle first
    max_sleep_s: float = Field(1.0, gt=0)  # a long silence in the file is played at most this long
    wait_for_slam: bool = False  # each /lidar/points frame waits for slam's registration of it
    wait_for_slam_timeout_s: float = Field(10.0, gt=0)  # then the replay goes on without it


@dataclass
class Stream:
    """One recorded connection that will be played: its registry entry and its converter."""

    spec: msgs.TopicSpec
    convert: Callable[[Any], Any]
    connections: list[Any] = field(default_factory=list)


@dataclass
class BagPlan:
    """What a file holds and what of it will be played."""

    path: Path
    is_ros2: bool
    streams: dict[str, Stream]
    skipped: dict[str, str]  # topic -> why
    message_count: int  # of the played streams
    start_ns: int
    end_ns: int
    has_clock: bool


def _typestore_of(reader: Any) -> Any:
    return reader.typestore


def open_plan(reader: Any, path: Path, topics: list[str] | None = None) -> BagPlan:
    """Match an open ``AnyReader``'s connections against the registry."""
    from rosbags.convert.converter import STATIC_MSGTYPE_RENAMES, generate_message_converter

    wanted = set(topics or [])
    streams: dict[str, Stream] = {}
    skipped: dict[str, str] = {}
    cache: dict[str, object] = {}
    for conn in reader.connections:
        topic = conn.topic
        msgtype = STATIC_MSGTYPE_RENAMES.get(conn.msgtype, conn.msgtype)
        if wanted and topic not in wanted:
            skipped.setdefault(topic, "not selected")
            continue
        spec = msgs.TOPICS.get(topic)
        if spec is None or spec.service:
            skipped.setdefault(topic, "not in the topic registry")
            continue
        if msgtype != spec.type:
            skipped.setdefault(topic, f"carries {msgtype}, the registry says {spec.type}")
            continue
        if topic not in streams:
            out = io.StringIO()  # rosbags' converter prints its migrations; keep them in the log
            with contextlib.redirect_stdout(out):
                conv = generate_message_converter(
                    _typestore_of(reader),
                    msgs.TYPESTORE,
                    conn.msgtype,
                    msgtype,
                    cache,
                    src_is2=reader.is2,
                    dst_is2=True,
                )
            if out.getvalue().strip():
                log.info("%s: %s", topic, out.getvalue().strip())
            streams[topic] = Stream(spec, conv)
        streams[topic].connections.append(conn)
    for t in wanted - set(streams) - set(skipped):
        skipped[t] = "not in the file"
    count = sum(c.msgcount for s in streams.values() for c in s.connections)
    return BagPlan(
        path,
        reader.is2,
        streams,
        skipped,
        count,
        reader.start_time if reader.message_count else 0,
        reader.end_time if reader.message_count else 0,
        "/clock" in streams,
    )


class Replayer(Node):
    """Plays a recording onto the bus; ``spin`` plays it (and loops with ``loop``)."""

    def __init__(
        self,
        cfg: ReplayConfig,
        path: Path,
        bus_cfg: BusConfig | None = None,
        progress: bool | None = None,
    ) -> None:
        super().__init__(NODE_NAME, bus_cfg)
        self.cfg = cfg
        self.path = Path(path)
        self.progress = progress
        self.published: dict[str, int] = {}
        self.bad: dict[str, int] = {}
        self.clock_published = 0
        self._pubs: dict[str, Publisher] = {}
        self._clock_pub: Publisher | None = None
        self.slam_timeouts = 0  # frames slam did not answer within wait_for_slam_timeout_s
        self._frames_sent = 0  # /lidar/points frames published
        self._frames_answered = 0  # /slam/cloud_registered messages received
        self._answered_cond = threading.Condition()
        if cfg.wait_for_slam:
            self.subscribe("/slam/cloud_registered", self._on_registered)

    def _on_registered(self, _m: Any) -> None:
        with self._answered_cond:
            self._frames_answered += 1
            self._answered_cond.notify_all()

    def _wait_for_slam(self) -> None:
        """Wait until slam answered every frame sent so far (or the timeout)."""
        with self._answered_cond:
            answered = self._answered_cond.wait_for(
                lambda: self._frames_answered >= self._frames_sent or self.stop_event.is_set(),
                timeout=self.cfg.wait_for_slam_timeout_s,
            )
            if not answered:  # go on, and do not wait for this frame again
                self._frames_answered = self._frames_sent
        if not answered:
            self.slam_timeouts += 1
            self.log.warning(
                "slam did not answer LiDAR frame %d within %.1f s; going on (%d so far)",
                self._frames_sent,
                self.cfg.wait_for_slam_timeout_s,
                self.slam_timeouts,
            )

    def _count_bad(self, topic: str, exc: Exception) -> None:
        n = self.bad[topic] = self.bad.get(topic, 0) + 1
        if n == 1:
            self.log.warning("skipping an undecodable %s message (%s); counting", topic, exc)

    def _messages(self, reader: Any, plan: BagPlan) -> Iterator[tuple[str, int, bytes]]:
        conns = [c for s in plan.streams.values() for c in s.connections]
        for conn, t_ns, raw in reader.messages(connections=conns):
            yield conn.topic, t_ns, raw

    def _wait_until(
        self, wall_target: float, bag_from_ns: int, bag_to_ns: int, wall_from: float
    ) -> None:
        """Sleep until ``wall_target``, publishing /clock on the way when we make it."""
        period = 1.0 / self.cfg.clock_rate_hz
        while not self.stop_event.is_set():
            now = time.monotonic()
            if self._clock_pub is not None:
                frac = (
                    1.0
                    if wall_target <= wall_from
                    else (now - wall_from) / (wall_target - wall_from)
                )
                frac = min(max(frac, 0.0), 1.0)
                bag_now = bag_from_ns + int(frac * (bag_to_ns - bag_from_ns))
                self._publish_clock(bag_now)
            if now >= wall_target:
                return
            self.spin_once(0.0)
            self.stop_event.wait(min(period, wall_target - now))

    def _publish_clock(self, bag_ns: int) -> None:
        assert self._clock_pub is not None
        if bag_ns <= getattr(self, "_last_clock_ns", -1):
            return
        self._last_clock_ns = bag_ns
        self._clock_pub.publish(Clock(clock=msgs.ns_to_stamp(bag_ns)))
        self.clock_published += 1

    def play_once(self) -> BagPlan:
        """One pass over the file, paced by its timestamps / ``rate``."""
        from rosbags.highlevel import AnyReader
        from tqdm import tqdm

        with AnyReader([self.path], default_typestore=msgs.TYPESTORE) as reader:
            plan = open_plan(reader, self.path, self.cfg.topics)
            for topic, why in sorted(plan.skipped.items()):
                self.log.info("skipping %s: %s", topic, why)
            for topic in plan.streams:
                if topic not in self._pubs:
                    self._pubs[topic] = self.publisher(topic)
            if not plan.has_clock and self._clock_pub is None:
                self._clock_pub = self.publisher("/clock")
            self.status["replay file"] = str(self.path)
            self.stop_event.wait(self.cfg.start_delay_s)
            bar = tqdm(
                total=plan.message_count,
                unit="msg",
                desc=self.path.name,
                disable=None if self.progress is None else not self.progress,
                leave=False,
            )
            wall0 = time.monotonic()
            bag0 = plan.start_ns
            last_bag, last_wall = bag0, wall0
            try:
                for topic, t_ns, raw in self._messages(reader, plan):
                    if self.stop_event.is_set():
                        break
                    target = wall0 + (t_ns - bag0) / 1e9 / self.cfg.rate
                    if target - time.monotonic() > self.cfg.max_sleep_s:  # skip a long silence
                        shift = target - time.monotonic() - self.cfg.max_sleep_s
                        wall0 -= shift
                        target -= shift
                    if self.cfg.wait_for_slam and topic == "/lidar/points":
                        self._wait_for_slam()  # for the frame before this one
                        late = time.monotonic() - target
                        if late > 0:  # the wait made us late: the rest keeps its spacing
                            wall0 += late
                            target += late
                    self._wait_until(target, last_bag, t_ns, last_wall)
                    last_bag, last_wall = t_ns, target
                    stream = plan.streams[topic]
                    try:
                        payload = stream.convert(raw)
                        msgs.decode(payload, stream.spec.type)  # checks it before it goes out
                    except Exception as exc:
                        self._count_bad(topic, exc)
                        bar.update(1)
                        continue
                    self._pubs[topic].publish_raw(_as_bytes(payload), source_ts_ns=t_ns)
                    self.published[topic] = self.published.get(topic, 0) + 1
                    bar.update(1)
                    if topic == "/lidar/points":
                        self._frames_sent += 1
                if self.cfg.wait_for_slam and not self.stop_event.is_set():
                    self._wait_for_slam()  # the last frame
            finally:
                bar.close()
        return plan

    def spin(self) -> None:
        self._install_signals()
        while not self.stop_event.is_set():
            plan = self.play_once()
            self.log.info(
                "played %d of %d messages from %s (%d undecodable, %d /clock%s)",
                sum(self.published.values()),
                plan.message_count,
                self.path,
                sum(self.bad.values()),
                self.clock_published,
                f", {self.slam_timeouts} frames slam did not answer in time"
                if self.cfg.wait_for_slam
                else "",
            )
            if not self.cfg.loop:
                break
            self._last_clock_ns = -1  # a new pass starts the clock over
        self.status["replay published_count"] = sum(self.published.values())
        self.status["replay undecodable_count"] = sum(self.bad.values())
        if self.cfg.wait_for_slam:
            self.status["replay slam_timeouts_count"] = self.slam_timeouts
        self.publish_diagnostics()
        time.sleep(0.2)  # let the last samples leave before the session closes


def _as_bytes(payload: Any) -> bytes | bytearray:
    """Zenoh takes bytes or bytearray: unwrap a memoryview over a whole buffer, else copy."""
    if isinstance(payload, bytes | bytearray):
        return payload
    view = memoryview(payload)
    base = view.obj
    if isinstance(base, bytes | bytearray) and view.nbytes == len(base) and view.contiguous:
        return base
    return view.tobytes()


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="a ROS 1 .bag, a ROS 2 bag directory, or an .mcap")
    p.add_argument("--rate", type=float, default=None, help="playback rate factor")
    p.add_argument("--topics", nargs="+", default=None, help="play only these topics")
    p.add_argument("--loop", action="store_true", default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--wait-for-slam",
        action="store_true",
        default=None,
        help="each LiDAR frame waits until slam has registered it (no frame lost on a slow host)",
    )


def _build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Replayer:
    assert isinstance(cfg, ReplayConfig)
    if not args.file.exists():
        raise ConfigError(f"{args.file}: no such file or directory")
    updates = {
        k: v
        for k, v in {
            "rate": args.rate,
            "topics": args.topics,
            "loop": args.loop,
            "wait_for_slam": args.wait_for_slam,
        }.items()
        if v is not None
    }
    if updates:
        from stack.config import parse_section

        cfg = parse_section(ReplayConfig, {**cfg.model_dump(), **updates}, "command line")
    return Replayer(cfg, args.file, bus_cfg, progress=False if args.no_progress else None)


def main(argv: list[str] | None = None) -> int:
    """``python -m stack.drivers.bag FILE [--rate R] [--topics T ...] [--loop] [--wait-for-slam]
    [bus flags]``."""
    try:
        return node_main(NODE_NAME, ReplayConfig, _build, argv, __doc__, _add_arguments)
    except ConfigError as exc:
        logging.getLogger(NODE_NAME).error("%s", exc)
        return 2


if __name__ == "__main__":
    exit_process(main())
