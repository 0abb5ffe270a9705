"""The mapper process: 2.5D traversability, fused objects and tracked pedestrians.

Consumes ``/odom`` (a pose buffer for time alignment), ``/slam/cloud_registered`` (map-frame
points), ``/perception/free_space`` (mono8 0..255 or 32FC1 probability image, camera_optical
frame, stamped with its camera frame), ``/perception/objects`` (per detection: label, score,
bbox, mono8 mask cropped to the bbox, embedding), ``/camera/camera_info`` and ``/tf_static``
(base_link -> camera_optical, base_link -> lidar), and ``/camera/depth/image_raw`` when there is
one (the camera's registered depth, 32FC1 m or 16UC1 mm: the ground near the robot that the
LiDAR's lowest beam passes over, points of the grid like LiDAR returns). Produces, at
``rate_hz`` (10 Hz),
``/map/traversability`` (GridMap with every layer), ``/map/costmap`` (OccupancyGrid),
``/map/objects`` and ``/map/agents`` (velocities and a 3 s constant-velocity prediction).

``--ground-truth`` runs the mapper before SLAM and perception exist: ``/sim/ground_truth/odom``
replaces ``/odom``, ``/sim/ground_truth/semantic`` (class ids, mono8) replaces the free-space
image (free = ``FREE_SPACE_IDS``, curb = ``CURB_ID``), and the raw ``/lidar/points`` (lidar
frame, per-point times) are deskewed with the ground-truth poses in place of the registered
cloud.

Why it is shaped this way: ``MapperPipeline`` holds the whole per-scan logic on arrays (pose
alignment, projection, agents, grid, objects) with no bus and no clock, so the in-process
ground-truth evaluation (``planning.mapper_eval``) runs exactly what this process runs. The node
turns messages into arrays, integrates each scan as it arrives, and computes and publishes the
layers on its own timer. Without free space for ``camera_timeout_s`` it maps from geometry
only; with stale odometry it freezes the map (nothing is integrated) and keeps publishing the
frozen map; both are flagged in ``/diagnostics``. Malformed messages are rejected (counted by
the Node base) and skipped.
"""

from __future__ import annotations

import argparse
import collections
import functools
import logging
import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import Field, PositiveInt
from scipy import ndimage
from scipy.spatial.transform import Rotation

from planning.agents import (
    Agent,
    AgentTracker,
    AgentTrackerConfig,
    cluster_points,
    free_ground_mask,
    moving_point_mask,
    near_tracks,
    person_shaped_mask,
    track_capture_mask,
    wall_piece,
)
from planning.messages import agents_to_msg, grid_to_msg, objects_to_msg
from planning.objects import (
    Detection2D,
    ObjectFusionConfig,
    ObjectInstance,
    ObjectMap,
    label_embedding,
    lift_detections,
    objects_in_view,
)
from planning.projection import (
    CameraModel,
    PoseBuffer,
    PoseBufferConfig,
    Projection,
    ProjectionConfig,
    behind_moving,
    deskew_points,
    invert_se3,
    label_ground,
    label_points,
)
from planning.traversability import (
    GridLayers,
    TraversabilityConfig,
    TraversabilityMapper,
    UpdateResult,
)
from stack import msgs
from stack.bus import BusConfig
from stack.config import Section
from stack.node import OK, WARN, Node, exit_process, node_main

__all__ = [
    "MapperConfig",
    "MapperNode",
    "MapperNodeConfig",
    "MapperPipeline",
    "ScanReport",
    "detections_from_msg",
    "free_space_from_semantic",
    "main",
    "pose_matrix",
]

log = logging.getLogger(__name__)


class MapperConfig(Section):
    """The per-scan pipeline: how old camera data may be, and the cores' sections."""

    semantic_max_age_s: float = Field(0.3, gt=0)  # free space older than this is not projected
    # Free space is what the ground is: a return higher above the robot's ground than
    # ``free_label_max_height_m`` plus ``free_label_rise_per_m`` for each metre out (a 10 %
    # grade) stands on something, and takes no "free" from the camera (a "not free" it keeps).
    # The student calls a wall it faces from 0.9 m free; that evidence outweighed the wall's
    # own geometry (``TraversabilityConfig.geometry_obstacle_logodds``): in corridor_crowd a
    # turn on the spot made 1.2 m of the 3 m wall beside the robot passable, the global path
    # left the corridor through the gap, and the robot drove its nose into the wall and stood
    # there until the scenario ended. None: every return takes its label.
    free_label_max_height_m: float | None = Field(0.25, gt=0)
    free_label_rise_per_m: float = Field(0.1, ge=0)
    # A confirmed track that has moved this far from where it was first seen is a moving agent:
    # the static statistics of the cells along its path (integrated before it was tracked, or
    # in scans where it was missed) are forgotten within its radius plus the margin. None: off.
    clear_track_motion_m: float | None = Field(1.0, gt=0)
    clear_track_margin_m: float = Field(0.1, ge=0)
    # A walker the tracker lost and found again is one path: a new track that starts within
    # reach (``bridge_track_speed_mps`` x the gap, plus both radii) of where a track was lost
    # at most ``bridge_track_gap_s`` before takes that track's path over, with the straight
    # line between the two as cells it went through. On demo_red_door a walker turned back at
    # the door, was lost for 2.5 s while passing 0.5 m beside the robot, and was found again
    # 3 m on: the cells it stood in meanwhile stayed obstacles inside the curb margin, and the
    # robot stood beside them until its recoveries ran out. The found track's positions are
    # cleared at once, before it is confirmed itself. None: off.
    bridge_track_gap_s: float | None = Field(3.0, gt=0)
    bridge_track_speed_mps: float = Field(2.0, gt=0)
    detection_max_age_s: float = Field(0.3, gt=0)
    deskew_step_s: float = Field(0.0025, gt=0)
    # The LiDAR's position in base_link (the ray-clearing origin, see
    # TraversabilityConfig.ray_clear_range_m) until /tf_static gives base_link -> lidar.
    lidar_xyz_in_base_m: tuple[float, float, float] = (0.12, 0.0, 0.48)
    track_agents: bool = True
    # The robot stands on the cells under its footprint (a rectangle this long and wide,
    # centred on base_link, as the safety layer's): after each scan their geometry is the
    # ground round them (``TraversabilityMapper.clear_static``), as costmaps clear their
    # footprint. A walker's legs mapped beside the robot before the tracker had him, where
    # neither the LiDAR (its beams pass above them there) nor the camera (facing elsewhere)
    # sees again, otherwise stayed under the robot as an "obstacle inside the footprint" that
    # held campus_crowd's robot for its goal's whole time. None: off.
    footprint_clear_length_m: float | None = Field(0.7, gt=0)
    footprint_clear_width_m: float = Field(0.55, gt=0)
    # The camera's view of the ground the LiDAR cannot see: cells within this distance of the
    # robot that hold no return take the free space (and curb) of the ground-plane point at
    # their centre (``planning.projection.label_ground``), so the planner's blind-zone fill
    # meets the curb or lawn the camera saw there instead of assuming ground. None: off, the
    # default, for the shipped student: 15 s of demo_red_door at 320x240, of the cells only
    # this view labelled, sidewalk / grass made untraversable: student 480 of 570 / 342 of
    # 342, ground-truth semantics 0 of 570 / 338 of 342. In a full navigation run with it on
    # (student) the robot drove over curbs it had called free (5 curb violations, against 0
    # without). Turn it on with a free-space source that is right near the robot.
    ground_view_range_m: float | None = Field(None, gt=0)
    # The camera's registered depth (``/camera/depth/image_raw``): the ground the LiDAR cannot
    # see. The pixels on a grid of ``depth_stride_px`` (rows, columns) within
    # ``depth_max_range_m`` (along the optical axis) are points of the grid, and beams clear
    # the cells they cross from the camera.
    # Frames wait (at most ``depth_queue`` of them) until odometry covers their stamp. None:
    # depth is not used. Rows are denser than columns: the ground recedes along them (at
    # 640x480, 60 deg, 0.42 m up, every second row lands 7 cm apart on the ground 2.5 m out,
    # 18 cm at 4 m; 38k points a frame).
    depth_max_range_m: float | None = Field(4.0, gt=0)
    depth_stride_px: tuple[PositiveInt, PositiveInt] = (2, 4)
    # Label depth points with the free space as LiDAR returns are. Off by default, for the
    # shipped student: near the robot it calls most of the sidewalk not free (see
    # ``ground_view_range_m``), and with it on the demo's walk to the red door was mapped
    # untraversable from 0.5 m ahead (the goal timed out). Off, depth cells get geometry only.
    depth_free_space: bool = False
    # Depth maps the ground and what stands low on it (curbs, kerbstones, steps); the LiDAR,
    # which tells walkers from the static scene, maps what stands taller. So depth points
    # higher than ``depth_max_height_m`` above the ground the robot stands on are left out,
    # and so are those within ``depth_tall_clearance_m`` of a return of the last LiDAR scan
    # that high (a walker's legs under the torso the LiDAR sees, a post's foot). With every
    # point in, a walker who passed close to the robot before the tracker had him stayed in
    # the map as an obstacle (his legs, a "curb" mid-sidewalk), and the demo's robot stood
    # behind it until its goal timed out.
    depth_max_height_m: float = Field(0.3, gt=0)
    depth_tall_clearance_m: float = Field(0.3, ge=0)
    # A cell raised at most ``depth_max_height_m`` where a depth frame now sees only flat
    # ground is cleared (``TraversabilityMap.clear_seen_ground``): a walker's feet, mapped
    # before the tracker had him, otherwise stayed as 0.1-0.25 m "curbs" mid-sidewalk (the
    # LiDAR beams that clear cells pass higher than that), and cut campus_crowd's 1.3 m walk
    # below the margins.
    depth_clear_seen_ground: bool = True
    depth_queue: int = Field(4, ge=1)
    traversability: TraversabilityConfig = TraversabilityConfig()
    projection: ProjectionConfig = ProjectionConfig()
    poses: PoseBufferConfig = PoseBufferConfig()
    agents: AgentTrackerConfig = AgentTrackerConfig()
    objects: ObjectFusionConfig = ObjectFusionConfig()


class MapperNodeConfig(Section):
    """The mapper process: output rate, input timeouts, and the pipeline."""

    rate_hz: float = Field(10.0, gt=0)
    camera_timeout_s: float = Field(1.0, gt=0)  # no free space for longer: geometry only
    odom_timeout_s: float = Field(0.5, gt=0)  # no odometry for longer: freeze the map
    frame_id: str = "map"
    publish_costmap: bool = True
    mapper: MapperConfig = MapperConfig()


def pose_matrix(position: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """4x4 transform from a position and an (x, y, z, w) quaternion."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(position))):
        raise ValueError("non-finite pose")
    n = float(np.linalg.norm(q))
    if not 0.5 < n < 1.5:
        raise ValueError(f"quaternion norm {n:.3f} is not 1")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / n).as_matrix()
    T[:3, 3] = position
    return T


def free_space_from_semantic(
    class_ids: np.ndarray, free_ids: frozenset[int] | set[int], curb_id: int
) -> tuple[np.ndarray, np.ndarray]:
    """Free-space probability (float32, 0/1) and curb mask (uint8) from a class-id image."""
    ids = np.asarray(class_ids)
    free = np.isin(ids, np.fromiter(free_ids, dtype=np.int64)).astype(np.float32)
    return free, (ids == curb_id).astype(np.uint8)


def detections_from_msg(message: Any, width: int, height: int) -> list[Detection2D]:
    """Detections with full-image masks from a ``curbside_msgs/ObjectDetectionArray``.

    The mono8 mask cropped to the bbox is pasted into a (height, width) mask; detections whose
    mask does not match their bbox are rejected with ``ValueError`` (a malformed message).
    Detections without an embedding get ``label_embedding(label)``.
    """
    out = []
    for d in message.detections:
        x0, y0, x1, y1 = int(d.x_min), int(d.y_min), int(d.x_max), int(d.y_max)
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(f"detection bbox {(x0, y0, x1, y1)} outside {width}x{height}")
        crop = msgs.from_image(d.mask)
        if crop.shape[:2] != (y1 - y0, x1 - x0):
            raise ValueError(f"mask {crop.shape} does not match bbox {(x1 - x0, y1 - y0)}")
        mask = np.zeros((height, width), bool)
        mask[y0:y1, x0:x1] = crop.reshape(y1 - y0, x1 - x0) > 127
        emb = np.asarray(d.embedding, np.float32)
        if emb.size == 0:
            emb = label_embedding(str(d.label))
        elif not np.all(np.isfinite(emb)):
            raise ValueError("non-finite embedding")
        out.append(Detection2D(mask, str(d.label), float(d.score), emb))
    return out


def _raster_cells(
    org: np.ndarray, res: float, n: int, pts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(iy, ix, inside) of points on an n x n raster of ``res`` cells cornered at ``org``."""
    ix = np.floor((pts[:, 0] - org[0]) / res).astype(np.int64)
    iy = np.floor((pts[:, 1] - org[1]) / res).astype(np.int64)
    return iy, ix, (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)


def _raster_lookup(mask: np.ndarray, org: np.ndarray, res: float, pts: np.ndarray) -> np.ndarray:
    """(N,) ``mask`` at each point's cell (False off the raster)."""
    iy, ix, inside = _raster_cells(org, res, mask.shape[0], pts)
    out = np.zeros(len(pts), bool)
    out[inside] = mask[iy[inside], ix[inside]]
    return out


@dataclass(frozen=True)
class ScanReport:
    """What one scan did: the grid update, points labelled by the camera, agents, objects."""

    update: UpdateResult
    points_labelled: int
    agents: int
    detections_lifted: int
    update_ms: float
    ground_cells_labelled: int = 0


@dataclass(eq=False)  # compared by identity (``list.remove``): its fields are arrays
class _TrackPath:
    """Where a track was first seen, its positions not cleared yet, whether it has moved."""

    first: np.ndarray
    last: np.ndarray  # where the track was last seen, and when
    last_ns: int
    pending: list[np.ndarray] = field(default_factory=list)
    moving: bool = False
    confirmed: bool = False  # a track on it was confirmed (its walker is no flicker)
    radius_m: float = 0.0


@dataclass
class _Frame:
    stamp_ns: int
    free_prob: np.ndarray | None = None
    curb: np.ndarray | None = None
    detections: list[Detection2D] = field(default_factory=list)


class MapperPipeline:
    """The mapper on arrays: poses, camera data and scans in; layers, objects, agents out.

    Call ``add_pose`` for every odometry sample, ``set_camera`` once the intrinsics and
    extrinsics are known, ``add_free_space`` / ``add_detections`` / ``add_depth`` per camera
    frame, ``process_scan`` per registered scan, and ``integrate_depth`` when odometry has
    moved on (it maps the depth frames the poses now cover). Nothing here reads a clock:
    staleness is judged from the stamps (``odometry_stale`` lets the caller add its own, e.g.
    the node's input age).
    """

    def __init__(self, cfg: MapperConfig | None = None) -> None:
        self.cfg = cfg or MapperConfig()
        c = self.cfg
        self.poses = PoseBuffer(c.poses)
        self.grid = TraversabilityMapper(c.traversability)
        self.tracker = AgentTracker(c.agents)
        self.objects = ObjectMap(c.objects)
        self.camera: CameraModel | None = None
        # base_link -> lidar (4x4) from /tf_static; None: ``lidar_xyz_in_base_m``
        self.T_base_lidar: np.ndarray | None = None
        self._free: _Frame | None = None
        self._dets: _Frame | None = None
        self.last_agents: list[Agent] = []
        self.last_dynamic_mask: np.ndarray | None = None
        self._paths: dict[int, _TrackPath] = {}
        self._lost: list[_TrackPath] = []  # paths of tracks lost lately (``bridge_track_gap_s``)
        self.cells_cleared = 0
        self.footprint_cleared = 0  # cells under the robot's footprint made ground
        self.wall_clusters_dropped = 0  # clusters that were pieces of a wall (agents.wall_piece)
        self.moving_shadow_points = 0  # points left unlabelled behind walkers (behind_moving)
        self.free_labels_dropped = 0  # "free" labels of raised returns (_unlabel_raised_free)
        # (positions (K, 2), radius) cleared in the last scan, for a second grid fed alike.
        self.last_cleared: list[tuple[np.ndarray, float]] = []
        self.last_stamp_ns = 0
        self._depth: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        # cells near the last scan's returns above depth_max_height_m: (origin xy, mask)
        self._tall: tuple[np.ndarray, np.ndarray] | None = None
        self._rays: tuple[tuple, np.ndarray, np.ndarray] | None = None  # (key, rows, cols)
        self.depth_frames = 0
        self.depth_dropped = 0

    # -- inputs ---------------------------------------------------------------------------
    def add_pose(self, stamp_ns: int, T_map_base: np.ndarray) -> bool:
        return self.poses.push(int(stamp_ns), T_map_base)

    def set_camera(self, camera: CameraModel) -> None:
        self.camera = camera

    def add_free_space(
        self, stamp_ns: int, free_prob: np.ndarray, curb_mask: np.ndarray | None = None
    ) -> None:
        """A free-space probability image (H, W) in [0, 1], optionally a curb mask (H, W)."""
        p = np.asarray(free_prob, dtype=np.float32)
        if p.ndim != 2:
            raise ValueError(f"free-space image must be 2-D, got shape {p.shape}")
        if curb_mask is not None and np.shape(curb_mask) != p.shape:
            raise ValueError("curb mask and free-space image differ in size")
        self._free = _Frame(int(stamp_ns), p, None if curb_mask is None else np.asarray(curb_mask))

    def add_detections(self, stamp_ns: int, detections: list[Detection2D]) -> None:
        self._dets = _Frame(int(stamp_ns), detections=detections)

    def free_space_stamp_ns(self) -> int | None:
        return None if self._free is None else self._free.stamp_ns

    def add_depth(self, stamp_ns: int, depth_m: np.ndarray) -> None:
        """Queue a depth image (H, W) registered to the camera: metres along the optical axis,
        NaN, 0 or inf where there is none. ``integrate_depth`` maps it once odometry covers
        its stamp; past ``depth_queue`` waiting frames the oldest is dropped (counted)."""
        d = np.asarray(depth_m)
        if d.ndim != 2:
            raise ValueError(f"depth image must be 2-D, got shape {d.shape}")
        if self.cfg.depth_max_range_m is None:
            return
        self._depth.append((int(stamp_ns), d))
        while len(self._depth) > self.cfg.depth_queue:
            self._depth.popleft()
            self.depth_dropped += 1

    def integrate_depth(
        self, odometry_stale: bool = False, clock: Any = time.perf_counter
    ) -> list[ScanReport]:
        """Map the queued depth frames whose stamp the odometry covers, oldest first.

        A frame waits while its stamp is newer than the newest pose, and until a LiDAR scan
        has been mapped: depth maps only the lowest ``depth_max_height_m``, and without a
        scan's tall returns to leave out (``depth_tall_clearance_m``) a wall's foot is mapped
        as a smooth low surface, over which the scans' returns off the wall are "moving"
        (``planning.agents.moving_point_mask``): a walker standing in the wall, tracked for
        good, its own returns keeping the cells out of the static map. One the pose buffer has
        no pose for (older than its span), that comes while ``odometry_stale``, or whose size
        is not the camera's is dropped (counted in ``depth_dropped``), as is every frame while
        there is no camera model.
        """
        out: list[ScanReport] = []
        while self._depth:
            stamp, depth = self._depth[0]
            if self.camera is None or odometry_stale:
                self._depth.popleft()
                self.depth_dropped += 1
                continue
            if len(self.poses) == 0 or stamp > self.poses.latest_stamp_ns:
                break  # odometry has not caught up with this frame yet
            if self._tall is None:
                break  # no LiDAR scan mapped yet
            self._depth.popleft()
            T = self.poses.interpolate(stamp)
            if T is None or self.poses.is_stale(stamp):
                self.depth_dropped += 1
                continue
            try:
                out.append(self._integrate_depth(stamp, depth, T, clock))
            except ValueError as e:  # not registered to this camera: skip it, keep the rest
                self.depth_dropped += 1
                log.warning("depth frame at %.3f s dropped: %s", stamp / 1e9, e)
        return out

    def depth_points(self, depth_m: np.ndarray, T_map_base: np.ndarray) -> np.ndarray:
        """Map-frame points (N, 3) of the strided depth pixels within ``depth_max_range_m``."""
        assert self.camera is not None
        T_map_cam = np.asarray(T_map_base, np.float64) @ invert_se3(self.camera.T_cam_base)
        return self._depth_points(depth_m, T_map_cam)

    def _depth_points(self, depth_m: np.ndarray, T_map_cam: np.ndarray) -> np.ndarray:
        assert self.camera is not None and self.cfg.depth_max_range_m is not None
        cam = self.camera
        d = np.asarray(depth_m)
        if d.shape != (cam.height, cam.width):
            raise ValueError(
                f"depth image {d.shape[1]}x{d.shape[0]} does not match the camera's "
                f"{cam.width}x{cam.height}"
            )
        sr, sc = self.cfg.depth_stride_px
        key = (d.shape, sr, sc, cam.K.tobytes())
        if self._rays is None or self._rays[0] != key:
            v, u = np.mgrid[sr // 2 : d.shape[0] : sr, sc // 2 : d.shape[1] : sc]
            K = cam.K
            # the ray through each sampled pixel's centre (integer pixel coordinates are
            # centres, as in CameraInfo's K), scaled to unit depth (z = 1)
            rx = (u - K[0, 2]) / K[0, 0]
            ry = (v - K[1, 2]) / K[1, 1]
            self._rays = (key, (v, u), np.stack([rx, ry], axis=-1))
        _, (v, u), ray = self._rays
        z = d[v, u].astype(np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(z) & (z > 0) & (z <= self.cfg.depth_max_range_m)
        zc = z[ok]
        p_cam = np.column_stack([ray[ok] * zc[:, None], zc])
        return p_cam @ T_map_cam[:3, :3].T + T_map_cam[:3, 3]

    def _integrate_depth(
        self, stamp_ns: int, depth_m: np.ndarray, T: np.ndarray, clock: Any
    ) -> ScanReport:
        t0 = clock()
        c = self.cfg
        assert self.camera is not None
        T_map_cam = T @ invert_se3(self.camera.T_cam_base)
        pts = self._depth_points(depth_m, T_map_cam)
        if c.depth_clear_seen_ground:
            self.grid.clear_seen_ground(pts, float(T[2, 3]), c.depth_max_height_m)
        pts = pts[pts[:, 2] <= T[2, 3] + c.depth_max_height_m]
        if self._tall is not None:
            org, tall = self._tall
            pts = pts[~_raster_lookup(tall, org, c.traversability.resolution_m, pts)]
        # Points within a track's capture radius (tentative tracks too), above the ground the
        # robot stands on, are the walker's feet: the dynamic layer only.
        tracks = self.tracker.predicted_positions(stamp_ns, confirmed_only=False)
        near = near_tracks(pts, tracks, c.agents.track_capture_radius_m)
        dyn = near & (pts[:, 2] > T[2, 3] + c.traversability.curb_min_step_m)
        free = curb = None
        labelled = 0
        if c.depth_free_space:
            free, curb, labelled, _ = self._free_space_labels(pts, stamp_ns)
        r = self.grid.update(
            pts,
            T,
            free_prob=free,
            curb_label=curb,
            dynamic_mask=dyn,
            sensor_xyz_m=T_map_cam[:3, 3],
        )
        self.depth_frames += 1
        self.last_stamp_ns = max(self.last_stamp_ns, stamp_ns)
        return ScanReport(r, labelled, len(self.last_agents), 0, (clock() - t0) * 1e3)

    # -- the scan -------------------------------------------------------------------------
    def register(
        self,
        xyz_sensor: np.ndarray,
        time_offset_s: np.ndarray | None,
        stamp_ns: int,
        T_base_sensor: np.ndarray,
    ) -> np.ndarray | None:
        """Map-frame points of a raw (sensor-frame) scan, deskewed; ``None`` without poses."""
        return deskew_points(
            xyz_sensor, time_offset_s, stamp_ns, self.poses, T_base_sensor, self.cfg.deskew_step_s
        )

    def process_scan(
        self,
        stamp_ns: int,
        points_map: np.ndarray,
        odometry_stale: bool = False,
        clock: Any = time.perf_counter,
        dynamic_mask: np.ndarray | None = None,
        cleared: list[tuple[np.ndarray, float]] | None = None,
    ) -> ScanReport:
        """Integrate one map-frame scan: agents, camera labels, grid, objects.

        The scan is frozen out (nothing integrated) when ``odometry_stale`` or when the pose
        buffer has no pose near ``stamp_ns`` or is older than ``poses.stale_after_ns``.
        ``clock`` only times the update for diagnostics. ``dynamic_mask`` (N,) marks points
        of moving agents when this pipeline does not track them itself (``track_agents``
        False; e.g. a second grid fed the same scans); ``last_dynamic_mask`` is the mask the
        scan used. ``cleared`` likewise replays another pipeline's ``last_cleared`` (the
        track-path clearing), at the same point of the scan.
        """
        t0 = clock()
        c = self.cfg
        self.last_cleared = []
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        finite = np.all(np.isfinite(pts), axis=1)
        pts = pts[finite]
        T = self.poses.interpolate(int(stamp_ns))
        stale = odometry_stale or T is None or self.poses.is_stale(int(stamp_ns))
        if stale or T is None:
            self.last_dynamic_mask = None
            r = self.grid.update(pts, np.eye(4), odometry_stale=True)
            return ScanReport(r, 0, len(self.last_agents), 0, (clock() - t0) * 1e3)
        self.last_stamp_ns = int(stamp_ns)

        dyn = None
        if dynamic_mask is not None and not c.track_agents:
            dyn = np.asarray(dynamic_mask, bool).reshape(-1)
            if dyn.shape != finite.shape:
                raise ValueError("dynamic mask and scan differ in length")
            dyn = dyn[finite]
            for xy, radius in cleared or []:
                self.grid.clear_static(xy, radius)
                self.last_cleared.append((xy, radius))
        elif c.track_agents and pts.shape[0]:
            tracks = self.tracker.predicted_positions(int(stamp_ns))
            top, mean, std, obs = self._surface_under(pts, tracks)
            moving = moving_point_mask(pts, top, mean, std, obs, c.agents, tracks)
            sensor_xy = self.sensor_origin(T)[:2]
            moving |= person_shaped_mask(pts, float(T[2, 3]), c.agents, top, sensor_xy)
            clusters = cluster_points(pts, moving, c.agents, surface_m=mean, sensor_xy=sensor_xy)
            if c.agents.wall_thickness_m is not None and clusters:
                res = c.traversability.resolution_m
                kept = [
                    cl
                    for cl in clusters
                    if not wall_piece(pts[cl.point_index, :2], self._structure_at, c.agents, res)
                ]
                self.wall_clusters_dropped += len(clusters) - len(kept)
                clusters = kept
            self.last_agents = self.tracker.update(clusters, int(stamp_ns))
            dyn = np.zeros(pts.shape[0], bool)
            for cl in clusters:
                dyn[cl.point_index] = True
            if c.agents.capture_over_static:
                every = self.tracker.predicted_positions(int(stamp_ns), confirmed_only=False)
                dyn |= track_capture_mask(pts, mean, float(T[2, 3]), every, c.agents)
            self._clear_track_paths(int(stamp_ns))

        # view: the camera frame the scan was labelled from (frame, pose, projection)
        free, curb, labelled, view = self._free_space_labels(pts, int(stamp_ns), dyn)
        if free is not None:
            labelled -= self._unlabel_raised_free(pts, free, T)
        r = self.grid.update(
            pts,
            T,
            free_prob=free,
            curb_label=curb,
            dynamic_mask=dyn,
            sensor_xyz_m=self.sensor_origin(T),
            stamp_s=int(stamp_ns) * 1e-9,
        )
        if c.footprint_clear_length_m is not None:
            self.footprint_cleared += self.grid.clear_static(
                *self.footprint_disks(T), raised_only_m=0.05
            )
        if c.depth_max_range_m is not None:
            self._tall = self._tall_mask(pts, T)
        ground = 0
        if view is not None and c.ground_view_range_m:
            ground = self._ground_view(*view, c.ground_view_range_m)
        self.last_dynamic_mask = np.zeros(finite.shape, bool)
        if dyn is not None:
            self.last_dynamic_mask[finite] = dyn

        lifted = 0
        d = self._dets
        if (
            self.camera is not None
            and d is not None
            and d.detections
            and abs(int(stamp_ns) - d.stamp_ns) <= c.detection_max_age_s * 1e9
        ):
            T_det = self.poses.interpolate(d.stamp_ns)
            if T_det is not None:
                # walkers projected too: they hide what stands behind them, and a mask
                # mostly on them shows a walker (``ObjectFusionConfig.walker_point_share``)
                proj = label_points(pts, self.camera, T_det, cfg=c.projection).projection
                det3 = lift_detections(d.detections, pts, proj, c.objects, dynamic=dyn)
                view = functools.partial(
                    objects_in_view,
                    points_map=pts,
                    camera=self.camera,
                    T_map_base=T_det,
                    cfg=c.objects,
                )
                self.objects.update(det3, d.stamp_ns, in_view=view)
                lifted = len(det3)
            self._dets = None  # each camera frame's detections are fused once
        ms = (clock() - t0) * 1e3
        return ScanReport(r, labelled, len(self.last_agents), lifted, ms, ground)

    def _free_space_labels(
        self, pts: np.ndarray, stamp_ns: int, moving: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, np.ndarray | None, int, tuple | None]:
        """(free probability, curb label, points labelled, (frame, pose, projection)) of map
        points from the newest free-space frame within ``semantic_max_age_s`` of ``stamp_ns``;
        Nones and 0 without one (or without a camera model or its pose). Points a ``moving``
        (N,) return stands in front of in the image take no label
        (``planning.projection.behind_moving``): their pixels show the walker."""
        c = self.cfg
        f = self._free
        if (
            self.camera is None
            or f is None
            or abs(stamp_ns - f.stamp_ns) > c.semantic_max_age_s * 1e9
        ):
            return None, None, 0, None
        T_cam = self.poses.interpolate(f.stamp_ns)
        if T_cam is None:
            return None, None, 0, None
        sem = label_points(pts, self.camera, T_cam, f.free_prob, f.curb, cfg=c.projection)
        if moving is not None:
            cam = self.camera
            shadow = behind_moving(sem.projection, moving, cam.width, cam.height, c.projection)
            if shadow.any():
                sem.free_prob[shadow] = np.nan
                sem.label[shadow] = -1
                self.moving_shadow_points += int(shadow.sum())
        curb = None if f.curb is None else sem.label > 0
        labelled = int(np.isfinite(sem.free_prob).sum())
        return sem.free_prob, curb, labelled, (f, T_cam, sem.projection)

    def _unlabel_raised_free(self, pts: np.ndarray, free: np.ndarray, T: np.ndarray) -> int:
        """Drop (NaN, in place) the "free" labels of returns too high above the robot's ground
        to be ground (``free_label_max_height_m``); returns how many."""
        c = self.cfg
        if c.free_label_max_height_m is None:
            return 0
        out = np.hypot(pts[:, 0] - T[0, 3], pts[:, 1] - T[1, 3])
        limit = T[2, 3] + c.free_label_max_height_m + c.free_label_rise_per_m * out
        drop = (pts[:, 2] > limit) & (free >= 0.5)
        free[drop] = np.nan
        n = int(np.count_nonzero(drop))
        self.free_labels_dropped += n
        return n

    def _ground_view(self, f: _Frame, T_cam: np.ndarray, scan: Projection, range_m: float) -> int:
        """Label the cells within ``range_m`` that hold no return from camera frame ``f`` (at
        pose ``T_cam``; ``scan`` is the scan's projection into it, for occlusion)."""
        assert self.camera is not None and f.free_prob is not None
        keys, xy = self.grid.unobserved_cells(range_m)
        if keys.size == 0:
            return 0
        gxyz = np.column_stack([xy, np.full(len(xy), T_cam[2, 3])])
        gfree, gcurb = label_ground(
            gxyz, scan, self.camera, T_cam, f.free_prob, f.curb, self.cfg.projection
        )
        return self.grid.integrate_ground_view(keys, gfree, gcurb)

    def _tall_mask(self, pts: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cells round the robot within ``depth_tall_clearance_m`` of a scan return higher
        than ``depth_max_height_m`` above its ground (and under the grid's height band):
        (the raster's corner xy, mask [iy, ix]) covering the depth range."""
        c = self.cfg
        res = c.traversability.resolution_m
        assert c.depth_max_range_m is not None
        half = c.depth_max_range_m + 1.0
        n = int(np.ceil(2 * half / res))
        org = np.floor((T[:2, 3] - half) / res) * res
        mask = np.zeros((n, n), bool)
        dz = pts[:, 2] - T[2, 3]
        hi = (dz > c.depth_max_height_m) & (dz <= c.traversability.max_height_above_robot_m)
        iy, ix, ok = _raster_cells(org, res, n, pts[hi])
        mask[iy[ok], ix[ok]] = True
        r = int(np.ceil(c.depth_tall_clearance_m / res))
        if r > 0 and mask.any():
            mask = ndimage.binary_dilation(mask, np.ones((2 * r + 1, 2 * r + 1), bool))
        return org, mask

    def footprint_disks(self, T_map_base: np.ndarray) -> tuple[np.ndarray, float]:
        """Centres (K, 2) and radius of disks inside the footprint at a base pose (4x4):
        half the width across, spaced along the heading from end to end."""
        c = self.cfg
        length = float(c.footprint_clear_length_m or 0.0)
        r = 0.5 * min(length, c.footprint_clear_width_m)
        reach = 0.5 * length - r
        n = 1 + int(np.ceil(2.0 * reach / (0.5 * r))) if reach > 1e-9 else 1
        along = np.linspace(-reach, reach, n)
        T = np.asarray(T_map_base, np.float64)
        heading = T[:2, 0] / max(float(np.linalg.norm(T[:2, 0])), 1e-9)
        return T[:2, 3] + along[:, None] * heading, r

    def sensor_origin(self, T_map_base: np.ndarray) -> np.ndarray:
        """The LiDAR origin (3,) in the map frame for a base pose (4x4)."""
        if self.T_base_lidar is not None:
            p = np.asarray(self.T_base_lidar, np.float64)[:3, 3]
        else:
            p = np.asarray(self.cfg.lidar_xyz_in_base_m, np.float64)
        T = np.asarray(T_map_base, np.float64)
        return T[:3, :3] @ p + T[:3, 3]

    def _structure_at(self, xy: np.ndarray) -> np.ndarray:
        """(M,) whether the static map holds structure at each point: a known cell that is
        not free ground (``planning.agents.free_ground_mask``: its top or spread too high)."""
        top, mean, std, _ = self.grid.static_surface(xy, pool_cells=0)  # unknown: NaN
        return np.isfinite(top) & ~free_ground_mask(top, mean, std, self.cfg.agents)

    def _surface_under(
        self, pts: np.ndarray, tracks: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``grid.static_surface`` for the points that could be moving, cheap for the rest.

        The pooled top is at least the own cell's top and the pooled spread at least its
        spread, so a point in a known cell that is less than ``min_height_above_surface_m``
        above its own cell's top (and away from the tracks), or whose own cell spreads as a
        wall or post does, is not moving by ``moving_point_mask`` either; it keeps its own
        cell's values. Only the rest (a small part of a scan) pays for the 3x3 pooling.
        """
        a = self.cfg.agents
        lo = a.min_height_above_surface_m
        top, mean, std, obs = self.grid.static_surface(pts[:, :2], pool_cells=0)
        with np.errstate(invalid="ignore"):
            rises = pts[:, 2] >= top + lo
            rises |= near_tracks(pts, tracks, a.track_capture_radius_m)
            cand = ~np.isfinite(top) | (rises & (std < 0.5 * lo))
        if cand.any():
            pooled = self.grid.static_surface(pts[cand, :2])
            for dst, src in zip((top, mean, std, obs), pooled, strict=True):
                dst[cand] = src
        return top, mean, std, obs

    def _clear_track_paths(self, stamp_ns: int) -> None:
        """Forget the static statistics along the paths of tracks that move (see config)."""
        c = self.cfg
        if c.clear_track_motion_m is None:
            return
        alive = set()
        for a in self.tracker.agents(confirmed_only=False):
            alive.add(a.id)
            path = self._paths.get(a.id)
            if path is None:
                path = self._paths[a.id] = self._found_again(a, stamp_ns)
            path.pending.append(a.position_m.copy())
            path.last, path.last_ns, path.radius_m = a.position_m.copy(), stamp_ns, a.radius_m
            path.moving |= bool(np.linalg.norm(a.position_m - path.first) >= c.clear_track_motion_m)
            path.confirmed |= bool(a.confirmed)
            # a track found again on a confirmed walker's path clears before it is confirmed
            # itself: near the robot it is often lost again first (demo_red_door, campus_crowd)
            if not (path.confirmed and path.moving):
                continue
            todo = np.asarray(path.pending)
            radius = a.radius_m + c.clear_track_margin_m
            self.cells_cleared += self.grid.clear_static(todo, radius)
            self.last_cleared.append((todo, radius))
            path.pending = []
        for k in [k for k in self._paths if k not in alive]:
            self._lost.append(self._paths.pop(k))
        gap = c.bridge_track_gap_s
        self._lost = [
            p for p in self._lost if gap is not None and (stamp_ns - p.last_ns) / 1e9 <= gap
        ]

    def _found_again(self, a: Agent, stamp_ns: int) -> _TrackPath:
        """The path for a new track: a lost track's (``bridge_track_gap_s``) that it is within
        reach of, nearest first, extended by the line between the two; else a new one."""
        c = self.cfg
        best, best_d = None, np.inf
        for p in self._lost:
            dt = (stamp_ns - p.last_ns) / 1e9
            d = float(np.linalg.norm(a.position_m - p.last))
            if d <= c.bridge_track_speed_mps * dt + p.radius_m + a.radius_m and d < best_d:
                best, best_d = p, d
        if best is None:
            return _TrackPath(a.position_m.copy(), a.position_m.copy(), stamp_ns)
        self._lost.remove(best)
        step = max(0.5 * a.radius_m, 0.05)
        n = int(np.ceil(best_d / step))
        for t in np.linspace(0.0, 1.0, n + 1)[1:-1]:
            best.pending.append(best.last + t * (a.position_m - best.last))
        return best

    # -- outputs --------------------------------------------------------------------------
    def layers(self, mode: str | None = None) -> GridLayers:
        return self.grid.local_layers(mode)  # type: ignore[arg-type]

    def object_instances(self) -> list[ObjectInstance]:
        return list(self.objects.instances)

    def agent_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ids, positions (A,2), velocities (A,2), radii, predictions (A,K,2)) of the tracks."""
        a = self.last_agents
        k = round(self.cfg.agents.prediction_horizon_s / self.cfg.agents.prediction_step_s)
        return (
            np.array([x.id for x in a], np.int64),
            np.array([x.position_m for x in a]).reshape(-1, 2),
            np.array([x.velocity_mps for x in a]).reshape(-1, 2),
            np.array([x.radius_m for x in a], np.float64),
            np.array([x.prediction_m for x in a]).reshape(len(a), k, 2),
        )


# ---------------------------------------------------------------------------------------------
# The node


class MapperNode(Node):
    """Bus shell around ``MapperPipeline``; see the module docstring."""

    def __init__(
        self,
        cfg: MapperNodeConfig,
        bus_cfg: BusConfig | None = None,
        use_sim_time: bool = False,
        ground_truth: bool = False,
        bus: Any = None,
    ) -> None:
        super().__init__("mapper", bus_cfg, use_sim_time, bus=bus)
        self.cfg = cfg
        self.ground_truth = ground_truth
        self.pipeline = MapperPipeline(cfg.mapper)
        self.T_base_cam: np.ndarray | None = None
        self.T_base_lidar: np.ndarray | None = None
        self._info: tuple[np.ndarray, int, int] | None = None
        self._dirty = False
        self._frozen = False
        self._update_ms: collections.deque[float] = collections.deque(maxlen=100)
        self._layers_ms: collections.deque[float] = collections.deque(maxlen=100)
        self._depth_ms: collections.deque[float] = collections.deque(maxlen=100)
        self.scans = 0
        self.scans_frozen = 0
        odom_topic = "/sim/ground_truth/odom" if ground_truth else "/odom"
        self.odom = self.subscribe(odom_topic, self._on_odom, max_age_s=cfg.odom_timeout_s)
        if ground_truth:
            self.cloud = self.subscribe("/lidar/points", self._on_cloud, max_age_s=1.0)
            self.free_in = self.subscribe(
                "/sim/ground_truth/semantic", self._on_semantic, max_age_s=cfg.camera_timeout_s
            )
        else:
            self.cloud = self.subscribe("/slam/cloud_registered", self._on_cloud, max_age_s=1.0)
            self.free_in = self.subscribe(
                "/perception/free_space", self._on_free_space, max_age_s=cfg.camera_timeout_s
            )
        self.subscribe("/perception/objects", self._on_objects, max_age_s=cfg.camera_timeout_s)
        self.subscribe("/camera/camera_info", self._on_camera_info, max_age_s=float("inf"))
        self.subscribe("/tf_static", self._on_tf_static, max_age_s=float("inf"))
        self.depth_in = None
        if cfg.mapper.depth_max_range_m is not None:
            self.depth_in = self.subscribe(
                "/camera/depth/image_raw", self._on_depth, max_age_s=cfg.camera_timeout_s
            )
        self.grid_pub = self.publisher("/map/traversability")
        self.cost_pub = self.publisher("/map/costmap") if cfg.publish_costmap else None
        self.objects_pub = self.publisher("/map/objects")
        self.agents_pub = self.publisher("/map/agents")
        self.every(cfg.rate_hz, self.publish_maps, name="maps")
        self._update_status()

    # -- inputs ---------------------------------------------------------------------------
    def _on_odom(self, m: Any) -> None:
        od = msgs.from_odometry(m)
        self.pipeline.add_pose(od.stamp_ns, pose_matrix(od.position, od.q_xyzw))

    def _on_tf_static(self, m: Any) -> None:
        for parent, child, t, q, _ in msgs.from_tf(m):
            if parent != "base_link":
                continue
            if child == "camera_optical":
                self.T_base_cam = pose_matrix(t, q)
            elif child == "lidar":
                self.T_base_lidar = pose_matrix(t, q)
                self.pipeline.T_base_lidar = self.T_base_lidar
        self._update_camera()

    def _on_camera_info(self, m: Any) -> None:
        k = np.asarray(m.k, np.float64)
        w, h = int(m.width), int(m.height)
        if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0 or w <= 0 or h <= 0:
            raise ValueError("CameraInfo without valid intrinsics")
        if self._info is None or self._info[1:] != (w, h) or not np.array_equal(self._info[0], k):
            self._info = (k, w, h)
            self._update_camera()

    def _update_camera(self) -> None:
        if self._info is not None and self.T_base_cam is not None:
            k, w, h = self._info
            self.pipeline.set_camera(
                CameraModel.from_camera_info(k, w, h, invert_se3(self.T_base_cam))
            )

    def _on_free_space(self, m: Any) -> None:
        img = msgs.from_image(m)
        if img.ndim != 2:
            raise ValueError(f"free space must be one channel, got {m.encoding}")
        if m.encoding in ("mono8", "8UC1"):
            prob = img.astype(np.float32) / 255.0
        elif m.encoding == "32FC1":
            prob = np.asarray(img, np.float32)
            finite = prob[np.isfinite(prob)]
            if finite.size and (finite.min() < -1e-3 or finite.max() > 1 + 1e-3):
                raise ValueError("32FC1 free space outside [0, 1]")
        else:
            raise ValueError(f"free space encoding {m.encoding} is not mono8 or 32FC1")
        self.pipeline.add_free_space(msgs.stamp_to_ns(m.header.stamp), prob)

    def _on_semantic(self, m: Any) -> None:
        from stack.drivers.sim.classes import CURB_ID, FREE_SPACE_IDS

        img = msgs.from_image(m)
        if img.ndim != 2 or m.encoding not in ("mono8", "8UC1"):
            raise ValueError(f"ground-truth semantic image must be mono8, got {m.encoding}")
        free, curb = free_space_from_semantic(img, FREE_SPACE_IDS, CURB_ID)
        self.pipeline.add_free_space(msgs.stamp_to_ns(m.header.stamp), free, curb)

    def _on_depth(self, m: Any) -> None:
        img = msgs.from_depth_image(m)  # a copy in metres: the bus reuses the message buffer
        cam = self.pipeline.camera
        if cam is not None and img.shape != (cam.height, cam.width):
            raise ValueError(
                f"depth image {img.shape[1]}x{img.shape[0]} is not registered to the "
                f"{cam.width}x{cam.height} camera"
            )
        self.pipeline.add_depth(msgs.stamp_to_ns(m.header.stamp), img)

    def _on_objects(self, m: Any) -> None:
        if self._info is None:
            return
        _, w, h = self._info
        dets = detections_from_msg(m, w, h)
        self.pipeline.add_detections(msgs.stamp_to_ns(m.header.stamp), dets)

    def _on_cloud(self, m: Any) -> None:
        pts = msgs.from_pointcloud2(m)
        stamp = msgs.stamp_to_ns(m.header.stamp)
        xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
        frame = m.header.frame_id
        stale = not self.odom.alive(self.now_ns())
        if frame == "lidar":
            if self.T_base_lidar is None:
                raise ValueError("lidar-frame cloud before /tf_static gave base_link -> lidar")
            reg = (
                None
                if stale
                else self.pipeline.register(
                    xyz, np.asarray(pts["t"], np.float64), stamp, self.T_base_lidar
                )
            )
            stale = stale or reg is None
            xyz = xyz if reg is None else reg
        elif frame not in ("map", self.cfg.frame_id):
            raise ValueError(f"cloud in frame '{frame}'; expected map (registered) or lidar")
        report = self.pipeline.process_scan(stamp, xyz, odometry_stale=stale)
        self.scans += 1
        self._frozen = report.update.frozen
        self.scans_frozen += int(self._frozen)
        if report.update.integrated:
            self._dirty = True
            self._update_ms.append(report.update_ms)

    def _integrate_depth(self) -> None:
        """The depth frames odometry now covers (none while it is stale)."""
        stale = not self.odom.alive(self.now_ns())
        for report in self.pipeline.integrate_depth(odometry_stale=stale):
            if report.update.integrated:
                self._dirty = True
                self._depth_ms.append(report.update_ms)

    # -- outputs --------------------------------------------------------------------------
    def geometry_only(self) -> bool:
        """No free space for ``camera_timeout_s`` (or no camera model): geometry only."""
        return not self.free_in.alive(self.now_ns()) or self.pipeline.camera is None

    def publish_maps(self) -> None:
        """Compute the layers (when new scans arrived) and publish every map output."""
        self._integrate_depth()
        stamp = self.pipeline.last_stamp_ns or self.now_ns()
        if self.pipeline.grid.frames_integrated == 0:
            self._update_status()
            return
        t0 = time.perf_counter()
        layers = self.pipeline.layers()
        if self._dirty:
            self._layers_ms.append((time.perf_counter() - t0) * 1e3)
            self._dirty = False
        fid = self.cfg.frame_id
        self.grid_pub.publish(grid_to_msg(layers, stamp, fid))
        if self.cost_pub is not None:
            self.cost_pub.publish(
                msgs.to_occupancy_grid(
                    layers.cost, layers.resolution_m, layers.origin_xy_m, stamp, fid
                )
            )
        self.objects_pub.publish(objects_to_msg(self.pipeline.object_instances(), stamp, fid))
        ids, pos, vel, rad, pred = self.pipeline.agent_arrays()
        dt = self.cfg.mapper.agents.prediction_step_s
        self.agents_pub.publish(agents_to_msg(ids, pos, vel, rad, pred, dt, stamp, fid))
        self._update_status()

    def _update_status(self) -> None:
        now = self.now_ns()
        geometry_only = self.geometry_only()
        frozen = self._frozen or not self.odom.alive(now)
        self.status["geometry_only"] = geometry_only
        self.status["frozen"] = frozen
        self.status["ground_truth_inputs"] = self.ground_truth
        self.status["scans"] = self.scans
        self.status["scans_frozen"] = self.scans_frozen
        self.status["objects"] = len(self.pipeline.objects.instances)
        self.status["agents"] = len(self.pipeline.last_agents)
        self.status["global_map_bytes"] = self.pipeline.grid.memory_bytes()
        self.status["cells_cleared_tracks"] = self.pipeline.cells_cleared
        self.status["cells_cleared_footprint"] = self.pipeline.footprint_cleared
        self.status["cells_cleared_rays"] = self.pipeline.grid.cells_ray_cleared
        self.status["cells_cleared_seen_ground"] = self.pipeline.grid.cells_ground_cleared
        self.status["cells_cleared_gone"] = self.pipeline.grid.cells_gone
        self.status["wall_clusters_dropped"] = self.pipeline.wall_clusters_dropped
        self.status["moving_shadow_points"] = self.pipeline.moving_shadow_points
        if self._update_ms:
            self.status["update_ms_p50"] = f"{statistics.median(self._update_ms):.2f}"
        if self._layers_ms:
            self.status["layers_ms_p50"] = f"{statistics.median(self._layers_ms):.2f}"
        if self.depth_in is not None:
            self.status["depth_frames"] = self.pipeline.depth_frames
            self.status["depth_frames_dropped"] = self.pipeline.depth_dropped
            if self._depth_ms:
                self.status["depth_update_ms_p50"] = f"{statistics.median(self._depth_ms):.2f}"
        problems = []
        if frozen:
            problems.append("odometry stale: map frozen")
        if geometry_only:
            problems.append("no free space: geometry only")
        self.level = WARN if problems else OK
        self.message = "; ".join(problems) or "mapping"


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--ground-truth",
        action="store_true",
        help="simulator ground truth in place of /odom, free space and the registered cloud",
    )


def main(argv: list[str] | None = None) -> int:
    def build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Node:
        assert isinstance(cfg, MapperNodeConfig)
        return MapperNode(cfg, bus_cfg, args.use_sim_time, ground_truth=args.ground_truth)

    return node_main(
        "mapper",
        MapperNodeConfig,
        build,
        argv,
        description=__doc__.splitlines()[0],
        add_arguments=_add_arguments,
    )


if __name__ == "__main__":
    exit_process(main())
