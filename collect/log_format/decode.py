"""Messages of one channel → named columns, two ways that must agree.

* the per-message path: protobuf parses each message, and the columns are gathered from the
  objects. It is the reference, and handles anything protobuf accepts.
* the vectorised path (:mod:`.wire`): the fields of all messages of a group are read with numpy.
  It takes only messages in the canonical layout; every other one is handed to the per-message
  path and its row put in place, so both paths give the same columns (the tests check it on
  generated messages and on every sample log).

Every row has a fixed width per channel: the sensor count of the channel's first reading, two
trackers, three joint angles. A magnetic reading with another sensor count is padded (missing
sensors) or cut, as it always was; any other channel with rows of the wrong width is not a
joint-calib log and is refused (:class:`ShapeError`).
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from .schema import CLASS_BY_SCHEMA, JOINT_AXES, SENSOR_MISSING
from .wire import Decoded, Layout, decode_parts

Columns = dict[str, np.ndarray]

# Columns that describe the channel rather than each message (not reordered by time).
CONSTANT_COLUMNS = {"sensor_id", "serial"}


class ShapeError(ValueError):
    """A row whose width differs from the channel's (``row`` is its index in the group)."""

    def __init__(self, row: int, message: str) -> None:
        super().__init__(message)
        self.row = row


# ---- the per-message path --------------------------------------------------------------------


def _fixed(msgs: list[Any], attr: str, width: int, dtype: Any, what: str) -> np.ndarray:
    """``(N, width)`` from a repeated field that must have ``width`` entries per message."""
    rows = list(map(operator.attrgetter(attr), msgs))
    for i, r in enumerate(rows):
        if len(r) != width:
            raise ShapeError(i, f"has {len(r)} {what}, expected {width}")
    return np.fromiter(
        itertools.chain.from_iterable(rows), dtype=dtype, count=width * len(rows)
    ).reshape(len(rows), width)


def _scalars(msgs: list[Any], attr: str, dtype: Any) -> np.ndarray:
    return np.fromiter(map(operator.attrgetter(attr), msgs), dtype=dtype, count=len(msgs))


def _grid(msgs: list[Any], attr: str, s: int, dtype: Any, fill: Any) -> np.ndarray:
    """A per-sensor field as ``(N, s)``: readings with another sensor count padded or cut."""
    rows = [getattr(m, attr) for m in msgs]
    n = len(rows)
    if all(len(r) == s for r in rows):
        return np.fromiter(itertools.chain.from_iterable(rows), dtype=dtype, count=n * s).reshape(
            n, s
        )
    out = np.full((n, s), fill, dtype=dtype)
    for i, r in enumerate(rows):
        k = min(len(r), s)
        out[i, :k] = r[:k]
    return out


def slow_magnetic(msgs: list[Any], s: int) -> Columns:
    field_mT = np.stack(
        [_grid(msgs, a, s, np.float32, np.nan) for a in ("x", "y", "z")], axis=-1
    ).reshape(len(msgs), s, 3)
    return {
        "field_mT": field_mT,
        "status": _grid(msgs, "status", s, np.uint32, SENSOR_MISSING),
        "temperature_c": _grid(msgs, "temperature_c", s, np.float32, np.nan),
        "frame_counter": _grid(msgs, "frame_counter", s, np.uint32, 0),
        "joint_id": _scalars(msgs, "joint_id", np.uint32),
    }


def slow_pose(msgs: list[Any], _: int) -> Columns:
    get = operator.attrgetter(
        "pose.position.x",
        "pose.position.y",
        "pose.position.z",
        "pose.orientation.x",
        "pose.orientation.y",
        "pose.orientation.z",
        "pose.orientation.w",
    )
    flat = np.fromiter(
        itertools.chain.from_iterable(map(get, msgs)), dtype=float, count=7 * len(msgs)
    ).reshape(-1, 7)
    return {"position_m": flat[:, :3], "quat": flat[:, 3:]}


def slow_target(msgs: list[Any], _: int) -> Columns:
    for i, m in enumerate(msgs):
        if len(m.joints) != JOINT_AXES:
            raise ShapeError(i, f"has {len(m.joints)} joints, expected {JOINT_AXES}")
    q = np.fromiter(
        (j.position for m in msgs for j in m.joints), dtype=float, count=JOINT_AXES * len(msgs)
    )
    return {"q": q.reshape(-1, JOINT_AXES)}


def slow_tracker_state(msgs: list[Any], _: int) -> Columns:
    return {
        "pose_valid": _fixed(msgs, "pose_valid", 2, bool, "trackers' pose_valid"),
        "connected": _fixed(msgs, "connected", 2, bool, "trackers' connected"),
        "tracking_result": _fixed(msgs, "tracking_result", 2, np.int32, "tracking results"),
        "relative_valid": _scalars(msgs, "relative_valid", bool),
    }


def slow_joint_orientation(msgs: list[Any], _: int) -> Columns:
    return {
        "q": _fixed(msgs, "q", JOINT_AXES, float, "joint angles"),
        "quat": _fixed(msgs, "quat", 4, float, "quaternion components"),
        "valid": _scalars(msgs, "valid", bool),
    }


def slow_sim_truth(msgs: list[Any], s: int) -> Columns:
    n = len(msgs)
    return {
        "true_time_ns": _scalars(msgs, "true_time_ns", np.int64),
        "q": _fixed(msgs, "q", JOINT_AXES, float, "joint angles"),
        "quat": _fixed(msgs, "quat", 4, float, "quaternion components"),
        "injected": _fixed(msgs, "injected", s, np.uint32, "sensors' fault bits"),
        "field_true_mT": _fixed(msgs, "field_true_mT", 3 * s, np.float32, "field values").reshape(
            n, s, 3
        ),
        "temperature_c": _fixed(msgs, "temperature_c", s, np.float32, "temperatures"),
    }


def slow_sim_tracker_truth(msgs: list[Any], _: int) -> Columns:
    return {
        "true_time_ns": _scalars(msgs, "true_time_ns", np.int64),
        "q": _fixed(msgs, "q", JOINT_AXES, float, "joint angles"),
        "relative_quat": _fixed(msgs, "relative_quat", 4, float, "quaternion components"),
        "injected": _fixed(msgs, "injected", 2, np.uint32, "trackers' fault bits"),
    }


def slow_estimate(msgs: list[Any], s: int) -> Columns:
    return {
        "status": np.array([m.status for m in msgs], dtype=object),
        "q": _fixed(msgs, "q", JOINT_AXES, float, "angles"),
        "quat": _fixed(msgs, "quat", 4, float, "quaternion values"),
        "std_rad": _scalars(msgs, "std_rad", float),
        "sensors_used": _scalars(msgs, "sensors_used", np.uint32),
        "sensor_flags": _fixed(msgs, "sensor_flags", s, np.uint32, "sensor flags"),
        "reading_time_ns": _scalars(msgs, "reading_time_ns", np.int64),
        "error_deg": _scalars(msgs, "error_deg", float),
        "seq": _scalars(msgs, "seq", np.uint32),
    }


def slow_events(msgs: list[Any], _: int) -> Columns:
    return {
        "level": np.array([m.level for m in msgs], dtype=np.int32),
        "message": np.array([m.message for m in msgs], dtype=object),
        "name": np.array([m.name for m in msgs], dtype=object),
    }


# ---- the vectorised path ---------------------------------------------------------------------


def fast_magnetic(d: Decoded, s: int) -> Columns:
    f32 = np.float32
    field_mT = np.stack([d.packed(a, s, f32) for a in ("x", "y", "z")], axis=-1)
    cols = {
        "field_mT": field_mT,
        "status": d.packed("status", s, np.uint32),
        "temperature_c": d.packed("temperature_c", s, f32),
        "frame_counter": d.packed("frame_counter", s, np.uint32),
        "joint_id": d.scalar("joint_id", np.uint32),
    }
    d.check_varints("sensor_id")  # not a column past the first reading, but must parse
    return cols


def fast_pose(d: Decoded, _: int) -> Columns:
    d.sub("timestamp").scalar("nanos", np.int32)
    pose = d.sub("pose")
    pos, ori = pose.sub("position"), pose.sub("orientation")
    out = {
        "position_m": np.stack([pos.scalar(a, float) for a in "xyz"], axis=-1),
        "quat": np.stack([ori.scalar(a, float) for a in "xyzw"], axis=-1),
    }
    d.bad |= d.sub("timestamp").bad | pose.bad | pos.bad | ori.bad
    return out


def fast_target(d: Decoded, _: int) -> Columns:
    d.sub("timestamp").scalar("nanos", np.int32)
    joints, index = d.repeated_sub("joints", JOINT_AXES)
    q = joints.scalar("position", float)[index] if joints.n else np.zeros((d.n, JOINT_AXES))
    d.bad |= d.sub("timestamp").bad
    return {"q": q.reshape(d.n, JOINT_AXES)}


def fast_tracker_state(d: Decoded, _: int) -> Columns:
    return {
        "pose_valid": d.packed("pose_valid", 2, bool),
        "connected": d.packed("connected", 2, bool),
        "tracking_result": d.packed("tracking_result", 2, np.int32),
        "relative_valid": d.scalar("relative_valid", bool),
    }


def fast_joint_orientation(d: Decoded, _: int) -> Columns:
    return {
        "q": d.packed("q", JOINT_AXES, float),
        "quat": d.packed("quat", 4, float),
        "valid": d.scalar("valid", bool),
    }


def fast_sim_truth(d: Decoded, s: int) -> Columns:
    return {
        "true_time_ns": d.scalar("true_time_ns", np.int64),
        "q": d.packed("q", JOINT_AXES, float),
        "quat": d.packed("quat", 4, float),
        "injected": d.packed("injected", s, np.uint32),
        "field_true_mT": d.packed("field_true_mT", 3 * s, np.float32).reshape(d.n, s, 3),
        "temperature_c": d.packed("temperature_c", s, np.float32),
    }


def fast_sim_tracker_truth(d: Decoded, _: int) -> Columns:
    return {
        "true_time_ns": d.scalar("true_time_ns", np.int64),
        "q": d.packed("q", JOINT_AXES, float),
        "relative_quat": d.packed("relative_quat", 4, float),
        "injected": d.packed("injected", 2, np.uint32),
    }


# ---- per schema ------------------------------------------------------------------------------


def _width_magnetic(first: Any) -> int:
    return len(first.x)


def _width_sim_truth(first: Any) -> int:
    return len(first.injected)


def _width_estimate(first: Any) -> int:
    return len(first.sensor_flags)


def _constants_magnetic(first: Any | None) -> Columns:
    return {"sensor_id": np.array(first.sensor_id if first is not None else [], dtype=np.uint32)}


def _constants_tracker_state(first: Any | None) -> Columns:
    return {"serial": np.array(list(first.serial) if first is not None else [], dtype=object)}


@dataclass(frozen=True)
class ChannelCodec:
    """How one schema's messages become columns."""

    schema: str
    slow: Callable[[list[Any], int], Columns]
    fast: Callable[[Decoded, int], Columns] | None = None
    width_of: Callable[[Any], int] | None = None  # from the channel's first message
    constants: Callable[[Any | None], Columns] | None = None

    @property
    def cls(self) -> Any:
        return CLASS_BY_SCHEMA[self.schema]

    @property
    def layout(self) -> Layout:
        return _layout(self.schema)


_LAYOUTS: dict[str, Layout] = {}


def _layout(schema: str) -> Layout:
    if schema not in _LAYOUTS:
        _LAYOUTS[schema] = Layout.of(CLASS_BY_SCHEMA[schema].DESCRIPTOR)
    return _LAYOUTS[schema]


CODECS: dict[str, ChannelCodec] = {
    c.schema: c
    for c in (
        ChannelCodec(
            "jointcalib.MagneticReading",
            slow_magnetic,
            fast_magnetic,
            _width_magnetic,
            _constants_magnetic,
        ),
        ChannelCodec("foxglove.PoseInFrame", slow_pose, fast_pose),
        ChannelCodec("foxglove.JointStates", slow_target, fast_target),
        ChannelCodec(
            "jointcalib.TrackerState",
            slow_tracker_state,
            fast_tracker_state,
            constants=_constants_tracker_state,
        ),
        ChannelCodec("jointcalib.JointOrientation", slow_joint_orientation, fast_joint_orientation),
        ChannelCodec("jointcalib.SimTruth", slow_sim_truth, fast_sim_truth, _width_sim_truth),
        ChannelCodec("jointcalib.SimTrackerTruth", slow_sim_tracker_truth, fast_sim_tracker_truth),
        ChannelCodec("foxglove.Log", slow_events),
        ChannelCodec("jointcalib.JointEstimate", slow_estimate, width_of=_width_estimate),
    )
}


@dataclass
class GroupResult:
    columns: Columns
    keep: np.ndarray  # (n,) bool: False for messages protobuf cannot parse (dropped)
    fallback: int  # messages that went the per-message way


class ChannelDecoder:
    """Decodes one channel's messages group by group; remembers the width and constants of
    its first message."""

    def __init__(self, codec: ChannelCodec, *, vectorised: bool = True) -> None:
        self.codec = codec
        self.vectorised = vectorised and codec.fast is not None
        self.width: int | None = None if codec.width_of is not None else 0
        self.constants: Columns | None = None

    def _parse(self, payload: bytes) -> Any | None:
        try:
            return self.codec.cls.FromString(payload)
        except DecodeError:
            return None

    def decode(self, buf: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> GroupResult:
        n = starts.size
        keep = np.ones(n, dtype=bool)
        if self.width is None or self.constants is None:
            self._first(buf, starts, ends, keep)
        width = self.width or 0
        if not self.vectorised:
            rows = np.flatnonzero(keep)
            msgs = [self._parse(buf[starts[i] : ends[i]].tobytes()) for i in rows.tolist()]
            for i, m in zip(rows.tolist(), msgs, strict=True):
                keep[i] = m is not None
            good = [m for m in msgs if m is not None]
            return GroupResult(self._slow(good, np.flatnonzero(keep)), keep, n)
        assert self.codec.fast is not None
        cols: Columns = {}
        bad_rows = []
        for rows, d in decode_parts(buf, starts, ends, self.codec.layout):
            part = self.codec.fast(d, width)
            if not cols:
                cols = {k: np.empty((n, *v.shape[1:]), dtype=v.dtype) for k, v in part.items()}
            for k, v in part.items():
                cols[k][rows] = v
            bad_rows.append(rows[d.bad])
        bad = np.concatenate(bad_rows) if bad_rows else np.zeros(0, dtype=np.int64)
        if bad.size:
            bad.sort()
            msgs = [self._parse(buf[starts[i] : ends[i]].tobytes()) for i in bad.tolist()]
            ok = np.array([m is not None for m in msgs], dtype=bool)
            keep[bad[~ok]] = False
            good_rows = bad[ok]
            if good_rows.size:
                slow = self._slow([m for m in msgs if m is not None], good_rows)
                for k, col in cols.items():
                    col[good_rows] = slow[k]
        if not keep.all():
            cols = {k: v[keep] for k, v in cols.items()}
        return GroupResult(cols, keep, int(bad.size))

    def _slow(self, msgs: list[Any], rows: np.ndarray) -> Columns:
        try:
            return self.codec.slow(msgs, self.width or 0)
        except ShapeError as exc:
            raise ShapeError(int(rows[exc.row]), str(exc)) from None

    def _first(
        self, buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, keep: np.ndarray
    ) -> None:
        first = None
        for i in range(starts.size):
            first = self._parse(buf[starts[i] : ends[i]].tobytes())
            if first is not None:
                break
            keep[i] = False
        if first is None:
            return
        if self.width is None:
            assert self.codec.width_of is not None
            self.width = self.codec.width_of(first)
        if self.constants is None:
            self.constants = self.codec.constants(first) if self.codec.constants else {}

    def empty_constants(self) -> Columns:
        if self.constants is not None:
            return self.constants
        return self.codec.constants(None) if self.codec.constants else {}
