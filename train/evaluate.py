"""Evaluation: accuracy on valid frames, robustness to injected sensor faults, speed.

Accuracy — on the scored rows of a split (valid ground truth, past each segment's warm-up; the
same rows for every model): MSE in rad² per Euler angle and combined (the paper's "MSE"), RMSE in
degrees, geodesic angle error in degrees (RMSE, mean, median, p95, max).

Robustness — the same split with corruption injected into the raw readings, one event at a time,
events far enough apart not to interact (``EVENT_SPACING_S``). Kinds:

* ``spike`` — one sample of one sensor jumps by ``spike_mT`` in a random direction (the paper's
  jump; the simulator's ``spike_size_mT``). Not flagged: what a model does when a flagger misses it.
* ``frozen`` — one sensor repeats its reading for 0.2–2 s (the hang-up users report). Not flagged.
* ``error_value`` — one sensor reads its error value (TLE493D: -266.24 mT) on every axis for
  0.3 s, flagged as the driver flags it (``ok = False``).

Per event: the peak geodesic deviation of the corrupted run's output from the clean run's output
over the event and ``EVENT_HORIZON_S`` after it, and the mean error increase over that stretch.
Events depend only on the rows and the seed, never on the model, so two models see the same ones
and their ratio (the paper's claim: DVBF spikes less than LSTM) is a number.

Speed — streaming one reading at a time through :class:`joint_calib.train.streaming.JointEstimator`
on one CPU thread (p50/p99/max latency, sustained rate), and batch throughput on one thread.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from joint_calib.rotations import geodesic_angle_matrix
from joint_calib.sensors import DEFAULT_VARIANT

from .data import Rows, position_in_run
from .inference import predict_rows
from .metrics import EVAL_WARMUP, accuracy, eval_rows
from .model_config import ModelConfig
from .registry import family_of
from .streaming import JointEstimator

ERROR_VALUE_MT = DEFAULT_VARIANT.error_value_mT()  # -2048 LSB × 0.13 mT/LSB on every axis
DEFAULT_SPIKE_MT = 20.0  # the simulator's default spike_size_mT
EVENT_HORIZON_S = 1.0
EVENT_SPACING_S = 3.0
FROZEN_S = (0.2, 2.0)
ERROR_VALUE_S = 0.3
KINDS = ("spike", "frozen", "error_value")


@dataclass
class Event:
    kind: str
    row: int  # first corrupted row (index into the split's rows)
    length: int  # corrupted rows
    sensor: int


def _rate_hz(rows: Rows) -> float:
    dt = np.diff(rows.timestamp)
    same = np.diff(rows.segment) == 0
    good = dt[same & (dt > 0)]
    return float(1.0 / np.median(good)) if len(good) else 65.0


def plan_events(rows: Rows, split: str, kind: str, count: int, seed: int) -> list[Event]:
    """Choose ``count`` events of ``kind`` in the scored rows of ``split``, deterministically."""
    rate = _rate_hz(rows)
    horizon = int(round(EVENT_HORIZON_S * rate))
    spacing = int(round(EVENT_SPACING_S * rate))
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    max_len = {
        "spike": 1,
        "frozen": int(round(FROZEN_S[1] * rate)),
        "error_value": int(round(ERROR_VALUE_S * rate)),
    }[kind]
    cand = eval_rows(rows, split, EVAL_WARMUP + 1)
    # room after the event inside the same segment
    seg = rows.segment
    seg_end = np.searchsorted(seg, seg, side="right")
    cand = cand[seg_end[cand] - cand > max_len + horizon]
    events: list[Event] = []
    taken: list[int] = []
    for r in rng.permutation(cand):
        if len(events) >= count:
            break
        if any(abs(int(r) - t) < spacing for t in taken):
            continue
        if kind == "frozen":
            length = int(round(rng.uniform(*FROZEN_S) * rate))
        else:
            length = max_len
        events.append(Event(kind, int(r), max(length, 1), int(rng.integers(rows.sensor_count))))
        taken.append(int(r))
    return sorted(events, key=lambda e: e.row)


def inject(rows: Rows, events: list[Event], spike_mT: float, seed: int) -> Rows:
    """A copy of ``rows`` with the events' corruption in the raw readings (and flags)."""
    field = rows.field_mT.copy()
    ok = rows.ok.copy()
    rng = np.random.default_rng(seed)
    for e in events:
        sl = slice(e.row, e.row + e.length)
        if e.kind == "spike":
            d = rng.normal(size=3)
            field[e.row, e.sensor] += (spike_mT * d / np.linalg.norm(d)).astype(np.float32)
        elif e.kind == "frozen":
            field[sl, e.sensor] = field[e.row - 1, e.sensor]
            ok[sl, e.sensor] = ok[e.row - 1, e.sensor]
        else:
            field[sl, e.sensor] = ERROR_VALUE_MT
            ok[sl, e.sensor] = False
    return rows.with_field(field, ok)


def robustness(
    model: Any,
    rows: Rows,
    split: str,
    *,
    events_per_kind: int = 20,
    seed: int = 0,
    spike_mT: float = DEFAULT_SPIKE_MT,
    clean_rotation: np.ndarray | None = None,
    step: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Injected-fault figures on ``rows`` (already restricted to ``split``)."""
    rate = _rate_hz(rows)
    horizon = int(round(EVENT_HORIZON_S * rate))
    scored = eval_rows(rows, split, EVAL_WARMUP + 1)
    clean = (
        clean_rotation
        if clean_rotation is not None
        else predict_rows(model, rows, rows.segment).rotation
    )
    truth = rows.rotation.astype(np.float64)
    err_clean = np.degrees(geodesic_angle_matrix(clean, truth))
    out: dict[str, Any] = {"spike_mT": spike_mT, "horizon_s": EVENT_HORIZON_S, "seed": seed}
    for kind in KINDS:
        if step is not None:
            step(f"robustness: {kind.replace('_', ' ')}")
        events = plan_events(rows, split, kind, events_per_kind, seed)
        if not events:
            out[kind] = {"events": 0}
            continue
        bad = inject(rows, events, spike_mT, seed)
        pred = predict_rows(model, bad, bad.segment).rotation
        dev = np.degrees(geodesic_angle_matrix(pred, clean))
        err = np.degrees(geodesic_angle_matrix(pred, truth))
        peaks, incs = [], []
        for e in events:
            sl = slice(e.row, e.row + e.length + horizon)
            peaks.append(float(dev[sl].max()))
            v = rows.gt_valid[sl]
            incs.append(float((err[sl][v] - err_clean[sl][v]).mean()) if v.any() else float("nan"))
        peaks_a = np.array(peaks)
        out[kind] = {
            "events": len(events),
            "peak_deviation_deg": {
                "mean": float(peaks_a.mean()),
                "median": float(np.median(peaks_a)),
                "max": float(peaks_a.max()),
            },
            "event_error_increase_deg": float(np.nanmean(incs)),
            "split_error_increase_deg": float(err[scored].mean() - err_clean[scored].mean()),
            "peaks_deg": peaks,
        }
    return out


def speed(
    model: Any,
    config: ModelConfig,
    rows: Rows,
    *,
    readings: int = 3000,
    warmup: int = 200,
    backend: str = "numpy",
) -> dict[str, Any]:
    """Streaming latency on one CPU thread, and one-thread batch throughput."""
    threads = torch.get_num_threads()
    try:
        est = JointEstimator(model, config, threads=1, backend=backend)
        n = len(rows)
        idx = np.arange(readings + warmup) % max(n, 1)
        field, ok, target = rows.field_mT[idx], rows.ok[idx], rows.target[idx]
        lat = np.empty(readings)
        for i in range(warmup):
            est.update(field[i], ok[i], target[i])
        t_all = time.perf_counter()
        for j in range(readings):
            i = warmup + j
            t = time.perf_counter()
            est.update(field[i], ok[i], target[i])
            lat[j] = time.perf_counter() - t
        total = time.perf_counter() - t_all
        t = time.perf_counter()
        predict_rows(model, rows, rows.segment)
        batch_s = time.perf_counter() - t
    finally:
        torch.set_num_threads(threads)
    return {
        "backend": backend,
        "threads": 1,
        "readings": readings,
        "latency_ms": {
            "p50": float(np.percentile(lat, 50) * 1e3),
            "p99": float(np.percentile(lat, 99) * 1e3),
            "max": float(lat.max() * 1e3),
        },
        "sustained_hz": float(readings / total),
        "batch_readings_per_s": float(len(rows) / batch_s) if batch_s > 0 else float("nan"),
        "batch_rows": len(rows),
    }


def evaluate(
    model: Any,
    config: ModelConfig,
    rows: Rows,
    split: str,
    euler: str,
    *,
    with_robustness: bool = True,
    with_speed: bool = True,
    events_per_kind: int = 20,
    seed: int = 0,
    spike_mT: float = DEFAULT_SPIKE_MT,
    speed_readings: int = 3000,
    step: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """All figures for one model on one split of ``rows`` (all dataset rows); ``step`` hears
    each stage's name as it starts (progress)."""
    step = step or (lambda what: None)
    step("accuracy")
    sub = rows.take(np.flatnonzero(rows.split == split))
    idx = eval_rows(sub, split, EVAL_WARMUP + 1)
    out: dict[str, Any] = {"model": model.kind, "split": split}
    if len(idx) == 0:
        out["accuracy"] = {"frames": 0}
        return out
    pred = predict_rows(model, sub, sub.segment)
    out["accuracy"] = accuracy(
        pred.rotation[idx], sub.rotation[idx].astype(np.float64), sub.q[idx], euler
    )
    if family_of(model).has_uncertainty:
        std = pred.std[idx]
        std = np.where(np.isinf(std), np.nan, std)  # no usable sensor: no spread to average
        out["accuracy"]["pred_std_deg"] = {
            "mean": float(np.degrees(np.nanmean(std))),
            "median": float(np.degrees(np.nanmedian(std))),
        }
    out["accuracy"]["segments"] = int(len(np.unique(sub.segment)))
    out["accuracy"]["warmup_frames"] = int(
        np.count_nonzero(position_in_run(sub.segment) < EVAL_WARMUP)
    )
    if with_robustness:
        out["robustness"] = robustness(
            model,
            sub,
            split,
            events_per_kind=events_per_kind,
            seed=seed,
            spike_mT=spike_mT,
            clean_rotation=pred.rotation,
            step=step,
        )
    if with_speed:
        step("streaming speed")
        out["speed"] = speed(model, config, sub, readings=speed_readings)
    return out


def peak_ratio(
    a: dict[str, Any], b: dict[str, Any], kind: str = "spike"
) -> dict[str, float] | None:
    """``a``'s peak deviation over ``b``'s on the same events (mean of peaks, median per event)."""
    ra, rb = a.get("robustness", {}).get(kind), b.get("robustness", {}).get(kind)
    if not ra or not rb or not ra.get("events") or ra["events"] != rb["events"]:
        return None
    pa, pb = np.array(ra["peaks_deg"]), np.array(rb["peaks_deg"])
    with np.errstate(divide="ignore", invalid="ignore"):
        per = pa / pb
    return {
        "mean_peak_ratio": float(pa.mean() / pb.mean()) if pb.mean() > 0 else float("nan"),
        "median_event_ratio": float(np.nanmedian(per)),
        "events": int(len(pa)),
    }
