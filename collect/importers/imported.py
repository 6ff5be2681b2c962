"""What the importers share: the data a reader hands back, and the helpers they all use.

:class:`ImportedData` is what :mod:`.text` and :mod:`.rosbag` return (arrays over time, ready to
be written as a log by :func:`joint_calib.collect.importers.write_imported`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    JointOrientationBatch,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
)
from joint_calib.rig import Rig
from joint_calib.rotations import canonical_quat, euler_to_quat, quat_to_euler
from joint_calib.sensors import VARIANTS, error_value_mask

from .mapping import Mapping, TruthFrame
from .record import BagDetails, TextDetails

Say = Callable[[str], None]

# Joint names by the id the robot uses in its messages (ids 0..4 in Roboy's MagneticSensor).
ROBOT_JOINTS = ("shoulder_left", "shoulder_right", "head", "hand_left", "hand_right")

SOURCE_ROS1 = "ros1-bag"
SOURCE_ROS2 = "ros2-bag"
SOURCE_TEXT = "text"


@dataclass
class ImportedData:
    """What a reader found, as arrays over time, ready to be written as a log."""

    source_kind: str  # SOURCE_*
    header_style: str  # how the source was laid out (detected or "mapping")
    mapping: Mapping  # the mapping actually used (detected parts filled in)
    sensor_ids: list[int]
    magnetic: MagneticBatch
    joint_id: int | None = None  # joint id the magnetic readings were filtered by
    targets: TargetBatch | None = None
    trackers: TrackerBatch | None = None
    tracker_names: tuple[str, str] = ("base", "moving")
    joint_orientation: JointOrientationBatch | None = None
    events: list[tuple[int, str, str]] = field(default_factory=list)  # (t_ns, level, text)
    notes: list[str] = field(default_factory=list)  # said to the user, stored in metadata
    details: TextDetails | BagDetails | None = None  # topics/columns used and ignored
    # Known offset between the ground truth's and the magnetic readings' clocks (ns), and why;
    # None: unknown, calibrate estimates it.
    clock_offset_known_ns: int | None = None
    clock_offset_reason: str | None = None
    # The ground truth's frame (TRUTH_FRAMES of .mapping) and how it was decided; None: no truth.
    truth_frame: TruthFrame | None = None
    truth_frame_why: str | None = None

    @property
    def ground_truth(self) -> str:
        parts = [
            name
            for name, b in (
                ("joint_orientation", self.joint_orientation),
                ("trackers", self.trackers),
            )
            if b is not None and len(b)
        ]
        return "+".join(parts) or "none"


# ---- helpers the readers share (vectorised over time) ------------------------------------------


def error_values_found(field_mT: np.ndarray, rig: Rig) -> dict[str, np.ndarray]:
    """Where readings are an error value: the rig's sensor's (its step and readout mode), and
    every known part's in each readout mode (a log without its rig may be any of them)."""
    found = {
        f"{rig.magnetic.sensor} {rig.magnetic.readout_mode}": error_value_mask(
            field_mT, rig.magnetic.lsb_mT, rig.magnetic.readout_mode
        )
    }
    for part in VARIANTS.values():
        for mode in part.lsb_mT:
            key = f"{part.name} {mode}"
            if key not in found:
                found[key] = error_value_mask(field_mT, part.step_mT(mode), mode)  # type: ignore[arg-type]
    return found


def magnetic_status(field_mT: np.ndarray, rig: Rig) -> np.ndarray:
    """SENSOR_* bits per reading and sensor from the values alone: missing, an error value (the
    rig's sensor's, or any known part's), saturated (at or beyond the rig's range)."""
    field_mT = np.asarray(field_mT, dtype=np.float64)
    range_mT = rig.magnetic.range_mT
    status = np.zeros(field_mT.shape[:2], dtype=np.uint32)
    missing = ~np.isfinite(field_mT).all(axis=-1)
    error = np.logical_or.reduce(list(error_values_found(field_mT, rig).values()))
    with np.errstate(invalid="ignore"):
        saturated = (np.abs(field_mT) >= range_mT).any(axis=-1) & ~error
    status[missing] |= SENSOR_MISSING
    status[error] |= SENSOR_ERROR_VALUE
    status[saturated & ~missing] |= SENSOR_SATURATED
    return status


def joint_orientation_from_quat(
    log_ns: np.ndarray, pub_ns: np.ndarray, quat: np.ndarray, euler: str
) -> JointOrientationBatch:
    """Ground truth given as quaternions (x, y, z, w): normalised; q via the
    rig's Euler sequence."""
    quat = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    with np.errstate(over="ignore", invalid="ignore"):  # wild values: not a rotation, invalid
        norm = np.linalg.norm(quat, axis=1)
        valid = np.isfinite(quat).all(axis=1) & (norm > 0.5) & (norm < 1.5)
        unit = np.where(
            valid[:, None],
            quat / np.where(valid & (norm > 0), norm, 1.0)[:, None],
            np.array([0.0, 0.0, 0.0, 1.0]),
        )
    unit = canonical_quat(unit)
    q = quat_to_euler(unit, euler)
    q[~valid] = np.nan
    unit[~valid] = np.nan
    return JointOrientationBatch(
        np.asarray(log_ns, np.int64), np.asarray(pub_ns, np.int64), q, unit, valid
    )


def joint_orientation_from_euler(
    log_ns: np.ndarray, pub_ns: np.ndarray, angles: np.ndarray, source_seq: str, rig_seq: str
) -> JointOrientationBatch:
    """Ground truth given as Euler angles (rad) in ``source_seq``; stored in
    the rig's convention."""
    angles = np.asarray(angles, dtype=np.float64).reshape(-1, 3)
    valid = np.asarray(np.isfinite(angles).all(axis=1))
    safe = np.where(valid[:, None], angles, 0.0)
    quat = euler_to_quat(safe, source_seq)
    q = safe.copy() if source_seq == rig_seq else quat_to_euler(quat, rig_seq)
    q[~valid] = np.nan
    quat[~valid] = np.nan
    return JointOrientationBatch(
        np.asarray(log_ns, np.int64), np.asarray(pub_ns, np.int64), q, quat, valid
    )
