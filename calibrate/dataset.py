"""The dataset format: what ``joint-calib align`` writes and every later stage reads.

A dataset is a directory::

    DATASET/
      data/part-00000.parquet   one row per magnetic sample (one file per source log)
      data/part-00001.parquet
      meta/info.json            self-description (format version, rig, features, sources, splits…)
      meta/stats.json           per-feature min/max/mean/std/count on the *train* split only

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

Readable with nothing but pandas::

    import pandas as pd, json
    frames = pd.read_parquet("DATASET/data")
    info = json.load(open("DATASET/meta/info.json"))
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from joint_calib.errors import DatasetError, UserError

FORMAT_NAME = "joint-calib-dataset"
FORMAT_VERSION = "1"
SPLITS = ("train", "val", "test", "guard")

ANGLE_COLUMNS = ["q0", "q1", "q2"]
TARGET_COLUMNS = ["target_q0", "target_q1", "target_q2"]
QUAT_COLUMNS = ["quat_x", "quat_y", "quat_z", "quat_w"]
INDEX_COLUMNS = ["episode_index", "frame_index", "time_ns", "timestamp", "split"]

_MAG_RE = re.compile(r"^mag_s(\d+)_(x|y|z|ok)$")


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


def feature_list(sensor_count: int) -> list[dict[str, str]]:
    """The ``features`` entry of info.json: name, dtype and unit of every column."""
    return [{"name": n, "dtype": d, "unit": u} for n, d, u in column_schema(sensor_count)]


def infer_sensor_count(columns: Any) -> int:
    """Number of sensors from the ``mag_s{k}_*`` column names (0 if none)."""
    ks = {int(m.group(1)) for c in columns if (m := _MAG_RE.match(str(c)))}
    return max(ks) + 1 if ks else 0


# ---- statistics ---------------------------------------------------------------------------


def compute_stats(frames: pd.DataFrame, sensor_count: int) -> dict[str, dict[str, float]]:
    """Per-feature min/max/mean/std/count over the train split.

    Magnetic features count only samples flagged ok (an error value of -266 mT would otherwise
    wreck a normalisation); angles and quaternions count only rows with valid ground truth.
    NaNs are ignored; a feature with no usable value gets count 0 and NaN moments (JSON null).
    """
    train = frames[frames["split"] == "train"]
    out: dict[str, dict[str, float]] = {}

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
        ok = train[f"mag_s{k}_ok"].to_numpy(bool)
        for a in "xyz":
            name = f"mag_s{k}_{a}"
            out[name] = describe(train[name].to_numpy()[ok])
    for name in TARGET_COLUMNS:
        out[name] = describe(train[name].to_numpy())
    valid = train["gt_valid"].to_numpy(bool)
    for name in ANGLE_COLUMNS + QUAT_COLUMNS:
        out[name] = describe(train[name].to_numpy()[valid])
    return out


# ---- validation -------------------------------------------------------------------------------


def _coerce(frames: pd.DataFrame, sensor_count: int, where: str) -> pd.DataFrame:
    """Check every contract column is present, cast to the contract dtypes, order columns."""
    schema = column_schema(sensor_count)
    missing = [n for n, _, _ in schema if n not in frames.columns]
    if missing:
        more = f" (+{len(missing) - 3} more)" if len(missing) > 3 else ""
        raise DatasetError(
            f"missing column(s) {', '.join(missing[:3])}{more}; expected the columns of dataset "
            f"format {FORMAT_VERSION} (see calibrate.dataset.column_schema)",
            path=where,
        )
    out = {}
    for name, dtype, _ in schema:
        col = frames[name]
        if dtype == "string":
            values = col.astype(str).to_numpy(dtype=object)
            bad = ~np.isin(values, SPLITS)
            if bad.any():
                raise DatasetError(
                    f"column split has value {values[bad][0]!r}; "
                    f"expected one of {', '.join(SPLITS)}",
                    path=where,
                )
            out[name] = values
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


def _arrow_table(frames: pd.DataFrame) -> pa.Table:
    arrays, names = [], []
    for c in frames.columns:
        v = frames[c].to_numpy()
        arrays.append(pa.array(v, type=pa.string()) if c == "split" else pa.array(v))
        names.append(c)
    return pa.Table.from_arrays(arrays, names=names)


# ---- the dataset --------------------------------------------------------------------------


@dataclass
class Dataset:
    """A loaded dataset. Build with :func:`load_dataset` (or :func:`write_dataset`)."""

    path: Path
    frames: pd.DataFrame
    info: dict[str, Any]
    stats: dict[str, dict[str, float]]
    _fingerprint: str = field(default="", repr=False)

    @property
    def sensor_count(self) -> int:
        return int(self.info.get("sensor_count", infer_sensor_count(self.frames.columns)))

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

    @property
    def euler(self) -> str:
        joint = self.info.get("joint") or {}
        if isinstance(joint, dict) and joint.get("euler"):
            return str(joint["euler"])
        rig = self.info.get("rig")
        if isinstance(rig, dict):
            return str(rig.get("joint", {}).get("euler", "xyz"))
        return "xyz"

    @cached_property
    def rig(self):  # -> joint_calib.rig.Rig
        from joint_calib.rig import rig_from_dict

        data = self.info.get("rig")
        if not isinstance(data, dict):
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


def _fingerprint(path: Path) -> str:
    h = hashlib.sha256()
    h.update((path / "meta" / "info.json").read_bytes())
    for f in sorted((path / "data").glob("*.parquet")):
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_dataset(
    path: str | Path,
    frames: pd.DataFrame | list[pd.DataFrame],
    info: dict[str, Any],
    *,
    overwrite: bool = True,
) -> Dataset:
    """Validate ``frames`` against the contract, write the dataset directory and return it loaded.

    ``frames`` may be one DataFrame or a list (one part file each, e.g. one per source log).
    ``info`` is completed with ``format``, ``format_version``, ``sensor_count``, ``features``,
    ``row_counts`` and ``software_version`` where it lacks them; stats are computed on the train
    split. Existing part files in ``path/data`` are replaced.
    """
    from joint_calib import __version__

    path = Path(path)
    parts = frames if isinstance(frames, list) else [frames]
    parts = [p for p in parts if len(p)] or parts[:1]
    if not parts:
        raise DatasetError("no rows to write; the source logs hold no magnetic samples", path=path)
    sensor_count = int(info.get("sensor_count") or infer_sensor_count(parts[0].columns))
    if sensor_count <= 0:
        raise DatasetError("no mag_s{k}_x/_y/_z columns; expected at least one sensor", path=path)
    parts = [_coerce(p, sensor_count, str(path)) for p in parts]
    all_frames = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]

    info = dict(info)
    info.setdefault("format", FORMAT_NAME)
    info["format_version"] = FORMAT_VERSION
    info["sensor_count"] = sensor_count
    info.setdefault("features", feature_list(sensor_count))
    split_values = all_frames["split"].to_numpy()
    info["row_counts"] = {
        "total": len(all_frames),
        **{s: int(np.count_nonzero(split_values == s)) for s in SPLITS},
        "gt_valid": int(all_frames["gt_valid"].sum()),
        "episodes": int(all_frames["episode_index"].nunique()),
    }
    info.setdefault("software_version", __version__)
    stats = compute_stats(all_frames, sensor_count)

    data_dir, meta_dir = path / "data", path / "meta"
    check_output_dir(path, overwrite=overwrite)
    data_dir.mkdir(parents=True, exist_ok=True)
    meta_dir.mkdir(parents=True, exist_ok=True)
    for old in data_dir.glob("*.parquet"):
        old.unlink()
    for i, part in enumerate(parts):
        pq.write_table(_arrow_table(part), data_dir / f"part-{i:05d}.parquet", compression="zstd")
    (meta_dir / "info.json").write_text(json.dumps(info, indent=2, default=_json_default) + "\n")
    (meta_dir / "stats.json").write_text(json.dumps(stats, indent=2, default=_json_default) + "\n")
    return load_dataset(path)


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


def read_info(path: str | Path) -> dict[str, Any]:
    """Read and check ``meta/info.json`` alone (cheap: no Parquet is read)."""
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
            "missing meta/info.json; not a dataset written by joint-calib align", path=path
        )
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(
            f"meta/info.json is not valid JSON ({exc}); re-create the dataset", path=path
        ) from None
    if not isinstance(info, dict):
        raise DatasetError("meta/info.json is not a JSON object; re-create the dataset", path=path)
    version = str(info.get("format_version", ""))
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"meta/info.json: format_version {version or '(none)'} is not supported (this "
            f"joint-calib reads {FORMAT_VERSION}); "
            "re-create it with joint-calib align or upgrade joint-calib",
            path=path,
        )
    return info


def load_dataset(path: str | Path) -> Dataset:
    """Load a dataset directory; one-line :class:`DatasetError` if missing, malformed or foreign."""
    path = Path(path)
    info = read_info(path)
    files = sorted((path / "data").glob("*.parquet"))
    if not files:
        raise DatasetError(
            "data/ holds no .parquet files; re-create the dataset with joint-calib align", path=path
        )
    try:
        tables = [pq.read_table(f) for f in files]
        frames = pd.concat([t.to_pandas() for t in tables], ignore_index=True)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(
            f"cannot read data/*.parquet ({exc}); re-create the dataset", path=path
        ) from None
    sensor_count = int(info.get("sensor_count") or infer_sensor_count(frames.columns))
    frames = _coerce(frames, sensor_count, str(path))
    stats_path = path / "meta" / "stats.json"
    if stats_path.exists():
        try:
            stats = json.loads(stats_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise DatasetError(
                f"meta/stats.json is not valid JSON ({exc}); re-create the dataset", path=path
            ) from None
    else:
        stats = compute_stats(frames, sensor_count)
    return Dataset(
        path=path, frames=frames, info=info, stats=stats, _fingerprint=_fingerprint(path)
    )
