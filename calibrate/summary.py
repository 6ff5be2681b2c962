"""What ``joint-calib info`` reports: a log's summary with calibrate's view of its health, and a
dataset's rows per split, coverage, faults, learned figures and sources. Plain JSON-ready
summaries (``info --json`` prints them as they are; :mod:`~joint_calib.calibrate.render` prints
them for people)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .calibration_model import Calibration
from .dataset import SPLITS, Dataset, load_dataset_sample
from .dataset_info import SourceLog, dataset_frame
from .settings import HealthSettings


def log_summary(path: Path, *, health: HealthSettings | None = None) -> dict[str, Any]:
    """A log's channels, rates, gaps and faults, with calibrate's ``health`` section."""
    from joint_calib.collect.log_format import read_log
    from joint_calib.collect.summary import summarize_log

    from .logs import health_section

    log = read_log(path)
    summary = summarize_log(log)
    summary["health"] = health_section(log, health=health)
    summary["usability"] = _log_usability(log, summary["health"])
    summary["ground_truth_frame"] = _log_frame(log)
    return summary


def _log_frame(log: Any) -> dict[str, str | None] | None:
    """The frame an imported log's ground truth is in, and why (None: not imported)."""
    if "import" not in log.metadata:
        return None
    from joint_calib.collect.importers.record import ground_truth_frame

    try:
        frame, why = ground_truth_frame(log)
    except Exception:  # noqa: BLE001 - a damaged record: info still shows the rest
        return None
    return {"frame": frame, "why": why}


def _log_usability(log: Any, health: dict[str, Any]) -> dict[str, Any]:
    """Whether a model can learn from the log (:func:`~.usable.usability`), from its readings
    as recorded, the flags cleaning gave them and the ground truth's span."""
    from joint_calib.collect.log_format import TOPIC_MAGNETIC
    from joint_calib.errors import UserError

    from .logs import ground_truth_stream
    from .usable import usability

    mag = log.streams.get(TOPIC_MAGNETIC)
    if mag is None or not len(mag):
        return {"usable": False, "line": "the log has no magnetic readings", "reasons": []}
    field_mT = np.asarray(mag["field_mT"])
    s = field_mT.shape[1]
    flags = health.get("magnetic", {}).get("flags", {})
    count = max(len(mag), 1)
    share = np.array([flags.get(f"s{k}", {}).get("any", 0) / count for k in range(s)])
    figures = health.get("magnetic", {}).get("cleaning", {}).get("figures", {})
    axes = figures.get("missing_axes")
    quat: np.ndarray | None = None
    valid: np.ndarray | None = None
    try:
        gt = ground_truth_stream(log)
        quat, valid = gt.quat, gt.valid
    except UserError:
        pass
    t = mag.publish_time_ns
    return usability(
        duration_s=float(t.max() - t.min()) / 1e9,
        quat=quat,
        gt_valid=valid,
        field_mT=field_mT,
        flagged_share=share,
        sensor_ids=[int(i) for i in mag.columns.get("sensor_id", np.arange(s))],
        missing_axes=None if axes is None else np.asarray(axes, bool),
    )


def dataset_summary(path: Path) -> dict[str, Any]:
    """Rows per split, ground-truth coverage, faults, what cleaning learned and sources.

    A large dataset is summarised from its metadata, exact counts and a sample of its rows
    (:func:`load_dataset_sample`): the shares, durations and coverage are then the sample's,
    and ``sampled`` says so."""
    ds, counts = load_dataset_sample(path)
    summary = _dataset_summary(ds, path)
    if counts is None:
        return summary
    dt = _typical_step_s(ds)
    for name, split in summary["splits"].items():
        rows = counts.split_rows.get(name, split["rows"])
        split["duration_s"] = round(rows * dt, 2)  # the sample's runs have gaps between them
        split["rows"] = rows
        split["episodes"] = counts.split_episodes.get(name, split["episodes"])
    summary["fingerprint"] = None  # not computed: it hashes every byte (load the dataset for it)
    summary["rows"] = counts.rows
    summary["episodes"] = counts.episodes
    summary["rows_check"] = int(sum(counts.split_rows.values()))
    summary["sampled"] = {
        "rows": counts.sampled_rows,
        "of": counts.rows,
        "note": "shares, durations and coverage are estimated from these rows",
    }
    return summary


def _typical_step_s(ds: Dataset) -> float:
    """The median time between consecutive rows of an episode, in the sample."""
    rows = ds.arrays()
    assert rows.frame is not None and rows.timestamp is not None
    order = np.lexsort((rows.frame, rows.episode))
    dt = np.diff(rows.timestamp[order])[np.diff(rows.episode[order]) == 0]
    dt = dt[dt > 0]
    return float(np.median(dt)) if len(dt) else 0.0


def _dataset_summary(ds: Dataset, path: Path) -> dict[str, Any]:
    rows = ds.arrays()
    info = ds.info
    n = len(rows)
    try:
        coverage = _split_coverage(ds)
    except Exception as exc:  # noqa: BLE001 - a dataset without a rig (limits) has no coverage
        coverage = {"note": f"not computed ({exc})", "warnings": []}
    splits = _split_rows(ds)
    return {
        "path": str(path),
        "format_version": info.format_version,
        "fingerprint": ds.fingerprint,
        "joint": info.joint.to_json_dict() if info.joint is not None else None,
        "sensor_count": ds.sensor_count,
        "rows": n,
        "episodes": int(len(np.unique(rows.episode))),
        "gt_valid_percent": round(100 * float(rows.gt_valid.mean()), 3) if n else 0.0,
        "ground_truth_frame": dataset_frame(info),
        "splits": splits,
        "split_definition": info.split.to_json_dict() if info.split is not None else None,
        "coverage": coverage,
        "flagged_per_sensor_percent": {
            f"s{k}": round(100 * float(1 - rows.ok[:, k].mean()), 4) for k in range(ds.sensor_count)
        },
        "any_sensor_flagged_percent": round(100 * float((~rows.ok).any(axis=1).mean()), 4)
        if n
        else 0.0,
        "sensor_figures": ds.sensor_figures().to_dict(),
        "usability": dataset_usability(ds),
        "sources": [_source_summary(s, info.calibration) for s in info.source_logs],
        "software_version": info.software_version,
        "warnings": [*info.warnings, *coverage.get("warnings", [])],
        "stats_features": len(ds.stats),
        "rows_check": int(np.sum([v["rows"] for v in splits.values()])),
    }


def _split_rows(ds: Dataset) -> dict[str, dict[str, Any]]:
    """Per split: rows, episodes, duration, ground-truth and flagged shares."""
    rows = ds.arrays()
    assert rows.frame is not None and rows.timestamp is not None  # read from the frames
    # a split's duration is the time its contiguous runs of rows span: the guard split (and a split
    # over several episodes) is made of separate runs, and the time between them belongs to others
    order = np.lexsort((rows.frame, rows.episode))
    split_arr, ep, ts = rows.split[order], rows.episode[order], rows.timestamp[order]
    same_run = (np.diff(ep) == 0) & (split_arr[1:] == split_arr[:-1])
    run_dt = np.where(same_run, np.diff(ts), 0.0)
    splits = {}
    for name in SPLITS:
        sel = rows.split == name
        if not sel.any():
            continue
        splits[name] = {
            "rows": int(sel.sum()),
            "episodes": int(len(np.unique(rows.episode[sel]))),
            "duration_s": round(float(run_dt[split_arr[1:] == name].sum()), 2),
            "gt_valid_percent": round(100 * float(rows.gt_valid[sel].mean()), 3),
            "flagged_percent": round(100 * float(1 - rows.ok[sel].mean()), 4),
        }
    return splits


def _split_coverage(ds: Dataset, *, limits: bool = True) -> dict[str, Any]:
    from .coverage import split_coverage

    return split_coverage(ds, limits=limits)


def dataset_usability(ds: Dataset) -> dict[str, Any]:
    """Whether a model can learn from the dataset (:func:`~.usable.usability`)."""
    from .usable import usability

    rows = ds.arrays()
    n, s = len(rows), ds.sensor_count
    ok = np.asarray(rows.ok, bool).reshape(n, s)
    t = np.asarray(rows.time_ns, np.int64)
    figures = ds.sensor_figures()
    magnetic = (ds.info.rig or {}).get("magnetic")
    given = magnetic.get("sensor_ids") if isinstance(magnetic, dict) else None
    ids = list(range(s))
    if isinstance(given, list) and len(given) == s and all(isinstance(i, int) for i in given):
        ids = [int(i) for i in given if isinstance(i, int)]
    return usability(
        duration_s=float(t.max() - t.min()) / 1e9 if n else 0.0,
        quat=np.asarray(rows.quat, np.float64),
        gt_valid=np.asarray(rows.gt_valid, bool),
        field_mT=np.asarray(rows.field_mT).reshape(n, s, 3),
        flagged_share=1 - ok.mean(axis=0) if n else np.ones(s),
        sensor_ids=ids,
        missing_axes=figures.missing_axes,
    )


def dataset_warnings(ds: Dataset, where: str | Path) -> list[str]:
    """What ``align`` warns about a dataset it wrote: its coverage, and one line when no model
    can be trained on it."""
    from .usable import cannot_train_line

    line = cannot_train_line(str(where), dataset_usability(ds))
    return [*coverage_warnings(ds), *([line] if line else [])]


def coverage_warnings(ds: Dataset) -> list[str]:
    """The coverage's warnings about a dataset's splits (none for a dataset without a rig)."""
    try:
        warnings: list[str] = _split_coverage(ds, limits=False).get("warnings", [])
    except Exception:  # noqa: BLE001 - coverage is advice; a dataset without a rig has none
        return []
    return warnings


def _source_summary(s: SourceLog, cal: Calibration | None) -> dict[str, Any]:
    entry = next((e for e in cal.logs if e.log.sha256 == s.sha256), None) if cal else None
    return {
        "path": s.path,
        "duration_s": s.duration_s,
        "rows": s.rows,
        "gt_valid_percent": s.gt_valid_percent,
        "flagged_percent": s.flagged_percent,
        "split": s.split,
        "clock_offset_ms": entry.clock.offset_ns / 1e6 if entry is not None else None,
        "clock_offset_known": entry.clock.known if entry is not None else False,
    }
