"""Fixed-rate polling on the recorder's clock, shared by the polled hardware sources."""

from __future__ import annotations

from ..devices import Clock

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
