"""MPC solve time on randomised walkway scenes, closed loop and warm-started.

Each scene is a curved walkway (random width and bend) between curbs, a global path along it
at a random lateral offset, and pedestrians walking along and across it with constant-velocity
predictions. The robot runs the MPC in closed loop for ``--ticks`` steps; at every tick the
same problem (same state, path, grid and predictions) is also solved by the IPOPT-defaults
baseline and, optionally, by the tuned IPOPT, each with its own warm start. Reported: p50 and
p99 solve time per horizon and pedestrian count, the ratio to the baseline, fallbacks, and the
closed-loop minimum curb and pedestrian clearances.

    python bench/mpc.py [--scenes 4] [--ticks 50] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planning.mpc import MpcConfig, MpcController, bilinear_sample
from planning.traversability import signed_distance

RES = 0.1


def make_scene(rng: np.random.Generator, n_peds: int, horizon: int, dt: float) -> dict:
    """A curved walkway, a path along it and pedestrian trajectories (position per tick)."""
    length = 40.0
    half_w = rng.uniform(1.2, 2.0)
    amp, wl = rng.uniform(0.5, 3.0), rng.uniform(15.0, 30.0)
    origin = np.array([-5.0, -10.0])
    nx, ny = int((length + 10) / RES), int(20 / RES)
    x = origin[0] + (np.arange(nx) + 0.5) * RES
    y = origin[1] + (np.arange(ny) + 0.5) * RES

    def centre(xx):
        return amp * np.sin(2 * np.pi * xx / wl)

    untrav = np.abs(y[:, None] - centre(x)[None, :]) >= half_w
    sd = signed_distance(untrav, RES, 5.0).astype(np.float64)
    px = np.linspace(0.0, length, 401)
    offset = rng.uniform(-0.5, 0.5) * half_w
    path = np.stack([px, centre(px) + offset], axis=1)
    # pedestrians: along the walkway both ways, some crossing; straight constant velocities
    T = 400
    peds = []
    for _ in range(n_peds):
        if rng.random() < 0.75:
            x0 = rng.uniform(2.0, length)
            vx = rng.choice([-1, 1]) * rng.uniform(0.6, 1.4)
            lane = rng.uniform(-0.8, 0.8) * half_w
            t = np.arange(T) * dt
            xs = x0 + vx * t
            peds.append(np.stack([xs, centre(xs) + lane], axis=1))
        else:
            x0 = rng.uniform(4.0, length)
            y0 = centre(x0) + rng.choice([-1, 1]) * half_w
            vy = -np.sign(y0 - centre(x0)) * rng.uniform(0.5, 1.0)
            t = np.arange(T) * dt
            peds.append(np.stack([np.full(T, x0), y0 + vy * t], axis=1))
    peds_arr = np.array(peds) if peds else np.zeros((0, T, 2))
    yaw0 = np.arctan2(path[1, 1] - path[0, 1], path[1, 0] - path[0, 0])
    return {
        "sd": sd,
        "origin": origin,
        "path": path,
        "peds": peds_arr,
        "pose": np.array([path[0, 0], path[0, 1], yaw0]),
        "horizon": horizon,
    }


def predictions(scene: dict, k: int, horizon: int) -> np.ndarray | None:
    peds = scene["peds"]
    if len(peds) == 0:
        return None
    idx = np.clip(np.arange(k + 1, k + 1 + horizon), 0, peds.shape[1] - 1)
    return peds[:, idx]


def step(pose: np.ndarray, cmd: np.ndarray, dt: float) -> np.ndarray:
    th = pose[2] + 0.5 * dt * cmd[1]
    return np.array(
        [
            pose[0] + dt * cmd[0] * np.cos(th),
            pose[1] + dt * cmd[0] * np.sin(th),
            pose[2] + dt * cmd[1],
        ]
    )


def run_case(horizon: int, n_peds: int, args: argparse.Namespace) -> dict:
    solvers = {
        "tuned": MpcConfig(horizon_steps=horizon, max_pedestrians=n_peds, solver=args.solver),
        "ipopt_defaults": MpcConfig(
            horizon_steps=horizon, max_pedestrians=n_peds, solver="ipopt", ipopt_defaults=True
        ),
    }
    if args.solver != "ipopt":
        solvers["ipopt_tuned"] = MpcConfig(
            horizon_steps=horizon, max_pedestrians=n_peds, solver="ipopt"
        )
    times = {k: [] for k in solvers}
    fails = dict.fromkeys(solvers, 0)
    min_curb, min_ped = np.inf, np.inf
    rng = np.random.default_rng(args.seed + 1000 * horizon + n_peds)
    need = None
    for _ in range(args.scenes):
        scene = make_scene(rng, n_peds, horizon, solvers["tuned"].dt_s)
        ctrls = {k: MpcController(c) for k, c in solvers.items()}
        cfg = solvers["tuned"]
        need = cfg.robot_radius_m + cfg.pedestrian_radius_m + cfg.pedestrian_margin_m
        pose, vel = scene["pose"], np.zeros(2)
        for k in range(args.ticks):
            pred = predictions(scene, k, horizon)
            res = {}
            for name, ctrl in ctrls.items():
                t0 = time.perf_counter()
                res[name] = ctrl.solve(
                    pose, vel, scene["path"], scene["sd"], RES, scene["origin"], pred
                )
                times[name].append(time.perf_counter() - t0)
                fails[name] += int(not res[name].ok)
            vel = res["tuned"].command
            pose = step(pose, vel, cfg.dt_s)
            sd, _ = bilinear_sample(scene["sd"], RES, scene["origin"], pose[None, :2])
            min_curb = min(min_curb, float(sd[0]))
            if len(scene["peds"]):
                now = scene["peds"][:, min(k + 1, scene["peds"].shape[1] - 1)]
                min_ped = min(min_ped, float(np.min(np.linalg.norm(now - pose[:2], axis=1))))
    out = {"horizon": horizon, "pedestrians": n_peds, "solves": len(times["tuned"])}
    for name, t in times.items():
        ms = np.array(t) * 1e3
        out[f"{name}_ms_p50"] = float(np.percentile(ms, 50))
        out[f"{name}_ms_p99"] = float(np.percentile(ms, 99))
        out[f"{name}_fallbacks"] = fails[name]
    out["speedup_p50"] = out["ipopt_defaults_ms_p50"] / out["tuned_ms_p50"]
    out["speedup_p99"] = out["ipopt_defaults_ms_p99"] / out["tuned_ms_p99"]
    out["min_curb_distance_m"] = min_curb
    out["curb_margin_m"] = solvers["tuned"].curb_margin_m
    out["min_pedestrian_distance_m"] = min_ped if np.isfinite(min_ped) else None
    out["pedestrian_clearance_m"] = need
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver", default="fatrop", choices=["fatrop", "ipopt", "sqp"])
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 30])
    ap.add_argument("--pedestrians", type=int, nargs="+", default=[0, 10, 30])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cases = [(h, p) for h in args.horizons for p in args.pedestrians]
    rows = [run_case(h, p, args) for h, p in tqdm(cases, desc="mpc bench", file=sys.stderr)]
    tuned = f"{args.solver} tuned"
    hdr = (
        f"{'N':>3} {'peds':>4} {'solves':>6} | {tuned + ' p50':>16} {'p99':>7} | "
        f"{'ipopt tuned p50':>15} {'p99':>7} | {'ipopt dflt p50':>14} {'p99':>7} | "
        f"{'x p50':>6} {'x p99':>6} | {'fallbk':>6} {'min curb':>8} {'min ped':>7}"
    )
    print(f"MPC solve time (ms), curb constraints on, {args.scenes} scenes x {args.ticks} ticks")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        it = r.get("ipopt_tuned_ms_p50", r["tuned_ms_p50"])
        it99 = r.get("ipopt_tuned_ms_p99", r["tuned_ms_p99"])
        mp = r["min_pedestrian_distance_m"]
        print(
            f"{r['horizon']:>3} {r['pedestrians']:>4} {r['solves']:>6} | "
            f"{r['tuned_ms_p50']:>16.2f} {r['tuned_ms_p99']:>7.2f} | {it:>15.2f} {it99:>7.2f} | "
            f"{r['ipopt_defaults_ms_p50']:>14.2f} {r['ipopt_defaults_ms_p99']:>7.2f} | "
            f"{r['speedup_p50']:>6.1f} {r['speedup_p99']:>6.1f} | {r['tuned_fallbacks']:>6} "
            f"{r['min_curb_distance_m']:>8.3f} {'-' if mp is None else f'{mp:.3f}':>7}"
        )
    print(
        f"x = IPOPT-defaults time / {tuned} time on the same problems; min curb: closed-loop "
        f"signed distance (margin {rows[0]['curb_margin_m']} m); min ped: centre distance "
        f"(clearance {rows[0]['pedestrian_clearance_m']:.2f} m)"
    )
    if args.json:
        flat = {}
        for r in rows:
            key = f"n{r['horizon']}_p{r['pedestrians']}"
            for k, v in r.items():
                if k not in ("horizon", "pedestrians"):
                    flat[f"{key}_{k}"] = v
        print(json.dumps(flat))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
