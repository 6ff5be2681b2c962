"""The live status: one line per joint (rate, latency, flagged sensors, error, state), 80 columns.

On a terminal the lines redraw in place twice a second; otherwise (a log file, a pipe) they are
printed every ``plain_every_s``. Events (watchdog, link lost) are printed as they happen.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import click

from .loop import JointLoop

WIDTH = 80


def joint_line(
    loop: JointLoop, kind: str, now_ns: int, sensor_ids: Sequence[int], reference: Any = None
) -> str:
    r = loop.stats.recent(now_ns)
    if math.isnan(r["error_deg"]) and reference is not None:
        r["error_deg"] = reference.recent_median()  # against the trackers
    flagged = [str(s) for s, f in zip(sensor_ids, loop.stats.current_flagged, strict=True) if f]
    flag = "s" + ",".join(flagged) if flagged else "-"
    lat = "-" if math.isnan(r["p50_ms"]) else f"{r['p50_ms']:.2f}/{r['p99_ms']:.2f}ms"
    err = "" if math.isnan(r["error_deg"]) else f"err {r['error_deg']:.2f}°"
    line = (
        f"{loop.name[:14]:<14} {kind[:6]:<6} {r['rate_hz']:5.1f}Hz lat {lat:<13} "
        f"flag {flag[:9]:<9} {err:<10} {loop.status}"
    )
    return line[:WIDTH]


class StatusDisplay:
    """The status lines of every joint, kept up to date from the main thread's tick."""

    def __init__(
        self,
        loops: Sequence[JointLoop],
        kinds: Sequence[str],
        sensor_ids: Sequence[Sequence[int]],
        *,
        references: Sequence[Any] | None = None,
        quiet: bool = False,
        plain_every_s: float = 10.0,
    ):
        self.loops, self.kinds, self.sensor_ids = list(loops), list(kinds), list(sensor_ids)
        self.references = list(references) if references is not None else [None] * len(self.loops)
        self.quiet = quiet
        self.plain_every_s = plain_every_s
        self._last_plain = time.monotonic()
        self._lock = threading.Lock()
        self._live: Any = None
        if not quiet and sys.stderr.isatty():
            from rich.console import Console
            from rich.live import Live

            self._live = Live(
                "", console=Console(stderr=True), refresh_per_second=4, transient=True
            )

    def lines(self) -> list[str]:
        now = time.time_ns()
        header = f"{'joint':<14} {'model':<6} {'rate':>7} {'latency p50/p99':<17} {'flagged':<14}"
        header = f"{header} {'error':<10} state"
        rows = zip(self.loops, self.kinds, self.sensor_ids, self.references, strict=True)
        return [header[:WIDTH]] + [joint_line(lp, k, now, ids, ref) for lp, k, ids, ref in rows]

    def __enter__(self) -> StatusDisplay:
        if self._live is not None:
            self._live.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.stop()

    def tick(self) -> None:
        if self.quiet:
            return
        if self._live is not None:
            from rich.text import Text

            self._live.update(Text("\n".join(self.lines())))
        elif time.monotonic() - self._last_plain >= self.plain_every_s:
            self._last_plain = time.monotonic()
            click.echo("\n".join(self.lines()), err=True)

    def note(self, text: str, *, always: bool = False) -> None:
        """An event line, printed above the live lines (``--quiet``: warnings, notes and
        ``always`` lines only)."""
        if self.quiet and not always and not text.startswith(("WARNING", "ERROR", "note")):
            return
        with self._lock:
            if self._live is not None:
                self._live.console.print(text, markup=False, highlight=False)
            else:
                click.echo(text, err=True)
