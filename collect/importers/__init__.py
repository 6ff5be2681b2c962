"""Bring existing data in: ROS bags and text/CSV logs become normal joint-calib logs.

:func:`import_source` reads a ROS 1 ``.bag``, a ROS 2 bag (directory with ``metadata.yaml``,
sqlite3 or MCAP storage) or a whitespace/CSV text log and writes one MCAP log through
:class:`joint_calib.collect.log_format.LogWriter`, so every later stage works on it unchanged. The
log says where it came from in its ``import`` metadata (file name, sha256, the mapping used, the
detected header style). Readers live in :mod:`.rosbag` and :mod:`.text`; both hand back an
:class:`ImportedData` (arrays over time) that :func:`write_imported` turns into the log.

Every import states its ground truth's frame (``ground_truth_frame`` of the import record:
``joint``, ``tracker-world`` or ``tracker-relative``), decided by the reader from the data and
the mapping (``[truth] frame``) and said in one note. Ground truth in the joint's frame (a
joint-state topic, joint angles) goes to ``/joint/orientation``, which calibrate/align use
directly; a tracker's pose, the mounting rotations still in it, goes to ``/tracker/base`` and
``/tracker/moving`` as if recorded (a world frame as a base at the origin), for calibrate to find
the joint's frame.
"""

from __future__ import annotations

import json
import platform
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from joint_calib import __version__, provenance
from joint_calib.collect.log_format import (
    JointOrientationBatch,
    LogWriter,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
)
from joint_calib.errors import LogError, RigError
from joint_calib.files import output_path
from joint_calib.rig import (
    MAX_MAGNETIC_RATE_HZ,
    MAX_TRACKER_RATE_HZ,
    MIN_RATE_HZ,
    Rig,
    load_rig,
    rig_from_dict,
    rig_text,
)

from .imported import (
    ROBOT_JOINTS,
    SOURCE_ROS1,
    SOURCE_ROS2,
    SOURCE_TEXT,
    ImportedData,
    Say,
    error_values_found,
    joint_orientation_from_euler,
    joint_orientation_from_quat,
    magnetic_status,
)
from .mapping import Mapping, MappingError, load_mapping
from .record import IMPORT_RECORD_VERSION, ImportRecord, import_metadata, read_import_record

__all__ = [
    "ROBOT_JOINTS",
    "SOURCE_ROS1",
    "SOURCE_ROS2",
    "SOURCE_TEXT",
    "ImportRecord",
    "ImportResult",
    "ImportedData",
    "MappingError",
    "detect_source_kind",
    "error_values_found",
    "import_source",
    "joint_orientation_from_euler",
    "joint_orientation_from_quat",
    "magnetic_status",
    "read_import_record",
    "write_imported",
]


@dataclass
class ImportResult:
    path: Path
    source: Path
    source_kind: str
    header_style: str
    sha256: str
    message_counts: dict[str, int]
    notes: list[str]
    rig: Rig
    mapping_toml: str
    duration_s: float


# ---- what kind of source is this ----------------------------------------------------------------

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_SQLITE_MAGIC = b"SQLite format 3\x00"


def detect_source_kind(path: Path) -> tuple[str, Path]:
    """``(SOURCE_*, path to open)``; a ROS 2 storage file inside its bag directory
    opens the directory."""
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return SOURCE_ROS2, path
        raise LogError(
            "a directory without metadata.yaml is not a ROS 2 bag; pass a .bag file, "
            "a ROS 2 bag directory or a text log",
            path=path,
        )
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError as exc:
        raise LogError(f"cannot read ({exc.strerror})", path=path) from None
    if not head:
        raise LogError("file is empty; expected a ROS bag or a text log", path=path)
    if head.startswith(b"#ROSBAG V2.0"):
        return SOURCE_ROS1, path
    if head.startswith(b"#ROSBAG"):
        version = head[8:12].decode("ascii", "replace")
        raise LogError(
            f"ROS 1 bag format V{version} is not supported (only V2.0); "
            "re-save it with rosbag reindex/fix",
            path=path,
        )
    if head.startswith(_MCAP_MAGIC) or head.startswith(_SQLITE_MAGIC):
        if head.startswith(_MCAP_MAGIC) and _is_joint_calib_log(path):
            raise LogError(
                "already a joint-calib log; no import needed (use it directly)", path=path
            )
        parent = path.parent
        return SOURCE_ROS2, parent if (parent / "metadata.yaml").exists() else path
    if _looks_like_text(head):
        return SOURCE_TEXT, path
    raise LogError(
        "neither a ROS bag (.bag, or a ROS 2 bag directory with metadata.yaml) nor a text log "
        "(header line + numeric columns)",
        path=path,
    )


def _is_joint_calib_log(path: Path) -> bool:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            return make_reader(fh).get_header().profile == "joint-calib"
    except Exception:  # noqa: BLE001 - a damaged file is not ours either; the bag reader reports it
        return False


def _looks_like_text(head: bytes) -> bool:
    if b"\x00" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:  # a multi-byte character cut at the end is fine
            return False
    lines = [ln for ln in head.splitlines()[:20] if ln.strip()]
    return any(len(ln.replace(b",", b" ").replace(b";", b" ").split()) >= 2 for ln in lines)


# ---- the rig of an imported log --------------------------------------------------------------


def imported_rig(base: Rig, rig_given: bool, data: ImportedData) -> tuple[Rig, list[str]]:
    """The rig stored in the log: the user's (checked against the data) or the default, adapted."""
    notes: list[str] = []
    n = len(data.sensor_ids)
    if rig_given:
        if base.magnetic.sensor_count != n:
            raise RigError(
                f"magnetic.sensor_ids lists {base.magnetic.sensor_count} sensors but the source "
                f"has {n} (ids {data.sensor_ids}); pass a rig with {n} sensor ids or omit --rig",
                path="--rig",
            )
        if data.joint_id is not None and data.joint_id != base.joint.id:
            raise RigError(
                f"joint.id is {base.joint.id} but the data is joint {data.joint_id}; pass "
                f"--joint-id {base.joint.id} or fix the rig",
                path="--rig",
            )
        return base, notes
    d = base.to_dict()
    d.pop("sim", None)  # the digital twin does not describe the imported hardware
    d["magnetic"]["source"] = "import"
    d["magnetic"]["sensor_ids"] = list(data.sensor_ids)
    d["trackers"]["source"] = "import"
    d["robot"]["sink"] = "none"
    _inferred_rate(d, "magnetic", data.magnetic.publish_time_ns, MAX_MAGNETIC_RATE_HZ, notes)
    if data.trackers is not None:
        _inferred_rate(d, "trackers", data.trackers.publish_time_ns, MAX_TRACKER_RATE_HZ, notes)
    jid = data.joint_id if data.joint_id is not None else base.joint.id
    if jid != base.joint.id and jid < len(ROBOT_JOINTS):
        d["joint"]["name"] = ROBOT_JOINTS[jid]
        d["robot"]["joint_names"] = [f"{ROBOT_JOINTS[jid]}_axis{k}" for k in range(3)]
    d["joint"]["id"] = jid
    if base.magnetic.sensor_count != n:
        notes.append(
            f"the default rig has {base.magnetic.sensor_count} sensors; the imported rig lists the "
            f"source's {n} (ids {data.sensor_ids})"
        )
    try:
        return rig_from_dict(d, source="default rig (adapted for import)"), notes
    except RigError as exc:
        # every value inferred above is checked, so this is a value the source set oddly: say
        # which, and that a rig of the user's own sets it
        raise LogError(
            f"the rig inferred from the source is not valid ({exc}); pass --rig with that key "
            "set for this hardware"
        ) from None


def _inferred_rate(
    d: dict[str, Any], section: str, t_ns: np.ndarray, limit: float, notes: list[str]
) -> None:
    """``d[section]["rate_hz"]`` from the stream's median spacing, when the rig takes it: a rate
    outside what the rig allows (a still log read with few readings, a time column misread)
    keeps the default and is said, naming the key that sets it."""
    rate = _rate_hz(t_ns)
    if not rate:
        return
    if MIN_RATE_HZ <= rate <= limit:
        d[section]["rate_hz"] = rate
        return
    notes.append(
        f"the {section} stream's median spacing gives {rate:g} Hz, outside the "
        f"{MIN_RATE_HZ:g}-{limit:g} Hz a rig's {section}.rate_hz allows; the imported rig keeps "
        f"{d[section]['rate_hz']:g} Hz (pass --rig with {section}.rate_hz to set it)"
    )


def _rate_hz(t_ns: np.ndarray) -> float | None:
    if len(t_ns) < 2:
        return None
    dt: np.ndarray = np.diff(np.asarray(t_ns, np.int64))
    dt = dt[dt > 0]
    return round(1e9 / float(np.median(dt)), 3) if len(dt) else None


# ---- writing -------------------------------------------------------------------------------------

_BLOCK = 20000  # rows per writer call (the writer flushes between calls)


def _blocks(n: int) -> Iterator[slice]:
    for i in range(0, n, _BLOCK):
        yield slice(i, min(n, i + _BLOCK))


def write_imported(
    out: Path,
    data: ImportedData,
    rig: Rig,
    record: ImportRecord,
    *,
    rig_toml: str,
    force: bool = False,
    command_line: str | None = None,
) -> dict[str, int]:
    """Write ``data`` as a joint-calib log with format, rig, session, devices
    and import metadata."""
    mag = data.magnetic
    start_ns = int(mag.log_time_ns.min()) if len(mag) else 0
    writer = LogWriter(
        out,
        joint_name=rig.joint.name,
        joint_id=rig.joint.id,
        sensor_ids=data.sensor_ids,
        joint_names=rig.robot.joint_names,
        tracker_serials=data.tracker_names,
        overwrite=force,
        in_place=False,  # an import can be re-run: -o holds the old log or the whole new one
    )
    ok = False
    try:
        _write_metadata(writer, data, rig, record, start_ns, command_line)
        writer.add_attachment("rig.toml", rig_toml.encode("utf-8"))
        writer.add_attachment("mapping.toml", record.mapping_toml.encode("utf-8"))
        writer.write_event(
            start_ns,
            f"imported from {record.source_name} ({record.source_kind}, {record.header_style})",
        )
        for t_ns, level, text in data.events:
            writer.write_event(int(t_ns), text, level=level)
        _write_streams(writer, data)
        writer.close()
        ok = True
        return dict(writer.message_counts)
    finally:
        if not ok:
            writer.abort()  # never leave half a log behind; an old log at -o stays


def _write_metadata(
    writer: LogWriter,
    data: ImportedData,
    rig: Rig,
    record: ImportRecord,
    start_ns: int,
    command_line: str | None,
) -> None:
    writer.add_metadata(
        "rig",
        {"json": json.dumps(rig.to_dict()), "joint": rig.joint.name, "euler": rig.joint.euler},
    )
    writer.add_metadata(
        "session",
        {
            "software_version": __version__,
            "start_time_utc": datetime.fromtimestamp(start_ns / 1e9, UTC).isoformat(),
            "start_time_ns": str(start_ns),
            "command_line": command_line or provenance.command_line(),
            "host": provenance.host(),
            "user": provenance.user(),
            "python": platform.python_version(),
            "joint": rig.joint.name,
            "source": "import",
            "imported_from": record.source_name,
            "imported_at_utc": datetime.now(UTC).isoformat(),
        },
    )
    trackers = (
        {"kind": "import", "base": data.tracker_names[0], "moving": data.tracker_names[1]}
        if data.trackers is not None
        else {"kind": "none"}
    )
    writer.add_metadata(
        "devices",
        {
            "magnetic": json.dumps(
                {"kind": "import", "from": record.source_kind, "joint_id": data.joint_id}
            ),
            "trackers": json.dumps(trackers),
            "robot": json.dumps({"kind": "none"}),
            "sensor_ids": json.dumps(list(data.sensor_ids)),
            "base_tracker_serial": data.tracker_names[0],
            "moving_tracker_serial": data.tracker_names[1],
        },
    )
    writer.add_metadata("import", import_metadata(record))


def _write_streams(writer: LogWriter, data: ImportedData) -> None:
    mag = data.magnetic
    for sl in _blocks(len(mag)):
        writer.write_magnetic(
            MagneticBatch(
                mag.log_time_ns[sl],
                mag.publish_time_ns[sl],
                mag.field_mT[sl],
                mag.status[sl],
                None if mag.temperature_c is None else mag.temperature_c[sl],
                None if mag.frame_counter is None else mag.frame_counter[sl],
            )
        )
    if data.targets is not None:
        b = data.targets
        for sl in _blocks(len(b)):
            writer.write_targets(TargetBatch(b.log_time_ns[sl], b.publish_time_ns[sl], b.q[sl]))
    if data.trackers is not None:
        t = data.trackers
        for sl in _blocks(len(t)):
            writer.write_trackers(
                TrackerBatch(
                    t.log_time_ns[sl],
                    t.publish_time_ns[sl],
                    t.position_m[sl],
                    t.quat[sl],
                    t.pose_valid[sl],
                    t.connected[sl],
                    t.tracking_result[sl],
                )
            )
    if data.joint_orientation is not None:
        j = data.joint_orientation
        for sl in _blocks(len(j)):
            writer.write_joint_orientation(
                JointOrientationBatch(
                    j.log_time_ns[sl], j.publish_time_ns[sl], j.q[sl], j.quat[sl], j.valid[sl]
                )
            )


# ---- the whole import ----------------------------------------------------------------------------


def import_source(
    source: str | Path,
    out: str | Path,
    *,
    rig_path: str | Path | None = None,
    map_path: str | Path | None = None,
    joint_id: int | None = None,
    force: bool = False,
    say: Say | None = None,
    command_line: str | None = None,
) -> ImportResult:
    """Import a ROS bag or a text log into the joint-calib log ``out``.

    ``say`` receives one line per decision the importer made (what it detected, what it skipped);
    every user mistake raises a one-line :class:`~joint_calib.errors.UserError`.
    """
    source, out = Path(source), Path(out)
    tell: Say = say or (lambda _line: None)
    _check_paths(source, out, force)
    mapping = load_mapping(map_path)
    base_rig = load_rig(rig_path)
    data = _read_source(source, mapping, base_rig, rig_path, map_path, joint_id, tell)
    rig, rig_notes = imported_rig(base_rig, rig_path is not None, data)
    for note in rig_notes:
        tell(note)
    data.notes.extend(rig_notes)
    if data.truth_frame is None and (data.joint_orientation is not None or data.trackers):
        # a reader that did not decide: what it stored says it (a joint topic, or trackers)
        data.truth_frame = "joint" if data.joint_orientation is not None else "tracker-relative"
        data.truth_frame_why = "from what the source holds"
        line = f"ground truth frame: {data.truth_frame} ({data.truth_frame_why})"
        tell(line)
        data.notes.append(line)

    import tomli_w

    rig_toml = rig_text(rig_path) if rig_path is not None else tomli_w.dumps(rig.to_dict())
    record = _import_record(source, data, map_path, rig_path)
    counts = write_imported(
        out, data, rig, record, rig_toml=rig_toml, force=force, command_line=command_line
    )
    t = data.magnetic.log_time_ns
    return ImportResult(
        path=out,
        source=source,
        source_kind=data.source_kind,
        header_style=data.header_style,
        sha256=record.sha256,
        message_counts=counts,
        notes=data.notes,
        rig=rig,
        mapping_toml=record.mapping_toml,
        duration_s=float(t.max() - t.min()) / 1e9 if len(t) else 0.0,
    )


def _check_paths(source: Path, out: Path, force: bool) -> None:
    if not source.exists():
        raise LogError("no such file or directory; pass a ROS bag or a text log", path=source)
    if out.is_dir():
        raise LogError(
            "is a folder; give the log's file name, e.g. -o FOLDER/session.mcap", path=out
        )
    if out.exists() and not force:
        raise LogError("log already exists; choose another -o path or pass --force", path=out)
    if out.exists() and out.resolve() == source.resolve():
        raise LogError("the output would overwrite the source; choose another -o path", path=out)
    # a missing folder is made, as every command does; links, devices refused; the lock taken now
    output_path(out, force=force, directory=False)


def _read_source(
    source: Path,
    mapping: Mapping,
    base_rig: Rig,
    rig_path: str | Path | None,
    map_path: str | Path | None,
    joint_id: int | None,
    tell: Say,
) -> ImportedData:
    """The source read by its kind's reader, checked for readings at rates hardware reaches."""
    kind, open_path = detect_source_kind(source)
    if joint_id is None:
        joint_id = mapping.bag.joint_id
    if rig_path is not None and joint_id is None:
        joint_id = base_rig.joint.id
    if kind == SOURCE_TEXT:
        from .text import read_text_log

        data = read_text_log(
            open_path, mapping, base_rig, joint_id=joint_id, say=tell, map_path=map_path or "--map"
        )
    else:
        from .rosbag import read_bag

        data = read_bag(
            open_path,
            kind,
            mapping,
            base_rig,
            joint_id=joint_id,
            say=tell,
            map_path=map_path or "--map",
        )
    if len(data.magnetic) == 0:
        raise LogError("holds no magnetic readings to import", path=source)
    # A rate no sensor reaches is a time column read in the wrong unit, not data to keep.
    for what, batch, limit in (
        ("magnetic readings", data.magnetic, MAX_MAGNETIC_RATE_HZ),
        ("tracker poses", data.trackers, MAX_TRACKER_RATE_HZ),
    ):
        rate = _rate_hz(batch.publish_time_ns) if batch is not None else None
        if rate is not None and rate > limit:
            raise LogError(
                f"the {what} arrive at {rate:g} Hz, above the {limit:g} Hz this hardware reaches; "
                "check the time column's unit ([time] unit in a --map file)",
                path=source,
            )
    return data


def _import_record(
    source: Path, data: ImportedData, map_path: str | Path | None, rig_path: str | Path | None
) -> ImportRecord:
    """Where the log came from and how it was read: the ``import`` metadata's record."""
    if data.details is None:
        raise ValueError("a reader hands back what it used and ignored (ImportedData.details)")
    digest, files = provenance.sha256_tree(source)
    return ImportRecord(
        version=IMPORT_RECORD_VERSION,
        source_name=source.name,
        source_path=str(source.resolve()),
        source_kind=data.source_kind,
        sha256=digest,
        files_sha256=files,
        header_style=data.header_style,
        ground_truth=data.ground_truth,
        mapping=data.mapping.to_dict(),
        mapping_toml=data.mapping.to_toml(),
        mapping_file=str(map_path) if map_path is not None else None,
        rig_file=str(rig_path) if rig_path is not None else None,
        joint_id=data.joint_id,
        sensor_ids=list(data.sensor_ids),
        notes=data.notes,
        details=data.details,
        clock_offset_known_ns=data.clock_offset_known_ns,
        clock_offset_reason=data.clock_offset_reason,
        ground_truth_frame=data.truth_frame,
        ground_truth_frame_why=data.truth_frame_why,
    )
