"""Slam's state across a restart: a small file, so a restarted slam goes on in the same map frame.

A slam that dies (``kill -9``, a crash) is restarted by the supervisor. Started fresh, the new
process would begin a new map frame at identity, and everything expressed in the old one (the
planner's goal, the mapper's grid, the object map) would be wrong by however far the robot had
driven. So the slam node writes its latest state (the map <- base_link pose and its stamp, the
world-frame velocity, the IMU biases and the sensor extrinsics) into its run folder a few times
per second, atomically (write a temporary file, then rename: a kill mid-write leaves the previous
file), and on start resumes from it when it is recent (``max_age_s`` of wall time); otherwise it
starts fresh and logs why.

Resuming means: the pipeline starts from the saved pose instead of waiting for a gravity-aligned
identity start (the saved pose carries roll and pitch), with the saved biases, and the saved
extrinsics (they came from the same ``/tf_static``) are used at once instead of waiting up to a
second for its next sample. The saved velocity is kept only when the file is very recent
(``velocity_max_age_s``); older, it is unknown (the planner brakes the moment slam's publisher
token goes, but not to a stop at once) and the IMU graph starts with zero and a wide prior.

Re-localisation. The saved pose is out of date by the time the new process sees its first scan:
saved up to ``save_period_s`` before the kill, plus the restart, while the robot drives on (about
0.5 m at 1 m/s). Taken on trust, that offset went into the new local map and stayed in every
later pose (the faults bench: 0.2-0.44 m off the ground truth, the goal missed). So the node also
saves the map (``slam_map.npz``: the newest keyframes near the robot and the latest scan, map
frame poses, body-frame clouds, every ``save_map_period_s``), and a resumed pipeline holds its
first scans back (status ``relocalising``, no ``/odom``) until one registers against that map:
a search over poses from the saved one along its heading, as far as the robot can have driven
in the time since the save (``relocalise_max_speed_mps``), and over yaw, each aligned
point-to-plane on coarse planes of the saved clouds, the best few on fine ones, then the best
point-to-point on the saved points, scored by the scan points near saved points above the
ground (walls, poles: the ground matches anywhere). That scan then starts the pipeline's local
map at the pose found, as a fresh start would, and the IMU graph starts there; the saved
keyframes go back into the global map, so ``/slam/map`` and the pose go on in the same frame.
After ``relocalise_max_scans`` scans without a match it goes on from the best candidate of the
latest scan, degraded (counted ``relocalisation_failed``), rather than hold ``/odom`` forever.
Without a saved map (an older run, or ``save_map_keyframes: 0``) it resumes on trust, as
before, and says so.

Pure apart from the ``save_*`` / ``load_*`` functions (the files) and no clock: callers pass the
wall time in.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from kiss_icp.voxelization import voxel_down_sample
from pydantic import Field
from scipy.spatial import cKDTree

from slam.odometry import LidarOdometry, OdometryConfig
from slam.planemap import PlaneMap, align_point_to_plane
from stack.config import Section

__all__ = [
    "MAP_FILE_NAME",
    "RelocResult",
    "Relocaliser",
    "ResumeConfig",
    "SavedMap",
    "SlamState",
    "apply_state",
    "load_keyframes",
    "load_state",
    "map_snapshot",
    "save_keyframes",
    "save_state",
    "snapshot",
]

log = logging.getLogger(__name__)
VERSION = 1
FILE_NAME = "slam_state.json"
MAP_FILE_NAME = "slam_map.npz"


class ResumeConfig(Section):
    """How often slam saves its state and how recent a saved state must be to resume it."""

    enabled: bool = True
    save_period_s: float = Field(0.2, gt=0, description="wall s between saves (at most)")
    max_age_s: float = Field(10.0, ge=0, description="resume only a state saved this recently")
    velocity_max_age_s: float = Field(
        0.3, ge=0, description="older than this, the resumed velocity is zero"
    )
    save_map_keyframes: int = Field(
        20, ge=0, description="newest keyframes saved for re-localisation (0: no map, no search)"
    )
    save_map_radius_m: float = Field(30.0, gt=0, description="only keyframes this near the robot")
    save_map_period_s: float = Field(0.5, gt=0, description="wall s between map saves (at most)")
    save_map_voxel_m: float = Field(0.2, gt=0, description="voxel of the saved latest scan")
    relocalise: bool = Field(True, description="register the first scans against the saved map")
    relocalise_max_speed_mps: float = Field(
        2.0, gt=0, description="the search reaches as far as this speed drives in the gap"
    )
    relocalise_max_search_m: float = Field(3.0, gt=0, description="and never farther")
    relocalise_back_m: float = Field(0.25, ge=0, description="also this far behind the save")
    relocalise_step_m: float = Field(0.25, gt=0, description="spacing of the start poses")
    relocalise_yaw_rad: float = Field(
        0.15, ge=0, description="start poses also turned this much either way (0: heading only)"
    )
    relocalise_refine_starts: int = Field(
        3, ge=1, description="the best starts after the coarse step that get the fine one"
    )
    relocalise_refine_m: float = Field(
        0.2, gt=0, description="threshold of the last, point-to-point step on the saved points"
    )
    relocalise_planar: bool = Field(
        False,
        description="keep the saved z, roll and pitch, take x, y, yaw from the match. Off: on "
        "the simulator the body pitches on its casters as it brakes, the saved pitch (5 deg) "
        "was wrong for the stopped robot, and the resumed pose swung 0.58 m off",
    )
    relocalise_inlier_m: float = Field(0.2, gt=0, description="a point this near a saved point")
    relocalise_min_inlier_fraction: float = Field(
        0.4, gt=0, le=1, description="of the scan's keypoints, to accept the match"
    )
    relocalise_min_wall_points: int = Field(
        30, ge=0, description="inliers above the ground needed (the ground fixes no x, y)"
    )
    relocalise_max_scans: int = Field(
        20, ge=1, description="scans without a match before going on from the best, degraded"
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
    """The pipeline's state now (caller holds its lock), or None before it has a pose.

    None too while a resumed pipeline is still re-localising: its pose is the old saved one,
    and saving it again would make it look recent to the next restart.
    """
    if not pipeline._started or pipeline.relocalising:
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


@dataclass
class SavedMap:
    """Keyframes of the map near the robot: map-frame poses and body-frame clouds."""

    poses: list[np.ndarray]
    clouds: list[np.ndarray]
    saved_wall_s: float
    n_keyframes: int  # the first n are keyframes of the global map; the rest, latest scans

    def points(self) -> np.ndarray:
        """Every cloud in the map frame, (N, 3)."""
        if not self.clouds:
            return np.zeros((0, 3))
        return np.concatenate(
            [c @ T[:3, :3].T + T[:3, 3] for T, c in zip(self.poses, self.clouds, strict=True)]
        )


def map_snapshot(pipeline: Any, now_wall_s: float, cfg: ResumeConfig) -> SavedMap | None:
    """The keyframes to save (caller holds the pipeline's lock), or None when there are none.

    The newest ``save_map_keyframes`` within ``save_map_radius_m`` of the pose, plus the latest
    registered scan (the keyframes can be half a metre behind; the robot is where that scan
    is). Only references are taken here: the caller voxelises and writes outside the lock.
    """
    if cfg.save_map_keyframes <= 0 or not pipeline._started or pipeline.relocalising:
        return None
    poses, clouds = pipeline.map.recent(
        pipeline.pose, cfg.save_map_keyframes, cfg.save_map_radius_m
    )
    n = len(poses)
    last = pipeline.last_scan
    if last is not None:
        poses, clouds = [*poses, last[0]], [*clouds, last[1]]
    if not poses:
        return None
    return SavedMap(list(poses), list(clouds), float(now_wall_s), n)


def save_keyframes(path: Path, saved: SavedMap, voxel_m: float) -> None:
    """Write ``saved`` to ``path`` atomically (npz: poses, float32 points, counts per keyframe)."""
    clouds = [
        voxel_down_sample(np.ascontiguousarray(c, dtype=np.float64), voxel_m)
        if len(c)
        else np.zeros((0, 3))
        for c in saved.clouds
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("wb") as f:
        np.savez(
            f,
            version=np.int64(VERSION),
            n_keyframes=np.int64(saved.n_keyframes),
            saved_wall_s=np.float64(saved.saved_wall_s),
            poses=np.stack(saved.poses).astype(np.float64),
            counts=np.array([len(c) for c in clouds], dtype=np.int64),
            points=np.concatenate(clouds).astype(np.float32),
        )
    os.replace(tmp, path)


def load_keyframes(path: Path) -> tuple[SavedMap | None, str]:
    """The map saved at ``path`` and "", else None and why not."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != VERSION:
                raise ValueError(f"version {int(z['version'])}")
            poses = np.asarray(z["poses"], dtype=np.float64)
            counts = np.asarray(z["counts"], dtype=np.int64)
            pts = np.asarray(z["points"], dtype=np.float64)
            saved = float(z["saved_wall_s"])
            n_kf = int(z["n_keyframes"])
    except FileNotFoundError:
        return None, f"no saved map at {path}"
    except (OSError, ValueError, KeyError) as exc:
        return None, f"{path}: unreadable ({exc})"
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(counts) != len(poses):
        return None, f"{path}: invalid (shapes {poses.shape}, {counts.shape})"
    if counts.min(initial=0) < 0 or counts.sum() != len(pts) or pts.ndim != 2:
        return None, f"{path}: invalid (point counts)"
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(pts))):
        return None, f"{path}: invalid (non-finite values)"
    try:
        poses_l = [_matrix4(T, "keyframe pose") for T in poses]
    except ValueError as exc:
        return None, f"{path}: invalid ({exc})"
    clouds = np.split(pts, np.cumsum(counts)[:-1]) if len(counts) else []
    return SavedMap(poses_l, list(clouds), saved, min(max(n_kf, 0), len(poses_l))), ""


@dataclass
class RelocResult:
    """One re-localisation attempt."""

    accepted: bool
    pose: np.ndarray  # 4x4 map <- base_link of the scan end (the best candidate)
    inlier_fraction: float
    wall_points: int
    candidates: int
    offset_m: float  # how far the found pose is from the saved one
    details: dict = field(default_factory=dict)


class Relocaliser:
    """Finds a resumed slam's pose again on the map the previous process saved.

    Built from the saved keyframes (map frame) and the saved pose, speed and stamp; ``search``
    takes the keypoints of a scan (body frame) and its end time on the sensor clock.
    """

    def __init__(
        self,
        saved: SavedMap,
        state: SlamState,
        cfg: ResumeConfig,
        odometry: OdometryConfig | None = None,
    ) -> None:
        oc = odometry or OdometryConfig()
        plane_voxel_m = oc.plane_voxel_size_m
        coarse_voxel_m = oc.plane_coarse_voxel_size_m or 4.0 * oc.plane_voxel_size_m
        kernel_m, max_range_m = oc.plane_kernel_m, oc.max_range_m
        self.cfg = cfg
        self.pose = state.pose_matrix()
        self.stamp_s = state.stamp_ns / 1e9
        v = np.asarray(state.velocity_mps, float)
        self.speed_mps = float(np.linalg.norm(v[:2]))
        self.kernel_m = kernel_m
        pts = saved.points()
        self.map_points = pts
        self._tree = cKDTree(pts) if len(pts) else None
        self.fine = PlaneMap(plane_voxel_m, max_range_m, min_points=3)
        self.coarse = PlaneMap(coarse_voxel_m, max_range_m, min_points=3)
        self.fine.add(pts, self.pose[:3, 3])
        self.coarse.add(pts, self.pose[:3, 3])
        # KISS-ICP's point map of the saved clouds, for the last, tight step (the saved planes
        # are sparse: one point per 0.2 m voxel, a few clouds). Only the search uses the saved
        # map: the pipeline's own local map starts with the scan that re-localised, as a fresh
        # start does (seeded with the sparse clouds, its first lidar-only registrations, with
        # KISS-ICP's initial 2 m threshold, slid 10-15 cm on the simulator)
        self._points = LidarOdometry(oc)
        self._points.seed_map(pts, self.pose[:3, 3])
        self.scans = 0  # attempts so far

    def candidates(self, gap_s: float) -> list[np.ndarray]:
        """Start poses: the saved pose moved along its heading and turned, nearest first."""
        c = self.cfg
        step = c.relocalise_step_m
        reach = min(c.relocalise_max_speed_mps * max(gap_s, 0.0), c.relocalise_max_search_m)
        fwd = [float(d) for d in np.arange(0.0, reach + 1e-9, step)]
        if reach - fwd[-1] > 1e-6:
            fwd.append(reach)
        fwd += [-float(d) for d in np.arange(step, c.relocalise_back_m + 1e-9, step)]
        y = c.relocalise_yaw_rad
        yaws = [0.0, y, -y] if y > 0 else [0.0]
        out = []
        for d in sorted(fwd, key=lambda x: (abs(x), x)):
            for a in yaws:
                D = np.eye(4)
                D[0, 3] = d
                cy, sy = np.cos(a), np.sin(a)
                D[:2, :2] = [[cy, -sy], [sy, cy]]
                out.append(self.pose @ D)
        return out

    def planar(self, T: np.ndarray) -> np.ndarray:
        """``T`` moved onto the saved pose's plane: its x, y and yaw, the saved z, roll, pitch.

        For a robot whose body does not pitch: the old IMU graph estimated roll and pitch over
        the whole run, a match on a few saved clouds is good to about a degree in them.
        """
        D = np.linalg.inv(self.pose) @ T
        yaw = math.atan2(D[1, 0] - D[0, 1], D[0, 0] + D[1, 1])
        P = np.eye(4)
        P[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        P[:2, 3] = D[:2, 3]
        return self.pose @ P

    def score(self, source: np.ndarray, T: np.ndarray) -> tuple[int, int]:
        """(inliers, inliers above the ground) of body ``source`` at pose ``T``.

        An inlier lies within ``relocalise_inlier_m`` of a saved map point (a nearest-neighbour
        test: it does not need the saved planes to be dense). The ground matches at any x, y,
        so the points above it (walls, poles, kerbs: 0.3 m over the scan's lowest points)
        decide between candidates and must be there to accept one.
        """
        if not len(source) or self._tree is None:
            return 0, 0
        p = source @ T[:3, :3].T + T[:3, 3]
        d, _ = self._tree.query(p, distance_upper_bound=self.cfg.relocalise_inlier_m)
        good = np.isfinite(d)
        above = source[:, 2] > np.percentile(source[:, 2], 5) + 0.3
        return int(good.sum()), int((good & above).sum())

    def search(self, source: np.ndarray, t_s: float) -> RelocResult:
        """Align ``source`` (body keypoints of the scan ending at ``t_s``) from every candidate."""
        self.scans += 1
        c = self.cfg
        gap = t_s - self.stamp_s
        if not (math.isfinite(gap) and 0.0 <= gap <= 60.0):
            gap = c.relocalise_max_search_m / c.relocalise_max_speed_mps  # clock reset: widest
        starts = self.candidates(gap)
        n = max(len(source), 1)
        # every start aligned on the coarse planes (the wide basin), scored; the fine planes
        # only for the best few (on a loaded 2-core machine the full search of 18 starts took
        # 0.4 s with both steps each)
        coarse = []
        for T0 in starts:
            T, _, used_c = align_point_to_plane(
                source,
                self.coarse,
                T0,
                kernel_m=3.0 * self.kernel_m,
                max_distance_m=1.0,
                max_iterations=10,
            )
            T = T if used_c >= 6 else T0
            sc = self.score(source, T)
            coarse.append(((sc[1], sc[0]), T))
        coarse.sort(key=lambda x: x[0], reverse=True)
        best: tuple[tuple[int, int], np.ndarray] | None = None
        for _, Tc in coarse[: c.relocalise_refine_starts]:
            T, _, _ = align_point_to_plane(
                source, self.fine, Tc, kernel_m=self.kernel_m, max_distance_m=0.5
            )
            wall, inl = self.score(source, T)[::-1]
            if best is None or (wall, inl) > best[0]:
                best = ((wall, inl), T)
        assert best is not None
        T = self._points.refine(source, best[1], c.relocalise_refine_m)
        # judged on the full match: the body pitches on the casters as the robot brakes, so
        # the saved pitch (5 deg on the simulator) misfits a scan of the stopped robot, and
        # judging the planar pose rejected 20 good matches in a row
        inl, wall = self.score(source, T)
        if c.relocalise_planar:
            T = self.planar(T)
        frac = inl / n
        res = RelocResult(
            accepted=frac >= c.relocalise_min_inlier_fraction
            and wall >= c.relocalise_min_wall_points,
            pose=T,
            inlier_fraction=float(frac),
            wall_points=wall,
            candidates=len(starts),
            offset_m=float(np.linalg.norm(T[:3, 3] - self.pose[:3, 3])),
            details={"gap_s": float(gap), "keypoints": len(source)},
        )
        return res


def apply_state(
    pipeline: Any,
    state: SlamState,
    now_wall_s: float,
    cfg: ResumeConfig,
    saved_map: SavedMap | None = None,
) -> None:
    """Start ``pipeline`` (a fresh ``SlamPipeline``) from the saved state instead of identity.

    With ``saved_map`` (and ``cfg.relocalise``) the saved keyframes go back into the global map
    and the odometry's local map, and the next scans are held back until one re-localises
    against them (``Relocaliser``); that scan becomes the first keyframe at the pose found.
    Without it, the next scan registers at once at the saved pose, taken on trust (the old
    behaviour: off by how far the robot moved since the save). Either way the IMU graph starts
    at that scan with the saved biases, the saved velocity when the state is younger than
    ``velocity_max_age_s`` (else zero, with a wide prior). Extrinsics, when saved, are set in
    the pipeline (the node uses them too, instead of waiting for ``/tf_static``).
    """
    pose = state.pose_matrix()
    age = now_wall_s - state.saved_wall_s
    fresh = age <= cfg.velocity_max_age_s
    vel = np.array(state.velocity_mps) if fresh else np.zeros(3)
    if state.T_base_lidar is not None:
        pipeline.set_extrinsics(
            np.array(state.T_base_lidar),
            None if state.T_base_imu is None else np.array(state.T_base_imu),
        )
    pipeline.pose = pose.copy()
    pipeline.pose_t_s = state.stamp_ns / 1e9
    pipeline.velocity = vel
    pipeline._gyro_bias = np.array(state.gyro_bias_radps)
    pipeline._accel_bias = np.array(state.accel_bias_mps2)
    pipeline._velocity_unknown = not fresh
    pipeline.odometry.reset(pose)
    pipeline._last_icp_pose = pose.copy()
    pipeline._init_window = []
    pipeline._started = True
    if saved_map is not None and saved_map.poses and cfg.relocalise:
        k = saved_map.n_keyframes  # the latest scans are for the search, not the global map
        pipeline.map.restore(saved_map.poses[:k], saved_map.clouds[:k])
        pipeline.start_relocalisation(Relocaliser(saved_map, state, cfg, pipeline.cfg.odometry))
