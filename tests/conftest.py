"""Shared fixtures: the CLI runner, sample logs, and a short simulated log made once per session."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RECORDINGS = REPO / "recordings"


def run_cli(
    *args: str, timeout: float = 300, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """Run ``joint-calib`` in a subprocess exactly as a user would (exit code, stdout, stderr)."""
    return subprocess.run(
        [sys.executable, "-m", "joint_calib", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 60 s simulated log of the default rig (seed 3, --speed max), shared by the session."""
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    path = tmp_path_factory.mktemp("sim") / "sim-60s.mcap"
    record(load_rig(), path, duration_s=60, seed=3, speed="max")
    return path
