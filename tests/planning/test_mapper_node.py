"""The mapper process on a real router: synthetic odometry, clouds, camera info, /tf_static and
free space from a Bus in the test; /map/traversability arrives with every layer; without free
space the node flags geometry only; with stale odometry it freezes the map and says so."""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from planning.agents import AgentTrackerConfig
from planning.mapper_eval import SyntheticStreet
from planning.mapper_node import (
    MapperConfig,
    MapperNode,
    MapperNodeConfig,
    MapperPipeline,
    ScanReport,
    detections_from_msg,
    free_space_from_semantic,
)
from planning.messages import GRID_LAYERS, agents_from_msg, grid_from_msg
from stack import msgs
from stack.bus import Bus, BusConfig

CameraInfo = msgs.msg_class("sensor_msgs/msg/CameraInfo")
RegionOfInterest = msgs.msg_class("sensor_msgs/msg/RegionOfInterest")
W, H = 64, 48
ROBOT = np.array([8.0, 1.8, 0.12])


def camera_info(stamp_ns: int) -> object:
    f = H / 2 / math.tan(math.radians(30))
    k = np.array([f, 0, W / 2 - 0.5, 0, f, H / 2 - 0.5, 0, 0, 1.0])
    p = np.zeros(12)
    p[[0, 2, 5, 6, 10]] = [f, W / 2 - 0.5, f, H / 2 - 0.5, 1.0]
    return CameraInfo(
        header=msgs.header(stamp_ns, "camera_optical"),
        height=H,
        width=W,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=k,
        r=np.eye(3).ravel(),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def tf_static(stamp_ns: int) -> object:
    # camera_optical: z forward (= base x), x right (= -base y), y down (= -base z).
    R = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # columns: optical axes in base_link
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    return msgs.to_tf(
        [
            ("base_link", "camera_optical", np.array([0.2, 0.0, 0.4]), q),
            ("base_link", "lidar", np.array([0.0, 0.0, 0.45]), np.array([0, 0, 0, 1.0])),
        ],
        stamp_ns,
    )


class Feeder:
    """Publishes the mapper's inputs from the test, like slam, perception and a driver."""

    def __init__(self, endpoint: str) -> None:
        self.bus = Bus("feeder", BusConfig(connect=[endpoint]))
        names = (
            "/odom",
            "/slam/cloud_registered",
            "/perception/free_space",
            "/perception/objects",
            "/camera/camera_info",
            "/tf_static",
        )
        self.pub = {n: self.bus.publisher(n) for n in names}
        self.grid = self.bus.subscriber("/map/traversability")
        self.agents = self.bus.subscriber("/map/agents")
        self.diag = self.bus.subscriber("/diagnostics")
        street = SyntheticStreet(seed=5)
        sensor = ROBOT + np.array([0.0, 0.0, 0.45])
        self.scans = [
            street.scan(sensor, n_points=6000, frame=f, max_range_m=12.0) for f in range(4)
        ]
        self.k = 0
        self.odom_on = True
        self.camera_on = True
        self.z_offset = 0.0
        self.last_odom_ns = 0

    def tick(self) -> None:
        now = time.time_ns()
        p = self.pub
        if self.odom_on:
            self.last_odom_ns = now
            p["/odom"].publish(
                msgs.to_odometry(now, "map", "base_link", ROBOT, np.array([0, 0, 0, 1.0]))
            )
        p["/tf_static"].publish(tf_static(now))
        p["/camera/camera_info"].publish(camera_info(now))
        if self.camera_on:
            free = np.full((H, W), 0.9, np.float32)
            p["/perception/free_space"].publish(msgs.to_image(free, now, "camera_optical", "32FC1"))
        scan = self.scans[self.k % len(self.scans)]
        self.k += 1
        pts = scan.points + np.array([0.0, 0.0, self.z_offset])
        cloud = msgs.to_pointcloud2(msgs.points_array(pts.astype(np.float32)), now, "map")
        p["/slam/cloud_registered"].publish(cloud)

    def close(self) -> None:
        self.bus.close()


def diag_values(feeder: Feeder, key=None, timeout_s: float = 4.0) -> dict[str, str]:
    """The mapper's next /diagnostics values (the first for which ``key(values)`` holds)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        item = feeder.diag.recv(timeout_s=0.5)
        if item is None:
            continue
        for st in item.message.status:
            vals = {kv.key: kv.value for kv in st.values}
            if st.name == "mapper" and "scans" in vals and (key is None or key(vals)):
                return vals | {"_message": st.message}
    raise AssertionError("no /diagnostics from the mapper")


@pytest.fixture
def running(router_endpoint: str) -> Iterator[tuple[MapperNode, Feeder]]:
    cfg = MapperNodeConfig(camera_timeout_s=0.5, odom_timeout_s=0.3, mapper=MapperConfig())
    node = MapperNode(cfg, BusConfig(connect=[router_endpoint]))
    feeder = Feeder(router_endpoint)
    thread = threading.Thread(target=node.spin, daemon=True)
    thread.start()
    yield node, feeder
    node.shutdown()
    thread.join(timeout=5.0)
    node.close()
    feeder.close()


def feed_for(feeder: Feeder, seconds: float, rate_hz: float = 20.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        feeder.tick()
        time.sleep(1.0 / rate_hz)


def feed_until(
    feeder: Feeder, done: Callable[[], bool], at_least_s: float = 1.0, timeout_s: float = 20.0
) -> None:
    """Feed for ``at_least_s``, then on until ``done()`` (a loaded machine processes fewer
    inputs a second); the caller's assertion reports the state when the time runs out."""
    feed_for(feeder, at_least_s)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not done():
        feed_for(feeder, 0.1)


@contextlib.contextmanager
def ticking(feeder: Feeder, rate_hz: float = 20.0) -> Iterator[None]:
    """The feeder keeps publishing (in a thread) while the body waits for an output: inputs
    that stopped while a test waited for the 1 Hz diagnostics would be stale by then."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            feeder.tick()
            stop.wait(1.0 / rate_hz)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=2.0)


def _camera_cells(item) -> int:
    return int(np.isfinite(grid_from_msg(item.message).free_space_logodds).sum())


def _walk_cells(item) -> int:
    """Cells of the street's sidewalk under the robot that hold a height."""
    grid = grid_from_msg(item.message)
    xc, yc = grid.cell_centers()
    walk = np.ix_((yc > 1.0) & (yc < 2.5), (xc > 12.0) & (xc < 15.0))
    return int(np.isfinite(grid.elevation_m[walk]).sum())


def test_grid_arrives_with_every_layer_and_camera_semantics(running) -> None:
    node, feeder = running
    feed_for(feeder, 1.5)
    item = None
    ready = False
    # A map computed after all four distinct scans and some camera frames went in, with the
    # sidewalk under the robot in it: on a loaded machine the first maps may predate them
    # (the clean-clone suite once took the 40th map of a fixed count, with no sidewalk yet).
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        feeder.tick()
        item = feeder.grid.recv(timeout_s=0.2)
        if item is not None and ready and _camera_cells(item) > 10 and _walk_cells(item) > 20:
            break
        ready = node.pipeline.grid.frames_integrated > 4
    assert item is not None, "no /map/traversability"
    assert list(item.message.layers) == GRID_LAYERS
    grid = grid_from_msg(item.message)
    assert grid.shape == (200, 200)
    # The street's sidewalk under the robot is mapped at its height.
    xc, yc = grid.cell_centers()
    walk = np.ix_((yc > 1.0) & (yc < 2.5), (xc > 12.0) & (xc < 15.0))
    assert np.isfinite(grid.elevation_m[walk]).sum() > 20
    assert np.nanmedian(grid.elevation_m[walk]) == pytest.approx(0.12, abs=0.02)
    assert grid.observations.max() > 0
    # Free space from the camera reached the grid through the projection: on the ground's
    # cells (the image calls everything free, but a raised return takes no "free",
    # ``MapperConfig.free_label_max_height_m``: 25-45 cells here, 90 with the walls' too)
    assert np.isfinite(grid.free_space_logodds).sum() > 10
    assert np.nanmax(grid.free_space_logodds) > 0
    assert node.pipeline.camera is not None
    # the camera's free space must stay fresh until the report; on a loaded machine a gap in
    # the feed over odom_timeout_s freezes the map for a report or two: a fed mapper must
    # come back to mapping, with its camera (a mapper stuck frozen raises here)
    with ticking(feeder):
        vals = diag_values(
            feeder, lambda v: int(v["scans"]) > 3 and v["frozen"] == "False", timeout_s=10.0
        )
    assert vals["geometry_only"] == "False" and vals["frozen"] == "False", vals
    ag = feeder.agents.recv(timeout_s=1.0)
    assert ag is not None
    assert agents_from_msg(ag.message).positions_xy.shape[1] == 2


def test_geometry_only_without_camera_and_frozen_with_stale_odom(running) -> None:
    node, feeder = running
    feed_until(feeder, lambda: node.pipeline.grid.frames_integrated > 3)
    assert node.pipeline.grid.frames_integrated > 3
    assert node.status.get("geometry_only") is False
    feeder.camera_on = False
    feed_until(feeder, lambda: node.status.get("geometry_only") is True)
    assert node.status["geometry_only"] is True
    vals = diag_values(feeder, lambda v: v["geometry_only"] == "True")
    assert vals["geometry_only"] == "True" and "geometry only" in vals["_message"], vals
    assert node.pipeline.grid.frames_geometry_only > 0

    feeder.odom_on = False
    feeder.z_offset = 1.0  # what a stale pose would smear into the map
    feed_until(feeder, lambda: node.status.get("frozen") is True)
    assert node.status["frozen"] is True
    assert node.pipeline.grid.frames_frozen > 0
    vals = diag_values(feeder, lambda v: v["frozen"] == "True")
    assert vals["frozen"] == "True" and "map frozen" in vals["_message"], vals
    # the scans queued when odometry stopped (more on a loaded machine) came before the frozen
    # one: from here on nothing is integrated
    with node.lock:
        before = node.pipeline.layers().elevation_m.copy()
        n_frozen = node.pipeline.grid.frames_integrated
    feed_for(feeder, 1.0)
    with node.lock:
        after = node.pipeline.layers().elevation_m
        integrated = node.pipeline.grid.frames_integrated
        newest = node.pipeline.last_stamp_ns
    assert integrated == n_frozen
    # nor was any scan stamped after the last pose, beyond the pose buffer's extrapolation
    assert 0 < newest <= feeder.last_odom_ns + node.pipeline.poses.cfg.max_extrapolation_ns
    np.testing.assert_array_equal(np.nan_to_num(after), np.nan_to_num(before))


def test_malformed_inputs_are_counted_and_skipped(running) -> None:
    node, feeder = running
    feed_for(feeder, 0.8)
    bad = msgs.to_image(np.zeros((H, W, 3), np.uint8), time.time_ns(), "camera_optical", "rgb8")
    feeder.pub["/perception/free_space"].publish(bad)
    bad_cloud = msgs.to_pointcloud2(
        msgs.points_array(np.zeros((10, 3), np.float32)), time.time_ns(), "odom"
    )
    feeder.pub["/slam/cloud_registered"].publish(bad_cloud)
    feed_for(feeder, 0.6)
    # On a loaded machine the node's ring channels may drop a sample: send again until seen.
    end = time.monotonic() + 5.0
    while time.monotonic() < end and not (
        node.inputs["/perception/free_space"].invalid
        and node.inputs["/slam/cloud_registered"].invalid
    ):
        feeder.pub["/perception/free_space"].publish(bad)
        feeder.pub["/slam/cloud_registered"].publish(bad_cloud)
        feed_for(feeder, 0.2)
    assert node.inputs["/perception/free_space"].invalid >= 1
    assert node.inputs["/slam/cloud_registered"].invalid >= 1
    assert node.pipeline.grid.frames_integrated > 3  # the node went on


def test_detections_and_semantic_helpers() -> None:
    mask = msgs.to_image(np.full((4, 6), 255, np.uint8), 0, "camera_optical", "mono8")
    Det = msgs.msg_class("curbside_msgs/msg/ObjectDetection")
    Arr = msgs.msg_class("curbside_msgs/msg/ObjectDetectionArray")
    d = Det(
        id=1,
        label="bench",
        score=0.8,
        x_min=10,
        y_min=5,
        x_max=16,
        y_max=9,
        mask=mask,
        embedding=np.zeros(0, np.float32),
    )
    out = detections_from_msg(
        Arr(header=msgs.header(0, "camera_optical"), detections=[d], vocabulary=[]), W, H
    )
    assert out[0].mask.shape == (H, W) and out[0].mask.sum() == 24
    assert out[0].mask[5:9, 10:16].all()
    assert np.linalg.norm(out[0].embedding) == pytest.approx(1.0)
    d.x_max = W + 5
    with pytest.raises(ValueError):
        detections_from_msg(Arr(header=msgs.header(0, ""), detections=[d], vocabulary=[]), W, H)
    free, curb = free_space_from_semantic(np.array([[1, 2, 4, 5]]), frozenset({1, 2, 3}), 4)
    np.testing.assert_array_equal(free, [[1, 1, 0, 0]])
    np.testing.assert_array_equal(curb, [[0, 0, 1, 0]])


def _walk_scans(n: int):
    """The robot stands on the sidewalk; a walker comes into view from an unseen place and
    walks 2 m along +x past it (its first scans land in the static map before it is tracked)."""
    from planning.mapper_node import MapperPipeline

    street = SyntheticStreet(seed=5, grass_bump_m=0.0, grass_noise_m=0.0)
    sensor = np.array([ROBOT[0], ROBOT[1], 0.57])
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    scans = []
    for f in range(n):
        walker = None
        if f >= 6:
            walker = np.array([[ROBOT[0] + 6.0 + 0.12 * (f - 6), 0.9, 0.25, 1.1]])
        scans.append(street.scan(sensor, frame=f, max_range_m=10.0, agents=walker))
    return MapperPipeline, pose, scans


def test_pipeline_clears_the_path_of_a_tracked_walker_and_mirrors_its_mask() -> None:
    MapperPipeline, pose, scans = _walk_scans(26)
    pipe = MapperPipeline(MapperConfig())
    twin = MapperPipeline(MapperConfig(track_agents=False))
    for f, scan in enumerate(scans):
        stamp = (f + 1) * 100_000_000
        for p in (pipe, twin):
            p.add_pose(stamp, pose)
        pipe.process_scan(stamp, scan.points)
        mask = pipe.last_dynamic_mask
        assert mask is not None and mask.shape == (len(scan.points),)
        twin.process_scan(stamp, scan.points, dynamic_mask=mask, cleared=pipe.last_cleared)
        assert len(twin.last_cleared) == len(pipe.last_cleared)
    assert pipe.last_agents, "the walker is tracked"
    assert pipe.cells_cleared > 0
    # The twin got the same static / dynamic split and the same clearing: the same geometry.
    a, b = pipe.grid.local_layers("geometry"), twin.grid.local_layers("geometry")
    np.testing.assert_array_equal(a.elevation_m, b.elevation_m)
    # Where the walker started (it has moved on): ground again in both grids, not a body.
    start = np.array([[ROBOT[0] + 6.0, 0.9]])
    for p in (pipe, twin):
        lay = p.grid.local_layers("geometry")
        iy, ix = lay.cell_of(start)
        z = lay.elevation_m[iy[0] - 2 : iy[0] + 3, ix[0] - 2 : ix[0] + 3]
        assert np.nanmax(z) < 0.3, z
    # Without the clearing the start of the walk stays raised in the static map.
    plain = MapperPipeline(
        MapperConfig(
            clear_track_motion_m=None,
            traversability=MapperConfig().traversability.model_copy(
                update={"stale_surface_drop_m": None}
            ),
        )
    )
    for f, scan in enumerate(scans):
        stamp = (f + 1) * 100_000_000
        plain.add_pose(stamp, pose)
        plain.process_scan(stamp, scan.points)
    lay = plain.grid.local_layers("geometry")
    iy, ix = lay.cell_of(start)
    assert np.nanmax(lay.elevation_m[iy[0] - 2 : iy[0] + 3, ix[0] - 2 : ix[0] + 3]) > 0.3
    with pytest.raises(ValueError):
        twin.process_scan(len(scans) * 100_000_000, scans[0].points, dynamic_mask=np.ones(3, bool))


def _capturing(capture: bool) -> MapperConfig:
    """The default mapper config with ``AgentTrackerConfig.capture_over_static`` set."""
    cfg = MapperConfig()
    return cfg.model_copy(
        update={"agents": cfg.agents.model_copy(update={"capture_over_static": capture})}
    )


def test_a_tracked_walkers_returns_stay_out_of_the_static_map() -> None:
    """Walking away from the robot, the walker's returns land on cells its earlier returns
    raised; the track captures them (``capture_over_static``) instead of the static map."""
    MapperPipeline, pose, scans = _walk_scans(26)
    leaked = {}
    for capture in (False, True):
        pipe = MapperPipeline(_capturing(capture))
        total = leaked[capture] = 0
        for f, scan in enumerate(scans):
            stamp = (f + 1) * 100_000_000
            pipe.add_pose(stamp, pose)
            pipe.process_scan(stamp, scan.points)
            body = (scan.agent_ids == 0) & (scan.points[:, 2] > ROBOT[2] + 0.3)
            total += int(body.sum())
            leaked[capture] += int((body & ~pipe.last_dynamic_mask).sum())
        assert pipe.last_agents, "the walker is tracked"
    assert total > 300
    assert leaked[True] <= 0.1 * total
    assert leaked[True] <= 0.5 * leaked[False]


def test_a_walker_coming_at_the_robot_leaves_no_trace_beside_it() -> None:
    """A walker comes from 6 m ahead along the sidewalk and passes 0.8 m beside the robot.
    Its first scan's edge returns raise the cells its next ones land on, before its track is
    confirmed: the tentative track captures them, and the walker stays tracked all the way."""
    street = SyntheticStreet(seed=5, grass_bump_m=0.0, grass_noise_m=0.0)
    sensor = np.array([ROBOT[0], ROBOT[1], 0.57])
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    scans = []
    for f in range(8 + 75):
        walker = None if f < 8 else np.array([[14.0 - 0.1 * (f - 8), 1.0, 0.25, 1.6]])
        scans.append(street.scan(sensor, frame=f, max_range_m=10.0, agents=walker))
    raised = {}
    for capture in (False, True):
        pipe = MapperPipeline(_capturing(capture))
        tracked = 0
        for f, scan in enumerate(scans):
            stamp = (f + 1) * 100_000_000
            pipe.add_pose(stamp, pose)
            pipe.process_scan(stamp, scan.points)
            tracked += int(f >= 8 and len(pipe.last_agents) > 0)
        lay = pipe.grid.local_layers("geometry")
        xs, ys = lay.cell_centers()
        near = np.ix_((ys > 0.6) & (ys < 1.4), (xs > 6.0) & (xs < 10.0))
        with np.errstate(invalid="ignore"):
            raised[capture] = int(np.count_nonzero(lay.elevation_m[near] - ROBOT[2] > 0.3))
        if capture:
            assert tracked >= 70  # of its 75 scans
    assert raised[False] >= 15  # its trace beside the robot, without the capture
    assert raised[True] <= 0.25 * raised[False]


def test_cheap_surface_prefilter_gives_the_same_moving_points() -> None:
    from planning.agents import moving_point_mask

    MapperPipeline, pose, scans = _walk_scans(14)
    pipe = MapperPipeline(MapperConfig())
    total = 0
    for f, scan in enumerate(scans):
        stamp = (f + 1) * 100_000_000
        pipe.add_pose(stamp, pose)
        tracks = pipe.tracker.predicted_positions(stamp)
        cfg = pipe.cfg.agents
        full = moving_point_mask(
            scan.points, *pipe.grid.static_surface(scan.points[:, :2]), cfg, tracks
        )
        fast = moving_point_mask(
            scan.points, *pipe._surface_under(scan.points, tracks), cfg, tracks
        )
        np.testing.assert_array_equal(full, fast)
        total += int(full.sum())
        pipe.process_scan(stamp, scan.points)
    assert total > 100  # the walker was there to be found


def _ground_view_scene(range_m: float | None) -> tuple[MapperPipeline, ScanReport]:
    """A robot at the origin facing +x on flat ground; a 0.15 m wide strip the camera calls
    not free (a curb's top) across its path 2 m ahead; a post (radius 0.1 m) at (1.5, 0.8).
    The LiDAR returns come from the post above its lowest beam and from the ground beyond
    4 m, as a Mid-360 at 0.48 m sees them; the camera (as on the robot: 0.42 m up, 0.15 rad
    down) sees the ground from 0.8 m."""
    from planning.projection import CameraModel, invert_se3

    w, h = 160, 120
    K, T_base_cam = _robot_camera(w, h)
    f = K[0, 0]
    # The free-space image, ray-cast: ground free except the strip, the post not free.
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = (
        np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1) @ T_base_cam[:3, :3].T
    )
    o = T_base_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rays[..., 2] < 0, -o[2] / rays[..., 2], np.inf)
    gx = o[0] + t_ground * rays[..., 0]
    free = ((gx < 1.95) | (gx > 2.1)).astype(np.float32)
    post = np.array([1.5, 0.8])
    dxy = rays[..., :2]
    t_post = np.sum((post - o[:2]) * dxy, -1) / np.sum(dxy * dxy, -1)
    miss = np.linalg.norm(o[:2] + t_post[..., None] * dxy - post, axis=-1)
    hits_post = (miss < 0.1) & (t_post > 0) & (t_post < t_ground)
    hits_post &= o[2] + t_post * rays[..., 2] < 1.5
    free[hits_post] = 0.0
    free[~np.isfinite(t_ground) & ~hits_post] = 0.0  # sky
    # The scan: the post from 0.36 m up, the ground 4-8 m out.
    a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    zs = np.arange(0.36, 1.3, 0.05)
    ring = np.column_stack([post[0] + 0.1 * np.cos(a), post[1] + 0.1 * np.sin(a)])
    pts_post = np.column_stack([np.repeat(ring, zs.size, 0), np.tile(zs, a.size)])
    gr, ga = np.meshgrid(np.arange(4.0, 8.0, 0.1), np.linspace(-1.0, 1.0, 60))
    pts_ground = np.column_stack([(gr * np.cos(ga)).ravel(), (gr * np.sin(ga)).ravel()])
    pts_ground = np.column_stack([pts_ground, np.zeros(len(pts_ground))])
    scan = np.vstack([pts_post, pts_ground])

    pipe = MapperPipeline(MapperConfig(ground_view_range_m=range_m))
    pipe.set_camera(CameraModel(K, w, h, invert_se3(T_base_cam)))
    for k in range(1, 6):
        stamp = k * 100_000_000
        pipe.add_pose(stamp, np.eye(4))
        pipe.add_free_space(stamp, free)
        report = pipe.process_scan(stamp, scan)
    return pipe, report


def test_the_camera_labels_the_ground_the_lidar_cannot_see() -> None:
    pipe, report = _ground_view_scene(4.0)
    assert report.ground_cells_labelled > 100
    lay = pipe.layers("fused")

    def cost(x: float, y: float) -> float:
        iy, ix = lay.cell_of(np.array([[x, y]]))
        return float(lay.cost[iy[0], ix[0]])

    # Free ground between the robot and the strip, and past it, is known and traversable.
    for x in (1.0, 1.5, 2.5, 3.5):
        assert cost(x, 0.0) < 1.0, x
    # The strip the camera saw (a curb the LiDAR never hit) is untraversable.
    assert cost(2.0, 0.0) >= 1.0
    assert np.isnan(lay.elevation_m[lay.cell_of(np.array([[2.0, 0.0]]))][0])  # no geometry
    # Behind the post, where its lower part (below the LiDAR's beam) hides the ground, the
    # camera's not-free pixels are not taken for ground: those cells stay unknown.
    behind = post_shadow = 0
    for r in np.arange(2.1, 3.8, 0.1):
        x, y = 0.28 + r * 1.22 / 1.56, r * 0.8 / 1.56  # the camera-to-post ray, beyond it
        post_shadow += 1
        behind += int(np.isnan(cost(x, y)))
    assert behind >= post_shadow - 2, (behind, post_shadow)
    # Beside the robot, out of the camera's view, nothing was labelled.
    assert np.isnan(cost(0.0, 2.0))


def test_without_the_ground_view_the_blind_ground_stays_unknown() -> None:
    pipe, report = _ground_view_scene(None)
    assert report.ground_cells_labelled == 0
    lay = pipe.layers("fused")
    iy, ix = lay.cell_of(np.array([[1.0, 0.0], [2.0, 0.0]]))
    assert np.all(np.isnan(lay.cost[iy, ix]))


@pytest.mark.parametrize("limit", [0.25, None])
def test_a_wall_the_camera_calls_free_stays_a_wall(limit: float | None) -> None:
    """The robot faces a wall 0.9 m ahead whose foot its LiDAR cannot see (returns 0.37-1.6 m
    up, as a Mid-360 at 0.48 m sees it), and the camera calls the whole view free, as the
    student does close up. Free is what the ground is: the wall's raised returns take no
    "free", and the wall stays untraversable. With every return labelled, the camera's
    evidence outweighs the wall's and the wall's cells are passable."""
    from planning.projection import CameraModel, invert_se3

    w, h = 160, 120
    K, T_base_cam = _robot_camera(w, h)
    rng = np.random.default_rng(3)
    ys, zs = np.meshgrid(np.arange(-1.0, 1.0, 0.02), np.arange(0.37, 1.6, 0.03))
    n = ys.size
    pipe = MapperPipeline(MapperConfig(free_label_max_height_m=limit))
    pipe.set_camera(CameraModel(K, w, h, invert_se3(T_base_cam)))
    for k in range(1, 11):
        stamp = k * 100_000_000
        pipe.add_pose(stamp, np.eye(4))
        pipe.add_free_space(stamp, np.ones((h, w), np.float32))
        wall = np.column_stack([0.92 + rng.normal(0, 0.01, n), ys.ravel(), zs.ravel()])
        pipe.process_scan(stamp, wall)
    lay = pipe.layers("fused")
    iy, ix = lay.cell_of(np.array([[0.92, y] for y in np.arange(-0.3, 0.31, 0.1)]))
    cost = lay.cost[iy, ix]
    if limit is None:
        assert np.all(cost < 1.0), cost
    else:
        assert np.all(cost >= 1.0), cost
        assert pipe.free_labels_dropped > 0


def _robot_camera(w: int = 320, h: int = 240) -> tuple[np.ndarray, np.ndarray]:
    """(K, T_base_cam) of the robot's camera at ``w`` x ``h`` (60 deg vertical field of
    view): 0.28 m ahead of base_link, 0.42 m up, 0.15 rad down."""
    from scipy.spatial.transform import Rotation

    f = h / 2 / math.tan(math.radians(30))
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = Rotation.from_euler("y", 0.15).as_matrix() @ np.array(
        [[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    )
    T_base_cam[:3, 3] = [0.28, 0.0, 0.42]
    return K, T_base_cam


def _depth_camera() -> tuple[np.ndarray, np.ndarray]:
    """(K, T_base_cam) of the robot's camera at 320x240: 0.42 m up, 0.15 rad down."""
    return _robot_camera(320, 240)


def _street_beside_a_curb(depth: bool) -> MapperPipeline:
    """The robot on the sidewalk 1 m from the 12 cm curb, facing along it; LiDAR scans (a
    Mid-360 at 0.48 m meets the ground from about 4 m) and, with ``depth``, the camera's depth
    (noisy as a stereo camera's; sampled at half the default density, at half the resolution)
    of the same five frames; geometry only."""
    from planning.projection import CameraModel, invert_se3

    street = SyntheticStreet(seed=5, grass_bump_m=0.0, grass_noise_m=0.0)
    K, T_base_cam = _depth_camera()
    pose = np.eye(4)
    pose[:3, 3] = [2.0, 1.0, street.curb_height_m]
    pipe = MapperPipeline(MapperConfig(depth_stride_px=(1, 2)))
    pipe.set_camera(CameraModel(K, 320, 240, invert_se3(T_base_cam)))
    for k in range(1, 6):
        stamp = k * 100_000_000
        pipe.add_pose(stamp, pose)
        scan = street.scan(pose[:3, 3] + [0.12, 0.0, 0.48], frame=k, max_range_m=10.0)
        pipe.process_scan(stamp, scan.points)
        if depth:
            img = street.depth_image(pose @ T_base_cam, K, 320, 240, noise_std_at_1m_m=0.002)
            pipe.add_depth(stamp, img)
            assert [r.update.integrated for r in pipe.integrate_depth()] == [True]
    return pipe


def test_depth_maps_the_curb_beside_the_robot_that_the_lidar_cannot_see() -> None:
    from planning.planner_node import PlannerNodeConfig, assume_blind_zone

    lay = _street_beside_a_curb(depth=True).layers("geometry")
    xs = np.arange(3.5, 5.0, 0.1)  # 1.5-3 m ahead, inside the LiDAR's blind ring

    def cells(y: float) -> tuple[np.ndarray, np.ndarray]:
        return lay.cell_of(np.column_stack([xs, np.full(xs.size, y)]))

    walk = lay.cost[cells(0.9)]  # the sidewalk the robot drives on
    assert np.isfinite(walk).all() and (walk < 1.0).all(), walk
    # the sidewalk's edge and the road beyond the curb's shadow, at their true heights
    np.testing.assert_allclose(lay.elevation_m[cells(0.15)], 0.12, atol=0.02)
    road = lay.elevation_m[cells(-0.45)][5:]  # nearer, out of the camera's view
    assert np.isfinite(road).all()
    np.testing.assert_allclose(road, 0.0, atol=0.02)
    # so what the planner plans on has the curb there (the step across the shadow), and the
    # sidewalk passable beside it, where the blind-zone guess had nothing to go on
    c = PlannerNodeConfig()
    seen = assume_blind_zone(lay, np.array([2.0, 1.0]), c.blind_zone_m, c.blind_zone_cost, 0.07)
    across = np.stack([seen.cost[cells(y)] for y in (-0.15, -0.05, 0.05)])
    assert (np.nan_to_num(across, nan=0.0) >= 1.0).any(axis=0).all(), across
    assert (seen.cost[cells(0.9)] < 1.0).all()


def test_without_depth_the_ground_beside_the_robot_stays_unknown() -> None:
    lay = _street_beside_a_curb(depth=False).layers("geometry")
    xs = np.arange(3.5, 5.0, 0.1)
    for y in (0.9, 0.05):
        assert np.isnan(lay.cost[lay.cell_of(np.column_stack([xs, np.full(xs.size, y)]))]).all()


def test_depth_frames_wait_for_odometry_and_bad_ones_are_refused() -> None:
    from planning.projection import CameraModel, invert_se3

    street = SyntheticStreet(seed=5)
    K, T_base_cam = _depth_camera()
    pipe = MapperPipeline(MapperConfig(depth_queue=2))
    img = street.depth_image(T_base_cam, K, 320, 240)
    pipe.add_depth(100_000_000, img)
    assert pipe.integrate_depth() == [] and pipe.depth_dropped == 1  # no camera model yet
    pipe.set_camera(CameraModel(K, 320, 240, invert_se3(T_base_cam)))
    pipe.add_pose(100_000_000, np.eye(4))
    first = street.scan(np.array([0.12, 0.0, 0.48]), max_range_m=10.0)
    pipe.process_scan(100_000_000, first.points)  # depth waits for a mapped scan too
    pipe.add_depth(200_000_000, img)
    assert pipe.integrate_depth() == []  # newer than the newest pose: it waits
    pipe.add_pose(200_000_000, np.eye(4))
    assert len(pipe.integrate_depth()) == 1 and pipe.depth_frames == 1
    for k in range(3, 6):  # a full queue drops its oldest frame
        pipe.add_depth(k * 100_000_000, img)
    assert pipe.depth_dropped == 2
    with pytest.raises(ValueError, match="2-D"):
        pipe.add_depth(1, np.zeros((4, 4, 3), np.float32))
    pipe.add_pose(600_000_000, np.eye(4))
    assert len(pipe.integrate_depth()) == 2
    pipe.add_depth(700_000_000, np.zeros((60, 80), np.float32))  # not the camera's size
    pipe.add_depth(800_000_000, img)
    pipe.add_pose(800_000_000, np.eye(4))
    assert len(pipe.integrate_depth()) == 1 and pipe.depth_dropped == 3
    off = MapperPipeline(MapperConfig(depth_max_range_m=None))
    off.add_depth(1, img)
    assert off.integrate_depth() == [] and off.depth_dropped == 0


def test_depth_points_on_a_tracked_walker_stay_out_of_the_static_map() -> None:
    """A walker comes towards the robot along the sidewalk; the LiDAR tracks it. Its legs in
    the depth images (depth maps the lowest 0.3 m) stay out of the static map: they stand
    under the torso the LiDAR sees, and next to its track; the ground under it stays ground."""
    from planning.projection import CameraModel, invert_se3

    street = SyntheticStreet(seed=5, grass_bump_m=0.0, grass_noise_m=0.0)
    K, T_base_cam = _depth_camera()
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    pipe = MapperPipeline(MapperConfig())
    pipe.set_camera(CameraModel(K, 320, 240, invert_se3(T_base_cam)))
    sensor = np.array([ROBOT[0] + 0.12, ROBOT[1], ROBOT[2] + 0.48])
    on_body = 0
    walker = None
    for f in range(22):
        stamp = (f + 1) * 100_000_000
        if f >= 6:  # it steps out 5 m ahead and comes on at 1.2 m/s
            walker = np.array([[ROBOT[0] + 5.0 - 0.12 * (f - 6), ROBOT[1] + 0.3, 0.25, 1.1]])
        pipe.add_pose(stamp, pose)
        scan = street.scan(sensor, frame=f, max_range_m=10.0, agents=walker)
        pipe.process_scan(stamp, scan.points)
        if f < 12:
            continue
        img = street.depth_image(pose @ T_base_cam, K, 320, 240, agents=walker)
        pts = pipe.depth_points(img, pose)
        low = (pts[:, 2] > ROBOT[2] + 0.05) & (pts[:, 2] <= ROBOT[2] + 0.3)  # its legs
        on_body += int((low & (np.hypot(*(pts[:, :2] - walker[0, :2]).T) < 0.3)).sum())
        pipe.add_depth(stamp, img)
        pipe.integrate_depth()
    assert pipe.last_agents, "the walker is tracked"
    assert walker is not None and pipe.depth_frames == 10 and on_body > 200
    lay = pipe.grid.local_layers("geometry")
    iy, ix = lay.cell_of(walker[:, :2])
    assert lay.dynamic[iy[0], ix[0]] > 0.5
    z = lay.elevation_m[iy[0] - 1 : iy[0] + 2, ix[0] - 1 : ix[0] + 2]
    assert np.nanmax(z) < 0.2, z


@pytest.mark.parametrize("clear", [True, False])
def test_feet_left_on_the_walk_are_cleared_once_the_camera_sees_the_ground(clear: bool) -> None:
    """A walker the tracker never had stood 2 m ahead: depth mapped its feet (the lowest
    0.3 m) as a raised patch mid-sidewalk. Once it has gone, the depth frames see flat ground
    there, and the patch is ground again; without the rule it stays a step."""
    from planning.projection import CameraModel, invert_se3

    street = SyntheticStreet(seed=5, grass_bump_m=0.0, grass_noise_m=0.0)
    K, T_base_cam = _depth_camera()
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    pipe = MapperPipeline(MapperConfig(depth_clear_seen_ground=clear))
    pipe.set_camera(CameraModel(K, 320, 240, invert_se3(T_base_cam)))
    # 0.3 m wide, standing 0.2 m above the walk, no torso: nothing the LiDAR sees or tracks
    feet = np.array([[ROBOT[0] + 2.0, ROBOT[1] + 0.2, 0.15, ROBOT[2] + 0.2]])
    for f in range(12):
        stamp = (f + 1) * 100_000_000
        pipe.add_pose(stamp, pose)
        scan = street.scan(ROBOT + np.array([0.12, 0.0, 0.48]), frame=f, max_range_m=10.0)
        pipe.process_scan(stamp, scan.points)
        img = street.depth_image(pose @ T_base_cam, K, 320, 240, agents=feet if f < 4 else None)
        pipe.add_depth(stamp, img)
        pipe.integrate_depth()
        lay = pipe.grid.local_layers("geometry")
        iy, ix = lay.cell_of(feet[:, :2])
        patch = lay.cost[iy[0] - 2 : iy[0] + 3, ix[0] - 2 : ix[0] + 3]
        if f == 3:
            assert np.nanmax(patch) >= 1.0, "the feet were mapped as a step"
    assert (np.nan_to_num(patch, nan=1.0) < 1.0).all() == clear, patch
    assert (pipe.grid.cells_ground_cleared > 0) == clear


@pytest.mark.parametrize("clear", [True, False])
def test_the_ground_under_the_robot_is_free_once_it_stands_there(clear: bool) -> None:
    """Depth mapped a walker's feet 2 m ahead as a raised patch; the camera never sees the
    spot again. The robot drives there: the cells under its footprint are ground once it
    stands on them (nothing can be where the robot is); without the rule the patch stays,
    an obstacle inside the footprint."""
    from planning.projection import CameraModel, invert_se3

    street = SyntheticStreet(seed=5, grass_bump_m=0.0, grass_noise_m=0.0)
    K, T_base_cam = _depth_camera()
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    cfg = MapperConfig(footprint_clear_length_m=0.7 if clear else None)
    pipe = MapperPipeline(cfg)
    pipe.set_camera(CameraModel(K, 320, 240, invert_se3(T_base_cam)))
    feet = np.array([[ROBOT[0] + 2.0, ROBOT[1], 0.15, ROBOT[2] + 0.2]])
    stamp = 0
    for f in range(4):
        stamp = (f + 1) * 100_000_000
        pipe.add_pose(stamp, pose)
        scan = street.scan(ROBOT + np.array([0.12, 0.0, 0.48]), frame=f, max_range_m=10.0)
        pipe.process_scan(stamp, scan.points)
        pipe.add_depth(stamp, street.depth_image(pose @ T_base_cam, K, 320, 240, agents=feet))
        pipe.integrate_depth()
    lay = pipe.grid.local_layers("geometry")
    iy, ix = lay.cell_of(feet[:, :2])
    assert np.nanmax(lay.cost[iy[0] - 2 : iy[0] + 3, ix[0] - 2 : ix[0] + 3]) >= 1.0, "no feet"
    # the robot drives on (LiDAR only, its camera sees nothing of the spot) and stops on it
    for k in range(1, 11):
        stamp += 100_000_000
        at = ROBOT + np.array([0.2 * k, 0.0, 0.0])
        p = np.eye(4)
        p[:3, 3] = at
        pipe.add_pose(stamp, p)
        scan = street.scan(at + np.array([0.12, 0.0, 0.48]), frame=4 + k, max_range_m=10.0)
        pipe.process_scan(stamp, scan.points)
    lay = pipe.grid.local_layers("geometry")
    iy, ix = lay.cell_of(feet[:, :2])  # the local window moved with the robot
    under = lay.cost[iy[0] - 2 : iy[0] + 3, ix[0] - 2 : ix[0] + 3]
    assert (np.nan_to_num(under, nan=0.0) < 1.0).all() == clear, under
    if clear:  # the ground round it is as it was: no hole, no step
        z = lay.elevation_m[iy[0] - 2 : iy[0] + 3, ix[0] - 2 : ix[0] + 3]
        assert np.all(np.abs(z[np.isfinite(z)] - ROBOT[2]) < 0.05), z


def test_a_walker_lost_and_found_again_clears_the_line_between() -> None:
    # demo_red_door: a walker lost for 2.5 s beside the robot and found again 3 m on left
    # the cells it stood in meanwhile as obstacles; the found track takes the lost one's path
    from planning.agents import Agent
    from planning.mapper_node import MapperPipeline

    def agent(i: int, x: float, stamp: int, confirmed: bool = True) -> Agent:
        return Agent(
            i,
            np.array([x, 0.0]),
            np.zeros(2),
            0.2,
            np.eye(4),
            np.zeros((0, 2)),
            np.zeros(0),
            stamp,
            confirmed,
        )

    class Tracks:
        def __init__(self) -> None:
            self.now: list[Agent] = []

        def agents(self, confirmed_only: bool = True) -> list[Agent]:
            return self.now

    for cfg, bridged in ((MapperConfig(), True), (MapperConfig(bridge_track_gap_s=None), False)):
        pipe = MapperPipeline(cfg)
        pipe.tracker = Tracks()  # type: ignore[assignment]
        cleared: list[np.ndarray] = []

        def clear(xy: np.ndarray, radius_m: float, into: list = cleared) -> int:
            into.append(np.asarray(xy))
            return 1

        pipe.grid.clear_static = clear  # type: ignore[method-assign]
        steps = ((1.0, 3.7), (1.5, 2.5), (2.0, None), (4.5, 0.7), (5.0, 0.4))
        for t_s, x in steps:
            stamp = int(t_s * 1e9)
            # found again, the walker is not confirmed yet: its path is a confirmed one's
            now = [] if x is None else [agent(1 if t_s < 2 else 2, x, stamp, t_s < 2)]
            # another walker, 20 m off, lost before the first: it is not the one found
            pipe.tracker.now = now + ([agent(7, 20.0, stamp)] if t_s < 1.5 else [])
            pipe._clear_track_paths(stamp)
        # the first track moved 1.2 m and was cleared; the second, 0.3 m, only if bridged
        xs = np.concatenate([c[:, 0] for c in cleared])
        assert np.any(np.isclose(xs, 2.5))
        between = xs[(xs > 0.75) & (xs < 2.45)]
        if bridged:
            assert between.size >= 10 and np.all(np.diff(np.sort(between)) <= 0.11)
            assert np.any(np.isclose(xs, 0.4))
        else:
            assert between.size == 0 and not np.any(np.isclose(xs, 0.4))
    # out of reach (farther than 2 m/s x the gap plus both radii), or lost too long ago: new
    pipe = MapperPipeline(MapperConfig())
    pipe.tracker = Tracks()  # type: ignore[assignment]
    for t_s, x, i in ((1.0, 0.0, 1), (1.5, 1.5, 1), (2.0, None, 0), (2.5, 9.0, 2)):
        pipe.tracker.now = [] if x is None else [agent(i, x, int(t_s * 1e9))]
        pipe._clear_track_paths(int(t_s * 1e9))
    assert not pipe._paths[2].moving and len(pipe._lost) == 1
    pipe.tracker.now = []
    for t_s, n_lost in ((4.4, 2), (4.6, 1), (5.6, 0)):  # lost at 1.5 s and at 2.5 s
        pipe._clear_track_paths(int(t_s * 1e9))
        assert len(pipe._lost) == n_lost


def test_a_wall_the_depth_camera_saw_before_any_scan_is_no_walker() -> None:
    """The robot starts 1 m from a building's wall, facing along it, and its first depth
    frame comes before its first LiDAR scan. Depth maps the lowest 0.3 m only: mapped alone,
    the wall's foot is a smooth low surface, and the scans' returns off the wall above it were
    "new above free ground", a walker standing in the wall (in corridor_crowd, tracks on both
    walls beside the robot for the whole run). The frame waits for the first scan."""
    from planning.projection import CameraModel, invert_se3

    street = SyntheticStreet(
        seed=5, grass_bump_m=0.0, grass_noise_m=0.0, grass_y0_m=2.7, grass_y1_m=2.75, wall_y_m=2.8
    )
    K, T_base_cam = _depth_camera()
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    pipe = MapperPipeline(MapperConfig())
    pipe.set_camera(CameraModel(K, 320, 240, invert_se3(T_base_cam)))
    sensor = ROBOT + np.array([0.12, 0.0, 0.48])
    img = street.depth_image(pose @ T_base_cam, K, 320, 240)
    pipe.add_pose(100_000_000, pose)
    pipe.add_depth(100_000_000, img)
    assert pipe.integrate_depth() == [] and pipe.depth_frames == 0  # no scan yet: it waits
    tracked = 0
    for f in range(12):
        stamp = (f + 1) * 100_000_000
        pipe.add_pose(stamp, pose)
        pipe.process_scan(stamp, street.scan(sensor, frame=f, max_range_m=10.0).points)
        if f:
            pipe.add_depth(stamp, img)
        pipe.integrate_depth()
        tracked += len(pipe.last_agents)
    assert pipe.depth_frames == 12 and pipe.depth_dropped == 0
    assert tracked == 0, [a.position_m.round(2).tolist() for a in pipe.last_agents]
    # the wall's face is an obstacle in the map, not ground
    lay = pipe.grid.local_layers("geometry")
    xs = np.arange(ROBOT[0] + 2.0, ROBOT[0] + 4.0, 0.1)
    face = lay.cost[lay.cell_of(np.column_stack([xs, np.full(xs.size, 2.75)]))]
    assert (face[np.isfinite(face)] >= 1.0).all() and np.isfinite(face).sum() >= 10, face


@pytest.mark.parametrize("drop_walls", [True, False])
def test_a_walker_who_brushed_a_wall_leaves_no_track_on_it(drop_walls: bool) -> None:
    """A walker comes along a wall, 0.28 m from it (their body brushing it), past the
    waiting robot 1 m from that wall, and walks on out of range. The track's path is cleared
    as it moves, the wall's face with it; over those cells, now unknown and beside the track,
    the wall's own returns were "moving" and kept tracks standing on the wall for good.
    Pieces of a wall (``AgentTrackerConfig.wall_thickness_m``) are no walker's: the walker
    is tracked as before and no track is left once it has gone."""
    street = SyntheticStreet(
        seed=5, grass_bump_m=0.0, grass_noise_m=0.0, grass_y0_m=2.7, grass_y1_m=2.75, wall_y_m=2.8
    )
    agents = AgentTrackerConfig() if drop_walls else AgentTrackerConfig(wall_thickness_m=None)
    pipe = MapperPipeline(MapperConfig(depth_max_range_m=None, agents=agents))
    pose = np.eye(4)
    pose[:3, 3] = ROBOT
    sensor = ROBOT + np.array([0.12, 0.0, 0.48])
    tracked = frames = 0
    for f in range(140):
        stamp = (f + 1) * 100_000_000
        walker = None
        if 10 <= f < 110:  # from 7 m ahead (where the LiDAR sees the ground) at 1 m/s
            walker = np.array([[ROBOT[0] + 7.0 - 0.1 * (f - 10), 2.52, 0.25, 1.7]])
        pipe.add_pose(stamp, pose)
        scan = street.scan(sensor, frame=f, max_range_m=10.0, agents=walker)
        pipe.process_scan(stamp, scan.points)
        if walker is not None and f >= 20:
            frames += 1
            tracked += any(
                a.confirmed and np.hypot(*(a.position_m - walker[0, :2])) < 0.5
                for a in pipe.last_agents
            )
    left = [a.position_m.round(2).tolist() for a in pipe.last_agents if a.confirmed]
    assert (left == []) == drop_walls, left
    assert (pipe.wall_clusters_dropped > 0) == drop_walls
    # without the rule the wall's returns beside him (the disc cleared along his way, his
    # radius and ``clear_track_margin_m``, reaches the face he brushes 0.28 m from his
    # centre) join his cluster once he is past the robot and drag the track off him for a
    # while: it is the rule that keeps him tracked throughout
    assert tracked >= (0.9 if drop_walls else 0.7) * frames, (tracked, frames)
