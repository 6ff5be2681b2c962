"""The model-family protocol: everything ``train``, ``evaluate``, ``predict``, the streaming API,
the exports and the model directory need to know about one kind of estimator.

A family is one object (a :class:`ModelFamily` subclass instance) in one module, named by one line
of :data:`joint_calib.train.registry.FAMILIES`. The generic code never branches on a kind's name;
it asks the family:

* ``build(sensor_count, norm, arch)`` — a fresh, untrained model (``arch`` already checked by
  :meth:`ModelFamily.arch`, which also bounds every size, so a tampered ``config.json`` cannot ask
  for a 10⁹-reading window);
* ``window(arch)`` — how many readings one estimate looks at (1 for a single reading or a filter);
* ``needs_targets`` — whether the commanded joint targets are an input (the DVBF's control);
* ``has_uncertainty`` — whether :attr:`Prediction.std` / ``Estimate.std`` mean something;
* ``fit(ctx)`` — train or fit on the train split, select on val, respect ``ctx.deadline``; a
  neural family runs epochs (:mod:`joint_calib.train.torch_family`), a physical model can solve a
  least-squares problem once;
* ``predict(model, rows, run_ids)`` — batch inference, vectorised over time, each run a fresh
  stream;
* ``engine(model)`` — the numpy streaming engine: a stateful object fed one reading at a time that
  must agree with ``predict`` row for row (``reference_engine`` optionally gives a slower one in the
  family's own framework, for checks);
* ``state(model)`` / ``from_state(sensor_count, norm, arch, state)`` — what ``model.safetensors``
  holds (named numpy arrays; no pickle anywhere) and back;
* ``export_formats`` / ``export(model, path, fmt)`` — deployable graphs, if any.

A model object exposes ``kind`` (the family's name) and ``window`` (int); nothing else is assumed.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from joint_calib.errors import ModelError, UserError

from .data import Normalisation, Rows
from .fit_records import FitRecord


@dataclass
class Prediction:
    """Batch output: one orientation (and its spread, where the family has one) per row."""

    rotation: np.ndarray  # (N, 3, 3) float64, every one a rotation
    std: np.ndarray  # (N,) rad: RMS geodesic spread under the model's uncertainty; NaN if none


class Engine(Protocol):
    """One-reading-at-a-time inference with its own state (window, filter posterior, warm start)."""

    def reset(self) -> None:
        """Forget the stream: the next reading starts afresh (as each run of ``predict`` does)."""

    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        """``(S, 3)`` float32 mT (values where ``usable`` is False must be ignored), ``(S,)`` bool,
        the commanded target ``(3,)`` rad or None → ``(rotation (3, 3) float64, std rad)``."""


@dataclass(frozen=True)
class Bound:
    """An architecture value's type and sane range (checked before anything is allocated)."""

    kind: type
    lo: float
    hi: float

    def check(self, name: str, value: Any) -> Any:
        if self.kind is float:
            ok_type = isinstance(value, int | float) and not isinstance(value, bool)
        else:
            ok_type = isinstance(value, self.kind) and not isinstance(value, bool)
        if not ok_type:
            raise ValueError(f"{name} is {value!r}; expected a {self.kind.__name__}")
        if not (self.lo <= value <= self.hi) or (self.kind is float and not math.isfinite(value)):
            raise ValueError(f"{name} {value!r} is outside {self.lo:g}..{self.hi:g}")
        return self.kind(value)


class SilentProgress:
    """Progress that says nothing (a fit run outside ``train_model``)."""

    def update(self, epoch: int, row: dict[str, Any]) -> None:
        pass

    def tick(self) -> None:
        pass

    def note(self, text: str) -> None:
        pass


@dataclass
class FitContext:
    """What a family's ``fit`` gets: the data, the settings and the budget."""

    rows: Rows  # every dataset row (splits in ``rows.split``)
    norm: Normalisation  # train-split statistics
    sensor_count: int
    euler: str
    arch: dict[str, Any]  # checked, defaults filled in
    settings: Any  # joint_calib.train.training.TrainSettings, resolved for this family
    deadline: float  # time.monotonic() after which fit must return its best model (inf: none)
    dataset_path: Path
    score_val: Callable[[Any], tuple[float, float]]  # model -> (val geodesic RMSE °, median °)
    dataset: Any = None  # the joint_calib.calibrate.dataset.Dataset (info, rig, sensor figures)
    progress: Any = field(default_factory=SilentProgress)  # .update(epoch, row), .tick(), .note

    t0: float = 0.0  # time.monotonic() at the start of training


@dataclass
class Fitted:
    """What ``fit`` returns: the selected model and how it got there."""

    model: Any
    stop_reason: str  # "max-epochs", "early-stop", "time-limit", "interrupted", "converged"…
    best_epoch: int = 0
    best_val_rmse_deg: float = math.nan
    curve: list[dict[str, Any]] = field(default_factory=list)  # one row per epoch / iteration
    steps: int = 0
    config: FitRecord = field(default_factory=FitRecord)  # what config.json records of the fit
    epochs: int = 0  # epochs run (0: one per curve row)
    arch_searched: dict[str, Any] | None = None  # --search: the architecture that won
    report: dict[str, Any] | None = None  # metrics.json's fit_report (the physics fit), if any
    # the references fitted on the rows during the fit (the physics model's kNN check, the
    # coverage fill's): the finish reuses them instead of fitting them again
    baselines: Any = None


class ModelFamily(ABC):
    """One kind of estimator. Subclass it in one module; name it in the registry."""

    name: ClassVar[str]
    summary: ClassVar[str]  # one line for ``joint-calib train --help``
    default_arch: ClassVar[dict[str, Any]] = {}
    arch_bounds: ClassVar[dict[str, Bound]] = {}
    needs_targets: ClassVar[bool] = False
    has_uncertainty: ClassVar[bool] = False
    export_formats: ClassVar[tuple[str, ...]] = ()
    arch_options: ClassVar[tuple[str, ...]] = ()  # arch keys the CLI may set (e.g. "window")
    uses_kl_weight: ClassVar[bool] = False  # whether settings.kl_weight means something (--search)

    # ---- architecture -----------------------------------------------------------------------

    def arch(self, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
        """Defaults with ``overrides``, every key known and within its bounds (ValueError)."""
        full = dict(self.default_arch)
        for key, value in (overrides or {}).items():
            if key not in self.default_arch:
                known = ", ".join(self.default_arch) or "none"
                raise ValueError(f"{key!r} is not a setting of model {self.name} (has: {known})")
            full[key] = value
        for key, value in full.items():
            bound = self.arch_bounds.get(key)
            if bound is not None:
                full[key] = bound.check(key, value)
        return full

    def window(self, arch: dict[str, Any]) -> int:
        """Readings per estimate (the oldest first); 1 unless the family says otherwise."""
        return 1

    # ---- the family's own work --------------------------------------------------------------

    @abstractmethod
    def build(self, sensor_count: int, norm: Normalisation | None, arch: dict[str, Any]) -> Any:
        """A fresh model (``arch`` from :meth:`arch`)."""

    @abstractmethod
    def fit(self, ctx: FitContext) -> Fitted:
        """Train on ``ctx.rows``' train split, select on val, stop by ``ctx.deadline``."""

    @abstractmethod
    def predict(
        self,
        model: Any,
        rows: Rows,
        run_ids: np.ndarray,
        rows_wanted: np.ndarray | None = None,
        *,
        with_std: bool = True,
    ) -> Prediction:
        """Orientation for every row (or ``rows_wanted``); each run of ``run_ids`` starts afresh.
        Rows not wanted may hold anything but must still be rotations. ``with_std=False`` may
        leave ``std`` NaN (model selection scores the rotations only)."""

    @abstractmethod
    def engine(self, model: Any) -> Engine:
        """The numpy streaming engine (agrees with :meth:`predict` row for row)."""

    def reference_engine(self, model: Any) -> Engine:
        """A streaming engine in the family's own framework (torch), for checks and comparisons."""
        raise UserError(f"model {self.name} has no reference engine; use backend='numpy'")

    @abstractmethod
    def state(self, model: Any) -> dict[str, np.ndarray]:
        """Everything ``model.safetensors`` must hold to rebuild ``model``: named arrays."""

    @abstractmethod
    def from_state(
        self,
        sensor_count: int,
        norm: Normalisation | None,
        arch: dict[str, Any],
        state: dict[str, np.ndarray],
    ) -> Any:
        """Rebuild a saved model; ValueError naming the first mismatch (names, shapes)."""

    # ---- optional ---------------------------------------------------------------------------

    def export(self, model: Any, path: Path, fmt: str) -> Path:
        """Write a deployable model (checked against this family's own outputs)."""
        raise ModelError(f"model {self.name} has no {fmt} export (it exports: none)")

    def describe(self, arch: dict[str, Any]) -> str:
        """A few words for ``info MODEL_DIR`` and the tables."""
        return ", ".join(f"{k} {v}" for k, v in arch.items())
