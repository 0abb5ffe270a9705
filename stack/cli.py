"""The ``curbside`` command.

curbside up [--stack FILE] [--only NAME ...]    start the router and the stack, supervise it
curbside run NAME [ARGS ...]                   run one process of the stack alone
curbside status                                 live nodes, the process table, topic rates
curbside topic list | echo T [--once] | hz T | pub T TYPE YAML [--rate HZ] [--times N]
"""

from __future__ import annotations

import argparse
import itertools
import logging
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from datetime import datetime
from pathlib import Path
from typing import Any

import yaml

from stack import msgs
from stack.bus import Bus, add_bus_arguments, bus_config_from_args, graph
from stack.config import ConfigError
from stack.node import setup_logging
from stack.paths import REPO_ROOT

log = logging.getLogger("curbside")


def _open_bus(args: argparse.Namespace, name: str = "curbside_cli") -> Bus:
    return Bus(f"{name}_{os.getpid()}", bus_config_from_args(args))


# ---------------------------------------------------------------------------------------------
# up / run


def cmd_up(args: argparse.Namespace) -> int:
    from stack.launch import Supervisor, load_stack

    cfg = load_stack(args.stack)
    run_dir = None
    if not args.no_run_dir:
        run_dir = REPO_ROOT / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "stack.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    secure = None
    if args.secure:
        from stack.security import SecureProfile

        secure = SecureProfile(args.secure)  # ConfigError when the certificates are missing
    sup = Supervisor(cfg, run_dir=run_dir, only=args.only or None, secure=secure)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: sup.stop_event.set())
    try:
        sup.start()
        sup.run()
    finally:
        sup.stop()
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from stack.launch import load_stack

    spec = load_stack(args.stack).process(args.name)
    cmd = [sys.executable, "-m", spec.module, *spec.args, *args.rest]
    os.environ.update(spec.env)
    os.execv(sys.executable, cmd)
    return 0  # not reached


# ---------------------------------------------------------------------------------------------
# status / topic


def _rates(bus: Bus, topics: list[str], window_s: float) -> dict[str, tuple[int, float]]:
    """Count samples per topic for ``window_s`` (any type) -> (count, rate_hz)."""
    counts: dict[str, list[float]] = defaultdict(list)
    subs = []
    for t in topics:
        key = f"{bus.domain_id}/{t.strip('/')}/*/*"

        def cb(_sample: Any, t: str = t) -> None:
            counts[t].append(time.monotonic())

        subs.append(bus.session.declare_subscriber(key, cb))
    time.sleep(window_s)
    for s in subs:
        s.undeclare()
    out = {}
    for t in topics:
        ts = counts.get(t, [])
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0
        out[t] = (len(ts), rate)
    return out


def _supervisor_table(bus: Bus, timeout_s: float) -> list[tuple[str, dict[str, str]]]:
    sub = bus.subscriber("/diagnostics")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        item = sub.recv(timeout_s=max(0.0, deadline - time.monotonic()))
        if item is None:
            break
        rows = [
            (s.name.split("/", 1)[1], {kv.key: kv.value for kv in s.values})
            for s in item.message.status
            if s.name.startswith("launcher/")
        ]
        if rows:
            return rows
    return []


def cmd_status(args: argparse.Namespace) -> int:
    with _open_bus(args) as bus:
        ents = graph(bus, timeout_s=1.0)
        nodes = sorted(
            {e.node for e in ents if e.kind == "NN" and not e.node.startswith("curbside_cli")}
        )
        pubs: dict[str, set[str]] = defaultdict(set)
        for e in ents:
            if e.kind == "MP" and e.topic:
                pubs[e.topic].add(e.type or "?")
        table = _supervisor_table(bus, timeout_s=args.window)
        rates = _rates(bus, sorted(pubs), args.window)
    print(f"nodes ({len(nodes)}):")
    for n in nodes:
        print(f"  {n}")
    if table:
        print("\nprocesses (supervisor):")
        print(f"  {'name':<14}{'state':<12}{'pid':>8}{'restarts':>10}{'exit':>6}  spare")
        for name, v in table:
            print(
                f"  {name:<14}{v.get('state', '?'):<12}{v.get('pid') or '-':>8}"
                f"{v.get('restarts', '0'):>10}{v.get('exit_code') or '-':>6}  {v.get('spare', '-')}"
            )
    print(f"\ntopics ({len(pubs)}):")
    for t in sorted(pubs):
        n, hz = rates[t]
        print(f"  {t:<32}{', '.join(sorted(pubs[t])):<44}{hz:8.1f} Hz")
    return 0


def cmd_topic_list(args: argparse.Namespace) -> int:
    with _open_bus(args) as bus:
        ents = graph(bus, timeout_s=1.0)
    topics: dict[str, set[str]] = defaultdict(set)
    for e in ents:
        if e.kind in ("MP", "MS") and e.topic:
            topics[e.topic].add(e.type or "?")
    for t in sorted(topics):
        print(f"{t}  [{', '.join(sorted(topics[t]))}]" if args.verbose else t)
    return 0


def cmd_topic_echo(args: argparse.Namespace) -> int:
    spec = msgs.topic(args.topic)
    done = threading.Event()
    with _open_bus(args) as bus:
        sub = bus.subscriber(spec)
        signal.signal(signal.SIGINT, lambda *_: done.set())
        while not done.is_set():
            item = sub.recv(timeout_s=0.2)
            if item is None:
                continue
            sys.stdout.write(yaml.safe_dump(msgs.to_dict(item.message), sort_keys=False) + "---\n")
            sys.stdout.flush()
            if args.once:
                break
    return 0


def cmd_topic_hz(args: argparse.Namespace) -> int:
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    with _open_bus(args) as bus:
        stamps: list[float] = []
        key = f"{bus.domain_id}/{args.topic.strip('/')}/*/*"
        sub = bus.session.declare_subscriber(key, lambda _s: stamps.append(time.monotonic()))
        t_end = time.monotonic() + args.duration if args.duration else None
        while not done.is_set() and (t_end is None or time.monotonic() < t_end):
            done.wait(args.window)
            recent = [t for t in stamps if t > time.monotonic() - args.window]
            if len(recent) > 1:
                gaps = [b - a for a, b in itertools.pairwise(recent)]
                rate = (len(recent) - 1) / (recent[-1] - recent[0])
                print(
                    f"{args.topic}: average rate {rate:.2f} Hz  min {min(gaps) * 1e3:.1f} ms  "
                    f"max {max(gaps) * 1e3:.1f} ms  window {len(recent)}",
                    flush=True,
                )
            else:
                print(f"{args.topic}: no new messages", flush=True)
        sub.undeclare()
    return 0


def cmd_topic_pub(args: argparse.Namespace) -> int:
    spec = msgs.topic(args.topic)
    typename = args.type if "/msg/" in args.type else args.type.replace("/", "/msg/", 1)
    if typename != spec.type:
        raise ConfigError(f"{args.topic} carries {spec.type}, not {typename}")
    try:
        data = yaml.safe_load(args.values) if args.values else {}
        message = msgs.from_dict(typename, data)
    except (yaml.YAMLError, ValueError) as exc:
        raise ConfigError(f"message values: {exc}") from None
    stamped = "header" in message.__dataclass_fields__ and not (data or {}).get("header")
    with _open_bus(args) as bus:
        pub = bus.publisher(spec)
        time.sleep(0.3)  # let subscribers' routes settle
        n = 0
        while args.times is None or n < args.times:
            if stamped:
                message.header.stamp = msgs.ns_to_stamp(time.time_ns())
            pub.publish(message)
            n += 1
            log.info("published %s #%d", args.topic, n)
            if args.rate <= 0 or (args.times is not None and n >= args.times):
                break
            time.sleep(1.0 / args.rate)
        time.sleep(0.2)  # let the last sample leave before the session closes
    return 0


# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="curbside", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--log-level", default="INFO")
    sp = p.add_subparsers(dest="cmd", required=True)

    up = sp.add_parser("up", help="start the router and the stack, and supervise it")
    up.add_argument("--stack", type=Path, default=None)
    up.add_argument("--only", nargs="*", default=None, help="start only these processes")
    up.add_argument("--no-run-dir", action="store_true", help="do not create runs/<stamp>/")
    up.add_argument(
        "--secure",
        nargs="?",
        type=Path,
        const=REPO_ROOT / "runs" / "certs",
        default=None,
        metavar="CERTS_DIR",
        help="mutual TLS and access control (certificates from `curbside certs`)",
    )
    up.set_defaults(func=cmd_up)

    run = sp.add_parser("run", help="run one process of the stack alone")
    run.add_argument("--stack", type=Path, default=None)
    run.add_argument("name")
    run.add_argument("rest", nargs=argparse.REMAINDER)
    run.set_defaults(func=cmd_run)

    st = sp.add_parser("status", help="live nodes, process table and topic rates")
    add_bus_arguments(st)
    st.add_argument("--window", type=float, default=2.0, help="rate measurement window (s)")
    st.set_defaults(func=cmd_status)

    topic = sp.add_parser("topic", help="inspect and publish topics").add_subparsers(
        dest="topic_cmd", required=True
    )
    tl = topic.add_parser("list")
    tl.add_argument("-v", "--verbose", action="store_true")
    add_bus_arguments(tl)
    tl.set_defaults(func=cmd_topic_list)
    te = topic.add_parser("echo")
    te.add_argument("topic")
    te.add_argument("--once", action="store_true")
    add_bus_arguments(te)
    te.set_defaults(func=cmd_topic_echo)
    th = topic.add_parser("hz")
    th.add_argument("topic")
    th.add_argument("--window", type=float, default=2.0)
    th.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    add_bus_arguments(th)
    th.set_defaults(func=cmd_topic_hz)
    tp = topic.add_parser("pub")
    tp.add_argument("topic")
    tp.add_argument("type", help="e.g. geometry_msgs/msg/TwistStamped")
    tp.add_argument("values", nargs="?", default="", help="YAML mapping of field values")
    tp.add_argument("-r", "--rate", type=float, default=0.0, help="Hz; 0 publishes once")
    tp.add_argument("-t", "--times", type=int, default=None)
    add_bus_arguments(tp)
    tp.set_defaults(func=cmd_topic_pub)
    _register_delegated(sp)
    for register in _EXTENSIONS:
        register(sp)
    return p


# Subcommands whose implementation lives in another package: (group, command) -> "module:func".
# They are imported only when used, so that `curbside topic ...` does not load MuJoCo or torch.
# Each func takes its own argv (the words after the command) and returns an exit status.
DELEGATED: dict[tuple[str, str], tuple[str, str]] = {
    ("sim", "export"): ("stack.drivers.sim.export:main", "export a camera dataset from a scenario"),
    ("sim", "views"): (
        "stack.drivers.sim.views:main",
        "write camera views aimed at objects of given classes",
    ),
    ("go", ""): ("planning.go:main", "send a text goal and follow it"),
    ("demo", ""): ("stack.demo:demo_main", "the whole stack in simulation with a text goal"),
    ("record", ""): ("stack.record:main", "record every topic to Rerun (and raw MCAP)"),
    ("view", ""): ("stack.record:view_main", "open a recording in the Rerun viewer"),
    ("replay", ""): ("stack.drivers.bag:main", "play a ROS 1/2 bag or MCAP onto the bus"),
    ("bench", "nav"): ("stack.demo:bench_nav_main", "navigation benchmark over scenarios"),
    ("bench", "faults"): ("stack.faults:main", "navigation under injected faults"),
    ("slam", "eval"): ("slam.evaluate:main", "ATE/RPE of slam against ground truth"),
    ("slam", "save"): ("stack.cli:slam_save_main", "make the running slam write its map"),
    ("perception", "train-teacher"): ("perception.train_teacher:main", "train the VLM teacher"),
    ("perception", "eval"): ("perception.evaluate:main", "evaluate a perception model"),
    ("perception", "distill"): ("perception.distill:main", "distil the teacher into the student"),
    ("perception", "trim"): ("perception.trim:main", "trim the student (Algorithm 1)"),
}


def slam_save_main(argv: list[str]) -> int:
    """``curbside slam save --out DIR``: the running slam process writes map and trajectory."""
    p = argparse.ArgumentParser(prog="curbside slam save", description=slam_save_main.__doc__)
    p.add_argument("--out", type=Path, required=True, help="folder for map.ply/.pcd, TUM")
    p.add_argument("--pid-file", default=None, help="the slam process's pid file")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S")
    args = p.parse_args(argv)
    from slam.cli import run_save

    return run_save(args)


def _security_cli(sp: Any) -> None:
    from stack.security import add_cli

    add_cli(sp)


_EXTENSIONS: list[Any] = [_security_cli]


def _register_delegated(sp: Any) -> None:
    groups: dict[str, Any] = {}
    for (group, name), (target, help_) in DELEGATED.items():
        if not name:
            c = sp.add_parser(group, help=help_, add_help=False)
            c.add_argument("rest", nargs=argparse.REMAINDER)
            c.set_defaults(func=lambda a, target=target: _delegate(target, a.rest))
            continue
        if group not in groups:
            groups[group] = sp.add_parser(group, help=f"{group} commands").add_subparsers(
                dest=f"{group}_cmd", required=True
            )
        c = groups[group].add_parser(name, help=help_, add_help=False)
        c.add_argument("rest", nargs=argparse.REMAINDER)
        c.set_defaults(func=lambda a, target=target: _delegate(target, a.rest))


def _delegate(target: str, argv: list[str]) -> int:
    import importlib

    module, func = target.split(":")
    return int(getattr(importlib.import_module(module), func)(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    for n in (2, 1):
        key = (argv[0], argv[1] if n == 2 else "") if len(argv) >= n else None
        if key in DELEGATED:
            setup_logging("curbside", "WARNING")
            return _delegate(DELEGATED[key][0], argv[n:])
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging("curbside", args.log_level)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"curbside: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
