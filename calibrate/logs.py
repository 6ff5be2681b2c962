"""Reading a log for the offline stage: the streams it needs, checked and named, plus health.

Logs are read only through :func:`joint_calib.collect.log_format.read_log`. This module decides
which channels the offline stage needs, says which one is missing in one line, and turns a
truncated log into a warning that says how much was recovered. The magnetic readings come from
:mod:`joint_calib.calibrate.readings` (the one path from a log to rows).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib.collect.log_format import (
    TOPIC_JOINT_ORIENTATION,
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    Log,
    Stream,
    read_log,
)
from joint_calib.errors import LogError
from joint_calib.provenance import sha256_file

from .health import MagneticFlags, TrackerHealth, stream_health, tracker_health
from .readings import (
    DEFAULT_EPISODE_GAP_S,
    Readings,
    dedupe_order,
    readings_from_log,
    recovery_warning,
)
from .settings import HealthSettings, SensorFacts

NEEDED_TOPICS = (
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TOPIC_JOINT_ORIENTATION,
)

TRACKER_SETTLE_S = 3.0
"""Polls within this time after a tracking loss are not used as ground truth (a Vive tracker
comes back with an offset that decays over seconds; after three time constants of the simulated
1.5° jump, 0.2° is left)."""


@dataclass
class GroundTruthStream:
    """The orientation stream ground truth comes from: trackers (``X·R(q)·Y``) or the joint."""

    kind: str  # "trackers" | "joint_orientation"
    t_ns: np.ndarray  # all polls
    quat: np.ndarray  # (N, 4), sign-continuous
    valid: np.ndarray  # (N,) bool
    health: dict[str, Any] = field(default_factory=dict)
    tracker: TrackerHealth | None = None


@dataclass
class LogData:
    """What the offline stage uses of one log: its readings, ground truth and targets."""

    path: Path
    sha256: str
    log: Log
    readings: Readings
    truth: GroundTruthStream
    target_t_ns: np.ndarray | None
    target_q: np.ndarray | None
    warnings: list[str] = field(default_factory=list)
    # results derived from the log that several stages need (one per kind, see check.py)
    memo: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def mag_t_ns(self) -> np.ndarray:
        """Sample (publish) times of the readings, on the magnetic clock, increasing."""
        return self.readings.t_ns

    @property
    def mag_log_t_ns(self) -> np.ndarray:
        return self.readings.receive_ns

    @property
    def field_mT(self) -> np.ndarray:
        return self.readings.field_mT

    @property
    def flags(self) -> MagneticFlags:
        return self.readings.flags

    @property
    def sensor_count(self) -> int:
        return self.readings.sensor_count

    @property
    def duration_s(self) -> float:
        return float(self.log.duration_s)

    def health(self) -> dict[str, Any]:
        return {
            "magnetic": {
                **stream_health(self.mag_t_ns, self.mag_log_t_ns, _rate(self.log, "magnetic")),
                "duplicates_dropped": self.readings.duplicates,
                "flagged_percent": round(100 * self.flags.fraction_flagged(), 4),
                "flags": self.flags.counts(),
                "cleaning": self.readings.cleaning.summary(),
            },
            "ground_truth": self.truth.health,
            "targets": stream_health(self.target_t_ns) if self.target_t_ns is not None else None,
        }


def _rate(log: Log, which: str) -> float | None:
    try:
        rig = log.rig
    except Exception:  # noqa: BLE001 - a foreign log may have no rig: fall back to the median period
        return None
    return rig.magnetic.rate_hz if which == "magnetic" else rig.trackers.rate_hz


def load_log_data(
    path: str | Path,
    *,
    settle_s: float = TRACKER_SETTLE_S,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    health: HealthSettings | None = None,
) -> LogData:
    """Read a log, its readings (cleaned) and its ground truth; one-line :class:`LogError` if a
    needed channel is missing. ``health`` overrides the thresholds of the log's rig."""
    path = Path(path)
    # the file's hash (a log's identity in the calibration) is read while the log is decoded:
    # hashlib releases the interpreter, and the pages are in the cache for the reader either way
    with ThreadPoolExecutor(max_workers=1) as pool:
        sha256 = pool.submit(sha256_file, path)
        log = read_log(path, topics=NEEDED_TOPICS)
        warnings = [w for w in [recovery_warning(log)] if w]
        readings = readings_from_log(log, episode_gap_s=episode_gap_s, health=health)
        warnings += readings.warnings
        truth = ground_truth_stream(log, settle_s=settle_s)
        tgt = log.streams.get(TOPIC_TARGET)
        if tgt is not None and len(tgt):
            tgt, dups = dedupe_stream(tgt)
            if dups:
                warnings.append(
                    f"{path}: {dups} targets were logged twice (same time); each counted once"
                )
        return LogData(
            path=path,
            sha256=sha256.result(),
            log=log,
            readings=readings,
            truth=truth,
            target_t_ns=tgt.publish_time_ns if tgt is not None and len(tgt) else None,
            target_q=tgt["q"] if tgt is not None and len(tgt) else None,
            warnings=warnings,
        )


def ground_truth_stream(log: Log, *, settle_s: float = TRACKER_SETTLE_S) -> GroundTruthStream:
    """The orientation stream ground truth comes from: ``/joint/orientation`` where a log has it
    and no trackers (imported logs), else the trackers' relative orientation with its health."""
    has_trackers = (
        TOPIC_TRACKER_RELATIVE in log.streams and len(log.streams[TOPIC_TRACKER_RELATIVE]) > 0
    )
    has_joint = (
        TOPIC_JOINT_ORIENTATION in log.streams and len(log.streams[TOPIC_JOINT_ORIENTATION]) > 0
    )
    if has_joint and not has_trackers:
        return _joint_orientation_truth(log)
    if has_trackers:
        return _tracker_truth(log, settle_s)
    have = ", ".join(sorted(log.streams)) or "none"
    raise LogError(
        f"log has no {TOPIC_TRACKER_RELATIVE} (trackers) and no {TOPIC_JOINT_ORIENTATION} "
        f"channel (channels: {have}); ground truth needs one of them",
        path=log.path,
    )


def _joint_orientation_truth(log: Log) -> GroundTruthStream:
    from joint_calib.rotations import continuous_quat

    jo, _ = dedupe_stream(log.streams[TOPIC_JOINT_ORIENTATION])
    quat = np.asarray(jo["quat"], float)
    norm = np.linalg.norm(quat, axis=1)
    good = np.isfinite(norm) & (np.abs(norm - 1) < 1e-3)
    quat = np.where(good[:, None], quat / np.where(good, norm, 1)[:, None], [0, 0, 0, 1.0])
    valid = good & jo["valid"]
    return GroundTruthStream(
        "joint_orientation",
        jo.publish_time_ns,
        continuous_quat(quat),
        valid,
        health={
            "source": TOPIC_JOINT_ORIENTATION,
            **stream_health(jo.publish_time_ns, jo.log_time_ns),
            "valid_percent": round(100 * float(valid.mean()), 3),
        },
    )


def _tracker_truth(log: Log, settle_s: float) -> GroundTruthStream:
    if TOPIC_TRACKER_STATE not in log.streams:
        raise LogError(
            f"log has {TOPIC_TRACKER_RELATIVE} but no {TOPIC_TRACKER_STATE} channel; ground "
            "truth needs the trackers' validity (record with joint-calib collect)",
            path=log.path,
        )
    rel, st = _paired_trackers(log)
    try:
        max_speed = (
            1.5 * np.sqrt(3) * log.rig.sim.robot.rate_limit if log.rig.sim is not None else 2.5
        )
    except Exception:  # noqa: BLE001 - a foreign log's rig may be absent or invalid
        max_speed = 2.5
    th = tracker_health(
        rel.publish_time_ns,
        rel["quat"],
        st["pose_valid"],
        st["tracking_result"],
        st["connected"],
        max_speed_rad_s=max(max_speed, 2.5),
        settle_s=settle_s,
    )
    return GroundTruthStream(
        "trackers",
        rel.publish_time_ns,
        th.quat,
        th.valid,
        health={
            "source": TOPIC_TRACKER_RELATIVE,
            **stream_health(rel.publish_time_ns, rel.log_time_ns, _rate(log, "trackers")),
            **th.summary,
        },
        tracker=th,
    )


def _paired_trackers(log: Log) -> tuple[Stream, Stream]:
    """Relative poses and tracker states of the same polls, each poll once, in time order."""
    rel, _ = dedupe_stream(log.streams[TOPIC_TRACKER_RELATIVE])
    st, _ = dedupe_stream(log.streams[TOPIC_TRACKER_STATE])
    if len(st) != len(rel) or np.any(st.publish_time_ns != rel.publish_time_ns):
        rel, st = _match_state(rel, st)
    return rel, st


def dedupe_stream(stream: Stream) -> tuple[Stream, int]:
    """A stream in publish-time order with each publish time once (a message logged twice, e.g.
    from a duplicated chunk, is one sample), and how many were dropped."""
    order, dups = dedupe_order(stream.publish_time_ns)
    if dups == 0 and np.all(order == np.arange(len(order))):
        return stream, 0
    return (
        Stream(
            stream.topic,
            stream.schema,
            stream.log_time_ns[order],
            stream.publish_time_ns[order],
            {
                k: (v if k in ("serial", "sensor_id") else np.asarray(v)[order])
                for k, v in stream.columns.items()
            },
        ),
        dups,
    )


def _match_state(rel: Stream, st: Stream) -> tuple[Stream, Stream]:
    """Pair relative poses with tracker states of the same poll (a truncated log
    may cut them apart)."""
    common, ir, is_ = np.intersect1d(rel.publish_time_ns, st.publish_time_ns, return_indices=True)
    rel2 = Stream(
        rel.topic,
        rel.schema,
        rel.log_time_ns[ir],
        rel.publish_time_ns[ir],
        {k: v[ir] for k, v in rel.columns.items()},
    )
    st2 = Stream(
        st.topic,
        st.schema,
        st.log_time_ns[is_],
        st.publish_time_ns[is_],
        {k: (v if k == "serial" else v[is_]) for k, v in st.columns.items()},
    )
    return rel2, st2


def health_section(
    log: Log, *, settle_s: float = TRACKER_SETTLE_S, health: HealthSettings | None = None
) -> dict[str, Any]:
    """The offline stage's view of a log's health, for ``joint-calib info LOG``: per stream
    timing (on the source's own clock), per-sensor flags and what cleaning learned, tracker
    validity. Works on any log (sections for absent channels are left out)."""
    out: dict[str, Any] = {}
    facts = SensorFacts.of_log(log)
    trk_hz = _rate(log, "trackers")
    mag = log.streams.get(TOPIC_MAGNETIC)
    if mag is not None and len(mag):
        readings = readings_from_log(log, facts=facts, health=health)
        out["magnetic"] = {
            **stream_health(mag.publish_time_ns, mag.log_time_ns, facts.rate_hz),
            "duplicates_dropped": readings.duplicates,
            "flagged_percent": round(100 * readings.flags.fraction_flagged(), 4),
            "flags": readings.flags.counts(),
            "cleaning": readings.cleaning.summary(),
        }
    rel, st = log.streams.get(TOPIC_TRACKER_RELATIVE), log.streams.get(TOPIC_TRACKER_STATE)
    if rel is not None and st is not None and len(rel):
        rel, st = _paired_trackers(log)
        th = tracker_health(
            rel.publish_time_ns,
            rel["quat"],
            st["pose_valid"],
            st["tracking_result"],
            st["connected"],
            settle_s=settle_s,
        )
        out["trackers"] = {
            **stream_health(rel.publish_time_ns, rel.log_time_ns, trk_hz),
            **th.summary,
        }
    jo = log.streams.get(TOPIC_JOINT_ORIENTATION)
    if jo is not None and len(jo):
        out["joint_orientation"] = {
            **stream_health(jo.publish_time_ns, jo.log_time_ns),
            "valid_percent": round(100 * float(np.mean(jo["valid"])), 3),
        }
    tgt = log.streams.get(TOPIC_TARGET)
    if tgt is not None and len(tgt):
        out["targets"] = stream_health(tgt.publish_time_ns, tgt.log_time_ns)
    return out
