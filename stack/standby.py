"""A warm spare of a process: imported and waiting, so a restart takes milliseconds, not seconds.

``python -m stack.standby [--preload=MOD,MOD...] MODULE [ARGS...]`` imports ``MODULE`` (numpy,
scipy, gtsam, casadi, the topic registry...: the seconds a Python process spends before it can do
anything, several on a loaded machine), then the ``--preload`` modules (what ``MODULE`` imports
only when its node is built, e.g. torch and sentence-transformers in perception: tens of seconds
under load), and then waits for one line on its standard input. ``go`` runs
``MODULE.main(ARGS)`` exactly as ``python -m MODULE ARGS`` would; anything else, or the end of
the input (the supervisor is gone), exits 0 without opening a session. The supervisor keeps one
spare per process with ``standby: true`` and hands a restart to it (see ``stack.launch``), so
"killed and back" costs the node's own start (its bus session, its constructor), not the
interpreter's imports. A waiting spare has no bus session and no liveliness token: nobody sees
it.
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["GO", "main"]

GO = "go"


def main(argv: list[str] | None = None) -> int:
    """Import the module named first in ``argv`` (and the preloads), wait for ``go``, run its
    ``main`` on the rest."""
    argv = sys.argv[1:] if argv is None else argv
    preload: list[str] = []
    while argv and argv[0].startswith("--preload="):
        preload += [m for m in argv[0].split("=", 1)[1].split(",") if m]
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
    line = sys.stdin.readline()
    if line.strip() != GO:
        return 0
    sys.argv = [module, *args]
    return int(entry(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
