"""The Zenoh router process that `curbside up` starts (a Python session in router mode).

On a robot this may equally be rmw_zenoh's ``rmw_zenohd`` or ``zenohd``; nothing else in the
stack depends on which. Consumes nothing, produces nothing: it routes.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading

import zenoh

from stack.bus import BusConfig, zenoh_config
from stack.config import ConfigError
from stack.node import setup_logging, watch_supervisor
from stack.paths import CONFIG_DIR

log = logging.getLogger("router")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="router", description=__doc__)
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("-c", "--config", default=str(CONFIG_DIR / "zenoh-router.json5"))
    args = p.parse_args(argv)
    setup_logging("router")
    try:
        conf = zenoh_config(BusConfig(config_path=args.config, listen=args.listen, mode="router"))
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    watch_supervisor(stop, stop.set)
    if json.loads(conf.get_json("access_control/enabled") or "false"):
        from stack.security import watch_zenoh_log

        watch_zenoh_log()  # turn zenoh's access-control decisions into log lines
    with zenoh.open(conf) as session:
        log.info("router %s listening on %s", session.zid(), args.listen or "config endpoints")
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
