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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.calibrate.dataset import Dataset, load_dataset
from joint_calib.calibrate.dataset_info import dataset_frame
from joint_calib.errors import DatasetError, Interrupted, UserError

from . import model_dir as md
from . import registry
from .baselines import Baseline, fit_baselines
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
from .schedule import LOAD_SHARE, VAL_PASS_SHARE, Budget, spread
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

BYTES_PER_ROW = 1200
"""What training holds per loaded dataset row, all copies together (frames, rows, tensors, windows,
whole-split scoring): the slope of ``train --model lstm``'s peak RSS against the rows loaded.
Measured (GNU time): 234,000 rows 960 MB, 10^6 rows 1,790 MB with ``--epochs 1`` (every val and
test row scored), 1,136 B a row; under ``--max-minutes`` (scoring on subsamples) 234,000 rows
903 MB, 10^6 1,236 MB, 1.81 × 10^6 1,451 MB, ~450 B a row."""
BASE_MB = 800
"""Train's peak RSS before any row: the interpreter, torch, the model and the baselines' fixed
share (the intercept of the same measurements: 707 MB scoring everything, ~800 MB under a
budget)."""
DEFAULT_MEMORY_MB = 4096
"""The default ceiling, or half the machine's memory where that is less: a lab laptop's share."""
MEMORY_ENV = "JOINT_CALIB_TRAIN_MEMORY_MB"
MIN_ROWS = 10_000


@dataclass(frozen=True)
class MemoryBudget:
    """The peak memory train aims to stay under and where that figure came from."""

    megabytes: float
    source: str

    @property
    def rows(self) -> int:
        """Dataset rows that fit: the budget less :data:`BASE_MB`, over :data:`BYTES_PER_ROW`."""
        return max(MIN_ROWS, int((self.megabytes - BASE_MB) * (1 << 20) // BYTES_PER_ROW))


def memory_budget() -> MemoryBudget:
    """``$JOINT_CALIB_TRAIN_MEMORY_MB``, else :data:`DEFAULT_MEMORY_MB` or half the machine's
    memory, whichever is less."""
    raw = os.environ.get(MEMORY_ENV, "").strip()
    if raw:
        try:
            mb = float(raw)
        except ValueError:
            mb = math.nan
        if not (math.isfinite(mb) and mb > 0):
            raise UserError(f"${MEMORY_ENV}={raw[:40]!r}: expected a number of megabytes above 0")
        return MemoryBudget(mb, f"${MEMORY_ENV}")
    try:
        half = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 / (1 << 20)
    except (ValueError, OSError, AttributeError):
        half = math.inf
    return MemoryBudget(
        min(half, DEFAULT_MEMORY_MB),
        f"the default, min(half the RAM, {DEFAULT_MEMORY_MB} MB); set ${MEMORY_ENV} to change it",
    )


def memory_budget_rows() -> int:
    """Rows train may load (:func:`memory_budget`)."""
    return memory_budget().rows


def score_split(
    model: Any, rows: Rows, split: str, euler: str, *, limit: int | None = None
) -> dict[str, Any]:
    """Accuracy of ``model`` on the scored rows of one split (the numbers metrics.json holds); on
    about ``limit`` of them (evenly spread pieces, see :func:`spread_pieces`) where it has more,
    marked ``subsampled`` with ``rows_available``."""
    return _score(model, rows, split, euler, limit)[0]


def _score(
    model: Any, rows: Rows, split: str, euler: str, limit: int | None
) -> tuple[dict[str, Any], np.ndarray]:
    """:func:`score_split`'s figures and the rows they are on (positions in the split's rows)."""
    sub = rows.take(np.flatnonzero(rows.split == split))
    idx = eval_rows(sub, split, model.window)
    if len(idx) == 0:
        return {"frames": 0}, idx
    if limit is None or len(idx) <= limit:
        pred = predict_rows(model, sub, sub.segment, rows_wanted=idx)
        acc = accuracy(pred.rotation[idx], sub.rotation[idx].astype(np.float64), sub.q[idx], euler)
        return acc, idx
    index, runs, wanted = spread_pieces(*val_pieces(sub, model.window), limit)
    pred = predict_rows(model, sub.take(index), runs, rows_wanted=wanted)
    truth = index[wanted]
    acc = accuracy(
        pred.rotation[wanted], sub.rotation[truth].astype(np.float64), sub.q[truth], euler
    )
    return acc | {"rows_available": int(len(idx)), "subsampled": True}, truth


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


def spread_pieces(
    index: np.ndarray, runs: np.ndarray, wanted: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`val_pieces`'s ``(index, runs, wanted)`` cut to evenly spread whole pieces holding
    about ``limit`` scored rows (each piece keeps its burn-in); unchanged where they hold fewer."""
    if len(wanted) <= limit:
        return index, runs, wanted
    n_runs = int(runs[-1]) + 1
    have = np.flatnonzero(np.bincount(runs[wanted], minlength=n_runs))
    k = max(1, round(len(have) * limit / len(wanted)))
    keep = np.zeros(n_runs, dtype=bool)
    keep[have[spread(len(have), k)]] = True
    mask = keep[runs]
    position = np.cumsum(mask) - 1
    return index[mask], runs[mask], position[wanted[mask[wanted]]]


PROBE_ROWS = 1024
"""Under a time budget, scored rows timed before a task is sized to the time it has."""
SPEED_MARGIN = 1.5
"""A task sized from a timed probe is given this much more time per row than the probe took
(a final score computes the uncertainty too; the machine may be shared)."""


class _ValScorer:
    """``model → (val geodesic RMSE °, median °)`` on the val pieces (cut once per window); under
    a budget on as many evenly spread pieces as :data:`~.schedule.VAL_PASS_SHARE` of the fit's
    time scores. It keeps the seconds a scored row took (the final scores are sized from it)."""

    def __init__(self, rows: Rows, euler: str, budget: Budget):
        self.sub = rows.take(np.flatnonzero(rows.split == "val"))
        self.euler = euler
        self.budget = budget
        self.cache: dict[int, tuple[Rows, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.seconds_per_row = math.nan
        self.rows_scored = self.rows_available = 0

    def _pieces(self, model: Any, window: int) -> tuple[Rows, np.ndarray, np.ndarray, np.ndarray]:
        index, runs, wanted = val_pieces(self.sub, window)
        self.rows_available = len(wanted)
        budget = self.budget
        if budget.bounded and len(wanted) > PROBE_ROWS:
            probe = spread_pieces(index, runs, wanted, PROBE_ROWS)
            t = budget.clock()
            predict_rows(model, self.sub.take(probe[0]), probe[1], rows_wanted=probe[2],
                         with_std=False)  # fmt: skip
            rate = (budget.clock() - t) / max(len(probe[2]), 1)
            seconds = VAL_PASS_SHARE * (budget.fit_end() - budget.start)
            limit = budget.rows_for(seconds, rate, len(wanted), PROBE_ROWS)
            index, runs, wanted = spread_pieces(index, runs, wanted, limit)
        self.rows_scored = len(wanted)
        return self.sub.take(index), runs, wanted, index[wanted]

    def __call__(self, model: Any) -> tuple[float, float]:
        window = int(model.window)
        if window not in self.cache:
            self.cache[window] = self._pieces(model, window)
        pieces, runs, wanted, truth = self.cache[window]
        if len(wanted) == 0:
            return math.nan, math.nan
        t = self.budget.clock()
        pred = predict_rows(model, pieces, runs, rows_wanted=wanted, with_std=False)
        self.seconds_per_row = (self.budget.clock() - t) / len(wanted)
        sub = self.sub
        acc = accuracy(
            pred.rotation[wanted], sub.rotation[truth].astype(np.float64), sub.q[truth], self.euler
        )
        return acc["geodesic_deg"]["rmse"], acc["geodesic_deg"]["median"]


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
    budget: Budget,
    scorer: _ValScorer,
) -> Fitted:
    t0 = time.monotonic()
    fit_end = budget.fit_end()
    fit_st = st
    if budget.bounded:
        # the fit's schedule (cosine, early-stop wait, validation gaps) spans the fit's own time:
        # the budget from the command's start, less what loading took and the finish's share
        fit_st = replace(st, max_minutes=max(fit_end - t0, 1e-3) / 60)
    with TrainProgress(
        f"train {family.name}",
        epochs=st.epochs if st.epochs is not None and st.epochs < UNBOUNDED_EPOCHS else 0,
        max_seconds=budget.end - t0 if budget.bounded else None,
        enabled=progress,
    ) as bar:
        ctx = FitContext(
            rows=rows,
            norm=norm,
            sensor_count=ds.sensor_count,
            euler=ds.euler,
            arch=arch,
            settings=fit_st,
            deadline=fit_end,
            dataset_path=ds.path,
            score_val=scorer,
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


def _finish(
    model: Any,
    ds: Dataset,
    rows: Rows,
    budget: Budget,
    scorer: _ValScorer,
    baselines: tuple[Any, list[Baseline]] | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """Val and test figures, the baselines and the bound, in what the budget has left: each on
    as many evenly spread rows as its share allows (all without a budget), the test figures of
    the model and the references on the same rows; ``baselines``: the references the fit
    already fitted on these rows. Returns the metrics and what was cut."""
    from .physics_family import bound_layout

    geometry = bound_layout(model)
    euler = ds.euler
    if not budget.bounded:
        val = score_split(model, rows, "val", euler)
        test = score_split(model, rows, "test", euler)
        refs = references(ds, rows, "test", geometry, fitted_baselines=baselines)
        return {"val": val, "test": test, "references": refs}, []
    clock = budget.clock
    rate = scorer.seconds_per_row * SPEED_MARGIN
    if not math.isfinite(rate):  # no val pass timed (a fit that scores no val): time one now
        t = clock()
        score_split(model, rows, "val", euler, limit=PROBE_ROWS)
        rate = (clock() - t) / PROBE_ROWS * SPEED_MARGIN
    n_val = len(eval_rows(rows.take(np.flatnonzero(rows.split == "val")), "val", model.window))
    val = score_split(
        model,
        rows,
        "val",
        euler,
        limit=budget.rows_for(0.2 * budget.left(), rate, n_val, PROBE_ROWS),
    )
    now = clock()
    fitted = baselines or fit_baselines(rows, Budget(now, now + 0.3 * budget.left(), clock))
    # the references' time per test row, from a probe on the rows the model would score first
    test_sub = rows.take(np.flatnonzero(rows.split == "test"))
    n_test = len(eval_rows(test_sub, "test", model.window))
    ref_rate = 0.0
    if n_test > PROBE_ROWS and budget.left() > 0:  # out of time: the floor, unprobed
        probe = _score(model, rows, "test", euler, PROBE_ROWS)[1]
        t = clock()
        references(ds, rows, "test", geometry, scored=probe, fitted_baselines=fitted)
        ref_rate = (clock() - t) / max(len(probe), 1) * SPEED_MARGIN
    # what is left, less a margin for writing the model directory
    limit = budget.rows_for(0.85 * budget.left(), rate + ref_rate, n_test, PROBE_ROWS)
    test, truth = _score(model, rows, "test", euler, limit)
    refs = references(
        ds, rows, "test", geometry, scored=truth if test.get("subsampled") else None,
        fitted_baselines=fitted,
    )  # fmt: skip
    notes = _subsample_notes(val, test, fitted[1], scorer)
    return {"val": val, "test": test, "references": refs}, notes


def _subsample_notes(
    val: dict[str, Any], test: dict[str, Any], baselines: list[Baseline], scorer: _ValScorer
) -> list[str]:
    """One line naming every figure computed on part of its rows under the budget."""
    cut = []
    if scorer.rows_scored < scorer.rows_available:
        cut.append(f"model selection on {scorer.rows_scored} of {scorer.rows_available} val rows")
    for name, acc in (("val", val), ("test (model, baselines and bound)", test)):
        if acc.get("subsampled"):
            cut.append(f"{name} scored on {acc['frames']} of {acc['rows_available']} rows")
    if baselines and baselines[0].train_rows < baselines[0].train_rows_available:
        b = baselines[0]
        cut.append(f"baselines fitted on {b.train_rows} of {b.train_rows_available} train rows")
    if baselines and baselines[0].val_rows < baselines[0].val_rows_available:
        b = baselines[0]
        cut.append(f"baseline settings chosen on {b.val_rows} of {b.val_rows_available} val rows")
    if not cut:
        return []
    return [
        "--max-minutes left time for evenly spread subsamples only: "
        + "; ".join(cut)
        + " (a longer budget scores more)"
    ]


def train_model(
    ds: Dataset,
    out_dir: str | Path,
    settings: TrainSettings,
    *,
    progress: bool = True,
    force: bool = False,
    keep_partial: bool = False,
    started: float | None = None,
    budget: Budget | None = None,
) -> TrainResult:
    """Train one model on ``ds`` into ``out_dir``; returns the selected model and its metrics.
    ``started`` (``time.monotonic()``): where the ``--max-minutes`` budget began (default: now);
    ``budget``: the budget itself (its clock too), instead.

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
    budget = budget or Budget.of(st.max_minutes, started)
    try:
        return _train_into(
            ds, out_dir, family, st, arch, force, existed and not keep_partial, progress, budget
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
    budget: Budget,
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
        scorer = _ValScorer(rows, ds.euler, budget)
        fitted = _fit(family, ds, rows, norm, arch, st, progress, budget, scorer)
        if keep_old and fitted.stop_reason == INTERRUPTED:
            raise _KeepOld(fitted.epochs or len(fitted.curve))
        model = fitted.model
        arch = fitted.arch_searched or arch  # --search may change it
        train_s = fitted.config.train_seconds
        scores, notes = _finish(model, ds, rows, budget, scorer, fitted.baselines)
        metrics: dict[str, Any] = {
            "model": family.name,
            "stop_reason": fitted.stop_reason,
            "best_epoch": fitted.best_epoch,
            "epochs_run": fitted.epochs or len(fitted.curve),
            "steps": fitted.steps,
            "train_seconds": train_s,
            "dataset_fingerprint": ds.fingerprint,
            "val": scores["val"],
            "test": scores["test"],
        }
        # where the model stands: baselines and the bound on the test rows it was scored on
        metrics["references"] = scores["references"]
        if scorer.rows_scored < scorer.rows_available:
            metrics["val_selection_rows"] = {
                "scored": scorer.rows_scored,
                "available": scorer.rows_available,
            }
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
    return TrainResult(model, config, fitted.curve, metrics, fitted.stop_reason, notes)


def train_dataset(
    dataset: str | Path,
    out_dir: str | Path,
    settings: TrainSettings,
    *,
    progress: bool = True,
    force: bool = False,
    keep_partial: bool = False,
    started: float | None = None,
) -> TrainResult:
    """``train``'s work: the settings and the output checked before the dataset is read, then
    :func:`train_model` on it. Under ``--max-minutes`` the budget starts at ``started`` (default:
    here): no more rows are read than the memory budget holds, nor after
    :data:`~.schedule.LOAD_SHARE` of the time."""
    started = time.monotonic() if started is None else started
    settings.check()
    md.check_output(out_dir, force=force)
    mem = memory_budget()
    budget = Budget.of(settings.max_minutes, started)
    until = started + LOAD_SHARE * (budget.end - started) if budget.bounded else None
    try:
        ds = load_dataset(dataset, max_rows=memory_budget_rows(), until=until)
    except KeyboardInterrupt:
        raise Interrupted("stopped while reading the dataset; nothing was written") from None
    result = train_model(
        ds,
        out_dir,
        settings,
        progress=progress,
        force=force,
        keep_partial=keep_partial,
        budget=budget,
    )
    if ds.rows_on_disk is not None:
        why = (
            f"--max-minutes left {LOAD_SHARE:.0%} of its time for reading the dataset"
            if ds.cut_by_time
            else f"the memory budget, {mem.megabytes:.0f} MB ({mem.source}), holds about "
            f"{mem.rows} rows"
        )
        result.notes.insert(
            0,
            f"trained on {len(ds.frames)} of the dataset's {ds.rows_on_disk} rows (evenly spread "
            f"blocks): {why}",
        )
    return result
