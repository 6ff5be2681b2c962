"""Cleaning that learns from the log: per sensor and axis step, noise floor and update rate.

Placeholder for the learned figures: until cleaning learns them, the figures are the rig's
step (``lsb_mT``), a noise floor of ``step / sqrt(12)`` (the quantisation error alone) and the
rig's rate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from joint_calib.collect.log_format import (
    TOPIC_JOINT_ORIENTATION,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    Log,
)

from .health import MagneticFlags, magnetic_flags

NO_RUN = np.iinfo(np.int64).max
"""A frozen-run threshold that never fires (the sensor has counters, or repeats are not judged)."""


@dataclass(frozen=True)
class HealthSettings:
    """Thresholds of the cleaning (the rig's ``[health]`` table)."""

    @classmethod
    def of_log(cls, log: Log) -> HealthSettings:
        return cls()


@dataclass
class SensorFigures:
    """Per sensor and axis: quantisation step and noise floor (mT), update rate (Hz)."""

    step_mT: np.ndarray  # (S, 3)
    noise_mT: np.ndarray  # (S, 3)
    rate_hz: np.ndarray  # (S, 3)
    source: str  # "learned" or where the figures came from
    frozen_run: np.ndarray | None = None  # (S,) shortest implausible run of repeats
    missing: np.ndarray | None = None  # (S,) bool: the sensor is dead in this data

    @property
    def sensor_count(self) -> int:
        return int(self.step_mT.shape[0])

    @classmethod
    def from_rig_facts(
        cls, sensor_count: int, lsb_mT: float, rate_hz: float | None, source: str
    ) -> SensorFigures:
        step = np.full((sensor_count, 3), float(lsb_mT))
        return cls(
            step_mT=step,
            noise_mT=step / np.sqrt(12.0),
            rate_hz=np.full((sensor_count, 3), float(rate_hz) if rate_hz else np.nan),
            source=source,
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "source": self.source,
            "step_mT": np.round(self.step_mT, 6).tolist(),
            "noise_mT": np.round(self.noise_mT, 6).tolist(),
            "rate_hz": np.round(self.rate_hz, 4).tolist(),
        }
        if self.frozen_run is not None:
            out["frozen_run"] = [None if v >= NO_RUN else int(v) for v in self.frozen_run]
        if self.missing is not None:
            out["missing"] = [bool(v) for v in self.missing]
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorFigures:
        def arr(key: str) -> np.ndarray:
            return np.asarray(
                [[np.nan if v is None else float(v) for v in row] for row in d[key]], np.float64
            ).reshape(-1, 3)

        fr = d.get("frozen_run")
        miss = d.get("missing")
        return cls(
            step_mT=arr("step_mT"),
            noise_mT=arr("noise_mT"),
            rate_hz=arr("rate_hz"),
            source=str(d.get("source", "")),
            frozen_run=None
            if fr is None
            else np.array([NO_RUN if v is None else int(v) for v in fr], np.int64),
            missing=None if miss is None else np.asarray(miss, bool),
        )


def combine_figures(figures: list[SensorFigures]) -> SensorFigures:
    """Several logs' figures as one: the median per sensor and axis; a sensor is missing only
    where it was missing in every log; the longest frozen-run threshold (the most cautious)."""
    if len(figures) == 1:
        return figures[0]

    def med(key: str) -> np.ndarray:
        import warnings

        stack = np.stack([getattr(f, key) for f in figures])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a sensor unknown in every log: NaN
            return np.nanmedian(stack, axis=0)

    runs = [f.frozen_run for f in figures if f.frozen_run is not None]
    miss = [f.missing for f in figures if f.missing is not None]
    return SensorFigures(
        step_mT=med("step_mT"),
        noise_mT=med("noise_mT"),
        rate_hz=med("rate_hz"),
        source=f"median over {len(figures)} logs of: {figures[0].source}",
        frozen_run=np.max(np.stack(runs), axis=0) if runs else None,
        missing=np.all(np.stack(miss), axis=0) if miss else None,
    )


@dataclass
class Cleaning:
    """The flags of one log's readings, what cleaning learned, and the thresholds it used."""

    flags: MagneticFlags
    figures: SensorFigures
    thresholds: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """Per sensor: learned figures, thresholds, flag counts (``info``, ``meta/info.json``)."""
        return {
            "figures": self.figures.to_dict(),
            "thresholds": self.thresholds,
            "flags": self.flags.counts(),
        }


def clean_readings(
    t_ns: np.ndarray,
    field_mT: np.ndarray,
    status: np.ndarray,
    frame_counter: np.ndarray | None,
    *,
    speed: np.ndarray | None,
    facts: Any,
    settings: HealthSettings,
) -> Cleaning:
    """Flag every reading (``(N, S, 3)`` field in sample-time order)."""
    flags = magnetic_flags(
        field_mT, status, frame_counter, range_mT=facts.range_mT, lsb_mT=facts.lsb_mT
    )
    figures = SensorFigures.from_rig_facts(
        field_mT.shape[1], facts.lsb_mT, facts.rate_hz, f"{facts.source}: step = lsb_mT"
    )
    return Cleaning(flags, figures, {})


# ---- how fast the joint moves --------------------------------------------------------------


def joint_speed(log: Log, t_ns: np.ndarray) -> np.ndarray | None:
    """The joint's angular speed (rad/s) at each time, from what the log has: the trackers'
    relative orientation, else ``/joint/orientation``, else the commanded targets; ``None`` if
    it has none of them. Times are on the sensors' clock; the streams' clock offsets (tens of ms)
    do not matter at the 0.2 s smoothing used here."""
    from scipy.spatial.transform import Rotation

    t_ns = np.asarray(t_ns, np.int64)
    rel = log.streams.get(TOPIC_TRACKER_RELATIVE)
    if rel is not None and len(rel) > 2:
        valid = _finite_unit(rel["quat"])
        st = log.streams.get(TOPIC_TRACKER_STATE)
        if st is not None and len(st) == len(rel) and "relative_valid" in st.columns:
            valid &= np.asarray(st["relative_valid"], bool)
        if valid.sum() > 2:
            return _rotation_speed(rel.publish_time_ns[valid], rel["quat"][valid], t_ns, Rotation)
    jo = log.streams.get(TOPIC_JOINT_ORIENTATION)
    if jo is not None and len(jo) > 2:
        valid = _finite_unit(jo["quat"]) & np.asarray(jo.columns.get("valid", True), bool)
        if valid.sum() > 2:
            return _rotation_speed(jo.publish_time_ns[valid], jo["quat"][valid], t_ns, Rotation)
    tg = log.streams.get(TOPIC_TARGET)
    if tg is not None and len(tg) > 2:
        q = np.asarray(tg["q"], np.float64)
        good = np.isfinite(q).all(axis=1)
        if good.sum() > 2:
            return _vector_speed(tg.publish_time_ns[good], q[good], t_ns)
    return None


SPEED_SMOOTH_S = 0.2


def _finite_unit(quat: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(np.asarray(quat, np.float64), axis=1)
    return np.isfinite(norm) & (np.abs(norm - 1) < 1e-3)


def _rotation_speed(t: np.ndarray, quat: np.ndarray, t_query: np.ndarray, rotation) -> np.ndarray:
    order, keep = _sorted_unique(t)
    t, quat = np.asarray(t, np.int64)[order][keep], np.asarray(quat)[order][keep]
    r = rotation.from_quat(quat)
    ang = (r[:-1].inv() * r[1:]).magnitude()
    return _smoothed_rate(t, ang, t_query)


def _vector_speed(t: np.ndarray, q: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    order, keep = _sorted_unique(t)
    t, q = np.asarray(t, np.int64)[order][keep], q[order][keep]
    return _smoothed_rate(t, np.linalg.norm(np.diff(q, axis=0), axis=1), t_query)


def _sorted_unique(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(np.asarray(t, np.int64), kind="stable")
    ts = np.asarray(t, np.int64)[order]
    return order, np.r_[True, np.diff(ts) > 0]


def _smoothed_rate(t: np.ndarray, step: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Distance covered per second over a centred :data:`SPEED_SMOOTH_S` window, at ``t_query``:
    the cumulative distance's difference across the window (no per-sample loop, and a gap
    longer than the window shows as no motion, not as a jump)."""
    dt = np.diff(t).astype(np.float64) / 1e9
    step = np.where(dt <= SPEED_SMOOTH_S, step, 0.0)  # no distance across gaps
    cum = np.r_[0.0, np.cumsum(step)]
    half = int(SPEED_SMOOTH_S * 1e9 / 2)
    lo = np.interp((t_query - half).astype(np.float64), t.astype(np.float64), cum)
    hi = np.interp((t_query + half).astype(np.float64), t.astype(np.float64), cum)
    return (hi - lo) / SPEED_SMOOTH_S
