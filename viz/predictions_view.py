"""Predictions in Rerun: predicted against ground-truth angles, the geodesic error, a second ball.

Entities (one row per prediction row, on ``log_time`` = ``time_ns`` and ``frame``):

============================ ====================================================================
/angles/q{i}/predicted       ``pred_q{i}`` (deg), beside the truth in the same plot
/error/geodesic_deg          geodesic angle between prediction and ground truth (deg)
/error/pred_std              the model's own uncertainty where it gives one (DVBF)
/joint/ball_predicted        a wireframe ball oriented by ``pred_quat_*``, overlaid on the truth
/metadata/predictions        model, source, error summary per split (markdown)
============================ ====================================================================

The error is the file's ``error_deg`` column when it has one; otherwise it is computed here
against the file's own ``q0..q2`` or, failing those, against the nearest ground-truth sample of
the log or dataset under review.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import rerun as rr
from scipy.spatial.transform import Rotation

from joint_calib.errors import UserError
from joint_calib.rotations import euler_to_quat

from .columns import PREDICTED_COLOR, Sender
from .geometry import JointGeometry, log_ball
from .log_view import Orientation

PRED_ANGLES = ["pred_q0", "pred_q1", "pred_q2"]
PRED_QUAT = ["pred_quat_x", "pred_quat_y", "pred_quat_z", "pred_quat_w"]


def check_predictions(df: pd.DataFrame, path: str) -> pd.DataFrame:
    """The columns the view needs, or a one-line error naming the first one missing."""
    for col in ["time_ns", *PRED_ANGLES, *PRED_QUAT]:
        if col not in df.columns:
            raise UserError(
                f"predictions lack column {col!r}; write them with joint-calib predict", path=path
            )
    order = np.argsort(df["time_ns"].to_numpy(np.int64), kind="stable")
    return df.iloc[order].reset_index(drop=True)


def prediction_error(
    df: pd.DataFrame, *, euler: str, reference: Orientation | None
) -> tuple[np.ndarray | None, str]:
    """Geodesic error (deg) per row and where it came from."""
    if "error_deg" in df.columns and np.any(np.isfinite(df["error_deg"].to_numpy(np.float64))):
        return df["error_deg"].to_numpy(np.float64), "the file's error_deg column"
    pred = df[PRED_QUAT].to_numpy(np.float64)
    ok = np.all(np.isfinite(pred), axis=1) & (np.linalg.norm(pred, axis=1) > 0)
    if all(c in df.columns for c in ("q0", "q1", "q2")):
        truth = euler_to_quat(df[["q0", "q1", "q2"]].to_numpy(np.float64), euler)
        valid = (
            df["gt_valid"].to_numpy(bool) if "gt_valid" in df.columns else np.ones(len(df), bool)
        )
        source = "computed against the file's q0..q2"
    elif reference is not None and len(reference.time_ns):
        t, rt = df["time_ns"].to_numpy(np.int64), reference.time_ns
        j = (
            np.clip(np.searchsorted(rt, t), 1, len(rt) - 1)
            if len(rt) > 1
            else np.zeros(len(t), int)
        )
        if len(rt) > 1:  # nearest reference sample
            j = np.where(np.abs(rt[j - 1] - t) <= np.abs(rt[j] - t), j - 1, j)
        truth, valid = reference.quat[j], reference.valid[j]
        source = f"computed against the nearest sample of {reference.label}"
    else:
        return None, "no ground truth to compare with"
    ok &= valid & np.all(np.isfinite(truth), axis=1)
    err = np.full(len(df), np.nan)
    if np.any(ok):
        err[ok] = np.degrees(
            (Rotation.from_quat(pred[ok]).inv() * Rotation.from_quat(truth[ok])).magnitude()
        )
    return err, source


def send_predictions(
    sender: Sender,
    df: pd.DataFrame,
    meta: dict[str, Any],
    geometry: JointGeometry,
    error_deg: np.ndarray | None,
) -> None:
    t = df["time_ns"].to_numpy(np.int64)
    model = str(meta.get("model_name") or meta.get("model") or "model")
    deg = np.degrees(df[PRED_ANGLES].to_numpy(np.float64))
    for i in range(3):
        sender.static(
            f"/angles/q{i}/predicted",
            rr.SeriesLines(
                names=[f"q{i} predicted · {model} (deg)"], colors=[PREDICTED_COLOR], widths=[1.5]
            ),
        )
        sender.scalars(f"/angles/q{i}/predicted", t, deg[:, i])
    if error_deg is not None:
        sender.static(
            "/error/geodesic_deg",
            rr.SeriesLines(names=[f"geodesic error · {model} (deg)"], colors=[(255, 120, 80)]),
        )
        sender.scalars("/error/geodesic_deg", t, error_deg)
    if "pred_std" in df.columns:
        std = df["pred_std"].to_numpy(np.float64)
        if np.any(np.isfinite(std)):
            sender.static(
                "/error/pred_std",
                rr.SeriesLines(names=[f"predicted std · {model}"], colors=[(180, 180, 255)]),
            )
            sender.scalars("/error/pred_std", t, std)
    quat = df[PRED_QUAT].to_numpy(np.float64)
    ok = np.all(np.isfinite(quat), axis=1) & (
        np.linalg.norm(quat, axis=1) > 0
    )  # warm-up rows have none
    log_ball(
        sender.rec,
        geometry,
        "/joint/ball_predicted",
        label=f"prediction · {model}",
        wireframe=True,
        color=(80, 220, 255, 255),
    )
    sender.send(
        "/joint/ball_predicted",
        t[ok],
        rr.Transform3D.columns(
            quaternion=quat[ok] / np.linalg.norm(quat[ok], axis=1, keepdims=True)
        ),
    )
