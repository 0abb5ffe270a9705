"""Benchmark of the slam pipeline: frames per second and IMU-rate output latency.

Frames: the real KITTI 00 frames 0 and 1 (~124k points, alternated, identity-guess registration
on a growing map), synthetic Mid-360-like frames (~20k points per 10 Hz frame, 360 x -7..52
deg, non-repetitive, with motion distortion and a 200 Hz IMU) and the simulator's Mid-360 frames
on the campus_crowd route, each single-threaded and with all cores (kiss-icp's
``max_num_threads``). Frames are generated (and the simulator stepped) once, then every
configuration registers the same frames: the current defaults, and as the baseline of the same
run the previous default (KISS-ICP's point-to-point step also from the IMU guess). Latency: the
time of ``add_imu`` + ``latest_pose`` per IMU sample while the graph runs, p50/p99, and of the
node's /odom path (the propagator ``SlamPipeline.output_seed`` hands the IMU handler after each
scan). Prints a table; ``--json``: its figures as the last line."""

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


def _synthetic_frames(frames: int, points: int) -> tuple:
    """Synthetic Mid-360 frames and their 200 Hz IMU, generated once for every configuration."""
    traj = sy.unicycle(
        lambda t: np.where(t < 1.5, 0.0, 1.5),
        lambda t: np.where(t < 2.0, 0.0, 1.0 * np.sin(t)),
        frames * 0.1 + 2.5,
    )
    boxes = sy.campus_boxes(0)
    ti, acc, gyr = sy.imu_samples(traj)
    scans = [
        sy.scan_at(traj, boxes, k * 0.1, points, frame_index=k)
        for k in tqdm(range(frames), desc="synthetic Mid-360 frames", file=sys.stderr)
    ]
    return ti, acc, gyr, scans


def _mid360(data: tuple, threads: int, odometry: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """add_scan wall times, IMU-rate output latencies and CPU times per fused frame (s)."""
    ti, acc, gyr, scans = data
    cfg = SlamConfig(
        odometry=OdometryConfig(
            voxel_size_m=0.5, max_range_m=40.0, max_num_threads=threads, **odometry
        )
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
    return np.array(durations), np.array(lat), np.array(cpu)


def _sim_frames(frames: int, hold_s: float = 1.2) -> tuple[dict, list]:
    """The simulator's Mid-360 frames and IMU on the campus_crowd route, stepped once.

    Enough ticks for ``frames`` fused frames (the graph starts after its static IMU window);
    returns the extrinsics (base_link <- lidar, imu) and the ticks' (IMU, LiDAR frames).
    """
    from scipy.spatial.transform import Rotation

    from stack.drivers.sim.simulator import Simulator

    sim = Simulator.from_name("campus_crowd")
    T = {}
    for t in sim.tf_static():
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat(np.r_[t.quat_wxyz[1:], t.quat_wxyz[0]]).as_matrix()
        M[:3, 3] = t.xyz_m
        T[t.child] = M
    ticks, n_frames = [], 0
    need = frames + int(np.ceil(hold_s * 10)) + 10
    bar = tqdm(total=need, desc="simulator Mid-360 frames", file=sys.stderr)
    while n_frames < need and sim.time_ns < 120e9:
        tick = sim.step(sim.route_command() if sim.time_ns > hold_s * 1e9 else None)
        lidar = [(int(f.stamp_ns), np.asarray(f.xyz, float), f.time_offset_s) for f in tick.lidar]
        ticks.append((tick.imu, lidar))
        n_frames += len(lidar)
        bar.update(len(lidar))
    bar.close()
    sim.close()
    return T, ticks


def _sim_mid360(data: tuple, threads: int, frames: int, odometry: dict) -> tuple:
    """add_scan wall times on the simulator's fused frames, the IMU-rate output latency
    (add_imu + latest_pose) while the graph runs, the node's /odom path latency, CPU times."""
    T, ticks = data
    cfg = SlamConfig(odometry=OdometryConfig(max_num_threads=threads, **odometry))
    p = SlamPipeline(cfg)
    p.set_extrinsics(T.get("lidar", np.eye(4)), T.get("imu", np.eye(4)))
    durations, lat, node_lat, cpu = [], [], [], []
    out = None
    gap = cfg.imu.max_imu_gap_s
    for imu, lidar in ticks:
        for k in range(len(imu.stamp_ns)):
            st, acc, gyr = int(imu.stamp_ns[k]), imu.accel_mps2[k], imu.gyro_radps[k]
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
        for stamp, xyz, tt in lidar:
            t0, c0 = time.perf_counter(), time.process_time()
            r = p.add_scan(stamp, xyz, tt)
            if r.status == "ok" and r.mode == "lidar_inertial" and len(durations) < frames:
                durations.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            out = p.output_seed()
    return np.array(durations), np.array(lat), np.array(node_lat), np.array(cpu)


def _kitti(threads: int, frames: int) -> np.ndarray | None:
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
    return np.array(durations[1:])


# The previous default, measured in the same run as the comparison baseline: KISS-ICP's
# point-to-point step also from the IMU guess, before the point-to-plane refinement.
BASELINE = {"predicted_point_to_point": True}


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
    synthetic = _synthetic_frames(args.frames, args.points)
    sim = _sim_frames(args.sim_frames)
    for threads, label in ((1, "1"), (0, f"all ({cores})")):
        key = "1thread" if threads == 1 else "allcores"
        for name, prefix, run in (
            ("Mid-360 synthetic", "mid360", lambda o, t=threads: _mid360(synthetic, t, o)),
            (
                "Mid-360 sim campus_crowd",
                "sim_mid360",
                lambda o, t=threads: _sim_mid360(sim, t, args.sim_frames, o),
            ),
        ):
            base = run(BASELINE)
            res = run({})
            for tag, r in (("_baseline", base), ("", res)):
                dur, cpu = r[0], r[-1]
                out[f"{prefix}{tag}_fps_{key}"] = 1.0 / float(np.median(dur))
                out[f"{prefix}{tag}_frame_ms_p50_{key}"] = _pct_ms(dur, 50)
                out[f"{prefix}{tag}_frame_ms_p99_{key}"] = _pct_ms(dur, 99)
                out[f"{prefix}{tag}_cpu_ms_p50_{key}"] = _pct_ms(cpu, 50)
                rows.append(
                    (
                        f"{name}{' (baseline)' if tag else ''}",
                        label,
                        _pct_ms(dur, 50),
                        _pct_ms(dur, 99),
                        1e3 / _pct_ms(dur, 50),
                        _pct_ms(cpu, 50),
                    )
                )
            out[f"{prefix}_speedup_vs_baseline_{key}"] = float(
                np.median(base[0]) / np.median(res[0])
            )
            out[f"{prefix}_cpu_ratio_vs_baseline_{key}"] = float(
                np.median(res[-1]) / np.median(base[-1])
            )
            if threads == 1 and prefix == "mid360":
                lat_all = res[1]
            if threads == 1 and prefix == "sim_mid360":
                out["sim_imu_output_latency_ms_p50"] = _pct_ms(res[1], 50)
                out["sim_imu_output_latency_ms_p99"] = _pct_ms(res[1], 99)
                out["node_imu_output_latency_ms_p50"] = _pct_ms(res[2], 50)
                out["node_imu_output_latency_ms_p99"] = _pct_ms(res[2], 99)
        km = _kitti(threads, args.kitti_frames)
        if km is not None:
            out[f"kitti_fps_{key}"] = 1.0 / float(np.median(km))
            out[f"kitti_frame_ms_p50_{key}"] = _pct_ms(km, 50)
            out[f"kitti_frame_ms_p99_{key}"] = _pct_ms(km, 99)
            rows.append(
                (
                    "KITTI 00 (LiDAR only)",
                    label,
                    _pct_ms(km, 50),
                    _pct_ms(km, 99),
                    1e3 / _pct_ms(km, 50),
                    float("nan"),
                )
            )
    out["imu_output_latency_ms_p50"] = _pct_ms(lat_all, 50)
    out["imu_output_latency_ms_p99"] = _pct_ms(lat_all, 99)
    out["mid360_target_fps"] = 30.0
    # CPU time per frame (all the process's threads) is what a loaded machine does not
    # inflate; wall time and fps are what the robot sees
    print(f"{'frames':<36}{'threads':<10}{'ms p50':>8}{'ms p99':>8}{'fps':>7}{'cpu ms p50':>12}")
    for name, thr, ms, p99, fps, cpu_ms in rows:
        print(f"{name:<36}{thr:<10}{ms:>8.1f}{p99:>8.1f}{fps:>7.1f}{cpu_ms:>12.1f}")
    for prefix, name in (("mid360", "synthetic"), ("sim_mid360", "simulator")):
        print(
            f"{name} Mid-360 vs baseline: wall speed-up "
            f"{out[f'{prefix}_speedup_vs_baseline_1thread']:.2f}x (1 thread), "
            f"{out[f'{prefix}_speedup_vs_baseline_allcores']:.2f}x (all cores); CPU ratio "
            f"{out[f'{prefix}_cpu_ratio_vs_baseline_1thread']:.2f}"
        )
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
    print("Mid-360 target: 30 fps")
    if args.json:
        print(json.dumps(out))
    return 0


def _pct_ms(latencies_s: np.ndarray | None, q: float) -> float:
    """A percentile in ms; NaN when there is none (the IMU graph never started)."""
    return (
        float(np.percentile(latencies_s, q) * 1e3)
        if latencies_s is not None and len(latencies_s)
        else float("nan")
    )


if __name__ == "__main__":
    raise SystemExit(main())
