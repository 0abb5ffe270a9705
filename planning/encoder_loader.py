"""The planner's text encoder, loaded in a background thread so control starts at once.

Loading the encoder (importing torch and sentence-transformers, reading the model) takes seconds
on a quiet machine and over a minute on a loaded one. A planner that loaded it before starting
its control loop published no ``/cmd_vel`` for all that time after a restart: the robot stood,
and in lockstep the simulator waited. ``BackgroundEncoder`` starts the load in a daemon thread and
answers ``encode`` once it is done; everything that needs no words (the safety layer, the MPC, a
goal resumed from ``planner_state.json``, "stop", "come back") runs meanwhile. A caller that
needs the encoder asks ``wait(timeout_s)`` first, bounded, and answers its own client clearly
when it is not ready (``EncoderNotReadyError``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["BackgroundEncoder", "EncoderNotReadyError"]

log = logging.getLogger(__name__)


class EncoderNotReadyError(RuntimeError):
    """The encoder is still loading (or its load failed); the message says which."""


class BackgroundEncoder:
    """A text encoder behind a loader thread: ``encode`` works once ``ready``.

    ``load`` is called once, in the thread, and returns the real encoder (anything with
    ``encode(texts) -> (N, D) array``). A failed load is kept in ``error`` and reported by every
    later ``encode``; it is not retried (a broken install does not fix itself).
    """

    def __init__(self, load: Callable[[], Any], name: str = "text-encoder") -> None:
        self._load = load
        self._name = name
        self._done = threading.Event()
        self._encoder: Any = None
        self.error: BaseException | None = None
        self.load_s: float | None = None  # how long the load took (wall s), once done
        self._thread: threading.Thread | None = None

    def start(self) -> BackgroundEncoder:
        """Start loading (idempotent); returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        try:
            self._encoder = self._load()
        except BaseException as exc:  # reported to callers, never raised in the thread
            self.error = exc
            log.error("loading the text encoder failed: %s", exc)
        self.load_s = time.monotonic() - t0
        if self.error is None:
            log.info("text encoder ready after %.1f s", self.load_s)
        self._done.set()

    @property
    def ready(self) -> bool:
        """Loaded without error."""
        return self._done.is_set() and self.error is None

    def wait(self, timeout_s: float) -> bool:
        """Block until the load is over or ``timeout_s`` passed; True when ready."""
        self._done.wait(max(0.0, timeout_s))
        return self.ready

    def status(self) -> str:
        """``loading``, ``ready`` or ``failed: <why>``, for diagnostics and answers."""
        if not self._done.is_set():
            return "loading"
        return "ready" if self.error is None else f"failed: {self.error}"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """The loaded encoder's embeddings; ``EncoderNotReadyError`` while not ready."""
        if not self.ready:
            raise EncoderNotReadyError(f"text encoder {self.status()}")
        return self._encoder.encode(texts)

    def __getattr__(self, name: str) -> Any:
        """Other attributes (``dim``...) of the loaded encoder, once it is ready."""
        if name.startswith("_"):
            raise AttributeError(name)
        if not self.ready:
            raise EncoderNotReadyError(f"text encoder {self.status()} (asked for {name!r})")
        return getattr(self._encoder, name)
