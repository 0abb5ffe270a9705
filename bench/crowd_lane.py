"""How far a robot that keeps one lane gets through a corridor scenario's crowd: the crowd
model alone (``stack/drivers/sim/crowd.py``), no stack, no sensors.

The crowd walks the scenario's walk graph for ``--warm-s`` with the robot at its start; then
the robot drives along the corridor at ``--speed`` m/s on a lane a fixed offset from the
corridor's axis (``--lanes``, m, + to the left), moving a step only where that step leaves at
least ``--clear`` m between its centre and every walker's (or, nearer than that already, where
it takes it no nearer anyone and keeps 0.6 m), and stands otherwise. It is what the planner's
MPC asks of itself with its pedestrian margin (0.35 + 0.3 + 0.3 m) and its passive clearance.
Each lane and clearance runs for ``--seeds`` crowd seeds; the table gives how many reached
``--goal-m`` along the corridor within ``--seconds`` (corridor_crowd: the brown door's 2.5 m
standoff band begins 7.1 m from the start), the time they took, the distance made, and the
least distance between the robot's centre and a walker's over the runs (the crowd's walkers
never step nearer the robot themselves, ``Crowd._keep_out_of_robot``: what comes nearer than
the clearance, the robot brought there). The
lanes compare with each other in the same run: the axis, where the stack's robot stood in the
jam (about 0.1 m right of it), and the right-hand lane the crowd leaves to a robot going its
way (the crowd keeps 0.85 m from the robot's centre, and a walker's centre stays within 0.65 m
of the axis of a 1.8 m corridor).

    python bench/crowd_lane.py [--scenario corridor_crowd] [--lanes 0 -0.13 -0.3]
        [--clear 0.95 0.8] [--seeds 4] [--seconds 120] [--json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stack.drivers.sim.config import ScenarioConfig, load_scenario, load_world
from stack.drivers.sim.crowd import Crowd
from stack.drivers.sim.world import World, build_world

log = logging.getLogger("bench.crowd_lane")

NEAR_M = 0.6  # never nearer a walker's centre than this (robot 0.35 + walker 0.25: touching)


def corridor(scenario: str) -> tuple[ScenarioConfig, World]:
    """The scenario and its world; SystemExit when its crowd does not walk a corridor."""
    sc = load_scenario(scenario)
    world = build_world(load_world(sc.world), sc.seed)
    if sc.crowd.area != "corridor" or not world.corridors:
        raise SystemExit(f"scenario {scenario}: its crowd does not walk a corridor")
    return sc, world


def drive(
    sc: ScenarioConfig,
    world: World,
    lane_m: float,
    clear_m: float,
    seed: int,
    seconds: float,
    warm_s: float,
    speed_mps: float,
    goal_m: float,
) -> tuple[float, float | None, float]:
    """(distance made along the corridor in ``seconds``, time to ``goal_m`` or None, the least
    distance between the robot's centre and a walker's over the run)."""
    a, b = (np.asarray(p, float) for p in world.corridors[0])
    axis = (b - a) / np.linalg.norm(b - a)
    left = np.array([-axis[1], axis[0]])
    start = a.copy()
    crowd = Crowd(sc.crowd, world, np.random.default_rng(seed), 10_000, start)
    dt = 1.0 / sc.crowd.rate_hz
    for _ in range(round(warm_s / dt)):
        crowd.step(start, np.zeros(2))
    robot = start + lane_m * left
    step = speed_mps * dt * axis
    reached = None
    least = np.inf
    for k in range(round(seconds / dt)):
        nxt = robot + step
        d_next = np.linalg.norm(crowd.pos - nxt, axis=1).min(initial=np.inf)
        d_now = np.linalg.norm(crowd.pos - robot, axis=1).min(initial=np.inf)
        # on where the step keeps the clearance, or takes the robot no nearer anyone
        go = d_next >= clear_m or (d_next >= min(d_now, clear_m) and d_next >= NEAR_M)
        if go:
            robot = nxt
        crowd.step(robot, step / dt if go else np.zeros(2))
        least = min(least, float(np.linalg.norm(crowd.pos - robot, axis=1).min(initial=np.inf)))
        if reached is None and float(np.dot(robot - start, axis)) >= goal_m:
            reached = (k + 1) * dt
    return float(np.dot(robot - start, axis)), reached, least


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="corridor_crowd")
    ap.add_argument("--lanes", type=float, nargs="+", default=[0.0, -0.13, -0.3], metavar="M")
    ap.add_argument("--clear", type=float, nargs="+", default=[0.95, 0.8], metavar="M")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--warm-s", type=float, default=20.0)
    ap.add_argument("--speed", type=float, default=0.6, help="m/s")
    ap.add_argument("--goal-m", type=float, default=7.1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.seeds < 1 or args.seconds <= 0 or args.speed <= 0:
        ap.error("--seeds, --seconds and --speed must be positive")
    sc, world = corridor(args.scenario)
    rows = []
    for lane in args.lanes:
        for clear in args.clear:
            made, times, least = [], [], []
            for seed in range(args.seeds):
                m, t, near = drive(
                    sc,
                    world,
                    lane,
                    clear,
                    seed,
                    args.seconds,
                    args.warm_s,
                    args.speed,
                    args.goal_m,
                )
                made.append(m)
                times.append(t)
                least.append(near)
                log.info(
                    "lane %+.2f m, clear %.2f m, seed %d: %.1f m, %s",
                    lane,
                    clear,
                    seed,
                    m,
                    "-" if t is None else f"{t:.1f} s",
                )
            got = [t for t in times if t is not None]
            rows.append(
                {
                    "lane_m": lane,
                    "clear_m": clear,
                    "reached": len(got),
                    "runs": len(times),
                    "time_to_goal_s_median": round(float(np.median(got)), 2) if got else None,
                    "time_to_goal_s_max": round(max(got), 2) if got else None,
                    "made_m_median": round(float(np.median(made)), 2),
                    "least_distance_m": round(min(least), 3),
                }
            )
    print(
        f"{args.scenario}: {args.seeds} crowd seeds, {args.seconds:.0f} s, goal "
        f"{args.goal_m} m along the corridor, {args.speed} m/s"
    )
    print(
        f"{'lane m':>7} {'clear m':>8} {'reached':>8} {'t p50 s':>8} {'t max s':>8} "
        f"{'made p50 m':>11} {'least m':>8}"
    )
    for r in rows:
        t50 = "-" if r["time_to_goal_s_median"] is None else f"{r['time_to_goal_s_median']:.1f}"
        tmx = "-" if r["time_to_goal_s_max"] is None else f"{r['time_to_goal_s_max']:.1f}"
        print(
            f"{r['lane_m']:>+7.2f} {r['clear_m']:>8.2f} {r['reached']:>4}/{r['runs']:<3} "
            f"{t50:>8} {tmx:>8} {r['made_m_median']:>11.1f} {r['least_distance_m']:>8.2f}"
        )
    if args.json:
        print(json.dumps({"scenario": args.scenario, "rows": rows}))


if __name__ == "__main__":
    main()
