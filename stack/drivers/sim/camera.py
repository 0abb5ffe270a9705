"""The RGB camera, with ground-truth semantic, instance and depth images.

Rendering is MuJoCo's offscreen renderer (headless: ``MUJOCO_GL=egl`` on a GPU, ``osmesa`` on a
CPU-only machine; ``stack.drivers.sim`` defaults it to osmesa when unset). The camera sits on
the robot at the camera_link extrinsics of ``config/robot.yaml``; images are in camera_optical
(z forward, x right, y down). Semantic and instance images come from MuJoCo's segmentation
render through the world's per-geom side table; sky pixels get class ``sky``, depth ``+inf``
(REP-118). The depth sensor (``CameraConfig.depth``) is the same depth render with a stereo
camera's range limits and noise: NaN where it has no depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from stack.drivers.sim.classes import SKY_ID
from stack.drivers.sim.config import CameraConfig, DepthConfig

__all__ = ["Camera", "CameraFrame", "CameraInfo", "camera_info", "stereo_depth"]


@dataclass(frozen=True)
class CameraInfo:
    """Pinhole intrinsics (ROS convention: pixel (0, 0) is the centre of the top-left pixel)."""

    width: int
    height: int
    K: tuple[float, ...]  # row-major 3x3
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    distortion_model: str = "plumb_bob"
    frame_id: str = "camera_optical"

    def as_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "K": list(self.K),
            "frame_id": self.frame_id,
        }


@dataclass
class CameraFrame:
    """One camera frame; ground-truth images are None when disabled."""

    stamp_ns: int
    rgb: np.ndarray  # uint8 (H, W, 3)
    semantic: np.ndarray | None = None  # uint8 (H, W) class id
    instance: np.ndarray | None = None  # uint16 (H, W) instance id, 0 none
    depth_m: np.ndarray | None = None  # float32 (H, W), +inf where nothing was hit
    # float32 (H, W): the depth sensor's image (noisy, NaN where it has none), None when off
    depth_sensor_m: np.ndarray | None = None
    frame_id: str = "camera_optical"


def stereo_depth(depth_m: np.ndarray, cfg: DepthConfig, rng: np.random.Generator) -> np.ndarray:
    """The depth sensor's image (float32, NaN: none) from a true depth image (m, inf: sky):
    Gaussian error of standard deviation ``noise_std_at_1m_m`` * z^2, then the range limits
    (judged on the true depth, as a stereo matcher's disparity search range is)."""
    z = np.asarray(depth_m, np.float32)
    out = z.copy()
    ok = np.isfinite(z)
    if cfg.noise_std_at_1m_m > 0:
        noise = rng.standard_normal(z.shape, dtype=np.float32)
        out[ok] += noise[ok] * np.float32(cfg.noise_std_at_1m_m) * z[ok] * z[ok]
    with np.errstate(invalid="ignore"):
        out[~ok | (z < cfg.min_range_m) | (z > cfg.max_range_m)] = np.nan
    return out


def camera_info(cfg: CameraConfig) -> CameraInfo:
    """Intrinsics from the vertical field of view (square pixels, centred principal point)."""
    f = cfg.height_px / 2 / math.tan(math.radians(cfg.fov_y_deg) / 2)
    cx, cy = cfg.width_px / 2 - 0.5, cfg.height_px / 2 - 0.5
    return CameraInfo(cfg.width_px, cfg.height_px, (f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0))


class Camera:
    """Renders RGB and ground truth from the robot's ``rgb`` camera."""

    def __init__(
        self,
        cfg: CameraConfig,
        model: mujoco.MjModel,
        geom_class: np.ndarray,
        geom_instance: np.ndarray,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.cfg = cfg
        self.rng = rng or np.random.default_rng(0)
        self.info = camera_info(cfg)
        self.renderer = mujoco.Renderer(model, cfg.height_px, cfg.width_px)
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "rgb")
        # lookup with one extra slot for "no geom" (index -1 -> last)
        self._cls = np.append(geom_class.astype(np.uint8), np.uint8(SKY_ID))
        self._inst = np.append(geom_instance.astype(np.uint16), np.uint16(0))
        self.ngeom = model.ngeom

    def render(self, data: mujoco.MjData, stamp_ns: int) -> CameraFrame:
        """Render the current state (kinematics must be up to date)."""
        r = self.renderer
        r.update_scene(data, camera=self.cam_id)
        rgb = r.render().copy()
        frame = CameraFrame(stamp_ns, rgb)
        is_geom = None
        if self.cfg.ground_truth:
            r.enable_segmentation_rendering()
            seg = r.render()
            r.disable_segmentation_rendering()
            ids = seg[..., 0]
            is_geom = (
                (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0) & (ids < self.ngeom)
            )
            lut = np.where(is_geom, ids, -1)
            frame.semantic = self._cls[lut]
            frame.instance = self._inst[lut]
        if not (self.cfg.ground_truth or self.cfg.depth.enabled):
            return frame
        r.enable_depth_rendering()
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        if is_geom is not None:
            depth[~is_geom] = np.inf
            frame.depth_m = depth
        if self.cfg.depth.enabled:
            frame.depth_sensor_m = stereo_depth(depth, self.cfg.depth, self.rng)
        return frame

    def close(self) -> None:
        self.renderer.close()
