"""Accuracy figures: the paper's MSE over Euler angles, RMSE in degrees, geodesic error.

Only rows whose ground truth is valid are ever scored; callers pass exactly those rows.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from joint_calib.rotations import geodesic_angle_matrix, matrix_to_euler, wrap_angle

from .data import Rows, window_ends

EVAL_WARMUP = 4
"""Frames at the start of every segment that no model is scored on (the LSTM window's fill), so
all models are compared on the same frames."""


def eval_rows(rows: Rows, split: str, window: int = 1) -> np.ndarray:
    """Rows scored for ``split``: valid gt, at least ``EVAL_WARMUP`` frames into their segment."""
    return window_ends(rows, split, max(EVAL_WARMUP + 1, window))


def accuracy(
    pred_rotation: np.ndarray, true_rotation: np.ndarray, true_q: np.ndarray, euler: str
) -> dict[str, Any]:
    """Accuracy of ``(N, 3, 3)`` predictions against ground truth (all rows must be valid)."""
    n = len(pred_rotation)
    if n == 0:
        return {"frames": 0}
    geo = np.degrees(geodesic_angle_matrix(pred_rotation, true_rotation))
    pred_q = matrix_to_euler(pred_rotation, euler)
    err = wrap_angle(pred_q - true_q)
    mse = np.mean(err**2, axis=0)
    return {
        "frames": int(n),
        "mse_rad2": {
            "q0": float(mse[0]),
            "q1": float(mse[1]),
            "q2": float(mse[2]),
            "combined": float(mse.mean()),
        },
        "rmse_deg": {f"q{i}": float(np.degrees(np.sqrt(mse[i]))) for i in range(3)}
        | {"combined": float(np.degrees(np.sqrt(mse.mean())))},
        "geodesic_deg": {
            "rmse": float(np.sqrt(np.mean(geo**2))),
            "mean": float(geo.mean()),
            "median": float(np.median(geo)),
            "p95": float(np.percentile(geo, 95)),
            "max": float(geo.max()),
        },
    }
