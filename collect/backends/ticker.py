"""Fixed-rate polling on the recorder's clock, shared by the polled hardware sources."""

from __future__ import annotations

import time
from collections.abc import Callable

from ..devices import Clock, WallClock

MAX_BEHIND_S = 0.25
"""A poller that wakes up late catches up on the ticks it missed (a busy interpreter delays a
thread by a few ms now and then; dropping those ticks would lower the channel's rate). Only a
real stall, behind by more than this, is given up on and the schedule restarted from now."""


class Ticker:
    """Ticks at ``start + k / rate_hz``; :meth:`wait` blocks until the next one is due."""

    def __init__(self, clock: Clock, rate_hz: float):
        self.clock = clock
        self.period_ns = int(round(1e9 / rate_hz))
        self.next_ns: int | None = None
        self.restarts = 0

    def wait(self) -> int:
        """Sleep until the next tick; returns the tick's scheduled time."""
        now = self.clock.now_ns()
        if self.next_ns is None:
            self.next_ns = now
        elif now - self.next_ns > MAX_BEHIND_S * 1e9:
            self.next_ns = now
            self.restarts += 1
        tick = self.next_ns
        self.clock.sleep_until(tick)
        self.next_ns = tick + self.period_ns
        return tick


WALL_STEP_S = 0.5
"""A disagreement between the wall clock and :class:`SteadyWallClock` that grows by more than this
is a step of the wall clock (NTP, a user), reported as an event; drift is far slower."""


class SteadyWallClock(WallClock):
    """Host time for a real-time session: the wall clock read once at the start, then carried on
    by the monotonic clock.

    Stamps are still ns since the Unix epoch (the log's ``log_time``), but every duration and rate
    kept on this clock (pacing, a session's length, watchdogs) runs on monotonic time: a step of
    the wall clock (NTP, a user setting the date) neither stops the streams nor ends a session
    early. :meth:`wall_step_s` tells how far the wall clock has stepped since the last look, so the
    caller can log it as an event.
    """

    realtime = True

    def __init__(
        self,
        wall_ns: Callable[[], int] | None = None,
        mono_ns: Callable[[], int] = time.monotonic_ns,
        *,
        base_ns: int | None = None,
    ):
        # the wall clock looked up at each call, so a test can step it in-process
        self._wall = wall_ns or (lambda: time.time_ns())
        self._mono = mono_ns
        # base_ns: share another clock's time base (several devices of one process)
        self._base = self._wall() - mono_ns() if base_ns is None else int(base_ns)
        self._seen_offset = self._wall() - self.now_ns()

    def now_ns(self) -> int:
        return self._base + self._mono()

    def wall_step_s(self) -> float:
        """How far the wall clock stepped since the last call (0.0 when it did not)."""
        offset = self._wall() - self.now_ns()
        step = offset - self._seen_offset
        if abs(step) <= WALL_STEP_S * 1e9:
            return 0.0
        self._seen_offset = offset
        return step / 1e9
