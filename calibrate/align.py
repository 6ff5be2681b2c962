"""Ground truth at every magnetic sample, episodes, leakage-free splits, and the dataset.

One row per magnetic reading — the model's input as it will arrive on the robot. For each row:

* ``time_ns`` = the reading's publish time minus the calibrated clock offset: the instant it shows
  on the common (tracker/host) clock.
* Ground truth = the relative tracker orientation SLERP-interpolated at ``time_ns`` between the
  two valid polls around it, mapped into the joint frame, ``R(q) = X⁻¹ · R_rel · Y⁻¹``. Never
  across a gap: if the bracketing valid polls are more than :data:`GT_MAX_GAP_PERIODS` tracker
  periods apart (a tracking loss, a settling tracker, a dropped stretch) the row keeps
  ``gt_valid = False`` and the nearest orientation as a placeholder.
* ``target_q*`` = the newest commanded target the host had sent when the reading arrived (its
  receive time): what the robot knows at run time.

A reading delivered twice (same publish time) is one row. Episodes break where the magnetic stream
has a gap longer than ``episode_gap_s``. Splits are
contiguous blocks in time per log (train, then val, then test), with ``guard_s`` of rows labelled
``guard`` centred on each boundary — at least the longest model window, so no training window can
overlap an evaluation window — or whole logs (``by-log``). Both are deterministic: the same logs
give the same dataset whatever the argument order or the number of workers.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from joint_calib.errors import DatasetError, LogError, UserError
from joint_calib.rotations import canonical_quat

from .calibration import build_calibration, calibrate_log, default_mounting, entry_for
from .dataset import Dataset, DatasetArrays, frames_from_arrays, write_dataset
from .interp import nominal_period_ns, slerp
from .logs import TRACKER_SETTLE_S, LogData, load_log_data
from .readings import DEFAULT_EPISODE_GAP_S, episodes, held_targets

GT_MAX_GAP_PERIODS = 3.5
"""Interpolate ground truth only between valid polls at most this many tracker periods apart."""
DEFAULT_FRACTIONS = (0.7, 0.15, 0.15)
DEFAULT_GUARD_S = 1.0
"""Guard gap between blocks of different splits: ≥ the longest model window (the paper's LSTM
sees 5 readings ≈ 77 ms at 65 Hz; sequence models train on windows up to ~1 s)."""


@dataclass
class AlignedLog:
    path: Path
    frames: pd.DataFrame  # episode_index local to the log; no split yet
    entry: dict[str, Any]  # calibration entry
    rig: dict[str, Any] | None
    joint: dict[str, Any]
    duration_s: float
    warnings: list[str]
    cleaning: dict[str, Any] | None = None  # what cleaning learned and used (per sensor)


def _euler_and_joint(data: LogData) -> tuple[str, dict[str, Any], dict[str, Any] | None]:
    try:
        rig = data.log.rig
    except UserError:
        sim = data.log.meta_json("sim_truth") or {}
        return (
            sim.get("euler", "xyz"),
            {"name": "joint", "id": 0, "euler": sim.get("euler", "xyz")},
            None,
        )
    return (
        rig.joint.euler,
        {"name": rig.joint.name, "id": rig.joint.id, "euler": rig.joint.euler},
        rig.to_dict(),
    )


def ground_truth(data: LogData, entry: dict[str, Any], euler: str) -> dict[str, np.ndarray]:
    """Ground truth at every magnetic reading of ``data`` given its calibration ``entry``."""
    offset = int(round(entry["clock"]["offset_ns"]))
    t = data.mag_t_ns - offset
    truth = data.truth
    tv, qv = truth.t_ns[truth.valid], truth.quat[truth.valid]
    period = nominal_period_ns(truth.t_ns)
    quat, ok = slerp(tv, qv, t, GT_MAX_GAP_PERIODS * period)
    m = entry["mounting"]
    x, y = Rotation.from_quat(m["mount_base_quat"]), Rotation.from_quat(m["mount_moving_quat"])
    joint = x.inv() * Rotation.from_quat(quat) * y.inv()
    q = joint.as_euler(euler)
    return {"time_ns": t, "q": q, "quat": canonical_quat(joint.as_quat()), "gt_valid": ok}


def build_frames(data: LogData, entry: dict[str, Any], euler: str) -> pd.DataFrame:
    """The rows of one log (``split`` left as train; ``episode_index`` local to the log): its
    readings (:mod:`~joint_calib.calibrate.readings`) with the ground truth at each."""
    r = data.readings
    gt = ground_truth(data, entry, euler)
    t = gt["time_ns"].astype(np.int64)
    arrays = DatasetArrays(
        episode=r.episode,
        frame=r.frame,
        time_ns=t,
        timestamp=r.timestamp(t),
        split=np.full(len(t), "train", dtype=object),
        field_mT=r.field_mT,
        ok=r.ok,
        target=r.target,
        q=gt["q"],
        quat=gt["quat"],
        gt_valid=gt["gt_valid"],
    )
    return frames_from_arrays(arrays)


def align_log(
    path: str | Path,
    *,
    calibration: dict[str, Any] | None = None,
    settle_s: float = TRACKER_SETTLE_S,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    error_knot_s: float | None = 1.0,
) -> AlignedLog:
    """Read, check, calibrate (unless ``calibration`` covers the log) and align one log."""
    t0 = time.perf_counter()
    data = load_log_data(path, settle_s=settle_s, episode_gap_s=episode_gap_s)
    t1 = time.perf_counter()
    euler, joint, rig = _euler_and_joint(data)
    entry = entry_for(calibration, data.sha256) if calibration else None
    if entry is None:
        fallback = default_mounting(calibration) if calibration else None
        entry = calibrate_log(
            data,
            euler,
            mounting=fallback,
            reuse_mounting=fallback is not None,
            error_knot_s=error_knot_s,
        )
    t2 = time.perf_counter()
    frames = build_frames(data, entry, euler)
    entry = {
        **entry,
        "timings_s": {
            "read_and_health": round(t1 - t0, 3),
            "calibrate": round(t2 - t1, 3),
            "ground_truth": round(time.perf_counter() - t2, 3),
            **entry.get("timings_s", {}),
        },
    }
    return AlignedLog(
        Path(path),
        frames,
        entry,
        rig,
        joint,
        data.duration_s,
        list(entry.get("warnings", [])),
        data.readings.cleaning.summary(),
    )


# ---- splits -------------------------------------------------------------------------------------


def parse_fractions(text: str | Sequence[float]) -> tuple[float, float, float]:
    """``"0.7,0.15,0.15"`` → fractions of train/val/test (must be ≥ 0 and sum to 1)."""
    try:
        vals = [float(v) for v in (text.split(",") if isinstance(text, str) else text)]
    except ValueError:
        raise DatasetError(
            f"--fractions {text!r}: expected three numbers like 0.7,0.15,0.15"
        ) from None
    if len(vals) != 3 or any(v < 0 for v in vals) or abs(sum(vals) - 1) > 1e-6:
        raise DatasetError(
            f"--fractions {text!r}: expected three non-negative fractions "
            "(train,val,test) summing to 1"
        )
    return vals[0], vals[1], vals[2]


def split_contiguous(
    t_ns: np.ndarray, fractions: tuple[float, float, float], guard_s: float
) -> np.ndarray:
    """Split labels for one log's rows (time-ordered): train | val | test blocks, in time, with
    ``guard_s`` of ``guard`` rows centred on every boundary where two splits meet."""
    n = len(t_ns)
    labels = np.full(n, "train", dtype=object)
    if n == 0:
        return labels
    t = t_ns.astype(np.float64)
    t0, span = t[0], t[-1] - t[0]
    ends = t0 + np.cumsum(fractions) * span
    last = max(k for k in range(3) if fractions[k] > 0)
    ends[last:] = np.inf  # the last non-empty split runs to the end
    which = np.searchsorted(ends, t, side="right")  # 0 train, 1 val, 2 test
    which = np.minimum(which, 2)
    labels = np.array(["train", "val", "test"], dtype=object)[which]
    change = np.flatnonzero(which[1:] != which[:-1])
    half = guard_s * 1e9 / 2
    for i in change:
        b = ends[which[i]]  # the boundary time between the two blocks
        labels[np.abs(t - b) < half] = "guard"
    return labels


def split_by_log(
    shas: list[str], durations: list[float], fractions: tuple[float, float, float]
) -> list[str]:
    """Whole logs to splits: in content-hash order, each log to the split
    furthest below its share."""
    n = len(shas)
    names = ["train", "val", "test"]
    wanted = [k for k in range(3) if fractions[k] > 0]
    if n < len(wanted):
        raise DatasetError(
            f"--split by-log needs at least {len(wanted)} logs for the non-zero fractions (got "
            f"{n}); pass more logs or use --split contiguous"
        )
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


# ---- the whole stage -----------------------------------------------------------------------------


def check_common_options(
    *, settle_s: float, error_knot_s: float | None, workers: int | None
) -> None:
    """The options calibrate and align share: seconds are non-negative, workers positive."""
    if not settle_s >= 0:
        raise UserError(f"--settle-s {settle_s}: expected >= 0 seconds")
    if error_knot_s is not None and not error_knot_s >= 0:
        raise UserError(
            f"--error-knots-s {error_knot_s}: expected >= 0 seconds (0 = no tracking-error model)"
        )
    if workers is not None and workers < 1:
        raise UserError(f"--workers {workers}: expected at least 1 (leave it out to use all cores)")


def _worker(args: tuple) -> AlignedLog:
    path, cal, settle_s, gap_s, knot = args
    return align_log(
        path, calibration=cal, settle_s=settle_s, episode_gap_s=gap_s, error_knot_s=knot
    )


def align_logs(
    paths: Sequence[str | Path],
    out: str | Path,
    *,
    calibration: dict[str, Any] | None = None,
    split: str = "contiguous",
    fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
    guard_s: float = DEFAULT_GUARD_S,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    settle_s: float = TRACKER_SETTLE_S,
    error_knot_s: float | None = 1.0,
    workers: int | None = None,
    command: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[Dataset, dict[str, Any]]:
    """Align logs into a dataset at ``out``; returns the dataset and the calibration used."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise UserError("no logs given; pass one or more .mcap logs")
    if split not in ("contiguous", "by-log"):
        raise DatasetError(f"--split {split!r}: expected contiguous or by-log")
    if guard_s < 0:
        raise DatasetError(f"--guard-s {guard_s}: expected >= 0 seconds")
    if not episode_gap_s > 0:  # 0 would make every reading its own episode
        raise DatasetError(
            f"--episode-gap-s {episode_gap_s}: "
            f"expected > 0 seconds (default {DEFAULT_EPISODE_GAP_S})"
        )
    check_common_options(settle_s=settle_s, error_knot_s=error_knot_s, workers=workers)
    seen: dict[str, Path] = {}
    for p in paths:
        key = str(p.resolve())
        if key in seen:
            raise UserError(f"log given twice: {p}; pass each log once")
        seen[key] = p
    args = [(p, calibration, settle_s, episode_gap_s, error_knot_s) for p in paths]
    n_workers = max(1, min(len(paths), workers or os.cpu_count() or 1))
    results: dict[Path, AlignedLog] = {}
    if n_workers == 1:
        for a in args:
            results[a[0]] = _worker(a)
            if progress:
                progress(f"aligned {a[0]}")
    else:
        with ProcessPoolExecutor(max_workers=n_workers) as pool:
            futures = {pool.submit(_worker, a): a[0] for a in args}
            for fut in as_completed(futures):
                results[futures[fut]] = (
                    fut.result()
                )  # a LogError in a worker re-raises here, one line
                if progress:
                    progress(f"aligned {futures[fut]}")
    aligned = [results[p] for p in paths]
    # same joint everywhere
    first = aligned[0]
    for a in aligned[1:]:
        if a.joint["name"] != first.joint["name"] or a.frames.shape[1] != first.frames.shape[1]:
            raise DatasetError(
                f"{a.path} is of joint {a.joint['name']!r} with {a.frames.shape[1]} columns but "
                f"{first.path} of {first.joint['name']!r} with {first.frames.shape[1]}; "
                "align one joint per dataset"
            )
    # deterministic order: by content hash, so argument order does not matter
    aligned.sort(key=lambda a: a.entry["log"]["sha256"])
    if split == "by-log":
        labels = split_by_log(
            [a.entry["log"]["sha256"] for a in aligned], [a.duration_s for a in aligned], fractions
        )
    parts = []
    ep_offset = 0
    for i, a in enumerate(aligned):
        f = a.frames
        f["episode_index"] = (f["episode_index"].to_numpy() + ep_offset).astype(np.int32)
        ep_offset = int(f["episode_index"].max()) + 1 if len(f) else ep_offset
        if split == "by-log":
            f["split"] = labels[i]
        else:
            f["split"] = split_contiguous(f["time_ns"].to_numpy(), fractions, guard_s)
        f["log_index"] = np.int16(i)
        parts.append(f)
    entries = [a.entry for a in aligned]
    cal = build_calibration(
        entries,
        euler=first.joint["euler"],
        joint=first.joint["name"],
        command=command,
        options={"settle_s": settle_s, "error_knot_s": error_knot_s},
    )
    if calibration is not None:
        cal["given_calibration"] = {
            "created_utc": calibration.get("created_utc"),
            "software_version": calibration.get("software_version"),
        }
    from joint_calib import __version__

    info: dict[str, Any] = {
        "joint": first.joint,
        "rig": first.rig,
        "sensor_count": len(
            [c for c in first.frames.columns if c.endswith("_ok") and c.startswith("mag_s")]
        ),
        "source_logs": [
            {
                "path": str(a.path),
                "sha256": a.entry["log"]["sha256"],
                "duration_s": round(a.duration_s, 3),
                "complete": a.entry["log"]["complete"],
                "rows": len(a.frames),
                "episodes": int(a.frames["episode_index"].nunique()),
                "log_index": i,
                "split": labels[i] if split == "by-log" else "contiguous",
                "cleaning": a.cleaning,
                "gt_valid_percent": round(100 * float(a.frames["gt_valid"].mean()), 3)
                if len(a.frames)
                else 0.0,
                "flagged_percent": round(
                    100
                    * float(
                        1
                        - a.frames[[c for c in a.frames.columns if c.endswith("_ok")]]
                        .to_numpy()
                        .mean()
                    ),
                    4,
                )
                if len(a.frames)
                else 0.0,
            }
            for i, a in enumerate(aligned)
        ],
        "calibration": cal,
        "split": {
            "kind": split,
            "fractions": {"train": fractions[0], "val": fractions[1], "test": fractions[2]},
            "guard_s": guard_s if split == "contiguous" else 0.0,
            "episode_gap_s": episode_gap_s,
            "rule": (
                "per log, contiguous blocks in time: train, val, test; "
                "rows within guard_s/2 of a boundary are 'guard'"
                if split == "contiguous"
                else "whole logs, in sha256 order, to the split furthest below its share"
            ),
        },
        "ground_truth": {
            "source": sorted({a.entry["ground_truth_source"] for a in aligned}),
            "interpolation": (
                f"SLERP between valid polls at most {GT_MAX_GAP_PERIODS} tracker periods apart"
            ),
            "tracker_settle_s": settle_s,
            "time_ns": (
                "magnetic publish time minus the calibrated tracker_to_magnetic_offset_ns (common "
                "tracker/host clock)"
            ),
            "targets": "newest target published at or before the reading's receive time",
        },
        "extra_columns": [
            {"name": "log_index", "dtype": "int16", "unit": "", "meaning": "index into source_logs"}
        ],
        "software_version": __version__,
        "command": command,
        "warnings": cal["warnings"],
    }
    ds = write_dataset(out, parts, info)
    return ds, cal


__all__ = [
    "align_logs",
    "align_log",
    "build_frames",
    "episodes",
    "held_targets",
    "ground_truth",
    "split_contiguous",
    "split_by_log",
    "parse_fractions",
    "LogError",
]
