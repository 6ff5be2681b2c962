"""Ground truth at every magnetic sample, episodes, leakage-free splits, and the dataset.

One row per magnetic reading — the model's input as it will arrive on the robot. For each row:

* ``time_ns`` = the reading's publish time minus the calibrated clock offset: the instant it shows
  on the common (tracker/host) clock.
* Ground truth = the relative tracker orientation SLERP-interpolated at ``time_ns`` between the
  two valid polls around it, mapped into the joint frame, ``R(q) = X⁻¹ · R_rel · Y⁻¹`` (the
  mounting from the targets, or from the field on a nominal layout). Where neither identifies the
  mounting, it stays in the tracker's frame, and the dataset says so (``ground_truth.frame``). Never
  across a gap: if the bracketing valid polls are more than :data:`GT_MAX_GAP_PERIODS` tracker
  periods apart (a tracking loss, a settling tracker, a dropped stretch) the row keeps
  ``gt_valid = False`` and the nearest orientation as a placeholder.
* ``target_q*`` = the newest commanded target the host had sent when the reading arrived (its
  receive time): what the robot knows at run time.

The rows are the log's readings (:mod:`~joint_calib.calibrate.readings`: one per sample time,
flags, episodes, held targets). Splits (:mod:`~joint_calib.calibrate.splits`) leave guard rows
between train and evaluation rows; they are deterministic, and the dataset lists its source logs
in the order they were given.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import JsonValue

from joint_calib.errors import DatasetError, LogError, UserError
from joint_calib.rotations import canonical_quat

from .calibration import (
    GT_MAX_GAP_PERIODS,
    Calibration,
    CalibrationEntry,
    GivenCalibration,
    JointRef,
    build_calibration,
    calibrate_log,
    default_mounting,
    entry_for,
)
from .calibration_model import plain
from .check import joint_orientation
from .dataset_info import Column, DatasetInfo, GroundTruthInfo, SourceLog, SplitInfo
from .logs import TRACKER_SETTLE_S, LogData, load_log_data
from .readings import DEFAULT_EPISODE_GAP_S, episodes, held_targets
from .settings import HealthSettings
from .splits import (
    DEFAULT_BLOCK_S,
    DEFAULT_FRACTIONS,
    DEFAULT_GUARD_S,
    RULES,
    SPLIT_KINDS,
    check_by_log_count,
    log_split_kind,
    parse_fractions,
    split_by_log,
    split_contiguous,
    split_interleaved,
    split_log_rows,
)

if TYPE_CHECKING:
    import pandas as pd

    from .dataset import Dataset, DatasetArrays

Report = Callable[[str], None]


@dataclass
class AlignedLog:
    path: Path
    rows: DatasetArrays  # episode local to the log; split "train" until the splits are assigned
    entry: CalibrationEntry
    rig: dict[str, Any] | None
    joint: JointRef
    duration_s: float
    warnings: list[str]
    cleaning: dict[str, Any] | None = None  # what cleaning learned and used (per sensor)

    @property
    def frames(self) -> pd.DataFrame:
        """The rows as the dataset's frame (made on each call; ``align`` itself never needs it)."""
        from .dataset import frames_from_arrays

        return frames_from_arrays(self.rows)


def euler_and_joint(data: LogData) -> tuple[str, JointRef, dict[str, Any] | None]:
    """A log's Euler convention, its joint and its rig (as a dict; ``None`` for a log without a
    rig, whose joint is taken from the simulator's truth or the defaults)."""
    try:
        rig = data.log.rig
    except UserError:
        sim = data.log.meta_json("sim_truth") or {}
        euler = str(sim.get("euler", "xyz"))
        return euler, JointRef(name="joint", id=0, euler=euler), None
    return (
        rig.joint.euler,
        JointRef(name=rig.joint.name, id=rig.joint.id, euler=rig.joint.euler),
        rig.to_dict(),
    )


def ground_truth(data: LogData, entry: CalibrationEntry, euler: str) -> dict[str, np.ndarray]:
    """Ground truth at every magnetic reading of ``data`` given its calibration ``entry``."""
    offset = int(round(entry.clock.offset_ns))
    joint, ok = joint_orientation(data, entry, GT_MAX_GAP_PERIODS)
    return {
        "time_ns": data.mag_t_ns - offset,
        "q": joint.as_euler(euler),
        "quat": canonical_quat(joint.as_quat()),
        "gt_valid": ok,
    }


def build_frames(data: LogData, entry: CalibrationEntry, euler: str) -> pd.DataFrame:
    """The rows of one log (``split`` left as train; ``episode_index`` local to the log): its
    readings (:mod:`~joint_calib.calibrate.readings`) with the ground truth at each."""
    from .dataset import frames_from_arrays

    return frames_from_arrays(build_rows(data, entry, euler))


def build_rows(data: LogData, entry: CalibrationEntry, euler: str) -> DatasetArrays:
    """:func:`build_frames` as arrays."""
    from .dataset import DatasetArrays

    r = data.readings
    gt = ground_truth(data, entry, euler)
    t = gt["time_ns"].astype(np.int64)
    return DatasetArrays(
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


def align_log(
    path: str | Path,
    *,
    calibration: Calibration | None = None,
    settle_s: float = TRACKER_SETTLE_S,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    error_knot_s: float | None = 1.0,
    health: HealthSettings | None = None,
    trust_calibration: bool = False,
    report: Report | None = None,
    threads: int = 1,
) -> AlignedLog:
    """Read, check, calibrate (unless ``calibration`` covers the log) and align one log;
    ``report`` hears each phase as it starts; ``threads``: the cores it may use."""
    say = report or (lambda _msg: None)
    t0 = time.perf_counter()
    say("reading and cleaning")
    data = load_log_data(path, settle_s=settle_s, episode_gap_s=episode_gap_s, health=health)
    t1 = time.perf_counter()
    euler, joint, rig = euler_and_joint(data)
    entry = entry_for(calibration, data.sha256) if calibration else None
    if entry is None:
        fallback = default_mounting(calibration) if calibration else None
        say(
            f"{len(data.readings)} readings; clock offset"
            + (" (mounting from the given calibration)" if fallback else " and mounting")
        )
        entry = calibrate_log(
            data,
            euler,
            mounting=fallback,
            reuse_mounting=fallback is not None,
            error_knot_s=error_knot_s,
            given=calibration,
            trust_given=trust_calibration,
            threads=threads,
        )
    t2 = time.perf_counter()
    say("ground truth")
    rows = build_rows(data, entry, euler)
    entry = entry.model_copy(
        update={
            "timings_s": {
                "read_and_health": round(t1 - t0, 3),
                "calibrate": round(t2 - t1, 3),
                "ground_truth": round(time.perf_counter() - t2, 3),
                **entry.timings_s,
            }
        }
    )
    return AlignedLog(
        Path(path),
        rows,
        entry,
        rig,
        joint,
        data.duration_s,
        list(entry.warnings),
        data.readings.cleaning.summary(),
    )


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


def check_align_options(
    paths: Sequence[Path],
    *,
    split: str,
    fractions: tuple[float, float, float],
    guard_s: float,
    block_s: float,
    episode_gap_s: float,
    settle_s: float,
    error_knot_s: float | None,
    workers: int | None,
) -> None:
    """Everything about align's arguments that can be checked before any log is read."""
    if not paths:
        raise UserError("no logs given; pass one or more .mcap logs")
    if split not in SPLIT_KINDS:
        raise DatasetError(f"--split {split!r}: expected one of {', '.join(SPLIT_KINDS)}")
    if not guard_s >= 0:
        raise DatasetError(f"--guard-s {guard_s}: expected >= 0 seconds")
    if not block_s > 0 or not np.isfinite(block_s):
        raise DatasetError(f"--block-s {block_s}: expected > 0 seconds (default {DEFAULT_BLOCK_S})")
    if not episode_gap_s > 0:  # 0 would make every reading its own episode
        raise DatasetError(
            f"--episode-gap-s {episode_gap_s}: "
            f"expected > 0 seconds (default {DEFAULT_EPISODE_GAP_S})"
        )
    check_common_options(settle_s=settle_s, error_knot_s=error_knot_s, workers=workers)
    if split == "by-log":
        check_by_log_count(len(paths), fractions)
    seen: dict[str, Path] = {}
    for p in paths:
        key = str(Path(p).resolve())
        if key in seen:
            raise UserError(f"log given twice: {p}; pass each log once")
        seen[key] = Path(p)


def say(prefix: str, message: str) -> None:
    """Print one phase of a log's work on stderr: ``PREFIX: message``."""
    print(f"{prefix}: {message}", file=sys.stderr, flush=True)


def _worker(args: tuple[Path, dict[str, Any], str]) -> AlignedLog:
    path, kwargs, prefix = args
    return align_log(path, **kwargs, report=partial(say, prefix) if prefix else None)


def run_per_log(
    worker: Callable[[tuple], Any],
    paths: Sequence[Path],
    kwargs: dict[str, Any],
    *,
    workers: int | None,
    progress: Report | None,
    verb: str,
) -> list[Any]:
    """``worker((path, kwargs, prefix))`` for every log, in parallel across logs (one process
    each, at most ``workers``); results in the order the logs were given. With ``progress``,
    each log's phases are printed on stderr as ``[i/n] LOG: phase`` and each end is reported."""
    n = len(paths)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n_workers = max(1, min(n, workers or cores or 1))
    # cores left over (fewer logs than cores) go to the logs' own threads
    kwargs = {**kwargs, "threads": max(1, (cores or 1) // n_workers)}
    args = [(p, kwargs, f"[{i + 1}/{n}] {p}" if progress else "") for i, p in enumerate(paths)]
    results: dict[int, Any] = {}
    if n_workers == 1:
        for i, a in enumerate(args):
            results[i] = worker(a)
            if progress:
                progress(f"{verb} {a[0]}")
    else:
        # only here: one log (the common case) pays no process pool's import
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=n_workers) as pool:
            futures = {pool.submit(worker, a): i for i, a in enumerate(args)}
            for fut in as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()  # a LogError in a worker re-raises here, one line
                if progress:
                    progress(f"{verb} {args[i][0]}")
    return [results[i] for i in range(n)]


def _calibrate_one(args: tuple[Path, dict[str, Any], str]) -> tuple[CalibrationEntry, JointRef]:
    path, kwargs, prefix = args
    report = partial(say, prefix) if prefix else (lambda _msg: None)
    report("reading and cleaning")
    data = load_log_data(path, settle_s=kwargs["settle_s"], health=kwargs["health"])
    report(f"{len(data.readings)} readings; clock offset and mounting")
    euler, joint, _ = euler_and_joint(data)
    entry = calibrate_log(data, euler, error_knot_s=kwargs["knot"], threads=kwargs["threads"])
    return entry, joint


def calibrate_paths(
    paths: list[Path],
    *,
    settle_s: float,
    knot: float | None,
    workers: int | None,
    command: str | None,
    progress: Report | None = None,
    health: HealthSettings | None = None,
) -> Calibration:
    """Calibrate logs (in parallel across logs) and build the calibration document."""
    if not paths:
        raise UserError("no logs given; pass one or more .mcap logs")
    check_common_options(settle_s=settle_s, error_knot_s=knot, workers=workers)
    kwargs = {"settle_s": settle_s, "knot": knot, "health": health}
    results: list[tuple[CalibrationEntry, JointRef]] = run_per_log(
        _calibrate_one, paths, kwargs, workers=workers, progress=progress, verb="calibrated"
    )
    joints = {joint.name for _, joint in results}
    if len(joints) > 1:
        raise UserError(
            f"logs are of different joints ({', '.join(sorted(joints))}); "
            "calibrate one joint at a time"
        )
    j = results[0][1]
    return build_calibration(
        [entry for entry, _ in results],
        euler=j.euler,
        joint=j.name,
        command=command,
        options={"settle_s": settle_s, "error_knot_s": knot},
    )


def calibrate_files(
    paths: list[Path],
    out: Path,
    *,
    settle_s: float,
    knot: float | None,
    workers: int | None,
    rig_path: Path | None,
    force: bool,
    command: str | None,
    progress: Report | None = None,
) -> Calibration:
    """``joint-calib calibrate``: check ``out`` before the work, calibrate the logs (with the
    ``[health]`` of ``rig_path`` if given), write the calibration file and return it."""
    from joint_calib.files import output_path

    from .calibration import write_calibration
    from .dataset import check_output_file

    check_output_file(out)  # before the work, not after it
    output_path(out, force=force)
    cal = calibrate_paths(
        paths,
        settle_s=settle_s,
        knot=knot,
        workers=workers,
        command=command,
        progress=progress,
        health=HealthSettings.of_rig_file(rig_path),
    )
    write_calibration(out, cal, force=force)
    return cal


def align_files(
    paths: list[Path],
    out: Path,
    *,
    cal_path: Path | None,
    rig_path: Path | None,
    options: dict[str, Any],
    trust_calibration: bool,
    force: bool,
    command: str | None,
    progress: Report | None = None,
) -> tuple[Dataset, Calibration]:
    """``joint-calib align``: every cheap check (``options`` of :func:`check_align_options`, the
    output folder, the calibration file) before the first log is read, then :func:`align_logs`."""
    from .calibration import read_calibration
    from .dataset import check_output_dir

    check_align_options(paths, **options)
    check_output_dir(out, overwrite=force)
    _check_output_parent(out)
    cal = read_calibration(cal_path) if cal_path else None
    return align_logs(
        paths,
        out,
        calibration=cal,
        **options,
        health=HealthSettings.of_rig_file(rig_path),
        trust_calibration=trust_calibration,
        command=command,
        progress=progress,
        force=force,
    )


def _check_output_parent(out: Path) -> None:
    """A dataset's parent folder must be (or become) a writable folder, checked before work."""
    from joint_calib.files import output_path

    # existence and --force are checked by the caller; here a link or device at -o is refused and
    # the output's lock taken, held until the dataset is written: a second align of it is refused
    output_path(out, force=True, directory=True)


def align_logs(
    paths: Sequence[str | Path],
    out: str | Path,
    *,
    calibration: Calibration | None = None,
    split: str = "auto",
    fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
    guard_s: float = DEFAULT_GUARD_S,
    block_s: float = DEFAULT_BLOCK_S,
    episode_gap_s: float = DEFAULT_EPISODE_GAP_S,
    settle_s: float = TRACKER_SETTLE_S,
    error_knot_s: float | None = 1.0,
    workers: int | None = None,
    health: HealthSettings | None = None,
    trust_calibration: bool = False,
    command: str | None = None,
    progress: Report | None = None,
    force: bool = True,
) -> tuple[Dataset, Calibration]:
    """Align logs into a dataset at ``out``; returns the dataset and the calibration used."""
    paths = [Path(p) for p in paths]
    check_align_options(
        paths,
        split=split,
        fractions=fractions,
        guard_s=guard_s,
        block_s=block_s,
        episode_gap_s=episode_gap_s,
        settle_s=settle_s,
        error_knot_s=error_knot_s,
        workers=workers,
    )
    kwargs = {
        "calibration": calibration,
        "settle_s": settle_s,
        "episode_gap_s": episode_gap_s,
        "error_knot_s": error_knot_s,
        "health": health,
        "trust_calibration": trust_calibration,
    }
    aligned: list[AlignedLog] = run_per_log(
        _worker, paths, kwargs, workers=workers, progress=progress, verb="aligned"
    )
    _check_one_joint(aligned)
    _return_freed_memory()
    kinds = _assign_splits(aligned, split, fractions, guard_s, block_s)
    cal = build_calibration(
        [a.entry for a in aligned],
        euler=aligned[0].joint.euler,
        joint=aligned[0].joint.name,
        command=command,
        options={"settle_s": settle_s, "error_knot_s": error_knot_s},
    )
    if calibration is not None:
        cal.given_calibration = GivenCalibration(
            created_utc=calibration.created_utc, software_version=calibration.software_version
        )
    info = _dataset_info(aligned, cal, kinds, split, fractions, guard_s, block_s, episode_gap_s)
    info.command = command
    info.ground_truth = _ground_truth_info(aligned, settle_s)
    if progress:
        progress(f"writing {out}")
    from .dataset import write_dataset

    ds = write_dataset(out, [a.rows for a in aligned], info, overwrite=force)
    return ds, cal


def _return_freed_memory() -> None:
    """Hand the heap that reading and cleaning freed back to the OS before the rows are written.

    Reading an hour's log leaves ~250 MB of freed, fragmented heap that glibc keeps; writing then
    adds its own copies on top (peak RSS ~600 MB instead of ~520 MB). Not glibc: nothing to do."""
    import ctypes
    import ctypes.util

    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _column_count(rows: DatasetArrays) -> int:
    """Columns of the rows' frame: five index columns, four per sensor, 11 of targets and
    ground truth, and the extra ones."""
    return 16 + 4 * rows.sensor_count + len(rows.extra)


def _check_one_joint(aligned: list[AlignedLog]) -> None:
    first = aligned[0]
    for a in aligned[1:]:
        if a.joint.name != first.joint.name or _column_count(a.rows) != _column_count(first.rows):
            raise DatasetError(
                f"{a.path} is of joint {a.joint.name!r} with {_column_count(a.rows)} columns but "
                f"{first.path} of {first.joint.name!r} with {_column_count(first.rows)}; "
                "align one joint per dataset"
            )


def _assign_splits(
    aligned: list[AlignedLog],
    split: str,
    fractions: tuple[float, float, float],
    guard_s: float,
    block_s: float,
) -> list[str]:
    """Label every log's rows (in place), number episodes across logs in the given order, and
    return each log's split kind (or its whole-log split under ``by-log``)."""
    if split == "by-log":
        kinds = split_by_log(
            [a.entry.log.sha256 for a in aligned], [a.duration_s for a in aligned], fractions
        )
    else:
        kinds = [log_split_kind(split, a.duration_s, fractions, block_s) for a in aligned]
    ep_offset = 0
    for i, a in enumerate(aligned):
        r = a.rows
        n = len(r)
        r.episode = (np.asarray(r.episode, np.int32) + ep_offset).astype(np.int32)
        ep_offset = int(r.episode.max()) + 1 if n else ep_offset
        t = np.asarray(r.time_ns, np.int64)
        labels = (
            np.full(n, kinds[i], dtype=object)
            if split == "by-log"
            else np.asarray(split_log_rows(kinds[i], t, fractions, guard_s, block_s), object)
        )
        r.split = labels
        r.extra["log_index"] = np.full(n, i, dtype=np.int16)
    return kinds


def _source_log(i: int, a: AlignedLog, kind: str) -> SourceLog:
    r = a.rows
    n = len(r)
    ok = np.asarray(r.ok, bool).reshape(n, r.sensor_count)
    cleaning = plain(a.cleaning)
    return SourceLog(
        path=str(a.path),
        sha256=a.entry.log.sha256,
        duration_s=round(a.duration_s, 3),
        complete=a.entry.log.complete,
        rows=n,
        episodes=len(np.unique(r.episode)),
        log_index=i,
        split=kind,
        cleaning=cleaning if isinstance(cleaning, dict) else None,
        gt_valid_percent=round(100 * float(np.mean(np.asarray(r.gt_valid, bool))), 3) if n else 0.0,
        flagged_percent=round(100 * float(1 - ok.mean()), 4) if n else 0.0,
    )


def _dataset_info(
    aligned: list[AlignedLog],
    cal: Calibration,
    kinds: list[str],
    split: str,
    fractions: tuple[float, float, float],
    guard_s: float,
    block_s: float,
    episode_gap_s: float,
) -> DatasetInfo:
    from joint_calib import __version__

    first = aligned[0]
    return DatasetInfo(
        joint=first.joint,
        rig=_json_object(first.rig) if first.rig is not None else None,
        sensor_count=first.rows.sensor_count,
        source_logs=[_source_log(i, a, kinds[i]) for i, a in enumerate(aligned)],
        calibration=cal,
        split=SplitInfo(
            kind=split,
            fractions={"train": fractions[0], "val": fractions[1], "test": fractions[2]},
            guard_s=guard_s if split != "by-log" else 0.0,
            block_s=block_s if split in ("interleaved", "auto") else None,
            episode_gap_s=episode_gap_s,
            rule=RULES[split],
            per_log=kinds,
        ),
        extra_columns=[
            Column(name="log_index", dtype="int16", unit="", meaning="index into source_logs")
        ],
        software_version=__version__,
        warnings=cal.warnings,
    )


def _json_object(value: object) -> dict[str, JsonValue]:
    out = plain(value)
    assert isinstance(out, dict)
    return out


def _ground_truth_info(aligned: list[AlignedLog], settle_s: float) -> GroundTruthInfo:
    frames = {a.entry.frame or "joint" for a in aligned}
    if len(frames) > 1:
        raise DatasetError(
            "the logs' ground truth is in different frames ("
            + "; ".join(f"{a.path}: {a.entry.frame}" for a in aligned)
            + "): align logs whose mounting can be identified, or those whose cannot, apart"
        )
    frame = frames.pop()
    notes = sorted({a.entry.frame_note for a in aligned if a.entry.frame_note})
    return GroundTruthInfo(
        frame=frame,
        frame_note="; ".join(notes) or None,
        source=sorted({a.entry.ground_truth_source for a in aligned}),
        interpolation=(
            f"SLERP between valid polls at most {GT_MAX_GAP_PERIODS} tracker periods apart"
        ),
        tracker_settle_s=settle_s,
        time_ns=(
            "magnetic publish time minus the calibrated tracker_to_magnetic_offset_ns (common "
            "tracker/host clock)"
        ),
        targets="newest target published at or before the reading's receive time",
    )


__all__ = [
    "align_logs",
    "align_log",
    "build_frames",
    "build_rows",
    "episodes",
    "held_targets",
    "ground_truth",
    "split_contiguous",
    "split_interleaved",
    "split_by_log",
    "parse_fractions",
    "LogError",
]
