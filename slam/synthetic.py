"""Synthetic LiDAR-inertial data: a box world, a trajectory, ray-cast scans and an IMU.

Used by the tests and the benchmark where a ground truth is needed that the real samples do not
give. Scans are ray-cast analytically (ground plane and axis-aligned boxes) along a Mid-360-like
non-repetitive pattern (360 deg x -7..52 deg); each point is cast from the sensor pose at its own
time, so scans carry the motion distortion that deskew must remove. The IMU (specific force and
angular rate in the body frame) is derived exactly from the same trajectory, plus noise and bias.

The trajectory is planar (a unicycle: speed and yaw rate), the body at ``height_m`` above the
ground, LiDAR and IMU at the body origin.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Trajectory",
    "campus_boxes",
    "corridor_boxes",
    "imu_samples",
    "mid360_directions",
    "raycast",
    "scan_at",
    "unicycle",
]

GRAVITY = 9.80665
GOLDEN = 0.6180339887498949


@dataclass
class Trajectory:
    """Densely sampled planar trajectory (1 kHz) with exact derivatives."""

    t: np.ndarray
    xy: np.ndarray  # (T, 2)
    yaw: np.ndarray
    v: np.ndarray
    dv: np.ndarray
    r: np.ndarray  # yaw rate
    height_m: float

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        """4x4 pose(s) of the body at time(s) t (linear interpolation of the dense samples)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        x = np.interp(t, self.t, self.xy[:, 0])
        y = np.interp(t, self.t, self.xy[:, 1])
        yaw = np.interp(t, self.t, self.yaw)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        c, s = np.cos(yaw), np.sin(yaw)
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, self.height_m
        return T


def unicycle(
    speed: Callable[[np.ndarray], np.ndarray],
    yaw_rate: Callable[[np.ndarray], np.ndarray],
    duration_s: float,
    height_m: float = 0.5,
    rate_hz: float = 1000.0,
) -> Trajectory:
    """Integrate speed(t) and yaw_rate(t) (vectorised callables) into a trajectory."""
    t = np.arange(0.0, duration_s + 1.0 / rate_hz, 1.0 / rate_hz)
    v = speed(t)
    r = yaw_rate(t)
    dt = 1.0 / rate_hz
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * dt)])
    vx, vy = v * np.cos(yaw), v * np.sin(yaw)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    dv = np.gradient(v, dt)
    return Trajectory(t, np.stack([x, y], 1), yaw, v, dv, r, height_m)


def campus_boxes(seed: int = 0, half_size_m: float = 30.0, n: int = 40) -> np.ndarray:
    """(M, 2, 3) boxes: boundary walls plus pillars, benches and blocks at random places."""
    rng = np.random.default_rng(seed)
    h = half_size_m
    boxes = [
        [[-h, -h - 1, 0], [h, -h, 4]],
        [[-h, h, 0], [h, h + 1, 4]],
        [[-h - 1, -h, 0], [-h, h, 4]],
        [[h, -h, 0], [h + 1, h, 4]],
    ]
    while len(boxes) < n + 4:
        c = rng.uniform(-h + 3, h - 3, 2)
        if np.linalg.norm(c) < 3.0:  # keep the start free
            continue
        sx, sy = rng.uniform(0.3, 3.0, 2)
        sz = rng.uniform(0.5, 3.5)
        boxes.append([[c[0] - sx / 2, c[1] - sy / 2, 0], [c[0] + sx / 2, c[1] + sy / 2, sz]])
    return np.asarray(boxes, dtype=float)


def corridor_boxes(length_m: float = 120.0, half_width_m: float = 1.5) -> np.ndarray:
    """(M, 2, 3) a straight corridor along +x: two walls and a ceiling, nothing along it."""
    w = half_width_m
    return np.asarray(
        [
            [[-5, -w - 0.3, 0], [length_m, -w, 3]],
            [[-5, w, 0], [length_m, w + 0.3, 3]],
            [[-5, -w - 0.3, 3], [length_m, w + 0.3, 3.3]],
            [[-5.3, -w, 0], [-5, w, 3]],
        ],
        dtype=float,
    )


def mid360_directions(n: int, frame_index: int = 0) -> np.ndarray:
    """(n, 3) unit rays of a non-repetitive rosette-like pattern, 360 x -7..52 deg."""
    i = np.arange(n) + frame_index * n
    az = 2 * np.pi * np.mod(i * GOLDEN, 1.0)
    el = np.radians(-7.0 + 59.0 * np.mod(i * 0.7548776662466927 + 0.5, 1.0))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def raycast(
    origins: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, max_range_m: float = 40.0
) -> np.ndarray:
    """Range along each ray to the ground plane z = 0 or the nearest box (inf: no hit)."""
    rng = np.full(len(dirs), np.inf)
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dz < -1e-9, -origins[:, 2] / dz, np.inf)
    rng = np.minimum(rng, tg)
    inv = 1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    for lo, hi in ((b[0], b[1]) for b in boxes):
        t1 = (lo - origins) * inv
        t2 = (hi - origins) * inv
        tmin = np.minimum(t1, t2).max(axis=1)
        tmax = np.maximum(t1, t2).min(axis=1)
        hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0)
        rng = np.where(hit, np.minimum(rng, tmin), rng)
    rng[rng > max_range_m] = np.inf
    return rng


def scan_at(
    traj: Trajectory,
    boxes: np.ndarray,
    t0: float,
    n_points: int = 20000,
    period_s: float = 0.1,
    frame_index: int = 0,
    range_noise_m: float = 0.02,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A scan starting at t0: (N, 3) body-frame points with motion distortion, times in s."""
    rng = rng or np.random.default_rng(frame_index)
    d_body = mid360_directions(n_points, frame_index)
    times = np.arange(n_points) * (period_s / n_points)
    T = traj.pose(t0 + times)
    d_world = np.einsum("nij,nj->ni", T[:, :3, :3], d_body)
    r = raycast(T[:, :3, 3], d_world, boxes)
    ok = np.isfinite(r) & (r > 0.3)
    r = r + rng.normal(0.0, range_noise_m, len(r))
    pts = d_body[ok] * r[ok, None]
    return pts, times[ok]


def imu_samples(
    traj: Trajectory,
    rate_hz: float = 200.0,
    accel_noise: float = 0.02,
    gyro_noise: float = 0.002,
    accel_bias: tuple[float, float, float] = (0.05, -0.03, 0.02),
    gyro_bias: tuple[float, float, float] = (0.002, -0.001, 0.003),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (K,), accel (K, 3), gyro (K, 3)) body-frame specific force and rate, with noise/bias.

    Noise values are per-sample standard deviations.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(traj.t[0], traj.t[-1], 1.0 / rate_hz)
    v = np.interp(t, traj.t, traj.v)
    dv = np.interp(t, traj.t, traj.dv)
    r = np.interp(t, traj.t, traj.r)
    acc = np.stack([dv, v * r, np.full_like(t, GRAVITY)], 1)
    gyr = np.stack([np.zeros_like(t), np.zeros_like(t), r], 1)
    acc = acc + np.asarray(accel_bias) + rng.normal(0, accel_noise, acc.shape)
    gyr = gyr + np.asarray(gyro_bias) + rng.normal(0, gyro_noise, gyr.shape)
    return t, acc, gyr
