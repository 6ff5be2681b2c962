"""ROS 1 and ROS 2 bags, read with ``rosbags`` (no ROS installation needed).

What is imported, by message type (types are recognised by name, the robot's magnetic message
also by its fields, so a renamed copy of it is found too):

* ``roboy_middleware_msgs/MagneticSensor`` (``Header header; uint8 id; uint8[] sensor_id;
  float32[] x, y, z`` in mT) → ``/magnetic``, only the messages of this joint's id; any number of
  sensors (the union of the ``sensor_id`` lists; a sensor absent from a message is "missing").
* ``sensor_msgs/JointState`` → ``/target`` (a topic named like a command: ``target``, ``cmd``,
  ``setpoint`` …) or, for a tracker-derived joint state, ground truth on ``/joint/orientation``.
* ``geometry_msgs/PoseStamped``, ``geometry_msgs/TransformStamped`` and tf
  (``tf2_msgs/TFMessage``) → ``/tracker/base`` and ``/tracker/moving``.

Times: ``header.stamp`` → publish_time (the source's own clock), the bag's receive time →
log_time. Message definitions that the bag carries are used as they are (``AnyReader``); bags
without definitions are read with the ROS distribution's standard types plus the robot's
``MagneticSensor``.
"""

from __future__ import annotations

import re
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import (
    TRACKING_RUNNING_OK,
    TRACKING_UNINITIALIZED,
    JointOrientationBatch,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
)
from joint_calib.errors import LogError
from joint_calib.rig import Rig

from .imported import (
    SOURCE_ROS1,
    ImportedData,
    Say,
    joint_orientation_from_euler,
    joint_orientation_from_quat,
    magnetic_status,
)
from .mapping import BagMap, Mapping, MappingError, TruthFrame
from .record import BagDetails

MAGNETIC_SENSOR_TYPE = "roboy_middleware_msgs/msg/MagneticSensor"
MAGNETIC_SENSOR_MSG = """\
std_msgs/Header header
uint8 id
uint8[] sensor_id
float32[] x
float32[] y
float32[] z
"""
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")

KIND_MAGNETIC = "magnetic"
KIND_JOINT_STATE = "joint_state"
KIND_POSE = "pose"
KIND_TRANSFORM = "transform"
KIND_TF = "tf"

_TARGET_HINT = re.compile(r"target|command|cmd|setpoint|goal|desired|reference|control", re.I)
_TRUTH_HINT = re.compile(r"truth|ground|training|tracker|vive|mocap|measured|optitrack", re.I)
_NOT_TRUTH_HINT = re.compile(r"estimat|predict|nn\b|model|output", re.I)
_BASE_HINT = re.compile(r"base|torso|chest|body|fixed|reference|root", re.I)
_MOVING_HINT = re.compile(r"moving|arm|upper|top|hand|tool|ball|link|end", re.I)
_TRACKER_HINT = re.compile(r"tracker|vive|lhr|pose|mocap|optitrack", re.I)
_NOT_TRACKER_HINT = re.compile(r"estimat|predict|_nn|target|goal|visual", re.I)


# ---- what the bag holds -------------------------------------------------------------------


def _kind(msgtype: str, fields: list[str]) -> str | None:
    if msgtype.endswith("/MagneticSensor") or {"id", "x", "y", "z"} <= set(fields):
        return KIND_MAGNETIC
    if msgtype == JOINT_STATE:
        return KIND_JOINT_STATE
    if msgtype == POSE_STAMPED:
        return KIND_POSE
    if msgtype == TRANSFORM_STAMPED:
        return KIND_TRANSFORM
    if msgtype in TF_TYPES:
        return KIND_TF
    return None


@dataclass
class PoseSeries:
    """Poses of one frame over time (a PoseStamped/TransformStamped topic or one tf child frame)."""

    key: str  # topic, or tf child frame
    parent: str
    log_ns: list[int] = field(default_factory=list)
    pub_ns: list[int] = field(default_factory=list)
    pose: list[tuple[float, ...]] = field(default_factory=list)  # px, py, pz, qx, qy, qz, qw
    topic: str = ""
    child: list[str] = field(
        default_factory=list
    )  # a TransformStamped topic's child frame per pose

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        p = np.asarray(self.pose, dtype=np.float64).reshape(-1, 7)
        return (
            np.asarray(self.log_ns, np.int64),
            np.asarray(self.pub_ns, np.int64),
            p[:, :3],
            p[:, 3:],
        )


def _stamp_ns(msg: Any) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    s = header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _progress(items: Iterable[Any], total: int, label: str) -> Iterator[Any]:
    """Progress to stderr: a rich bar on a terminal, a few plain lines otherwise."""
    if sys.stderr.isatty() and total > 5000:
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task(label, total=total)
            for i, item in enumerate(items):
                if i % 1000 == 0:
                    bar.update(task, completed=i)
                yield item
        return
    next_report, t0 = 0.25, time.monotonic()
    for i, item in enumerate(items):
        if total > 50000 and i / total >= next_report:
            print(
                f"{label}: {int(100 * next_report)} % ({time.monotonic() - t0:.0f} s)",
                file=sys.stderr,
            )
            next_report += 0.25
        yield item


# ---- the reader -------------------------------------------------------------------------------


def read_bag(
    path: Path,
    kind: str,
    mapping: Mapping,
    rig: Rig,
    *,
    joint_id: int | None = None,
    say: Say | None = None,
    map_path: str | Path = "--map",
) -> ImportedData:
    """Read a ROS 1 or ROS 2 bag into :class:`ImportedData`."""
    tell: Say = say or (lambda _line: None)
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise LogError(
            "reading ROS bags needs the rosbags package: pip install 'joint-calib[import]'",
            path=path,
        ) from None

    store = get_typestore(Stores.ROS1_NOETIC if kind == SOURCE_ROS1 else Stores.ROS2_HUMBLE)
    extra = get_types_from_msg(MAGNETIC_SENSOR_MSG, MAGNETIC_SENSOR_TYPE)
    if TF_MESSAGE_TYPE not in store.fielddefs:
        extra.update(get_types_from_msg(TF_MESSAGE_MSG, TF_MESSAGE_TYPE))
    store.register(extra)
    with tempfile.TemporaryDirectory(prefix="joint-calib-import-") as tmp:
        open_path = path
        if kind == SOURCE_ROS1 and path.suffix != ".bag":
            # AnyReader tells ROS 1 from ROS 2 by the ".bag" suffix (e.g. "session.bag.active")
            open_path = Path(tmp) / "source.bag"
            open_path.symlink_to(path.resolve())
        try:
            reader = AnyReader([open_path], default_typestore=store)
            reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for damaged bags
            hint = (
                "; an unfinished .bag.active needs `rosbag reindex` first"
                if kind == SOURCE_ROS1
                else ""
            )
            raise LogError(
                f"cannot open the bag ({type(exc).__name__}: {_first_line(exc)}){hint}", path=path
            ) from None
        try:
            return _read_open_bag(
                reader, path, kind, mapping.bag, mapping, rig, joint_id, tell, map_path
            )
        finally:
            reader.close()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


@dataclass
class _Roles:
    """Which topic plays which part, and what the bag holds (``topics``: topic -> msgtype)."""

    topics: dict[str, str]
    kinds: dict[str, str | None]
    magnetic: list[str]
    target: str | None
    ground_truth: str | None
    poses: list[str]
    tf: list[str]
    ignored: list[str]


@dataclass
class _Messages:
    """What one pass over the bag collected, per role."""

    magnetic: list[tuple[int, int, int, Any, Any, Any, Any]] = field(default_factory=list)
    joint_states: dict[str, list[tuple[int, int, tuple[str, ...], Any]]] = field(
        default_factory=dict
    )
    series: dict[str, PoseSeries] = field(default_factory=dict)
    gt_pose: PoseSeries | None = None


def _read_open_bag(
    reader: Any,
    path: Path,
    kind: str,
    bm: BagMap,
    mapping: Mapping,
    rig: Rig,
    joint_id: int | None,
    tell: Say,
    map_path: str | Path,
) -> ImportedData:
    notes: list[str] = []

    def note(line: str) -> None:
        tell(line)
        notes.append(line)

    roles = _bag_roles(reader, path, bm, note, map_path)
    got = _scan_messages(reader, path, bm, roles)
    got.series = split_child_frames(got.series, note)
    joint_id, present, mag, sensor_ids = _joint_magnetic(got, roles, joint_id, rig, path, note)
    targets, jo = _bag_ground_truth(got, roles, bm, rig, path)
    trackers, names, tracker_frame = _trackers(
        got.series, bm, rig, note, path, map_path, have_gt=jo is not None
    )
    frame = bag_truth_frame(mapping, map_path, jo, trackers, tracker_frame, note)

    effective = mapping.model_copy(
        update={
            "bag": bm.model_copy(
                update={
                    "joint_id": joint_id,
                    "magnetic_topic": (
                        roles.magnetic[0] if len(roles.magnetic) == 1 else bm.magnetic_topic
                    ),
                    "target_topic": roles.target,
                    "ground_truth_topic": roles.ground_truth,
                    "base": names[0] if trackers is not None else bm.base,
                    "moving": names[1] if trackers is not None else bm.moving,
                }
            )
        }
    )
    details = BagDetails(
        topics=roles.topics,
        magnetic_topics=roles.magnetic,
        target_topic=roles.target,
        ground_truth_topic=roles.ground_truth,
        tracker_frames=sorted(got.series),
        ignored_topics=roles.ignored,
        joint_ids_present=present,
    )
    if jo is None and trackers is None:
        note(
            "no ground truth (no joint-state topic, no tracker poses); "
            "the log can be predicted on but not aligned for training"
        )
    return ImportedData(
        source_kind=kind,
        header_style=f"{kind} topics",
        mapping=effective,
        sensor_ids=sensor_ids,
        magnetic=mag,
        joint_id=joint_id,
        targets=targets,
        trackers=trackers,
        tracker_names=names,
        joint_orientation=jo,
        notes=notes,
        details=details,
        truth_frame=frame[0] if frame else None,
        truth_frame_why=frame[1] if frame else None,
    )


def _bag_roles(reader: Any, path: Path, bm: BagMap, note: Say, map_path: str | Path) -> _Roles:
    """Which topics play which role: the mapping's, else recognised by type and name."""
    topics: dict[str, str] = {}  # topic -> msgtype
    kinds: dict[str, str | None] = {}
    for conn in reader.connections:
        topics[conn.topic] = conn.msgtype
        fields = [name for name, _ in reader.typestore.fielddefs.get(conn.msgtype, ([], []))[1]]
        kinds[conn.topic] = _kind(conn.msgtype, fields)
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"

    def need(topic: str | None, key: str, allowed: tuple[str, ...], what: str) -> str | None:
        if topic is None:
            return None
        if topic not in topics:
            raise MappingError(
                f"bag.{key}: no topic {topic!r} in {path.name} (topics: {listing})", path=map_path
            )
        if kinds[topic] not in allowed:
            raise MappingError(
                f"bag.{key}: {topic} has message type {topics[topic]}, which import cannot read as "
                f"{what} (expected {' or '.join(_KIND_TYPES[k] for k in allowed)})",
                path=map_path,
            )
        return topic

    mag_topics = (
        [need(bm.magnetic_topic, "magnetic_topic", (KIND_MAGNETIC,), "magnetic readings")]
        if bm.magnetic_topic
        else [t for t, k in kinds.items() if k == KIND_MAGNETIC]
    )
    if not mag_topics:
        unknown = [f"{t} ({topics[t]})" for t, k in kinds.items() if k is None]
        hint = f"; message types import cannot read: {', '.join(unknown)}" if unknown else ""
        raise LogError(
            f"no MagneticSensor topic in the bag (topics: {listing}){hint}; "
            "name it with [bag] magnetic_topic",
            path=path,
        )
    target_topic = need(bm.target_topic, "target_topic", (KIND_JOINT_STATE,), "targets")
    gt_topic = need(
        bm.ground_truth_topic,
        "ground_truth_topic",
        (KIND_JOINT_STATE, KIND_POSE, KIND_TRANSFORM),
        "ground truth",
    )
    js = [
        t for t, k in kinds.items() if k == KIND_JOINT_STATE and t not in (target_topic, gt_topic)
    ]
    if target_topic is None:
        target_topic = _guess_target(js, note)
    if gt_topic is None and bm.ground_truth_topic is None:
        gt_topic = _guess_ground_truth(js, target_topic, note)
    pose_topics = [
        t for t, k in kinds.items() if k in (KIND_POSE, KIND_TRANSFORM) and t != gt_topic
    ]
    tf_topics = [t for t, k in kinds.items() if k == KIND_TF]
    ignored = sorted(
        t
        for t, k in kinds.items()
        if k is None or (k == KIND_JOINT_STATE and t not in (target_topic, gt_topic))
    )
    if ignored:
        note("topics not imported: " + ", ".join(f"{t} ({topics[t]})" for t in ignored))
    return _Roles(
        topics,
        kinds,
        [t for t in mag_topics if t is not None],
        target_topic,
        gt_topic,
        pose_topics,
        tf_topics,
        ignored,
    )


def _guess_target(js: list[str], note: Say) -> str | None:
    cands = [t for t in js if _TARGET_HINT.search(t)]
    if len(cands) == 1:
        note(f"targets: {cands[0]} (JointState; its name reads as a command)")
        return cands[0]
    if len(cands) > 1:
        note(
            f"several target-like JointState topics ({', '.join(cands)}); none imported as "
            "targets (set [bag] target_topic)"
        )
    return None


def _guess_ground_truth(js: list[str], target_topic: str | None, note: Say) -> str | None:
    rest = [t for t in js if t != target_topic and not _TARGET_HINT.search(t)]
    truthy = [t for t in rest if _TRUTH_HINT.search(t) and not _NOT_TRUTH_HINT.search(t)]
    plain = [t for t in rest if not _NOT_TRUTH_HINT.search(t)]
    pick = truthy if len(truthy) == 1 else plain if len(plain) == 1 else []
    if pick:
        note(
            f"ground truth: {pick[0]} (a JointState that is not a command; "
            "taken as the tracker-derived joint state)"
        )
        return pick[0]
    if rest:
        note(
            f"JointState topics {', '.join(rest)} not imported: cannot tell which is ground "
            "truth (set [bag] ground_truth_topic)"
        )
    return None


def _scan_messages(reader: Any, path: Path, bm: BagMap, roles: _Roles) -> _Messages:
    """One pass over the messages of the topics in use, collected per role."""
    kinds = roles.kinds
    wanted = (
        set(roles.magnetic)
        | {t for t in (roles.target, roles.ground_truth) if t}
        | set(roles.poses)
        | set(roles.tf)
    )
    conns = [c for c in reader.connections if c.topic in wanted]
    total = sum(c.msgcount for c in conns)
    got = _Messages(
        joint_states={
            t: [] for t in (roles.target, roles.ground_truth) if t and kinds[t] == KIND_JOINT_STATE
        }
    )
    for conn, t_log, raw in _progress(
        reader.messages(connections=conns), total, f"reading {path.name}"
    ):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # noqa: BLE001 - unknown type or corrupt data, named below
            raise LogError(
                f"cannot decode a {conn.msgtype} message on {conn.topic} ({_first_line(exc)}); is "
                "its message definition in the bag?",
                path=path,
            ) from None
        k = kinds[conn.topic]
        stamp = _stamp_ns(msg) if bm.header_stamps else 0
        pub = stamp if stamp > 0 else t_log
        if k == KIND_MAGNETIC:
            sid = getattr(msg, "sensor_id", None)
            got.magnetic.append(
                (
                    t_log,
                    pub,
                    int(msg.id),
                    None if sid is None else bytes(np.asarray(sid, np.uint8)),
                    msg.x,
                    msg.y,
                    msg.z,
                )
            )
        elif k == KIND_JOINT_STATE:
            got.joint_states[conn.topic].append((t_log, pub, tuple(msg.name), msg.position))
        elif k in (KIND_POSE, KIND_TRANSFORM):
            _add_pose_message(got, conn.topic, k, msg, t_log, pub, roles.ground_truth)
        elif k == KIND_TF:
            for ts in msg.transforms:
                child = ts.child_frame_id.lstrip("/")
                s = got.series.get(child)
                if s is None:
                    s = got.series[child] = PoseSeries(
                        child, ts.header.frame_id.lstrip("/"), topic=conn.topic
                    )
                st = _stamp_ns(ts) if bm.header_stamps else 0
                tr, ro = ts.transform.translation, ts.transform.rotation
                _add_pose(
                    s, t_log, st if st > 0 else t_log, tr.x, tr.y, tr.z, ro.x, ro.y, ro.z, ro.w
                )
    return got


def _add_pose_message(
    got: _Messages, topic: str, k: str, msg: Any, t_log: int, pub: int, gt_topic: str | None
) -> None:
    """A PoseStamped / TransformStamped message: ground truth, or one more tracker pose."""
    if topic == gt_topic:
        if got.gt_pose is None:
            got.gt_pose = PoseSeries(topic, msg.header.frame_id.lstrip("/"), topic=topic)
        s = got.gt_pose
    else:
        s = got.series.get(topic) or got.series.setdefault(
            topic, PoseSeries(topic, msg.header.frame_id.lstrip("/"), topic=topic)
        )
    if k == KIND_POSE:
        p, o = msg.pose.position, msg.pose.orientation
    else:
        p, o = msg.transform.translation, msg.transform.rotation
        s.child.append(str(msg.child_frame_id).lstrip("/"))
    _add_pose(s, t_log, pub, p.x, p.y, p.z, o.x, o.y, o.z, o.w)


def split_child_frames(series: dict[str, PoseSeries], note: Say) -> dict[str, PoseSeries]:
    """A TransformStamped topic whose messages name several child frames carries several
    trackers (one topic for every tracked device): one series per child frame, named by it
    (as a tf child frame is), so a mapping names it and the base and moving are told apart."""
    out: dict[str, PoseSeries] = {}
    for key, s in series.items():
        names = sorted(set(s.child))
        if len(names) < 2 or len(s.child) != len(s.log_ns):
            out[key] = s
            continue
        child = np.asarray(s.child)
        for name in names:
            sel = np.flatnonzero(child == name).tolist()
            split_key = name if name not in series and name not in out else f"{s.topic}:{name}"
            out[split_key] = PoseSeries(
                split_key,
                s.parent,
                [s.log_ns[i] for i in sel],
                [s.pub_ns[i] for i in sel],
                [s.pose[i] for i in sel],
                topic=s.topic,
                child=[name] * len(sel),
            )
        note(
            f"pose topic {s.topic} carries {len(names)} child frames ({', '.join(names)}): "
            "one tracker each, named by its child frame ([bag] base / moving name them)"
        )
    return out


def _joint_magnetic(
    got: _Messages, roles: _Roles, joint_id: int | None, rig: Rig, path: Path, note: Say
) -> tuple[int, list[int], MagneticBatch, list[int]]:
    """This joint's magnetic readings: ``(joint id, ids present, readings, sensor ids)``."""
    mag_rows = got.magnetic
    if not mag_rows:
        raise LogError(
            f"the MagneticSensor topic {', '.join(roles.magnetic)} holds no messages", path=path
        )
    ids = np.fromiter((r[2] for r in mag_rows), dtype=np.int64, count=len(mag_rows))
    present = sorted(int(v) for v in np.unique(ids))
    if joint_id is None:
        if len(present) > 1:
            raise LogError(
                f"MagneticSensor messages of several joints (ids {present}); pass --joint-id (0 = "
                "shoulder_left … 4 = hand_right)",
                path=path,
            )
        joint_id = present[0]
    sel = np.flatnonzero(ids == joint_id)
    if len(sel) == 0:
        raise LogError(
            f"no MagneticSensor message for joint id {joint_id} (ids present: "
            f"{present}); pass --joint-id",
            path=path,
        )
    if len(present) > 1:
        note(
            f"joint {joint_id}: {len(sel)} of {len(mag_rows)} MagneticSensor messages (ids "
            f"present: {present})"
        )
    mag, sensor_ids = _magnetic([mag_rows[i] for i in sel], rig, note)
    note(
        f"magnetic: {', '.join(roles.magnetic)} → {len(sensor_ids)} sensors (ids {sensor_ids}), "
        f"{len(mag)} readings"
    )
    return joint_id, present, mag, sensor_ids


def _bag_ground_truth(
    got: _Messages, roles: _Roles, bm: BagMap, rig: Rig, path: Path
) -> tuple[TargetBatch | None, JointOrientationBatch | None]:
    """Targets, and ground truth that already is the joint's orientation."""
    targets = None
    target_topic, gt_topic = roles.target, roles.ground_truth
    if target_topic and got.joint_states.get(target_topic):
        t_log, t_pub, q = _joint_positions(
            got.joint_states[target_topic], bm.target_names, rig, "target_names", target_topic, path
        )
        targets = TargetBatch(t_log, t_pub, q)
    jo = None
    if gt_topic:
        if roles.kinds[gt_topic] == KIND_JOINT_STATE and got.joint_states.get(gt_topic):
            t_log, t_pub, q = _joint_positions(
                got.joint_states[gt_topic],
                bm.ground_truth_names,
                rig,
                "ground_truth_names",
                gt_topic,
                path,
            )
            if bm.ground_truth_unit == "deg":
                q = np.deg2rad(q)
            jo = joint_orientation_from_euler(
                t_log, t_pub, q, bm.ground_truth_convention or rig.joint.euler, rig.joint.euler
            )
        elif got.gt_pose is not None and got.gt_pose.log_ns:
            t_log, t_pub, _, quat = got.gt_pose.arrays()
            jo = joint_orientation_from_quat(t_log, t_pub, quat, rig.joint.euler)
    return targets, jo


_KIND_TYPES = {
    KIND_MAGNETIC: MAGNETIC_SENSOR_TYPE,
    KIND_JOINT_STATE: JOINT_STATE,
    KIND_POSE: POSE_STAMPED,
    KIND_TRANSFORM: TRANSFORM_STAMPED,
    KIND_TF: TF_MESSAGE_TYPE,
}


def _add_pose(s: PoseSeries, t_log: int, pub: int, *pose: float) -> None:
    s.log_ns.append(t_log)
    s.pub_ns.append(pub)
    s.pose.append(pose)


def _magnetic(
    rows: list[tuple[int, int, int, Any, Any, Any, Any]], rig: Rig, note: Say
) -> tuple[MagneticBatch, list[int]]:
    """Readings as an (N, S, 3) grid over the union of the sensor ids (vectorised when uniform)."""
    n = len(rows)
    log_ns = np.fromiter((r[0] for r in rows), dtype=np.int64, count=n)
    pub_ns = np.fromiter((r[1] for r in rows), dtype=np.int64, count=n)
    lengths = np.fromiter((len(r[4]) for r in rows), dtype=np.int64, count=n)
    sid_sets = {r[3] for r in rows}
    if None in sid_sets:  # an older message without sensor_id: sensors are positions 0..k-1
        sid_sets = {
            bytes(range(int(length))) if r[3] is None else r[3]
            for r, length in zip(rows, lengths, strict=True)
        }
    all_ids = sorted({b for s in sid_sets for b in s})
    s_count = len(all_ids)
    if len(sid_sets) == 1 and np.all(lengths == s_count):
        order = np.argsort(np.frombuffer(next(iter(sid_sets)), dtype=np.uint8), kind="stable")
        field_mT = np.stack(
            [np.stack([np.asarray(r[a], np.float32) for r in rows]) for a in (4, 5, 6)], axis=-1
        )[:, order, :]
    else:
        col = {sid: j for j, sid in enumerate(all_ids)}
        field_mT = np.full((n, s_count, 3), np.nan, dtype=np.float32)
        for i, r in enumerate(rows):
            sid = r[3] if r[3] is not None else bytes(range(len(r[4])))
            k = min(len(sid), len(r[4]), len(r[5]), len(r[6]))
            cols = [col[b] for b in sid[:k]]
            field_mT[i, cols, 0], field_mT[i, cols, 1], field_mT[i, cols, 2] = (
                r[4][:k],
                r[5][:k],
                r[6][:k],
            )
        note(
            f"MagneticSensor messages list different sensors ({len(sid_sets)} layouts); sensors "
            "absent from a message are marked missing"
        )
    status = magnetic_status(field_mT, rig)
    return MagneticBatch(log_ns, pub_ns, field_mT, status), [int(s) for s in all_ids]


def _joint_positions(
    rows: list[tuple[int, int, tuple[str, ...], Any]],
    wanted: list[str] | None,
    rig: Rig,
    key: str,
    topic: str,
    path: Path,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 3 angles of this joint from JointState messages (resolved per distinct name list)."""
    n = len(rows)
    log_ns = np.fromiter((r[0] for r in rows), dtype=np.int64, count=n)
    pub_ns = np.fromiter((r[1] for r in rows), dtype=np.int64, count=n)
    q = np.full((n, 3), np.nan)
    layouts: dict[tuple[str, ...], list[int]] = {}
    for i, r in enumerate(rows):
        layouts.setdefault(r[2], []).append(i)
    for names, idx in layouts.items():
        cols = _pick_names(list(names), wanted, rig, len(rows[idx[0]][3]))
        if cols is None:
            raise MappingError(
                f"bag.{key}: cannot tell which 3 of the joints {list(names)} on {topic} are this "
                f"joint's; name them in [bag] {key}",
                path=path,
            )
        pos = np.stack([np.asarray(rows[i][3], dtype=np.float64) for i in idx])
        q[idx] = pos[:, cols]
    return log_ns, pub_ns, q


def _pick_names(
    names: list[str], wanted: list[str] | None, rig: Rig, width: int
) -> list[int] | None:
    if wanted is not None:
        return [names.index(w) for w in wanted] if all(w in names for w in wanted) else None
    for cand in (rig.robot.joint_names, [f"{rig.joint.name}_axis{k}" for k in range(3)]):
        if all(c in names for c in cand):
            return [names.index(c) for c in cand]
    axis = [[i for i, nm in enumerate(names) if nm.endswith(f"axis{k}")] for k in range(3)]
    if all(len(a) == 1 for a in axis):
        return [a[0] for a in axis]
    if width == 3:
        return [0, 1, 2]
    return None


# ---- trackers ---------------------------------------------------------------------------------


def _match(series: dict[str, PoseSeries], name: str) -> PoseSeries | None:
    """A pose stream by topic (PoseStamped/TransformStamped) or tf child frame;
    leading '/' optional."""
    name = name.lstrip("/")
    return next((s for s in series.values() if s.key.lstrip("/") == name), None)


def _trackers(
    series: dict[str, PoseSeries],
    bm: BagMap,
    rig: Rig,
    note: Say,
    path: Path,
    map_path: str | Path,
    *,
    have_gt: bool,
) -> tuple[TrackerBatch | None, tuple[str, str], TruthFrame | None]:
    """The base and moving tracker poses (the mapping's, else recognised), paired in time, and
    the frame they give the ground truth in."""
    picked = _pick_trackers(series, bm, rig, note, path, map_path, have_gt=have_gt)
    if picked is None:
        return None, ("base", "moving"), None
    batch, names = _tracker_batch(picked[0], picked[1], bm, note)
    return batch, names, picked[2]


def _pick_trackers(
    series: dict[str, PoseSeries],
    bm: BagMap,
    rig: Rig,
    note: Say,
    path: Path,
    map_path: str | Path,
    *,
    have_gt: bool,
) -> tuple[PoseSeries | None, PoseSeries, TruthFrame] | None:
    """``(base or None for a fixed frame, moving, frame)``; None when no tracker is imported."""
    if not series:
        return None
    cands = ", ".join(sorted(series)) or "none"
    base: PoseSeries | None
    moving: PoseSeries | None
    if bm.base or bm.moving:
        base = _match(series, bm.base) if bm.base else None
        moving = _match(series, bm.moving) if bm.moving else None
        for key, wanted, found in (("base", bm.base, base), ("moving", bm.moving, moving)):
            if wanted and found is None:
                raise MappingError(
                    f"bag.{key}: no pose topic or tf frame {wanted!r} in "
                    f"{path.name} (poses: {cands})",
                    path=map_path,
                )
        if moving is None:
            raise MappingError(
                f"bag.moving: name the moving tracker too (poses: {cands})", path=map_path
            )
    else:
        base, moving = _auto_trackers(series, rig, note)
        if moving is None:
            if have_gt:
                note(
                    f"pose streams {cands} not imported as trackers: cannot tell base from moving "
                    "(set [bag] base and moving); the joint-state ground truth is used"
                )
                return None
            raise LogError(
                f"cannot tell which poses are the base and the moving tracker (poses: {cands}); "
                'set [bag] base = "…" and moving = "…" in a mapping file (--map)',
                path=path,
            )
    if base is None:
        note(
            f"trackers: moving = {moving.key} (in {moving.parent or 'its parent frame'}); no base "
            "tracker, so the base is that fixed frame (identity)"
        )
    elif base.parent != moving.parent and moving.parent != base.key:
        raise LogError(
            f"base {base.key} (in {base.parent!r}) and moving {moving.key} (in {moving.parent!r}) "
            "are given in different frames; choose poses in one parent frame",
            path=path,
        )
    elif moving.parent == base.key:
        note(
            f"trackers: moving = {moving.key} is given in the base frame {base.key}; "
            "the base pose is identity"
        )
        return None, moving, "tracker-relative"
    else:
        note(
            f"trackers: base = {base.key}, moving = {moving.key} (both in "
            f"{moving.parent or 'one frame'})"
        )
    return base, moving, "tracker-relative" if base is not None else "tracker-world"


def _tracker_batch(
    base: PoseSeries | None, moving: PoseSeries, bm: BagMap, note: Say
) -> tuple[TrackerBatch, tuple[str, str]]:
    """The moving tracker's poses with the base's sampled at their times."""
    m_log, m_pub, m_pos, m_quat = moving.arrays()
    times = m_pub
    n = len(times)
    if base is None:
        b_pos, b_quat, b_valid = (
            np.zeros((n, 3)),
            np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
            np.ones(n, bool),
        )
        names = (f"{moving.parent or 'world'} (fixed)", moving.key)
    else:
        _, b_pub, bp, bq = base.arrays()
        b_pos, b_quat, b_valid = _sample_poses(b_pub, bp, bq, times, int(bm.max_pair_gap_s * 1e9))
        names = (base.key, moving.key)
        if not b_valid.all():
            note(
                f"{int((~b_valid).sum())} of {n} moving-tracker poses have no base pose within "
                f"{bm.max_pair_gap_s * 1e3:.0f} ms; marked invalid"
            )
    m_norm = np.linalg.norm(m_quat, axis=1)
    m_valid = np.isfinite(m_quat).all(1) & np.isfinite(m_pos).all(1) & (np.abs(m_norm - 1) < 0.1)
    valid = np.stack([b_valid, m_valid], axis=1)
    ident = np.array([0.0, 0.0, 0.0, 1.0])
    quat = np.stack(
        [
            b_quat,
            np.where(m_valid[:, None], m_quat / np.where(m_norm > 0, m_norm, 1)[:, None], ident),
        ],
        axis=1,
    )
    quat = np.where(valid[..., None], quat, ident)
    pos = np.where(valid[..., None], np.stack([b_pos, m_pos], axis=1), 0.0)
    result = np.where(valid, TRACKING_RUNNING_OK, TRACKING_UNINITIALIZED).astype(np.int32)
    return TrackerBatch(m_log, m_pub, pos, quat, valid, np.ones((n, 2), bool), result), names


def _auto_trackers(
    series: dict[str, PoseSeries], rig: Rig, note: Say
) -> tuple[PoseSeries | None, PoseSeries | None]:
    vals = [s for s in series.values() if not _NOT_TRACKER_HINT.search(s.key)]
    by_serial = {
        role: [s for s in vals if serial.lower() in s.key.lower()]
        for role, serial in (
            ("base", rig.trackers.base_serial),
            ("moving", rig.trackers.moving_serial),
        )
    }
    if len(by_serial["base"]) == 1 and len(by_serial["moving"]) == 1:
        return by_serial["base"][0], by_serial["moving"][0]
    trackerish = [s for s in vals if _TRACKER_HINT.search(s.key)] or vals
    bases = [s for s in trackerish if _BASE_HINT.search(s.key)]
    movings = [s for s in trackerish if _MOVING_HINT.search(s.key) and s not in bases]
    if len(bases) == 1 and len(movings) == 1:
        return bases[0], movings[0]
    if len(trackerish) == 1:
        return None, trackerish[0]
    if len(bases) == 1 and len(trackerish) == 2:
        return bases[0], next(s for s in trackerish if s is not bases[0])
    if len(trackerish) == 2:
        return _static_and_moving(trackerish[0], trackerish[1], note)
    return None, None


STATIC_RATIO = 10.0
"""Of two pose streams named alike, the base is the one whose poses spread less than a tenth of
the other's, in position and in orientation (a reference tracker standing still beside one on
the moving link); anything closer is not told apart and needs [bag] base / moving."""


def _spread(s: PoseSeries) -> tuple[float, float]:
    """``(m, deg)``: the 98th-percentile distance of a stream's positions from their median, and of
    its orientations from their mean."""
    _, _, pos, quat = s.arrays()
    ok = np.isfinite(pos).all(1) & np.isfinite(quat).all(1) & (np.linalg.norm(quat, axis=1) > 0)
    if ok.sum() < 2:
        return float("nan"), float("nan")
    pos, quat = pos[ok], quat[ok] / np.linalg.norm(quat[ok], axis=1, keepdims=True)
    d = np.linalg.norm(pos - np.median(pos, axis=0), axis=1)
    rot = Rotation.from_quat(quat)
    ang = np.degrees((rot.mean().inv() * rot).magnitude())
    return float(np.percentile(d, 98)), float(np.percentile(ang, 98))


def _static_and_moving(
    a: PoseSeries, b: PoseSeries, note: Say
) -> tuple[PoseSeries | None, PoseSeries | None]:
    (pa, aa), (pb, ab) = _spread(a), _spread(b)
    for base, moving, (pm, am), (ps, as_) in (
        (a, b, (pb, ab), (pa, aa)),
        (b, a, (pa, aa), (pb, ab)),
    ):
        if pm > STATIC_RATIO * ps and am > STATIC_RATIO * as_:
            note(
                f"trackers told apart by motion: {base.key} stands still (poses within "
                f"{ps * 1e3:.1f} mm, {as_:.2f}°), {moving.key} moves ({pm * 1e3:.0f} mm, "
                f"{am:.1f}°); set [bag] base and moving to change"
            )
            return base, moving
    return None, None


def _sample_poses(
    t: np.ndarray, pos: np.ndarray, quat: np.ndarray, at: np.ndarray, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at times ``at``: linear position, slerped orientation between the neighbours."""
    order = np.argsort(t, kind="stable")
    t, pos, quat = t[order], pos[order], quat[order]
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    if len(t) == 1:  # one (static) pose holds for the whole log
        n = len(at)
        return np.tile(pos[0], (n, 1)), np.tile(quat[0], (n, 1)), np.ones(n, bool)
    i1 = np.clip(np.searchsorted(t, at, side="left"), 1, len(t) - 1)
    i0 = i1 - 1
    t0, t1 = t[i0], t[i1]
    span = np.maximum(t1 - t0, 1)
    w = np.clip((at - t0) / span, 0.0, 1.0)
    exact0, exact1 = at == t0, at == t1
    valid = (
        exact0
        | exact1
        | ((at >= t0) & (at <= t1) & (at - t0 <= max_gap_ns) & (t1 - at <= max_gap_ns))
    )
    q0, q1 = quat[i0], quat[i1].copy()
    dot = np.sum(q0 * q1, axis=1)
    q1[dot < 0] *= -1
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / sin)
    b = np.where(small, w, np.sin(w * theta) / sin)
    q = a[:, None] * q0 + b[:, None] * q1
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = pos[i0] + w[:, None] * (pos[i1] - pos[i0])
    # at a sample's own time, that sample exactly (sign included)
    q = np.where(exact1[:, None], quat[i1], np.where(exact0[:, None], quat[i0], q))
    p = np.where(exact1[:, None], pos[i1], np.where(exact0[:, None], pos[i0], p))
    return p, q, valid


def bag_truth_frame(
    mapping: Mapping,
    map_path: str | Path,
    jo: JointOrientationBatch | None,
    trackers: TrackerBatch | None,
    tracker_frame: TruthFrame | None,
    note: Say,
) -> tuple[TruthFrame, str] | None:
    """The bag's ground-truth frame and why, said in one note: ``[truth] frame`` if the mapping
    gives it; else a joint-state (or declared) ground-truth topic is the joint's, and tracker
    poses are relative to a base tracker, or in the fixed frame they are given in (world) when
    there is no base."""
    given = mapping.truth.frame if mapping.truth is not None else None
    if jo is None and trackers is None:
        return None
    frame: TruthFrame
    if given is not None:
        frame, why = given, f"as the mapping's [truth] frame says ({map_path})"
    elif jo is not None:
        frame = "joint"
        why = "a joint-state ground-truth topic ([bag] ground_truth_topic) is the joint's own"
    else:
        frame = tracker_frame or "tracker-relative"
        why = (
            "the moving tracker's pose relative to the base tracker"
            if frame == "tracker-relative"
            else "the moving tracker's pose in the fixed frame it is given in (no base tracker)"
        )
    note(
        f"ground truth frame: {frame} ({why})"
        + (
            "; stored on /joint/orientation, so align skips the mounting calibration"
            if frame == "joint" and jo is not None
            else ""
            if frame == "joint"
            else "; not the joint's orientation: calibrate finds the mounting rotations to "
            "the joint's frame"
        )
    )
    return frame, why
