"""Training: train split only, model selection on validation, early stopping, seeded.

The best model (lowest validation geodesic RMSE) is written to ``MODEL_DIR`` every time it
improves, so a Ctrl-C or a kill at any point leaves the best checkpoint so far; a Ctrl-C also
ends training cleanly, writes the curve and runs the final evaluation of that checkpoint.
"""

from __future__ import annotations

import copy
import csv
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from joint_calib.calibrate.dataset import Dataset
from joint_calib.errors import DatasetError, DeviceError, UserError

from . import model_dir as md
from .data import Normalisation, Rows, chunk_starts, rows_from_dataset, window_ends
from .inference import predict_rows
from .metrics import accuracy, eval_rows
from .models import build_model
from .progress import EpochProgress
from .rotations_torch import chordal_loss, sixd_to_matrix

DEFAULT_BATCH = {"mlp": 256, "lstm": 256, "dvbf": 32}
DEFAULT_THREADS = 1
"""Torch intra-op threads for training. One, measured: on this 2-core machine shared with other
jobs (load average ~4) an LSTM step of 256 windows took 98–102 ms on 1 thread and 376–429 ms on 2
(threads wait for each other when a core is taken away); these small matmuls gain little from a
second thread even on an idle machine. ``--threads 2`` is there for a dedicated box."""
DEFAULT_LR = {"mlp": 2e-3, "lstm": 3e-3, "dvbf": 1e-3}  # the paper used 5e-4 for its LSTM


@dataclass
class TrainSettings:
    """Everything that decides a training run (recorded in config.json)."""

    model: str = "lstm"
    epochs: int = 300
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
    steps_per_epoch: int | None = None
    chunk: int = 64  # DVBF: rows per training sequence (~1 s at 65 Hz)
    alpha: float = 1e-3  # DVBF: weight of Σ‖μ_i‖²
    kl_anneal_steps: int = 3000  # DVBF: steps for the KL weight to rise from 0.01 to 1
    threads: int | None = None
    arch: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        """Refuse settings that would crash torch or silently mean something else (a 0 that falls
        back to a default, a negative time budget that ends training before its first step)."""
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
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: expected a non-negative integer")
        if not 0 <= self.augment_spikes <= 1:
            raise UserError(
                f"--augment-spikes {self.augment_spikes}: expected a probability between 0 and 1"
            )

    def resolved(self) -> TrainSettings:
        out = copy.deepcopy(self)
        out.batch_size = out.batch_size or DEFAULT_BATCH[out.model]
        out.lr = out.lr or DEFAULT_LR[out.model]
        out.threads = out.threads or DEFAULT_THREADS
        return out


@dataclass
class TrainResult:
    model: torch.nn.Module
    config: dict[str, Any]
    curve: list[dict[str, Any]]
    metrics: dict[str, Any]
    stop_reason: str


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError("--device cuda: no CUDA device is available to torch; use --device cpu")
    if name not in ("cpu", "cuda"):
        raise DeviceError(f"--device {name}: expected cpu or cuda")
    return torch.device(name)


def score_split(model: torch.nn.Module, rows: Rows, split: str, euler: str) -> dict[str, Any]:
    """Accuracy of ``model`` on the scored rows of one split (the numbers metrics.json holds)."""
    sub = rows.take(np.flatnonzero(rows.split == split))
    idx = eval_rows(sub, split, model.window)
    if len(idx) == 0:
        return {"frames": 0}
    pred = predict_rows(model, sub, sub.segment, rows_wanted=idx)
    return accuracy(pred.rotation[idx], sub.rotation[idx].astype(np.float64), sub.q[idx], euler)


def _val_rmse(model: torch.nn.Module, rows: Rows, euler: str) -> tuple[float, float]:
    acc = score_split(model, rows, "val", euler)
    if not acc["frames"]:
        return math.nan, math.nan
    return acc["geodesic_deg"]["rmse"], acc["geodesic_deg"]["median"]


def _joint_info(ds: Dataset) -> dict[str, Any]:
    joint = ds.info.get("joint")
    if isinstance(joint, dict):
        return {"name": joint.get("name"), "id": joint.get("id"), "euler": ds.euler}
    try:
        j = ds.rig.joint
        return {"name": j.name, "id": j.id, "euler": j.euler}
    except Exception:  # a dataset without a rig still trains; the joint is then unnamed
        return {"name": None, "id": None, "euler": ds.euler}


def train_model(
    ds: Dataset, out_dir: str | Path, settings: TrainSettings, *, progress: bool = True
) -> TrainResult:
    """Train one model on ``ds`` into ``out_dir``; returns the best model and its metrics."""
    settings.check()
    st = settings.resolved()
    out_dir = Path(out_dir)
    device = _device(st.device)
    torch.set_num_threads(st.threads)
    torch.manual_seed(st.seed)
    rng = np.random.default_rng(st.seed)

    rows = rows_from_dataset(ds)
    norm = Normalisation.from_dataset(ds)
    euler = ds.euler
    model = build_model(st.model, ds.sensor_count, norm, **st.arch).to(device)
    window = model.window
    if st.model == "dvbf":
        n_train = len(chunk_starts(rows, "train", st.chunk, np.random.default_rng(0)))
        what = f"chunks of {st.chunk} rows"
    else:
        n_train = len(window_ends(rows, "train", window))
        what = f"windows of {window} rows with valid ground truth"
    if n_train == 0:
        raise DatasetError(
            f"the train split holds no {what}; record a longer session or re-split", path=ds.path
        )
    if len(eval_rows(rows, "val", window)) == 0:
        raise DatasetError(
            "the val split holds no rows with valid ground truth; re-split the dataset",
            path=ds.path,
        )

    t = {
        k: torch.from_numpy(np.ascontiguousarray(getattr(rows, k))).to(device)
        for k in ("field_mT", "ok", "target", "rotation", "gt_valid")
    }
    opt = torch.optim.Adam(model.parameters(), lr=st.lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, mode="min", factor=0.5, patience=st.lr_patience
    )

    base_config: dict[str, Any] = {
        "sensor_count": ds.sensor_count,
        "normalisation": norm.to_dict(),
        "euler": euler,
        "joint": _joint_info(ds),
        "inputs": {
            "field": "mT per sensor axis, NaN = missing",
            "ok": "mag_s{k}_ok & finite",
            "control": "target_q0..2 (DVBF only)",
            "features": "normalised field (0 where unusable) + ok flags",
        },
        "output": (
            "6D rotation: first two columns of R, [R00,R10,R20,R01,R11,R21]; Gram-Schmidt to SO(3)"
        ),
        "dataset": {
            "path": str(ds.path),
            "fingerprint": ds.fingerprint,
            "rows": ds.info.get("row_counts"),
        },
        "training": asdict(st),
    }

    curve: list[dict[str, Any]] = []
    best = {"rmse": math.inf, "epoch": 0, "state": None}
    stop_reason = "max-epochs"
    step = 0
    beta = math.nan
    t0 = time.monotonic()
    deadline = t0 + st.max_minutes * 60 if st.max_minutes else math.inf
    label = f"train {st.model}"
    with EpochProgress(st.epochs, label, enabled=progress) as bar:
        try:
            for epoch in range(1, st.epochs + 1):
                model.train()
                losses: list[float] = []
                if st.model == "dvbf":
                    starts = rng.permutation(chunk_starts(rows, "train", st.chunk, rng))
                    batches = [
                        starts[i : i + st.batch_size] for i in range(0, len(starts), st.batch_size)
                    ]
                else:
                    ends = rng.permutation(window_ends(rows, "train", window))
                    batches = [
                        ends[i : i + st.batch_size] for i in range(0, len(ends), st.batch_size)
                    ]
                if st.steps_per_epoch:
                    batches = batches[: st.steps_per_epoch]
                for b in batches:
                    if time.monotonic() > deadline:
                        break
                    if st.model == "dvbf":
                        idx = torch.from_numpy(b[:, None] + np.arange(st.chunk)[None]).to(device)
                        field, corrupted = _augment(t["field_mT"][idx], st)
                        beta = min(1.0, 0.01 + step / max(st.kl_anneal_steps, 1))
                        out = model.loss(
                            field,
                            t["ok"][idx],
                            t["target"][idx],
                            t["rotation"][idx],
                            t["gt_valid"][idx],
                            beta=beta,
                            alpha=st.alpha,
                            flag_dropout=st.flag_dropout,
                            corrupted=corrupted,
                        )
                        loss = out["loss"]
                    else:
                        idx = torch.from_numpy(b[:, None] + np.arange(-window + 1, 1)[None]).to(
                            device
                        )
                        ok = t["ok"][idx]
                        if st.flag_dropout > 0:
                            ok = ok & (torch.rand(ok.shape, device=device) >= st.flag_dropout)
                        field, _ = _augment(t["field_mT"][idx], st)
                        r_hat = sixd_to_matrix(model(field, ok))
                        # b holds only rows with valid gt (window_ends),
                        # so every term is a real target
                        loss = chordal_loss(r_hat, t["rotation"][idx[:, -1]]).mean()
                    if st.max_minutes:
                        # a known budget: cosine-anneal the learning rate over wall time, so the
                        # last minutes refine instead of bouncing at the initial rate
                        frac = min(1.0, (time.monotonic() - t0) / (st.max_minutes * 60))
                        lr_now = st.lr * (
                            st.lr_final + (1 - st.lr_final) * 0.5 * (1 + math.cos(math.pi * frac))
                        )
                        for group in opt.param_groups:
                            group["lr"] = lr_now
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), st.grad_clip)
                    opt.step()
                    losses.append(float(loss.detach()))
                    step += 1
                val_rmse, val_median = _val_rmse(model, rows, euler)
                if math.isfinite(val_rmse) and not st.max_minutes:
                    sched.step(val_rmse)
                improved = math.isfinite(val_rmse) and val_rmse < best["rmse"]
                if improved:
                    best.update(rmse=val_rmse, epoch=epoch, state=copy.deepcopy(model.state_dict()))
                    md.save_model(
                        out_dir,
                        _cpu(model),
                        {
                            **base_config,
                            "best_epoch": epoch,
                            "best_val_geodesic_rmse_deg": val_rmse,
                        },
                    )
                    model.to(device)
                elapsed = time.monotonic() - t0
                row = {
                    "epoch": epoch,
                    "steps": step,
                    "train_loss": float(np.mean(losses)) if losses else math.nan,
                    "val_rmse_deg": val_rmse,
                    "val_median_deg": val_median,
                    "best_val_rmse_deg": best["rmse"],
                    "lr": opt.param_groups[0]["lr"],
                    "beta": beta,
                    "elapsed_s": elapsed,
                    "improved": improved,
                }
                curve.append(row)
                _write_curve(out_dir / md.CURVE, curve)
                bar.update(epoch, row)
                if time.monotonic() > deadline:
                    stop_reason = "time-limit"
                    break
                if epoch - best["epoch"] >= st.patience:
                    stop_reason = "early-stop"
                    break
        except KeyboardInterrupt:
            stop_reason = "interrupted"
            bar.note("interrupted: keeping the best checkpoint so far")
    if best["state"] is None:
        if stop_reason == "interrupted":
            raise KeyboardInterrupt
        raise DatasetError(
            "validation error never became finite; check the dataset's val split", path=ds.path
        )
    model.load_state_dict(best["state"])
    model = _cpu(model).eval()
    train_s = time.monotonic() - t0
    metrics = {
        "model": st.model,
        "stop_reason": stop_reason,
        "best_epoch": best["epoch"],
        "epochs_run": len(curve),
        "steps": step,
        "train_seconds": train_s,
        "dataset_fingerprint": ds.fingerprint,
        "val": score_split(model, rows, "val", euler),
        "test": score_split(model, rows, "test", euler),
    }
    config = {
        **base_config,
        "best_epoch": best["epoch"],
        "best_val_geodesic_rmse_deg": best["rmse"],
        "stop_reason": stop_reason,
        "train_seconds": train_s,
    }
    md.save_model(out_dir, model, config)
    md.write_json(out_dir / md.METRICS, metrics)
    return TrainResult(model, md.read_config(out_dir), curve, metrics, stop_reason)


def _augment(field: torch.Tensor, st: TrainSettings) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Inject unflagged single-reading jumps (``augment_spikes``) into a batch of raw readings."""
    if st.augment_spikes <= 0:
        return field, None
    hit = torch.rand(field.shape[:-1], device=field.device) < st.augment_spikes
    direction = torch.randn(field.shape, device=field.device)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    size = st.spike_mT * (0.5 + torch.rand(field.shape[:-1], device=field.device))
    return field + (hit * size).unsqueeze(-1) * direction, hit


def _cpu(model: torch.nn.Module) -> torch.nn.Module:
    return model.to("cpu")


def _write_curve(path: Path, curve: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(curve[0]))
        w.writeheader()
        w.writerows(curve)
    tmp.replace(path)
