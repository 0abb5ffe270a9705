"""LiDAR against analytic ranges, IMU integration against ground truth, camera ground truth."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stack.drivers.sim.camera import stereo_depth
from stack.drivers.sim.classes import class_id
from stack.drivers.sim.config import CrowdConfig, DepthConfig, LidarConfig, SimConfig, StartConfig
from stack.drivers.sim.lidar import Lidar
from stack.drivers.sim.simulator import Simulator, quat_to_mat
from stack.drivers.sim.world import rpy_to_mat
from tests.sim.conftest import robot, scenario

ROOM = np.array([4.0, 3.0, 2.5])  # half sizes of a closed box room around the sensor


def _room_model() -> mujoco.MjModel:
    a, b, c = ROOM
    t = 0.1
    walls = [
        ((a + t, 0, 0), (t, b + 2 * t, c + 2 * t)),
        ((-a - t, 0, 0), (t, b + 2 * t, c + 2 * t)),
        ((0, b + t, 0), (a + 2 * t, t, c + 2 * t)),
        ((0, -b - t, 0), (a + 2 * t, t, c + 2 * t)),
        ((0, 0, c + t), (a + 2 * t, b + 2 * t, t)),
        ((0, 0, -c - t), (a + 2 * t, b + 2 * t, t)),
    ]
    geoms = "".join(
        f'<geom type="box" pos="{p[0]} {p[1]} {p[2]}" size="{s[0]} {s[1]} {s[2]}"/>'
        for p, s in walls
    )
    return mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{geoms}</worldbody></mujoco>")


def _frame(cfg: LidarConfig, R: np.ndarray, origin: np.ndarray):
    m = _room_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    n = m.ngeom
    lidar = Lidar(
        cfg,
        m,
        0.005,
        np.random.default_rng(0),
        np.full(n, class_id("wall")),
        np.arange(n),
        np.full(n, 0.5),
        np.ones(6, np.uint8),
    )
    frame = None
    t = 0
    while frame is None:
        frame = lidar.cast_slice(d, t, origin, R)
        t += lidar.slice_ns
    return frame


def _analytic_range(dirs_w: np.ndarray, origin: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        bound = np.where(dirs_w > 0, ROOM - origin, -ROOM - origin)
        t = bound / dirs_w
    t[~np.isfinite(t) | (t <= 0)] = np.inf
    return t.min(axis=1)


def test_lidar_box_room_matches_analytic_ranges():
    cfg = LidarConfig(noise_enabled=False)
    origin = np.array([0.7, -0.4, 0.3])
    R = rpy_to_mat((0.05, -0.1, 0.6))
    f = _frame(cfg, R, origin)
    assert f.xyz.shape[0] == 20_000  # closed room: every ray of the 0.1 s frame returns
    rng = np.linalg.norm(f.xyz.astype(np.float64), axis=1)
    dirs_l = f.xyz / rng[:, None]
    expected = _analytic_range(dirs_l @ R.T, origin)
    np.testing.assert_allclose(rng, expected, atol=2e-5, rtol=1e-5)
    el = np.degrees(np.arcsin(dirs_l[:, 2]))
    assert el.min() >= -7.0 - 1e-3 and el.max() <= 52.0 + 1e-3
    assert el.min() < -6.5 and el.max() > 51.5
    az = np.arctan2(dirs_l[:, 1], dirs_l[:, 0])
    assert np.histogram(az, bins=36)[0].min() > 400  # full 360 deg coverage
    assert np.all(np.diff(f.time_offset_s) >= 0) and f.time_offset_s.max() < 0.1
    assert np.all(f.intensity > 0) and np.all(f.intensity <= 255)


def test_lidar_noise_and_non_repetitive_pattern():
    origin, R = np.zeros(3), np.eye(3)
    f = _frame(LidarConfig(range_noise_std_m=0.02), R, origin)
    rng = np.linalg.norm(f.xyz.astype(np.float64), axis=1)
    err = rng - _analytic_range(f.xyz / rng[:, None], origin)
    assert 0.017 < np.std(err) < 0.023 and abs(np.mean(err)) < 0.002
    from stack.drivers.sim.lidar import pattern_directions

    cfg = LidarConfig()
    a, b = pattern_directions(cfg, 0, 20_000), pattern_directions(cfg, 20_000, 20_000)
    assert np.abs(a[:, 2] - b[:, 2]).mean() > 0.05  # the next frame fills other elevations


def test_imu_integration_reproduces_ground_truth_pose():
    sc = scenario("aggressive_turns", crowd=CrowdConfig(count=0))
    sim = Simulator(sc, robot(lidar=False, noise=False))
    r_bi = np.asarray(sim.robot_cfg.imu.extrinsics.xyz_m)
    g = np.array([0.0, 0.0, -sim.robot_cfg.imu.gravity_mps2])
    p_b, R, v_b, w_b = sim._base_state()
    p = p_b + R @ r_bi
    v = v_b + R @ np.cross(w_b, r_bi)
    dt = sim.dt_ns * 1e-9
    for k in range(160):  # 8 s of the zigzag route: accelerations, 1.5 m/s, sharp turns
        tick = sim.step(sim.route_command())
        for a, w in zip(tick.imu.accel_mps2, tick.imu.gyro_radps, strict=True):
            v = v + (R @ a + g) * dt
            p = p + v * dt
            th = np.linalg.norm(w) * dt
            if th > 0:
                kx = w * dt / th
                K = np.array([[0, -kx[2], kx[1]], [kx[2], 0, -kx[0]], [-kx[1], kx[0], 0]])
                R = R @ (np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K)
        if k == 0:
            assert tick.imu.stamp_ns.tolist() == list(range(5_000_000, 50_000_001, 5_000_000))
    od = tick.odom
    R_gt = quat_to_mat(od.quat_wxyz)
    p_gt = od.position_m + R_gt @ r_bi
    travelled = np.linalg.norm(od.position_m[:2] - sim.start_xy)
    assert travelled > 3.0
    assert np.linalg.norm(p - p_gt) < 0.05
    yaw_err = np.arctan2(R[1, 0], R[0, 0]) - np.arctan2(R_gt[1, 0], R_gt[0, 0])
    assert abs(np.arctan2(np.sin(yaw_err), np.cos(yaw_err))) < 1e-3
    # at rest at the start the accelerometer reads +g along imu z
    sim2 = Simulator(sc, robot(lidar=False, noise=False))
    acc = sim2.step(None).imu.accel_mps2
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, 9.81], atol=0.05)


def test_camera_ground_truth():
    sc = scenario("empty_street", crowd=CrowdConfig(count=0))
    sim = Simulator(sc, robot(lidar=False, camera=True))
    tick = sim.step(None)
    sim.close()
    assert len(tick.camera) == 1
    f = tick.camera[0]
    assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
    classes = set(np.unique(f.semantic).tolist())
    assert {class_id("sidewalk"), class_id("sky")} <= classes
    ground = np.isin(f.semantic, [class_id("sidewalk"), class_id("road"), class_id("grass")])
    assert np.isfinite(f.depth_m[ground]).all() and np.isinf(f.depth_m[f.semantic == 19]).all()
    # the bottom row sees the ground close in front of the robot
    assert np.nanmax(np.where(ground[-1], f.depth_m[-1], np.nan)) < 2.0
    K = sim.camera_info().K
    assert K[2] == 79.5 and K[5] == 59.5 and abs(K[0] - 60 / np.tan(np.radians(30))) < 1e-9


def test_camera_depth_sensor_sees_the_ground_at_its_true_depth():
    sc = scenario("empty_street", crowd=CrowdConfig(count=0))
    rb = robot(lidar=False, camera=True)
    sim = Simulator(sc, rb)
    f = sim.step(None).camera[0]
    sim.close()
    d, truth = f.depth_sensor_m, f.depth_m
    assert d.shape == truth.shape and d.dtype == np.float32
    cam = rb.camera
    # the bottom row's centre looks at the flat sidewalk: z-depth h cos(a) / sin(pitch + a)
    h_px = cam.height_px
    fy = (h_px / 2) / np.tan(np.radians(cam.fov_y_deg / 2))
    a = np.arctan((h_px - 1 - (h_px / 2 - 0.5)) / fy)
    pitch, height = cam.extrinsics.rpy_rad[1], cam.extrinsics.xyz_m[2]
    expected = height * np.cos(a) / np.sin(pitch + a)
    centre = d[-1, cam.width_px // 2 - 1 : cam.width_px // 2 + 1]
    np.testing.assert_allclose(centre, expected, rtol=0.01)
    # sky and beyond the range: no depth; in range: the truth within the noise
    sky = f.semantic == class_id("sky")
    assert sky.any() and np.isnan(d[sky]).all()
    inside = np.isfinite(truth) & (truth >= cam.depth.min_range_m) & (truth <= 5.0)
    assert inside.mean() > 0.2 and np.isfinite(d[inside]).all()
    err = np.abs(d[inside] - truth[inside]) / truth[inside] ** 2
    assert 0 < np.median(err) < 2 * cam.depth.noise_std_at_1m_m
    far = np.isfinite(truth) & (truth > cam.depth.max_range_m)
    assert far.any() and np.isnan(d[far]).all()


def test_stereo_depth_noise_grows_with_the_square_of_the_depth():
    cfg = DepthConfig(min_range_m=0.5, max_range_m=6.0, noise_std_at_1m_m=0.002)
    rng = np.random.default_rng(1)
    for z in (1.0, 2.0, 4.0):
        out = stereo_depth(np.full((200, 200), z, np.float32), cfg, rng)
        assert abs(float(np.mean(out)) - z) < 0.002 * z * z * 0.05
        np.testing.assert_allclose(np.std(out), 0.002 * z * z, rtol=0.05)
    img = np.array([[0.3, 1.0, 7.0, np.inf]], np.float32)
    out = stereo_depth(img, cfg, rng)
    assert np.isnan(out[0, [0, 2, 3]]).all() and np.isfinite(out[0, 1])
    exact = stereo_depth(img, cfg.model_copy(update={"noise_std_at_1m_m": 0.0}), rng)
    assert exact[0, 1] == 1.0
    with pytest.raises(ValueError, match="min_range_m"):
        DepthConfig(min_range_m=3.0, max_range_m=2.0)


def test_tf_static_and_sim_config_checks():
    sc = scenario("empty_street", sim=SimConfig(control_dt_s=0.05), start=StartConfig())
    sim = Simulator(sc, robot(lidar=False))
    tfs = {t.child: t for t in sim.tf_static()}
    assert set(tfs) == {"lidar", "imu", "camera_optical"}
    q = np.array(tfs["camera_optical"].quat_wxyz)
    z_opt = quat_to_mat(q)[:, 2]
    assert z_opt[0] > 0.95 and z_opt[2] < 0  # optical axis forward, tilted down


def test_start_views_turn_the_robot_on_the_spot(tmp_path) -> None:
    """The demo's red door is ahead of its start: in view at heading 0, out of view turned
    round (180 deg), and the two frames see the same ground from the same place."""
    from stack.drivers.sim.classes import class_id
    from stack.drivers.sim.first_frames import start_views

    v = start_views(["demo_red_door"], tmp_path, [0.0, 180.0])["demo_red_door"]
    assert v["rgb"].shape[0] == 2 and v["semantic"].shape == v["rgb"].shape[:3]
    door = v["semantic"] == class_id("door")
    assert door[0].mean() > 0.05 and door[1].mean() < 0.001
    assert not np.array_equal(v["rgb"][0], v["rgb"][1])
