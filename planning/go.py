"""``curbside go "go to the red door"``: send a text goal and follow it to its end.

Calls the planner's ``/goal/text`` service and prints the answer: the matched object (label,
position, score), or the reason for a refusal with the nearest candidates. Then it follows
``/goal/status`` until the goal succeeds, fails or is cancelled (``--no-wait`` returns at once).
Exit status: 0 succeeded (or accepted with --no-wait), 1 refused or failed, 2 bad usage or no
planner, 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time

from stack import msgs
from stack.bus import Bus, ServiceError, add_bus_arguments, bus_config_from_args

log = logging.getLogger("curbside.go")
GoalStatus = msgs.msg_class("curbside_msgs/msg/GoalStatus")
TERMINAL = {
    GoalStatus.SUCCEEDED: "succeeded",
    GoalStatus.FAILED: "failed",
    GoalStatus.CANCELLED: "cancelled",
    GoalStatus.REFUSED: "refused",
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="curbside go", description=__doc__.splitlines()[0])
    p.add_argument("text", nargs="+", help='the goal in words, e.g. "go to the red door"')
    p.add_argument("--no-wait", action="store_true", help="return once the goal is accepted")
    p.add_argument("--timeout", type=float, default=600.0, help="give up following after S")
    p.add_argument("--call-timeout", type=float, default=10.0, help="service call timeout (s)")
    add_bus_arguments(p)
    args = p.parse_args(argv)
    text = " ".join(args.text).strip()
    if not text:
        print("curbside go: empty goal", file=sys.stderr)
        return 2
    with Bus(f"curbside_go_{int(time.time() * 1000) % 100000}", bus_config_from_args(args)) as bus:
        status_sub = bus.subscriber("/goal/status")
        client = bus.client("/goal/text")
        time.sleep(0.3)
        try:
            r = client.call(client.request(text=text), timeout_s=args.call_timeout)
        except ServiceError as exc:
            print(f"curbside go: {exc}", file=sys.stderr)
            return 2
        if not r.accepted:
            print(f"refused: {r.reason}")
            if r.candidates:
                print("nearest candidates: " + ", ".join(r.candidates))
            return 1
        pos = r.position
        print(f"accepted ({r.intent}): {r.reason}")
        if r.goal_id:
            print(
                f"  goal {r.goal_id}: {r.label} at ({pos.x:.2f}, {pos.y:.2f}, {pos.z:.2f}) "
                f"score {r.score:.2f}"
            )
        if args.no_wait or not r.goal_id:
            return 0
        deadline = time.monotonic() + args.timeout
        last = -1.0
        try:
            while time.monotonic() < deadline:
                item = status_sub.recv(timeout_s=1.0)
                if item is None or item.message.goal_id != r.goal_id:
                    continue
                s = item.message
                if s.status in TERMINAL:
                    print(f"goal {r.goal_id} {TERMINAL[s.status]}: {s.reason}")
                    return 0 if s.status == GoalStatus.SUCCEEDED else 1
                d = float(s.distance_remaining_m)
                if math.isfinite(d) and abs(d - last) >= 0.5:
                    print(f"  {d:.1f} m to go")
                    last = d
        except KeyboardInterrupt:
            return 130
    print(f"curbside go: no outcome within {args.timeout:g} s", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
