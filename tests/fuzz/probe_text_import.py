"""Text logs, generated and mutated: ``joint-calib import`` must read what was written or refuse.

Each case is one text log in a style the robot's tools wrote (the rviz plugin's ``time q.x …
magnet.x …`` with a wrapping nanosecond counter, with or without tracker-only rows in between;
the training script's ``qx qy qz qw mx0 …``; a CSV with ``t_ms`` and Euler angles), whose every
value is known, then one mutation: of its values (times of 1e300, all or some times equal,
angles of 1e300 rad, fields of 1e300 mT, NaN), of its shape (a header glued to the first row,
one name too many or too few, 257 sensor groups, ragged or truncated rows, other delimiters,
CRLF, thousands of columns) or of its bytes (flips, NUL bytes, garbage lines, empty files).
``joint-calib import FILE -o OUT`` runs on it in this process:

* exit 2 with one ``error:`` line: ``clean_error``;
* exit 0, and the log holds the rows that were written, values exact (float32): ``ok``, with
  the fraction of readings not imported as ``data lost``; rows the mutation touched may differ;
* a traceback, a hang, or a log with changed or invented values, a different sensor count,
  times out of order, or readings lost without a ``note:`` saying why: counted against the code.

Run a campaign: ``python -m tests.fuzz.campaign probe_text_import --inputs 500``.
"""

from __future__ import annotations

import os
import random
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tests.fuzz.campaign import Outcome, Probe, run_cli

MTIME_NS = 1_712_000_000_000_000_000
STYLES = ("rviz", "alternating", "training", "csv")
# words a note uses when readings do not all come through (said, so not silent)
LOSS_WORDS = (
    "skipped",
    "fewer columns",
    "same time",
    "tracker updates",
    "jumped back",
    "not a number",
    "dropped",
    "beyond",
    "missing",
    "NaN",
)


@dataclass
class Written:
    """A text log as generated: its lines and, per data line, the magnetic values it carries."""

    style: str
    header: str
    rows: list[list[str]]  # data lines, as tokens
    field: np.ndarray  # (rows, S, 3) float32 values written per line
    magnetic: np.ndarray  # (rows,) bool: the line carries a new reading
    sep: str = " "
    end: str = "\n"

    @property
    def sensors(self) -> int:
        return self.field.shape[1]

    def text(self) -> str:
        return self.header + self.end + "".join(self.sep.join(r) + self.end for r in self.rows)


@dataclass
class Case:
    label: str
    data: bytes
    written: Written
    touched: set[int] = field(default_factory=set)  # data lines the mutation changed
    # the mutation may legitimately cost readings (a note must say so)
    may_lose: bool = False


def _fmt(v: float) -> str:
    return repr(float(v))


def generate(rng: np.random.Generator, style: str) -> Written:
    """A small, valid log of ``style`` with known values."""
    n = int(rng.integers(30, 120))
    s = int(rng.integers(1, 5))
    field = np.round(rng.normal(0, 20, (n, s, 3)), 2).astype(np.float32)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    magnetic = np.ones(n, bool)
    if style == "alternating":
        # every other line a tracker update: new pose, the magnetic values of the line before
        magnetic[1::2] = False
        field[1::2] = field[0::2][: len(field[1::2])]
        q[0::2][1:] = q[1::2][: len(q[0::2]) - 1]
    t_ns = 1_000_000_000 * int(rng.integers(0, 5)) + np.cumsum(rng.integers(2e6, 4e7, n))
    if style in ("rviz", "alternating"):
        header = "time q.x q.y q.z q.w x y z " + " ".join(["magnet.x magnet.y magnet.z"] * s)
        rows = [
            [str(int(t_ns[i] % 10**9)), *map(_fmt, q[i]), "0", "0", "0"]
            + [_fmt(v) for v in field[i].reshape(-1)]
            for i in range(n)
        ]
        return Written(style, header, rows, field, magnetic)
    if style == "training":
        header = "qx qy qz qw " + " ".join(f"mx{k} my{k} mz{k}" for k in range(s))
        rows = [[*map(_fmt, q[i])] + [_fmt(v) for v in field[i].reshape(-1)] for i in range(n)]
        return Written(style, header, rows, field, magnetic)
    euler = rng.uniform(-1.5, 1.5, (n, 3))
    header = "t_ms," + ",".join(f"m{k}x,m{k}y,m{k}z" for k in range(s)) + ",roll,pitch,yaw"
    rows = [
        [_fmt(t_ns[i] / 1e6)] + [_fmt(v) for v in field[i].reshape(-1)] + list(map(_fmt, euler[i]))
        for i in range(n)
    ]
    return Written(style, header, rows, field, magnetic, sep=",")


# ---- mutations: (written, rng) -> Case ------------------------------------------------------


def _case(w: Written, label: str, text: str | bytes | None = None, **kw: object) -> Case:
    data = (
        (text if text is not None else w.text()).encode() if not isinstance(text, bytes) else text
    )
    return Case(label, data, w, **kw)  # type: ignore[arg-type]


def m_none(w: Written, rng: np.random.Generator) -> Case:
    return _case(w, "as written")


def m_time_huge(w: Written, rng: np.random.Generator) -> Case:
    if w.style == "training":
        return m_value_huge(w, rng)
    i = int(rng.integers(len(w.rows)))
    w.rows[i][0] = rng.choice(["1e300", "-1e300", "9.9e18", "99999999999999999999"])
    return _case(w, "time of 1e300", touched={i}, may_lose=True)


def m_times_equal(w: Written, rng: np.random.Generator) -> Case:
    if w.style == "training":
        return m_none(w, rng)
    every = rng.random() < 0.5
    rows = range(len(w.rows)) if every else rng.choice(len(w.rows), len(w.rows) // 3)
    first = w.rows[0][0]
    for i in rows:
        w.rows[int(i)][0] = first if every else w.rows[max(int(i) - 1, 0)][0]
    return _case(w, "times equal" if every else "some times equal", may_lose=True)


def m_angles_huge(w: Written, rng: np.random.Generator) -> Case:
    i = int(rng.integers(len(w.rows)))
    if w.style == "csv":
        w.rows[i][-1] = rng.choice(["1e300", "-1e300", "inf", "nan"])
    else:
        w.rows[i][1] = rng.choice(["1e300", "-1e300", "inf", "nan"])
    return _case(w, "ground truth of 1e300", touched={i})


def m_value_huge(w: Written, rng: np.random.Generator) -> Case:
    i = int(rng.integers(len(w.rows)))
    first = {"rviz": 8, "alternating": 8, "training": 4, "csv": 1}[w.style]
    k = first + int(rng.integers(3 * w.sensors))
    w.rows[i][k] = rng.choice(["1e300", "-1e300", "nan", "inf", "-0", "1e-300"])
    return _case(
        w, "field of 1e300 / nan", touched={i} | ({i + 1} if i + 1 < len(w.rows) else set())
    )


def m_glued(w: Written, rng: np.random.Generator) -> Case:
    text = w.text()
    first_break = text.index(w.end)
    return _case(
        w, "header glued to the first row", text[:first_break] + text[first_break + len(w.end) :]
    )


def m_header_count(w: Written, rng: np.random.Generator) -> Case:
    names = w.header.split(w.sep)
    if rng.random() < 0.5:
        names.append("extra")
        label = "header names one more"
    else:
        names.pop(int(rng.integers(len(names))))
        label = "header names one fewer"
    w.header = w.sep.join(names)
    return _case(w, label, may_lose=True, touched=set(range(len(w.rows))))


def m_many_groups(w: Written, rng: np.random.Generator) -> Case:
    k = int(rng.choice([257, 300, 1500]))
    header = "time " + " ".join(f"mx{i} my{i} mz{i}" for i in range(k))
    rows = [" ".join(["0"] + ["1.5"] * (3 * k)) for _ in range(5)]
    return _case(w, f"{k} sensor groups", header + "\n" + "\n".join(rows) + "\n", may_lose=True)


def m_ragged(w: Written, rng: np.random.Generator) -> Case:
    rows = set(int(i) for i in rng.choice(len(w.rows), max(1, len(w.rows) // 10)))
    for i in rows:
        cut = int(rng.integers(1, len(w.rows[i])))
        w.rows[i] = w.rows[i][:cut]
    return _case(w, "ragged rows", touched=rows, may_lose=True)


def m_truncated(w: Written, rng: np.random.Generator) -> Case:
    """The file ends inside a line (a recorder killed mid-write)."""
    last = int(rng.integers(len(w.rows)))
    line = w.sep.join(w.rows[last])
    cut = int(rng.integers(0, len(line)))
    w.rows, w.field, w.magnetic = w.rows[:last], w.field[: last + 1], w.magnetic[: last + 1]
    text = w.text() + line[:cut]
    return _case(w, "truncated", text, touched={last}, may_lose=True)


def m_delimiter(w: Written, rng: np.random.Generator) -> Case:
    sep = str(rng.choice(["\t", ",", ";", "  "]))
    if w.style == "csv" and sep in ("\t", "  "):
        sep = ";"
    w.header = w.header.replace(w.sep, sep)
    w.sep = sep
    if rng.random() < 0.3:
        w.end = "\r\n"
    return _case(w, f"delimiter {sep!r}")


def m_bytes(w: Written, rng: np.random.Generator) -> Case:
    """One to three bytes replaced: a flipped digit, a NUL, a line break made or lost."""
    data = bytearray(w.text().encode())
    touched: set[int] = set()
    for _ in range(int(rng.integers(1, 4))):
        at = int(rng.integers(len(data)))
        new = [0, 0xFF, ord("x"), ord("-"), ord("."), ord(" "), ord("\n"), ord("9")]
        data[at] = int(rng.choice(new))
        line = bytes(data[:at]).count(b"\n") - 1  # -1: the header
        touched |= {line, line + 1}  # a line break made or lost touches the next line too
    return _case(w, "bytes flipped", bytes(data), touched=touched, may_lose=True)


def m_garbage_line(w: Written, rng: np.random.Generator) -> Case:
    i = int(rng.integers(len(w.rows)))
    w.rows.insert(i, [str(rng.choice(["abc", "NaN", "--", "#x", "1 2"]))] * len(w.rows[0]))
    w.field = np.insert(w.field, i, np.nan, axis=0)
    w.magnetic = np.insert(w.magnetic, i, True)
    return _case(w, "garbage line", touched={i}, may_lose=True)


def m_empty(w: Written, rng: np.random.Generator) -> Case:
    text = str(rng.choice(["", "\n\n", w.header + "\n", "# only a comment\n", "\x00\x01\x02"]))
    return _case(w, "empty or no rows", text, may_lose=True)


def m_wide(w: Written, rng: np.random.Generator) -> Case:
    header = "time " + " ".join(f"c{i}" for i in range(5000))
    return _case(w, "5000 columns", header + "\n" + " ".join(["1"] * 5001) + "\n", may_lose=True)


def m_duplicate(w: Written, rng: np.random.Generator) -> Case:
    i = int(rng.integers(len(w.rows)))
    w.rows.insert(i, list(w.rows[i]))
    w.field = np.insert(w.field, i, w.field[i], axis=0)
    w.magnetic = np.insert(w.magnetic, i, w.magnetic[i])
    return _case(w, "duplicated line", touched={i, i + 1}, may_lose=True)


def m_swap(w: Written, rng: np.random.Generator) -> Case:
    i = int(rng.integers(len(w.rows) - 1))
    w.rows[i], w.rows[i + 1] = w.rows[i + 1], w.rows[i]
    w.field[[i, i + 1]] = w.field[[i + 1, i]]
    w.magnetic[[i, i + 1]] = w.magnetic[[i + 1, i]]
    return _case(w, "two lines swapped", touched={i, i + 1}, may_lose=True)


MUTATIONS: list[Callable[[Written, np.random.Generator], Case]] = [
    m_none,
    m_time_huge,
    m_times_equal,
    m_angles_huge,
    m_value_huge,
    m_glued,
    m_header_count,
    m_many_groups,
    m_ragged,
    m_truncated,
    m_delimiter,
    m_bytes,
    m_garbage_line,
    m_empty,
    m_wide,
    m_duplicate,
    m_swap,
]


def case(seed: int) -> Case:
    rng = np.random.default_rng(seed)
    style = STYLES[int(rng.integers(len(STYLES)))]
    mutate = MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    if mutate is m_glued and style == "csv":
        style = "training"
    c = mutate(generate(rng, style), rng)
    c.label = f"{style}: {c.label}"
    return c


def cases(seed: int, n: int) -> Iterator[Case]:
    """Every mutation on every style first, then random ones."""
    k = 0
    for mutate in MUTATIONS:
        for style in STYLES:
            if k >= n:
                return
            rng = np.random.default_rng([seed, k])
            c = mutate(
                generate(rng, style if not (mutate is m_glued and style == "csv") else "training"),
                rng,
            )
            c.label = f"{style}: {c.label}"
            k += 1
            yield c
    r = random.Random(seed)
    while k < n:
        k += 1
        yield case(r.getrandbits(32))


# ---- the oracle --------------------------------------------------------------------------------


def _rows(field: np.ndarray) -> Counter:
    """Readings as a multiset of their exact float32 values (NaN as a marker)."""
    flat = np.asarray(field, np.float32).reshape(len(field), -1)
    return Counter(tuple("nan" if np.isnan(v) else float(v) for v in row) for row in flat)


def check(c: Case) -> Outcome:
    from joint_calib.collect.log_format import read_log

    tmp = Path(tempfile.mkdtemp(prefix="fuzz-text-"))
    try:
        src = tmp / "data.log"
        src.write_bytes(c.data)
        os.utime(src, ns=(MTIME_NS, MTIME_NS))
        out = tmp / "out.mcap"
        failed, _, err = run_cli(["import", str(src), "-o", str(out)])
        if failed is not None:
            return failed
        log = read_log(out)
        mag = log.stream("/magnetic")
        return judge(c, mag["field_mT"], mag.log_time_ns, err)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def judge(c: Case, got_field: np.ndarray, got_t: np.ndarray, said: str) -> Outcome:
    """``ok`` or ``silent_wrong`` for an import that claimed success.

    Every imported reading must be one that was written (at most one per line the mutation
    touched may be new, and a reading written once comes in once: tracker rows read as readings
    would bring their magnetic values twice); every untouched reading must come in, unless the
    mutation may cost readings and a note says so.
    """
    w = c.written
    if got_field.shape[1] != w.sensors:
        return Outcome(
            "silent_wrong", f"{c.label}: {got_field.shape[1]} sensors, {w.sensors} written"
        )
    if len(got_t) > 1 and np.any(np.diff(got_t) < 0):
        return Outcome("silent_wrong", f"{c.label}: times out of order")
    touched = np.zeros(len(w.field), bool)
    touched[[i for i in c.touched if 0 <= i < len(w.field)]] = True
    written = _rows(w.field[w.magnetic])
    untouched = _rows(w.field[w.magnetic & ~touched])
    got = _rows(got_field)
    extra = sum((got - written).values())
    # rows read as readings though they may be tracker updates, when the note says so
    if "every row is read as a reading" in said:
        extra -= int((~w.magnetic).sum())
    if extra > len(c.touched):
        return Outcome(
            "silent_wrong",
            f"{c.label}: {extra} readings not written (touched {len(c.touched)} lines)",
        )
    lost = sum((untouched - got).values())
    if lost and not (c.may_lose and any(word in said for word in LOSS_WORDS)):
        return Outcome("silent_wrong", f"{c.label}: {lost} readings lost without a note")
    n_written = int(w.magnetic.sum())
    return Outcome("ok", c.label, lost=max(0.0, 1 - len(got_t) / n_written) if n_written else 0.0)


PROBE = Probe("text import", cases, check, timeout_s=20.0)
