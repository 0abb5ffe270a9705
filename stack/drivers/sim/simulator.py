"""The simulator core: a scenario in, sensor streams out, one control tick per ``step``.

``Simulator(scenario)`` generates the world from the scenario's world file and seed, adds the
robot and the crowd, compiles one MuJoCo model and settles it. ``step(cmd)`` then advances the
physics by one control tick (``sim.control_dt_s``, 50 ms by default) in fixed physics steps
(5 ms), and returns what the sensors produced in that tick (``Tick``): LiDAR frames completed,
IMU samples, camera frames, the ground-truth odometry at the end of the tick, the pedestrians,
and the events that began. Nothing reads a wall clock: real time, lockstep and as-fast-as-
possible are the caller's choice of when to call ``step``. Everything random is drawn from
generators seeded by the scenario seed, so two runs with the same seed and the same commands give
bit-identical outputs.

Per physics step k at time t (one IMU period; one LiDAR slice):
1. the controller ramps the reference towards the last accepted command (or to zero after the
   command timeout) and sets the wheel servos; pedestrians' mocap poses are interpolated;
2. a camera frame due at t is rendered from the state at t;
3. the LiDAR slice for [t, t + dt) is cast from the sensor pose at t;
4. physics steps to t + dt; the IMU sample for the interval is stamped t + dt; contacts are
   turned into events.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from stack.config import ConfigError
from stack.drivers.sim.camera import Camera, CameraFrame, CameraInfo, camera_info
from stack.drivers.sim.classes import class_by_name, class_id
from stack.drivers.sim.config import (
    RobotConfig,
    RouteConfig,
    ScenarioConfig,
    WorldConfig,
    load_robot,
    load_scenario,
    load_world,
)
from stack.drivers.sim.crowd import Agents, Crowd
from stack.drivers.sim.events import Event, EventMonitor
from stack.drivers.sim.imu import Imu, ImuSamples
from stack.drivers.sim.lidar import Lidar, LidarFrame
from stack.drivers.sim.robot import (
    ROBOT_GROUP,
    CommandStats,
    DiffDriveController,
    optical_rotation,
    robot_actuator_xml,
    robot_body_xml,
)
from stack.drivers.sim.world import World, build_world, mat_to_quat, rpy_to_mat

__all__ = [
    "Command",
    "Odom",
    "PathFollower",
    "ResolvedGoal",
    "Simulator",
    "StaticTransform",
    "Tick",
    "crossing_boxes",
    "crossing_speed",
    "quat_to_mat",
]


@dataclass(frozen=True)
class Command:
    """A velocity command (geometry_msgs/Twist: linear.x, angular.z)."""

    linear_mps: float
    angular_radps: float


@dataclass
class Odom:
    """Ground-truth odometry of base_link in the world ("map" = "odom" in simulation)."""

    stamp_ns: int
    position_m: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,)
    linear_mps: np.ndarray  # (3,), base_link frame
    angular_radps: np.ndarray  # (3,), base_link frame
    frame_id: str = "map"
    child_frame_id: str = "base_link"


@dataclass(frozen=True)
class StaticTransform:
    """One transform of /tf_static."""

    parent: str
    child: str
    xyz_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]


@dataclass(frozen=True)
class ResolvedGoal:
    """A scenario text goal with its ground-truth target instance."""

    text: str
    instance_id: int
    class_name: str
    color: str
    position_m: np.ndarray
    #: the instance's axis-aligned footprint in the world: (x_min, y_min, x_max, y_max)
    footprint_m: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@dataclass
class Tick:
    """What one control tick produced; ``stamp_ns`` is the sim time at the end of the tick."""

    stamp_ns: int
    lidar: list[LidarFrame] = field(default_factory=list)
    imu: ImuSamples | None = None
    camera: list[CameraFrame] = field(default_factory=list)
    odom: Odom | None = None
    agents: Agents | None = None
    events: list[Event] = field(default_factory=list)
    cmd_ref: tuple[float, float] = (0.0, 0.0)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yield_scale(xy: np.ndarray, yaw: float, peds_xy: np.ndarray, route: RouteConfig) -> float:
    """Speed factor in [0, 1] for the scripted driver with pedestrians ``peds_xy`` around it.

    Only people ahead and within ``yield_half_width_m`` of the heading line count; the factor
    falls linearly from 1 at ``yield_distance_m`` to 0 at ``stop_distance_m``.
    """
    rel = np.asarray(peds_xy, float).reshape(-1, 2) - xy
    c, s = math.cos(yaw), math.sin(yaw)
    ahead = rel @ np.array([c, s])
    lateral = rel @ np.array([-s, c])
    lane = (ahead > 0.0) & (np.abs(lateral) < route.yield_half_width_m)
    if not lane.any():
        return 1.0
    nearest = float(ahead[lane].min())
    span = route.yield_distance_m - route.stop_distance_m
    return float(np.clip((nearest - route.stop_distance_m) / span, 0.0, 1.0))


def crossing_boxes(world: World) -> np.ndarray:
    """Footprints (K, 4: x0, y0, x1, y1) of the world's road crossings, ramps included."""
    boxes = [
        (*inst.lo[:2], *inst.hi[:2])
        for inst in world.instances_of("crossing")
        if np.all(np.isfinite(inst.lo)) and np.all(np.isfinite(inst.hi))
    ]
    return np.array(boxes, float).reshape(-1, 4)


def crossing_speed(
    xy: np.ndarray, yaw: float, boxes: np.ndarray, speed_mps: float, route: RouteConfig
) -> float:
    """Speed cap of the scripted driver at pose (xy, yaw): ``route.crossing_speed_mps`` when the
    robot, or the point ``crossing_margin_m`` ahead of it, is on a crossing, else ``speed_mps``.
    """
    if not len(boxes) or speed_mps <= route.crossing_speed_mps:
        return speed_mps
    ahead = np.asarray(xy, float) + route.crossing_margin_m * np.array(
        [math.cos(yaw), math.sin(yaw)]
    )
    for p in (np.asarray(xy, float), ahead):
        inside = (
            (p[0] >= boxes[:, 0])
            & (p[0] <= boxes[:, 2])
            & (p[1] >= boxes[:, 1])
            & (p[1] <= boxes[:, 3])
        )
        if inside.any():
            return route.crossing_speed_mps
    return speed_mps


class PathFollower:
    """Pure pursuit along a polyline, slowing down for sharp turns."""

    def __init__(self, waypoints: np.ndarray, speed_mps: float, lookahead_m: float) -> None:
        self.wp = np.asarray(waypoints, float)
        self.speed = speed_mps
        self.lookahead = lookahead_m
        self.seg = 0
        self.done = len(self.wp) < 2
        seglen = np.linalg.norm(np.diff(self.wp, axis=0), axis=1) if len(self.wp) > 1 else []
        self.length_m = float(np.sum(seglen))

    def command(self, xy: np.ndarray, yaw: float) -> Command:
        if self.done:
            return Command(0.0, 0.0)
        wp = self.wp
        # advance past segments whose end we have (nearly) reached
        while self.seg < len(wp) - 2:
            a, b = wp[self.seg], wp[self.seg + 1]
            ab = b - a
            s = float(np.dot(xy - a, ab) / max(np.dot(ab, ab), 1e-9))
            if s >= 1.0 or np.linalg.norm(b - xy) < self.lookahead * 0.5:
                self.seg += 1
            else:
                break
        a, b = wp[self.seg], wp[self.seg + 1]
        if self.seg == len(wp) - 2 and np.linalg.norm(b - xy) < 0.3:
            self.done = True
            return Command(0.0, 0.0)
        ab = b - a
        s = float(np.clip(np.dot(xy - a, ab) / max(np.dot(ab, ab), 1e-9), 0.0, 1.0))
        proj = a + s * ab
        remain = self.lookahead
        target, seg, p = b, self.seg, proj
        while True:
            q = wp[seg + 1]
            d = float(np.linalg.norm(q - p))
            if d >= remain or seg + 1 >= len(wp) - 1:
                target = p + (q - p) * min(remain / max(d, 1e-9), 1.0)
                break
            remain -= d
            p, seg = q, seg + 1
        dx, dy = target - xy
        alpha = math.atan2(dy, dx) - yaw
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        dist = max(math.hypot(dx, dy), 1e-3)
        v = self.speed * max(0.0, math.cos(alpha)) ** 2
        if abs(alpha) > math.radians(50):
            return Command(0.0, 2.0 * alpha)
        return Command(v, 2.0 * v * math.sin(alpha) / dist + 0.5 * alpha)


class Simulator:
    """A campus scenario as a MuJoCo simulation stepped in fixed control ticks."""

    def __init__(
        self,
        scenario: ScenarioConfig,
        robot: RobotConfig | None = None,
        world: WorldConfig | None = None,
    ) -> None:
        self.scenario = scenario
        self.robot_cfg = robot if robot is not None else load_robot()
        self.world_cfg = world if world is not None else load_world(scenario.world)
        sim = scenario.sim
        self.dt_ns = round(sim.physics_dt_s * 1e9)
        self.control_ns = round(sim.control_dt_s * 1e9)
        self.imu_period_ns = round(1e9 / self.robot_cfg.imu.rate_hz)
        if self.control_ns % self.dt_ns or self.imu_period_ns != self.dt_ns:
            raise ConfigError(
                f"scenario {scenario.name}: control tick {self.control_ns} ns must be a multiple "
                f"of the physics step {self.dt_ns} ns, and the IMU period must equal it"
            )
        # spawn order is fixed: a new stream goes last, so the others keep their draws
        seeds = np.random.SeedSequence([scenario.seed, 0xC0B5]).spawn(5)
        self._rng_lidar, self._rng_imu, self._rng_crowd, self._rng_misc, self._rng_depth = (
            np.random.default_rng(s) for s in seeds
        )
        self.world: World = build_world(self.world_cfg, scenario.seed)
        self.route = self.world.route(scenario.route)
        xy, yaw = self._start_pose()
        self.start_xy = xy
        route_pts = self.route if len(self.route) else None
        self.crowd = Crowd(
            scenario.crowd,
            self.world,
            self._rng_crowd,
            first_instance_id=len(self.world.instances) + 1,
            robot_xy=xy,
            spawn_points=route_pts if scenario.crowd.area == "route" else None,
        )
        z = self.world.ground_height(*xy) + 0.002
        self.model = mujoco.MjModel.from_xml_string(self._mjcf((xy[0], xy[1], z), yaw))
        # near/far clip planes are in units of the model extent: keep 5 cm .. 300 m
        self.model.vis.map.znear = 0.05 / self.model.stat.extent
        self.model.vis.map.zfar = 300.0 / self.model.stat.extent
        self.data = mujoco.MjData(self.model)
        self._tables()
        self.goals = [self._resolve_goal(g) for g in scenario.goals]
        self.follower = (
            PathFollower(self.route, scenario.route.speed_mps, scenario.route.lookahead_m)
            if len(self.route) >= 2
            else None
        )
        self._crossings = crossing_boxes(self.world)
        rc = self.robot_cfg
        self.controller = DiffDriveController(rc.limits, rc.base)
        self._imu_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "imu")
        self._base_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "base_link")
        geomgroup = np.ones(6, np.uint8)
        geomgroup[ROBOT_GROUP] = 0
        self.lidar = (
            Lidar(
                rc.lidar,
                self.model,
                sim.physics_dt_s,
                self._rng_lidar,
                self.geom_class,
                self.geom_instance,
                self.geom_reflectivity,
                geomgroup,
            )
            if rc.lidar.enabled
            else None
        )
        self.imu = Imu(rc.imu, sim.physics_dt_s, self._rng_imu) if rc.imu.enabled else None
        self.camera_period_ns = round(1e9 / rc.camera.rate_hz)
        self.camera: Camera | None = None
        if rc.camera.enabled:
            self.camera = Camera(
                rc.camera, self.model, self.geom_class, self.geom_instance, self._rng_depth
            )
        self.events = EventMonitor(
            self._geom_ids("robot_chassis"),
            self._geom_ids("robot_wheel_l", "robot_wheel_r", "robot_caster_f", "robot_caster_b"),
            self.geom_class,
            self.geom_instance,
        )
        self._crowd_period_ns = round(1e9 / scenario.crowd.rate_hz)
        self._lidar_origin = np.asarray(rc.lidar.extrinsics.xyz_m, float)
        self._R_bl = rpy_to_mat(rc.lidar.extrinsics.rpy_rad)
        self._settle(sim.settle_s)
        self.time_ns = 0
        body = mujoco.mjtObj.mjOBJ_BODY
        self._mocap_ids = np.array(
            [
                self.model.body_mocapid[mujoco.mj_name2id(self.model, body, f"ped{k}")]
                for k in range(self.crowd.n)
            ],
            int,
        )
        self._set_mocap(1.0)

    # --- construction -----------------------------------------------------------------------
    @classmethod
    def from_name(cls, scenario: str, robot: RobotConfig | None = None) -> Simulator:
        """A simulator for ``config/scenarios/<scenario>.yaml`` (or a path)."""
        return cls(load_scenario(scenario), robot)

    def _start_pose(self) -> tuple[np.ndarray, float]:
        st = self.scenario.start
        if st.xy_m is not None:
            return np.asarray(st.xy_m, float), st.yaw_rad
        if st.on_route and len(self.route) >= 2:
            d = self.route[1] - self.route[0]
            return self.route[0].copy(), math.atan2(d[1], d[0])
        return np.asarray(self.world.spawn_xy, float), self.world.spawn_yaw

    def _mjcf(self, xyz: tuple[float, float, float], yaw: float) -> str:
        rc, sim = self.robot_cfg, self.scenario.sim
        w, h = rc.camera.width_px, rc.camera.height_px
        return f"""<mujoco model="curbside_{self.scenario.name}">
<compiler angle="radian"/>
<option timestep="{sim.physics_dt_s}" integrator="implicitfast"
 gravity="0 0 {-rc.imu.gravity_mps2}"/>
<visual><global offwidth="{max(w, 64)}" offheight="{max(h, 64)}"/>
<quality shadowsize="0"/><headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/></visual>
<asset>{self.world.asset_xml}</asset>
<worldbody>
<light directional="true" pos="0 0 50" dir="0.3 0.2 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
{self.world.body_xml}
{self.crowd.mjcf()}
{robot_body_xml(rc, xyz, yaw)}
</worldbody>
<actuator>{robot_actuator_xml(rc)}</actuator>
</mujoco>"""

    def _tables(self) -> None:
        """Per-geom class, instance and reflectivity arrays from names and the side table."""
        m = self.model
        self.geom_class = np.zeros(m.ngeom, np.int32)
        self.geom_instance = np.zeros(m.ngeom, np.int32)
        self.geom_reflectivity = np.full(m.ngeom, 0.3)
        ped, robot = class_id("pedestrian"), class_id("robot")
        robot_instance = len(self.world.instances) + self.crowd.n + 1
        self.robot_instance_id = robot_instance
        for g in range(m.ngeom):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            info = self.world.geoms.get(name)
            if info is not None:
                self.geom_class[g] = info.class_id
                self.geom_instance[g] = info.instance_id
                self.geom_reflectivity[g] = info.reflectivity
            elif name.startswith("ped"):
                k = int(name[3:].split("_")[0])
                self.geom_class[g] = ped
                self.geom_instance[g] = self.crowd.ids[k]
                self.geom_reflectivity[g] = 0.25
            elif name.startswith("robot"):
                self.geom_class[g] = robot
                self.geom_instance[g] = robot_instance

    def _geom_ids(self, *names: str) -> set[int]:
        return {mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names}

    def _resolve_goal(self, goal) -> ResolvedGoal:
        t = goal.target
        src = f"scenario {self.scenario.name}: goal {goal.text!r}"
        if t.instance_id is not None:
            inst = self.world.instances.get(t.instance_id)
            if inst is None:
                raise ConfigError(f"{src}: no instance {t.instance_id}")
        else:
            if t.class_name is None:
                raise ConfigError(f"{src}: target needs 'instance_id' or 'class'")
            try:
                cid = class_by_name(t.class_name).id
            except KeyError as exc:
                raise ConfigError(f"{src}: {exc.args[0]}") from None
            cands = [
                i
                for i in self.world.instances.values()
                if i.class_id == cid and (t.color is None or t.color in i.color.split(" and "))
            ]
            if not cands:
                raise ConfigError(f"{src}: world has no {t.color or ''} {t.class_name}".strip())
            near = np.asarray(t.near_xy_m if t.near_xy_m is not None else self.start_xy, float)
            inst = min(cands, key=lambda i: float(np.linalg.norm(i.position_m[:2] - near)))
        box = (float(inst.lo[0]), float(inst.lo[1]), float(inst.hi[0]), float(inst.hi[1]))
        return ResolvedGoal(
            goal.text, inst.id, inst.class_name, inst.color, inst.position_m, footprint_m=box
        )

    def _settle(self, seconds: float) -> None:
        for _ in range(round(seconds * 1e9 / self.dt_ns)):
            self.data.ctrl[:] = 0.0
            mujoco.mj_step(self.model, self.data)
        self.data.time = 0.0
        self._state_prev = self._base_state()

    # --- state ------------------------------------------------------------------------------
    def _base_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(position, R_wb, world linear velocity, body angular velocity) from qpos/qvel."""
        q, v = self.data.qpos, self.data.qvel
        return q[0:3].copy(), quat_to_mat(q[3:7]), v[0:3].copy(), v[3:6].copy()

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Current base_link position (3,) and quaternion (w, x, y, z)."""
        return self.data.qpos[0:3].copy(), self.data.qpos[3:7].copy()

    def odom(self) -> Odom:
        p, R, v, w = self._base_state()
        return Odom(self.time_ns, p, self.data.qpos[3:7].copy(), R.T @ v, w)

    @property
    def cmd_stats(self) -> CommandStats:
        return self.controller.stats

    @property
    def base_body_id(self) -> int:
        """The MuJoCo body id of base_link (to leave the robot out of rays cast from it)."""
        return self._base_body

    def camera_info(self) -> CameraInfo:
        return camera_info(self.robot_cfg.camera)

    def tf_static(self) -> list[StaticTransform]:
        """base_link -> lidar, imu, camera_optical."""
        rc = self.robot_cfg
        out = []
        for child, ext, R in (
            ("lidar", rc.lidar.extrinsics, rpy_to_mat(rc.lidar.extrinsics.rpy_rad)),
            ("imu", rc.imu.extrinsics, rpy_to_mat(rc.imu.extrinsics.rpy_rad)),
            ("camera_optical", rc.camera.extrinsics, optical_rotation(rc.camera)),
        ):
            out.append(
                StaticTransform(
                    "base_link", child, tuple(ext.xyz_m), tuple(mat_to_quat(R).tolist())
                )
            )
        return out

    def route_command(self) -> Command:
        """The built-in path follower's command for the current pose (zero without a route)."""
        if self.follower is None:
            return Command(0.0, 0.0)
        p, R, _, _ = self._base_state()
        yaw = math.atan2(R[1, 0], R[0, 0])
        cmd = self.follower.command(p[:2], yaw)
        cap = crossing_speed(p[:2], yaw, self._crossings, cmd.linear_mps, self.scenario.route)
        if cap < cmd.linear_mps:
            cmd = Command(cap, cmd.angular_radps * cap / cmd.linear_mps)
        if not self.crowd.n or cmd.linear_mps <= 0.0:
            return cmd
        scale = yield_scale(p[:2], yaw, self.crowd.pos, self.scenario.route)
        return Command(cmd.linear_mps * scale, cmd.angular_radps * scale)

    @property
    def route_done(self) -> bool:
        return self.follower is None or self.follower.done

    def _set_mocap(self, alpha: float) -> None:
        if not self.crowd.n:
            return
        xy = self.crowd.interpolated(alpha)
        vel = self.crowd.vel
        ids = self._mocap_ids
        self.data.mocap_pos[ids, 0:2] = xy
        self.data.mocap_pos[ids, 2] = self.world.ground_heights(xy)
        yaw = np.arctan2(vel[:, 1], vel[:, 0])
        self.data.mocap_quat[ids] = np.column_stack(
            [np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)]
        )

    # --- stepping ---------------------------------------------------------------------------
    def step(self, cmd: Command | tuple[float, float] | None = None) -> Tick:
        """Advance one control tick; ``cmd`` (if any) is received at the tick's start."""
        m, d = self.model, self.data
        if cmd is not None:
            v, w = (cmd.linear_mps, cmd.angular_radps) if isinstance(cmd, Command) else cmd
            self.controller.command(v, w, self.time_ns)
        tick = Tick(stamp_ns=self.time_ns + self.control_ns)
        n = self.control_ns // self.dt_ns
        stamps = np.zeros(n, np.int64)
        acc = np.zeros((n, 3))
        gyr = np.zeros((n, 3))
        dt = self.dt_ns * 1e-9
        for k in range(n):
            t = self.time_ns
            self.controller.update(t, dt)
            d.ctrl[:] = self.controller.wheel_speeds()
            if self.crowd.n:
                if t % self._crowd_period_ns == 0:
                    p, R, v, _ = self._state_prev
                    self.crowd.step(p[:2], v[:2])
                self._set_mocap((t % self._crowd_period_ns + self.dt_ns) / self._crowd_period_ns)
            p, R, v, w = self._state_prev
            if self.camera is not None and t % self.camera_period_ns == 0:
                mujoco.mj_kinematics(m, d)
                mujoco.mj_camlight(m, d)
                tick.camera.append(self.camera.render(d, t))
            if self.lidar is not None:
                frame = self.lidar.cast_slice(d, t, p + R @ self._lidar_origin, R @ self._R_bl)
                if frame is not None:
                    tick.lidar.append(frame)
            mujoco.mj_step(m, d)
            self.time_ns = t + self.dt_ns
            new = self._base_state()
            if self.imu is not None:
                v0 = self.imu.point_velocity(R, v, w)
                v1 = self.imu.point_velocity(new[1], new[2], new[3])
                acc[k], gyr[k] = self.imu.sample(R, v0, v1, new[3])
            stamps[k] = self.time_ns
            self._state_prev = new
            tick.events += self.events.update(d, self.time_ns)
        if self.imu is not None:
            tick.imu = ImuSamples(stamps, acc, gyr)
        tick.odom = self.odom()
        tick.agents = self.crowd.agents(self.time_ns)
        tick.cmd_ref = (self.controller.v_ref, self.controller.w_ref)
        return tick

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
