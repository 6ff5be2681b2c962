"""What a log holds, at a glance: channels, counts, rates, gaps, tracker validity, sensor faults.

Vectorised over whole streams; used by ``joint-calib info`` and by the tests that check a
recording's rates.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .log_format import (
    SENSOR_STATUS_NAMES,
    TOPIC_MAGNETIC,
    TOPIC_TRACKER_STATE,
    TRACKER_ROLES,
    TRACKING_RUNNING_OK,
    Log,
)

GAP_PERIODS = 3.0
"""A gap is an interval longer than this many median periods."""


def stream_timing(t_ns: np.ndarray) -> dict[str, Any]:
    """Rate and gap statistics of one stream's times (ns)."""
    n = len(t_ns)
    out: dict[str, Any] = {"count": int(n)}
    if n < 2:
        out.update(
            rate_hz=None,
            median_period_ms=None,
            worst_gap_ms=None,
            gaps=0,
            gap_s=0.0,
            monotonic=True,
        )
        return out
    dt = np.diff(t_ns).astype(np.float64)
    period = float(np.median(dt))
    duration = (t_ns[-1] - t_ns[0]) / 1e9
    gaps = dt > GAP_PERIODS * period if period > 0 else np.zeros_like(dt, bool)
    out.update(
        rate_hz=(n - 1) / duration if duration > 0 else None,
        median_rate_hz=1e9 / period if period > 0 else None,
        median_period_ms=period / 1e6,
        jitter_ms=float(np.std(dt[~gaps]) / 1e6) if np.any(~gaps) else 0.0,
        worst_gap_ms=float(dt.max() / 1e6),
        gaps=int(gaps.sum()),
        gap_s=float(dt[gaps].sum() / 1e9),
        monotonic=bool(np.all(dt >= 0)),
        duplicates=int(np.sum(dt == 0)),
        duration_s=duration,
    )
    return out


def summarize_log(log: Log) -> dict[str, Any]:
    """A JSON-ready summary of a log."""
    rec = log.recovery
    out: dict[str, Any] = {
        "path": str(log.path),
        "complete": rec.complete,
        "bytes": rec.bytes_total,
        "duration_s": round(log.duration_s, 3),
        "simulated": log.is_simulated,
        "session": {k: v for k, v in log.metadata.get("session", {}).items()},
        "channels": {},
    }
    if not rec.intact:
        out["recovered"] = {
            "bytes_read": rec.bytes_read,
            "fraction": round(rec.fraction, 4),
            "messages": int(sum(len(s) for s in log.streams.values())),
            "stopped_by": rec.error,
            "report": rec.describe(),
            "damage": list(rec.damage),
            "chunks_bad": rec.chunks_bad,
            "chunks_duplicate": rec.chunks_duplicate,
            "bytes_skipped": rec.bytes_skipped,
            "messages_lost": dict(rec.messages_lost),
        }
    for topic, stream in sorted(log.streams.items()):
        info = {"schema": stream.schema, **stream_timing(stream.log_time_ns)}
        info["publish_monotonic"] = (
            bool(np.all(np.diff(stream.publish_time_ns) >= 0)) if len(stream) > 1 else True
        )
        out["channels"][topic] = info

    if TOPIC_TRACKER_STATE in log.streams:
        st = log.streams[TOPIC_TRACKER_STATE]
        ok = st["pose_valid"] & (st["tracking_result"] == TRACKING_RUNNING_OK)
        out["trackers"] = {
            role: {
                "serial": str(st["serial"][k]) if len(st["serial"]) > k else "",
                "valid_percent": round(100.0 * float(ok[:, k].mean()), 3) if len(st) else 0.0,
                "results": {
                    str(int(r)): int(c)
                    for r, c in zip(
                        *np.unique(st["tracking_result"][:, k], return_counts=True), strict=True
                    )
                },
            }
            for k, role in enumerate(TRACKER_ROLES)
        }
        out["trackers"]["both_valid_percent"] = (
            round(100.0 * float(st["relative_valid"].mean()), 3) if len(st) else 0.0
        )
    if TOPIC_MAGNETIC in log.streams:
        mag = log.streams[TOPIC_MAGNETIC]
        status = mag["status"]
        sensors = {}
        for k, sid in enumerate(mag["sensor_id"].tolist()):
            col = status[:, k]
            sensors[str(sid)] = {
                name: int(np.count_nonzero(col & bit)) for bit, name in SENSOR_STATUS_NAMES.items()
            }
            sensors[str(sid)]["any"] = int(np.count_nonzero(col))
        out["sensor_faults"] = sensors
    return out
