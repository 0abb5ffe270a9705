"""Fault injection: the publisher-side hook and ``curbside bench faults``.

A process started with ``CURBSIDE_FAULTS`` set (JSON: a list of ``{"topic": "/odom", "kind":
"drop" | "delay", "duration_s": 2.0, "delay_s": 0.5}``) arms those faults on its publishers of
the named topics; ``SIGUSR2`` starts them, and each lasts ``duration_s``. Without the variable the
hook costs one ``None`` check per publish. Other faults need no cooperation from the process:
``kill -9`` (the supervisor restarts it), ``SIGSTOP``/``SIGCONT`` (a stall), a flood of
LiDAR frames at ten times the nominal rate from a separate publisher, and a network partition:
the process runs in a network namespace of its own (``NetnsPartition``: one veth pair with a
private /30, no other route, so its traffic reaches only the router's listener on the host end
of the pair), and the host end is set down for 1-3 s, then up again.

``curbside bench faults`` runs a navigation scenario once per fault kind while injecting it, on a
router port of its own, and prints per kind: runs, goals reached, collisions, curb violations,
the time to standstill, the longest time the robot moved on stale data, and the recovery time.
Kind ``none`` is the baseline: the same run with nothing injected, whose goal must be reached.
Each fault hits a robot that is *driving* toward its goal: the harness follows the simulator's
ground-truth speed (``/sim/ground_truth/odom``) after sending the goal and injects
``--fault-after-s`` sim seconds after the first tick at ``--drive-mps`` or more, at a moment the
robot is at that speed (``wait_driving``); a run where that never came says "not driving".
Definitions, all measured on the simulator's ground truth (``sim_track.csv``, one row per 50 ms
control tick) in sim time:

- the moment of loss is the sim time (the latest ``/clock``) at which the harness injects the
  fault: the kill, the SIGSTOP, the link going down, the start of the drop or delay window;
- the robot is stationary once its ground-truth forward speed is below ``STATIONARY_MPS``
  (0.05 m/s); "stop s" is the sim time from the loss to the first such row (0 when it was
  already stationary), for faults that take localisation or planning away;
- "moved stale s" is the same, but no longer than the fault lasted (after it the inputs are
  fresh again, and driving on is right); when they were fresh again before the robot was
  stationary, "stop s" is left empty (a later stop is not this fault's) and a note gives the
  speed at the fault and at its end. In lockstep the planner waits, each control tick, up to
  ``odom_wait_s`` of wall time for that tick's /odom (``planning/odom_gate.py``), so a 1-3 s
  stall or drop of slam lasts (its wall length / that wait) control ticks of sim time;
- recovery (wall seconds): a killed process back to healthy (its node's liveliness token seen
  by the supervisor, which is told by the router the moment it appears); a partitioned one from
  the link up to the first sample it published after that reaching the harness;
- a kill waits until every warm spare reported ready (``--spare-timeout``; a run without says
  "spares not ready"), then for its moment of driving again: a spare that is still importing is
  no warm spare, and a kill then would measure its imports, not the restart;
- back (the "killed process is back within 3 s" target): from the kill to the first sample on
  the process's main output topic (``OUTPUT``: slam ``/odom``, planner ``/cmd_vel``, mapper
  ``/map/traversability``, perception ``/perception/free_space``) from a publisher not seen
  before the kill, i.e. the restarted process at work again. Measured as it reaches the harness,
  in wall seconds ("output s", what the target uses: restarting is a wall-clock matter, and in
  lockstep sim time runs at whatever pace the survivors set) and in sim seconds ("output sim s",
  the harness's latest /clock then, minus the one at the kill).
- false stops: stale-odom stops in the planner's log outside the fault (and 3 s after it) while
  a goal ran; "start-up" counts the same before the goal (a standing robot, slam starting).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import random
import re
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

log = logging.getLogger("curbside.faults")
ENV = "CURBSIDE_FAULTS"


@dataclass
class TopicFault:
    """One armed fault on one topic's publisher."""

    topic: str
    kind: str  # drop | delay
    duration_s: float = 2.0
    delay_s: float = 0.5
    started_at: float | None = None  # monotonic, set by SIGUSR2
    dropped: int = 0
    delayed: int = 0

    def active(self) -> bool:
        t = self.started_at
        return t is not None and time.monotonic() - t <= self.duration_s

    def intercept(self, send: Callable[[Any, int], None], payload: Any, ts: int) -> bool:
        """True when the fault consumed the sample (dropped it, or will send it late)."""
        if not self.active():
            return False
        if self.kind == "drop":
            self.dropped += 1
            return True
        self.delayed += 1
        data = bytes(payload)
        timer = threading.Timer(self.delay_s, send, args=(data, ts))
        timer.daemon = True
        timer.start()
        return True


_ARMED: dict[str, TopicFault] | None = None


def _load() -> dict[str, TopicFault]:
    global _ARMED
    if _ARMED is None:
        _ARMED = {}
        raw = os.environ.get(ENV)
        if raw:
            try:
                for f in json.loads(raw):
                    tf = TopicFault(**f)
                    if tf.kind not in ("drop", "delay"):
                        raise ValueError(f"unknown fault kind {tf.kind!r}")
                    _ARMED[tf.topic] = tf
            except (ValueError, TypeError) as exc:
                log.error("%s is invalid (%s); no faults armed", ENV, exc)
                _ARMED = {}
            if _ARMED and threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGUSR2, _trigger)
                log.warning("faults armed on %s (start with SIGUSR2)", sorted(_ARMED))
    return _ARMED


def _trigger(*_: object) -> None:
    now = time.monotonic()
    for f in (_ARMED or {}).values():
        f.started_at = now


def fault_for(topic: str) -> TopicFault | None:
    """The fault armed for ``topic`` in this process, if any."""
    return _load().get(topic)


# ---------------------------------------------------------------------------------------------
# Network partition


class NetnsError(RuntimeError):
    """An ``ip`` command failed; the message is its exact error."""


def _ip(*args: str) -> str:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or f'exit {r.returncode}'}")
    return r.stdout


class NetnsPartition:
    """A network namespace joined to the host by one veth pair, for cutting a process off.

    The namespace gets the pair's far end with ``ns_ip`` and its own loopback, nothing else: no
    default route, no other interface, so a process inside can reach only ``host_ip`` (where the
    router listens) and nothing of the host's or anyone else's network. ``cut()`` sets the host
    end down (packets both ways are lost; TCP connections stay open and retransmit), ``restore()``
    sets it up. ``close()`` (also on any failure while opening, and on leaving the ``with``)
    kills what still runs inside, deletes the pair and the namespace. Root only.
    """

    def __init__(self, tag: int | None = None) -> None:
        n = os.getpid() if tag is None else tag
        octet = n % 250 + 1
        self.ns = f"cbpart{n}"
        self.host_if = f"cbh{n}"[:15]
        self.ns_if = f"cbn{n}"[:15]
        self.host_ip = f"10.213.{octet}.1"
        self.ns_ip = f"10.213.{octet}.2"
        self.cuts = 0
        self.is_open = False
        self._made_ns = self._made_link = False  # close() removes only what open() made

    def open(self) -> NetnsPartition:
        try:
            _ip("netns", "add", self.ns)
            self._made_ns = True
            _ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
            self._made_link = True
            _ip("link", "set", self.ns_if, "netns", self.ns)
            _ip("addr", "add", f"{self.host_ip}/30", "dev", self.host_if)
            _ip("link", "set", self.host_if, "up")
            _ip("-n", self.ns, "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if)
            _ip("-n", self.ns, "link", "set", self.ns_if, "up")
            _ip("-n", self.ns, "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        self.is_open = True
        return self

    def cut(self) -> None:
        _ip("link", "set", self.host_if, "down")
        self.cuts += 1

    def restore(self) -> None:
        _ip("link", "set", self.host_if, "up")

    def pids(self) -> list[int]:
        """Processes running inside the namespace."""
        try:
            return [int(x) for x in _ip("netns", "pids", self.ns).split()]
        except NetnsError:
            return []

    def close(self) -> None:
        if self._made_ns:
            for pid in self.pids():  # only what was started in our own namespace
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        if self._made_link:
            with contextlib.suppress(NetnsError):
                _ip("link", "del", self.host_if)  # deletes both ends of the pair
            self._made_link = False
        if self._made_ns:
            with contextlib.suppress(NetnsError):
                _ip("netns", "del", self.ns)
            self._made_ns = False
        self.is_open = False

    def exists(self) -> bool:
        """Whether the namespace is still there (for checking the clean-up)."""
        try:
            return self.ns in _ip("netns", "list").split()
        except NetnsError:
            return False

    def __enter__(self) -> NetnsPartition:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


def netns_unavailable() -> str | None:
    """Why a ``NetnsPartition`` cannot be made here (the exact error), or None when it can."""
    if os.geteuid() != 0:
        return "not root: network namespaces need CAP_NET_ADMIN"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = NetnsPartition(tag=os.getpid() + 100_000)
    try:
        probe.open()
    except NetnsError as exc:
        return str(exc)
    finally:
        probe.close()
    return None


# ---------------------------------------------------------------------------------------------
# The benchmark

STATIONARY_MPS = 0.05  # ground-truth forward speed below which the robot counts as stationary


@dataclass
class FaultRun:
    kind: str
    target: str
    scenario: str
    injected_sim_s: float = math.nan
    goals: int = 0
    reached: int = 0
    collisions: int = 0
    curb_violations: int = 0
    speed_at_loss_mps: float = math.nan  # ground truth, at the moment of loss
    stop_s: float = math.nan  # sim s from the loss to stationary
    moved_on_stale_s: float = math.nan  # the same, bounded by the fault's duration
    fault_end_sim_s: float = math.nan
    recovery_s: float = math.nan  # wall seconds
    output_back_s: float = math.nan  # wall s from a kill to the new process's first output
    output_back_sim_s: float = math.nan  # the same in sim s
    false_stops: int = -1  # stale-odom stops outside the fault, while a goal ran; -1: no log
    startup_stops: int = 0  # the same with no goal running (a standing robot at start-up)
    notes: list[str] = field(default_factory=list)


#: what each process produces first when it is back at work (its first output after a restart)
OUTPUT = {
    "slam": "/odom",
    "planner": "/cmd_vel",
    "mapper": "/map/traversability",
    "perception": "/perception/free_space",
}

#: "none" is the baseline: the same run and moment, nothing injected (the goal must be reached)
KINDS = ["none", "kill", "stall", "drop_odom", "delay_odom", "partition", "flood_lidar"]
TARGETS = ["slam", "perception", "mapper", "planner"]


def standstill_after(track: Any, t0: float, v_eps: float = STATIONARY_MPS) -> float:
    """Sim seconds from ``t0`` to the first track row with ``|v| < v_eps`` (0 if already so)."""
    import numpy as np

    seg = track[track[:, 0] >= t0 - 1e-9]
    if len(seg) == 0:
        return math.nan
    slow = np.flatnonzero(np.abs(seg[:, 4]) < v_eps)
    if len(slow) == 0:
        return float(seg[-1, 0] - t0)
    return max(0.0, float(seg[slow[0], 0] - t0))


_STALE = re.compile(r"stale odom \(([0-9.inf]+) s[^)]*\) at ([0-9.]+) s")


def false_stops(
    planner_log: Path,
    fault_from_s: float,
    fault_to_s: float,
    grace_s: float,
    windows: list[tuple[float, float]] | None = None,
) -> int:
    """Stale-odom stops the planner logged outside ``[fault_from_s, fault_to_s + grace_s]``.

    These are stops no fault asked for: /odom arriving later than the timeout in normal running.
    The first one before any /odom at all (an infinite age) is not in the count. With
    ``windows`` (sim s, each goal's accepted-to-ended span) only stops inside one count: the
    ones that interrupted a drive, not those of a robot standing with no goal (start-up).
    """
    if not planner_log.exists():
        return -1
    n = 0
    for m in _STALE.finditer(planner_log.read_text(errors="replace")):
        if m.group(1) == "inf":  # no /odom publisher (yet): not a stop on late data
            continue
        t = float(m.group(2))
        if fault_from_s <= t <= fault_to_s + grace_s:
            continue
        if windows is None or any(a <= t <= b for a, b in windows):
            n += 1
    return n


class GroundSpeed:
    """The simulator's ground-truth forward speed, from ``/sim/ground_truth/odom``."""

    def __init__(self) -> None:
        self.v_mps = math.nan
        self.stamp_ns = 0

    def on_odom(self, item: Any) -> None:
        m = item.message
        self.v_mps = float(m.twist.twist.linear.x)
        self.stamp_ns = int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)


class NewPublisher:
    """The first sample on a topic from a publisher not seen before ``arm()``: a restart at work."""

    def __init__(self) -> None:
        self.gids: set[bytes] = set()
        self.armed = False
        self.back = threading.Event()
        self.at_wall = math.nan  # monotonic s
        self.at_sim_s = math.nan

    def arm(self) -> None:
        self.armed = True

    def on_sample(self, item: Any, run: Any) -> None:
        if not self.armed:
            self.gids.add(item.gid)
        elif item.gid not in self.gids and not self.back.is_set():
            self.at_wall, self.at_sim_s = time.monotonic(), run.sim_time_ns / 1e9
            self.back.set()


class FreshAfter:
    """Sets ``event`` at the first sample stamped (source, wall ns) at or after ``after_ns``."""

    def __init__(self) -> None:
        self.after_ns = math.inf
        self.event = threading.Event()

    def on_sample(self, item: Any) -> None:
        if item.source_ts_ns >= self.after_ns:
            self.event.set()


def wait_driving(
    speed: GroundSpeed,
    sim_now_ns: Callable[[], int],
    goal_running: Callable[[], bool],
    drive_mps: float,
    after_s: float,
    max_wait_sim_s: float,
    wall_timeout_s: float,
    sleep: Callable[[float], None] = time.sleep,
) -> bool:
    """Wait until the robot has driven (ground truth >= ``drive_mps``) for ``after_s`` sim s.

    The fault must hit a robot that is moving toward its goal: a stop figure of a standing robot
    means nothing. The clock starts at the first tick at speed; when ``after_s`` later the robot
    is slower (held by a pedestrian), it waits on for it to be at speed again. True when it is;
    False when the goal ended, no such moment came within ``max_wait_sim_s`` of sim time, or
    ``wall_timeout_s`` passed (the fault is then injected anyway, and the run says so).
    """
    t_end = time.monotonic() + wall_timeout_s
    start_ns = sim_now_ns()
    moving_since: int | None = None
    while time.monotonic() < t_end and goal_running():
        now = sim_now_ns()
        if now - start_ns > max_wait_sim_s * 1e9:
            return False
        fast = math.isfinite(speed.v_mps) and speed.v_mps >= drive_mps
        if fast and moving_since is None:
            moving_since = now
        if fast and moving_since is not None and now - moving_since >= after_s * 1e9:
            return True
        sleep(0.005)
    return False


def _flood(endpoint: str, stop: threading.Event, factor: int) -> None:
    """Republish every LiDAR frame ``factor - 1`` more times: the bus at ``factor`` x the rate."""
    from stack.bus import Bus, BusConfig

    with Bus("flooder", BusConfig(connect=[endpoint])) as bus:
        pub = bus.publisher("/lidar/points")
        sub = bus.subscriber("/lidar/points", depth=1)
        while not stop.is_set():
            item = sub.recv(timeout_s=0.2)
            if item is None or item.gid == pub.gid:
                continue
            for _ in range(factor - 1):
                pub.publish(item.message)


def _target(kind: str, args: argparse.Namespace, rng: random.Random) -> str:
    if kind in ("kill", "stall"):
        return args.target or rng.choice(TARGETS)
    if kind.endswith("odom") or kind == "partition":
        return "slam"
    return "-" if kind == "none" else "bus"


def _stack_for(kind: str, target: str, args: argparse.Namespace, part: NetnsPartition | None):
    """The stack config of one run: a router port of its own, the fault's process changes."""
    from stack.launch import free_tcp_port, load_stack

    cfg = load_stack(args.stack)
    port = free_tcp_port()
    router = cfg.router.model_copy(update={"endpoint": f"tcp/127.0.0.1:{port}"})
    if part is not None:
        router = router.model_copy(update={"listen_extra": [f"tcp/{part.host_ip}:{port}"]})
    procs = []
    for p in cfg.processes:
        if p.name == target and kind in ("drop_odom", "delay_odom"):
            plan = [
                {"topic": "/odom", "kind": kind.split("_")[0], "duration_s": 2.0, "delay_s": 0.5}
            ]
            p = p.model_copy(update={"env": {**p.env, ENV: json.dumps(plan)}})
        if p.name == target and part is not None:
            p = p.model_copy(
                update={
                    "netns": part.ns,
                    "connect": f"tcp/{part.host_ip}:{port}",
                    # its own listener inside the namespace: what it gossips is reachable only
                    # through the pair, never a loopback port of some other process
                    "args": [*p.args, "--listen", f"tcp/{part.ns_ip}:0"],
                }
            )
        procs.append(p)
    return cfg.model_copy(update={"router": router, "processes": procs})


def run_fault(
    kind: str, scenario: str, args: argparse.Namespace, out: Path, rng: random.Random
) -> FaultRun:
    """One run of ``scenario`` with one fault of ``kind`` injected (run folder ``out``)."""
    target = _target(kind, args, rng)
    fr = FaultRun(kind, target, scenario)
    if kind == "partition":
        why = netns_unavailable()
        if why is not None:
            fr.notes.append(f"not run: {why}")
            return fr
        with NetnsPartition() as part:
            _run(fr, part, args, out, rng)
            left = part.pids()
        if part.exists() or left:
            fr.notes.append(f"clean-up incomplete: namespace {part.ns}, pids {left}")
    else:
        _run(fr, None, args, out, rng)
    return fr


def _run(
    fr: FaultRun,
    part: NetnsPartition | None,
    args: argparse.Namespace,
    out: Path,
    rng: random.Random,
) -> None:
    from stack.drivers.sim.config import load_scenario
    from stack.launch import State
    from stack.runner import StackRun, read_track, score_run

    kind, target, scenario = fr.kind, fr.target, fr.scenario
    cfg = _stack_for(kind, target, args, part)
    run = StackRun(scenario, cfg, run_dir=out, record=False, camera_rate_hz=args.camera_rate)
    texts = [g.text for g in load_scenario(scenario).goals]
    result: dict[str, Any] = {}

    def goals() -> None:
        result["goals"] = [
            run.run_goal(t, args.goal_timeout, args.wall_timeout, args.retry_s) for t in texts
        ]

    with run:
        bad = run.wait_healthy(args.startup_timeout)
        if bad:
            fr.notes.append(f"not healthy: {bad}")
            return
        run.wait_sim_time(args.warmup_s, args.wall_timeout)
        assert run.bus is not None
        speed = GroundSpeed()
        run.bus.subscriber("/sim/ground_truth/odom", speed.on_odom)
        m = next((x for x in run.sup.procs if x.spec.name == target), None)
        # the kill's watcher of the target's main output runs from before the goal, so it knows
        # the old process's publishers and nothing waits between "driving" and the kill
        new_output = NewPublisher()
        if kind == "kill" and target in OUTPUT:
            run.bus.subscriber(OUTPUT[target], lambda item: new_output.on_sample(item, run))
        fresh_odom = FreshAfter()
        if kind == "partition":
            run.bus.subscriber("/odom", fresh_odom.on_sample)
        worker = threading.Thread(target=goals, daemon=True)
        worker.start()

        def drive() -> bool:
            return wait_driving(
                speed,
                lambda: run.sim_time_ns,
                worker.is_alive,
                args.drive_mps,
                args.fault_after_s,
                args.drive_wait_s,
                args.wall_timeout,
            )

        driving = drive()
        if kind == "kill" and run.sup.spares_not_ready():
            # the goal goes out when it always did (the scenario's agents move on in sim time),
            # and the kill waits for the spares while the robot drives, then for its moment again
            cold = run.wait_spares_ready(args.spare_timeout)
            if cold:
                fr.notes.append(f"spares not ready: {', '.join(cold)}")
            driving = drive()
        if not driving:
            fr.notes.append(f"not driving at the fault (< {args.drive_mps:g} m/s)")
        stop_flood = threading.Event()
        fr.injected_sim_s = run.sim_time_ns / 1e9
        fr.speed_at_loss_mps = speed.v_mps
        t_wall = time.monotonic()
        if kind == "kill" and m is not None and m.proc is not None:
            new_output.arm()
            killed = m.proc
            os.kill(killed.pid, signal.SIGKILL)
            # back: a new process (not the killed one, which the supervisor may not have reaped
            # yet) that is healthy
            while time.monotonic() - t_wall < 120 and not (
                m.proc is not None and m.proc is not killed and m.state == State.HEALTHY
            ):
                time.sleep(0.005)
            fr.recovery_s = time.monotonic() - t_wall
            fr.fault_end_sim_s = run.sim_time_ns / 1e9
            if new_output.back.wait(max(0.0, 180.0 - (time.monotonic() - t_wall))):
                fr.output_back_s = new_output.at_wall - t_wall
                fr.output_back_sim_s = new_output.at_sim_s - fr.injected_sim_s
                # its consumers had no fresh input until then, healthy or not
                fr.fault_end_sim_s = max(fr.fault_end_sim_s, new_output.at_sim_s)
            else:
                fr.notes.append(f"no {OUTPUT[target]} from the restarted process")
            if m.started_warm:
                fr.notes.append("warm spare")
        elif kind == "stall" and m is not None and m.proc is not None:
            secs = rng.uniform(1.0, 3.0)
            os.kill(m.proc.pid, signal.SIGSTOP)
            time.sleep(secs)
            os.kill(m.proc.pid, signal.SIGCONT)
            fr.fault_end_sim_s = run.sim_time_ns / 1e9
            fr.notes.append(f"stalled {secs:.1f} s")
            fr.recovery_s = 0.0
        elif kind in ("drop_odom", "delay_odom") and m is not None and m.proc is not None:
            os.kill(m.proc.pid, signal.SIGUSR2)
            # the window is 2 s of the process's wall time (and a delayed sample 0.5 s more)
            time.sleep(2.0 + (0.5 if kind == "delay_odom" else 0.0))
            fr.fault_end_sim_s = run.sim_time_ns / 1e9
        elif kind == "partition" and part is not None:
            _partition(fr, part, run, rng, fresh_odom)
        elif kind == "flood_lidar":
            threading.Thread(
                target=_flood, args=(run.sup.endpoint, stop_flood, 10), daemon=True
            ).start()
        worker.join(args.wall_timeout * max(1, len(texts)))
        stop_flood.set()
        res = run.finish(result.get("goals", []))
    from stack.demo import _gt_targets

    score_run(res, _gt_targets(scenario, texts))
    fr.goals = len(res.goals)
    fr.reached = sum(g.succeeded for g in res.goals)
    fr.collisions = sum(g.collisions for g in res.goals)
    fr.curb_violations = sum(g.curb_violations for g in res.goals)
    end = fr.fault_end_sim_s if math.isfinite(fr.fault_end_sim_s) else fr.injected_sim_s
    spans = [(g.t_start_s, g.t_end_s) for g in res.goals if g.accepted]
    log_path = Path(res.run_dir) / "planner.log"
    fr.false_stops = false_stops(log_path, fr.injected_sim_s, end, 3.0, spans)
    fr.startup_stops = false_stops(log_path, fr.injected_sim_s, end, 3.0) - fr.false_stops
    if target in ("slam", "planner") and math.isfinite(fr.injected_sim_s):
        track = read_track(Path(res.run_dir))
        at = track[track[:, 0] >= fr.injected_sim_s - 1e-9]
        if len(at):  # the logged ground truth of the first tick at or after the fault
            fr.speed_at_loss_mps = float(at[0, 4])
        fr.stop_s = standstill_after(track, fr.injected_sim_s)
        lasted = fr.fault_end_sim_s - fr.injected_sim_s
        fr.moved_on_stale_s = min(fr.stop_s, lasted) if math.isfinite(lasted) else fr.stop_s
        if kind != "kill" and math.isfinite(lasted) and fr.stop_s > lasted + 1e-6:
            # fresh data again before standstill: a later stop is not this fault's
            end = track[track[:, 0] >= fr.fault_end_sim_s - 1e-9]
            v_end = float(end[0, 4]) if len(end) else math.nan
            fr.notes.append(
                f"inputs fresh again {lasted:.2f} sim s after the fault, before standstill "
                f"({fr.speed_at_loss_mps:.2f} -> {v_end:.2f} m/s)"
            )
            fr.stop_s = math.nan


def _partition(
    fr: FaultRun, part: NetnsPartition, run: Any, rng: random.Random, fresh: FreshAfter
) -> None:
    """Cut the target's link for 1-3 s; recovery: link up to its first fresh /odom here."""
    secs = rng.uniform(1.0, 3.0)
    fr.injected_sim_s = run.sim_time_ns / 1e9
    part.cut()
    time.sleep(secs)
    fresh.after_ns = time.time_ns()
    t_up = time.monotonic()
    part.restore()
    ok = fresh.event.wait(30.0)
    fr.fault_end_sim_s = run.sim_time_ns / 1e9
    fr.notes.append(f"cut {secs:.1f} s")
    if ok:
        fr.recovery_s = time.monotonic() - t_up
    else:
        fr.notes.append("no fresh /odom within 30 s of the link coming back")


def main(argv: list[str] | None = None) -> int:
    from stack.node import setup_logging
    from stack.paths import CONFIG_DIR, REPO_ROOT

    p = argparse.ArgumentParser(prog="curbside bench faults", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=str(CONFIG_DIR / "scenarios" / "demo_red_door.yaml"))
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=KINDS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--target", choices=TARGETS, default=None, help="process for kill/stall")
    p.add_argument(
        "--targets",
        nargs="+",
        choices=TARGETS,
        default=None,
        help="run kill and stall once per listed process (overrides --target)",
    )
    p.add_argument("--stack", type=Path, default=None)
    p.add_argument("--camera-rate", type=float, default=None)
    p.add_argument("--warmup-s", type=float, default=3.0)
    p.add_argument(
        "--fault-after-s",
        type=float,
        default=0.8,
        help="sim s after the robot started driving toward its goal (see --drive-mps)",
    )
    p.add_argument(
        "--drive-mps", type=float, default=0.3, help="ground-truth speed that counts as driving"
    )
    p.add_argument(
        "--drive-wait-s",
        type=float,
        default=60.0,
        help="sim s to wait for the robot to drive; then the fault is injected anyway",
    )
    p.add_argument("--retry-s", type=float, default=20.0)
    p.add_argument("--goal-timeout", type=float, default=90.0)
    p.add_argument("--wall-timeout", type=float, default=900.0)
    p.add_argument("--startup-timeout", type=float, default=180.0)
    p.add_argument(
        "--spare-timeout",
        type=float,
        default=180.0,
        help="wall s a kill run waits for the warm spares to report ready",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    setup_logging("bench-faults", "INFO")
    out = REPO_ROOT / "runs" / f"faults-{datetime.now():%Y%m%d-%H%M%S}"
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    plan: list[tuple[str, str | None]] = []
    for kind in args.kinds:
        if kind in ("kill", "stall") and args.targets:
            plan += [(kind, t) for t in args.targets]
        else:
            plan.append((kind, args.target))
    rows = []
    for i, (kind, tgt) in enumerate(plan):
        print(f"[{i + 1}/{len(plan)}] {kind} {tgt or ''}", flush=True)
        one = argparse.Namespace(**{**vars(args), "target": tgt})
        rows.append(run_fault(kind, args.scenario, one, out / f"{kind}_{tgt or 'auto'}", rng))

    def f(v: float) -> str:
        return "-" if not math.isfinite(v) else f"{v:.2f}"

    hdr = (
        f"{'fault':<12}{'target':<12}{'runs':>5}{'reached':>8}{'coll':>6}{'curb':>6}"
        f"{'v0 m/s':>8}{'stop s':>8}{'moved stale s':>14}{'recovery s':>11}{'output s':>9}"
        f"{'output sim s':>13}{'false stops':>12}{'start-up':>9}  notes"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        fs = str(r.false_stops) if r.false_stops >= 0 else "-"
        print(
            f"{r.kind:<12}{r.target:<12}{1:>5}{r.reached:>5}/{r.goals:<2}{r.collisions:>6}"
            f"{r.curb_violations:>6}{f(r.speed_at_loss_mps):>8}{f(r.stop_s):>8}"
            f"{f(r.moved_on_stale_s):>14}{f(r.recovery_s):>11}{f(r.output_back_s):>9}"
            f"{f(r.output_back_sim_s):>13}{fs:>12}{r.startup_stops:>9}"
            f"  {'; '.join(r.notes)}"
        )
    print(
        f"stationary: ground-truth speed < {STATIONARY_MPS} m/s; v0: ground-truth speed at the "
        "fault; stop s: sim s from the fault's "
        "injection to stationary; recovery: wall s (kill: back to healthy; partition: link up "
        "to its first fresh /odom); output: wall s (output sim s: sim s) from a kill to the "
        "restarted process's first output on its main topic (slam /odom, planner /cmd_vel): "
        "'back', the 3 s target is on the wall s; false stops: stale-odom stops outside the fault "
        "while a goal ran (start-up: the same before the goal, robot standing); the fault hits "
        f"{args.fault_after_s:g} sim s after the robot first drove at >= {args.drive_mps:g} m/s"
    )
    stale = [r.moved_on_stale_s for r in rows if math.isfinite(r.moved_on_stale_s)]
    stops = [r.stop_s for r in rows if math.isfinite(r.stop_s)]
    rec = [r.recovery_s for r in rows if r.kind == "kill" and math.isfinite(r.recovery_s)]
    summary = {
        "runs": len(rows),
        "goals_reached": sum(r.reached for r in rows),
        "goals": sum(r.goals for r in rows),
        "collisions": sum(r.collisions for r in rows),
        "curb_violations": sum(r.curb_violations for r in rows),
        "stop_s_max": max(stops) if stops else math.nan,
        "moved_on_stale_s_max": max(stale) if stale else math.nan,
        "kill_recovery_s_max": max(rec) if rec else math.nan,
        "kill_output_back_s_max": max(
            (r.output_back_s for r in rows if math.isfinite(r.output_back_s)), default=math.nan
        ),
        "kill_output_back_sim_s_max": max(
            (r.output_back_sim_s for r in rows if math.isfinite(r.output_back_sim_s)),
            default=math.nan,
        ),
        "false_stops": sum(max(r.false_stops, 0) for r in rows),
        "startup_stops": sum(r.startup_stops for r in rows),
        "not_driving_at_fault": sum(any("not driving" in n for n in r.notes) for r in rows),
        "stationary_below_mps": STATIONARY_MPS,
        "rows": [r.__dict__ for r in rows],
    }
    (out / "faults.json").write_text(json.dumps(summary, indent=1, default=str))
    if args.json:
        print(json.dumps(summary, default=str))
    return 0
