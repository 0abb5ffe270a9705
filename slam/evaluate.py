"""Trajectory metrics with evo: ATE RMSE and RPE (% per 100 m and per segment length), a plot.

``evaluate_trajectories`` is the metric core (arrays in, a dict out); ``main`` evaluates two
TUM files (estimate, ground truth) from the command line and is what ``curbside slam eval``
builds on.

RPE follows the KITTI convention: for every pair of poses a segment length L apart along the
ground-truth path, the translational error of the relative pose, divided by L, in percent;
``rpe_pct`` is the mean over the segment lengths that fit the trajectory (the KITTI lengths
100..800 m when the path is long enough, else fractions of the path length).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D

__all__ = [
    "add_cli",
    "evaluate_trajectories",
    "main",
    "odometry_arrays",
    "plot_trajectories",
    "read_bag",
    "run_lockstep",
]

log = logging.getLogger(__name__)

KITTI_SEGMENTS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def _segments(path_length_m: float, segments_m: tuple[float, ...] | None) -> list[float]:
    if segments_m:
        return [s for s in segments_m if s < path_length_m]
    kitti = [s for s in KITTI_SEGMENTS_M if s < path_length_m]
    if len(kitti) >= 2:
        return kitti
    return [round(path_length_m * f, 3) for f in (0.1, 0.2, 0.3, 0.4) if path_length_m * f > 0]


def evaluate_trajectories(
    est_stamps_s: np.ndarray,
    est_poses: np.ndarray,
    gt_stamps_s: np.ndarray,
    gt_poses: np.ndarray,
    align: bool = True,
    max_time_diff_s: float = 0.02,
    segments_m: tuple[float, ...] | None = None,
) -> tuple[dict, PoseTrajectory3D, PoseTrajectory3D]:
    """ATE and RPE of an estimate against ground truth; returns (figures, gt, aligned estimate).

    ``align``: SE(3) Umeyama alignment (no scale) before the ATE; otherwise the first poses are
    made to coincide.
    """
    est = PoseTrajectory3D(poses_se3=list(est_poses), timestamps=np.asarray(est_stamps_s, float))
    gt = PoseTrajectory3D(poses_se3=list(gt_poses), timestamps=np.asarray(gt_stamps_s, float))
    gt, est = sync.associate_trajectories(gt, est, max_diff=max_time_diff_s)
    if align:
        est.align(gt, correct_scale=False)
    else:
        est.align_origin(gt)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    out: dict = {
        "poses": int(est.num_poses),
        "path_length_m": float(gt.path_length),
        "ate_rmse_m": float(ape.get_statistic(metrics.StatisticsType.rmse)),
        "ate_max_m": float(ape.get_statistic(metrics.StatisticsType.max)),
    }
    per_segment = {}
    for seg in _segments(gt.path_length, segments_m):
        rpe = metrics.RPE(
            metrics.PoseRelation.translation_part,
            delta=seg,
            delta_unit=metrics.Unit.meters,
            all_pairs=True,
        )
        try:
            rpe.process_data((gt, est))
        except metrics.MetricsException:
            continue
        per_segment[f"{seg:g}"] = float(np.mean(rpe.error) / seg * 100.0)
    out["rpe_pct_per_segment"] = per_segment
    out["rpe_pct"] = float(np.mean(list(per_segment.values()))) if per_segment else float("nan")
    return out, gt, est


def plot_trajectories(
    gt: PoseTrajectory3D, est: PoseTrajectory3D, path: str | Path, title: str = ""
) -> Path:
    """Save a top-down plot (x, y) of ground truth and estimate to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt.positions_xyz[:, 0], gt.positions_xyz[:, 1], "k-", label="ground truth")
    ax.plot(est.positions_xyz[:, 0], est.positions_xyz[:, 1], "r--", label="estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend()
    ax.grid(True, alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def odometry_arrays(states: list) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_s, poses (N, 4, 4)) from ``msgs.from_odometry`` states, sorted, deduplicated."""
    from scipy.spatial.transform import Rotation

    if not states:
        return np.zeros(0), np.zeros((0, 4, 4))
    states = sorted(states, key=lambda o: o.stamp_ns)
    stamps = np.array([o.stamp_ns for o in states], dtype=np.int64)
    keep = np.r_[True, np.diff(stamps) > 0]
    P = np.tile(np.eye(4), (int(keep.sum()), 1, 1))
    sel = [o for o, k in zip(states, keep, strict=True) if k]
    P[:, :3, :3] = Rotation.from_quat([o.q_xyzw for o in sel]).as_matrix()
    P[:, :3, 3] = [o.position for o in sel]
    return stamps[keep] * 1e-9, P


def read_bag(path: str | Path, estimate: str = "/odom", truth: str = "/sim/ground_truth/odom"):
    """(est stamps, est poses, gt stamps, gt poses) from a ROS 2 bag or MCAP (AnyReader)."""
    from rosbags.highlevel import AnyReader

    from stack import msgs

    got: dict[str, list] = {estimate: [], truth: []}
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic in got]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            got[conn.topic].append(msgs.from_odometry(m))
    if not got[estimate] or not got[truth]:
        raise ValueError(f"{path}: needs nav_msgs/Odometry on {estimate} and {truth}")
    return (*odometry_arrays(got[estimate]), *odometry_arrays(got[truth]))


def run_lockstep(
    scenario: str,
    use_imu: bool = True,
    duration_s: float | None = None,
    out: Path | None = None,
    timeout_s: float = 3600.0,
    lockstep_wait_s: float = 120.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run router, sim (route, lockstep on slam) and slam as processes; collect both odometries.

    Returns (est stamps, est poses, gt stamps, gt poses). The sim waits for slam's
    ``/slam/cloud_registered`` after every LiDAR frame, and slam for the IMU samples covering
    each frame, each up to ``lockstep_wait_s`` of wall time, so the result does not depend on
    the machine's speed. With the defaults of a live run (the sim steps on after 5 s, a frame
    waits 0.1 s for its IMU) a machine at load 40 made the sim step on and slam drop frames
    and lose its IMU chain: aggressive_turns dropped 248 of 1199 frames and gave ATE 1.39 m,
    where the same code gave 0.020 m with these waits.
    """
    import os
    import signal
    import socket
    import subprocess
    import tempfile
    import time

    import yaml

    from stack import msgs
    from stack.bus import Bus, BusConfig

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    py = sys.executable
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen] = []
    est: list = []
    gt: list = []
    logs = out if out is not None else Path(os.devnull)

    def start(args: list[str], name: str) -> subprocess.Popen:
        f = open(logs / f"{name}.log", "w") if out is not None else subprocess.DEVNULL  # noqa: SIM115
        p = subprocess.Popen([py, "-m", *args], stdout=f, stderr=subprocess.STDOUT, env=env)
        procs.append(p)
        return p

    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    params_dir = tempfile.TemporaryDirectory(prefix="slam_eval_")
    params = Path(params_dir.name) / "lockstep.yaml"
    params.write_text(
        yaml.safe_dump(
            {
                "sim": {"lockstep_timeout_s": lockstep_wait_s},
                "slam": {"imu_hold_max_s": lockstep_wait_s, "imu_hold_total_s": lockstep_wait_s},
            }
        )
    )
    try:
        start(["stack.router", "--listen", endpoint], "router")
        time.sleep(1.0)
        slam_args = ["slam.node", "--connect", endpoint, "--pid-file", str(logs / "slam.pid")]
        slam_args += ["--params", str(params)]
        if out is not None:
            slam_args += ["--out", str(out / "slam")]
        if not use_imu:
            slam_args.append("--no-imu")
        start(slam_args, "slam")
        with Bus("slam_eval", BusConfig(connect=[endpoint])) as bus:
            bus.subscriber("/odom", lambda it: est.append(msgs.from_odometry(it.message)))
            bus.subscriber(
                "/sim/ground_truth/odom", lambda it: gt.append(msgs.from_odometry(it.message))
            )
            time.sleep(2.0)  # the slam node's subscriptions must be routed before frame 1
            sim_args = [
                "stack.drivers.sim.node", "--connect", endpoint, "--scenario", scenario,
                "--drive", "route", "--clock", "lockstep", "--lockstep-on", "slam", "--no-camera",
                "--params", str(params),
            ]  # fmt: skip
            if duration_s is not None:
                sim_args += ["--duration", str(duration_s)]
            sim = start(sim_args, "sim")
            sim.wait(timeout=timeout_s)
            time.sleep(0.5)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        params_dir.cleanup()
    if not est or not gt:
        raise RuntimeError(f"no {'/odom' if not est else 'ground truth'} received")
    return (*odometry_arrays(est), *odometry_arrays(gt))


def _report(res: dict, title: str, as_json: bool) -> None:
    print(f"{title}")
    print(f"poses            {res['poses']}")
    print(f"path length [m]  {res['path_length_m']:.2f}")
    print(f"ATE RMSE [m]     {res['ate_rmse_m']:.4f}")
    print(f"RPE [%]          {res['rpe_pct']:.3f}")
    for seg, val in res["rpe_pct_per_segment"].items():
        print(f"  RPE @ {seg:>6} m  {val:.3f} %")
    print(f"plot             {res.get('plot', '')}")
    if as_json:
        print(json.dumps(res))


def _add_eval_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("estimate", type=Path, nargs="?", help="estimated trajectory, TUM format")
    ap.add_argument("ground_truth", type=Path, nargs="?", help="ground truth, TUM format")
    ap.add_argument("--scenario", default=None, help="run this sim scenario in lockstep")
    ap.add_argument("--bag", type=Path, default=None, help="a bag/MCAP with /odom + ground truth")
    ap.add_argument("--no-imu", action="store_true", help="slam without the IMU graph")
    ap.add_argument("--duration", type=float, default=None, metavar="S")
    ap.add_argument("--out", type=Path, default=None, help="folder for logs, plot, trajectories")
    ap.add_argument("--no-align", action="store_true", help="align first poses, not Umeyama")
    ap.add_argument("--max-time-diff-s", type=float, default=0.02)
    ap.add_argument("--plot", type=Path, default=None, help="PNG of both trajectories")
    ap.add_argument("--json", action="store_true", help="last line: JSON of the figures")


def _run_eval(args: argparse.Namespace) -> int:
    from slam.io import load_tum, save_tum

    try:
        if args.scenario:
            out = args.out or Path("runs") / f"slam_eval_{Path(args.scenario).stem}"
            ts_e, P_e, ts_g, P_g = run_lockstep(
                args.scenario, not args.no_imu, args.duration, out=out
            )
            save_tum(out / "estimate.tum", (ts_e * 1e9).astype(np.int64), P_e)
            save_tum(out / "ground_truth.tum", (ts_g * 1e9).astype(np.int64), P_g)
            plot = args.plot or out / "trajectories.png"
            title = f"{args.scenario} ({'lidar only' if args.no_imu else 'lidar + IMU graph'})"
        elif args.bag:
            ts_e, P_e, ts_g, P_g = read_bag(args.bag)
            plot = args.plot or args.bag.with_suffix(".png")
            title = str(args.bag)
        elif args.estimate and args.ground_truth:
            ts_e, P_e = load_tum(args.estimate)
            ts_g, P_g = load_tum(args.ground_truth)
            plot = args.plot or args.estimate.with_suffix(".png")
            title = args.estimate.name
        else:
            print("slam eval: give --scenario, --bag, or two TUM files", file=sys.stderr)
            return 2
        res, gt, est = evaluate_trajectories(
            ts_e, P_e, ts_g, P_g, align=not args.no_align, max_time_diff_s=args.max_time_diff_s
        )
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"slam eval: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # evo raises its own exception types on unusable trajectories
        print(f"slam eval: cannot evaluate: {exc}", file=sys.stderr)
        return 2
    plot_trajectories(gt, est, plot, title=title)
    res["plot"] = str(plot)
    _report(res, title, args.json)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``curbside slam eval``: a sim scenario in lockstep, a bag, or two TUM files."""
    ap = argparse.ArgumentParser(prog="curbside slam eval", description=__doc__.split("\n")[0])
    _add_eval_arguments(ap)
    return _run_eval(ap.parse_args(argv))


def add_cli(subparsers: argparse._SubParsersAction) -> None:
    """Register ``curbside slam eval`` and ``curbside slam save``."""
    from slam.cli import run_save

    slam = subparsers.add_parser("slam", help="SLAM evaluation and map saving")
    sub = slam.add_subparsers(dest="slam_command", required=True)
    ev = sub.add_parser("eval", help="ATE/RPE against ground truth (evo), with a plot")
    _add_eval_arguments(ev)
    ev.set_defaults(func=_run_eval)
    sv = sub.add_parser("save", help="make the running slam process write map + trajectory")
    sv.add_argument("--out", type=Path, required=True, help="folder for map.ply/.pcd, TUM")
    sv.add_argument("--pid-file", default=None, help="the slam process's pid file")
    sv.add_argument("--timeout", type=float, default=10.0, metavar="S")
    sv.set_defaults(func=run_save)


if __name__ == "__main__":
    raise SystemExit(main())
