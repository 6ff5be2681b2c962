"""What the neural families share: torch weights ⇄ arrays, and the training loop.

The loop: seeded initialisation and shuffling, Adam, gradient clipping, validation (geodesic RMSE)
after every epoch, the best epoch kept in memory, early stopping on patience, a wall-clock budget
with a cosine learning-rate decay over it (``--max-minutes``), or plateau halving without one.
Ctrl-C ends training and keeps the best epoch so far. A family supplies its batches and its loss.
"""

from __future__ import annotations

import copy
import math
import time
from abc import abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from joint_calib.errors import DatasetError, DeviceError

from . import fill, schedule
from .data import Normalisation, Rows
from .family import FitContext, Fitted, ModelFamily
from .fit_records import FitRecord

CLIP_HORIZON_STEPS = 100
"""Horizon of the gradient norms' running average that the relative clip compares against."""
_CLIP_DECAY = 1.0 - 1.0 / CLIP_HORIZON_STEPS
CLIP_WARMUP_STEPS = 10
"""Steps before the relative clip acts (the average of fewer says little)."""


def torch_device(name: str) -> torch.device:
    if name not in ("cpu", "cuda"):
        raise DeviceError(f"--device {name}: expected cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError("--device cuda: no CUDA device is available to torch; use --device cpu")
    return torch.device(name)


def _fused(device: torch.device) -> bool | None:
    # AdamW's fused kernel: one op per step instead of ~10 per parameter tensor (about 3 ms of a
    # 10 ms MLP step on one CPU thread); torch has it for the CPU since 2.4
    major, minor = (int(v) for v in torch.__version__.split(".")[:2])
    return True if (major, minor) >= (2, 4) and device.type in ("cpu", "cuda") else None


def augment_spikes(
    field_mT: torch.Tensor, probability: float, size_mT: float
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Inject unflagged single-reading jumps (a random direction, 0.5–1.5 × ``size_mT``) into a
    batch of raw readings ``(…, S, 3)``; returns the batch and where it was hit."""
    if probability <= 0:
        return field_mT, None
    dev = field_mT.device
    hit = torch.rand(field_mT.shape[:-1], device=dev) < probability
    direction = torch.randn(field_mT.shape, device=dev)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    size = size_mT * (0.5 + torch.rand(field_mT.shape[:-1], device=dev))
    return field_mT + (hit * size).unsqueeze(-1) * direction, hit


@dataclass
class TrainingRun:
    """The loop's state between epochs."""

    model: nn.Module
    opt: torch.optim.Optimizer
    sched: Any
    tensors: dict[str, torch.Tensor]
    device: torch.device
    rng: np.random.Generator
    step: int = 0
    epochs: int = 0
    val_seconds: float = 0.0  # the last validation's duration, and when it ended
    val_done: float = -math.inf
    best_rmse: float = math.inf
    best_epoch: int = 0
    best_state: dict[str, torch.Tensor] | None = None
    curve: list[dict[str, Any]] = field(default_factory=list)
    extras: dict[str, float] = field(default_factory=dict)  # e.g. the DVBF's KL weight
    average: nn.Module | None = None  # the weights' exponential moving average (validated, kept)
    average_decay: float = 0.0
    grad_norm_ema: float = 0.0  # the applied gradient norms' running average (not bias-corrected)
    grad_norms: int = 0
    clipped_steps: int = 0  # steps the relative clip cut (config.json)

    def grad_norm_average(self) -> float:
        """The applied gradient norms' running average, bias-corrected (as Adam's moments are:
        the first steps are not averaged with the 0 it starts from)."""
        return self.grad_norm_ema / (1.0 - _CLIP_DECAY**self.grad_norms) if self.grad_norms else 0.0


class TorchFamily(ModelFamily):
    """A family whose model is a torch ``nn.Module`` trained by gradient descent."""

    module: ClassVar[type[nn.Module]]
    default_batch: ClassVar[int] = 256
    default_lr: ClassVar[float] = 1e-3
    default_average_epochs: ClassVar[float] = 0.0
    """``--average-epochs`` when not given (0: the weights as trained)."""

    # ---- the family's pieces ----------------------------------------------------------------

    @abstractmethod
    def train_items(self, rows: Rows, settings: Any, window: int) -> tuple[int, str]:
        """How many training items (windows, chunks) the train split holds, and what they are."""

    @abstractmethod
    def epoch_batches(
        self, rows: Rows, settings: Any, window: int, rng: np.random.Generator
    ) -> list[np.ndarray]:
        """One epoch's shuffled batches (row indices of windows' ends or chunks' starts)."""

    @abstractmethod
    def batch_loss(self, run: TrainingRun, batch: np.ndarray, settings: Any) -> torch.Tensor:
        """The loss of one batch (the model is in train mode)."""

    def fill_length(self, settings: Any, window: int) -> int:
        """Rows per coverage-fill window (:mod:`~joint_calib.train.fill`): one training item."""
        return window

    # ---- ModelFamily ------------------------------------------------------------------------

    def build(self, sensor_count: int, norm: Normalisation | None, arch: dict[str, Any]) -> Any:
        return self.module(sensor_count, norm, **arch)

    def state(self, model: Any) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().contiguous().numpy() for k, v in model.state_dict().items()}

    def from_state(
        self,
        sensor_count: int,
        norm: Normalisation | None,
        arch: dict[str, Any],
        state: dict[str, np.ndarray],
    ) -> Any:
        # shapes first, on the meta device (nothing allocated), so a config whose sizes do not
        # match the weights is refused before a large model is built
        with torch.device("meta"):
            shapes = {k: tuple(v.shape) for k, v in self.build(sensor_count, None, arch)
                      .state_dict().items()}  # fmt: skip
        for k, shape in shapes.items():
            if k not in state:
                raise ValueError(f"missing tensor {k}")
            if tuple(state[k].shape) != shape:
                raise ValueError(f"tensor {k} has shape {tuple(state[k].shape)}, expected {shape}")
        extra = sorted(set(state) - set(shapes))
        if extra:
            raise ValueError(f"unexpected tensor {extra[0]}")
        model = self.build(sensor_count, norm, arch)
        model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()})
        return model.eval()

    def fit(self, ctx: FitContext) -> Fitted:
        st = ctx.settings
        window = self.window(ctx.arch)
        n, what = self.train_items(ctx.rows, st, window)
        if n == 0:
            raise DatasetError(
                f"the train split holds no {what}; record a longer session or re-split",
                path=ctx.dataset_path,
            )
        ctx, fill_record, baselines = fill.filled(ctx, self.fill_length(st, window), n)
        run = self._start(ctx)
        stop_reason = "max-epochs"
        try:
            for epoch in range(1, st.epochs + 1):
                self._epoch(run, ctx, window)
                run.epochs = epoch
                out_of_time = time.monotonic() > ctx.deadline
                if not (out_of_time or epoch == st.epochs or schedule.validate_now(run, st)):
                    continue  # a short epoch under a budget: validation would dominate
                row = self._validate(run, ctx, epoch)
                ctx.progress.update(epoch, row)
                if out_of_time:
                    stop_reason = "time-limit"
                    break
                if schedule.may_stop(
                    epoch, run.best_epoch, int(run.extras["patience"]), st, ctx.t0
                ):
                    stop_reason = "early-stop"
                    break
        except KeyboardInterrupt:
            stop_reason = "interrupted"
            ctx.progress.note("interrupted: keeping the best epoch so far")
        if run.best_state is None:
            if stop_reason == "interrupted":
                raise KeyboardInterrupt
            raise DatasetError(
                "validation error never became finite; check the dataset's val split",
                path=ctx.dataset_path,
            )
        model = run.model.to("cpu")
        model.load_state_dict(run.best_state)
        return Fitted(
            model=model.eval(),
            stop_reason=stop_reason,
            best_epoch=run.best_epoch,
            best_val_rmse_deg=run.best_rmse,
            curve=run.curve,
            steps=run.step,
            epochs=run.epochs,
            config=FitRecord(clipped_steps=run.clipped_steps, coverage_fill=fill_record),
            baselines=baselines,
        )

    # ---- the loop's parts -------------------------------------------------------------------

    def _start(self, ctx: FitContext) -> TrainingRun:
        st = ctx.settings
        device = torch_device(st.device)
        torch.set_num_threads(st.threads)
        torch.manual_seed(st.seed)
        model = self.build(ctx.sensor_count, ctx.norm, ctx.arch).to(device)
        opt = torch.optim.AdamW(
            model.parameters(), lr=st.lr, weight_decay=st.weight_decay, fused=_fused(device)
        )
        items, _ = self.train_items(ctx.rows, st, self.window(ctx.arch))
        stop, plateau = schedule.patience_epochs(st, schedule.steps_per_epoch(items, st))
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, mode="min", factor=0.5, patience=plateau
        )
        tensors = {
            k: torch.from_numpy(np.ascontiguousarray(getattr(ctx.rows, k))).to(device)
            for k in ("field_mT", "ok", "target", "rotation", "gt_valid")
        }
        step = schedule.quantisation_step(ctx)
        tensors["input_step_mT"] = torch.from_numpy(step.astype(np.float32)).to(device)
        run = TrainingRun(model, opt, sched, tensors, device, np.random.default_rng(st.seed))
        run.extras.update(patience=float(stop), t0=ctx.t0)
        horizon = st.average_epochs * schedule.steps_per_epoch(items, st)
        if horizon >= 2:
            run.average = copy.deepcopy(model).eval()
            run.average_decay = 1.0 - 1.0 / horizon
        return run

    @staticmethod
    @torch.no_grad()
    def _update_average(run: TrainingRun) -> None:
        # (1 + t) / (10 + t): the first steps are not averaged with the random initialisation
        if run.average is None:  # no averaging asked for
            return
        decay = min(run.average_decay, (1.0 + run.step) / (10.0 + run.step))
        for averaged, current in zip(run.average.parameters(), run.model.parameters(), strict=True):
            averaged.lerp_(current, 1.0 - decay)

    def _epoch(self, run: TrainingRun, ctx: FitContext, window: int) -> None:
        st = ctx.settings
        run.model.train()
        losses: list[float] = []
        batches = self.epoch_batches(ctx.rows, st, window, run.rng)
        if st.steps_per_epoch:
            batches = batches[: st.steps_per_epoch]
        for b in batches:
            if time.monotonic() > ctx.deadline:
                break
            loss = self.batch_loss(run, b, st)
            if not torch.isfinite(loss):
                # a degenerate batch (all readings flagged, an exploding step) is skipped, never
                # fed to Adam: one NaN would poison every weight
                continue
            if st.max_minutes:
                self._cosine_lr(run, ctx)
            run.opt.zero_grad(set_to_none=True)
            loss.backward()
            if not self._clip(run, st):
                continue
            run.opt.step()
            if run.average is not None:
                self._update_average(run)
            losses.append(float(loss.detach()))
            run.step += 1
            ctx.progress.tick()
        run.extras["train_loss"] = float(np.mean(losses)) if losses else math.nan

    @staticmethod
    def _clip(run: TrainingRun, st: Any) -> bool:
        """Clip the gradient's norm to ``st.grad_clip`` and to ``st.grad_clip_ratio`` × the
        running average of the norms before it; False (skip the step) where it is not finite.

        Why relative: the fixed clip is far above these losses' norms (1e-3 to 3e-2 once
        under way), while a rare batch sends the norm to 10–30 × its average, and Adam's step at
        a high learning rate throws the weights out of their basin. Measured on 30 simulated
        minutes (default rig, MLP, 5 min on 2 threads, ~21,000 steps): without it one such step
        at ~6,000 took the val error from 0.26° to 0.9–4.5° and left 1.66–1.71x the bound;
        clipped at 4 × the average, 1.45x, with 36 steps clipped."""
        limit = st.grad_clip
        if st.grad_clip_ratio > 0 and run.grad_norms >= CLIP_WARMUP_STEPS:
            limit = min(limit, st.grad_clip_ratio * run.grad_norm_average())
        # torch picks its foreach kernels where it has them for the device
        norm = float(torch.nn.utils.clip_grad_norm_(run.model.parameters(), limit))
        if not math.isfinite(norm):
            run.opt.zero_grad(set_to_none=True)
            return False
        run.clipped_steps += norm > limit
        run.grad_norms += 1
        # the average of what was applied: a spike does not raise the next step's limit
        run.grad_norm_ema = _CLIP_DECAY * run.grad_norm_ema + (1.0 - _CLIP_DECAY) * min(norm, limit)
        return True

    @staticmethod
    def _cosine_lr(run: TrainingRun, ctx: FitContext) -> None:
        # a known budget: anneal the learning rate over wall time, so the last minutes refine
        # instead of bouncing at the initial rate
        st = ctx.settings
        frac = min(1.0, (time.monotonic() - ctx.t0) / (st.max_minutes * 60))
        lr = st.lr * (st.lr_final + (1 - st.lr_final) * 0.5 * (1 + math.cos(math.pi * frac)))
        for group in run.opt.param_groups:
            group["lr"] = lr

    def _validate(self, run: TrainingRun, ctx: FitContext, epoch: int) -> dict[str, Any]:
        t_val = time.monotonic()
        scored = run.average if run.average is not None else run.model
        val_rmse, val_median = ctx.score_val(scored)
        run.val_done = time.monotonic()
        run.val_seconds = run.val_done - t_val
        if math.isfinite(val_rmse) and not ctx.settings.max_minutes:
            run.sched.step(val_rmse)
        improved = math.isfinite(val_rmse) and val_rmse < run.best_rmse
        if improved:
            run.best_rmse, run.best_epoch = val_rmse, epoch
            run.best_state = copy.deepcopy(scored.state_dict())
        row = {
            "epoch": epoch,
            "steps": run.step,
            "train_loss": run.extras.get("train_loss", math.nan),
            "val_rmse_deg": val_rmse,
            "val_median_deg": val_median,
            "best_val_rmse_deg": run.best_rmse,
            "lr": run.opt.param_groups[0]["lr"],
            "beta": run.extras.get("beta", math.nan),
            "elapsed_s": time.monotonic() - ctx.t0,
            "improved": improved,
        }
        run.curve.append(row)
        return row
