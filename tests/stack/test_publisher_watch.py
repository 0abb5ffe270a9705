"""PublisherWatch: a topic's publishers seen through their liveliness tokens, and lost at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from stack.bus import Bus, BusConfig, PublisherWatch
from tests.waiting import wait_until

_CHILD = """
import sys, time
from stack.bus import Bus, BusConfig
bus = Bus("slam", BusConfig(connect=[sys.argv[1]]))
bus.publisher("/odom")
print("ready", flush=True)
time.sleep(60)
"""


def test_watch_counts_publishers_of_its_topic_only(bus_pair: tuple[Bus, Bus]) -> None:
    a, b = bus_pair
    changes: list[int] = []
    w = PublisherWatch(b, "/odom", changes.append)
    assert w.alive == 0 and not w.lost and not w.seen
    a.publisher("/imu/data")  # another topic: not counted
    pub = a.publisher("/odom")
    assert wait_until(lambda: w.alive == 1, 3.0)
    time.sleep(0.2)
    assert w.alive == 1 and changes == [1]
    pub.close()  # an orderly undeclare
    assert wait_until(lambda: w.lost, 3.0)
    assert changes == [1, 0] and w.losses == 1


def test_watch_sees_an_existing_publisher_and_its_kill(router_endpoint: str) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, router_endpoint], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        with Bus("planner", BusConfig(connect=[router_endpoint])) as bus:
            w = PublisherWatch(bus, "/odom")  # declared after the publisher: history
            assert wait_until(lambda: w.alive == 1, 3.0)
            os.kill(child.pid, signal.SIGKILL)
            t0 = time.monotonic()
            assert wait_until(lambda: w.lost, 3.0)
            # the kernel closes the dead process's socket; no lease has to expire (10 s)
            assert time.monotonic() - t0 < 2.0
    finally:
        child.kill()
        child.wait()
