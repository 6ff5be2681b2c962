"""Training progress on stderr: a rich bar on a terminal, one plain line per epoch otherwise."""

from __future__ import annotations

import sys
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn


class EpochProgress:
    def __init__(self, total_epochs: int, label: str, enabled: bool = True):
        self.console = Console(stderr=True)
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.label = label
        self.total = total_epochs
        self._progress: Progress | None = None
        self._task: Any = None

    def __enter__(self) -> EpochProgress:
        if self.tty:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.fields[status]}"),
                console=self.console,
                transient=False,
            )
            self._progress.__enter__()
            self._task = self._progress.add_task(self.label, total=self.total, status="")
        return self

    def update(self, epoch: int, row: dict[str, Any]) -> None:
        status = (
            f"loss {row['train_loss']:.4g}  val {row['val_rmse_deg']:.3f}° rmse "
            f"(best {row['best_val_rmse_deg']:.3f}°)  lr {row['lr']:.2g}"
        )
        if self._progress is not None:
            self._progress.update(self._task, completed=epoch, status=status)
        elif self.enabled:
            print(
                f"{self.label} epoch {epoch}/{self.total}: {status}  {row['elapsed_s']:.0f}s",
                file=sys.stderr,
                flush=True,
            )

    def note(self, text: str) -> None:
        if self.enabled:
            self.console.print(text) if self.tty else print(text, file=sys.stderr, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)
