"""Shared fixtures: a short simulated log made once per session.

The CLI runners and the sample recordings' folder are in :mod:`tests.helpers`; tests import them
from there, never from this file.
"""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 60 s simulated log of the default rig (seed 3, --speed max), shared by the session."""
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    path = tmp_path_factory.mktemp("sim") / "sim-60s.mcap"
    record(load_rig(), path, duration_s=60, seed=3, speed="max")
    return path
