"""IMU graph core: gravity-aligned start, fusion of IMU and relative poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam import synthetic as sy
from slam.imu_graph import ImuGraph, ImuGraphConfig, ImuSample, static_init


def test_static_init_aligns_gravity() -> None:
    R_true = Rotation.from_euler("xyz", [0.1, -0.15, 0.0]).as_matrix()
    f = R_true.T @ np.array([0, 0, 9.80665])
    rng = np.random.default_rng(0)
    samples = [
        ImuSample(i * 0.005, f + rng.normal(0, 0.02, 3), np.array([0.01, 0, 0])) for i in range(200)
    ]
    R, gb, static = static_init(samples, ImuGraphConfig())
    assert static
    assert np.allclose(gb, [0.01, 0, 0], atol=1e-3)
    assert np.allclose(R @ f / 9.80665, [0, 0, 1], atol=5e-3)


def _samples(traj: sy.Trajectory) -> list[ImuSample]:
    t, a, g = sy.imu_samples(traj)
    return [ImuSample(float(t[i]), a[i], g[i]) for i in range(len(t))]


def test_graph_fuses_imu_and_noisy_relative_poses() -> None:
    traj = sy.unicycle(lambda t: 1.0 + 0 * t, lambda t: 0.8 * np.sin(t), 8.0)
    imu = _samples(traj)
    g = ImuGraph()
    P0 = traj.pose(0.0)[0]
    g.initialize(0.0, P0, np.array([1.0, 0.0, 0.0]), velocity_sigma_mps=0.05)
    rng = np.random.default_rng(1)
    info = np.diag([1e4] * 3 + [2.5e3] * 3)  # rotation well known, translation 2 cm
    chain = P0.copy()
    for k in range(1, 70):
        t0, t1 = (k - 1) * 0.1, k * 0.1
        rel = np.linalg.inv(traj.pose(t0)[0]) @ traj.pose(t1)[0]
        rel[:3, 3] += rng.normal(0, 0.02, 3)
        chain = chain @ rel
        assert g.add_keyframe(t1, imu, rel, info)
        # the IMU-rate output is propagated from the optimised state
        mid = g.predict(imu, t1 + 0.05).pose().matrix()
        # (measured max 0.393 m with a Gaussian ICP factor, 0.400 m with the Huber kernel:
        # on exactly Gaussian relative poses the kernel costs a little efficiency)
        assert np.linalg.norm(mid[:3, 3] - traj.pose(t1 + 0.05)[0][:3, 3]) < 0.42
    err = np.linalg.norm(g.pose_matrix()[:3, 3] - traj.pose(6.9)[0][:3, 3])
    err_chain = np.linalg.norm(chain[:3, 3] - traj.pose(6.9)[0][:3, 3])
    # the noisy relative poses alone drift; fused with the (biased) IMU it is no worse
    # (measured 0.27 m fused vs 0.32 m for the chain of relative poses)
    assert err < err_chain, (err, err_chain)
    assert err < 0.35
    assert np.all(np.isfinite(g.covariance))


def test_gap_in_imu_deactivates_graph() -> None:
    traj = sy.unicycle(lambda t: 1.0 + 0 * t, lambda t: 0 * t, 3.0)
    imu = [s for s in _samples(traj) if not 1.0 < s.t_s < 1.5]
    g = ImuGraph()
    g.initialize(0.9, traj.pose(0.9)[0], np.array([1.0, 0, 0]))
    assert not g.add_keyframe(1.6, imu, np.eye(4), np.eye(6))
    assert not g.active


def test_graph_stays_up_across_reanchoring() -> None:
    """15 s of keyframes through six ISAM2 epochs: no failure, the state stays right.

    Before: gtsam's IncrementalFixedLagSmoother (and ISAM2 with Cholesky) raised
    IndeterminantLinearSystem at the first marginalised or re-anchored keyframe.
    """
    traj = sy.unicycle(lambda t: 1.0 + 0 * t, lambda t: 0.5 * np.sin(t), 16.0)
    imu = _samples(traj)
    g = ImuGraph(ImuGraphConfig(window_keyframes=25))
    g.initialize(0.0, traj.pose(0.0)[0], np.array([1.0, 0.0, 0.0]))
    info = np.diag([1e4] * 3 + [2.5e3] * 3)
    for k in range(1, 150):
        t0, t1 = (k - 1) * 0.1, k * 0.1
        rel = np.linalg.inv(traj.pose(t0)[0]) @ traj.pose(t1)[0]
        assert g.add_keyframe(t1, imu, rel, info), k
    assert g.active and g.k == 149
    # 15 m with a biased IMU (5 cm/s^2) and 2 cm relative-pose noise: measured 0.10 m
    assert np.linalg.norm(g.pose_matrix()[:3, 3] - traj.pose(14.9)[0][:3, 3]) < 0.2
    v_true = traj.pose(14.9)[0][:3, :3] @ np.array([1.0, 0.0, 0.0])
    assert np.linalg.norm(np.asarray(g.state.velocity()) - v_true) < 0.05
    assert np.all(np.isfinite(g.covariance)) and np.all(np.diag(g.covariance) > 0)


def test_icp_outlier_is_down_weighted_against_the_imu() -> None:
    """An ICP relative pose 0.5 m off while the IMU says "standing still" barely moves the pose.

    The case measured on the synthetic S-turns: while the local map is young, KISS-ICP slipped
    by up to 0.6 m per scan with an information matrix claiming 4 cm; the Huber kernel on the
    between-factor keeps such a scan from dragging the fused pose.
    """
    traj = sy.unicycle(lambda t: 0 * t, lambda t: 0 * t, 3.0)
    imu = _samples(traj)
    info = np.diag([3.6e4] * 3 + [600.0] * 3)  # what the registration claimed: 4 cm, 0.3 deg
    slip = np.eye(4)
    slip[0, 3] = 0.5
    moved = {}
    for name, k in (("huber", ImuGraphConfig().icp_huber_k), ("gaussian", 1e9)):
        g = ImuGraph(ImuGraphConfig(icp_huber_k=k))
        g.initialize(0.0, np.eye(4), np.zeros(3))
        for i in range(1, 10):
            assert g.add_keyframe(i * 0.1, imu, np.eye(4), info)
        assert g.add_keyframe(1.0, imu, slip, info)
        moved[name] = abs(g.pose_matrix()[0, 3])
    # measured 0.11 m with the kernel against 0.38 m for a Gaussian factor
    assert moved["huber"] < 0.5 * moved["gaussian"], moved


def _yaw_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(abs(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).as_rotvec()[2])))


def test_icp_poses_from_the_origin_keep_the_heading_across_epochs() -> None:
    """Scan-to-map ICP poses, each with its own independent error (as registrations against one
    local map have), given relative to the graph's origin: the fused heading stays as good as
    one registration through many epochs and turns, where the same poses chained scan to scan
    sum one error per keyframe (the case of the simulated campus loop: 1.9 deg of yaw drift
    with scan-to-scan factors, 0.1 deg for the ICP alone).
    """
    traj = sy.unicycle(lambda t: 1.0 + 0 * t, lambda t: 1.2 * np.sin(0.8 * t), 21.0)
    imu = _samples(traj)
    rng = np.random.default_rng(3)
    info = np.diag([(1 / np.radians(0.15)) ** 2] * 3 + [1 / 0.03**2] * 3)
    icp = []
    for k in range(200):
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(0.15), 3)).as_matrix()
        E[:3, 3] = rng.normal(0, 0.03, 3)
        icp.append(traj.pose(k * 0.1)[0] @ E)
    errors = {}
    for name in ("origin", "chained"):
        g = ImuGraph(ImuGraphConfig(window_keyframes=20))
        g.initialize(0.0, icp[0], np.array([1.0, 0.0, 0.0]))
        for k in range(1, 200):
            if name == "origin":
                ref = g.origin
                rel = np.linalg.inv(icp[0]) @ icp[k]
            else:
                ref = None
                rel = np.linalg.inv(icp[k - 1]) @ icp[k]
            assert g.add_keyframe(k * 0.1, imu, rel, info, reference_k=ref), (name, k)
        assert g.origin == 0  # kept through nine re-anchorings
        errors[name] = _yaw_error_deg(g.pose_matrix(), traj.pose(19.9)[0])
    # measured: 0.18 deg from the origin, 0.73 deg chained
    assert errors["origin"] < 0.3, errors
    assert errors["origin"] < 0.5 * errors["chained"], errors


def test_imu_rate_output_gives_the_body_rate_less_the_gyro_bias() -> None:
    """The IMU-rate output's angular rate (what /odom's twist carries) is the newest gyro
    sample less the estimated bias, rotated from the IMU into base_link."""
    from slam.core import ImuRateOutput

    yaw90 = np.eye(4)
    yaw90[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    for T_base_imu, want in ((None, [0.0, 0.1, 0.5]), (yaw90, [-0.1, 0.0, 0.5])):
        g = ImuGraph()
        if T_base_imu is not None:
            g.set_body_p_sensor(T_base_imu)
        g.initialize(0.0, np.eye(4), np.zeros(3), velocity_sigma_mps=0.05)
        g.bias = _gyro_bias([0.0, 0.0, 0.02])
        out = ImuRateOutput(g, [], np.eye(6))
        np.testing.assert_array_equal(out.angular_velocity(), np.zeros(3))
        f = np.array([0.0, 0.0, 9.80665])
        for k in range(1, 5):
            assert out.add_imu(0.005 * k, f, np.array([0.0, 0.1, 0.52]), 0.1)
        np.testing.assert_allclose(out.angular_velocity(), want, atol=1e-12)
        # a sample out of order changes nothing
        assert not out.add_imu(0.001, f, np.zeros(3), 0.1)
        np.testing.assert_allclose(out.angular_velocity(), want, atol=1e-12)


def _gyro_bias(gyro):
    import gtsam

    return gtsam.imuBias.ConstantBias(np.zeros(3), np.asarray(gyro, float))


def _spin_up_samples(arm: np.ndarray, rate_radps: float, ramp_s: float, end_s: float):
    """A robot turning on the spot about base_link's z (level ground), from rest to
    ``rate_radps`` over ``ramp_s``: the specific force of an IMU at ``arm`` (base_link, no
    rotation against it) holds the tangential and the centripetal acceleration of its arm."""
    out = []
    for i in range(round(end_s / 0.005) + 1):
        t = i * 0.005
        w = rate_radps * min(t / ramp_s, 1.0)
        alpha = rate_radps / ramp_s if t < ramp_s else 0.0
        wz, az = np.array([0.0, 0.0, w]), np.array([0.0, 0.0, alpha])
        f = np.cross(az, arm) + np.cross(wz, np.cross(wz, arm)) + np.array([0.0, 0.0, 9.80665])
        out.append(ImuSample(t, f, wz))
    return out


def test_the_lever_arms_tangential_acceleration_is_taken_off() -> None:
    # narrow_sidewalks: turning on the spot from rest to 0.5 rad/s in 0.17 s, the IMU 0.058 m
    # off the axis read 0.19 m/s^2 of tangential acceleration, which gtsam's body_P_sensor
    # leaves in: preintegrated, base_link "moved" as the robot stood
    arm = np.array([0.05, -0.03, 0.25])
    T = np.eye(4)
    T[:3, 3] = arm
    imu = _spin_up_samples(arm, 0.5, 0.17, 0.4)
    moved = {}
    for k in (0, 2):
        g = ImuGraph(ImuGraphConfig(tangential_half_window=k))
        g.set_body_p_sensor(T)
        g.initialize(0.0, np.eye(4), np.zeros(3))
        nav = g.predict(imu, 0.4)
        moved[k] = (float(np.linalg.norm(nav.velocity())), float(np.linalg.norm(nav.position())))
        yaw = Rotation.from_matrix(nav.pose().rotation().matrix()).as_euler("zyx")[0]
        assert yaw == pytest.approx(0.5 * (0.4 - 0.17 / 2), abs=0.01)
    # uncompensated: 0.028 m/s and 9 mm; compensated: 0.0004 m/s and 0.1 mm (the ramp's ends)
    assert moved[0][0] > 0.02 and moved[0][1] > 0.006, moved
    assert moved[2][0] < 0.1 * moved[0][0] and moved[2][1] < 0.1 * moved[0][1], moved
    # an IMU at base_link, or samples too far apart to difference, are integrated as read
    g = ImuGraph()
    np.testing.assert_array_equal(g.specific_forces(imu, 5, 40), [s.accel for s in imu[5:40]])
    g.set_body_p_sensor(T)
    sparse = [imu[0], imu[20], imu[40]]
    np.testing.assert_array_equal(g.specific_forces(sparse, 0, 3), [s.accel for s in sparse])
    # a change of the roll or pitch rate (a rocking chassis) is not differenced
    rocking = [
        ImuSample(i * 0.005, imu[0].accel, np.array([0.1 * i, -0.05 * i, 0.0])) for i in range(5)
    ]
    np.testing.assert_allclose(g.specific_forces(rocking, 0, 5), [imu[0].accel] * 5)
    # the spin-up's samples: each less alpha x r, the ramp's inner ones exactly
    got = g.specific_forces(imu, 5, 30)
    want = [s.accel - np.cross([0.0, 0.0, 0.5 / 0.17], arm) for s in imu[5:30]]
    np.testing.assert_allclose(got[:-3], want[:-3], atol=1e-9)
