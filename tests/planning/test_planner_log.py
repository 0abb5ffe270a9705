"""The planner logs why its robot holds once per change, and flapping at debug level."""

from __future__ import annotations

import logging
from types import SimpleNamespace

from planning.planner_node import TELL_MIN_INTERVAL_S, PlannerNode


def test_control_conditions_are_logged_once_per_change(caplog) -> None:
    t = [0]
    node = SimpleNamespace(_told={}, now_ns=lambda: t[0], log=logging.getLogger("planner-log-test"))
    tell = PlannerNode._tell.__get__(node)
    with caplog.at_level(logging.DEBUG, logger="planner-log-test"):
        tell("safety", "stop (obstacle inside footprint)")
        for _ in range(5):  # the same state at every tick: nothing new to say
            t[0] += 50_000_000
            tell("safety", "stop (obstacle inside footprint)")
        t[0] += int(2 * TELL_MIN_INTERVAL_S * 1e9)
        tell("safety", "")  # cleared, long after: news
        t[0] += 50_000_000
        tell("safety", "stop (obstacle inside footprint)")  # flapping back at once
    got = [(r.levelno, r.getMessage()) for r in caplog.records]
    assert got == [
        (logging.INFO, "safety: stop (obstacle inside footprint) at 0.00 s"),
        (logging.INFO, "safety: ok at 2.25 s"),
        (logging.DEBUG, "safety: stop (obstacle inside footprint) at 2.30 s"),
    ]
