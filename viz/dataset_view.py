"""A dataset in Rerun: the features, the ground truth, the split and the flagged samples.

Entities (one row per dataset row unless said otherwise, on ``log_time`` = ``time_ns`` and
``frame`` = row number in time order):

============================ ====================================================================
/magnetic/s{k}/field         x, y, z, |B| (mT) of ``mag_s{k}_*``
/magnetic/s{k}/faults        points at |B| (0 where missing) on rows with ``mag_s{k}_ok`` False
/angles/q{i}/target          ``target_q{i}`` (deg)
/angles/q{i}/truth           ``q{i}`` (deg); NaN (a gap) where ``gt_valid`` is False
/state/split                 train / val / test / guard (a row per change)
/state/episode               "episode N" (a row per change)
/state/ground_truth          "valid" / "invalid" from ``gt_valid`` (a row per change)
/state/sensor_s{k}           "ok" / "flagged" from ``mag_s{k}_ok`` (a row per change)
/joint/ball                  orientation from ``quat_*`` (the sphere and magnets below it)
/joint/socket/field          field arrows at the sensors (socket frame)
/metadata/dataset            meta/info.json, row counts, flags (markdown)
============================ ====================================================================
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import rerun as rr

from joint_calib.calibrate.dataset import arrays_from_frames

from .columns import (
    AXIS_COLORS,
    FAULT_COLOR,
    MAGNITUDE_COLOR,
    TARGET_COLOR,
    TRUTH_COLOR,
    Sender,
    magnitude,
    on_rail,
    robust_range,
    safe_quats,
)
from .geometry import (
    FIELD_ARROW_M_PER_MT,
    JointGeometry,
    field_in_socket_frame,
    log_ball,
    log_socket,
)
from .log_view import Orientation


def ordered_frames(frames: pd.DataFrame) -> pd.DataFrame:
    """Rows in time order (the ``frame`` timeline is the position in this order)."""
    order = np.argsort(arrays_from_frames(frames).time_ns, kind="stable")
    return frames.iloc[order].reset_index(drop=True)


def dataset_orientation(frames: pd.DataFrame) -> Orientation:
    rows = arrays_from_frames(frames)
    return Orientation(
        "truth", "dataset ground truth (quat_*, q*)", rows.time_ns, rows.q, rows.quat, rows.gt_valid
    )


def send_dataset(
    sender: Sender, frames: pd.DataFrame, sensor_count: int, geometry: JointGeometry
) -> list[tuple[float, float] | None]:
    """Send a dataset's rows (already in time order, see :func:`ordered_frames`); returns each
    sensor's plot range (over the rows flagged ok)."""
    rec = sender.rec
    rec.log("/joint", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rows = arrays_from_frames(frames, sensor_count)
    t = rows.time_ns
    field = rows.field_mT.astype(np.float64)  # (N, S, 3)
    mags = magnitude(field)
    ranges: list[tuple[float, float] | None] = []
    for k in range(sensor_count):
        base = f"/magnetic/s{k}"
        ok = rows.ok[:, k]
        series = np.column_stack([field[:, k, :], mags[:, k]])
        rng = robust_range(series, ok)
        ranges.append(rng)
        sender.static(
            f"{base}/field",
            rr.SeriesLines(
                names=[f"s{k} x", f"s{k} y", f"s{k} z", f"s{k} |B|"],
                colors=[*AXIS_COLORS, MAGNITUDE_COLOR],
            ),
        )
        sender.scalars(f"{base}/field", t, series)
        if not ok.all():
            sender.static(
                f"{base}/faults",
                rr.SeriesPoints(
                    names=[f"s{k} flagged"],
                    colors=[FAULT_COLOR],
                    markers=["cross"],
                    marker_sizes=[4],
                ),
            )
            sender.scalars(
                f"{base}/faults", t[~ok], on_rail(mags[~ok, k], 0.95 * rng[1] if rng else None)
            )
        sender.states(f"/state/sensor_s{k}", t, np.where(ok, "ok", "flagged"))

    gt_valid = rows.gt_valid
    targets = rows.target
    truth = np.where(gt_valid[:, None], rows.q, np.nan)
    for i in range(3):
        if np.any(np.isfinite(targets[:, i])):
            sender.static(
                f"/angles/q{i}/target",
                rr.SeriesLines(names=[f"q{i} target (deg)"], colors=[TARGET_COLOR]),
            )
            sender.scalars(f"/angles/q{i}/target", t, np.degrees(targets[:, i]))
        sender.static(
            f"/angles/q{i}/truth",
            rr.SeriesLines(names=[f"q{i} truth (deg)"], colors=[TRUTH_COLOR], widths=[1.5]),
        )
        sender.scalars(f"/angles/q{i}/truth", t, np.degrees(truth[:, i]))

    sender.states("/state/split", t, rows.split.astype(str))
    sender.states("/state/episode", t, np.char.add("episode ", rows.episode.astype(str)))
    sender.states("/state/ground_truth", t, np.where(gt_valid, "valid", "invalid"))

    log_socket(rec, geometry)
    log_ball(rec, geometry, "/joint/ball", label="ball · dataset ground truth")
    sender.send(
        "/joint/ball",
        t,
        rr.Transform3D.columns(quaternion=safe_quats(rows.quat)),
    )
    s = min(sensor_count, geometry.sensor_count)
    if s:
        vec = np.nan_to_num(field_in_socket_frame(geometry, field)) * FIELD_ARROW_M_PER_MT
        origins = np.broadcast_to(geometry.sensor_positions_m[:s], vec.shape)
        sender.static(
            "/joint/socket/field", rr.Arrows3D.from_fields(colors=[(255, 220, 80)], radii=[0.0003])
        )
        sender.send(
            "/joint/socket/field",
            t,
            rr.Arrows3D.columns(
                vectors=vec.reshape(-1, 3), origins=origins.reshape(-1, 3)
            ).partition([s] * len(t)),
        )
    return ranges
