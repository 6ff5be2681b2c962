"""Predictions for a whole dataset or MCAP log, vectorised (``joint-calib predict``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from joint_calib.calibrate.dataset import Dataset
from joint_calib.errors import LogError, ModelError, UserError, require_extra
from joint_calib.files import output_path
from joint_calib.rotations import geodesic_angle_matrix, matrix_to_euler, matrix_to_quat

from . import registry
from .compat import check_compatible, rig_identity
from .data import Rows, rows_from_dataset, segment_ids, stream_ids
from .inference import predict_rows
from .model_config import ModelConfig, RigIdentity
from .predictions import predictions_frame


def dataset_identity(ds: Dataset) -> RigIdentity:
    """The rig identity of a dataset (what :func:`check_compatible` compares)."""
    joint = ds.info.joint.to_json_dict() if ds.info.joint is not None else None
    return rig_identity(ds.info.rig, joint, ds.euler)


def _frame(
    model: Any, config: ModelConfig, rows: Rows, runs: np.ndarray
) -> tuple[pd.DataFrame, np.ndarray]:
    pred = predict_rows(model, rows, runs)
    q = matrix_to_euler(pred.rotation, config.euler)
    quat = matrix_to_quat(pred.rotation)
    df = predictions_frame(
        rows.episode, rows.frame, rows.time_ns, rows.timestamp, q, quat, pred.std
    )
    return df, pred.rotation


def predict_dataset(model: Any, config: ModelConfig, ds: Dataset) -> tuple[pd.DataFrame, list[str]]:
    """One row per dataset row; each episode is one stream (splits do not reset the estimator).
    Also returns the notes on the model's fit to this dataset's rig."""
    notes = check_compatible(
        config, dataset_identity(ds), ds.sensor_count, where=ds.path, what="dataset"
    )
    rows = rows_from_dataset(ds)
    df, rot = _frame(model, config, rows, stream_ids(rows.episode, rows.frame))
    err = np.degrees(geodesic_angle_matrix(rot, rows.rotation.astype(np.float64)))
    df["q0"], df["q1"], df["q2"] = rows.q[:, 0], rows.q[:, 1], rows.q[:, 2]
    df["gt_valid"] = rows.gt_valid
    df["split"] = rows.split.astype(str)
    df["error_deg"] = np.where(rows.gt_valid, err, np.nan)
    return df, notes


def rows_from_log(
    path: str | Path, warn: Callable[[str], None] | None = None
) -> tuple[Rows, RigIdentity]:
    """Magnetic readings (and held targets) of an MCAP log as :class:`Rows` without ground truth,
    and the log's rig identity.

    The readings come from :func:`joint_calib.calibrate.readings.read_readings`, the path every
    stage takes from a log (sample-time order, one row per reading, the dataset's flags, episodes
    at gaps, the target held at each reading's arrival), so the model sees the inputs it was
    trained on. ``time_ns`` is the host receive time, the log's own clock (viz draws on it).
    """
    from joint_calib.calibrate.readings import read_readings

    r = read_readings(path, warn=warn)
    n = len(r)
    if n == 0:
        raise LogError("channel /magnetic holds no readings; nothing to predict", path=path)
    if r.rig is not None:
        identity = rig_identity(r.rig.to_dict(), None, r.rig.joint.euler)
    else:  # a log without a readable rig: the joint is unknown
        identity = rig_identity(None, None, "")
    identity.sensor_ids = [int(i) for i in r.sensor_ids]  # what the log's readings say
    split = np.full(n, "guard", dtype=object)  # no split: never scored
    episode = r.episode.astype(np.int64)
    rows = Rows(
        field_mT=r.field_mT.astype(np.float32),
        ok=r.ok,
        target=r.target.astype(np.float32),
        rotation=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
        q=np.full((n, 3), np.nan),
        gt_valid=np.zeros(n, dtype=bool),
        episode=episode,
        frame=r.frame.astype(np.int64),
        time_ns=r.receive_ns.astype(np.int64),
        timestamp=r.timestamp(),
        split=split,
        segment=segment_ids(episode, split, r.frame),
    )
    return rows, identity


def predict_log(
    model: Any,
    config: ModelConfig,
    path: str | Path,
    warn: Callable[[str], None] | None = None,
) -> tuple[pd.DataFrame, list[str]]:
    """One row per magnetic reading of an MCAP log (time = host receive time), and the notes on
    the model's fit to the log's rig; ``warn`` hears about a truncated log."""
    rows, identity = rows_from_log(path, warn=warn)
    notes = check_compatible(config, identity, rows.sensor_count, where=path, what="log")
    if registry.get(config.model).needs_targets and not np.isfinite(rows.target).any():
        notes.append(
            f"the log holds no /target commands; model {config.model} uses them as its "
            "control input and runs without"
        )
    df, _ = _frame(model, config, rows, rows.segment)
    return df, notes


def check_export(config: ModelConfig, fmt: str, model_dir: Path) -> None:
    """Refuse an export the family does not offer, or whose extra is not installed (one line)."""
    family = registry.get(config.model)
    if fmt not in family.export_formats:
        offered = ", ".join(family.export_formats) or "none"
        raise ModelError(
            f"model {family.name} has no {fmt} export (it exports: {offered})", path=model_dir
        )
    if fmt == "onnx":
        require_extra("onnx", extra="export", purpose="--export onnx")
        require_extra("onnxruntime", extra="export", purpose="--export onnx")


def check_output_file(path: Path, *, force: bool, option: str) -> None:
    """An output file that may be written (not a folder; not over a file without --force)."""
    if path.is_dir():
        raise UserError(f"is a directory; {option} names the file to write", path=path)
    output_path(path, force=force, option=option)


def predict_to_file(
    model: Any,
    config: ModelConfig,
    model_dir: Path,
    source: Path,
    out: Path,
    *,
    force: bool,
    progress: bool,
    warn: Callable[[str], None],
) -> str:
    """Predict every reading of ``source`` (a dataset directory or a log) into ``out``, with
    the metadata viz reads; ``warn`` hears the notes. Returns the closing line."""
    from joint_calib import __version__
    from joint_calib.calibrate.dataset import load_dataset

    from .predictions import write_predictions
    from .progress import StepProgress

    with StepProgress(f"predict {Path(model_dir).name}", 3, enabled=progress) as bar:
        bar.step(f"reading {source.name}")
        if source.is_dir():
            ds = load_dataset(source)
            bar.step("predicting")
            df, notes = predict_dataset(model, config, ds)
            kind = "dataset"
        else:
            bar.step("predicting")
            df, notes = predict_log(model, config, source, warn=warn)
            kind = "log"
        bar.step(f"writing {out.name}")
        meta = {
            "model": config.model,
            "model_dir": str(model_dir),
            "source": str(source),
            "source_kind": kind,
            "euler": config.euler,
            "software_version": __version__,
            "time_source": "dataset time_ns"
            if kind == "dataset"
            else "magnetic log_time (host receive)",
            "model_dataset_fingerprint": config.dataset_fingerprint,
            "notes": notes,
        }
        write_predictions(out, df, meta, force=force)
    for note in notes:
        warn(f"{config.model} ({model_dir}): {note}")
    extra = ""
    if kind == "dataset":
        test = df[(df["split"] == "test") & df["gt_valid"]]
        if len(test):
            extra = f"; test rows median geodesic error {test['error_deg'].median():.3f}°"
    return f"wrote {out}: {len(df)} predictions from {kind} {source}{extra}"


def predict_command(
    model_dir: Path,
    source: Path | None,
    out: Path | None,
    export_fmt: str | None,
    export_path: Path | None,
    *,
    force: bool,
    progress: bool,
    say: Callable[[str], None],
    warn: Callable[[str], None],
) -> None:
    """``predict``'s work: outputs checked before the work, the predictions, the export;
    ``say`` hears what was written, ``warn`` the notes."""
    from joint_calib.files import atomic_output

    from .export import SUFFIX, export_model
    from .model_dir import load_model
    from .predictions import check_suffix

    if out is not None:  # before the work, not after it
        check_output_file(out, force=force, option="-o")
        check_suffix(out)
    if export_fmt is not None:
        export_path = export_path or (model_dir / ("model" + SUFFIX[export_fmt]))
        check_output_file(export_path, force=force, option="--export-path")
    model, config = load_model(model_dir)
    if export_fmt is not None:
        check_export(config, export_fmt, model_dir)
    if source is not None and out is not None:
        say(
            predict_to_file(
                model, config, model_dir, source, out, force=force, progress=progress, warn=warn
            )
        )
    if export_fmt is not None and export_path is not None:
        with atomic_output(export_path, force=force, option="--export-path") as tmp:
            export_model(model, tmp, export_fmt)
        say(f"wrote {export_path}: {export_fmt} export of {config.model} (outputs match torch)")
