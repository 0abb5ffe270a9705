"""Ctrl-C stops `curbside bench nav` at once: the runs under way are aborted (their processes
stopped), the scenarios not started are dropped, and the finished runs' results are kept."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from stack import demo
from stack.paths import REPO_ROOT
from stack.runner import RunAbortedError, RunResult, StackRun


@pytest.mark.parametrize("jobs", [1, 2])
def test_ctrl_c_aborts_the_runs_under_way_and_keeps_the_finished(
    tmp_path: Path, monkeypatch, jobs: int
) -> None:
    started: list[str] = []
    aborted: list[str] = []
    first_done = threading.Event()

    def fake_run(scenario, goals, args, run_dir=None, abort=None):
        name = Path(scenario).stem
        started.append(name)
        if len(started) == 1:
            first_done.set()
            return RunResult(scenario=name, run_dir=str(run_dir))
        # a run under way: it ends only when aborted (a real one would run for minutes)
        if abort.wait(30.0):
            aborted.append(name)
            raise RunAbortedError(f"{name}: aborted")
        return RunResult(scenario=name, run_dir=str(run_dir))

    def interrupt() -> None:
        first_done.wait(10.0)
        time.sleep(0.3)  # the next run is under way
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C

    monkeypatch.setattr(demo, "run_scenario", fake_run)
    scen = REPO_ROOT / "config" / "scenarios"
    argv = ["--scenarios", str(scen), "--out", str(tmp_path), "--no-record", "--jobs", str(jobs)]
    threading.Thread(target=interrupt, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        demo.bench_nav_main(argv)
    # every run under way ended by the abort, none by running its course
    assert len(aborted) == len(started) - 1 >= 1
    n_files = len([f for f in scen.glob("*.yaml") if demo.load_scenario(f).goals])
    assert len(started) <= 1 + jobs < n_files  # the rest were never started
    kept = json.loads((tmp_path / "results.json").read_text())
    assert [r["scenario"] for r in kept] == started[:1]


def test_every_wait_of_a_run_ends_when_it_is_aborted(tmp_path: Path) -> None:
    abort = threading.Event()
    run = StackRun("empty_street", run_dir=tmp_path, record=False, abort=abort)
    threading.Timer(0.3, abort.set).start()
    # no simulator: sim time never moves, and without the abort this returns False after 30 s
    with pytest.raises(RunAbortedError):
        run.wait_sim_time(1000.0, wall_timeout_s=30.0)
    with pytest.raises(RunAbortedError):
        run.wait_healthy(30.0)  # nothing started: never healthy
    with pytest.raises(RunAbortedError):
        run.wait_spares_ready(30.0)
