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
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import (
    TRACKING_RUNNING_OK,
    TRACKING_RUNNING_OUT_OF_RANGE,
    JointOrientationBatch,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
)
from joint_calib.errors import LogError
from joint_calib.rig import Rig

from .imported import (
    SOURCE_TEXT,
    ImportedData,
    Say,
    error_values_found,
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
    TextMap,
    TimeMap,
    TruthFrame,
    TruthMap,
)
from .record import RowKinds, TextDetails, TimeWrap

STYLE_TIME_Q_MAGNET = "time q.x q.y q.z q.w x y z magnet.x magnet.y magnet.z ..."
STYLE_Q_MXYZ = "qx qy qz qw mx0 my0 mz0 ..."
STYLE_ROSTOPIC = "rostopic echo -p (CSV)"
STYLE_DETECTED = "detected columns"
STYLE_MAPPING = "mapping"
STYLE_NO_HEADER = "no header (mapping by position)"

_EPOCH_NS = 1e17  # times past 1973 are absolute (Unix epoch); smaller ones are relative


# ---- reading the table ---------------------------------------------------------------------------

MAX_COLUMNS = 4096  # far beyond any joint's log (4 sensors: ~20 columns); a bound before allocating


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
    glued: str | None = None  # how a header glued to the first data row was split
    short_rows: int = 0  # rows with fewer columns than the widest (their missing cells are NaN)
    said: list[str] = field(default_factory=list)  # how the table's shape was read
    short: np.ndarray | None = None  # per row: fewer columns than the table (None: not known)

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


def _first_lines(path: Path, tm: TextMap) -> list[tuple[int, str]]:
    """The first two content lines (after ``skip_rows``, comments and blank lines skipped)."""
    lines: list[tuple[int, str]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for no, line in enumerate(fh):
            if no < tm.skip_rows:
                continue
            s = line.strip()
            if not s or s.startswith(tm.comment):
                continue
            lines.append((no, line.rstrip("\r\n")))
            if len(lines) >= 2:
                break
    return lines


_DECIMAL_COMMA = re.compile(r"(?<![\d.,])-?\d+,\d+(?![\d.,])")


def _decimal_commas(
    lines: list[tuple[int, str]], sep: str | None, named: int, width: int
) -> str | None:
    """A column-count mismatch that decimal commas (``0,25``: a locale's export) explain, said as
    such rather than blamed on the header."""
    if len(lines) < 2:
        return None
    line_no, row = lines[1]
    found = _DECIMAL_COMMA.findall(row)
    if not found:
        return None
    example = found[0]
    if sep != ",":  # a comma inside a number of a file not separated by commas
        return (
            f"line {line_no + 1} writes numbers with decimal commas (e.g. {example!r}); "
            "joint-calib reads decimal points: convert the file (e.g. sed 's/,/./g') and import "
            "it again"
        )
    if width > named:
        return (
            f"the header names {named} columns but the data rows have {width}: decimal commas "
            f"in a comma-separated file (e.g. {example!r} on line {line_no + 1})? Export it with "
            "decimal points, or with ';' between the columns"
        )
    return None


def _read_values(
    path: Path, sep: str | None, data_start: int, tm: TextMap
) -> tuple[pd.DataFrame, np.ndarray | None]:
    """The data rows as a frame (pandas' C parser) and, when they differ in length, each row's
    column count (None when all rows parse to one width)."""
    kwargs: dict[str, Any] = dict(
        header=None, skiprows=data_start, comment=tm.comment, skip_blank_lines=True, engine="c"
    )
    sep_arg = r"\s+" if sep is None else sep
    try:
        return pd.read_csv(path, sep=sep_arg, **kwargs), None
    except pd.errors.EmptyDataError:
        return pd.DataFrame(), None
    except pd.errors.ParserError:
        pass
    # Rows of different lengths: size the table by the longest row; shorter rows are NaN-padded.
    widths = _line_widths(path, sep, data_start, tm)
    width = int(widths.max()) if len(widths) else 0
    if width > MAX_COLUMNS:
        raise LogError(
            f"a row holds {width} columns, more than the {MAX_COLUMNS} a text log may have",
            path=path,
        )
    try:
        values = pd.read_csv(path, sep=sep_arg, names=list(range(width)), **kwargs)
    except (pd.errors.ParserError, ValueError) as exc:
        raise LogError(
            f"cannot parse the text log ({str(exc).splitlines()[0]})", path=path
        ) from None
    return values, widths if len(widths) == len(values) else None


def _line_widths(path: Path, sep: str | None, data_start: int, tm: TextMap) -> np.ndarray:
    """Columns per data line (the lines pandas reads: no blank or comment lines)."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        return np.array(
            [
                len(_split(ln, sep))
                for i, ln in enumerate(fh)
                if i >= data_start and ln.strip() and not ln.lstrip().startswith(tm.comment)
            ],
            dtype=np.int64,
        )


def _header_and_row(
    tokens: list[str], width: int, path: Path
) -> tuple[list[str], list[str] | None, str | None]:
    """``(names, first data row or None, how it was split)`` of a header line that may be glued
    to the first data row (a recorder that wrote no line break after the header).

    Glued means: names, then numbers, with as many numbers as the data rows have columns, the
    first number either its own token or stuck to the last name (``mz2-0.0123``). A stuck token is
    split where the names then form the most recognised columns; a tie is ambiguous (an error).
    """
    j = next((i for i, t in enumerate(tokens) if _is_number(t)), None)
    if j is None or not all(_is_number(t) for t in tokens[j:]):
        return tokens, None, None

    def fits(names: list[str], row: list[str]) -> bool:
        return len(row) == width and (len(names) == width or _extendable(names, width))

    if j > 0 and fits(tokens[:j], tokens[j:]):
        return tokens[:j], tokens[j:], f"line break missing before {tokens[j]!r}"
    if j < 1:
        return tokens, None, None
    stuck = tokens[j - 1]
    splits = [
        (stuck[:k], stuck[k:])
        for k in range(1, len(stuck))
        if not _is_number(stuck[:k]) and _is_number(stuck[k:]) and stuck[k:].lower() != "inf"
    ]
    cands = [
        (name, num) for name, num in splits if fits(tokens[: j - 1] + [name], [num] + tokens[j:])
    ]
    if not cands:
        return tokens, None, None
    scored = [
        ((_recognised(tokens[: j - 1] + [name]), _siblings(name, tokens[: j - 1])), name, num)
        for name, num in cands
    ]
    best = max(sc for sc, _, _ in scored)
    top = [(name, num) for sc, name, num in scored if sc == best]
    if len(top) > 1:
        ways = ", ".join(f"{name} | {num}" for name, num in top)
        raise LogError(
            f"the header line runs into the first data row, and {stuck!r} splits more than one "
            f"way ({ways}); put a line break after the header's last name",
            path=path,
        )
    name, num = top[0]
    return tokens[: j - 1] + [name], [num] + tokens[j:], f"split {stuck!r} as {name} | {num}"


def _siblings(name: str, names: list[str]) -> int:
    """Names of the same shape, one character apart (``mz0``: ``mx0``, ``my0``)."""
    return sum(
        len(n) == len(name) and sum(a != b for a, b in zip(n, name, strict=True)) == 1
        for n in names
    )


def _recognised(names: list[str]) -> int:
    """How many header columns :func:`detect_layout` gives a meaning (to choose a split)."""
    table = Table(names, names, pd.DataFrame(np.zeros((1, len(names)))), True, None)
    try:
        lay = detect_layout(table)
    except LogError:
        return -1
    cols = [c for s in lay.sensors for c in (s.x, s.y, s.z)] + lay.position
    cols += lay.ground_truth.columns if lay.ground_truth is not None else []
    cols += [lay.time] if lay.time else []
    return len(cols)


def _extendable(names: list[str], width: int) -> bool:
    return _extend_names(names, width) is not None


def _extend_names(names: list[str], width: int) -> list[str] | None:
    """Names for columns past the header when they are more sensors: whole x/y/z groups after a
    last x/y/z group, numbered on from it (``mx1 my1 mz1`` → ``mx2 …``) or repeated
    (``magnet.x magnet.y magnet.z``); None when the extra columns are not that."""
    extra = width - len(names)
    if extra <= 0 or extra % 3 or len(names) < 3:
        return None
    last = names[-3:]
    low = [n.lower() for n in last]
    indexed = [_RE_AXIS_INDEX.match(n) or _RE_INDEX_AXIS.match(n) for n in low]
    if all(indexed) and [m.group("a") for m in indexed] == ["x", "y", "z"]:  # type: ignore[union-attr]
        ks = {m.group("k") for m in indexed}  # type: ignore[union-attr]
        if len(ks) == 1:
            k = ks.pop()
            out = list(names)
            for g in range(1, extra // 3 + 1):
                for n in last:
                    at = n.lower().rfind(k)
                    out.append(n[:at] + str(int(k) + g) + n[at + len(k) :])
            return out
        return None
    repeated = [_RE_REPEATED.match(n) for n in low]
    if all(repeated) and [m.group("a") for m in repeated] == ["x", "y", "z"]:  # type: ignore[union-attr]
        return names + last * (extra // 3)
    return None


def read_table(path: Path, text: Mapping | None = None) -> Table:
    """Read the header (if any) and all rows into a numeric table (vectorised, pandas C parser).

    The header must name as many columns as the data rows hold, except that rows may hold more
    whole x/y/z sensor groups than it names (the robot's plugin wrote one header group per
    sensor it expected) and that a header glued to the first data row is split off; any other
    mismatch is an error naming both counts.
    """
    tm = (text or Mapping()).text
    lines = _first_lines(path, tm)
    if not lines:
        raise LogError("text log holds no rows", path=path)
    first_no, first = lines[0]
    sep = _delimiter(first, tm.delimiter)
    tokens = [t.strip().strip('"') for t in _split(first, sep)]
    while tokens and tokens[-1] == "":
        tokens.pop()  # a trailing delimiter
    if len(tokens) > MAX_COLUMNS:
        raise LogError(
            f"the first line holds {len(tokens)} columns, more than the {MAX_COLUMNS} a text log "
            "may have",
            path=path,
        )
    has_header = tm.header and not all(_is_number(t) for t in tokens if t)
    said: list[str] = []
    data_sep = sep
    if has_header and tm.delimiter == "auto" and len(lines) > 1:
        data_sep = _delimiter(lines[1][1], "auto")
        if data_sep != sep and len(_split(lines[1][1], data_sep)) > 1:
            said.append(
                f"the header is separated by {_sep_name(sep)}, the rows by {_sep_name(data_sep)}"
            )
        else:
            data_sep = sep
    data_start = first_no + 1 if has_header else first_no
    values, widths = _read_values(path, data_sep, data_start, tm)
    if not has_header:
        short = _short_rows(values, widths, values.shape[1], path, data_sep, data_start, tm)
        values.columns = list(range(values.shape[1]))
        names = [str(i) for i in range(values.shape[1])]
        return Table(
            names,
            list(names),
            values,
            False,
            None,
            short_rows=int(short.sum()) if short is not None else 0,
            said=said,
            short=short,
        )
    width = values.shape[1]
    while width > len(tokens) and values.iloc[:, width - 1].isna().all():
        width -= 1  # a trailing delimiter on every row: an empty last column
    values = values.iloc[:, :width]
    names, row, glued = _header_and_row(tokens, width if len(values) else len(tokens), path)
    if row is None and widths is None and width != len(names) and len(values):
        widths = _line_widths(path, data_sep, data_start, tm)
        widths = widths if len(widths) == len(values) else None
    if row is None and widths is not None:
        values, width, widths = _skip_long_rows(values, widths, names, said)
    short = _short_rows(values, widths, width, path, data_sep, data_start, tm)
    if row is not None:
        first_row = pd.DataFrame([[float(v) for v in row]])
        values = pd.concat([first_row, values], ignore_index=True) if len(values) else first_row
        width = values.shape[1]
        short = None if short is None else np.r_[False, short]
    if len(values) == 0:
        raise LogError("text log has a header but no data rows", path=path)
    values.columns = list(range(width))
    extended = 0
    longer = _extend_names(names, width) if len(names) < width else None
    if longer is not None:
        names, extended = longer, width - len(names)
    elif len(names) != width:
        hint = _decimal_commas(lines, sep, len(names), width)
        if hint:
            raise LogError(hint, path=path)
        raise LogError(
            f"the header names {len(names)} columns but the data rows have {width}; fix the "
            "header, or describe the columns by position in a mapping ([text] header = false, "
            '[[sensors]] x = "0" …)',
            path=path,
        )
    keys: list[str] = []
    seen: dict[str, int] = {}
    for n in names:
        k = seen.get(n, 0)
        keys.append(n if k == 0 else f"{n}#{k}")
        seen[n] = k + 1
    short_rows = int(short.sum()) if short is not None else 0
    return Table(keys, names, values, True, first, extended, glued, short_rows, said, short)


def _short_rows(
    values: pd.DataFrame,
    widths: np.ndarray | None,
    width: int,
    path: Path,
    sep: str | None,
    data_start: int,
    tm: TextMap,
) -> np.ndarray | None:
    """Per row: does it hold fewer columns than the table (a line cut short)? pandas pads a
    short row with NaN without a word, so where the last column has an empty cell the lines are
    counted once more (only then: a second pass over a big file costs time)."""
    if widths is None and len(values) and values.shape[1]:
        if not values.iloc[:, min(width, values.shape[1]) - 1].isna().any():
            return np.zeros(len(values), bool)
        widths = _line_widths(path, sep, data_start, tm)
    if widths is None or len(widths) != len(values):
        return None
    return np.asarray(widths < width)


# At most this share of rows may be longer than the header and be skipped as damaged lines.
MAX_SKIPPED_ROWS = 0.05


def _skip_long_rows(
    values: pd.DataFrame, widths: np.ndarray, names: list[str], said: list[str]
) -> tuple[pd.DataFrame, int, np.ndarray]:
    """Rows longer than the header when most rows match it and the extra columns are not more
    sensors: damaged lines (two run together, a split number), skipped with a note. Returns
    ``(values, width, the kept rows' widths)``."""
    width, named = values.shape[1], len(names)
    if width <= named or _extend_names(names, width) is not None:
        return values, width, widths
    long = widths > named
    if long.mean() > MAX_SKIPPED_ROWS or np.median(widths) != named:
        return values, width, widths
    rows = np.flatnonzero(long)
    shown = ", ".join(str(i + 1) for i in rows[:8]) + (" …" if len(rows) > 8 else "")
    said.append(
        f"{len(rows)} data row(s) hold more columns than the header's {named} (data rows "
        f"{shown}): damaged lines, skipped"
    )
    kept = values.iloc[~long, :named].reset_index(drop=True)
    return kept, named, widths[~long]


def _sep_name(sep: str | None) -> str:
    return {None: "whitespace", ",": "commas", ";": "semicolons", "\t": "tabs"}.get(sep, repr(sep))


def _delimiter(line: str, wanted: str) -> str | None:
    if wanted == "whitespace":
        return None
    if wanted != "auto":
        return wanted
    for sep in (",", ";"):
        if sep in line:
            return sep
    return None  # whitespace (tabs included)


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
    _detect_clocks(table, lay, low, base, used)
    _detect_quaternion(table, lay, low, used)
    _detect_sensors(table, lay, base, used)
    _detect_rest(table, lay, low, used)
    lay.style = _style(table, lay)
    return lay


def _detect_clocks(
    table: Table, lay: Layout, low: list[str], base: list[str], used: set[int]
) -> None:
    """The time column, a source stamp and a joint id column."""
    for i, n in enumerate(base):
        if lay.time is None and (m := _RE_TIME.match(n)):
            lay.time = table.keys[i]
            used.add(i)
            unit = m.group("u")
            lay.time_unit = (
                {"sec": "s", "µs": "us"}.get(unit, unit)
                if unit
                else ("ns" if n == "%time" else None)
            )
        elif lay.time is None and _RE_TICKS.match(n):
            lay.time, lay.time_unit = table.keys[i], "ticks"
            used.add(i)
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


def _detect_quaternion(table: Table, lay: Layout, low: list[str], used: set[int]) -> None:
    """Quaternion groups, (prefix, suffix) -> {component: position}; unsuffixed, leftmost wins."""
    quats: dict[tuple[str, str], dict[str, int]] = {}
    for i, n in enumerate(low):
        if i not in used and (m := _RE_QUAT.match(n)):
            quats.setdefault((m.group("p"), m.group("s") or ""), {})[m.group("c")] = i
    complete = [(k, v) for k, v in quats.items() if set(v) == set("xyzw")]
    complete.sort(key=lambda kv: (kv[0][1] != "", min(kv[1].values())))
    if complete:
        (_, _), comps = complete[0]
        lay.ground_truth = GroundTruthMap(
            kind="quaternion", columns=[table.keys[comps[c]] for c in "xyzw"], order="xyzw"
        )
        used |= set(comps.values())


def _detect_sensors(table: Table, lay: Layout, base: list[str], used: set[int]) -> None:
    """Sensor groups: indexed groups first, then groups repeated by occurrence."""
    groups: dict[tuple[str, int], dict[str, int]] = {}
    for i, n in enumerate(base):
        if i in used:
            continue
        m = _RE_AXIS_INDEX.match(n) or _RE_INDEX_AXIS.match(n)
        if m and (m.group("p") or "").rstrip("._") in _MAG_PREFIXES:
            key = ((m.group("p") or "").rstrip("._"), int(m.group("k")))
            groups.setdefault(key, {})[m.group("a")] = i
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
    too_many = [k for (_, k) in full if k > 255]
    if len(full) > MAX_SENSORS or too_many:
        raise LogError(
            f"the header names {len(full)} sensor groups"
            + (f" numbered up to {max(too_many)}" if too_many else "")
            + f"; a joint's MagneticSensor message numbers at most {MAX_SENSORS} sensors (uint8 "
            "ids 0-255): name the sensor columns in a mapping file ([[sensors]])"
        )
    if not full:
        return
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
                id=k, x=table.keys[comps["x"]], y=table.keys[comps["y"]], z=table.keys[comps["z"]]
            )
        )
        used |= set(comps.values())


def _detect_rest(table: Table, lay: Layout, low: list[str], used: set[int]) -> None:
    """A position (not imported), Euler angles (ground truth or its alternative), targets."""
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

# int64 nanoseconds reach about ±292 years around 1970; a time beyond is not a time.
MAX_TIME_NS = 2**62


@dataclass
class Unwrapped:
    values: np.ndarray  # monotonic, same units as the input
    wraps: np.ndarray  # indices i: a wrap between sample i and i+1
    restarts: np.ndarray
    modulus: int | None
    step: float  # typical sample spacing (input units)
    # how the modulus was chosen: candidate -> median step across its wraps (input units)
    candidates: dict[int, float] = field(default_factory=dict)
    why: str = ""


def _modulus_candidates(top: int) -> list[int]:
    """Moduli a counter whose largest value is ``top`` may have: the two smallest powers of two
    and of ten above it (binary tick counters, decimal fields such as a ROS stamp's
    nanoseconds)."""
    p2 = 1 << max(1, int(np.ceil(np.log2(top + 1))))
    p10 = 10 ** max(1, int(np.ceil(np.log10(top + 1))))
    cands = {p2, 2 * p2, p10, 10 * p10}
    return sorted(c for c in cands if c > top)


def _wrap_distance(gap: np.ndarray, steps: np.ndarray) -> float:
    """Kolmogorov-Smirnov distance between the steps across wraps and the other steps, each of
    those weighted by its length: a wrap is an instant, so it falls into a step with a chance
    proportional to the step's length (long steps hold more wraps than short ones)."""
    order = np.sort(steps)
    weight = np.cumsum(order) / order.sum()  # length-weighted CDF at each ordinary step
    points = np.sort(np.concatenate([order, gap]))
    f_steps = np.concatenate([[0.0], weight])[np.searchsorted(order, points, side="right")]
    f_gaps = np.searchsorted(np.sort(gap), points, side="right") / len(gap)
    return float(np.max(np.abs(f_steps - f_gaps)))


def _choose_modulus(t: np.ndarray, back: np.ndarray, forward: np.ndarray) -> Unwrapped:
    """The modulus that makes the unwrapped steps most regular (see :func:`unwrap_counter`)."""
    top = int(t.max())
    fwd = forward.astype(np.float64)
    distance: dict[int, float] = {}
    medians: dict[int, float] = {}
    for m in _modulus_candidates(top):
        gap = (t[back + 1] + m - t[back]).astype(np.float64)
        if not np.all(gap > 0):
            continue
        distance[m] = _wrap_distance(gap, fwd)
        medians[m] = float(np.median(gap))
    typical = float(np.median(fwd))
    if not distance:
        return Unwrapped(t, np.zeros(0, np.int64), back, None, typical)
    best = min(distance.values())
    # equally good fits: the one leaving the least room above the largest value
    modulus = min((m for m, dm in distance.items() if dm == best), key=lambda m: m - 1 - top)
    why = (
        f"the steps across its {len(back)} wrap(s) (median {medians[modulus]:.6g}) are "
        f"distributed like the other steps, length-weighted (Kolmogorov-Smirnov distance "
        f"{distance[modulus]:.2f})"
    )
    others = [m for m in distance if m != modulus]
    if others:
        why += "; " + ", ".join(
            f"{_modulus_name(m)} would make them {medians[m]:.6g} (distance {distance[m]:.2f})"
            for m in others
        )
    return Unwrapped(t, np.zeros(0, np.int64), back, modulus, typical, medians, why)


def _modulus_name(m: int) -> str:
    if m > 1 and (m & (m - 1)) == 0:
        return f"2^{m.bit_length() - 1}"
    k = int(round(np.log10(m)))
    return f"10^{k}" if 10**k == m else str(m)


def unwrap_counter(raw: np.ndarray, wrap: int | str = "auto") -> Unwrapped:
    """Make a time column monotonic: unwrap counter wraps, continue across restarts.

    ``wrap``: ``"auto"`` (integer columns that jump back: of the two smallest powers of two and
    of ten above the maximum, the modulus whose steps across the jumps are distributed most like
    the other steps weighted by their length, by the Kolmogorov-Smirnov distance; equal fits go
    to the one leaving the least room above the largest value), ``"none"`` (every backward jump is a
    restart) or the counter's modulus. A
    backward jump is a wrap when adding the modulus gives a forward step no longer than 64
    typical steps (dropped samples) or 4 times the 99th percentile of the other steps, and less
    than half the modulus; otherwise it is a restart,
    and everything after it is shifted so that it continues one typical step after the sample
    before the jump.
    """
    raw = np.asarray(raw)
    integral = raw.dtype.kind in "iu" or (
        len(raw) > 0
        and np.all(np.isfinite(raw))
        and np.all(raw == np.round(raw))
        and np.all(np.abs(raw) < MAX_TIME_NS)
    )
    t = raw.astype(np.int64) if integral else raw.astype(np.float64)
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
    choice = Unwrapped(t, empty, back, None, step)
    if isinstance(wrap, int):
        modulus, choice.why = wrap, "given by [time] wrap"
    elif wrap == "auto" and integral and t.min() >= 0 and len(forward):
        choice = _choose_modulus(t, back, forward)
        modulus = choice.modulus
    inc = np.zeros(len(d), dtype=t.dtype)
    is_wrap = np.zeros(len(back), dtype=bool)
    if modulus is not None:
        gap = t[back + 1] + modulus - t[back]
        # a plausible step: not beyond 64 typical ones, nor 4 times the longest usual one (rows
        # of two streams leave a typical step far shorter than the readings' period)
        longest = float(np.percentile(forward, 99)) if len(forward) else step
        is_wrap = (gap > 0) & (gap <= max(64 * step, 4 * longest)) & (gap < modulus / 2)
        inc[back[is_wrap]] = modulus
    rs = back[~is_wrap]
    inc[rs] = (t[rs] - t[rs + 1] + step).astype(t.dtype)
    out = t + np.concatenate([np.zeros(1, dtype=t.dtype), np.cumsum(inc)])
    return Unwrapped(
        out,
        back[is_wrap],
        rs,
        modulus if is_wrap.any() else None,
        step,
        choice.candidates,
        choice.why,
    )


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

# Sensor groups a header may name: the robot's MagneticSensor message numbers its sensors with
# uint8 ids (0..255).
MAX_SENSORS = 256
# Angles beyond a full turn either way are not joint angles in rad (degrees read as rad, or junk).
MAX_ANGLE_RAD = 2 * np.pi


@dataclass
class _Reading:
    """One text import in progress: where it reads from and what it has said."""

    path: Path
    mapping: Mapping
    rig: Rig
    tell: Say
    map_path: Path | str
    notes: list[str] = field(default_factory=list)
    events: list[tuple[int, str, str]] = field(default_factory=list)

    def note(self, line: str) -> None:
        self.tell(line)
        self.notes.append(line)


@dataclass
class _Columns:
    """The effective mapping: the file's sections win, detection fills the rest."""

    lay: Layout
    sensors: list[SensorMap]
    ids: list[int]
    positions: list[list[int]]  # per sensor: x, y, z column positions
    gt: GroundTruthMap | None
    gt_pos: list[int] | None
    targets: TargetsMap | None
    tg_pos: list[int] | None
    time_key: str | None
    time_unit: str | None
    t_pos: int | None
    style: str


@dataclass
class _Times:
    log_ns: np.ndarray  # per row, host clock
    pub_ns: np.ndarray
    time_map: TimeMap
    un: Unwrapped | None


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
    r = _Reading(path, mapping, rig, say or (lambda _line: None), map_path)
    table = read_table(path, mapping)
    if not table.has_header and mapping.sensors is None:
        raise LogError(
            "no header line; describe the columns in a mapping file (--map) with [[sensors]] x/y/z "
            'naming columns by position "0", "1", …',
            path=path,
        )
    _say_table(r, table)
    table = _drop_truncated_rows(r, table)
    cols = _columns(r, table)
    sub, chosen_joint = _joint_rows(r, table, cols.lay, joint_id)
    sub = _rows_with_time(r, sub, cols)
    field_mT = _field(r, sub, cols, table)
    gt_raw = (
        np.stack([sub.numeric(p).astype(np.float64) for p in cols.gt_pos], axis=1)
        if cols.gt_pos is not None
        else None
    )
    mag_rows, gt_rows, row_kinds = _row_kinds(r, field_mT, gt_raw)
    times = _row_times(r, sub, cols, mag_rows)
    if row_kinds.layout == "separate tracker rows":
        _say_row_kinds(r, mag_rows, times.log_ns)
    _check_reading_times(r, times.log_ns[mag_rows], cols.time_key)
    with np.errstate(over="ignore"):  # beyond float32: ±inf, flagged saturated and said
        field32 = field_mT[mag_rows].astype(np.float32)
    mag = MagneticBatch(
        times.log_ns[mag_rows], times.pub_ns[mag_rows], field32, magnetic_status(field32, rig)
    )
    _say_field(r, field32, cols)
    jo = None
    trackers = None
    frame: TruthFrameInfo | None = None
    if gt_raw is not None and cols.gt is not None:
        jo = _ground_truth(r, cols.gt, gt_raw[gt_rows], times, gt_rows, mapping)
        positions = _positions(sub, cols, gt_rows)
        static = interleaved_static_rows(r, jo, positions, mapping)
        frame = truth_frame_of_text(r, jo, cols.gt, positions, mapping, static)
        if frame.frame != "joint":
            trackers, jo = tracker_truth(jo, frame), None
    else:
        r.note(
            "no ground-truth columns; the log can be predicted on but not aligned for training "
            "(name them in [ground_truth])"
        )
    tb = _targets(r, sub, cols, times)
    ignored = _ignored_columns(r, table, cols, position_used=trackers is not None)
    effective = Mapping(
        text=mapping.text,
        time=times.time_map,
        sensors=[
            s.model_copy(update={"id": i}) for i, s in zip(cols.ids, cols.sensors, strict=True)
        ],
        ground_truth=cols.gt,
        targets=cols.targets,
        truth=TruthMap(frame=frame.frame) if frame is not None else mapping.truth,
        bag=mapping.bag,
    )
    details = _details(sub, table, cols, times, ignored, mag_rows, row_kinds)
    same_rows = jo is not None or trackers is not None
    return ImportedData(
        source_kind=SOURCE_TEXT,
        header_style=cols.style,
        mapping=effective,
        sensor_ids=cols.ids,
        magnetic=mag,
        joint_id=chosen_joint,
        targets=tb,
        joint_orientation=jo,
        trackers=trackers,
        tracker_names=("world" if frame and frame.frame == "tracker-world" else "base", "moving"),
        truth_frame=frame.frame if frame is not None else None,
        truth_frame_why=frame.why if frame is not None else None,
        events=r.events,
        notes=r.notes,
        details=details,
        clock_offset_known_ns=0 if same_rows else None,
        clock_offset_reason=(
            "the ground truth and the magnetic readings come from the rows of one text file and "
            f"share its time column ({cols.time_key or 'row order'}): one clock, offset zero"
            if same_rows
            else None
        ),
    )


def _details(
    sub: Table,
    table: Table,
    cols: _Columns,
    times: _Times,
    ignored: list[str],
    mag_rows: np.ndarray,
    row_kinds: RowKinds,
) -> TextDetails:
    """What the import used and ignored, for the log's ``import`` metadata."""
    un = times.un
    return TextDetails(
        rows=int(len(sub.values)),
        magnetic_rows=int(mag_rows.sum()),
        row_kinds=row_kinds,
        columns=table.keys,
        ignored_columns=ignored,
        time_column=cols.time_key,
        time_unit=times.time_map.unit,
        time_wraps=int(len(un.wraps)) if un is not None else 0,
        time_restarts=int(len(un.restarts)) if un is not None else 0,
        time_wrap=_wrap_record(un, times.time_map) if un is not None and un.why else None,
        header=table.header_line,
        header_glued=table.glued,
    )


def _say_table(r: _Reading, table: Table) -> None:
    """Notes on how the table's shape was read."""
    for line in table.said:
        r.note(line)
    if table.glued:
        r.note(
            f"the header line ran into the first data row ({table.glued}); that row is read as data"
        )
    if table.extended:
        r.note(
            f"data rows have {table.extended} more columns than the header; read them as "
            f"{table.extended // 3} more sensor(s), named "
            + " ".join(table.names[-table.extended :])
        )


def _drop_truncated_rows(r: _Reading, table: Table) -> Table:
    """Rows with fewer columns than the others: a line cut short (a recorder stopped mid-write,
    most often the last line). A few are dropped, counted in a note; many are kept, their
    missing cells NaN (a file whose rows differ in shape by design), also said."""
    if not table.short_rows:
        return table
    n = len(table.values)
    short = table.short
    if short is None or short.mean() > MAX_SKIPPED_ROWS or short.all():
        r.note(
            f"{table.short_rows} of {n} rows have fewer columns than the widest; "
            "their missing cells read as NaN (missing values)"
        )
        return table
    rows = np.flatnonzero(short)
    shown = ", ".join(str(i + 1) for i in rows[:8]) + (" …" if len(rows) > 8 else "")
    last = " (the last line, cut off)" if rows[-1] == n - 1 and len(rows) == 1 else ""
    r.note(
        f"{len(rows)} of {n} data rows hold fewer columns than the others' "
        f"{table.values.shape[1]} (data row(s) {shown}{last}): truncated, dropped"
    )
    values = table.values[~short].reset_index(drop=True)
    return replace(table, values=values, short_rows=0, short=np.zeros(len(values), bool))


def _columns(r: _Reading, table: Table) -> _Columns:
    """Which column is what: the mapping's sections, else the detected layout."""
    mapping, path = r.mapping, r.path
    try:
        lay = detect_layout(table) if table.has_header else Layout(style=STYLE_NO_HEADER)
    except LogError as exc:
        raise LogError(str(exc), path=path) from None

    def col(key: str, where: str) -> int:
        pos = table.position(key)
        if pos is None:
            shown = " ".join(table.keys[:24]) + (" …" if len(table.keys) > 24 else "")
            raise MappingError(
                f"{where}: column {key!r} is not in {path.name} (columns: {shown})",
                path=r.map_path,
            )
        return pos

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
    ids = [s.id if s.id is not None else i for i, s in enumerate(sensors)]
    if len(set(ids)) != len(ids):
        raise MappingError(
            f"sensors: ids {ids} repeat; give each [[sensors]] table its own id", path=r.map_path
        )
    return _Columns(
        lay=lay,
        sensors=sensors,
        ids=ids,
        positions=[
            [col(s.x, f"sensors[{i}].x"), col(s.y, f"sensors[{i}].y"), col(s.z, f"sensors[{i}].z")]
            for i, s in enumerate(sensors)
        ],
        gt=gt,
        gt_pos=[col(c, "ground_truth.columns") for c in gt.columns] if gt is not None else None,
        targets=targets,
        tg_pos=(
            [col(c, "targets.columns") for c in targets.columns] if targets is not None else None
        ),
        time_key=time_key,
        time_unit=time_unit,
        t_pos=col(time_key, "time.column") if time_key is not None else None,
        style=STYLE_MAPPING if mapping.sensors is not None else lay.style,
    )


def _joint_rows(
    r: _Reading, table: Table, lay: Layout, joint_id: int | None
) -> tuple[Table, int | None]:
    """The rows of this joint only (a joint id column, e.g. rostopic CSV of the robot's topic)."""
    if lay.joint_id is None:
        return table, None
    jid = table.numeric(table.position(lay.joint_id))  # type: ignore[arg-type]
    present = sorted({int(v) for v in np.unique(jid[np.isfinite(jid) & (np.abs(jid) < 2**31)])})
    if joint_id is None and len(present) > 1:
        raise LogError(
            f"rows of several joints (ids {present} in column {lay.joint_id!r}); pass --joint-id",
            path=r.path,
        )
    chosen = joint_id if joint_id is not None else (present[0] if present else None)
    keep = jid == chosen
    if not keep.any():
        raise LogError(
            f"no rows for joint id {chosen} (ids present: {present}); pass --joint-id",
            path=r.path,
        )
    if len(present) > 1:
        r.note(
            f"kept the {int(keep.sum())} rows of joint {chosen} (column {lay.joint_id!r}; ids "
            f"present: {present})"
        )
    values = table.values[keep].reset_index(drop=True) if not keep.all() else table.values
    return Table(table.keys, table.names, values, table.has_header, table.header_line), chosen


def _rows_with_time(r: _Reading, sub: Table, cols: _Columns) -> Table:
    """Rows whose time is not a number: a few are damaged lines, skipped; many, an error."""
    if cols.t_pos is None:
        return sub
    bad = ~np.isfinite(sub.numeric(cols.t_pos).astype(float))
    if not bad.any():
        return sub
    first = int(np.flatnonzero(bad)[0])
    if bad.mean() > MAX_SKIPPED_ROWS or bad.all():
        raise LogError(
            f"time column {cols.time_key!r}: {int(bad.sum())} of {len(bad)} rows are not a number "
            f"(the first: row {first + 1}); name the time column in a mapping ([time] column)",
            path=r.path,
        )
    r.note(
        f"{int(bad.sum())} row(s) have no number in the time column {cols.time_key!r} (the "
        f"first: row {first + 1}): damaged lines, skipped"
    )
    values = sub.values[~bad].reset_index(drop=True)
    return Table(sub.keys, sub.names, values, sub.has_header, sub.header_line)


def _row_times(r: _Reading, sub: Table, cols: _Columns, mag_rows: np.ndarray) -> _Times:
    """Host time of every row (ns): the time column unwrapped and scaled, or evenly spaced
    (``mag_rows``: the rows that are readings, whose spacing tells the time's unit)."""
    tmap, rig, n = r.mapping.time, r.rig, len(sub.values)
    time_map = TimeMap(
        column=cols.time_key, unit=None, rate_hz=tmap.rate_hz, wrap=tmap.wrap, start=tmap.start
    )
    un: Unwrapped | None = None
    if cols.t_pos is not None:
        t_ns, absolute, un = _column_times(r, sub.numeric(cols.t_pos), cols, time_map, mag_rows)
    else:
        rate = tmap.rate_hz or rig.magnetic.rate_hz
        r.note(
            f"no time column; samples are spaced evenly at {rate:g} Hz "
            f"({'[time] rate_hz' if tmap.rate_hz else 'the rig magnetic.rate_hz'}; "
            "set [time] rate_hz to change)"
        )
        time_map.rate_hz = rate
        t_ns, absolute = np.round(np.arange(n) * (1e9 / rate)).astype(np.int64), False
    if not absolute:
        if tmap.start is not None:
            origin = _parse_start(tmap.start, Path(r.map_path))
        else:
            duration = int(t_ns[-1] - t_ns[0]) if n else 0
            origin = int(r.path.stat().st_mtime_ns) - duration
            r.note(
                "times are relative; the session is placed to end at the file's modification time "
                "(set [time] start to change)"
            )
        if abs(origin) >= MAX_TIME_NS:
            raise MappingError(f"time.start {tmap.start!r} is beyond 2116", path=r.map_path)
        t_ns = t_ns - t_ns[0] + origin
    pub_ns = t_ns
    if cols.lay.stamp is not None:
        stamp = sub.numeric(sub.position(cols.lay.stamp))  # type: ignore[arg-type]
        ok = np.isfinite(stamp) & (stamp > 0) & (stamp < MAX_TIME_NS)
        pub_ns = np.where(ok, np.where(ok, stamp, 0).astype(np.int64), t_ns)
    if un is not None:
        _time_events(r, un, t_ns, cols.time_key)
    return _Times(t_ns, pub_ns, time_map, un)


def _column_times(
    r: _Reading, raw: np.ndarray, cols: _Columns, time_map: TimeMap, mag_rows: np.ndarray
) -> tuple[np.ndarray, bool, Unwrapped]:
    """``(ns per row, absolute?, unwrapping)`` of a time column."""
    key, path, tmap = cols.time_key, r.path, r.mapping.time
    with np.errstate(invalid="ignore", over="ignore"):
        wild = ~(np.abs(raw.astype(float)) < MAX_TIME_NS)
    if wild.any():
        i = int(np.flatnonzero(wild)[0])
        raise LogError(
            f"time column {key!r}: row {i + 1} is {float(raw[i]):g}, beyond any time a log's "
            "clock holds (int64 ns); check the column",
            path=path,
        )
    un = unwrap_counter(raw, tmap.wrap)
    unit = cols.time_unit
    if unit is None:
        # the readings' spacing (rows of other streams in between would make it look shorter)
        d = np.diff(un.values[mag_rows].astype(np.float64))
        spacing = float(np.median(d[d > 0])) if np.any(d > 0) else un.step
        unit = _guess_unit(spacing)
        r.note(
            f"time column {key!r} has no unit; the readings' spacing ({spacing:g}) reads as "
            f"{unit} (set [time] unit to change)"
        )
    if unit == "ticks":
        rate = tmap.rate_hz or r.rig.magnetic.rate_hz
        if tmap.rate_hz is None:
            r.note(
                f"time column {key!r} counts ticks; assuming {rate:g} ticks/s (the rig's "
                "magnetic.rate_hz; set [time] rate_hz to change)"
            )
        time_map.rate_hz = rate
        scale = 1e9 / rate
        rel = (un.values - un.values[0]).astype(np.float64) * scale
    else:
        scale = TIME_UNIT_NS[unit]
        rel = un.values.astype(np.float64) * scale
    with np.errstate(invalid="ignore", over="ignore"):
        far = np.flatnonzero(~(np.abs(raw.astype(float) * scale) < MAX_TIME_NS))
        span = np.flatnonzero(~(np.abs(rel) < MAX_TIME_NS))
    if len(far) or len(span):
        i = int(far[0]) if len(far) else int(span[0])
        what = f"is {float(raw[i]):g} {unit}" if len(far) else f"reaches {rel[i] / 1e9:g} s"
        raise LogError(
            f"time column {key!r}: row {i + 1} {what}, beyond what a log's clock holds (int64 "
            "ns: about ±146 years); check the column and its unit ([time] unit)",
            path=path,
        )
    if unit == "ticks":
        t_ns, absolute = np.round(rel).astype(np.int64), False
    elif un.values.dtype.kind in "iu":
        t_ns = un.values.astype(np.int64) * int(scale)
        absolute = bool(t_ns[0] >= _EPOCH_NS)
    else:
        t_ns = np.round(rel).astype(np.int64)
        absolute = bool(t_ns[0] >= _EPOCH_NS)
    time_map.unit = unit  # type: ignore[assignment]
    if un.modulus is not None and len(un.wraps):
        how = un.why if tmap.wrap == "auto" else "given by [time] wrap"
        r.note(
            f"time counter {key!r} wrapped {len(un.wraps)} time(s) (modulus "
            f"{_modulus_name(un.modulus)} = {un.modulus}: {_in_ms(how, scale)}); unwrapped to "
            "monotonic times (set [time] wrap to change)"
        )
    if len(un.restarts):
        r.note(
            f"time column {key!r} jumped back {len(un.restarts)} time(s) (restarts); each "
            "later segment continues one sample after the previous one"
        )
    _say_long_gap(r, t_ns, key)
    return t_ns, absolute, un


def _in_ms(text: str, scale_ns: float) -> str:
    """The step figures of a modulus explanation (column units) in ms."""

    def ms(m: re.Match[str]) -> str:
        return f"{m.group(1)}{float(m.group(2)) * scale_ns / 1e6:.4g} ms"

    return re.sub(r"(median |make them )([-+0-9.eE]+)", ms, text)


def _say_long_gap(r: _Reading, t_ns: np.ndarray, key: str | None) -> None:
    if len(t_ns) < 3:
        return
    d = np.diff(t_ns)
    i = int(np.argmax(d))
    typical = float(np.median(d[d > 0])) if np.any(d > 0) else 0.0
    if d[i] > 60e9 and d[i] > 1000 * typical:
        r.note(
            f"time column {key!r} jumps forward by {d[i] / 1e9:.6g} s after row {i + 1} (a pause "
            "in the recording, or a bad time value)"
        )


def _time_events(r: _Reading, un: Unwrapped, log_ns: np.ndarray, key: str | None) -> None:
    for i in un.wraps:
        r.events.append(
            (
                int(log_ns[i + 1]),
                "INFO",
                f"import: time counter {key!r} wrapped after row {i + 1} (modulus {un.modulus})",
            )
        )
    for i in un.restarts:
        r.events.append(
            (
                int(log_ns[i + 1]),
                "WARNING",
                f"import: time column {key!r} restarted after row {i + 1}; "
                "later times shifted to continue",
            )
        )


def _wrap_record(un: Unwrapped, time_map: TimeMap) -> TimeWrap:
    """How the time counter's modulus was chosen, for the import metadata."""
    return TimeWrap(
        modulus=un.modulus,
        wraps=int(len(un.wraps)),
        unit=time_map.unit,
        why=un.why,
        candidates_median_step={str(m): v for m, v in un.candidates.items()},
    )


def _field(r: _Reading, sub: Table, cols: _Columns, table: Table) -> np.ndarray:
    """The sensor columns as ``(rows, sensors, 3)`` mT in the sensor frame."""
    n, sensors = len(sub.values), cols.sensors
    flat = np.stack(
        [sub.numeric(p).astype(np.float64) for grp in cols.positions for p in grp], axis=1
    )
    field_mT = flat.reshape(n, len(sensors), 3)
    scale = np.array(
        [
            (s.lsb_mT or r.rig.magnetic.lsb_mT) if s.unit == "LSB" else FIELD_UNIT_MT[s.unit]
            for s in sensors
        ]
    )
    field_mT = field_mT * scale[None, :, None]
    negate = np.array([s.negate_z for s in sensors])
    field_mT[:, negate, 2] *= -1.0
    if n and not np.isfinite(field_mT).any():
        names = ", ".join(table.keys[p] for grp in cols.positions for p in grp)
        raise LogError(
            f"no sensor axis column ({names}) holds a number; check the file, or name the right "
            "columns in a mapping file ([[sensors]])",
            path=r.path,
        )
    return field_mT


def _say_field(r: _Reading, field32: np.ndarray, cols: _Columns) -> None:
    """Notes on what the readings look like: unit, dead sensors, values out of range."""
    live = _say_dead(r, field32, cols)
    finite = np.isfinite(field32)
    # the unit is judged on the live sensors alone: a dead one's zeros say nothing about it
    rows = field32[:, live][finite[:, live].all(-1)] if live.any() else field32[:0, 0]
    if len(rows):
        median = float(np.median(np.linalg.norm(rows.astype(float), axis=-1)))
        if not 0.05 <= median <= 500:
            r.note(
                f"median field magnitude of the live sensors is {median:.4g} mT, far from the "
                "5-35 mT of such joints; check the sensors' unit (set unit in [[sensors]])"
            )
    own = f"{r.rig.magnetic.sensor} {r.rig.magnetic.readout_mode}"
    found = error_values_found(field32, r.rig)
    error = np.logical_or.reduce(list(found.values()))
    for part, mask in found.items():
        if part != own and mask.any():
            r.note(
                f"{int(mask.sum())} readings hold the {part} error value on every axis: flagged "
                f"error_value (the rig says {own}; pass a --rig naming magnetic.sensor and "
                "readout_mode to say which part this is)"
            )
    with np.errstate(invalid="ignore"):
        beyond = int(np.sum(np.any(np.abs(field32) >= r.rig.magnetic.range_mT, axis=-1) & ~error))
    if beyond:
        r.note(
            f"{beyond} sensor readings reach or exceed the sensor's range (±"
            f"{r.rig.magnetic.range_mT:g} mT) and are flagged saturated"
        )
    if r.mapping.sensors is None:
        r.note(
            f"{len(cols.sensors)} sensors: "
            + "; ".join(
                f"s{i}={s.x}/{s.y}/{s.z}" for i, s in zip(cols.ids, cols.sensors, strict=True)
            )
            + " (mT)"
        )


def _say_dead(r: _Reading, field32: np.ndarray, cols: _Columns) -> np.ndarray:
    """Name every dead sensor (0 on every axis in every row with numbers), every sensor that
    reads one constant while others change, and every axis that reads one constant while its
    sensor's other axes change; ``(S,)`` bool: the sensors that read something."""
    n, s, _ = field32.shape
    live = np.ones(s, bool)
    if n < 2:
        return live
    zero, const, axes = [], [], []
    for k in range(s):
        v = field32[:, k]
        ok = np.isfinite(v).all(-1)
        if ok.sum() < 2:
            continue
        v = v[ok]
        still = np.all(v == v[0], axis=0)  # (3,) per axis: one value in every row
        if still.all() and np.all(v[0] == 0):
            zero.append(cols.ids[k])
            live[k] = False
        elif still.all():
            const.append(cols.ids[k])
        elif still.any():
            names = "/".join(a for a, c in zip("xyz", still, strict=True) if c)
            values = "/".join(f"{v[0, i]:g}" for i in range(3) if still[i])
            axes.append(f"sensor {cols.ids[k]}'s {names} axis ({values} mT)")
    if zero:
        r.note(
            f"sensor(s) {zero} read 0 on every axis in every row (dead or not connected); "
            "imported as they are"
        )
    if const and (len(const) < s - len(zero) or not live.any()):
        r.note(
            f"sensor(s) {const} read one value in every row while other sensors change (stuck "
            "or dead); imported as they are"
        )
    elif const:
        r.note(
            f"every live sensor ({const}) reads one value in every row: the joint never moved, "
            "or the sensors are stuck"
        )
    if axes:
        r.note(
            "one value in every row on "
            + "; ".join(axes)
            + " while the sensor's other axes change (a dead axis); imported as it is, calibrate "
            "flags that axis missing"
        )
    return live


def _same_as_previous(a: np.ndarray) -> np.ndarray:
    """Per row: every value equals the row before's (NaN equals NaN); row 0 is False."""
    flat = a.reshape(len(a), -1)
    eq = (flat[1:] == flat[:-1]) | (np.isnan(flat[1:]) & np.isnan(flat[:-1]))
    return np.concatenate([[False], eq.all(axis=1)])


def _row_kinds(
    r: _Reading, field_mT: np.ndarray, gt: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, RowKinds]:
    """``(magnetic rows, ground-truth rows, counts)``: which rows carry a new magnetic reading
    and which a new ground-truth value.

    A recorder that writes a row on every update of either stream (the robot's rviz plugin)
    leaves rows in which only the ground truth changed while the magnetic values repeat the row
    before: tracker updates, not readings. With ``[text] tracker_rows = "auto"`` the layout is
    taken to be that when at least 10 % of rows change only the ground truth and rows changing
    both are at most a quarter as many (the streams update in rows of their own; counted over
    pairs of complete rows); ``true`` / ``false`` decide it.
    """
    n = len(field_mT)
    every = np.ones(n, dtype=bool)
    setting = r.mapping.text.tracker_rows
    if gt is None or n < 2 or setting is False:
        return every, every, RowKinds(layout="every row a reading")
    same_mag = _same_as_previous(field_mT)
    same_gt = _same_as_previous(gt)
    only_gt = same_mag & ~same_gt
    both = ~same_mag & ~same_gt
    both[0] = False
    # the layout is judged on pairs of complete rows (a cut or NaN row changes "everything")
    complete = np.isfinite(field_mT.reshape(n, -1)).all(axis=1) & np.isfinite(gt).all(axis=1)
    pair = complete & np.concatenate([[False], complete[:-1]])
    n_only, n_both = int((only_gt & pair).sum()), int((both & pair).sum())
    many = n_only >= max(5, 0.1 * (n - 1))
    # rows left as readings: those that change the magnetic values or nothing at all (a reading
    # equal to the one before). Where the readings never change (a still joint, dead sensors)
    # nearly every row changes only the ground truth, and the values cannot tell a tracker row
    # from a reading: a layout that would leave almost no readings is not taken.
    readings_left = int((~only_gt & pair).sum())
    enough = readings_left >= max(5, MIN_READING_ROWS_SHARE * n_only)
    separate = setting is True or (many and n_both <= n_only / 4 and enough)
    if not separate:
        if n_only and setting == "auto":
            changed = int((~same_mag & pair).sum())
            why = (
                f"but {n_both} change both it and the magnetic values, so the streams do not "
                "update in rows of their own"
                if many and n_both > n_only / 4
                else f"but only {readings_left} rows would be left as readings (the magnetic "
                f"values change in {changed} rows: a still joint or dead sensors), so the "
                "values cannot tell the streams apart"
                if many
                else "too few to tell whether the streams update in rows of their own"
            )
            r.note(
                f"{n_only} of {n} rows change only the ground truth, {why}; every row is read "
                "as a reading (set [text] tracker_rows = true to read those rows as tracker "
                "updates)"
            )
        return (
            every,
            every,
            RowKinds(layout="every row a reading", only_ground_truth=n_only, both=n_both),
        )
    mag_rows = ~only_gt
    gt_rows = ~same_gt
    gt_rows[0] = True
    return (
        mag_rows,
        gt_rows,
        RowKinds(layout="separate tracker rows", only_ground_truth=n_only, both=n_both),
    )


MIN_READING_ROWS_SHARE = 0.1
"""Rows left as readings, per tracker-only row, below which the rows are not split by stream: a
tracker polled 8 times as often as the readings arrive (250 Hz against 33 Hz, the fastest Vive
polling and the legacy logs' rate) still leaves one in eight."""


def _say_row_kinds(r: _Reading, mag_rows: np.ndarray, t_ns: np.ndarray) -> None:
    """The note on tracker-only rows, with how soon they follow the row before."""
    n, tracker = len(mag_rows), ~mag_rows
    gap = np.diff(t_ns)[tracker[1:]]
    after = (
        f", {float(np.median(gap)) / 1e6:.3g} ms (median) after the row before" if len(gap) else ""
    )
    r.note(
        f"rows carry updates of one stream each: {int(tracker.sum())} of {n} rows change only the "
        f"ground truth{after}, their magnetic values repeating the row before; read as tracker "
        f"updates, not magnetic readings ({int(mag_rows.sum())} readings remain; set [text] "
        "tracker_rows = false to read every row as a reading)"
    )


def _check_reading_times(r: _Reading, t_ns: np.ndarray, key: str | None) -> None:
    """Readings that share a time cannot be told apart later: say so, or stop if all do."""
    if len(t_ns) < 2:
        return
    equal = int(np.sum(np.diff(t_ns) == 0))
    if equal == len(t_ns) - 1:
        raise LogError(
            f"all {len(t_ns)} magnetic readings have the same time (column {key!r}); they cannot "
            "be ordered or spaced: fix the time column, or give [time] rate_hz without a column",
            path=r.path,
        )
    if equal:
        r.note(
            f"{equal} of {len(t_ns)} magnetic readings have the same time as the reading before "
            f"(column {key!r}); later stages keep one reading per time, so those {equal} will "
            "be dropped (give the time column more resolution to keep them)"
        )


def _ground_truth(
    r: _Reading,
    gt: GroundTruthMap,
    arr: np.ndarray,
    times: _Times,
    rows: np.ndarray,
    mapping: Mapping,
) -> JointOrientationBatch:
    """Ground truth from its rows: quaternions normalised, Euler angles in rad within a turn."""
    rig = r.rig
    log_ns, pub_ns = times.log_ns[rows], times.pub_ns[rows]
    if gt.kind == "quaternion":
        quat = arr if gt.order == "xyzw" else arr[:, [1, 2, 3, 0]]
        jo = joint_orientation_from_quat(log_ns, pub_ns, quat, rig.joint.euler)
    else:
        angles = np.deg2rad(arr) if gt.unit == "deg" else arr
        with np.errstate(invalid="ignore"):
            wild = np.any(np.abs(angles) > MAX_ANGLE_RAD, axis=1)
        if wild.any():
            angles = np.where(wild[:, None], np.nan, angles)
            r.note(
                f"{int(wild.sum())} rows have Euler angles beyond a full turn (±360°); not joint "
                f"angles in {gt.unit}, marked invalid (set [ground_truth] unit if they are "
                "in another unit)"
            )
        jo = joint_orientation_from_euler(
            log_ns, pub_ns, angles, gt.convention or rig.joint.euler, rig.joint.euler
        )
    if mapping.ground_truth is None:
        r.note(
            f"ground truth: {gt.kind} columns {' '.join(gt.columns)}"
            + (" (Euler in the rig's convention)" if gt.kind == "euler" else "")
        )
    if not jo.valid.all():
        r.note(
            f"{int((~jo.valid).sum())} rows have no valid ground truth (NaN or not a unit "
            "quaternion)"
        )
    return jo


def _targets(r: _Reading, sub: Table, cols: _Columns, times: _Times) -> TargetBatch | None:
    if cols.targets is None or cols.tg_pos is None:
        return None
    q = np.stack([sub.numeric(p).astype(np.float64) for p in cols.tg_pos], axis=1)
    q = np.deg2rad(q) if cols.targets.unit == "deg" else q
    with np.errstate(invalid="ignore"):
        wild = np.any(np.abs(q) > MAX_ANGLE_RAD, axis=1)
    if wild.any():
        q = np.where(wild[:, None], np.nan, q)
        r.note(
            f"{int(wild.sum())} target rows are beyond a full turn (±360°); not joint angles, "
            "stored as NaN"
        )
    return TargetBatch(times.log_ns, times.pub_ns, q)


def _ignored_columns(
    r: _Reading, table: Table, cols: _Columns, *, position_used: bool = False
) -> list[str]:
    """The columns not imported, said once (a tracker's pose keeps its position: not listed)."""
    lay = cols.lay
    used = (
        {p for grp in cols.positions for p in grp}
        | set(cols.gt_pos or [])
        | set(cols.tg_pos or [])
        | ({cols.t_pos} if cols.t_pos is not None else set())
        | {table.position(x) for x in (lay.stamp, lay.joint_id) if x is not None}
    )
    ignored = [k for i, k in enumerate(table.keys) if i not in used]
    if position_used and lay.position:
        ignored = [k for k in ignored if k not in set(lay.position)]
    if ignored:
        what = []
        if lay.position and set(lay.position) <= set(ignored):
            what.append(f"{' '.join(lay.position)} (a position, not needed)")
        if lay.euler_alternative and set(lay.euler_alternative) <= set(ignored):
            what.append(f"{' '.join(lay.euler_alternative)} (Euler angles; the quaternion is used)")
        rest = [k for k in ignored if k not in set(lay.position) | set(lay.euler_alternative or [])]
        if rest:
            what.append(" ".join(rest[:16]) + (" …" if len(rest) > 16 else ""))
        r.note("columns not imported: " + "; ".join(what))
    return ignored


# ---- the ground truth's frame -------------------------------------------------------------------

TRACKER_RELATIVE_MAX_M = 0.8
"""A tracker pose whose position stays within this distance of its origin (median) is taken to be
relative to a base tracker on the same robot (the two are about an arm's length apart); beyond, to
be in a tracking system's world frame (SteamVR's origin is on the floor, metres from a tracker).
``[truth] frame`` overrides it."""
INSIDE_LIMITS_SHARE = 0.9
"""A quaternion without a position is the joint's orientation when at least this share of its
poses lies within the rig's joint limits (within :data:`LIMITS_TOLERANCE_RAD`); a tracker's pose,
mounting rotations in it, lies mostly outside them. ``[truth] frame`` overrides it."""
LIMITS_TOLERANCE_RAD = 0.1


@dataclass
class TruthFrameInfo:
    """The ground truth's frame, how it was decided, and the tracker positions (if any)."""

    frame: TruthFrame
    why: str
    position_m: np.ndarray | None = None  # (N, 3) per ground-truth row
    static: np.ndarray | None = None  # (N,) bool: a static reference tracker's row


def _positions(sub: Table, cols: _Columns, rows: np.ndarray) -> np.ndarray | None:
    """The ``x y z`` columns beside a quaternion, at the ground-truth rows (None if absent)."""
    names = cols.lay.position
    if len(names) != 3 or cols.gt is None or cols.gt.kind != "quaternion":
        return None
    at = [sub.position(c) for c in names]
    if any(p is None for p in at):
        return None
    return np.stack([sub.numeric(p).astype(np.float64) for p in at], axis=1)[rows]  # type: ignore[arg-type]


def truth_frame_of_text(
    r: _Reading,
    jo: JointOrientationBatch,
    gt: GroundTruthMap,
    position_m: np.ndarray | None,
    mapping: Mapping,
    static: np.ndarray | None = None,
) -> TruthFrameInfo:
    """Which frame the text's ground truth is in (``[truth] frame``, else from the data), said in
    one note: Euler angles are a joint's; a quaternion with a position is a tracker's pose (world
    or relative by its distance from the origin); a bare quaternion is the joint's when its poses
    lie within the joint's limits."""
    given = mapping.truth.frame if mapping.truth is not None else None
    if given is not None:
        why = f"as the mapping's [truth] frame says ({r.map_path})"
    elif static is not None:
        given = "tracker-relative"
        why = "the moving tracker relative to the static one it is interleaved with"
    elif gt.kind == "euler":
        given, why = "joint", "Euler angles are the joint's own angles"
    elif position_m is not None and _moves(position_m):
        dist = np.linalg.norm(position_m, axis=1)
        med = float(np.nanmedian(dist)) if np.isfinite(dist).any() else float("nan")
        given = "tracker-relative" if med <= TRACKER_RELATIVE_MAX_M else "tracker-world"
        why = (
            "a quaternion with a position is a tracker's pose; its position is "
            f"{med:.2f} m from the origin (median), "
            + (
                f"within {TRACKER_RELATIVE_MAX_M} m: relative to a base tracker"
                if given == "tracker-relative"
                else f"beyond {TRACKER_RELATIVE_MAX_M} m: in the tracking system's world frame"
            )
        )
    else:
        inside = _share_inside_limits(r.rig, jo)
        if inside >= INSIDE_LIMITS_SHARE:
            given = "joint"
            why = (
                f"{100 * inside:.0f} % of its poses lie within the joint's limits as the joint's "
                "orientation"
            )
        else:
            given = "tracker-world"
            why = (
                f"only {100 * inside:.0f} % of its poses lie within the joint's limits as the "
                "joint's orientation: a tracker's pose (no position to tell a world frame from a "
                "base tracker's; world assumed)"
            )
    if given == "joint":
        line = (
            f"ground truth frame: joint ({why}); stored on /joint/orientation, so align skips "
            "the mounting calibration (set [truth] frame in a --map file if it is a tracker's "
            "pose)"
        )
    else:
        line = (
            f"ground truth frame: {given} ({why}); stored as the trackers' poses, not as the "
            "joint's orientation: calibrate finds the mounting rotations to the joint's frame "
            "(set [truth] frame in a --map file to change)"
        )
    r.note(line)
    return TruthFrameInfo(given, why, position_m, static)


POSITION_STILL_M = 1e-3
"""A position column that never moves by more than this is no tracker's (a tracker on the moving
link moves with it): filled in, e.g. zeros; the quaternion is then judged by the joint's limits."""


def _moves(position_m: np.ndarray) -> bool:
    finite = position_m[np.isfinite(position_m).all(axis=1)]
    return len(finite) > 1 and float(np.ptp(finite, axis=0).max()) > POSITION_STILL_M


def _share_inside_limits(rig: Rig, jo: JointOrientationBatch) -> float:
    """The share of valid poses within the rig's limits (with a small tolerance)."""
    q = np.asarray(jo.q, float)[np.asarray(jo.valid, bool)]
    if len(q) == 0:
        return 0.0
    return float(np.mean(rig.limits.contains(q, LIMITS_TOLERANCE_RAD)))


def tracker_truth(jo: JointOrientationBatch, frame: TruthFrameInfo) -> TrackerBatch:
    """A tracker-frame ground truth as the trackers' poll: a base at the origin (the base
    tracker, or the world frame itself) and the moving tracker's pose; with interleaved rows,
    the static tracker's newest pose as the base at each of the moving tracker's rows."""
    if frame.static is not None and frame.position_m is not None:
        return _interleaved_trackers(jo, frame.position_m, frame.static)
    n = len(jo.log_time_ns)
    valid = np.asarray(jo.valid, bool)
    quat = np.stack(
        [np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.where(valid[:, None], jo.quat, [0, 0, 0, 1.0])],
        axis=1,
    )
    pos = frame.position_m if frame.position_m is not None else np.zeros((n, 3))
    pos = np.where(np.isfinite(pos), pos, 0.0)
    position = np.stack([np.zeros((n, 3)), pos], axis=1)
    pose_valid = np.stack([np.ones(n, bool), valid], axis=1)
    result = np.where(pose_valid, TRACKING_RUNNING_OK, TRACKING_RUNNING_OUT_OF_RANGE).astype(
        np.int32
    )
    return TrackerBatch(
        jo.log_time_ns,
        jo.publish_time_ns,
        position,
        quat,
        pose_valid,
        np.ones((n, 2), bool),
        result,
    )


INTERLEAVED_MIN_SHARE = 0.2
"""A static tracker interleaved with the moving one holds at least this share of the pose rows
(and the moving one as much): the two alternate. ``[truth] interleaved`` overrides detection."""


def interleaved_static_rows(
    r: _Reading, jo: JointOrientationBatch, position_m: np.ndarray | None, mapping: Mapping
) -> np.ndarray | None:
    """The rows of a static reference tracker interleaved with the moving one in the same pose
    columns (no id column), or None. Told apart by the data: the static tracker's rows share one
    pose (position and orientation, within their own noise), the moving tracker never comes near
    its position (two trackers cannot be in one place), and the two alternate through the log.
    Said in one note."""
    want = mapping.truth.interleaved if mapping.truth is not None else "auto"
    if want is False or position_m is None:
        return None
    valid = np.asarray(jo.valid, bool) & np.isfinite(position_m).all(axis=1)
    n = int(valid.sum())
    if n < 20:
        return None
    p = position_m[valid]
    # the modal position on a 1 cm grid: a tracker standing still fills one cell
    cells, inverse, counts = np.unique(
        np.floor(p / 0.01).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    in_mode = inverse.ravel() == int(np.argmax(counts))
    centre = np.median(p[in_mode], axis=0)
    dist = np.linalg.norm(p - centre, axis=1)
    spread = max(float(np.percentile(dist[in_mode], 99)), 1e-4)
    near = dist <= 3 * spread
    q = np.asarray(jo.quat, float)[valid]
    mean_q = Rotation.from_quat(q[near]).mean()
    ang = (Rotation.from_quat(q) * mean_q.inv()).magnitude()
    ang_spread = max(float(np.percentile(ang[near], 99)), 1e-4)
    static = near & (ang <= 3 * ang_spread)
    share = float(static.mean())
    far = float(dist[~static].min()) if (~static).any() else 0.0
    switches = int(np.count_nonzero(np.diff(static.astype(np.int8))))
    found = (
        INTERLEAVED_MIN_SHARE <= share <= 1 - INTERLEAVED_MIN_SHARE
        and far > 10 * spread  # the moving tracker stays clear of the static one's place
        and switches >= INTERLEAVED_MIN_SHARE * n
    )
    if not found and want == "auto":
        return None
    if not found and not 0 < share < 1:
        raise MappingError(
            "[truth] interleaved = true, but no static tracker's pose repeats in the pose "
            "columns; remove the key",
            path=r.map_path,
        )
    out = np.zeros(len(valid), bool)
    out[np.flatnonzero(valid)] = static
    r.note(
        f"ground truth: two trackers interleaved in one pose column group: {int(static.sum())} of "
        f"{n} pose rows are a static tracker's (one pose: position within {1e3 * spread:.1f} mm, "
        f"orientation within {np.degrees(ang_spread):.2f}°; the other tracker never within "
        f"{far:.2f} m of it; {switches} alternations); the moving tracker relative to it is the "
        "ground truth (set [truth] interleaved = false to read one tracker)"
    )
    return out


def _interleaved_trackers(
    jo: JointOrientationBatch, position_m: np.ndarray, static: np.ndarray
) -> TrackerBatch:
    """The moving tracker's rows, each with the static tracker's newest pose as the base."""
    moving = np.flatnonzero(~static)
    st = np.flatnonzero(static)
    k = np.searchsorted(st, moving) - 1
    base = st[np.maximum(k, 0)]  # before the first static row: the first one
    n = len(moving)
    valid = np.asarray(jo.valid, bool)
    quat = np.stack([jo.quat[base], jo.quat[moving]], axis=1)
    quat = np.where(np.isfinite(quat), quat, np.array([0.0, 0.0, 0.0, 1.0]))
    pos = np.where(np.isfinite(position_m), position_m, 0.0)
    position = np.stack([pos[base], pos[moving]], axis=1)
    pose_valid = np.stack([valid[base], valid[moving]], axis=1)
    result = np.where(pose_valid, TRACKING_RUNNING_OK, TRACKING_RUNNING_OUT_OF_RANGE).astype(
        np.int32
    )
    return TrackerBatch(
        jo.log_time_ns[moving],
        jo.publish_time_ns[moving],
        position,
        quat,
        pose_valid,
        np.ones((n, 2), bool),
        result,
    )
