"""Test helpers: the sample recordings and the two ways of running ``joint-calib``.

``run_cli`` starts a subprocess exactly as a user would; ``cli`` calls the same entry point
(``joint_calib.cli.main``, with its one-line error handling and exit codes) in this process, which
is much faster. Tests import these from here, never from ``conftest``.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RECORDINGS = REPO / "recordings"


def run_cli(
    *args: object, timeout: float = 300, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """Run ``joint-calib`` in a subprocess exactly as a user would (exit code, stdout, stderr)."""
    return subprocess.run(
        [sys.executable, "-m", "joint_calib", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


@dataclass
class CliResult:
    code: int
    out: str
    err: str

    @property
    def error_line(self) -> str:
        """The one ``error: …`` line a failed command prints (asserts it is one line, and last)."""
        lines = [ln for ln in self.err.splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("error: ")]
        assert len(errors) == 1 and lines[-1] == errors[0], self.err
        return errors[0]


def cli(capsys: pytest.CaptureFixture[str], *args: object) -> CliResult:
    """``joint-calib ARGS`` in this process through the real entry point; output from capsys."""
    from joint_calib.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return CliResult(int(exit_.value.code or 0), out, err)
