"""Reading a log for the offline stage: the streams it needs, checked and named, plus health.

Logs are read only through :func:`joint_calib.collect.log_format.read_log`. This module decides
which channels the offline stage needs, says which one is missing in one line, and turns a
truncated log into a warning that says how much was recovered.
"""

from __future__ import annotations

import hashlib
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
    read_log,
)
from joint_calib.errors import LogError

from .health import MagneticFlags, TrackerHealth, magnetic_flags, stream_health, tracker_health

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
    """What the offline stage uses of one log."""

    path: Path
    sha256: str
    log: Log
    mag_t_ns: np.ndarray  # publish (magnetic clock) times
    mag_log_t_ns: np.ndarray  # receive times
    field_mT: np.ndarray  # (N, S, 3)
    flags: MagneticFlags
    truth: GroundTruthStream
    target_t_ns: np.ndarray | None
    target_q: np.ndarray | None
    warnings: list[str] = field(default_factory=list)

    @property
    def sensor_count(self) -> int:
        return int(self.field_mT.shape[1])

    @property
    def duration_s(self) -> float:
        return float(self.log.duration_s)

    def health(self) -> dict[str, Any]:
        return {
            "magnetic": {
                **stream_health(self.mag_t_ns, self.mag_log_t_ns, _rate(self.log, "magnetic")),
                "flagged_percent": round(100 * self.flags.fraction_flagged(), 4),
                "flags": self.flags.counts(),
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


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recovery_warning(log: Log) -> str | None:
    """One line saying what of a truncated or damaged log was read (``None`` if intact)."""
    rec = log.recovery
    if rec.intact:
        return None
    mag = log.streams.get(TOPIC_MAGNETIC)
    n = len(mag) if mag is not None else 0
    return f"{log.path}: {rec.describe()}; {log.duration_s:.1f} s, {n} magnetic readings"


def load_log_data(path: str | Path, *, settle_s: float = TRACKER_SETTLE_S) -> LogData:
    """Read a log and its health; one-line :class:`LogError` if a needed channel is missing."""
    path = Path(path)
    log = read_log(path, topics=NEEDED_TOPICS)
    warnings = [w for w in [recovery_warning(log)] if w]
    if TOPIC_MAGNETIC not in log.streams or len(log.streams[TOPIC_MAGNETIC]) == 0:
        what = (
            "no /magnetic channel"
            if TOPIC_MAGNETIC not in log.streams
            else "an empty /magnetic channel"
        )
        raise LogError(
            f"log has {what}; calibrate/align need the magnetic readings (record "
            "with joint-calib collect)",
            path=path,
        )
    mag = log.streams[TOPIC_MAGNETIC]
    field_mT = mag["field_mT"]
    try:
        rig = log.rig
        range_mT, lsb = rig.magnetic.range_mT, rig.magnetic.lsb_mT
    except Exception:  # noqa: BLE001 - foreign logs: the TLE493D's defaults
        range_mT, lsb = 160.0, 0.13
    flags = magnetic_flags(
        field_mT, mag["status"], mag["frame_counter"], range_mT=range_mT, lsb_mT=lsb
    )

    has_trackers = (
        TOPIC_TRACKER_RELATIVE in log.streams and len(log.streams[TOPIC_TRACKER_RELATIVE]) > 0
    )
    has_joint = (
        TOPIC_JOINT_ORIENTATION in log.streams and len(log.streams[TOPIC_JOINT_ORIENTATION]) > 0
    )
    if has_joint and not has_trackers:
        jo = log.streams[TOPIC_JOINT_ORIENTATION]
        from joint_calib.rotations import continuous_quat

        quat = np.asarray(jo["quat"], float)
        norm = np.linalg.norm(quat, axis=1)
        good = np.isfinite(norm) & (np.abs(norm - 1) < 1e-3)
        quat = np.where(good[:, None], quat / np.where(good, norm, 1)[:, None], [0, 0, 0, 1.0])
        valid = good & jo["valid"]
        truth = GroundTruthStream(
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
    elif has_trackers:
        if TOPIC_TRACKER_STATE not in log.streams:
            raise LogError(
                f"log has {TOPIC_TRACKER_RELATIVE} but no {TOPIC_TRACKER_STATE} channel; ground "
                "truth needs the trackers' validity (record with joint-calib collect)",
                path=path,
            )
        rel, st = log.streams[TOPIC_TRACKER_RELATIVE], log.streams[TOPIC_TRACKER_STATE]
        if len(st) != len(rel) or np.any(st.publish_time_ns != rel.publish_time_ns):
            rel, st = _match_state(rel, st)
        try:
            max_speed = (
                1.5 * np.sqrt(3) * log.rig.sim.robot.rate_limit if log.rig.sim is not None else 2.5
            )
        except Exception:  # noqa: BLE001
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
        truth = GroundTruthStream(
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
    else:
        have = ", ".join(sorted(log.streams)) or "none"
        raise LogError(
            f"log has no {TOPIC_TRACKER_RELATIVE} (trackers) and no {TOPIC_JOINT_ORIENTATION} "
            f"channel (channels: {have}); ground truth needs one of them",
            path=path,
        )
    tgt = log.streams.get(TOPIC_TARGET)
    return LogData(
        path=path,
        sha256=file_sha256(path),
        log=log,
        mag_t_ns=mag.publish_time_ns,
        mag_log_t_ns=mag.log_time_ns,
        field_mT=field_mT,
        flags=flags,
        truth=truth,
        target_t_ns=tgt.publish_time_ns if tgt is not None and len(tgt) else None,
        target_q=tgt["q"] if tgt is not None and len(tgt) else None,
        warnings=warnings,
    )


def _match_state(rel: Any, st: Any) -> tuple[Any, Any]:
    """Pair relative poses with tracker states of the same poll (a truncated log
    may cut them apart)."""
    from joint_calib.collect.log_format import Stream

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


def health_section(log: Log, *, settle_s: float = TRACKER_SETTLE_S) -> dict[str, Any]:
    """The offline stage's view of a log's health, for ``joint-calib info LOG``: per stream
    timing (on the source's own clock), per-sensor flags, tracker validity. Works on any log
    (sections for absent channels are left out)."""
    out: dict[str, Any] = {}
    try:
        rig = log.rig
        range_mT, lsb, mag_hz, trk_hz = (
            rig.magnetic.range_mT,
            rig.magnetic.lsb_mT,
            rig.magnetic.rate_hz,
            rig.trackers.rate_hz,
        )
    except Exception:  # noqa: BLE001 - foreign logs: TLE493D defaults, rates from the data
        range_mT, lsb, mag_hz, trk_hz = 160.0, 0.13, None, None
    mag = log.streams.get(TOPIC_MAGNETIC)
    if mag is not None and len(mag):
        flags = magnetic_flags(
            mag["field_mT"], mag["status"], mag["frame_counter"], range_mT=range_mT, lsb_mT=lsb
        )
        out["magnetic"] = {
            **stream_health(mag.publish_time_ns, mag.log_time_ns, mag_hz),
            "flagged_percent": round(100 * flags.fraction_flagged(), 4),
            "flags": flags.counts(),
        }
    rel, st = log.streams.get(TOPIC_TRACKER_RELATIVE), log.streams.get(TOPIC_TRACKER_STATE)
    if rel is not None and st is not None and len(rel):
        if len(st) != len(rel) or np.any(st.publish_time_ns != rel.publish_time_ns):
            rel, st = _match_state(rel, st)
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
