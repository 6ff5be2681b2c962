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


@pytest.fixture(scope="session")
def trained_lstm(sim_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small LSTM (the paper's architecture, a few training steps) on the 60 s log: a real
    model directory for the streaming and live tests; its accuracy does not matter there."""
    from joint_calib.calibrate.align import align_logs
    from joint_calib.train.training import TrainSettings, train_model

    root = tmp_path_factory.mktemp("lstm")
    ds, _ = align_logs([sim_log], root / "dataset")
    train_model(
        ds, root / "lstm", TrainSettings(model="lstm", epochs=2, steps_per_epoch=20), progress=False
    )
    return root / "lstm"
