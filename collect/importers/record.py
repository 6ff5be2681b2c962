"""The ``import`` metadata of an imported log: where it came from and how it was read.

:class:`ImportRecord` is the record's typed model (versioned, unknown keys refused), beside its
one writer (:func:`import_metadata`, the flat ``import`` metadata map the log holds, the whole
record as JSON under ``json``) and its one reader (:func:`read_import_record`). Records written
before the version field (version 1) read through :func:`migrate`, the one migration path.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, JsonValue, ValidationError

from joint_calib import versions
from joint_calib.errors import LogError, UserError, validation_line

IMPORT_RECORD_VERSION: Literal[3] = 3
"""3: the record states its ground truth's frame; 2: the record states its version; 1 (no
``version`` key): the same fields otherwise."""

FRAME_BEFORE_V3 = (
    "recorded before import records stated a frame: read as before, /joint/orientation as the "
    "joint's orientation and trackers as the trackers' poses; re-import the source to have its "
    "frame decided from the data"
)
"""What an older record's ground-truth frame means (it was never decided, only assumed)."""


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RowKinds(_Record):
    """How a text log's rows were read: every row a reading, or tracker rows of their own."""

    layout: str
    only_ground_truth: int | None = None  # rows that change only the ground truth
    both: int | None = None  # rows that change it and the magnetic values


class TimeWrap(_Record):
    """How a wrapping time counter's modulus was chosen."""

    modulus: int | None
    wraps: int
    unit: str | None
    why: str
    candidates_median_step: dict[str, float]  # modulus -> median step across its wraps


class TextDetails(_Record):
    """What a text import used and ignored."""

    rows: int
    magnetic_rows: int
    row_kinds: RowKinds
    columns: list[str]
    ignored_columns: list[str]
    time_column: str | None
    time_unit: str | None  # None: no time column, samples spaced at a rate
    time_wraps: int
    time_restarts: int
    time_wrap: TimeWrap | None
    header: str | None
    header_glued: str | None


class BagDetails(_Record):
    """Which topics a bag import used and ignored."""

    topics: dict[str, str]  # topic -> message type
    magnetic_topics: list[str]
    target_topic: str | None
    ground_truth_topic: str | None
    tracker_frames: list[str]
    ignored_topics: list[str]
    joint_ids_present: list[int]


class ImportRecord(_Record):
    """The ``import`` metadata's record (its JSON under the ``json`` key)."""

    version: Literal[3] = IMPORT_RECORD_VERSION
    source_name: str
    source_path: str
    source_kind: str  # SOURCE_* of :mod:`.imported`
    sha256: str
    files_sha256: dict[str, str]  # a directory (ROS 2 bag): each file's own hash; a file: {}
    header_style: str
    ground_truth: str
    mapping: dict[str, JsonValue]  # the mapping used, as Mapping.to_dict writes it
    mapping_toml: str
    mapping_file: str | None
    rig_file: str | None
    joint_id: int | None
    sensor_ids: list[int]
    notes: list[str]
    details: TextDetails | BagDetails
    clock_offset_known_ns: int | None = None
    clock_offset_reason: str | None = None
    # the ground truth's frame (TRUTH_FRAMES of .mapping: joint, tracker-world, tracker-relative),
    # None where the source has none, and how it was decided
    ground_truth_frame: Literal["joint", "tracker-world", "tracker-relative"] | None = None
    ground_truth_frame_why: str | None = None


_UNION_TAGS = ("TextDetails", "BagDetails")


def migrate(raw: dict[str, JsonValue]) -> dict[str, JsonValue]:
    """A record of any earlier version as the current version's fields (1 → 2: the version;
    2 → 3: the ground truth's frame, as earlier versions treated it, said so)."""

    def refuse(version: str, software_version: object) -> Exception:
        return ValueError(
            f"version {version:.20} is not one this joint-calib reads ({IMPORT_RECORD_VERSION})"
        )

    return versions.migrate(
        raw,
        current=str(IMPORT_RECORD_VERSION),
        steps={"1": lambda old: {**old, "version": 2}, "2": _frame_as_before},
        refuse=refuse,
        key="version",
        absent="1",
    )


def _frame_as_before(old: dict[str, JsonValue]) -> dict[str, JsonValue]:
    gt = str(old.get("ground_truth") or "")
    frame = (
        "joint" if "joint_orientation" in gt else "tracker-relative" if "trackers" in gt else None
    )
    return {
        "ground_truth_frame": frame,
        "ground_truth_frame_why": FRAME_BEFORE_V3 if frame is not None else None,
        **old,
        "version": 3,
    }


GROUND_TRUTH_FRAME_KEY = "ground_truth_frame"
"""The flat ``import`` metadata key of the ground truth's frame (``none`` where it has none)."""
CLOCK_OFFSET_KEY = "clock_offset_known_ns"
CLOCK_REASON_KEY = "clock_offset_reason"
"""The flat ``import`` metadata keys of a clock offset the importer knows (calibrate reads them
there, so a log from another writer that states only these is honoured too)."""


def import_metadata(record: ImportRecord) -> dict[str, str]:
    """The log's flat ``import`` metadata: a few fields on their own (calibrate reads the clock
    offset there) and the whole record as JSON."""
    meta = {
        "json": record.model_dump_json(exclude_unset=True),
        "source_name": record.source_name,
        "source_kind": record.source_kind,
        "sha256": record.sha256,
        "header_style": record.header_style,
        "ground_truth": record.ground_truth,
        GROUND_TRUTH_FRAME_KEY: record.ground_truth_frame or "none",
        "mapping_toml": record.mapping_toml,
        "mapping_json": json.dumps(record.mapping),
    }
    if record.clock_offset_known_ns is not None:
        meta[CLOCK_OFFSET_KEY] = json.dumps(record.clock_offset_known_ns)
        reason = record.clock_offset_reason
        meta[CLOCK_REASON_KEY] = reason if reason is not None else json.dumps(None)
    details = record.details
    if isinstance(details, TextDetails) and details.time_wrap is not None:
        meta["time_wrap"] = details.time_wrap.model_dump_json()
    return meta


class _Log(Protocol):
    @property
    def path(self) -> Path: ...

    @property
    def metadata(self) -> dict[str, dict[str, str]]: ...

    def meta_json(self, name: str, key: str = "json") -> object: ...


def stated_clock_offset(log: _Log) -> tuple[float, str] | None:
    """A clock offset the log itself states (``import`` metadata ``clock_offset_known_ns``, with
    ``clock_offset_reason``): an importer knows it is zero when ground truth and readings come
    from the same row of the source. ``None`` where the log states none."""
    meta = log.metadata.get("import") or {}
    raw = meta.get(CLOCK_OFFSET_KEY)
    if raw is None:
        return None
    try:
        value = log.meta_json("import", CLOCK_OFFSET_KEY)
    except (ValueError, UserError):
        value = raw
    try:
        # any JSON value: a non-number is the error below
        offset = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise LogError(
            f"import metadata {CLOCK_OFFSET_KEY} is {raw!r}; expected a number of ns",
            path=log.path,
        ) from None
    if not math.isfinite(offset):
        raise LogError(
            f"import metadata {CLOCK_OFFSET_KEY} is {raw!r}; expected a finite number of ns",
            path=log.path,
        )
    reason = str(meta.get(CLOCK_REASON_KEY) or "stated by the log's import metadata")
    return offset, reason


def read_import_record(log: _Log) -> ImportRecord | None:
    """The record of an imported log; ``None`` for a log that was not imported."""
    meta = log.metadata.get("import")
    if meta is None:
        return None
    try:
        raw = json.loads(meta["json"])
        if not isinstance(raw, dict):
            raise ValueError("not a JSON object")
        return ImportRecord.model_validate(migrate(raw))
    except KeyError:
        raise LogError(
            "import metadata has no json record; re-import the source", path=log.path
        ) from None
    except ValidationError as err:
        line = validation_line(err, unknown_key=lambda loc: "unknown key", skip=_UNION_TAGS)
        raise LogError(
            f"import metadata json: {line}; re-import the source", path=log.path
        ) from None
    except ValueError as exc:
        raise LogError(
            f"import metadata json: {exc}; re-import the source", path=log.path
        ) from None


def ground_truth_frame(log: _Log) -> tuple[str | None, str | None]:
    """``(frame, why)`` of an imported log's ground truth (``None, None`` for a log that was not
    imported, or whose source had no ground truth); an older record's as it was treated."""
    meta = log.metadata.get("import")
    if meta is None:
        return None, None
    if "json" not in meta:  # another writer's flat keys only: the frame if it states one
        flat = meta.get(GROUND_TRUTH_FRAME_KEY)
        return (
            (flat, "stated by the log's import metadata")
            if flat not in (None, "none")
            else (
                None,
                None,
            )
        )
    record = read_import_record(log)
    if record is None:
        return None, None
    return record.ground_truth_frame, record.ground_truth_frame_why
