"""The Fusion DVBF family: a filter over the readings, with the commanded targets as control.

Training runs the ELBO on chunks of ``settings.chunk`` consecutive rows of one segment with the KL
weight rising from 0.01 over ``kl_anneal_steps`` to ``settings.kl_weight``
(:func:`~joint_calib.train.schedule.kl_weight`); inference runs the deterministic filter
(posterior means) from the N(0, I) prior at each run's start. The uncertainty of an estimate is the
RMS geodesic spread of rotations decoded from fixed posterior samples (:func:`std_noise`), so it
is deterministic.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np
import torch

from joint_calib.rotations import sixd_to_matrix

from . import export as ex
from .data import Rows, chunk_starts, position_in_run
from .family import Bound, Prediction
from .fast import DVBFEngine
from .models import FusionDVBF
from .rotations_torch import geodesic_angle
from .rotations_torch import sixd_to_matrix as sixd_to_matrix_t
from .schedule import input_noise, kl_weight
from .torch_family import TorchFamily, TrainingRun, augment_spikes

STD_SAMPLES = 16
"""Latent samples per reading used to turn the posterior into an orientation spread."""


def std_noise(latent: int) -> torch.Tensor:
    """Fixed standard-normal draws so the reported uncertainty is deterministic."""
    g = torch.Generator().manual_seed(12345)
    return torch.randn(STD_SAMPLES, latent, generator=g)


@torch.inference_mode()
def dvbf_filter(
    model: FusionDVBF, rows: Rows, run_ids: np.ndarray, device: torch.device | str = "cpu"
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


class DVBFStream:
    """The numpy filter, one reading at a time (posterior mean carried between readings)."""

    def __init__(self, model: FusionDVBF):
        self.core = DVBFEngine(model, std_noise(model.latent).numpy())
        self.reset()

    def reset(self) -> None:
        self.z: np.ndarray | None = None
        self.u_prev = np.zeros(3, np.float32)

    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        eng = self.core
        mean, var = eng.step(field_mT, usable, self.u_prev, self.z)
        zs = np.concatenate([mean[None], mean[None] + np.sqrt(var)[None] * eng.eps])
        r_all = sixd_to_matrix(eng.decode(zs).astype(np.float64))
        rot = r_all[0]
        cos = (np.einsum("kij,ij->k", r_all[1:], rot) - 1.0) / 2.0
        std = float(np.sqrt(np.mean(np.arccos(np.clip(cos, -1.0, 1.0)) ** 2)))
        self.z = mean
        self.u_prev = eng.pre.target(target)
        return rot, std


class DVBFTorchStream:
    """The same filter step through the torch module (the reference path)."""

    def __init__(self, model: FusionDVBF):
        self.model = model
        self.eps = std_noise(model.latent)
        self.reset()

    def reset(self) -> None:
        self.z: torch.Tensor | None = None
        self.u_prev = torch.zeros(1, 3)

    @torch.inference_mode()
    def update(
        self, field_mT: np.ndarray, usable: np.ndarray, target: np.ndarray | None
    ) -> tuple[np.ndarray, float]:
        m = self.model
        z = self.z if self.z is not None else torch.zeros(1, m.latent)
        started = torch.full((1, 1), 0.0 if self.z is None else 1.0)
        x, okf = m.pre.field(torch.from_numpy(field_mT)[None], torch.from_numpy(usable)[None])
        mean, var = m.step(x, okf, self.u_prev, z, started)
        # in float64: arccos of a float32 trace near 3 resolves ~3e-4 rad, as much as a
        # confident filter's whole spread
        six = m.dec_y(mean).double()
        r_mean = sixd_to_matrix_t(six)
        samples = m.dec_y(mean + var.sqrt() * self.eps).double()
        ang = geodesic_angle(sixd_to_matrix_t(samples), r_mean)
        self.z = mean
        u = torch.full((1, 3), float("nan")) if target is None else torch.as_tensor(target)[None]
        self.u_prev = m.pre.target(u.float())
        # the rotation in float64 from the 6D (a float32 matrix is orthonormal to ~1e-7 only)
        rot = sixd_to_matrix(six[0].numpy())
        return rot, float(torch.sqrt((ang**2).mean()))


class DVBFFamily(TorchFamily):
    name = "dvbf"
    summary = "the Fusion DVBF filter: per-sensor fusion, commanded targets as control"
    module = FusionDVBF
    needs_targets = True
    has_uncertainty = True
    uses_kl_weight = True
    export_formats: ClassVar[tuple[str, ...]] = ex.FORMATS
    default_arch: ClassVar[dict[str, Any]] = {
        "latent": 16,
        "bases": 16,
        "hidden": 128,
        "control": 3,
        "window": 1,
    }
    arch_bounds: ClassVar[dict[str, Bound]] = {
        "latent": Bound(int, 1, 256),
        "bases": Bound(int, 1, 256),
        "hidden": Bound(int, 1, 4096),
        "control": Bound(int, 3, 3),
        "window": Bound(int, 1, 1),
    }
    # chunks of settings.chunk rows. 30 simulated minutes, 5 min of CPU training, chunks of 16:
    # 1e-3 left 8.2x the bound (5,500 steps of 32 chunks of 64 rows: as bad), 3e-3 4.0x (128
    # chunks), 5e-3 2.2x and 1e-2 1.94x (64 chunks, twice the steps), 2e-2 3.1x
    default_batch = 64
    default_lr = 1e-2
    # the weights' average over 3 epochs (~230 steps): 1.77x the bound without, 1.70x with
    default_average_epochs = 3.0

    def fill_length(self, settings: Any, window: int) -> int:
        return int(settings.chunk)

    def train_items(self, rows: Rows, settings: Any, window: int) -> tuple[int, str]:
        n = len(chunk_starts(rows, "train", settings.chunk, np.random.default_rng(0)))
        return n, f"chunks of {settings.chunk} rows"

    def epoch_batches(
        self, rows: Rows, settings: Any, window: int, rng: np.random.Generator
    ) -> list[np.ndarray]:
        starts = rng.permutation(chunk_starts(rows, "train", settings.chunk, rng))
        bs = settings.batch_size
        return [starts[i : i + bs] for i in range(0, len(starts), bs)]

    def batch_loss(self, run: TrainingRun, batch: np.ndarray, settings: Any) -> torch.Tensor:
        t = run.tensors
        idx = torch.from_numpy(batch[:, None] + np.arange(settings.chunk)[None]).to(run.device)
        field, corrupted = augment_spikes(
            t["field_mT"][idx], settings.augment_spikes, settings.spike_mT
        )
        field = input_noise(field, t.get("input_step_mT"), settings.input_noise)
        beta = kl_weight(run.step, settings, run.extras["t0"])
        run.extras["beta"] = beta
        out = cast(FusionDVBF, run.model).loss(
            field,
            t["ok"][idx],
            t["target"][idx],
            t["rotation"][idx],
            t["gt_valid"][idx],
            beta=beta,
            alpha=settings.alpha,
            flag_dropout=settings.flag_dropout,
            corrupted=corrupted,
        )
        return out["loss"]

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
        mean, var = dvbf_filter(model, rows, run_ids, dev)
        sel = np.arange(n) if rows_wanted is None else rows_wanted
        eps = std_noise(model.latent).to(dev)
        for a in range(0, len(sel), batch_size):
            idx = sel[a : a + batch_size]
            m = torch.from_numpy(mean[idx]).to(dev)
            six = model.dec_y(m).double()  # float64: see DVBFTorchStream.update
            r_mean = sixd_to_matrix_t(six)
            rot[idx] = sixd_to_matrix(six.cpu().numpy())
            if not with_std:
                continue
            zs = m[:, None, :] + torch.from_numpy(var[idx]).to(dev).sqrt()[:, None, :] * eps[None]
            ang = geodesic_angle(sixd_to_matrix_t(model.dec_y(zs).double()), r_mean[:, None])
            std[idx] = torch.sqrt((ang**2).mean(-1)).cpu().numpy()
        return Prediction(rot, std)

    def engine(self, model: Any) -> DVBFStream:
        return DVBFStream(model)

    def reference_engine(self, model: Any) -> DVBFTorchStream:
        return DVBFTorchStream(model)

    def export(self, model: Any, path: Path, fmt: str) -> Path:
        return ex.export_graph(ex.DVBFGraph(model), ex.dvbf_inputs(model), path, fmt)


DVBF = DVBFFamily()
