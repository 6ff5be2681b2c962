"""Legacy text logs edited the way lab files get edited: ``joint-calib import`` must read what is
left exactly, or refuse in one line, and never bring in a ground truth that was not written.

The base log is the legacy preset's session written by the project's text-log writer as the
robot's rviz plugin wrote it (rows alternating between magnetic and tracker updates, a nanosecond
counter wrapping at 10^9, the tracker quaternion in the same row). Each case applies one to three
edits (:data:`EDITS`):

* ``crlf``: Windows line ends; ``tabs``: tab-separated columns;
* ``truncated last line``: the file ends inside its last line (a recorder killed mid-write);
* ``zero column``: one sensor axis reads 0 in every row; ``zero sensor``: one sensor's three axes;
* ``header in the middle``: the header line again between two rows (a recorder that restarted
  and appended);
* ``counter wrapping at 2^32``: the time column a free-running µs counter of 32 bits that wraps
  during the session.

* ``interleaved trackers``: a static reference tracker's rows between the moving one's, in the
  same ``q.x … z`` columns and with no id column (each 20 µs after a moving tracker's row, its
  pose constant and metres away; the magnetic rows after it repeat its pose, as the plugin wrote
  every column's latest value). The ground truth must then be the moving tracker's pose
  relative to the static one, at the moving rows only.

The oracle (:func:`judge`): every imported reading is one written (values exact, float32, the
zeroed columns zero), at a time written (relative to the first reading, within 1 µs), none lost
but a cut last line's, said in a note; the duration within 0.1 %; every ground-truth sample at a
written row's time with that row's quaternion (within 0.05°). A refusal is one ``error:`` line.

Run a campaign: ``python -m tests.fuzz.campaign probe_legacy_edits --inputs 200``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from tests.fuzz.campaign import Outcome, Probe, run_cli

DURATION_S = 8.0
SEED = 31
FIRST_SENSOR_COLUMN = 8  # time, q.x q.y q.z q.w, x y z
WRAP_32 = 2**32


@dataclass
class Base:
    """The written log and what went into it."""

    header: str
    rows: list[list[str]]
    row_time_ns: np.ndarray  # (R,) relative to the first row
    magnetic_row: np.ndarray  # (R,) bool
    field: np.ndarray  # (R, S, 3) float32 as written in each row
    quat: np.ndarray  # (R, 4)

    @property
    def sensors(self) -> int:
        return int(self.field.shape[1])


@lru_cache(maxsize=1)
def base() -> Base:
    """The legacy preset's session as the rviz plugin's text (simulated once per process)."""
    from joint_calib.collect.sim import simulate
    from joint_calib.collect.text_log import relative_poses, write_text_log
    from joint_calib.rig import load_rig

    run = simulate(load_rig("sim-roboy-legacy"), SEED, DURATION_S)
    q, p, v = relative_poses(run.trackers)
    tmp = Path(tempfile.mkdtemp(prefix="fuzz-legacy-"))
    try:
        truth = write_text_log(
            run.magnetic, run.trackers.log_time_ns, q, p, v, tmp / "a.log", style="rviz"
        )
        lines = (tmp / "a.log").read_text().splitlines()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    k = np.cumsum(truth.magnetic_row) - 1
    return Base(
        header=lines[0],
        rows=[ln.split() for ln in lines[1:]],
        row_time_ns=truth.row_time_ns - truth.row_time_ns[0],
        magnetic_row=truth.magnetic_row,
        field=np.asarray(truth.field_mT, np.float32)[k],
        quat=np.asarray(truth.quat, np.float64),
    )


@dataclass
class Case:
    """One edited log: its text and what the import must give."""

    labels: list[str]
    rows: list[list[str]]
    header: str
    field: np.ndarray  # (R, S, 3) expected values per row
    magnetic_row: np.ndarray
    row_time_ns: np.ndarray  # (R,) expected relative times (ns)
    quat: np.ndarray
    time_tolerance_ns: int = 0
    sep: str = " "
    end: str = "\n"
    middle_header_at: int | None = None  # a header line before this data row
    cut_last: int | None = None  # characters of the last line kept
    may_lose_last: bool = False
    notes_needed: list[str] = field(default_factory=list)
    truth_row: np.ndarray | None = None  # (R,) bool: rows a ground truth may be at (None: all)

    @property
    def label(self) -> str:
        return " + ".join(self.labels)

    def text(self) -> bytes:
        lines = [self.sep.join(r) for r in self.rows]
        if self.cut_last is not None:
            lines[-1] = lines[-1][: self.cut_last]
        if self.middle_header_at is not None:
            lines.insert(self.middle_header_at, self.header.replace(" ", self.sep))
        body = self.end.join([self.header.replace(" ", self.sep), *lines])
        return (body + ("" if self.cut_last is not None else self.end)).encode()


def _fresh() -> Case:
    b = base()
    return Case(
        labels=[],
        rows=[list(r) for r in b.rows],
        header=b.header,
        field=b.field.copy(),
        magnetic_row=b.magnetic_row.copy(),
        row_time_ns=b.row_time_ns.copy(),
        quat=b.quat.copy(),
    )


# ---- edits: (case, rng) -> None ------------------------------------------------------------


STATIC_POSITION_M = ("2.1", "0.9", "-1.6")  # the reference tracker, metres from the moving one
STATIC_EULER_DEG = (20.0, -35.0, 60.0)
STATIC_AFTER_NS = 20_000


def e_interleaved_trackers(c: Case, rng: np.random.Generator) -> None:
    """A static tracker's row after every moving tracker's row, in the same pose columns."""
    from scipy.spatial.transform import Rotation

    static = Rotation.from_euler("xyz", STATIC_EULER_DEG, degrees=True)
    pose = [f"{v:.6g}" for v in static.as_quat()] + list(STATIC_POSITION_M)
    rows, field, magnetic, times, quat, truth = [], [], [], [], [], []
    latest: list[str] | None = None  # the pose columns of the newest tracker row
    for i, r in enumerate(c.rows):
        if c.magnetic_row[i]:
            rows.append([r[0], *(latest or r[1:8]), *r[8:]])
        else:
            rows.append(list(r))
        field.append(c.field[i])
        magnetic.append(c.magnetic_row[i])
        times.append(c.row_time_ns[i])
        truth.append(True)  # a reading's row repeats a pose: the first one may be imported
        # the moving tracker's pose seen from the static one, as the import must give it
        quat.append((static.inv() * Rotation.from_quat(c.quat[i])).as_quat())
        if not c.magnetic_row[i]:
            after = c.row_time_ns[i] + STATIC_AFTER_NS
            if i + 1 < len(c.rows) and after >= c.row_time_ns[i + 1]:
                after = (c.row_time_ns[i] + c.row_time_ns[i + 1]) // 2
            stamp = (int(r[0]) + int(after - c.row_time_ns[i])) % 10**9
            rows.append([str(stamp), *pose, *r[8:]])
            field.append(c.field[i])
            magnetic.append(False)
            times.append(after)
            truth.append(False)
            quat.append(np.full(4, np.nan))
            latest = pose
    c.rows, c.field, c.magnetic_row = rows, np.asarray(field), np.asarray(magnetic)
    c.row_time_ns, c.quat, c.truth_row = np.asarray(times), np.asarray(quat), np.asarray(truth)


def e_crlf(c: Case, rng: np.random.Generator) -> None:
    c.end = "\r\n"


def e_tabs(c: Case, rng: np.random.Generator) -> None:
    c.sep = "\t"


def e_truncated_last_line(c: Case, rng: np.random.Generator) -> None:
    line = " ".join(c.rows[-1])
    # cut inside the line, at least before its last value (a line cut at its end is whole)
    c.cut_last = int(rng.integers(1, len(line) - len(c.rows[-1][-1])))
    c.may_lose_last = True
    c.notes_needed.append("truncated, dropped")


def e_zero_column(c: Case, rng: np.random.Generator) -> None:
    k, a = int(rng.integers(c.field.shape[1])), int(rng.integers(3))
    for r in c.rows:
        r[FIRST_SENSOR_COLUMN + 3 * k + a] = "0"
    c.field[:, k, a] = 0.0


def e_zero_sensor(c: Case, rng: np.random.Generator) -> None:
    k = int(rng.integers(c.field.shape[1]))
    for r in c.rows:
        for a in range(3):
            r[FIRST_SENSOR_COLUMN + 3 * k + a] = "0"
    c.field[:, k] = 0.0


def e_header_in_the_middle(c: Case, rng: np.random.Generator) -> None:
    c.middle_header_at = int(rng.integers(len(c.rows) // 4, 3 * len(c.rows) // 4))


def e_counter_wrap_2_32(c: Case, rng: np.random.Generator) -> None:
    """A 32-bit µs counter that wraps a few seconds in (instead of the ns field)."""
    t_us = c.row_time_ns // 1000
    start = WRAP_32 - int(rng.integers(1, int(DURATION_S * 1e6) - 1))
    for r, t in zip(c.rows, t_us, strict=True):
        r[0] = str(int((start + t) % WRAP_32))
    c.row_time_ns = t_us * 1000
    c.time_tolerance_ns = 1000


EDITS: dict[str, Callable[[Case, np.random.Generator], None]] = {
    "interleaved trackers": e_interleaved_trackers,  # first: the edits below see its rows
    "crlf": e_crlf,
    "tabs": e_tabs,
    "truncated last line": e_truncated_last_line,
    "zero column": e_zero_column,
    "zero sensor": e_zero_sensor,
    "header in the middle": e_header_in_the_middle,
    "counter wrapping at 2^32": e_counter_wrap_2_32,
}


def case(seed: int, names: list[str] | None = None) -> Case:
    rng = np.random.default_rng([seed, 0x1E6A])
    if names is None:
        k = int(rng.integers(1, 4))
        names = sorted(rng.choice(list(EDITS), k, replace=False).tolist(), key=list(EDITS).index)
    c = _fresh()
    for name in names:
        EDITS[name](c, rng)
        c.labels.append(name)
    return c


def cases(seed: int, n: int) -> Iterator[Case]:
    """Each edit alone first, then random combinations of one to three."""
    for i, name in enumerate(list(EDITS)[:n]):
        yield case(seed + i, [name])
    for i in range(max(0, n - len(EDITS))):
        yield case(seed + 1000 + i)


# ---- the oracle ------------------------------------------------------------------------------

TALLY: dict[str, Counter[str]] = defaultdict(Counter)


def check(c: Case) -> Outcome:
    from joint_calib.collect.log_format import read_log

    tmp = Path(tempfile.mkdtemp(prefix="fuzz-legacy-"))
    try:
        src = tmp / "data.log"
        src.write_bytes(c.text())
        os.utime(src, ns=(1_712_000_000_000_000_000,) * 2)
        out = tmp / "out.mcap"
        failed, _, err = run_cli(["import", str(src), "-o", str(out)])
        if failed is None:
            log = read_log(out)
            # the text's quaternion is a tracker's pose: imported as the trackers' (a base at
            # the origin), the joint's frame only when it is the joint's
            mag = log.stream("/magnetic")
            jo = log.streams.get("/joint/orientation") or log.streams.get("/tracker/relative")
            outcome = judge(
                c,
                mag["field_mT"],
                mag.log_time_ns,
                None if jo is None else jo.log_time_ns,
                None if jo is None else jo["quat"],
                err,
            )
        else:
            outcome = failed
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for label in c.labels:
        TALLY[label][outcome.kind] += 1
    return outcome


def _match(got: np.ndarray, want: np.ndarray, tol: int) -> np.ndarray:
    """Index into ``want`` (sorted) of each ``got`` time, -1 where none is within ``tol``."""
    i = np.clip(np.searchsorted(want, got), 1, len(want) - 1)
    left, right = want[i - 1], want[i]
    j = np.where(np.abs(got - left) <= np.abs(right - got), i - 1, i)
    return np.where(np.abs(want[j] - got) <= tol, j, -1)


def judge(
    c: Case,
    field_mT: np.ndarray,
    t_ns: np.ndarray,
    jo_t: np.ndarray | None,
    jo_quat: np.ndarray | None,
    said: str,
) -> Outcome:
    """``ok`` or ``silent_wrong`` (see the module docstring)."""
    from scipy.spatial.transform import Rotation

    mag = np.flatnonzero(c.magnetic_row)
    if c.may_lose_last and c.magnetic_row[-1]:
        mag = mag[:-1]
    if field_mT.shape[1] != c.field.shape[1]:
        return Outcome("silent_wrong", f"{c.label}: {field_mT.shape[1]} sensors")
    lost = len(mag) - len(t_ns)
    if lost < 0 or lost > (1 if c.may_lose_last else 0):
        return Outcome("silent_wrong", f"{c.label}: {len(t_ns)} readings, {len(mag)} written")
    for words in c.notes_needed:
        if lost and words not in said:
            return Outcome("silent_wrong", f"{c.label}: a reading lost without {words!r}")
    want_t = c.row_time_ns[mag]
    rel = np.asarray(t_ns, np.int64) - int(t_ns[0])
    at = _match(rel, want_t - want_t[0], c.time_tolerance_ns)
    if np.any(at < 0):
        i = int(np.flatnonzero(at < 0)[0])
        return Outcome("silent_wrong", f"{c.label}: reading {i} at a time not written")
    if not np.array_equal(field_mT, c.field[mag][at]):
        return Outcome("silent_wrong", f"{c.label}: readings' values differ from those written")
    duration = float(want_t[-1] - want_t[0])
    if abs(float(rel[-1]) - duration) > 1e-3 * duration + c.time_tolerance_ns:
        return Outcome(
            "silent_wrong", f"{c.label}: duration {rel[-1] / 1e9:g} s, {duration / 1e9:g}"
        )
    if jo_t is None or jo_quat is None or len(jo_t) == 0:
        return Outcome("silent_wrong", f"{c.label}: no ground truth imported")
    rows_t = c.row_time_ns - c.row_time_ns[mag[0]]
    j = _match(np.asarray(jo_t, np.int64) - int(t_ns[0]), rows_t, c.time_tolerance_ns)
    if np.any(j < 0):
        return Outcome("silent_wrong", f"{c.label}: ground truth at a time no row has")
    if c.truth_row is not None and not c.truth_row[j].all():
        return Outcome("silent_wrong", f"{c.label}: ground truth at a static tracker's row")
    err = np.degrees(
        (Rotation.from_quat(jo_quat).inv() * Rotation.from_quat(c.quat[j])).magnitude()
    )
    if not np.all(err <= 0.05):  # (NaN: a row that has no ground truth)
        return Outcome(
            "silent_wrong", f"{c.label}: ground truth {err.max():.3g}° from the row's quaternion"
        )
    return Outcome("ok", c.label, lost=max(0.0, lost / len(mag)))


def tally_table() -> str:
    """The per-edit counts of a run (every case counts for each of its edits)."""
    kinds = ("ok", "clean_error", "traceback", "hang", "silent_wrong")
    rows = ["| edit | cases | " + " | ".join(kinds) + " |", "|" + "---|" * (2 + len(kinds))]
    for name in EDITS:
        t = TALLY.get(name, Counter())
        rows.append(
            f"| {name} | {sum(t.values())} | " + " | ".join(str(t[k]) for k in kinds) + " |"
        )
    return "\n".join(rows)


PROBE = Probe("legacy text edits", cases, check, timeout_s=30.0, summary=tally_table)
