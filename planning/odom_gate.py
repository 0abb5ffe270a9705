"""Before each control tick, wait (briefly, bounded in wall time) for that tick's odometry.

slam publishes ``/odom`` at IMU rate (200 Hz) with a latency of about a millisecond, so at a
control tick the planner normally has a pose from within the last IMU periods. Two things blur
that picture when it only looks at how old its latest pose is:

- the pose is old because the process that makes it is *slow* (a loaded machine: the simulator,
  in lockstep, steps as soon as the planner answers, and a starved slam falls behind in sim
  time), which calls for a generous age limit to avoid stopping for nothing;
- the pose is old because the process is *gone or stalled* (``SIGSTOP``, a hung thread, a
  dropped stream), which calls for stopping at the first tick without a pose.

``OdomGate`` tells them apart the way the clock cannot: at a control tick it waits, up to
``odom_wait_s`` of wall time, for odometry stamped within ``odom_fresh_s`` of the tick. A slow
slam delivers within the wait (and in lockstep the world waits with the planner, so a starved
slam catches up instead of falling behind); a stalled one does not, and the tick is ``late``:
the safety layer stops at once. ``late`` stays set until a tick finds its odometry again.

This is for a world that waits for the planner (the simulator's lockstep): when the node clock
moves on during the wait (real time), the wait ends at once with no opinion, so it never delays
a command by more than ``odom_fresh_s``. The gate also waits only for an IMU-rate stream it is
*tracking*: the publisher is alive, its last ``odom_rate_samples`` stamps came at most
``odom_rate_step_s`` apart, and the newest is at most ``odom_track_s`` old. Before that (start-up,
slam initialising), for a scan-rate stream (LiDAR-only mode), after a long loss, or with slam's
publisher gone, it has no opinion and costs nothing, and the age limit
(``SafetyConfig.odom_timeout_s``) decides.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from pydantic import Field

from stack.config import Section

__all__ = ["OdomGate", "OdomGateConfig"]


class OdomGateConfig(Section):
    """How the planner waits for each tick's odometry."""

    enabled: bool = True
    # odometry stamped this close to the tick counts as this tick's (lockstep ticks are 50 ms,
    # IMU samples 5 ms apart; a robot's slam has a few ms of latency)
    odom_fresh_s: float = Field(0.03, gt=0)
    # the longest a control tick waits for it (wall s): a loaded machine's slow slam, not a dead
    # one. 0.5 s stopped a driving robot for nothing about once a run at load 10-15 on 2 cores
    # (slam starved of CPU); a longer wait costs no sim time in lockstep, where the world waits
    # too (a stalled slam still stops the robot at its first tick), and in real time the wait
    # ends as soon as the clock moves on
    odom_wait_s: float = Field(1.0, ge=0)
    # an IMU-rate stream: this many stamps in a row at most odom_rate_step_s apart
    odom_rate_samples: int = Field(10, ge=1)
    odom_rate_step_s: float = Field(0.015, gt=0)
    # no odometry for this long (sim s): stop waiting for it, the age limit alone decides
    odom_track_s: float = Field(0.5, gt=0)


class OdomGate:
    """Thread-safe: ``note`` from the odometry handler, ``wait_for_tick`` from the control loop."""

    def __init__(self, cfg: OdomGateConfig | None = None) -> None:
        self.cfg = cfg or OdomGateConfig()
        self._cond = threading.Condition()
        self._stamp_ns: int | None = None  # newest odometry stamp seen
        self._steps: deque[bool] = deque(maxlen=self.cfg.odom_rate_samples)  # small increments
        self.late = False  # this tick's odometry did not come within the wait
        self.late_ticks = 0
        self.waits = 0  # ticks that had to wait
        self.waited_s_max = 0.0  # longest wait that succeeded (wall s)
        self.clock_moved = 0  # waits ended because the clock went on (not lockstep)

    def note(self, stamp_ns: int) -> None:
        """An odometry message with this header stamp arrived."""
        with self._cond:
            s = int(stamp_ns)
            if self._stamp_ns is None or s > self._stamp_ns:
                if self._stamp_ns is not None:
                    self._steps.append(s - self._stamp_ns <= self.cfg.odom_rate_step_s * 1e9)
                self._stamp_ns = s
                self._cond.notify_all()

    def _fresh(self, now_ns: int) -> bool:
        s = self._stamp_ns
        return s is not None and s >= now_ns - int(self.cfg.odom_fresh_s * 1e9)

    def tracking(self, now_ns: int, alive: bool) -> bool:
        """Whether the gate waits for this stream at the tick at ``now_ns`` (see the module)."""
        c = self.cfg
        s = self._stamp_ns
        return (
            alive
            and s is not None
            and len(self._steps) == c.odom_rate_samples
            and all(self._steps)
            and now_ns - s <= int(c.odom_track_s * 1e9)
        )

    def wait_for_tick(
        self,
        now_ns: int,
        alive: bool,
        stop: threading.Event | None = None,
        clock: Callable[[], int] | None = None,
    ) -> bool:
        """Wait (bounded) for the odometry of the tick at ``now_ns``; returns ``not late``.

        ``alive``: the odometry's publisher is still there (its liveliness token). ``clock``:
        the node clock; when it moves on during the wait by more than ``odom_fresh_s``, the
        world is not waiting for this tick (real time, not lockstep), so waiting longer would
        only delay the command: the wait ends with no opinion and the age limit decides. Call it
        without holding a lock the odometry handler needs.
        """
        c = self.cfg
        with self._cond:
            if not c.enabled or self._fresh(now_ns) or not self.tracking(now_ns, alive):
                self.late = False  # this tick's odometry is here, or no opinion
                return True
            self.waits += 1
            t0 = time.monotonic()
            deadline = t0 + c.odom_wait_s
            fresh_ns = int(c.odom_fresh_s * 1e9)
            while not self._fresh(now_ns) and not (stop is not None and stop.is_set()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.01))  # in slices: stop and clock do not notify
                if clock is not None and clock() - now_ns > fresh_ns and not self._fresh(now_ns):
                    self.clock_moved += 1
                    self.late = False  # real time: the age limit decides
                    return True
            if self._fresh(now_ns):
                self.waited_s_max = max(self.waited_s_max, time.monotonic() - t0)
                self.late = False
                return True
            self.late = True
            self.late_ticks += 1
            return False
