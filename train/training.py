"""Training: train split only, model selection on validation, seeded; any registered family.

:func:`train_model` prepares the rows and the train-split normalisation, hands them to the family's
``fit`` (the torch families run epochs with early stopping, see
:mod:`joint_calib.train.torch_family`), scores the selected model on val and test, and writes the
model directory whole (:func:`joint_calib.train.model_dir.writing`): a kill leaves no model, or
the old one with ``--force``. Ctrl-C ends training early and keeps the best model so far.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.calibrate.dataset import Dataset
from joint_calib.errors import DatasetError, UserError

from . import model_dir as md
from . import registry
from .compat import rig_identity
from .data import Normalisation, Rows, position_in_run, rows_from_dataset
from .family import FitContext, Fitted, ModelFamily
from .inference import predict_rows
from .metrics import accuracy, eval_rows
from .progress import TrainProgress
from .schedule import DEFAULT_CLIP_RATIO, DEFAULT_KL_WEIGHT, DEFAULT_WEIGHT_DECAY

DEFAULT_THREADS = 1
"""Torch intra-op threads for training. One, since it is the safe choice, measured on a 2-core
machine: shared with other jobs (load average ~4), an LSTM step of 256 windows took 98–102 ms on
1 thread and 376–429 ms on 2 (threads wait for each other when a core is taken away). On the same
kind of machine left idle, 2 threads are faster: an LSTM step 27 ms instead of 38, an MLP step of
1024 readings 14 instead of 19. ``--threads 2`` is for such a dedicated box."""


DEFAULT_EPOCHS = 300
UNBOUNDED_EPOCHS = 10**9


@dataclass
class TrainSettings:
    """Everything that decides a training run (recorded in config.json)."""

    model: str = registry.DEFAULT
    epochs: int | None = None  # None: 300, or no bound with a time budget (see resolved)
    max_minutes: float | None = None
    seed: int = 0
    device: str = "cpu"
    batch_size: int | None = None
    lr: float | None = None
    patience: int = 15
    lr_patience: int = 4
    lr_final: float = 0.02  # with --max-minutes: cosine decay over the time budget to lr × this
    flag_dropout: float = 0.05
    # Probability per sensor and reading of an injected, unflagged jump (a random direction,
    # 0.5–1.5 × spike_mT) in the training inputs, labels untouched: teaches robustness to spikes.
    # 0 = the paper's training (off by default).
    augment_spikes: float = 0.0
    spike_mT: float = 20.0
    grad_clip: float = 5.0
    # each step's gradient norm is also clipped to this many times the running average of the
    # norms before it (joint_calib.train.schedule.DEFAULT_CLIP_RATIO); 0 = the fixed clip alone
    grad_clip_ratio: float = DEFAULT_CLIP_RATIO
    steps_per_epoch: int | None = None
    # DVBF: rows per training sequence (~0.25 s at 65 Hz; 64 rows cost 25 % more per row, and
    # gained nothing: the filter is scored on whole episodes either way)
    chunk: int = 16
    alpha: float = 1e-3  # DVBF: weight of Σ‖μ_i‖²
    kl_anneal_steps: int = 3000  # DVBF: steps for the KL weight to rise by 1 from 0.01
    kl_weight: float = DEFAULT_KL_WEIGHT  # DVBF: where the KL weight stops (1 = the ELBO)
    threads: int | None = None
    arch: dict[str, Any] = field(default_factory=dict)
    # joint_calib.train.schedule: AdamW's decoupled weight decay; uniform input noise in units of
    # the learned quantisation step; --search trials (0 = train once with these settings); the
    # horizon in epochs of the weights' exponential moving average that is validated and kept
    # (torch families; 0 = the raw weights)
    weight_decay: float = DEFAULT_WEIGHT_DECAY
    input_noise: float = 1.0
    search: int = 0
    average_epochs: float | None = None  # None: the family's default_average_epochs

    def check(self) -> None:
        """Refuse settings that would crash torch or silently mean something else (a 0 that falls
        back to a default, a negative time budget that ends training before its first step)."""
        registry.get(self.model, error=UserError, where="--model")
        positive = {
            "--epochs": self.epochs,
            "--batch-size": self.batch_size,
            "--lr": self.lr,
            "--patience": self.patience,
            "--steps-per-epoch": self.steps_per_epoch,
            "--threads": self.threads,
            "--max-minutes": self.max_minutes,
            "--window": self.arch.get("window"),
        }
        for name, value in positive.items():
            if value is not None and not value > 0:
                raise UserError(f"{name} {value}: expected a value above 0")
        # the family's own bound, named as the option (the arch check would say --model)
        dropout = self.arch.get("dropout")
        bound = registry.get(self.model).arch_bounds.get("dropout")
        if dropout is not None and bound is not None and not bound.lo <= dropout <= bound.hi:
            raise UserError(
                f"--dropout {dropout}: expected {bound.lo:g} to {bound.hi:g} (0 = none)"
            )
        if self.max_minutes is not None and not math.isfinite(self.max_minutes):
            raise UserError(f"--max-minutes {self.max_minutes}: expected a finite number")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: expected a non-negative integer")
        for name, value in (
            ("--weight-decay", self.weight_decay),
            ("--input-noise", self.input_noise),
            ("--average-epochs", self.average_epochs),
            ("--clip-ratio", self.grad_clip_ratio),
        ):
            if value is not None and not (value >= 0 and math.isfinite(value)):
                raise UserError(f"{name} {value}: expected a number >= 0")
        if not 0 < self.kl_weight <= 1:
            raise UserError(
                f"--kl-weight {self.kl_weight}: expected a weight above 0 and at most 1 (the ELBO)"
            )
        if self.search < 0:
            raise UserError(f"--search {self.search}: expected 0 (no search) or more trials")
        if self.search and not self.max_minutes:
            raise UserError(
                f"--search {self.search}: give --max-minutes, the time the trials share"
            )
        if not 0 <= self.augment_spikes <= 1:
            raise UserError(
                f"--augment-spikes {self.augment_spikes}: expected a probability between 0 and 1"
            )

    def resolved(self, family: ModelFamily | None = None) -> TrainSettings:
        """Family defaults filled in (batch size, learning rate, weight averaging) and the thread
        count."""
        family = family or registry.get(self.model)
        out = copy.deepcopy(self)
        out.batch_size = out.batch_size or getattr(family, "default_batch", None)
        out.lr = out.lr or getattr(family, "default_lr", None)
        if out.average_epochs is None:
            out.average_epochs = float(getattr(family, "default_average_epochs", 0.0))
        out.threads = out.threads or DEFAULT_THREADS
        if out.epochs is None:  # a budget ends training; an epoch cap would end small data early
            out.epochs = UNBOUNDED_EPOCHS if out.max_minutes else DEFAULT_EPOCHS
        return out


@dataclass
class TrainResult:
    model: Any
    config: dict[str, Any]
    curve: list[dict[str, Any]]
    metrics: dict[str, Any]
    stop_reason: str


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


def _joint_info(ds: Dataset) -> dict[str, Any]:
    joint = ds.info.joint
    if joint is not None:
        return {"name": joint.name, "id": joint.id, "euler": ds.euler}
    return {"name": None, "id": None, "euler": ds.euler}


def _arch(family: ModelFamily, st: TrainSettings) -> dict[str, Any]:
    try:
        return family.arch(st.arch)
    except ValueError as exc:
        raise UserError(f"--model {family.name}: {exc}") from None


def _base_config(
    ds: Dataset, rows: Rows, norm: Normalisation, family: ModelFamily, st: TrainSettings
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """config.json's description of the inputs and what the model trains on (+ row sketches)."""
    trained_rows, sketches = {}, {}
    for split in ("train", "val"):
        trained_rows[split], sketches[split] = md.split_fingerprint(rows, split)
    config = {
        "sensor_count": ds.sensor_count,
        "normalisation": norm.to_dict(),
        "euler": ds.euler,
        "joint": _joint_info(ds),
        "rig": rig_identity(
            ds.info.rig,
            ds.info.joint.to_json_dict() if ds.info.joint is not None else None,
            ds.euler,
        ),
        "needs_targets": family.needs_targets,
        "has_uncertainty": family.has_uncertainty,
        "inputs": {
            "field": "mT per sensor axis, NaN = missing",
            "ok": "mag_s{k}_ok & finite",
            "control": "target_q0..2" if family.needs_targets else "none",
        },
        "output": "rotation (6D families: first two columns of R, [R00,R10,R20,R01,R11,R21]; "
        "Gram-Schmidt to SO(3))",
        "dataset": {
            "path": str(ds.path),
            "fingerprint": ds.fingerprint,
            "rows": ds.info.row_counts.to_json_dict() if ds.info.row_counts else None,
        },
        "trained_rows": trained_rows,
        "training": asdict(st),
    }
    return config, sketches


def _fit(
    family: ModelFamily,
    ds: Dataset,
    rows: Rows,
    norm: Normalisation,
    arch: dict[str, Any],
    st: TrainSettings,
    progress: bool,
) -> Fitted:
    t0 = time.monotonic()
    budget = st.max_minutes * 60 if st.max_minutes else None
    with TrainProgress(
        f"train {family.name}",
        epochs=st.epochs if st.epochs < UNBOUNDED_EPOCHS else 0,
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
            deadline=t0 + budget if budget else math.inf,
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
    fitted.config.setdefault("train_seconds", time.monotonic() - t0)
    return fitted


def train_model(
    ds: Dataset,
    out_dir: str | Path,
    settings: TrainSettings,
    *,
    progress: bool = True,
    force: bool = False,
) -> TrainResult:
    """Train one model on ``ds`` into ``out_dir``; returns the selected model and its metrics."""
    settings.check()
    family = registry.get(settings.model, error=UserError, where="--model")
    st = settings.resolved(family)
    arch = _arch(family, st)
    with md.writing(out_dir, force=force) as tmp:
        rows = rows_from_dataset(ds)
        norm = Normalisation.from_dataset(ds)
        if len(eval_rows(rows, "val", family.window(arch))) == 0:
            raise DatasetError(
                "the val split holds no rows with valid ground truth; re-split the dataset",
                path=ds.path,
            )
        base, sketches = _base_config(ds, rows, norm, family, st)
        fitted = _fit(family, ds, rows, norm, arch, st, progress)
        model = fitted.model
        arch = fitted.config.pop("architecture_searched", arch)  # --search may change it
        train_s = fitted.config["train_seconds"]
        metrics = {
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
        from .references import references, standing

        # where the model stands: baselines and the bound on the test rows it was scored on
        metrics["references"] = references(ds, rows, "test")
        metrics["standing"] = standing(metrics["test"], metrics["references"])
        config = {
            **base,
            **fitted.config,
            "best_epoch": fitted.best_epoch,
            "best_val_geodesic_rmse_deg": fitted.best_val_rmse_deg,
            "stop_reason": fitted.stop_reason,
        }
        config = md.save_model(
            tmp,
            family,
            model,
            config,
            arch=arch,
            curve=fitted.curve,
            metrics=metrics,
            sketches=sketches,
        )
    return TrainResult(model, config, fitted.curve, metrics, fitted.stop_reason)
