"""The dataset format: what ``joint-calib align`` writes and every later stage reads.

A dataset is a directory::

    DATASET/
      data/part-00000.parquet   one row per magnetic sample (one file per source log)
      data/part-00001.parquet
      meta/info.json            self-description (format version, rig, features, sources, splits,
                                what cleaning learned per sensor, and a manifest of every file)
      meta/stats.json           per-feature min/max/mean/std/count on the *train* split only

It is written whole: into a hidden sibling folder that is renamed into place when complete, so a
reader sees the old dataset or the new one, never a mix. ``meta/info.json`` lists every file with
its size and sha256; a reader refuses a dataset whose files do not match (one line).

Columns (one row per magnetic sample, the model's input as it arrives on the robot):

================== ======== ===== ===========================================================
column             dtype    unit  meaning
================== ======== ===== ===========================================================
episode_index      int32          contiguous stretch of one log (episodes break at long gaps)
frame_index        int64          sample number within the episode
time_ns            int64    ns    sample time on the corrected common clock
timestamp          float64  s     seconds from the episode's first sample
split              string         "train" | "val" | "test" | "guard" (guard rows: no split)
mag_s{k}_x/_y/_z   float32  mT    sensor k's field in its own frame; NaN where missing
mag_s{k}_ok        bool           False where the sample is flagged (spike, frozen, error…)
target_q0..2       float64  rad   commanded joint targets (NaN if unknown)
q0..q2             float64  rad   ground-truth joint angles, rig's Euler convention
quat_x..quat_w     float64        ground-truth joint orientation (x, y, z, w)
gt_valid           bool           ground truth trustworthy at this sample
================== ======== ===== ===========================================================

This module owns those names and the mapping between the frames and arrays
(:class:`DatasetArrays`, :func:`frames_from_arrays`, :func:`arrays_from_frames`); other code builds
and reads rows through it. Readable with nothing but pandas::

    import pandas as pd, json
    frames = pd.read_parquet("DATASET/data")
    info = json.load(open("DATASET/meta/info.json"))

Format versions: 2 adds the file manifest and the per-sensor cleaning figures to ``info.json``;
a version-1 dataset is read as is (migrated in memory: no manifest to check, the rig's sensor
step as its figures). A newer version is refused with one line naming both versions.
"""

from __future__ import annotations

import hashlib
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import ValidationError

from joint_calib.errors import DatasetError, UserError, validation_line
from joint_calib.files import atomic_output, dumps_json, load_json
from joint_calib.versions import migrate

from .dataset_info import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MIGRATIONS,
    READS_VERSIONS,
    Column,
    DatasetInfo,
    ManifestEntry,
    RowCounts,
)

if TYPE_CHECKING:
    import pandas as pd

    from .cleaning import SensorFigures

# pandas (~0.2 s to import) is loaded where frames are made: ``align`` builds, checks and writes
# its rows as arrays (pyarrow straight from numpy) and never needs it

SPLITS = ("train", "val", "test", "guard")

ANGLE_COLUMNS = ["q0", "q1", "q2"]
TARGET_COLUMNS = ["target_q0", "target_q1", "target_q2"]
QUAT_COLUMNS = ["quat_x", "quat_y", "quat_z", "quat_w"]
INDEX_COLUMNS = ["episode_index", "frame_index", "time_ns", "timestamp", "split"]
LOG_INDEX_COLUMN = "log_index"

_MAG_RE = re.compile(r"^mag_s(\d+)_(x|y|z|ok)$")
MAX_INFO_BYTES = 64 << 20  # info.json of a dataset of thousands of logs is a few MB


def mag_columns(sensor_count: int) -> list[str]:
    """The ordered magnetic feature columns: ``mag_s0_x, mag_s0_y, mag_s0_z, mag_s1_x, …``."""
    return [f"mag_s{k}_{a}" for k in range(sensor_count) for a in "xyz"]


def mag_ok_columns(sensor_count: int) -> list[str]:
    """The per-sensor flag columns ``mag_s{k}_ok`` in sensor order."""
    return [f"mag_s{k}_ok" for k in range(sensor_count)]


def column_schema(sensor_count: int) -> list[tuple[str, str, str]]:
    """``(name, dtype, unit)`` of every column, in the order they are written."""
    cols: list[tuple[str, str, str]] = [
        ("episode_index", "int32", ""),
        ("frame_index", "int64", ""),
        ("time_ns", "int64", "ns"),
        ("timestamp", "float64", "s"),
        ("split", "string", ""),
    ]
    for k in range(sensor_count):
        cols += [(f"mag_s{k}_{a}", "float32", "mT") for a in "xyz"]
        cols.append((f"mag_s{k}_ok", "bool", ""))
    cols += [(c, "float64", "rad") for c in TARGET_COLUMNS]
    cols += [(c, "float64", "rad") for c in ANGLE_COLUMNS]
    cols += [(c, "float64", "") for c in QUAT_COLUMNS]
    cols.append(("gt_valid", "bool", ""))
    return cols


def feature_list(sensor_count: int) -> list[Column]:
    """The ``features`` entry of info.json: name, dtype and unit of every column."""
    return [Column(name=n, dtype=d, unit=u) for n, d, u in column_schema(sensor_count)]


def infer_sensor_count(columns: Any) -> int:
    """Number of sensors from the ``mag_s{k}_*`` column names (0 if none)."""
    ks = {int(m.group(1)) for c in columns if (m := _MAG_RE.match(str(c)))}
    return max(ks) + 1 if ks else 0


# ---- arrays <-> frames ------------------------------------------------------------------------


@dataclass
class DatasetArrays:
    """A dataset's rows as arrays, one row per magnetic reading (the columns of the module table).

    ``frame`` and ``timestamp`` may be left ``None``: :func:`frames_from_arrays` derives them from
    ``episode`` and ``time_ns`` (rows must then be in time order within each episode).
    """

    episode: np.ndarray  # (N,) int
    time_ns: np.ndarray  # (N,) int64
    split: np.ndarray  # (N,) str: train / val / test / guard
    field_mT: np.ndarray  # (N, S, 3)
    ok: np.ndarray  # (N, S) bool
    target: np.ndarray  # (N, 3) rad, NaN if unknown
    q: np.ndarray  # (N, 3) rad
    quat: np.ndarray  # (N, 4) x, y, z, w
    gt_valid: np.ndarray  # (N,) bool
    frame: np.ndarray | None = None  # (N,) int64
    timestamp: np.ndarray | None = None  # (N,) float64 s
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. log_index

    def __len__(self) -> int:
        return len(self.time_ns)

    @property
    def sensor_count(self) -> int:
        return int(np.shape(self.field_mT)[1])

    def take(self, index: np.ndarray) -> DatasetArrays:
        """A subset of the rows (a boolean mask or indices)."""

        def pick(v: np.ndarray) -> np.ndarray:
            return np.asarray(v)[index]

        return DatasetArrays(
            episode=pick(self.episode),
            time_ns=pick(self.time_ns),
            split=pick(self.split),
            field_mT=pick(self.field_mT),
            ok=pick(self.ok),
            target=pick(self.target),
            q=pick(self.q),
            quat=pick(self.quat),
            gt_valid=pick(self.gt_valid),
            frame=None if self.frame is None else pick(self.frame),
            timestamp=None if self.timestamp is None else pick(self.timestamp),
            extra={k: pick(v) for k, v in self.extra.items()},
        )


def frames_from_arrays(a: DatasetArrays) -> pd.DataFrame:
    """The dataset frame of some rows, in the contract's column order (extra columns after)."""
    import pandas as pd

    return pd.DataFrame(array_columns(a))


def array_columns(a: DatasetArrays) -> dict[str, np.ndarray]:
    """The columns of :func:`frames_from_arrays` as numpy arrays, by name, in the same order."""
    from .readings import episode_frames, episode_timestamp

    n, s = len(a), a.sensor_count
    episode = np.asarray(a.episode, np.int32)
    time_ns = np.asarray(a.time_ns, np.int64)
    field_mT = np.asarray(a.field_mT).reshape(n, s, 3)
    ok = np.asarray(a.ok, bool).reshape(n, s)
    cols: dict[str, Any] = {
        "episode_index": episode,
        "frame_index": episode_frames(episode) if a.frame is None else np.asarray(a.frame),
        "time_ns": time_ns,
        "timestamp": episode_timestamp(episode, time_ns)
        if a.timestamp is None
        else np.asarray(a.timestamp, np.float64),
        "split": np.asarray(a.split, dtype=object),
    }
    for k in range(s):
        for i, axis in enumerate("xyz"):
            cols[f"mag_s{k}_{axis}"] = field_mT[:, k, i].astype(np.float32)
        cols[f"mag_s{k}_ok"] = ok[:, k]
    for names, values in (
        (TARGET_COLUMNS, a.target),
        (ANGLE_COLUMNS, a.q),
        (QUAT_COLUMNS, a.quat),
    ):
        v = np.asarray(values, np.float64).reshape(n, len(names))
        for i, name in enumerate(names):
            cols[name] = v[:, i]
    cols["gt_valid"] = np.asarray(a.gt_valid, bool)
    for name, v in a.extra.items():
        cols[name] = np.asarray(v)
    return cols


def arrays_from_frames(
    frames: pd.DataFrame | Mapping[str, np.ndarray], sensor_count: int | None = None
) -> DatasetArrays:
    """The arrays of a dataset frame (any subset of rows, in the frame's order), or of its
    columns by name."""
    names = list(frames) if isinstance(frames, Mapping) else frames.columns
    s = infer_sensor_count(names) if sensor_count is None else int(sensor_count)
    n = len(frames)
    contract = {name for name, _, _ in column_schema(s)}
    if isinstance(frames, Mapping):  # columns by name (a written dataset not yet made a frame)
        cols: Mapping[str, np.ndarray] = frames
        n = len(cols["time_ns"])

        def block(names: list[str], dtype: Any) -> np.ndarray:
            return np.stack([np.asarray(cols[c], dtype) for c in names], axis=1).reshape(n, -1)

        return DatasetArrays(
            episode=np.asarray(cols["episode_index"], np.int64),
            frame=np.asarray(cols["frame_index"], np.int64),
            time_ns=np.asarray(cols["time_ns"], np.int64),
            timestamp=np.asarray(cols["timestamp"], np.float64),
            split=np.asarray(cols["split"], object),
            field_mT=block(mag_columns(s), np.float32).reshape(n, s, 3),
            ok=block(mag_ok_columns(s), bool),
            target=block(TARGET_COLUMNS, np.float64),
            q=block(ANGLE_COLUMNS, np.float64),
            quat=block(QUAT_COLUMNS, np.float64),
            gt_valid=np.asarray(cols["gt_valid"], bool),
            extra={c: np.asarray(v) for c, v in cols.items() if c not in contract},
        )
    return DatasetArrays(
        episode=frames["episode_index"].to_numpy(np.int64),
        frame=frames["frame_index"].to_numpy(np.int64),
        time_ns=frames["time_ns"].to_numpy(np.int64),
        timestamp=frames["timestamp"].to_numpy(np.float64),
        split=frames["split"].to_numpy(object),
        field_mT=frames[mag_columns(s)].to_numpy(np.float32).reshape(n, s, 3),
        ok=frames[mag_ok_columns(s)].to_numpy(bool),
        target=frames[TARGET_COLUMNS].to_numpy(np.float64),
        q=frames[ANGLE_COLUMNS].to_numpy(np.float64),
        quat=frames[QUAT_COLUMNS].to_numpy(np.float64),
        gt_valid=frames["gt_valid"].to_numpy(bool),
        extra={c: frames[c].to_numpy() for c in frames.columns if c not in contract},
    )


# ---- statistics ---------------------------------------------------------------------------


def compute_stats(
    frames: pd.DataFrame | Mapping[str, np.ndarray], sensor_count: int
) -> dict[str, dict[str, float]]:
    """Per-feature min/max/mean/std/count over the train split.

    Magnetic features count only samples flagged ok (an error value of -266 mT would otherwise
    wreck a normalisation); angles and quaternions count only rows with valid ground truth.
    NaNs are ignored; a feature with no usable value gets count 0 and NaN moments (JSON null).
    """
    if isinstance(frames, Mapping):  # columns by name
        keep = np.asarray(frames["split"]) == "train"
        train: Any = {c: np.asarray(v)[keep] for c, v in frames.items()}
    else:
        train = frames[frames["split"] == "train"]
    out: dict[str, dict[str, float]] = {}

    def col(name: str, dtype: Any = None) -> np.ndarray:
        v = train[name]
        return np.asarray(v, dtype) if isinstance(v, np.ndarray) else v.to_numpy(dtype)

    def describe(values: np.ndarray) -> dict[str, float]:
        v = np.asarray(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return {"min": None, "max": None, "mean": None, "std": None, "count": 0}  # type: ignore[dict-item]
        return {
            "min": float(v.min()),
            "max": float(v.max()),
            "mean": float(v.mean()),
            "std": float(v.std()),
            "count": int(v.size),
        }

    for k in range(sensor_count):
        ok = col(f"mag_s{k}_ok", bool)
        for a in "xyz":
            name = f"mag_s{k}_{a}"
            out[name] = describe(col(name)[ok])
    for name in TARGET_COLUMNS:
        out[name] = describe(col(name))
    valid = col("gt_valid", bool)
    for name in ANGLE_COLUMNS + QUAT_COLUMNS:
        out[name] = describe(col(name)[valid])
    return out


# ---- validation -------------------------------------------------------------------------------


def _coerce_columns(
    cols: Mapping[str, np.ndarray], sensor_count: int, where: str
) -> dict[str, np.ndarray]:
    """:func:`_coerce` of columns made from arrays (:func:`array_columns`): the same checks and
    casts, with no frame (numpy arrays hold no missing integers or booleans)."""
    schema = column_schema(sensor_count)
    missing = [n for n, _, _ in schema if n not in cols]
    _require_columns(missing, where)
    out: dict[str, np.ndarray] = {}
    for name, dtype, _ in schema:
        col = np.asarray(cols[name])
        if dtype == "string":
            codes = _split_codes(col)
            if codes is not None:  # every label one of SPLITS (the common case): no conversion
                out[name] = np.array(SPLITS, dtype=object)[codes]
                continue
            out[name] = _split_labels(col.astype(str).astype(object), where)
        elif dtype == "bool" or dtype.startswith("int"):
            if col.dtype.kind not in "biu":  # floats or objects may hold NaN: the frame's checks
                import pandas as pd

                return _columns_of(_coerce(pd.DataFrame(dict(cols)), sensor_count, where))
            out[name] = col.astype(dtype, copy=False)
        else:
            out[name] = col.astype(dtype, copy=False)
    for c in [c for c in cols if c not in out]:  # extra columns, after the contract ones
        out[c] = np.asarray(cols[c])
    return out


def _require_columns(missing: list[str], where: str) -> None:
    """One line naming the first missing contract columns (none missing: nothing)."""
    if missing:
        more = f" (+{len(missing) - 3} more)" if len(missing) > 3 else ""
        raise DatasetError(
            f"missing column(s) {', '.join(missing[:3])}{more}; expected the columns of dataset "
            f"format {FORMAT_VERSION} (see calibrate.dataset.column_schema)",
            path=where,
        )


def _split_labels(values: np.ndarray, where: str) -> np.ndarray:
    """The split column's labels (object strings), each one of :data:`SPLITS`, else one line."""
    bad = ~np.isin(values, SPLITS)
    if bad.any():
        raise DatasetError(
            f"column split has value {values[bad][0]!r}; expected one of {', '.join(SPLITS)}",
            path=where,
        )
    return values


def _split_codes(values: np.ndarray) -> np.ndarray | None:
    """Each value's index in :data:`SPLITS` (int8), or None if some value is not one of them:
    a few elementwise comparisons, ~10x faster than converting an hour's labels to ``str``."""
    codes = np.full(len(values), -1, dtype=np.int8)
    for i, label in enumerate(SPLITS):
        codes[np.asarray(values == label, dtype=bool)] = i
    return None if (codes < 0).any() else codes


def _columns_of(frames: pd.DataFrame) -> dict[str, np.ndarray]:
    return {str(c): frames[c].to_numpy() for c in frames.columns}


def _coerce(frames: pd.DataFrame, sensor_count: int, where: str) -> pd.DataFrame:
    """Check every contract column is present, cast to the contract dtypes, order columns."""
    import pandas as pd

    schema = column_schema(sensor_count)
    missing = [n for n, _, _ in schema if n not in frames.columns]
    _require_columns(missing, where)
    out = {}
    for name, dtype, _ in schema:
        col = frames[name]
        if dtype == "string":
            out[name] = _split_labels(col.astype(str).to_numpy(dtype=object), where)
        elif dtype == "bool":
            if col.isna().any():
                raise DatasetError(
                    f"column {name} has missing values; expected True/False everywhere", path=where
                )
            out[name] = col.to_numpy(dtype=bool)
        elif dtype.startswith("int"):
            if col.isna().any():
                raise DatasetError(
                    f"column {name} has missing values; expected integers everywhere", path=where
                )
            out[name] = col.to_numpy(dtype=dtype)
        else:
            out[name] = col.to_numpy(dtype=dtype)
    extra = [c for c in frames.columns if c not in out]
    for c in extra:  # extra columns (e.g. diagnostics) are kept, after the contract ones
        out[c] = frames[c].to_numpy()
    return pd.DataFrame(out, index=pd.RangeIndex(len(frames)))


def _arrow_table(cols: Mapping[str, np.ndarray]) -> pa.Table:
    """The columns as an Arrow table, each built from its numpy buffers: ``pa.array`` would
    import pandas (to ask whether the array is one of its types), ~0.2 s for ``align``."""
    return pa.Table.from_arrays(
        [_arrow_array(np.asarray(v)) for v in cols.values()], names=list(cols)
    )


_ARROW_TYPES = {
    "i1": pa.int8(),
    "i2": pa.int16(),
    "i4": pa.int32(),
    "i8": pa.int64(),
    "u1": pa.uint8(),
    "u2": pa.uint16(),
    "u4": pa.uint32(),
    "u8": pa.uint64(),
    "f4": pa.float32(),
    "f8": pa.float64(),
}


def _arrow_array(v: np.ndarray) -> pa.Array:
    """One column without nulls, as ``pa.array`` makes it (NaN stays a value, as there)."""
    n = len(v)
    if v.dtype == bool:
        bits = np.packbits(v.astype(np.uint8), bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), n, [None, pa.py_buffer(bits)])
    if v.dtype.kind in "OU":  # the split labels: str
        codes = _split_codes(v)
        if codes is None or n * 8 >= 2**31:  # other strings (a frame's extra column)
            return pa.array(v.astype(str).astype(object), type=pa.string())
        words = [w.encode("utf-8") for w in SPLITS]
        width = max(len(w) for w in words)
        table = np.zeros((len(words), width), np.uint8)
        for i, w in enumerate(words):
            table[i, : len(w)] = np.frombuffer(w, np.uint8)
        size = np.array([len(w) for w in words], dtype=np.int64)[codes]
        offsets = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(size, out=offsets[1:])
        # each row's label, its bytes one after another (row-major: the labels in row order)
        data = table[codes][size[:, None] > np.arange(width)].tobytes()
        return pa.Array.from_buffers(
            pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(data)]
        )
    kind = _ARROW_TYPES.get(v.dtype.str[1:]) if v.dtype.isnative else None
    if kind is None:
        return pa.array(v)
    return pa.Array.from_buffers(kind, n, [None, pa.py_buffer(np.ascontiguousarray(v))])


# ---- the dataset --------------------------------------------------------------------------


@dataclass
class Dataset:
    """A loaded dataset. Build with :func:`load_dataset` (or :func:`write_dataset`).

    Its rows are a pandas frame (:attr:`frames`) or, as :func:`write_dataset` returns them, the
    coerced columns by name, made a frame on first use (``align`` never imports pandas)."""

    path: Path
    info: DatasetInfo
    stats: dict[str, dict[str, float]]
    _fingerprint: str = field(default="", repr=False)
    # rows of the whole dataset where only part of it was loaded (load_dataset's max_rows)
    rows_on_disk: int | None = None
    # where that part was cut short by load_dataset's ``until`` (the time to read it), not max_rows
    cut_by_time: bool = False
    _frames: pd.DataFrame | None = field(default=None, repr=False)
    _columns: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def frames(self) -> pd.DataFrame:
        """The rows, one per magnetic reading, in the contract's column order."""
        if self._frames is None:
            import pandas as pd

            cols = self._columns or {}
            n = len(next(iter(cols.values()))) if cols else 0
            self._frames = pd.DataFrame(cols, index=pd.RangeIndex(n))
            self._columns = None
        return self._frames

    @property
    def sensor_count(self) -> int:
        columns = list(self._columns) if self._frames is None and self._columns else None
        return self.info.sensor_count or infer_sensor_count(
            columns if columns is not None else self.frames.columns
        )

    @property
    def mag_columns(self) -> list[str]:
        return mag_columns(self.sensor_count)

    def split(self, name: str) -> pd.DataFrame:
        """Rows of one split (``train``, ``val``, ``test`` or ``guard``), in time order."""
        if name not in SPLITS:
            raise DatasetError(
                f"unknown split {name!r}; expected one of {', '.join(SPLITS)}", path=self.path
            )
        return self.frames[self.frames["split"].to_numpy() == name]

    def arrays(self, split: str | None = None) -> DatasetArrays:
        """The rows (of one split) as arrays."""
        if self._frames is None and self._columns is not None:
            rows = arrays_from_frames(self._columns, self.sensor_count)
            if split is None:
                return rows
            if split not in SPLITS:
                self.split(split)  # the one-line refusal
            return rows.take(np.asarray(rows.split) == split)
        frames = self.frames if split is None else self.split(split)
        return arrays_from_frames(frames, self.sensor_count)

    @property
    def euler(self) -> str:
        return self.info.euler

    @cached_property
    def rig(self):  # -> joint_calib.rig.Rig
        from joint_calib.rig import rig_from_dict

        data = self.info.rig
        if data is None:
            raise DatasetError(
                "meta/info.json has no 'rig'; re-create the dataset with joint-calib align",
                path=self.path,
            )
        return rig_from_dict(data, source=f"{self.path}/meta/info.json (rig)")

    @property
    def fingerprint(self) -> str:
        """sha256 over info.json and the data files (16 hex digits): names a dataset's content."""
        return self._fingerprint

    def episodes(self) -> list[pd.DataFrame]:
        """Rows grouped by episode, each in frame order."""
        return [g for _, g in self.frames.groupby("episode_index", sort=True)]

    def sensor_figures(self) -> SensorFigures:
        """Per sensor and axis: the quantisation step and noise floor (mT) and the update rate
        (Hz) that cleaning learned from the source logs (their median over logs), or, for data
        that carries none, the rig's ``lsb_mT`` with a noise floor of ``step / sqrt(12)``."""
        from .cleaning import SensorFigures, combine_figures

        learned = [
            SensorFigures.from_dict(figures)
            for src in self.info.source_logs
            if src.cleaning is not None and isinstance(figures := src.cleaning.get("figures"), dict)
        ]
        learned = [f for f in learned if f.sensor_count == self.sensor_count]
        if learned:
            return combine_figures(learned)
        mag = (self.info.rig or {}).get("magnetic")
        mag = mag if isinstance(mag, dict) else {}
        from joint_calib import sensors

        lsb = float(mag.get("lsb_mT", sensors.DEFAULT_LSB_MT))  # type: ignore[arg-type]
        rate = mag.get("rate_hz")
        source = "the rig's lsb_mT" if "lsb_mT" in mag else "the TLE493D-W2B6 defaults"
        return SensorFigures.from_rig_facts(
            self.sensor_count,
            lsb,
            float(rate) if isinstance(rate, int | float) and rate else None,
            f"{source} (nothing learned)",
        )


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fingerprint(path: Path, files: list[Path]) -> tuple[str, dict[str, str]]:
    """The dataset fingerprint and each data file's sha256 (one pass over the bytes)."""
    h = hashlib.sha256()
    h.update((path / "meta" / "info.json").read_bytes())
    shas: dict[str, str] = {}
    for f in sorted(files):
        h.update(f.name.encode())
        fh_sha = hashlib.sha256()
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
                fh_sha.update(block)
        shas[f"data/{f.name}"] = fh_sha.hexdigest()
    return h.hexdigest()[:16], shas


def write_dataset(
    path: str | Path,
    frames: pd.DataFrame | DatasetArrays | list[pd.DataFrame] | list[DatasetArrays],
    info: DatasetInfo | Mapping[str, object],
    *,
    overwrite: bool = True,
) -> Dataset:
    """Validate the rows against the contract, write the dataset directory whole, return it loaded.

    ``frames`` may be one DataFrame or :class:`DatasetArrays`, or a list (one part file each, e.g.
    one per source log). ``info`` is completed with ``format``, ``format_version``,
    ``sensor_count``, ``features``, ``row_counts``, ``software_version`` and the file manifest;
    stats are computed on the train split. The directory appears complete or not at all; an
    existing dataset is replaced (only with ``overwrite``) once the new one is complete.
    """
    from joint_calib import __version__

    path = Path(path)
    given = frames if isinstance(frames, list) else [frames]
    # every part as columns by name; a frame is coerced by pandas, arrays without it
    parts = [array_columns(p) if isinstance(p, DatasetArrays) else p for p in given]
    parts = [p for p in parts if len(_rows_of(p))] or parts[:1]
    if not parts:
        raise DatasetError("no rows to write; the source logs hold no magnetic samples", path=path)
    info = _info_to_write(info, path)
    sensor_count = int(info.sensor_count or infer_sensor_count(_names_of(parts[0])))
    if sensor_count <= 0:
        raise DatasetError("no mag_s{k}_x/_y/_z columns; expected at least one sensor", path=path)
    cols = [
        _coerce_columns(p, sensor_count, str(path))
        if isinstance(p, dict)
        else _columns_of(_coerce(p, sensor_count, str(path)))
        for p in parts
    ]
    all_frames = _concat_columns(cols)

    info = info.model_copy(deep=True)
    info.format = FORMAT_NAME
    info.format_version = FORMAT_VERSION
    info.sensor_count = sensor_count
    if "features" not in info.model_fields_set:
        info.features = feature_list(sensor_count)
    split_values = all_frames["split"]
    info.row_counts = RowCounts(
        total=len(split_values),
        **{s: int(np.count_nonzero(split_values == s)) for s in SPLITS},
        gt_valid=int(all_frames["gt_valid"].sum()),
        episodes=len(np.unique(all_frames["episode_index"])),
    )
    if info.software_version is None:
        info.software_version = __version__
    stats = compute_stats(all_frames, sensor_count)

    check_output_dir(path, overwrite=overwrite)
    empty_dir = path.is_dir() and not any(path.iterdir())  # an empty -o folder is fine to fill
    with atomic_output(path, force=overwrite or empty_dir, directory=True) as tmp:
        (tmp / "data").mkdir()
        (tmp / "meta").mkdir()
        rows: dict[str, int | None] = {}
        for i, part in enumerate(cols):
            name = f"data/part-{i:05d}.parquet"
            pq.write_table(_arrow_table(part), tmp / name, compression="zstd")
            rows[name] = len(part["time_ns"])
        (tmp / "meta" / "stats.json").write_text(dumps_json(stats), encoding="utf-8")
        rows["meta/stats.json"] = None
        info.files = {
            name: ManifestEntry(
                **({"rows": n} if n is not None else {}),
                bytes=(tmp / name).stat().st_size,
                sha256=_sha256_file(tmp / name),
            )
            for name, n in rows.items()
        }
        # written last: a folder without it (or with another run's) is not a dataset
        (tmp / "meta" / "info.json").write_text(dumps_json(info.to_json_dict()), encoding="utf-8")
    # the coerced parts go before the dataset is checked as read: an hour's rows are ~100 MB a
    # copy; their joined columns are the rows the files hold (what load_dataset would read back)
    del parts, cols, split_values
    return load_dataset(path, _written=all_frames)


def _rows_of(part: pd.DataFrame | Mapping[str, np.ndarray]) -> Any:
    return part["time_ns"] if isinstance(part, Mapping) else part


def _names_of(part: pd.DataFrame | Mapping[str, np.ndarray]) -> list[str]:
    return list(part) if isinstance(part, Mapping) else [str(c) for c in part.columns]


def _concat_columns(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The parts' columns one after another (``pd.concat``: a column some part lacks is NaN)."""
    if len(parts) == 1:
        return parts[0]
    names = list(dict.fromkeys(c for p in parts for c in p))
    if any(list(p) != names for p in parts):
        import pandas as pd

        frame = pd.concat([pd.DataFrame(p) for p in parts], ignore_index=True)
        return _columns_of(frame)
    return {c: np.concatenate([p[c] for p in parts]) for c in names}


def check_output_dir(path: str | Path, *, overwrite: bool = False) -> None:
    """Refuse an output path that would mix a dataset into something else: a file, a directory
    with other content (a model directory, say), or an existing dataset without ``overwrite``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DatasetError("exists and is not a directory; choose another -o path", path=path)
    if (path / "meta" / "info.json").exists():
        if not overwrite:
            raise DatasetError(
                "dataset already exists; choose another -o path or pass --force", path=path
            )
        return
    if path.is_dir():
        held = sorted(p.name for p in path.iterdir())
        if held:
            shown = ", ".join(held[:3]) + (", …" if len(held) > 3 else "")
            raise DatasetError(
                f"is a non-empty directory that is not a dataset (holds {shown}); "
                "choose a new or empty -o path",
                path=path,
            )


def check_output_file(path: str | Path, option: str = "-o") -> None:
    """Refuse an output file path that cannot be written: a directory, or one below a file.
    Missing folders are fine (the writers create them)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"is a directory; {option} names the file to write", path=path)
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise UserError(
            f"{parent} is a file, not a folder; choose another {option} path", path=path
        )


# ---- reading ----------------------------------------------------------------------------------


def _too_new(path: str | Path) -> Callable[[str, object], Exception]:
    def refuse(version: str, by: object) -> Exception:
        written = f"written by dataset format version {version or '(none)'}" + (
            f" (joint-calib {by})" if by else ""
        )
        return DatasetError(
            f"meta/info.json: {written}; this joint-calib reads versions "
            f"{', '.join(READS_VERSIONS)}: upgrade joint-calib, or re-create the dataset with "
            "this joint-calib's align",
            path=path,
        )

    return refuse


def info_from_json(raw: object, *, path: str | Path) -> DatasetInfo:
    """``meta/info.json``'s object migrated to :data:`FORMAT_VERSION` and typed, or one line
    naming the file and the field."""
    if not isinstance(raw, dict):
        raise DatasetError("meta/info.json is not a JSON object; re-create the dataset", path=path)
    raw = migrate(raw, current=FORMAT_VERSION, steps=MIGRATIONS, refuse=_too_new(path))
    try:
        return DatasetInfo.model_validate(raw)
    except ValidationError as err:
        line = validation_line(
            err,
            unknown_key=lambda loc: (
                "unknown key (written by another joint-calib?); re-create the dataset with "
                "this joint-calib's align"
            ),
        )
        raise DatasetError(f"meta/info.json: {line}", path=path) from None


def _info_to_write(info: DatasetInfo | Mapping[str, object], path: Path) -> DatasetInfo:
    """What a writer passed: the record, or its JSON object (checked like a file's)."""
    if isinstance(info, DatasetInfo):
        return info
    from .calibration_model import plain

    raw = plain(info)
    if isinstance(raw, dict):
        raw.setdefault("format_version", FORMAT_VERSION)
    return info_from_json(raw, path=path)


def read_info(path: str | Path) -> DatasetInfo:
    """Read, check and migrate ``meta/info.json`` alone (cheap: no Parquet is read)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(
            "no such dataset directory; create one with joint-calib align", path=path
        )
    if not path.is_dir():
        raise DatasetError(
            "is not a dataset directory (expected data/ and meta/info.json)", path=path
        )
    info_path = path / "meta" / "info.json"
    if not info_path.exists():
        raise DatasetError(
            "missing meta/info.json; not a (complete) dataset written by joint-calib align",
            path=path,
        )
    raw = load_json(info_path, what="meta/info.json", error=DatasetError)
    return info_from_json(raw, path=path)


def _check_manifest(path: Path, info: DatasetInfo, files: list[Path]) -> None:
    """The data files are exactly the ones info.json lists, with their sizes."""
    manifest = info.files
    if manifest is None:  # migrated from version 1: nothing recorded to check
        return
    listed = {k for k in manifest if k.startswith("data/")}
    present = {f"data/{f.name}" for f in files}
    for name in sorted(listed - present):
        raise DatasetError(
            f"incomplete dataset: {name} is listed in meta/info.json but missing; "
            "re-create it with joint-calib align",
            path=path,
        )
    for name in sorted(present - listed):
        raise DatasetError(
            f"{name} is not listed in meta/info.json (left by another write?); "
            "re-create the dataset with joint-calib align",
            path=path,
        )
    for name, entry in manifest.items():
        f = path / name
        if not f.is_file():
            raise DatasetError(f"incomplete dataset: {name} is missing; re-create it", path=path)
        want = entry.bytes
        if want is not None and f.stat().st_size != want:
            raise DatasetError(
                f"{name} has {f.stat().st_size} bytes but meta/info.json says {want} (a partial "
                "or foreign file); re-create the dataset with joint-calib align",
                path=path,
            )


def _range_mT(info: DatasetInfo) -> float:
    """The sensors' saturation (±mT) as the dataset's rig states it; without a readable rig, the
    largest field any rig may state."""
    from joint_calib.errors import RigError
    from joint_calib.rig import MAX_FIELD_MT, rig_from_dict

    if info.rig is None:
        return MAX_FIELD_MT
    try:
        return float(rig_from_dict(info.rig, source="meta/info.json (rig)").magnetic.range_mT)
    except (RigError, AttributeError):
        return MAX_FIELD_MT


# A reading flagged ok may sit a little past the nominal saturation (offsets, the mounting's
# own field), never twice as far: beyond that it is a damaged or edited file, not a sensor's.
RANGE_MARGIN = 2.0


def check_values(
    frames: pd.DataFrame | Mapping[str, np.ndarray],
    sensor_count: int,
    range_mT: float,
    where: str | Path,
) -> None:
    """What the rows claim, checked before any model trusts it (one line naming the column and
    the count): finite ground truth wherever ``gt_valid``, finite readings within the sensor's
    range wherever ``mag_s{k}_ok``, time never running backwards within an episode. ``frames``:
    a frame or its columns by name."""

    def column(name: str, dtype: Any = None) -> np.ndarray:
        return np.asarray(frames[name], dtype)

    gt = column("gt_valid", bool)
    for col in [*ANGLE_COLUMNS, *QUAT_COLUMNS]:
        bad = gt & ~np.isfinite(column(col, np.float64))
        if bad.any():
            raise DatasetError(
                f"data: column {col}: {int(bad.sum())} rows with gt_valid true hold NaN or "
                "infinite ground truth; re-create the dataset with joint-calib align (or mark "
                "those rows gt_valid false)",
                path=where,
            )
    limit = RANGE_MARGIN * range_mT
    for k in range(sensor_count):
        ok = column(f"mag_s{k}_ok", bool)
        for axis in "xyz":
            col = f"mag_s{k}_{axis}"
            v = column(col, np.float64)
            bad = ok & ~(np.abs(v) <= limit)  # NaN compares false: counted too
            if bad.any():
                raise DatasetError(
                    f"data: column {col}: {int(bad.sum())} readings flagged ok are not finite or "
                    f"lie beyond {limit:g} mT ({RANGE_MARGIN:g}× the sensor's ±{range_mT:g} mT "
                    f"range; e.g. {v[bad][0]:.3g}); re-create the dataset with joint-calib align",
                    path=where,
                )
    ep = column("episode_index")
    t = column("time_ns")
    if len(t) > 1:
        # consecutive stored rows of one episode (each part file holds its episodes in time
        # order; a part may reuse another's episode numbers)
        same = ep[1:] == ep[:-1]
        back = same & (np.diff(t) < 0)
        if back.any():
            first = int(ep[1:][back][0])
            raise DatasetError(
                f"data: column time_ns: runs backwards {int(back.sum())} times within episodes "
                f"(first in episode {first}); re-create the dataset with joint-calib align",
                path=where,
            )


SAMPLE_ROWS = 262_144  # rows a summary reads of a large dataset (info): evenly spread batches
SAMPLE_GROUPS = 8  # row groups they come from (each costs a decompression of its columns)


@dataclass
class SampleCounts:
    """A large dataset's exact row counts, read from two narrow columns (the rest is sampled)."""

    rows: int
    episodes: int
    split_rows: dict[str, int]
    split_episodes: dict[str, int]
    sampled_rows: int


def load_dataset_sample(
    path: str | Path, max_rows: int = SAMPLE_ROWS
) -> tuple[Dataset, SampleCounts | None]:
    """A dataset for a summary: the whole one (and ``None``) when it holds at most ``max_rows``
    rows; else its metadata, exact counts (info.json's row counts, or the ``split`` and
    ``episode_index`` columns alone) and a sample of about ``max_rows`` rows in batches spread
    over the files (``info`` of 10^7 rows in seconds, in bounded memory). The sampled dataset
    has no fingerprint (that hashes every byte)."""
    path = Path(path)
    info = read_info(path)
    files = sorted((path / "data").glob("*.parquet"))
    _check_manifest(path, info, files)
    if not files:
        return load_dataset(path), None  # which says what is wrong
    try:
        parquet = [pq.ParquetFile(f) for f in files]
        total = sum(p.metadata.num_rows for p in parquet)
    except (pa.ArrowException, OSError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise DatasetError(f"cannot read data/*.parquet ({first})", path=path) from None
    if total <= max_rows:
        return load_dataset(path), None
    sensor_count = info.sensor_count or 0
    # the sample keeps the readings: whether a sensor or an axis reads one value throughout (the
    # summary's usability line) is judged from them, and a sample's worth decompresses quickly
    recorded = info.row_counts
    exact = recorded is not None and recorded.total == total
    try:
        columns = list(parquet[0].schema_arrow.names)
        if not exact:  # a dataset written before row_counts: the two narrow columns
            narrow = pa.concat_tables(
                [
                    pq.read_table(f, columns=["split", "episode_index"], read_dictionary=["split"])
                    for f in files
                ]
            )
            split = narrow.column("split").combine_chunks()
            names = [str(v) for v in split.dictionary.to_pylist()]
            codes = split.indices.to_numpy(zero_copy_only=False).astype(np.int64)
            ep = narrow.column("episode_index").to_numpy().astype(np.int64)
        groups = [(p, g) for p in parquet for g in range(p.num_row_groups)]
        picks = np.unique(np.linspace(0, len(groups) - 1, min(len(groups), SAMPLE_GROUPS)).round())
        per_group = max(1, max_rows // len(picks))
        batches = []
        for i in picks.astype(int).tolist():
            pf, g = groups[i]
            batches.append(
                next(pf.iter_batches(batch_size=per_group, row_groups=[g], columns=columns))
            )
        frames = pa.Table.from_batches(batches).to_pandas()
    except (pa.ArrowException, OSError, StopIteration, KeyError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise DatasetError(f"cannot read data/*.parquet ({first})", path=path) from None
    sensor_count = sensor_count or infer_sensor_count(frames.columns)
    frames = _coerce(frames, sensor_count, str(path))
    if exact:
        assert recorded is not None
        split_rows = {n: int(getattr(recorded, n)) for n in SPLITS if getattr(recorded, n)}
        s_split = frames["split"].to_numpy()
        s_ep = frames["episode_index"].to_numpy()
        counts = SampleCounts(
            rows=total,
            episodes=int(recorded.episodes),
            split_rows=split_rows,
            # the sample's episodes per split: a floor where a split spans more
            split_episodes={n: int(len(np.unique(s_ep[s_split == n]))) for n in split_rows},
            sampled_rows=len(frames),
        )
    else:
        n_ep = int(ep.max()) + 1 if len(ep) and ep.min() >= 0 else 1
        pair = np.bincount(codes * n_ep + ep.clip(0), minlength=len(names) * n_ep)
        pair = pair.reshape(len(names), n_ep)
        counts = SampleCounts(
            rows=total,
            episodes=int((pair.sum(axis=0) > 0).sum()),
            split_rows={n: int(pair[i].sum()) for i, n in enumerate(names) if pair[i].sum()},
            split_episodes={n: int((pair[i] > 0).sum()) for i, n in enumerate(names)},
            sampled_rows=len(frames),
        )
    stats = load_json(path / "meta" / "stats.json", what="meta/stats.json", error=DatasetError)
    if not isinstance(stats, dict):
        raise DatasetError("meta/stats.json is not a JSON object; re-create it", path=path)
    return Dataset(path=path, info=info, stats=stats, _frames=frames), counts


def load_dataset(
    path: str | Path,
    *,
    max_rows: int | None = None,
    until: float | None = None,
    clock: Callable[[], float] = time.monotonic,
    _written: dict[str, np.ndarray] | None = None,
) -> Dataset:
    """Load a dataset directory; one-line :class:`DatasetError` if missing, malformed, incomplete
    or foreign.

    ``max_rows`` (a memory budget): a dataset with more rows is loaded as evenly spread blocks
    (row groups) of about that many rows in all, each block its own episode so that no window
    spans a gap; ``rows_on_disk`` then says how many the whole one holds. ``until`` (a time on
    ``clock``): no block is read after it (one at least), the blocks read in an order whose every
    prefix is spread over the whole (``cut_by_time`` then). The fingerprint and the hashes are of
    the whole dataset. (``_written``: the coerced columns :func:`write_dataset` just wrote there,
    taken for the files' rows instead of reading them back.)"""
    path = Path(path)
    info = read_info(path)
    files = sorted((path / "data").glob("*.parquet"))
    _check_manifest(path, info, files)
    if not files:
        raise DatasetError(
            "data/ holds no .parquet files; re-create the dataset with joint-calib align", path=path
        )
    fingerprint, shas = _fingerprint(path, files)
    manifest = info.files or {}
    for name, sha in shas.items():
        listed = manifest.get(name)
        want = listed.sha256 if listed is not None else None
        if want is not None and want != sha:
            raise DatasetError(
                f"{name} does not match the sha256 in meta/info.json (damaged or replaced); "
                "re-create the dataset with joint-calib align",
                path=path,
            )
    rows_on_disk = None
    cut_by_time = False
    if _written is not None:
        sensor_count = info.sensor_count or infer_sensor_count(list(_written))
        check_values(_written, sensor_count, _range_mT(info), path)
        return Dataset(
            path=path,
            info=info,
            stats=_stats(path, manifest, _written, sensor_count),
            _fingerprint=fingerprint,
            _columns=_written,
        )
    import pandas as pd

    try:
        if max_rows is not None or until is not None:
            frames, rows_on_disk, cut_by_time = _spread_blocks(files, max_rows, until, clock)
        else:
            tables = [pq.read_table(f) for f in files]
            frames = pd.concat([t.to_pandas() for t in tables], ignore_index=True)
    except (pa.ArrowException, OSError, ValueError, TypeError) as exc:
        # the first line only: Arrow's message goes on with the whole schema (dozens of lines)
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise DatasetError(
            f"cannot read data/*.parquet ({first}); re-create the dataset", path=path
        ) from None
    sensor_count = info.sensor_count or infer_sensor_count(frames.columns)
    frames = _coerce(frames, sensor_count, str(path))
    check_values(frames, sensor_count, _range_mT(info), path)
    return Dataset(
        path=path,
        info=info,
        stats=_stats(path, manifest, frames, sensor_count),
        _fingerprint=fingerprint,
        rows_on_disk=rows_on_disk,
        cut_by_time=cut_by_time,
        _frames=frames,
    )


def _stats(
    path: Path,
    manifest: Mapping[str, ManifestEntry],
    frames: pd.DataFrame | Mapping[str, np.ndarray],
    sensor_count: int,
) -> dict[str, dict[str, float]]:
    """meta/stats.json, checked against the manifest (computed from ``frames`` if absent)."""
    stats_path = path / "meta" / "stats.json"
    stats_entry = manifest.get("meta/stats.json")
    stats_sha = stats_entry.sha256 if stats_entry is not None else None
    if stats_path.exists() and stats_sha not in (None, _sha256_file(stats_path)):
        raise DatasetError(
            "meta/stats.json does not match the sha256 in meta/info.json; re-create the dataset",
            path=path,
        )
    if stats_path.exists():
        stats = load_json(stats_path, what="meta/stats.json", error=DatasetError)
        if not isinstance(stats, dict):
            raise DatasetError("meta/stats.json is not a JSON object; re-create it", path=path)
    else:
        stats = compute_stats(frames, sensor_count)
    return stats


def _spread_blocks(
    files: list[Path], max_rows: int | None, until: float | None, clock: Callable[[], float]
) -> tuple[pd.DataFrame, int | None, bool]:
    """All rows if at most ``max_rows`` and read before ``until``; else whole row groups spread
    evenly over the files, about ``max_rows`` rows in all (at least one group, cut to
    ``max_rows``), each one a new episode; and whether ``until`` cut it short."""
    parquet = [pq.ParquetFile(f) for f in files]
    total = sum(p.metadata.num_rows for p in parquet)
    import pandas as pd

    limit = total if max_rows is None else max_rows
    if total <= limit and until is None:
        return pd.concat([p.read().to_pandas() for p in parquet], ignore_index=True), None, False
    groups = [
        (p, g, p.metadata.row_group(g).num_rows) for p in parquet for g in range(p.num_row_groups)
    ]
    if total <= limit:
        picks = np.arange(len(groups))
    else:
        per_group = max(1, total // len(groups))
        want = max(1, min(len(groups), limit // per_group))
        picks = np.unique(np.linspace(0, len(groups) - 1, want).round().astype(int))
    read: dict[int, pd.DataFrame] = {}
    loaded = 0
    cut_by_time = False
    for i in _interleaved(len(picks)):
        if read and until is not None and clock() > until:
            cut_by_time = True
            break
        p, g, _ = groups[int(picks[i])]
        # never more than max_rows in all, however uneven the row groups
        read[i] = p.read_row_group(g).to_pandas().iloc[: limit - loaded]
        loaded += len(read[i])
        if loaded >= limit:
            break
    if loaded == total:  # all of it, in time
        return pd.concat([read[i] for i in sorted(read)], ignore_index=True), None, False
    parts = []
    episodes = 0
    for i in sorted(read):
        part = read[i]
        ep = part["episode_index"].to_numpy().astype(np.int64)
        # a new episode per (block, episode): windows never span the rows left out between blocks
        _, inverse = np.unique(ep, return_inverse=True)
        part["episode_index"] = (episodes + inverse).astype(np.int32)
        episodes += int(inverse.max()) + 1 if len(inverse) else 0
        parts.append(part)
    return pd.concat(parts, ignore_index=True), total, cut_by_time


def _interleaved(n: int) -> list[int]:
    """``0 … n-1`` in an order whose every prefix is spread over all of them (the van der Corput
    sequence: 0, n/2, n/4, 3n/4, …), so blocks read until a deadline are spread too."""
    out: list[int] = []
    seen: set[int] = set()
    i = 0
    while len(out) < n:
        v, f, k = 0.0, 0.5, i
        while k:
            v += f * (k & 1)
            k >>= 1
            f /= 2
        j = min(n - 1, int(v * n))
        if j not in seen:
            seen.add(j)
            out.append(j)
        i += 1
    return out
