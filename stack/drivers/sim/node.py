"""The simulator process: the stack's default driver when there is no robot.

Consumes ``/cmd_vel`` (TwistStamped; NaN, huge and over-limit commands are refused or clamped by
the robot model and counted) and watches the liveliness tokens of its publishers: when the last
one goes (the planner died), the robot brakes at once at its emergency deceleration, and in
lockstep the world steps on at its own pace instead of waiting for a command that cannot come.
Produces ``/lidar/points`` (Mid-360-like, per-point times, 10 Hz),
``/imu/data`` (200 Hz), ``/camera/image_raw`` and ``/camera/camera_info`` (10 Hz by default),
``/camera/depth/image_raw`` (the camera's registered stereo depth, 32FC1 metres, NaN: none),
``/tf_static`` (re-sent at 1 Hz: the bus has no latching), ``/clock``, and the ground truth
``/sim/ground_truth/odom``, ``/sim/ground_truth/semantic``, ``/sim/ground_truth/depth``,
``/sim/agents`` and ``/sim/events``.

Clock modes (DESIGN §4):
- ``realtime``: one 50 ms tick per 50 ms of wall time (a demo; the stack must keep up);
- ``lockstep``: each tick waits for the planner's ``/cmd_vel`` for that tick (or, with
  ``--lockstep-on slam``, for slam to finish each LiDAR frame), and each camera frame waits until
  perception has answered the one before it (``/perception/free_space``; only while a perception
  process publishes it, and never for a frame sent before the newest perception publisher
  appeared: a perception that has just been restarted never received it), so a run is the same
  on a fast or a slow machine: a loaded machine slows the simulation down instead of leaving
  perception behind in sim time;
- ``fast``: as fast as possible (dataset export, evaluation without a planner).

``--drive route`` follows the scenario's scripted route with the simulator's own path follower,
for SLAM evaluation and data collection without the planner.
"""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from stack import msgs
from stack.bus import BusConfig, PublisherWatch
from stack.config import Section
from stack.drivers.sim.config import load_robot, load_scenario
from stack.drivers.sim.metrics import (
    curb_boxes_from_data,
    distance_to_boxes,
    footprint_points,
    min_pedestrian_distance,
)
from stack.drivers.sim.simulator import Command, Simulator, Tick
from stack.node import ERROR, WARN, Node, exit_process, node_main

Clock = msgs.msg_class("rosgraph_msgs/msg/Clock")
CameraInfo = msgs.msg_class("sensor_msgs/msg/CameraInfo")
RegionOfInterest = msgs.msg_class("sensor_msgs/msg/RegionOfInterest")
SimEvent = msgs.msg_class("curbside_msgs/msg/SimEvent")


class SimNodeConfig(Section):
    scenario: str = "campus_crowd"
    robot_path: str | None = None  # None -> config/robot.yaml
    clock: Literal["realtime", "lockstep", "fast"] = "realtime"
    lockstep_on: Literal["cmd_vel", "slam"] = "cmd_vel"
    lockstep_timeout_s: float = Field(5.0, gt=0)  # then step anyway (the robot times out)
    # while waiting for a tick's command, /clock (best effort) is sent again this often: a lost
    # sample (the first one, before a late subscriber's route is up) costs this, not a timeout
    lockstep_clock_resend_s: float = Field(0.5, gt=0)
    # in lockstep, publish a camera frame only once perception answered the previous one
    lockstep_perception: bool = True
    drive: Literal["cmd_vel", "route"] = "cmd_vel"
    # with --drive route: stand still this long first (slam aligns to gravity on a static start)
    route_hold_s: float = Field(2.0, ge=0)
    camera: bool | None = None  # None -> robot.yaml
    camera_rate_hz: float | None = Field(None, gt=0)
    ground_truth_images: bool = True
    duration_s: float | None = Field(None, gt=0)  # None -> the scenario's duration
    stop_at_route_end: bool = True


def _xyzw(q_wxyz: Any) -> np.ndarray:
    w, x, y, z = q_wxyz
    return np.array([x, y, z, w], dtype=float)


def camera_info_msg(info: Any, stamp_ns: int) -> Any:
    k = np.array(info.K, dtype=float)
    p = np.zeros(12)
    p[[0, 1, 2, 4, 5, 6, 10]] = k[[0, 1, 2, 3, 4, 5, 8]]
    return CameraInfo(
        header=msgs.header(stamp_ns, info.frame_id),
        height=info.height,
        width=info.width,
        distortion_model=info.distortion_model,
        d=np.array(info.D, dtype=float),
        k=k,
        r=np.eye(3).ravel(),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


class SimNode(Node):
    def __init__(self, cfg: SimNodeConfig, bus_cfg: BusConfig, out: Path | None = None) -> None:
        super().__init__("sim", bus_cfg, use_sim_time=False)
        self.cfg = cfg
        scenario = load_scenario(cfg.scenario)
        robot = load_robot(cfg.robot_path)
        cam = robot.camera
        upd: dict[str, Any] = {}
        if cfg.camera is not None:
            upd["enabled"] = cfg.camera
        if cfg.camera_rate_hz is not None:
            upd["rate_hz"] = cfg.camera_rate_hz
        if not cfg.ground_truth_images:
            upd["ground_truth"] = False
        if upd:
            robot = robot.model_copy(update={"camera": cam.model_copy(update=upd)})
        self.log.info(
            "building scenario %s (world %s, seed %d)", scenario.name, scenario.world, scenario.seed
        )
        self.sim = Simulator(scenario, robot)
        self.duration_ns = int((cfg.duration_s or scenario.duration_s) * 1e9)
        self.out = out
        self._cmd_cond = threading.Condition()
        self._cmd: Command | None = None
        self._cmd_stamp_ns = -1
        self._slam_frames = 0
        self.cmd_in = self.subscribe("/cmd_vel", self._on_cmd, max_age_s=0.5)
        self._brake_pending = False
        self.cmd_source = PublisherWatch(self.bus, "/cmd_vel", self._on_cmd_source)
        if cfg.clock == "lockstep" and cfg.lockstep_on == "slam":
            self.subscribe("/slam/cloud_registered", self._on_slam_frame, max_age_s=5.0)
        self._camera_sent_ns = -1  # stamp of the last camera frame published
        self._perceived_ns = -1  # newest camera stamp perception has answered
        self.perception_waits = 0
        self.perception_timeouts = 0
        self.perception: PublisherWatch | None = None
        self._perception_publishers = 0
        if cfg.clock == "lockstep" and cfg.lockstep_perception:
            self.perception = PublisherWatch(
                self.bus, "/perception/free_space", self._on_perception_source
            )
            self.subscribe("/perception/free_space", self._on_perceived, max_age_s=math.inf)
        names = [
            "/clock",
            "/lidar/points",
            "/imu/data",
            "/camera/image_raw",
            "/camera/camera_info",
            "/camera/depth/image_raw",
            "/tf_static",
            "/sim/ground_truth/odom",
            "/sim/ground_truth/semantic",
            "/sim/ground_truth/depth",
            "/sim/agents",
            "/sim/events",
        ]
        self.pubs = {n: self.publisher(n) for n in names}
        self.every(1.0, self.publish_tf_static, name="tf_static")
        base = robot.base
        self._footprint_m = (base.length_m, base.width_m)
        self._curbs = curb_boxes_from_data(self.sim.model, self.sim.data, self.sim.geom_class)
        self.curb_clearance_m = float("inf")
        self.min_curb_clearance_m = float("inf")
        self.min_pedestrian_distance_m = float("inf")
        self.path_length_m = 0.0
        self._last_xy: np.ndarray | None = None
        self._track = None
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            self._track = (out / "sim_track.csv").open("w", buffering=1 << 16)
            self._track.write("t_s,x_m,y_m,yaw_rad,v_mps,curb_clearance_m,pedestrian_distance_m\n")
        self._t0_ns = self.sim.time_ns
        self.lidar_frames = 0
        self.event_log: list[Any] = []
        self.lockstep_timeouts = 0
        self.clock_resends = 0
        self.rtf = 0.0

    # -- inputs -------------------------------------------------------------------------------
    def _on_cmd(self, m: Any) -> None:
        cmd = Command(float(m.twist.linear.x), float(m.twist.angular.z))
        with self._cmd_cond:
            self._cmd = cmd
            self._cmd_stamp_ns = msgs.stamp_to_ns(m.header.stamp)
            self._cmd_cond.notify_all()

    def _on_cmd_source(self, alive: int) -> None:
        if alive:
            return
        with self._cmd_cond:  # applied by the loop at the next tick's start (or now, if waiting)
            self._brake_pending = True
            self._cmd_cond.notify_all()
        self.log.warning("no /cmd_vel publisher left: emergency braking")

    def _on_slam_frame(self, _m: Any) -> None:
        with self._cmd_cond:
            self._slam_frames += 1
            self._cmd_cond.notify_all()

    def _on_perceived(self, m: Any) -> None:
        with self._cmd_cond:
            self._perceived_ns = max(self._perceived_ns, msgs.stamp_to_ns(m.header.stamp))
            self._cmd_cond.notify_all()

    def _on_perception_source(self, alive: int) -> None:
        """A perception publisher came or went. A new one (restarted after a kill) never received
        the frames sent before it appeared, and waiting for its answer to one would hold the
        world for the whole ``lockstep_timeout_s``: those count as answered. (perception
        subscribes to the camera before it declares its publisher, so every frame sent after
        the publisher is known here reaches it.)"""
        with self._cmd_cond:
            if alive > self._perception_publishers and self._camera_sent_ns >= 0:
                self._perceived_ns = max(self._perceived_ns, self._camera_sent_ns)
                self.log.info(
                    "perception publisher up: frames up to %.2f s are not waited for",
                    self._camera_sent_ns / 1e9,
                )
            self._perception_publishers = alive
            self._cmd_cond.notify_all()

    def _wait_for_perception(self) -> None:
        """Before the next camera frame: wait until perception answered the last one (bounded).

        Only while a perception process publishes: without one (a SLAM evaluation, a killed
        perception between its restarts) the world does not wait for it.
        """
        if self.perception is None or self._camera_sent_ns < 0 or not self.perception.alive:
            return
        with self._cmd_cond:
            if self._perceived_ns >= self._camera_sent_ns:
                return
            self.perception_waits += 1
            ok = self._cmd_cond.wait_for(
                lambda: (
                    self._perceived_ns >= self._camera_sent_ns
                    or self.stop_event.is_set()
                    or not self.perception.alive
                ),
                timeout=self.cfg.lockstep_timeout_s,
            )
        if not ok:
            self.perception_timeouts += 1
            self.log.debug(
                "perception timeout %d on the frame of %.2f s",
                self.perception_timeouts,
                self._camera_sent_ns / 1e9,
            )
            if self.perception_timeouts == 1:
                self.log.warning(
                    "perception did not answer the camera frame of %.2f s within %.1f s; "
                    "stepping on",
                    self._camera_sent_ns / 1e9,
                    self.cfg.lockstep_timeout_s,
                )

    def _take_command(self, tick_start_ns: int) -> Command | None:
        """The command for the tick starting at ``tick_start_ns`` (lockstep waits for it)."""
        cfg = self.cfg
        if cfg.drive == "route":
            if (tick_start_ns - self._t0_ns) / 1e9 < cfg.route_hold_s:
                return Command(0.0, 0.0)
            return self.sim.route_command()
        with self._cmd_cond:
            if cfg.clock == "lockstep" and cfg.lockstep_on == "cmd_vel" and self.cmd_source.lost:
                # the planner is gone: the world goes on in real time until one is back
                self._cmd_cond.wait_for(
                    lambda: self._cmd_stamp_ns >= tick_start_ns or self.stop_event.is_set(),
                    timeout=self.sim.control_ns / 1e9,
                )
            elif cfg.clock == "lockstep" and cfg.lockstep_on == "cmd_vel":
                ok = self._wait_for_command(tick_start_ns)
                if not ok:
                    self.lockstep_timeouts += 1
                    if self.lockstep_timeouts == 1:
                        self.log.warning(
                            "no /cmd_vel for tick %.2f s within %.1f s; stepping on",
                            tick_start_ns / 1e9,
                            cfg.lockstep_timeout_s,
                        )
            cmd, self._cmd = self._cmd, None
            if self._brake_pending:
                self._brake_pending = False
                self.sim.controller.source_lost()
                cmd = None  # the dead planner's last word is not obeyed after its loss
            return cmd

    def _wait_for_command(self, tick_start_ns: int) -> bool:
        """Wait (holding ``_cmd_cond``) for the command of the tick at ``tick_start_ns``, sending
        its /clock again every ``lockstep_clock_resend_s``: /clock is best effort, and the
        planner answers only a clock it received. False after ``lockstep_timeout_s``."""
        cfg = self.cfg
        deadline = time.monotonic() + cfg.lockstep_timeout_s
        while True:
            left = deadline - time.monotonic()
            ok = self._cmd_cond.wait_for(
                lambda: (
                    self._cmd_stamp_ns >= tick_start_ns
                    or self.stop_event.is_set()
                    or self._brake_pending
                ),
                timeout=max(0.0, min(cfg.lockstep_clock_resend_s, left)),
            )
            if ok or left <= cfg.lockstep_clock_resend_s:
                return ok
            self.clock_resends += 1  # the same stamp again: a clock that has it ignores it
            self._publish_clock(tick_start_ns)

    def _wait_for_slam(self) -> None:
        with self._cmd_cond:
            ok = self._cmd_cond.wait_for(
                lambda: self._slam_frames >= self.lidar_frames or self.stop_event.is_set(),
                timeout=self.cfg.lockstep_timeout_s,
            )
            if not ok:
                self.lockstep_timeouts += 1
                self._slam_frames = self.lidar_frames

    # -- outputs ------------------------------------------------------------------------------
    def publish_tf_static(self) -> None:
        tfs = [
            (t.parent, t.child, np.array(t.xyz_m), _xyzw(t.quat_wxyz)) for t in self.sim.tf_static()
        ]
        self.pubs["/tf_static"].publish(msgs.to_tf(tfs, self.sim.time_ns))

    def _publish_clock(self, stamp_ns: int) -> None:
        self.pubs["/clock"].publish(Clock(clock=msgs.ns_to_stamp(stamp_ns)))

    def publish_tick(self, tick: Tick) -> None:
        p = self.pubs
        for f in tick.lidar:
            loan = msgs.loan_pointcloud2(len(f.xyz), f.stamp_ns, f.frame_id)
            a = loan.array
            a["x"], a["y"], a["z"] = f.xyz[:, 0], f.xyz[:, 1], f.xyz[:, 2]
            a["intensity"], a["t"] = f.intensity, f.time_offset_s
            p["/lidar/points"].publish_loan(loan)
            self.lidar_frames += 1
        if tick.imu is not None:
            imu = tick.imu
            for k in range(len(imu.stamp_ns)):
                p["/imu/data"].publish(
                    msgs.to_imu(
                        int(imu.stamp_ns[k]), imu.frame_id, imu.accel_mps2[k], imu.gyro_radps[k]
                    )
                )
        info = self.sim.camera_info() if tick.camera else None
        for c in tick.camera:
            h, w = c.rgb.shape[:2]
            loan = msgs.loan_image(h, w, c.stamp_ns, c.frame_id, "rgb8")
            loan.array[:] = c.rgb
            p["/camera/image_raw"].publish_loan(loan)
            p["/camera/camera_info"].publish(camera_info_msg(info, c.stamp_ns))
            if c.semantic is not None:
                p["/sim/ground_truth/semantic"].publish(
                    msgs.to_image(c.semantic, c.stamp_ns, c.frame_id, "mono8")
                )
            if c.depth_sensor_m is not None:
                loan = msgs.loan_image(h, w, c.stamp_ns, c.frame_id, "32FC1")
                loan.array[:] = c.depth_sensor_m
                p["/camera/depth/image_raw"].publish_loan(loan)
            if c.depth_m is not None:
                p["/sim/ground_truth/depth"].publish(
                    msgs.to_image(c.depth_m, c.stamp_ns, c.frame_id, "32FC1")
                )
        if tick.odom is not None:
            o = tick.odom
            p["/sim/ground_truth/odom"].publish(
                msgs.to_odometry(
                    o.stamp_ns,
                    o.frame_id,
                    o.child_frame_id,
                    o.position_m,
                    _xyzw(o.quat_wxyz),
                    o.linear_mps,
                    o.angular_radps,
                )
            )
        if tick.agents is not None:
            ag = tick.agents
            from planning.messages import agents_to_msg

            n = len(ag.ids)
            p["/sim/agents"].publish(
                agents_to_msg(
                    ag.ids,
                    ag.xy_m,
                    ag.velocity_mps,
                    np.full(n, ag.radius_m),
                    np.zeros((n, 0, 2)),
                    0.1,
                    ag.stamp_ns,
                    ag.frame_id,
                )
            )
        for e in tick.events:
            self.event_log.append(e)
            self.log.warning(
                "event %s at (%.2f, %.2f) t=%.2f s: %s #%d",
                e.kind,
                e.xy_m[0],
                e.xy_m[1],
                e.stamp_ns / 1e9,
                e.class_name,
                e.instance_id,
            )
            p["/sim/events"].publish(
                SimEvent(
                    header=msgs.header(e.stamp_ns, "map"),
                    kind=e.kind,
                    detail=f"{e.class_name} #{e.instance_id}",
                    position=msgs.Point(x=float(e.xy_m[0]), y=float(e.xy_m[1]), z=0.0),
                    count=int(self.sim.events.counts.get(e.kind, 0)),
                )
            )
        self._publish_clock(tick.stamp_ns)

    # -- the loop -----------------------------------------------------------------------------
    def spin(self) -> None:
        self._install_signals()
        cfg = self.cfg
        self.log.info("running %s: clock %s, drive %s", cfg.scenario, cfg.clock, cfg.drive)
        self.publish_tf_static()
        time.sleep(0.5)  # let subscribers' routes settle before the first samples
        # /clock at the start of the first tick: the planner answers it with that tick's command
        self._publish_clock(self.sim.time_ns)
        wall0 = time.monotonic()
        sim0 = self.sim.time_ns
        reason = "stopped"
        while not self.stop_event.is_set():
            t_start = self.sim.time_ns
            cmd = self._take_command(t_start)
            with self.lock:
                tick = self.sim.step(cmd)
            if tick.camera:
                self._wait_for_perception()
            with self.lock:
                if tick.camera:  # before it goes out: a perception publisher that appears from
                    with self._cmd_cond:  # now on subscribed before, and can answer it
                        self._camera_sent_ns = tick.camera[-1].stamp_ns
                self.publish_tick(tick)
                self._ground_truth_metrics(tick)
            if cfg.clock == "lockstep" and cfg.lockstep_on == "slam" and tick.lidar:
                self._wait_for_slam()
            elapsed_sim = (self.sim.time_ns - sim0) / 1e9
            wall = time.monotonic() - wall0
            self.rtf = elapsed_sim / wall if wall > 0 else 0.0
            if cfg.clock == "realtime" and elapsed_sim > wall:
                self.stop_event.wait(elapsed_sim - wall)
            self._update_status()
            self.run_due_timers()
            if self.sim.time_ns - sim0 >= self.duration_ns:
                reason = "duration reached"
                break
            if cfg.drive == "route" and cfg.stop_at_route_end and self.sim.route_done:
                reason = "route done"
                break
        self.log.info(
            "%s after %.1f s of sim time (real-time factor %.2f)",
            reason,
            (self.sim.time_ns - sim0) / 1e9,
            self.rtf,
        )
        self.publish_diagnostics()
        self.write_summary(reason)

    def _ground_truth_metrics(self, tick: Tick) -> None:
        o = tick.odom
        if o is None:
            return
        w, x, y, z = o.quat_wxyz
        yaw = float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        xy = np.asarray(o.position_m[:2], float)
        pts = footprint_points(xy, yaw, *self._footprint_m)
        self.curb_clearance_m = distance_to_boxes(pts, self._curbs)
        self.min_curb_clearance_m = min(self.min_curb_clearance_m, self.curb_clearance_m)
        d = math.inf
        if tick.agents is not None:
            d = min_pedestrian_distance(xy, tick.agents.xy_m, tick.agents.radius_m)
            self.min_pedestrian_distance_m = min(self.min_pedestrian_distance_m, d)
        if self._track is not None:
            self._track.write(
                f"{o.stamp_ns / 1e9:.3f},{xy[0]:.4f},{xy[1]:.4f},{yaw:.4f},{o.linear_mps[0]:.4f},"
                f"{self.curb_clearance_m:.4f},{min(d, 1e3):.4f}\n"
            )
        if self._last_xy is not None:
            self.path_length_m += float(np.linalg.norm(xy - self._last_xy))
        self._last_xy = xy

    def _update_status(self) -> None:
        st = self.sim.cmd_stats
        self.status.update(
            {
                "sim_time_s": f"{self.sim.time_ns / 1e9:.2f}",
                "real_time_factor": f"{self.rtf:.2f}",
                "lidar_frames": self.lidar_frames,
                "lockstep_timeouts": self.lockstep_timeouts,
                "clock resends": self.clock_resends,
                "perception waits": self.perception_waits,
                "perception timeouts": self.perception_timeouts,
                "cmd received": st.received,
                "cmd clamped": st.clamped,
                "cmd refused_nonfinite": st.refused_nonfinite,
                "cmd refused_huge": st.refused_huge,
                "cmd timeouts": st.timeouts,
                "cmd sources_lost": st.sources_lost,
            }
        )
        for k, v in self.sim.events.counts.items():
            self.status[f"events {k}"] = v
        n_events = sum(self.sim.events.counts.values())
        self.level = (
            ERROR
            if self.sim.events.counts.get("pedestrian_collision")
            else (WARN if n_events else 0)
        )

    def write_summary(self, reason: str) -> None:
        if self.out is None:
            return
        st = self.sim.cmd_stats
        summary = {
            "scenario": self.cfg.scenario,
            "end": reason,
            "sim_time_s": self.sim.time_ns / 1e9,
            "real_time_factor": self.rtf,
            "lidar_frames": self.lidar_frames,
            "lockstep_timeouts": self.lockstep_timeouts,
            "clock_resends": self.clock_resends,
            "perception_waits": self.perception_waits,
            "perception_timeouts": self.perception_timeouts,
            "path_length_m": self.path_length_m,
            "min_curb_clearance_m": self.min_curb_clearance_m,
            "min_pedestrian_distance_m": self.min_pedestrian_distance_m,
            "events": dict(self.sim.events.counts),
            "event_log": [
                {
                    "kind": e.kind,
                    "t_s": e.stamp_ns / 1e9,
                    "xy_m": list(e.xy_m),
                    "what": f"{e.class_name} #{e.instance_id}",
                }
                for e in self.event_log
            ],
            "commands": {k: getattr(st, k) for k in st.__dataclass_fields__},
        }
        (self.out / "sim_summary.json").write_text(json.dumps(summary, indent=1))

    def shutdown(self) -> None:
        super().shutdown()
        with self._cmd_cond:  # wake a lockstep wait for a command that will not come
            self._cmd_cond.notify_all()

    def on_close(self) -> None:
        if self._track is not None:
            self._track.close()
        self.sim.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None, help="scenario name or YAML (config/scenarios/)")
    p.add_argument("--clock", choices=["realtime", "lockstep", "fast"], default=None)
    p.add_argument("--lockstep-on", choices=["cmd_vel", "slam"], default=None)
    p.add_argument("--drive", choices=["cmd_vel", "route"], default=None)
    p.add_argument("--no-camera", action="store_true")
    p.add_argument("--camera-rate", type=float, default=None, metavar="HZ")
    p.add_argument("--duration", type=float, default=None, metavar="S")


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "scenario": args.scenario,
        "clock": args.clock,
        "lockstep_on": args.lockstep_on,
        "drive": args.drive,
        "camera": False if args.no_camera else None,
        "camera_rate_hz": args.camera_rate,
        "duration_s": args.duration,
    }


def main(argv: list[str] | None = None) -> int:
    def build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Node:
        assert isinstance(cfg, SimNodeConfig)
        return SimNode(cfg, bus_cfg, args.out)

    return node_main("sim", SimNodeConfig, build, argv, __doc__, add_arguments, overrides)


if __name__ == "__main__":
    exit_process(main())
