"""Reference estimators that every evaluation shows beside the models.

Each is fitted on the train split's rows with valid ground truth, its one setting chosen on the
val split (geodesic RMSE), and scored on exactly the rows the models are scored on:

* ``train-mean`` — the chordal mean of the train split's orientations (what a model that learned
  nothing from the readings would output);
* ``ridge`` — ridge regression from the standardised readings (and their ok flags) to the nine
  entries of ``R``, projected onto ``SO(3)``; the penalty is chosen on val;
* ``knn`` — k-nearest neighbours on the standardised readings (Euclidean, flagged sensors at the
  train mean with their flag as a feature), the chordal mean of the neighbours' orientations;
  ``k`` is chosen on val.

A learned model that does not beat ``knn`` on the same rows has learned less than a lookup
table of its own training data.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree

from joint_calib.rotations import geodesic_angle_matrix

from .data import MIN_STD, Rows

if TYPE_CHECKING:
    from .schedule import Budget

KNN_K = (1, 2, 3, 5, 8, 13, 21, 34, 55)
RIDGE_ALPHA = (1e-6, 1e-4, 1e-2, 1.0, 1e2)  # × the number of train rows
MAX_REFERENCE_ROWS = 200_000
"""kNN and ridge fit on at most this many train rows (evenly spaced): a 1-hour log's train split
fits whole; longer ones are thinned rather than making evaluation slow."""
PROBE_ROWS = 512
"""Under a time budget, val rows timed through kNN before choosing how many of them set ``k``."""
PROBE_TRAIN_ROWS = 4096
"""Under a time budget, train rows the references are fitted on first, timed, before sizing the
train subsample (the Gram matrix alone took 0.3–9 s on 163,767 rows of a loaded 2-core machine)."""

NAMES = {"train-mean": "train mean", "ridge": "ridge", "knn": "kNN"}


def project_to_rotation(m: np.ndarray) -> np.ndarray:
    """Nearest rotations ``(N, 3, 3)`` (Frobenius) to matrices ``(N, 3, 3)``, via the SVD."""
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=float))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, -1] *= d[..., None]
    return u @ vt


def _rmse_deg(pred: np.ndarray, truth: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(geodesic_angle_matrix(pred, truth) ** 2))))


@dataclass
class Features:
    """Standardised readings: ``(field − mean) / std`` per sensor axis from the train split,
    0 where a sensor is unusable, followed by the ok flags."""

    mean: np.ndarray  # (S, 3)
    std: np.ndarray  # (S, 3)

    @classmethod
    def from_rows(cls, rows: Rows, index: np.ndarray) -> Features:
        f = rows.field_mT[index].astype(np.float64)
        ok = rows.ok[index]
        x = np.where(ok[..., None], f, np.nan)
        with warnings.catch_warnings():  # a sensor dead all through train: mean 0, std 1
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nan_to_num(np.nanmean(x, axis=0))
            std = np.nan_to_num(np.nanstd(x, axis=0), nan=1.0)
        return cls(mean, np.maximum(std, MIN_STD))

    def __call__(self, field_mT: np.ndarray, ok: np.ndarray) -> np.ndarray:
        x = (np.asarray(field_mT, dtype=np.float64) - self.mean) / self.std
        x = np.where(ok[..., None], np.nan_to_num(x), 0.0)
        return np.concatenate([x.reshape(len(x), -1), ok.astype(np.float64)], axis=1)


@dataclass
class Baseline:
    name: str
    setting: dict[str, Any]
    val_rmse_deg: float
    predict: Any = field(repr=False)  # callable(X) -> (N, 3, 3)
    val_rows: int = 0  # val rows its setting was chosen on
    val_rows_available: int = 0  # of the split's (fewer under a time budget)
    train_rows: int = 0  # train rows it was fitted on (at most MAX_REFERENCE_ROWS)
    train_rows_available: int = 0


def _thin(index: np.ndarray, limit: int) -> np.ndarray:
    if len(index) <= limit:
        return index
    return index[np.linspace(0, len(index) - 1, limit).round().astype(int)]


def fit_baselines(rows: Rows, budget: Budget | None = None) -> tuple[Features, list[Baseline]]:
    """Fit the three references on ``rows``' train split, settings chosen on its val split.
    Under ``budget`` both are evenly spread subsamples sized to the time left: half of it for the
    train rows (timed on :data:`PROBE_TRAIN_ROWS` first), the rest for kNN's choice of ``k``."""
    train_all = np.flatnonzero((rows.split == "train") & rows.gt_valid)
    val_all = np.flatnonzero((rows.split == "val") & rows.gt_valid)
    if len(train_all) == 0:
        return Features(np.zeros((rows.sensor_count, 3)), np.ones((rows.sensor_count, 3))), []
    train = _thin(train_all, MAX_REFERENCE_ROWS)
    bounded = budget is not None and budget.bounded
    if budget is not None and bounded and len(train) > PROBE_TRAIN_ROWS and budget.left() <= 0:
        train = _thin(train, PROBE_TRAIN_ROWS)  # out of time: the floor, unprobed
    elif budget is not None and bounded and len(train) > PROBE_TRAIN_ROWS:
        # the standardisation, the tree and ridge's Gram matrix grow with the train rows
        t = budget.clock()
        _fit_on(rows, _thin(train, PROBE_TRAIN_ROWS))
        rate = (budget.clock() - t) / PROBE_TRAIN_ROWS
        train = _thin(train, budget.rows_for(budget.left() / 2, rate, len(train), PROBE_TRAIN_ROWS))
    feats, x_tr, r_tr, tree = _fit_on(rows, train)
    val = val_all
    if budget is not None and bounded and len(val_all) > PROBE_ROWS:
        # kNN's choice of k dominates (55 neighbours a val row): time it on a few, then size
        probe = _thin(val_all, PROBE_ROWS)
        t = budget.clock()
        tree.query(feats(rows.field_mT[probe], rows.ok[probe]), k=max(KNN_K))
        rate = (budget.clock() - t) / len(probe)
        val = _thin(val_all, budget.rows_for(budget.left(), rate, len(val_all), PROBE_ROWS))
    x_va = feats(rows.field_mT[val], rows.ok[val]) if len(val) else x_tr[:0]
    r_va = rows.rotation[val].astype(np.float64)
    out = [_mean_baseline(r_tr, r_va), _ridge_baseline(x_tr, r_tr, x_va, r_va)]
    out.append(_knn_baseline(x_tr, r_tr, x_va, r_va, tree))
    for b in out:
        b.val_rows, b.val_rows_available = len(val), len(val_all)
        b.train_rows, b.train_rows_available = len(train), len(train_all)
    return feats, out


def _fit_on(rows: Rows, train: np.ndarray) -> tuple[Features, np.ndarray, np.ndarray, cKDTree]:
    """The standardisation, the features and orientations of ``train`` and kNN's tree."""
    feats = Features.from_rows(rows, train)
    x_tr = feats(rows.field_mT[train], rows.ok[train])
    return feats, x_tr, rows.rotation[train].astype(np.float64), cKDTree(x_tr)


def _mean_baseline(r_tr: np.ndarray, r_va: np.ndarray) -> Baseline:
    mean = project_to_rotation(r_tr.mean(axis=0)[None])[0]
    val = _rmse_deg(np.broadcast_to(mean, r_va.shape), r_va) if len(r_va) else float("nan")
    return Baseline("train-mean", {}, val, lambda x: np.broadcast_to(mean, (len(x), 3, 3)).copy())


def _ridge_baseline(
    x_tr: np.ndarray, r_tr: np.ndarray, x_va: np.ndarray, r_va: np.ndarray
) -> Baseline:
    a = np.concatenate([x_tr, np.ones((len(x_tr), 1))], axis=1)
    y = r_tr.reshape(len(r_tr), 9)
    gram, rhs = a.T @ a, a.T @ y
    pen = np.eye(a.shape[1])
    pen[-1, -1] = 0.0  # the intercept is not penalised
    best: tuple[float, float, np.ndarray] | None = None
    for alpha in RIDGE_ALPHA:
        w = np.linalg.solve(gram + alpha * len(a) * pen, rhs)
        if len(x_va) == 0:
            best = best or (float("nan"), alpha, w)
            continue
        pred = project_to_rotation((np.c_[x_va, np.ones(len(x_va))] @ w).reshape(-1, 3, 3))
        err = _rmse_deg(pred, r_va)
        if best is None or err < best[0]:
            best = (err, alpha, w)
    assert best is not None
    err, alpha, w = best

    def predict(x: np.ndarray) -> np.ndarray:
        return project_to_rotation((np.c_[x, np.ones(len(x))] @ w).reshape(-1, 3, 3))

    return Baseline("ridge", {"alpha_per_row": alpha}, err, predict)


def _knn_mean(r_tr: np.ndarray, nearest: np.ndarray) -> np.ndarray:
    return project_to_rotation(r_tr[nearest].mean(axis=1))


def _knn_baseline(
    x_tr: np.ndarray, r_tr: np.ndarray, x_va: np.ndarray, r_va: np.ndarray, tree: cKDTree
) -> Baseline:
    ks = [k for k in KNN_K if k <= len(x_tr)] or [1]
    best_k, best_err = ks[0], float("nan")
    if len(x_va):
        _, nearest = tree.query(x_va, k=max(ks))
        nearest = nearest.reshape(len(x_va), -1)
        for k in ks:
            err = _rmse_deg(_knn_mean(r_tr, nearest[:, :k]), r_va)
            if not err >= best_err:  # first, or better
                best_k, best_err = k, err

    def predict(x: np.ndarray) -> np.ndarray:
        _, nn = tree.query(x, k=best_k)
        return _knn_mean(r_tr, np.asarray(nn).reshape(len(x), -1))

    return Baseline("knn", {"k": best_k}, best_err, predict)


def label(b: dict[str, Any] | Baseline) -> str:
    """``kNN (k=5)``, ``ridge``, ``train mean``: how a baseline is named on a table."""
    name = b.name if isinstance(b, Baseline) else b["name"]
    setting = b.setting if isinstance(b, Baseline) else b.get("setting", {})
    text = NAMES.get(name, name)
    return f"{text} (k={setting['k']})" if name == "knn" and "k" in setting else text
