"""The recording format: one self-describing MCAP log per collection session.

This module owns both the writer and the reader, so the format changes in one place.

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
================== ========================== ============================================

Times: every message has ``log_time`` = host receive time and ``publish_time`` = the source's own
sample time (its own clock) or the receive time where the source has none, both in ns since the
Unix epoch. The host clock is ``time.time_ns()`` (the simulated clock in ``--speed max``, which
starts at the session's wall-clock start). Metadata records ``format``, ``rig``, ``session``,
``devices`` and, for simulated rigs, ``sim_truth``; the rig file is attached as ``rig.toml``.
"""

from __future__ import annotations

import io
import itertools
import json
import operator
import os
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log as FoxgloveLog
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.data_stream import ReadDataStream
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema
from scipy.spatial.transform import Rotation

from joint_calib.errors import LogError
from joint_calib.rotations import relative_rotation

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

FRAME_WORLD = "tracking_world"
FRAME_BASE_TRACKER = "tracker_base"

TRACKER_ROLES = ("base", "moving")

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


# ---- schemas ---------------------------------------------------------------------------------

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

# name -> [(field, type, repeated, comment)]. Field numbers are positions: append, never reorder.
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
}


def _build_messages() -> dict[str, type]:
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

TOPIC_SCHEMAS: dict[str, type] = {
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


# ---- batches: what sources hand to the recorder (arrays over time) -----------------------------


@dataclass
class MagneticBatch:
    """``N`` magnetic readings of ``S`` sensors."""

    log_time_ns: np.ndarray  # (N,) int64
    publish_time_ns: np.ndarray  # (N,) int64
    field_mT: np.ndarray  # (N, S, 3) float32, NaN where missing
    status: np.ndarray  # (N, S) uint32, SENSOR_* bits
    temperature_c: np.ndarray | None = None  # (N, S) float32
    frame_counter: np.ndarray | None = None  # (N, S) uint32
    truth: SimTruthBatch | None = None  # simulated sources only

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass
class TrackerBatch:
    """``N`` polls of both trackers; index 0 = base, 1 = moving."""

    log_time_ns: np.ndarray  # (N,)
    publish_time_ns: np.ndarray  # (N,)
    position_m: np.ndarray  # (N, 2, 3)
    quat: np.ndarray  # (N, 2, 4) x, y, z, w
    pose_valid: np.ndarray  # (N, 2) bool
    connected: np.ndarray  # (N, 2) bool
    tracking_result: np.ndarray  # (N, 2) int
    truth: SimTrackerTruthBatch | None = None  # simulated sources only

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass
class TargetBatch:
    log_time_ns: np.ndarray  # (N,)
    publish_time_ns: np.ndarray
    q: np.ndarray  # (N, 3) rad

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass
class JointOrientationBatch:
    """Ground truth already expressed as the joint's orientation."""

    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    q: np.ndarray  # (N, 3) rad, rig convention
    quat: np.ndarray  # (N, 4) x, y, z, w
    valid: np.ndarray  # (N,) bool

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass
class SimTruthBatch:
    """Truth for the magnetic readings of a simulated rig (one row per
    reading, dropped included)."""

    log_time_ns: np.ndarray  # receive time the reading has (or would have had)
    publish_time_ns: np.ndarray
    true_time_ns: np.ndarray
    q: np.ndarray  # (N, 3)
    quat: np.ndarray  # (N, 4)
    injected: np.ndarray  # (N, S) uint32
    field_true_mT: np.ndarray  # (N, S, 3)
    temperature_c: np.ndarray  # (N, S)

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass
class SimTrackerTruthBatch:
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    true_time_ns: np.ndarray
    q: np.ndarray  # (N, 3)
    relative_quat: np.ndarray  # (N, 4)
    injected: np.ndarray  # (N, 2)

    def __len__(self) -> int:
        return len(self.log_time_ns)


# ---- writer ---------------------------------------------------------------------------------


def _stamp(msg: Any, t_ns: int) -> None:
    msg.timestamp.seconds = int(t_ns // 1_000_000_000)
    msg.timestamp.nanos = int(t_ns % 1_000_000_000)


class LogWriter:
    """Writes one session's log. Use as a context manager; :meth:`close` finishes the file.

    Crash safety: the current chunk is closed, written and ``fsync``-ed at least every
    ``flush_interval_s`` of wall time (and whenever it reaches ``chunk_size`` bytes), so a crash
    or power cut loses at most about that much data; :class:`LogReader` recovers the rest.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        joint_name: str = "joint",
        joint_id: int = 0,
        sensor_ids: Iterable[int] = (0, 1, 2, 3),
        joint_names: Iterable[str] = ("axis0", "axis1", "axis2"),
        tracker_serials: tuple[str, str] = ("base", "moving"),
        flush_interval_s: float = 1.0,
        chunk_size: int = 256 * 1024,
        overwrite: bool = False,
    ):
        self.path = Path(path)
        mode = "wb" if overwrite else "xb"
        if self.path.is_dir():
            raise LogError(
                "is a folder; give the log's file name, e.g. -o FOLDER/session.mcap", path=self.path
            )
        try:
            self._file: BinaryIO = open(self.path, mode)  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise LogError(
                "log already exists; choose another -o path or pass --force", path=self.path
            ) from None
        except FileNotFoundError:
            if not self.path.parent.is_dir():
                raise LogError(
                    f"output folder {self.path.parent} does not exist; create it first",
                    path=self.path,
                ) from None
            raise LogError(
                "cannot create the log here; choose another -o path", path=self.path
            ) from None
        except OSError as exc:
            raise LogError(
                f"cannot create the log ({exc.strerror}); choose a writable -o path", path=self.path
            ) from None
        self._writer = McapWriter(
            self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD
        )
        self._writer.start(profile=PROFILE, library=f"joint-calib/{_version()}")
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self.joint_id = joint_id
        self.sensor_ids = list(sensor_ids)
        self.joint_names = list(joint_names)
        self.tracker_serials = tracker_serials
        self.message_counts: dict[str, int] = {}
        self._closed = False
        self.add_metadata("format", {"name": FORMAT_NAME, "version": FORMAT_VERSION})

    # -- records
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema_id = register_schema(self._writer, TOPIC_SCHEMAS[topic])
            cid = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_id
            )
            self._channels[topic] = cid
            self.message_counts[topic] = 0
        return cid

    def _add(self, topic: str, log_time: int, publish_time: int, data: bytes) -> None:
        self._writer.add_message(
            self._channel(topic), log_time=int(log_time), data=data, publish_time=int(publish_time)
        )
        self.message_counts[topic] += 1

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._writer.add_metadata(
            name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
        )

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/toml") -> None:
        now = time.time_ns()
        self._writer.add_attachment(
            create_time=now, log_time=now, name=name, media_type=media_type, data=data
        )

    # -- streams (vectorised over a batch; protobuf needs one message per sample)
    def write_magnetic(self, b: MagneticBatch) -> None:
        if len(b) == 0:
            return
        n, s = b.status.shape
        temp = (
            b.temperature_c if b.temperature_c is not None else np.full((n, s), np.nan, np.float32)
        )
        fc = b.frame_counter if b.frame_counter is not None else np.zeros((n, s), np.uint32)
        field = np.asarray(b.field_mT, dtype=np.float32)
        xs, ys, zs = field[:, :, 0].tolist(), field[:, :, 1].tolist(), field[:, :, 2].tolist()
        st, tc, fcl = b.status.tolist(), temp.tolist(), fc.tolist()
        for i in range(n):
            msg = MagneticReading(
                joint_id=self.joint_id,
                sensor_id=self.sensor_ids,
                x=xs[i],
                y=ys[i],
                z=zs[i],
                status=st[i],
                temperature_c=tc[i],
                frame_counter=fcl[i],
            )
            self._add(
                TOPIC_MAGNETIC, b.log_time_ns[i], b.publish_time_ns[i], msg.SerializeToString()
            )
        self._maybe_flush()

    def write_targets(self, b: TargetBatch) -> None:
        if len(b) == 0:
            return
        for i, q in enumerate(np.asarray(b.q).tolist()):
            msg = JointStates()
            _stamp(msg, b.publish_time_ns[i])
            for name, value in zip(self.joint_names, q, strict=True):
                msg.joints.add(name=name, position=value)
            self._add(TOPIC_TARGET, b.log_time_ns[i], b.publish_time_ns[i], msg.SerializeToString())
        self._maybe_flush()

    def write_trackers(self, b: TrackerBatch) -> None:
        if len(b) == 0:
            return
        pos, quat = np.asarray(b.position_m, float), np.asarray(b.quat, float)
        rel_quat = relative_rotation(quat[:, 0], quat[:, 1]).reshape(-1, 4)
        # moving tracker's position in the base tracker's frame
        rel_pos = Rotation.from_quat(quat[:, 0]).inv().apply(pos[:, 1] - pos[:, 0]).reshape(-1, 3)
        ok = np.asarray(b.pose_valid) & (np.asarray(b.tracking_result) == TRACKING_RUNNING_OK)
        rel_valid = ok.all(axis=1).tolist()
        valid, conn, res = (
            np.asarray(b.pose_valid).tolist(),
            np.asarray(b.connected).tolist(),
            np.asarray(b.tracking_result).tolist(),
        )
        posl, quatl, rpl, rql = pos.tolist(), quat.tolist(), rel_pos.tolist(), rel_quat.tolist()
        for i in range(len(b)):
            lt, pt = b.log_time_ns[i], b.publish_time_ns[i]
            for k, topic in ((0, TOPIC_TRACKER_BASE), (1, TOPIC_TRACKER_MOVING)):
                self._add(topic, lt, pt, _pose_msg(FRAME_WORLD, pt, posl[i][k], quatl[i][k]))
            self._add(
                TOPIC_TRACKER_RELATIVE, lt, pt, _pose_msg(FRAME_BASE_TRACKER, pt, rpl[i], rql[i])
            )
            state = TrackerState(
                role=TRACKER_ROLES,
                serial=self.tracker_serials,
                pose_valid=valid[i],
                connected=conn[i],
                tracking_result=res[i],
                relative_valid=rel_valid[i],
            )
            self._add(TOPIC_TRACKER_STATE, lt, pt, state.SerializeToString())
        self._maybe_flush()

    def write_joint_orientation(self, b: JointOrientationBatch) -> None:
        if len(b) == 0:
            return
        ql, quatl, vl = (
            np.asarray(b.q).tolist(),
            np.asarray(b.quat).tolist(),
            np.asarray(b.valid).tolist(),
        )
        for i in range(len(b)):
            msg = JointOrientation(q=ql[i], quat=quatl[i], valid=vl[i])
            self._add(
                TOPIC_JOINT_ORIENTATION,
                b.log_time_ns[i],
                b.publish_time_ns[i],
                msg.SerializeToString(),
            )
        self._maybe_flush()

    def write_sim_truth(self, b: SimTruthBatch) -> None:
        if len(b) == 0:
            return
        n = len(b)
        ql, quatl = np.asarray(b.q).tolist(), np.asarray(b.quat).tolist()
        inj = np.asarray(b.injected).tolist()
        fld = np.asarray(b.field_true_mT, np.float32).reshape(n, -1).tolist()
        tc = np.asarray(b.temperature_c, np.float32).tolist()
        for i in range(n):
            msg = SimTruth(
                true_time_ns=int(b.true_time_ns[i]),
                q=ql[i],
                quat=quatl[i],
                injected=inj[i],
                field_true_mT=fld[i],
                temperature_c=tc[i],
            )
            self._add(
                TOPIC_SIM_TRUTH, b.log_time_ns[i], b.publish_time_ns[i], msg.SerializeToString()
            )
        self._maybe_flush()

    def write_sim_tracker_truth(self, b: SimTrackerTruthBatch) -> None:
        if len(b) == 0:
            return
        ql, rq, inj = (
            np.asarray(b.q).tolist(),
            np.asarray(b.relative_quat).tolist(),
            np.asarray(b.injected).tolist(),
        )
        for i in range(len(b)):
            msg = SimTrackerTruth(
                true_time_ns=int(b.true_time_ns[i]), q=ql[i], relative_quat=rq[i], injected=inj[i]
            )
            self._add(
                TOPIC_SIM_TRACKER_TRUTH,
                b.log_time_ns[i],
                b.publish_time_ns[i],
                msg.SerializeToString(),
            )
        self._maybe_flush()

    def write_event(
        self, t_ns: int, message: str, *, level: str = "INFO", name: str = "joint-calib"
    ) -> None:
        level_no = FoxgloveLog.DESCRIPTOR.enum_types_by_name["Level"].values_by_name[level].number
        msg = FoxgloveLog(level=level_no, message=message, name=name)
        _stamp(msg, t_ns)
        self._add(TOPIC_EVENTS, t_ns, t_ns, msg.SerializeToString())

    # -- durability
    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push it to disk (``fsync``)."""
        # mcap's Writer has no public "end chunk now"; chunks otherwise close only by size.
        self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
        self._file.flush()
        os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _pose_msg(frame: str, t_ns: int, pos: list[float], quat: list[float]) -> bytes:
    msg = PoseInFrame(frame_id=frame)
    _stamp(msg, t_ns)
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = pos
    o.x, o.y, o.z, o.w = quat
    return msg.SerializeToString()


def _version() -> str:
    from joint_calib import __version__

    return __version__


# ---- reader ---------------------------------------------------------------------------------


@dataclass
class Stream:
    """One channel as columns: times plus named arrays with the same first dimension."""

    topic: str
    schema: str
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]


@dataclass
class Recovery:
    """How much of a log was readable."""

    complete: bool  # the file has its footer (finished cleanly)
    bytes_total: int
    bytes_read: int  # up to the end of the last complete record
    error: str | None = None  # what stopped the read, for truncated files

    @property
    def fraction(self) -> float:
        return self.bytes_read / self.bytes_total if self.bytes_total else 0.0


@dataclass
class Log:
    """A whole log, read into memory as columns. Build with :func:`read_log`."""

    path: Path
    streams: dict[str, Stream]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    recovery: Recovery
    channel_schemas: dict[str, str]

    def stream(self, topic: str) -> Stream:
        """A stream by topic, or a :class:`LogError` naming the missing channel."""
        try:
            return self.streams[topic]
        except KeyError:
            have = ", ".join(sorted(self.streams)) or "none"
            raise LogError(
                f"log has no {topic} channel (channels: {have}); "
                "record it with joint-calib collect",
                path=self.path,
            ) from None

    def meta_json(self, name: str, key: str = "json") -> Any:
        """A metadata entry that holds JSON, decoded (``None`` if absent)."""
        raw = self.metadata.get(name, {}).get(key)
        return json.loads(raw) if raw is not None else None

    @property
    def rig(self):  # -> joint_calib.rig.Rig
        from joint_calib.rig import rig_from_dict

        data = self.meta_json("rig")
        if data is None:
            raise LogError(
                "log has no 'rig' metadata; it was not written by joint-calib collect",
                path=self.path,
            )
        return rig_from_dict(data, source=f"{self.path} (rig metadata)")

    @property
    def is_simulated(self) -> bool:
        return TOPIC_SIM_TRUTH in self.streams or "sim_truth" in self.metadata

    @property
    def duration_s(self) -> float:
        starts = [s.log_time_ns[0] for s in self.streams.values() if len(s)]
        ends = [s.log_time_ns[-1] for s in self.streams.values() if len(s)]
        return (max(ends) - min(starts)) / 1e9 if starts else 0.0


def _decode_magnetic(msgs: list[Any]) -> dict[str, np.ndarray]:
    n = len(msgs)
    s = len(msgs[0].x) if n else 0

    # Readings with a different sensor count (a foreign or broken log) are padded with NaN.
    def grid(attr: str, dtype: Any, fill: Any) -> np.ndarray:
        rows = [getattr(m, attr) for m in msgs]
        if all(len(r) == s for r in rows):
            # one flat pass over the values: ~5x faster than np.array over repeated fields
            return np.fromiter(
                itertools.chain.from_iterable(rows), dtype=dtype, count=n * s
            ).reshape(n, s)
        out = np.full((n, s), fill, dtype=dtype)
        for i, r in enumerate(rows):
            k = min(len(r), s)
            out[i, :k] = r[:k]
        return out

    field_mT = np.stack(
        [
            grid("x", np.float32, np.nan),
            grid("y", np.float32, np.nan),
            grid("z", np.float32, np.nan),
        ],
        axis=-1,
    )
    return {
        "field_mT": field_mT,
        "status": grid("status", np.uint32, SENSOR_MISSING),
        "temperature_c": grid("temperature_c", np.float32, np.nan),
        "frame_counter": grid("frame_counter", np.uint32, 0),
        "sensor_id": np.array(msgs[0].sensor_id if n else [], dtype=np.uint32),
        "joint_id": np.array([m.joint_id for m in msgs], dtype=np.uint32),
    }


_POSE_FIELDS = operator.attrgetter(
    "pose.position.x",
    "pose.position.y",
    "pose.position.z",
    "pose.orientation.x",
    "pose.orientation.y",
    "pose.orientation.z",
    "pose.orientation.w",
)


def _decode_pose(msgs: list[Any]) -> dict[str, np.ndarray]:
    # attrgetter walks the nested messages in C; fromiter fills the array in one pass
    flat = np.fromiter(
        itertools.chain.from_iterable(map(_POSE_FIELDS, msgs)), dtype=float, count=7 * len(msgs)
    ).reshape(-1, 7)
    return {"position_m": flat[:, :3], "quat": flat[:, 3:]}


def _decode_target(msgs: list[Any]) -> dict[str, np.ndarray]:
    return {
        "q": np.array([[j.position for j in m.joints] for m in msgs], dtype=float).reshape(-1, 3)
    }


def _fixed(msgs: list[Any], attr: str, width: int, dtype: Any) -> np.ndarray:
    """``(N, width)`` from a repeated field with ``width`` entries per message."""
    rows = list(map(operator.attrgetter(attr), msgs))
    if all(len(r) == width for r in rows):  # the usual case, in one flat pass
        return np.fromiter(
            itertools.chain.from_iterable(rows), dtype=dtype, count=width * len(rows)
        ).reshape(-1, width)
    return np.array([list(r) for r in rows], dtype=dtype).reshape(-1, width)


def _scalars(msgs: list[Any], attr: str, dtype: Any) -> np.ndarray:
    return np.fromiter(map(operator.attrgetter(attr), msgs), dtype=dtype, count=len(msgs))


def _decode_tracker_state(msgs: list[Any]) -> dict[str, np.ndarray]:
    return {
        "pose_valid": _fixed(msgs, "pose_valid", 2, bool),
        "connected": _fixed(msgs, "connected", 2, bool),
        "tracking_result": _fixed(msgs, "tracking_result", 2, np.int32),
        "relative_valid": _scalars(msgs, "relative_valid", bool),
        "serial": np.array(list(msgs[0].serial) if msgs else [], dtype=object),
    }


def _decode_joint_orientation(msgs: list[Any]) -> dict[str, np.ndarray]:
    return {
        "q": _fixed(msgs, "q", 3, float),
        "quat": _fixed(msgs, "quat", 4, float),
        "valid": _scalars(msgs, "valid", bool),
    }


def _decode_sim_truth(msgs: list[Any]) -> dict[str, np.ndarray]:
    n = len(msgs)
    s = len(msgs[0].injected) if n else 0
    return {
        "true_time_ns": _scalars(msgs, "true_time_ns", np.int64),
        "q": _fixed(msgs, "q", 3, float),
        "quat": _fixed(msgs, "quat", 4, float),
        "injected": _fixed(msgs, "injected", s, np.uint32).reshape(n, s),
        "field_true_mT": _fixed(msgs, "field_true_mT", 3 * s, np.float32).reshape(n, s, 3),
        "temperature_c": _fixed(msgs, "temperature_c", s, np.float32).reshape(n, s),
    }


def _decode_sim_tracker_truth(msgs: list[Any]) -> dict[str, np.ndarray]:
    return {
        "true_time_ns": _scalars(msgs, "true_time_ns", np.int64),
        "q": _fixed(msgs, "q", 3, float),
        "relative_quat": _fixed(msgs, "relative_quat", 4, float),
        "injected": _fixed(msgs, "injected", 2, np.uint32),
    }


def _decode_events(msgs: list[Any]) -> dict[str, np.ndarray]:
    return {
        "level": np.array([m.level for m in msgs], dtype=np.int32),
        "message": np.array([m.message for m in msgs], dtype=object),
        "name": np.array([m.name for m in msgs], dtype=object),
    }


_DECODERS = {
    "jointcalib.MagneticReading": _decode_magnetic,
    "foxglove.PoseInFrame": _decode_pose,
    "foxglove.JointStates": _decode_target,
    "jointcalib.TrackerState": _decode_tracker_state,
    "jointcalib.JointOrientation": _decode_joint_orientation,
    "jointcalib.SimTruth": _decode_sim_truth,
    "jointcalib.SimTrackerTruth": _decode_sim_tracker_truth,
    "foxglove.Log": _decode_events,
}
# Columns that describe the channel rather than each message (not reordered by time).
_CONSTANT_COLUMNS = {"sensor_id", "serial"}
_CLASS_BY_SCHEMA = {cls.DESCRIPTOR.full_name: cls for cls in TOPIC_SCHEMAS.values()}


_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x09, 0x0C, 0x0F


@dataclass
class _Messages:
    """Messages of one channel as raw columns: times as arrays, payloads as a list."""

    log_time: list[np.ndarray] = field(default_factory=list)
    publish_time: list[np.ndarray] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)


def _record_offsets(
    buf: bytes | memoryview, start: int, end: int
) -> tuple[list[int], list[int], list[int], int]:
    """Opcodes, body offsets and body lengths of the complete records in ``buf[start:end]``.

    The one per-record loop of the reader: everything else works on whole arrays.
    Returns the offset just past the last complete record.
    """
    ops: list[int] = []
    offs: list[int] = []
    lens: list[int] = []
    unpack = struct.unpack_from
    off = start
    while off + 9 <= end:
        op, length = unpack("<BQ", buf, off)
        body = off + 9
        if body + length > end:
            break
        ops.append(op)
        offs.append(body)
        lens.append(length)
        off = body + length
    return ops, offs, lens, off


def _gather_u64(arr: np.ndarray, at: np.ndarray) -> np.ndarray:
    idx = at[:, None] + np.arange(8)
    return arr[idx].copy().view("<u8").ravel()


def _split_messages(
    buf: bytes,
    offs: np.ndarray,
    lens: np.ndarray,
    out: dict[int, _Messages],
    wanted: set[int] | None,
) -> None:
    """Vectorised parse of message record headers (channel u16, sequence u32, two u64 times)."""
    if len(offs) == 0:
        return
    arr = np.frombuffer(buf, dtype=np.uint8)
    chan = (arr[offs].astype(np.uint16) | (arr[offs + 1].astype(np.uint16) << 8)).astype(np.int64)
    log_t = _gather_u64(arr, offs + 6).astype(np.int64)
    pub_t = _gather_u64(arr, offs + 14).astype(np.int64)
    for cid in np.unique(chan).tolist():
        if wanted is not None and cid not in wanted:
            continue
        sel = np.flatnonzero(chan == cid)
        bucket = out.setdefault(cid, _Messages())
        bucket.log_time.append(log_t[sel])
        bucket.publish_time.append(pub_t[sel])
        starts, stops = (offs[sel] + 22).tolist(), (offs[sel] + lens[sel]).tolist()
        bucket.data.extend(buf[a:b] for a, b in zip(starts, stops, strict=True))


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise LogError(
        f"chunk compression {compression!r} is not supported; expected zstd, lz4 or none"
    )


def _read_records(
    path: Path, wanted_topics: set[str] | None
) -> tuple[
    dict[int, Channel],
    dict[int, Schema],
    dict[int, _Messages],
    dict[str, dict[str, str]],
    dict[str, bytes],
    Recovery,
]:
    """Read a whole log's records; stops cleanly at the first incomplete record (a crash)."""
    data = path.read_bytes()
    rec = Recovery(complete=False, bytes_total=len(data), bytes_read=len(_MAGIC))
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    messages: dict[int, _Messages] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    wanted_ids: set[int] | None = None if wanted_topics is None else set()

    def small_record(op: int, body: bytes) -> None:
        nonlocal wanted_ids
        stream = ReadDataStream(io.BytesIO(body))
        if op == _OP_CHANNEL:
            ch = Channel.read(stream)
            channels.setdefault(ch.id, ch)
            if wanted_ids is not None and ch.topic in wanted_topics:  # type: ignore[operator]
                wanted_ids.add(ch.id)
        elif op == _OP_SCHEMA:
            sc = Schema.read(stream)
            schemas.setdefault(sc.id, sc)

    def records(buf: bytes, start: int, end: int, top: bool) -> int:
        ops, offs, lens, stop = _record_offsets(buf, start, end)
        op_arr, off_arr, len_arr = (np.asarray(v, dtype=np.int64) for v in (ops, offs, lens))
        # Message order within a channel follows the file; read_log sorts by log_time anyway.
        is_msg = op_arr == _OP_MESSAGE
        # Channels first: a chunk holds the Channel record of its own first messages, and a
        # topic filter must know that channel's id before those messages are sorted out.
        is_def = (op_arr == _OP_CHANNEL) | (op_arr == _OP_SCHEMA)
        for k in np.flatnonzero(is_def).tolist():
            small_record(ops[k], buf[offs[k] : offs[k] + lens[k]])
        _split_messages(buf, off_arr[is_msg], len_arr[is_msg], messages, wanted_ids)
        for k in np.flatnonzero(~is_msg).tolist():
            op, off, length = ops[k], offs[k], lens[k]
            body = buf[off : off + length]
            if op in (_OP_CHANNEL, _OP_SCHEMA):
                pass  # read above
            elif top and op == _OP_CHUNK:
                st = ReadDataStream(io.BytesIO(body))
                st.read8(), st.read8()  # message start/end time
                size, _crc = st.read8(), st.read4()
                compression = str(st.read(st.read4()), "utf-8")
                inner = _decompress(compression, st.read(st.read8()), size)
                records(inner, 0, len(inner), top=False)
            elif top and op == _OP_METADATA:
                md = Metadata.read(ReadDataStream(io.BytesIO(body)))
                metadata[md.name] = dict(md.metadata)
            elif top and op == _OP_ATTACHMENT:
                at = Attachment.read(ReadDataStream(io.BytesIO(body)))
                attachments[at.name] = bytes(at.data)
            elif top and op == _OP_FOOTER:
                rec.complete = True
                length = len(buf) - off  # the closing magic belongs to the footer
            if top:
                rec.bytes_read = off + length  # a chunk counts once it is fully decoded
        if top and ops and ops[-1] == _OP_MESSAGE:
            rec.bytes_read = offs[-1] + lens[-1]
        return stop

    try:
        stop = records(data, len(_MAGIC), len(data), top=True)
        if not rec.complete and stop >= len(data):
            # every record is whole: the writer was stopped between two chunks (kill, power cut)
            rec.error = f"file ends at byte {stop} without its summary and footer"
        elif not rec.complete:
            rec.error = f"incomplete record at byte {stop} of {len(data)}"
    except LogError:
        raise
    except Exception as exc:  # noqa: BLE001 - a torn chunk (crash mid-write) ends the readable part
        rec.error = f"{type(exc).__name__}: {exc}".rstrip(": ")
    return channels, schemas, messages, metadata, attachments, rec


_DECODE_BATCH = 65_536


def _decode_batched(cls: Any, decode: Any, data: list[bytes]) -> dict[str, np.ndarray]:
    """Parse and decode a channel's payloads in batches, with the same result as all at once.

    An hour of a 65 Hz joint is ~1M protobuf objects for the channels calibrate reads (~0.5 GB
    alive together); batches keep a few tens of MB of them alive. If the batches disagree in
    shape (a foreign log whose sensor count changes mid-way) the channel is decoded in one go,
    exactly as before.
    """
    if len(data) <= _DECODE_BATCH:
        return decode([cls.FromString(m) for m in data])
    parts = [
        decode([cls.FromString(m) for m in data[i : i + _DECODE_BATCH]])
        for i in range(0, len(data), _DECODE_BATCH)
    ]
    try:
        return {
            k: parts[0][k] if k in _CONSTANT_COLUMNS else np.concatenate([p[k] for p in parts])
            for k in parts[0]
        }
    except ValueError:
        return decode([cls.FromString(m) for m in data])


def read_log(
    path: str | Path, topics: Iterable[str] | None = None, *, require: Iterable[str] = ()
) -> Log:
    """Read a log into columns. Truncated logs are read up to their last complete chunk.

    ``topics`` limits decoding to those channels (faster); ``require`` names channels that must be
    present, else a one-line :class:`LogError`.
    """
    path = Path(path)
    if not path.exists():
        raise LogError("no such log file", path=path)
    if path.is_dir():
        raise LogError("is a directory, expected an .mcap log", path=path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if len(head) == 0:
        raise LogError("file is empty; expected an MCAP log from joint-calib collect", path=path)
    if head != b"\x89MCAP0\r\n":
        raise LogError(
            "not an MCAP file (bad magic); expected a log from joint-calib collect", path=path
        )

    channels, schemas, raw, metadata, attachments, rec = _read_records(
        path, set(topics) if topics is not None else None
    )

    if not channels and not rec.complete and rec.bytes_read <= 8:
        raise LogError(
            "MCAP file holds no complete record; it was cut off before any data", path=path
        )
    fmt = metadata.get("format", {})
    if fmt and fmt.get("name") == FORMAT_NAME and fmt.get("version") != FORMAT_VERSION:
        raise LogError(
            f"log format version {fmt.get('version')} is not supported (this joint-calib reads "
            f"{FORMAT_VERSION}); upgrade joint-calib",
            path=path,
        )

    streams: dict[str, Stream] = {}
    channel_schemas: dict[str, str] = {}
    for cid, ch in channels.items():
        schema = schemas.get(ch.schema_id)
        sname = schema.name if schema else ""
        channel_schemas[ch.topic] = sname
        if cid not in raw and topics is not None and ch.topic not in topics:
            continue
        msgs = raw.get(cid) or _Messages()
        cls, decode = _CLASS_BY_SCHEMA.get(sname), _DECODERS.get(sname)
        log_t = np.concatenate(msgs.log_time) if msgs.log_time else np.zeros(0, dtype=np.int64)
        pub_t = (
            np.concatenate(msgs.publish_time) if msgs.publish_time else np.zeros(0, dtype=np.int64)
        )
        columns: dict[str, np.ndarray] = {}
        if cls is not None and decode is not None:
            try:
                columns = _decode_batched(cls, decode, msgs.data)
            except Exception as exc:  # noqa: BLE001 - protobuf raises DecodeError subclasses
                raise LogError(
                    f"channel {ch.topic}: messages do not decode as {sname} ({exc})", path=path
                ) from None
            msgs.data = []  # the payloads are columns now; free them before the next channel
        order = np.argsort(log_t, kind="stable")
        if np.any(order != np.arange(len(order))):
            log_t, pub_t = log_t[order], pub_t[order]
            columns = {k: (v if k in _CONSTANT_COLUMNS else v[order]) for k, v in columns.items()}
        streams[ch.topic] = Stream(ch.topic, sname, log_t, pub_t, columns)

    log = Log(path, streams, metadata, attachments, rec, channel_schemas)
    for topic in require:
        log.stream(topic)
    return log
