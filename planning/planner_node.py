"""The planner process: text goals, global path, MPC and the safety layer.

Consumes ``/odom`` (map -> base_link pose and twist), ``/map/traversability`` (GridMap with the
cost and signed-distance layers), ``/map/objects``, ``/map/agents`` and ``/safety/estop``; serves
``/goal/text`` (``curbside go``). Produces ``/cmd_vel`` on every control tick (also when idle:
in lockstep the simulator waits for it), ``/plan/global``, ``/plan/local`` (the MPC prediction)
and ``/goal/status``.

Why it is shaped this way: goal resolution, planning, control and safety are pure cores in
``planning/``; this node only turns messages into their inputs, keeps the goal's state machine,
and makes sure that whatever happens (stale inputs, solver failure, a bad message) the command
it publishes is one the safety layer let through.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field

from planning.global_planner import GlobalPlanner, PlannerConfig, Replanner
from planning.goals import GoalAccepted, GoalConfig, GoalRefused, GoalResolver, Intent
from planning.messages import agents_from_msg, grid_from_msg, objects_from_msg
from planning.mpc import MpcConfig, MpcController
from planning.safety import SafetyConfig, SafetyInputs, SafetyMonitor, SafetyState
from stack import msgs
from stack.bus import BusConfig
from stack.config import Section
from stack.node import WARN, Node, node_main

GoalStatus = msgs.msg_class("curbside_msgs/msg/GoalStatus")
TextGoalResponse = msgs.msg_class("curbside_msgs/srv/TextGoal_Response")


class PlannerNodeConfig(Section):
    rate_hz: float = Field(20.0, gt=0)
    goal_tolerance_m: float = Field(0.35, gt=0)
    no_path_timeout_s: float = Field(10.0, gt=0)
    goal_timeout_s: float = Field(300.0, gt=0)
    status_rate_hz: float = Field(2.0, gt=0)
    # The LiDAR cannot see the ground close around the robot (the Mid-360 looks down 7 degrees
    # at most): unobserved cells this close to the robot are taken as the ground it stands on.
    blind_zone_m: float = Field(3.5, ge=0)
    blind_zone_cost: float = Field(0.3, ge=0, lt=1)
    goals: GoalConfig = GoalConfig()
    global_planner: PlannerConfig = PlannerConfig()
    mpc: MpcConfig = MpcConfig()
    safety: SafetyConfig = SafetyConfig()


@dataclass
class ActiveGoal:
    goal_id: int
    text: str
    label: str
    pose: np.ndarray  # (x, y, yaw)
    started_ns: int
    status: int = GoalStatus.ACTIVE
    reason: str = ""
    last_path_ns: int = 0


def _yaw(q: np.ndarray) -> float:
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def assume_blind_zone(grid: Any, xy: np.ndarray, radius_m: float, cost: float) -> Any:
    """Unobserved cells within ``radius_m`` of ``xy`` become traversable at ``cost``."""
    cx, cy = grid.cell_centers()
    near = np.hypot(cx[None, :] - xy[0], cy[:, None] - xy[1]) <= radius_m
    fill = near & ~np.isfinite(grid.cost)
    if not fill.any():
        return grid
    new_cost = grid.cost.copy()
    new_cost[fill] = cost
    return dataclasses.replace(grid, cost=new_cost)


def twist(stamp_ns: int, v: float, w: float) -> Any:
    return msgs.TwistStamped(
        header=msgs.header(stamp_ns, "base_link"),
        twist=msgs.Twist(
            linear=msgs.Vector3(x=float(v), y=0.0, z=0.0),
            angular=msgs.Vector3(x=0.0, y=0.0, z=float(w)),
        ),
    )


class PlannerNode(Node):
    def __init__(
        self, cfg: PlannerNodeConfig, bus_cfg: BusConfig, use_sim_time: bool, encoder: Any = None
    ) -> None:
        super().__init__("planner", bus_cfg, use_sim_time)
        self.cfg = cfg
        if encoder is None:
            from perception.text import load_text_encoder

            encoder = load_text_encoder()
        self.resolver = GoalResolver(encoder, cfg.goals)
        self.replanner = Replanner(GlobalPlanner(cfg.global_planner))
        self.mpc = MpcController(cfg.mpc)
        self.safety = SafetyMonitor(cfg.safety)
        self.goal: ActiveGoal | None = None
        self._next_goal_id = 1
        self.paused_until_ns = 0
        self.estop = False
        self.start_pose: np.ndarray | None = None
        self.grid = None
        self.objects: list = []
        self.agents = None
        self.last_command = np.zeros(2)
        self.odom = self.subscribe("/odom", self._on_odom, max_age_s=cfg.safety.odom_timeout_s)
        self.map_in = self.subscribe(
            "/map/traversability", self._on_grid, max_age_s=cfg.safety.map_timeout_s
        )
        self.subscribe("/map/objects", self._on_objects, max_age_s=5.0)
        self.subscribe("/map/agents", self._on_agents, max_age_s=1.0)
        self.subscribe("/safety/estop", self._on_estop, max_age_s=math.inf)
        self.cmd_pub = self.publisher("/cmd_vel")
        self.global_pub = self.publisher("/plan/global")
        self.local_pub = self.publisher("/plan/local")
        self.status_pub = self.publisher("/goal/status")
        self.bus.service("/goal/text", self._on_text_goal)
        self.every(cfg.rate_hz, self.control, name="control")
        self.every(cfg.status_rate_hz, self.publish_status, name="status")
        self.pose: np.ndarray | None = None
        self.velocity = np.zeros(2)

    # -- inputs ---------------------------------------------------------------------------
    def _on_odom(self, m: Any) -> None:
        od = msgs.from_odometry(m)
        pose = np.array([od.position[0], od.position[1], _yaw(od.q_xyzw)])
        if not np.all(np.isfinite(pose)):
            raise ValueError("non-finite pose")
        self.pose = pose
        self.velocity = np.array([od.linear[0], od.angular[2]])
        if self.start_pose is None:
            self.start_pose = pose.copy()

    def _on_grid(self, m: Any) -> None:
        grid = grid_from_msg(m)
        if self.pose is not None and self.cfg.blind_zone_m > 0:
            grid = assume_blind_zone(
                grid, self.pose[:2], self.cfg.blind_zone_m, self.cfg.blind_zone_cost
            )
        self.grid = grid

    def _on_objects(self, m: Any) -> None:
        self.objects = objects_from_msg(m)

    def _on_agents(self, m: Any) -> None:
        self.agents = agents_from_msg(m)

    def _on_estop(self, m: Any) -> None:
        self.estop = bool(m.data)
        if self.estop:  # act within this tick, not the next control period
            self._publish_command(0.0, 0.0)
            self.log.warning("e-stop engaged")

    # -- the goal service -----------------------------------------------------------------
    def _response(self, accepted: bool, reason: str, intent: str = "", **kw: Any) -> Any:
        pos = kw.pop("position", np.zeros(3))
        return TextGoalResponse(
            accepted=accepted,
            reason=reason,
            goal_id=kw.pop("goal_id", 0),
            intent=intent,
            label=kw.pop("label", ""),
            position=msgs.Point(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
            score=float(kw.pop("score", 0.0)),
            candidates=kw.pop("candidates", []),
        )

    def _on_text_goal(self, req: Any) -> Any:
        with self.lock:
            return self._handle_text(str(req.text))

    def _handle_text(self, text: str) -> Any:
        if self.pose is None:
            return self._response(False, "no localisation yet (no /odom); try again shortly")
        cmd, outcome = self.resolver.handle(
            text, self.objects, self.pose, self.grid, start_pose=self.start_pose
        )
        if isinstance(outcome, GoalRefused):
            cands = [f"{c.label} ({c.score:.2f})" for c in outcome.candidates]
            self.log.info("refused %r: %s", text, outcome.reason)
            return self._response(False, outcome.reason, candidates=cands)
        assert cmd is not None
        if cmd.intent in (Intent.STOP, Intent.CANCEL):
            had = self.goal is not None
            self._end_goal(GoalStatus.CANCELLED, f"{cmd.intent.value} requested")
            return self._response(True, "stopped" if had else "no active goal", cmd.intent.value)
        if cmd.intent == Intent.WAIT:
            secs = float(cmd.wait_s or self.cfg.goals.default_wait_s)
            self.paused_until_ns = self.now_ns() + int(secs * 1e9)
            return self._response(True, f"waiting {secs:g} s", cmd.intent.value)
        assert isinstance(outcome, GoalAccepted)
        if self.goal is not None:
            self._end_goal(GoalStatus.CANCELLED, "replaced by a new goal")
        obj = outcome.object
        label = obj.label if obj is not None else "start"
        gid = self._next_goal_id
        self._next_goal_id += 1
        self.goal = ActiveGoal(gid, text, label, np.asarray(outcome.pose, float), self.now_ns())
        self.replanner.reset()
        self.mpc.reset()
        self.paused_until_ns = 0
        pos = obj.position_m if obj is not None else np.r_[outcome.pose[:2], 0.0]
        self.log.info("goal %d %r -> %s at %s", gid, text, label, np.round(outcome.pose, 2))
        self.publish_status()
        return self._response(
            True,
            outcome.description or f"going to the {label}",
            cmd.intent.value,
            goal_id=gid,
            label=label,
            position=pos,
            score=outcome.score,
        )

    def _end_goal(self, status: int, reason: str) -> None:
        if self.goal is None:
            return
        self.goal.status, self.goal.reason = status, reason
        self.publish_status()
        self.log.info("goal %d ended: %s", self.goal.goal_id, reason)
        self.goal = None
        self.replanner.reset()

    # -- control --------------------------------------------------------------------------
    def _publish_command(self, v: float, w: float) -> None:
        self.last_command = np.array([v, w])
        self.cmd_pub.publish(twist(self.now_ns(), v, w))

    def _pedestrians(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        a = self.agents
        if a is None or len(a.ids) == 0:
            return None, None
        n = self.cfg.mpc.horizon_steps
        if a.predictions_xy.shape[1] == 0:
            pred = np.repeat(a.positions_xy[:, None, :], n, axis=1)
        else:
            k = a.predictions_xy.shape[1]
            idx = np.minimum(np.arange(n), k - 1)
            pred = a.predictions_xy[:, idx, :]
        return pred, a.radii_m

    def control(self) -> None:
        now = self.now_ns()
        command = np.zeros(2)
        goal = self.goal
        pose, grid = self.pose, self.grid
        active = (
            goal is not None
            and pose is not None
            and grid is not None
            and now >= self.paused_until_ns
        )
        if active:
            assert goal is not None and pose is not None and grid is not None
            dist = float(np.hypot(*(goal.pose[:2] - pose[:2])))
            if dist <= self.cfg.goal_tolerance_m:
                self._publish_command(0.0, 0.0)
                self._end_goal(GoalStatus.SUCCEEDED, f"reached the {goal.label}")
                return
            if (now - goal.started_ns) / 1e9 > self.cfg.goal_timeout_s:
                self._publish_command(0.0, 0.0)
                self._end_goal(GoalStatus.FAILED, "timed out")
                return
            plan, decision = self.replanner.update(
                grid.cost,
                grid.signed_distance_m,
                grid.resolution_m,
                grid.origin_xy_m,
                pose[:2],
                goal.pose[:2],
            )
            if plan.ok:
                goal.last_path_ns = now
                if decision.replan:
                    yaw = np.zeros(len(plan.path_xy))
                    self.global_pub.publish(msgs.to_path(now, "map", np.c_[plan.path_xy, yaw]))
                peds, radii = self._pedestrians()
                t_solve = time.perf_counter()
                res = self.mpc.solve(
                    pose,
                    self.velocity,
                    plan.path_xy,
                    grid.signed_distance_m,
                    grid.resolution_m,
                    grid.origin_xy_m,
                    peds,
                    radii,
                )
                command = res.command
                self.status["mpc solve_ms"] = f"{(time.perf_counter() - t_solve) * 1e3:.2f}"
                self.status["mpc status"] = res.status
                self.status["mpc min_curb_distance_m"] = f"{res.min_curb_distance_m:.3f}"
                st = res.states
                self.local_pub.publish(msgs.to_path(now, "map", st[:, :3]))
            else:
                self.status["plan"] = plan.reason
                if goal.last_path_ns == 0:
                    goal.last_path_ns = now
                if (now - goal.last_path_ns) / 1e9 > self.cfg.no_path_timeout_s:
                    self._publish_command(0.0, 0.0)
                    self._end_goal(GoalStatus.FAILED, f"no path: {plan.reason}")
                    return
        peds_bl = None
        if self.agents is not None and len(self.agents.ids) and pose is not None:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            d = self.agents.positions_xy - pose[:2]
            peds_bl = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]
        out = self.safety.step(
            SafetyInputs(
                stamp_ns=now,
                command=command,
                odom_age_s=self.odom.age_s(now),
                map_age_s=self.map_in.age_s(now) if active else 0.0,
                estop=self.estop,
                pose=pose,
                velocity=self.velocity,
                pedestrians_xy=peds_bl,
                grid_cost=grid.cost if (grid is not None and active) else None,
                grid_resolution_m=grid.resolution_m if grid is not None else 0.1,
                grid_origin_xy_m=grid.origin_xy_m if grid is not None else None,
            )
        )
        self.status["safety"] = out.state.value if hasattr(out.state, "value") else out.state
        self.level = WARN if out.state in (SafetyState.STOP, SafetyState.FAILED) else 0
        self.message = ", ".join(out.reasons)
        if out.replan:
            self.replanner.reset()
        if out.state == SafetyState.FAILED and self.goal is not None:
            self._end_goal(GoalStatus.FAILED, "stuck: " + ", ".join(out.reasons))
        self._publish_command(float(out.command[0]), float(out.command[1]))

    def publish_status(self) -> None:
        g = self.goal
        if g is None:
            return
        dist = float("nan")
        if self.pose is not None:
            dist = float(np.hypot(*(g.pose[:2] - self.pose[:2])))
        q = np.array([0.0, 0.0, math.sin(g.pose[2] / 2), math.cos(g.pose[2] / 2)])
        self.status_pub.publish(
            GoalStatus(
                header=msgs.header(self.now_ns(), "map"),
                goal_id=g.goal_id,
                text=g.text,
                status=g.status,
                reason=g.reason,
                target_label=g.label,
                target_pose=msgs.to_pose(np.r_[g.pose[:2], 0.0], q),
                progress=0.0,
                distance_remaining_m=dist,
            )
        )


def main(argv: list[str] | None = None) -> int:
    def build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Node:
        assert isinstance(cfg, PlannerNodeConfig)
        return PlannerNode(cfg, bus_cfg, args.use_sim_time)

    return node_main("planner", PlannerNodeConfig, build, argv, __doc__)


if __name__ == "__main__":
    raise SystemExit(main())
