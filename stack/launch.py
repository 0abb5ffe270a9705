"""The process table and its supervisor (`curbside up`, `curbside run NAME`).

``config/stack.yaml`` declares the processes: module, arguments, restart policy (never,
on-failure, always) and how many restarts are allowed in a time window. The supervisor starts a
Zenoh router and then each process in order, watches their exit codes and their liveliness
tokens (health), restarts them by policy, gives up on one that keeps crashing, publishes the
table on ``/diagnostics`` (so ``curbside status`` shows it), and stops everything in reverse order.

A process with ``standby: true`` runs through ``stack.standby``, and the supervisor keeps one warm
spare of it (started once the process is healthy: imported, waiting on its stdin, no session).
A restart hands over to the spare (one line, ``go``), so the new process skips the interpreter's
start and its imports, seconds on a loaded machine; a new spare follows ``spare_delay_s`` after
it is healthy (not at once: the spare's imports would take the CPU from the process that has just
come back). A spare reports when its imports and warm-up are done (one line on a pipe, see
``stack.standby``): until then it is "warming", not "ready" (``spare`` in ``/diagnostics``, shown
by ``curbside status``; ``spares_not_ready()``), and a restart handed to it waits for the rest.

Health comes from the nodes' liveliness tokens, pushed by the router through a liveliness
subscriber: the supervision loop wakes the moment a token appears or goes (and the moment a child
exits), so a restarted process counts as healthy within milliseconds of declaring itself, not at
the next poll. A token of the dead process that the router has not dropped yet does not count for
its successor.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from stack import msgs
from stack.bus import ADMIN_SPACE, Bus, BusConfig, graph, parse_token
from stack.config import ConfigError, Section, load_section
from stack.node import SUPERVISOR_PID_ENV
from stack.paths import CONFIG_DIR
from stack.standby import READY

log = logging.getLogger("launch")

DEFAULT_STACK = CONFIG_DIR / "stack.yaml"
SUPERVISOR_NODE = "launcher"


class ProcessSpec(Section):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    module: str
    args: list[str] = Field(default_factory=list)
    restart: Literal["never", "on-failure", "always"] = "on-failure"
    max_restarts: int = Field(3, ge=0)
    restart_window_s: float = Field(60.0, gt=0)
    restart_delay_s: float = Field(0.2, ge=0)
    stop_timeout_s: float = Field(2.0, gt=0)
    node_name: str | None = None  # the ROS node it declares; defaults to name
    env: dict[str, str] = Field(default_factory=dict)
    enabled: bool = True
    # run inside this network namespace (``ip netns exec``; root only), connecting to the
    # router at ``connect`` (an endpoint the router listens on, see RouterSpec.listen_extra)
    netns: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]{1,32}$")
    connect: str | None = None
    # keep a warm spare (stack.standby: imported, waiting) and hand each restart to it
    standby: bool = False
    # the spare is started this long after the process became healthy (wall s), so its imports
    # (seconds of CPU) do not compete with a process that has just been restarted
    spare_delay_s: float = Field(3.0, ge=0)
    # modules the spare imports too, ahead of the restart: those the process imports only when it
    # builds its node (torch, a text encoder's library), else seconds after "go"
    preload: list[str] = Field(default_factory=list)


class RouterSpec(Section):
    start: bool = True
    endpoint: str = "tcp/127.0.0.1:7447"
    # more endpoints to listen on, e.g. the host side of a veth pair to a network namespace
    listen_extra: list[str] = Field(default_factory=list)


class StackConfig(Section):
    router: RouterSpec = RouterSpec()
    processes: list[ProcessSpec] = Field(default_factory=list)
    status_period_s: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _unique(self) -> StackConfig:
        names = [p.name for p in self.processes]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"duplicate process names {sorted(dup)}")
        return self

    def process(self, name: str) -> ProcessSpec:
        for p in self.processes:
            if p.name == name:
                return p
        known = ", ".join(p.name for p in self.processes)
        raise ConfigError(f"no process '{name}' in the stack (known: {known})")


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now, for a router of a run's own."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def with_router_port(cfg: StackConfig, port: int) -> StackConfig:
    """The same process table with its router on 127.0.0.1:``port`` (0: a free port)."""
    port = port or free_tcp_port()
    scheme = cfg.router.endpoint.split("/", 1)[0]
    router = cfg.router.model_copy(update={"endpoint": f"{scheme}/127.0.0.1:{port}"})
    return cfg.model_copy(update={"router": router})


def load_stack(path: str | Path | None = None) -> StackConfig:
    return load_section(StackConfig, path or DEFAULT_STACK)


class State(StrEnum):
    STARTING = "starting"
    RUNNING = "running"  # process up, no liveliness yet
    HEALTHY = "healthy"  # liveliness token seen
    BACKOFF = "restarting"
    EXITED = "exited"
    GAVE_UP = "gave-up"
    STOPPED = "stopped"


@dataclass
class Managed:
    spec: ProcessSpec
    proc: subprocess.Popen | None = None
    state: State = State.STARTING
    restarts: int = 0
    exit_code: int | None = None
    restart_times: deque[float] = field(default_factory=deque)
    restart_at: float | None = None
    started_at: float = 0.0
    last_start_latency_s: float | None = None  # start -> healthy
    peak_rss_bytes: int = 0
    spare: subprocess.Popen | None = None  # warm spare (standby), waiting for "go"
    spare_ready: threading.Event = field(default_factory=threading.Event)  # the spare reported
    started_warm: bool = False  # the running process was a spare
    healthy_since: float | None = None  # monotonic s, while healthy
    # node tokens that were live when the process last exited: a token of the dead process the
    # router has not dropped yet must not make its successor healthy
    stale_tokens: set[str] = field(default_factory=set)

    @property
    def node_name(self) -> str:
        return self.spec.node_name or self.spec.name

    @property
    def spare_state(self) -> str:
        """``ready`` (imported and warmed up), ``warming``, ``none``; ``-`` without standby."""
        if not self.spec.standby:
            return "-"
        if self.spare is None or self.spare.poll() is not None:
            return "none"
        return READY if self.spare_ready.is_set() else "warming"


def _endpoint_port(endpoint: str) -> tuple[str, int]:
    host_port = endpoint.split("/", 1)[1]
    host, _, port = host_port.rpartition(":")
    return host.strip("[]"), int(port)


def _rss(proc: subprocess.Popen | None) -> int:
    """Resident memory of a child and its own children, bytes (0 when gone)."""
    if proc is None:
        return 0
    import psutil

    try:
        p = psutil.Process(proc.pid)
        return p.memory_info().rss + sum(c.memory_info().rss for c in p.children(recursive=True))
    except psutil.Error:
        return 0


def wait_for_port(endpoint: str, timeout_s: float) -> bool:
    host, port = _endpoint_port(endpoint)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return True
        time.sleep(0.05)
    return False


class Supervisor:
    """Starts and supervises the stack; ``run()`` blocks until stopped."""

    def __init__(
        self,
        cfg: StackConfig,
        extra_args: dict[str, list[str]] | None = None,
        run_dir: Path | None = None,
        only: list[str] | None = None,
        secure: Any = None,  # stack.security.SecureProfile: mutual TLS and access control
    ) -> None:
        self.cfg = cfg
        self.secure = secure
        self.endpoint = secure.endpoint(cfg.router.endpoint) if secure else cfg.router.endpoint
        self.extra_args = extra_args or {}
        self.run_dir = run_dir
        self.stop_event = threading.Event()
        self._wake = threading.Event()  # a child exited, or stop: poll now, not at the period
        self.router: subprocess.Popen | None = None
        self.procs = [
            Managed(p) for p in cfg.processes if p.enabled and (only is None or p.name in only)
        ]
        self.bus: Bus | None = None
        self._diag = None
        self.router_peak_rss_bytes = 0
        self.peak_total_rss_bytes = 0  # the largest sum of all processes' RSS at one instant
        # node liveliness tokens (key -> node name), pushed by the router as they come and go:
        # health is known the moment a node declares itself, not at the next poll
        self._node_tokens: dict[str, str] = {}
        self._tokens_lock = threading.Lock()
        self._token_sub: Any = None

    # -- processes ----------------------------------------------------------------------------
    def _command(self, m: Managed, ready_fd: int | None = None) -> list[str]:
        entry = [m.spec.module]
        if m.spec.standby:
            pre = [f"--preload={','.join(m.spec.preload)}"] if m.spec.preload else []
            if ready_fd is not None:
                pre.append(f"--ready-fd={ready_fd}")
            entry = ["stack.standby", *pre, m.spec.module]
        cmd = [sys.executable, "-m", *entry, *m.spec.args]
        cmd += ["--connect", m.spec.connect or self.endpoint]
        if m.spec.netns:  # `ip netns exec` execs the command: the pid stays the process's own
            cmd = ["ip", "netns", "exec", m.spec.netns, *cmd]
        if self.secure is not None:
            cmd += self.secure.process_args(m.spec.name)
        if self.run_dir is not None:
            cmd += ["--out", str(self.run_dir)]
        return cmd + self.extra_args.get(m.spec.name, [])

    def _spawn(self, m: Managed, ready: threading.Event | None = None) -> subprocess.Popen:
        """Start ``m``'s command; with ``ready`` a spare, which sets it once it reports ready."""
        env = {**os.environ, **m.spec.env, SUPERVISOR_PID_ENV: str(os.getpid())}
        stdout = None
        if self.run_dir is not None:
            stdout = open(self.run_dir / f"{m.spec.name}.log", "ab")  # noqa: SIM115
        r_fd, w_fd = os.pipe() if ready is not None else (None, None)
        try:
            proc = subprocess.Popen(
                self._command(m, w_fd),
                env=env,
                stdout=stdout,
                stderr=subprocess.STDOUT if stdout else None,
                stdin=subprocess.PIPE if m.spec.standby else None,
                pass_fds=() if w_fd is None else (w_fd,),
            )
        except BaseException:
            for fd in (r_fd, w_fd):
                if fd is not None:
                    os.close(fd)
            raise
        finally:
            if stdout is not None:
                stdout.close()
        if ready is not None:
            assert r_fd is not None and w_fd is not None
            os.close(w_fd)  # the spare holds the only write end: its exit is our end of file
            threading.Thread(
                target=self._watch_ready, args=(m, proc, r_fd, ready), daemon=True
            ).start()
        return proc

    def _watch_ready(
        self, m: Managed, proc: subprocess.Popen, r_fd: int, ready: threading.Event
    ) -> None:
        """Set ``ready`` when the spare ``proc`` writes its ready line (end of file: it died)."""
        with os.fdopen(r_fd, "rb") as f:
            line = f.readline()
        if line.strip() == READY.encode():
            ready.set()
            log.info("%s: spare ready (pid %d)", m.spec.name, proc.pid)
            self._wake.set()

    def _start(self, m: Managed) -> None:
        spare, m.spare = m.spare, None
        if spare is not None and spare.poll() is None and not m.spare_ready.is_set():
            log.warning("%s: its spare is still warming up; the restart waits for it", m.spec.name)
        warm = spare is not None and spare.poll() is None
        proc = spare if warm and spare is not None else self._spawn(m)
        if m.spec.standby and proc.stdin is not None:
            try:  # a spare that died meanwhile shows as an exit, and is restarted as one
                proc.stdin.write(b"go\n")
                proc.stdin.close()
            except OSError as exc:
                log.warning("%s: could not start its spare (%s)", m.spec.name, exc)
        m.proc = proc
        m.started_warm = warm
        threading.Thread(target=self._reap, args=(m.proc,), daemon=True).start()
        m.state = State.RUNNING
        m.exit_code = None
        m.started_at = time.monotonic()
        log.info("%s: %s (pid %d)", m.spec.name, "warm spare on" if warm else "started", proc.pid)

    def _keep_spare(self, m: Managed) -> None:
        """A new warm spare for a healthy standby process that has none (or a dead one)."""
        if not m.spec.standby or self.stop_event.is_set() or m.state != State.HEALTHY:
            return
        since = m.healthy_since
        if since is None or time.monotonic() - since < m.spec.spare_delay_s:
            return
        if m.spare is None or m.spare.poll() is not None:
            m.spare_ready = threading.Event()
            m.spare = self._spawn(m, m.spare_ready)
            log.info("%s: spare started (pid %d)", m.spec.name, m.spare.pid)

    def spares_not_ready(self) -> list[str]:
        """Standby processes whose warm spare is not there or not ready yet (a restart now would
        wait for the spare's imports and warm-up)."""
        return [m.spec.name for m in self.procs if m.spare_state not in ("-", READY)]

    def _stop_spare(self, m: Managed) -> None:
        spare, m.spare = m.spare, None
        if spare is None:
            return
        with contextlib.suppress(OSError):
            if spare.stdin is not None:
                spare.stdin.close()  # end of input: the spare exits without a session
        try:
            spare.wait(2.0)
        except subprocess.TimeoutExpired:
            spare.kill()
            spare.wait()

    def _reap(self, proc: subprocess.Popen) -> None:
        """Wake the supervision loop the moment ``proc`` exits (a kill -9 restarts at once)."""
        with contextlib.suppress(Exception):
            proc.wait()
        self._wake.set()

    def start_router(self) -> None:
        if not self.cfg.router.start:
            return
        args = (
            self.secure.router_args(self.cfg.router.endpoint)
            if self.secure
            else ["--listen", self.cfg.router.endpoint]
        )
        if self.cfg.router.listen_extra and self.secure:
            raise ConfigError("router.listen_extra is not supported with the secure profile")
        for ep in self.cfg.router.listen_extra:
            args += ["--listen", ep]
        env = {**os.environ, SUPERVISOR_PID_ENV: str(os.getpid())}
        self.router = subprocess.Popen([sys.executable, "-m", "stack.router", *args], env=env)
        if not wait_for_port(self.endpoint, 10.0):
            raise RuntimeError(f"router did not come up on {self.endpoint}")
        log.info("router up on %s (pid %d)", self.endpoint, self.router.pid)

    def start(self) -> None:
        self.start_router()
        bus_cfg = (
            self.secure.bus_config("launcher", self.cfg.router.endpoint)
            if self.secure
            else BusConfig(connect=[self.cfg.router.endpoint])
        )
        self.bus = Bus(SUPERVISOR_NODE, bus_cfg)
        self._diag = self.bus.publisher("/diagnostics")
        key = f"{ADMIN_SPACE}/{self.bus.domain_id}/*/*/*/NN/**"
        try:
            self._token_sub = self.bus.session.liveliness().declare_subscriber(
                key, self._on_node_token, history=True
            )
        except Exception as exc:  # health then comes from the periodic graph query alone
            log.warning("no liveliness subscriber (%s); health by polling", exc)
        for m in self.procs:
            self._start(m)

    def _on_node_token(self, sample: Any) -> None:
        """A node token appeared or went: note it and run a supervision step now."""
        key = str(sample.key_expr)
        ent = parse_token(key)
        if ent is None or ent.kind != "NN":
            return
        with self._tokens_lock:
            if str(sample.kind).upper().endswith("PUT"):
                self._node_tokens[key] = ent.node
            else:
                self._node_tokens.pop(key, None)
        self._wake.set()

    def _live_tokens(self) -> dict[str, str] | None:
        """Node tokens now live (key -> node), or None without a liveliness subscriber."""
        if self._token_sub is None:
            return None
        with self._tokens_lock:
            return dict(self._node_tokens)

    def _on_exit(self, m: Managed, code: int, now: float) -> None:
        m.exit_code = code
        m.proc = None
        m.stale_tokens = {k for k, n in (self._live_tokens() or {}).items() if n == m.node_name}
        failed = code != 0
        policy = m.spec.restart
        if policy == "never" or (policy == "on-failure" and not failed):
            m.state = State.EXITED
            log.info("%s: exited with %d (policy %s: not restarted)", m.spec.name, code, policy)
            return
        while m.restart_times and now - m.restart_times[0] > m.spec.restart_window_s:
            m.restart_times.popleft()
        if len(m.restart_times) >= m.spec.max_restarts:
            m.state = State.GAVE_UP
            log.error(
                "%s: exited with %d; gave up after %d restarts in %.0f s",
                m.spec.name,
                code,
                len(m.restart_times),
                m.spec.restart_window_s,
            )
            return
        m.state = State.BACKOFF
        m.restart_at = now + m.spec.restart_delay_s
        log.warning("%s: exited with %d; restarting", m.spec.name, code)

    def _sample_memory(self) -> None:
        total = 0
        for m in self.procs:
            rss = _rss(m.proc)
            m.peak_rss_bytes = max(m.peak_rss_bytes, rss)
            total += rss + _rss(m.spare)
        r = _rss(self.router)
        self.router_peak_rss_bytes = max(self.router_peak_rss_bytes, r)
        self.peak_total_rss_bytes = max(self.peak_total_rss_bytes, total + r)

    def poll(self) -> None:
        """One supervision step: reap, restart, update health, sample memory."""
        now = time.monotonic()
        self._sample_memory()
        tokens = self._live_tokens()
        live_nodes: set[str] = set()
        if tokens is None and self.bus is not None:
            with contextlib.suppress(Exception):
                live_nodes = {e.node for e in graph(self.bus, timeout_s=0.3) if e.kind == "NN"}
        for m in self.procs:
            if m.proc is not None:
                code = m.proc.poll()
                if tokens is not None:
                    live = any(
                        n == m.node_name and k not in m.stale_tokens for k, n in tokens.items()
                    )
                else:
                    live = m.node_name in live_nodes
                if code is not None:
                    self._on_exit(m, code, now)
                elif live:
                    if m.state != State.HEALTHY:
                        m.last_start_latency_s = now - m.started_at
                        m.healthy_since = now
                        log.info("%s: healthy (%.2f s)", m.spec.name, m.last_start_latency_s)
                    m.state = State.HEALTHY
                    self._keep_spare(m)
            if m.state == State.BACKOFF and m.restart_at is not None and now >= m.restart_at:
                m.restart_times.append(now)
                m.restarts += 1
                m.restart_at = None
                self._start(m)
        self.publish_status()

    def publish_status(self) -> None:
        if self._diag is None:
            return
        D = msgs.msg_class("diagnostic_msgs/msg/DiagnosticStatus")
        KV = msgs.msg_class("diagnostic_msgs/msg/KeyValue")
        A = msgs.msg_class("diagnostic_msgs/msg/DiagnosticArray")
        level = {State.HEALTHY: 0, State.RUNNING: 0, State.STARTING: 0, State.BACKOFF: 1}
        status = []
        for m in self.procs:
            values = {
                "state": m.state.value,
                "pid": str(m.proc.pid if m.proc else ""),
                "restarts": str(m.restarts),
                "exit_code": "" if m.exit_code is None else str(m.exit_code),
                "module": m.spec.module,
                "spare": m.spare_state,
            }
            status.append(
                D(
                    level=level.get(m.state, 2),
                    name=f"{SUPERVISOR_NODE}/{m.spec.name}",
                    message=m.state.value,
                    hardware_id="",
                    values=[KV(key=k, value=v) for k, v in values.items()],
                )
            )
        self._diag.publish(A(header=msgs.header(time.time_ns(), ""), status=status))

    def table(self) -> str:
        rows = [f"{'process':<14}{'state':<12}{'pid':>8}{'restarts':>10}{'exit':>6}"]
        for m in self.procs:
            pid = str(m.proc.pid) if m.proc else "-"
            code = "-" if m.exit_code is None else str(m.exit_code)
            rows.append(f"{m.spec.name:<14}{m.state.value:<12}{pid:>8}{m.restarts:>10}{code:>6}")
        return "\n".join(rows)

    def run(self, until: threading.Event | None = None) -> None:
        last_table = ""
        while not self.stop_event.is_set() and not (until and until.is_set()):
            self.poll()
            t = self.table()
            if t != last_table:
                log.info("process table\n%s", t)
                last_table = t
            timeout = self.cfg.status_period_s / 2
            due = [m.restart_at for m in self.procs if m.restart_at is not None]
            if due:
                timeout = min(timeout, max(0.0, min(due) - time.monotonic()))
            self._wake.wait(timeout)
            self._wake.clear()

    def stop(self) -> None:
        """Stop processes in reverse order (SIGTERM, then SIGKILL after the timeout)."""
        self.stop_event.set()
        self._wake.set()
        for m in reversed(self.procs):
            self._stop_spare(m)
            if m.proc is None:
                continue
            with contextlib.suppress(ProcessLookupError):
                m.proc.send_signal(signal.SIGTERM)
            try:
                m.proc.wait(m.spec.stop_timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s: no exit after SIGTERM; killing", m.spec.name)
                m.proc.kill()
                m.proc.wait()
            m.exit_code = m.proc.returncode
            m.proc = None
            m.state = State.STOPPED
            log.info("%s: stopped", m.spec.name)
        if self._token_sub is not None:
            with contextlib.suppress(Exception):
                self._token_sub.undeclare()
            self._token_sub = None
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.router is not None:
            self.router.send_signal(signal.SIGTERM)
            try:
                self.router.wait(2.0)
            except subprocess.TimeoutExpired:
                self.router.kill()
            self.router = None
