"""Run the whole stack on a simulated scenario and measure what happened.

This is the engine of ``curbside demo`` and ``curbside bench nav``: it starts the router and the
processes of ``config/stack.yaml`` under the supervisor (the simulator in lockstep, every other
process on sim time), sends the text goals one by one through ``/goal/text``, follows
``/goal/status`` to each outcome, and then computes the figures from the simulator's
ground-truth track (``sim_track.csv`` in the run folder) and its event log: success, collisions,
curb violations, minimum curb clearance, minimum pedestrian distance, path length against the
straight-line distance, and time to goal. It also samples each process's resident memory.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import threading
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import yaml

from stack import msgs
from stack.bus import Bus, BusConfig, ServiceError
from stack.launch import StackConfig, State, Supervisor, load_stack
from stack.paths import REPO_ROOT

log = logging.getLogger("curbside.run")
GoalStatus = msgs.msg_class("curbside_msgs/msg/GoalStatus")
#: How far from the ground-truth target's footprint the robot may stop and still have reached it.
#: The planner stops within ``GoalsConfig.max_standoff_m`` (2.5 m) of the footprint *it*
#: estimated from detections; 0.5 m more allows for that estimate's error. The wrong object of
#: the same kind is metres further.
TARGET_TOLERANCE_M = 3.0
#: wall seconds without a new /clock after which the simulation counts as ended
CLOCK_STOPPED_S = 60.0
#: how the planner's refusal ends while the robot turns to look for what was asked
LOOKING = ("; looking round", "; looking ahead")
#: ... and the glance at an object glimpsed (``PlannerNodeConfig.glance_range_m``)
LOOKING_CLOSER = "; looking closer at ["
TERMINAL = {
    GoalStatus.SUCCEEDED: "succeeded",
    GoalStatus.FAILED: "failed",
    GoalStatus.CANCELLED: "cancelled",
}


@dataclass
class GoalResult:
    text: str
    accepted: bool = False
    outcome: str = "not sent"
    reason: str = ""
    label: str = ""
    target_xy_m: tuple[float, float] | None = None
    t_start_s: float = math.nan
    t_end_s: float = math.nan
    time_to_goal_s: float = math.nan
    path_length_m: float = math.nan
    straight_line_m: float = math.nan
    path_over_shortest: float = math.nan
    min_curb_clearance_m: float = math.nan
    min_pedestrian_distance_m: float = math.nan
    collisions: int = 0
    curb_violations: int = 0
    obstacle_contacts: int = 0
    succeeded: bool = False
    gt_target_xy_m: tuple[float, float] | None = None
    gt_target_footprint_m: tuple[float, float, float, float] | None = None
    #: distance from where the robot ended to the ground-truth target's footprint
    gt_target_error_m: float = math.nan


@dataclass(frozen=True)
class GroundTruthTarget:
    """Where a scenario goal's target really is: its centre and footprint in the world frame."""

    xy_m: tuple[float, float]
    footprint_m: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max


def distance_to_box(xy: np.ndarray, box: tuple[float, float, float, float]) -> float:
    """Distance from a point to an axis-aligned box (0 inside it)."""
    dx = max(box[0] - xy[0], 0.0, xy[0] - box[2])
    dy = max(box[1] - xy[1], 0.0, xy[1] - box[3])
    return float(math.hypot(dx, dy))


@dataclass
class RunResult:
    scenario: str
    run_dir: str
    goals: list[GoalResult] = field(default_factory=list)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    peak_rss_mb: dict[str, float] = field(default_factory=dict)
    peak_rss_total_mb: float = 0.0
    processes_gave_up: list[str] = field(default_factory=list)
    error: str = ""


def read_track(run_dir: Path) -> np.ndarray:
    """The simulator's ground-truth track: t, x, y, yaw, v, curb clearance, pedestrian distance."""
    path = run_dir / "sim_track.csv"
    if not path.exists():
        return np.zeros((0, 7))
    with path.open() as f:
        rows = [[float(v) for v in r] for r in csv.reader(f) if r and r[0] != "t_s"]
    return np.array(rows).reshape(-1, 7)


def _events(run_dir: Path) -> list[dict]:
    path = run_dir / "sim_summary.json"
    if not path.exists():
        return []
    return json.loads(path.read_text()).get("event_log", [])


def map_to_world(xy_map: np.ndarray, start_pose: np.ndarray) -> np.ndarray:
    """A point of slam's map frame in the simulator's world frame.

    slam's map frame is the robot's pose when it started (gravity-aligned, yaw 0), and the robot
    stands still until its first goal, so the first ground-truth pose of the track is the map
    frame's pose in the world.
    """
    x0, y0, yaw0 = start_pose
    c, s = math.cos(yaw0), math.sin(yaw0)
    return np.array([x0 + c * xy_map[0] - s * xy_map[1], y0 + s * xy_map[0] + c * xy_map[1]])


def score_goal(g: GoalResult, track: np.ndarray, events: list[dict]) -> None:
    """Fill a goal's figures from the ground-truth track between its start and end."""
    if not math.isfinite(g.t_start_s):
        return
    t_end = g.t_end_s if math.isfinite(g.t_end_s) else (track[-1, 0] if len(track) else g.t_start_s)
    seg = track[(track[:, 0] >= g.t_start_s) & (track[:, 0] <= t_end)]
    if len(seg) >= 2:
        g.path_length_m = float(np.sum(np.linalg.norm(np.diff(seg[:, 1:3], axis=0), axis=1)))
        g.min_curb_clearance_m = float(np.min(seg[:, 5]))
        ped = float(np.min(seg[:, 6]))
        g.min_pedestrian_distance_m = ped if ped < 999.0 else math.inf  # 1e3: no pedestrians
        # the straight line is a lower bound of the shortest path, so the ratio is an upper
        # bound of path length over the shortest path
        if g.outcome == "succeeded":
            # the planner stops at a standoff pose in front of the object: that is the goal
            g.straight_line_m = float(np.hypot(*(seg[-1, 1:3] - seg[0, 1:3])))
        elif g.target_xy_m is not None:
            target = map_to_world(np.array(g.target_xy_m), track[0, 1:4])
            g.straight_line_m = float(np.hypot(*(target - seg[0, 1:3])))
        if g.straight_line_m > 0.5:  # a goal reached where it started has no meaningful ratio
            g.path_over_shortest = g.path_length_m / g.straight_line_m

    if len(track) and g.gt_target_footprint_m is not None:
        # where the robot was when the goal ended (a goal can end at once when already there)
        end = track[int(np.argmin(np.abs(track[:, 0] - t_end))), 1:3]
        g.gt_target_error_m = distance_to_box(end, g.gt_target_footprint_m)
    in_goal = [e for e in events if g.t_start_s <= e["t_s"] <= t_end]
    g.collisions = sum(e["kind"] == "pedestrian_collision" for e in in_goal)
    g.curb_violations = sum(e["kind"] == "curb_contact" for e in in_goal)
    g.obstacle_contacts = sum(e["kind"] == "obstacle_contact" for e in in_goal)
    if g.outcome == "succeeded":
        g.time_to_goal_s = t_end - g.t_start_s
    # reaching the wrong object is not a success: the end must be near the ground-truth target
    right_place = g.gt_target_footprint_m is None or g.gt_target_error_m <= TARGET_TOLERANCE_M
    g.succeeded = (
        g.outcome == "succeeded" and right_place and g.collisions == 0 and g.curb_violations == 0
    )


class RunAbortedError(Exception):
    """The run was told to stop (its ``abort`` event was set) while it waited."""


class StackRun:
    """One supervised run of the stack on a scenario.

    Every wait of the run (for health, for sim time, for a goal's outcome) returns within a
    second of ``abort`` being set (a goal's service call in flight, within its own timeout),
    with :class:`RunAbortedError`; leaving the ``with`` block then stops every process the run
    started. A run driven from a worker thread is stopped this way: Ctrl-C reaches only the
    main thread.
    """

    def __init__(
        self,
        scenario: str,
        stack: StackConfig | None = None,
        run_dir: Path | None = None,
        realtime: bool = False,
        record: bool = True,
        camera_rate_hz: float | None = None,
        abort: threading.Event | None = None,
    ) -> None:
        self.scenario = scenario
        self.abort = abort if abort is not None else threading.Event()
        self.cfg = stack or load_stack()
        if run_dir is None:
            run_dir = REPO_ROOT / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S")
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        clock = "realtime" if realtime else "lockstep"
        extra = {"sim": ["--scenario", scenario, "--clock", clock]}
        if camera_rate_hz:
            extra["sim"] += ["--camera-rate", str(camera_rate_hz)]
        if record:
            extra["recorder"] = ["--rrd", str(self.run_dir / "run.rrd")]
        only = [p.name for p in self.cfg.processes if record or p.name != "recorder"]
        (self.run_dir / "stack.yaml").write_text(yaml.safe_dump(self.cfg.model_dump(mode="json")))
        self.sup = Supervisor(self.cfg, extra_args=extra, run_dir=self.run_dir, only=only)
        self._thread: threading.Thread | None = None
        self.bus: Bus | None = None
        self.sim_time_ns = 0
        self.clock_wall_s = time.monotonic()

    def __enter__(self) -> StackRun:
        self.t0 = time.monotonic()
        self.sup.start()
        self._thread = threading.Thread(target=self.sup.run, daemon=True)
        self._thread.start()
        self.bus = Bus(f"runner_{int(time.time())}", BusConfig(connect=[self.sup.endpoint]))
        self.bus.subscriber("/clock", self._on_clock)
        self.status = self.bus.subscriber("/goal/status", depth=1000)
        self.client = self.bus.client("/goal/text")
        return self

    def _on_clock(self, item) -> None:
        t = msgs.stamp_to_ns(item.message.clock)
        if t != self.sim_time_ns:
            self.clock_wall_s = time.monotonic()
        self.sim_time_ns = t

    def __exit__(self, *exc: object) -> None:
        if self.bus is not None:
            self.bus.close()
        self.sup.stop()

    def _pause(self, seconds: float) -> None:
        """Sleep ``seconds``, or raise :class:`RunAbortedError` as soon as the run is aborted."""
        if self.abort.wait(seconds):
            raise RunAbortedError(f"{self.scenario}: aborted")

    def wait_healthy(self, timeout_s: float) -> list[str]:
        """Wait until every process is healthy; returns the names of those that are not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            bad = [m.spec.name for m in self.sup.procs if m.state != State.HEALTHY]
            if not bad:
                return []
            if any(m.state in (State.GAVE_UP, State.EXITED) for m in self.sup.procs):
                break
            self._pause(0.5)
        return [m.spec.name for m in self.sup.procs if m.state != State.HEALTHY]

    def wait_spares_ready(self, timeout_s: float) -> list[str]:
        """Wait until every standby process has a warm spare that reported ready (imports and
        warm-up done); returns the names of those that have not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            bad = self.sup.spares_not_ready()
            if not bad:
                return []
            self._pause(0.2)
        return self.sup.spares_not_ready()

    def wait_sim_time(self, seconds: float, wall_timeout_s: float) -> bool:
        target = self.sim_time_ns + int(seconds * 1e9)
        deadline = time.monotonic() + wall_timeout_s
        while time.monotonic() < deadline:
            if self.sim_time_ns >= target:
                return True
            self._pause(0.1)
        return False

    def run_goal(
        self,
        text: str,
        sim_timeout_s: float,
        wall_timeout_s: float,
        retry_for_sim_s: float = 20.0,
    ) -> GoalResult:
        """Send one goal and follow it.

        A refused goal is asked again every 2 s of sim time for ``retry_for_sim_s`` (the target
        may not be in the object map yet); while the planner answers that the robot is turning
        to look for it (round, ahead, or closer at what it glimpsed), the window starts again,
        so that it closes ``retry_for_sim_s`` after the look.
        """
        g = GoalResult(text)
        retry_until = self.sim_time_ns + int(retry_for_sim_s * 1e9)
        wall_deadline = time.monotonic() + wall_timeout_s
        while True:
            try:
                r = self.client.call(self.client.request(text=text), timeout_s=15.0)
            except ServiceError as exc:
                g.outcome, g.reason = "error", str(exc)
                return g
            if r.reason.endswith(LOOKING) or LOOKING_CLOSER in r.reason:
                # the robot turns to see round it: the user asks again once it has looked
                retry_until = max(retry_until, self.sim_time_ns + int(retry_for_sim_s * 1e9))
            if r.accepted or self.sim_time_ns >= retry_until or time.monotonic() > wall_deadline:
                break
            g.reason = r.reason
            self.wait_sim_time(2.0, 60.0)
        g.t_start_s = self.sim_time_ns / 1e9
        if not r.accepted:
            # nothing was driven for a refused goal: its window is empty, so the next goals'
            # collisions and curb contacts are not counted against it too
            g.outcome, g.reason = "refused", r.reason
            g.t_end_s = g.t_start_s
            return g
        g.accepted, g.label = True, r.label
        g.target_xy_m = (float(r.position.x), float(r.position.y))
        sim_deadline = self.sim_time_ns + int(sim_timeout_s * 1e9)
        while time.monotonic() < wall_deadline and self.sim_time_ns < sim_deadline:
            if time.monotonic() - self.clock_wall_s > CLOCK_STOPPED_S:
                g.outcome, g.reason = "timeout", "the simulation stopped (scenario duration)"
                g.t_end_s = self.sim_time_ns / 1e9
                return g
            self._pause(0.0)
            item = self.status.recv(timeout_s=1.0)
            if item is None or item.message.goal_id != r.goal_id:
                continue
            if item.message.status in TERMINAL:
                g.outcome = TERMINAL[item.message.status]
                g.reason = item.message.reason
                g.t_end_s = msgs.stamp_to_ns(item.message.header.stamp) / 1e9
                return g
        g.outcome, g.reason = "timeout", "no outcome before the time limit"
        g.t_end_s = self.sim_time_ns / 1e9
        with contextlib.suppress(ServiceError):
            self.client.call(self.client.request(text="cancel"), timeout_s=5.0)
        return g

    def finish(self, goals: list[GoalResult]) -> RunResult:
        res = RunResult(self.scenario, str(self.run_dir), goals)
        res.sim_time_s = self.sim_time_ns / 1e9
        res.wall_time_s = time.monotonic() - self.t0
        res.peak_rss_mb = {m.spec.name: m.peak_rss_bytes / 2**20 for m in self.sup.procs}
        res.peak_rss_mb["router"] = self.sup.router_peak_rss_bytes / 2**20
        res.peak_rss_total_mb = self.sup.peak_total_rss_bytes / 2**20
        res.processes_gave_up = [m.spec.name for m in self.sup.procs if m.state == State.GAVE_UP]
        return res


def score_run(res: RunResult, gt_targets: list[GroundTruthTarget | None]) -> RunResult:
    """Score every goal from the files the simulator left in the run folder."""
    run_dir = Path(res.run_dir)
    track, events = read_track(run_dir), _events(run_dir)
    for g, gt in zip(res.goals, gt_targets, strict=False):
        if gt is not None:
            g.gt_target_xy_m, g.gt_target_footprint_m = gt.xy_m, gt.footprint_m
        score_goal(g, track, events)
    return res


def totals(results: list[RunResult]) -> dict[str, float]:
    goals = [g for r in results for g in r.goals]
    n = len(goals)

    def fin(vals: list[float]) -> list[float]:
        return [v for v in vals if math.isfinite(v)]

    clear = fin([g.min_curb_clearance_m for g in goals])
    ped = fin([g.min_pedestrian_distance_m for g in goals])
    ratio = fin([g.path_over_shortest for g in goals if g.succeeded])
    ttg = fin([g.time_to_goal_s for g in goals if g.succeeded])
    return {
        "goals": n,
        "success_rate": sum(g.succeeded for g in goals) / n if n else 0.0,
        "collisions": sum(g.collisions for g in goals),
        "curb_violations": sum(g.curb_violations for g in goals),
        "min_curb_clearance_m": min(clear) if clear else math.nan,
        "min_pedestrian_distance_m": min(ped) if ped else math.nan,
        "path_over_shortest_median": float(np.median(ratio)) if ratio else math.nan,
        "time_to_goal_s_median": float(np.median(ttg)) if ttg else math.nan,
    }


def as_dict(res: RunResult) -> dict:
    return asdict(res)
