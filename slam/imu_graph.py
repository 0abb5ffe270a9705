"""IMU preintegration graph (GTSAM): fuses KISS-ICP relative poses with IMU between keyframes.

States per LiDAR keyframe k: pose X(k), velocity V(k), IMU bias B(k). Factors: a prior on the
first state (attitude aligned to gravity from a static IMU window, or the pose handed in on a
re-initialisation), a CombinedImuFactor between consecutive keyframes from preintegrated IMU,
and a BetweenFactorPose3 from the ICP relative pose whose noise model is the registration's
information matrix. The pipeline takes that relative pose from the graph's origin keyframe (its
first one), not from the previous keyframe: scan-to-map ICP measures every scan against one
local map, so the pose since the origin carries the error of one registration, where a chain
of scan-to-scan factors sums one error per keyframe (see ``add_keyframe``). ISAM2 solves it
incrementally; every ``window_keyframes`` keyframes the graph is re-anchored (as LIO-SAM does):
a new ISAM2 starts at the latest keyframe with a prior on its pose, velocity and bias from their
joint marginal (and on the origin's pose from its marginal), so the problem stays bounded.
Why not gtsam's IncrementalFixedLagSmoother: its marginalisation raised
IndeterminantLinearSystem at the first marginalised velocity (measured: five graph restarts in
three minutes of the aggressive-turns scenario, each one a LiDAR-only scan and a loose velocity).

Between keyframes the fused pose is propagated at IMU rate from the latest optimised state with
the same preintegration: that is the ``/odom`` output (microseconds per sample).

Frames: the body is base_link; ``imu_to_base`` places the IMU in it (GTSAM's body_P_sensor).
Times are float seconds here (the pipeline converts its integer nanoseconds).
"""

from __future__ import annotations

import logging
from bisect import bisect_left, bisect_right
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from pydantic import Field

from stack.config import Section

__all__ = ["ImuGraph", "ImuGraphConfig", "ImuSample", "gravity_aligned_rotation", "static_init"]

log = logging.getLogger(__name__)

#: The yaw sigma of a zero-motion factor that leaves the heading free (``add_keyframe`` with
#: ``turning=True``): so loose it says nothing of it.
FREE_YAW_SIGMA_RAD = 1e3


class ImuGraphConfig(Section):
    """Noise densities, priors and smoother settings."""

    gravity_mps2: float = Field(9.80665, gt=0)
    accel_noise_mps2_sqrthz: float = Field(0.005, gt=0)
    gyro_noise_radps_sqrthz: float = Field(5e-4, gt=0)
    accel_bias_rw_mps3_sqrthz: float = Field(1e-3, gt=0)
    gyro_bias_rw_radps2_sqrthz: float = Field(1e-4, gt=0)
    integration_sigma: float = Field(1e-4, gt=0)
    init_window_s: float = Field(1.0, gt=0, description="IMU window for the gravity prior")
    static_gyro_max_radps: float = Field(0.05, gt=0)
    static_accel_std_max_mps2: float = Field(0.3, gt=0)
    prior_roll_pitch_sigma_rad: float = Field(0.02, gt=0)
    prior_yaw_sigma_rad: float = Field(1e-3, gt=0)
    prior_position_sigma_m: float = Field(1e-3, gt=0)
    prior_velocity_sigma_mps: float = Field(0.05, gt=0)
    reinit_velocity_sigma_mps: float = Field(0.5, gt=0)
    prior_accel_bias_sigma_mps2: float = Field(0.1, gt=0)
    prior_gyro_bias_sigma_radps: float = Field(0.01, gt=0)
    window_keyframes: int = Field(
        50, ge=2, description="keyframes per ISAM2 epoch before it is re-anchored on marginals"
    )
    icp_huber_k: float = Field(
        3.0, gt=0, description="Huber threshold (whitened sigmas) of the ICP between-factor"
    )
    max_imu_gap_s: float = Field(0.05, gt=0, description="larger IMU gaps break the IMU chain")
    max_keyframe_interval_s: float = Field(1.0, gt=0)
    imu_to_base_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_to_base_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # An IMU away from base_link feels the tangential acceleration of its lever arm, alpha x r,
    # whenever the angular rate changes; gtsam's body_P_sensor takes off only the centripetal
    # part. So each sample's specific force has alpha x r taken off before preintegration,
    # alpha the yaw rate's difference over this many samples either side, about base_link's
    # z. Turning on the spot at narrow_sidewalks' start (0 to 0.5 rad/s in 0.17 s, the IMU
    # 0.058 m off the axis) the accelerometer read 0.19 m/s^2 of it, which the graph, holding
    # the robot still, took for tilt: the estimate leaned 0.5 deg off the simulator's, and the
    # mapper put ground 10 m off 9 cm high. The roll and pitch rates are left out: a rocking
    # chassis's are not resolved by a difference at 200 Hz, and with them (the IMU 0.25 m up)
    # featureless_corridor's ATE went from 1.15 m to 14.2 m. 0: not compensated.
    tangential_half_window: int = Field(2, ge=0)


@dataclass(frozen=True)
class ImuSample:
    t_s: float
    accel: np.ndarray  # (3,) m/s^2 specific force, IMU frame
    gyro: np.ndarray  # (3,) rad/s, IMU frame


def _sample_time(s: ImuSample) -> float:
    return s.t_s


def _lever_arm(T_base_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Base_link's z axis in the IMU's own axes, and the tangential acceleration (m/s^2) the
    IMU feels there per rad/s^2 of yaw acceleration about it (z x r, r the IMU's offset from
    base_link); None: the IMU is at base_link."""
    T = np.asarray(T_base_imu, dtype=float)
    arm = T[:3, :3].T @ T[:3, 3]
    if float(np.linalg.norm(arm)) <= 1e-9:
        return None
    up = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return up, np.cross(up, arm)


def gravity_aligned_rotation(mean_accel: np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """Rotation world<-body whose z axis is opposite to gravity, from the mean specific force."""
    f = np.asarray(mean_accel, dtype=float)
    f = f / max(np.linalg.norm(f), 1e-9)
    roll = np.arctan2(f[1], f[2])
    pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
    return gtsam.Rot3.Ypr(yaw_rad, pitch, roll).matrix()


def static_init(
    samples: list[ImuSample], cfg: ImuGraphConfig
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Gravity-aligned attitude (body in world, yaw 0), gyro bias, and whether it was static."""
    acc = np.array([s.accel for s in samples])
    gyr = np.array([s.gyro for s in samples])
    static = bool(
        np.all(np.linalg.norm(gyr - gyr.mean(0), axis=1) < cfg.static_gyro_max_radps)
        and np.all(acc.std(0) < cfg.static_accel_std_max_mps2)
    )
    R = gravity_aligned_rotation(acc.mean(0))
    gyro_bias = gyr.mean(0) if static else np.zeros(3)
    return R, gyro_bias, static


class ImuGraph:
    """Keyframe graph of LiDAR relative poses and preintegrated IMU, with IMU-rate output."""

    def __init__(self, cfg: ImuGraphConfig | None = None):
        self.cfg = cfg or ImuGraphConfig()
        c = self.cfg
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(c.gravity_mps2)
        p.setAccelerometerCovariance(np.eye(3) * c.accel_noise_mps2_sqrthz**2)
        p.setGyroscopeCovariance(np.eye(3) * c.gyro_noise_radps_sqrthz**2)
        p.setIntegrationCovariance(np.eye(3) * c.integration_sigma**2)
        p.setBiasAccCovariance(np.eye(3) * c.accel_bias_rw_mps3_sqrthz**2)
        p.setBiasOmegaCovariance(np.eye(3) * c.gyro_bias_rw_radps2_sqrthz**2)
        T = gtsam.Pose3(gtsam.Rot3.RzRyRx(*c.imu_to_base_rpy_rad), np.array(c.imu_to_base_xyz_m))
        if not T.equals(gtsam.Pose3(), 1e-12):
            p.setBodyPSensor(T)
        self.params = p
        self._arm = _lever_arm(T.matrix())
        self.active = False
        self.k = -1
        self.t_s = 0.0
        self.state = gtsam.NavState()
        self.bias = gtsam.imuBias.ConstantBias()
        self.covariance = np.eye(6) * 1e-6
        self._smoother: gtsam.ISAM2 | None = None
        self._epoch_start = 0
        self._origin = 0

    def set_body_p_sensor(self, T_base_imu: np.ndarray) -> None:
        """Place the IMU in base_link (4x4, base_link <- imu); applies to new preintegrations."""
        self.params.setBodyPSensor(gtsam.Pose3(np.asarray(T_base_imu, dtype=float)))
        self._arm = _lever_arm(T_base_imu)

    # ---------------------------------------------------------------- preintegration helpers
    def coverage_ok(self, samples: list[ImuSample], t0: float, t1: float) -> bool:
        """True when ``samples`` (sorted) cover [t0, t1] with no gap above ``max_imu_gap_s``."""
        gap = self.cfg.max_imu_gap_s
        lo = bisect_left(samples, t0 - gap, key=_sample_time)  # the window only, not 5 s
        hi = bisect_right(samples, t1 + gap, lo=lo, key=_sample_time)
        ts = np.fromiter((s.t_s for s in samples[lo:hi]), float, hi - lo)
        if not len(ts) or ts[0] > t0 + gap or ts[-1] < t1 - gap:
            return False
        return bool(np.all(np.diff(ts) <= gap)) if len(ts) > 1 else (t1 - t0) <= gap

    def integrate(
        self,
        pim: gtsam.PreintegratedCombinedMeasurements,
        samples: list[ImuSample],
        t0: float,
        t1: float,
    ) -> None:
        """Integrate ``samples`` over [t0, t1]; a sample holds over the interval it ends."""
        prev_t = t0
        first = bisect_right(samples, t0, key=_sample_time)  # sorted: skip what precedes t0
        stop = min(bisect_left(samples, t1, lo=first, key=_sample_time) + 1, len(samples))
        begin = max(first - 1, 0)
        acc = self.specific_forces(samples, begin, stop)
        last = first - 1 if first > 0 else None
        for i in range(first, stop):
            s = samples[i]
            end = min(s.t_s, t1)
            if end > prev_t:
                pim.integrateMeasurement(acc[i - begin], s.gyro, end - prev_t)
                prev_t = end
            last = i
        if prev_t < t1 and last is not None:
            pim.integrateMeasurement(acc[last - begin], samples[last].gyro, t1 - prev_t)

    def specific_forces(self, samples: list[ImuSample], begin: int, stop: int) -> np.ndarray:
        """(stop - begin, 3): the specific force of ``samples[begin:stop]`` less the tangential
        acceleration of the IMU's lever arm (``ImuGraphConfig.tangential_half_window``), the
        angular acceleration about base_link's z from the gyro's difference across each
        sample's neighbours in ``samples``; as measured where the IMU is at base_link, where
        compensation is off, or where the neighbours leave a gap."""
        acc = np.array([samples[i].accel for i in range(begin, stop)], dtype=float).reshape(-1, 3)
        k = self.cfg.tangential_half_window
        if self._arm is None or k == 0 or stop <= begin:
            return acc
        up, tangential = self._arm
        lo, hi = max(begin - k, 0), min(stop + k, len(samples))
        t = np.array([samples[i].t_s for i in range(lo, hi)])
        rate = np.array([samples[i].gyro for i in range(lo, hi)], dtype=float) @ up
        idx = np.arange(begin, stop)
        a = np.maximum(idx - k, 0) - lo
        b = np.minimum(idx + k, len(samples) - 1) - lo
        dt = t[b] - t[a]
        ok = (dt > 0.0) & (dt <= (b - a) * self.cfg.max_imu_gap_s)
        alpha = np.where(ok, (rate[b] - rate[a]) / np.where(ok, dt, 1.0), 0.0)
        return acc - alpha[:, None] * tangential[None, :]

    def new_pim(self) -> gtsam.PreintegratedCombinedMeasurements:
        """Preintegration starting from the current bias estimate."""
        return gtsam.PreintegratedCombinedMeasurements(self.params, self.bias)

    def predict(self, samples: list[ImuSample], t_s: float) -> gtsam.NavState:
        """Navigation state at ``t_s`` propagated from the latest optimised state."""
        if t_s <= self.t_s:
            return self.state
        pim = self.new_pim()
        self.integrate(pim, samples, self.t_s, t_s)
        return pim.predict(self.state, self.bias)

    # ---------------------------------------------------------------- graph
    def initialize(
        self,
        t_s: float,
        pose: np.ndarray,
        velocity: np.ndarray,
        gyro_bias: np.ndarray | None = None,
        accel_bias: np.ndarray | None = None,
        velocity_sigma_mps: float | None = None,
    ) -> None:
        """Start a new graph at keyframe time ``t_s`` with the given state as prior."""
        c = self.cfg
        ab = np.zeros(3) if accel_bias is None else np.asarray(accel_bias, float)
        gb = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, float)
        self.bias = gtsam.imuBias.ConstantBias(ab, gb)
        P = gtsam.Pose3(np.asarray(pose, dtype=float))
        self.state = gtsam.NavState(P.rotation(), P.translation(), np.asarray(velocity, float))
        self.k = 0
        self._origin = 0
        self.t_s = float(t_s)
        vs = c.prior_velocity_sigma_mps if velocity_sigma_mps is None else velocity_sigma_mps
        rp, yw, ps = c.prior_roll_pitch_sigma_rad, c.prior_yaw_sigma_rad, c.prior_position_sigma_m
        bs = np.r_[[c.prior_accel_bias_sigma_mps2] * 3, [c.prior_gyro_bias_sigma_radps] * 3]
        self._anchor(
            gtsam.noiseModel.Diagonal.Sigmas(np.array([rp, rp, yw, ps, ps, ps])),
            gtsam.noiseModel.Isotropic.Sigma(3, vs),
            gtsam.noiseModel.Diagonal.Sigmas(bs),
        )
        self._read(0)
        self.active = True

    def _new_isam(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.05)
        params.relinearizeSkip = 1
        params.setFactorization("QR")
        self._smoother = gtsam.ISAM2(params)
        self._epoch_start = self.k

    def _state_values(self) -> gtsam.Values:
        k, values = self.k, gtsam.Values()
        values.insert(X(k), self.state.pose())
        values.insert(V(k), self.state.velocity())
        values.insert(B(k), self.bias)
        return values

    def _anchor(self, pose_noise, velocity_noise, bias_noise) -> None:
        """A new ISAM2 holding only independent priors on the current state (keyframe ``k``),
        which becomes the origin keyframe."""
        self._new_isam()
        k = self.k
        self._origin = k
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(k), self.state.pose(), pose_noise))
        graph.add(gtsam.PriorFactorVector(V(k), self.state.velocity(), velocity_noise))
        graph.add(gtsam.PriorFactorConstantBias(B(k), self.bias, bias_noise))
        self._smoother.update(graph, self._state_values())

    def _reanchor(self) -> None:
        """Restart ISAM2 at keyframe ``k`` with the marginal of its state as prior (bounded).

        The prior is the joint marginal information of pose, velocity and bias (a linear
        factor at the current estimate), so their correlations survive the restart: with
        independent per-variable priors the vertical drift of the fused pose doubled at each
        re-anchoring (measured on the synthetic fusion test). The origin keyframe's pose comes
        along with a prior from its own marginal, so the ICP factors of the next epoch still
        refer to it (gtsam's Python API builds Hessian factors of at most three variables, so
        its correlation with keyframe k is dropped; the origin is held by its initial prior to
        millimetres and hundredths of a degree, and only its roll and pitch are refined).
        ISAM2 factorises by QR: with Cholesky these long IMU chains (condition number ~1e10,
        bias random walk against the unobserved absolute pose) raised
        IndeterminantLinearSystem in updates and marginals. Should a marginal still fail, the
        priors of a re-initialisation are used and keyframe k becomes the origin.
        """
        c, k, o = self.cfg, self.k, self._origin
        keys = [X(k), V(k), B(k)]
        try:
            jm = self._smoother.jointMarginalInformation(gtsam.KeyVector(keys))
            blocks = [[np.asarray(jm.at(a, b), dtype=float) for b in keys] for a in keys]
            L = np.block(blocks)
            L = 0.5 * (L + L.T)
            np.linalg.cholesky(L)  # positive definite, or LinAlgError
            dims = (6, 3, 6)
            off = np.cumsum((0, *dims))
            G = [[L[off[i] : off[i + 1], off[j] : off[j + 1]] for j in range(3)] for i in range(3)]
            z = [np.zeros((d, 1)) for d in dims]
            hf = gtsam.HessianFactor(
                keys[0], keys[1], keys[2],
                G[0][0], G[0][1], G[0][2], z[0],
                G[1][1], G[1][2], z[1],
                G[2][2], z[2], 0.0,
            )  # fmt: skip
            values = self._state_values()
            graph = gtsam.NonlinearFactorGraph()
            graph.add(gtsam.LinearContainerFactor(hf, values))
            if o != k:
                origin = self._smoother.calculateEstimate().atPose3(X(o))
                cov = np.asarray(self._smoother.marginalCovariance(X(o)), dtype=float)
                cov = 0.5 * (cov + cov.T)
                np.linalg.cholesky(cov)
                values.insert(X(o), origin)
                graph.add(
                    gtsam.PriorFactorPose3(X(o), origin, gtsam.noiseModel.Gaussian.Covariance(cov))
                )
            self._new_isam()
            self._smoother.update(graph, values)
            return
        except (RuntimeError, np.linalg.LinAlgError) as exc:
            log.warning("IMU graph marginal failed (%s); re-anchored on default priors", exc)
        ps = np.sqrt(max(float(np.max(np.diag(self.covariance)[3:])), 1e-6))
        rs = np.sqrt(max(float(np.max(np.diag(self.covariance)[:3])), 1e-8))
        bs = np.r_[[c.prior_accel_bias_sigma_mps2] * 3, [c.prior_gyro_bias_sigma_radps] * 3]
        self._anchor(
            gtsam.noiseModel.Diagonal.Sigmas(np.r_[[rs] * 3, [ps] * 3]),
            gtsam.noiseModel.Isotropic.Sigma(3, c.reinit_velocity_sigma_mps),
            gtsam.noiseModel.Diagonal.Sigmas(bs),
        )

    def _read(self, k: int) -> None:
        est = self._smoother.calculateEstimate()
        P = est.atPose3(X(k))
        self.state = gtsam.NavState(P.rotation(), P.translation(), est.atVector(V(k)))
        self.bias = est.atConstantBias(B(k))
        try:
            self.covariance = np.asarray(self._smoother.marginalCovariance(X(k)))
        except RuntimeError:
            self.covariance = np.eye(6) * 1e-2

    @property
    def epoch_start(self) -> int:
        """The first keyframe of the current ISAM2 epoch."""
        return self._epoch_start

    @property
    def origin(self) -> int:
        """The origin keyframe: the first of this graph, kept across epochs (a reference for
        ICP factors); it moves to the latest keyframe only when a re-anchoring falls back to
        default priors."""
        return self._origin

    def add_keyframe(
        self,
        t_s: float,
        samples: list[ImuSample],
        relative_pose: np.ndarray | None,
        information: np.ndarray | None,
        reference_k: int | None = None,
        still: tuple[float, float] | None = None,
        turning: bool = False,
        advance_m: float = 0.0,
        advance_sigma_m: float = 0.0,
        speed_mps: float = 0.0,
        speed_sigma_mps: float = 0.0,
    ) -> bool:
        """Add keyframe k+1 at ``t_s`` with IMU since the last keyframe and an ICP relative pose.

        ``relative_pose`` is the pose of the new keyframe relative to keyframe ``reference_k``
        (default: the previous keyframe, k); the reference may be any keyframe of the current
        epoch (``epoch_start`` .. k) or the ``origin``. Scan-to-map ICP measures each scan
        against the same local map, so its pose relative to the origin carries no more error
        than one registration: chained scan to scan, the graph sums one error per keyframe, and
        with the IMU's much tighter relative rotations the fused heading drifted like dead
        reckoning (measured: 1.9 deg of yaw over the 370 m campus loop, where the ICP alone
        kept 0.1 deg).

        ``still`` (sigma m, sigma rad): the robot stood over the interval; the new keyframe
        is tied to the last one by a zero-motion factor with these sigmas, and its velocity
        to zero (with the position sigma per second). ``turning``: it turned on the spot, about
        its own z axis (a differential drive, on level ground or a slope): the relative yaw
        is left to the IMU and ICP, the roll and pitch are held. Left free too, among
        corridor_crowd's walkers the pitch slid 4 deg in 20 s of turning. ``advance_m``: with
        ``still``, the robot edged this far along its x over the interval (its speed
        commands'), known to ``advance_sigma_m`` more than ``still``'s sigma in x and y; its
        velocity is then ``speed_mps`` along its x, known to ``speed_sigma_mps`` more.

        Returns False (and leaves the graph inactive) when the IMU does not cover the interval
        or the optimisation fails; the caller then re-initialises from its own pose.
        """
        if not self.active or t_s <= self.t_s:
            return False
        ref = self.k if reference_k is None else int(reference_k)
        if not (self._epoch_start <= ref <= self.k or ref == self._origin):
            raise ValueError(
                f"reference keyframe {ref} is neither the origin {self._origin} nor in the "
                f"epoch {self._epoch_start}..{self.k}"
            )
        if t_s - self.t_s > self.cfg.max_keyframe_interval_s or not self.coverage_ok(
            samples, self.t_s, t_s
        ):
            self.active = False
            return False
        pim = self.new_pim()
        self.integrate(pim, samples, self.t_s, t_s)
        pred = pim.predict(self.state, self.bias)
        i, j = self.k, self.k + 1
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.CombinedImuFactor(X(i), V(i), X(j), V(j), B(i), B(j), pim))
        if relative_pose is not None and information is not None:
            info = 0.5 * (information + information.T)
            noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.icp_huber_k),
                gtsam.noiseModel.Gaussian.Information(info),
            )
            graph.add(
                gtsam.BetweenFactorPose3(
                    X(ref), X(j), gtsam.Pose3(np.asarray(relative_pose, dtype=float)), noise
                )
            )
        if still is not None:
            sigma_m, sigma_rad = still
            yaw_sigma_rad = FREE_YAW_SIGMA_RAD if turning else sigma_rad
            planar_m = sigma_m + abs(advance_sigma_m)
            sigmas = np.array([sigma_rad, sigma_rad, yaw_sigma_rad, planar_m, planar_m, sigma_m])
            step = gtsam.Pose3(gtsam.Rot3(), np.array([float(advance_m), 0.0, 0.0]))
            graph.add(
                gtsam.BetweenFactorPose3(X(i), X(j), step, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
            )
            # the velocity is the nav frame's: the commanded speed along the predicted heading
            v_nav = pred.pose().rotation().matrix() @ np.array([float(speed_mps), 0.0, 0.0])
            v_sigma = sigma_m + abs(speed_sigma_mps)
            graph.add(
                gtsam.PriorFactorVector(V(j), v_nav, gtsam.noiseModel.Isotropic.Sigma(3, v_sigma))
            )
        values = gtsam.Values()
        values.insert(X(j), pred.pose())
        values.insert(V(j), pred.velocity())
        values.insert(B(j), self.bias)
        try:
            self._smoother.update(graph, values)
            self.k, self.t_s = j, float(t_s)
            self._read(j)
            if self.k - self._epoch_start >= self.cfg.window_keyframes:
                self._reanchor()
        except RuntimeError as exc:
            log.warning("IMU graph optimisation failed (%s); the graph restarts", exc)
            self.active = False
            return False
        return True

    def pose_matrix(self) -> np.ndarray:
        """Optimised pose of the latest keyframe (4x4)."""
        return np.asarray(self.state.pose().matrix())
