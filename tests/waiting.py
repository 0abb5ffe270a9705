"""Bounded polling for tests that wait on other threads or processes."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def wait_until(pred: Callable[[], Any], timeout_s: float = 5.0, poll_s: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or ``timeout_s`` of wall time has passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())
