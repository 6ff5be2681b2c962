"""From a dataset to model inputs: per-row arrays, stream boundaries, windows and chunks.

Rules every model obeys (and the tests check):

* A *segment* is a run of rows of one episode, one split and consecutive ``frame_index``. Windows
  (LSTM/MLP) and chunks (DVBF) never cross a segment, so they never cross an episode, a split or
  a gap left by dropped readings; guard rows form their own segments and are never used.
* A window enters a loss or a metric only when its *last* row (the row it predicts) has
  ``gt_valid``; a chunk's orientation term is masked by ``gt_valid`` row by row.
* A sensor reading is usable when its ``mag_s{k}_ok`` flag is set and all three axes are finite.
  Normalisation uses the dataset's train-split stats (``meta/stats.json``), never test data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from joint_calib.calibrate.dataset import TARGET_COLUMNS, Dataset, arrays_from_frames
from joint_calib.errors import DatasetError
from joint_calib.rotations import quat_to_matrix

MIN_STD = 1e-3
"""Floor for a normalisation std (mT or rad): a constant feature must not divide by zero."""


@dataclass(frozen=True)
class Normalisation:
    """Per-feature centring and scaling from the train split (stored in the model's config)."""

    mag_mean: np.ndarray  # (S, 3) mT
    mag_std: np.ndarray  # (S, 3) mT
    target_mean: np.ndarray  # (3,) rad
    target_std: np.ndarray  # (3,) rad

    @classmethod
    def from_dataset(cls, ds: Dataset) -> Normalisation:
        s = ds.sensor_count
        stats = ds.stats

        def moments(name: str, required: bool) -> tuple[float, float]:
            st = stats.get(name) or {}
            if not st.get("count"):
                if required:
                    raise DatasetError(
                        f"meta/stats.json: {name} has no usable train-split value; the train split "
                        "needs readings flagged ok (re-run joint-calib align with a longer log)",
                        path=ds.path,
                    )
                return 0.0, 1.0
            return float(st["mean"]), max(float(st["std"]), MIN_STD)

        # a sensor dead through the whole train split (flagged everywhere, e.g. one that reads
        # all zeros) is only ever fed zeroed: it gets (0, 1); at least one sensor must be alive
        alive = [
            all((stats.get(f"mag_s{k}_{a}") or {}).get("count") for a in "xyz") for k in range(s)
        ]
        mag = np.array(
            [[moments(f"mag_s{k}_{a}", not any(alive)) for a in "xyz"] for k in range(s)]
        )
        tgt = np.array([moments(c, False) for c in TARGET_COLUMNS])
        return cls(mag[..., 0], mag[..., 1], tgt[:, 0], tgt[:, 1])

    def to_dict(self) -> dict[str, Any]:
        return {
            k: np.asarray(getattr(self, k)).tolist()
            for k in ("mag_mean", "mag_std", "target_mean", "target_std")
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        return cls(
            *(
                np.asarray(d[k], dtype=np.float64)
                for k in ("mag_mean", "mag_std", "target_mean", "target_std")
            )
        )


@dataclass
class Rows:
    """Arrays over a dataset's rows, sorted by (episode, frame)."""

    field_mT: np.ndarray  # (N, S, 3) float32, NaN where missing
    ok: np.ndarray  # (N, S) bool: flag set and all axes finite
    target: np.ndarray  # (N, 3) float32 rad, NaN where unknown
    rotation: np.ndarray  # (N, 3, 3) float32 ground truth (identity where invalid)
    q: np.ndarray  # (N, 3) float64 ground-truth angles
    gt_valid: np.ndarray  # (N,) bool
    episode: np.ndarray  # (N,) int
    frame: np.ndarray  # (N,) int
    time_ns: np.ndarray  # (N,) int64
    timestamp: np.ndarray  # (N,) float64
    split: np.ndarray  # (N,) object
    segment: np.ndarray  # (N,) int, see module docstring

    def __len__(self) -> int:
        return len(self.episode)

    @property
    def sensor_count(self) -> int:
        return self.field_mT.shape[1]

    def take(self, index: np.ndarray) -> Rows:
        """A copy of some rows (segment ids kept, so boundaries survive)."""
        return Rows(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})

    def with_field(self, field_mT: np.ndarray, ok: np.ndarray) -> Rows:
        """The same rows with other readings (used to inject corruption)."""
        out = Rows(**{k: getattr(self, k) for k in self.__dataclass_fields__})
        out.field_mT = field_mT.astype(np.float32)
        out.ok = ok & np.isfinite(field_mT).all(axis=-1)
        return out


def segment_ids(episode: np.ndarray, split: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Number contiguous runs of (episode, split) with consecutive frame indices: 0, 1, 2, …"""
    n = len(episode)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    new = np.ones(n, dtype=bool)
    new[1:] = (episode[1:] != episode[:-1]) | (split[1:] != split[:-1]) | (np.diff(frame) != 1)
    return np.cumsum(new) - 1


def stream_ids(episode: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Like :func:`segment_ids` but ignoring splits: a robot's stream breaks only at gaps."""
    return segment_ids(episode, np.zeros(len(episode), dtype=np.int8), frame)


def position_in_run(ids: np.ndarray) -> np.ndarray:
    """Index of each row within its run (``ids`` non-decreasing)."""
    n = len(ids)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    run_start = np.repeat(starts, np.diff(np.r_[starts, n]))
    return np.arange(n) - run_start


def rows_from_frames(frames: pd.DataFrame, sensor_count: int) -> Rows:
    """Build :class:`Rows` from dataset frames (any subset of rows; sorted here), through the
    dataset's own arrays mapping (:func:`joint_calib.calibrate.dataset.arrays_from_frames`)."""
    frames = frames.sort_values(["episode_index", "frame_index"], kind="stable")
    a = arrays_from_frames(frames, sensor_count)
    n = len(a)
    field_mT = np.asarray(a.field_mT, np.float32)
    ok = np.asarray(a.ok, bool) & np.isfinite(field_mT).all(axis=-1)
    quat = np.asarray(a.quat, np.float64)
    good = (
        np.asarray(a.gt_valid, bool)
        & np.isfinite(quat).all(axis=1)
        & (np.linalg.norm(np.nan_to_num(quat), axis=1) > 0.5)
    )
    rotation = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    if good.any():
        rotation[good] = quat_to_matrix(quat[good])
    episode = np.asarray(a.episode, np.int64)
    frame = np.asarray(a.frame, np.int64)
    split = np.asarray(a.split, object)
    return Rows(
        field_mT=field_mT,
        ok=ok,
        target=np.asarray(a.target, np.float32),
        rotation=rotation.astype(np.float32),
        q=np.asarray(a.q, np.float64),
        gt_valid=good,
        episode=episode,
        frame=frame,
        time_ns=np.asarray(a.time_ns, np.int64),
        timestamp=np.asarray(a.timestamp, np.float64),
        split=split,
        segment=segment_ids(episode, split, frame),
    )


def rows_from_dataset(ds: Dataset) -> Rows:
    return rows_from_frames(ds.frames, ds.sensor_count)


def window_ends(rows: Rows, split: str, window: int) -> np.ndarray:
    """Rows that end a full window inside one segment of ``split`` and whose gt is valid.

    The window of end ``t`` is rows ``t-window+1 … t``; see :func:`window_index`.
    """
    pos = position_in_run(rows.segment)
    keep = (rows.split == split) & rows.gt_valid & (pos >= window - 1)
    return np.flatnonzero(keep)


def window_index(ends: np.ndarray, window: int) -> np.ndarray:
    """``(M, window)`` row indices of the windows ending at ``ends`` (oldest first)."""
    return ends[:, None] + np.arange(-window + 1, 1)[None, :]


def chunk_starts(rows: Rows, split: str, length: int, rng: np.random.Generator) -> np.ndarray:
    """Starts of non-overlapping chunks of ``length`` rows inside segments of ``split``.

    Each segment gets a random offset so successive epochs see different cuts.
    """
    seg = rows.segment
    starts_all = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    ends_all = np.r_[starts_all[1:], len(seg)]
    out = []
    for a, b in zip(starts_all, ends_all, strict=True):  # one iteration per segment, not per row
        if rows.split[a] != split or b - a < length:
            continue
        offset = int(rng.integers(0, (b - a) % length + 1))
        out.append(np.arange(a + offset, b - length + 1, length))
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def segments_of(rows: Rows, split: str | None = None) -> list[tuple[int, int]]:
    """``(start, stop)`` row ranges of the segments (of one split, or all)."""
    seg = rows.segment
    if len(seg) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    stops = np.r_[starts[1:], len(seg)]
    return [
        (int(a), int(b))
        for a, b in zip(starts, stops, strict=True)
        if split is None or rows.split[a] == split
    ]
