"""Predictions for a whole dataset or MCAP log, vectorised (``joint-calib predict``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from joint_calib.calibrate.dataset import Dataset
from joint_calib.errors import LogError
from joint_calib.rotations import geodesic_angle_matrix, matrix_to_euler, matrix_to_quat

from . import registry
from .compat import check_compatible, rig_identity
from .data import Rows, rows_from_dataset, segment_ids, stream_ids
from .inference import predict_rows
from .predictions import predictions_frame


def dataset_identity(ds: Dataset) -> dict[str, Any]:
    """The rig identity of a dataset (what :func:`check_compatible` compares)."""
    joint = ds.info.joint.to_json_dict() if ds.info.joint is not None else None
    return rig_identity(ds.info.rig, joint, ds.euler)


def _frame(
    model: Any, config: dict, rows: Rows, runs: np.ndarray
) -> tuple[pd.DataFrame, np.ndarray]:
    pred = predict_rows(model, rows, runs)
    q = matrix_to_euler(pred.rotation, config["euler"])
    quat = matrix_to_quat(pred.rotation)
    df = predictions_frame(
        rows.episode, rows.frame, rows.time_ns, rows.timestamp, q, quat, pred.std
    )
    return df, pred.rotation


def predict_dataset(model: Any, config: dict, ds: Dataset) -> tuple[pd.DataFrame, list[str]]:
    """One row per dataset row; each episode is one stream (splits do not reset the estimator).
    Also returns the notes on the model's fit to this dataset's rig."""
    notes = check_compatible(
        config, dataset_identity(ds), ds.sensor_count, where=ds.path, what="dataset"
    )
    rows = rows_from_dataset(ds)
    df, rot = _frame(model, config, rows, stream_ids(rows.episode, rows.frame))
    err = np.degrees(geodesic_angle_matrix(rot, rows.rotation.astype(np.float64)))
    df["q0"], df["q1"], df["q2"] = rows.q[:, 0], rows.q[:, 1], rows.q[:, 2]
    df["gt_valid"] = rows.gt_valid
    df["split"] = rows.split.astype(str)
    df["error_deg"] = np.where(rows.gt_valid, err, np.nan)
    return df, notes


def rows_from_log(
    path: str | Path, warn: Callable[[str], None] | None = None
) -> tuple[Rows, dict[str, Any]]:
    """Magnetic readings (and held targets) of an MCAP log as :class:`Rows` without ground truth,
    and the log's rig identity.

    The readings come from :func:`joint_calib.calibrate.readings.read_readings`, the path every
    stage takes from a log (sample-time order, one row per reading, the dataset's flags, episodes
    at gaps, the target held at each reading's arrival), so the model sees the inputs it was
    trained on. ``time_ns`` is the host receive time, the log's own clock (viz draws on it).
    """
    from joint_calib.calibrate.readings import read_readings

    r = read_readings(path, warn=warn)
    n = len(r)
    if n == 0:
        raise LogError("channel /magnetic holds no readings; nothing to predict", path=path)
    if r.rig is not None:
        identity = rig_identity(r.rig.to_dict(), None, r.rig.joint.euler)
    else:  # a log without a readable rig: the joint is unknown
        identity = rig_identity(None, None, "")
    identity["sensor_ids"] = [int(i) for i in r.sensor_ids]  # what the log's readings say
    split = np.full(n, "guard", dtype=object)  # no split: never scored
    episode = r.episode.astype(np.int64)
    rows = Rows(
        field_mT=r.field_mT.astype(np.float32),
        ok=r.ok,
        target=r.target.astype(np.float32),
        rotation=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
        q=np.full((n, 3), np.nan),
        gt_valid=np.zeros(n, dtype=bool),
        episode=episode,
        frame=r.frame.astype(np.int64),
        time_ns=r.receive_ns.astype(np.int64),
        timestamp=r.timestamp(),
        split=split,
        segment=segment_ids(episode, split, r.frame),
    )
    return rows, identity


def predict_log(
    model: Any,
    config: dict,
    path: str | Path,
    warn: Callable[[str], None] | None = None,
) -> tuple[pd.DataFrame, list[str]]:
    """One row per magnetic reading of an MCAP log (time = host receive time), and the notes on
    the model's fit to the log's rig; ``warn`` hears about a truncated log."""
    rows, identity = rows_from_log(path, warn=warn)
    notes = check_compatible(config, identity, rows.sensor_count, where=path, what="log")
    if registry.get(config["model"]).needs_targets and not np.isfinite(rows.target).any():
        notes.append(
            f"the log holds no /target commands; model {config['model']} uses them as its "
            "control input and runs without"
        )
    df, _ = _frame(model, config, rows, rows.segment)
    return df, notes
