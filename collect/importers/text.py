"""Text and CSV logs: whitespace- or comma-separated columns under a header line.

Without a mapping the header is read the way the robot's own tools wrote it:

* ``time q.x q.y q.z q.w x y z magnet.x magnet.y magnet.z …`` (the rviz plugin: time in s since
  the start, the tracker's orientation, its position, then one ``magnet.x/y/z`` group per sensor;
  rows may hold more groups than the header names),
* ``qx qy qz qw mx0 my0 mz0 mx1 my1 mz1 …`` (the training script: no time column, optional
  ``roll pitch yaw`` and ``qx_top …`` columns that are not imported),

and more generally: a time column (``time``, ``t_ms``, ``%time``, ``ticks`` …), groups of sensor
axes (``mx{k} my{k} mz{k}``, ``m{k}x``, ``mag_s{k}_x``, ``field.x{k}``, repeated ``magnet.x``),
a quaternion (``qx``/``q.x``/``quat_x`` …), Euler angles (``roll pitch yaw``, ``q0 q1 q2``) and
targets (``target_q0`` …). Anything the mapping names overrides what is detected.

Time counters that wrap (integer counters: a backward jump from near the top of a power-of-two
range to near zero) are unwrapped; other backward jumps are restarts, after which the following
segment is shifted to continue one sample period after the last good time. Both are vectorised
(``np.diff`` < 0, cumulative offsets) and logged as events.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from joint_calib.collect.log_format import MagneticBatch, TargetBatch
from joint_calib.errors import LogError
from joint_calib.rig import Rig

from . import (
    SOURCE_TEXT,
    ImportedData,
    Say,
    joint_orientation_from_euler,
    joint_orientation_from_quat,
    magnetic_status,
)
from .mapping import (
    FIELD_UNIT_MT,
    TIME_UNIT_NS,
    GroundTruthMap,
    Mapping,
    MappingError,
    SensorMap,
    TargetsMap,
    TimeMap,
)

STYLE_TIME_Q_MAGNET = "time q.x q.y q.z q.w x y z magnet.x magnet.y magnet.z ..."
STYLE_Q_MXYZ = "qx qy qz qw mx0 my0 mz0 ..."
STYLE_ROSTOPIC = "rostopic echo -p (CSV)"
STYLE_DETECTED = "detected columns"
STYLE_MAPPING = "mapping"
STYLE_NO_HEADER = "no header (mapping by position)"

_EPOCH_NS = 1e17  # times past 1973 are absolute (Unix epoch); smaller ones are relative


# ---- reading the table ---------------------------------------------------------------------------


@dataclass
class Table:
    """The file's numeric columns; ``keys[i]`` names column ``i`` uniquely
    (``name#k`` for repeats)."""

    keys: list[str]
    names: list[str]  # as in the header (may repeat)
    values: pd.DataFrame  # columns by position 0..n-1
    has_header: bool
    header_line: str | None
    extended: int = 0  # columns beyond the header, named by repeating its last group

    def position(self, key: str) -> int | None:
        try:
            return self.keys.index(key)
        except ValueError:
            pass
        if key.endswith("#0") and key[:-2] in self.keys:
            return self.keys.index(key[:-2])
        return None

    def numeric(self, pos: int) -> np.ndarray:
        col = self.values.iloc[:, pos]
        if col.dtype.kind in "iuf":
            return col.to_numpy()
        return pd.to_numeric(col, errors="coerce").to_numpy(dtype=float)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return token.lower() in ("nan", "inf", "-inf")
    return True


def _split(line: str, sep: str | None) -> list[str]:
    return [t.strip() for t in line.split(sep)] if sep else line.split()


def read_table(path: Path, text: Mapping | None = None) -> Table:
    """Read the header (if any) and all rows into a numeric table (vectorised, pandas C parser)."""
    tm = (text or Mapping()).text
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines: list[tuple[int, str]] = []
        for no, line in enumerate(fh):
            if no < tm.skip_rows:
                continue
            s = line.strip()
            if not s or s.startswith(tm.comment):
                continue
            lines.append((no, line.rstrip("\r\n")))
            if len(lines) >= 2:
                break
    if not lines:
        raise LogError("text log holds no rows", path=path)
    first_no, first = lines[0]
    sep = _delimiter(first, tm.delimiter)
    tokens = _split(first, sep)
    has_header = tm.header and not all(_is_number(t) for t in tokens if t)
    data_start = first_no + 1 if has_header else first_no
    kwargs = dict(
        header=None, skiprows=data_start, comment=tm.comment, skip_blank_lines=True, engine="c"
    )
    sep_arg = r"\s+" if sep is None else sep
    try:
        values = pd.read_csv(path, sep=sep_arg, **kwargs)
    except pd.errors.EmptyDataError:
        raise LogError("text log has a header but no data rows", path=path) from None
    except pd.errors.ParserError:
        # Rows of different lengths (e.g. more sensor groups than the header names): size the
        # table by the longest row; shorter rows are padded with NaN.
        with open(path, encoding="utf-8", errors="replace") as fh:
            width = max(
                (
                    len(_split(ln, sep))
                    for i, ln in enumerate(fh)
                    if i >= data_start and ln.strip() and not ln.lstrip().startswith(tm.comment)
                ),
                default=0,
            )
        try:
            values = pd.read_csv(path, sep=sep_arg, names=list(range(width)), **kwargs)
        except (pd.errors.ParserError, ValueError) as exc:
            raise LogError(
                f"cannot parse the text log ({str(exc).splitlines()[0]})", path=path
            ) from None
    values.columns = list(range(values.shape[1]))
    names = (
        [t.strip().strip('"') for t in tokens]
        if has_header
        else [str(i) for i in range(values.shape[1])]
    )
    names = [n for n in names if n != ""] if has_header else names
    extended = 0
    if has_header and values.shape[1] > len(names):
        names, extended = _extend_names(names, values.shape[1])
    elif has_header and values.shape[1] < len(names):
        values = values.reindex(columns=range(len(names)))
    keys, seen = [], {}
    for n in names:
        k = seen.get(n, 0)
        keys.append(n if k == 0 else f"{n}#{k}")
        seen[n] = k + 1
    return Table(keys, names, values, has_header, first if has_header else None, extended)


def _delimiter(line: str, wanted: str) -> str | None:
    if wanted == "whitespace":
        return None
    if wanted != "auto":
        return wanted
    for sep in (",", ";"):
        if sep in line:
            return sep
    return None  # whitespace (tabs included)


def _extend_names(names: list[str], width: int) -> tuple[list[str], int]:
    """Name columns past the header: repeat the last x/y/z group if the extra count fits it."""
    extra = width - len(names)
    tail = [n.lower() for n in names[-3:]]
    if len(tail) == 3 and extra % 3 == 0 and [t[-1:] for t in tail] == ["x", "y", "z"]:
        return names + names[-3:] * (extra // 3), extra
    return names + [f"col{i}" for i in range(len(names), width)], extra


# ---- detecting what the columns are --------------------------------------------------------------

_MAG_PREFIXES = {
    "",
    "m",
    "mag",
    "magnet",
    "magnetic",
    "b",
    "field",
    "hall",
    "s",
    "sensor",
    "mag_s",
    "magsensor",
    "h",
    "bfield",
}
_RE_AXIS_INDEX = re.compile(r"^(?P<p>[a-z][a-z_.]*?)?[._]?(?P<a>[xyz])[._]?(?P<k>\d+)$")
_RE_INDEX_AXIS = re.compile(r"^(?P<p>[a-z][a-z_.]*?)[._]?(?P<k>\d+)[._]?(?P<a>[xyz])$")
_RE_REPEATED = re.compile(r"^(?P<p>[a-z][a-z_]*?)[._]?(?P<a>[xyz])$")
_RE_QUAT = re.compile(
    r"^(?P<p>q|quat|quaternion|orientation|rot|rotation|gt_q|gt_quat)[._]?(?P<c>[xyzw])(?P<s>[._][a-z0-9_]+)?$"
)
_RE_POSITION = re.compile(r"^(?:p|pos|position|t|trans|translation)?[._]?(?P<a>[xyz])$")
_RE_TIME = re.compile(
    r"^%?(?P<n>time|timestamp|time_stamp|stamp|t|sec|secs|seconds)"
    r"(?:[._ ]?[\[(]?(?P<u>s|sec|ms|us|µs|ns)[\])]?)?$"
)
_RE_TICKS = re.compile(r"^(ticks?|counter|cnt|frame_counter|framecounter|tick_count)$")
_RE_TARGET = re.compile(
    r"^(?:target|targets|cmd|command|setpoint|goal|q_target|q_cmd|qd|q_des|target_q)[._]?(?:q)?[._]?(?P<k>[0-2])$"
)
_STAMP_NAMES = ("field.header.stamp", "header.stamp")
_ID_NAMES = ("field.id", "joint_id", "id")
_EULER_SETS = (
    ("roll", "pitch", "yaw"),
    ("q0", "q1", "q2"),
    ("axis0", "axis1", "axis2"),
    ("angle0", "angle1", "angle2"),
    ("joint0", "joint1", "joint2"),
)


@dataclass
class Layout:
    """What the header's columns are (keys into :class:`Table`)."""

    time: str | None = None
    time_unit: str | None = None
    stamp: str | None = None  # a second time column: the source's own stamp (rostopic CSV)
    joint_id: str | None = None
    sensors: list[SensorMap] = field(default_factory=list)
    ground_truth: GroundTruthMap | None = None
    euler_alternative: list[str] | None = None
    targets: TargetsMap | None = None
    position: list[str] = field(default_factory=list)
    style: str = STYLE_DETECTED


def detect_layout(table: Table) -> Layout:
    """Guess the meaning of each column from the header names (the robot's styles and kin)."""
    lay = Layout()
    low = [k.lower() for k in table.keys]
    base = [n.lower() for n in table.names]
    used: set[int] = set()

    for i, n in enumerate(base):
        if lay.time is None and (m := _RE_TIME.match(n)):
            lay.time, used = table.keys[i], used | {i}
            unit = m.group("u")
            lay.time_unit = (
                {"sec": "s", "µs": "us"}.get(unit, unit)
                if unit
                else ("ns" if n == "%time" else None)
            )
        elif lay.time is None and _RE_TICKS.match(n):
            lay.time, lay.time_unit, used = table.keys[i], "ticks", used | {i}
    for name in _STAMP_NAMES:
        if name in low:
            lay.stamp = table.keys[low.index(name)]
            used.add(low.index(name))
            break
    for name in _ID_NAMES:
        if name in low:
            lay.joint_id = table.keys[low.index(name)]
            used.add(low.index(name))
            break

    # quaternion groups: (prefix, suffix) -> {component: position}
    quats: dict[tuple[str, str], dict[str, int]] = {}
    for i, n in enumerate(low):
        if i not in used and (m := _RE_QUAT.match(n)):
            quats.setdefault((m.group("p"), m.group("s") or ""), {})[m.group("c")] = i
    complete = [(k, v) for k, v in quats.items() if set(v) == set("xyzw")]
    complete.sort(
        key=lambda kv: (kv[0][1] != "", min(kv[1].values()))
    )  # unsuffixed, leftmost first
    if complete:
        (_, _), comps = complete[0]
        lay.ground_truth = GroundTruthMap(
            kind="quaternion", columns=[table.keys[comps[c]] for c in "xyzw"], order="xyzw"
        )
        used |= set(comps.values())

    # sensors: indexed groups first, then groups repeated by occurrence
    groups: dict[tuple[str, int], dict[str, int]] = {}
    for i, n in enumerate(base):
        if i in used:
            continue
        m = _RE_AXIS_INDEX.match(n) or _RE_INDEX_AXIS.match(n)
        if m and (m.group("p") or "").rstrip("._") in _MAG_PREFIXES:
            groups.setdefault(((m.group("p") or "").rstrip("._"), int(m.group("k"))), {})[
                m.group("a")
            ] = i
    occurrences: dict[tuple[str, str], int] = {}
    for i, n in enumerate(base):
        if i in used or any(i in g.values() for g in groups.values()):
            continue
        m = _RE_REPEATED.match(n)
        if m and m.group("p").rstrip("._") in _MAG_PREFIXES - {""}:
            p, a = m.group("p").rstrip("._"), m.group("a")
            k = occurrences.get((p, a), 0)
            occurrences[(p, a)] = k + 1
            groups.setdefault((p + "#", k), {})[a] = i
    full = {k: v for k, v in groups.items() if set(v) == set("xyz")}
    if full:
        # one family of sensor columns: the prefix with the most complete groups
        best = max(
            {p for p, _ in full},
            key=lambda p: (
                sum(1 for q, _ in full if q == p),
                -min(min(v.values()) for (q, _), v in full.items() if q == p),
            ),
        )
        chosen = sorted(((k, v) for (p, k), v in full.items() if p == best), key=lambda kv: kv[0])
        for k, comps in chosen:
            lay.sensors.append(
                SensorMap(
                    id=k,
                    x=table.keys[comps["x"]],
                    y=table.keys[comps["y"]],
                    z=table.keys[comps["z"]],
                )
            )
            used |= set(comps.values())

    for i, n in enumerate(low):
        if i not in used and _RE_POSITION.match(n):
            lay.position.append(table.keys[i])
            used.add(i)

    for names in _EULER_SETS:
        if all(n in low for n in names) and not (names[0] == "q0" and "q3" in low):
            cols = [table.keys[low.index(n)] for n in names]
            if lay.ground_truth is None:
                lay.ground_truth = GroundTruthMap(kind="euler", columns=cols)
                used |= {low.index(n) for n in names}
            else:
                lay.euler_alternative = cols
            break

    targets: dict[int, int] = {}
    for i, n in enumerate(low):
        if i not in used and (m := _RE_TARGET.match(n)):
            targets.setdefault(int(m.group("k")), i)
    if sorted(targets) == [0, 1, 2]:
        lay.targets = TargetsMap(columns=[table.keys[targets[k]] for k in range(3)])
        used |= set(targets.values())

    lay.style = _style(table, lay)
    return lay


def _style(table: Table, lay: Layout) -> str:
    if not lay.sensors:
        return STYLE_DETECTED
    first = lay.sensors[0]
    gt = lay.ground_truth.columns if lay.ground_truth is not None else []
    if lay.time and lay.time.lower() == "%time":
        return STYLE_ROSTOPIC
    if first.x.lower().startswith("magnet.") and [c.lower() for c in gt] == [
        "q.x",
        "q.y",
        "q.z",
        "q.w",
    ]:
        return STYLE_TIME_Q_MAGNET
    if re.fullmatch(r"mx\d+", first.x.lower()) and [c.lower() for c in gt] == [
        "qx",
        "qy",
        "qz",
        "qw",
    ]:
        return STYLE_Q_MXYZ
    return STYLE_DETECTED


# ---- time ----------------------------------------------------------------------------------------


@dataclass
class Unwrapped:
    values: np.ndarray  # monotonic, same units as the input
    wraps: np.ndarray  # indices i: a wrap between sample i and i+1
    restarts: np.ndarray
    modulus: int | None
    step: float  # typical sample spacing (input units)


def unwrap_counter(raw: np.ndarray, wrap: int | str = "auto") -> Unwrapped:
    """Make a time column monotonic: unwrap counter wraps, continue across restarts.

    ``wrap``: ``"auto"`` (integer columns: the smallest power of two above the maximum),
    ``"none"`` (every backward jump is a restart) or the counter's modulus. A backward jump is a
    wrap when adding the modulus gives a forward step no longer than 64 typical steps (dropped
    samples) and less than half the modulus; otherwise it is a restart, and everything after it
    is shifted so that it continues one typical step after the sample before the jump.
    """
    raw = np.asarray(raw)
    integral = raw.dtype.kind in "iu" or (
        len(raw) > 0 and np.all(np.isfinite(raw)) and np.all(raw == np.round(raw))
    )
    t = raw.astype(np.int64) if integral and raw.dtype.kind in "iu" else raw.astype(np.float64)
    empty = np.zeros(0, dtype=np.int64)
    if len(t) < 2:
        return Unwrapped(t.copy(), empty, empty, None, 1.0)
    d = np.diff(t)
    forward = d[d > 0]
    step = float(np.median(forward)) if len(forward) else 1.0
    back = np.flatnonzero(d < 0)
    if len(back) == 0:
        return Unwrapped(t.copy(), empty, empty, None, step)
    modulus: int | None = None
    if isinstance(wrap, int):
        modulus = wrap
    elif wrap == "auto" and integral and t.min() >= 0:
        modulus = 1 << int(np.ceil(np.log2(float(t.max()) + 1)))
    inc = np.zeros(len(d), dtype=t.dtype)
    is_wrap = np.zeros(len(back), dtype=bool)
    if modulus is not None:
        gap = t[back + 1] + modulus - t[back]
        is_wrap = (gap > 0) & (gap <= 64 * step) & (gap < modulus / 2)
        inc[back[is_wrap]] = modulus
    rs = back[~is_wrap]
    inc[rs] = (t[rs] - t[rs + 1] + step).astype(t.dtype)
    out = t + np.concatenate([np.zeros(1, dtype=t.dtype), np.cumsum(inc)])
    return Unwrapped(out, back[is_wrap], rs, modulus if is_wrap.any() else None, step)


def _guess_unit(step: float) -> str:
    # typical sample spacing (10 Hz .. 10 kHz) expressed in each unit
    if step < 1:
        return "s"
    if step < 1e3:
        return "ms"
    if step < 1e6:
        return "us"
    return "ns"


def _parse_start(start: str | int, path: Path) -> int:
    if isinstance(start, int):
        return start
    try:
        dt = datetime.fromisoformat(start)
    except ValueError:
        raise MappingError(
            f"time.start: {start!r} is not an ISO 8601 time (e.g. 2024-03-01T12:00:00+00:00) "
            "or ns since the epoch",
            path=path,
        ) from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return int(round(dt.timestamp() * 1e9))


# ---- the reader ----------------------------------------------------------------------------------


def read_text_log(
    path: Path,
    mapping: Mapping,
    rig: Rig,
    *,
    joint_id: int | None = None,
    say: Say | None = None,
    map_path: Path | str = "--map",
) -> ImportedData:
    """Read a text/CSV log into :class:`ImportedData`; the mapping overrides what is detected."""
    tell: Say = say or (lambda _line: None)
    table = read_table(path, mapping)
    if not table.has_header and mapping.sensors is None:
        raise LogError(
            "no header line; describe the columns in a mapping file (--map) with [[sensors]] x/y/z "
            'naming columns by position "0", "1", …',
            path=path,
        )
    lay = detect_layout(table) if table.has_header else Layout(style=STYLE_NO_HEADER)
    if table.extended:
        tell(
            f"data rows have {table.extended} more columns than the header; named them by "
            f"repeating its last group ({', '.join(table.names[-3:])})"
        )
    notes: list[str] = []
    events: list[tuple[int, str, str]] = []

    def note(line: str) -> None:
        tell(line)
        notes.append(line)

    def col(key: str, where: str) -> int:
        pos = table.position(key)
        if pos is None:
            shown = " ".join(table.keys[:24]) + (" …" if len(table.keys) > 24 else "")
            raise MappingError(
                f"{where}: column {key!r} is not in {path.name} (columns: {shown})", path=map_path
            )
        return pos

    # -- the effective mapping: the file's sections win, detection fills the rest
    sensors = mapping.sensors if mapping.sensors is not None else lay.sensors
    if not sensors:
        shown = " ".join(table.keys[:24])
        raise LogError(
            f"cannot tell which columns are sensor axes (header: {shown}); name them in a mapping "
            "file ([[sensors]] x/y/z, see joint-calib import --help)",
            path=path,
        )
    gt = mapping.ground_truth if mapping.ground_truth is not None else lay.ground_truth
    targets = mapping.targets if mapping.targets is not None else lay.targets
    tmap = mapping.time
    time_key = tmap.column if tmap.column is not None else lay.time
    time_unit = tmap.unit or (
        lay.time_unit if tmap.column is None or tmap.column == lay.time else None
    )
    style = STYLE_MAPPING if mapping.sensors is not None else lay.style

    positions = [
        [col(s.x, f"sensors[{i}].x"), col(s.y, f"sensors[{i}].y"), col(s.z, f"sensors[{i}].z")]
        for i, s in enumerate(sensors)
    ]
    gt_pos = [col(c, "ground_truth.columns") for c in gt.columns] if gt is not None else None
    tg_pos = [col(c, "targets.columns") for c in targets.columns] if targets is not None else None
    t_pos = col(time_key, "time.column") if time_key is not None else None
    ids = [s.id if s.id is not None else i for i, s in enumerate(sensors)]
    if len(set(ids)) != len(ids):
        raise MappingError(
            f"sensors: ids {ids} repeat; give each [[sensors]] table its own id", path=map_path
        )

    # -- rows of this joint only (a joint id column, e.g. rostopic CSV of the robot's topic)
    keep = np.ones(len(table.values), dtype=bool)
    chosen_joint: int | None = None
    if lay.joint_id is not None:
        jid = table.numeric(table.position(lay.joint_id))
        present = sorted({int(v) for v in np.unique(jid[np.isfinite(jid)])})
        if joint_id is None and len(present) > 1:
            raise LogError(
                f"rows of several joints (ids {present} in column "
                f"{lay.joint_id!r}); pass --joint-id",
                path=path,
            )
        chosen_joint = joint_id if joint_id is not None else (present[0] if present else None)
        keep = jid == chosen_joint
        if not keep.any():
            raise LogError(
                f"no rows for joint id {chosen_joint} (ids present: {present}); pass --joint-id",
                path=path,
            )
        if len(present) > 1:
            note(
                f"kept the {int(keep.sum())} rows of joint {chosen_joint} (column "
                f"{lay.joint_id!r}; ids present: {present})"
            )
    values = table.values[keep] if not keep.all() else table.values
    sub = Table(
        table.keys, table.names, values.reset_index(drop=True), table.has_header, table.header_line
    )
    n = len(sub.values)

    # -- time
    time_map = TimeMap(
        column=time_key, unit=None, rate_hz=tmap.rate_hz, wrap=tmap.wrap, start=tmap.start
    )
    if t_pos is not None:
        raw = sub.numeric(t_pos)
        if not np.all(np.isfinite(raw.astype(float))):
            bad = int(np.flatnonzero(~np.isfinite(raw.astype(float)))[0])
            raise LogError(f"time column {time_key!r}: row {bad + 1} is not a number", path=path)
        un = unwrap_counter(raw, tmap.wrap)
        if time_unit is None:
            time_unit = _guess_unit(un.step)
            note(
                f"time column {time_key!r} has no unit; its spacing ({un.step:g}) reads as "
                f"{time_unit} (set [time] unit to change)"
            )
        if time_unit == "ticks":
            rate = tmap.rate_hz or rig.magnetic.rate_hz
            if tmap.rate_hz is None:
                note(
                    f"time column {time_key!r} counts ticks; assuming {rate:g} ticks/s (the rig's "
                    "magnetic.rate_hz; set [time] rate_hz to change)"
                )
            time_map.rate_hz = rate
            rel_ns = np.round((un.values - un.values[0]).astype(np.float64) * (1e9 / rate)).astype(
                np.int64
            )
            t_ns, absolute = rel_ns, False
        else:
            scale = TIME_UNIT_NS[time_unit]
            if un.values.dtype.kind in "iu" and scale == 1.0:
                t_ns = un.values.astype(np.int64)
            elif un.values.dtype.kind in "iu":
                t_ns = un.values.astype(np.int64) * int(scale)
            else:
                t_ns = np.round(un.values * scale).astype(np.int64)
            absolute = bool(t_ns[0] >= _EPOCH_NS)
        time_map.unit = time_unit  # type: ignore[assignment]
        if len(un.wraps):
            note(
                f"time counter {time_key!r} wrapped {len(un.wraps)} time(s) (modulus "
                f"{un.modulus}); unwrapped to monotonic times"
            )
        if len(un.restarts):
            note(
                f"time column {time_key!r} jumped back {len(un.restarts)} time(s) (restarts); each "
                "later segment continues one sample after the previous one"
            )
    else:
        rate = tmap.rate_hz or rig.magnetic.rate_hz
        note(
            f"no time column; samples are spaced evenly at {rate:g} Hz "
            f"({'[time] rate_hz' if tmap.rate_hz else 'the rig magnetic.rate_hz'}; "
            "set [time] rate_hz to change)"
        )
        time_map.rate_hz = rate
        t_ns = np.round(np.arange(n) * (1e9 / rate)).astype(np.int64)
        absolute, un = False, None
    if not absolute:
        if tmap.start is not None:
            origin = _parse_start(tmap.start, Path(map_path))
        else:
            duration = int(t_ns[-1] - t_ns[0]) if n else 0
            origin = int(path.stat().st_mtime_ns) - duration
            note(
                "times are relative; the session is placed to end at the file's modification time "
                "(set [time] start to change)"
            )
        t_ns = t_ns - t_ns[0] + origin
    log_ns = t_ns
    pub_ns = t_ns
    if lay.stamp is not None:
        stamp = sub.numeric(sub.position(lay.stamp)).astype(np.int64)
        pub_ns = np.where(stamp > 0, stamp, log_ns)
    if un is not None:
        for i in un.wraps:
            events.append(
                (
                    int(log_ns[i + 1]),
                    "INFO",
                    f"import: time counter {time_key!r} wrapped after row "
                    f"{i + 1} (modulus {un.modulus})",
                )
            )
        for i in un.restarts:
            events.append(
                (
                    int(log_ns[i + 1]),
                    "WARNING",
                    f"import: time column {time_key!r} restarted after row {i + 1}; "
                    "later times shifted to continue",
                )
            )

    # -- magnetic readings (mT, sensor frame)
    flat = np.stack([sub.numeric(p).astype(np.float64) for grp in positions for p in grp], axis=1)
    field_mT = flat.reshape(n, len(sensors), 3)
    scale = np.array(
        [
            (s.lsb_mT or rig.magnetic.lsb_mT) if s.unit == "LSB" else FIELD_UNIT_MT[s.unit]
            for s in sensors
        ]
    )
    field_mT = field_mT * scale[None, :, None]
    negate = np.array([s.negate_z for s in sensors])
    field_mT[:, negate, 2] *= -1.0
    field32 = field_mT.astype(np.float32)
    finite = np.isfinite(field_mT)
    if n and not finite.any():
        cols = ", ".join(table.keys[p] for grp in positions for p in grp)
        raise LogError(
            f"no sensor axis column ({cols}) holds a number; check the file, or name the right "
            "columns in a mapping file ([[sensors]])",
            path=path,
        )
    if finite.any():
        median = float(
            np.median(np.linalg.norm(np.where(finite, field_mT, 0.0), axis=-1)[finite.all(-1)])
        )
        if not 0.05 <= median <= 500:
            note(
                f"median field magnitude is {median:.4g} mT, far from the 5-35 mT of such joints; "
                "check the sensors' unit (set unit in [[sensors]])"
            )
    mag = MagneticBatch(log_ns, pub_ns, field32, magnetic_status(field32, rig.magnetic.range_mT))
    if mapping.sensors is None:
        note(
            f"{len(sensors)} sensors: "
            + "; ".join(f"s{i}={s.x}/{s.y}/{s.z}" for i, s in zip(ids, sensors, strict=True))
            + " (mT)"
        )

    # -- ground truth and targets
    jo = None
    if gt is not None and gt_pos is not None:
        arr = np.stack([sub.numeric(p).astype(np.float64) for p in gt_pos], axis=1)
        if gt.kind == "quaternion":
            quat = arr if gt.order == "xyzw" else arr[:, [1, 2, 3, 0]]
            jo = joint_orientation_from_quat(log_ns, pub_ns, quat, rig.joint.euler)
        else:
            angles = np.deg2rad(arr) if gt.unit == "deg" else arr
            jo = joint_orientation_from_euler(
                log_ns, pub_ns, angles, gt.convention or rig.joint.euler, rig.joint.euler
            )
        if mapping.ground_truth is None:
            note(
                f"ground truth: {gt.kind} columns {' '.join(gt.columns)}"
                + (" (Euler in the rig's convention)" if gt.kind == "euler" else "")
            )
        if not jo.valid.all():
            note(
                f"{int((~jo.valid).sum())} rows have no valid ground truth (NaN "
                "or not a unit quaternion)"
            )
    else:
        note(
            "no ground-truth columns; the log can be predicted on but not aligned for training "
            "(name them in [ground_truth])"
        )
    tb = None
    if targets is not None and tg_pos is not None:
        q = np.stack([sub.numeric(p).astype(np.float64) for p in tg_pos], axis=1)
        tb = TargetBatch(log_ns, pub_ns, np.deg2rad(q) if targets.unit == "deg" else q)

    ignored = [
        k
        for i, k in enumerate(table.keys)
        if i
        not in {p for grp in positions for p in grp}
        | set(gt_pos or [])
        | set(tg_pos or [])
        | ({t_pos} if t_pos is not None else set())
        | {table.position(x) for x in (lay.stamp, lay.joint_id) if x is not None}
    ]
    if ignored:
        what = []
        if lay.position and set(lay.position) <= set(ignored):
            what.append(f"{' '.join(lay.position)} (a position, not needed)")
        if lay.euler_alternative and set(lay.euler_alternative) <= set(ignored):
            what.append(f"{' '.join(lay.euler_alternative)} (Euler angles; the quaternion is used)")
        rest = [k for k in ignored if k not in set(lay.position) | set(lay.euler_alternative or [])]
        if rest:
            what.append(" ".join(rest[:16]) + (" …" if len(rest) > 16 else ""))
        note("columns not imported: " + "; ".join(what))

    effective = Mapping(
        text=mapping.text,
        time=time_map,
        sensors=[s.model_copy(update={"id": i}) for i, s in zip(ids, sensors, strict=True)],
        ground_truth=gt,
        targets=targets,
        bag=mapping.bag,
    )
    details = {
        "rows": int(n),
        "columns": table.keys,
        "ignored_columns": ignored,
        "time_column": time_key,
        "time_unit": time_map.unit,
        "time_wraps": int(len(un.wraps)) if un is not None else 0,
        "time_restarts": int(len(un.restarts)) if un is not None else 0,
        "header": table.header_line,
    }
    return ImportedData(
        source_kind=SOURCE_TEXT,
        header_style=style,
        mapping=effective,
        sensor_ids=ids,
        magnetic=mag,
        joint_id=chosen_joint,
        targets=tb,
        joint_orientation=jo,
        events=events,
        notes=notes,
        details=details,
    )
