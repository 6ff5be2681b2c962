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

from collections.abc import Callable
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
    Stream,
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
    FrameIndex,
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
    present = {t for t, st in log.streams.items() if len(st)}
    state = log.streams.get(TOPIC_TRACKER_STATE)
    return stream_orientations(
        log.streams,
        euler,
        mounting,
        present,
        lambda t: _relative_valid(state, t),
    )


def stream_orientations(
    streams: dict[str, Stream],
    euler: str,
    mounting: Mounting | None,
    present: set[str],
    relative_valid: Callable[[np.ndarray], np.ndarray],
) -> list[Orientation]:
    """:func:`log_orientations` of ``streams`` (a whole log or one window of it): which series
    there are follows ``present`` (the topics with rows anywhere in the log); a window without
    a series' rows gives it empty."""
    out: list[Orientation] = []
    if TOPIC_SIM_TRUTH in present:
        st = streams.get(TOPIC_SIM_TRUTH)
        out.append(
            _orientation("truth", "simulator truth", st, "quat", lambda s: np.ones(len(s), bool))
        )
    if TOPIC_JOINT_ORIENTATION in present and not out:
        jo = streams.get(TOPIC_JOINT_ORIENTATION)
        out.append(
            _orientation(
                "truth", "joint orientation (/joint/orientation)", jo, "quat", lambda s: s["valid"]
            )
        )
    if TOPIC_TRACKER_RELATIVE in present:
        rel = streams.get(TOPIC_TRACKER_RELATIVE)
        rows = rel is not None and len(rel) > 0
        valid = relative_valid(rel.log_time_ns) if rows and rel is not None else np.zeros(0, bool)
        if mounting is not None:
            key, label = "trackers", f"trackers via {mounting.source}"
        else:
            key = "trackers_uncalibrated"
            label = (
                "trackers, uncalibrated: raw relative orientation (still holds "
                "both mounting rotations)"
            )
        if rows and rel is not None:
            if mounting is not None:
                quat = mounting.joint_rotation(rel["quat"]).as_quat()
            else:
                quat = safe_quats(rel["quat"])
            out.append(
                Orientation(key, label, rel.log_time_ns, quat_to_euler(quat, euler), quat, valid)
            )
        else:
            out.append(_orientation(key, label, None, "quat", lambda s: s.log_time_ns))
    return out


def _orientation(
    key: str,
    label: str,
    st: Stream | None,
    quat: str,
    valid: Callable[[Stream], np.ndarray],
) -> Orientation:
    if st is None or len(st) == 0:
        return Orientation(
            key, label, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, bool)
        )
    return Orientation(key, label, st.log_time_ns, st["q"], st[quat], valid(st))


def _relative_valid(st: Stream | None, time_ns: np.ndarray) -> np.ndarray:
    if st is None or len(st) == 0:
        return np.ones(len(time_ns), bool)
    return _latest(st.log_time_ns, st["relative_valid"], time_ns)


def _latest(state_ns: np.ndarray, valid: np.ndarray, time_ns: np.ndarray) -> np.ndarray:
    """The state at or before each time (the first state for a time before them all)."""
    idx = np.clip(np.searchsorted(state_ns, time_ns, side="right") - 1, 0, len(state_ns) - 1)
    return valid[idx]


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
    ranges = _send_magnetic(sender, log.streams, geometry)
    _send_targets(sender, log.streams)
    _send_orientations(sender, orientations, geometry)
    _send_trackers(sender, log.streams, rig)
    _send_events(sender, log.streams)
    return ranges


def _send_magnetic(
    sender: Sender, streams: dict[str, Stream], geometry: JointGeometry
) -> list[tuple[float, float] | None]:
    """Each sensor's field, faults and state; returns each sensor's plot range (good readings)."""
    mag = streams.get(TOPIC_MAGNETIC)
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
        sender.static(f"{base}/field", _field_lines(k))
        sender.scalars(f"{base}/field", t, series)
        bad = status[:, k] != 0
        if np.any(bad):
            sender.static(f"{base}/faults", _fault_points(k))
            sender.scalars(f"{base}/faults", t[bad], on_rail(mags[bad, k], rail))
        sender.states(f"/state/sensor_s{k}", t, sensor_status_labels(status[:, k]))
    truth = streams.get(TOPIC_SIM_TRUTH)
    if truth is not None and len(truth) and truth["injected"].size:
        inj = truth["injected"]
        true_mag = magnitude(truth["field_true_mT"])
        for k in range(min(inj.shape[1], field.shape[1])):
            hit = inj[:, k] != 0
            if np.any(hit):
                sender.static(f"/magnetic/s{k}/injected", _injected_points(k))
                span = ranges[k]
                rail = 0.95 * span[1] if span else None
                sender.scalars(
                    f"/magnetic/s{k}/injected",
                    truth.log_time_ns[hit],
                    on_rail(true_mag[hit, k], rail),
                )
    _send_field_arrows(sender, t, field, geometry)
    return ranges


def _send_field_arrows(
    sender: Sender, t: np.ndarray, field: np.ndarray, geometry: JointGeometry
) -> None:
    """Field arrows at the sensors, in the socket frame: one row per reading, S arrows each."""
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


def _field_lines(k: int) -> rr.SeriesLines:
    return rr.SeriesLines(
        names=[f"s{k} x", f"s{k} y", f"s{k} z", f"s{k} |B|"],
        colors=[*AXIS_COLORS, MAGNITUDE_COLOR],
        widths=[1, 1, 1, 1.5],
    )


def _fault_points(k: int) -> rr.SeriesPoints:
    return rr.SeriesPoints(
        names=[f"s{k} fault (status ≠ 0)"],
        colors=[FAULT_COLOR],
        markers=["cross"],
        marker_sizes=[4],
    )


def _injected_points(k: int) -> rr.SeriesPoints:
    kinds = "/".join(INJECT_NAMES.values())
    return rr.SeriesPoints(
        names=[f"s{k} injected ({kinds})"],
        colors=[INJECTED_COLOR],
        markers=["diamond"],
        marker_sizes=[3],
    )


def _send_targets(sender: Sender, streams: dict[str, Stream]) -> None:
    tg = streams.get(TOPIC_TARGET)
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
    sender: Sender, orientations: list[Orientation], geometry: JointGeometry, *, first: bool = True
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
    if first:  # a log sent window by window draws the socket and the ball once
        log_socket(sender.rec, geometry)
    if orientations:
        best = orientations[0]
        if first:
            log_ball(sender.rec, geometry, "/joint/ball", label=f"ball · {best.label}")
        sender.send(
            "/joint/ball", best.time_ns, rr.Transform3D.columns(quaternion=safe_quats(best.quat))
        )


def _send_trackers(
    sender: Sender, streams: dict[str, Stream], rig: Rig, *, paths: bool = True
) -> None:
    serials = {"base": rig.trackers.base_serial, "moving": rig.trackers.moving_serial}
    for role, topic in (("base", TOPIC_TRACKER_BASE), ("moving", TOPIC_TRACKER_MOVING)):
        st = streams.get(topic)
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
        if paths:
            send_path(sender, role, st["position_m"])
    rel = streams.get(TOPIC_TRACKER_RELATIVE)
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
    st = streams.get(TOPIC_TRACKER_STATE)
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


def send_path(sender: Sender, role: str, position_m: np.ndarray, step: int | None = None) -> None:
    """A decimated path of the tracker through the session (≤ 4000 points): where it went;
    ``step=1`` where the rows are decimated already."""
    step = _path_step(len(position_m)) if step is None else step
    path = position_m[::step]
    path = path[np.all(np.isfinite(path), axis=1)]
    if len(path) > 1:
        sender.static(
            f"/world/paths/{role}",
            rr.LineStrips3D([path], colors=[(120, 120, 140)], radii=0.001),
        )


def _send_events(sender: Sender, streams: dict[str, Stream]) -> None:
    ev = streams.get(TOPIC_EVENTS)
    if ev is None or len(ev) == 0:
        return
    levels = [_LOG_LEVELS.get(int(v), "INFO") for v in ev["level"].tolist()]
    sender.send(
        "/events", ev.log_time_ns, rr.TextLog.columns(text=ev["message"].astype(str), level=levels)
    )


class WindowedLog:
    """Sends a log window by window (:class:`~joint_calib.collect.log_format.LogWindows`), as
    :func:`send_log` sends it whole: the same entities, rows and timelines.

    Each window's rows go out as they come. What needs the whole log waits for :meth:`finish`,
    from what is kept (small beside the log's arrays): each sensor's plot range (from the
    magnetic field and status) and the fault and injection markers drawn on its rail, the
    trackers' paths (their positions), and, for the session page, every stream's times with the
    few columns it counts. ``present`` (the topics with rows anywhere in the log, from the
    summary's statistics) says which orientation series there are before their first row.
    """

    def __init__(
        self,
        sender: Sender,
        *,
        rig: Rig,
        geometry: JointGeometry,
        mounting: Mounting | None,
        counts: dict[str, int],
    ) -> None:
        self.sender, self.rig, self.geometry = sender, rig, geometry
        self.mounting, self.counts = mounting, counts
        self.present = {topic for topic, n in counts.items() if n > 0}
        self.first = True
        self.started = False
        self.mag_before = 0  # magnetic samples in the windows sent
        self.sensor_count: int | None = None
        self.faults: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self.injected: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.positions: dict[str, tuple[int, int, list[np.ndarray]]] = {}  # step, rows, kept
        self.state: tuple[np.ndarray, np.ndarray] | None = None  # the last tracker state seen
        self.kept: dict[str, _KeptStream] = {}
        self.orientation_labels: list[str] = []
        self._window: dict[str, Stream] = {}
        self.field = _Growing(counts.get(TOPIC_MAGNETIC, 0))
        sender.once = True

    def send(self, streams: dict[str, Stream]) -> None:
        """One window's streams (each in log-time order, every row later than the last
        window's)."""
        sender, rec = self.sender, self.sender.rec
        mag = streams.get(TOPIC_MAGNETIC)
        ref = mag.log_time_ns if mag is not None else np.zeros(0, np.int64)
        sender.frames = FrameIndex(
            ref, before=self.mag_before, no_samples=TOPIC_MAGNETIC not in self.present
        )
        if self.first:
            rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
            rec.log("/joint", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        starts = [int(s.log_time_ns[0]) for s in streams.values() if len(s)]
        if starts and not self.started:  # the first rows of the log are in this window
            rec.send_recording_start_time_nanos(min(starts))
            self.started = True
        self._window = streams
        self._magnetic(streams)
        _send_targets(sender, streams)
        orientations = stream_orientations(
            streams, self.rig.joint.euler, self.mounting, self.present, self._relative_valid
        )
        self.orientation_labels = [o.label for o in orientations]
        _send_orientations(sender, orientations, self.geometry, first=self.first)
        _send_trackers(sender, streams, self.rig, paths=False)
        for role, topic in (("base", TOPIC_TRACKER_BASE), ("moving", TOPIC_TRACKER_MOVING)):
            st = streams.get(topic)
            if st is not None and len(st):  # the path's rows: every step-th of the log
                step, rows, path = self.positions.setdefault(
                    role, (_path_step(self.counts.get(topic, 0)), 0, [])
                )
                first = -rows % step
                path.append(st["position_m"][first::step])
                self.positions[role] = (step, rows + len(st), path)
        st = streams.get(TOPIC_TRACKER_STATE)
        if st is not None and len(st):
            self.state = (st.log_time_ns[-1:], st["relative_valid"][-1:])
        _send_events(sender, streams)
        for topic, stream in streams.items():
            kept = self.kept.get(topic)
            if kept is None:
                kept = self.kept[topic] = _KeptStream(stream.schema, self.counts.get(topic, 0))
            kept.add(stream)
        self.mag_before += len(ref)
        self.first = False

    def _relative_valid(self, time_ns: np.ndarray) -> np.ndarray:
        """Whether the tracker state at or before each time had both poses valid; that state
        may be the last of an earlier window."""
        st = self._window.get(TOPIC_TRACKER_STATE)
        times, valid = self.state if self.state is not None else (None, None)
        if st is not None and len(st):
            times = st.log_time_ns if times is None else np.concatenate((times, st.log_time_ns))
            valid = (
                st["relative_valid"]
                if valid is None
                else np.concatenate((valid, st["relative_valid"]))
            )
        if times is None or valid is None:
            return np.ones(len(time_ns), bool)
        return _latest(times, valid, time_ns)

    def _magnetic(self, streams: dict[str, Stream]) -> None:
        sender = self.sender
        mag = streams.get(TOPIC_MAGNETIC)
        if mag is not None and len(mag):
            t = mag.log_time_ns
            field = mag["field_mT"].astype(np.float64)  # (N, S, 3)
            status = mag["status"]
            mags = magnitude(field)
            if self.sensor_count is None:
                self.sensor_count = field.shape[1]
            self.field.add(mag["field_mT"])  # float32, as read: the plot ranges' input
            for k in range(field.shape[1]):
                base = f"/magnetic/s{k}"
                sender.static(f"{base}/field", _field_lines(k))
                sender.scalars(f"{base}/field", t, np.column_stack([field[:, k, :], mags[:, k]]))
                bad = status[:, k] != 0
                if np.any(bad):  # drawn on the plot's rail, which the whole log sets: at the end
                    self.faults.setdefault(k, []).append(
                        (t[bad], sender.frames.frames(t[bad]), mags[bad, k])
                    )
                sender.states(f"/state/sensor_s{k}", t, sensor_status_labels(status[:, k]))
            _send_field_arrows(sender, t, field, self.geometry)
        truth = streams.get(TOPIC_SIM_TRUTH)
        if truth is not None and len(truth) and truth["injected"].size:
            hit = truth["injected"] != 0
            rows = np.any(hit, axis=1)
            if np.any(rows):
                t = truth.log_time_ns[rows]
                true_mag = magnitude(truth["field_true_mT"][rows])
                self.injected.append((t, sender.frames.frames(t), true_mag, hit[rows]))

    def finish(self) -> tuple[list[tuple[float, float] | None], dict[str, Stream]]:
        """What needs the whole log: each sensor's plot range (returned), the fault and
        injection markers on it, the trackers' paths; and the log's streams as kept (times,
        and the columns the session page counts)."""
        sender = self.sender
        kept = {topic: k.stream(topic) for topic, k in self.kept.items()}
        ranges: list[tuple[float, float] | None] = []
        if self.sensor_count is not None:
            field, status = self.field.array(), kept[TOPIC_MAGNETIC]["status"]
            for k in range(self.sensor_count):  # one sensor at a time: the log's field is big
                axes = field[:, k, :].astype(np.float64)
                series = np.column_stack([axes, magnitude(axes)])
                del axes
                ranges.append(robust_range(series, status[:, k] == 0))
                del series
            del field
            self.field = _Growing(0)
            for k, found in sorted(self.faults.items()):
                span = ranges[k]
                rail = 0.95 * span[1] if span else None
                sender.static(f"/magnetic/s{k}/faults", _fault_points(k))
                t, frames, values = (np.concatenate(x) for x in zip(*found, strict=True))
                sender.scalars(f"/magnetic/s{k}/faults", t, on_rail(values, rail), frames=frames)
            if self.injected:
                t, frames, true_mag, hit = (
                    np.concatenate(x) for x in zip(*self.injected, strict=True)
                )
                for k in range(min(hit.shape[1], self.sensor_count)):
                    if np.any(hit[:, k]):
                        sender.static(f"/magnetic/s{k}/injected", _injected_points(k))
                        span = ranges[k]
                        rail = 0.95 * span[1] if span else None
                        sel = hit[:, k]
                        sender.scalars(
                            f"/magnetic/s{k}/injected",
                            t[sel],
                            on_rail(true_mag[sel, k], rail),
                            frames=frames[sel],
                        )
        for role, (step, rows, parts) in self.positions.items():
            path = np.concatenate(parts)
            if _path_step(rows) != step:  # the summary counted other rows (a damaged log)
                path = path[:: max(1, _path_step(rows) // step)]
            send_path(sender, role, path, step=1)
        return ranges, kept


# the columns of each stream that the session page counts (joint_calib.collect.summary)
_KEPT_COLUMNS = {
    TOPIC_MAGNETIC: ("status", "sensor_id"),
    TOPIC_TRACKER_STATE: ("pose_valid", "tracking_result", "relative_valid", "serial"),
}


def _path_step(rows: int) -> int:
    """Every how many rows a tracker's path takes: ≤ 4000 points over the session."""
    return max(1, rows // 4000)


class _Growing:
    """Rows gathered window by window into one array, sized at first to the rows expected (the
    summary's count), so the whole is never copied at the end."""

    def __init__(self, expect: int) -> None:
        self.expect = expect
        self.data: np.ndarray | None = None
        self.n = 0

    def add(self, rows: np.ndarray) -> None:
        if self.data is None:
            self.data = np.empty((max(self.expect, len(rows)), *rows.shape[1:]), rows.dtype)
        if self.n + len(rows) > len(self.data):
            size = max(2 * len(self.data), self.n + len(rows))
            grown = np.empty((size, *rows.shape[1:]), self.data.dtype)
            grown[: self.n] = self.data[: self.n]
            self.data = grown
        self.data[self.n : self.n + len(rows)] = rows
        self.n += len(rows)

    def array(self) -> np.ndarray:
        assert self.data is not None
        return self.data[: self.n]


# the columns of each stream that the session page counts (joint_calib.collect.summary)
_KEPT_COLUMNS = {
    TOPIC_MAGNETIC: ("status", "sensor_id"),
    TOPIC_TRACKER_STATE: ("pose_valid", "tracking_result", "relative_valid", "serial"),
}


class _KeptStream:
    def __init__(self, schema: str, expect: int) -> None:
        self.schema, self.expect = schema, expect
        self.log_time = _Growing(expect)
        self.publish_time = _Growing(expect)
        self.columns: dict[str, _Growing] = {}
        self.constants: dict[str, np.ndarray] = {}

    def add(self, stream: Stream) -> None:
        self.log_time.add(stream.log_time_ns)
        self.publish_time.add(stream.publish_time_ns)
        for name in _KEPT_COLUMNS.get(stream.topic, ()):
            if name not in stream.columns:
                continue
            if name in ("sensor_id", "serial"):  # one value per channel, not per row
                self.constants[name] = stream[name]
            else:
                self.columns.setdefault(name, _Growing(self.expect)).add(stream[name])

    def stream(self, topic: str) -> Stream:
        columns = {k: v.array() for k, v in self.columns.items()}
        return Stream(
            topic,
            self.schema,
            self.log_time.array(),
            self.publish_time.array(),
            {**columns, **self.constants},
        )
