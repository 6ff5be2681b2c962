"""Ctrl-C and ``kill`` end a session cleanly instead of killing it mid-write."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any


class StopOnSignal:
    """While entered, SIGINT/SIGTERM set ``event`` and ``reason = "signal"`` (handlers can only be
    installed from the main thread; elsewhere the caller's own stop applies). The previous
    handlers come back on exit."""

    def __init__(self, event: threading.Event | None = None, reason: str = "") -> None:
        self.event = event if event is not None else threading.Event()
        self.reason = reason
        self._old: dict[int, Any] = {}

    def _handler(self, *_: Any) -> None:
        self.reason = "signal"
        self.event.set()

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


REAL_TIME_SWITCH_INTERVAL_S = 0.0005
"""The interpreter's thread switch interval while a real-time session runs (Python's default is
5 ms: a thread woken by a reading, or the network thread holding a target to write, would wait
that long whenever another thread computes)."""


@contextlib.contextmanager
def quick_thread_switching(interval_s: float = REAL_TIME_SWITCH_INTERVAL_S) -> Iterator[None]:
    """While entered, a waiting thread gets the interpreter within ``interval_s``."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    try:
        yield
    finally:
        sys.setswitchinterval(old)
