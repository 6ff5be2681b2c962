"""A log's magnetic readings as arrays: the one path from a log to what a model sees.

``align`` (the dataset's rows), ``predict`` (a log without ground truth), ``viz`` and the live
estimator all take their readings from here, so they see the same rows, flags, episodes and held
targets:

* **one row per reading**: readings are put in sample-time order (the sensor's own clock, the
  ``publish_time`` of ``/magnetic``) and a reading delivered twice (same sample time) is one row;
* **flags** per sensor and row (:mod:`joint_calib.calibrate.health`): missing, error value,
  saturated, frozen, spike, driver status; ``ok`` is "no flag and all three axes finite";
* **episodes** break where the stream has a gap longer than ``episode_gap_s``; ``frame`` counts
  the rows within an episode;
* **held targets**: the newest target published at or before the reading's receive time, what the
  robot knows when the reading arrives (NaN before the first target or without targets).

:class:`LiveReadingCheck` is the causal form for the live loop: one reading at a time, the same
rules where they need no future readings (see its docstring).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from joint_calib import sensors
from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    Log,
    read_log,
)
from joint_calib.errors import LogError

from .cleaning import (
    Cleaning,
    SensorFigures,
    clean_readings,
    error_value_candidates,
    joint_speed,
    saturated_mask,
    saturation_level_mT,
)
from .health import (
    FLAG_DRIVER,
    FLAG_ERROR_VALUE,
    FLAG_FROZEN,
    FLAG_MISSING,
    FLAG_SATURATED,
    KNOWN_STATUS,
    MagneticFlags,
)
from .settings import HealthSettings, SensorFacts

if TYPE_CHECKING:
    from collections.abc import Callable

DEFAULT_EPISODE_GAP_S = 0.5
"""A gap longer than this between readings starts a new episode (a fresh window or filter)."""

READINGS_TOPICS = (
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TOPIC_JOINT_ORIENTATION,
)
"""What :func:`read_readings` decodes: the readings, the targets, and what shows the joint's motion
(cleaning judges repeated readings by how fast the joint moved)."""


@dataclass
class Readings:
    """A log's magnetic readings, one row per reading in sample-time order (see the module)."""

    t_ns: np.ndarray  # (N,) int64 sample time on the sensor's clock, strictly increasing
    receive_ns: np.ndarray  # (N,) int64 host receive time
    field_mT: np.ndarray  # (N, S, 3) float32, NaN where missing
    status: np.ndarray  # (N, S) uint32 driver status bits
    frame_counter: np.ndarray | None  # (N, S) uint32, None when the log has none
    flags: MagneticFlags  # (N, S) FLAG_* bits
    target: np.ndarray  # (N, 3) float64 held target (rad), NaN where unknown
    episode: np.ndarray  # (N,) int32
    frame: np.ndarray  # (N,) int64 row number within the episode
    sensor_ids: np.ndarray  # (S,)
    cleaning: Cleaning  # what cleaning learned (step, noise, rate) and the thresholds it used
    path: Path | None = None
    duplicates: int = 0  # readings delivered twice (same sample time), dropped
    warnings: list[str] = field(default_factory=list)
    rig: Any = None  # the log's joint_calib.rig.Rig, None when it carries no valid one

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def sensor_count(self) -> int:
        return int(self.field_mT.shape[1])

    @property
    def ok(self) -> np.ndarray:
        """``(N, S)`` bool: no flag and all three axes finite."""
        return self.flags.ok & np.isfinite(self.field_mT).all(axis=-1)

    @property
    def figures(self) -> SensorFigures:
        return self.cleaning.figures

    def timestamp(self, t_ns: np.ndarray | None = None) -> np.ndarray:
        """Seconds since the start of each row's episode (of ``t_ns``, default the sample time)."""
        t = self.t_ns if t_ns is None else np.asarray(t_ns, np.int64)
        return episode_timestamp(self.episode, t)


def episodes(t_ns: np.ndarray, gap_s: float) -> np.ndarray:
    """Episode number per sample (time-ordered): a new one after every gap longer than ``gap_s``."""
    if len(t_ns) == 0:
        return np.zeros(0, np.int32)
    brk = np.diff(np.asarray(t_ns, np.int64)).astype(np.float64) > gap_s * 1e9
    return np.concatenate([[0], np.cumsum(brk)]).astype(np.int32)


def episode_starts(episode: np.ndarray) -> np.ndarray:
    """Per row, the index of its episode's first row (``episode`` non-decreasing)."""
    n = len(episode)
    if n == 0:
        return np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    return np.repeat(starts, np.diff(np.r_[starts, n]))


def episode_frames(episode: np.ndarray) -> np.ndarray:
    """Row number within the episode (``episode`` non-decreasing)."""
    return (np.arange(len(episode)) - episode_starts(episode)).astype(np.int64)


def episode_timestamp(episode: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Seconds since each row's episode start."""
    t = np.asarray(t_ns, np.int64)
    if len(t) == 0:
        return np.zeros(0)
    return (t - t[episode_starts(episode)]).astype(np.float64) / 1e9


def held_targets(
    t_cmd_ns: np.ndarray | None, q_cmd: np.ndarray | None, t_ns: np.ndarray
) -> np.ndarray:
    """Newest target published at or before each time (NaN before the first or without targets).

    ``t_cmd_ns`` must be sorted (a log's streams are in log-time order, which for targets is the
    order they were sent).
    """
    t_ns = np.asarray(t_ns, np.int64)
    if t_cmd_ns is None or q_cmd is None or len(t_cmd_ns) == 0:
        return np.full((len(t_ns), 3), np.nan)
    t_cmd = np.asarray(t_cmd_ns, np.int64)
    order = np.argsort(t_cmd, kind="stable")
    t_cmd, q = t_cmd[order], np.asarray(q_cmd, np.float64)[order]
    k = np.searchsorted(t_cmd, t_ns, side="right") - 1
    out = q[np.clip(k, 0, len(t_cmd) - 1)].astype(np.float64)
    out[k < 0] = np.nan
    return out


def dedupe_order(t_ns: np.ndarray) -> tuple[np.ndarray, int]:
    """Indices that put readings in sample-time order with each sample time once (the first
    delivery kept), and how many duplicates were dropped."""
    t = np.asarray(t_ns, np.int64)
    order = np.argsort(t, kind="stable")
    keep = np.r_[True, np.diff(t[order]) > 0] if len(t) else np.zeros(0, bool)
    return order[keep], int(len(t) - keep.sum())


def readings_from_log(
    log: Log,
    *,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    health: HealthSettings | None = None,
    facts: SensorFacts | None = None,
) -> Readings:
    """The readings of a decoded log (it needs ``/magnetic``; targets and trackers if present)."""
    mag = log.streams.get(TOPIC_MAGNETIC)
    if mag is None or len(mag) == 0:
        what = "no /magnetic channel" if mag is None else "an empty /magnetic channel"
        raise LogError(
            f"log has {what}; the magnetic readings are what every later stage uses "
            "(record with joint-calib collect)",
            path=log.path,
        )
    facts = facts or SensorFacts.of_log(log)
    order, dups = dedupe_order(mag.publish_time_ns)
    t = mag.publish_time_ns[order].astype(np.int64)
    field_mT = np.asarray(mag["field_mT"])[order].astype(np.float32)
    n, s, _ = field_mT.shape
    status = np.asarray(mag.columns.get("status", np.zeros((len(mag), s), np.uint32)))[order]
    fc = mag.columns.get("frame_counter")
    frame_counter = np.asarray(fc)[order] if fc is not None and np.any(fc) else None
    speed = joint_speed(log, t)
    cleaning = clean_readings(
        t,
        field_mT,
        status.astype(np.uint32),
        frame_counter,
        speed=speed,
        facts=facts,
        settings=health or HealthSettings.of_log(log),
    )
    tgt = log.streams.get(TOPIC_TARGET)
    receive = mag.log_time_ns[order].astype(np.int64)
    target = held_targets(
        tgt.publish_time_ns if tgt is not None and len(tgt) else None,
        tgt["q"] if tgt is not None and len(tgt) else None,
        receive,
    )
    ep = episodes(t, episode_gap_s)
    warnings = []
    if dups:
        warnings.append(
            f"{log.path}: {dups} magnetic readings were delivered twice (same sample time); "
            "each is one row"
        )
    return Readings(
        t_ns=t,
        receive_ns=receive,
        field_mT=field_mT,
        status=status.astype(np.uint32),
        frame_counter=frame_counter,
        flags=cleaning.flags,
        target=target,
        episode=ep,
        frame=episode_frames(ep),
        sensor_ids=np.asarray(mag.columns.get("sensor_id", np.arange(s)), dtype=np.int64),
        cleaning=cleaning,
        path=log.path,
        duplicates=dups,
        warnings=warnings,
        rig=_rig_or_none(log),
    )


def _rig_or_none(log: Log) -> Any:
    try:
        return log.rig
    except Exception:  # noqa: BLE001 - a foreign log may have no (valid) rig
        return None


def recovery_warning(log: Log) -> str | None:
    """One line saying what of a truncated or damaged log was read (``None`` if intact)."""
    rec = log.recovery
    if rec.intact:
        return None
    mag = log.streams.get(TOPIC_MAGNETIC)
    n = len(mag) if mag is not None else 0
    return f"{log.path}: {rec.describe()}; {log.duration_s:.1f} s, {n} magnetic readings"


def read_readings(
    path: str | Path,
    *,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    health: HealthSettings | None = None,
    warn: Callable[[str], None] | None = None,
) -> Readings:
    """Read a log's readings (``predict`` on a log, ``viz``); ``warn`` hears about a truncated
    log and about readings delivered twice."""
    log = read_log(path, topics=READINGS_TOPICS, require=[TOPIC_MAGNETIC])
    readings = readings_from_log(log, episode_gap_s=episode_gap_s, health=health)
    if warn is not None:
        for message in [recovery_warning(log), *readings.warnings]:
            if message:
                warn(message)
    return readings


# ---- the live form ----------------------------------------------------------------------------


class LiveReadingCheck:
    """The causal form of the cleaning: one reading at a time, its ok-mask by the same rules.

    Causal rules, exactly as offline: ``missing`` (NaN, the driver's missing bit, or a sensor that
    cleaning found dead in the calibration data), ``error_value``, ``saturated``, ``driver_status``
    and ``frozen`` by a frame counter that did not advance (or the driver's frozen bit). A frozen
    sensor without counters is flagged once its run of identical readings reaches the length that
    cleaning learned to be implausible for the current speed; offline the same rule also flags the
    start of the run, which a causal check cannot know yet. Spikes are not judged: a spike is a
    jump out *and back*, which takes the next reading to see.

    Build it from what cleaning learned (:meth:`from_figures`, e.g. ``Dataset.sensor_figures()``),
    so thresholds scale with the sensors' real step and noise.
    """

    def __init__(
        self,
        sensor_count: int,
        *,
        facts: SensorFacts | None = None,
        figures: SensorFigures | None = None,
        frozen_run: np.ndarray | None = None,
        dead: np.ndarray | None = None,
    ):
        self.sensor_count = int(sensor_count)
        self.facts = facts or SensorFacts()
        self.figures = figures
        # shortest implausible run of identical readings per sensor (no counters); None: not judged
        self.frozen_run = (
            np.asarray(frozen_run, np.int64)
            if frozen_run is not None
            else np.full(self.sensor_count, np.iinfo(np.int64).max)
        )
        self.dead = np.zeros(self.sensor_count, bool) if dead is None else np.asarray(dead, bool)
        # the error codes offline cleaning tests: the log's part and mode, and any part whose step
        # is the one the data showed
        steps = (
            np.full(self.sensor_count, np.nan)
            if figures is None
            else np.array([_median_step(row) for row in figures.step_mT])
        )
        self._error_codes = [error_value_candidates(self.facts, st) for st in steps]
        # the live hot path: one test over all sensors where they share their codes (the usual)
        shared = self._error_codes[0] if self._error_codes else None
        self._shared_codes = (
            shared if all(c == shared for c in self._error_codes) and shared else None
        )
        self._prev_field: np.ndarray | None = None
        self._prev_counter: np.ndarray | None = None
        self._run = np.ones(self.sensor_count, np.int64)
        self.flags = np.zeros(self.sensor_count, np.uint8)
        # the live hot path: a reading with no status bit whose every axis is below both the
        # error value's and the saturation's magnitudes cannot be either (most readings); it
        # skips their tests (0: never; a test holds both paths to the same flags)
        floors = [sensors.error_value_floor_mT(lsb, m) for c in self._error_codes for lsb, m in c]  # type: ignore[arg-type]
        self.quiet_below_mT = (
            0.0
            if self.dead.any()
            else max(
                0.0, min([saturation_level_mT(self.facts.range_mT, self.facts.lsb_mT), *floors])
            )
        )

    @classmethod
    def from_figures(
        cls, figures: SensorFigures, facts: SensorFacts | None = None
    ) -> LiveReadingCheck:
        return cls(
            figures.sensor_count,
            facts=facts,
            figures=figures,
            frozen_run=figures.frozen_run,
            dead=figures.unusable,  # a dead axis makes its sensor's reading missing, as offline
        )

    def reset(self) -> None:
        """Forget the history (after a gap: a new episode)."""
        self._prev_field = self._prev_counter = None
        self._run[:] = 1

    def update(
        self,
        field_mT: np.ndarray,
        status: np.ndarray | None = None,
        frame_counter: np.ndarray | None = None,
    ) -> np.ndarray:
        """``(S,)`` bool ok-mask of one reading (``field_mT`` ``(S, 3)``); flags in ``.flags``."""
        b = np.asarray(field_mT, np.float64).reshape(self.sensor_count, 3)
        if (status is None or not np.any(status)) and np.abs(b).max() < self.quiet_below_mT:
            return self._quiet(b, frame_counter)  # (a NaN compares False: the full test)
        st = (
            np.zeros(self.sensor_count, np.uint32)
            if status is None
            else np.asarray(status, np.uint32).reshape(self.sensor_count)
        )
        flags = np.zeros(self.sensor_count, np.uint8)
        nan = ~np.isfinite(b).all(axis=-1)
        flags[nan | (st & SENSOR_MISSING).astype(bool) | self.dead] |= FLAG_MISSING
        if self._shared_codes is not None:  # every sensor the same codes: one vectorised test
            err = np.zeros(self.sensor_count, bool)
            for lsb, mode in self._shared_codes:
                err |= sensors.error_value_mask(b, lsb, mode)  # type: ignore[arg-type]
        else:
            err = np.array(
                [
                    any(sensors.error_value_mask(b[k], lsb, mode) for lsb, mode in codes)  # type: ignore[arg-type]
                    for k, codes in enumerate(self._error_codes)
                ]
            )
        flags[err | (st & SENSOR_ERROR_VALUE).astype(bool)] |= FLAG_ERROR_VALUE
        sat = saturated_rows(b, self.facts) & ~err
        flags[sat | (st & SENSOR_SATURATED).astype(bool)] |= FLAG_SATURATED
        frozen = (st & SENSOR_FROZEN).astype(bool)
        if frame_counter is not None and np.any(frame_counter):
            fc = np.asarray(frame_counter, np.uint32).reshape(self.sensor_count)
            if self._prev_counter is not None:
                frozen |= (fc == self._prev_counter) & ~nan
            self._prev_counter = fc
        elif self._prev_field is not None:
            same = np.all(b == self._prev_field, axis=-1) & ~nan & ~err
            self._run = np.where(same, self._run + 1, 1)
            frozen |= self._run >= self.frozen_run
        self._prev_field = b
        flags[frozen] |= FLAG_FROZEN
        flags[(st & ~np.uint32(KNOWN_STATUS)).astype(bool)] |= FLAG_DRIVER
        self.flags = flags
        return (flags == 0) & ~nan

    def _quiet(self, b: np.ndarray, frame_counter: np.ndarray | None) -> np.ndarray:
        """:meth:`update` of a reading that is finite, has no status bit and is neither the
        error value nor saturated: only the frozen test can flag it."""
        frozen = None
        if frame_counter is not None and np.any(frame_counter):
            fc = np.asarray(frame_counter, np.uint32).reshape(self.sensor_count)
            if self._prev_counter is not None:
                frozen = fc == self._prev_counter
            self._prev_counter = fc
        elif self._prev_field is not None:
            self._run = np.where((b == self._prev_field).all(axis=-1), self._run + 1, 1)
            frozen = self._run >= self.frozen_run
        self._prev_field = b
        flags = np.zeros(self.sensor_count, np.uint8)
        if frozen is not None and frozen.any():
            flags[frozen] = FLAG_FROZEN
        self.flags = flags
        return flags == 0


def _median_step(row: np.ndarray) -> float:
    q = row[np.isfinite(row) & (row > 0)]
    return float(np.median(q)) if len(q) else float("nan")


def error_value_rows(field_mT: np.ndarray, facts: SensorFacts) -> np.ndarray:
    """Readings at the sensor's error value (every axis), for the log's step and readout mode."""
    return sensors.error_value_mask(field_mT, facts.lsb_mT, facts.mode)


def saturated_rows(field_mT: np.ndarray, facts: SensorFacts) -> np.ndarray:
    """Readings with an axis at the largest code within ±range (within half a step)."""
    return saturated_mask(field_mT, facts.range_mT, facts.lsb_mT)
