"""``curbside demo`` and ``curbside bench nav``: the whole stack on simulated scenarios.

    curbside demo [--goal TEXT ...] [--scenario S] [--realtime] [--json]
    curbside bench nav --scenarios PATH [--json]

The demo needs no robot and no data: it starts the router, the simulator (in lockstep unless
``--realtime``), slam, perception, mapper, planner and the recorder; sends the scenario's goals
(or those given with ``--goal``); waits for each outcome; prints a summary with the peak memory
of every process; and leaves ``runs/<stamp>/`` with ``run.rrd``, the effective configs, the
processes' logs and the simulator's ground-truth track. The navigation benchmark does the same
over one scenario file or a folder of them and prints a table per goal and in total, and a PNG
of the trajectories.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from datetime import datetime
from pathlib import Path

from stack.drivers.sim.config import load_scenario
from stack.launch import load_stack, with_router_port
from stack.node import setup_logging
from stack.paths import CONFIG_DIR, REPO_ROOT
from stack.runner import GroundTruthTarget, RunResult, StackRun, as_dict, score_run, totals

log = logging.getLogger("curbside.demo")
DEMO_SCENARIO = "demo_red_door"
_SIM_BUILD = threading.Lock()


def _gt_targets(scenario: str, texts: list[str] | None) -> list[GroundTruthTarget | None]:
    """Ground-truth targets of the goals: the scenario's own, in order (``texts`` None), or
    those of goals given by hand whose text is one of the scenario's (None for the others).

    The scenario's goals are taken by position, not looked up by text, so that a scenario may
    give the same words twice ("go to the door" at two places) and each keeps its own target.
    """
    from stack.drivers.sim.simulator import Simulator

    with _SIM_BUILD:  # one in-process simulator at a time (MuJoCo's renderer context)
        sim = Simulator.from_name(scenario)
        try:
            targets = [
                GroundTruthTarget((float(g.position_m[0]), float(g.position_m[1])), g.footprint_m)
                for g in sim.goals
            ]
            by_text = {g.text: t for g, t in zip(sim.goals, targets, strict=True)}
        finally:
            sim.close()
    if texts is None:
        return targets
    return [by_text.get(t) for t in texts]


def run_scenario(
    scenario: str,
    goals: list[str] | None,
    args: argparse.Namespace,
    run_dir: Path | None = None,
    abort: threading.Event | None = None,
) -> RunResult:
    sc = load_scenario(scenario)
    texts = goals or [g.text for g in sc.goals]
    gt = _gt_targets(scenario, goals or None)
    stack = load_stack(args.stack)
    if args.port is not None:
        stack = with_router_port(stack, args.port)
    run = StackRun(
        scenario,
        stack,
        run_dir=run_dir,
        realtime=args.realtime,
        record=not args.no_record,
        camera_rate_hz=args.camera_rate,
        abort=abort,
    )
    results = []
    with run:
        bad = run.wait_healthy(args.startup_timeout)
        if bad:
            res = run.finish([])
            res.error = f"processes not healthy: {', '.join(bad)} (logs in {run.run_dir})"
            return res
        # let slam initialise and the first maps and detections arrive
        run.wait_sim_time(args.warmup_s, wall_timeout_s=args.wall_timeout)
        for text in texts:
            log.info("goal: %s", text)
            g = run.run_goal(text, args.goal_timeout, args.wall_timeout, args.retry_s)
            log.info("goal %r: %s (%s)", text, g.outcome, g.reason)
            results.append(g)
        res = run.finish(results)
    return score_run(res, gt)


def _fmt(v: float, nd: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def print_goals(results: list[RunResult]) -> None:
    hdr = (
        f"{'scenario':<18}{'goal':<34}{'outcome':<11}{'ok':>3}{'coll':>5}{'curb':>5}"
        f"{'curb clr m':>11}{'ped m':>7}{'path/short':>11}{'time s':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        if r.error:
            print(f"{Path(r.scenario).stem:<18}{'(run failed)':<34}{r.error}")
        name = Path(r.scenario).stem
        for g in r.goals:
            ok = "y" if g.succeeded else "n"
            print(
                f"{name[:17]:<18}{g.text[:33]:<34}{g.outcome:<11}{ok:>3}"
                f"{g.collisions:>5}{g.curb_violations:>5}{_fmt(g.min_curb_clearance_m):>11}"
                f"{_fmt(g.min_pedestrian_distance_m):>7}{_fmt(g.path_over_shortest):>11}"
                f"{_fmt(g.time_to_goal_s, 1):>8}"
            )


def print_memory(res: RunResult) -> None:
    print(
        "peak resident memory (MiB): "
        + ", ".join(f"{k} {v:.0f}" for k, v in sorted(res.peak_rss_mb.items()))
        + f"; whole stack {res.peak_rss_total_mb:.0f}"
    )


def plot_trajectories(results: list[RunResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stack.runner import read_track

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 5), squeeze=False)
    for ax, r in zip(axes[0], results, strict=True):
        tr = read_track(Path(r.run_dir))
        if len(tr):
            ax.plot(tr[:, 1], tr[:, 2], "-", lw=1.5, label="robot (ground truth)")
        for g in r.goals:
            if g.gt_target_xy_m:
                ax.plot(*g.gt_target_xy_m, "r*", ms=12)
                ax.annotate(g.text, g.gt_target_xy_m, fontsize=7)
        ax.set_title(Path(r.scenario).stem)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stack", type=Path, default=None, help="process table (config/stack.yaml)")
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help="the router's port on 127.0.0.1 (0: a free one); the demo defaults to the stack's, "
        "the benchmark to a free one, so that runs side by side do not share a bus (with "
        "--jobs above 1 a given port is the first of consecutive ones, one per scenario)",
    )
    p.add_argument("--realtime", action="store_true", help="real-time simulation (not lockstep)")
    p.add_argument("--no-record", action="store_true", help="do not run the recorder")
    p.add_argument("--camera-rate", type=float, default=None, metavar="HZ")
    p.add_argument("--warmup-s", type=float, default=3.0, help="sim seconds before the goals")
    p.add_argument(
        "--retry-s",
        type=float,
        default=20.0,
        help="sim seconds to retry a goal whose target is not yet mapped",
    )
    p.add_argument("--goal-timeout", type=float, default=120.0, help="sim seconds per goal")
    p.add_argument("--wall-timeout", type=float, default=1800.0, help="wall seconds per goal")
    p.add_argument("--startup-timeout", type=float, default=180.0)
    p.add_argument("--json", action="store_true")


def _exit_on_sigterm() -> None:
    """SIGTERM ends the run like Ctrl-C: the supervisor then stops every process it started."""

    def _handler(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _handler)


def demo_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="curbside demo", description=__doc__.splitlines()[0])
    p.add_argument("--goal", action="append", default=None, help="a goal in words (repeatable)")
    p.add_argument("--scenario", default=DEMO_SCENARIO)
    _common(p)
    args = p.parse_args(argv)
    setup_logging("demo", "INFO")
    _exit_on_sigterm()
    run_dir = REPO_ROOT / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S")
    res = run_scenario(args.scenario, args.goal, args, run_dir)
    print_goals([res])
    print_memory(res)
    t = totals([res])
    print(
        f"run folder: {res.run_dir}  sim time {res.sim_time_s:.1f} s, wall {res.wall_time_s:.0f} s"
    )
    summary = {
        "scenario": res.scenario,
        "run_dir": res.run_dir,
        "reached": all(g.succeeded for g in res.goals) and bool(res.goals),
        **t,
        "path_length_m": sum(g.path_length_m for g in res.goals if math.isfinite(g.path_length_m)),
        "sim_time_s": res.sim_time_s,
        "wall_time_s": res.wall_time_s,
        "peak_rss_mb": res.peak_rss_mb,
        "peak_rss_total_mb": res.peak_rss_total_mb,
        "error": res.error,
    }
    (run_dir / "summary.json").write_text(json.dumps({**summary, **as_dict(res)}, indent=1))
    if args.json:
        print(json.dumps(summary))
    return 0 if summary["reached"] else 1


def _run_all(
    one: Callable[[int, Path], RunResult],
    files: list[Path],
    jobs: int,
    abort: threading.Event,
    out: Path,
) -> list[RunResult]:
    """``one`` over the scenario files, ``jobs`` at a time, in file order.

    The runs go in worker threads, and Ctrl-C (or SIGTERM) reaches only this one: on it the
    runs under way are aborted (each stops its processes within a few seconds), those not
    started are dropped, the results of the finished ones are kept in ``results.json``, and the
    interruption goes on up.
    """
    pool = ThreadPoolExecutor(max_workers=jobs)
    futures = [pool.submit(one, i, f) for i, f in enumerate(files)]
    try:
        # waits with a timeout, so that the interruption is taken at once even where the
        # signal does not wake a blocked wait
        while wait(futures, timeout=0.5).not_done:
            pass
        results = [f.result() for f in futures]
    except BaseException:
        for f in futures:  # those not started first, so that none starts once aborted
            f.cancel()
        abort.set()
        log.warning("interrupted: stopping the runs under way and dropping those not started")
        pool.shutdown(wait=True)
        done = [f.result() for f in futures if f.done() and not f.cancelled() and not f.exception()]
        if done:
            (out / "results.json").write_text(json.dumps([as_dict(r) for r in done], indent=1))
            log.warning("results of the %d finished runs: %s", len(done), out / "results.json")
        raise
    pool.shutdown()
    return results


def bench_nav_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="curbside bench nav", description="navigation benchmark")
    p.add_argument(
        "--scenarios",
        type=Path,
        default=CONFIG_DIR / "scenarios",
        help="a scenario file or a folder of them",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (runs/nav-<stamp>)")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="scenarios run side by side, each stack on a router port of its own (lockstep "
        "runs give the same figures; on a machine with spare cores the bench ends sooner)",
    )
    _common(p)
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error(f"--jobs must be at least 1, got {args.jobs}")
    if args.port is None:
        args.port = 0
    setup_logging("bench-nav", "INFO")
    _exit_on_sigterm()
    files = sorted(args.scenarios.glob("*.yaml")) if args.scenarios.is_dir() else [args.scenarios]
    files = [f for f in files if load_scenario(f).goals]
    if not files:
        print(f"no scenario with goals in {args.scenarios}", file=sys.stderr)
        return 2
    out = args.out or REPO_ROOT / "runs" / f"nav-{datetime.now():%Y%m%d-%H%M%S}"
    out.mkdir(parents=True, exist_ok=True)

    abort = threading.Event()

    def one(i: int, f: Path) -> RunResult:
        print(f"[{i + 1}/{len(files)}] {f.stem}", file=sys.stderr, flush=True)
        # runs side by side never share a bus: a given port is the first of one per scenario
        run_args = args
        if args.jobs > 1 and args.port:
            run_args = argparse.Namespace(**{**vars(args), "port": args.port + i})
        return run_scenario(str(f), None, run_args, out / f.stem, abort=abort)

    results = _run_all(one, files, args.jobs, abort, out)
    print_goals(results)
    t = totals(results)
    print(
        f"total: {t['goals']} goals, success {t['success_rate'] * 100:.0f} %, collisions "
        f"{t['collisions']}, curb violations {t['curb_violations']}, min curb clearance "
        f"{_fmt(t['min_curb_clearance_m'])} m, min pedestrian distance "
        f"{_fmt(t['min_pedestrian_distance_m'])} m"
    )
    plot_trajectories(results, out / "trajectories.png")
    print(f"trajectories: {out / 'trajectories.png'}")
    (out / "results.json").write_text(json.dumps([as_dict(r) for r in results], indent=1))
    if args.json:
        print(json.dumps(t))
    return 0
