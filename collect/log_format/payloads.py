"""The protobuf payloads of a block of samples, built with numpy, one function per channel.

Each returns exactly the bytes ``SerializeToString()`` gives for the same message built field by
field (proto3: fields in number order, packed repeated scalars, singular defaults left out); the
tests check that on generated batches.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .encode import (
    Masked,
    const,
    const_field,
    empty,
    hstack,
    length_delimited,
    packed_fixed,
    packed_varint,
    scalar_fixed,
    scalar_varint,
)
from .wire import LEN, tag, varint_bytes

_NS = 1_000_000_000


def _rows(arr: np.ndarray, n: int, width: int, dtype: str) -> np.ndarray:
    return np.asarray(arr, dtype=dtype).reshape(n, width)


def timestamp(number: int, t_ns: np.ndarray) -> Masked:
    """A google.protobuf.Timestamp field (always present: the writer sets it)."""
    t = np.asarray(t_ns, dtype=np.int64)
    sec, nanos = np.floor_divide(t, _NS), np.mod(t, _NS)
    body = hstack([scalar_varint(1, sec, "int64"), scalar_varint(2, nanos, "int32")])
    return length_delimited(number, body)


def magnetic(
    joint_id: int,
    sensor_ids: Sequence[int],
    field_mT: np.ndarray,
    status: np.ndarray,
    temperature_c: np.ndarray,
    frame_counter: np.ndarray,
) -> Masked:
    """jointcalib.MagneticReading."""
    n, s = np.asarray(status).shape
    f = np.asarray(field_mT, dtype=np.float32).reshape(n, s, 3)
    ids = np.broadcast_to(np.asarray(list(sensor_ids), dtype=np.uint32), (n, s))
    return hstack(
        [
            scalar_varint(1, np.full(n, joint_id, dtype=np.uint32), "uint32"),
            packed_varint(2, ids, "uint32"),
            packed_fixed(3, f[:, :, 0], "<f4"),
            packed_fixed(4, f[:, :, 1], "<f4"),
            packed_fixed(5, f[:, :, 2], "<f4"),
            packed_varint(6, _rows(status, n, s, "uint32"), "uint32"),
            packed_fixed(7, _rows(temperature_c, n, s, "float32"), "<f4"),
            packed_varint(8, _rows(frame_counter, n, s, "uint32"), "uint32"),
        ]
    )


def joint_states(t_ns: np.ndarray, names: Sequence[str], q: np.ndarray) -> Masked:
    """foxglove.JointStates: a timestamp and one JointState (name, position) per joint."""
    n, k = np.asarray(q).shape
    per_joint = []
    for j, name in enumerate(names):
        # position is `optional` (explicit presence): written even when 0.0
        parts = [scalar_fixed(2, np.asarray(q, dtype=np.float64)[:, j], "<f8", always=True)]
        if name:
            parts.insert(0, const_field(n, 1, name.encode()))
        per_joint.append(length_delimited(2, hstack(parts)))
    joints = hstack(per_joint) if per_joint else empty(n)
    return hstack([timestamp(1, t_ns), joints])


def poses(frame: str, t_ns: np.ndarray, position: np.ndarray, quat: np.ndarray) -> Masked:
    """foxglove.PoseInFrame."""
    p = np.asarray(position, dtype=np.float64)
    o = np.asarray(quat, dtype=np.float64)
    n = p.shape[0]
    pos = hstack([scalar_fixed(k + 1, p[:, k], "<f8") for k in range(3)])
    ori = hstack([scalar_fixed(k + 1, o[:, k], "<f8") for k in range(4)])
    pose = hstack([length_delimited(1, pos), length_delimited(2, ori)])
    parts = [timestamp(1, t_ns)]
    if frame:
        parts.append(const_field(n, 2, frame.encode()))
    parts.append(length_delimited(3, pose))
    return hstack(parts)


def _repeated_strings(number: int, values: Sequence[str]) -> bytes:
    return b"".join(tag(number, LEN) + varint_bytes(len(v.encode())) + v.encode() for v in values)


def tracker_state(
    roles: Sequence[str],
    serials: Sequence[str],
    pose_valid: np.ndarray,
    connected: np.ndarray,
    tracking_result: np.ndarray,
    relative_valid: np.ndarray,
) -> Masked:
    """jointcalib.TrackerState."""
    pv = np.asarray(pose_valid, dtype=bool)
    n, k = pv.shape
    strings = _repeated_strings(1, roles) + _repeated_strings(2, serials)
    return hstack(
        [
            const(n, strings),
            packed_varint(3, pv, "bool"),
            packed_varint(4, np.asarray(connected, dtype=bool).reshape(n, k), "bool"),
            packed_varint(5, np.asarray(tracking_result).astype(np.int32).reshape(n, k), "int32"),
            scalar_varint(6, np.asarray(relative_valid, dtype=bool), "bool"),
        ]
    )


def joint_orientation(q: np.ndarray, quat: np.ndarray, valid: np.ndarray) -> Masked:
    """jointcalib.JointOrientation."""
    q = np.asarray(q, dtype=np.float64)
    return hstack(
        [
            packed_fixed(1, q, "<f8"),
            packed_fixed(2, np.asarray(quat, dtype=np.float64).reshape(len(q), -1), "<f8"),
            scalar_varint(3, np.asarray(valid, dtype=bool), "bool"),
        ]
    )


def sim_truth(
    true_time_ns: np.ndarray,
    q: np.ndarray,
    quat: np.ndarray,
    injected: np.ndarray,
    field_true_mT: np.ndarray,
    temperature_c: np.ndarray,
) -> Masked:
    """jointcalib.SimTruth."""
    n = len(true_time_ns)
    inj = np.asarray(injected).reshape(n, -1)
    return hstack(
        [
            scalar_varint(1, np.asarray(true_time_ns, dtype=np.int64), "int64"),
            packed_fixed(2, np.asarray(q, dtype=np.float64).reshape(n, -1), "<f8"),
            packed_fixed(3, np.asarray(quat, dtype=np.float64).reshape(n, -1), "<f8"),
            packed_varint(4, inj.astype(np.uint32), "uint32"),
            packed_fixed(5, np.asarray(field_true_mT, dtype=np.float32).reshape(n, -1), "<f4"),
            packed_fixed(6, np.asarray(temperature_c, dtype=np.float32).reshape(n, -1), "<f4"),
        ]
    )


def sim_tracker_truth(
    true_time_ns: np.ndarray, q: np.ndarray, relative_quat: np.ndarray, injected: np.ndarray
) -> Masked:
    """jointcalib.SimTrackerTruth."""
    n = len(true_time_ns)
    return hstack(
        [
            scalar_varint(1, np.asarray(true_time_ns, dtype=np.int64), "int64"),
            packed_fixed(2, np.asarray(q, dtype=np.float64).reshape(n, -1), "<f8"),
            packed_fixed(3, np.asarray(relative_quat, dtype=np.float64).reshape(n, -1), "<f8"),
            packed_varint(4, np.asarray(injected).reshape(n, -1).astype(np.uint32), "uint32"),
        ]
    )
