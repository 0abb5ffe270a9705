"""Global map: keyframe clouds in the map frame, voxel-downsampled.

KISS-ICP's local map serves the odometry only (it forgets what is far away). This map keeps one
downsampled cloud per keyframe, in the body frame with its pose, so it can be assembled in the
map frame at any time (``/slam/map``) and saved.
"""

from __future__ import annotations

import numpy as np
from kiss_icp.voxelization import voxel_down_sample
from pydantic import Field

from stack.config import Section

__all__ = ["GlobalMap", "MapConfig", "transform_points"]


class MapConfig(Section):
    """Keyframe selection and map resolution."""

    voxel_size_m: float = Field(0.2, gt=0)
    keyframe_distance_m: float = Field(0.5, gt=0)
    keyframe_angle_rad: float = Field(0.2, gt=0)
    max_keyframes: int = Field(5000, ge=1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


class GlobalMap:
    """Keyframe clouds and their map-frame poses."""

    def __init__(self, cfg: MapConfig | None = None):
        self.cfg = cfg or MapConfig()
        self.poses: list[np.ndarray] = []
        self.clouds: list[np.ndarray] = []
        self._cache: np.ndarray | None = None

    def maybe_add(self, pose: np.ndarray, body_points: np.ndarray) -> bool:
        """Add a keyframe when the pose moved enough since the last one; True if added."""
        if len(body_points) == 0:
            return False
        if self.poses:
            d = np.linalg.inv(self.poses[-1]) @ pose
            ang = np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))
            if np.linalg.norm(d[:3, 3]) < self.cfg.keyframe_distance_m and (
                ang < self.cfg.keyframe_angle_rad
            ):
                return False
        cloud = voxel_down_sample(np.ascontiguousarray(body_points, float), self.cfg.voxel_size_m)
        self.poses.append(np.array(pose, dtype=float))
        self.clouds.append(cloud)
        if len(self.poses) > self.cfg.max_keyframes:
            self.poses.pop(0)
            self.clouds.pop(0)
        self._cache = None
        return True

    def points(self) -> np.ndarray:
        """The whole map in the map frame, (N, 3) float64, one point per voxel."""
        if self._cache is None:
            if not self.clouds:
                self._cache = np.zeros((0, 3))
            else:
                allp = np.concatenate(
                    [transform_points(T, c) for T, c in zip(self.poses, self.clouds, strict=True)]
                )
                self._cache = voxel_down_sample(allp, self.cfg.voxel_size_m)
        return self._cache
