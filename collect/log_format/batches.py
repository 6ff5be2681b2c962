"""Batches: what sources hand to the recorder, as arrays over time (one row per sample)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


@dataclass
class EstimateBatch:
    """``N`` published estimates of one joint (the ``JointEstimate`` schema)."""

    log_time_ns: np.ndarray  # (N,) when each left the process (host clock)
    publish_time_ns: np.ndarray  # (N,) its stamp: the reading's sample time
    status: np.ndarray  # (N,) str, ESTIMATE_STATUSES
    q: np.ndarray  # (N, 3) rad, NaN when invalid
    quat: np.ndarray  # (N, 4)
    std_rad: np.ndarray  # (N,)
    sensors_used: np.ndarray  # (N,)
    sensor_flags: np.ndarray  # (N, S) uint32
    reading_time_ns: np.ndarray  # (N,) int64
    error_deg: np.ndarray  # (N,)
    seq: np.ndarray  # (N,)

    def __len__(self) -> int:
        return len(self.log_time_ns)
