"""Simulator speed: real-time factor with LiDAR+IMU, with the camera on, and LiDAR points/s.

Baseline in the same run: physics, controller and crowd with every sensor off. Each
configuration steps the scenario in lockstep (fixed 50 ms ticks, the route follower driving) and
times every tick. Real-time factor = simulated time / wall time (above 1 = faster than real
time). Prints a table; with --json the last line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

import stack.drivers.sim  # noqa: F401  (headless GL backend before mujoco loads)
from stack.drivers.sim.config import load_robot, load_scenario
from stack.drivers.sim.simulator import Simulator


def _run(scenario: str, seconds: float, lidar: bool, camera: bool) -> dict:
    rc = load_robot()
    rc = rc.model_copy(
        update={
            "lidar": rc.lidar.model_copy(update={"enabled": lidar}),
            "camera": rc.camera.model_copy(update={"enabled": camera}),
        }
    )
    sim = Simulator(load_scenario(scenario), rc)
    sim.step(sim.route_command())  # warm-up (numba compilation of the crowd model)
    ticks = round(seconds / sim.scenario.sim.control_dt_s)
    wall = np.zeros(ticks)
    points = 0
    for k in range(ticks):
        t0 = time.perf_counter()
        tick = sim.step(sim.route_command())
        wall[k] = time.perf_counter() - t0
        points += sum(f.xyz.shape[0] for f in tick.lidar)
    sim.close()
    sim_s = ticks * sim.scenario.sim.control_dt_s
    return {
        "rtf": sim_s / wall.sum(),
        "tick_ms_p50": float(np.median(wall) * 1e3),
        "tick_ms_p99": float(np.percentile(wall, 99) * 1e3),
        "points_per_sim_s": points / sim_s,
        "rays_per_sim_s": (sim.lidar.rays_cast - sim.lidar.per_slice * 10) / sim_s if lidar else 0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="campus_crowd")
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per config")
    ap.add_argument("--camera-seconds", type=float, default=2.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = {}
    for name, lidar, camera, secs in (
        ("physics_only", False, False, args.seconds),
        ("lidar_imu", True, False, args.seconds),
        ("lidar_imu_camera", True, True, args.camera_seconds),
    ):
        print(f"running {name} ...", file=sys.stderr)
        rows[name] = _run(args.scenario, secs, lidar, camera)
    base = rows["physics_only"]["rtf"]
    print(f"scenario {args.scenario}: real-time factor (sim s / wall s), lockstep 50 ms ticks")
    print(
        f"{'config':<18}{'RTF':>8}{'tick p50 ms':>13}{'tick p99 ms':>13}"
        f"{'pts/sim s':>12}{'vs base':>9}"
    )
    for name, r in rows.items():
        print(
            f"{name:<18}{r['rtf']:>8.2f}{r['tick_ms_p50']:>13.1f}{r['tick_ms_p99']:>13.1f}"
            f"{r['points_per_sim_s']:>12.0f}{r['rtf'] / base:>9.2f}"
        )
    li = rows["lidar_imu"]
    wall_pts = li["rays_per_sim_s"] * li["rtf"]
    print(
        f"LiDAR: {li['rays_per_sim_s']:.0f} rays per sim second, {li['points_per_sim_s']:.0f} "
        f"returns per sim second, {wall_pts:.0f} rays cast per wall second"
    )
    if args.json:
        out = {f"{n}_{k}": v for n, r in rows.items() for k, v in r.items()}
        out["lidar_rays_per_wall_s"] = wall_pts
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
