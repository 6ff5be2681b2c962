"""Predictions for a whole dataset or MCAP log, vectorised (``joint-calib predict``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from joint_calib.calibrate.dataset import Dataset
from joint_calib.errors import LogError, UserError
from joint_calib.rotations import geodesic_angle_matrix, matrix_to_euler, matrix_to_quat
from joint_calib.sensors import DEFAULT_LSB_MT, DEFAULT_RANGE_MT

from . import registry
from .compat import check_compatible, rig_identity
from .data import Rows, rows_from_dataset, segment_ids, stream_ids
from .inference import predict_rows
from .predictions import predictions_frame

GAP_RESET_S = 0.5
"""In a log, a gap longer than this between magnetic readings starts a new stream (fresh window /
filter), as a dataset's episodes do."""


def dataset_identity(ds: Dataset) -> dict[str, Any]:
    """The rig identity of a dataset (what :func:`check_compatible` compares)."""
    return rig_identity(ds.info.get("rig"), ds.info.get("joint"), ds.euler)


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

    Flags follow the dataset's rules (:func:`joint_calib.calibrate.health.magnetic_flags`), so the
    model sees the inputs it was trained on; targets are the last command sent before each reading.
    """
    from joint_calib.calibrate.health import magnetic_flags
    from joint_calib.collect.log_format import TOPIC_MAGNETIC, TOPIC_TARGET, read_log

    log = read_log(path, topics=[TOPIC_MAGNETIC, TOPIC_TARGET], require=[TOPIC_MAGNETIC])
    if warn is not None:  # a truncated log predicts up to its last complete chunk: say how much
        from joint_calib.calibrate.logs import recovery_warning

        message = recovery_warning(log)
        if message:
            warn(message)
    mag = log.stream(TOPIC_MAGNETIC)
    n = len(mag)
    if n == 0:
        raise LogError("channel /magnetic holds no readings; nothing to predict", path=path)
    field = mag["field_mT"].astype(np.float32)
    try:
        rig = log.rig
        lsb, rng = rig.magnetic.lsb_mT, rig.magnetic.range_mT
        identity = rig_identity(rig.to_dict(), None, rig.joint.euler)
    except UserError:  # a log without a readable rig: the TLE493D's facts, joint unknown
        lsb, rng = DEFAULT_LSB_MT, DEFAULT_RANGE_MT
        identity = rig_identity(None, None, "")
    flags = magnetic_flags(
        field, mag.columns.get("status"), mag.columns.get("frame_counter"), range_mT=rng, lsb_mT=lsb
    )
    t = mag.log_time_ns
    target = np.full((n, 3), np.nan, dtype=np.float32)
    if TOPIC_TARGET in log.streams and len(log.streams[TOPIC_TARGET]):
        tg = log.streams[TOPIC_TARGET]
        i = np.searchsorted(tg.log_time_ns, t, side="right") - 1
        have = i >= 0
        target[have] = tg["q"][i[have]]
    gap = np.r_[False, np.diff(t) > GAP_RESET_S * 1e9]
    episode = np.cumsum(gap)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    first = np.repeat(starts, np.diff(np.r_[starts, n]))
    frame = np.arange(n) - first
    split = np.full(n, "guard", dtype=object)  # no split: never scored
    rows = Rows(
        field_mT=field,
        ok=flags.ok & np.isfinite(field).all(axis=-1),
        target=target,
        rotation=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
        q=np.full((n, 3), np.nan),
        gt_valid=np.zeros(n, dtype=bool),
        episode=episode,
        frame=frame,
        time_ns=t.astype(np.int64),
        timestamp=(t - t[first]) / 1e9,
        split=split,
        segment=segment_ids(episode, split, frame),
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
