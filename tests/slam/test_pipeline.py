"""The SLAM pipeline on synthetic scans: IMU benefit, faults, missing IMU, I/O and metrics."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from slam.core import SlamConfig, SlamPipeline
from slam.evaluate import evaluate_trajectories, main
from slam.io import load_tum, save_map, save_tum

from ._scenarios import relative_errors, run


@pytest.fixture(scope="module")
def turns() -> dict:
    """The S-turn scenario (6 s, up to 2.5 rad/s), with and without the IMU graph, run once."""
    r_imu, gt, p_imu, outs = run("turn", True, duration_s=6.0)
    r_lo, gt2, p_lo, _ = run("turn", False, duration_s=6.0)
    return {
        "imu": (r_imu, gt, p_imu, outs),
        "lo": (r_lo, gt2, p_lo),
        "e_imu": relative_errors(r_imu, gt).max(),
        "e_lo": relative_errors(r_lo, gt2).max(),
    }


def test_aggressive_turns_with_imu_stay_fused_and_bounded(turns: dict) -> None:
    _, _, p_imu, outs = turns["imu"]
    assert p_imu.diagnostics()["mode"] == "lidar_inertial"
    assert not p_imu.diagnostics()["degraded"]
    assert turns["lo"][2].diagnostics()["mode"] == "lidar_only"
    assert turns["e_imu"] < 0.3, turns["e_imu"]  # measured 0.19 m
    assert turns["e_lo"] < 1.2, turns["e_lo"]  # measured 0.39 m
    # the scans were fed after the IMU covering them: no prediction was extrapolated
    assert p_imu.diagnostics()["counts"].get("imu_extrapolated_scans", 0) == 0
    # IMU-rate output exists between scans
    stamps = [o[0] for o in outs[-40:]]
    assert len(set(stamps)) > 30


def test_aggressive_turns_are_better_with_imu(turns: dict) -> None:
    # the issue: with the IMU graph at least as good as KISS-ICP alone everywhere, and here
    # clearly better (measured 0.19 m vs 0.39 m; it was 0.50 m vs 0.39 m before the ICP factor
    # got a Huber kernel and the ICP threshold followed the IMU prediction)
    assert turns["e_imu"] < 0.7 * turns["e_lo"], (turns["e_imu"], turns["e_lo"])


def test_featureless_corridor_is_better_with_imu() -> None:
    r_imu, gt, _, _ = run("corridor", True, duration_s=8.0)
    r_lo, gt2, _, _ = run("corridor", False, duration_s=8.0)
    e_imu = relative_errors(r_imu, gt)
    e_lo = relative_errors(r_lo, gt2)
    assert e_imu[-1] < 0.7 * e_lo[-1], (e_imu[-1], e_lo[-1])  # measured 0.019 m vs 109 m
    assert e_imu.max() < 0.7 * e_lo.max(), (e_imu.max(), e_lo.max())


def _jumps(results) -> float:
    poses = [r.pose for r in results if r.status != "initializing"]
    return max(np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in itertools.pairwise(poses))


@pytest.mark.parametrize(
    "faults",
    [
        {"imu_drop_s": (4.0, 6.0)},
        {"nan_frame": 40, "empty_frame": 50},
        {"time_jump_at": 45, "time_jump_s": 30.0},
    ],
    ids=["imu_drop_2s", "nan_and_empty_frames", "time_backwards"],
)
def test_faults_keep_pipeline_up_and_pose_continuous(faults: dict) -> None:
    results, gt, p, _ = run("turn", True, duration_s=9.0, faults=faults)
    assert all(np.all(np.isfinite(r.pose)) for r in results)
    # From the physics: 1.5 m/s at 10 Hz is 0.15 m per scan, plus the registration noise of
    # 0.5 m voxels in 2.5 rad/s turns, which is up to ~0.55 m in lidar-only stretches (measured
    # 0.51 m in the IMU drop, 0.62 m total step after the time reset). A fault-induced reset to
    # the origin or a time-reset jump would be metres (the robot is 4 m out by then).
    assert _jumps(results) < 0.15 + 0.55
    assert relative_errors(results, gt).max() < 1.5  # measured 0.95 m (drop), 1.32 m (jump)
    statuses = [r.status for r in results]
    assert statuses[-1] == "ok"
    if "imu_drop_s" in faults:
        during = [r for r in results if 4.2 < r.stamp_ns * 1e-9 < 5.9]
        assert all(r.degraded and r.mode == "lidar_only" for r in during)
        assert during[-1].covariance[0, 0] > results[30].covariance[0, 0]
        assert p.diagnostics()["counts"]["imu_gaps"] >= 1
    if "nan_frame" in faults:
        assert statuses[40] == "skipped_empty" and statuses[50] == "skipped_empty"
        assert results[40].degraded
        assert p.diagnostics()["counts"]["points_nonfinite"] > 0
    if "time_jump_at" in faults:
        assert p.diagnostics()["counts"]["scan_time_resets"] == 1
    # it recovered by itself
    assert results[-1].mode == "lidar_inertial"
    assert not results[-1].degraded


def test_missing_imu_falls_back_to_lidar_only_and_says_so() -> None:
    cfg = SlamConfig(imu_wait_s=0.3)
    p = SlamPipeline(cfg)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (3000, 3))
    statuses = [
        p.add_scan(k * 100_000_000, pts, np.linspace(0, 0.1, 3000)).status for k in range(6)
    ]
    assert statuses[0] == "initializing" and statuses[-1] == "ok"
    d = p.diagnostics()
    assert d["mode"] == "lidar_only" and d["degraded"] and "no IMU" in d["reasons"]


def test_bad_input_never_raises() -> None:
    p = SlamPipeline(SlamConfig(imu_wait_s=0.0))
    p.add_imu(0, np.array([np.nan, 0, 0]), np.zeros(3))
    p.add_imu(1, np.array([1e6, 0, 0]), np.zeros(3))
    r = p.add_scan(0, np.zeros((5, 2)), None)
    r = p.add_scan(1, np.ones((10, 3)), np.zeros(3))
    r = p.add_scan(2, np.full((500, 3), np.inf), np.linspace(0, 0.1, 500))
    assert r.status == "skipped_empty" and r.degraded
    c = p.diagnostics()["counts"]
    assert c["imu_nonfinite"] == 1 and c["imu_out_of_range"] == 1 and c["scan_bad_times"] == 1


def test_map_trajectory_io_and_evaluation(tmp_path, turns: dict) -> None:
    results, gt, p, _ = turns["imu"]
    pts = p.global_map()
    assert len(pts) > 1000 and np.all(np.isfinite(pts))
    reg = [r for r in results if r.status == "ok"][-1].registered
    assert reg.shape[1] == 3 and len(reg) > 1000
    stamps, poses = p.trajectory()
    for suffix in (".ply", ".pcd"):
        f = save_map(tmp_path / f"map{suffix}", pts)
        assert f.stat().st_size > 12 * len(pts)
    est = save_tum(tmp_path / "est.txt", stamps, poses)
    ok = [i for i, r in enumerate(results) if r.status == "ok"]
    ref = save_tum(tmp_path / "gt.txt", stamps, gt[ok])
    ts, P = load_tum(est)
    assert np.allclose(P, poses, atol=1e-5)
    res, _, _ = evaluate_trajectories(ts, P, *load_tum(ref))
    assert res["ate_rmse_m"] < 0.3 and res["poses"] == len(ok)
    assert res["rpe_pct_per_segment"]
    assert main([str(est), str(est), "--json", "--plot", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_evaluate_cli_json(tmp_path, capsys) -> None:
    t = np.arange(200) * 0.1
    P = np.tile(np.eye(4), (200, 1, 1))
    P[:, 0, 3] = t
    Q = P.copy()
    Q[:, 1, 3] = 0.01 * t  # 1 % lateral drift
    save_tum(tmp_path / "gt.txt", (t * 1e9).astype(np.int64), P)
    save_tum(tmp_path / "est.txt", (t * 1e9).astype(np.int64), Q)
    assert main([str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--no-align", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0.5 < res["rpe_pct"] < 1.5
    assert res["ate_rmse_m"] > 0.05
    assert main([str(tmp_path / "missing.txt"), str(tmp_path / "gt.txt")]) == 2


def _drift_m(results: list) -> float:
    """How far (m) the pose of any registered scan lies from the first one's."""
    ok = [r for r in results if r.status == "ok"]
    return max(float(np.linalg.norm(r.pose[:3, 3] - ok[0].pose[:3, 3])) for r in ok)


def _standing_among_walkers(
    commands: str,
    tracked: bool = False,
    exclusion_m: float | None = 0.25,
    yaw_rate_radps: float = 0.0,
    edge_mps: float = 0.0,
    blind_after_s: float | None = None,
    **cfg: object,
) -> tuple[list, SlamPipeline]:
    """A robot standing 8 s in a bare corridor while walkers pass it along the corridor;
    ``commands``: "none" (none heard), "zero" (told to stand), "drive" (told to drive) or
    "turn" (told to turn at 0.08 rad/s), "edge" (told to drive at ``edge_mps``, as it
    does throughout); ``yaw_rate_radps``: it turns on the spot after 2 s;
    ``tracked``: the walkers are given to the pipeline as the mapper tracks them (a scan
    late, as /map/agents comes after the scan it was made from); ``blind_after_s``: from
    then each scan keeps only its 150 nearest returns, too few keypoints to register;
    ``cfg``: SlamConfig's."""
    from slam import synthetic as sy
    from slam.odometry import OdometryConfig

    traj = sy.unicycle(
        lambda t: 0 * t + edge_mps, lambda t: np.where(t < 2.0, 0.0, yaw_rate_radps), 8.0
    )
    walls = sy.corridor_boxes()
    ti, acc, gyr = sy.imu_samples(traj)
    p = SlamPipeline(
        SlamConfig(
            odometry=OdometryConfig(voxel_size_m=0.5, max_range_m=40.0, max_num_threads=1),
            walker_exclusion_m=exclusion_m,
            walker_z_band_m=(-0.4, 1.7),  # the LiDAR (base_link here) is 0.5 m up
            **cfg,
        )
    )
    starts = np.array([[2.0, 0.7, 1.0], [4.0, -0.7, 1.0], [7.0, 0.7, -1.0], [9.0, -0.7, -1.0]])
    results, j = [], 0
    for k in range(79):
        ts = k * 0.1
        x = starts[:, 0] + starts[:, 2] * ts  # walkers' centres along the corridor
        people = np.stack(
            [
                np.c_[x - 0.25, starts[:, 1] - 0.25, np.zeros(4)],
                np.c_[x + 0.25, starts[:, 1] + 0.25, np.full(4, 1.7)],
            ],
            axis=1,
        )
        pts, tt = sy.scan_at(traj, np.concatenate([walls, people]), ts, 4000, frame_index=k)
        t_end = ts + float(tt.max())
        while j < len(ti) and (j == 0 or ti[j - 1] < t_end):
            p.add_imu(int(ti[j] * 1e9), acc[j], gyr[j])
            j += 1
        if commands != "none":
            v, w = {"drive": (0.5, 0.0), "turn": (0.0, 0.08), "edge": (edge_mps, 0.0)}.get(
                commands, (0.0, 0.0)
            )
            p.add_command(int(ts * 1e9), v, w)
        if tracked and k:
            # where the mapper puts them: the previous scan's points on that scan's pose (the
            # robot stands at the origin, so the pose is all the error there is)
            before = np.c_[starts[:, 0] + starts[:, 2] * (ts - 0.1), starts[:, 1], np.ones(4)]
            pose = results[-1].pose
            seen = before @ pose[:3, :3].T + pose[:3, 3]
            p.set_walkers(
                int((ts - 0.1) * 1e9),
                seen[:, :2],
                np.c_[starts[:, 2], np.zeros(4)] @ pose[:2, :2].T,
                np.full(4, 0.35),
            )
        if blind_after_s is not None and ts >= blind_after_s:
            near = np.argsort(np.linalg.norm(pts, axis=1))[:150]
            pts, tt = pts[near], tt[near]
        results.append(p.add_scan(int(ts * 1e9), pts, tt))
    return results, p


def test_a_robot_told_to_stand_with_a_still_imu_stands_whatever_walks_past() -> None:
    results, p = _standing_among_walkers("zero")
    assert p.counts["still_keyframes"] > 50 and p.mode == "lidar_inertial"
    drift = _drift_m(results)
    assert drift < 0.03, drift
    # no commands heard, or told to drive: ICP ties every keyframe as before
    for commands in ("none", "drive"):
        _, q = _standing_among_walkers(commands)
        assert q.counts["still_keyframes"] == 0


def test_a_robot_told_to_turn_is_held_in_place_not_in_heading() -> None:
    """Told to turn (a yaw rate the drive does not realise, as a holding planner's look
    sweep): its position is held; its heading is the IMU's and ICP's. Turning on the spot
    for real, its position is held all the same (a differential drive turns about
    base_link) and its heading follows the gyro."""
    from scipy.spatial.transform import Rotation

    results, p = _standing_among_walkers("turn")
    ok = [r for r in results if r.status == "ok"]
    assert p.counts["still_keyframes"] > 50
    assert p.counts["still_keyframes_turn_commanded"] > 50
    drift = _drift_m(results)
    assert drift < 0.03, drift
    yaw = Rotation.from_matrix(ok[-1].pose[:3, :3]).as_euler("zyx")[0]
    assert abs(yaw) < np.radians(0.5), np.degrees(yaw)
    # turning on the spot at 0.3 rad/s from 2 s on: held in place throughout, and the
    # heading follows the turn
    results, q = _standing_among_walkers("turn", yaw_rate_radps=0.3)
    assert q.counts["still_keyframes_turn_commanded"] > 50, q.counts
    drift = _drift_m(results)
    assert drift < 0.03, drift
    last, pitch, roll = Rotation.from_matrix(results[-1].pose[:3, :3]).as_euler("zyx")
    truth = 0.3 * (7.8 + 0.1 - 2.0)
    assert abs(np.angle(np.exp(1j * (last - truth)))) < np.radians(3.0), (last, truth)
    assert max(abs(pitch), abs(roll)) < np.radians(0.3), np.degrees([pitch, roll])
    # the same turn with no command heard: nothing is held, ICP and the IMU say it all
    _, n = _standing_among_walkers("none", yaw_rate_radps=0.3)
    assert n.counts["still_keyframes"] == 0, n.counts


def _along_error_m(results: list, speed_mps: float) -> float:
    """The largest error (m) of the registered scans' advance along x from the first one's,
    against a robot driving at ``speed_mps``."""
    ok = [r for r in results if r.status == "ok"]
    x0, t0 = ok[0].pose[0, 3], ok[0].stamp_ns / 1e9
    return max(abs(r.pose[0, 3] - x0 - speed_mps * (r.stamp_ns / 1e9 - t0)) for r in ok)


def test_a_robot_edging_among_walkers_moves_as_its_commands_say() -> None:
    """Edging along the corridor at 0.1 m/s among the walkers (as a holding planner backs
    off and nudges): held to the advance its commands give, not to ICP on the walkers, which
    slides it back along the bare corridor with them."""
    results, p = _standing_among_walkers("edge", edge_mps=0.1)
    assert p.counts["still_keyframes_edging"] > 50, p.counts
    err = _along_error_m(results, 0.1)
    assert err < 0.03, err
    # only a zero command held: ICP ties every keyframe
    results, q = _standing_among_walkers("edge", edge_mps=0.1, creep_max_speed_mps=None)
    assert q.counts["still_keyframes"] == 0, q.counts
    err_icp = _along_error_m(results, 0.1)
    assert err_icp > 10 * err, (err_icp, err)


def test_a_standing_robot_whose_scans_cannot_be_registered_is_held_and_mapped() -> None:
    """Scans too sparse to register (walkers all round the robot): a robot told to stand,
    with a still IMU, keeps its keyframes and pose from the zero-motion hold, and its scans
    are still registered on it; told to drive, they are skipped, as before."""
    results, p = _standing_among_walkers("zero", blind_after_s=2.0)
    late = [r for r in results if r.stamp_ns >= 2.1e9]
    assert p.counts["registrations_failed"] >= 50, p.counts
    assert p.counts["held_keyframes_unregistered"] >= 50, p.counts
    assert all(r.status == "ok" for r in late)  # none skipped: each one registered, held
    assert sum(len(r.registered) > 0 for r in late) >= 40
    assert _drift_m(results) < 0.03
    _, q = _standing_among_walkers("drive", blind_after_s=2.0)
    assert q.counts["registrations_failed"] >= 50 and not q.counts["held_keyframes_unregistered"]


def test_tracked_walkers_are_left_out_of_the_registration() -> None:
    """A standing robot told to drive (no zero-motion factor): ICP on the walkers passing it
    slides it along the bare corridor; with the walkers the mapper tracks left out, far less."""
    res, p = _standing_among_walkers("drive")
    res_t, q = _standing_among_walkers("drive", tracked=True)

    assert q.counts["scans_with_walkers_excluded"] > 50 and "walker_points_excluded" in q.counts
    assert "walker_points_excluded" not in p.counts
    # measured 5.3 m without, 0.46 m with
    assert _drift_m(res_t) < 0.3 * _drift_m(res), (_drift_m(res_t), _drift_m(res))
    # the walkers' points stay in the registered scan (the mapper tracks them there)
    assert abs(len(res_t[-1].registered) - len(res[-1].registered)) < 0.05 * len(res[-1].registered)
    # off: registered like the rest
    _, off = _standing_among_walkers("drive", tracked=True, exclusion_m=None)
    assert "walker_points_excluded" not in off.counts


def test_walkers_bad_input_is_refused_or_dropped() -> None:
    p = SlamPipeline()
    with pytest.raises(ValueError, match="2 centres, 1 velocities"):
        p.set_walkers(0, np.zeros((2, 2)), np.zeros((1, 2)), np.zeros(2))
    p.set_walkers(10**9, [[1.0, 0.0], [np.nan, 0.0]], [[0.0, 0.0], [0.0, 0.0]], [np.inf, 0.3])
    circles = p._walkers_in_body(1.0, np.eye(4))
    assert circles is not None and len(circles) == 1  # the NaN centre dropped
    np.testing.assert_allclose(circles[0], [1.0, 0.0, 0.0 + p.cfg.walker_exclusion_m])
    assert p._walkers_in_body(1.0 + 2 * p.cfg.walker_max_age_s, np.eye(4)) is None  # stale


def test_the_node_hands_the_mappers_walkers_to_the_pipeline() -> None:
    """``/map/agents`` to ``set_walkers``: positions, velocities, radii; another frame than the
    map's, or a malformed message, is refused and changes nothing."""
    from planning.messages import agents_to_msg
    from slam.node import SlamNode, SlamNodeConfig

    node = SlamNode.__new__(SlamNode)
    node.cfg, node.pipeline, node.counts = SlamNodeConfig(), SlamPipeline(), {}
    m = agents_to_msg(
        np.array([4, 7]),
        np.array([[1.0, 2.0], [3.0, -1.0]]),
        np.array([[0.5, 0.0], [0.0, -1.0]]),
        np.array([0.3, 0.25]),
        np.zeros((2, 0, 2)),
        0.1,
        2 * 10**9,
    )
    node._on_agents(m)
    t, xy, v, r = node.pipeline._walkers
    assert t == 2.0
    np.testing.assert_allclose(xy, [[1.0, 2.0], [3.0, -1.0]])
    np.testing.assert_allclose(v, [[0.5, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(r, [0.3, 0.25], rtol=1e-6)
    before = node.pipeline._walkers
    other = agents_to_msg(
        np.array([1]),
        np.zeros((1, 2)),
        np.zeros((1, 2)),
        np.ones(1),
        np.zeros((1, 0, 2)),
        0.1,
        3 * 10**9,
        frame_id="odom",
    )
    with pytest.raises(ValueError, match="frame 'odom'"):
        node._on_agents(other)
    assert node.pipeline._walkers is before and node.counts["agents_wrong_frame"] == 1
