"""The typed record of a dataset's ``meta/info.json`` (format version 3), owned by
:mod:`~joint_calib.calibrate.dataset` (its one writer and reader).

Unknown keys are refused; keys a file leaves out stay out when it is written again. The rig is
kept as the rig file's own JSON (its model, :class:`joint_calib.rig.Rig`, reads it where it is
needed: :attr:`~.dataset.Dataset.rig`), and what cleaning learned per source log as the
cleaning's summary.
"""

from __future__ import annotations

from typing import Final, Literal

from pydantic import Field, JsonValue

from joint_calib.versions import step_to

from .calibration_model import Calibration, JointRef, Record

FORMAT_NAME: Final = "joint-calib-dataset"
FORMAT_VERSION: Final = "3"
READS_VERSIONS = ("1", "2", "3")
MIGRATIONS = {
    "1": step_to(
        "2",
        "Version 1 → 2: v1 had no file manifest (nothing to check) and no cleaning figures "
        "(Dataset.sensor_figures falls back to the rig); the columns are the same.",
    ),
    "2": step_to(
        "3",
        "Version 2 → 3: v2 states no frame of its ground truth, which was then always the "
        "joint's; the columns are the same.",
    ),
}
"""Per older version, the step to the next one; applied in turn until :data:`FORMAT_VERSION`."""


class Column(Record):
    """One column: name, dtype, unit (and, for the extra columns, what it means)."""

    name: str
    dtype: str
    unit: str = ""
    meaning: str | None = None


class RowCounts(Record):
    total: int
    train: int = 0
    val: int = 0
    test: int = 0
    guard: int = 0
    gt_valid: int = 0
    episodes: int = 0


class ManifestEntry(Record):
    """A file of the dataset: its rows (data files), size and content hash."""

    rows: int | None = None
    bytes: int | None = None
    sha256: str | None = None


class SourceLog(Record):
    """A log the rows came from."""

    path: str
    sha256: str
    duration_s: float
    complete: bool = True
    rows: int = 0
    episodes: int = 0
    log_index: int = 0
    split: str | None = None
    cleaning: dict[str, JsonValue] | None = None
    gt_valid_percent: float = 0.0
    flagged_percent: float = 0.0


class SplitInfo(Record):
    """How the rows were split."""

    kind: str
    fractions: dict[str, float] = Field(default_factory=dict)
    guard_s: float | None = None
    block_s: float | None = None
    episode_gap_s: float | None = None
    rule: str | None = None
    per_log: list[str] = Field(default_factory=list)


class GroundTruthInfo(Record):
    """Where the ground truth of the rows comes from, in words."""

    source: list[str] = Field(default_factory=list)
    interpolation: str | None = None
    tracker_settle_s: float | None = None
    time_ns: str | None = None
    targets: str | None = None
    frame: Literal["joint", "tracker-world", "tracker-relative"] | None = None
    """The frame the rows' ground truth is in: the joint's (socket → ball), or a tracker's pose
    where the mounting rotations could not be identified (then a model trained on it predicts
    the tracker's orientation, not joint angles). None: a dataset written before frames were
    stated (its ground truth was taken as the joint's)."""
    frame_note: str | None = None


def dataset_frame(info: DatasetInfo) -> str:
    """The frame of a dataset's ground truth: ``joint`` unless it states a tracker's."""
    gt = info.ground_truth
    return gt.frame if gt is not None and gt.frame is not None else "joint"


class DatasetInfo(Record):
    """``meta/info.json``: what the dataset is, where its rows came from, how they were split."""

    format: Literal["joint-calib-dataset"] = FORMAT_NAME
    format_version: Literal["3"] = FORMAT_VERSION
    software_version: str | None = None
    command: str | None = None
    joint: JointRef | None = None
    rig: dict[str, JsonValue] | None = None
    source: str | None = None
    """Where rows that come from no log came from (a synthetic or test dataset)."""
    sensor_count: int = 0
    features: list[Column] = Field(default_factory=list)
    extra_columns: list[Column] = Field(default_factory=list)
    row_counts: RowCounts | None = None
    source_logs: list[SourceLog] = Field(default_factory=list)
    calibration: Calibration | None = None
    split: SplitInfo | None = None
    ground_truth: GroundTruthInfo | None = None
    warnings: list[str] = Field(default_factory=list)
    files: dict[str, ManifestEntry] | None = None
    migrated_from: str | None = None

    @property
    def euler(self) -> str:
        """The joint's Euler convention (the joint's, else the rig's, else ``xyz``)."""
        if self.joint is not None and "euler" in self.joint.model_fields_set:
            return self.joint.euler
        joint = (self.rig or {}).get("joint")
        if isinstance(joint, dict):
            return str(joint.get("euler", "xyz"))
        return "xyz"
