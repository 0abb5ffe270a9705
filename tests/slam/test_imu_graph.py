"""IMU graph core: gravity-aligned start, fusion of IMU and relative poses."""

from __future__ import annotations

import numpy as np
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
        assert np.linalg.norm(mid[:3, 3] - traj.pose(t1 + 0.05)[0][:3, 3]) < 0.4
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
