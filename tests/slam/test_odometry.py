"""KISS-ICP odometry core: timestamp guard, real-data registration and deskew."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from slam import synthetic as sy
from slam.odometry import (
    LidarOdometry,
    OdometryConfig,
    orthonormalize,
    point_to_plane_information,
    safe_point_times,
    se3_exp,
    se3_log,
)
from stack.paths import data_root


def _lidar(name: str):
    path = data_root() / "lidar" / name
    if not path.exists():
        pytest.skip(f"real LiDAR sample {path} absent (set CURBSIDE_DATA)")
    return path


def _errors(est: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(gt) @ est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(se3_log(E)[:3])))


def test_safe_point_times_rejects_unusable() -> None:
    assert safe_point_times(np.full(10, 0.05), 10).size == 0
    assert safe_point_times(np.arange(5.0), 10).size == 0
    assert safe_point_times(np.array([0.0, np.nan, 0.1]), 3).size == 0
    assert safe_point_times(None, 3).size == 0
    assert safe_point_times(np.linspace(0, 0.1, 10), 10).size == 10


def test_equal_timestamps_do_not_abort_the_process() -> None:
    # kiss-icp aborts the interpreter on all-equal times: run it in a child to prove the guard.
    code = (
        "import numpy as np\n"
        "from slam.odometry import LidarOdometry, OdometryConfig\n"
        "rng = np.random.default_rng(0)\n"
        "pts = rng.uniform(-20, 20, (3000, 3))\n"
        "o = LidarOdometry(OdometryConfig())\n"
        "o.register(pts, np.linspace(0, 0.1, 3000), 0.1)\n"
        "r = o.register(pts, np.full(3000, 0.05), 0.1)\n"
        "assert r.ok and not r.deskewed_with_times\n"
        "r = o.register(pts, np.zeros(3000), 0.1, scan_motion=np.eye(4) * 1.0000001)\n"
        "print('alive')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "alive" in out.stdout


def test_orthonormalize_fixes_float32_rotations() -> None:
    R = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix().astype(np.float32)
    T = np.eye(4)
    T[:3, :3] = R
    Q = orthonormalize(T)
    assert np.abs(Q[:3, :3] @ Q[:3, :3].T - np.eye(3)).max() < 1e-12
    assert np.abs(Q[:3, :3] - R).max() < 1e-6
    assert np.array_equal(orthonormalize(np.full((4, 4), np.nan)), np.eye(4))


def test_kitti00_frames_0_1_registration() -> None:
    d = np.load(_lidar("kitti00_frames_0_1.npz"))
    gt = np.linalg.inv(d["pose0_velo"]) @ d["pose1_velo"]
    odo = LidarOdometry(OdometryConfig())
    assert odo.register(d["scan0"], None, 0.1).ok
    res = odo.register(d["scan1"], None, 0.1)
    t_err, r_err = _errors(res.pose, gt)
    # Measured 0.167 m / 0.13 deg of a 0.86 m motion: two-scan point-to-point ICP with an
    # identity guess under-estimates the forward motion; far below the 0.86 m of no registration.
    assert t_err < 0.25
    assert r_err < 0.3
    assert res.pose[0, 3] > 0.6


def test_argoverse2_sweep_pair_registration() -> None:
    d = np.load(_lidar("av2_sweeps_pair.npz"))
    gt = np.linalg.inv(d["pose0_city_ego"]) @ d["pose1_city_ego"]
    dt = (int(d["stamp1_ns"]) - int(d["stamp0_ns"])) * 1e-9
    odo = LidarOdometry(OdometryConfig())
    odo.register(d["scan0"][:, :3], d["offset_ns0"] * 1e-9, dt)
    res = odo.register(d["scan1"][:, :3], d["offset_ns1"] * 1e-9, dt)
    assert res.deskewed_with_times
    t_err, r_err = _errors(res.pose, gt)
    assert t_err < 0.08  # measured 0.048 m of a 6.6 cm motion
    assert r_err < 0.2


def _fit(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def _kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    R, t = _fit(A, B)
    return np.linalg.norm(A @ R.T + t - B, axis=1)


@pytest.mark.parametrize("i", [0, 1, 2])
def test_newer_college_deskew_matches_reference(i: int) -> None:
    """With the scan's motion (fitted on 3000 points), our deskew reproduces the reference.

    The reference clouds are in the Ouster sensor frame (180 deg about z) at another reference
    time, so both clouds are compared after one best rigid fit.
    """
    folder = _lidar("newer_college_06")
    raw = np.fromfile(folder / f"raw_0{i}.bin", np.float32).reshape(-1, 3).astype(float)
    t = np.fromfile(folder / f"times_0{i}.bin", np.float32).astype(float)
    ref = np.fromfile(folder / f"deskewed_0{i}.bin", np.float32).reshape(-1, 3).astype(float)
    s = (t - t.min()) / (t.max() - t.min())
    sub = np.random.default_rng(0).choice(len(raw), 3000, replace=False)

    def resid(x: np.ndarray) -> np.ndarray:
        D = Rotation.from_rotvec(np.outer(s[sub] - 1, x[:3])).apply(raw[sub])
        D = D + np.outer(s[sub] - 1, x[3:6])
        return (Rotation.from_rotvec(x[6:9]).apply(D) + x[9:] - ref[sub]).ravel()

    R0, t0 = _fit(raw, ref)
    x0 = np.r_[np.zeros(6), Rotation.from_matrix(R0).as_rotvec(), t0]
    xi = least_squares(resid, x0, loss="soft_l1", f_scale=0.05).x[:6]
    odo = LidarOdometry(OdometryConfig(min_range_m=0.0, max_range_m=500.0))
    res = odo.register(raw, t, 0.1, scan_motion=se3_exp(xi))
    assert len(res.deskewed) == len(raw)
    ours = np.median(_kabsch(res.deskewed, ref))
    before = np.median(_kabsch(raw, ref))
    assert ours < 0.06  # measured 0.041, 0.007, 0.029 m
    assert ours < 0.3 * before  # raw: 0.22, 0.23, 0.68 m


def test_information_is_weak_along_a_corridor() -> None:
    traj = sy.unicycle(lambda t: 0 * t, lambda t: 0 * t, 1.0)
    pts, _ = sy.scan_at(traj, sy.corridor_boxes(), 0.0, 6000)
    info, degeneracy = point_to_plane_information(pts, OdometryConfig(voxel_size_m=0.5))
    assert degeneracy < 0.15  # the end wall behind the start still constrains x a little
    assert info[3, 3] < 0.2 * info[4, 4]  # x (along the corridor) vs y (across it)
    traj_pts, _ = sy.scan_at(traj, sy.campus_boxes(0), 0.0, 6000)
    _, d2 = point_to_plane_information(traj_pts, OdometryConfig())
    assert d2 > 3 * degeneracy


def test_predicted_threshold_follows_the_prediction_corrections() -> None:
    """With an IMU guess the ICP threshold leaves KISS-ICP's initial 2 m (6 m correspondences).

    KISS-ICP's adaptive threshold only counts corrections above ``min_motion_th_m``; a good
    prediction never has one, so before this the threshold stayed at 2 m for a whole run.
    """
    traj = sy.unicycle(lambda t: 1.0 + 0 * t, lambda t: 0.3 + 0 * t, 3.0)
    boxes = sy.campus_boxes(0)
    odo = LidarOdometry(OdometryConfig(max_num_threads=1))
    assert odo.predicted_threshold() == odo.cfg.initial_threshold_m
    rng = np.random.default_rng(0)
    thresholds = []
    for k in range(12):
        pts, tt = sy.scan_at(traj, boxes, k * 0.1, 3000, frame_index=k)
        T = traj.pose(k * 0.1 + tt.max())[0]
        noisy = T.copy()
        noisy[:3, 3] += rng.normal(0, 0.02, 3)  # a prediction good to ~2 cm
        rel = np.linalg.inv(traj.pose(k * 0.1)[0]) @ T
        res = odo.register(pts, tt, 0.1, initial_guess=noisy, scan_motion=rel, predicted=True)
        assert res.ok
        thresholds.append(res.threshold_m)
        assert np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 0.1
    assert thresholds[1] == odo.cfg.initial_threshold_m  # no predicted correction yet
    # the RMS of the corrections: ~2 cm translation plus the rotation arc at max range
    assert odo.cfg.predicted_min_threshold_m <= thresholds[-1] < 0.6, thresholds
    # the constant-velocity model's threshold was left alone
    assert odo._threshold._compute_threshold() == pytest.approx(odo.cfg.initial_threshold_m)


def test_predicted_registration_runs_point_to_point_only_when_planes_jump() -> None:
    """From an IMU guess only point-to-plane runs; a guess the planes pull far from (over
    ``predicted_point_to_point_gate_m``) runs KISS-ICP's point-to-point step after all."""
    traj = sy.unicycle(lambda t: 1.0 + 0 * t, lambda t: 0.3 + 0 * t, 3.0)
    boxes = sy.campus_boxes(0)
    odo = LidarOdometry(OdometryConfig(max_num_threads=1))
    rng = np.random.default_rng(1)
    for k in range(10):
        pts, tt = sy.scan_at(traj, boxes, k * 0.1, 8000, frame_index=k)
        T = traj.pose(k * 0.1 + tt.max())[0]
        noisy = T.copy()
        noisy[:3, 3] += rng.normal(0, 0.01, 3)  # a prediction good to ~1 cm
        rel = np.linalg.inv(traj.pose(k * 0.1)[0]) @ T
        res = odo.register(pts, tt, 0.1, initial_guess=noisy, scan_motion=rel, predicted=True)
        assert res.ok and np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 0.05  # measured 1.5 cm
    assert odo.point_to_point_fallbacks == 0
    pts, tt = sy.scan_at(traj, boxes, 1.0, 8000, frame_index=10)
    T = traj.pose(1.0 + tt.max())[0]
    bad = T.copy()
    bad[:3, 3] += (0.4, -0.3, 0.0)  # a prediction 0.5 m off
    rel = np.linalg.inv(traj.pose(1.0)[0]) @ T
    res = odo.register(pts, tt, 0.1, initial_guess=bad, scan_motion=rel, predicted=True)
    assert odo.point_to_point_fallbacks == 1
    assert np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 0.1
