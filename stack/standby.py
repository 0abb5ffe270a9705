"""A warm spare of a process: imported and waiting, so a restart takes milliseconds, not seconds.

``python -m stack.standby [--preload=MOD,MOD...] [--ready-fd=N] MODULE [ARGS...]`` imports
``MODULE`` (numpy, scipy, gtsam, casadi, the topic registry...: the seconds a Python process spends
before it can do anything, several on a loaded machine), then the ``--preload`` modules (what
``MODULE`` imports only when its node is built, e.g. torch and sentence-transformers in
perception: tens of seconds under load), and then waits for one line on its standard input.
``go`` runs ``MODULE.main(ARGS)`` exactly as ``python -m MODULE ARGS`` would; anything else, or
the end of the input (the supervisor is gone), exits 0 without opening a session. The
supervisor keeps one spare per process with ``standby: true`` and hands a restart to it (see
``stack.launch``), so "killed and back" costs the node's own start (its bus session, its
constructor), not the interpreter's imports. A waiting spare has no bus session and no
liveliness token: nobody sees it.

Imports are not all a node spends before its first output: a model loaded in its constructor,
an inference session built on its first frame. A module may define ``warm_up(argv)`` (``WARM_UP``,
found by name): the spare calls it with ``ARGS`` after the imports and before it waits, so the
module can load what its config names into a cache its constructor then takes from, and run one
inference so that lazy initialisation happens now, not after the takeover. A failing warm-up is
logged and leaves the spare as it was without one (the node then loads everything itself, and
reports its own errors); a ``go`` that comes during the warm-up is read when it is done.

A spare that is still importing is not a warm spare: handed a restart then, the node's first
output waits for the rest of its imports and warm-up (tens of seconds under load). With
``--ready-fd=N`` the spare writes one line ``ready`` to the inherited file descriptor ``N``
(a pipe from the supervisor) once its imports and warm-up are done, and closes it, so the
supervisor can report which spares are ready (``curbside status``) and a fault bench can wait
for them. Its standard output stays the process's log.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import sys
import time

__all__ = ["GO", "READY", "WARM_UP", "main", "report_ready", "warm_up"]

GO = "go"
READY = "ready"  # the line a spare writes to its --ready-fd once imported and warmed up
WARM_UP = "warm_up"  # the optional module-level hook a spare calls after its imports

log = logging.getLogger(__name__)


def warm_up(mod: object, args: list[str]) -> float | None:
    """Call ``mod.warm_up(args)`` when the module defines it; the seconds it took, or None.

    None also when the hook raised: a spare must never die of its warm-up (the node, when
    started, does the same work and reports the error where it belongs).
    """
    hook = getattr(mod, WARM_UP, None)
    if not callable(hook):
        return None
    t0 = time.perf_counter()
    try:
        hook(list(args))
    except Exception:  # any failure: the node's constructor will load what it needs itself
        name = getattr(mod, "__name__", mod)
        log.exception("%s.%s failed; the node will load its models itself", name, WARM_UP)
        return None
    return time.perf_counter() - t0


def report_ready(fd: int | None) -> None:
    """Write ``ready`` to ``fd`` and close it; a reader that is gone is no error of the spare's."""
    if fd is None:
        return
    with contextlib.suppress(OSError):
        os.write(fd, f"{READY}\n".encode())
    with contextlib.suppress(OSError):
        os.close(fd)


def main(argv: list[str] | None = None) -> int:
    """Import the module named first in ``argv`` (and the preloads), wait for ``go``, run its
    ``main`` on the rest."""
    argv = sys.argv[1:] if argv is None else argv
    preload: list[str] = []
    ready_fd: int | None = None
    while argv and argv[0].startswith(("--preload=", "--ready-fd=")):
        flag, _, value = argv[0].partition("=")
        if flag == "--preload":
            preload += [m for m in value.split(",") if m]
        elif value.isdigit():
            ready_fd = int(value)
        else:
            print(f"stack.standby: --ready-fd wants a descriptor, not {value!r}", file=sys.stderr)
            return 2
        argv = argv[1:]
    if not argv:
        print("usage: python -m stack.standby MODULE [ARGS...]", file=sys.stderr)
        return 2
    module, args = argv[0], argv[1:]
    mod = importlib.import_module(module)
    entry = getattr(mod, "main", None)
    if not callable(entry):
        print(f"stack.standby: {module} has no main()", file=sys.stderr)
        return 2
    for name in preload:  # a missing one is the node's own error to report, when it is built
        try:
            importlib.import_module(name)
        except ImportError as exc:
            print(f"stack.standby: could not preload {name}: {exc}", file=sys.stderr)
    if callable(getattr(mod, WARM_UP, None)):  # its messages go to the process's log
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s standby %(levelname)s %(name)s: %(message)s"
        )
    took = warm_up(mod, args)
    if took is not None:
        log.info("%s warmed up in %.2f s", module, took)
    report_ready(ready_fd)  # a failed warm-up too: waiting longer would not make it warmer
    line = sys.stdin.readline()
    if line.strip() != GO:
        return 0
    log.info("%s: go", module)  # the takeover, in the log's timeline
    sys.argv = [module, *args]
    return int(entry(args) or 0)


if __name__ == "__main__":
    from stack.node import exit_process  # the node's modules are imported by now

    exit_process(main())
