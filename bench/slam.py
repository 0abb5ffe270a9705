"""Benchmark of the slam pipeline: frames per second and IMU-rate output latency.

Frames: the real KITTI 00 frames 0 and 1 (~124k points, alternated, identity-guess registration
on a growing map) and synthetic Mid-360-like frames (~20k points per 10 Hz frame, 360 x -7..52
deg, non-repetitive, with motion distortion and a 200 Hz IMU), each single-threaded and with
all cores (kiss-icp's ``max_num_threads``). Latency: the time of ``add_imu`` + ``latest_pose``
per IMU sample while the graph runs, p50/p99, and of the node's /odom path (the propagator
``SlamPipeline.output_seed`` hands the IMU handler after each scan). Prints a table;
``--json``: its figures as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# slam package: put the repository root first instead.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from slam import synthetic as sy  # noqa: E402
from slam.core import SlamConfig, SlamPipeline  # noqa: E402
from slam.odometry import OdometryConfig  # noqa: E402
from stack.paths import data_root  # noqa: E402


def _mid360(threads: int, frames: int, points: int) -> tuple[float, np.ndarray]:
    traj = sy.unicycle(
        lambda t: np.where(t < 1.5, 0.0, 1.5),
        lambda t: np.where(t < 2.0, 0.0, 1.0 * np.sin(t)),
        frames * 0.1 + 2.5,
    )
    boxes = sy.campus_boxes(0)
    ti, acc, gyr = sy.imu_samples(traj)
    scans = [
        sy.scan_at(traj, boxes, k * 0.1, points, frame_index=k)
        for k in tqdm(range(frames), desc=f"mid360 frames ({threads} thr)", file=sys.stderr)
    ]
    cfg = SlamConfig(
        odometry=OdometryConfig(voxel_size_m=0.5, max_range_m=40.0, max_num_threads=threads)
    )
    p = SlamPipeline(cfg)
    j, durations, lat, cpu = 0, [], [], []
    for k, (pts, tt) in enumerate(scans):
        t_end = k * 0.1 + (float(tt.max()) if len(tt) else 0.0)
        while j < len(ti) and (j == 0 or ti[j - 1] < t_end):  # the IMU covers the scan end
            t0 = time.perf_counter()
            p.add_imu(int(ti[j] * 1e9), acc[j], gyr[j])
            p.latest_pose()
            if p.graph.active:
                lat.append(time.perf_counter() - t0)
            j += 1
        t0, c0 = time.perf_counter(), time.process_time()
        r = p.add_scan(int(k * 0.1 * 1e9), pts, tt)
        if r.status == "ok" and r.mode == "lidar_inertial":
            durations.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return float(np.median(durations)), np.array(lat), float(np.median(cpu))


def _sim_mid360(threads: int, frames: int, hold_s: float = 1.2) -> tuple[float, np.ndarray]:
    """Median add_scan time on the simulator's Mid-360 frames (campus_crowd route), and the
    IMU-rate output latency (add_imu + latest_pose) while the graph runs."""
    from scipy.spatial.transform import Rotation

    from stack.drivers.sim.simulator import Simulator

    sim = Simulator.from_name("campus_crowd")
    T = {}
    for t in sim.tf_static():
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat(np.r_[t.quat_wxyz[1:], t.quat_wxyz[0]]).as_matrix()
        M[:3, 3] = t.xyz_m
        T[t.child] = M
    cfg = SlamConfig(odometry=OdometryConfig(max_num_threads=threads))
    p = SlamPipeline(cfg)
    p.set_extrinsics(T.get("lidar", np.eye(4)), T.get("imu", np.eye(4)))
    durations, lat, node_lat, cpu, done = [], [], [], [], 0
    out = None
    gap = cfg.imu.max_imu_gap_s
    bar = tqdm(total=frames, desc=f"sim Mid-360 frames ({threads} thr)", file=sys.stderr)
    while done < frames and sim.time_ns < 120e9:
        tick = sim.step(sim.route_command() if sim.time_ns > hold_s * 1e9 else None)
        for k in range(len(tick.imu.stamp_ns)):
            st, acc, gyr = int(tick.imu.stamp_ns[k]), tick.imu.accel_mps2[k], tick.imu.gyro_radps[k]
            if out is not None:  # the slam node's /odom path: the propagator it seeds per scan
                t0 = time.perf_counter()
                if out.add_imu(st * 1e-9, acc, gyr, gap):
                    out.pose()
                node_lat.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            p.add_imu(st, acc, gyr)
            p.latest_pose()
            if p.graph.active:
                lat.append(time.perf_counter() - t0)
        for f in tick.lidar:
            t0, c0 = time.perf_counter(), time.process_time()
            r = p.add_scan(int(f.stamp_ns), np.asarray(f.xyz, float), f.time_offset_s)
            if r.status == "ok" and r.mode == "lidar_inertial":
                durations.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                done += 1
                bar.update()
            out = p.output_seed()
    bar.close()
    sim.close()
    return float(np.median(durations)), np.array(lat), np.array(node_lat), float(np.median(cpu))


def _kitti(threads: int, frames: int) -> float | None:
    path = data_root() / "lidar" / "kitti00_frames_0_1.npz"
    if not path.exists():
        return None
    d = np.load(path)
    scans = [d["scan0"].astype(float), d["scan1"].astype(float)]
    cfg = SlamConfig(
        use_imu=False, imu_wait_s=0.0, odometry=OdometryConfig(max_num_threads=threads)
    )
    p = SlamPipeline(cfg)
    durations = []
    for k in tqdm(range(frames), desc=f"kitti frames ({threads} thr)", file=sys.stderr):
        t0 = time.perf_counter()
        p.add_scan(int(k * 1e8), scans[k % 2], None)
        durations.append(time.perf_counter() - t0)
    return float(np.median(durations[1:]))


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="Mid-360 frames per run")
    ap.add_argument("--sim-frames", type=int, default=40, help="simulator frames per run")
    ap.add_argument("--kitti-frames", type=int, default=10)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cores = os.cpu_count() or 1
    out: dict = {"cores": cores, "mid360_points": args.points}
    rows = []
    lat_all = None
    for threads, label in ((1, "1"), (0, f"all ({cores})")):
        med, lat, cpu = _mid360(threads, args.frames, args.points)
        key = "1thread" if threads == 1 else "allcores"
        out[f"mid360_fps_{key}"] = 1.0 / med
        out[f"mid360_frame_ms_p50_{key}"] = med * 1e3
        out[f"mid360_cpu_ms_p50_{key}"] = cpu * 1e3
        rows.append(("Mid-360 synthetic (LiDAR+IMU)", label, med * 1e3, 1.0 / med, cpu * 1e3))
        if threads == 1:
            lat_all = lat
        sm, slat, nlat, scpu = _sim_mid360(threads, args.sim_frames)
        out[f"sim_mid360_fps_{key}"] = 1.0 / sm
        out[f"sim_mid360_frame_ms_p50_{key}"] = sm * 1e3
        out[f"sim_mid360_cpu_ms_p50_{key}"] = scpu * 1e3
        rows.append(("Mid-360 simulator campus_crowd", label, sm * 1e3, 1.0 / sm, scpu * 1e3))
        if threads == 1:
            out["sim_imu_output_latency_ms_p50"] = _pct_ms(slat, 50)
            out["sim_imu_output_latency_ms_p99"] = _pct_ms(slat, 99)
            out["node_imu_output_latency_ms_p50"] = _pct_ms(nlat, 50)
            out["node_imu_output_latency_ms_p99"] = _pct_ms(nlat, 99)
        km = _kitti(threads, args.kitti_frames)
        if km is not None:
            out[f"kitti_fps_{key}"] = 1.0 / km
            out[f"kitti_frame_ms_p50_{key}"] = km * 1e3
            rows.append(("KITTI 00 (LiDAR only)", label, km * 1e3, 1.0 / km, float("nan")))
    out["imu_output_latency_ms_p50"] = _pct_ms(lat_all, 50)
    out["imu_output_latency_ms_p99"] = _pct_ms(lat_all, 99)
    out["mid360_target_fps"] = 30.0
    out["mid360_fps_ratio_to_target_1thread"] = out["mid360_fps_1thread"] / 30.0
    # CPU time per frame (all the process's threads) is what a loaded machine does not
    # inflate; wall time and fps are what the robot sees
    print(f"{'frames':<32}{'threads':<10}{'ms/frame p50':>14}{'fps':>8}{'cpu ms p50':>12}")
    for name, thr, ms, fps, cpu_ms in rows:
        print(f"{name:<32}{thr:<10}{ms:>14.1f}{fps:>8.1f}{cpu_ms:>12.1f}")
    print(
        f"IMU-rate output latency: p50 {out['imu_output_latency_ms_p50']:.3f} ms, "
        f"p99 {out['imu_output_latency_ms_p99']:.3f} ms (target < 2 ms)"
    )
    print(
        f"IMU-rate output latency (simulator): p50 {out['sim_imu_output_latency_ms_p50']:.3f} ms,"
        f" p99 {out['sim_imu_output_latency_ms_p99']:.3f} ms"
    )
    print(
        f"IMU-rate output latency (node /odom path): p50 "
        f"{out['node_imu_output_latency_ms_p50']:.3f} ms, "
        f"p99 {out['node_imu_output_latency_ms_p99']:.3f} ms"
    )
    print(f"Mid-360 target 30 fps; 1-thread ratio {out['mid360_fps_ratio_to_target_1thread']:.2f}")
    if args.json:
        print(json.dumps(out))
    return 0


def _pct_ms(latencies_s: list[float], q: float) -> float:
    """A percentile in ms; NaN when the IMU graph never started (too few frames)."""
    return float(np.percentile(latencies_s, q) * 1e3) if len(latencies_s) else float("nan")


if __name__ == "__main__":
    raise SystemExit(main())
