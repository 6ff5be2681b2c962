"""A live session's published estimates in the review, against the ball's ground truth.

A log written by ``joint-calib estimate -o`` holds ``/estimate/<joint>`` (every estimate the
session published). Entities, on ``log_time`` = the host receive time of each estimate's reading
(the watchdog's invalid estimates: when they were published), so they line up with ``/magnetic``:

============================ ====================================================================
/angles/q{i}/estimated       the published angles (deg); gaps where the estimate was invalid
/error/estimate_deg          geodesic error against the ball's orientation (the simulator's truth,
                             or the trackers through the mounting calibration)
/state/estimate              ok · degraded · stale · flagged, as published
/joint/ball_estimated        a wireframe ball turned by the estimates
============================ ====================================================================
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import TOPIC_ESTIMATE_PREFIX, Log, read_log

from .columns import Sender
from .geometry import JointGeometry, log_ball
from .log_view import Orientation

ESTIMATE_COLOR = (255, 200, 40)


def estimate_topics(log: Log) -> list[str]:
    return sorted(t for t in log.channel_schemas if t.startswith(TOPIC_ESTIMATE_PREFIX))


def read_estimates(log: Log) -> dict[str, Any]:
    """The log's estimate channels (the review reads them in a second, small pass)."""
    topics = estimate_topics(log)
    if not topics:
        return {}
    more = read_log(log.path, topics=topics)
    return {t: more.streams[t] for t in topics if t in more.streams and len(more.streams[t])}


def _times(stream: Any) -> np.ndarray:
    recv = stream["reading_time_ns"].astype(np.int64)
    return np.where(recv > 0, recv, stream.log_time_ns).astype(np.int64)


def estimate_error(stream: Any, reference: Orientation | None) -> np.ndarray | None:
    """Geodesic error (deg) of each valid estimate against the nearest reference sample."""
    if reference is None or not len(reference.time_ns):
        return None
    t, rt = _times(stream), reference.time_ns
    j = (
        np.clip(np.searchsorted(rt, t), 1, max(len(rt) - 1, 1))
        if len(rt) > 1
        else np.zeros(len(t), int)
    )
    if len(rt) > 1:
        j = np.where(np.abs(rt[j - 1] - t) <= np.abs(rt[j] - t), j - 1, j)
    quat = stream["quat"]
    ok = np.isfinite(quat).all(axis=1) & reference.valid[j]
    err = np.full(len(t), np.nan)
    if ok.any():
        err[ok] = np.degrees(
            (
                Rotation.from_quat(quat[ok]).inv() * Rotation.from_quat(reference.quat[j][ok])
            ).magnitude()
        )
    return err


def send_estimates(
    sender: Sender,
    streams: dict[str, Any],
    geometry: JointGeometry,
    reference: Orientation | None,
) -> bool:
    """Send every estimate channel; returns whether an error series was drawn."""
    has_error = False
    for topic, st in streams.items():
        joint = topic[len(TOPIC_ESTIMATE_PREFIX) :]
        t = _times(st)
        order = np.argsort(t, kind="stable")
        t = t[order]
        q = np.degrees(st["q"][order])
        quat = st["quat"][order]
        status = st["status"][order]
        for i in range(3):
            sender.static(
                f"/angles/q{i}/estimated",
                rr.SeriesLines(
                    names=[f"q{i} estimated live · {joint} (deg)"],
                    colors=[ESTIMATE_COLOR],
                    widths=[1.5],
                ),
            )
            sender.scalars(f"/angles/q{i}/estimated", t, q[:, i])
        sender.states("/state/estimate", t, status)
        err = estimate_error(st, reference)
        if err is not None:
            has_error = True
            sender.static(
                "/error/estimate_deg",
                rr.SeriesLines(
                    names=[f"live estimate error · {joint} (deg)"], colors=[ESTIMATE_COLOR]
                ),
            )
            sender.scalars("/error/estimate_deg", t, err[order])
        ok = np.isfinite(quat).all(axis=1)
        log_ball(
            sender.rec,
            geometry,
            "/joint/ball_estimated",
            label=f"live estimate · {joint}",
            wireframe=True,
            color=(*ESTIMATE_COLOR, 255),
        )
        sender.send(
            "/joint/ball_estimated",
            t[ok],
            rr.Transform3D.columns(
                quaternion=quat[ok] / np.linalg.norm(quat[ok], axis=1, keepdims=True)
            ),
        )
    return has_error
