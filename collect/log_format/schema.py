"""The log's names: format, channels, status bits, and the protobuf messages each channel carries.

Channels (protobuf; Foxglove's well-known schemas where one fits):

================== ========================== ============================================
topic              schema                     content
================== ========================== ============================================
/magnetic          jointcalib.MagneticReading all sensors of the joint, mT, per-sensor status
/target            foxglove.JointStates       commanded joint targets q0..q2 (rad)
/tracker/base      foxglove.PoseInFrame       base tracker pose in the tracking world
/tracker/moving    foxglove.PoseInFrame       moving tracker pose in the tracking world
/tracker/relative  foxglove.PoseInFrame       moving tracker in the base tracker's frame
/tracker/state     jointcalib.TrackerState    per tracker: pose valid, connected, result
/joint/orientation jointcalib.JointOrientation ground truth already in the joint frame (imports)
/events            foxglove.Log               notable events (clamped targets, gaps, …)
/sim/truth         jointcalib.SimTruth        simulated rigs only: true angles per reading
/sim/tracker_truth jointcalib.SimTrackerTruth simulated rigs only: truth per tracker poll
/estimate/<joint>  jointcalib.JointEstimate   ``joint-calib estimate``: every published estimate
================== ========================== ============================================

Times: every message has ``log_time`` = host receive time and ``publish_time`` = the source's own
sample time (its own clock) or the receive time where the source has none, both in ns since the
Unix epoch. The host clock is ``time.time_ns()`` (the simulated clock in ``--speed max``, which
starts at the session's wall-clock start). Metadata records ``format``, ``rig``, ``session``,
``devices`` and, for simulated rigs, ``sim_truth``; the rig file is attached as ``rig.toml``.
"""

from __future__ import annotations

from typing import Any

from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log as FoxgloveLog
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message

FORMAT_NAME = "joint-calib-log"
FORMAT_VERSION = "1"
PROFILE = "joint-calib"

TOPIC_MAGNETIC = "/magnetic"
TOPIC_TARGET = "/target"
TOPIC_TRACKER_BASE = "/tracker/base"
TOPIC_TRACKER_MOVING = "/tracker/moving"
TOPIC_TRACKER_RELATIVE = "/tracker/relative"
TOPIC_TRACKER_STATE = "/tracker/state"
TOPIC_JOINT_ORIENTATION = "/joint/orientation"
TOPIC_EVENTS = "/events"
TOPIC_SIM_TRUTH = "/sim/truth"
TOPIC_SIM_TRACKER_TRUTH = "/sim/tracker_truth"
TOPIC_ESTIMATE_PREFIX = "/estimate/"  # + joint name: one channel per joint a live session served

FRAME_WORLD = "tracking_world"
FRAME_BASE_TRACKER = "tracker_base"

TRACKER_ROLES = ("base", "moving")
JOINT_AXES = 3  # a ball-and-socket joint: every target and orientation row has three angles

# Per-sensor status bits of a magnetic reading. 0 = a good reading.
SENSOR_OK = 0
SENSOR_MISSING = 1 << 0  # no value this sample (NaN); e.g. NACK or device gone
SENSOR_ERROR_VALUE = 1 << 1  # all axes at the -2048 LSB (-266.24 mT) error value, or 0xFF bytes
SENSOR_SATURATED = 1 << 2  # at least one axis at ±range
SENSOR_FROZEN = 1 << 3  # frame counter did not advance / identical to the previous reading
SENSOR_PARITY = 1 << 4  # parity or validity bits wrong
SENSOR_RESET = 1 << 5  # driver reset and re-initialised the sensor before this reading
SENSOR_STATUS_NAMES = {
    SENSOR_MISSING: "missing",
    SENSOR_ERROR_VALUE: "error_value",
    SENSOR_SATURATED: "saturated",
    SENSOR_FROZEN: "frozen",
    SENSOR_PARITY: "parity",
    SENSOR_RESET: "reset",
}

# Injected-fault bits in the simulator's truth (what was done to each reading).
INJECT_SPIKE = 1 << 0
INJECT_FROZEN = 1 << 1
INJECT_ERROR_VALUE = 1 << 2
INJECT_DROPPED = 1 << 3  # the whole reading was dropped (no /magnetic message for it)
INJECT_DEAD = 1 << 4  # the sensor is dead: it reads all zeros, every reading
INJECT_NAMES = {
    INJECT_SPIKE: "spike",
    INJECT_FROZEN: "frozen",
    INJECT_ERROR_VALUE: "error_value",
    INJECT_DROPPED: "dropped",
    INJECT_DEAD: "dead",
}

# Tracker truth bits.
TRACKER_INJECT_DROPOUT = 1 << 0
TRACKER_INJECT_JUMP = 1 << 1

# OpenVR ETrackingResult values (openvr.h).
TRACKING_UNINITIALIZED = 1
TRACKING_CALIBRATING_IN_PROGRESS = 100
TRACKING_CALIBRATING_OUT_OF_RANGE = 101
TRACKING_RUNNING_OK = 200
TRACKING_RUNNING_OUT_OF_RANGE = 201
TRACKING_FALLBACK_ROTATION_ONLY = 300


# ---- the joint-calib messages ---------------------------------------------------------------

_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "uint32": _F.TYPE_UINT32,
    "int32": _F.TYPE_INT32,
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "float": _F.TYPE_FLOAT,
    "double": _F.TYPE_DOUBLE,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
}

# name -> [(field, type, repeated)]. Field numbers are positions: append, never reorder.
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "MagneticReading": [
        ("joint_id", "uint32", False),
        ("sensor_id", "uint32", True),
        ("x", "float", True),  # mT, per sensor, sensor frame
        ("y", "float", True),
        ("z", "float", True),
        ("status", "uint32", True),  # SENSOR_* bits per sensor
        ("temperature_c", "float", True),  # NaN where the sensor reports none
        ("frame_counter", "uint32", True),
    ],
    "TrackerState": [
        ("role", "string", True),  # "base", "moving"
        ("serial", "string", True),
        ("pose_valid", "bool", True),
        ("connected", "bool", True),
        ("tracking_result", "int32", True),  # OpenVR ETrackingResult
        ("relative_valid", "bool", False),  # both poses valid and tracking OK
    ],
    "JointOrientation": [
        # Ground truth that arrives already as the joint's orientation (e.g. an imported log
        # whose tracker-derived joint state was computed elsewhere); calibrate/align use it
        # directly and skip the mounting calibration.
        ("q", "double", True),  # joint angles (rad), rig convention
        ("quat", "double", True),  # joint orientation (x, y, z, w)
        ("valid", "bool", False),
    ],
    "SimTruth": [
        ("true_time_ns", "int64", False),  # physical instant of this reading, host clock
        ("q", "double", True),  # true joint angles (rad), rig convention
        ("quat", "double", True),  # true joint orientation (x, y, z, w)
        ("injected", "uint32", True),  # INJECT_* bits per sensor
        ("field_true_mT", "float", True),  # noise-free field, sensor-major (s0x, s0y, s0z, s1x, …)
        ("temperature_c", "float", True),
    ],
    "SimTrackerTruth": [
        ("true_time_ns", "int64", False),  # physical instant the poll's poses describe
        ("q", "double", True),  # true joint angles at that instant
        ("relative_quat", "double", True),  # noise-free base→moving tracker orientation
        ("injected", "uint32", True),  # TRACKER_INJECT_* bits per tracker (base, moving)
    ],
    # One estimate as `joint-calib estimate` published it. log_time = when it left the process,
    # publish_time = its stamp (the reading's sample time on the source's clock).
    "JointEstimate": [
        ("status", "string", False),  # ESTIMATE_STATUSES; only "ok"/"degraded" carry angles
        ("q", "double", True),  # joint angles (rad), rig convention; NaN when invalid
        ("quat", "double", True),  # (x, y, z, w); NaN when invalid
        ("std_rad", "double", False),  # the model's own uncertainty; NaN where it has none
        ("sensors_used", "uint32", False),  # sensors that entered the model
        ("sensor_flags", "uint32", True),  # per sensor: the live check's fault bits, 0 = usable
        ("reading_time_ns", "int64", False),  # host receive time of the reading (0: none)
        ("error_deg", "double", False),  # geodesic error against a live reference; NaN: none
        ("seq", "uint32", False),  # per joint, counts every published estimate
    ],
}


MessageClass = type[Message]
"""A protobuf message class (its ``DESCRIPTOR`` describes the schema)."""


def _build_messages() -> dict[str, MessageClass]:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="jointcalib/log.proto", package="jointcalib", syntax="proto3"
    )
    for name, fields in _MESSAGES.items():
        msg = fdp.message_type.add(name=name)
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            msg.field.add(
                name=fname,
                number=number,
                type=_TYPES[ftype],
                label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL,
            )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"jointcalib.{name}"))
        for name in _MESSAGES
    }


_CLASSES = _build_messages()
MagneticReading = _CLASSES["MagneticReading"]
TrackerState = _CLASSES["TrackerState"]
JointOrientation = _CLASSES["JointOrientation"]
SimTruth = _CLASSES["SimTruth"]
SimTrackerTruth = _CLASSES["SimTrackerTruth"]
JointEstimate = _CLASSES["JointEstimate"]
ESTIMATE_STATUSES = ("ok", "degraded", "stale", "flagged", "fault")
"""ok: every sensor usable; degraded: some flagged (the model's fault handling ran); stale: no
reading for longer than the watchdog time; flagged: every sensor flagged for that long, or no
usable sensor in the reading; fault: the model's output was not finite. The last three are
invalid: no angles."""

TOPIC_SCHEMAS: dict[str, MessageClass] = {
    TOPIC_MAGNETIC: MagneticReading,
    TOPIC_TARGET: JointStates,
    TOPIC_TRACKER_BASE: PoseInFrame,
    TOPIC_TRACKER_MOVING: PoseInFrame,
    TOPIC_TRACKER_RELATIVE: PoseInFrame,
    TOPIC_TRACKER_STATE: TrackerState,
    TOPIC_JOINT_ORIENTATION: JointOrientation,
    TOPIC_EVENTS: FoxgloveLog,
    TOPIC_SIM_TRUTH: SimTruth,
    TOPIC_SIM_TRACKER_TRUTH: SimTrackerTruth,
}
CLASS_BY_SCHEMA: dict[str, MessageClass] = {
    cls.DESCRIPTOR.full_name: cls for cls in (*TOPIC_SCHEMAS.values(), JointEstimate)
}


def estimate_topic(joint: str) -> str:
    """The log channel of one joint's published estimates."""
    return TOPIC_ESTIMATE_PREFIX + joint


def topic_schema(topic: str) -> MessageClass | None:
    """The message class joint-calib writes on ``topic`` (None for a topic not of ours)."""
    if topic.startswith(TOPIC_ESTIMATE_PREFIX):
        return JointEstimate
    return TOPIC_SCHEMAS.get(topic)


# ---- is a channel ours? ----------------------------------------------------------------------


def _fields_of(descriptor: Any) -> dict[int, tuple[int, bool, str]]:
    """number -> (type, repeated, message type full name) of a message descriptor."""
    return {
        f.number: (f.type, f.is_repeated, f.message_type.full_name if f.message_type else "")
        for f in descriptor.fields
    }


def _messages_in(fds: descriptor_pb2.FileDescriptorSet) -> dict[str, Any]:
    """Full name -> DescriptorProto of every message in a FileDescriptorSet (nested ones too)."""
    found: dict[str, Any] = {}

    def add(prefix: str, msg: Any) -> None:
        name = f"{prefix}.{msg.name}" if prefix else msg.name
        found[name] = msg
        for nested in msg.nested_type:
            add(name, nested)

    for fdp in fds.file:
        for msg in fdp.message_type:
            add(fdp.package, msg)
    return found


def _compare(ours: Any, theirs: dict[str, Any], name: str, seen: set[str], path: str) -> str | None:
    """The first field where the file's message ``name`` differs from ``ours``, else None."""
    if name in seen:
        return None
    seen.add(name)
    msg = theirs.get(name)
    if msg is None:
        return f"its schema does not define {name}"
    mine = _fields_of(ours)
    for f in msg.field:
        want = mine.get(f.number)
        if want is None:
            continue  # a field we do not know: its values are ignored, like protobuf does
        repeated = f.label == _F.LABEL_REPEATED
        type_name = f.type_name.lstrip(".")
        if (f.type, repeated) != want[:2] or (want[2] and type_name != want[2]):
            return (
                f"field {path}{f.name} (number {f.number}) is "
                f"{'repeated ' if repeated else ''}{_type_word(f.type)}"
                f"{' ' + type_name if type_name else ''}, expected "
                f"{'repeated ' if want[1] else ''}{_type_word(want[0])}"
                f"{' ' + want[2] if want[2] else ''}"
            )
        if want[2]:
            sub = ours.fields_by_number[f.number].message_type
            problem = _compare(sub, theirs, want[2], seen, f"{path}{f.name}.")
            if problem:
                return problem
    return None


def _type_word(t: int) -> str:
    return _F.Type.Name(t).removeprefix("TYPE_").lower()


def schema_problem(
    topic: str, message_encoding: str, schema_name: str, schema_encoding: str, data: bytes
) -> str | None:
    """Why channel ``topic`` is not what joint-calib writes on it (None if it is).

    A channel on one of our topics must carry protobuf with our schema name, and every field its
    schema shares with ours (by number) must have our type, so the values decode as we mean them.
    """
    cls = topic_schema(topic)
    want = cls.DESCRIPTOR.full_name if cls is not None else schema_name
    if cls is None and schema_name not in CLASS_BY_SCHEMA:
        return None  # a channel we do not read: carried as times only
    cls = cls or CLASS_BY_SCHEMA[schema_name]
    if message_encoding != "protobuf" or schema_name != want:
        return (
            f"carries {message_encoding or 'unencoded'} messages of schema "
            f"{schema_name or '(none)'!r}, expected protobuf {want}"
        )
    if schema_encoding != "protobuf":
        return f"its schema is {schema_encoding or 'unencoded'}, expected a protobuf descriptor set"
    fds = descriptor_pb2.FileDescriptorSet()
    try:
        fds.ParseFromString(data)
    except DecodeError:
        return "its schema is not a protobuf descriptor set (damaged or foreign)"
    return _compare(cls.DESCRIPTOR, _messages_in(fds), want, set(), "")
