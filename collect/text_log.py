"""Write a simulated session as the robot's own text log, in either of its two header styles.

Roboy's ball-in-socket tools wrote plain text, one row per update, whitespace-separated:

* ``rviz``: its rviz plugin, ``time q.x q.y q.z q.w x y z magnet.x magnet.y magnet.z …`` (one
  ``magnet.x/y/z`` group per sensor; values as a C++ stream prints them, 6 significant digits),
* ``training``: its training script, ``qx qy qz qw mx0 my0 mz0 mx1 …`` (Python's ``str`` of each
  value), here with a leading ``time`` column, and optionally with the header glued to the first
  data row, as a ``write()`` without a line break left it.

Both write a row whenever either stream updates: a *magnetic row* when a magnetic message
arrives (its values, and the pose of the row before), and about 0.1 ms later a *tracker row*
when the tracker has a newer valid pose (the new pose, and the magnetic values of the row
before), so rows alternate between the streams. The time column is the nanosecond field of the
host's ROS clock (``ros::Time::now().nsec``), which wraps at 10^9. The ground truth is a
tracker's pose from the same row (one clock), with the trackers' mounting rotations still in it,
as on the robot: the moving tracker in the base tracker's frame (``--truth tracker-relative``, the
default) or in the tracking system's world frame (``--truth tracker-world``, as the robot's 2018
script read one tracker in ``/world``). Neither is the joint's orientation.

:func:`write_text_log` returns a :class:`TextLogTruth` with what went into every row, so a test
can import the file exactly as a user's real log and check every figure against it.

Run as a script to turn a recorded simulated log into a text log::

    python -m joint_calib.collect.text_log sim.mcap -o data.log --style rviz
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.rotations import canonical_quat

from .log_format import (
    TOPIC_MAGNETIC,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TRACKING_RUNNING_OK,
    MagneticBatch,
    TrackerBatch,
    read_log,
)

Style = Literal["rviz", "training"]
STYLES: tuple[Style, ...] = ("rviz", "training")
Truth = Literal["tracker-relative", "tracker-world"]
TRUTHS: tuple[Truth, ...] = ("tracker-relative", "tracker-world")
NS_FIELD_MODULUS = 10**9  # ros::Time's nsec field counts 0 .. 999 999 999
TRACKER_ROW_DELAY_NS = (50_000, 200_000)  # a tracker row follows its magnetic row by ~0.1 ms
_SEED_STREAM = 0x7E47  # the delay draws


@dataclass
class TextLogTruth:
    """What was written: per row, and per magnetic reading."""

    path: Path
    style: Style
    row_time_ns: np.ndarray  # (R,) host clock, absolute
    magnetic_row: np.ndarray  # (R,) bool: the row carries a newly arrived magnetic message
    tracker_row: np.ndarray  # (R,) bool: the row carries a newer tracker pose
    field_mT: np.ndarray  # (M, S, 3) float32: the values of the magnetic rows, in order
    quat: np.ndarray  # (R, 4) the ground truth written in each row (x, y, z, w)
    header_glued: bool
    static_row: np.ndarray | None = None  # (R,) bool: a static reference tracker's pose row

    @property
    def magnetic_time_ns(self) -> np.ndarray:
        return self.row_time_ns[self.magnetic_row]

    @property
    def duration_s(self) -> float:
        """From the first to the last magnetic row."""
        t = self.magnetic_time_ns
        return float(t[-1] - t[0]) / 1e9 if len(t) else 0.0

    @property
    def wraps(self) -> int:
        """How often the time column wrapped (rows whose ns field is below the row before's)."""
        ns = self.row_time_ns % NS_FIELD_MODULUS
        return int(np.sum(np.diff(ns) < 0))


def relative_poses(trackers: TrackerBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(quat, position, valid)``: the moving tracker in the base tracker's frame, per poll."""
    base = Rotation.from_quat(trackers.quat[:, 0])
    rel = base.inv() * Rotation.from_quat(trackers.quat[:, 1])
    pos = base.inv().apply(trackers.position_m[:, 1] - trackers.position_m[:, 0])
    ok = np.asarray(trackers.pose_valid).all(axis=1) & (
        np.asarray(trackers.tracking_result) == TRACKING_RUNNING_OK
    ).all(axis=1)
    return canonical_quat(rel.as_quat()), pos, ok


def world_poses(trackers: TrackerBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(quat, position, valid)``: the moving tracker in the tracking system's world frame."""
    ok = np.asarray(trackers.pose_valid)[:, 1] & (
        np.asarray(trackers.tracking_result)[:, 1] == TRACKING_RUNNING_OK
    )
    return canonical_quat(np.asarray(trackers.quat[:, 1], float)), trackers.position_m[:, 1], ok


def write_text_log(
    magnetic: MagneticBatch,
    poll_time_ns: np.ndarray,
    pose_quat: np.ndarray,
    pose_position_m: np.ndarray,
    pose_valid: np.ndarray,
    path: str | Path,
    *,
    style: Style = "rviz",
    glue_header: bool = False,
    seed: int = 0,
    static_pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> TextLogTruth:
    """Write magnetic messages (at their ``log_time_ns``, the host's receive time) and tracker
    polls as one text log; the file's modification time is set to its last row, as when the
    recorder closed it.

    ``pose_*``: the tracker poses per poll (``relative_poses`` of a :class:`TrackerBatch`).
    ``glue_header`` (``training`` only): no line break after the header. ``static_pose``
    ``(quat (4,), position (3,))``: a static reference tracker in the same pose columns, its row
    right after each tracker row (the rows alternate between the two trackers, told apart only
    by their poses, as in one of the robot's files); the poses are then both world poses.
    """
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    if glue_header and style != "training":
        raise ValueError("only the training script's header was glued to its first row")
    path = Path(path)
    h = np.asarray(magnetic.log_time_ns, np.int64)
    if len(h) == 0:
        raise ValueError("no magnetic messages to write")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, _SEED_STREAM])
    delay = rng.integers(*TRACKER_ROW_DELAY_NS, len(h))
    poll = np.asarray(poll_time_ns, np.int64)[np.asarray(pose_valid, bool)]
    quat = np.asarray(pose_quat, float)[np.asarray(pose_valid, bool)]
    pos = np.asarray(pose_position_m, float)[np.asarray(pose_valid, bool)]
    if len(poll) == 0:
        raise ValueError("no valid tracker pose to write")
    # the first row holds the newest pose by then (the first pose, if none yet)
    initial = max(int(np.searchsorted(poll, h[0], side="right")) - 1, 0)
    # after each magnetic row: the newest valid pose by then, if it is newer than the last one
    newest = np.searchsorted(poll, h + delay, side="right") - 1
    before = np.maximum(np.concatenate([[initial], np.maximum.accumulate(newest)[:-1]]), initial)
    with_pose = newest > before
    # tracker rows in the order of their poses, at least 1 ns apart
    t_pose = (h + delay)[with_pose]
    step = np.arange(len(t_pose))
    t_pose = np.maximum.accumulate(t_pose - step) + step
    # rows in time order; a magnetic row comes before a tracker row of the same time
    t_rows = np.concatenate([h, t_pose])
    is_mag = np.concatenate([np.ones(len(h), bool), np.zeros(int(with_pose.sum()), bool)])
    order = np.lexsort((~is_mag, t_rows))
    t_rows, is_mag = t_rows[order], is_mag[order]
    # each row holds the latest of each stream: magnetic message k, pose j
    k_row = np.cumsum(is_mag) - 1
    pose_event = np.concatenate([np.full(len(h), -1), newest[with_pose]])[order]
    j_row = np.maximum.accumulate(pose_event)
    j_row = np.where(j_row >= 0, j_row, initial)
    field = np.asarray(magnetic.field_mT, np.float32)
    s = field.shape[1]
    q_rows, p_rows = quat[j_row], pos[j_row]
    tracker_row = np.concatenate([np.zeros(len(h), bool), np.ones(int(with_pose.sum()), bool)])[
        order
    ]
    static_row = None
    if static_pose is not None:
        keep = np.asarray(pose_valid, bool)
        sq, sp = np.asarray(static_pose[0], float), np.asarray(static_pose[1], float)
        if sq.ndim == 2:  # per poll, as the polls: the same polls' static poses
            sq, sp = sq[keep][j_row], sp[keep][j_row]
        else:
            sq, sp = np.tile(sq, (len(j_row), 1)), np.tile(sp, (len(j_row), 1))
        t_rows, is_mag, k_row, q_rows, p_rows, tracker_row, static_row = _with_static_rows(
            t_rows, is_mag, k_row, q_rows, p_rows, tracker_row, (sq, sp)
        )
    f_rows = field[k_row].reshape(len(t_rows), s * 3)
    ns = (t_rows % NS_FIELD_MODULUS).astype(np.int64)
    _write_rows(path, style, ns, q_rows, p_rows, f_rows, s, glue_header)
    os.utime(path, ns=(int(t_rows[-1]), int(t_rows[-1])))
    return TextLogTruth(
        path=path,
        style=style,
        row_time_ns=t_rows,
        magnetic_row=is_mag,
        tracker_row=tracker_row,
        field_mT=field,
        quat=q_rows,
        header_glued=glue_header,
        static_row=static_row,
    )


def _with_static_rows(
    t_rows: np.ndarray,
    is_mag: np.ndarray,
    k_row: np.ndarray,
    q_rows: np.ndarray,
    p_rows: np.ndarray,
    tracker_row: np.ndarray,
    static_pose: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, ...]:
    """A static tracker's row after each tracker row (same magnetic values; ``static_pose``:
    its pose per row), and the rows after it (until the next tracker row) holding that pose."""
    after = np.flatnonzero(tracker_row)
    n = len(t_rows) + len(after)
    # position of every old row in the new order, and of each inserted row
    ins = np.zeros(len(t_rows), np.int64)
    ins[after] = 1
    new_pos = np.arange(len(t_rows)) + np.concatenate([[0], np.cumsum(ins)[:-1]])
    static_at = new_pos[after] + 1
    t = np.empty(n, np.int64)
    t[new_pos] = t_rows
    t[static_at] = t_rows[after] + 20_000  # 20 µs after the moving tracker's row
    t = np.maximum.accumulate(t - np.arange(n)) + np.arange(n)  # strictly increasing
    mag = np.zeros(n, bool)
    mag[new_pos] = is_mag
    k = np.empty(n, np.int64)
    k[new_pos] = k_row
    k[static_at] = k_row[after]
    sq, sp = static_pose
    q = np.empty((n, 4))
    p = np.empty((n, 3))
    q[new_pos], p[new_pos] = q_rows, p_rows
    q[static_at], p[static_at] = sq[after], sp[after]
    # the rows after a static row (until the next tracker row) hold the static pose
    static = np.zeros(n, bool)
    static[static_at] = True
    trk = np.zeros(n, bool)
    trk[new_pos] = tracker_row
    holds_static = np.maximum.accumulate(
        np.where(static, np.arange(n), -1)
    ) > np.maximum.accumulate(np.where(trk, np.arange(n), -1))
    last_static = np.maximum.accumulate(np.where(static, np.arange(n), 0))
    q[holds_static], p[holds_static] = q[last_static[holds_static]], p[last_static[holds_static]]
    return t, mag, k, q, p, trk | static, static


def _write_rows(
    path: Path,
    style: Style,
    ns: np.ndarray,
    quat: np.ndarray,
    pos: np.ndarray,
    field: np.ndarray,
    sensors: int,
    glue_header: bool,
) -> None:
    """The text itself: each style's header and number formatting (vectorised per column)."""
    if style == "rviz":
        header = "time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * sensors)
        # a C++ stream's default: 6 significant digits; the plugin ended each row with a space
        cols = [ns.astype(str)] + [
            np.char.mod("%.6g", c) for c in (*quat.T, *pos.T, *field.astype(np.float64).T)
        ]
        end = " \n"
    else:
        header = "time qx qy qz qw " + " ".join(f"mx{k} my{k} mz{k}" for k in range(sensors))
        # Python's str() of each value (the shortest text that reads back the same float)
        cols = [ns.astype(str)] + [
            np.array([repr(float(v)) for v in c])
            for c in (*quat.T, *[np.asarray(f, np.float32) for f in field.T])
        ]
        end = "\n"
    lines = cols[0]
    for c in cols[1:]:
        lines = np.char.add(np.char.add(lines, " "), c)
    body = end.join(lines.tolist()) + end
    path.write_text(header + ("" if glue_header else "\n") + body)


def magnetic_and_poses_of_log(
    log_path: str | Path, truth: Truth = "tracker-relative"
) -> tuple[MagneticBatch, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A recorded log's magnetic messages and tracker poses, for :func:`write_text_log`: the
    moving tracker relative to the base tracker, or (``tracker-world``) in the world frame."""
    if truth not in TRUTHS:
        raise ValueError(f"truth must be one of {TRUTHS}, got {truth!r}")
    pose_topic = TOPIC_TRACKER_RELATIVE if truth == "tracker-relative" else TOPIC_TRACKER_MOVING
    log = read_log(log_path, topics=[TOPIC_MAGNETIC, pose_topic, TOPIC_TRACKER_STATE])
    mag = log.stream(TOPIC_MAGNETIC)
    pose = log.stream(pose_topic)
    state = log.stream(TOPIC_TRACKER_STATE)
    batch = MagneticBatch(mag.log_time_ns, mag.publish_time_ns, mag["field_mT"], mag["status"])
    valid = (
        state["relative_valid"]
        if truth == "tracker-relative"
        else np.asarray(state["pose_valid"])[:, 1]
        & (np.asarray(state["tracking_result"])[:, 1] == TRACKING_RUNNING_OK)
    )
    return batch, pose.log_time_ns, pose["quat"], pose["position_m"], valid


def static_pose_of_log(log_path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The base tracker's world pose per poll (the legacy preset's base does not sway) as a
    static reference tracker's, with its own noise."""
    from .log_format import TOPIC_TRACKER_BASE

    base = read_log(log_path, topics=[TOPIC_TRACKER_BASE]).stream(TOPIC_TRACKER_BASE)
    return np.asarray(base["quat"], float), np.asarray(base["position_m"], float)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Write a recorded joint-calib log as the robot's text log."
    )
    parser.add_argument("log", type=Path, help="a joint-calib log (.mcap), e.g. from collect")
    parser.add_argument("-o", "--output", type=Path, required=True, help="the text log to write")
    parser.add_argument("--style", choices=STYLES, default="rviz")
    parser.add_argument("--glue-header", action="store_true", help="training style only")
    parser.add_argument("--seed", type=int, default=0, help="draws the tracker rows' delays")
    parser.add_argument(
        "--truth",
        choices=TRUTHS,
        default="tracker-relative",
        help="the ground truth's frame: the moving tracker in the base tracker's or the world's",
    )
    parser.add_argument(
        "--static-tracker",
        action="store_true",
        help="rows alternate between the moving tracker and a static reference tracker (the base "
        "tracker's pose) in one pose column group, both world poses",
    )
    args = parser.parse_args(argv)
    truth_kind: Truth = "tracker-world" if args.static_tracker else args.truth
    mag, poll, quat, pos, valid = magnetic_and_poses_of_log(args.log, truth_kind)
    static = static_pose_of_log(args.log) if args.static_tracker else None
    truth = write_text_log(
        mag,
        poll,
        quat,
        pos,
        valid,
        args.output,
        style=args.style,
        glue_header=args.glue_header,
        seed=args.seed,
        static_pose=static,
    )
    print(
        f"wrote {truth.path}: {len(truth.row_time_ns)} rows, {int(truth.magnetic_row.sum())} "
        f"magnetic, {truth.duration_s:.1f} s, the time column wraps {truth.wraps} times; ground "
        f"truth: {truth_kind} (a tracker's pose, mounting rotations in it)"
        + (", interleaved with a static tracker's rows" if static is not None else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
