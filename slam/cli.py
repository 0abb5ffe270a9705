"""``curbside slam save``: ask the running slam process to write its map and trajectory.

Mechanism: the slam node records ``{"pid": ..., "out": ...}`` in its pid file
(``/tmp/curbside/slam.pid`` unless configured otherwise). This command writes the wanted folder
into ``<pid file>.save_request`` and sends the process SIGUSR1; the node then writes
``map.ply``, ``map.pcd`` and ``trajectory.tum`` there and a ``save.done`` marker, which this
command waits for. The node also saves into its ``--out`` folder when it shuts down.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from slam.node import DEFAULT_PID_FILE, request_path

__all__ = ["request_save", "run_save"]


def request_save(
    out: Path, pid_file: str | Path = DEFAULT_PID_FILE, timeout_s: float = 10.0
) -> int:
    """Ask the slam process of ``pid_file`` to save into ``out``; 0 when it did."""
    try:
        pid = int(json.loads(Path(pid_file).read_text())["pid"])
    except (OSError, ValueError, KeyError) as exc:
        print(f"slam save: no running slam process ({pid_file}: {exc})", file=sys.stderr)
        return 2
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    done = out / "save.done"
    done.unlink(missing_ok=True)
    request_path(pid_file).write_text(str(out))
    try:
        os.kill(pid, signal.SIGUSR1)
    except ProcessLookupError:
        print(f"slam save: process {pid} is gone (stale {pid_file})", file=sys.stderr)
        return 2
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if done.exists():
            for name in ("map.ply", "map.pcd", "trajectory.tum"):
                print(out / name)
            return 0
        time.sleep(0.1)
    print(f"slam save: no answer from process {pid} within {timeout_s:.0f} s", file=sys.stderr)
    return 1


def run_save(args: argparse.Namespace) -> int:
    """The ``curbside slam save`` handler."""
    return request_save(args.out, args.pid_file or DEFAULT_PID_FILE, args.timeout)
