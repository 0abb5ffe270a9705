"""Typed config sections of the simulator: robot, sensors, world, crowd and scenario.

Defaults live here; ``config/robot.yaml``, ``config/worlds/*.yaml`` and
``config/scenarios/*.yaml`` override them. Loading goes through ``stack.config`` so that a typo
names the file, the key and the value (``ConfigError``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import ConfigDict, Field, model_validator

from stack.config import ConfigError, Section, load_section, load_yaml, parse_section
from stack.paths import CONFIG_DIR

__all__ = [
    "BaseConfig",
    "CameraConfig",
    "CrowdConfig",
    "DepthConfig",
    "Extrinsics",
    "GoalConfig",
    "ImuConfig",
    "LidarConfig",
    "LimitsConfig",
    "RobotConfig",
    "RouteConfig",
    "ScenarioConfig",
    "SimConfig",
    "StartConfig",
    "TargetConfig",
    "WorldConfig",
    "load_robot",
    "load_scenario",
    "load_world",
    "scenario_names",
]

Vec3 = tuple[float, float, float]
Range = tuple[float, float]


def _check_range(value: Range, name: str) -> None:
    if value[0] > value[1]:
        raise ValueError(f"{name}: minimum {value[0]} is above maximum {value[1]}")


class Extrinsics(Section):
    """Pose of a sensor frame in base_link: translation and roll-pitch-yaw (fixed axes XYZ)."""

    xyz_m: Vec3 = (0.0, 0.0, 0.0)
    rpy_rad: Vec3 = (0.0, 0.0, 0.0)


class BaseConfig(Section):
    """Geometry and actuation of the differential-drive base (base_link on the ground plane,
    midway between the drive wheels)."""

    length_m: float = Field(0.6, gt=0)
    width_m: float = Field(0.45, gt=0)
    height_m: float = Field(0.3, gt=0)
    ground_clearance_m: float = Field(0.06, ge=0)
    mass_kg: float = Field(25.0, gt=0)
    com_height_m: float = Field(0.17, gt=0)  # chassis centre of mass above the ground
    wheel_radius_m: float = Field(0.1, gt=0)
    wheel_width_m: float = Field(0.05, gt=0)
    wheel_separation_m: float = Field(0.38, gt=0)
    wheel_mass_kg: float = Field(1.5, gt=0)
    wheel_friction: float = Field(1.2, gt=0)
    caster_radius_m: float = Field(0.04, gt=0)
    caster_offset_m: float = Field(0.24, gt=0)
    caster_stiffness_npm: float = Field(1500.0, gt=0)
    motor_kv_nms_per_rad: float = Field(6.0, gt=0)
    motor_torque_max_nm: float = Field(12.0, gt=0)
    # the motors' rotor inertia seen at the wheel (rotor x gear ratio^2: ~3e-5 kg m^2 x 30^2).
    # Without it a wheel (0.006 kg m^2) is so light that the velocity servo's damping, which
    # MuJoCo integrates implicitly after the contact solve, dominated its dynamics: the tyres
    # slid under emergency braking, the wheels hopped and the robot rolled back after a stop.
    motor_armature_kgm2: float = Field(0.03, ge=0)

    @model_validator(mode="after")
    def _com_in_chassis(self) -> BaseConfig:
        top_m = self.ground_clearance_m + self.height_m
        if not self.ground_clearance_m <= self.com_height_m <= top_m:
            raise ValueError(
                f"com_height_m ({self.com_height_m}) must be within the chassis box "
                f"({self.ground_clearance_m} .. {top_m} m above the ground)"
            )
        return self


class LimitsConfig(Section):
    """Command limits; commands beyond them are clamped, absurd or non-finite ones refused."""

    max_speed_mps: float = Field(1.5, gt=0)
    max_reverse_speed_mps: float = Field(0.5, ge=0)
    max_yaw_rate_radps: float = Field(1.5, gt=0)
    max_accel_mps2: float = Field(1.0, gt=0)
    max_decel_mps2: float = Field(2.0, gt=0)
    max_yaw_accel_radps2: float = Field(3.0, gt=0)
    # Emergency braking: used when the command is zero, when commands time out, and when the
    # command source's liveliness is lost. 5 m/s^2 (0.51 g) is below what the drive can do: the
    # motors' 2 x 12 N m on 0.1 m wheels give 240 N on the 28 kg robot plus the ~7 kg its wheels'
    # and rotors' inertia are worth (6.8 m/s^2), tyre friction 1.2 on the drive wheels' share of
    # the weight (less what braking shifts onto the front caster) about 8 m/s^2, and tipping
    # forward needs g x 0.24 m caster offset / 0.17 m centre of mass height (14 m/s^2).
    estop_decel_mps2: float = Field(5.0, gt=0)
    estop_yaw_decel_radps2: float = Field(10.0, gt=0)
    cmd_timeout_s: float = Field(0.2, gt=0)
    refuse_above_factor: float = Field(10.0, gt=1)


class LidarConfig(Section):
    """A Livox Mid-360-like LiDAR: 360 deg x (-7..52 deg), non-repetitive, ~200k points/s."""

    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0)
    points_per_s: int = Field(200_000, gt=0)
    fov_min_deg: float = Field(-7.0, ge=-90, le=90)
    fov_max_deg: float = Field(52.0, ge=-90, le=90)
    min_range_m: float = Field(0.1, ge=0)
    max_range_m: float = Field(40.0, gt=0)
    range_noise_std_m: float = Field(0.02, ge=0)
    noise_enabled: bool = True
    extrinsics: Extrinsics = Extrinsics(xyz_m=(0.12, 0.0, 0.48))

    @model_validator(mode="after")
    def _fov(self) -> LidarConfig:
        _check_range((self.fov_min_deg, self.fov_max_deg), "fov_min_deg/fov_max_deg")
        return self


class ImuConfig(Section):
    """6-axis IMU; noise densities are continuous-time (per sqrt(Hz)), like a datasheet."""

    enabled: bool = True
    rate_hz: float = Field(200.0, gt=0)
    noise_enabled: bool = True
    accel_noise_density_mps2_per_rthz: float = Field(2.0e-3, ge=0)
    accel_bias_random_walk_mps3_per_rthz: float = Field(3.0e-4, ge=0)
    gyro_noise_density_radps_per_rthz: float = Field(1.7e-4, ge=0)
    gyro_bias_random_walk_radps2_per_rthz: float = Field(2.0e-5, ge=0)
    accel_bias_init_std_mps2: float = Field(0.02, ge=0)
    gyro_bias_init_std_radps: float = Field(0.002, ge=0)
    gravity_mps2: float = Field(9.81, gt=0)
    extrinsics: Extrinsics = Extrinsics(xyz_m=(0.05, -0.03, 0.25))


class DepthConfig(Section):
    """The camera's stereo depth, registered to the rgb image (the same intrinsics, frame and
    stamp), as an Intel RealSense D455's aligned depth stream: metres along the optical axis
    (32FC1), NaN where there is no depth (nearer than ``min_range_m``, beyond ``max_range_m``,
    sky). Its error is Gaussian with a standard deviation that grows with the square of the
    depth, as a stereo camera's does: ``noise_std_at_1m_m`` * z^2 (2 mm at 1 m, 1.8 cm at 3 m
    by default; the D455 datasheet gives under 2 % at 4 m)."""

    enabled: bool = True
    min_range_m: float = Field(0.4, gt=0)
    max_range_m: float = Field(6.0, gt=0)
    noise_std_at_1m_m: float = Field(0.002, ge=0)

    @model_validator(mode="after")
    def _ranges(self) -> DepthConfig:
        _check_range((self.min_range_m, self.max_range_m), "min_range_m/max_range_m")
        return self


class CameraConfig(Section):
    """Pinhole RGB camera (square pixels, centred principal point); extrinsics of camera_link
    (x forward), from which camera_optical (z forward, x right, y down) is derived."""

    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0)
    width_px: int = Field(640, gt=0)
    height_px: int = Field(480, gt=0)
    fov_y_deg: float = Field(60.0, gt=1, lt=179)
    ground_truth: bool = True
    depth: DepthConfig = DepthConfig()
    extrinsics: Extrinsics = Extrinsics(xyz_m=(0.28, 0.0, 0.42), rpy_rad=(0.0, 0.15, 0.0))


class RobotConfig(Section):
    """Everything in ``config/robot.yaml``."""

    base: BaseConfig = BaseConfig()
    limits: LimitsConfig = LimitsConfig()
    lidar: LidarConfig = LidarConfig()
    imu: ImuConfig = ImuConfig()
    camera: CameraConfig = CameraConfig()


class WorldConfig(Section):
    """Parameters of a procedural world; with a seed they fix the geometry and appearance."""

    name: str = "campus"
    kind: Literal["campus", "corridor"] = "campus"
    blocks_x: int = Field(2, ge=1, le=6)
    blocks_y: int = Field(2, ge=1, le=6)
    block_size_m: tuple[float, float] = (45.0, 35.0)
    road_width_m: float = Field(7.0, gt=2)
    curb_height_m: Range = (0.08, 0.20)
    curb_width_m: float = Field(0.15, gt=0)
    sidewalk_width_m: Range = (1.2, 4.0)
    crossing_width_m: float = Field(3.0, gt=0)
    crossing_offset_m: float = Field(6.0, gt=0)
    ramp_length_m: float = Field(1.2, gt=0)
    ramp_lip_m: float = Field(0.015, ge=0)
    buildings_per_block: int = Field(2, ge=0, le=3)
    building_height_m: Range = (4.0, 12.0)
    building_setback_m: float = Field(4.0, ge=1)
    windows_per_facade: int = Field(3, ge=0, le=12)
    corridor_blocks: int = Field(1, ge=0)
    corridor_width_m: Range = (1.2, 1.8)
    plaza_blocks: int = Field(0, ge=0)
    parking_blocks: int = Field(1, ge=0)
    walkway_width_m: Range = (1.2, 4.0)
    lamp_spacing_m: float = Field(18.0, gt=1)
    tree_spacing_m: float = Field(14.0, gt=1)
    benches_per_block: int = Field(2, ge=0)
    signs_per_block: int = Field(1, ge=0)
    bollards_per_crossing: int = Field(2, ge=0)
    safety_barrier_runs: int = Field(2, ge=0)
    perimeter_wall_height_m: float = Field(2.0, ge=0)
    slogans: tuple[str, ...] = (
        "Welcome to campus",
        "Library this way",
        "Walk, don't run",
        "Keep the walkway clear",
        "Deliveries only",
        "Think green",
    )
    corridor_length_m: float = Field(80.0, gt=5)
    corridor_width_fixed_m: float = Field(2.4, gt=0.8)
    corridor_height_m: float = Field(3.0, gt=1)
    corridor_features: bool = False

    @model_validator(mode="after")
    def _ranges(self) -> WorldConfig:
        for name in (
            "curb_height_m",
            "sidewalk_width_m",
            "building_height_m",
            "corridor_width_m",
            "walkway_width_m",
        ):
            _check_range(getattr(self, name), name)
        return self


class SimConfig(Section):
    """Stepping: physics timestep, control tick (one ``Simulator.step``), settling time."""

    physics_dt_s: float = Field(0.005, gt=0, le=0.02)
    control_dt_s: float = Field(0.05, gt=0)
    settle_s: float = Field(0.3, ge=0)


class StartConfig(Section):
    """Start pose: on the route's first waypoint (facing the second), or an explicit pose."""

    on_route: bool = True
    xy_m: tuple[float, float] | None = None
    yaw_rad: float = 0.0


class CrowdConfig(Section):
    """Pedestrians walking the walkway graph with the social force model."""

    count: int = Field(0, ge=0, le=60)
    speed_mps: Range = (0.8, 1.4)
    radius_m: float = Field(0.25, gt=0)
    rate_hz: float = Field(10.0, gt=0)
    avoid_robot: bool = True
    robot_keep_out_m: float = Field(0.85, ge=0)  # pedestrians' own steps stop here
    spawn_clearance_m: float = Field(3.0, ge=0)
    # A pedestrian within this of its next walk node has arrived and heads on. So has one
    # within the robot's keep-out plus a body's radius of it when the robot stands within
    # this of the node: the robot's keep-out holds everyone farther off than this from it
    # (corridor_crowd's robot starts at the end of the corridor, where its walkers turn, and
    # they crowded round it, each until it turned back ``turn_back_after_s`` later).
    arrive_m: float = Field(1.0, gt=0)
    area: Literal["all", "route", "corridor"] = "all"
    # A pedestrian who has come no nearer to its next walk node than ``turn_back_progress_m``
    # in ``turn_back_after_s`` turns back to the node it came from, as people do at a way they
    # cannot get through. The social force model alone can pin one for good: at the mouth of a
    # passage the walls' ends push back harder than the goal pulls, and one who arrives there
    # slowly (slowed by a robot waiting beside the mouth) stands still; in campus_dense one
    # stood 0.85 m from the waiting robot for 30 s, until the goal ran out. None: never.
    turn_back_after_s: float | None = Field(5.0, gt=0)
    turn_back_progress_m: float = Field(0.3, gt=0)
    # People walking a way both directions keep to their right of its middle, so that those
    # met head-on pass on the left. Each pedestrian heads for the point ``lane_lookahead_m``
    # ahead on the line ``lane_offset_m`` to the right of its walk edge (then the edge's end on
    # that line). On the edge's own line, as the social force model alone walks them, two who
    # meet head-on push straight back at each other: in corridor_crowd's 1.8 m corridor the
    # 40 walked single file on the axis and turned back 45 times a minute. 0: on the line.
    lane_offset_m: float = Field(0.3, ge=0)
    lane_lookahead_m: float = Field(2.0, gt=0)


class TargetConfig(Section):
    """Which instance a text goal refers to: an explicit id, or the nearest instance of a class
    (and colour) to ``near_xy_m`` (default: the start position)."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    instance_id: int | None = None
    class_name: str | None = Field(None, alias="class")
    color: str | None = None
    near_xy_m: tuple[float, float] | None = None


class GoalConfig(Section):
    """A text goal and the ground-truth instance it refers to."""

    text: str
    target: TargetConfig


class RouteConfig(Section):
    """A scripted route for the built-in path follower (used when no planner drives)."""

    preset: Literal["none", "waypoints", "block_loop", "outer_loop", "zigzag", "corridor"] = "none"
    block: tuple[int, int] = (0, 0)
    waypoints_xy_m: tuple[tuple[float, float], ...] = ()
    laps: int = Field(1, ge=1)
    speed_mps: float = Field(1.0, gt=0)
    lookahead_m: float = Field(0.8, gt=0)
    # The scripted driver yields to people in its lane, as the person steering a data-collection
    # robot would: full speed beyond yield_distance_m, standing at stop_distance_m (centre to
    # centre), for pedestrians within yield_half_width_m of the robot's heading line.
    yield_distance_m: float = Field(2.5, gt=0)
    stop_distance_m: float = Field(1.0, gt=0)
    yield_half_width_m: float = Field(0.7, gt=0)
    # ... and slows to crossing_speed_mps on road crossings (their curb ramps and the road
    # between), from crossing_margin_m before them: the casters take the ramp lip and the body
    # pitches up the ramp without its underside touching the road.
    crossing_speed_mps: float = Field(0.5, gt=0)
    crossing_margin_m: float = Field(1.0, ge=0)

    @model_validator(mode="after")
    def _waypoints(self) -> RouteConfig:
        if self.stop_distance_m >= self.yield_distance_m:
            raise ValueError(
                f"stop_distance_m ({self.stop_distance_m}) must be below "
                f"yield_distance_m ({self.yield_distance_m})"
            )
        if self.preset == "waypoints" and len(self.waypoints_xy_m) < 2:
            raise ValueError("preset 'waypoints' needs at least two waypoints_xy_m")
        return self


class ScenarioConfig(Section):
    """One scenario file: world, seed, start, crowd, text goals, optional route."""

    name: str
    description: str = ""
    world: str = "campus"
    seed: int = Field(0, ge=0)
    duration_s: float = Field(60.0, gt=0)
    start: StartConfig = StartConfig()
    crowd: CrowdConfig = CrowdConfig()
    goals: tuple[GoalConfig, ...] = ()
    route: RouteConfig = RouteConfig()
    sim: SimConfig = SimConfig()


def _resolve(name_or_path: str | Path, folder: Path) -> Path:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        return path
    candidate = folder / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(f"{candidate}: no such file; known: {known}")
    return candidate


def load_robot(path: str | Path | None = None) -> RobotConfig:
    """``config/robot.yaml`` (or ``path``) as a ``RobotConfig``."""
    path = CONFIG_DIR / "robot.yaml" if path is None else Path(path)
    if not path.exists():
        return RobotConfig()
    return load_section(RobotConfig, path)


def load_world(name_or_path: str | Path) -> WorldConfig:
    """A world by name (``config/worlds/NAME.yaml``) or by path."""
    return load_section(WorldConfig, _resolve(name_or_path, CONFIG_DIR / "worlds"))


def load_scenario(name_or_path: str | Path) -> ScenarioConfig:
    """A scenario by name (``config/scenarios/NAME.yaml``) or by path; the ``name`` key
    defaults to the file stem."""
    path = _resolve(name_or_path, CONFIG_DIR / "scenarios")
    data = load_yaml(path)
    data.setdefault("name", path.stem)
    return parse_section(ScenarioConfig, data, str(path))


def scenario_names() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.yaml"))
