"""A 6-axis IMU (accelerometer with gravity + gyro) mounted at an offset from base_link.

The true signal comes from the integrated physics state itself, so that integrating the IMU with
noise off reproduces the ground-truth trajectory: over one IMU period [t_k, t_k+1] the
accelerometer reads the specific force ``R_k^T ((v_k+1 - v_k) / dt - g)`` at the IMU point
(``R_k`` the IMU orientation at t_k, v the IMU point's world velocity including the lever arm
``omega x r``), and the gyro reads the body rate over the interval (MuJoCo's free-joint angular
velocity after the step, rotated into the IMU frame). The sample is stamped t_k+1.

A strapdown integrator that matches this convention::

    v += (R @ accel + g) * dt;  p += v * dt;  R = R @ exp(gyro * dt)

Noise (when enabled), per axis, in the usual datasheet/Kalibr convention: white noise of
standard deviation ``density * sqrt(rate)`` plus a bias that starts at a random offset and walks
with ``random_walk * sqrt(dt)`` per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stack.drivers.sim.config import ImuConfig
from stack.drivers.sim.world import rpy_to_mat

__all__ = ["Imu", "ImuSamples"]


@dataclass
class ImuSamples:
    """IMU samples of one control tick, in the ``imu`` frame."""

    stamp_ns: np.ndarray  # int64 (N,)
    accel_mps2: np.ndarray  # float64 (N, 3), specific force (reads +g upwards at rest)
    gyro_radps: np.ndarray  # float64 (N, 3)
    frame_id: str = "imu"


class Imu:
    """Turns consecutive physics states into IMU samples with noise and bias."""

    def __init__(self, cfg: ImuConfig, dt_s: float, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.dt = dt_s
        self.rng = rng
        self.r_bi = np.asarray(cfg.extrinsics.xyz_m, float)
        self.R_bi = rpy_to_mat(cfg.extrinsics.rpy_rad)
        self.g_w = np.array([0.0, 0.0, -cfg.gravity_mps2])
        if cfg.noise_enabled:
            self.accel_bias = rng.normal(0.0, cfg.accel_bias_init_std_mps2, 3)
            self.gyro_bias = rng.normal(0.0, cfg.gyro_bias_init_std_radps, 3)
        else:
            self.accel_bias = np.zeros(3)
            self.gyro_bias = np.zeros(3)

    def point_velocity(self, R_wb: np.ndarray, v_b_w: np.ndarray, w_b_b: np.ndarray) -> np.ndarray:
        """World velocity of the IMU point from the base's world velocity and body rate."""
        return v_b_w + R_wb @ np.cross(w_b_b, self.r_bi)

    def sample(
        self,
        R_wb_prev: np.ndarray,
        v_imu_prev_w: np.ndarray,
        v_imu_w: np.ndarray,
        w_b_b: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One (accel, gyro) sample for the interval that ended with the given state."""
        R_wi = R_wb_prev @ self.R_bi
        accel = R_wi.T @ ((v_imu_w - v_imu_prev_w) / self.dt - self.g_w)
        gyro = self.R_bi.T @ w_b_b
        cfg = self.cfg
        if cfg.noise_enabled:
            rate = 1.0 / self.dt
            sq = np.sqrt(self.dt)
            self.accel_bias = self.accel_bias + self.rng.normal(
                0.0, cfg.accel_bias_random_walk_mps3_per_rthz * sq, 3
            )
            self.gyro_bias = self.gyro_bias + self.rng.normal(
                0.0, cfg.gyro_bias_random_walk_radps2_per_rthz * sq, 3
            )
            accel = (
                accel
                + self.accel_bias
                + self.rng.normal(0.0, cfg.accel_noise_density_mps2_per_rthz * np.sqrt(rate), 3)
            )
            gyro = (
                gyro
                + self.gyro_bias
                + self.rng.normal(0.0, cfg.gyro_noise_density_radps_per_rthz * np.sqrt(rate), 3)
            )
        return accel, gyro
