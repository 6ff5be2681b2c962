"""Cleaning that learns from the log: what a sensor's readings look like, then what is a fault.

Real sensors differ from any simulator: another part, another readout mode, other noise, another
delivery rate. So ``calibrate`` first learns, per sensor and axis, from the log itself:

* the **quantisation step**: readings of a quantised sensor differ by whole steps, so the step is
  the smallest change between consecutive readings, confirmed when (almost) every change is a
  whole multiple of it; a sensor whose changes are not is "unquantised" (step 0);
* the **noise floor**: the spread of second differences in the stillest tenth of the log (the
  joint's speed from trackers or targets), ``sqrt(mean((Δ²x)²) / 6)``, never below the
  quantisation error ``step / sqrt(12)``;
* the **update rate**: new conversions per second, from the frame counter where the sensor has
  one, else per axis the changes per second while the joint moves fastest (a lower bound).

Every threshold then scales with what was learned; none is a constant of our simulator:

* ``missing``: NaN, the driver's missing bit, or a sensor whose reading is (almost) constant over
  the whole log while it is all zero or other sensors change (a dead sensor); per axis, an axis
  whose reading is (almost) constant (zero included) while its sensor's other axes change (a
  dead axis: that axis is missing, and so the sensor's reading, which models take whole);
* ``error_value``: every axis at the part's error code for the log's step and readout mode (and
  for a part whose step matches the learned one), or the driver's error bit;
* ``saturated``: an axis at ±range, or the driver's bit;
* ``frozen``: where the sensors count their conversions, a counter that did not advance (or the
  driver's bit). Without counters, a run of identical readings that is implausible given the
  learned step and noise: how long genuine runs get and how they end (one level crossing) is
  learned from the sensor's own runs, separately while the joint moves and while it is still
  (the stillest tenth of the log), and a run is frozen when its length together with the jump at
  its end (a frozen sensor catches up with the field) is less likely than the false-alarm budget
  allows (``frozen_false_runs`` expected false runs per sensor and log; :func:`frozen_runs`). At
  1.56 mT steps a joint repeats readings often, so runs must be long or end in a jump; at 0.13 mT
  with 0.1 mT noise they need not be. A run's first reading is the last good one;
* ``spike``: a jump out and back, or a robust outlier (Hampel) against the local scale, never
  smaller than ``spike_min_steps`` learned steps nor ``spike_sigmas`` noise floors
  (:func:`~joint_calib.calibrate.health.spike_flags`).

The rig's ``[health]`` table overrides any learned figure or threshold (:class:`HealthSettings`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from joint_calib import sensors
from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    Log,
)
from joint_calib.rotations import compose

from .health import (
    FLAG_DRIVER,
    FLAG_ERROR_VALUE,
    FLAG_FROZEN,
    FLAG_MISSING,
    FLAG_SATURATED,
    FLAG_SPIKE,
    KNOWN_STATUS,
    MagneticFlags,
    spike_flags,
)
from .settings import HealthSettings, SensorFacts

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

NO_RUN = np.iinfo(np.int64).max
"""A frozen-run threshold that never fires (the sensor has counters, or repeats are not judged)."""
STILL_FRACTION = 0.1
"""The stillest tenth of a log is where the noise floor is measured."""
STEP_MULTIPLE_SHARE = 0.9
"""A sensor is quantised when at least this share of its changes are whole steps (within 5 %)."""
MIN_CHANGES = 20
"""Fewer changes than this on an axis (a dead or constant one) leave its step unknown."""
SPIKE_SCALE_S = 1.0
"""The local robust scale of the spike test is taken over about this long."""


@dataclass
class SensorFigures:
    """Per sensor and axis: quantisation step and noise floor (mT), update rate (Hz)."""

    step_mT: np.ndarray  # (S, 3); 0 where the readings are not quantised
    noise_mT: np.ndarray  # (S, 3)
    rate_hz: np.ndarray  # (S, 3)
    source: str  # "learned from the log" or where the figures came from
    frozen_run: np.ndarray | None = None  # (S,) shortest implausible run of identical readings
    missing: np.ndarray | None = None  # (S,) bool: the sensor is dead in this data
    missing_axes: np.ndarray | None = None  # (S, 3) bool: a dead axis of a live sensor

    @property
    def unusable(self) -> np.ndarray | None:
        """``(S,)`` bool: sensors whose readings are missing throughout (dead, or with a dead
        axis), what the live check flags missing on every reading."""
        if self.missing is None and self.missing_axes is None:
            return None
        dead = np.zeros(self.sensor_count, bool) if self.missing is None else self.missing
        if self.missing_axes is not None:
            dead = dead | np.asarray(self.missing_axes, bool).any(axis=1)
        return dead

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
        if self.missing_axes is not None:
            out["missing_axes"] = np.asarray(self.missing_axes, bool).tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorFigures:
        def arr(key: str) -> np.ndarray:
            return np.asarray(
                [[np.nan if v is None else float(v) for v in row] for row in d[key]], np.float64
            ).reshape(-1, 3)

        fr = d.get("frozen_run")
        miss = d.get("missing")
        axes = d.get("missing_axes")
        return cls(
            step_mT=arr("step_mT"),
            noise_mT=arr("noise_mT"),
            rate_hz=arr("rate_hz"),
            source=str(d.get("source", "")),
            frozen_run=None
            if fr is None
            else np.array([NO_RUN if v is None else int(v) for v in fr], np.int64),
            missing=None if miss is None else np.asarray(miss, bool),
            missing_axes=None if axes is None else np.asarray(axes, bool).reshape(-1, 3),
        )


def combine_figures(figures: list[SensorFigures]) -> SensorFigures:
    """Several logs' figures as one: the median per sensor and axis; a sensor is missing only
    where it was missing in every log; the longest frozen-run threshold (the most cautious)."""
    if len(figures) == 1:
        return figures[0]

    def med(key: str) -> np.ndarray:
        stack = np.stack([getattr(f, key) for f in figures])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a sensor unknown in every log: NaN
            return np.nanmedian(stack, axis=0)

    runs = [f.frozen_run for f in figures if f.frozen_run is not None]
    miss = [f.missing for f in figures if f.missing is not None]
    axes = [f.missing_axes for f in figures if f.missing_axes is not None]
    return SensorFigures(
        step_mT=med("step_mT"),
        noise_mT=med("noise_mT"),
        rate_hz=med("rate_hz"),
        source=f"median over {len(figures)} logs of: {figures[0].source}",
        frozen_run=np.max(np.stack(runs), axis=0) if runs else None,
        missing=np.all(np.stack(miss), axis=0) if miss else None,
        missing_axes=np.all(np.stack(axes), axis=0) if axes else None,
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


# ---- learning the figures ---------------------------------------------------------------------


def learn_step(field_mT: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """``(S, 3)`` quantisation step per sensor and axis (0: not quantised, NaN: too few changes).

    The smallest change between consecutive usable readings, accepted as the step when at least
    :data:`STEP_MULTIPLE_SHARE` of all changes are whole multiples of it (within 5 %).
    """
    n, s, _ = field_mT.shape
    out = np.full((s, 3), np.nan)
    both = usable[1:] & usable[:-1]
    d = np.abs(np.diff(field_mT.astype(np.float64), axis=0))
    for k in range(s):
        for a in range(3):
            dk = d[both[:, k], k, a]
            col = np.abs(field_mT[:, k, a])
            scale = float(np.nanmax(col)) if np.isfinite(col).any() else 0.0
            dk = dk[np.isfinite(dk) & (dk > max(1e-6 * scale, 1e-9))]  # float32 rounding
            if len(dk) < MIN_CHANGES:
                continue
            step = float(dk.min())
            r = dk / step
            whole = np.abs(r - np.round(r)) < 0.05
            if whole.mean() >= STEP_MULTIPLE_SHARE:
                # refine on the one-step changes (the minimum alone carries float32 rounding)
                out[k, a] = float(np.median(dk[whole & (np.round(r) == 1)]))
            else:
                out[k, a] = 0.0
    return out


def still_mask(speed: np.ndarray, fraction: float = STILL_FRACTION) -> np.ndarray:
    """The stillest ``fraction`` of the readings (by the joint's speed)."""
    if len(speed) == 0:
        return np.zeros(0, bool)
    return speed <= np.quantile(speed, fraction)


def learn_noise(
    field_mT: np.ndarray, usable: np.ndarray, still: np.ndarray, step: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(noise floor, observed)`` ``(S, 3)``: the observed noise in still stretches from second
    differences, ``sqrt(mean(Δ²x)² / 6)`` (white noise; a slow drift or a steady motion cancels;
    the top percent trimmed: a spike is not noise), and the floor ``max(observed, step/sqrt(12))``
    (below that the quantisation error dominates)."""
    s = field_mT.shape[1]
    ok = usable & still[:, None]
    three = ok[2:] & ok[1:-1] & ok[:-2]
    x = field_mT.astype(np.float64)
    d2 = x[2:] - 2 * x[1:-1] + x[:-2]
    observed = np.full((s, 3), np.nan)
    for k in range(s):
        dk = d2[three[:, k], k, :]
        if len(dk) < MIN_CHANGES:
            continue
        sq = dk * dk
        cut = np.quantile(sq, 0.99, axis=0)
        trimmed = np.where(sq <= cut, sq, np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an axis with nothing left: NaN
            observed[k] = np.sqrt(np.nanmean(trimmed, axis=0) / 6)
    floor = np.fmax(observed, np.nan_to_num(step, nan=0.0) / np.sqrt(12.0))
    return floor, observed


def learn_rate(
    t_ns: np.ndarray,
    field_mT: np.ndarray,
    usable: np.ndarray,
    frame_counter: np.ndarray | None,
    speed: np.ndarray,
) -> np.ndarray:
    """``(S, 3)`` updates per second: counter advances per second where counters exist, else per
    axis the changes per second in the fastest fifth of the log (a lower bound)."""
    n, s, _ = field_mT.shape
    out = np.full((s, 3), np.nan)
    if n < 2:
        return out
    dt = np.diff(t_ns).astype(np.float64) / 1e9
    if frame_counter is not None:
        span = float(t_ns[-1] - t_ns[0]) / 1e9
        adv = (np.diff(frame_counter.astype(np.int64), axis=0) != 0) & usable[1:] & usable[:-1]
        if span > 0:
            out[:] = (adv.sum(axis=0) / span)[:, None]
        return out
    fast = speed[1:] >= np.quantile(speed, 0.8)
    both = usable[1:] & usable[:-1] & fast[:, None]
    changed = np.diff(field_mT.astype(np.float64), axis=0) != 0
    for k in range(s):
        sel = both[:, k]
        time = float(dt[sel].sum())
        if time > 0:
            out[k] = changed[sel, k, :].sum(axis=0) / time
    return out


# ---- the rules ----------------------------------------------------------------------------------


def _has_counter(frame_counter: np.ndarray | None, s: int) -> np.ndarray:
    """Per sensor: do its frame counters count (not absent, not constant over the log)?"""
    if frame_counter is None or len(frame_counter) < 2:
        return np.zeros(s, bool)
    fc = np.asarray(frame_counter)
    return np.any(fc[1:] != fc[:-1], axis=0)


def dead_sensors(
    field_mT: np.ndarray, usable: np.ndarray, fraction: float
) -> tuple[np.ndarray, list[str | None]]:
    """Per sensor: dead (its reading constant over the log while all zero or while another sensor
    changes), and why."""
    n, s, _ = field_mT.shape
    const = np.zeros(s, bool)
    zero = np.zeros(s, bool)
    for k in range(s):
        rows = field_mT[usable[:, k], k, :]
        if len(rows) == 0:
            continue
        # a reading held by more than half the rows is the per-axis median: no sort of rows needed
        top = np.median(rows, axis=0)
        const[k] = np.count_nonzero(np.all(rows == top, axis=1)) >= fraction * len(rows)
        zero[k] = const[k] and bool(np.all(top == 0))
    others_change = np.array([bool(np.any(~const[np.arange(s) != k])) for k in range(s)])
    dead = zero | (const & others_change)
    why: list[str | None] = [
        "reads all zeros"
        if zero[k]
        else "constant over the whole log while other sensors change"
        if dead[k]
        else None
        for k in range(s)
    ]
    return dead, why


def dead_axes(
    field_mT: np.ndarray, usable: np.ndarray, fraction: float, dead: np.ndarray
) -> tuple[np.ndarray, list[str | None]]:
    """``(S, 3)`` bool per axis: dead (one value, zero included, in at least ``fraction`` of the
    sensor's usable readings while another axis of that sensor changes), and why, per sensor.
    Sensors already dead as a whole are left to :func:`dead_sensors`."""
    n, s, _ = field_mT.shape
    out = np.zeros((s, 3), bool)
    why: list[str | None] = [None] * s
    for k in range(s):
        rows = field_mT[usable[:, k], k, :]
        if dead[k] or len(rows) < 2:
            continue
        top = np.median(rows, axis=0)  # a value held by most rows is the median
        held = np.count_nonzero(rows == top[None, :], axis=0) >= fraction * len(rows)
        if held.any() and not held.all():
            out[k] = held
            names = ", ".join(
                f"{a} at {float(top[i]):g} mT" for i, a in enumerate("xyz") if held[i]
            )
            moving = ", ".join(a for i, a in enumerate("xyz") if not held[i])
            why[k] = f"axis {names} in every reading while {moving} change (a dead axis)"
    return out, why


def _error_on_live_axes(
    field_mT: np.ndarray, dead_axes: np.ndarray, codes: list[tuple[float, str]]
) -> np.ndarray:
    """``(N,)`` one sensor's readings at an error code on every axis but its dead ones (the same
    tolerance as :func:`joint_calib.sensors.error_value_mask`: half a step, z by magnitude
    since a driver may negate it)."""
    out = np.zeros(len(field_mT), bool)
    x = np.asarray(field_mT, np.float64)
    for lsb, mode in codes:
        e = sensors.error_value_mT(lsb, mode)  # type: ignore[arg-type]
        with np.errstate(invalid="ignore"):
            near = np.abs(x - e) <= 0.5 * abs(lsb)
            near[:, 2] = np.abs(np.abs(x[:, 2]) - abs(e)) <= 0.5 * abs(lsb)
        out |= (near | dead_axes[None, :]).all(axis=1)
    return out


def saturated_mask(
    field_mT: np.ndarray, range_mT: float, lsb_mT: float, *, per_axis: bool = False
) -> np.ndarray:
    """An axis at the largest code within the range (``floor(range / step)`` steps, within half
    a step): where a saturated sensor sticks. Per reading (any axis), or per axis."""
    with np.errstate(invalid="ignore"):
        at = np.abs(field_mT) >= saturation_level_mT(range_mT, lsb_mT)
    return at if per_axis else np.any(at, axis=-1)


def saturation_level_mT(range_mT: float, lsb_mT: float) -> float:
    """The magnitude from which :func:`saturated_mask` counts an axis as saturated."""
    top = np.floor(range_mT / lsb_mT + 1e-9) * lsb_mT if lsb_mT > 0 else range_mT
    return float(min(top, range_mT) - 0.5 * lsb_mT)


def error_value_candidates(facts: Any, learned_step: float) -> list[tuple[float, str]]:
    """(step, readout mode) pairs whose error code counts as the error value: the log's own, and
    any part's mode whose step is the one the data show (a log whose rig does not say)."""
    out = [(float(facts.lsb_mT), str(facts.mode))]
    if np.isfinite(learned_step) and learned_step > 0:
        for v in sensors.VARIANTS.values():
            for mode, step in v.lsb_mT.items():
                if abs(step / learned_step - 1) < 0.05 and (step, mode) not in out:
                    out.append((step, mode))
    return out


def frozen_runs(
    field_mT: np.ndarray,
    eligible: np.ndarray,
    moving: np.ndarray,
    step_mT: np.ndarray,
    noise_mT: np.ndarray,
    false_runs: float,
) -> tuple[np.ndarray, int, dict[str, Any]]:
    """Frozen readings of one sensor without counters: ``(frozen (N,) bool, shortest run flagged
    on its length alone while the joint moves, what was learned)``.

    A run is a maximal stretch of identical readings (all three axes). A genuine run ends with the
    field crossing one quantisation level (or the noise moving it); a frozen sensor catches up at
    the end with a jump of everything the field did meanwhile. So a run of ``L`` readings ending
    with a jump ``J`` (to the median of the next three readings, in mT) is frozen when
    ``S(L) · P(J) · runs < false_runs``, with both learned from this sensor's own runs, separately
    for runs while the joint moves and while it is still (at coarse steps a still joint repeats
    its reading for seconds; at fine steps with noise it hardly ever does):

    * ``S(L)``, the chance that a genuine run is at least ``L`` long: empirical up to the 99th
      percentile of the run lengths, beyond it a geometric tail fitted between the 90th and 99th
      percentiles (the bulk of the runs, which a few frozen ones do not move);
    * ``P(J)``, the share of runs (of two or more readings) that end with a jump of at least
      ``J``, counting only jumps above the largest of two steps and six noise floors (smaller
      ones are what a level crossing with noise gives: ``P = 1``).
    """
    n = len(field_mT)
    same = np.zeros(n, bool)
    same[1:] = np.all(field_mT[1:] == field_mT[:-1], axis=-1) & eligible[1:] & eligible[:-1]
    start = np.flatnonzero(~same)  # every run starts where a reading differs from the one before
    length = np.diff(np.r_[start, n])
    cum = np.r_[0, np.cumsum(moving.astype(np.int64))]
    run_moving = (cum[start + length] - cum[start]) / length >= 0.5
    # end jump: from the run's value to the median of the next three readings (a spike right
    # after a run is not its end), largest over the axes, in mT
    nxt = np.minimum(start + length, n - 1)
    after = np.stack([field_mT[np.minimum(nxt + j, n - 1)] for j in range(3)])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        jump = np.nanmax(np.abs(np.nanmedian(after, axis=0) - field_mT[start]), axis=-1)
    jump = np.where(start + length < n, np.nan_to_num(jump, nan=0.0), 0.0)
    jump_floor = float(max(2 * np.nanmax(np.nan_to_num(step_mT)), 6 * np.nanmax(noise_mT)))
    frozen = np.zeros(n, bool)
    info: dict[str, Any] = {
        "rule": f"runs of identical readings: S(L) · P(end jump) · runs < {false_runs:g}",
        "end_jump_floor_mT": round(jump_floor, 4),
    }
    min_run = NO_RUN
    for name, in_class in (("moving", run_moving), ("still", ~run_moving)):
        judged = eligible[start] & in_class
        if judged.sum() < MIN_CHANGES:
            info[name] = "not judged: too few runs"
            continue
        hit, class_info, alone = _judge_runs(length, jump, judged, jump_floor, false_runs)
        mark = np.zeros(n + 1, np.int64)
        np.add.at(mark, start[hit] + 1, 1)  # the run's first reading is the last good one
        np.add.at(mark, start[hit] + length[hit], -1)
        frozen |= np.cumsum(mark[:n]) > 0
        info[name] = class_info
        if name == "moving":
            min_run = alone
    return frozen, min_run, info


def _judge_runs(
    length: np.ndarray,
    jump: np.ndarray,
    judged: np.ndarray,
    jump_floor: float,
    false_runs: float,
) -> tuple[np.ndarray, dict[str, Any], int]:
    """The runs of one class that are implausible (see :func:`frozen_runs`)."""
    lj = length[judged]
    l90, l99 = np.percentile(lj, [90, 99])
    share2 = (np.count_nonzero(lj >= 2) + 1) / (len(lj) + 2)
    p_tail = 0.1 ** (1 / (l99 - l90)) if l99 > l90 else share2
    sorted_l = np.sort(lj)

    def survival(ell: np.ndarray) -> np.ndarray:
        emp = 1 - np.searchsorted(sorted_l, ell, side="left") / len(sorted_l)
        tail = 0.01 * p_tail ** np.maximum(ell - l99, 0)
        return np.where(ell <= l99, np.maximum(emp, 0.01), tail)

    long_jumps = np.sort(jump[judged & (length >= 2)])

    def p_jump(j: np.ndarray) -> np.ndarray:
        k = len(long_jumps) - np.searchsorted(long_jumps, j, side="left")
        return np.where(j > jump_floor, (k + 1) / (len(long_jumps) + 2), 1.0)

    runs = int(judged.sum())
    evidence = survival(length.astype(float)) * p_jump(jump) * runs
    hit = judged & (length >= 2) & (evidence < false_runs)
    ells = np.arange(2, int(max(l99, 2)) + 10_000)
    alone = ells[survival(ells.astype(float)) * runs < false_runs]
    min_run = int(alone[0]) if len(alone) else NO_RUN
    return (
        hit,
        {
            "runs": runs,
            "run_length_p90_p99": [float(l90), float(l99)],
            "tail_repeat_probability": round(float(p_tail), 4),
            "min_run_without_jump": None if min_run >= NO_RUN else min_run,
            "flagged_runs": int(hit.sum()),
        },
        min_run,
    )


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
    """Learn the sensors' figures from one log's readings (``(N, S, 3)``, sample-time order) and
    flag every reading by thresholds that scale with them (see the module docstring)."""
    field_mT = np.asarray(field_mT)
    n, s, _ = field_mT.shape
    status = np.asarray(status, np.uint32)
    flags = np.zeros((n, s), np.uint8)
    finite = np.isfinite(field_mT).all(axis=-1)
    missing = ~finite | (status & SENSOR_MISSING).astype(bool)
    motion = speed if speed is not None else _field_speed(t_ns, field_mT, finite)

    # ---- the step, from the readings that show no fault a driver or a value can tell
    plain = finite & ~missing & ((status & np.uint32(KNOWN_STATUS)) == 0)
    step = learn_step(field_mT, plain)
    given_step = settings.per_sensor("step_mT", s)
    if given_step is not None:
        step = np.repeat(given_step[:, None], 3, axis=1)
    codes = [error_value_candidates(facts, st) for st in _sensor_step(step, facts.lsb_mT)]

    # ---- faults a value shows: error value, saturation, a dead sensor
    err = np.zeros((n, s), bool)
    for k in range(s):
        for lsb, mode in codes[k]:
            err[:, k] |= sensors.error_value_mask(field_mT[:, k], lsb, mode)  # type: ignore[arg-type]
    err |= (status & SENSOR_ERROR_VALUE).astype(bool)
    dead, dead_why = dead_sensors(field_mT, finite & ~err, settings.missing_constant_fraction)
    axes_dead, axes_why = dead_axes(
        field_mT, finite & ~err, settings.missing_constant_fraction, dead
    )
    dead_why = [w if w is not None else a for w, a in zip(dead_why, axes_why, strict=True)]
    for j in np.flatnonzero(axes_dead.any(axis=1) & ~axes_dead.all(axis=1)).tolist():
        # a dead axis cannot show the error code: the code on every other axis is the error
        err[:, j] |= _error_on_live_axes(field_mT[:, j], axes_dead[j], codes[j])
    sat = saturated_mask(field_mT, facts.range_mT, facts.lsb_mT) & ~err
    sat |= (status & SENSOR_SATURATED).astype(bool)
    missing |= dead[None, :]
    flags[missing] |= FLAG_MISSING
    flags[err] |= FLAG_ERROR_VALUE
    flags[sat] |= FLAG_SATURATED

    # ---- noise floor and update rate, from the readings that are left
    usable_for_noise = plain & ~err & ~sat & ~missing
    still = still_mask(motion)
    noise, observed = learn_noise(field_mT, usable_for_noise, still, step)
    given_noise = settings.per_sensor("noise_mT", s)
    if given_noise is not None:
        noise = np.repeat(given_noise[:, None], 3, axis=1)
    rate = learn_rate(t_ns, field_mT, usable_for_noise, frame_counter, motion)

    # ---- frozen, then spikes among what is still usable
    frozen, min_runs, rules = _frozen(
        field_mT, status, frame_counter, finite & ~err & ~sat, dead, ~still, step, noise, settings
    )
    flags[frozen & ~missing] |= FLAG_FROZEN
    flags[(status & ~np.uint32(KNOWN_STATUS)).astype(bool)] |= FLAG_DRIVER
    floor = np.fmax(
        settings.spike_min_steps * np.nan_to_num(step, nan=facts.lsb_mT),
        settings.spike_sigmas * np.nan_to_num(noise, nan=facts.lsb_mT / np.sqrt(12.0)),
    )
    window = _samples_per(t_ns, SPIKE_SCALE_S)
    usable = flags == 0
    spikes = spike_flags(
        field_mT,
        usable,
        sigmas=settings.spike_sigmas,
        floor_mT=floor.reshape(-1),
        scale_window=window,
    )
    flags[spikes & usable] |= FLAG_SPIKE
    # a dead axis: missing on that axis; the sensor's reading as a whole is missing too, but its
    # other axes keep their own flags (judged above as for any sensor)
    axis_flags = None
    if axes_dead.any():
        axis_flags = np.repeat(flags[:, :, None], 3, axis=2)
        # saturation is an axis's own: only the axis at the range carries it
        at_range = saturated_mask(field_mT, facts.range_mT, facts.lsb_mT, per_axis=True)
        # the driver's bit: on the axes at the range, on every axis where none is
        own = (status & SENSOR_SATURATED).astype(bool)[..., None]
        own = own & (at_range | ~at_range.any(axis=-1, keepdims=True))
        sat_axis = (at_range | own) & ~err[..., None]
        axis_flags &= np.uint8(~FLAG_SATURATED & 0xFF)
        axis_flags[sat_axis] |= FLAG_SATURATED
        axis_flags[:, axes_dead] |= FLAG_MISSING
        flags[:, axes_dead.any(axis=1)] |= FLAG_MISSING

    thresholds = _thresholds(settings, facts, dead_why, rules, codes, observed, floor)
    thresholds.update(
        spike_scale_window=int(window),
        speed_source="the joint's motion" if speed is not None else "the field itself",
    )
    overridden = given_step is not None or given_noise is not None
    figures = SensorFigures(
        step_mT=step,
        noise_mT=noise,
        rate_hz=rate,
        source="learned from the log" + (f" ({settings.source} overrides)" if overridden else ""),
        frozen_run=min_runs,
        missing=dead,
        missing_axes=axes_dead,
    )
    return Cleaning(MagneticFlags(flags, axes_dead, axis_flags), figures, thresholds)


def _thresholds(
    settings: HealthSettings,
    facts: Any,
    dead_why: list[str | None],
    rules: list[dict[str, Any]],
    codes: list[list[tuple[float, str]]],
    observed: np.ndarray,
    floor: np.ndarray,
) -> dict[str, Any]:
    """What the cleaning used, per sensor (``info``, ``meta/info.json``)."""

    def rounded(values: np.ndarray, digits: int) -> list[float | None]:
        return [None if not np.isfinite(v) else round(float(v), digits) for v in values]

    return {
        "settings": settings.to_dict(),
        "sensors": [
            {
                "sensor": k,
                "missing": dead_why[k],
                "frozen": rules[k],
                "error_value_mT": [
                    round(sensors.error_value_mT(lsb, mode), 4)  # type: ignore[arg-type]
                    for lsb, mode in codes[k]
                ],
                "saturation_mT": round(float(facts.range_mT), 4),
                "observed_noise_mT": rounded(observed[k], 5),
                "spike_floor_mT": rounded(floor[k], 5),
                "spike_sigmas": settings.spike_sigmas,
            }
            for k in range(len(rules))
        ],
    }


def _frozen(
    field_mT: np.ndarray,
    status: np.ndarray,
    frame_counter: np.ndarray | None,
    eligible: np.ndarray,
    dead: np.ndarray,
    moving: np.ndarray,
    step: np.ndarray,
    noise: np.ndarray,
    settings: HealthSettings,
) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """Frozen readings per sensor: the counter where it counts, else implausible runs; the
    shortest run flagged on its length alone (per sensor), and the rule each sensor got."""
    n, s, _ = field_mT.shape
    counted = _has_counter(frame_counter, s)
    frozen = (status & SENSOR_FROZEN).astype(bool)
    min_runs = np.full(s, NO_RUN)
    rules: list[dict[str, Any]] = []
    for k in range(s):
        if dead[k]:
            rules.append({"rule": "not judged: the sensor is missing"})
        elif counted[k]:
            fc = np.asarray(frame_counter)[:, k]
            frozen[:, k] |= np.r_[False, fc[1:] == fc[:-1]] & np.isfinite(field_mT[:, k]).all(-1)
            rules.append({"rule": "frame counter did not advance"})
        else:
            fz, min_runs[k], rule = frozen_runs(
                field_mT[:, k],
                eligible[:, k],
                moving,
                step[k],
                noise[k],
                settings.frozen_false_runs,
            )
            frozen[:, k] |= fz
            rules.append(rule)
    return frozen, min_runs, rules


def _sensor_step(step: np.ndarray, fallback: float) -> np.ndarray:
    """One step per sensor: the median over its quantised axes (the rig's where none is)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(step > 0, step, np.nan), axis=1)
    return np.where(np.isfinite(med), med, fallback)


def _samples_per(t_ns: np.ndarray, seconds: float) -> int:
    """How many readings come in ``seconds`` (from the median interval), at least 9."""
    dt = np.diff(np.asarray(t_ns, np.int64))
    dt = dt[dt > 0]
    if len(dt) == 0:
        return 9
    return int(max(9, round(seconds * 1e9 / float(np.median(dt.astype(np.float64))))))


def _field_speed(t_ns: np.ndarray, field_mT: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """Without trackers or targets: how fast the field changes (mT/s over all sensors, smoothed),
    the motion the readings themselves show."""
    n = len(t_ns)
    if n < 2:
        return np.zeros(n)
    d = np.diff(np.where(finite[..., None], field_mT.astype(np.float64), 0.0), axis=0)
    both = finite[1:] & finite[:-1]
    step = np.sqrt(np.where(both[..., None], d * d, 0.0).sum(axis=(1, 2)))
    return _smoothed_rate(np.asarray(t_ns, np.int64), step, np.asarray(t_ns, np.int64))


# ---- how fast the joint moves --------------------------------------------------------------


SPEED_SMOOTH_S = 0.2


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


def _finite_unit(quat: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(np.asarray(quat, np.float64), axis=1)
    return np.isfinite(norm) & (np.abs(norm - 1) < 1e-3)


def _rotation_speed(
    t: np.ndarray, quat: np.ndarray, t_query: np.ndarray, rotation: type[Rotation]
) -> np.ndarray:
    order, keep = _sorted_unique(t)
    t, quat = np.asarray(t, np.int64)[order][keep], np.asarray(quat)[order][keep]
    r = rotation.from_quat(quat)
    lo, hi, span = _window_ends(t, t_query)
    return compose(r[lo].inv(), r[hi]).magnitude() / span


def _vector_speed(t: np.ndarray, q: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    order, keep = _sorted_unique(t)
    t, q = np.asarray(t, np.int64)[order][keep], q[order][keep]
    lo, hi, span = _window_ends(t, t_query)
    return np.linalg.norm(q[hi] - q[lo], axis=1) / span


def _window_ends(t: np.ndarray, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples nearest to ``t_query ± SPEED_SMOOTH_S / 2`` and the time between them (s): the
    displacement across the window (not the path length, which sums the noise) gives the speed;
    across a gap it shows no motion rather than a jump."""
    half = int(SPEED_SMOOTH_S * 1e9 / 2)
    lo = np.clip(np.searchsorted(t, t_query - half), 0, len(t) - 1)
    hi = np.clip(np.searchsorted(t, t_query + half, side="right") - 1, 0, len(t) - 1)
    hi = np.maximum(hi, lo)
    span = (t[hi] - t[lo]).astype(np.float64) / 1e9
    gap = span > 2 * SPEED_SMOOTH_S
    return np.where(gap, lo, lo), np.where(gap, lo, hi), np.where(span > 0, span, np.inf)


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
    tf = t.astype(np.float64)
    lo = np.interp((t_query - half).astype(np.float64), tf, cum)
    hi = np.interp((t_query + half).astype(np.float64), tf, cum)
    return (hi - lo) / SPEED_SMOOTH_S


def magnetic_flags(
    field_mT: np.ndarray,
    status: np.ndarray | None = None,
    frame_counter: np.ndarray | None = None,
    *,
    range_mT: float = sensors.DEFAULT_RANGE_MT,
    lsb_mT: float = sensors.DEFAULT_LSB_MT,
    mode: sensors.ReadoutMode = "12bit",
    t_ns: np.ndarray | None = None,
    speed: np.ndarray | None = None,
    rate_hz: float | None = None,
) -> MagneticFlags:
    """Flag every sensor's every reading (``(N, S, 3)``, in time order) by the cleaning's rules
    (:func:`joint_calib.calibrate.cleaning.clean_readings`, which also says what it learned).

    Without ``t_ns`` the readings are taken as evenly spaced at ``rate_hz`` (default 65 Hz);
    without ``speed`` the motion is judged from the field itself.
    """
    field_mT = np.asarray(field_mT)
    n, s, _ = field_mT.shape
    status = np.zeros((n, s), np.uint32) if status is None else np.asarray(status, np.uint32)
    if t_ns is None:
        t_ns = (np.arange(n) * (1e9 / (rate_hz or 65.0))).astype(np.int64)
    fc = frame_counter if frame_counter is not None and np.any(frame_counter) else None
    facts = SensorFacts(lsb_mT=lsb_mT, range_mT=range_mT, mode=mode, rate_hz=rate_hz)
    return clean_readings(
        np.asarray(t_ns, np.int64),
        field_mT,
        status,
        fc,
        speed=speed,
        facts=facts,
        settings=HealthSettings(),
    ).flags
