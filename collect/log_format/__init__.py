"""The recording format: one self-describing MCAP log per collection session.

This package owns the writer, the reader and the names of the log format, so the format changes
in one place: :mod:`.schema` (channels, status bits, the protobuf messages, what counts as ours),
:mod:`.batches` (what sources hand to the recorder), :mod:`.writer` (:class:`LogWriter`),
:mod:`.reader` (:func:`read_log`), with :mod:`.scanner` (the file's records, checked),
:mod:`.decode`/:mod:`.payloads`/:mod:`.wire` (protobuf, vectorised) and :mod:`.container`
(the MCAP chunks and summary).
"""

from .batches import (
    JointOrientationBatch,
    MagneticBatch,
    SimTrackerTruthBatch,
    SimTruthBatch,
    TargetBatch,
    TrackerBatch,
)
from .reader import Log, Recovery, Stream, read_log
from .schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    FRAME_BASE_TRACKER,
    FRAME_WORLD,
    INJECT_DROPPED,
    INJECT_ERROR_VALUE,
    INJECT_FROZEN,
    INJECT_NAMES,
    INJECT_SPIKE,
    JOINT_AXES,
    PROFILE,
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_OK,
    SENSOR_PARITY,
    SENSOR_RESET,
    SENSOR_SATURATED,
    SENSOR_STATUS_NAMES,
    TOPIC_EVENTS,
    TOPIC_JOINT_ORIENTATION,
    TOPIC_MAGNETIC,
    TOPIC_SCHEMAS,
    TOPIC_SIM_TRACKER_TRUTH,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TRACKER_INJECT_DROPOUT,
    TRACKER_INJECT_JUMP,
    TRACKER_ROLES,
    TRACKING_CALIBRATING_IN_PROGRESS,
    TRACKING_CALIBRATING_OUT_OF_RANGE,
    TRACKING_FALLBACK_ROTATION_ONLY,
    TRACKING_RUNNING_OK,
    TRACKING_RUNNING_OUT_OF_RANGE,
    TRACKING_UNINITIALIZED,
    JointOrientation,
    MagneticReading,
    SimTrackerTruth,
    SimTruth,
    TrackerState,
)
from .writer import LogWriter

__all__ = [name for name in dir() if not name.startswith("_")]
