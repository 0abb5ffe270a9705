"""Ground-truth safety figures of a simulated run: curb clearance and pedestrian distance.

The curb is the set of curb geoms of the compiled world (boxes, possibly yawed). The clearance of
the robot is the smallest distance from its footprint rectangle to any curb box, in the ground
plane; it is negative when the footprint overlaps a curb. Crossings have no curb geoms (flush
paving), so crossing a road at a crossing does not count as approaching a curb.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from stack.drivers.sim.classes import CURB_ID


@dataclass(frozen=True)
class Boxes2D:
    """Oriented rectangles: centres (M, 2), half sizes (M, 2), rotations (M, 2, 2)."""

    center: np.ndarray
    half: np.ndarray
    rot: np.ndarray


def curb_boxes_from_data(
    model: mujoco.MjModel, data: mujoco.MjData, geom_class: np.ndarray
) -> Boxes2D:
    """Curb boxes with their world poses from a forward-computed ``data``."""
    ids = np.flatnonzero((geom_class == CURB_ID) & (model.geom_type == mujoco.mjtGeom.mjGEOM_BOX))
    rot = data.geom_xmat[ids].reshape(-1, 3, 3)[:, :2, :2].copy()
    return Boxes2D(data.geom_xpos[ids, :2].copy(), model.geom_size[ids, :2].copy(), rot)


def footprint_points(
    xy: np.ndarray, yaw: float, length_m: float, width_m: float, per_side: int = 4
) -> np.ndarray:
    """Points on the boundary of the robot's footprint rectangle, world frame (K, 2)."""
    hl, hw = length_m / 2, width_m / 2
    s = np.linspace(-1.0, 1.0, per_side + 1)
    local = np.concatenate(
        [
            np.c_[s * hl, np.full_like(s, hw)],
            np.c_[s * hl, np.full_like(s, -hw)],
            np.c_[np.full_like(s, hl), s * hw],
            np.c_[np.full_like(s, -hl), s * hw],
        ]
    )
    c, sn = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -sn], [sn, c]])
    return local @ R.T + np.asarray(xy, float)[:2]


def distance_to_boxes(points: np.ndarray, boxes: Boxes2D) -> float:
    """Smallest distance from any point to any box (negative inside a box); inf if no boxes."""
    if len(boxes.center) == 0 or len(points) == 0:
        return float("inf")
    d = points[:, None, :] - boxes.center[None, :, :]  # (K, M, 2)
    local = np.einsum("kmi,mij->kmj", d, boxes.rot)  # into each box frame (R^T d)
    q = np.abs(local) - boxes.half[None]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return float(np.min(outside + inside))


def min_pedestrian_distance(
    robot_xy: np.ndarray, agents_xy: np.ndarray, agent_radius_m: float
) -> float:
    """Centre-to-surface distance from the robot centre to the nearest pedestrian (inf if none)."""
    if len(agents_xy) == 0:
        return float("inf")
    return float(np.min(np.linalg.norm(agents_xy - robot_xy[:2], axis=1)) - agent_radius_m)
