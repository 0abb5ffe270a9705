"""A PNG of a recording as the real Rerun viewer draws it, with no display (for the README).

Starts the Rerun viewer headless (``ViewerClient.spawn(headless=True)``), opens the ``.rrd``
with the recorder's blueprint, moves the time cursor, and saves the viewer's own screenshot.
It needs a graphics adapter: a GPU, or Mesa's software Vulkan rasterizer (Debian package
``mesa-vulkan-drivers``); without one the viewer cannot start, and this script says so.

    python tools/screenshot.py runs/<stamp>/run.rrd [--out PNG] [--at-s 30] [--settle-s 8]
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rerun_executable() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else "rerun"


def screenshot(
    rrd: Path, out: Path, at_s: float | None = None, settle_s: float = 8.0, timeout_s: float = 120
) -> Path:
    """Render ``rrd`` in a headless viewer and write the viewer's screenshot to ``out``."""
    from rerun.chunk import RrdReader
    from rerun.experimental import ViewerClient

    from stack.blueprint import blueprint

    urls = [str(rrd.resolve())]
    tmp = tempfile.TemporaryDirectory()
    reader = RrdReader(rrd)
    recs = reader.recordings()
    if not recs:
        raise SystemExit(f"{rrd}: no recording in this file")
    if not reader.blueprints():  # e.g. a file written without the recorder's default blueprint
        rbl = Path(tmp.name) / "layout.rbl"
        blueprint().save(recs[0].application_id, str(rbl))
        urls.append(str(rbl))
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        client = ViewerClient.spawn(
            headless=True,
            port=_free_port(),
            hide_welcome_screen=True,
            executable_path=_rerun_executable(),
        )
    except Exception as exc:
        raise SystemExit(
            f"the Rerun viewer did not start headless ({exc}); it needs a graphics adapter, "
            "e.g. `apt-get install mesa-vulkan-drivers` for software Vulkan"
        ) from exc
    try:
        client.open(urls)
        deadline = time.monotonic() + timeout_s
        while client.get_state().loading and time.monotonic() < deadline:
            time.sleep(0.5)
        with contextlib.suppress(Exception):  # the timeline may be absent in odd files
            if at_s is None:
                client.set_time("sim_time", play_state="following")
            else:
                client.set_time("sim_time", duration=at_s, play_state="paused")
        time.sleep(settle_s)  # the software rasterizer draws slowly; start-up notices fade
        client.save_screenshot(str(out))
    finally:
        client.quit()
        tmp.cleanup()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="PNG (default: beside the .rrd)")
    ap.add_argument("--at-s", type=float, default=None, help="sim time to show (default: end)")
    ap.add_argument("--settle-s", type=float, default=8.0)
    args = ap.parse_args(argv)
    if not args.rrd.exists():
        print(f"screenshot: {args.rrd}: no such file", file=sys.stderr)
        return 2
    out = args.out or args.rrd.with_name(args.rrd.stem + ".png")
    print(screenshot(args.rrd, out, args.at_s, args.settle_s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
