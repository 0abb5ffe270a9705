"""MPC solve time and solution quality on randomised walkway scenes, closed loop, warm-started.

Each scene is a curved walkway (random width and bend) between curbs, a global path along it
at a random lateral offset, and pedestrians with constant-velocity predictions. The robot runs
the tuned MPC in closed loop for ``--ticks`` steps; at every tick the same problem (same state,
path, grid and predictions) is also solved, each with its own warm start, by

- ``ipopt tuned``: the same NLP as the tuned solver (pedestrian slots, shared slack), IPOPT
  with the tuned options: what the solver choice alone brings;
- ``ipopt dflt``: the reference, IPOPT with its default options on the full NLP: every
  candidate pedestrian at every step, one slack per pedestrian and step (the formulation before
  the slots), so the ratio covers both the solver and the formulation.

Scenes (``--scene``): ``interact`` (default) places every pedestrian so that it meets the
robot's nominal route during the run: it is at a random lateral offset on the route's point
for a random meeting time within the run, walking along the walkway (either way, or with the
robot) or across it. The robot therefore has pedestrians within reach over the horizon at
every tick; the table counts them (``reach``: pedestrians that can constrain the horizon, mean
per tick). ``walkway`` is the previous scene, pedestrians spread along the whole 40 m walkway,
most of them never near the robot; it is kept to compare.

Quality, against the reference on the same tick: the task cost (tracking, goal, effort,
smoothness; no slack penalties) ratio p50 and p90, the largest predicted pedestrian-clearance
violation and curb-margin violation of each, fallbacks (solver failures or rejected solutions:
the command brakes), and the closed-loop minimum curb and pedestrian clearances.

    python bench/mpc.py [--scenes 4] [--ticks 50] [--scene interact] [--json]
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
T_STEPS = 400  # pedestrian trajectory samples per scene (40 s at 0.1 s)


def _walkway(rng: np.random.Generator) -> dict:
    length = 40.0
    half_w = rng.uniform(1.2, 2.0)
    amp, wl = rng.uniform(0.5, 3.0), rng.uniform(15.0, 30.0)
    origin = np.array([-5.0, -10.0])
    nx, ny = int((length + 10) / RES), int(20 / RES)
    x = origin[0] + (np.arange(nx) + 0.5) * RES
    y = origin[1] + (np.arange(ny) + 0.5) * RES

    def centre(xx: np.ndarray) -> np.ndarray:
        return amp * np.sin(2 * np.pi * xx / wl)

    untrav = np.abs(y[:, None] - centre(x)[None, :]) >= half_w
    sd = signed_distance(untrav, RES, 5.0).astype(np.float64)
    px = np.linspace(0.0, length, 401)
    offset = rng.uniform(-0.5, 0.5) * half_w
    path = np.stack([px, centre(px) + offset], axis=1)
    return {
        "length": length,
        "half_w": half_w,
        "centre": centre,
        "sd": sd,
        "origin": origin,
        "path": path,
    }


def make_scene(
    rng: np.random.Generator, n_peds: int, dt: float, kind: str = "interact", ticks: int = 50
) -> dict:
    """A curved walkway, a path along it and pedestrian trajectories (position per tick)."""
    w = _walkway(rng)
    centre, half_w, length, path = w["centre"], w["half_w"], w["length"], w["path"]
    t = np.arange(T_STEPS) * dt
    peds = []
    # the robot's nominal route: along the path at about 1 m/s from its start
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    for _ in range(n_peds):
        if kind == "interact":
            t_meet = rng.uniform(0.5, ticks * dt + 1.0)
            s = min(1.0 * t_meet, cum[-1])
            mx = float(np.interp(s, cum, path[:, 0]))
            lane = rng.uniform(-0.8, 0.8) * half_w
            my = float(centre(np.array([mx]))[0]) + lane
            mode = rng.random()
            if mode < 0.35:  # towards the robot
                vx, vy = -rng.uniform(0.6, 1.4), 0.0
            elif mode < 0.6:  # with the robot, slower or faster
                vx, vy = rng.uniform(0.5, 1.5), 0.0
            else:  # across the walkway, either side
                vx, vy = 0.0, rng.choice([-1, 1]) * rng.uniform(0.5, 1.0)
            xs = mx + vx * (t - t_meet)
            ys = centre(xs) + lane if vy == 0.0 else my + vy * (t - t_meet)
            peds.append(np.stack([xs, ys], axis=1))
        elif rng.random() < 0.75:
            x0 = rng.uniform(2.0, length)
            vx = rng.choice([-1, 1]) * rng.uniform(0.6, 1.4)
            lane = rng.uniform(-0.8, 0.8) * half_w
            xs = x0 + vx * t
            peds.append(np.stack([xs, centre(xs) + lane], axis=1))
        else:
            x0 = rng.uniform(4.0, length)
            y0 = centre(x0) + rng.choice([-1, 1]) * half_w
            vy = -np.sign(y0 - centre(x0)) * rng.uniform(0.5, 1.0)
            peds.append(np.stack([np.full(T_STEPS, x0), y0 + vy * t], axis=1))
    peds_arr = np.array(peds) if peds else np.zeros((0, T_STEPS, 2))
    yaw0 = np.arctan2(path[1, 1] - path[0, 1], path[1, 0] - path[0, 0])
    return {
        "sd": w["sd"],
        "origin": w["origin"],
        "path": path,
        "peds": peds_arr,
        "pose": np.array([path[0, 0], path[0, 1], yaw0]),
    }


def predictions(scene: dict, k: int, horizon: int) -> np.ndarray | None:
    """Predicted positions (P, horizon, 2) at ticks k+1 .. k+horizon."""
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


def reachable_count(cfg: MpcConfig, pose: np.ndarray, v0: float, pred: np.ndarray | None) -> int:
    """Pedestrians that can constrain the horizon: within the robot's reach plus clearance."""
    if pred is None:
        return 0
    vmax = max(cfg.max_speed_mps, -cfg.min_speed_mps)
    k = np.arange(1, pred.shape[1] + 1)
    reach = np.cumsum(np.minimum(vmax, abs(v0) + cfg.max_accel_mps2 * cfg.dt_s * k)) * cfg.dt_s
    need = cfg.robot_radius_m + cfg.pedestrian_radius_m + cfg.pedestrian_margin_m
    d = np.linalg.norm(pred - pose[:2], axis=2)
    return int(np.sum(np.any(d - need <= reach[None], axis=1)))


def run_case(horizon: int, n_peds: int, args: argparse.Namespace) -> dict:
    # every tick is a solve: the turn on the spot to a path behind the robot (which skips the
    # NLP) is off, so that no tick's time is a turn's
    base = {
        "horizon_steps": horizon,
        "max_pedestrians": n_peds,
        "turn_in_place_above_deg": None,
        "passive_pedestrian_clearance": not args.full_clearance,
    }
    solvers = {
        "tuned": MpcConfig(**base, solver=args.solver),
        "ipopt_defaults": MpcConfig(
            **base,
            solver="ipopt",
            ipopt_defaults=True,
            pedestrian_slots=n_peds,
            pedestrian_slack="per_slot",
        ),
    }
    if args.solver != "ipopt":
        solvers["ipopt_tuned"] = MpcConfig(**base, solver="ipopt")
    times = {k: [] for k in solvers}
    cpu = []
    fails = dict.fromkeys(solvers, 0)
    ped_viol = dict.fromkeys(solvers, 0.0)
    curb_viol = dict.fromkeys(solvers, 0.0)
    cost_ratio = []
    reach = []
    solves = []
    min_curb, min_ped = np.inf, np.inf
    rng = np.random.default_rng(args.seed + 1000 * horizon + n_peds)
    cfg = solvers["tuned"]
    for _ in range(args.scenes):
        scene = make_scene(rng, n_peds, cfg.dt_s, args.scene, args.ticks)
        ctrls = {k: MpcController(c) for k, c in solvers.items()}
        pose, vel = scene["pose"], np.zeros(2)
        for k in range(args.ticks):
            pred = predictions(scene, k, horizon)
            reach.append(reachable_count(cfg, pose, float(vel[0]), pred))
            res = {}
            for name, ctrl in ctrls.items():
                c0 = time.process_time()
                t0 = time.perf_counter()
                r = ctrl.solve(pose, vel, scene["path"], scene["sd"], RES, scene["origin"], pred)
                times[name].append(time.perf_counter() - t0)
                if name == "tuned":
                    cpu.append(time.process_time() - c0)
                    solves.append(r.solves)
                res[name] = r
                fails[name] += int(not r.ok)
                if r.ok:
                    ped_viol[name] = max(ped_viol[name], r.max_pedestrian_violation_m)
                    curb_viol[name] = max(curb_viol[name], r.curb_violation_m)
            a, b = res["tuned"], res["ipopt_defaults"]
            if a.ok and b.ok:
                cost_ratio.append((a.task_cost + 1e-6) / (b.task_cost + 1e-6))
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
        out[f"{name}_max_ped_violation_m"] = ped_viol[name]
        out[f"{name}_max_curb_violation_m"] = curb_viol[name]
    cpu_ms = np.array(cpu) * 1e3
    out["tuned_cpu_ms_p50"] = float(np.percentile(cpu_ms, 50))
    out["tuned_cpu_ms_p99"] = float(np.percentile(cpu_ms, 99))
    out["tuned_resolve_share"] = float(np.mean(np.array(solves) > 1))
    out["speedup_p50"] = out["ipopt_defaults_ms_p50"] / out["tuned_ms_p50"]
    out["speedup_p99"] = out["ipopt_defaults_ms_p99"] / out["tuned_ms_p99"]
    cr = np.array(cost_ratio) if cost_ratio else np.array([np.nan])
    out["task_cost_ratio_p50"] = float(np.percentile(cr, 50))
    out["task_cost_ratio_p90"] = float(np.percentile(cr, 90))
    out["reachable_pedestrians_mean"] = float(np.mean(reach))
    out["reachable_pedestrians_min"] = int(np.min(reach))
    out["min_curb_distance_m"] = min_curb
    out["curb_margin_m"] = cfg.curb_margin_m
    out["min_pedestrian_distance_m"] = min_ped if np.isfinite(min_ped) else None
    out["pedestrian_clearance_m"] = (
        cfg.robot_radius_m + cfg.pedestrian_radius_m + cfg.pedestrian_margin_m
    )
    return out


def print_tables(rows: list[dict], args: argparse.Namespace) -> None:
    tuned = f"{args.solver} tuned"
    print(
        f"MPC solve time (ms, wall), curb constraints on, scene '{args.scene}', "
        f"{args.scenes} scenes x {args.ticks} ticks"
    )
    hdr = (
        f"{'N':>3} {'peds':>4} {'reach':>5} {'solves':>6} | {tuned + ' p50':>16} {'p99':>6} "
        f"{'cpu p50':>7} {'p99':>6} | {'ipopt tuned p50':>15} {'p99':>6} | "
        f"{'ipopt dflt p50':>14} {'p99':>7} | {'x p50':>5} {'x p99':>5}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        it = r.get("ipopt_tuned_ms_p50", r["tuned_ms_p50"])
        it99 = r.get("ipopt_tuned_ms_p99", r["tuned_ms_p99"])
        print(
            f"{r['horizon']:>3} {r['pedestrians']:>4} {r['reachable_pedestrians_mean']:>5.1f} "
            f"{r['solves']:>6} | {r['tuned_ms_p50']:>16.2f} {r['tuned_ms_p99']:>6.2f} "
            f"{r['tuned_cpu_ms_p50']:>7.2f} {r['tuned_cpu_ms_p99']:>6.2f} | "
            f"{it:>15.2f} {it99:>6.2f} | "
            f"{r['ipopt_defaults_ms_p50']:>14.2f} {r['ipopt_defaults_ms_p99']:>7.2f} | "
            f"{r['speedup_p50']:>5.1f} {r['speedup_p99']:>5.1f}"
        )
    print(
        f"reach = pedestrians within the robot's reach over the horizon, mean per tick; cpu = "
        f"process time of the {tuned} solve; x = IPOPT-defaults (full NLP) time / {tuned} time "
        "on the same problems"
    )
    print()
    print("Solution quality against IPOPT defaults on the same ticks")
    hdr = (
        f"{'N':>3} {'peds':>4} | {'cost x p50':>10} {'p90':>5} | {'fallbacks t/it/d':>16} | "
        f"{'ped viol t':>10} {'d':>5} | {'curb viol t':>11} {'d':>5} | {'resolve':>7} | "
        f"{'min curb':>8} {'min ped':>7}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        mp = r["min_pedestrian_distance_m"]
        fb = (
            f"{r['tuned_fallbacks']}/{r.get('ipopt_tuned_fallbacks', '-')}/"
            f"{r['ipopt_defaults_fallbacks']}"
        )
        print(
            f"{r['horizon']:>3} {r['pedestrians']:>4} | {r['task_cost_ratio_p50']:>10.3f} "
            f"{r['task_cost_ratio_p90']:>5.2f} | {fb:>16} | "
            f"{r['tuned_max_ped_violation_m']:>10.3f} "
            f"{r['ipopt_defaults_max_ped_violation_m']:>5.3f} | "
            f"{r['tuned_max_curb_violation_m']:>11.3f} "
            f"{r['ipopt_defaults_max_curb_violation_m']:>5.3f} | "
            f"{r['tuned_resolve_share']:>7.2f} | "
            f"{r['min_curb_distance_m']:>8.3f} {'-' if mp is None else f'{mp:.3f}':>7}"
        )
    print(
        "cost x = task cost (no slack penalties) of the tuned solution / that of IPOPT defaults; "
        "fallbacks tuned/ipopt tuned/ipopt defaults; viol = largest predicted violation (m) of "
        "the pedestrian clearance or curb margin, t tuned, d defaults; resolve = share of ticks "
        "re-solved (curb re-linearised or slots re-assigned); min curb: closed-loop signed "
        f"distance (margin {rows[0]['curb_margin_m']} m); min ped: centre distance (clearance "
        f"{rows[0]['pedestrian_clearance_m']:.2f} m)"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--scenes", type=int, default=8, help="scenes per row (8 x 50 ticks: p99 of 400 solves)"
    )
    ap.add_argument("--ticks", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene", default="interact", choices=["interact", "walkway"])
    ap.add_argument("--solver", default="fatrop", choices=["fatrop", "ipopt", "sqp"])
    ap.add_argument("--horizons", type=int, nargs="+", default=[20, 30])
    ap.add_argument("--pedestrians", type=int, nargs="+", default=[0, 10, 30])
    ap.add_argument(
        "--full-clearance",
        action="store_true",
        help="the whole pedestrian clearance at every step, also from pedestrians who come "
        "nearer the robot than it on their own (MpcConfig.passive_pedestrian_clearance off)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cases = [(h, p) for h in args.horizons for p in args.pedestrians]
    rows = [run_case(h, p, args) for h, p in tqdm(cases, desc="mpc bench", file=sys.stderr)]
    print_tables(rows, args)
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
