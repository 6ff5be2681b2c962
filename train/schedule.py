"""Training that does not give up: patience in optimiser steps, budgets that are used, weight
decay, input noise at the readings' own quantisation step, and a KL warm-up that fits the budget.

Why: an epoch is a unit of data, not of learning. On 90 s of readings an epoch is ~10 steps, so
"15 epochs without improvement" stopped every model after a few seconds, while on 30 minutes it is
~300 steps. So:

* **patience** counts at least :data:`MIN_PATIENCE_STEPS` optimiser steps (``--patience`` epochs
  or that many steps, whichever is longer); the learning-rate plateau halving likewise counts at
  least a third of it;
* with a **time budget** (``--max-minutes``) the learning rate follows a cosine over the budget and
  early stopping waits until :data:`BUDGET_BEFORE_STOP` of it has passed: the low-rate end of the
  schedule is where a regression net gains its last digits;
* **input noise**: every training reading gets a uniform error of ±½ the quantisation step that
  ``calibrate`` learned for its sensor axis (``--input-noise`` × that), so a network cannot fit the
  quantisation lattice of its training set; **weight decay** (AdamW, decoupled) regularises the
  rest;
* the DVBF's **KL weight** rises over :data:`KL_BUDGET_SHARE` of the budget (or its step count
  without one, whichever ends first), so short runs do not spend their time before the ELBO is
  whole.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

MIN_PATIENCE_STEPS = 2000
BUDGET_BEFORE_STOP = 0.9
"""With a time budget, early stopping waits until this share of it has passed, where the cosine
is down to 4 % of the starting rate. At 0.6 (the rate still at 35 %) the MLP stopped after 187 s
of 300 on 30 simulated minutes with a noisy val curve, at 2.75x the bound; trained through, 1.9x."""
KL_BUDGET_SHARE = 0.2
VAL_SHARE = 0.1
"""With a time budget, validation takes at most about this share of the training time."""
VAL_GAP_SHARE = 1 / 40
"""With a time budget, validations are at least this share of it apart (7.5 s of 5 minutes).
Along the cosine the val error keeps falling (a DVBF's improved at 61 of its 67 checkpoints in
four 5-minute runs), so more checkpoints would choose among nearly the same weights."""
DEFAULT_KL_WEIGHT = 0.03
"""The DVBF's KL weight once warmed up (a β-weighted ELBO). At 1, the KL's −log σ²_q term keeps
the posterior as wide as the transition noise, against p(y | z), which wants it as sharp as the
sensors allow. On 30 simulated minutes after 5 minutes of CPU training (seed 0): 1 left 2.35x the
bound, 0.3 1.86x, 0.1 1.79x, 0.03 1.77x; over seeds 0–2, 0.1 gave 1.79–2.23x and 0.03
1.77–2.02x. The transition still earns its keep at 0.03: the filter's test error was 0.198°,
each reading filtered alone (from the prior) 0.281°."""
DEFAULT_WEIGHT_DECAY = 1e-2
"""AdamW's decoupled decay (per step, × the learning rate): mild for ~10⁵ parameters, and the
search tries 0–0.1."""
DEFAULT_CLIP_RATIO = 4.0
"""Each step's gradient norm is clipped to this many times the running average of the norms
applied before it (see :meth:`joint_calib.train.torch_family.TorchFamily._clip`)."""


LOAD_SHARE = 0.1
"""With a time budget, train reads no dataset block after this share of it has passed (blocks
read in an order spread over the dataset: :func:`~joint_calib.calibrate.dataset.load_dataset`).
What follows grows with the rows read (checks, row arrays, fingerprints, tensors, the first
epoch's batches): on a 10^7-row dataset at a load average of 8 on 2 cores, 15.7 s of reading
2.7 × 10^6 rows was followed by 14 s of that, and a quarter of a minute left the fit 28 s."""
FINISH_SHARE = 0.15
"""With a time budget, the fit ends this share of it (at least :data:`MIN_FINISH_SECONDS`) before
the budget does: scoring val and test, fitting the baselines and the bound run in what is left.
On an aligned hour (234,000 rows, 2 loaded cores) those took 31 s whole; under a budget each one
scores as many evenly spread rows as its share of the rest allows, and says so."""
MIN_FINISH_SECONDS = 3.0
VAL_PASS_SHARE = 0.03
"""With a time budget, one model-selection pass over val takes at most about this share of the
fit's time (1.6 s of a 1-minute run): a larger val split is scored on evenly spread pieces of it,
the same pieces every pass. The 2 × 10^5 val rows of a 10^7-row dataset's memory-bounded sample
took 25 s a pass with an LSTM."""


@dataclass
class Budget:
    """Where ``--max-minutes`` began and ends on ``clock`` (``end`` inf: no budget). One object
    for everything after loading, so the fit, the scoring, the baselines and the bound read the
    same deadline (and a test can drive them with a clock of its own)."""

    start: float
    end: float = math.inf
    clock: Callable[[], float] = field(default=time.monotonic)

    @classmethod
    def of(cls, max_minutes: float | None, start: float | None = None) -> Budget:
        begin = time.monotonic() if start is None else start
        return cls(begin, begin + max_minutes * 60 if max_minutes else math.inf)

    @property
    def bounded(self) -> bool:
        return math.isfinite(self.end)

    def left(self) -> float:
        return self.end - self.clock()

    def fit_end(self) -> float:
        """When the fit must return its model: the finish's share before the end."""
        if not self.bounded:
            return math.inf
        return self.end - max(MIN_FINISH_SECONDS, FINISH_SHARE * (self.end - self.start))

    def rows_for(self, seconds: float, seconds_per_row: float, available: int, floor: int) -> int:
        """Rows of a task at ``seconds_per_row`` that fit in ``seconds`` (all without a budget,
        never fewer than ``floor`` where there are that many)."""
        if not self.bounded or not seconds_per_row > 0 or not math.isfinite(seconds_per_row):
            return available
        fit = int(max(seconds, 0.0) / seconds_per_row)
        return int(min(available, max(floor, fit)))


def spread(n: int, k: int) -> np.ndarray:
    """``k`` evenly spaced indices of ``n`` items (all where ``k >= n``), first and last kept."""
    if k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(k, 1)).round().astype(np.int64))


def patience_epochs(settings: Any, steps_per_epoch: int) -> tuple[int, int]:
    """(early-stop, learning-rate plateau) patience in epochs for this epoch size."""
    per = max(int(steps_per_epoch), 1)
    stop = max(int(settings.patience), math.ceil(MIN_PATIENCE_STEPS / per))
    plateau = max(int(settings.lr_patience), math.ceil(MIN_PATIENCE_STEPS / 3 / per))
    return stop, plateau


def steps_per_epoch(items: int, settings: Any) -> int:
    per = math.ceil(max(items, 1) / max(int(settings.batch_size or 1), 1))
    return min(per, settings.steps_per_epoch) if settings.steps_per_epoch else per


def validate_now(run: Any, settings: Any) -> bool:
    """Validate after this epoch? Always without a budget (runs that stop by epochs stay
    deterministic); with one, as soon as the time since the last validation is
    1/:data:`VAL_SHARE` times its duration and at least :data:`VAL_GAP_SHARE` of the budget, so
    short epochs (a DVBF's 80 steps, 2.5 s) do not spend the budget on validation: at every epoch,
    its 0.3 s would take 11 %."""
    if not settings.max_minutes:
        return True
    gap = max(run.val_seconds * (1.0 / VAL_SHARE - 1.0), VAL_GAP_SHARE * settings.max_minutes * 60)
    return time.monotonic() - run.val_done >= gap


def may_stop(epoch: int, best_epoch: int, patience: int, settings: Any, t0: float) -> bool:
    """Early stopping: ``patience`` epochs without improvement, and with a budget not before
    :data:`BUDGET_BEFORE_STOP` of it has passed."""
    if epoch - best_epoch < patience:
        return False
    if settings.max_minutes:
        return time.monotonic() - t0 >= BUDGET_BEFORE_STOP * settings.max_minutes * 60
    return True


@functools.lru_cache(maxsize=8)
def _dataset_steps(path: str, mtime: float, sensor_count: int) -> tuple[tuple[float, ...], ...]:
    from joint_calib.calibrate.dataset import load_dataset

    try:
        step = load_dataset(path).sensor_figures().step_mT
    except Exception:  # noqa: BLE001 - a dataset without figures trains without input noise
        return tuple(tuple(0.0 for _ in range(3)) for _ in range(sensor_count))
    out = np.zeros((sensor_count, 3))
    k = min(sensor_count, len(step))
    out[:k] = np.nan_to_num(step[:k], nan=0.0)  # extra (pseudo-)sensors are not quantised
    return tuple(tuple(float(v) for v in row) for row in out)


def quantisation_step(ctx: Any) -> np.ndarray:
    """``(S, 3)`` mT for a fit context: the step per sensor axis that ``calibrate`` learned (the
    rig's LSB where it learned none), 0 for sensors beyond the dataset's (a prior's pseudo-sensors)
    and where unknown."""
    sensor_count = ctx.sensor_count
    if getattr(ctx, "dataset", None) is not None:
        try:
            step = np.asarray(ctx.dataset.sensor_figures().step_mT, dtype=float)
        except Exception:  # noqa: BLE001 - a dataset without figures trains without input noise
            return np.zeros((sensor_count, 3))
        out = np.zeros((sensor_count, 3))
        k = min(sensor_count, len(step))
        out[:k] = np.nan_to_num(step[:k], nan=0.0)
        return out
    p = Path(ctx.dataset_path)
    info = p / "meta" / "info.json"
    mtime = info.stat().st_mtime if info.exists() else 0.0
    return np.array(_dataset_steps(str(p), mtime, sensor_count))


def input_noise(field_mT: torch.Tensor, step_mT: torch.Tensor | None, scale: float) -> torch.Tensor:
    """Readings ``(…, S, 3)`` plus a uniform error of ±``scale``/2 quantisation steps."""
    if step_mT is None or scale <= 0:
        return field_mT
    import torch

    u = torch.rand(field_mT.shape, device=field_mT.device, dtype=field_mT.dtype) - 0.5
    return field_mT + u * (scale * step_mT)


def kl_weight(step: int, settings: Any, t0: float) -> float:
    """The DVBF's KL weight: rising from 0.01 by 1 over ``kl_anneal_steps`` or
    :data:`KL_BUDGET_SHARE` of the budget (whichever is faster), held at ``settings.kl_weight``
    (:data:`DEFAULT_KL_WEIGHT`) once there."""
    by_steps = step / max(settings.kl_anneal_steps, 1)
    if settings.max_minutes:
        by_time = (time.monotonic() - t0) / (KL_BUDGET_SHARE * settings.max_minutes * 60)
        by_steps = max(by_steps, by_time)
    return min(float(settings.kl_weight), 0.01 + by_steps)
