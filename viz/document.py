"""Markdown documents for the review: what a log, dataset or prediction file is, in one page."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np

from joint_calib.calibrate.dataset_info import DatasetInfo
from joint_calib.collect.log_format import Log
from joint_calib.collect.summary import summarize_log
from joint_calib.rig import Rig

if TYPE_CHECKING:  # pandas costs a review of a log ~50 MB it never uses
    import pandas as pd


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}" if np.isfinite(v) else "–"
    return str(v)


def _table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _compact(value: Any, limit: int = 240) -> str:
    text = (
        value
        if isinstance(value, str)
        else json.dumps(value, separators=(", ", ": "), ensure_ascii=False, default=str)
    )
    text = text.replace("|", "\\|")  # a pipe would end the markdown table cell
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _kv_table(data: dict[str, Any]) -> str:
    """One row per key; nested values as compact JSON (long ones cut)."""
    return _table(["key", "value"], [[k, _compact(v)] for k, v in data.items()])


def _decoded(value: str) -> Any:
    try:
        return json.loads(value)
    except (json.JSONDecodeError, TypeError):
        return value


def rig_section(rig: Rig, source: str) -> str:
    lim = rig.limits.bounds()
    rows = [
        [f"q{i}", f"{np.degrees(lim[i, 0]):.1f}", f"{np.degrees(lim[i, 1]):.1f}"] for i in range(3)
    ]
    return "\n\n".join(
        [
            f"## Rig: {rig.joint.name} (id {rig.joint.id})",
            f"Rig from {source}. Euler convention `{rig.joint.euler}`; "
            f"limits ({rig.limits.kind}, bounding box, deg):",
            _table(["angle", "min", "max"], rows),
            _table(
                ["stream", "source", "rate (Hz)", "details"],
                [
                    [
                        "magnetic",
                        rig.magnetic.source,
                        rig.magnetic.rate_hz,
                        f"sensor ids {rig.magnetic.sensor_ids}",
                    ],
                    [
                        "trackers",
                        rig.trackers.source,
                        rig.trackers.rate_hz,
                        f"base {rig.trackers.base_serial}, moving {rig.trackers.moving_serial}",
                    ],
                    [
                        "robot",
                        rig.robot.sink,
                        rig.trajectory.target_rate_hz,
                        f"trajectory {rig.trajectory.kind}, ≤ {rig.trajectory.max_speed} rad/s",
                    ],
                ],
            ),
        ]
    )


def log_document(
    log: Log, *, rig: Rig, rig_source: str, shown: list[str], geometry_source: str
) -> str:
    """The session page: what was recorded, how healthy it is, and where every figure came from."""
    s = summarize_log(log)
    parts = [f"# Session log `{log.path.name}`", _log_overview(log, rig, shown, geometry_source)]
    parts += _channels_section(log, s)
    if "sensor_faults" in s:
        parts += _faults_section(s["sensor_faults"])
    if "trackers" in s:
        parts += _trackers_section(s["trackers"])
    parts.append(rig_section(rig, rig_source))
    parts += _metadata_sections(log)
    if log.attachments:
        parts += [
            "## Attachments",
            "\n".join(f"- `{n}` ({len(b)} bytes)" for n, b in sorted(log.attachments.items())),
        ]
    return "\n\n".join(parts) + "\n"


def _log_overview(log: Log, rig: Rig, shown: list[str], geometry_source: str) -> str:
    status = (
        "complete"
        if log.recovery.complete
        else (
            f"**truncated** — recovered {100 * log.recovery.fraction:.1f} % of the file "
            f"({log.recovery.error})"
        )
    )
    return "\n".join(
        [
            f"- joint: **{rig.joint.name}**, {'simulated' if log.is_simulated else 'real'} rig",
            f"- duration: {log.duration_s:.1f} s; file {status}",
            "- ball orientation in the 3D view: "
            f"**{shown[0] if shown else 'none (no ground truth in this log)'}**",
            *[f"- also plotted: {o}" for o in shown[1:]],
            f"- geometry: {geometry_source}",
            "- timelines: `log_time` (host receive time) and `frame` (magnetic sample number)",
        ]
    )


def _channels_section(log: Log, s: dict[str, Any]) -> list[str]:
    rows = [
        [
            topic,
            c["schema"],
            c["count"],
            c.get("median_rate_hz"),
            c.get("gaps"),
            c.get("worst_gap_ms"),
        ]
        for topic, c in s["channels"].items()
    ]
    skipped = sorted(set(log.channel_schemas) - set(log.streams))
    rows += [
        [topic, log.channel_schemas[topic], "(not shown)", None, None, None] for topic in skipped
    ]
    return [
        "## Channels",
        _table(["topic", "schema", "messages", "rate (Hz)", "gaps", "worst gap (ms)"], rows),
    ]


def _faults_section(faults: dict[Any, Any]) -> list[str]:
    names = [n for n in next(iter(faults.values()), {}) if n != "any"]
    rows = [
        [f"s{k} (id {sid})", *[f[n] for n in names], f["any"]]
        for k, (sid, f) in enumerate(faults.items())
    ]
    return [
        "## Sensor faults (readings with status bits set)",
        _table(["sensor", *names, "any"], rows),
    ]


def _trackers_section(t: dict[str, Any]) -> list[str]:
    rows = [
        [role, t[role]["serial"], t[role]["valid_percent"], t[role]["results"]]
        for role in ("base", "moving")
    ]
    return [
        "## Trackers",
        _table(["tracker", "serial", "valid %", "tracking results (count)"], rows),
        f"Both valid (relative pose usable): {t['both_valid_percent']} %",
    ]


def _metadata_sections(log: Log) -> list[str]:
    """The session and device records, the simulator's truth, then any other metadata record."""
    parts: list[str] = []
    for name in ("session", "devices"):
        md = log.metadata.get(name)
        if md:
            parts += [
                f"## {name.capitalize()}",
                _kv_table({k: _decoded(v) for k, v in sorted(md.items())}),
            ]
    sim = log.meta_json("sim_truth")
    if isinstance(sim, dict):
        parts += ["## Simulator truth (injected quantities)", _kv_table(sim)]
    others = sorted(set(log.metadata) - {"session", "devices", "sim_truth", "rig", "format"})
    for name in others:
        parts += [
            f"## Metadata `{name}`",
            _kv_table({k: _decoded(v) for k, v in log.metadata[name].items()}),
        ]
    return parts


def dataset_document(
    info: DatasetInfo, *, path: str, frames: pd.DataFrame, geometry_source: str, rig: Rig | None
) -> str:
    from joint_calib.calibrate.dataset import arrays_from_frames

    parts = [f"# Dataset `{path}`"]
    counts = info.row_counts.to_json_dict() if info.row_counts is not None else {}
    rows_ = arrays_from_frames(frames)
    parts.append(
        "\n".join(
            [
                f"- rows: {len(rows_)}; episodes: {len(np.unique(rows_.episode))}",
                f"- ground truth valid: {int(rows_.gt_valid.sum())} rows",
                f"- geometry: {geometry_source}",
                "- timelines: `log_time` (the dataset's corrected common clock, `time_ns`) and "
                "`frame` (row number in time order)",
            ]
        )
    )
    if counts:
        parts += [
            "## Rows per split",
            _table(["split", "rows"], [[k, v] for k, v in counts.items()]),
        ]
    if rows_.sensor_count:
        rows = [[f"s{k}", int((~rows_.ok[:, k]).sum())] for k in range(rows_.sensor_count)]
        parts += ["## Flagged samples per sensor", _table(["sensor", "flagged rows"], rows)]
    cleaning = _cleaning_rows(info)
    if cleaning:
        parts += [
            "## What cleaning learned (per sensor, median over axes)",
            _table(
                ["log", "sensor", "step (mT)", "noise (mT)", "rate (Hz)", "frozen run"], cleaning
            ),
        ]
    if rig is not None:
        parts.append(rig_section(rig, "the dataset's meta/info.json"))
    rest = {
        k: v for k, v in info.to_json_dict().items() if k not in ("rig", "row_counts", "features")
    }
    parts += ["## meta/info.json", _kv_table(rest)]
    return "\n\n".join(parts) + "\n"


def _cleaning_rows(info: DatasetInfo) -> list[list[Any]]:
    """Per source log and sensor: the learned step, noise floor, update rate and the run of
    identical readings that counts as frozen (meta/info.json ``source_logs[i].cleaning``)."""
    out: list[list[Any]] = []
    for i, src in enumerate(info.source_logs):
        fig: Any = (src.cleaning or {}).get("figures")  # the cleaning's summary, open JSON
        if not isinstance(fig, dict):
            continue
        runs = fig.get("frozen_run") or []
        for k, (step, noise, rate) in enumerate(
            zip(
                fig.get("step_mT", []),
                fig.get("noise_mT", []),
                fig.get("rate_hz", []),
                strict=False,
            )
        ):
            med = [float(np.nanmedian(np.asarray(v, float))) for v in (step, noise, rate)]
            run = runs[k] if k < len(runs) else None
            out.append([i, f"s{k}", *med, "counter" if run is None else run])
    return out


def predictions_document(
    meta: dict[str, Any],
    df: pd.DataFrame,
    *,
    path: str,
    error_deg: np.ndarray | None,
    error_source: str,
) -> str:
    parts = [f"# Predictions `{path}`", _kv_table(dict(sorted(meta.items())))]
    if error_deg is not None and np.any(np.isfinite(error_deg)):
        splits = (
            df["split"].astype(str).to_numpy() if "split" in df.columns else np.full(len(df), "all")
        )
        rows = []
        for name in ["all", *sorted(set(splits.tolist()) - {"all"})]:
            e = error_deg if name == "all" else error_deg[splits == name]
            e = e[np.isfinite(e)]
            if len(e):
                rows.append(
                    [
                        name,
                        len(e),
                        float(np.mean(e)),
                        float(np.median(e)),
                        float(np.percentile(e, 95)),
                        float(np.max(e)),
                    ]
                )
        parts += [
            f"## Geodesic error (deg; {error_source})",
            _table(["split", "rows", "mean", "median", "p95", "max"], rows),
        ]
    return "\n\n".join(parts) + "\n"
