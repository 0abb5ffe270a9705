"""Slam restarts: the state file round-trips, and a resumed pipeline goes on in the same frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam import resume
from slam import synthetic as sy
from slam.core import SlamConfig, SlamPipeline
from slam.odometry import OdometryConfig

# drive 1.2 m/s from 1.5 s, brake to a stop at 4.0-4.5 s (as the planner does when slam dies),
# stand, then drive on from 6.0 s, turning
_SPEED_KNOTS = ([0, 1.5, 2.0, 4.0, 4.5, 6.0, 6.5, 9.0], [0, 0, 1.2, 1.2, 0, 0, 1.0, 1.0])


def _speed(t: np.ndarray) -> np.ndarray:
    return np.interp(t, *_SPEED_KNOTS)


def _yaw_rate(t: np.ndarray) -> np.ndarray:
    return np.where(t > 6.5, 0.4, 0.0)


DURATION_S = 8.5
KILL_SCAN, RESTART_SCAN = 46, 52  # killed at 4.6 s (standing), restarted 0.6 s later


def _cfg() -> SlamConfig:
    return SlamConfig(
        odometry=OdometryConfig(voxel_size_m=0.5, max_range_m=40.0, max_num_threads=1)
    )


class _Feed:
    """The synthetic drive, scan by scan, with the IMU samples up to each scan's end."""

    def __init__(self) -> None:
        self.traj = sy.unicycle(_speed, _yaw_rate, DURATION_S)
        self.boxes = sy.campus_boxes(0)
        self.ti, self.acc, self.gyr = sy.imu_samples(self.traj)

    def scan(self, p: SlamPipeline, k: int) -> tuple[object, np.ndarray]:
        ts = k * 0.1
        pts, tt = sy.scan_at(self.traj, self.boxes, ts, 3000, frame_index=k)
        t_end = ts + float(tt.max())
        for j in np.flatnonzero((self.ti > t_end - 0.1) & (self.ti <= t_end + 1e-9)):
            p.add_imu(round(self.ti[j] * 1e9), self.acc[j], self.gyr[j])
        return p.add_scan(round(ts * 1e9), pts, tt), self.traj.pose(t_end)[0]


@pytest.fixture(scope="module")
def drive() -> dict:
    f = _Feed()
    a = SlamPipeline(_cfg())
    before = []
    for k in range(KILL_SCAN + 1):
        before.append(f.scan(a, k))
    T_lidar = np.eye(4)
    T_lidar[:3, 3] = (0.12, 0.0, 0.48)
    state = resume.snapshot(a, now_wall_s=100.0, T_base_lidar=T_lidar, T_base_imu=np.eye(4))
    assert state is not None
    # the restarted process: resumed, and (for contrast) fresh
    b = SlamPipeline(_cfg())
    resume.apply_state(b, state, now_wall_s=100.6, cfg=resume.ResumeConfig())
    c = SlamPipeline(_cfg())
    after_b, after_c = [], []
    for k in range(RESTART_SCAN, int(DURATION_S * 10) - 1):
        after_b.append(f.scan(b, k))
        after_c.append(f.scan(c, k))
    return {"a": a, "state": state, "before": before, "b": after_b, "c": after_c, "pb": b}


def test_snapshot_needs_a_started_pipeline() -> None:
    assert resume.snapshot(SlamPipeline(_cfg()), 0.0) is None


def test_round_trip_and_rejections(tmp_path, drive) -> None:
    path = tmp_path / resume.FILE_NAME
    resume.save_state(path, drive["state"])
    got, why = resume.load_state(path, 101.0, 10.0)
    assert why == "" and got == drive["state"]
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed away
    old, why = resume.load_state(path, 200.0, 10.0)
    assert old is None and "saved 100.0 s ago" in why
    none, why = resume.load_state(tmp_path / "absent.json", 0.0, 10.0)
    assert none is None and "no saved state" in why
    raw = json.loads(path.read_text())
    raw["pose"][0][0] = 3.0  # not a rotation
    path.write_text(json.dumps(raw))
    bad, why = resume.load_state(path, 101.0, 10.0)
    assert bad is None and "not a rigid transform" in why
    path.write_text("{not json")
    bad, why = resume.load_state(path, 101.0, 10.0)
    assert bad is None and "unreadable" in why


def _frame_error(est: np.ndarray, gt: np.ndarray, E0: np.ndarray, G0: np.ndarray):
    """Pose error in the frame the first pipeline established (est0 ~ gt0)."""
    D = np.linalg.inv(np.linalg.inv(E0) @ est) @ (np.linalg.inv(G0) @ gt)
    ang = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
    return float(np.linalg.norm(D[:3, 3])), ang


def test_resumed_pipeline_continues_in_the_same_frame(drive) -> None:
    ok = [(r, g) for r, g in drive["before"] if r.status == "ok"]
    E0, G0 = ok[0][0].pose, ok[0][1]
    last_a = drive["before"][-1][0].pose
    first_b = drive["b"][0][0]
    assert first_b.status == "ok"  # no IMU window to wait for: the first scan registers
    # continuous: the restarted pose starts where the old process left off (the robot stood)
    jump = np.linalg.norm(first_b.pose[:3, 3] - last_a[:3, 3])
    assert jump < 0.05, jump
    errs = [_frame_error(r.pose, g, E0, G0) for r, g in drive["b"] if r.status == "ok"]
    assert len(errs) >= 20
    t_err = max(e[0] for e in errs)
    a_err = max(e[1] for e in errs)
    assert t_err < 0.2 and a_err < 1.0, (t_err, a_err)  # over 2.4 m of driving and turning
    assert drive["pb"].mode == "lidar_inertial"
    # without the state, the new process starts a new frame at identity: metres off
    fresh = [_frame_error(r.pose, g, E0, G0)[0] for r, g in drive["c"] if r.status == "ok"]
    assert not fresh or min(fresh) > 2.0


def test_velocity_is_zeroed_when_the_state_is_old(drive) -> None:
    st = drive["state"]
    moving = resume.SlamState(**{**st.__dict__, "velocity_mps": [1.0, 0.0, 0.0]})
    cfg = resume.ResumeConfig(velocity_max_age_s=0.3)
    p = SlamPipeline(_cfg())
    resume.apply_state(p, moving, st.saved_wall_s + 0.1, cfg)
    assert np.allclose(p.velocity, [1.0, 0.0, 0.0])
    q = SlamPipeline(_cfg())
    resume.apply_state(q, moving, st.saved_wall_s + 2.0, cfg)
    assert np.allclose(q.velocity, 0.0)
    assert np.allclose(q.pose, st.pose_matrix())


def _node(endpoint: str, tmp_path):
    from slam.node import SlamNode, SlamNodeConfig
    from stack.bus import BusConfig

    cfg = SlamNodeConfig(pid_file=str(tmp_path / "slam.pid"), save_on_exit=False)
    return SlamNode(cfg, BusConfig(connect=[endpoint]), out=tmp_path / "run")


def test_node_resumes_a_recent_state_and_saves_its_own(router_endpoint, tmp_path, drive) -> None:
    import time

    st = drive["state"]
    path = tmp_path / "run" / resume.FILE_NAME
    resume.save_state(path, resume.SlamState(**{**st.__dict__, "saved_wall_s": time.time()}))
    node = _node(router_endpoint, tmp_path)
    try:
        assert node.resumed
        assert node.pipeline._started and np.allclose(node.pipeline.pose, st.pose_matrix())
        # the extrinsics came with the state: no wait for /tf_static before using data
        assert np.allclose(node.T_base_lidar, st.T_base_lidar)
        assert node.T_base_imu is not None
        path.unlink()
        node._save_state(node._state_due())
        again, why = resume.load_state(path, time.time(), 10.0)
        assert why == "" and np.allclose(again.pose_matrix(), st.pose_matrix())
    finally:
        node.close()


def test_node_starts_fresh_from_an_old_state(router_endpoint, tmp_path, drive) -> None:
    import time

    st = drive["state"]
    path = tmp_path / "run" / resume.FILE_NAME
    old = resume.SlamState(**{**st.__dict__, "saved_wall_s": time.time() - 60.0})
    resume.save_state(path, old)
    node = _node(router_endpoint, tmp_path)
    try:
        assert not node.resumed
        assert not node.pipeline._started and node.T_base_lidar is None
        assert node._state_due() is None  # nothing to save before the pipeline has a pose
    finally:
        node.close()
