"""The SLAM pipeline core: LiDAR odometry + IMU graph + global map, robust to bad input.

The slam node feeds it ``add_imu`` (200 Hz), ``add_scan`` (10 Hz) and ``add_command`` (the
drive command from /cmd_vel: whether the robot is meant to stand, or only to edge) with numpy
arrays and integer-nanosecond stamps, publishes ``latest_pose()`` at IMU rate as ``/odom`` (map ->
base_link), the registered scan of each result as ``/slam/cloud_registered`` and
``global_map()`` at 1 Hz as ``/slam/map``. Nothing here reads a clock, opens a file or raises on
bad data: malformed input is counted in ``diagnostics()`` and skipped.

Modes: ``initializing`` (collecting the first IMU window for the gravity-aligned start),
``lidar_inertial`` (the IMU graph drives the ICP guess and deskew and gives the pose), and
``lidar_only`` (no IMU, or the IMU broke: KISS-ICP's constant-velocity model, reported as
degraded). Every switch starts from the current pose, so the pose stays continuous; the graph
restarts by itself once the IMU is healthy again.

Scan times: a scan's pose is at its latest point time (``stamp + max(point_times_s)``).
Covariances are 6x6 in ROS order (x, y, z, roll, pitch, yaw), body frame.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from pydantic import Field

from slam.imu_graph import ImuGraph, ImuGraphConfig, ImuSample, static_init
from slam.mapping import GlobalMap, MapConfig, transform_points
from slam.odometry import LidarOdometry, OdometryConfig
from stack.config import Section

__all__ = ["ImuRateOutput", "ScanResult", "SlamConfig", "SlamPipeline"]

log = logging.getLogger(__name__)

NS = 1_000_000_000


class SlamConfig(Section):
    """The slam process's section: its parts and its fault handling."""

    odometry: OdometryConfig = OdometryConfig()
    imu: ImuGraphConfig = ImuGraphConfig()
    map: MapConfig = MapConfig()
    use_imu: bool = True
    lidar_to_base_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lidar_to_base_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_wait_s: float = Field(1.5, ge=0, description="how long the first scans wait for an IMU")
    imu_timeout_s: float = Field(0.5, gt=0, description="no IMU for this long: lidar only")
    time_reset_s: float = Field(1.0, gt=0, description="a backward jump this large: clock reset")
    min_points: int = Field(100, ge=1)
    max_accel_mps2: float = Field(160.0, gt=0)
    max_gyro_radps: float = Field(35.0, gt=0)
    max_correction_m: float = Field(1.0, gt=0, description="ICP vs IMU disagreement: degraded")
    icp_slip_m: float = Field(
        0.2,
        gt=0,
        description="ICP this far from the IMU prediction: its factor is tied to the previous "
        "keyframe and becomes the reference of later ones (max 0.07 m on the campus loop)",
    )
    # A robot whose drive command (``add_command``: /cmd_vel) has been zero for this long
    # before a keyframe's interval, and whose IMU is still over it (angular rate within
    # ``still_gyro_radps`` of the gyro's bias, specific force varying less than
    # ``still_accel_std_mps2``), stands: that keyframe is tied to the last one by a zero-motion
    # factor (``still_sigma_m``, ``still_sigma_rad``, and zero velocity) instead of by ICP,
    # and later ICP factors refer to it. Neither test alone will do: at constant speed on
    # smooth ground the IMU is as still as at rest, and a zero command may come with the
    # robot still rolling. A yaw rate alone commanded does not count as driving: a
    # differential drive turns about base_link, so the translation, roll and pitch are held
    # and the yaw comes from the IMU and ICP's rotation, whether the gyro says it turned or not
    # (in corridor_crowd the planner, holding, kept commanding about 0.08 rad/s that the
    # robot did not follow, and 11 of 269 half-second checks of a mostly standing robot found
    # it standing). Turning on the spot, the IMU (off the turning axis) feels its centripetal
    # and tangential acceleration, so its specific force may vary by ``turning_accel_std_mps2``
    # then. Among corridor_crowd's 40 walkers, in a 1.8 m corridor whose walls say nothing
    # along it, ICP on a standing robot slid 3.6 m in 10 s in one run and 380 m in two minutes
    # in another; turning on the spot there, with the translation left to ICP, the pose slid
    # 1.4 m in 12 s while the robot stood. None: never (no commands heard: never either).
    still_after_s: float | None = Field(0.5, gt=0)
    still_gyro_radps: float = Field(0.02, gt=0)
    still_accel_std_mps2: float = Field(0.05, gt=0)
    turning_accel_std_mps2: float = Field(0.2, gt=0)
    # A robot that is only edging (its forward speed command within ``creep_max_speed_mps``
    # over the same span, not zero), with an IMU as still as a turning one's, is held the same
    # way, but by the advance its commands give: their speed integrated over the interval,
    # along its x, with ``still_sigma_m`` plus ``creep_sigma_fraction`` of that advance in x
    # and y (a differential drive does not move sideways; a turn within the interval bends the
    # advance a little). In corridor_crowd's jam the planner edged the robot back and forth
    # at up to 0.24 m/s for a minute (braking, backing off from walkers, turning to look),
    # over keyframes ICP registered among the walkers round it: the pose slid 0.3 m along the
    # corridor and 0.22 m towards its right wall while the robot moved 0.25 m and 0.2 m, the
    # walls it mapped stood 0.2 m into the corridor, and the robot, mapped beside its right
    # wall, could not keep right to let the walkers pass. None: only a zero command holds.
    creep_max_speed_mps: float | None = Field(0.25, gt=0)
    creep_sigma_fraction: float = Field(0.5, ge=0)
    still_sigma_m: float = Field(0.005, gt=0)
    still_sigma_rad: float = Field(0.002, gt=0)
    # Walkers tracked by the mapper (``set_walkers``: /map/agents, map frame) are left out of
    # the registration and of the local map: the points within a walker's radius plus
    # ``walker_exclusion_m`` of where it is predicted to be at the scan's end (constant
    # velocity from the track's stamp, tracks older than ``walker_max_age_s`` ignored). They
    # stay in the registered scan, where the mapper tracks them. A walker's points move with
    # it: matched to the local map they pull the scan along with the crowd (corridor_crowd's
    # 40 walkers outnumber what its walls say along the corridor). None: they are registered
    # like the rest.
    walker_exclusion_m: float | None = Field(0.1, ge=0)
    walker_max_age_s: float = Field(1.0, gt=0)
    # ... between these heights in base_link. The ground's and the ceiling's points stay: on
    # a bare synthetic corridor, whole cylinders cut where walkers would have been (none in
    # the scan) left holes in the floor that moved, and they slid a standing robot 0.55 m
    # along it. Default: base_link on the ground (REP 105's base_footprint; the simulator's).
    walker_z_band_m: tuple[float, float] = (0.1, 2.2)
    imu_buffer_s: float = Field(5.0, gt=0)
    lidar_only_sigma_m: float = Field(0.02, gt=0, description="per-scan growth in lidar only")
    lidar_only_sigma_rad: float = Field(0.005, gt=0)
    degraded_covariance_scale: float = Field(10.0, ge=1)
    max_trajectory: int = Field(200_000, ge=1)


@dataclass
class ScanResult:
    """What one scan gave."""

    stamp_ns: int  # time of the pose (latest point time)
    pose: np.ndarray  # 4x4 map <- base_link
    covariance: np.ndarray  # 6x6 ROS order (x y z roll pitch yaw)
    registered: np.ndarray  # (N, 3) deskewed scan in the map frame (empty when skipped)
    status: str  # ok | initializing | skipped_empty | dropped_out_of_order | ...
    mode: str
    degraded: bool
    diagnostics: dict = field(default_factory=dict)


def _rpy_matrix(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


class _Hold(NamedTuple):
    """How a keyframe is held (``SlamPipeline._standing``)."""

    held: bool  # tied to the last keyframe by the commanded motion, not by ICP's translation
    turning: bool  # told to turn: the heading is left to the IMU and ICP
    advance_m: float  # along the robot's x over the interval, from the speed commands
    speed_mps: float  # the forward speed command in force at the interval's end


_NOT_HELD = _Hold(False, False, 0.0, 0.0)


def _later(old: float | None, t: float) -> float:
    """The later of a time so far (None: none yet) and ``t``."""
    return t if old is None else max(old, t)


def _gtsam_to_ros_cov(cov: np.ndarray) -> np.ndarray:
    """Reorder a (rot, trans) covariance to ROS (trans, rot)."""
    idx = [3, 4, 5, 0, 1, 2]
    return np.asarray(cov)[np.ix_(idx, idx)]


class ImuRateOutput:
    """The fused pose propagated at IMU rate from one optimised state, apart from the pipeline.

    The slam node seeds one after every scan (``SlamPipeline.output_seed``) and feeds it each
    IMU sample as it arrives, so ``/odom`` is published at IMU rate with microseconds of work,
    even while the next scan is being registered in the worker thread.
    """

    def __init__(self, graph: ImuGraph, samples: list[ImuSample], covariance: np.ndarray):
        self._state = graph.state
        self._bias = graph.bias
        self._t0 = graph.t_s
        self._pim = graph.new_pim()
        self._t = graph.t_s
        self._cov = covariance
        bps = graph.params.getBodyPSensor()
        self._R_body_sensor = np.eye(3) if bps is None else np.asarray(bps.rotation().matrix())
        self._omega = np.zeros(3)  # body-frame angular rate of the newest sample (bias removed)
        later = [x for x in samples if x.t_s > self._t0]
        if later:
            graph.integrate(self._pim, later, self._t0, later[-1].t_s)
            self._t = later[-1].t_s

    def add_imu(self, t_s: float, accel: np.ndarray, gyro: np.ndarray, max_gap_s: float) -> bool:
        """Integrate one sample; False when it is out of order or after a gap (output holds)."""
        if t_s <= self._t or t_s - self._t > max_gap_s:
            return False
        self._pim.integrateMeasurement(accel, gyro, t_s - self._t)
        self._t = t_s
        bias = np.asarray(self._bias.gyroscope(), dtype=float)
        self._omega = self._R_body_sensor @ (np.asarray(gyro, dtype=float).reshape(3) - bias)
        return True

    def angular_velocity(self) -> np.ndarray:
        """The body's (base_link's) angular rate at the newest sample (rad/s): the gyro less
        its estimated bias, rotated out of the IMU frame; zero before the first sample."""
        return self._omega.copy()

    def pose(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """(stamp_ns, 4x4 pose, 6x6 ROS covariance, world velocity) at the newest sample."""
        nav = self._pim.predict(self._state, self._bias) if self._t > self._t0 else self._state
        dt = self._t - self._t0
        cov = self._cov + np.eye(6) * (1e-4 * dt)
        return (
            round(self._t * NS),
            np.asarray(nav.pose().matrix()),
            cov,
            np.asarray(nav.velocity()),
        )


class SlamPipeline:
    """KISS-ICP + GTSAM IMU graph + keyframe map, frame by frame."""

    def __init__(self, cfg: SlamConfig | None = None):
        self.cfg = cfg or SlamConfig()
        self.odometry = LidarOdometry(self.cfg.odometry)
        self.graph = ImuGraph(self.cfg.imu)
        self.map = GlobalMap(self.cfg.map)
        self._T_base_lidar = _rpy_matrix(
            self.cfg.lidar_to_base_xyz_m, self.cfg.lidar_to_base_rpy_rad
        )  # base_link <- lidar
        self._imu: deque[ImuSample] = deque()
        self._init_window: list[ImuSample] = []
        self._started = False
        self._first_scan_t: float | None = None
        self._last_imu_t: float | None = None
        self._last_scan_t: float | None = None
        self._last_icp_pose = np.eye(4)
        # ICP pose (odometry frame) of the graph's keyframes still referable (origin, current
        # epoch): the ICP factor of a new keyframe is its pose relative to the origin
        self._icp_at: dict[int, np.ndarray] = {}
        self._icp_ref = 0  # the keyframe ICP factors refer to: the origin, unless ICP slipped
        self.pose = np.eye(4)
        self.pose_t_s = 0.0
        self.velocity = np.zeros(3)
        self._cov_lidar = np.eye(6) * 1e-6  # gtsam order
        self._gyro_bias = np.zeros(3)
        self.mode = "initializing"
        self.reasons: list[str] = []
        self.counts: Counter[str] = Counter()
        self._last_reg: dict = {}
        self._stamps: deque[int] = deque(maxlen=self.cfg.max_trajectory)
        self._poses: deque[np.ndarray] = deque(maxlen=self.cfg.max_trajectory)
        self._out_pim = None
        self._out_t = 0.0
        self._out_cov = np.eye(6) * 1e-6
        self._driving_cmd_t: float | None = None  # latest non-zero forward speed command (s)
        # forward speed commands (stamp s, m/s), the last ``imu_buffer_s`` of them
        self._speed_cmds: deque[tuple[float, float]] = deque()
        self._turning_cmd_t: float | None = None  # latest non-zero yaw rate command (s)
        self._cmd_heard = False
        # the latest walkers (``set_walkers``): stamp (s), centres (A, 2), velocities, radii
        self._walkers: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None

    def set_extrinsics(self, T_base_lidar: np.ndarray, T_base_imu: np.ndarray | None) -> None:
        """Mounting of the LiDAR and the IMU in base_link (e.g. from /tf_static), 4x4 each."""
        self._T_base_lidar = np.array(T_base_lidar, dtype=float)
        if T_base_imu is not None:
            self.graph.set_body_p_sensor(np.asarray(T_base_imu, dtype=float))

    def output_seed(self) -> ImuRateOutput | None:
        """A fresh IMU-rate propagator from the latest optimised state (None: not fused)."""
        if not self.graph.active:
            return None
        return ImuRateOutput(self.graph, self._samples_after(self.graph.t_s), self._covariance())

    # ------------------------------------------------------------------------ commands
    def add_command(self, stamp_ns: int, v_mps: float, w_radps: float) -> None:
        """The drive command in force from ``stamp_ns`` (forward speed, yaw rate): a robot
        commanded not to drive for ``still_after_s`` with a still IMU stands. A non-finite
        command counts as both driving and turning."""
        t = int(stamp_ns) / NS
        bad = not (math.isfinite(v_mps) and math.isfinite(w_radps))
        self._cmd_heard = True
        if bad or abs(v_mps) > 1e-3:
            self._driving_cmd_t = _later(self._driving_cmd_t, t)
        if bad or abs(w_radps) > 1e-3:
            self._turning_cmd_t = _later(self._turning_cmd_t, t)
        cmds = self._speed_cmds
        if cmds and t < cmds[-1][0]:  # the hold's speeds and advance keep to the stamps' order
            self.counts["commands_out_of_order"] += 1
            return
        cmds.append((t, math.inf if bad else float(v_mps)))
        while len(cmds) > 2 and cmds[1][0] < t - self.cfg.imu_buffer_s:
            cmds.popleft()

    def _commanded(self, t0: float, t1: float, since: float) -> tuple[float, float, float]:
        """From the forward speed commands, each in force until the next: the fastest one
        (absolute, m/s) in force over (``since``, ``t1``], the advance (m) they give over
        (``t0``, ``t1``], and the one in force at ``t1``."""
        cmds = list(self._speed_cmds)
        fastest = advance = 0.0
        for k, (t, v) in enumerate(cmds):
            end = cmds[k + 1][0] if k + 1 < len(cmds) else math.inf
            if end > since and t < t1:
                fastest = max(fastest, abs(v))
            lo, hi = max(t, t0), min(end, t1)
            if hi > lo:
                advance += v * (hi - lo)
        now = next((v for t, v in reversed(cmds) if t <= t1), 0.0)
        return fastest, advance, now

    def set_walkers(
        self,
        stamp_ns: int,
        positions_xy_m: np.ndarray,
        velocities_xy_mps: np.ndarray,
        radii_m: np.ndarray,
    ) -> None:
        """The walkers tracked at ``stamp_ns`` (map frame): left out of the registration
        (``walker_exclusion_m``). Rows with a non-finite centre or velocity are dropped, a
        non-finite or negative radius counts as 0; shapes that do not agree raise
        ``ValueError`` and change nothing."""
        xy = np.asarray(positions_xy_m, dtype=np.float64).reshape(-1, 2)
        v = np.asarray(velocities_xy_mps, dtype=np.float64).reshape(-1, 2)
        r = np.asarray(radii_m, dtype=np.float64).reshape(-1)
        if not len(xy) == len(v) == len(r):
            raise ValueError(f"walkers: {len(xy)} centres, {len(v)} velocities and {len(r)} radii")
        ok = np.all(np.isfinite(xy), axis=1) & np.all(np.isfinite(v), axis=1)
        r = np.where(np.isfinite(r) & (r > 0), r, 0.0)
        self._walkers = (int(stamp_ns) / NS, xy[ok], v[ok], r[ok])

    def _walkers_in_body(self, t: float, pose: np.ndarray) -> np.ndarray | None:
        """(A, 3) walker circles (x, y, radius) in the frame of ``pose`` (map <- body) at
        ``t``: predicted from the last ``set_walkers``; None when there are none to use."""
        c, w = self.cfg, self._walkers
        if c.walker_exclusion_m is None or w is None or not len(w[1]):
            return None
        t0, xy, v, r = w
        age = t - t0
        if not (-c.walker_max_age_s <= age <= c.walker_max_age_s):
            return None
        at = xy + v * age
        R, p = pose[:3, :3], pose[:3, 3]
        d = np.c_[at - p[:2], np.zeros(len(at))]
        local = d @ R  # R^T d, row-wise
        return np.c_[local[:, :2], r + c.walker_exclusion_m]

    def _standing(self, t0: float, t1: float, imu: list[ImuSample]) -> _Hold:
        """Whether the robot stood over (t0, t1] (``still_after_s``): not driven, with a
        still IMU, told to turn only, or edging (``creep_max_speed_mps``); whether it was
        told to turn, and so is held in place but not in heading; the advance its commands
        give over the interval."""
        c = self.cfg
        if c.still_after_s is None or not self._cmd_heard:
            return _NOT_HELD
        since = t0 - c.still_after_s
        advance = speed = 0.0
        if self._driving_cmd_t is not None and self._driving_cmd_t > since:
            fastest, advance, speed = self._commanded(t0, t1, since)
            if c.creep_max_speed_mps is None or not fastest <= c.creep_max_speed_mps:
                return _NOT_HELD
        span = [x for x in imu if t0 < x.t_s <= t1]
        if len(span) < 2:
            return _NOT_HELD
        acc_std = np.array([x.accel for x in span]).std(axis=0)
        turning = self._turning_cmd_t is not None and self._turning_cmd_t > since
        if turning or advance != 0.0 or speed != 0.0:
            # turning on the spot, or told to and not, or edging: held to what the commands
            # give in place (not in heading, when told to turn)
            held = bool(np.all(acc_std < c.turning_accel_std_mps2))
            return _Hold(held, held and turning, advance, speed)
        gyr = np.array([x.gyro for x in span]) - np.asarray(self.graph.bias.gyroscope())
        still = bool(
            np.all(np.linalg.norm(gyr, axis=1) < c.still_gyro_radps)
            and np.all(acc_std < c.still_accel_std_mps2)
        )
        return _Hold(still, False, 0.0, 0.0)

    # ------------------------------------------------------------------------ IMU
    def add_imu(self, stamp_ns: int, accel: np.ndarray, gyro: np.ndarray) -> None:
        """One IMU sample (specific force m/s^2, angular rate rad/s, IMU frame)."""
        try:
            self._add_imu(int(stamp_ns), accel, gyro)
        except Exception:  # a core fed by a robot must not die of one sample
            self.counts["internal_errors"] += 1
            log.exception("add_imu failed; sample dropped")

    def _add_imu(self, stamp_ns: int, accel: np.ndarray, gyro: np.ndarray) -> None:
        if not self.cfg.use_imu:
            return
        a = np.asarray(accel, dtype=float).reshape(3)
        g = np.asarray(gyro, dtype=float).reshape(3)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(g))):
            self.counts["imu_nonfinite"] += 1
            return
        if (
            np.linalg.norm(a) > self.cfg.max_accel_mps2
            or np.linalg.norm(g) > self.cfg.max_gyro_radps
        ):
            self.counts["imu_out_of_range"] += 1
            return
        t = stamp_ns / NS
        if self._last_imu_t is not None and t <= self._last_imu_t:
            if self._last_imu_t - t > self.cfg.time_reset_s:
                self.counts["imu_time_resets"] += 1
                log.warning(
                    "IMU time jumped back %.3f s; IMU history dropped", self._last_imu_t - t
                )
                self._imu.clear()
                self.graph.active = False
                self._out_pim = None
            else:
                self.counts["imu_out_of_order"] += 1
                return
        s = ImuSample(t, a, g)
        self._imu.append(s)
        self._last_imu_t = t
        while self._imu and self._imu[0].t_s < t - self.cfg.imu_buffer_s:
            self._imu.popleft()
        if not self._started and (
            not self._init_window or t - self._init_window[-1].t_s <= self.cfg.imu.max_imu_gap_s
        ):
            self._init_window.append(s)
        elif not self._started:
            self._init_window = [s]
        if self.graph.active and t > self.graph.t_s:
            self._propagate_output(s)

    def _samples_after(self, t: float) -> list[ImuSample]:
        """Buffered samples later than ``t``, scanning from the newest (a few, not 5 s)."""
        out = []
        for x in reversed(self._imu):
            if x.t_s <= t:
                break
            out.append(x)
        out.reverse()
        return out

    def _seed_output(self) -> None:
        """Start the IMU-rate propagation at the newest optimised state (scan time work).

        Done once per scan, in the scan's thread, so that each later IMU sample costs one
        preintegration step and ``latest_pose`` one prediction: the IMU-rate output never
        re-integrates a backlog.
        """
        self._out_cov = _gtsam_to_ros_cov(self.graph.covariance)
        if not self.graph.active:
            self._out_pim = None
            return
        self._out_pim = self.graph.new_pim()
        self._out_t = self.graph.t_s
        later = self._samples_after(self._out_t)
        if later:
            self.graph.integrate(self._out_pim, later, self._out_t, later[-1].t_s)
            self._out_t = later[-1].t_s

    def _propagate_output(self, s: ImuSample) -> None:
        if self._out_pim is None or self._out_t < self.graph.t_s:
            self._seed_output()
        elif s.t_s > self._out_t:
            self._out_pim.integrateMeasurement(s.accel, s.gyro, s.t_s - self._out_t)
            self._out_t = s.t_s

    def _imu_fresh(self, t: float) -> bool:
        return self._last_imu_t is not None and abs(t - self._last_imu_t) < self.cfg.imu_timeout_s

    # ------------------------------------------------------------------------ output
    def latest_pose(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(stamp_ns, 4x4 pose, 6x6 ROS covariance) at the newest data: IMU rate when fused."""
        if self.graph.active and self._out_pim is not None and self._out_t > self.graph.t_s:
            nav = self._out_pim.predict(self.graph.state, self.graph.bias)
            dt = self._out_t - self.graph.t_s
            cov = self._out_cov + np.eye(6) * (1e-4 * dt)
            return round(self._out_t * NS), np.asarray(nav.pose().matrix()), cov
        return round(self.pose_t_s * NS), self.pose.copy(), self._covariance()

    def _covariance(self) -> np.ndarray:
        if self.mode == "lidar_inertial":
            cov = _gtsam_to_ros_cov(self.graph.covariance)
        else:
            cov = _gtsam_to_ros_cov(self._cov_lidar)
        if self.degraded:
            cov = cov * self.cfg.degraded_covariance_scale
        return cov

    @property
    def degraded(self) -> bool:
        """True while running without a healthy IMU, or after a faulty scan."""
        return self.mode != "lidar_inertial" or bool(self.reasons)

    def diagnostics(self) -> dict:
        """Mode, degraded flag and reasons, fault counters, the last registration."""
        return {
            "mode": self.mode,
            "degraded": self.degraded,
            "reasons": list(self.reasons),
            "imu_active": bool(self.graph.active),
            "imu_samples_buffered": len(self._imu),
            "counts": {
                **self.counts,
                "icp_point_to_point_fallbacks": self.odometry.point_to_point_fallbacks,
            },
            "registration": dict(self._last_reg),
            "keyframes": len(self.map.poses),
        }

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(stamps_ns (N,) int64, poses (N, 4, 4)) of every processed scan."""
        if not self._poses:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
        return np.array(self._stamps, dtype=np.int64), np.stack(self._poses)

    def global_map(self) -> np.ndarray:
        """The voxel-downsampled keyframe map, (N, 3) in the map frame."""
        return self.map.points()

    # ------------------------------------------------------------------------ scans
    def add_scan(
        self, stamp_ns: int, xyz: np.ndarray, point_times_s: np.ndarray | None = None
    ) -> ScanResult:
        """One LiDAR scan (lidar frame), per-point times in s relative to ``stamp_ns``."""
        try:
            return self._add_scan(int(stamp_ns), xyz, point_times_s)
        except Exception:
            self.counts["internal_errors"] += 1
            log.exception("add_scan failed; the scan is skipped and the graph restarts")
            self.graph.active = False
            return self._result(int(self.pose_t_s * NS), "error", np.zeros((0, 3)))

    def _result(self, stamp_ns: int, status: str, registered: np.ndarray) -> ScanResult:
        return ScanResult(
            stamp_ns=stamp_ns,
            pose=self.pose.copy(),
            covariance=self._covariance(),
            registered=registered,
            status=status,
            mode=self.mode,
            degraded=self.degraded,
            diagnostics=self.diagnostics(),
        )

    def _add_scan(self, stamp_ns: int, xyz: np.ndarray, times: np.ndarray | None) -> ScanResult:
        self.reasons = []
        pts = np.asarray(xyz, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] < 3:
            self.counts["scan_malformed"] += 1
            pts = np.zeros((0, 3))
        pts = pts[:, :3]
        tt = None
        if times is not None:
            tt = np.asarray(times, dtype=np.float64).ravel()
            if tt.size != len(pts):
                self.counts["scan_bad_times"] += 1
                tt = None
        finite = np.all(np.isfinite(pts), axis=1)
        if tt is not None:
            finite &= np.isfinite(tt)
        if not finite.all():
            self.counts["points_nonfinite"] += int((~finite).sum())
        pts = pts[finite]
        tt = tt[finite] if tt is not None else None
        t_end = stamp_ns / NS + (float(tt.max()) if tt is not None and tt.size else 0.0)
        t_start = stamp_ns / NS + (float(tt.min()) if tt is not None and tt.size else 0.0)
        t_end_ns = round(t_end * NS)

        if self._last_scan_t is not None and t_end <= self._last_scan_t:
            if self._last_scan_t - t_end > self.cfg.time_reset_s:
                self.counts["scan_time_resets"] += 1
                log.warning(
                    "scan time jumped back %.3f s: time bases reset, pose kept",
                    self._last_scan_t - t_end,
                )
                self._time_reset()
            else:
                self.counts["scans_out_of_order"] += 1
                self.reasons.append("scan out of order")
                return self._result(t_end_ns, "dropped_out_of_order", np.zeros((0, 3)))

        if len(pts) < self.cfg.min_points:
            self.counts["scans_empty"] += 1
            self.reasons.append("empty scan")
            self._hold_or_predict(t_end)
            return self._result(t_end_ns, "skipped_empty", np.zeros((0, 3)))

        if not self._started:
            if self._first_scan_t is None:
                self._first_scan_t = t_end
            if not self._try_start(t_end):
                self.pose_t_s = t_end
                return self._result(t_end_ns, "initializing", np.zeros((0, 3)))

        body = transform_points(self._T_base_lidar, pts)
        return self._register(t_start, t_end, body, tt)

    def _time_reset(self) -> None:
        self._imu.clear()
        self._last_imu_t = None
        self._last_scan_t = None
        self.graph.active = False
        self._out_pim = None
        self.odometry.last_dt_s = 0.0
        self.reasons.append("time reset")

    def _hold_or_predict(self, t: float) -> None:
        """No usable scan: the IMU-propagated pose if fused, otherwise the last pose."""
        if self.graph.active and self.graph.coverage_ok(list(self._imu), self.graph.t_s, t):
            nav = self.graph.predict(list(self._imu), t)
            self.pose = np.asarray(nav.pose().matrix())
            self.pose_t_s = t

    def _try_start(self, t: float) -> bool:
        """Start when an IMU window is ready, or without IMU after ``imu_wait_s``."""
        win = self._init_window
        have_window = bool(win) and win[-1].t_s - win[0].t_s >= self.cfg.imu.init_window_s
        waited = t - self._first_scan_t >= self.cfg.imu_wait_s
        if not have_window and not waited and self.cfg.use_imu:
            return False
        self.pose = np.eye(4)
        if have_window or (win and len(win) > 10):
            R, gb, static = static_init(win, self.cfg.imu)
            self.pose[:3, :3] = R
            self._gyro_bias = gb
            if not static:
                self.counts["init_not_static"] += 1
        self.odometry.reset(self.pose)
        self._last_icp_pose = self.pose.copy()
        self._started = True
        self._init_window = []
        return True

    def _register(
        self, t_start: float, t_end: float, body: np.ndarray, tt: np.ndarray | None
    ) -> ScanResult:
        imu = list(self._imu)
        dt = t_end - self._last_scan_t if self._last_scan_t is not None else 0.0
        guess = motion = X_end = None
        fused = self.graph.active and self.graph.coverage_ok(imu, self.graph.t_s, t_end)
        if self.graph.active and not fused:
            self.graph.active = False
            self.counts["imu_gaps"] += 1
            self.reasons.append("IMU gap")
        if fused:
            if self._last_imu_t is not None and self._last_imu_t < t_end - 1e-4:
                # the IMU does not reach the scan end yet: its last sample is held over the
                # rest (the slam node waits for coverage first; see SlamNode._hold_for_imu)
                self.counts["imu_extrapolated_scans"] += 1
            nav_end = self.graph.predict(imu, t_end)
            X_last = self.graph.pose_matrix()
            X_end = np.asarray(nav_end.pose().matrix())
            guess = self._last_icp_pose @ np.linalg.inv(X_last) @ X_end
            if tt is not None and self.cfg.odometry.deskew:
                X_start = np.asarray(
                    self.graph.predict(imu, max(t_start, self.graph.t_s)).pose().matrix()
                )
                motion = np.linalg.inv(X_start) @ X_end
        # the pose at the scan's end: the IMU's prediction, or the last pose
        walkers = self._walkers_in_body(t_end, X_end if fused else self.pose)
        reg = self.odometry.register(
            body,
            tt,
            dt,
            initial_guess=guess,
            scan_motion=motion,
            predicted=fused,
            exclude_circles=walkers,
            exclude_z_band_m=self.cfg.walker_z_band_m,
        )
        if reg.excluded:
            self.counts["walker_points_excluded"] += reg.excluded
            self.counts["scans_with_walkers_excluded"] += 1
        if not reg.ok:
            self.counts["registrations_failed"] += 1
            self.reasons.append(f"registration refused: {reg.reason}")
            # a robot that stands (or only edges) needs no registration: its keyframe is
            # the commands' and the IMU's, and the scan is mapped on it (among
            # corridor_crowd's walkers a quarter of the scans had too few keypoints, and the
            # pose, propagated on the IMU alone over them, jumped 0.4 m sideways at rest)
            hold = self._standing(self.graph.t_s, t_end, imu) if fused else _NOT_HELD
            if hold.held and guess is not None and self._add_held_keyframe(t_end, imu, hold, guess):
                self.counts["held_keyframes_unregistered"] += 1
                return self._finish_scan(t_end, reg.deskewed)
            self._hold_or_predict(t_end)
            return self._result(round(t_end * NS), "skipped_registration", np.zeros((0, 3)))
        rel = np.linalg.inv(self._last_icp_pose) @ reg.pose
        corr = float(np.linalg.norm(reg.correction[:3, 3]))
        self._last_reg = {
            "keypoints": len(reg.keypoints),
            "points": len(reg.deskewed),
            "threshold_m": reg.threshold_m,
            "degeneracy": reg.degeneracy,
            "correction_m": corr,
            "deskewed": reg.deskewed_with_times,
        }
        if corr > self.cfg.max_correction_m:
            self.counts["large_corrections"] += 1
            self.reasons.append("ICP far from prediction")
        first = self._last_scan_t is None
        self._last_icp_pose = reg.pose
        self._last_scan_t = t_end

        g = self.graph
        ref = self._icp_ref
        if ref != g.origin and ref < g.epoch_start:
            ref = g.epoch_start  # the reference left the graph with its epoch
        anchor = self._icp_at.get(ref) if fused else None
        # an ICP jump away from the IMU prediction (a young local map slipping): this scan is
        # tied to the previous keyframe only (the Huber kernel weighs it against the IMU), and
        # later scans refer to it, so the slip does not stay in every later factor
        slip = corr > self.cfg.icp_slip_m
        if slip:
            anchor = None
        rel_ref = rel if anchor is None else np.linalg.inv(anchor) @ reg.pose
        hold = self._standing(g.t_s, t_end, imu) if fused else _NOT_HELD
        still, turn_asked = hold.held, hold.turning
        info = reg.information
        if turn_asked:
            # told to turn only (on the spot, or a yaw rate its drive does not realise while
            # the planner sweeps its view): it stays where it is and level, and how far it
            # turned is the IMU's and ICP's to say (their translation measures the walkers)
            info = info.copy()
            info[3:, :] = info[:, 3:] = 0.0
            info[3:, 3:] = self.cfg.odometry.information_floor * np.eye(3)
        elif still:
            rel_ref = None  # ICP on a standing robot only measures what walks past it
        if fused and g.add_keyframe(
            t_end,
            imu,
            rel_ref,
            info,
            None if anchor is None else ref,
            **(self._hold_factor(hold) if still else {}),
        ):
            if slip or still:
                self._icp_ref = g.k
                self.counts["icp_slips" if slip else "still_keyframes"] += 1
            if turn_asked:
                self.counts["still_keyframes_turn_commanded"] += 1
            if still and (hold.advance_m or hold.speed_mps):
                self.counts["still_keyframes_edging"] += 1
            keep = {g.origin, self._icp_ref}
            self._icp_at = {
                k: v for k, v in self._icp_at.items() if k in keep or k >= g.epoch_start
            }
            self._icp_at[g.k] = reg.pose
            self.mode = "lidar_inertial"
            self.pose = self.graph.pose_matrix()
            self.velocity = np.asarray(self.graph.state.velocity())
        else:
            if fused:
                self.counts["graph_failures"] += 1
                self.reasons.append("IMU graph failed")
            if not first:
                self.pose = self.pose @ rel
                if dt > 0:
                    self.velocity = self.pose[:3, :3] @ (rel[:3, 3] / dt)
            self._cov_lidar = self._cov_lidar + np.diag(
                [self.cfg.lidar_only_sigma_rad**2] * 3 + [self.cfg.lidar_only_sigma_m**2] * 3
            )
            self.mode = "lidar_only"
            if self.cfg.use_imu and self._imu_fresh(t_end):
                self._reinit_graph(t_end, imu, first)
            elif self.cfg.use_imu:
                self.reasons.append("no IMU")
        return self._finish_scan(t_end, reg.deskewed)

    def _finish_scan(self, t_end: float, deskewed: np.ndarray) -> ScanResult:
        """The scan registered at ``self.pose``: output seed, global map, trajectory."""
        self.pose_t_s = t_end
        self._seed_output()
        registered = transform_points(self.pose, deskewed)
        self.map.maybe_add(self.pose, deskewed)
        self._stamps.append(round(t_end * NS))
        self._poses.append(self.pose.copy())
        return self._result(round(t_end * NS), "ok", registered)

    def _hold_factor(self, hold: _Hold) -> dict[str, object]:
        """``ImuGraph.add_keyframe``'s arguments for a keyframe held as ``hold`` says."""
        c = self.cfg
        return {
            "still": (c.still_sigma_m, c.still_sigma_rad),
            "turning": hold.turning,
            "advance_m": hold.advance_m,
            "advance_sigma_m": c.creep_sigma_fraction * abs(hold.advance_m),
            "speed_mps": hold.speed_mps,
            "speed_sigma_mps": c.creep_sigma_fraction * abs(hold.speed_mps),
        }

    def _add_held_keyframe(
        self, t_end: float, imu: list[ImuSample], hold: _Hold, icp_guess: np.ndarray
    ) -> bool:
        """A keyframe held by the commands and the IMU alone (``_standing``), for a scan that
        could not be registered; ``icp_guess``: the IMU's prediction in ICP's frame, which
        later ICP factors refer to. False (nothing changed) when the graph refuses it."""
        g = self.graph
        if not g.add_keyframe(t_end, imu, None, None, None, **self._hold_factor(hold)):
            return False
        self.counts["still_keyframes"] += 1
        self._icp_ref = g.k
        self._icp_at = {
            k: v for k, v in self._icp_at.items() if k == g.origin or k >= g.epoch_start
        }
        self._icp_at[g.k] = icp_guess
        self._last_icp_pose = icp_guess
        self._last_scan_t = t_end
        self.mode = "lidar_inertial"
        self.pose = g.pose_matrix()
        self.velocity = np.asarray(g.state.velocity())
        return True

    def _reinit_graph(self, t: float, imu: list[ImuSample], first: bool) -> None:
        """(Re)start the IMU graph at this scan, from the current pose: the pose stays put."""
        if not imu or imu[-1].t_s < t - self.cfg.imu.max_imu_gap_s:
            return
        if not first and self.graph.k >= 0:
            self.counts["graph_restarts"] += 1
        vsig = None if first else self.cfg.imu.reinit_velocity_sigma_mps
        gb = self._gyro_bias if self.graph.k < 0 else np.asarray(self.graph.bias.gyroscope())
        ab = np.zeros(3) if self.graph.k < 0 else np.asarray(self.graph.bias.accelerometer())
        self.graph.initialize(t, self.pose, self.velocity, gb, ab, vsig)
        self._icp_at = {self.graph.k: self._last_icp_pose.copy()}
        self._icp_ref = self.graph.k
        self._cov_lidar = np.eye(6) * 1e-6
        if first:
            self.mode = "lidar_inertial"
