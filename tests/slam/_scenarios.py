"""Shared synthetic scenario runner for the slam tests."""

from __future__ import annotations

import numpy as np

from slam import synthetic as sy
from slam.core import SlamConfig, SlamPipeline
from slam.odometry import OdometryConfig


def scenario(name: str, duration_s: float) -> tuple[sy.Trajectory, np.ndarray]:
    """'turn': S-turns up to 2.5 rad/s among boxes; 'corridor': straight down a bare corridor."""
    if name == "turn":
        traj = sy.unicycle(
            lambda t: np.where(t < 1.5, 0.0, 1.5 * np.clip(t - 1.5, 0, 1)),
            lambda t: np.where(t < 2.5, 0.0, 2.5 * np.sin(2 * np.pi * (t - 2.5) / 3.0)),
            duration_s,
        )
        return traj, sy.campus_boxes(0)
    traj = sy.unicycle(
        lambda t: np.where(t < 1.5, 0.0, 2.0 * np.clip(t - 1.5, 0, 1)), lambda t: 0 * t, duration_s
    )
    return traj, sy.corridor_boxes()


def run(
    name: str,
    use_imu: bool,
    duration_s: float = 10.0,
    n_points: int = 4000,
    faults: dict | None = None,
    **odometry: float,
):
    """Feed a scenario to a pipeline; returns (results, ground-truth poses, pipeline, imu outs)."""
    faults = faults or {}
    traj, boxes = scenario(name, duration_s)
    ti, acc, gyr = sy.imu_samples(traj)
    cfg = SlamConfig(
        use_imu=use_imu,
        odometry=OdometryConfig(voxel_size_m=0.5, max_range_m=40.0, max_num_threads=1, **odometry),
    )
    p = SlamPipeline(cfg)
    drop = faults.get("imu_drop_s")
    j = 0
    results, gts, outs = [], [], []
    shift = 0.0
    for k in range(int(duration_s * 10) - 1):
        ts = k * 0.1
        if faults.get("time_jump_at") is not None and k >= faults["time_jump_at"]:
            shift = -faults["time_jump_s"]
        pts, tt = sy.scan_at(traj, boxes, ts, n_points, frame_index=k)
        # like the slam node: the scan waits for an IMU sample at or after its end stamp
        t_end = ts + (float(tt.max()) if len(tt) else 0.0)
        while j < len(ti) and (j == 0 or ti[j - 1] < t_end):
            if not (drop and drop[0] <= ti[j] < drop[1]):
                p.add_imu(int((ti[j] + shift) * 1e9), acc[j], gyr[j])
                outs.append(p.latest_pose())
            j += 1
        if k == faults.get("nan_frame"):
            pts = np.full_like(pts, np.nan)
        if k == faults.get("empty_frame"):
            pts, tt = np.zeros((0, 3)), np.zeros(0)
        r = p.add_scan(int((ts + shift) * 1e9), pts, tt)
        results.append(r)
        gts.append(traj.pose(ts + tt.max() if len(tt) else ts)[0])
    return results, np.array(gts), p, outs


def relative_errors(results, gts) -> np.ndarray:
    """Translation error of each ok pose relative to the first ok pose, vs ground truth."""
    idx = [i for i, r in enumerate(results) if r.status == "ok"]
    E0, G0 = results[idx[0]].pose, gts[idx[0]]
    return np.array(
        [
            np.linalg.norm(
                (np.linalg.inv(E0) @ results[i].pose)[:3, 3] - (np.linalg.inv(G0) @ gts[i])[:3, 3]
            )
            for i in idx
        ]
    )
