"""The typed records of ``calibration.json`` (format version 3), owned by
:mod:`~joint_calib.calibrate.calibration` (its one writer and reader).

Every record refuses a key it does not know. Keys a file leaves out stay out when it is written
again (``exclude_unset``), so a file reads and writes back the same. The open sections (a log's
health, a fitted field model, the closed-form start of the mounting fit) are figures for people
and for later checks, typed as JSON values.
"""

from __future__ import annotations

import json
from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue, model_validator

from joint_calib.versions import migrate, step_to

FORMAT_NAME: Final = "joint-calib-calibration"
FORMAT_VERSION: Final = "3"
READS_VERSIONS = ("1", "2", "3")
MIGRATIONS = {
    "1": step_to(
        "2",
        "Version 1 → 2: v1 entries carry no field model, so a check of the calibration against "
        "another log uses its residuals and the joint's limits only; everything else is the same.",
    ),
    "2": step_to(
        "3",
        "Version 2 → 3: v2 entries state no ground-truth frame and no way their mounting was "
        "identified: their ground truth was a recorded session's trackers, mapped to the joint's "
        "frame by a mounting fitted to the targets; everything else is the same.",
    ),
}
"""Per older version, the step to the next one; applied in turn until :data:`FORMAT_VERSION`."""

Quat = list[float]
"""(x, y, z, w)"""


def plain(value: object) -> JsonValue:
    """``value`` as plain JSON: records as their JSON objects, numpy scalars and arrays as
    numbers and lists, NaN as null (as the files hold them)."""
    from joint_calib.files import dumps_json

    out: JsonValue = json.loads(dumps_json(_unrecord(value), indent=None))
    return out


def _unrecord(value: object) -> object:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json", exclude_unset=True)
    if isinstance(value, dict):
        return {k: _unrecord(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_unrecord(v) for v in value]
    return value


class Record(BaseModel):
    """A record of a calibrate-owned format: unknown keys refused, unset keys not written."""

    model_config = ConfigDict(extra="forbid")

    def to_json_dict(self) -> dict[str, JsonValue]:
        out: dict[str, JsonValue] = self.model_dump(mode="json", exclude_unset=True)
        return out


class LogRef(Record):
    """Which log an entry is of (matched by content hash)."""

    path: str
    sha256: str
    duration_s: float
    complete: bool = True
    recovered_fraction: float = 1.0


class ClockEntry(Record):
    """The tracker → magnetic clock offset of one log."""

    offset_ns: float
    uncertainty_ns: float | None = None
    method: str = ""
    known: bool = False
    coarse_offset_ns: float | None = None
    coarse_peak: float | None = None
    samples: int = 0
    iterations: list[float] = Field(default_factory=list)
    note: str | None = None
    offset_ms: float | None = None
    uncertainty_ms: float | None = None


class MountingPair(Record):
    """The two mounting rotations alone: X (base tracker → joint base), Y (moving link →
    moving tracker)."""

    mount_base_quat: Quat
    mount_moving_quat: Quat

    def pair(self) -> MountingPair:
        """The two rotations alone."""
        return MountingPair(
            mount_base_quat=self.mount_base_quat, mount_moving_quat=self.mount_moving_quat
        )


class Mounting(MountingPair):
    """A log's mounting: estimated (with its figures), reused (``source``) or not needed
    (``skipped``); ``given``: the mounting another calibration suggested."""

    mount_base_std_deg: list[float] | None = None
    mount_moving_std_deg: list[float] | None = None
    residual_rms_deg: list[float] | None = None
    residual_median_deg: float | None = None
    residual_p95_deg: float | None = None
    tracking_error_rms_deg: list[float] | None = None
    samples: int | None = None
    outlier_percent: float | None = None
    sensitivity: list[float] | None = None
    angle_span_rad: list[float] | None = None
    method: str | None = None
    closed_form: JsonValue = None
    skipped: str | None = None
    source: str | None = None
    given: MountingPair | None = None
    identified_by: Literal["targets", "field"] | None = None
    field_fit: JsonValue = None  # the field fit's figures (identified_by "field", or tried)

    @property
    def estimated(self) -> bool:
        """Fitted on this log (not skipped, not taken from another calibration)."""
        return self.mount_base_std_deg is not None


class RobotResponse(Record):
    """Delay and first-order lag from the commanded targets to the tracked joint."""

    delay_s: float
    delay_std_s: float | None = None
    tau_s: float
    tau_std_s: float | None = None
    effective_lag_s: float | None = None


class OwnFigures(Record):
    """What a calibration records about its own log, to check its mounting on other logs."""

    field_model: JsonValue = None
    outside_limits_percent: float | None = None
    raw_residual_median_deg: float | None = None


class Reference(OwnFigures):
    """What a calibration recorded about its own logs, to check its mounting on another log."""

    robot_response: RobotResponse | None = None


class Judged(Record):
    """One figure of a mounting check: on this log and on the calibration's own log."""

    this_log: float | None
    calibration_log: float | None


Verdict = Literal["ok", "warn", "refuse"]


class MountingCheck(Record):
    """A given mounting checked against a log it did not come from."""

    verdict: Verdict = "ok"
    reasons: list[str] = Field(default_factory=list)
    field_misfit: Judged | None = None
    outside_limits: Judged | None = None
    target_residual: Judged | None = None


class TruthCheck(Record):
    """For simulated logs: the estimates against the simulator's injected values."""

    note: str
    clock_offset_error_ms: float | None = None
    true_clock_offset_ns: float | None = None
    mount_base_error_deg: float | None = None
    mount_moving_error_deg: float | None = None
    delay_error_s: float | None = None
    tau_error_s: float | None = None


Frame = Literal["joint", "tracker-world", "tracker-relative"]
"""The frame a log's ground truth is in (as imported or recorded), and the one align writes."""


class CalibrationEntry(Record):
    """One log's calibration (``source_frame``: its ground truth's frame as it came;
    ``frame``: the frame align writes it in, the joint's unless the mounting could not be
    identified, and ``frame_note`` why)."""

    log: LogRef
    ground_truth_source: str
    source_frame: Frame | None = None
    frame: Frame | None = None
    frame_note: str | None = None
    clock: ClockEntry
    mounting: Mounting | None = None
    robot_response: RobotResponse | None = None
    checks: OwnFigures | None = None
    mounting_check: MountingCheck | None = None
    health: dict[str, JsonValue] = Field(default_factory=dict)
    timings_s: dict[str, float] = Field(default_factory=dict)
    warnings: list[str] = Field(default_factory=list)
    truth_check: TruthCheck | None = None


class Combined(Record):
    """The logs' mountings combined (precision-weighted), with their consistency."""

    logs: int = 0
    mounting_logs: int = 0
    mount_base_quat: Quat | None = None
    mount_base_std_deg: float | None = None
    mount_base_spread_deg: float | None = None
    mount_moving_quat: Quat | None = None
    mount_moving_std_deg: float | None = None
    mount_moving_spread_deg: float | None = None
    consistent: bool | None = None
    method: str | None = None
    warning: str | None = None

    def pair(self) -> MountingPair | None:
        if self.mount_base_quat is None or self.mount_moving_quat is None:
            return None
        return MountingPair(
            mount_base_quat=self.mount_base_quat, mount_moving_quat=self.mount_moving_quat
        )


class JointRef(Record):
    """Which joint, and its Euler convention (``id`` where the rig gives one)."""

    name: str
    euler: str = "xyz"
    id: int | None = None


class GivenCalibration(Record):
    """The calibration ``align --calibration`` was given."""

    created_utc: str | None = None
    software_version: str | None = None


class Calibration(Record):
    """A calibration file: every log's entry and their combined mounting."""

    format: Literal["joint-calib-calibration"] = FORMAT_NAME
    format_version: Literal["3"] = FORMAT_VERSION
    software_version: str | None = None
    created_utc: str | None = None
    command: str | None = None
    joint: JointRef | None = None
    conventions: dict[str, str] = Field(default_factory=dict)
    options: dict[str, float | None] = Field(default_factory=dict)
    logs: list[CalibrationEntry] = Field(default_factory=list)
    combined: Combined = Field(default_factory=Combined)
    warnings: list[str] = Field(default_factory=list)
    given_calibration: GivenCalibration | None = None
    migrated_from: str | None = None

    @model_validator(mode="before")
    @classmethod
    def _migrated(cls, raw: object) -> object:
        """An older version (a file's, or the one a dataset embeds) is read through the one
        migration path; :func:`~.calibration.read_calibration` has migrated a file already."""
        if not isinstance(raw, dict):
            return raw

        def refuse(version: str, by: object) -> Exception:
            return ValueError(
                f"calibration format version {version or '(none)'}; this joint-calib reads "
                f"versions {', '.join(READS_VERSIONS)}"
            )

        return migrate(raw, current=FORMAT_VERSION, steps=MIGRATIONS, refuse=refuse)
