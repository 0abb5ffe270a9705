"""Warm spares: a restarted process is handed to an already-imported one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stack.launch import State, Supervisor, load_stack
from tests.conftest import free_port

REPO = Path(__file__).resolve().parents[2]
PEERS = "tests.integration.peers"


def _standby(*args: str, stdin: bytes) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stack.standby", *args],
        input=stdin,
        capture_output=True,
        timeout=60,
        cwd=REPO,
    )


def test_standby_runs_main_only_after_go() -> None:
    ran = _standby(PEERS, "crasher", stdin=b"go\n")
    assert ran.returncode == 3  # the crasher's own exit code: its main() ran
    idle = _standby(PEERS, "crasher", stdin=b"")  # the supervisor went away
    assert idle.returncode == 0
    other = _standby(PEERS, "crasher", stdin=b"quit\n")
    assert other.returncode == 0
    pre = _standby("--preload=json,no_such_module_xyz", PEERS, "crasher", stdin=b"go\n")
    assert pre.returncode == 3  # preloads are imported first; a missing one does not stop it
    assert b"could not preload no_such_module_xyz" in pre.stderr
    assert b"could not preload json" not in pre.stderr
    bad = _standby("stack.paths", stdin=b"go\n")  # a module without main()
    assert bad.returncode == 2 and b"no main()" in bad.stderr


def _poll_until(sup: Supervisor, pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sup.poll()
        if pred():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.integration
def test_restart_is_handed_to_the_warm_spare(tmp_path: Path) -> None:
    f = tmp_path / "stack.yaml"
    f.write_text(
        f"router:\n  endpoint: tcp/127.0.0.1:{free_port()}\nstatus_period_s: 0.4\nprocesses:\n"
        f"  - {{name: sleeper, module: {PEERS}, args: [sleeper], restart: always,\n"
        "      restart_delay_s: 0.0, standby: true, spare_delay_s: 1.0}\n"
    )
    sup = Supervisor(load_stack(f))
    try:
        sup.start()
        (m,) = sup.procs
        assert sup._command(m)[1:4] == ["-m", "stack.standby", PEERS]
        assert _poll_until(sup, lambda: m.state == State.HEALTHY, 60), sup.table()
        assert not m.started_warm  # the first start has no spare to take
        assert sup._token_sub is not None  # health from pushed liveliness tokens
        assert m.spare is None  # not at once: its imports would slow the fresh process down
        assert m.spare_state == "none" and sup.spares_not_ready() == ["sleeper"]
        assert _poll_until(sup, lambda: m.spare is not None, 10)
        assert m.spare.poll() is None  # one waits now
        spare_pid, pid = m.spare.pid, m.proc.pid
        # it reports ready once its imports are done; the supervisor shows that and waits on it
        assert _poll_until(sup, lambda: m.spare_state == "ready", 60), m.spare_state
        assert sup.spares_not_ready() == []
        os.kill(pid, signal.SIGKILL)
        assert _poll_until(sup, lambda: m.restarts == 1 and m.state == State.HEALTHY, 60)
        assert m.started_warm and m.proc.pid == spare_pid
        assert m.last_start_latency_s is not None
        assert _poll_until(sup, lambda: m.spare is not None, 10)  # and the next spare
        new_spare = m.spare
    finally:
        sup.stop()
    assert m.state == State.STOPPED and m.exit_code == 0
    assert new_spare.poll() == 0 and m.spare is None  # the spare left without a session


def test_a_dead_process_token_does_not_make_its_successor_healthy(tmp_path: Path) -> None:
    import types

    f = tmp_path / "stack.yaml"
    f.write_text(
        "router: {start: false}\nprocesses:\n"
        f"  - {{name: sleeper, module: {PEERS}, args: [sleeper], restart: always}}\n"
    )
    sup = Supervisor(load_stack(f))
    sup._token_sub = object()  # as if subscribed: health from the pushed tokens only
    (m,) = sup.procs
    old, new = "@ros2_lv/0/zidold/0/0/NN/%/%/sleeper", "@ros2_lv/0/zidnew/0/0/NN/%/%/sleeper"
    sup._node_tokens = {old: "sleeper"}
    m.stale_tokens = {old}  # live when the last one exited: the router has not dropped it yet
    m.proc = types.SimpleNamespace(pid=os.getpid(), poll=lambda: None)
    m.state = State.RUNNING
    sup.poll()
    assert m.state == State.RUNNING
    sup._node_tokens[new] = "sleeper"  # the restarted process declared itself
    sup.poll()
    assert m.state == State.HEALTHY and m.healthy_since is not None
    m.proc = None  # nothing to stop


_HOOKED = """
import sys

WARMED = []


def warm_up(argv):
    if "--fail" in argv:
        raise RuntimeError("no model here")
    WARMED.append(list(argv))


def main(argv=None):
    # 7: the hook ran once, before main, with main's own arguments; 5: it did not
    return 7 if WARMED == [list(argv)] else 5
"""


def test_spare_runs_the_modules_warm_up_before_go(tmp_path: Path) -> None:
    (tmp_path / "hooked_peer.py").write_text(_HOOKED)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}

    def spare(*args: str, stdin: bytes) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "stack.standby", "hooked_peer", *args]
        return subprocess.run(cmd, input=stdin, capture_output=True, timeout=60, cwd=REPO, env=env)

    ran = spare("--use-sim-time", "-x", stdin=b"go\n")
    assert ran.returncode == 7, ran.stderr.decode()
    assert b"hooked_peer warmed up in" in ran.stderr
    failed = spare("--fail", stdin=b"go\n")  # a failing warm-up: logged, the spare still works
    assert failed.returncode == 5
    assert b"warm_up failed" in failed.stderr and b"no model here" in failed.stderr
    idle = spare(stdin=b"")  # warmed up, then the supervisor went away: no main
    assert idle.returncode == 0


def test_spare_reports_ready_after_its_imports_and_warm_up(tmp_path: Path) -> None:
    (tmp_path / "hooked_peer.py").write_text(_HOOKED)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}

    def spare(*flags: str, stdin: bytes) -> tuple[subprocess.CompletedProcess, bytes]:
        r, w = os.pipe()
        try:
            cmd = [sys.executable, "-m", "stack.standby", *flags, f"--ready-fd={w}", "hooked_peer"]
            ran = subprocess.run(
                [*cmd, "-x"],
                input=stdin,
                capture_output=True,
                timeout=60,
                cwd=REPO,
                env=env,
                pass_fds=(w,),
            )
        finally:
            os.close(w)
        with os.fdopen(r, "rb") as f:
            return ran, f.read()

    ran, said = spare(stdin=b"go\n")
    assert ran.returncode == 7, ran.stderr.decode()  # the hook ran, then main
    assert said == b"ready\n"  # once, after the warm-up ("warmed up" is logged before it)
    idle, said = spare("--preload=json", stdin=b"")
    assert idle.returncode == 0 and said == b"ready\n"
    bad = subprocess.run(
        [sys.executable, "-m", "stack.standby", "--ready-fd=x", "hooked_peer"],
        input=b"",
        capture_output=True,
        timeout=60,
        cwd=REPO,
        env=env,
    )
    assert bad.returncode == 2 and b"--ready-fd" in bad.stderr


def test_report_ready_to_a_closed_reader_is_no_error() -> None:
    from stack.standby import report_ready

    r, w = os.pipe()
    os.close(r)
    report_ready(w)  # EPIPE: the supervisor is gone; the spare goes on (and w is closed)
    with pytest.raises(OSError):
        os.close(w)
    report_ready(None)  # no --ready-fd: nothing to do


def test_warm_up_helper() -> None:
    import types

    from stack.standby import warm_up

    calls: list[list[str]] = []
    mod = types.ModuleType("m")
    assert warm_up(mod, ["a"]) is None  # no hook: nothing to do
    mod.warm_up = calls.append  # type: ignore[attr-defined]
    took = warm_up(mod, ["a", "b"])
    assert took is not None and took >= 0.0 and calls == [["a", "b"]]
    mod.warm_up = lambda argv: 1 / 0  # type: ignore[attr-defined]
    assert warm_up(mod, []) is None  # raised: reported as "no warm-up", never raised further
    mod.warm_up = "not callable"  # type: ignore[attr-defined]
    assert warm_up(mod, []) is None


@pytest.mark.integration
def test_perception_takes_the_models_of_its_warm_up(router_endpoint: str) -> None:
    """perception.node.warm_up loads what the config names; the node then loads nothing."""
    import numpy as np

    from perception import node as pn
    from stack.bus import BusConfig

    pn._WARM.clear()
    pn.warm_up(["--use-sim-time", "--connect", router_endpoint])
    cfg = pn.PerceptionNodeConfig()
    (key,) = pn._WARM
    assert key == cfg.model_dump_json()
    cached = pn._WARM[key]
    if cfg.student_onnx and not cached["student_missing"]:
        assert cached["student"] is not None  # its first inference already ran
    assert cached["vocab_emb"].shape == (len(dict.fromkeys(cfg.vocabulary)), 384)
    assert pn.PerceptionNodeConfig(objects_rate_hz=9.0).model_dump_json() not in pn._WARM
    node = pn.PerceptionNode(cfg, BusConfig(connect=[router_endpoint]), use_sim_time=False)
    try:
        assert node.models_warm and not pn._WARM  # taken, once
        assert node.teacher is cached["teacher"] and node.encoder is cached["encoder"]
        assert node.student is cached["student"]
        free = node.free_space(np.full((*pn.WARM_FRAME_HW, 3), 128, np.uint8))
        assert free.shape == pn.WARM_FRAME_HW and np.isfinite(free).all()
    finally:
        node.shutdown()
        node.close()
