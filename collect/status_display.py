"""The live status of a recording session: one line, refreshed on a terminal, every few
seconds otherwise (``joint-calib collect`` shows it unless ``--quiet``)."""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

STATUS_WIDTH = 80
"""The live status line fits a standard terminal."""


@contextlib.contextmanager
def live_status(rec: Any) -> Iterator[None]:
    """Live status on a terminal; plain lines every few seconds otherwise."""
    stop = threading.Event()
    tty = sys.stderr.isatty()

    def line() -> str:
        return status_line(rec)

    @contextlib.contextmanager
    def every(interval: float, show: Callable[[str], None]) -> Iterator[None]:
        """Show the status line every ``interval`` s while recording, and once at the end."""

        def loop() -> None:
            while not stop.wait(interval):
                show(line())

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        try:
            yield
        finally:
            stop.set()
            th.join()
            show(line())

    if tty:
        from rich.console import Console
        from rich.live import Live

        with (
            Live(console=Console(stderr=True), refresh_per_second=4, transient=False) as live,
            every(0.25, live.update),
        ):
            yield
    else:
        with every(
            5.0 if rec.speed == "realtime" else 2.0,
            lambda text: print(text, file=sys.stderr, flush=True),
        ):
            yield


SHORT_NAMES = {"magnetic": "mag", "trackers": "trk", "target": "tgt"}


def status_line(rec: Any, width: int = STATUS_WIDTH) -> str:
    """``12.3/60 s  magnetic 65/65  trackers 90/90  target 50/50 Hz  gaps 0  tracking ok``.

    Rates are over the last 2 s (measured/expected); a lost tracker shows as ``moving LOST`` in
    place of ``tracking ok``. The line is shortened to fit ``width``: short stream names first,
    then without the gap count, then the measured rates only, and cut as a last resort.
    """
    now = rec.clock.now_ns()
    # rate over the last 2 s, or over what has been recorded so far (a 1 s log runs at full rate)
    window = min(2.0, max(rec.elapsed_s(), 0.1))
    rates = []
    for s in rec.stats.values():
        # On the simulated clock a device may already stand a block ahead of what is written.
        end = now if rec.clock.realtime or s.last_t_ns is None else s.last_t_ns
        rates.append((s.name, f"{s.rate(end, window):.0f}", f"{s.expected_hz:.0f}"))
    gaps = sum(s.gaps for s in rec.stats.values())
    rem = rec.remaining_s()
    when = f"{rec.elapsed_s():.1f}" + (f"/{rec.elapsed_s() + rem:.0f}" if rem is not None else "")
    state = rec.tracker_state
    lost = [part.split(":")[0] for part in state.split() if part.endswith(":LOST")]
    if lost:
        tracking = f"{'+'.join(lost)} LOST"
    else:
        tracking = "tracking -" if state == "-" else "tracking ok"

    def build(short: bool, with_gaps: bool, expected: bool) -> str:
        streams = "  ".join(
            f"{SHORT_NAMES.get(n, n) if short else n} {r}" + (f"/{e}" if expected else "")
            for n, r, e in rates
        )
        return f"{when} s  {streams} Hz" + (f"  gaps {gaps}" if with_gaps else "") + f"  {tracking}"

    for args in (
        (False, True, True),
        (True, True, True),
        (True, False, True),
        (True, False, False),
    ):
        text = build(*args)
        if len(text) <= width:
            return text
    return text[: width - 3] + "..."
