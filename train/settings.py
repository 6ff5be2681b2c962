"""The settings of a training run (``train``'s options), recorded in a model's ``config.json``.

A small module of its own, so that the model directory's typed config, the families and the
command line read one definition without importing training.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import get_args

from pydantic import ConfigDict

from joint_calib.errors import UserError

from . import registry
from .family import ModelFamily
from .fit_records import ArchValue, FillMode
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
    """Everything that decides a training run (recorded in config.json as ``training``)."""

    # read back from config.json: a key this joint-calib does not know is refused
    __pydantic_config__ = ConfigDict(extra="forbid")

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
    arch: dict[str, ArchValue] = field(default_factory=dict)
    # joint_calib.train.schedule: AdamW's decoupled weight decay; uniform input noise in units of
    # the learned quantisation step; --search trials (0 = train once with these settings); the
    # horizon in epochs of the weights' exponential moving average that is validated and kept
    # (torch families; 0 = the raw weights)
    weight_decay: float = DEFAULT_WEIGHT_DECAY
    input_noise: float = 1.0
    search: int = 0
    average_epochs: float | None = None  # None: the family's default_average_epochs
    # the physics families: --rig FILE, the nominal magnet/sensor layout the geometry fit starts
    # from for a dataset whose rig has none (None: the dataset's rig, else fitted from the data)
    rig: str | None = None
    # joint_calib.train.fill: readings at poses the session did not reach, from the physics model
    # fitted to the train split (auto: where it beats kNN on val and the rig has a layout)
    physics_fill: str = "auto"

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
            "--window": _number(self.arch.get("window")),
        }
        for name, value in positive.items():
            if value is not None and not value > 0:
                raise UserError(f"{name} {value}: expected a value above 0")
        # the family's own bound, named as the option (the arch check would say --model)
        dropout = _number(self.arch.get("dropout"))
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
        if self.physics_fill not in get_args(FillMode):
            modes = ", ".join(get_args(FillMode))
            raise UserError(f"--physics-fill {self.physics_fill}: expected {modes}")
        if self.rig is not None:
            if not getattr(registry.get(self.model), "uses_rig", False):
                takes = [n for n in registry.names() if getattr(registry.get(n), "uses_rig", False)]
                raise UserError(f"--rig applies to --model {' or '.join(takes)} only")
            from joint_calib.rig import load_rig

            load_rig(self.rig)  # a rig file that does not load: its one line, before any work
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


def _number(value: ArchValue | None) -> float | None:
    """An architecture option as the command line sets it (a number); anything else is left to
    the family's own check (:meth:`ModelFamily.arch`)."""
    return value if isinstance(value, int | float) else None
