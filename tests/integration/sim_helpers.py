"""What the lockstep-simulator integration tests share: the sim's diagnostics, a zero command,
the command line of a short lockstep run with the camera."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from stack import msgs
from stack.bus import Bus, Publisher


def lockstep_camera_sim(endpoint: str, duration_s: float = 3.0) -> list[str]:
    """The command of a lockstep sim process on empty_street with a 2 Hz camera."""
    args = ["--scenario", "empty_street", "--clock", "lockstep", "--camera-rate", "2"]
    args += ["--duration", f"{duration_s:g}", "--connect", endpoint]
    return [sys.executable, "-m", "stack.cli", "run", "sim", *args]


def watch_sim_diagnostics(bus: Bus) -> dict[str, str]:
    """The sim node's latest ``/diagnostics`` key-values, kept up to date by a subscriber."""
    diag: dict[str, str] = {}

    def on_diag(item: Any) -> None:
        for s in item.message.status:
            if s.name == "sim":
                diag.update({kv.key: kv.value for kv in s.values})

    bus.subscriber("/diagnostics", on_diag)
    return diag


def zero_command_on_clock(cmd: Publisher) -> Callable[[Any], None]:
    """A ``/clock`` callback that answers each tick with a zero ``/cmd_vel`` stamped with it,
    as a planner holding the robot still does (the lockstep world waits for that command)."""

    def on_clock(item: Any) -> None:
        t = msgs.stamp_to_ns(item.message.clock)
        stamp = {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}}}
        zero = {"twist": {"linear": {"x": 0.0}}}
        cmd.publish(msgs.from_dict("geometry_msgs/msg/TwistStamped", {**stamp, **zero}))

    return on_clock
