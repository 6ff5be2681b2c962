"""Batch inference over many rows (evaluation, ``predict``), vectorised over time.

A *run* is a stretch of rows processed as one stream: for evaluation the dataset's segments (one
episode, one split, no gap), for ``predict`` whole streams (breaks only at gaps). Each run starts
fresh, exactly as :class:`joint_calib.train.streaming.JointEstimator` does after ``reset()``: window
models replicate the run's first reading until their window fills, the DVBF starts from its N(0, I)
prior. So batch and streaming outputs agree row for row (a test checks it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from joint_calib.rotations import sixd_to_matrix

from .data import Rows, position_in_run
from .rotations_torch import geodesic_angle
from .rotations_torch import sixd_to_matrix as sixd_to_matrix_t

STD_SAMPLES = 16
"""Latent samples per reading used to turn the DVBF's posterior into an orientation spread."""


@dataclass
class Prediction:
    rotation: np.ndarray  # (N, 3, 3) float64
    std: np.ndarray  # (N,) rad (DVBF: RMS geodesic spread of decoded posterior samples; else NaN)


def std_noise(latent: int) -> torch.Tensor:
    """Fixed standard-normal draws so the reported uncertainty is deterministic."""
    g = torch.Generator().manual_seed(12345)
    return torch.randn(STD_SAMPLES, latent, generator=g)


def window_rows(run_ids: np.ndarray, ends: np.ndarray, window: int) -> np.ndarray:
    """``(M, window)`` row indices ending at ``ends``, clipped to each run's first row."""
    pos = position_in_run(run_ids)
    back = np.minimum(np.arange(window - 1, -1, -1)[None, :], pos[ends][:, None])
    return ends[:, None] - back


@torch.inference_mode()
def predict_rows(
    model: nn.Module,
    rows: Rows,
    run_ids: np.ndarray | None = None,
    *,
    batch_size: int = 8192,
    rows_wanted: np.ndarray | None = None,
) -> Prediction:
    """Orientation for every row (or the rows in ``rows_wanted``) of ``rows``."""
    model.eval()
    dev = next(model.parameters()).device
    run_ids = rows.segment if run_ids is None else run_ids
    n = len(rows)
    rot = np.tile(np.eye(3), (n, 1, 1))
    std = np.full(n, np.nan)
    if n == 0:
        return Prediction(rot, std)
    if model.kind == "dvbf":
        mean, var = dvbf_filter(model, rows, run_ids, dev)
        sel = np.arange(n) if rows_wanted is None else rows_wanted
        for a in range(0, len(sel), batch_size):
            idx = sel[a : a + batch_size]
            m = torch.from_numpy(mean[idx]).to(dev)
            r_mean = sixd_to_matrix_t(model.dec_y(m))
            rot[idx] = r_mean.double().cpu().numpy()
            eps = std_noise(model.latent).to(dev)
            zs = m[:, None, :] + torch.from_numpy(var[idx]).to(dev).sqrt()[:, None, :] * eps[None]
            r_s = sixd_to_matrix_t(model.dec_y(zs))
            ang = geodesic_angle(r_s, r_mean[:, None])
            std[idx] = torch.sqrt((ang.double() ** 2).mean(-1)).cpu().numpy()
        return Prediction(rot, std)
    ends = np.arange(n) if rows_wanted is None else rows_wanted
    for a in range(0, len(ends), batch_size):
        e = ends[a : a + batch_size]
        w = window_rows(run_ids, e, model.window)
        six = model(
            torch.from_numpy(rows.field_mT[w]).to(dev), torch.from_numpy(rows.ok[w]).to(dev)
        )
        rot[e] = sixd_to_matrix(six.double().cpu().numpy())
    return Prediction(rot, std)


def dvbf_filter(
    model: nn.Module, rows: Rows, run_ids: np.ndarray, device: torch.device | str = "cpu"
) -> tuple[np.ndarray, np.ndarray]:
    """Run the deterministic filter over every run at once (runs batched, padded at the end)."""
    starts = np.flatnonzero(np.r_[True, run_ids[1:] != run_ids[:-1]])
    stops = np.r_[starts[1:], len(run_ids)]
    lengths = stops - starts
    t_max, n_runs = int(lengths.max()), len(starts)
    s = rows.sensor_count
    field = np.full((n_runs, t_max, s, 3), np.nan, dtype=np.float32)
    ok = np.zeros((n_runs, t_max, s), dtype=bool)
    target = np.full((n_runs, t_max, 3), np.nan, dtype=np.float32)
    pos = position_in_run(run_ids)
    which = np.repeat(np.arange(n_runs), lengths)
    field[which, pos] = rows.field_mT
    ok[which, pos] = rows.ok
    target[which, pos] = rows.target
    out = model.run(
        torch.from_numpy(field).to(device),
        torch.from_numpy(ok).to(device),
        torch.from_numpy(target).to(device),
        sample=False,
    )
    mean = out["mean"].cpu().numpy()[which, pos]
    var = out["var"].cpu().numpy()[which, pos]
    return mean, var
