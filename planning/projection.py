"""LiDAR-to-camera projection: take per-point free space and object labels from images.

The mapper receives registered LiDAR points in the ``map`` frame and, at camera rate, a
free-space probability image and an object label / instance image. To fuse them, every point is
projected into the camera that took the image: ``[u v 1]^T d = K T_cam<-map p`` where
``T_cam<-map = T_camera_optical<-base_link (from /tf_static) @ inv(T_map<-base_link(t_image))``
and the pose is interpolated at the image stamp from an odometry buffer. Points behind the camera,
outside the image, or hidden behind a nearer surface keep their geometry only (masked).

Everything here is a pure function of arrays; no clock reads, no messages.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from pydantic import Field
from scipy.spatial.transform import Rotation

from stack.config import Section

__all__ = [
    "CameraModel",
    "PointSemantics",
    "PoseBuffer",
    "PoseBufferConfig",
    "Projection",
    "ProjectionConfig",
    "decompose_projection",
    "deskew_points",
    "invert_se3",
    "label_ground",
    "label_points",
    "overlay_depth",
    "project_points",
    "sample_image",
]

log = logging.getLogger(__name__)


class ProjectionConfig(Section):
    """How points are projected into the camera and which of them may take a label."""

    min_depth_m: float = Field(0.3, gt=0)
    max_depth_m: float = Field(80.0, gt=0)
    # Occlusion test: a point is labelled only if it is within this distance of the nearest
    # projected point in its block of pixels (LiDAR and camera see from different places).
    occlusion_check: bool = True
    occlusion_block_px: int = Field(8, ge=1)
    occlusion_tolerance_m: float = Field(0.5, gt=0)
    occlusion_relative_tolerance: float = Field(0.05, ge=0)
    # A walker covers the image from his feet up, and the LiDAR sees him only above its lowest
    # beam: ground returns behind him project onto his legs, well within the block z-buffer's
    # tolerance of nothing. Points at or behind a moving return's depth less this, in its
    # column of blocks at or above them (``behind_moving``), take no label ("walker shadow").
    moving_shadow_tolerance_m: float | None = Field(0.3, ge=0)


class PoseBufferConfig(Section):
    """Odometry ring buffer used to time-align poses with image and scan stamps."""

    capacity: int = Field(400, ge=2)
    # How far outside the buffered stamps a query may be answered by the nearest pose.
    max_extrapolation_ns: int = Field(20_000_000, ge=0)
    # Odometry older than this (relative to the newest input stamp) is stale: freeze the map.
    stale_after_ns: int = Field(250_000_000, gt=0)


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform, without a general matrix inverse."""
    R = T[:3, :3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 (or 4x4) projection ``P = K [I | t]`` into ``K`` (3x3) and the 4x4 ``[I | t]``.

    KITTI-style rectified projection matrices carry the stereo baseline in their last column;
    ``t = K^-1 P[:, 3]`` moves points from the rectified reference camera into this camera.
    """
    P = np.asarray(P, dtype=np.float64)[:3, :4]
    K = P[:, :3].copy()
    t = np.linalg.solve(K, P[:, 3])
    T = np.eye(4)
    T[:3, 3] = t
    return K, T


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera: intrinsics from CameraInfo, extrinsics from /tf_static.

    ``T_cam_base`` maps base_link coordinates into the camera_optical frame
    (z forward, x right, y down).
    """

    K: np.ndarray
    width: int
    height: int
    T_cam_base: np.ndarray

    @staticmethod
    def from_camera_info(
        k: np.ndarray, width: int, height: int, T_cam_base: np.ndarray
    ) -> CameraModel:
        """Build from the 9 row-major floats of ``sensor_msgs/CameraInfo.k``."""
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
        return CameraModel(K, int(width), int(height), np.asarray(T_cam_base, dtype=np.float64))


@dataclass(frozen=True)
class Projection:
    """Per-point pixel coordinates (u right, v down), depth (m), and an in-image mask."""

    uv: np.ndarray  # (N, 2) float64
    depth_m: np.ndarray  # (N,) float64
    valid: np.ndarray  # (N,) bool: in front of the camera, inside the image, not occluded

    @property
    def pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of the valid points, for indexing images."""
        uv = self.uv[self.valid]
        return (
            np.floor(uv[:, 1]).astype(np.intp),
            np.floor(uv[:, 0]).astype(np.intp),
        )


@dataclass(frozen=True)
class PointSemantics:
    """What the camera says about each point; masked points carry NaN / -1 / 0."""

    free_prob: np.ndarray  # (N,) float32 in [0, 1], NaN where not seen by the camera
    label: np.ndarray  # (N,) int32 class id, -1 where not seen
    instance: np.ndarray  # (N,) int32 instance id, 0 = none or not seen
    projection: Projection


def project_points(
    points: np.ndarray,
    K: np.ndarray,
    T_cam_src: np.ndarray,
    width: int,
    height: int,
    cfg: ProjectionConfig | None = None,
) -> Projection:
    """Project (N, 3) points given in frame ``src`` into the image.

    ``valid`` is False for points behind the camera (or nearer than ``min_depth_m``), farther
    than ``max_depth_m``, outside ``[0, width) x [0, height)``, and, when enabled, occluded.
    """
    cfg = cfg or ProjectionConfig()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    Pc = pts @ T_cam_src[:3, :3].T + T_cam_src[:3, 3]
    depth = Pc[:, 2]
    front = (depth > cfg.min_depth_m) & (depth < cfg.max_depth_m)
    uvw = Pc @ np.asarray(K, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / np.where(front, depth, 1.0)[:, None]
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    valid = inside
    if cfg.occlusion_check and np.count_nonzero(inside) > 1:
        valid = inside & _visible(uv, depth, inside, width, cfg)
    return Projection(uv=uv, depth_m=depth, valid=valid)


def _block_cells(uv: np.ndarray, block_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the ``block_px`` square pixel block of each (u, v)."""
    return (uv[:, 1] // block_px).astype(np.intp), (uv[:, 0] // block_px).astype(np.intp)


def _block_min_depth(
    uv: np.ndarray, depth: np.ndarray, width: int, height: int, block_px: int
) -> np.ndarray:
    """The nearest depth in each pixel block of the image (rows, cols); inf where none."""
    shape = (height // block_px + 1, width // block_px + 1)
    zmin = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(zmin, np.ravel_multi_index(_block_cells(uv, block_px), shape), depth)
    return zmin.reshape(shape)


def _column_min_depth(
    uv: np.ndarray, depth: np.ndarray, width: int, height: int, block_px: int
) -> np.ndarray:
    """The nearest depth of the points (``uv``, ``depth``) in or above each pixel block, in
    its column of blocks or the two beside it (rows, cols); inf where none. An object
    standing on the ground covers the image from its foot up, below what a LiDAR sees of it."""
    zmin = _block_min_depth(uv, depth, width, height, block_px)
    zmin = np.minimum.accumulate(zmin, axis=0)
    side = zmin.copy()
    side[:, 1:] = np.minimum(side[:, 1:], zmin[:, :-1])
    side[:, :-1] = np.minimum(side[:, :-1], zmin[:, 1:])
    return side


def _visible(
    uv: np.ndarray, depth: np.ndarray, inside: np.ndarray, width: int, cfg: ProjectionConfig
) -> np.ndarray:
    """Coarse z-buffer: keep points near the nearest depth in their pixel block."""
    idx = np.flatnonzero(inside)
    b = cfg.occlusion_block_px
    bw = width // b + 1
    key = (uv[idx, 1] // b).astype(np.int64) * bw + (uv[idx, 0] // b).astype(np.int64)
    uniq, inv = np.unique(key, return_inverse=True)
    zmin = np.full(uniq.size, np.inf)
    np.minimum.at(zmin, inv, depth[idx])
    d = depth[idx]
    ok = d <= zmin[inv] + cfg.occlusion_tolerance_m + cfg.occlusion_relative_tolerance * d
    out = np.zeros(depth.shape, dtype=bool)
    out[idx[ok]] = True
    return out


def behind_moving(
    proj: Projection, moving: np.ndarray, width: int, height: int, cfg: ProjectionConfig
) -> np.ndarray:
    """(N,) the valid points of ``proj`` that a moving return (``moving`` (N,) bool) stands in
    front of in the image: not moving themselves, at or beyond its depth less
    ``moving_shadow_tolerance_m``, in its block of ``occlusion_block_px`` pixels, a block
    below it, or the blocks beside those (see ``ProjectionConfig.moving_shadow_tolerance_m``).
    All False when the tolerance is None."""
    mv = np.asarray(moving, bool) & proj.valid
    out = np.zeros(proj.valid.shape, dtype=bool)
    if cfg.moving_shadow_tolerance_m is None or not mv.any():
        return out
    b = cfg.occlusion_block_px
    side = _column_min_depth(proj.uv[mv], proj.depth_m[mv], width, height, b)
    k = np.flatnonzero(proj.valid & ~mv)
    near = side[_block_cells(proj.uv[k], b)]
    out[k[proj.depth_m[k] >= near - cfg.moving_shadow_tolerance_m]] = True
    return out


def sample_image(proj: Projection, image: np.ndarray, fill: float | int) -> np.ndarray:
    """Nearest-pixel values of ``image`` (H, W) at the projected points; ``fill`` where masked."""
    out = np.full(proj.valid.shape, fill, dtype=np.result_type(image.dtype, np.asarray(fill)))
    if np.any(proj.valid):
        rows, cols = proj.pixels
        rows = np.clip(rows, 0, image.shape[0] - 1)
        cols = np.clip(cols, 0, image.shape[1] - 1)
        out[proj.valid] = image[rows, cols]
    return out


def label_points(
    points_map: np.ndarray,
    camera: CameraModel,
    T_map_base: np.ndarray,
    free_prob_image: np.ndarray | None = None,
    label_image: np.ndarray | None = None,
    instance_image: np.ndarray | None = None,
    cfg: ProjectionConfig | None = None,
) -> PointSemantics:
    """Project map-frame points into the camera at pose ``T_map_base`` and sample the images.

    Images may be at a lower resolution than the CameraInfo (a network output); pixel
    coordinates are scaled to each image's own size.
    """
    T_cam_map = camera.T_cam_base @ invert_se3(np.asarray(T_map_base, dtype=np.float64))
    proj = project_points(points_map, camera.K, T_cam_map, camera.width, camera.height, cfg)
    n = proj.valid.shape[0]
    free = np.full(n, np.nan, dtype=np.float32)
    label = np.full(n, -1, dtype=np.int32)
    inst = np.zeros(n, dtype=np.int32)
    if free_prob_image is not None:
        free = _sample_scaled(proj, free_prob_image, camera, np.nan).astype(np.float32)
    if label_image is not None:
        label = _sample_scaled(proj, label_image, camera, -1).astype(np.int32)
    if instance_image is not None:
        inst = _sample_scaled(proj, instance_image, camera, 0).astype(np.int32)
    return PointSemantics(free_prob=free, label=label, instance=inst, projection=proj)


def label_ground(
    ground_xyz_map: np.ndarray,
    points: Projection,
    camera: CameraModel,
    T_map_base: np.ndarray,
    free_prob_image: np.ndarray,
    curb_image: np.ndarray | None = None,
    cfg: ProjectionConfig | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """What the camera says about ground points no LiDAR return landed on.

    The camera sees the ground from about 0.8 m ahead of the robot, the LiDAR only from about
    3.9 m: the cells in between carry no points, so ``label_points`` cannot label them. Here
    ``ground_xyz_map`` (M, 3) are such cells' centres on the robot's ground plane, projected
    into the camera at ``T_map_base`` and sampled in the images, like points.

    A ground point is hidden (NaN) where something nearer stands in front of it: a LiDAR
    return of this scan (``points``, ``label_points``' projection of the scan) in its column
    of ``occlusion_block_px`` blocks, in its block or above it, nearer than it by more than the
    occlusion tolerance. An object standing on the ground covers the image from its foot up,
    and the LiDAR sees it only above its lowest beam, so the test looks up the column: the
    pixels of a walker's legs, below the beam, would otherwise be taken for ground behind him.
    The neighbouring columns count too (the edges of a post). Returns the free-space
    probability per ground point (NaN where not seen) and, with ``curb_image``, whether it is
    labelled curb (False where not seen).
    """
    cfg = cfg or ProjectionConfig()
    gp = np.asarray(ground_xyz_map, dtype=np.float64).reshape(-1, 3)
    T_cam_map = camera.T_cam_base @ invert_se3(np.asarray(T_map_base, dtype=np.float64))
    no_zbuf = cfg.model_copy(update={"occlusion_check": False})
    g = project_points(gp, camera.K, T_cam_map, camera.width, camera.height, no_zbuf)
    vis = g.valid.copy()
    b = cfg.occlusion_block_px
    if np.any(points.valid) and np.any(vis):
        v = points.valid
        side = _column_min_depth(points.uv[v], points.depth_m[v], camera.width, camera.height, b)
        k = np.flatnonzero(vis)
        dg = g.depth_m[k]
        near = side[_block_cells(g.uv[k], b)]
        hidden = dg > near + cfg.occlusion_tolerance_m + cfg.occlusion_relative_tolerance * dg
        vis[k[hidden]] = False
    seen = Projection(uv=g.uv, depth_m=g.depth_m, valid=vis)
    free = _sample_scaled(seen, free_prob_image, camera, np.nan).astype(np.float32)
    curb = None
    if curb_image is not None:
        curb = _sample_scaled(seen, curb_image, camera, 0) > 0
    return free, curb


def _sample_scaled(
    proj: Projection, image: np.ndarray, camera: CameraModel, fill: float | int
) -> np.ndarray:
    h, w = image.shape[:2]
    if (h, w) == (camera.height, camera.width):
        return sample_image(proj, image, fill)
    scale = np.array([w / camera.width, h / camera.height])
    scaled = Projection(uv=proj.uv * scale, depth_m=proj.depth_m, valid=proj.valid)
    return sample_image(scaled, image, fill)


class PoseBuffer:
    """Ring buffer of stamped poses ``T_map<-base_link`` with SE(3) interpolation.

    Rotation is interpolated by slerp and translation linearly between the two poses that
    bracket the query stamp. Queries slightly outside the buffered span (by at most
    ``max_extrapolation_ns``) get the nearest pose; beyond that the answer is ``None`` so the
    caller can mark its input stale instead of guessing.
    """

    def __init__(self, cfg: PoseBufferConfig | None = None) -> None:
        self.cfg = cfg or PoseBufferConfig()
        n = self.cfg.capacity
        self._stamps = np.zeros(n, dtype=np.int64)
        self._quat = np.zeros((n, 4))
        self._trans = np.zeros((n, 3))
        self._size = 0
        self._head = 0  # next write position

    def __len__(self) -> int:
        return self._size

    def push(self, stamp_ns: int, T_map_base: np.ndarray) -> bool:
        """Add a pose; out-of-order stamps (older than the newest) are dropped, returns False."""
        if self._size and stamp_ns <= self.latest_stamp_ns:
            return False
        T = np.asarray(T_map_base, dtype=np.float64)
        i = self._head
        self._stamps[i] = stamp_ns
        self._quat[i] = Rotation.from_matrix(T[:3, :3]).as_quat()
        self._trans[i] = T[:3, 3]
        self._head = (i + 1) % self.cfg.capacity
        self._size = min(self._size + 1, self.cfg.capacity)
        return True

    @property
    def latest_stamp_ns(self) -> int:
        """Stamp of the newest pose (0 when empty)."""
        if not self._size:
            return 0
        return int(self._stamps[(self._head - 1) % self.cfg.capacity])

    def is_stale(self, now_ns: int) -> bool:
        """True when there is no pose newer than ``now_ns - stale_after_ns``."""
        return not self._size or now_ns - self.latest_stamp_ns > self.cfg.stale_after_ns

    def _ordered(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, cap = self._size, self.cfg.capacity
        idx = (np.arange(n) + (self._head - n)) % cap
        return self._stamps[idx], self._quat[idx], self._trans[idx]

    def interpolate(self, stamp_ns: int) -> np.ndarray | None:
        """The pose at ``stamp_ns`` (4x4), or ``None`` when the buffer cannot answer."""
        if not self._size:
            return None
        stamps, quat, trans = self._ordered()
        tol = self.cfg.max_extrapolation_ns
        if stamp_ns <= stamps[0]:
            return _pose(quat[0], trans[0]) if stamps[0] - stamp_ns <= tol else None
        if stamp_ns >= stamps[-1]:
            return _pose(quat[-1], trans[-1]) if stamp_ns - stamps[-1] <= tol else None
        j = int(np.searchsorted(stamps, stamp_ns, side="right"))
        t0, t1 = stamps[j - 1], stamps[j]
        a = float(stamp_ns - t0) / float(t1 - t0)
        T = np.eye(4)
        T[:3, :3] = _quat_to_matrix(_slerp(quat[j - 1], quat[j], np.array([a])))[0]
        T[:3, 3] = (1.0 - a) * trans[j - 1] + a * trans[j]
        return T

    def interpolate_many(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Poses at many stamps at once: rotations (K, 3, 3) and translations (K, 3).

        The same slerp / linear interpolation as ``interpolate``, vectorised (for deskewing a
        scan point by point); ``None`` when any stamp is beyond what the buffer can answer.
        """
        if not self._size:
            return None
        q = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        stamps, quat, trans = self._ordered()
        tol = self.cfg.max_extrapolation_ns
        if q.size == 0:
            return np.zeros((0, 3, 3)), np.zeros((0, 3))
        if q.min() < stamps[0] - tol or q.max() > stamps[-1] + tol:
            return None
        if stamps.size == 1:
            R = np.repeat(_quat_to_matrix(quat[:1]), q.size, axis=0)
            return R, np.repeat(trans[:1], q.size, axis=0)
        j = np.clip(np.searchsorted(stamps, q, side="right"), 1, stamps.size - 1)
        t0, t1 = stamps[j - 1], stamps[j]
        a = np.clip((q - t0).astype(np.float64) / (t1 - t0).astype(np.float64), 0.0, 1.0)
        R = _quat_to_matrix(_slerp(quat[j - 1], quat[j], a))
        t = (1.0 - a)[:, None] * trans[j - 1] + a[:, None] * trans[j]
        return R, t


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation of (x, y, z, w) unit quaternions, (K, 4) or (4,) by (K,) ``a``.

    The shorter arc (the geodesic scipy's ``Slerp`` follows), in plain numpy: one pose query
    costs microseconds instead of the tens that building ``Rotation`` objects takes.
    """
    q0 = np.atleast_2d(q0)
    q1 = np.atleast_2d(q1)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    a = np.asarray(a, dtype=np.float64).reshape(-1)[:, None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[:, None]
    sin = np.sin(theta)
    near = sin[:, 0] < 1e-6
    with np.errstate(invalid="ignore", divide="ignore"):
        w0 = np.where(near[:, None], 1.0 - a, np.sin((1.0 - a) * theta) / sin)
        w1 = np.where(near[:, None], a, np.sin(a * theta) / sin)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices of (K, 4) (x, y, z, w) unit quaternions."""
    q = np.atleast_2d(q)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def deskew_points(
    xyz_sensor: np.ndarray,
    time_offset_s: np.ndarray | None,
    stamp_ns: int,
    poses: PoseBuffer,
    T_base_sensor: np.ndarray,
    step_s: float = 0.0025,
) -> np.ndarray | None:
    """Map-frame points of a raw scan, each moved with the pose at its own time.

    ``xyz_sensor`` (N, 3) in the sensor frame, ``time_offset_s`` (N,) after ``stamp_ns`` (or
    ``None``: all at the stamp); ``T_base_sensor`` the sensor's extrinsics (base_link <- sensor).
    Point times are binned to ``step_s`` so only a few poses are interpolated. ``None`` when the
    buffer cannot answer for the scan's time span.
    """
    pts = np.asarray(xyz_sensor, dtype=np.float64).reshape(-1, 3)
    Tb = np.asarray(T_base_sensor, dtype=np.float64)
    pb = pts @ Tb[:3, :3].T + Tb[:3, 3]
    if time_offset_s is None or pts.shape[0] == 0:
        T = poses.interpolate(stamp_ns)
        return None if T is None else pb @ T[:3, :3].T + T[:3, 3]
    k = np.round(np.asarray(time_offset_s, np.float64) / step_s).astype(np.int64)
    bins, inv = np.unique(k, return_inverse=True)
    got = poses.interpolate_many(stamp_ns + np.round(bins * step_s * 1e9).astype(np.int64))
    if got is None:
        return None
    R, t = got
    return np.einsum("nij,nj->ni", R[inv], pb) + t[inv]


def _pose(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_to_matrix(q)[0]
    T[:3, 3] = t
    return T


def overlay_depth(
    image: np.ndarray,
    proj: Projection,
    max_depth_m: float = 40.0,
    radius_px: int = 1,
) -> np.ndarray:
    """RGB uint8 copy of ``image`` with the valid projected points drawn coloured by depth.

    Near points are red, far points blue (a simple linear ramp through green), nearer points
    drawn last so they stay on top. For checking calibration by eye.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    out = img[..., :3].astype(np.uint8).copy()
    if not np.any(proj.valid):
        return out
    rows, cols = proj.pixels
    t = np.clip(proj.depth_m[proj.valid] / max_depth_m, 0.0, 1.0)
    colour = np.stack([255 * (1 - t), 255 * (1 - np.abs(2 * t - 1)), 255 * t], axis=1).astype(
        np.uint8
    )
    order = np.argsort(-t)
    h, w = out.shape[:2]
    for dr in range(-radius_px + 1, radius_px):
        for dc in range(-radius_px + 1, radius_px):
            r = np.clip(rows[order] + dr, 0, h - 1)
            c = np.clip(cols[order] + dc, 0, w - 1)
            out[r, c] = colour[order]
    return out
