"""Training: train split only, model selection on validation, seeded; any registered family.

:func:`train_model` prepares the rows and the train-split normalisation, hands them to the family's
``fit`` (the torch families run epochs with early stopping, see
:mod:`joint_calib.train.torch_family`), scores the selected model on val and test, and writes the
model directory whole (:func:`joint_calib.train.model_dir.writing`): a kill leaves no model, or
the old one with ``--force``. Ctrl-C ends training early and keeps the best model so far.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.calibrate.dataset import Dataset, load_dataset
from joint_calib.calibrate.dataset_info import dataset_frame
from joint_calib.errors import DatasetError, Interrupted, UserError

from . import model_dir as md
from . import registry
from .compat import rig_identity
from .data import Normalisation, Rows, position_in_run, rows_from_dataset
from .family import FitContext, Fitted, ModelFamily
from .inference import predict_rows
from .metrics import accuracy, eval_rows
from .model_config import (
    DatasetRef,
    InputContract,
    ModelConfig,
    NormalisationValues,
    TrainedJoint,
    TrainedRows,
    TrainingRecord,
)
from .progress import TrainProgress
from .references import references, standing
from .settings import UNBOUNDED_EPOCHS, TrainSettings


@dataclass
class TrainResult:
    model: Any
    config: ModelConfig
    curve: list[dict[str, Any]]
    metrics: dict[str, Any]
    stop_reason: str
    notes: list[str] = field(default_factory=list)  # what train decided for the user to know

    @property
    def interrupted(self) -> bool:
        return self.stop_reason == INTERRUPTED


INTERRUPTED = "interrupted"  # the stop reason of a run ended by Ctrl-C (train/torch_family.py)

# What training holds per dataset row, all copies together (frames, rows, tensors, windows): about
# 1 KB, as 10^7 rows peaked at 9.9 GB. With the budget it sets how many rows are loaded.
BYTES_PER_ROW = 1024
MEMORY_ENV = "JOINT_CALIB_TRAIN_MEMORY_MB"


def memory_budget_rows() -> int:
    """Rows train may load: ``$JOINT_CALIB_TRAIN_MEMORY_MB`` (default: half the machine's
    memory) over :data:`BYTES_PER_ROW`."""
    raw = os.environ.get(MEMORY_ENV, "").strip()
    if raw:
        try:
            budget = float(raw) * (1 << 20)
        except ValueError:
            raise UserError(f"${MEMORY_ENV}={raw[:40]!r}: expected a number of megabytes") from None
    else:
        try:
            budget = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2
        except (ValueError, OSError, AttributeError):
            budget = 8 << 30
    return max(10_000, int(budget // BYTES_PER_ROW))


def score_split(model: Any, rows: Rows, split: str, euler: str) -> dict[str, Any]:
    """Accuracy of ``model`` on the scored rows of one split (the numbers metrics.json holds)."""
    sub = rows.take(np.flatnonzero(rows.split == split))
    idx = eval_rows(sub, split, model.window)
    if len(idx) == 0:
        return {"frames": 0}
    pred = predict_rows(model, sub, sub.segment, rows_wanted=idx)
    return accuracy(pred.rotation[idx], sub.rotation[idx].astype(np.float64), sub.q[idx], euler)


VAL_PIECE_ROWS = 512
"""Model selection filters val in runs of this many rows, side by side (see :func:`val_pieces`)."""
VAL_BURN_IN_ROWS = 64
"""Readings each val piece (after a segment's first) is filtered from before its first scored row:
about a second at 65 Hz, so a filter has forgotten where it started. On the 30 simulated minutes'
val block (17,485 readings), six trained DVBFs scored the same on pieces as on the whole segment
to 1e-7°."""


def val_pieces(sub: Rows, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How model selection runs the split in ``sub``: ``(index, runs, wanted)``.

    A filter reads a segment one reading after the other: a DVBF scored a val block of 17,485
    readings in 2 s, 10 % of a 5-minute budget. So the segments are cut into pieces of
    :data:`VAL_PIECE_ROWS` that run side by side as separate streams (``sub.take(index)`` with
    ``runs``), each from :data:`VAL_BURN_IN_ROWS` readings before its start (a segment's first
    piece from its true start). Every scored row (``eval_rows``) is scored once, at ``wanted``
    (positions in ``index``), with the history a filter needs; the final val and test figures
    still run on whole segments.
    """
    n = len(sub.segment)
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    scored = np.zeros(n, dtype=bool)
    scored[eval_rows(sub, sub.split[0], window)] = True
    pos = position_in_run(sub.segment)
    starts = np.flatnonzero(pos % VAL_PIECE_ROWS == 0)
    stops = np.r_[starts[1:], n]
    burn = np.minimum(pos[starts], max(VAL_BURN_IN_ROWS, window - 1))
    pieces = zip(starts - burn, stops, strict=True)
    index = np.concatenate([np.arange(a, b) for a, b in pieces])
    lengths = stops - starts + burn
    runs = np.repeat(np.arange(len(starts)), lengths)
    in_burn = position_in_run(runs) < np.repeat(burn, lengths)
    wanted = np.flatnonzero(~in_burn & scored[index])
    return index, runs, wanted


def _val_scorer(rows: Rows, euler: str) -> Any:
    """``model → (val geodesic RMSE °, median °)`` on the val pieces (cut once per window)."""
    sub = rows.take(np.flatnonzero(rows.split == "val"))
    cache: dict[int, tuple[Rows, np.ndarray, np.ndarray, np.ndarray]] = {}

    def score(model: Any) -> tuple[float, float]:
        window = int(model.window)
        if window not in cache:
            index, runs, wanted = val_pieces(sub, window)
            cache[window] = (sub.take(index), runs, wanted, index[wanted])
        pieces, runs, wanted, truth = cache[window]
        if len(wanted) == 0:
            return math.nan, math.nan
        pred = predict_rows(model, pieces, runs, rows_wanted=wanted, with_std=False)
        acc = accuracy(
            pred.rotation[wanted], sub.rotation[truth].astype(np.float64), sub.q[truth], euler
        )
        return acc["geodesic_deg"]["rmse"], acc["geodesic_deg"]["median"]

    return score


def _joint_info(ds: Dataset) -> TrainedJoint:
    joint = ds.info.joint
    if joint is not None:
        return TrainedJoint(name=joint.name, id=joint.id, euler=ds.euler)
    return TrainedJoint(euler=ds.euler)


def _arch(family: ModelFamily, st: TrainSettings) -> dict[str, Any]:
    try:
        return family.arch(st.arch)
    except ValueError as exc:
        raise UserError(f"--model {family.name}: {exc}") from None


def _trained_rows(rows: Rows) -> tuple[TrainedRows, dict[str, np.ndarray]]:
    """The train and val rows' fingerprints for config.json, and their sketches."""
    train, train_sketch = md.split_fingerprint(rows, "train")
    val, val_sketch = md.split_fingerprint(rows, "val")
    return TrainedRows(train=train, val=val), {"train": train_sketch, "val": val_sketch}


def _record(
    ds: Dataset,
    norm: Normalisation,
    family: ModelFamily,
    st: TrainSettings,
    trained_rows: TrainedRows,
    fitted: Fitted,
) -> TrainingRecord:
    """config.json's description of the inputs, what the model trained on and how it ended."""
    return TrainingRecord(
        **dict(fitted.config),
        sensor_count=ds.sensor_count,
        normalisation=NormalisationValues.model_validate(norm.to_dict()),
        euler=ds.euler,
        joint=_joint_info(ds),
        rig=rig_identity(
            ds.info.rig,
            ds.info.joint.to_json_dict() if ds.info.joint is not None else None,
            ds.euler,
        ),
        needs_targets=family.needs_targets,
        has_uncertainty=family.has_uncertainty,
        inputs=InputContract(
            field="mT per sensor axis, NaN = missing",
            ok="mag_s{k}_ok & finite",
            control="target_q0..2" if family.needs_targets else "none",
        ),
        output="rotation (6D families: first two columns of R, [R00,R10,R20,R01,R11,R21]; "
        "Gram-Schmidt to SO(3))",
        dataset=DatasetRef(
            path=str(ds.path),
            fingerprint=ds.fingerprint,
            rows=ds.info.row_counts.model_dump(exclude_unset=True) if ds.info.row_counts else None,
            ground_truth_frame=dataset_frame(ds.info),
            sensor_figures=ds.sensor_figures().to_dict(),
        ),
        trained_rows=trained_rows,
        training=st,
        best_epoch=fitted.best_epoch,
        best_val_geodesic_rmse_deg=fitted.best_val_rmse_deg,
        stop_reason=fitted.stop_reason,
        interrupted=fitted.stop_reason == INTERRUPTED,
    )


def _fit(
    family: ModelFamily,
    ds: Dataset,
    rows: Rows,
    norm: Normalisation,
    arch: dict[str, Any],
    st: TrainSettings,
    progress: bool,
    started: float | None = None,
) -> Fitted:
    t0 = time.monotonic()
    budget = st.max_minutes * 60 if st.max_minutes else None
    # --max-minutes counts from the command's start (``started``): reading the dataset and
    # preparing the rows spend the same budget as the epochs
    begin = t0 if started is None else min(started, t0)
    with TrainProgress(
        f"train {family.name}",
        epochs=st.epochs if st.epochs is not None and st.epochs < UNBOUNDED_EPOCHS else 0,
        max_seconds=budget,
        enabled=progress,
    ) as bar:
        ctx = FitContext(
            rows=rows,
            norm=norm,
            sensor_count=ds.sensor_count,
            euler=ds.euler,
            arch=arch,
            settings=st,
            deadline=begin + budget if budget else math.inf,
            dataset_path=ds.path,
            score_val=_val_scorer(rows, ds.euler),
            dataset=ds,
            progress=bar,
            t0=t0,
        )
        if st.search:
            from .search import fit_with_search

            fitted = fit_with_search(family, ctx)
        else:
            fitted = family.fit(ctx)
    if fitted.config.train_seconds is None:
        fitted.config.train_seconds = time.monotonic() - t0
    return fitted


def train_model(
    ds: Dataset,
    out_dir: str | Path,
    settings: TrainSettings,
    *,
    progress: bool = True,
    force: bool = False,
    keep_partial: bool = False,
    started: float | None = None,
) -> TrainResult:
    """Train one model on ``ds`` into ``out_dir``; returns the selected model and its metrics.
    ``started`` (``time.monotonic()``): where the ``--max-minutes`` budget began (default: now).

    Ctrl-C never passes for a finished run: a model interrupted before its first epoch, or one that
    would replace an existing model (``force``) without ``keep_partial``, is not written (the old
    model stays) and :class:`Interrupted` says so; otherwise the best epoch so far is written,
    marked ``interrupted`` in its config, and the result says so (``TrainResult.interrupted``)."""
    settings.check()
    family = registry.get(settings.model, error=UserError, where="--model")
    st = settings.resolved(family)
    arch = _arch(family, st)
    existed = md.is_model_dir(Path(out_dir))
    kept = f"the model at {out_dir} is untouched" if existed else "nothing was written"
    try:
        return _train_into(
            ds, out_dir, family, st, arch, force, existed and not keep_partial, progress, started
        )
    except KeyboardInterrupt:
        raise Interrupted(f"training stopped before a model was ready; {kept}") from None
    except _KeepOld as stop:
        raise Interrupted(
            f"training stopped at epoch {stop.epochs}; {kept}, the partial model discarded "
            "(pass --keep-partial to keep the best epoch so far instead)"
        ) from None


class _KeepOld(Exception):
    def __init__(self, epochs: int):
        self.epochs = epochs


def _train_into(
    ds: Dataset,
    out_dir: str | Path,
    family: ModelFamily,
    st: TrainSettings,
    arch: dict[str, Any],
    force: bool,
    keep_old: bool,
    progress: bool,
    started: float | None,
) -> TrainResult:
    with md.writing(out_dir, force=force) as tmp:
        rows = rows_from_dataset(ds)
        norm = Normalisation.from_dataset(ds)
        if len(eval_rows(rows, "val", family.window(arch))) == 0:
            raise DatasetError(
                "the val split holds no rows with valid ground truth; re-split the dataset",
                path=ds.path,
            )
        trained_rows, sketches = _trained_rows(rows)
        fitted = _fit(family, ds, rows, norm, arch, st, progress, started)
        if keep_old and fitted.stop_reason == INTERRUPTED:
            raise _KeepOld(fitted.epochs or len(fitted.curve))
        model = fitted.model
        arch = fitted.arch_searched or arch  # --search may change it
        train_s = fitted.config.train_seconds
        metrics: dict[str, Any] = {
            "model": family.name,
            "stop_reason": fitted.stop_reason,
            "best_epoch": fitted.best_epoch,
            "epochs_run": fitted.epochs or len(fitted.curve),
            "steps": fitted.steps,
            "train_seconds": train_s,
            "dataset_fingerprint": ds.fingerprint,
            "val": score_split(model, rows, "val", ds.euler),
            "test": score_split(model, rows, "test", ds.euler),
        }
        # where the model stands: baselines and the bound on the test rows it was scored on
        from .physics_family import bound_layout

        metrics["references"] = references(ds, rows, "test", bound_layout(model))
        if fitted.report is not None:
            metrics["fit_report"] = fitted.report
        metrics["standing"] = standing(metrics["test"], metrics["references"])
        config = md.save_model(
            tmp,
            family,
            model,
            _record(ds, norm, family, st, trained_rows, fitted),
            arch=arch,
            curve=fitted.curve,
            metrics=metrics,
            sketches=sketches,
        )
    return TrainResult(model, config, fitted.curve, metrics, fitted.stop_reason)


def train_dataset(
    dataset: str | Path,
    out_dir: str | Path,
    settings: TrainSettings,
    *,
    progress: bool = True,
    force: bool = False,
    keep_partial: bool = False,
) -> TrainResult:
    """``train``'s work: the settings and the output checked before the dataset is read, then
    :func:`train_model` on it."""
    started = time.monotonic()
    settings.check()
    md.check_output(out_dir, force=force)
    try:
        ds = load_dataset(dataset, max_rows=memory_budget_rows())
    except KeyboardInterrupt:
        raise Interrupted("stopped while reading the dataset; nothing was written") from None
    result = train_model(
        ds,
        out_dir,
        settings,
        progress=progress,
        force=force,
        keep_partial=keep_partial,
        started=started,
    )
    if ds.rows_on_disk is not None:
        result.notes.append(
            f"trained on {len(ds.frames)} of the dataset's {ds.rows_on_disk} rows (evenly spread "
            f"blocks): the memory budget, ${MEMORY_ENV}, holds no more"
        )
    return result
