"""Slam's state across a restart: a small file, so a restarted slam goes on in the same map frame.

A slam that dies (``kill -9``, a crash) is restarted by the supervisor. Started fresh, the new
process would begin a new map frame at identity, and everything expressed in the old one (the
planner's goal, the mapper's grid, the object map) would be wrong by however far the robot had
driven. So the slam node writes its latest state (the map <- base_link pose and its stamp, the
world-frame velocity, the IMU biases and the sensor extrinsics) into its run folder a few times
per second, atomically (write a temporary file, then rename: a kill mid-write leaves the previous
file), and on start resumes from it when it is recent (``max_age_s`` of wall time); otherwise it
starts fresh and logs why.

Resuming means: the pipeline starts at the saved pose instead of waiting for a gravity-aligned
identity start (the saved pose carries roll and pitch), with the saved gyro bias, and the saved
extrinsics (they came from the same ``/tf_static``) are used at once instead of waiting up to a
second for its next sample. The saved velocity is kept only when
the file is very recent (``velocity_max_age_s``); older, the robot has braked since (the planner
stops it the moment slam's publisher token goes) and the restart takes zero. The global map is
not saved: the new process builds its own from the saved pose on, so the pose stream and the map
frame stay continuous, up to how far the robot moved between the last save and the restart.

Pure apart from ``save_state`` and ``load_state`` (the file) and no clock: callers pass the wall
time in.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from stack.config import Section

__all__ = [
    "ResumeConfig",
    "SlamState",
    "apply_state",
    "load_state",
    "save_state",
    "snapshot",
]

log = logging.getLogger(__name__)
VERSION = 1
FILE_NAME = "slam_state.json"


class ResumeConfig(Section):
    """How often slam saves its state and how recent a saved state must be to resume it."""

    enabled: bool = True
    save_period_s: float = Field(0.2, gt=0, description="wall s between saves (at most)")
    max_age_s: float = Field(10.0, ge=0, description="resume only a state saved this recently")
    velocity_max_age_s: float = Field(
        0.3, ge=0, description="older than this, the resumed velocity is zero"
    )


@dataclass
class SlamState:
    """What a restarted slam needs to go on in the same map frame."""

    stamp_ns: int  # time of the pose (sensor clock)
    pose: list[list[float]]  # 4x4 map <- base_link
    velocity_mps: list[float]  # world (map) frame
    gyro_bias_radps: list[float]
    accel_bias_mps2: list[float]
    mode: str
    saved_wall_s: float
    T_base_lidar: list[list[float]] | None = None
    T_base_imu: list[list[float]] | None = None

    def pose_matrix(self) -> np.ndarray:
        return np.array(self.pose, dtype=float)


def _bias(pipeline: Any) -> tuple[np.ndarray, np.ndarray]:
    g = pipeline.graph
    if getattr(g, "active", False):
        return np.asarray(g.bias.gyroscope(), float), np.asarray(g.bias.accelerometer(), float)
    return np.asarray(pipeline._gyro_bias, float), np.zeros(3)


def snapshot(
    pipeline: Any,
    now_wall_s: float,
    T_base_lidar: np.ndarray | None = None,
    T_base_imu: np.ndarray | None = None,
) -> SlamState | None:
    """The pipeline's state now (caller holds its lock), or None before it has a pose."""
    if not pipeline._started:
        return None
    pose = np.asarray(pipeline.pose, float)
    vel = np.asarray(pipeline.velocity, float).reshape(3)
    gb, ab = _bias(pipeline)
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel))):
        return None
    return SlamState(
        stamp_ns=round(float(pipeline.pose_t_s) * 1e9),
        pose=pose.tolist(),
        velocity_mps=vel.tolist(),
        gyro_bias_radps=gb.tolist(),
        accel_bias_mps2=ab.tolist(),
        mode=str(pipeline.mode),
        saved_wall_s=float(now_wall_s),
        T_base_lidar=None if T_base_lidar is None else np.asarray(T_base_lidar, float).tolist(),
        T_base_imu=None if T_base_imu is None else np.asarray(T_base_imu, float).tolist(),
    )


def save_state(path: Path, state: SlamState) -> None:
    """Write ``state`` to ``path`` atomically (a crash leaves the previous file intact)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"version": VERSION, **asdict(state)}))
    os.replace(tmp, path)


def _matrix4(v: Any, what: str) -> np.ndarray:
    m = np.asarray(v, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{what}: expected a finite 4x4 matrix")
    R = m[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise ValueError(f"{what}: not a rigid transform")
    return m


def _vec3(v: Any, what: str) -> list[float]:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size != 3 or not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: expected 3 finite numbers")
    return a.tolist()


def load_state(path: Path, now_wall_s: float, max_age_s: float) -> tuple[SlamState | None, str]:
    """The state saved at ``path`` and "" when it may be resumed, else None and why not."""
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        return None, f"no saved state at {path}"
    except (OSError, ValueError) as exc:
        return None, f"{path}: unreadable ({exc})"
    try:
        if not isinstance(raw, dict) or raw.get("version") != VERSION:
            raise ValueError(f"version {raw.get('version') if isinstance(raw, dict) else raw!r}")
        tl, ti = raw.get("T_base_lidar"), raw.get("T_base_imu")
        state = SlamState(
            stamp_ns=int(raw["stamp_ns"]),
            pose=_matrix4(raw["pose"], "pose").tolist(),
            velocity_mps=_vec3(raw["velocity_mps"], "velocity_mps"),
            gyro_bias_radps=_vec3(raw["gyro_bias_radps"], "gyro_bias_radps"),
            accel_bias_mps2=_vec3(raw["accel_bias_mps2"], "accel_bias_mps2"),
            mode=str(raw["mode"]),
            saved_wall_s=float(raw["saved_wall_s"]),
            T_base_lidar=None if tl is None else _matrix4(tl, "T_base_lidar").tolist(),
            T_base_imu=None if ti is None else _matrix4(ti, "T_base_imu").tolist(),
        )
    except (KeyError, TypeError, ValueError) as exc:
        return None, f"{path}: invalid ({exc})"
    age = now_wall_s - state.saved_wall_s
    if not (math.isfinite(age) and -1.0 <= age <= max_age_s):
        return None, f"{path}: saved {age:.1f} s ago (limit {max_age_s:g} s)"
    return state, ""


def apply_state(pipeline: Any, state: SlamState, now_wall_s: float, cfg: ResumeConfig) -> None:
    """Start ``pipeline`` (a fresh ``SlamPipeline``) at the saved state instead of identity.

    The next scan registers at once (no IMU window for a gravity-aligned start: the saved pose
    has roll and pitch) and becomes the first keyframe at the saved pose; the IMU graph starts
    there with the saved gyro bias, the saved velocity when the state is younger than
    ``velocity_max_age_s`` (else zero). Extrinsics, when saved, are set in the pipeline (the
    node uses them too, instead of waiting for ``/tf_static``).
    """
    pose = state.pose_matrix()
    age = now_wall_s - state.saved_wall_s
    vel = np.array(state.velocity_mps) if age <= cfg.velocity_max_age_s else np.zeros(3)
    if state.T_base_lidar is not None:
        pipeline.set_extrinsics(
            np.array(state.T_base_lidar),
            None if state.T_base_imu is None else np.array(state.T_base_imu),
        )
    pipeline.pose = pose.copy()
    pipeline.pose_t_s = state.stamp_ns / 1e9
    pipeline.velocity = vel
    pipeline._gyro_bias = np.array(state.gyro_bias_radps)
    pipeline.odometry.reset(pose)
    pipeline._last_icp_pose = pose.copy()
    pipeline._init_window = []
    pipeline._started = True
