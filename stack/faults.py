"""Fault injection: the publisher-side hook and ``curbside bench faults``.

A process started with ``CURBSIDE_FAULTS`` set (JSON: a list of ``{"topic": "/odom", "kind":
"drop" | "delay", "duration_s": 2.0, "delay_s": 0.5}``) arms those faults on its publishers of
the named topics; ``SIGUSR2`` starts them, and each lasts ``duration_s``. Without the variable the
hook costs one ``None`` check per publish. Other faults need no cooperation from the process:
``kill -9`` (the supervisor restarts it), ``SIGSTOP``/``SIGCONT`` (a stall), and a flood of
LiDAR frames at ten times the nominal rate from a separate publisher.

``curbside bench faults`` runs a navigation scenario once per fault kind while injecting it, and
prints per kind: runs, goals reached, collisions, curb violations, the longest time the robot
moved on stale data (from a fault on localisation or planning to the robot standing still, in sim
time), and the recovery time (a killed process back to healthy; a stalled one back to work).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import signal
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
# The benchmark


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
    moved_on_stale_s: float = math.nan  # sim s the robot moved while the fault lasted
    fault_end_sim_s: float = math.nan
    recovery_s: float = math.nan  # wall seconds
    notes: list[str] = field(default_factory=list)


KINDS = ["kill", "stall", "drop_odom", "delay_odom", "flood_lidar"]
TARGETS = ["slam", "perception", "mapper", "planner"]


def _standstill_after(track: Any, t0: float, v_eps: float = 0.05) -> float:
    """Sim seconds from ``t0`` until the robot's speed is below ``v_eps`` (0 if not moving)."""
    import numpy as np

    seg = track[track[:, 0] >= t0]
    if len(seg) == 0:
        return math.nan
    slow = np.flatnonzero(np.abs(seg[:, 4]) < v_eps)
    if len(slow) == 0:
        return float(seg[-1, 0] - t0)
    return float(seg[slow[0], 0] - t0)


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


def run_fault(kind: str, scenario: str, args: argparse.Namespace, out: Path, rng: random.Random):
    from stack.launch import State, load_stack
    from stack.runner import StackRun, read_track, score_run

    cfg = load_stack(args.stack)
    target = (
        (args.target or rng.choice(TARGETS))
        if kind in ("kill", "stall")
        else ("slam" if kind.endswith("odom") else "bus")
    )
    procs = []
    for p in cfg.processes:
        if p.name == "slam" and kind in ("drop_odom", "delay_odom"):
            plan = [
                {"topic": "/odom", "kind": kind.split("_")[0], "duration_s": 2.0, "delay_s": 0.5}
            ]
            p = p.model_copy(update={"env": {**p.env, ENV: json.dumps(plan)}})
        procs.append(p)
    cfg = cfg.model_copy(update={"processes": procs})
    fr = FaultRun(kind, target, scenario)
    run = StackRun(scenario, cfg, run_dir=out / kind, record=False, camera_rate_hz=args.camera_rate)
    from stack.drivers.sim.config import load_scenario

    texts = [g.text for g in load_scenario(scenario).goals]
    result = {}

    def goals() -> None:
        result["goals"] = [
            run.run_goal(t, args.goal_timeout, args.wall_timeout, args.retry_s) for t in texts
        ]

    with run:
        bad = run.wait_healthy(args.startup_timeout)
        if bad:
            fr.notes.append(f"not healthy: {bad}")
            return fr
        run.wait_sim_time(args.warmup_s, args.wall_timeout)
        worker = threading.Thread(target=goals, daemon=True)
        worker.start()
        run.wait_sim_time(args.fault_after_s, args.wall_timeout)
        fr.injected_sim_s = run.sim_time_ns / 1e9
        m = next((x for x in run.sup.procs if x.spec.name == target), None)
        stop_flood = threading.Event()
        t_wall = time.monotonic()
        if kind == "kill" and m is not None and m.proc is not None:
            os.kill(m.proc.pid, signal.SIGKILL)
            time.sleep(0.5)
            while time.monotonic() - t_wall < 60 and m.state != State.HEALTHY:
                time.sleep(0.05)
            fr.recovery_s = time.monotonic() - t_wall
            fr.fault_end_sim_s = run.sim_time_ns / 1e9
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
            fr.fault_end_sim_s = fr.injected_sim_s + 2.0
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
    if target in ("slam", "planner") and math.isfinite(fr.injected_sim_s):
        # the robot moving on stale data: from the fault until it stood still, but no longer
        # than the fault lasted (after it the inputs are fresh again and driving on is right)
        t_still = _standstill_after(read_track(Path(res.run_dir)), fr.injected_sim_s)
        lasted = fr.fault_end_sim_s - fr.injected_sim_s
        fr.moved_on_stale_s = min(t_still, lasted) if math.isfinite(lasted) else t_still
    return fr


def main(argv: list[str] | None = None) -> int:
    from stack.node import setup_logging
    from stack.paths import CONFIG_DIR, REPO_ROOT

    p = argparse.ArgumentParser(prog="curbside bench faults", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=str(CONFIG_DIR / "scenarios" / "demo_red_door.yaml"))
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=KINDS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--target", choices=TARGETS, default=None, help="process for kill/stall")
    p.add_argument("--stack", type=Path, default=None)
    p.add_argument("--camera-rate", type=float, default=None)
    p.add_argument("--warmup-s", type=float, default=3.0)
    p.add_argument("--fault-after-s", type=float, default=4.0, help="sim s after the goal")
    p.add_argument("--retry-s", type=float, default=20.0)
    p.add_argument("--goal-timeout", type=float, default=90.0)
    p.add_argument("--wall-timeout", type=float, default=900.0)
    p.add_argument("--startup-timeout", type=float, default=180.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    setup_logging("bench-faults", "INFO")
    out = REPO_ROOT / "runs" / f"faults-{datetime.now():%Y%m%d-%H%M%S}"
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    rows = []
    for i, kind in enumerate(args.kinds):
        print(f"[{i + 1}/{len(args.kinds)}] {kind}", flush=True)
        rows.append(run_fault(kind, args.scenario, args, out, rng))

    def f(v: float) -> str:
        return "-" if not math.isfinite(v) else f"{v:.2f}"

    hdr = (
        f"{'fault':<12}{'target':<12}{'runs':>5}{'reached':>8}{'coll':>6}{'curb':>6}"
        f"{'moved stale s':>14}{'recovery s':>11}  notes"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(
            f"{r.kind:<12}{r.target:<12}{1:>5}{r.reached:>5}/{r.goals:<2}{r.collisions:>6}"
            f"{r.curb_violations:>6}{f(r.moved_on_stale_s):>14}{f(r.recovery_s):>11}  "
            f"{'; '.join(r.notes)}"
        )
    stale = [r.moved_on_stale_s for r in rows if math.isfinite(r.moved_on_stale_s)]
    rec = [r.recovery_s for r in rows if r.kind == "kill" and math.isfinite(r.recovery_s)]
    summary = {
        "runs": len(rows),
        "goals_reached": sum(r.reached for r in rows),
        "goals": sum(r.goals for r in rows),
        "collisions": sum(r.collisions for r in rows),
        "curb_violations": sum(r.curb_violations for r in rows),
        "moved_on_stale_s_max": max(stale) if stale else math.nan,
        "kill_recovery_s_max": max(rec) if rec else math.nan,
        "rows": [r.__dict__ for r in rows],
    }
    (out / "faults.json").write_text(json.dumps(summary, indent=1, default=str))
    if args.json:
        print(json.dumps(summary, default=str))
    return 0
