"""LiDAR-to-camera projection, pose interpolation, and the KITTI calibration check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from planning.projection import (
    CameraModel,
    PoseBuffer,
    PoseBufferConfig,
    ProjectionConfig,
    behind_moving,
    decompose_projection,
    invert_se3,
    label_points,
    overlay_depth,
    project_points,
)
from stack.paths import data_root

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
# camera_optical <- base_link: optical z = base x, optical x = -base y, optical y = -base z.
R_CB = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
NO_OCC = ProjectionConfig(occlusion_check=False)


def _se3(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_project_hand_case_and_masks() -> None:
    T = _se3(R_CB, [0, 0, 0])
    pts = np.array(
        [
            [5.0, 0.0, 0.0],  # straight ahead: principal point
            [5.0, 1.0, -0.5],  # left and down: u < cx, v > cy
            [-5.0, 0.0, 0.0],  # behind
            [1.0, 5.0, 0.0],  # far outside the image to the left
        ]
    )
    p = project_points(pts, K, T, 640, 480, NO_OCC)
    np.testing.assert_allclose(p.uv[0], [320, 240])
    np.testing.assert_allclose(p.uv[1], [320 - 100, 240 + 50])
    np.testing.assert_allclose(p.depth_m[:2], [5, 5])
    assert p.valid.tolist() == [True, True, False, False]


def test_occluded_points_are_masked() -> None:
    T = _se3(R_CB, [0, 0, 0])
    pts = np.array([[3.0, 0.0, 0.0], [10.0, -0.01, 0.0], [10.0, 2.0, 0.0]])
    p = project_points(pts, K, T, 640, 480, ProjectionConfig())
    assert p.valid.tolist() == [True, False, True]


def test_points_behind_a_walker_in_the_image_take_no_label() -> None:
    """Ground returns behind a walker project onto his legs, below the beams that hit him."""
    T = _se3(R_CB, [0, 0, 0])  # the camera 0.6 m above the ground (z = -0.6)
    torso = np.column_stack([np.full(5, 5.0), np.zeros(5), np.linspace(-0.2, 0.6, 5)])
    others = np.array(
        [
            [6.5, 0.0, -0.6],  # ground 1.5 m behind him: on his legs in the image
            [5.1, 0.05, -0.45],  # his shin, not taken for him by the tracker
            [3.0, 0.0, -0.6],  # ground in front of him, in his column
            [6.5, 2.0, -0.6],  # ground behind him, well beside him
        ]
    )
    pts = np.vstack([torso, others])
    moving = np.r_[np.ones(5, bool), np.zeros(4, bool)]
    cfg = ProjectionConfig()
    p = project_points(pts, K, T, 640, 480, cfg)
    assert p.valid[5:].all()  # the block z-buffer sees nothing in front of any of them
    shadow = behind_moving(p, moving, 640, 480, cfg)
    assert shadow.tolist() == [False] * 5 + [True, True, False, False]
    off = cfg.model_copy(update={"moving_shadow_tolerance_m": None})
    assert not behind_moving(p, moving, 640, 480, off).any()
    assert not behind_moving(p, np.zeros(9, bool), 640, 480, cfg).any()


def test_label_points_samples_images_at_any_resolution() -> None:
    cam = CameraModel.from_camera_info(K.ravel(), 640, 480, _se3(R_CB, [0, 0, 0]))
    pose = _se3(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 2.0, 0.0])
    # A point 5 m ahead of a robot at (1, 2) facing +y.
    pts = np.array([[1.0, 7.0, 0.0], [1.0, -3.0, 0.0]])
    free = np.zeros((240, 320), np.float32)
    free[119:122, 159:162] = 0.8  # principal point at half resolution
    labels = np.full((480, 640), 7, np.uint8)
    sem = label_points(pts, cam, pose, free_prob_image=free, label_image=labels, cfg=NO_OCC)
    assert sem.free_prob[0] == pytest.approx(0.8)
    assert sem.label[0] == 7
    assert np.isnan(sem.free_prob[1]) and sem.label[1] == -1 and sem.instance[1] == 0


def test_pose_buffer_interpolates_se3_and_reports_staleness() -> None:
    buf = PoseBuffer(PoseBufferConfig(capacity=4, max_extrapolation_ns=10, stale_after_ns=100))
    assert buf.interpolate(0) is None and buf.is_stale(0)
    R1 = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    for i in range(6):  # overfill the ring: only the last 4 stay
        buf.push(1000 * i, _se3(np.eye(3) if i < 5 else R1, [float(i), 0, 0]))
    assert len(buf) == 4 and buf.latest_stamp_ns == 5000
    assert not buf.push(4000, np.eye(4))  # out of order: dropped
    T = buf.interpolate(4500)
    yaw = Rotation.from_matrix(T[:3, :3]).as_euler("zyx", degrees=True)[0]
    assert yaw == pytest.approx(45.0, abs=1e-6)
    np.testing.assert_allclose(T[:3, 3], [4.5, 0, 0])
    np.testing.assert_allclose(buf.interpolate(2250)[:3, 3], [2.25, 0, 0])
    assert buf.interpolate(5005) is not None and buf.interpolate(5100) is None
    assert buf.interpolate(1000) is None  # fell out of the ring
    assert not buf.is_stale(5050) and buf.is_stale(5200)


def test_invert_and_decompose() -> None:
    T = _se3(Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix(), [1, 2, 3])
    np.testing.assert_allclose(invert_se3(T) @ T, np.eye(4), atol=1e-12)
    P = K @ np.hstack([np.eye(3), [[0.5], [0.1], [0.0]]])
    K2, Tt = decompose_projection(P)
    np.testing.assert_allclose(K2, K)
    np.testing.assert_allclose(Tt[:3, 3], [0.5, 0.1, 0.0])


def _kitti():
    folder = data_root() / "lidar" / "kitti_object_000008"
    if not (folder / "calib.npz").exists():
        pytest.skip(f"KITTI object frame not found in {folder} (set CURBSIDE_DATA)")
    calib = dict(np.load(folder / "calib.npz"))
    pts = np.fromfile(folder / "000008.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    return folder, calib, pts


def test_kitti_projection_matches_calibration(tmp_path) -> None:
    folder, calib, pts = _kitti()
    from matplotlib import image as mpimg

    img = mpimg.imread(folder / "000008.png")
    h, w = img.shape[:2]
    K2, T_cam2_rect = decompose_projection(calib["P_CAM2"])
    T_cam_velo = T_cam2_rect @ calib["R0_rect"] @ calib["Tr_velo_to_cam"]
    # The base frame is the Velodyne and the robot sits at the map origin.
    cam = CameraModel(K2, w, h, T_cam_velo)
    sem = label_points(pts, cam, np.eye(4), cfg=NO_OCC)
    proj = sem.projection
    ref = np.hstack([pts, np.ones((len(pts), 1))]) @ calib["lidar2img_CAM2"].T
    ref_uv = ref[:, :2] / ref[:, 2:3]
    err = np.abs(proj.uv - ref_uv).max()
    assert err < 0.05, f"max pixel error {err}"
    np.testing.assert_allclose(T_cam_velo[:3, :3], calib["lidar2cam_CAM2"][:3, :3], atol=1e-6)
    assert proj.valid.all(), f"{(~proj.valid).sum()} points outside the image"
    over = overlay_depth((img * 255).astype(np.uint8), proj, radius_px=2)
    out = tmp_path / "kitti_overlay.png"
    mpimg.imsave(out, over)
    assert out.stat().st_size > 10_000
    assert over.shape == (h, w, 3) and (over != (img[..., :3] * 255).astype(np.uint8)).any()


def test_pose_interpolation_matches_scipy_slerp() -> None:
    from scipy.spatial.transform import Rotation, Slerp

    rng = np.random.default_rng(8)
    buf = PoseBuffer()
    rots = Rotation.from_rotvec(rng.normal(size=(20, 3)) * 1.5)
    for k in range(20):
        T = np.eye(4)
        T[:3, :3] = rots[k].as_matrix()
        T[:3, 3] = rng.normal(size=3)
        buf.push(k * 10_000_000, T)
    q = rng.integers(0, 190_000_000, 50)
    ref = Slerp(np.arange(20) * 10_000_000.0, rots)(q.astype(float)).as_matrix()
    R, _ = buf.interpolate_many(q)
    np.testing.assert_allclose(R, ref, atol=1e-9)
    for i in range(5):
        np.testing.assert_allclose(buf.interpolate(int(q[i]))[:3, :3], ref[i], atol=1e-9)
