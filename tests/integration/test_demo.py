"""A short lockstep demo of the whole stack, then its recording read back with rerun's reader."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.stack.test_record import read_rrd

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]

EXPECTED = [
    "/world/robot",  # pose from /odom
    "/world/robot/lidar/points",
    "/world/robot/camera/image",
    "/world/robot/camera/free_space",
    "/world/robot/camera/objects/boxes",
    "/world/map/cloud_registered",
    "/world/map/traversability/cost",
    "/world/map/traversability/signed_distance_m",
    "/world/map/objects",
    "/world/map/pedestrians",
    "/world/ground_truth/robot",
    "/world/ground_truth/agents",
]


def test_short_demo_records_every_entity(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "stack.cli",
            "demo",
            "--json",
            "--warmup-s",
            "2",
            "--retry-s",
            "3",
            "--goal-timeout",
            "15",
            "--startup-timeout",
            "240",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads(lines[-1])
    assert summary["error"] == "", summary
    assert summary["goals"] == 1
    # the stack, recorder included, stays within its memory budget (sum of RSS)
    assert 0 < summary["peak_rss_total_mb"] < 6 * 1024
    assert set(summary["peak_rss_mb"]) >= {
        "sim",
        "slam",
        "perception",
        "mapper",
        "planner",
        "recorder",
    }
    run = Path(summary["run_dir"])
    for f in ("run.rrd", "sim.yaml", "planner.yaml", "sim_track.csv", "summary.json"):
        assert (run / f).exists(), f
    ents = read_rrd(run / "run.rrd")
    for path in EXPECTED:
        assert path in ents and ents[path]["rows"] > 0, path
    lo, hi = ents["/world/ground_truth/robot"]["times"]["sim_time"]
    assert (hi - lo) / 1e9 >= 0.8 * summary["sim_time_s"] - 1.0
    lo, hi = ents["/world/robot/lidar/points"]["times"]["sim_time"]
    assert (hi - lo) / 1e9 >= 0.8 * summary["sim_time_s"] - 1.0
