"""Batch inference over many rows (evaluation, ``predict``), through the model's family.

A *run* is a stretch of rows processed as one stream: for evaluation the dataset's segments (one
episode, one split, no gap), for ``predict`` whole streams (breaks only at gaps). Each run starts
fresh, exactly as :class:`joint_calib.train.streaming.JointEstimator` does after ``reset()``: window
models replicate the run's first reading until their window fills, the DVBF starts from its N(0, I)
prior. So batch and streaming outputs agree row for row (a test checks it for every family).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .data import Rows
from .family import Prediction
from .registry import family_of


def predict_rows(
    model: Any,
    rows: Rows,
    run_ids: np.ndarray | None = None,
    *,
    rows_wanted: np.ndarray | None = None,
    with_std: bool = True,
) -> Prediction:
    """Orientation for every row (or the rows in ``rows_wanted``) of ``rows``; ``with_std=False``
    spares a family the uncertainty (NaN then)."""
    n = len(rows)
    if n == 0:
        return Prediction(np.zeros((0, 3, 3)), np.zeros(0))
    run_ids = rows.segment if run_ids is None else run_ids
    return family_of(model).predict(model, rows, run_ids, rows_wanted, with_std=with_std)
