"""Progress on stderr for train, evaluate and predict: a rich bar on a terminal, plain lines
otherwise.

Training with a time budget (``--max-minutes``) fills its bar by wall-clock time, since that is
what ends it; without one the bar counts epochs. Every line fits 80 columns.
"""

from __future__ import annotations

import sys
import time
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

WIDTH = 80


def _bar(console: Console, *columns: Any) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(bar_width=16),
        *columns,
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        transient=False,
    )


class TrainProgress:
    """Epoch and step progress of one training run."""

    def __init__(
        self,
        label: str,
        *,
        epochs: int,
        max_seconds: float | None = None,
        enabled: bool = True,
    ):
        self.console = Console(stderr=True, width=WIDTH)
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.label = label
        self.epochs = epochs
        self.max_seconds = max_seconds
        self.t0 = time.monotonic()
        self._progress: Progress | None = None
        self._task: Any = None
        self._last_tick = 0.0
        self._epoch = 0

    def __enter__(self) -> TrainProgress:
        if self.tty:
            if self.max_seconds:
                count = TextColumn("{task.fields[done]}")
                total = self.max_seconds
            else:
                count = TextColumn("{task.completed:.0f}/{task.total:.0f}")
                total = self.epochs
            self._progress = _bar(self.console, count)
            self._progress.__enter__()
            self._task = self._progress.add_task(self.label, total=total, status="", done="")
        return self

    def _fraction_text(self, elapsed: float) -> str:
        if not self.max_seconds:
            return ""
        text = f"{min(elapsed, self.max_seconds) / 60:.1f}/{self.max_seconds / 60:.1f} min"
        return text + (f" ep {self._epoch}" if self._epoch else "")

    def tick(self) -> None:
        """Called per optimiser step: moves a time-budget bar (throttled to 4 Hz)."""
        if self._progress is None or not self.max_seconds:
            return
        now = time.monotonic()
        if now - self._last_tick < 0.25:
            return
        self._last_tick = now
        elapsed = now - self.t0
        self._progress.update(
            self._task, completed=min(elapsed, self.max_seconds), done=self._fraction_text(elapsed)
        )

    def update(self, epoch: int, row: dict[str, Any]) -> None:
        """After an epoch: its validation error and the best so far."""
        status = f"val {row['val_rmse_deg']:.3f}° best {row['best_val_rmse_deg']:.3f}°"
        elapsed = time.monotonic() - self.t0
        self._epoch = epoch
        if self._progress is not None:
            if self.max_seconds:
                self._progress.update(
                    self._task,
                    completed=min(elapsed, self.max_seconds),
                    done=self._fraction_text(elapsed),
                    status=status,
                )
            else:
                self._progress.update(self._task, completed=epoch, status=status)
        elif self.enabled:
            of = f"{epoch}/{self.epochs}" if self.epochs else str(epoch)
            budget = f" of {self.max_seconds:.0f}" if self.max_seconds else ""
            line = (
                f"{self.label} epoch {of}: loss {row['train_loss']:.4g}, {status}, "
                f"{elapsed:.0f}{budget} s"
            )
            print(line[:WIDTH], file=sys.stderr, flush=True)

    def note(self, text: str) -> None:
        if self.enabled:
            self.console.print(text) if self.tty else print(text, file=sys.stderr, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)


class StepProgress:
    """Named steps of a long command (evaluate: accuracy, each fault kind, speed; predict)."""

    def __init__(self, label: str, total: int, *, enabled: bool = True):
        self.console = Console(stderr=True, width=WIDTH)
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.label = label
        self.total = total
        self.done = 0
        self._progress: Progress | None = None
        self._task: Any = None

    def __enter__(self) -> StepProgress:
        if self.tty:
            self._progress = _bar(self.console, TextColumn("{task.completed:.0f}/{task.total:.0f}"))
            self._progress.__enter__()
            self._task = self._progress.add_task(self.label, total=self.total, status="")
        return self

    def step(self, what: str) -> None:
        """Say that ``what`` starts now."""
        if self._progress is not None:
            self._progress.update(self._task, completed=self.done, status=what[:30])
        elif self.enabled:
            line = f"{self.label}: {what} ({self.done + 1}/{self.total})"
            print(line[:WIDTH], file=sys.stderr, flush=True)
        self.done += 1

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=self.total, status="done")
            self._progress.__exit__(None, None, None)
