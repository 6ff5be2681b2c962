"""Writing a session's log: :class:`LogWriter`.

Each ``write_*`` call takes a batch (arrays over time), builds all its payloads at once
(:mod:`.payloads`) and hands them to the MCAP block writer (:mod:`.container`) as one block.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.Log_pb2 import Log as FoxgloveLog
from mcap_protobuf.schema import register_schema

from joint_calib import files
from joint_calib.errors import LogError

from . import payloads
from .batches import (
    EstimateBatch,
    JointOrientationBatch,
    MagneticBatch,
    SimTrackerTruthBatch,
    SimTruthBatch,
    TargetBatch,
    TrackerBatch,
)
from .container import McapBlockWriter
from .encode import Masked, interleave, vstack
from .schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    FRAME_BASE_TRACKER,
    FRAME_WORLD,
    PROFILE,
    TOPIC_EVENTS,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRACKER_TRUTH,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TRACKER_ROLES,
    TRACKING_RUNNING_OK,
    JointEstimate,
    estimate_topic,
    topic_schema,
)

MAX_QUEUED = 50_000  # messages queued before they are encoded even without a flush (memory)

_TRACKER_TOPICS = (
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
)


class LogWriter:
    """Writes one session's log. Use as a context manager; :meth:`close` finishes the file.

    Crash safety: the current chunk is closed, written and ``fsync``-ed at least every
    ``flush_interval_s`` of wall time (and whenever it reaches ``chunk_size`` bytes), so a crash
    or power cut loses at most about that much data; :func:`~.reader.read_log` recovers the rest.

    Where the log goes: a new log is written in place (``in_place``, a live recording: what a
    crash leaves is at ``path``, readable); one that replaces an existing log (``overwrite``), or
    any log with ``in_place`` False (an import, which can be re-run), is written to a hidden
    sibling and renamed over ``path`` by :meth:`close`, so the old log stays whole until the new
    one is. A symbolic link, device, FIFO or folder at ``path`` is refused (nothing is opened
    through it), the output's lock (:func:`~joint_calib.files.acquire_output_lock`) is held until
    :meth:`close`, and a write that fails (a full disk) is one :class:`LogError` line: the old log
    untouched, no partial new one left, except a live recording's own data, kept and said so.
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
        in_place: bool = True,
    ):
        self.path = Path(path)
        self._in_place = in_place
        self._closed = True  # until the file is open: close() and abort() do nothing
        self._open(overwrite)
        self._synced_messages = 0  # messages known to be on disk (the last fsync)
        self._writer = McapBlockWriter(_Guarded(self._file, self), chunk_size=chunk_size)  # type: ignore[arg-type]
        self._writer.start(profile=PROFILE, library=f"joint-calib/{_version()}")
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self.joint_name = joint_name
        self.joint_id = joint_id
        self.sensor_ids = list(sensor_ids)
        self.joint_names = list(joint_names)
        self.tracker_serials = tracker_serials
        self.message_counts: dict[str, int] = {}
        self._pending: dict[str, list[Any]] = {}
        self._pending_rows = 0
        self._encoded: list[tuple[np.ndarray, np.ndarray, np.ndarray, Masked]] = []
        self.add_metadata("format", {"name": FORMAT_NAME, "version": FORMAT_VERSION})

    def _open(self, overwrite: bool) -> None:
        path = self.path
        if path.is_dir() and not path.is_symlink():
            raise LogError(
                "is a folder; give the log's file name, e.g. -o FOLDER/session.mcap", path=path
            )
        files.check_output_target(path, directory=False)
        files.acquire_output_lock(path)
        try:
            exists = os.path.lexists(path)
            if exists and not overwrite:
                raise LogError(
                    "log already exists; choose another -o path or pass --force", path=path
                )
            self._target = path if (self._in_place and not exists) else files.temp_sibling(path)
            # O_EXCL + O_NOFOLLOW: never opens through a link, a FIFO or a file made meanwhile
            flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
            try:
                fd = os.open(self._target, flags, 0o666)
            except FileExistsError:
                raise LogError(
                    "log already exists; choose another -o path or pass --force", path=path
                ) from None
            except FileNotFoundError:
                raise LogError(
                    f"output folder {path.parent} does not exist; create it first", path=path
                ) from None
            except OSError as exc:
                raise files.output_error(exc, path) from None
            self._file: BinaryIO = os.fdopen(fd, "wb")
        except BaseException:
            files.release_output_lock(path)
            raise
        self._closed = False

    def _failed(self, exc: BaseException) -> LogError:
        """Discard a log whose write failed (a full disk) and say so in one line: a replacement's
        temporary is removed (the old log untouched); a new log in place is kept only if it holds
        recorded data (a live session cannot be re-run), else removed."""
        kept = None
        keep = self._target == self.path and self._synced_messages > 0
        self._discard(keep=keep)
        if keep:
            kept = (
                f"the log keeps the {self._synced_messages} messages recorded before (it reads "
                "as truncated)"
            )
        return files.output_error(exc, self.path, kept=kept, error=LogError)  # type: ignore[return-value]

    def _discard(self, *, keep: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._file.close()
        except OSError:
            pass
        if not keep:
            try:
                os.unlink(self._target)
            except OSError:
                pass
        files.release_output_lock(self.path)

    def abort(self) -> None:
        """Stop without a log: what was written is removed (an old log at the path stays)."""
        self._discard()

    # -- records
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema_id = register_schema(self._writer, topic_schema(topic))  # type: ignore[arg-type]
            cid = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_id
            )
            self._channels[topic] = cid
        return cid

    def _add(
        self, topic: str, log_time: np.ndarray, publish_time: np.ndarray, rows: Masked
    ) -> None:
        cid = self._channel(topic)
        self._encoded.append((np.full(rows.n, cid), log_time, publish_time, rows))

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._writer.add_metadata(
            name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
        )

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/toml") -> None:
        now = time.time_ns()
        self._writer.add_attachment(
            create_time=now, log_time=now, name=name, media_type=media_type, data=data
        )

    # -- streams. A batch is queued and encoded with the others of its kind at the next flush
    # (at least every flush_interval_s, as a chunk would be): one numpy pass over many samples
    # instead of one per sensor read. What is queued is lost on a kill, as an open chunk is.
    def _queue(self, kind: str, batch: Any, topics: tuple[str, ...]) -> None:
        if len(batch) == 0:
            return
        self._pending.setdefault(kind, []).append(batch)
        self._pending_rows += len(batch) * len(topics)
        for t in topics:
            self.message_counts[t] = self.message_counts.get(t, 0) + len(batch)
        if self._pending_rows >= MAX_QUEUED:
            self._drain()
        self.maybe_flush()

    def write_magnetic(self, b: MagneticBatch) -> None:
        n, s = np.asarray(b.status).shape
        b = replace(
            b,
            temperature_c=(
                np.full((n, s), np.nan, np.float32) if b.temperature_c is None else b.temperature_c
            ),
            frame_counter=(
                np.zeros((n, s), np.uint32) if b.frame_counter is None else b.frame_counter
            ),
            truth=None,
        )
        self._queue("magnetic", b, (TOPIC_MAGNETIC,))

    def write_targets(self, b: TargetBatch) -> None:
        q = np.asarray(b.q, dtype=float)
        if len(b) and q.shape[1] != len(self.joint_names):
            raise ValueError(f"targets have {q.shape[1]} joints, the rig names {self.joint_names}")
        self._queue("targets", b, (TOPIC_TARGET,))

    def write_trackers(self, b: TrackerBatch) -> None:
        """Each poll: the base, moving and relative poses and the trackers' state."""
        self._queue("trackers", replace(b, truth=None), _TRACKER_TOPICS)

    def write_joint_orientation(self, b: JointOrientationBatch) -> None:
        self._queue("joint_orientation", b, (TOPIC_JOINT_ORIENTATION,))

    def write_sim_truth(self, b: SimTruthBatch) -> None:
        self._queue("sim_truth", b, (TOPIC_SIM_TRUTH,))

    def write_sim_tracker_truth(self, b: SimTrackerTruthBatch) -> None:
        self._queue("sim_tracker_truth", b, (TOPIC_SIM_TRACKER_TRUTH,))

    def write_estimates(self, joint: str, b: EstimateBatch) -> None:
        """One joint's published estimates on ``/estimate/<joint>`` (a live session's few
        messages per reading, serialised one by one as events are)."""
        if len(b) == 0:
            return
        topic = estimate_topic(joint)
        q, quat = np.asarray(b.q, float).tolist(), np.asarray(b.quat, float).tolist()
        flags = np.asarray(b.sensor_flags, np.uint32).tolist()
        std, err = np.asarray(b.std_rad, float).tolist(), np.asarray(b.error_deg, float).tolist()
        used, seq = np.asarray(b.sensors_used).tolist(), np.asarray(b.seq).tolist()
        recv = np.asarray(b.reading_time_ns, np.int64).tolist()
        data = [
            JointEstimate(
                status=str(b.status[i]),
                q=q[i],
                quat=quat[i],
                std_rad=std[i],
                sensors_used=int(used[i]),
                sensor_flags=flags[i],
                reading_time_ns=recv[i],
                error_deg=err[i],
                seq=int(seq[i]) & 0xFFFFFFFF,
            ).SerializeToString()
            for i in range(len(b))
        ]
        rows = _Serialised(
            np.asarray(b.log_time_ns, np.int64),
            np.asarray(b.publish_time_ns, np.int64),
            np.full(len(b), topic, dtype=object),
            np.array(data, dtype=object),
        )
        self._queue("serialised", rows, (topic,))

    def write_event(
        self, t_ns: int, message: str, *, level: str = "INFO", name: str = "joint-calib"
    ) -> None:
        level_no = FoxgloveLog.DESCRIPTOR.enum_types_by_name["Level"].values_by_name[level].number
        msg = FoxgloveLog(level=level_no, message=message, name=name)
        msg.timestamp.seconds = int(t_ns // 1_000_000_000)
        msg.timestamp.nanos = int(t_ns % 1_000_000_000)
        self._queue("events", _Event.one(int(t_ns), msg.SerializeToString()), (TOPIC_EVENTS,))

    def _drain(self) -> None:
        """Encode every queued batch (kind by kind, channels registered in the order the kinds
        first came) and write them in order of log time, so a file cut anywhere holds every
        channel up to about the same instant."""
        pending, self._pending, self._pending_rows = self._pending, {}, 0
        self._encoded = []
        for kind, batches in pending.items():
            getattr(self, f"_encode_{kind}")(_concat(batches))
        if not self._encoded:
            return
        channel = [np.asarray(e[0]) for e in self._encoded]
        log_t = [np.asarray(e[1], dtype=np.int64) for e in self._encoded]
        pub_t = [np.asarray(e[2], dtype=np.int64) for e in self._encoded]
        rows = [e[3] for e in self._encoded]
        log_time = np.concatenate(log_t)
        order = np.argsort(log_time, kind="stable")
        payloads = vstack(rows).take(order)
        self._writer.add_messages(
            np.concatenate(channel)[order], log_time[order], np.concatenate(pub_t)[order], payloads
        )
        self._encoded = []

    def _encode_magnetic(self, b: MagneticBatch) -> None:
        assert b.temperature_c is not None and b.frame_counter is not None  # write_magnetic
        rows = payloads.magnetic(
            self.joint_id, self.sensor_ids, b.field_mT, b.status, b.temperature_c, b.frame_counter
        )
        self._add(TOPIC_MAGNETIC, b.log_time_ns, b.publish_time_ns, rows)

    def _encode_targets(self, b: TargetBatch) -> None:
        rows = payloads.joint_states(b.publish_time_ns, self.joint_names, b.q)
        self._add(TOPIC_TARGET, b.log_time_ns, b.publish_time_ns, rows)

    def _encode_trackers(self, b: TrackerBatch) -> None:
        from scipy.spatial.transform import Rotation  # here: reading logs needs no scipy

        from joint_calib.rotations import relative_rotation

        pos, quat = np.asarray(b.position_m, float), np.asarray(b.quat, float)
        rel_quat = relative_rotation(quat[:, 0], quat[:, 1]).reshape(-1, 4)
        # moving tracker's position in the base tracker's frame
        rel_pos = Rotation.from_quat(quat[:, 0]).inv().apply(pos[:, 1] - pos[:, 0]).reshape(-1, 3)
        ok = np.asarray(b.pose_valid) & (np.asarray(b.tracking_result) == TRACKING_RUNNING_OK)
        pt = b.publish_time_ns
        rows = [
            payloads.poses(FRAME_WORLD, pt, pos[:, 0], quat[:, 0]),
            payloads.poses(FRAME_WORLD, pt, pos[:, 1], quat[:, 1]),
            payloads.poses(FRAME_BASE_TRACKER, pt, rel_pos, rel_quat),
            payloads.tracker_state(
                TRACKER_ROLES,
                self.tracker_serials,
                b.pose_valid,
                b.connected,
                b.tracking_result,
                ok.all(axis=1),
            ),
        ]
        ids = np.array([self._channel(t) for t in _TRACKER_TOPICS])
        self._encoded.append(
            (
                np.tile(ids, len(b)),
                np.repeat(np.asarray(b.log_time_ns), 4),
                np.repeat(np.asarray(pt), 4),
                interleave(rows),
            )
        )

    def _encode_joint_orientation(self, b: JointOrientationBatch) -> None:
        rows = payloads.joint_orientation(b.q, b.quat, b.valid)
        self._add(TOPIC_JOINT_ORIENTATION, b.log_time_ns, b.publish_time_ns, rows)

    def _encode_sim_truth(self, b: SimTruthBatch) -> None:
        rows = payloads.sim_truth(
            b.true_time_ns, b.q, b.quat, b.injected, b.field_true_mT, b.temperature_c
        )
        self._add(TOPIC_SIM_TRUTH, b.log_time_ns, b.publish_time_ns, rows)

    def _encode_sim_tracker_truth(self, b: SimTrackerTruthBatch) -> None:
        rows = payloads.sim_tracker_truth(b.true_time_ns, b.q, b.relative_quat, b.injected)
        self._add(TOPIC_SIM_TRACKER_TRUTH, b.log_time_ns, b.publish_time_ns, rows)

    def _encode_serialised(self, b: _Serialised) -> None:
        for topic in dict.fromkeys(b.topic.tolist()):
            sel = np.flatnonzero(b.topic == topic)
            data = [b.payloads[i] for i in sel.tolist()]
            mat = np.zeros((len(data), max(len(d) for d in data)), dtype=np.uint8)
            mask = np.zeros(mat.shape, dtype=bool)
            for i, d in enumerate(data):
                mat[i, : len(d)] = np.frombuffer(d, dtype=np.uint8)
                mask[i, : len(d)] = True
            self._add(topic, b.log_time_ns[sel], b.publish_time_ns[sel], Masked(mat, mask))

    def _encode_events(self, b: _Event) -> None:
        width = max(len(d) for d in b.payloads)
        mat = np.zeros((len(b.payloads), width), dtype=np.uint8)
        mask = np.zeros(mat.shape, dtype=bool)
        for i, d in enumerate(b.payloads):  # events are few: one row each
            mat[i, : len(d)] = np.frombuffer(d, dtype=np.uint8)
            mask[i, : len(d)] = True
        self._add(TOPIC_EVENTS, b.log_time_ns, b.log_time_ns, Masked(mat, mask))

    # -- durability
    def maybe_flush(self) -> None:
        """:meth:`flush` if ``flush_interval_s`` of wall time passed since the last one."""
        if time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Write what is queued, close the open chunk and push it to disk (``fsync``)."""
        if self._closed:
            return
        self._drain()
        self._writer.flush()
        self._fsync()
        self._synced_messages = sum(self.message_counts.values()) - self._pending_rows
        self._last_flush = time.monotonic()

    def _fsync(self) -> None:
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            raise self._failed(exc) from None

    def close(self) -> None:
        """Finish the log (and rename it over the old one, where it replaces one)."""
        if self._closed:
            return
        self._drain()
        self._writer.finish()
        self._fsync()
        self._closed = True
        self._file.close()
        try:
            if self._target != self.path:
                files.check_output_target(self.path, directory=False)
                os.replace(self._target, self.path)
            files.fsync_dir(self.path.parent)
        except BaseException as exc:
            if self._target != self.path:
                with contextlib.suppress(OSError):
                    os.unlink(self._target)
            if isinstance(exc, OSError):  # the rename failed: one line, the old log untouched
                raise files.output_error(exc, self.path, error=LogError) from None
            raise
        finally:
            files.release_output_lock(self.path)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Guarded:
    """The file as the block writer sees it: a failed write (a full disk) ends the log through
    :meth:`LogWriter._failed`, one line, instead of an ``OSError`` traceback."""

    def __init__(self, file: BinaryIO, owner: LogWriter):
        self._f, self._owner = file, owner

    def write(self, data: bytes | memoryview) -> int:
        if self._owner._closed:
            raise LogError("the log was closed after a failed write", path=self._owner.path)
        try:
            return self._f.write(data)
        except OSError as exc:
            raise self._owner._failed(exc) from None

    def flush(self) -> None:
        try:
            self._f.flush()
        except OSError as exc:
            raise self._owner._failed(exc) from None

    def tell(self) -> int:
        return self._f.tell()


@dataclass
class _Serialised:
    """Messages already serialised, with their topic per row (a live session's estimates)."""

    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    topic: np.ndarray  # (N,) object
    payloads: np.ndarray  # (N,) object: bytes

    def __len__(self) -> int:
        return len(self.log_time_ns)


@dataclass
class _Event:
    """Events, already serialised (they are few and carry free text)."""

    log_time_ns: np.ndarray
    payloads: list[bytes]

    @classmethod
    def one(cls, log_time_ns: int, payload: bytes) -> _Event:
        return cls(np.array([log_time_ns], dtype=np.int64), [payload])

    def __len__(self) -> int:
        return len(self.payloads)


def _concat(batches: list[Any]) -> Any:
    """One batch from several of the same kind (row-wise)."""
    if len(batches) == 1:
        return batches[0]
    if isinstance(batches[0], _Event):
        return _Event(
            np.concatenate([b.log_time_ns for b in batches]),
            [p for b in batches for p in b.payloads],
        )
    first = batches[0]
    changes = {}
    for f in fields(first):
        value = getattr(first, f.name)
        if isinstance(value, np.ndarray):
            changes[f.name] = np.concatenate([np.asarray(getattr(b, f.name)) for b in batches])
    return replace(first, **changes)


def _version() -> str:
    from joint_calib import __version__

    return __version__
