"""Column helpers: every bulk stream goes to Rerun through ``send_columns``, never row by row.

Two timelines index every time-varying entity:

* ``log_time`` — the log's clock (host receive time, ns since the epoch) as a timestamp; for
  datasets and predictions, their ``time_ns`` (the corrected common clock).
* ``frame`` — the magnetic sample number (in time order over the whole log or dataset); any other
  stream's row gets the number of the latest magnetic sample at or before it, so scrubbing by
  frame lines everything up with the sensor readings.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

TIMELINE_TIME = "log_time"
TIMELINE_FRAME = "frame"

AXIS_COLORS = [(230, 80, 80), (80, 200, 90), (90, 140, 255)]  # x, y, z
MAGNITUDE_COLOR = (235, 235, 235)
FAULT_COLOR = (255, 40, 40)
INJECTED_COLOR = (255, 160, 0)
TARGET_COLOR = (150, 150, 150)
TRUTH_COLOR = (80, 200, 90)
TRACKERS_COLOR = (200, 120, 255)
PREDICTED_COLOR = (80, 220, 255)


@dataclass
class FrameIndex:
    """Maps times to the magnetic sample number (the ``frame`` timeline).

    A window of a longer log holds its own magnetic samples in ``reference_ns`` and counts the
    earlier ones in ``before``; ``no_samples`` says whether the whole source has none (then a
    stream's frame is its row number), which an empty window cannot tell.
    """

    reference_ns: np.ndarray  # sorted magnetic sample times
    before: int = 0  # magnetic samples before the first of reference_ns
    no_samples: bool | None = None  # None: the source has none if reference_ns is empty

    def frames(self, time_ns: np.ndarray, first_row: int = 0) -> np.ndarray:
        none = len(self.reference_ns) == 0 if self.no_samples is None else self.no_samples
        if none:
            return np.arange(first_row, first_row + len(time_ns), dtype=np.int64)
        idx = (
            np.searchsorted(self.reference_ns, np.asarray(time_ns, dtype=np.int64), side="right")
            - 1
            + self.before
        )
        return np.clip(idx, 0, None).astype(np.int64)


@dataclass
class Sender:
    """Wraps a recording: sends columns on both timelines and counts the rows per entity.

    A stream may come in pieces (a log read window by window): a state lane then goes on from
    its last label, the frame numbers go on from the rows sent, and (with ``once``) a static
    archetype is sent once per entity, not once per piece.
    """

    rec: rr.RecordingStream
    frames: FrameIndex
    rows: dict[str, int] = field(default_factory=dict)
    last_state: dict[str, str] = field(default_factory=dict)
    once: bool = False
    statics: set[tuple[str, str]] = field(default_factory=set)

    def indexes(
        self, time_ns: np.ndarray, frames: np.ndarray | None = None, first_row: int = 0
    ) -> list[rr.TimeColumn]:
        t = np.asarray(time_ns, dtype=np.int64)
        return [
            rr.TimeColumn(TIMELINE_TIME, timestamp=t.view("datetime64[ns]")),
            rr.TimeColumn(
                TIMELINE_FRAME,
                sequence=self.frames.frames(t, first_row) if frames is None else frames,
            ),
        ]

    def send(
        self,
        entity: str,
        time_ns: np.ndarray,
        columns: rr.ComponentColumnList | Sequence,
        *,
        frames: np.ndarray | None = None,
    ) -> None:
        """``frames``: the rows' frame numbers where they were worked out earlier (rows kept
        from earlier windows), else from :attr:`frames`."""
        n = len(time_ns)
        if n == 0:
            return
        first = self.rows.get(entity, 0)
        self.rec.send_columns(entity, indexes=self.indexes(time_ns, frames, first), columns=columns)
        self.rows[entity] = first + n

    def scalars(
        self,
        entity: str,
        time_ns: np.ndarray,
        values: np.ndarray,
        *,
        frames: np.ndarray | None = None,
    ) -> None:
        """``values`` is ``(N,)`` or ``(N, K)``: K series drawn in one plot entity."""
        v = np.asarray(values, dtype=np.float64)
        self.send(entity, time_ns, rr.Scalars.columns(scalars=v), frames=frames)

    def states(self, entity: str, time_ns: np.ndarray, labels: np.ndarray) -> None:
        """A state lane: only the rows where the label changes are sent (run-length)."""
        labels = np.asarray(labels).astype(str)
        if len(labels) == 0:
            return
        change = np.ones(len(labels), dtype=bool)
        change[1:] = labels[1:] != labels[:-1]
        if entity in self.last_state:
            change[0] = labels[0] != self.last_state[entity]
        self.last_state[entity] = str(labels[-1])
        self.send(entity, np.asarray(time_ns)[change], rr.StateChange.columns(state=labels[change]))

    def static(self, entity: str, archetype: rr.AsComponents) -> None:
        key = (entity, type(archetype).__name__)
        if self.once and key in self.statics:
            return
        self.statics.add(key)
        self.rec.log(entity, archetype, static=True)


def state_changes(labels: np.ndarray) -> int:
    """How many rows :meth:`Sender.states` sends for ``labels`` (tests and summaries)."""
    labels = np.asarray(labels).astype(str)
    return 0 if len(labels) == 0 else int(1 + np.count_nonzero(labels[1:] != labels[:-1]))


def magnitude(field_mT: np.ndarray) -> np.ndarray:
    """|B| per sample (NaN where any axis is missing)."""
    return np.sqrt(np.sum(np.asarray(field_mT, dtype=np.float64) ** 2, axis=-1))


def safe_quats(quat: np.ndarray) -> np.ndarray:
    """Unit quaternions; zero or non-finite ones (an invalid pose) become the identity."""
    q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    bad = ~np.isfinite(norm[:, 0]) | (norm[:, 0] < 1e-9)
    out = np.where(
        bad[:, None], np.array([0.0, 0.0, 0.0, 1.0]), q / np.where(bad[:, None], 1.0, norm)
    )
    return out


def robust_range(
    values: np.ndarray, good: np.ndarray, pad: float = 0.1
) -> tuple[float, float] | None:
    """A plot range that fits the good samples (0.1–99.9 percentile, padded), or ``None``.

    Error values (−266.24 mT on every axis) and spikes would otherwise stretch a sensor's plot
    so far that the 5–35 mT signal turns flat; they stay visible as fault markers on the rail.
    """
    v = np.asarray(values, dtype=np.float64)[np.asarray(good, bool)]
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    lo, hi = np.percentile(v, [0.1, 99.9])
    span = max(hi - lo, 1e-3)
    return float(lo - pad * span), float(hi + pad * span)


def on_rail(values: np.ndarray, rail: float | None) -> np.ndarray:
    """Marker heights: the value, but off-range or missing values sit on the plot's top rail."""
    v = np.asarray(values, dtype=np.float64)
    if rail is None:
        return np.nan_to_num(v, nan=0.0)
    return np.where(np.isfinite(v) & (v <= rail), v, rail)
