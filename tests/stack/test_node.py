"""The Node base: sim clock, timers with lag, tracked inputs, diagnostics, shutdown."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from stack import msgs
from stack.bus import Bus, BusConfig
from stack.node import Node

REPO = Path(__file__).resolve().parents[2]


def _clock(ns: int):
    return msgs.msg_class("rosgraph_msgs/msg/Clock")(clock=msgs.ns_to_stamp(ns))


def test_sim_time_timers_inputs_and_diagnostics(router_endpoint: str) -> None:
    cfg = BusConfig(connect=[router_endpoint])
    driver = Bus("driver", cfg)
    node = Node("unit", cfg, use_sim_time=True)
    ticks: list[int] = []
    node.every(10.0, lambda: ticks.append(node.now_ns()), name="control")
    seen = []

    def on_imu(m):
        if not np.isfinite(m.linear_acceleration.z):
            raise ValueError("NaN acceleration")
        seen.append(m)

    imu = node.subscribe("/imu/data", on_imu)
    diag = driver.subscriber("/diagnostics", depth=50)
    clock, p_imu = driver.publisher("/clock"), driver.publisher("/imu/data")
    spinner = threading.Thread(target=node.spin, daemon=True)
    spinner.start()
    time.sleep(0.4)
    assert not ticks  # no /clock yet: sim time has not started, timers wait
    t0 = 100 * 10**9
    for i in range(31):  # 3 s of sim time at 100 Hz
        clock.publish(_clock(t0 + i * 10_000_000))
        if i % 5 == 0:
            p_imu.publish(msgs.to_imu(t0, "imu", np.array([0, 0, 9.8]), np.zeros(3)))
        time.sleep(0.01)
    p_imu.publish(msgs.to_imu(t0, "imu", np.array([0, 0, np.nan]), np.zeros(3)))
    time.sleep(0.3)
    now = node.now_ns()
    assert now == t0 + 300_000_000
    # 10 Hz timer over 0.3 s of sim time: ticks at 0, .1, .2, .3 (wall pace is irrelevant)
    assert 3 <= len(ticks) <= 4 and ticks[0] >= t0
    assert imu.count == 8 and len(seen) == 7 and imu.invalid == 1
    assert imu.alive(now) and imu.valid(now)
    assert not imu.alive(now + 10**9)  # 5 periods of 200 Hz = 25 ms max age
    node.shutdown()
    spinner.join(2.0)
    assert not spinner.is_alive()
    node.publish_diagnostics()
    deadline = time.monotonic() + 3
    values = {}
    while time.monotonic() < deadline and values.get("/imu/data malformed") != "1":
        item = diag.recv(timeout_s=0.5)
        if item:
            values = {kv.key: kv.value for kv in item.message.status[0].values}
    assert values["/imu/data malformed"] == "1"
    assert "timer control lag_ms_p50" in values
    node.close()
    driver.close()


def test_sigterm_shuts_down_within_2s(router_endpoint: str) -> None:
    code = (
        "from stack.node import Node; from stack.bus import BusConfig; import sys\n"
        f"n = Node('sig', BusConfig(connect=['{router_endpoint}']))\n"
        "print('up', flush=True); n.spin(); n.close()\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "up"
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    # The launcher escalates to SIGKILL after 2 s; a node must be gone by then, cleanly.
    assert p.wait(2.0) == 0


_LEFT_OPEN = """
import sys
from stack.bus import Bus, BusConfig
bus = Bus("left_open", BusConfig(connect=[sys.argv[1]]))
bus.subscriber("/imu/data", lambda item: None)  # zenoh runs it on a thread of its own
bus.client("/goal/text")
raise RuntimeError("an uncaught error with the session still open")
"""


def test_a_process_that_dies_with_its_bus_open_still_exits(router_endpoint: str) -> None:
    # zenoh-python's callback threads are not daemons: a session left open would hang the
    # interpreter's exit (and a test run after one failed test) until something killed it
    proc = subprocess.run(
        [sys.executable, "-c", _LEFT_OPEN, router_endpoint],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1, proc.stderr
    assert "an uncaught error with the session still open" in proc.stderr


_EXIT_PROCESS = """
import atexit, logging, sys, threading
from pathlib import Path
from stack.node import exit_process
out = Path(sys.argv[1])
logging.basicConfig(filename=out / "node.log", level=logging.INFO)
atexit.register(lambda: (out / "atexit").write_text("ran"))
threading.Thread(target=threading.Event().wait, daemon=False).start()  # never ends
logging.getLogger("n").info("closed cleanly")
print("last words", end="")  # no newline, no flush
exit_process(3)
"""


def test_exit_process_keeps_exit_handlers_logs_and_output(tmp_path: Path) -> None:
    # a node's __main__ leaves without the interpreter's teardown (seconds once torch is
    # imported): what the teardown would have done for it must still happen
    proc = subprocess.run(
        [sys.executable, "-c", _EXIT_PROCESS, str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == "last words"
    assert (tmp_path / "atexit").read_text() == "ran"
    assert "closed cleanly" in (tmp_path / "node.log").read_text()
