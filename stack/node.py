"""The Node base every process builds on.

A node owns one ``Bus`` and gives a process what it needs around its algorithm core:

- one clock: wall time, or ``/clock`` when ``use_sim_time`` is set;
- fixed-rate timers on that clock, which measure their own lag;
- tracked inputs in the manner of openpilot's SubMaster (``updated``, ``alive``, ``freq_ok``,
  ``valid``), so a stale or missing stream is data the node can act on, not an exception;
- a 1 Hz ``/diagnostics`` status with input rates, timer lag, and dropped and malformed counts;
- liveliness (its bus declares the node's token) and a clean shutdown on SIGINT or SIGTERM.

Message handlers and timers run one at a time (a node-wide lock), so a node's state needs no
locking of its own. A handler that raises is counted as bad input and skipped; the node goes on.
"""

from __future__ import annotations

import argparse
import atexit
import collections
import contextlib
import logging
import os
import signal
import statistics
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from stack import msgs
from stack.bus import Bus, BusConfig, Received, Subscriber, add_bus_arguments, bus_config_from_args
from stack.config import ConfigError, Section, dump_yaml, load_section, parse_section

__all__ = ["Input", "Node", "Timer", "exit_process", "node_main"]

log = logging.getLogger(__name__)

DiagnosticArray = msgs.msg_class("diagnostic_msgs/msg/DiagnosticArray")
DiagnosticStatus = msgs.msg_class("diagnostic_msgs/msg/DiagnosticStatus")
KeyValue = msgs.msg_class("diagnostic_msgs/msg/KeyValue")
OK, WARN, ERROR, STALE = 0, 1, 2, 3


class Clock:
    """Wall time, or the latest ``/clock`` when driven by a simulator or a bag."""

    def __init__(self, use_sim_time: bool) -> None:
        self.use_sim_time = use_sim_time
        self._sim_ns: int | None = None
        self._cond = threading.Condition()

    def now_ns(self) -> int:
        if not self.use_sim_time:
            return time.time_ns()
        return self._sim_ns or 0

    @property
    def started(self) -> bool:
        return not self.use_sim_time or self._sim_ns is not None

    def set_sim_ns(self, ns: int) -> None:
        with self._cond:
            if self._sim_ns is not None and ns < self._sim_ns:
                log.warning("/clock jumped back by %.3f s", (self._sim_ns - ns) / 1e9)
            self._sim_ns = ns
            self._cond.notify_all()

    def wait_until(self, ns: int, stop: threading.Event, timeout_s: float) -> None:
        """Sleep until the clock reaches ``ns`` (or ``timeout_s`` of wall time passes)."""
        if not self.use_sim_time:
            delay = (ns - time.time_ns()) / 1e9
            stop.wait(min(max(delay, 0.0), timeout_s))
            return
        with self._cond:
            self._cond.wait_for(
                lambda: stop.is_set() or (self._sim_ns or 0) >= ns, timeout=timeout_s
            )


@dataclass
class Input:
    """A tracked subscription (SubMaster-style): freshness and rate become data."""

    spec: msgs.TopicSpec
    sub: Subscriber | None = None
    max_age_s: float = 1.0
    updated: bool = False
    message: Any = None
    stamp_ns: int | None = None  # node clock when last received
    count: int = 0
    invalid: int = 0  # messages the handler rejected
    _arrivals: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=50))

    def note(self, now_ns: int, message: Any) -> None:
        self.message = message
        self.stamp_ns = now_ns
        self.updated = True
        self.count += 1
        self._arrivals.append(time.monotonic_ns())

    def age_s(self, now_ns: int) -> float:
        return float("inf") if self.stamp_ns is None else max(0.0, (now_ns - self.stamp_ns) / 1e9)

    def alive(self, now_ns: int) -> bool:
        return self.age_s(now_ns) <= self.max_age_s

    @property
    def rate_hz(self) -> float:
        a = self._arrivals
        if len(a) < 2:
            return 0.0
        span = (a[-1] - a[0]) / 1e9
        return (len(a) - 1) / span if span > 0 else 0.0

    def freq_ok(self) -> bool:
        expected = self.spec.rate_hz
        return expected is None or self.rate_hz >= 0.8 * expected

    def valid(self, now_ns: int) -> bool:
        return self.alive(now_ns) and self.message is not None

    @property
    def malformed(self) -> int:
        return (self.sub.counters.malformed_total if self.sub else 0) + self.invalid

    @property
    def dropped(self) -> int:
        return self.sub.counters.dropped if self.sub else 0


@dataclass
class Timer:
    """A fixed-rate callback on the node clock; ``lag`` is how late each tick ran."""

    period_ns: int
    fn: Callable[[], None]
    name: str
    next_ns: int = 0
    ticks: int = 0
    overruns: int = 0
    lags_ms: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=100))

    def lag_ms_p50(self) -> float:
        return statistics.median(self.lags_ms) if self.lags_ms else 0.0


class Node:
    """Base of every curbside process; see the module docstring."""

    def __init__(
        self,
        name: str,
        bus_cfg: BusConfig | None = None,
        use_sim_time: bool = False,
        bus: Bus | None = None,
    ) -> None:
        self.name = name
        self.log = logging.getLogger(name)
        self.bus = bus or Bus(name, bus_cfg)
        self.clock = Clock(use_sim_time)
        self.stop_event = threading.Event()
        self.lock = threading.RLock()
        self.inputs: dict[str, Input] = {}
        self.timers: list[Timer] = []
        self.status: dict[str, Any] = {}  # extra key/values for /diagnostics
        self.level = OK
        self.message = ""
        self._handler_errors: dict[str, int] = {}
        if use_sim_time:
            self.bus.subscriber("/clock", self._on_clock)
        self._diag = self.bus.publisher("/diagnostics")
        self.every(1.0, self.publish_diagnostics, name="diagnostics")

    # -- clock --------------------------------------------------------------------------------
    def now_ns(self) -> int:
        return self.clock.now_ns()

    def _on_clock(self, item: Received) -> None:
        self.clock.set_sim_ns(msgs.stamp_to_ns(item.message.clock))

    # -- inputs and outputs -------------------------------------------------------------------
    def subscribe(
        self,
        topic: str,
        handler: Callable[[Any], None] | None = None,
        max_age_s: float | None = None,
    ) -> Input:
        """Track ``topic``; ``handler(message)`` runs under the node lock for each sample.

        A handler may raise ``ValueError`` to reject a message as invalid; any exception is
        counted and the node goes on.
        """
        spec = msgs.topic(topic)
        if max_age_s is None:
            max_age_s = 5.0 * spec.period_s if spec.period_s else 2.0
        inp = Input(spec, max_age_s=max_age_s)

        def on_sample(item: Received) -> None:
            with self.lock:
                inp.note(self.now_ns(), item.message)
                if handler is None:
                    return
                try:
                    handler(item.message)
                except Exception as exc:
                    inp.invalid += 1
                    self._count_handler_error(topic, exc)

        inp.sub = self.bus.subscriber(spec, on_sample)
        self.inputs[topic] = inp
        return inp

    def _count_handler_error(self, topic: str, exc: Exception) -> None:
        kind = f"{topic}:{type(exc).__name__}"
        n = self._handler_errors.get(kind, 0) + 1
        self._handler_errors[kind] = n
        if n == 1:
            self.log.warning("rejected a %s message (%s); further ones are counted", topic, exc)

    def publisher(self, topic: str) -> Any:
        return self.bus.publisher(topic)

    def every(self, rate_hz: float, fn: Callable[[], None], name: str | None = None) -> Timer:
        if rate_hz <= 0:
            raise ValueError(f"timer rate must be positive, got {rate_hz}")
        t = Timer(int(1e9 / rate_hz), fn, name or getattr(fn, "__name__", "timer"))
        self.timers.append(t)
        return t

    # -- diagnostics --------------------------------------------------------------------------
    def diagnostics(self) -> dict[str, str]:
        now = self.now_ns()
        values: dict[str, str] = {}
        for topic, inp in self.inputs.items():
            values[f"{topic} rate_hz"] = f"{inp.rate_hz:.2f}"
            values[f"{topic} alive"] = str(inp.alive(now))
            values[f"{topic} freq_ok"] = str(inp.freq_ok())
            values[f"{topic} dropped"] = str(inp.dropped)
            values[f"{topic} malformed"] = str(inp.malformed)
        for t in self.timers:
            values[f"timer {t.name} lag_ms_p50"] = f"{t.lag_ms_p50():.2f}"
            values[f"timer {t.name} overruns"] = str(t.overruns)
        for k, v in self.status.items():
            values[k] = str(v)
        return values

    def publish_diagnostics(self) -> None:
        stamp = self.now_ns()
        status = DiagnosticStatus(
            level=self.level,
            name=self.name,
            message=self.message,
            hardware_id=self.bus.zid,
            values=[KeyValue(key=k, value=v) for k, v in self.diagnostics().items()],
        )
        self._diag.publish(DiagnosticArray(header=msgs.header(stamp, ""), status=[status]))

    # -- running ------------------------------------------------------------------------------
    def run_due_timers(self) -> int:
        """Run the timers that are due on the node clock; returns the next deadline (ns)."""
        now = self.now_ns()
        for t in self.timers:
            if t.next_ns == 0:
                t.next_ns = now
            if now >= t.next_ns:
                t.lags_ms.append((now - t.next_ns) / 1e6)
                with self.lock:
                    try:
                        t.fn()
                    except Exception as exc:
                        self._count_handler_error(f"timer {t.name}", exc)
                t.ticks += 1
                t.next_ns += t.period_ns
                if t.next_ns <= now:  # fell behind by more than a period: skip, don't burst
                    t.overruns += 1
                    t.next_ns = now + t.period_ns
        return min((t.next_ns for t in self.timers), default=now + 100_000_000)

    def spin_once(self, timeout_s: float = 0.1) -> None:
        """Run the timers that are due, then sleep until the next one (at most ``timeout_s``)."""
        if not self.clock.started:
            self.stop_event.wait(min(timeout_s, 0.05))
            return
        self.clock.wait_until(self.run_due_timers(), self.stop_event, timeout_s)

    def spin(self) -> None:
        """Run until SIGINT/SIGTERM or ``shutdown()``."""
        self._install_signals()
        self.log.info("running (zid %s)", self.bus.zid)
        while not self.stop_event.is_set():
            self.spin_once()
        self.log.info("stopping")

    def shutdown(self) -> None:
        self.stop_event.set()
        with self.clock._cond:
            self.clock._cond.notify_all()

    def _install_signals(self) -> None:
        """SIGINT and SIGTERM shut down; so does the loss of the supervisor that started us."""
        if threading.current_thread() is not threading.main_thread():
            return
        watch_supervisor(self.stop_event, self.shutdown)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.shutdown())

    def close(self) -> None:
        self.on_close()
        self.bus.close()

    def on_close(self) -> None:
        """Hook for subclasses: release resources before the bus closes."""

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# A process's main()


def base_parser(prog: str, description: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_bus_arguments(p)
    p.add_argument("--params", type=Path, default=None, help="YAML file with this node's config")
    p.add_argument("--use-sim-time", action="store_true", help="follow /clock instead of wall time")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--out", type=Path, default=None, help="run folder for the effective config")
    return p


def setup_logging(name: str, level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        force=True,
    )


#: set by the supervisor (stack.launch) to its pid in every process it starts
SUPERVISOR_PID_ENV = "CURBSIDE_SUPERVISOR_PID"


def watch_supervisor(
    stop_event: threading.Event, on_lost: Callable[[], None], period_s: float = 1.0
) -> None:
    """Call ``on_lost`` once if the supervisor that started this process is gone.

    A supervisor killed with -9 cannot stop its processes: they are reparented, and left running
    they would hold the run's router port and run folder and cross-talk with the next stack.
    Checked every ``period_s`` from a daemon thread until ``stop_event`` is set; only in a
    process the supervisor started (``CURBSIDE_SUPERVISOR_PID`` in its environment).
    """
    want = os.environ.get(SUPERVISOR_PID_ENV, "")
    if not want.isdigit():
        return

    def watch() -> None:
        while not stop_event.wait(period_s):
            if os.getppid() != int(want):
                logging.getLogger("curbside.node").error(
                    "supervisor (pid %s) is gone: shutting down", want
                )
                on_lost()
                return

    threading.Thread(target=watch, name="supervisor-watch", daemon=True).start()


def node_main(
    name: str,
    section: type[Section],
    build: Callable[[Section, argparse.Namespace, BusConfig], Node],
    argv: list[str] | None = None,
    description: str | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    overrides: Callable[[argparse.Namespace], dict[str, Any]] | None = None,
) -> int:
    """The shared ``main()``: parse flags, validate config, open the bus, spin, shut down.

    ``overrides(args)`` maps command-line flags onto config keys (None = not given); they are
    validated like the YAML.

    Config errors exit with status 2 and a message naming the file, key and value, before any
    session opens.
    """
    parser = base_parser(name, description)
    if add_arguments:
        add_arguments(parser)
    args = parser.parse_args(argv)
    setup_logging(name, args.log_level)
    try:
        cfg = load_section(section, args.params, key=name)
        over = {k: v for k, v in (overrides(args) if overrides else {}).items() if v is not None}
        if over:
            cfg = parse_section(section, {**cfg.model_dump(), **over}, "command line")
        bus_cfg = bus_config_from_args(args)
    except ConfigError as exc:
        logging.getLogger(name).error("%s", exc)
        return 2
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        dump_yaml(cfg, args.out / f"{name}.yaml")
    node = build(cfg, args, bus_cfg)
    try:
        node.spin()
    finally:
        node.close()
    return 0


def exit_process(code: int | None) -> NoReturn:
    """End a process whose ``main`` has returned: exit handlers run, logs and stdio are flushed,
    and the process exits at once with ``code``, without the interpreter's teardown.

    That teardown (freeing every module of a process that imported torch, torchvision and
    sentence-transformers) takes 1.5-2 s of CPU after the node has already closed its session
    and saved its files; under a supervisor's 2 s stop timeout it ended in SIGKILL. For the
    ``__main__`` of a process only: ``main`` itself returns, so that it can be called in-process.
    Threads still running are not joined (a node joins its own workers in ``on_close``).
    """
    try:
        atexit._run_exitfuncs()
    finally:
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):  # closed or gone: nothing to lose
                stream.flush()
        os._exit(int(code or 0))
