"""The predictions format: what ``joint-calib predict`` writes and ``viz`` (or anyone) reads.

One Parquet (or CSV) file, one row per magnetic sample:

============================ ======== ====================================================
column                       unit     meaning
============================ ======== ====================================================
episode_index, frame_index            as in the dataset (a log is episode 0)
time_ns                      ns       sample time (dataset: corrected clock; log: receive time)
timestamp                    s        seconds from the episode's first sample
pred_q0..pred_q2             rad      predicted joint angles, the rig's Euler convention
pred_quat_x..pred_quat_w              predicted orientation (x, y, z, w), w >= 0
pred_std                     rad      DVBF uncertainty (RMS orientation spread); NaN otherwise
q0..q2, gt_valid, split               ground truth, when predicted on a dataset
error_deg                    deg      geodesic error to the ground truth (NaN where invalid)
============================ ======== ====================================================

File metadata (Parquet key-value): ``joint_calib.predictions`` holds a JSON object (model name,
model dir, source path, software version, …); the same keys also appear flat as strings. A CSV
holds the same object on its first line, ``# joint_calib.predictions: {…}``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from joint_calib import __version__
from joint_calib.errors import DatasetError, UserError
from joint_calib.files import atomic_output, json_default, parse_json

FORMAT_NAME = "joint-calib-predictions"
FORMAT_VERSION = "1"
META_KEY = "joint_calib.predictions"

BASE_COLUMNS = [
    "episode_index",
    "frame_index",
    "time_ns",
    "timestamp",
    "pred_q0",
    "pred_q1",
    "pred_q2",
    "pred_quat_x",
    "pred_quat_y",
    "pred_quat_z",
    "pred_quat_w",
    "pred_std",
]
TRUTH_COLUMNS = ["q0", "q1", "q2", "gt_valid", "split", "error_deg"]
_DTYPES = {"episode_index": "int32", "frame_index": "int64", "time_ns": "int64", "gt_valid": "bool"}


SUFFIXES = (".parquet", ".csv")


def check_suffix(path: str | Path, option: str = "-o") -> str:
    """The format a predictions path names (``.parquet`` or ``.csv``), or one line."""
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise UserError(
            f"{option}: {Path(path).name!r} has no .parquet or .csv suffix; name the predictions "
            "file predictions.parquet (with metadata, for viz) or predictions.csv",
            path=path,
        )
    return suffix


def _table(df: pd.DataFrame, meta: dict[str, Any]) -> tuple[pa.Table, dict[str, Any]]:
    missing = [c for c in BASE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"predictions lack column(s) {', '.join(missing)}")
    truth = [c for c in TRUTH_COLUMNS if c in df.columns]
    if truth and len(truth) != len(TRUTH_COLUMNS):
        raise ValueError(
            f"predictions have some truth columns ({', '.join(truth)}) "
            f"but not all of {TRUTH_COLUMNS}"
        )
    cols = BASE_COLUMNS + (TRUTH_COLUMNS if truth else [])
    arrays = []
    for c in cols:
        v = df[c].to_numpy()
        if c == "split":
            arrays.append(pa.array(v.astype(str), type=pa.string()))
        else:
            arrays.append(pa.array(v.astype(_DTYPES.get(c, "float64"))))
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "software_version": __version__,
        **meta,
    }
    return pa.Table.from_arrays(arrays, names=cols), meta


def write_predictions(
    path: str | Path, df: pd.DataFrame, meta: dict[str, Any], *, force: bool = False
) -> Path:
    """Write a predictions table (columns above; truth columns all or none) with its metadata,
    whole or not at all. ``.parquet`` keeps the metadata in the file's key-value metadata; ``.csv``
    in a first comment line ``# joint_calib.predictions: {json}``."""
    path = Path(path)
    suffix = check_suffix(path)
    table, meta = _table(df, meta)
    blob = json.dumps(meta, default=json_default)
    with atomic_output(path, force=force) as tmp:
        if suffix == ".csv":
            with open(tmp, "w", encoding="utf-8", newline="") as fh:
                fh.write(f"# {META_KEY}: {blob}\n")
                table.to_pandas().to_csv(fh, index=False)
        else:
            kv = {META_KEY: blob}
            kv.update(
                {
                    k: (v if isinstance(v, str) else json.dumps(v, default=json_default))
                    for k, v in meta.items()
                }
            )
            pq.write_table(table.replace_schema_metadata(kv), tmp, compression="zstd")
    return path


def _read_csv(path: Path) -> tuple[pd.DataFrame, bytes | None]:
    with open(path, encoding="utf-8") as fh:
        first = fh.readline()
        prefix = f"# {META_KEY}: "
        blob = first[len(prefix) :].encode() if first.startswith(prefix) else None
        df = pd.read_csv(fh if blob is not None else path, dtype={"split": str})
    return df, blob


def read_predictions(path: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Read a predictions file (Parquet or CSV) → ``(DataFrame, metadata)``; one-line error if it
    is not one."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            "no such predictions file; write one with joint-calib predict", path=path
        )
    try:
        if path.suffix.lower() == ".csv":
            df, blob = _read_csv(path)
        else:
            table = pq.read_table(path)
            blob = (table.schema.metadata or {}).get(META_KEY.encode())
            df = table.to_pandas()
    except (pa.ArrowException, OSError, UnicodeDecodeError, pd.errors.ParserError) as exc:
        raise DatasetError(
            f"not a readable predictions file ({str(exc)[:200]}); re-run joint-calib predict",
            path=path,
        ) from None
    if blob is None:
        raise DatasetError(
            f"no {META_KEY} metadata; not a predictions file written by joint-calib predict",
            path=path,
        )
    meta = parse_json(blob, path=path, what=f"{META_KEY} metadata", error=DatasetError)
    if not isinstance(meta, dict):
        raise DatasetError(f"{META_KEY} metadata is not a JSON object", path=path)
    if meta.get("format") != FORMAT_NAME or str(meta.get("format_version")) != FORMAT_VERSION:
        raise DatasetError(
            f"predictions format {meta.get('format')!r} v{meta.get('format_version')} is not "
            f"{FORMAT_NAME} v{FORMAT_VERSION}; re-run joint-calib predict",
            path=path,
        )
    missing = [c for c in BASE_COLUMNS if c not in df.columns]
    if missing:
        raise DatasetError(
            f"missing column(s) {', '.join(missing)}; re-run joint-calib predict", path=path
        )
    return df, meta


def predictions_frame(
    episode: np.ndarray,
    frame: np.ndarray,
    time_ns: np.ndarray,
    timestamp: np.ndarray,
    q: np.ndarray,
    quat: np.ndarray,
    std: np.ndarray,
) -> pd.DataFrame:
    """Assemble the base columns from arrays."""
    return pd.DataFrame(
        {
            "episode_index": episode.astype(np.int32),
            "frame_index": frame.astype(np.int64),
            "time_ns": time_ns.astype(np.int64),
            "timestamp": timestamp.astype(np.float64),
            "pred_q0": q[:, 0],
            "pred_q1": q[:, 1],
            "pred_q2": q[:, 2],
            "pred_quat_x": quat[:, 0],
            "pred_quat_y": quat[:, 1],
            "pred_quat_z": quat[:, 2],
            "pred_quat_w": quat[:, 3],
            "pred_std": std.astype(np.float64),
        }
    )
