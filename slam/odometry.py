"""LiDAR odometry: KISS-ICP driven frame by frame, with per-point deskew and injected guesses.

KISS-ICP's own ``KissICP.register_frame`` always deskews with, and predicts from, a constant
velocity model. Here its parts (preprocessor, voxel hash map, registration, adaptive threshold)
are driven directly, so that the caller (the IMU graph) can supply both the initial guess of the
scan pose and the motion across the scan used to deskew it. Without those it falls back to the
constant-velocity model of KISS-ICP, scaled by the real time between scans.

It also turns the geometry of the registered scan into an information matrix (a point-to-plane
Hessian), so that a registration along a featureless corridor says it knows little about motion
along the corridor; the IMU graph uses it as the noise model of its BetweenFactorPose3.

Conventions: poses are 4x4 homogeneous matrices (float64); a scan's pose is the pose at the
LATEST point time of the scan (KISS-ICP deskews every point to the end of the scan). Information
and covariance matrices are 6x6 in GTSAM's tangent order (rotation x y z, translation x y z) and
refer to a right (body-frame) perturbation of the scan pose.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.pybind import kiss_icp_pybind
from kiss_icp.voxelization import voxel_down_sample
from pydantic import Field
from scipy.spatial import cKDTree

from slam.planemap import PlaneMap, align_point_to_plane
from stack.config import Section

__all__ = [
    "LidarOdometry",
    "OdometryConfig",
    "RegistrationResult",
    "orthonormalize",
    "point_to_plane_information",
    "safe_point_times",
    "se3_exp",
    "se3_log",
    "se3_scale",
]

log = logging.getLogger(__name__)

# Per-point times spanning less than this are treated as "no times": KISS-ICP normalises times
# by their span and aborts the process (NaN in SO3::exp) when every time is equal.
MIN_TIME_SPAN_S = 1e-6


class OdometryConfig(Section):
    """KISS-ICP settings (the names of kiss-icp's own config, with units)."""

    max_range_m: float = Field(40.0, gt=0)
    min_range_m: float = Field(0.5, ge=0)
    voxel_size_m: float = Field(0.5, gt=0)
    max_points_per_voxel: int = Field(20, ge=1)
    deskew: bool = True
    max_num_iterations: int = Field(500, ge=1)
    convergence_criterion: float = Field(1e-4, gt=0)
    max_num_threads: int = Field(0, ge=0, description="0 = all cores")
    initial_threshold_m: float = Field(2.0, gt=0)
    min_motion_th_m: float = Field(0.1, ge=0)
    fixed_threshold_m: float | None = Field(None, gt=0)
    min_keypoints: int = Field(50, ge=3, description="fewer keypoints: registration refused")
    registration_sigma_m: float = Field(
        0.02,
        gt=0,
        description="point-to-plane residual sigma for the information matrix: the LiDAR's "
        "range noise (Mid-360: 2 cm). At 0.1 m the ICP factor claimed ~5 cm per registration "
        "where scan-to-map ICP is good to millimetres, and the IMU graph let height and roll "
        "drift (aggressive_turns: 2.2 cm RMS in z, LiDAR alone 1.0 cm)",
    )
    information_effective_points: float = Field(
        20.0, gt=0, description="independent points the Hessian is normalised to"
    )
    information_floor: float = Field(
        1.0, gt=0, description="added to the information diagonal (1/sigma^2 of a 1 m, 1 rad prior)"
    )
    normal_neighbours: int = Field(8, ge=4)
    predicted_point_to_point: bool = Field(
        False,
        description="run KISS-ICP's point-to-point step also when the guess is predicted (IMU); "
        "False: only the coarse and fine point-to-plane steps, from the prediction, unless they "
        "jump (predicted_point_to_point_gate_m). From an IMU guess the point-to-point step "
        "took 60 % of a frame's CPU (synthetic Mid-360 frames: 55 ms CPU with it, 22 ms "
        "without)",
    )
    predicted_point_to_point_gate_m: float = Field(
        0.1,
        gt=0,
        description="without predicted_point_to_point: when point-to-plane moves the estimate "
        "this far from the prediction, the point-to-point step runs after all (the sparse "
        "synthetic S-turns of the tests: 0.42 m of drift without it, 0.09 m with it)",
    )
    predicted_min_threshold_m: float = Field(
        0.25,
        gt=0,
        description="floor of the ICP threshold when the guess is predicted (IMU): KISS-ICP's "
        "adaptive threshold ignores corrections under min_motion_th_m, so with a good IMU "
        "guess it never leaves initial_threshold_m (6 m correspondences, slow and loose)",
    )
    registration: Literal["point_to_plane", "point_to_point", "both"] = Field(
        "both",
        description="point_to_point: KISS-ICP alone; point_to_plane: on the plane map, from "
        "the initial guess; both: KISS-ICP, then point-to-plane from its result",
    )
    plane_voxel_size_m: float = Field(0.5, gt=0, description="voxel of the plane map")
    plane_coarse_voxel_size_m: float = Field(
        2.0, ge=0, description="voxel of the coarse plane map run first (0: none); widens the basin"
    )
    plane_kernel_m: float = Field(0.1, gt=0, description="Cauchy kernel of point-to-plane")
    plane_max_distance_m: float = Field(0.5, gt=0, description="residual gate")
    plane_max_iterations: int = Field(15, ge=1)


@dataclass
class RegistrationResult:
    """One registered scan."""

    ok: bool
    pose: np.ndarray  # 4x4 pose of the scan end in the odometry frame
    deskewed: np.ndarray  # (N, 3) deskewed, range-filtered points in the body frame at scan end
    keypoints: np.ndarray  # (M, 3) points used for ICP, body frame
    information: np.ndarray  # 6x6, GTSAM order (rot, trans)
    correction: np.ndarray  # 4x4, inv(initial guess) @ pose
    threshold_m: float
    degeneracy: float  # min / max eigenvalue of the translational information, 0..1
    deskewed_with_times: bool
    reason: str = ""
    excluded: int = 0  # deskewed points left out as moving (``exclude_circles``)
    extra: dict = field(default_factory=dict)


def se3_log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm as a 6-vector (rotation, translation), GTSAM order."""
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(T, dtype=float))))


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of a 6-vector (rotation, translation)."""
    import gtsam

    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)).matrix())


def se3_scale(T: np.ndarray, s: float) -> np.ndarray:
    """The constant-twist motion ``exp(s * log(T))`` (s = 0.5: half of the motion)."""
    return se3_exp(s * se3_log(T))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """A float64 rigid transform whose rotation is orthonormal to machine precision.

    KISS-ICP (Sophus) aborts the process on a rotation that is not orthogonal to ~1e-10, which
    a float32 ground-truth pose or an accumulated product easily is not.
    """
    out = np.array(T, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(out)):
        return np.eye(4)
    U, _, Vt = np.linalg.svd(out[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _outside_circles(
    points: np.ndarray, circles: np.ndarray | None, z_band_m: tuple[float, float]
) -> np.ndarray | None:
    """Mask of ``points`` (N, 3) outside every vertical cylinder of ``circles`` (A, 3: x, y,
    radius) between the heights ``z_band_m``; None when there is no usable circle."""
    if circles is None:
        return None
    c = np.asarray(circles, dtype=np.float64).reshape(-1, 3)
    c = c[np.all(np.isfinite(c), axis=1) & (c[:, 2] > 0)]
    if not len(c) or not len(points):
        return None
    out = np.ones(len(points), bool)
    band = np.flatnonzero((points[:, 2] >= z_band_m[0]) & (points[:, 2] <= z_band_m[1]))
    xy = points[band, :2]
    for x, y, r in c:  # a few dozen walkers: one pass each over the band's xy
        out[band] &= (xy[:, 0] - x) ** 2 + (xy[:, 1] - y) ** 2 > r * r
    return out


def safe_point_times(times: np.ndarray | None, n_points: int) -> np.ndarray:
    """Per-point times that KISS-ICP can use, or an empty array when they are unusable.

    Unusable: missing, a different length than the points, non-finite, or all (nearly) equal.
    The last case would abort the whole process inside KISS-ICP.
    """
    if times is None:
        return np.zeros(0)
    t = np.asarray(times, dtype=np.float64).ravel()
    if t.size != n_points or t.size == 0 or not np.all(np.isfinite(t)):
        return np.zeros(0)
    if float(t.max() - t.min()) < MIN_TIME_SPAN_S:
        return np.zeros(0)
    return t


def point_to_plane_information(points: np.ndarray, cfg: OdometryConfig) -> tuple[np.ndarray, float]:
    """Information (6x6, GTSAM order) of a scan-to-map registration from the scan's geometry.

    Normals are fitted to each keypoint's neighbours; each planar point contributes the
    point-to-plane Jacobian ``[p x n, n]``. The Hessian is normalised to
    ``information_effective_points`` independent points at ``registration_sigma_m``, so its
    scale does not grow with the point count (neighbouring residuals are correlated), while its
    shape keeps the degenerate directions. Returns the information and the degeneracy ratio
    (min / max eigenvalue of its translational block).
    """
    floor = cfg.information_floor * np.eye(6)
    k = cfg.normal_neighbours
    if len(points) < max(k, 10):
        return floor, 0.0
    tree = cKDTree(points)
    _, idx = tree.query(points, k=k)
    nb = points[idx]  # (M, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred) / k
    evals, evecs = np.linalg.eigh(cov)
    normals = evecs[:, :, 0]
    planarity = (evals[:, 1] - evals[:, 0]) / np.maximum(evals[:, 2], 1e-12)
    good = planarity > 0.3
    if good.sum() < 10:
        return floor, 0.0
    p, n = points[good], normals[good]
    J = np.hstack([np.cross(p, n), n])  # (M, 6)
    H = J.T @ J / len(J)
    info = H * cfg.information_effective_points / cfg.registration_sigma_m**2 + floor
    ev = np.linalg.eigvalsh(H[3:, 3:])
    degeneracy = float(max(ev[0], 0.0) / max(ev[-1], 1e-12))
    return info, degeneracy


class LidarOdometry:
    """KISS-ICP registration with injectable initial guess and deskew motion."""

    def __init__(self, cfg: OdometryConfig | None = None, initial_pose: np.ndarray | None = None):
        self.cfg = cfg or OdometryConfig()
        c = self.cfg
        self._preprocessor = kiss_icp_pybind._Preprocessor(
            c.max_range_m, c.min_range_m, c.deskew, c.max_num_threads
        )
        self._registration = kiss_icp_pybind._Registration(
            max_num_iterations=c.max_num_iterations,
            convergence_criterion=c.convergence_criterion,
            max_num_threads=c.max_num_threads,
        )
        self.point_to_point_fallbacks = 0  # predicted registrations that needed it
        self._map = VoxelHashMap(c.voxel_size_m, c.max_range_m, c.max_points_per_voxel)
        self._planes = PlaneMap(c.plane_voxel_size_m, c.max_range_m)
        self._coarse = (
            PlaneMap(c.plane_coarse_voxel_size_m, c.max_range_m)
            if c.plane_coarse_voxel_size_m > 0
            else None
        )
        self._threshold = (
            None
            if c.fixed_threshold_m is not None
            else kiss_icp_pybind._AdaptiveThreshold(
                initial_threshold=c.initial_threshold_m,
                min_motion_th=c.min_motion_th_m,
                max_range=c.max_range_m,
            )
        )
        self._pred_sse = 0.0
        self._pred_n = 0
        self.reset(initial_pose)

    def _model_error(self, correction: np.ndarray) -> float:
        """KISS-ICP's model deviation: translation plus the rotation's arc at max range."""
        cos = np.clip((np.trace(correction[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        theta = float(np.arccos(cos))
        return 2.0 * self.cfg.max_range_m * np.sin(theta / 2.0) + float(
            np.linalg.norm(correction[:3, 3])
        )

    def predicted_threshold(self) -> float:
        """ICP threshold for a predicted guess: the RMS of past prediction corrections.

        Every correction counts (no minimum motion: an IMU prediction stays good when the robot
        starts to move), floored at ``predicted_min_threshold_m`` and capped at the initial
        threshold; before the first predicted registration it is the initial threshold.
        """
        c = self.cfg
        if self._pred_n == 0:
            return c.initial_threshold_m
        rms = float(np.sqrt(self._pred_sse / self._pred_n))
        return float(np.clip(rms, c.predicted_min_threshold_m, c.initial_threshold_m))

    def reset(self, pose: np.ndarray | None = None) -> None:
        """Forget the local map and the motion model; the next scan starts a new map at ``pose``."""
        self._map.clear()
        self._planes.clear()
        if self._coarse is not None:
            self._coarse.clear()
        self.last_pose = np.eye(4) if pose is None else orthonormalize(pose)
        self.last_delta = np.eye(4)
        self.last_dt_s = 0.0

    @property
    def has_map(self) -> bool:
        """True once a scan has been added to the local map."""
        return not self._planes.empty

    def local_map(self) -> np.ndarray:
        """The local map's points (odometry frame), for display only."""
        if self.cfg.registration == "point_to_plane":
            return self._planes.points()
        return self._map.point_cloud()

    def _information(self, H: np.ndarray, used: int) -> tuple[np.ndarray, float]:
        """The registration's normal equations, scaled like ``point_to_plane_information``."""
        c = self.cfg
        Hn = H / max(used, 1)
        info = Hn * c.information_effective_points / c.registration_sigma_m**2
        info = info + c.information_floor * np.eye(6)
        ev = np.linalg.eigvalsh(Hn[3:, 3:])
        return info, float(max(ev[0], 0.0) / max(ev[-1], 1e-12))

    def constant_velocity_delta(self, dt_s: float) -> np.ndarray:
        """Relative motion over ``dt_s`` under the constant-velocity model."""
        if self.last_dt_s <= 0.0 or dt_s <= 0.0:
            return np.eye(4)
        return se3_scale(self.last_delta, min(dt_s / self.last_dt_s, 5.0))

    def _point_to_point(self, source: np.ndarray, start: np.ndarray, sigma: float) -> np.ndarray:
        """KISS-ICP's point-to-point registration to its voxel map, from ``start``."""
        return np.asarray(
            self._registration._align_points_to_map(
                points=kiss_icp_pybind._Vector3dVector(source),
                voxel_map=self._map._internal_map,
                initial_guess=start,
                max_correspondance_distance=3.0 * sigma,
                kernel=sigma,
            )
        )

    def _point_to_plane(
        self, source: np.ndarray, start: np.ndarray, sigma: float
    ) -> tuple[np.ndarray, tuple[np.ndarray, int] | None]:
        """Coarse then fine point-to-plane refinement from ``start``; (pose, (H, used) or None)."""
        c = self.cfg
        pose = start
        if self._coarse is not None:
            pose_c, _, used_c = align_point_to_plane(
                source,
                self._coarse,
                pose,
                kernel_m=3.0 * c.plane_kernel_m,
                max_distance_m=max(1.0, 3.0 * sigma),
                max_iterations=c.plane_max_iterations,
            )
            if used_c >= c.min_keypoints:
                pose = pose_c
        pose_pl, H, used = align_point_to_plane(
            source,
            self._planes,
            pose,
            kernel_m=c.plane_kernel_m,
            max_distance_m=max(c.plane_max_distance_m, 3.0 * sigma),
            max_iterations=c.plane_max_iterations,
        )
        if used >= c.min_keypoints:
            return pose_pl, (H, used)
        return pose, None

    def register(
        self,
        points: np.ndarray,
        times_s: np.ndarray | None = None,
        dt_s: float = 0.1,
        initial_guess: np.ndarray | None = None,
        scan_motion: np.ndarray | None = None,
        predicted: bool = False,
        exclude_circles: np.ndarray | None = None,
        exclude_z_band_m: tuple[float, float] = (-np.inf, np.inf),
    ) -> RegistrationResult:
        """Deskew, register and add one scan (body-frame points) to the local map.

        ``dt_s`` is the time since the previous registered scan's end. ``initial_guess`` is the
        absolute pose of this scan's end in the odometry frame (default: constant velocity).
        ``scan_motion`` is the relative motion from the earliest to the latest point time
        (default: constant velocity scaled to the scan's time span). ``predicted``: the guess
        comes from a motion sensor (IMU), so the ICP threshold follows that prediction's own
        corrections (``predicted_threshold``) instead of KISS-ICP's constant-velocity model.
        ``exclude_circles``: (A, 3) rows x, y, radius in the body frame at the scan's end;
        the deskewed points inside any of these vertical cylinders, between the body-frame
        heights ``exclude_z_band_m``, are neither registered nor added to the map (moving
        things), but stay in ``deskewed``. Ignored when fewer than ``min_keypoints`` points
        of the scan would be left.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        times = np.zeros(0) if times_s is None else np.asarray(times_s, dtype=np.float64).ravel()
        if times.size == pts.shape[0] and times.size > 0:
            finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(times)
            times = times[finite]
        else:
            finite = np.all(np.isfinite(pts), axis=1)
            times = np.zeros(0)
        pts = np.ascontiguousarray(pts[finite])
        times = safe_point_times(times, pts.shape[0])
        dt_s = float(dt_s) if np.isfinite(dt_s) and dt_s > 0 else 0.0
        cv_delta = self.constant_velocity_delta(dt_s)
        guess = orthonormalize(
            self.last_pose @ cv_delta if initial_guess is None else initial_guess
        )
        if times.size:
            span = float(times.max() - times.min())
            if scan_motion is None:
                scan_motion = (
                    se3_scale(cv_delta, span / dt_s) if dt_s > 0 and self.has_map else np.eye(4)
                )
            motion = orthonormalize(scan_motion)
        else:
            motion = np.eye(4)
        frame = np.asarray(
            self._preprocessor._preprocess(kiss_icp_pybind._Vector3dVector(pts), times, motion)
        )
        frame = frame.reshape(-1, 3)
        keep = _outside_circles(frame, exclude_circles, exclude_z_band_m)
        excluded = 0 if keep is None else int(len(frame) - keep.sum())
        if excluded and len(frame) - excluded >= self.cfg.min_keypoints:
            static = frame[keep]
        else:
            static, excluded = frame, 0
        vs = self.cfg.voxel_size_m
        frame_ds = voxel_down_sample(static, vs * 0.5) if len(static) else static
        source = voxel_down_sample(frame_ds, vs * 1.5) if len(frame_ds) else frame_ds
        if self.cfg.fixed_threshold_m is not None:
            sigma = self.cfg.fixed_threshold_m
        elif predicted:
            sigma = self.predicted_threshold()
        else:
            sigma = float(self._threshold._compute_threshold())
        if len(source) < self.cfg.min_keypoints:
            return RegistrationResult(
                ok=False,
                pose=guess,
                deskewed=frame,
                keypoints=source,
                information=self.cfg.information_floor * np.eye(6),
                correction=np.eye(4),
                threshold_m=sigma,
                degeneracy=0.0,
                deskewed_with_times=bool(times.size),
                reason=f"too few keypoints ({len(source)})",
            )
        mode = self.cfg.registration
        plane_info = None
        new_pose = guess
        if self.has_map:
            run_p2p = mode != "point_to_plane" and not (
                predicted and mode == "both" and not self.cfg.predicted_point_to_point
            )
            if run_p2p:
                new_pose = self._point_to_point(source, guess, sigma)
            if mode != "point_to_point":
                new_pose, plane_info = self._point_to_plane(source, new_pose, sigma)
                jump = float(np.linalg.norm((np.linalg.inv(guess) @ new_pose)[:3, 3]))
                if (
                    mode == "both"
                    and not run_p2p
                    and jump > self.cfg.predicted_point_to_point_gate_m
                ):
                    # the planes pulled far from the prediction (a young or sparse map): the
                    # point-to-point step decides, as it does without a prediction
                    self.point_to_point_fallbacks += 1
                    new_pose = self._point_to_point(source, guess, sigma)
                    new_pose, plane_info = self._point_to_plane(source, new_pose, sigma)
        new_pose = orthonormalize(new_pose)
        correction = np.linalg.inv(guess) @ new_pose
        if self._threshold is not None and self.has_map:
            if predicted:
                self._pred_sse += self._model_error(correction) ** 2
                self._pred_n += 1
            else:
                self._threshold._update_model_deviation(model_deviation=correction)
        if mode != "point_to_plane":
            self._map.update(frame_ds, new_pose)
        in_map = frame_ds @ new_pose[:3, :3].T + new_pose[:3, 3]
        self._planes.add(in_map, new_pose[:3, 3])
        if self._coarse is not None:
            self._coarse.add(in_map, new_pose[:3, 3])
        if dt_s > 0:
            self.last_delta = np.linalg.inv(self.last_pose) @ new_pose
            self.last_dt_s = dt_s
        self.last_pose = new_pose
        if plane_info is not None:
            info, degeneracy = self._information(*plane_info)
        else:
            info, degeneracy = point_to_plane_information(source, self.cfg)
        return RegistrationResult(
            ok=True,
            pose=new_pose,
            deskewed=frame,
            keypoints=source,
            information=info,
            correction=correction,
            threshold_m=sigma,
            degeneracy=degeneracy,
            deskewed_with_times=bool(times.size),
            excluded=excluded,
        )
