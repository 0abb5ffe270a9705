"""`curbside bench nav` never puts runs that go side by side on one bus."""

from __future__ import annotations

from pathlib import Path

import pytest

from stack import demo
from stack.paths import REPO_ROOT
from stack.runner import RunResult


@pytest.mark.parametrize(
    ("extra", "expect"),
    [
        (["--jobs", "3", "--port", "7800"], "consecutive"),
        (["--jobs", "1", "--port", "7800"], "same"),
        (["--jobs", "3"], "free"),
    ],
)
def test_runs_side_by_side_get_a_router_port_each(tmp_path: Path, monkeypatch, extra, expect):
    ports: dict[str, int] = {}

    def fake_run(scenario, goals, args, run_dir=None, abort=None):
        ports[Path(scenario).stem] = args.port
        return RunResult(scenario=Path(scenario).stem, run_dir=str(run_dir))

    monkeypatch.setattr(demo, "run_scenario", fake_run)
    scen = REPO_ROOT / "config" / "scenarios"
    argv = ["--scenarios", str(scen), "--out", str(tmp_path), "--no-record", *extra]
    assert demo.bench_nav_main(argv) == 0
    order = sorted(ports)  # the bench runs the files in name order
    assert len(order) >= 3
    got = [ports[k] for k in order]
    if expect == "consecutive":
        assert got == [7800 + i for i in range(len(order))]
    elif expect == "same":
        assert set(got) == {7800}
    else:
        assert set(got) == {0}  # each run's router picks a free port of its own
