"""A Livox Mid-360-like LiDAR on MuJoCo ray casting.

Pattern: 360 deg azimuth x (fov_min..fov_max) elevation, non-repetitive. Point n of the stream
(counted from the start of the run) fires at ``n / points_per_s``; its azimuth sweeps one turn per
frame with a sub-sample offset from a 2-D low-discrepancy (R2) sequence, and its elevation comes
from the sequence's second coordinate, so successive frames fill different elevations and coverage
grows with integration time, as with a Livox head.

Each frame is cast in slices (one per physics step, e.g. 5 ms): the rays of a slice are cast with
one ``mujoco.mj_multiRay`` call from the sensor pose at the slice's time, so a frame taken while
the robot moves is motion-distorted like a real scan. Points are reported in the ``lidar`` frame
at their own time with a per-point time offset from the frame stamp (the first point's time).
Range noise is Gaussian; intensity (0..255) follows the hit material's reflectivity and the
incidence angle; rays beyond ``max_range_m`` or below ``min_range_m`` return nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from stack.drivers.sim.config import LidarConfig

__all__ = ["Lidar", "LidarFrame", "pattern_directions"]

_R2_A1 = 0.7548776662466927  # 1 / plastic number
_R2_A2 = 0.5698402909980532  # 1 / plastic number^2


@dataclass
class LidarFrame:
    """One LiDAR frame in the lidar frame; ``stamp_ns`` is the first point's time."""

    stamp_ns: int
    xyz: np.ndarray  # float32 (N, 3), metres
    intensity: np.ndarray  # float32 (N,), 0..255
    time_offset_s: np.ndarray  # float32 (N,), seconds after stamp_ns
    class_id: np.ndarray  # uint8 (N,), ground-truth semantic class of the hit
    instance_id: np.ndarray  # uint16 (N,), ground-truth instance of the hit (0 none)
    frame_id: str = "lidar"


def pattern_directions(cfg: LidarConfig, first: int, count: int) -> np.ndarray:
    """Unit ray directions (count, 3) in the lidar frame of stream points first..first+count."""
    n = np.arange(first, first + count, dtype=np.float64)
    per_frame = cfg.points_per_s / cfg.rate_hz
    u = np.mod(0.5 + n * _R2_A1, 1.0)
    v = np.mod(0.5 + n * _R2_A2, 1.0)
    az = 2 * np.pi * np.mod((n + u) / per_frame, 1.0)
    lo, hi = np.radians(cfg.fov_min_deg), np.radians(cfg.fov_max_deg)
    el = lo + v * (hi - lo)
    ce = np.cos(el)
    return np.column_stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)])


class Lidar:
    """Accumulates ray-cast slices into frames."""

    def __init__(
        self,
        cfg: LidarConfig,
        model: mujoco.MjModel,
        slice_dt_s: float,
        rng: np.random.Generator,
        geom_class: np.ndarray,
        geom_instance: np.ndarray,
        geom_reflectivity: np.ndarray,
        geomgroup: np.ndarray,
    ) -> None:
        self.cfg = cfg
        self.model = model
        self.rng = rng
        self.period_ns = round(1e9 / cfg.rate_hz)
        self.slice_ns = round(slice_dt_s * 1e9)
        if self.period_ns % self.slice_ns:
            raise ValueError(f"lidar period {self.period_ns} ns is no multiple of {self.slice_ns}")
        self.per_slice = round(cfg.points_per_s * slice_dt_s)
        self.per_frame = self.per_slice * (self.period_ns // self.slice_ns)
        self.geom_class = geom_class
        self.geom_instance = geom_instance
        self.geom_refl = geom_reflectivity
        self.geomgroup = geomgroup
        self._geomid = np.zeros(self.per_slice, np.int32)
        self._dist = np.zeros(self.per_slice, np.float64)
        self._normal = np.zeros(3 * self.per_slice, np.float64)
        self._parts: list[tuple[np.ndarray, ...]] = []
        self._frame_start_ns = 0
        self._next_index = 0  # stream index of the next point
        self.rays_cast = 0

    def cast_slice(
        self, data: mujoco.MjData, t_ns: int, origin_w: np.ndarray, R_wl: np.ndarray
    ) -> LidarFrame | None:
        """Cast the rays due in [t_ns, t_ns + slice) from the given pose; returns a frame when
        this slice completes one."""
        cfg = self.cfg
        if not self._parts:
            self._frame_start_ns = t_ns
        n = self.per_slice
        dirs_l = pattern_directions(cfg, self._next_index, n)
        self._next_index += n
        vec = np.ascontiguousarray((dirs_l @ R_wl.T).reshape(-1))
        mujoco.mj_multiRay(
            self.model,
            data,
            np.asarray(origin_w, np.float64),
            vec,
            self.geomgroup,
            1,
            -1,
            self._geomid,
            self._dist,
            self._normal,
            n,
            cfg.max_range_m,
        )
        self.rays_cast += n
        dist = self._dist.copy()
        gid = self._geomid.copy()
        hit = (gid >= 0) & (dist >= cfg.min_range_m)
        idx = np.nonzero(hit)[0]
        r = dist[idx]
        if cfg.noise_enabled and cfg.range_noise_std_m > 0:
            r = r + self.rng.normal(0.0, cfg.range_noise_std_m, r.shape[0])
        keep = (r > cfg.min_range_m) & (r <= cfg.max_range_m)
        idx, r = idx[keep], r[keep]
        g = gid[idx]
        normals = self._normal.reshape(-1, 3)[idx]
        cos_inc = np.abs(np.sum(normals * vec.reshape(-1, 3)[idx], axis=1))
        inten = 255.0 * self.geom_refl[g] * (0.3 + 0.7 * cos_inc)
        if cfg.noise_enabled:
            inten = inten * (1.0 + 0.03 * self.rng.standard_normal(inten.shape[0]))
        t_off = (t_ns - self._frame_start_ns) * 1e-9 + idx / cfg.points_per_s
        self._parts.append(
            (
                (dirs_l[idx] * r[:, None]).astype(np.float32),
                np.clip(inten, 0, 255).astype(np.float32),
                t_off.astype(np.float32),
                self.geom_class[g].astype(np.uint8),
                self.geom_instance[g].astype(np.uint16),
            )
        )
        if t_ns + self.slice_ns - self._frame_start_ns < self.period_ns:
            return None
        cols = list(zip(*self._parts, strict=True))
        self._parts = []
        return LidarFrame(
            stamp_ns=self._frame_start_ns,
            xyz=np.concatenate(cols[0]).reshape(-1, 3),
            intensity=np.concatenate(cols[1]),
            time_offset_s=np.concatenate(cols[2]),
            class_id=np.concatenate(cols[3]),
            instance_id=np.concatenate(cols[4]),
        )
