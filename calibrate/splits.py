"""Leakage-free splits of a dataset's rows into train / val / test (and guard rows between).

Three kinds, all deterministic (the same logs give the same labels whatever the argument order or
the number of workers):

* ``contiguous``: per log, blocks in time: train, then val, then test;
* ``interleaved``: per log, blocks of ``block_s`` seconds assigned train / val / test in a fixed
  pattern that spreads each split over the whole log (each block goes to the split furthest
  below its share so far), so val and test cover the workspace instead of extrapolating to its
  last corner; the default for logs shorter than :data:`AUTO_INTERLEAVED_BELOW_S`;
* ``by-log``: whole logs, in content-hash order, to the split furthest below its share.

Within a log, rows within ``guard_s / 2`` of every boundary between two splits are ``guard``, so
any training row and any evaluation row are at least ``guard_s`` apart, at least the longest
model window: no training window can overlap an evaluation window. Blocks are counted over the
data (only blocks that hold rows), so memory follows the rows, never the time span.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from joint_calib.errors import DatasetError

if TYPE_CHECKING:
    import numpy as np

SPLIT_KINDS = ("auto", "contiguous", "interleaved", "by-log")
DEFAULT_FRACTIONS = (0.7, 0.15, 0.15)
DEFAULT_GUARD_S = 1.0
"""Guard gap between blocks of different splits: ≥ the longest model window (the paper's LSTM
sees 5 readings ≈ 77 ms at 65 Hz; sequence models train on windows up to ~1 s)."""
DEFAULT_BLOCK_S = 5.0
"""Interleaved blocks: long enough that the guard rows cost a small share, short enough that a
minute-long log gives every split several blocks across the workspace."""
AUTO_INTERLEAVED_BELOW_S = 180.0
"""``--split auto``: logs shorter than this are interleaved, longer ones contiguous (a long log's
last 15 % still covers much of the workspace; a short one's does not)."""
NAMES = ("train", "val", "test")


def parse_fractions(text: str | Sequence[float]) -> tuple[float, float, float]:
    """``"0.7,0.15,0.15"`` → fractions of train/val/test (must be ≥ 0 and sum to 1)."""
    import numpy as np

    try:
        vals = [float(v) for v in (text.split(",") if isinstance(text, str) else text)]
    except ValueError:
        raise DatasetError(
            f"--fractions {text!r}: expected three numbers like 0.7,0.15,0.15"
        ) from None
    if (
        len(vals) != 3
        or any(not np.isfinite(v) or v < 0 for v in vals)
        or abs(sum(vals) - 1) > 1e-6
    ):
        raise DatasetError(
            f"--fractions {text!r}: expected three non-negative fractions "
            "(train,val,test) summing to 1"
        )
    return vals[0], vals[1], vals[2]


def wanted_splits(fractions: tuple[float, float, float]) -> list[int]:
    return [k for k in range(3) if fractions[k] > 0]


def guard_boundaries(
    t_ns: np.ndarray, which: np.ndarray, edges: np.ndarray, guard_s: float
) -> np.ndarray:
    """Labels with ``guard`` rows within ``guard_s / 2`` of every boundary ``edges[i]`` (ns)
    where ``which`` (0 train, 1 val, 2 test; time-ordered rows) changes between rows i, i+1."""
    import numpy as np

    labels = np.array(NAMES, dtype=object)[which]
    change = np.flatnonzero(which[1:] != which[:-1])
    if len(change) == 0 or guard_s <= 0:
        return labels
    b = np.sort(edges[change].astype(np.float64))
    t = t_ns.astype(np.float64)
    k = np.searchsorted(b, t)
    near = np.minimum(
        np.abs(t - b[np.clip(k - 1, 0, len(b) - 1)]), np.abs(t - b[np.clip(k, 0, len(b) - 1)])
    )
    labels[near < guard_s * 1e9 / 2] = "guard"
    return labels


def split_contiguous(
    t_ns: np.ndarray, fractions: tuple[float, float, float], guard_s: float
) -> np.ndarray:
    """Split labels for one log's rows (time-ordered): train | val | test blocks, in time, with
    ``guard_s`` of ``guard`` rows centred on every boundary where two splits meet."""
    import numpy as np

    n = len(t_ns)
    if n == 0:
        return np.full(0, "train", dtype=object)
    t = t_ns.astype(np.float64)
    t0, span = t[0], t[-1] - t[0]
    ends = t0 + np.cumsum(fractions) * span
    last = max(wanted_splits(fractions))
    ends[last:] = np.inf  # the last non-empty split runs to the end
    which = np.minimum(np.searchsorted(ends, t, side="right"), 2)  # 0 train, 1 val, 2 test
    edge = np.r_[ends[which[:-1]], np.inf] if n > 1 else np.array([np.inf])
    return guard_boundaries(t_ns, which, edge, guard_s)


def interleave_pattern(blocks: int, fractions: tuple[float, float, float]) -> np.ndarray:
    """Split (0, 1, 2) of each of ``blocks`` consecutive blocks: each to the split furthest below
    its share so far (ties to the earlier split), which spreads every split evenly."""
    import numpy as np

    f = np.asarray(fractions, np.float64)
    count = np.zeros(3)
    out = np.empty(blocks, np.int64)
    for i in range(blocks):  # one step per block of seconds, not per row
        k = int(np.argmax(f * (i + 1) - count - 1e-9 * np.arange(3) - (f == 0) * 1e9))
        out[i] = k
        count[k] += 1
    return out


def split_interleaved(
    t_ns: np.ndarray,
    fractions: tuple[float, float, float],
    guard_s: float,
    block_s: float = DEFAULT_BLOCK_S,
) -> np.ndarray:
    """Split labels for one log's rows (time-ordered): blocks of ``block_s`` in a fixed pattern
    (:func:`interleave_pattern`) with ``guard`` rows around every boundary between splits."""
    import numpy as np

    n = len(t_ns)
    if n == 0:
        return np.full(0, "train", dtype=object)
    t = np.asarray(t_ns, np.int64)
    block_ns = max(int(round(block_s * 1e9)), 1)
    block = (t - t[0]) // block_ns  # by data: only the blocks that hold rows get a split
    occupied, rank = np.unique(block, return_inverse=True)
    which = interleave_pattern(len(occupied), fractions)[rank]
    # the boundary between rows i and i+1 is the start of row i+1's block
    edge = np.r_[t[0] + block[1:] * block_ns, 0] if n > 1 else np.zeros(1)
    return guard_boundaries(t, which, edge, guard_s)


def split_by_log(
    shas: list[str], durations: list[float], fractions: tuple[float, float, float]
) -> list[str]:
    """Whole logs to splits: in content-hash order, each log to the split furthest below its share
    (labels in the order the logs were given)."""
    n = len(shas)
    names = ["train", "val", "test"]
    wanted = wanted_splits(fractions)
    check_by_log_count(n, fractions)
    total = float(sum(durations)) or 1.0
    assigned = [0.0, 0.0, 0.0]
    out = [""] * n
    order = sorted(range(n), key=lambda i: shas[i])
    # first give every wanted split one log (the shortest remaining logs go to the smaller splits)
    for i in order:
        empty = [k for k in wanted if assigned[k] == 0 and names[k] not in out]
        remaining = sum(1 for j in order if not out[j])
        if empty and remaining <= len(empty):
            k = empty[0]
        else:
            k = max(wanted, key=lambda k: fractions[k] * total - assigned[k])
        out[i] = names[k]
        assigned[k] += durations[i]
    return out


def check_by_log_count(n_logs: int, fractions: tuple[float, float, float]) -> None:
    """``--split by-log`` needs one log per non-empty split (checked before any work)."""
    wanted = wanted_splits(fractions)
    if n_logs < len(wanted):
        raise DatasetError(
            f"--split by-log needs at least {len(wanted)} logs for the non-zero fractions (got "
            f"{n_logs}); pass more logs or use --split interleaved or contiguous"
        )


def log_split_kind(
    kind: str,
    duration_s: float,
    fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
    block_s: float = DEFAULT_BLOCK_S,
) -> str:
    """The split a log gets under ``kind`` (``auto``: by its duration). A log too short for its
    blocks to reach every non-empty split (10 s of 5 s blocks: both go to train) is contiguous,
    which always gives every split its share."""
    import math

    import numpy as np

    if kind != "auto":
        return kind
    if duration_s >= AUTO_INTERLEAVED_BELOW_S:
        return "contiguous"
    blocks = max(math.ceil(duration_s / max(block_s, 1e-9)), 1)
    reached = set(np.unique(interleave_pattern(blocks, fractions)).tolist())
    return "interleaved" if set(wanted_splits(fractions)) <= reached else "contiguous"


def split_log_rows(
    kind: str,
    t_ns: np.ndarray,
    fractions: tuple[float, float, float],
    guard_s: float,
    block_s: float,
) -> np.ndarray:
    """Labels of one log's rows under a per-log kind (``contiguous`` or ``interleaved``)."""
    if kind == "interleaved":
        return split_interleaved(t_ns, fractions, guard_s, block_s)
    return split_contiguous(t_ns, fractions, guard_s)


RULES = {
    "contiguous": "per log, contiguous blocks in time: train, val, test; rows within guard_s/2 of "
    "a boundary are 'guard'",
    "interleaved": "per log, blocks of block_s assigned train/val/test in a fixed pattern (each "
    "to the split furthest below its share); rows within guard_s/2 of a boundary between splits "
    "are 'guard'",
    "by-log": "whole logs, in sha256 order, to the split furthest below its share",
    "auto": f"per log: interleaved under {AUTO_INTERLEAVED_BELOW_S:g} s where its blocks reach "
    "every split, else contiguous",
}
