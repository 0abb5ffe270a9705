"""The slam process on a real loopback router, fed by the simulator core, with faults.

The feeder runs in lockstep with the node it started in this process: after each frame it waits
until the node has counted that frame and its worker is idle again. It never waits for a
``/slam/cloud_registered`` sample, because the sensor streams are best effort (a sample may be
dropped by the transport on a loaded machine); what the node itself counts is what is checked.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from slam.node import SlamNode, SlamNodeConfig
from stack import msgs
from stack.bus import Bus, BusConfig
from stack.drivers.sim.config import load_robot, load_scenario
from stack.drivers.sim.simulator import Simulator

HOLD_S = 1.2  # the robot stands still first: the gravity-aligned start needs a static second
POINTS_PER_S = 200_000.0  # the Mid-360 rate: about 4000 returns a frame after misses


def _sim() -> Simulator:
    rc = load_robot()
    rc = rc.model_copy(
        update={
            "camera": rc.camera.model_copy(update={"enabled": False}),
            "lidar": rc.lidar.model_copy(update={"points_per_s": POINTS_PER_S}),
        }
    )
    return Simulator(load_scenario("aggressive_turns"), rc)


def _wait(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.002)
    return True


def _drive(endpoint: str, tmp_path, seconds: float, faults: dict) -> tuple[list, SlamNode, dict]:
    """Run a slam node and feed it the sim's streams in lockstep; returns /odom states."""
    cfg = SlamNodeConfig(
        pid_file=str(tmp_path / "slam.pid"), imu_hold_max_s=faults.get("imu_hold_max_s", 0.1)
    )
    node = SlamNode(cfg, BusConfig(connect=[endpoint]), out=tmp_path / "run")
    spin = threading.Thread(target=node.spin, daemon=True)
    spin.start()
    odoms: list = []
    fed = {"frames": 0, "clouds": 0}

    def on_cloud(_: object) -> None:
        fed["clouds"] += 1

    with Bus("feeder", BusConfig(connect=[endpoint])) as bus:
        bus.subscriber("/odom", lambda it: odoms.append(msgs.from_odometry(it.message)))
        bus.subscriber("/slam/cloud_registered", on_cloud)
        pubs = {n: bus.publisher(n) for n in ("/lidar/points", "/imu/data", "/tf_static")}
        sim = _sim()
        tfs = [
            (t.parent, t.child, np.array(t.xyz_m), np.r_[t.quat_wxyz[1:], t.quat_wxyz[0]])
            for t in sim.tf_static()
        ]

        # handshake: the node's subscriptions are routed once it has the extrinsics
        def have_tf() -> bool:
            pubs["/tf_static"].publish(msgs.to_tf(tfs, 0))
            time.sleep(0.05)
            return node.T_base_lidar is not None and node.T_base_imu is not None

        assert _wait(have_tf, 10.0), "the node never got /tf_static"
        time.sleep(0.2)  # the feeder's /odom and cloud subscriptions reach the node too
        shift = 0
        c = node.counts
        nan_at = faults.get("nan_frame")
        while sim.time_ns < seconds * 1e9:
            tick = sim.step(sim.route_command() if sim.time_ns > HOLD_S * 1e9 else None)
            if faults.get("jump_at_s") and tick.stamp_ns / 1e9 >= faults["jump_at_s"]:
                shift = -int(faults["jump_s"] * 1e9)
            imu = tick.imu
            drop = faults.get("imu_drop_s")

            def send_imu(imu=imu, drop=drop, shift=shift) -> None:
                for k in range(len(imu.stamp_ns)):
                    if drop and drop[0] <= imu.stamp_ns[k] / 1e9 < drop[1]:
                        continue
                    pubs["/imu/data"].publish(
                        msgs.to_imu(
                            int(imu.stamp_ns[k]) + shift,
                            "imu",
                            imu.accel_mps2[k],
                            imu.gyro_radps[k],
                        )
                    )

            lidar_first = faults.get("lidar_first", False)
            if not lidar_first:
                send_imu()
            for f in tick.lidar:
                xyz = f.xyz
                # the NaN frame, and while the node has not taken one in (a best-effort frame
                # lost in transport, or dropped for a newer one) the next few frames too
                if (
                    nan_at is not None
                    and nan_at <= fed["frames"] < nan_at + 5
                    and not node.pipeline.counts.get("points_nonfinite")
                ):
                    xyz = np.full_like(xyz, np.nan)
                loan = msgs.loan_pointcloud2(len(xyz), f.stamp_ns + shift, "lidar")
                a = loan.array
                a["x"], a["y"], a["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
                a["intensity"], a["t"] = f.intensity, f.time_offset_s
                pubs["/lidar/points"].publish_loan(loan)
                fed["frames"] += 1
                # lockstep on what the node counts (a frame lost in transport costs 1 s)
                _wait(lambda: c["frames_received"] >= fed["frames"], 1.0)
                if lidar_first:  # the frame is in; its IMU comes a little later
                    time.sleep(0.01)
                    send_imu()
                    lidar_first = "sent"
                _wait(
                    lambda: (
                        node._frame is None
                        and c["frames_processed"] + c["frames_dropped"] + c["frames_waiting_tf"]
                        >= c["frames_received"]
                    ),
                    10.0,
                )
            if lidar_first is True:  # a tick without a frame
                send_imu()
        time.sleep(0.2)
        sim.close()
    node.shutdown()
    spin.join(timeout=5)
    node.close()
    return odoms, node, fed


def _max_step(odoms: list) -> float:
    p = np.array([o.position for o in odoms])
    return float(np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)))


# Continuity bound, from the physics: the route drives at most 1.5 m/s, so the pose moves at most
# 0.15 m in one 0.1 s scan period; a graph correction adds the registration noise (measured up to
# ~0.1 m on these frames). A reset to the origin or a time-reset artefact would be metres.
MAX_STEP_M = 1.5 * 0.1 + 0.15


def _check_counts(node: SlamNode, fed: dict) -> None:
    c = node.counts
    # best-effort transport: allow a frame or two lost on a loaded machine, not more
    assert c["frames_received"] >= fed["frames"] - 2, (c, fed)
    assert c["frames_processed"] + c["frames_dropped"] == c["frames_received"], c
    assert c["frames_processed"] >= 0.9 * fed["frames"], (c, fed)
    assert c.get("worker_errors", 0) == 0, c
    assert fed["clouds"] >= 0.8 * fed["frames"], fed  # one /slam/cloud_registered per frame


def test_node_publishes_fused_odom_at_imu_rate_and_saves(router_endpoint: str, tmp_path) -> None:
    odoms, node, fed = _drive(router_endpoint, tmp_path, 3.0, {})
    assert node.pipeline.mode == "lidar_inertial"
    _check_counts(node, fed)
    stamps = np.array([o.stamp_ns for o in odoms])
    # IMU rate: most /odom messages are 5 ms apart (200 Hz), not 100 ms (the scan rate)
    assert np.median(np.diff(stamps)) == pytest.approx(5e6, rel=0.05)
    assert all(o.frame_id == "map" and o.child_frame_id == "base_link" for o in odoms)
    assert _max_step(odoms) < MAX_STEP_M
    run = tmp_path / "run"
    for name in ("map.ply", "map.pcd", "trajectory.tum"):
        assert (run / name).stat().st_size > 100, name
    assert not (tmp_path / "slam.pid").exists()


@pytest.mark.parametrize(
    ("faults", "seconds"),
    [
        ({"imu_drop_s": (2.0, 4.0)}, 5.0),
        ({"nan_frame": 20}, 5.0),
        ({"jump_at_s": 2.5, "jump_s": 20.0}, 5.0),
    ],
    ids=["imu_drop_2s", "nan_frame", "time_backwards"],
)
def test_node_survives_faults_with_continuous_pose(
    router_endpoint: str, tmp_path, faults: dict, seconds: float
) -> None:
    odoms, node, fed = _drive(router_endpoint, tmp_path, seconds, faults)
    assert node._worker is not None
    _check_counts(node, fed)
    assert all(np.all(np.isfinite(o.position)) for o in odoms)
    assert _max_step(odoms) < MAX_STEP_M
    d = node.pipeline.diagnostics()
    if "imu_drop_s" in faults:
        assert d["counts"].get("imu_gaps", 0) >= 1
        degraded = [o for o in odoms if 2.3e9 < o.stamp_ns < 3.9e9]
        assert degraded and max(o.pose_covariance[0, 0] for o in degraded) > max(
            o.pose_covariance[0, 0] for o in odoms if o.stamp_ns < 1.9e9
        )
    if "nan_frame" in faults:
        assert d["counts"]["points_nonfinite"] > 0
    if "jump_at_s" in faults:
        assert d["counts"].get("scan_time_resets", 0) == 1
    assert d["mode"] == "lidar_inertial", d  # it recovered by itself


def test_node_holds_a_frame_until_its_imu_arrives(router_endpoint: str, tmp_path) -> None:
    """Each frame is published before the IMU samples that cover it (the race of two topics).

    The worker holds it until an IMU sample at or after its end stamp is in, so the IMU
    prediction and deskew never extrapolate, and the fusion stays up.
    """
    # a generous hold: on a loaded test machine the IMU may take more than 0.1 s to come through
    faults = {"lidar_first": True, "imu_hold_max_s": 1.0}
    odoms, node, fed = _drive(router_endpoint, tmp_path, 3.0, faults)
    _check_counts(node, fed)
    c = node.counts
    assert c["frames_held_for_imu"] >= 0.5 * c["frames_processed"], c
    assert c["frames_imu_hold_timeout"] <= 2, c  # a sample lost in transport, at most
    d = node.pipeline.diagnostics()
    assert d["counts"].get("imu_extrapolated_scans", 0) <= c["frames_imu_hold_timeout"], d
    assert d["mode"] == "lidar_inertial", d
    assert _max_step(odoms) < MAX_STEP_M


class _HoldState:
    """Just what ``SlamNode._hold_for_imu`` reads: IMU arrival state and its condition."""

    def __init__(self, cfg: SlamNodeConfig) -> None:
        self.cfg = cfg
        self._last_imu_ns: int | None = 0
        self._imu_cond = threading.Condition()
        self.stop_event = threading.Event()
        self.counts = {"frames_held_for_imu": 0, "frames_imu_hold_timeout": 0}

    imu_covers = SlamNode.imu_covers

    def arrive(self, stamp_ns: int) -> None:
        with self._imu_cond:
            self._last_imu_ns = stamp_ns
            self._imu_cond.notify_all()


def test_a_frame_waits_for_late_imu_that_still_comes_not_for_a_stalled_one() -> None:
    """Late IMU that keeps coming (a loaded machine) is waited for beyond ``imu_hold_max_s``;
    a stalled IMU releases the frame after ``imu_hold_max_s``."""
    cfg = SlamNodeConfig(imu_hold_max_s=0.5, imu_hold_total_s=30.0)
    st = _HoldState(cfg)
    end_ns = 400_000_000  # the frame ends 0.4 s after the last sample so far

    def trickle() -> None:  # 5 ms of IMU per 10 ms of wall time or more: 0.8 s at least
        for k in range(1, 81):
            time.sleep(0.01)
            st.arrive(k * 5_000_000)

    feeder = threading.Thread(target=trickle)
    feeder.start()
    SlamNode._hold_for_imu(st, 0, np.array([0.0, 0.4]))
    feeder.join()
    assert st.counts == {"frames_held_for_imu": 1, "frames_imu_hold_timeout": 0}
    assert st._last_imu_ns >= end_ns
    SlamNode._hold_for_imu(st, end_ns, np.array([0.0, 0.1]))  # no sample comes any more
    assert st.counts == {"frames_held_for_imu": 2, "frames_imu_hold_timeout": 1}
