"""The window families: the single-reading MLP and the paper's window LSTM.

Both map the last ``window`` readings (oldest first) to a 6D rotation and are trained on the
chordal distance of its Gram–Schmidt matrix to the ground truth, on windows that end at a row with
valid ground truth and never cross a segment; the LSTM on its output at every step of the window
(:data:`LAST_STEP_WEIGHT`). At a stream's start the window is filled with the
first reading, in training's batch inference and in the streaming engine alike.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np
import torch
from torch import nn

from joint_calib.rotations import sixd_to_matrix, sixd_to_matrix_single

from . import export as ex
from .data import Rows, position_in_run, window_ends
from .family import Bound, Prediction
from .fast import LSTMEngine, MLPEngine, StackedLSTM, StackedMLP
from .models import LSTMEstimator, MLPEstimator
from .rotations_torch import chordal_loss
from .schedule import input_noise
from .torch_family import TorchFamily, TrainingRun, augment_spikes

DROPPED_WEIGHT = 0.1
"""Loss weight of a training reading that flag dropout flagged a sensor of. Measured on 30
simulated minutes (default rig, 5 min of MLP training): at weight 1, 5 % flag dropout cost the
whole readings 0.19° instead of 0.14° test RMSE (a reading without a sensor errs several times
more, and its squared error took the capacity); at 0.1 they got 0.15°, and one sensor flagged on
every test reading still gave 0.39–0.50° (without flag dropout: 8.7–10.7°)."""
LAST_STEP_WEIGHT = 4.0
"""An LSTM is trained on the head's output at every step of its window, each against its own
reading's orientation (5 targets per window instead of 1: the map from readings to orientation is
learned from 5× the examples at nearly the same cost); the last step, the one in use, weighs this
many times an earlier one (half the loss with a window of 5). Measured on 30 simulated minutes
(default rig, 5 min of CPU training, seed 0, learning rate 0.012, weights averaged over 3 epochs):
the last output alone 1.59x the bound; every output 1.49x at weight 1, 1.49x at 4 (seeds 1 and 2:
1.52x and 1.67x, the loss still falling when the budget ends)."""


def window_rows(run_ids: np.ndarray, ends: np.ndarray, window: int) -> np.ndarray:
    """``(M, window)`` row indices ending at ``ends``, clipped to each run's first row."""
    pos = position_in_run(run_ids)
    back = np.minimum(np.arange(window - 1, -1, -1)[None, :], pos[ends][:, None])
    return ends[:, None] - back


class WindowEngine:
    """Streaming over a window of the last readings (the first one replicated until it fills)."""

    def __init__(self, core: Any, window: int, sensor_count: int):
        self.core = core  # (W, S, 3) float32, (W, S) bool -> 6D (6,)
        self.field = np.zeros((window, sensor_count, 3), dtype=np.float32)
        self.ok = np.zeros((window, sensor_count), dtype=bool)
        self._count = 0

    def reset(self) -> None:
        self._count = 0

    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        self.push(field_mT, usable)
        return self.estimate()

    def push(self, field_mT: np.ndarray, usable: np.ndarray) -> None:
        """The reading into the window (the first one fills it)."""
        if self._count == 0:
            self.field[:] = field_mT
            self.ok[:] = usable
        else:
            self.field[:-1] = self.field[1:]
            self.ok[:-1] = self.ok[1:]
            self.field[-1] = field_mT
            self.ok[-1] = usable
        self._count += 1

    def estimate(self) -> tuple[np.ndarray, float]:
        """The rotation of the window as it stands."""
        return sixd_to_matrix_single(self.core(self.field, self.ok)), float("nan")

    def batch_key(self) -> tuple | None:
        """Engines of equal keys can run as one stack (:func:`stack_windows`); None: alone."""
        key = getattr(self.core, "batch_key", None)
        return None if key is None else (key(), self.field.shape)


def stack_windows(engines: list[WindowEngine]) -> Any:
    """One core computing every engine's window at once (engines of one :meth:`batch_key`):
    ``core(fields (K, W, S, 3), ok (K, W, S)) -> 6D (K, 6)``."""
    cores = [e.core for e in engines]
    if isinstance(cores[0], LSTMEngine):
        return StackedLSTM(cast(list[LSTMEngine], cores))
    return StackedMLP(cast(list[MLPEngine], cores))


class _TorchWindow:
    """The torch module itself as a window engine's core (the reference path)."""

    def __init__(self, model: nn.Module):
        self.model = model

    def __call__(self, field_mT: np.ndarray, ok: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            f = torch.from_numpy(field_mT).unsqueeze(0)
            return self.model(f, torch.from_numpy(ok).unsqueeze(0))[0].numpy()


class WindowFamily(TorchFamily):
    """Shared by the MLP and the LSTM."""

    export_formats: ClassVar[tuple[str, ...]] = ex.FORMATS
    numpy_core: ClassVar[type]

    def window(self, arch: dict[str, Any]) -> int:
        return int(arch.get("window", 1))

    def train_items(self, rows: Rows, settings: Any, window: int) -> tuple[int, str]:
        n = len(window_ends(rows, "train", window))
        return n, f"windows of {window} rows with valid ground truth"

    def epoch_batches(
        self, rows: Rows, settings: Any, window: int, rng: np.random.Generator
    ) -> list[np.ndarray]:
        ends = rng.permutation(window_ends(rows, "train", window))
        bs = settings.batch_size
        return [ends[i : i + bs] for i in range(0, len(ends), bs)]

    def batch_loss(self, run: TrainingRun, batch: np.ndarray, settings: Any) -> torch.Tensor:
        """The chordal loss of the model's scored outputs (``outputs``: the last reading's alone,
        or an LSTM's at every step of its window). An earlier step counts 1 where its row has
        valid ground truth, the last :data:`LAST_STEP_WEIGHT`; an output that has seen a reading
        that flag dropout flagged counts :data:`DROPPED_WEIGHT` of that. The sum is divided by
        the weights without dropout, so a single output gives the batch mean of the windows'
        losses."""
        model = cast(MLPEstimator | LSTMEstimator, run.model)  # this family's model
        window = model.window
        t, dev = run.tensors, run.device
        idx = torch.from_numpy(batch[:, None] + np.arange(-window + 1, 1)[None]).to(dev)
        ok = t["ok"][idx]
        dropped = None
        if settings.flag_dropout > 0:
            kept = torch.rand(ok.shape, device=dev) >= settings.flag_dropout
            dropped = (ok & ~kept).any(dim=2)  # (B, W)
            ok = ok & kept
        field, _ = augment_spikes(t["field_mT"][idx], settings.augment_spikes, settings.spike_mT)
        field = input_noise(field, t.get("input_step_mT"), settings.input_noise)
        from .rotations_torch import sixd_to_matrix as sixd_to_matrix_t

        six = model.outputs(field, ok)  # (B, K, 6) for the window's last K rows
        k = six.shape[1]
        rows = idx[:, window - k :]
        loss = chordal_loss(sixd_to_matrix_t(six), t["rotation"][rows])  # (B, K)
        # every window ends at a row with valid ground truth (window_ends); earlier rows may not
        # (a single output's weight cancels against its own sum: the batch mean)
        steps = torch.ones(k, device=dev)
        steps[-1] = LAST_STEP_WEIGHT
        scored = steps * t["gt_valid"][rows]
        weight = scored
        if dropped is not None:
            # an output has seen every reading before it in the window
            seen = dropped.cumsum(dim=1)[:, window - k :] > 0
            weight = scored * torch.where(seen, DROPPED_WEIGHT, 1.0)
        return (loss * weight).sum() / scored.sum()

    @torch.inference_mode()
    def predict(
        self,
        model: Any,
        rows: Rows,
        run_ids: np.ndarray,
        rows_wanted: np.ndarray | None = None,
        *,
        with_std: bool = True,
        batch_size: int = 8192,
    ) -> Prediction:
        model.eval()
        dev = next(model.parameters()).device
        n = len(rows)
        rot = np.tile(np.eye(3), (n, 1, 1))
        std = np.full(n, np.nan)
        ends = np.arange(n) if rows_wanted is None else rows_wanted
        for a in range(0, len(ends), batch_size):
            e = ends[a : a + batch_size]
            w = window_rows(run_ids, e, model.window)
            six = model(
                torch.from_numpy(rows.field_mT[w]).to(dev), torch.from_numpy(rows.ok[w]).to(dev)
            )
            rot[e] = sixd_to_matrix(six.double().cpu().numpy())
        return Prediction(rot, std)

    def engine(self, model: Any) -> WindowEngine:
        core = self.numpy_core(model)
        return WindowEngine(core, model.window, model.pre.mag_mean.shape[0])

    def reference_engine(self, model: Any) -> WindowEngine:
        return WindowEngine(_TorchWindow(model), model.window, model.pre.mag_mean.shape[0])

    def export(self, model: Any, path: Path, fmt: str) -> Path:
        return ex.export_graph(ex.WindowGraph(model), ex.window_inputs(model), path, fmt)


_SIZES = {
    "hidden": Bound(int, 1, 4096),
    "layers": Bound(int, 1, 16),
    "dropout": Bound(float, 0.0, 0.95),
}


class MLPFamily(WindowFamily):
    name = "mlp"
    summary = "one reading at a time (the baseline that motivates sequences)"
    module = MLPEstimator
    numpy_core = MLPEngine
    # 4 × 192 rather than 3 × 256: 16 % fewer multiply-adds a step, and steadier. On 30 simulated
    # minutes, 5 min of CPU training on an AVX2 CPU (lr 8e-3, weights averaged over 3 epochs),
    # seeds 0/1/2: 3 × 256 1.42x/1.56x/1.70x the bound, 4 × 192 1.48x/1.48x/1.46x; 5 × 160 1.46x
    # (seed 0)
    default_arch: ClassVar[dict[str, Any]] = {
        "hidden": 192,
        "layers": 4,
        "dropout": 0.0,
        "window": 1,
    }
    arch_bounds: ClassVar[dict[str, Bound]] = {**_SIZES, "window": Bound(int, 1, 1)}
    arch_options = ("dropout",)
    # 30 simulated minutes, 5 min of CPU training (an AVX-512 CPU): 1024 / 5e-3 gave 1.40x the
    # bound, 1024 / 3e-3 1.46x; before DROPPED_WEIGHT, 256 / 2e-3 1.94x and 1024 / 3e-3 1.87x (a
    # one-thread step of 1024 costs ~3.5 of 256: more readings a second). On an AVX2 CPU with
    # ~2/3 of the steps, the weights averaged over 3 epochs (3 × 256, seed 0): 5e-3 1.49x, 8e-3
    # 1.42x, 0.012 1.52x
    default_batch = 1024
    default_lr = 8e-3
    # the weights' average over 3 epochs (240 steps): 1.53x the bound without, 1.49x with (5e-3)
    default_average_epochs = 3.0


class LSTMFamily(WindowFamily):
    name = "lstm"
    summary = "the paper's window LSTM (2 × 100, the 5 most recent readings)"
    module = LSTMEstimator
    numpy_core = LSTMEngine
    default_arch: ClassVar[dict[str, Any]] = {
        "hidden": 100,
        "layers": 2,
        # the paper's 0.2 regularises what needs no regularising on minutes of readings: on 30
        # simulated minutes it left 4.99x the bound against 1.69x without (5 min of CPU training)
        "dropout": 0.0,
        "window": 5,
    }
    arch_bounds: ClassVar[dict[str, Bound]] = {**_SIZES, "window": Bound(int, 1, 1000)}
    arch_options = ("window", "dropout")
    default_batch = 256  # an LSTM step costs in proportion: 1024 gave a quarter of the steps;
    # 128 (with every step of the window trained) 1.55x the bound against 256's 1.49x
    # the paper used 5e-4; on 30 simulated minutes, 5 min of CPU training (an AVX-512 CPU):
    # 3e-3 gave 1.69x the bound, 5e-3 1.55x, 8e-3 1.46x; on an AVX2 CPU with half the steps,
    # with the weights averaged over 3 epochs: 8e-3 1.91x (not averaged), 0.012 1.59x, 0.016 1.57x
    default_lr = 1.2e-2
    # the weights' average over 3 epochs: 1.70x the bound without, 1.59x with (lr 0.012, the
    # last output trained alone); over 8 epochs 1.62x
    default_average_epochs = 3.0


MLP = MLPFamily()
LSTM = LSTMFamily()
