"""A collection log in Rerun: sensors, trackers, ground truth, targets, states, events, metadata.

Entities (all time-varying ones on the ``log_time`` and ``frame`` timelines, sent as columns):

==================================== ===============================================================
entity                               content
==================================== ===============================================================
/magnetic/s{k}/field                 sensor k: x, y, z and |B| (mT), one row per /magnetic message
/magnetic/s{k}/faults                points at |B| where the sensor's status bits are not 0
/magnetic/s{k}/injected              simulated logs: points where the simulator injected a fault
/angles/q{i}/target                  commanded target (deg), one row per /target message
/angles/q{i}/truth                   ground truth angle (deg): simulator truth or /joint/orientation
/angles/q{i}/trackers                angle from the trackers through a mounting calibration (deg)
/angles/q{i}/trackers_uncalibrated   Euler angles of the raw relative tracker orientation (deg)
/state/sensor_s{k}                   "ok" or the names of the status bits set
/state/tracker_base, _moving         "Running_OK", "pose invalid", "disconnected", …
/state/relative_pose                 "valid" / "invalid" (both poses valid and tracking OK)
/world/tracker_base, _moving         tracker poses in the tracking world (Transform3D + axes)
/world/tracker_base/relative         the relative pose: arrow from the base to the moving tracker
/joint/ball                          ball orientation (Transform3D), sphere and magnet boxes below
/joint/socket/sensors, ring, field   sensors on the socket; field arrows in the socket frame
/events                              the log's /events as a text log
/metadata/session                    rig, session, devices, channels, faults (markdown)
==================================== ===============================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import (
    INJECT_NAMES,
    SENSOR_STATUS_NAMES,
    TOPIC_EVENTS,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TRACKER_ROLES,
    TRACKING_CALIBRATING_IN_PROGRESS,
    TRACKING_CALIBRATING_OUT_OF_RANGE,
    TRACKING_FALLBACK_ROTATION_ONLY,
    TRACKING_RUNNING_OK,
    TRACKING_RUNNING_OUT_OF_RANGE,
    TRACKING_UNINITIALIZED,
    Log,
)
from joint_calib.rig import Rig
from joint_calib.rotations import compose, quat_to_euler

from .columns import (
    AXIS_COLORS,
    FAULT_COLOR,
    INJECTED_COLOR,
    MAGNITUDE_COLOR,
    TARGET_COLOR,
    TRACKERS_COLOR,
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

TRACKING_RESULT_NAMES = {
    TRACKING_UNINITIALIZED: "Uninitialized",
    TRACKING_CALIBRATING_IN_PROGRESS: "Calibrating_InProgress",
    TRACKING_CALIBRATING_OUT_OF_RANGE: "Calibrating_OutOfRange",
    TRACKING_RUNNING_OK: "Running_OK",
    TRACKING_RUNNING_OUT_OF_RANGE: "Running_OutOfRange",
    TRACKING_FALLBACK_ROTATION_ONLY: "Fallback_RotationOnly",
}
VIEWED_TOPICS = (
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_EVENTS,
    TOPIC_SIM_TRUTH,
)
"""The channels the review decodes; others (/sim/tracker_truth) are listed in the session page
but not decoded, which saves a seventh of the reading time of a simulated log."""

# foxglove.Log levels → Rerun text log levels
_LOG_LEVELS = {1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "CRITICAL"}


@dataclass(frozen=True)
class Mounting:
    """The two tracker mounting rotations: R_rel = X · R(q) · Y (X maps the base
    tracker's frame to the joint's base, Y the moving link to the moving tracker)."""

    base_quat: np.ndarray  # X: base tracker → joint base (socket) frame, (x, y, z, w)
    moving_quat: np.ndarray  # Y: moving link (ball) → moving tracker
    source: str

    def joint_rotation(self, relative_quat: np.ndarray) -> Rotation:
        """R(q) = X⁻¹ · R_rel · Y⁻¹ for each relative tracker orientation."""
        x, y = Rotation.from_quat(self.base_quat), Rotation.from_quat(self.moving_quat)
        return compose(x.inv(), Rotation.from_quat(safe_quats(relative_quat)), y.inv())


@dataclass
class Orientation:
    """One orientation series of the ball (ground truth, trackers or a prediction)."""

    key: str  # entity leaf: "truth", "trackers", "trackers_uncalibrated", "predicted"
    label: str  # what it is, shown in the 3D view and the session document
    time_ns: np.ndarray
    q: np.ndarray  # (N, 3) rad, rig convention
    quat: np.ndarray  # (N, 4)
    valid: np.ndarray  # (N,) bool


def mounting_from_file(path: str | Path) -> Mounting:
    """Read a mounting calibration through calibrate's reader: the file ``joint-calib calibrate``
    writes, a dataset (its directory or ``meta/info.json``) or any JSON holding
    ``mount_base_quat`` and ``mount_moving_quat`` (a mounting estimate, a simulator's truth)."""
    from joint_calib.calibrate.calibration import read_mounting

    x, y, what = read_mounting(path)
    return Mounting(x, y, source=what)


def sim_mounting(log: Log) -> Mounting | None:
    """A simulated log's true mounting rotations from its ``sim_truth`` metadata."""
    from joint_calib.calibrate.calibration import find_mounting

    found = find_mounting(log.meta_json("sim_truth"))
    return (
        Mounting(found[0], found[1], source="the simulator's true mounting (sim_truth metadata)")
        if found
        else None
    )


def log_orientations(log: Log, euler: str, mounting: Mounting | None) -> list[Orientation]:
    """Every orientation of the ball the log yields, the most trustworthy first.

    Simulated logs: the simulator's truth. Imported logs: /joint/orientation. Logs with trackers:
    the relative orientation mapped through ``mounting`` (a calibration, or the simulator's true
    mounting), else the raw relative orientation, which still holds both mounting rotations.
    """
    out: list[Orientation] = []
    if TOPIC_SIM_TRUTH in log.streams and len(log.streams[TOPIC_SIM_TRUTH]):
        st = log.streams[TOPIC_SIM_TRUTH]
        out.append(
            Orientation(
                "truth",
                "simulator truth",
                st.log_time_ns,
                st["q"],
                st["quat"],
                np.ones(len(st), bool),
            )
        )
    if TOPIC_JOINT_ORIENTATION in log.streams and len(log.streams[TOPIC_JOINT_ORIENTATION]):
        jo = log.streams[TOPIC_JOINT_ORIENTATION]
        if not out:
            out.append(
                Orientation(
                    "truth",
                    "joint orientation (/joint/orientation)",
                    jo.log_time_ns,
                    jo["q"],
                    jo["quat"],
                    jo["valid"],
                )
            )
    if TOPIC_TRACKER_RELATIVE in log.streams and len(log.streams[TOPIC_TRACKER_RELATIVE]):
        rel = log.streams[TOPIC_TRACKER_RELATIVE]
        valid = _relative_valid(log, rel.log_time_ns)
        if mounting is not None:
            rot = mounting.joint_rotation(rel["quat"])
            quat = rot.as_quat()
            out.append(
                Orientation(
                    "trackers",
                    f"trackers via {mounting.source}",
                    rel.log_time_ns,
                    quat_to_euler(quat, euler),
                    quat,
                    valid,
                )
            )
        else:
            quat = safe_quats(rel["quat"])
            out.append(
                Orientation(
                    "trackers_uncalibrated",
                    "trackers, uncalibrated: raw relative orientation (still holds "
                    "both mounting rotations)",
                    rel.log_time_ns,
                    quat_to_euler(quat, euler),
                    quat,
                    valid,
                )
            )
    return out


def _relative_valid(log: Log, time_ns: np.ndarray) -> np.ndarray:
    st = log.streams.get(TOPIC_TRACKER_STATE)
    if st is None or len(st) == 0:
        return np.ones(len(time_ns), bool)
    idx = np.clip(np.searchsorted(st.log_time_ns, time_ns, side="right") - 1, 0, len(st) - 1)
    return st["relative_valid"][idx]


def sensor_status_labels(status: np.ndarray) -> np.ndarray:
    """Per-sample label of one sensor's status bits: "ok" or e.g. "frozen+reset"."""
    status = np.asarray(status, dtype=np.uint32)
    labels = np.full(status.shape, "", dtype=object)
    for bit, name in SENSOR_STATUS_NAMES.items():
        has = (status & bit) != 0
        labels[has] = np.where(labels[has] == "", name, labels[has] + "+" + name)
    known = 0
    for bit in SENSOR_STATUS_NAMES:
        known |= bit
    unknown = (status & ~np.uint32(known)) != 0
    labels[unknown] = np.where(labels[unknown] == "", "other", labels[unknown] + "+other")
    labels[labels == ""] = "ok"
    return labels.astype(str)


def tracker_state_labels(
    connected: np.ndarray, pose_valid: np.ndarray, result: np.ndarray
) -> np.ndarray:
    """Per-poll label of one tracker: "disconnected", "pose invalid: <result>" or the result."""
    uniq, inv = np.unique(np.asarray(result), return_inverse=True)
    names = [TRACKING_RESULT_NAMES.get(int(r), f"result {int(r)}") for r in uniq]
    # every label the polls can have, then one index per poll (no per-poll Python)
    table = np.array([*names, *(f"pose invalid: {n}" for n in names), "disconnected"], dtype=str)
    idx = np.where(np.asarray(pose_valid, bool), inv, inv + len(uniq))
    idx = np.where(np.asarray(connected, bool), idx, 2 * len(uniq))
    return table[idx]


def send_log(
    sender: Sender,
    log: Log,
    *,
    rig: Rig,
    geometry: JointGeometry,
    orientations: list[Orientation],
) -> list[tuple[float, float] | None]:
    """Send every stream of ``log`` into the recording; returns each sensor's plot range."""
    rec = sender.rec
    rec.log(
        "/world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True
    )  # OpenVR's tracking space is y-up
    rec.log("/joint", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # socket PCB in the xy plane
    ranges = _send_magnetic(sender, log, geometry)
    _send_targets(sender, log)
    _send_orientations(sender, orientations, geometry)
    _send_trackers(sender, log, rig)
    _send_events(sender, log)
    return ranges


def _send_magnetic(
    sender: Sender, log: Log, geometry: JointGeometry
) -> list[tuple[float, float] | None]:
    """Each sensor's field, faults and state; returns each sensor's plot range (good readings)."""
    mag = log.streams.get(TOPIC_MAGNETIC)
    if mag is None or len(mag) == 0:
        return []
    t = mag.log_time_ns
    field = mag["field_mT"].astype(np.float64)  # (N, S, 3)
    status = mag["status"]
    mags = magnitude(field)
    ranges: list[tuple[float, float] | None] = []
    for k in range(field.shape[1]):
        base = f"/magnetic/s{k}"
        series = np.column_stack([field[:, k, :], mags[:, k]])
        rng = robust_range(series, status[:, k] == 0)
        ranges.append(rng)
        rail = 0.95 * rng[1] if rng else None
        sender.static(
            f"{base}/field",
            rr.SeriesLines(
                names=[f"s{k} x", f"s{k} y", f"s{k} z", f"s{k} |B|"],
                colors=[*AXIS_COLORS, MAGNITUDE_COLOR],
                widths=[1, 1, 1, 1.5],
            ),
        )
        sender.scalars(f"{base}/field", t, series)
        bad = status[:, k] != 0
        if np.any(bad):
            sender.static(
                f"{base}/faults",
                rr.SeriesPoints(
                    names=[f"s{k} fault (status ≠ 0)"],
                    colors=[FAULT_COLOR],
                    markers=["cross"],
                    marker_sizes=[4],
                ),
            )
            sender.scalars(f"{base}/faults", t[bad], on_rail(mags[bad, k], rail))
        sender.states(f"/state/sensor_s{k}", t, sensor_status_labels(status[:, k]))
    truth = log.streams.get(TOPIC_SIM_TRUTH)
    if truth is not None and len(truth) and truth["injected"].size:
        inj = truth["injected"]
        true_mag = magnitude(truth["field_true_mT"])
        for k in range(min(inj.shape[1], field.shape[1])):
            hit = inj[:, k] != 0
            if np.any(hit):
                kinds = "/".join(INJECT_NAMES.values())
                sender.static(
                    f"/magnetic/s{k}/injected",
                    rr.SeriesPoints(
                        names=[f"s{k} injected ({kinds})"],
                        colors=[INJECTED_COLOR],
                        markers=["diamond"],
                        marker_sizes=[3],
                    ),
                )
                span = ranges[k]
                rail = 0.95 * span[1] if span else None
                sender.scalars(
                    f"/magnetic/s{k}/injected",
                    truth.log_time_ns[hit],
                    on_rail(true_mag[hit, k], rail),
                )
    # Field arrows at the sensors, in the socket frame: one row per reading, S arrows each.
    s = min(field.shape[1], geometry.sensor_count)
    if s:
        vec = np.nan_to_num(field_in_socket_frame(geometry, field)) * FIELD_ARROW_M_PER_MT
        origins = np.broadcast_to(geometry.sensor_positions_m[:s], vec.shape)
        cols = rr.Arrows3D.columns(
            vectors=vec.reshape(-1, 3), origins=origins.reshape(-1, 3)
        ).partition([s] * len(t))
        sender.static(
            "/joint/socket/field", rr.Arrows3D.from_fields(colors=[(255, 220, 80)], radii=[0.0003])
        )
        sender.send("/joint/socket/field", t, cols)
    return ranges


def _send_targets(sender: Sender, log: Log) -> None:
    tg = log.streams.get(TOPIC_TARGET)
    if tg is None or len(tg) == 0:
        return
    deg = np.degrees(tg["q"])
    for i in range(3):
        sender.static(
            f"/angles/q{i}/target",
            rr.SeriesLines(names=[f"q{i} target (deg)"], colors=[TARGET_COLOR], widths=[1]),
        )
        sender.scalars(f"/angles/q{i}/target", tg.log_time_ns, deg[:, i])


ORIENTATION_COLORS = {
    "truth": TRUTH_COLOR,
    "trackers": TRACKERS_COLOR,
    "trackers_uncalibrated": TRACKERS_COLOR,
}


def _send_orientations(
    sender: Sender, orientations: list[Orientation], geometry: JointGeometry
) -> None:
    """Angles of every ground-truth series, and the ball oriented by the first (best) one."""
    for o in orientations:
        deg = np.where(
            o.valid[:, None], np.degrees(o.q), np.nan
        )  # invalid tracker rows show as gaps
        color = ORIENTATION_COLORS.get(o.key, TRUTH_COLOR)
        for i in range(3):
            sender.static(
                f"/angles/q{i}/{o.key}",
                rr.SeriesLines(
                    names=[f"q{i} {o.key.replace('_', ' ')} (deg)"], colors=[color], widths=[1.5]
                ),
            )
            sender.scalars(f"/angles/q{i}/{o.key}", o.time_ns, deg[:, i])
    log_socket(sender.rec, geometry)
    if orientations:
        best = orientations[0]
        log_ball(sender.rec, geometry, "/joint/ball", label=f"ball · {best.label}")
        sender.send(
            "/joint/ball", best.time_ns, rr.Transform3D.columns(quaternion=safe_quats(best.quat))
        )


def _send_trackers(sender: Sender, log: Log, rig: Rig) -> None:
    serials = {"base": rig.trackers.base_serial, "moving": rig.trackers.moving_serial}
    for role, topic in (("base", TOPIC_TRACKER_BASE), ("moving", TOPIC_TRACKER_MOVING)):
        st = log.streams.get(topic)
        if st is None or len(st) == 0:
            continue
        entity = f"/world/tracker_{role}"
        sender.static(entity, rr.TransformAxes3D(0.08))
        sender.static(
            f"{entity}/body",
            rr.Boxes3D(
                half_sizes=[[0.035, 0.035, 0.015]],
                colors=[(200, 200, 210)],
                labels=[f"{role} {serials[role]}"],
                show_labels=True,
            ),
        )
        sender.send(
            entity,
            st.log_time_ns,
            rr.Transform3D.columns(translation=st["position_m"], quaternion=safe_quats(st["quat"])),
        )
        # A decimated path of the tracker through the session (≤ 4000 points): where it went.
        step = max(1, len(st) // 4000)
        path = st["position_m"][::step]
        path = path[np.all(np.isfinite(path), axis=1)]
        if len(path) > 1:
            sender.static(
                f"/world/paths/{role}",
                rr.LineStrips3D([path], colors=[(120, 120, 140)], radii=0.001),
            )
    rel = log.streams.get(TOPIC_TRACKER_RELATIVE)
    if rel is not None and len(rel):
        entity = "/world/tracker_base/relative"
        sender.static(
            entity,
            rr.Arrows3D.from_fields(
                colors=[TRACKERS_COLOR],
                radii=[0.003],
                labels=["relative pose (moving in base frame)"],
            ),
        )
        sender.send(
            entity,
            rel.log_time_ns,
            rr.Arrows3D.columns(
                vectors=np.nan_to_num(rel["position_m"]), origins=np.zeros_like(rel["position_m"])
            ),
        )
    st = log.streams.get(TOPIC_TRACKER_STATE)
    if st is not None and len(st):
        for k, role in enumerate(TRACKER_ROLES):
            sender.states(
                f"/state/tracker_{role}",
                st.log_time_ns,
                tracker_state_labels(
                    st["connected"][:, k], st["pose_valid"][:, k], st["tracking_result"][:, k]
                ),
            )
        sender.states(
            "/state/relative_pose",
            st.log_time_ns,
            np.where(st["relative_valid"], "valid", "invalid"),
        )


def _send_events(sender: Sender, log: Log) -> None:
    ev = log.streams.get(TOPIC_EVENTS)
    if ev is None or len(ev) == 0:
        return
    levels = [_LOG_LEVELS.get(int(v), "INFO") for v in ev["level"].tolist()]
    sender.send(
        "/events", ev.log_time_ns, rr.TextLog.columns(text=ev["message"].astype(str), level=levels)
    )
