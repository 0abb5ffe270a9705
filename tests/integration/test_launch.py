"""Real processes on loopback, through a router the launcher started."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from stack.launch import State, Supervisor, load_stack
from tests.conftest import free_port

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
PEERS = "tests.integration.peers"


def _stack(tmp_path: Path, body: str) -> tuple[Path, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    f = tmp_path / "stack.yaml"
    f.write_text(f"router:\n  endpoint: {endpoint}\nstatus_period_s: 0.4\nprocesses:\n{body}")
    return f, endpoint


def _run_until(sup: Supervisor, pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sup.poll()
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_two_processes_exchange_bit_for_bit(tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    f, _ = _stack(
        tmp_path,
        f"  - {{name: talker, module: {PEERS}, args: [talker, --seconds, '40'], restart: never}}\n"
        f"  - {{name: listener, module: {PEERS}, restart: never,\n"
        f"      args: [listener, --seconds, '30', --report, '{report}']}}\n",
    )
    sup = Supervisor(load_stack(f))
    try:
        sup.start()
        listener = sup.procs[1]
        assert _run_until(sup, lambda: listener.state == State.EXITED, 60), sup.table()
        assert listener.exit_code == 0
    finally:
        sup.stop()
    r = json.loads(report.read_text())
    for t in ("/lidar/points", "/camera/image_raw", "/imu/data"):
        assert r[t] is not None and r[t]["bit_identical"], (t, r)
    assert r["/lidar/points"]["bytes"] > 2_400_000  # 120k points x 20 bytes
    assert r["points_equal"]
    assert r["service"] == {"reason": "go to the red door", "candidates": ["go to the red door"]}


def test_restart_policy_give_up_and_status(tmp_path: Path) -> None:
    f, endpoint = _stack(
        tmp_path,
        f"  - {{name: sleeper, module: {PEERS}, args: [sleeper], restart: on-failure}}\n"
        f"  - {{name: crasher, module: {PEERS}, args: [crasher], restart: always,\n"
        "      max_restarts: 2, restart_delay_s: 0.1}\n",
    )
    sup = Supervisor(load_stack(f))
    stop = threading.Event()
    try:
        sup.start()
        sleeper, crasher = sup.procs
        assert _run_until(sup, lambda: sleeper.state == State.HEALTHY, 30), sup.table()
        pid = sleeper.proc.pid
        os.kill(pid, signal.SIGKILL)
        assert _run_until(sup, lambda: sleeper.restarts == 1 and sleeper.state == State.HEALTHY, 30)
        assert sleeper.proc.pid != pid
        assert _run_until(sup, lambda: crasher.state == State.GAVE_UP, 30), sup.table()
        assert crasher.restarts == 2 and crasher.exit_code == 3
        t = threading.Thread(target=sup.run, args=(stop,), daemon=True)
        t.start()  # keep publishing the table while `curbside status` reads it
        out = subprocess.run(
            [sys.executable, "-m", "stack.cli", "status", "--connect", endpoint, "--window", "2"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=REPO,
        )
        assert out.returncode == 0, out.stderr
        assert "sleeper" in out.stdout and "healthy" in out.stdout
        crasher_line = next(
            line for line in out.stdout.splitlines() if "crasher" in line and "gave-up" in line
        )
        assert crasher_line
        # a clean stop: SIGTERM reaches the node, which exits within its 2 s stop timeout
        stop.set()
        t.join(5)
    finally:
        sup.stop()
    assert sleeper.state == State.STOPPED and sleeper.exit_code == 0


def test_processes_stop_when_their_supervisor_is_killed(tmp_path: Path) -> None:
    """A supervisor killed with -9 cannot stop its processes: they notice and stop themselves."""
    f, _ = _stack(tmp_path, f"  - {{name: sleeper, module: {PEERS}, args: [sleeper]}}\n")
    script = (
        "import sys, time\n"
        "from stack.launch import State, Supervisor, load_stack\n"
        f"sup = Supervisor(load_stack({str(f)!r}))\n"
        "sup.start()\n"
        "while sup.procs[0].state != State.HEALTHY:\n"
        "    sup.poll(); time.sleep(0.1)\n"
        "print(sup.procs[0].proc.pid, sup.router.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    sup = subprocess.Popen(
        [sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        line = sup.stdout.readline()
        assert line, "the supervisor did not report its process"
        pid, router_pid = (int(v) for v in line.split())
    finally:
        sup.kill()
        sup.wait()
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and (_alive(pid) or _alive(router_pid)):
        time.sleep(0.2)
    alive = {"process": _alive(pid), "router": _alive(router_pid)}
    for p in (pid, router_pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    assert not any(alive.values()), f"outlived their supervisor: {alive}"


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, exited but not yet reaped by init, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
