"""How the offline stage's commands print their results for people: a log's summary and health,
a dataset's summary, a calibration, and progress lines on stderr. ``--json`` prints the same
results as JSON instead (:mod:`~joint_calib.calibrate.summary`, the calibration file)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .calibration_model import Calibration, Mounting, RobotResponse, TruthCheck
from .dataset_info import dataset_frame

if TYPE_CHECKING:
    from pathlib import Path

    from rich.console import Console

    from .dataset import Dataset


def print_log_summary(s: dict[str, Any]) -> None:
    """A log's summary (:func:`~.summary.log_summary`) for people, its health section last."""
    console = _console()
    _print_log_header(console, s)
    _print_channels(console, s["channels"])
    _print_trackers_and_faults(console, s)
    print_health(s["health"])
    _print_usability(console, s.get("usability") or {})


def _print_log_header(console: Console, s: dict[str, Any]) -> None:
    state = "TRUNCATED" if not s["complete"] else "DAMAGED" if "recovered" in s else "complete"
    console.print(
        f"[bold]{s['path']}[/bold]  {s['bytes'] / 1e6:.2f} MB, {s['duration_s']:.1f} s, {state}"
        + ("  (simulated rig)" if s["simulated"] else "")
    )
    if "recovered" in s:
        r = s["recovered"]
        console.print(
            f"[yellow]recovered {r['messages']} messages from {100 * r['fraction']:.1f} % of the "
            f"file: {r['report']}[/yellow]"
        )
        for line in r["damage"][:10]:
            console.print(f"[yellow]  - {line}[/yellow]")
        if len(r["damage"]) > 10:
            console.print(f"[yellow]  … and {len(r['damage']) - 10} more (see --json)[/yellow]")
    gf = s.get("ground_truth_frame")
    if gf and gf.get("frame"):
        console.print(f"ground truth frame: {gf['frame']} ({gf.get('why')})")
    sess = s.get("session") or {}
    if sess:
        console.print(
            "session: "
            + ", ".join(
                f"{k}={v}"
                for k, v in sess.items()
                if k in ("start_time_utc", "seed", "software_version", "host", "speed")
            )
        )


def _print_channels(console: Console, channels: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title="channels")
    for col in (
        "topic",
        "schema",
        "messages",
        "rate Hz",
        "median period ms",
        "worst gap ms",
        "gaps > 3 periods",
        "monotonic",
    ):
        table.add_column(col, justify="right" if col not in ("topic", "schema") else "left")
    for topic, c in channels.items():
        table.add_row(
            topic,
            c["schema"],
            str(c["count"]),
            _fmt(c.get("rate_hz"), ".2f"),
            _fmt(c.get("median_period_ms"), ".2f"),
            _fmt(c.get("worst_gap_ms"), ".1f"),
            str(c.get("gaps", 0)),
            "yes" if c.get("monotonic", True) and c.get("publish_monotonic", True) else "NO",
        )
    console.print(table)


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _print_trackers_and_faults(console: Console, s: dict[str, Any]) -> None:
    if "trackers" in s:
        t = s["trackers"]
        console.print(
            "trackers: "
            + ", ".join(
                f"{role} {t[role]['serial']} valid {t[role]['valid_percent']:.2f} %"
                for role in ("base", "moving")
            )
            + f"; both valid {t['both_valid_percent']:.2f} %"
        )
    if "sensor_faults" in s:
        parts = []
        for sid, f in s["sensor_faults"].items():
            detail = ", ".join(f"{k} {v}" for k, v in f.items() if k != "any" and v)
            parts.append(f"s{sid}: {f['any']}" + (f" ({detail})" if detail else ""))
        # the driver's own status bits; calibrate's flags (spikes, frozen runs, …)
        # follow under health
        console.print("driver status flags per sensor: " + "; ".join(parts))


def _console() -> Console:
    from rich.console import Console

    return Console(file=sys.stdout, soft_wrap=True, width=None if sys.stdout.isatty() else 160)


def print_health(h: dict[str, Any]) -> None:
    """calibrate's view of a log's health (:func:`~.logs.health_section`)."""
    console = _console()
    console.print("[bold]health[/bold] (source clocks)")
    for name in ("magnetic", "trackers", "joint_orientation", "targets"):
        if name not in h:
            continue
        s = h[name]
        line = (
            f"  {name}: {s['count']} samples, {s.get('rate_hz') or 0:.2f} Hz, jitter "
            f"{s.get('jitter_ms') or 0:.3f} ms, gaps {s.get('gaps', 0)} (dropped "
            f"{s.get('dropped', 0)}, longest {s.get('longest_gap_ms', 0):.1f} ms), duplicates "
            f"{s.get('duplicates', 0)}, non-monotonic {s.get('non_monotonic', 0)}"
        )
        if "receive_jitter_ms" in s:
            line += (
                f", receive − sample time {s['receive_minus_publish_ms']:.2f} ± "
                f"{s['receive_jitter_ms']:.3f} ms"
            )
        console.print(line)
        if name == "magnetic":
            parts = []
            for sensor, f in s["flags"].items():
                detail = ", ".join(f"{k} {v}" for k, v in f.items() if k != "any" and v)
                parts.append(f"{sensor} {f['any']}" + (f" ({detail})" if detail else ""))
            console.print(
                f"    flagged {s['flagged_percent']:.3f} % of readings: " + "; ".join(parts)
            )
            if "cleaning" in s:
                _print_figures(console, s["cleaning"]["figures"], s["cleaning"]["thresholds"])
        if name == "trackers":
            # stricter than the summary's "valid": settling polls after a loss are not ground truth
            console.print(
                f"    usable as ground truth {s['valid_percent']:.2f} %: invalid {s['invalid']}, "
                f"not OK {s['not_ok']}, jumps {s['jump']}, settling {s['settling']}, quaternion "
                f"sign flips {s['quaternion_sign_flips']}"
            )


def _print_figures(
    console: Console, fig: dict[str, Any], thresholds: dict[str, Any] | None = None
) -> None:
    """Per sensor: what cleaning learned (median over axes) and the thresholds it used."""
    import numpy as np

    console.print(f"  sensor figures ({fig.get('source')}):")
    runs = fig.get("frozen_run") or []
    missing = fig.get("missing") or []
    sensors = (thresholds or {}).get("sensors") or []
    for k, (step, noise, rate) in enumerate(
        zip(fig["step_mT"], fig["noise_mT"], fig["rate_hz"], strict=False)
    ):
        # a missing sensor learned nothing: NaN, said as such, without numpy's all-NaN warning
        med = [
            float(np.nanmedian(a)) if np.isfinite(a := np.asarray(v, float)).any() else np.nan
            for v in (step, noise, rate)
        ]
        line = (
            f"    s{k}: step {med[0]:.4g} mT, noise floor {med[1]:.3g} mT, update rate "
            f"{med[2]:.1f} Hz"
        )
        if k < len(missing) and missing[k]:
            line += ", MISSING"
        if k < len(sensors):
            t = sensors[k]
            frozen = t.get("frozen", {})
            line += f"; spike floor {max(t.get('spike_floor_mT', [0])):.3g} mT"
            line += f"; frozen: {frozen.get('rule', '?')}"
            moving = frozen.get("moving")
            if isinstance(moving, dict) and moving.get("min_run_without_jump"):
                line += f" (moving: runs of {moving['min_run_without_jump']}+)"
        elif k < len(runs) and runs[k]:
            line += f"; frozen runs of {runs[k]}+ readings"
        console.print(line)


def print_dataset_summary(s: dict[str, Any]) -> None:
    """A dataset's summary (:func:`~.summary.dataset_summary`) for people."""
    console = _console()
    j = s.get("joint") or {}
    fingerprint = s["fingerprint"] or "not computed (a sampled summary)"
    console.print(
        f"[bold]{s['path']}[/bold]  dataset format {s['format_version']}, fingerprint "
        f"{fingerprint}, joint {j.get('name')} ({j.get('euler')}), {s['sensor_count']} sensors"
    )
    console.print(
        f"{s['rows']} rows in {s['episodes']} episodes; "
        f"ground truth valid on {s['gt_valid_percent']:.2f} %, in the "
        + _frame_words(s.get("ground_truth_frame") or "joint")
    )
    _print_splits(console, s["splits"])
    _print_split_definition(console, s.get("split_definition") or {}, s.get("coverage") or {})
    console.print(
        "flagged readings per sensor: "
        + ", ".join(f"{k} {v:.3f} %" for k, v in s["flagged_per_sensor_percent"].items())
        + f"; any sensor {s['any_sensor_flagged_percent']:.3f} %"
    )
    _print_figures(console, s["sensor_figures"])
    for src in s["sources"]:
        off = src.get("clock_offset_ms")
        console.print(
            f"  source {src['path']}: {src['duration_s']} s, {src['rows']} rows, "
            f"split {src.get('split')}, gt valid {src['gt_valid_percent']} %"
            + (f", clock offset {off:.3f} ms" if off is not None else "")
            + (" (known, not estimated)" if src.get("clock_offset_known") else "")
        )
    for w in s.get("warnings", []):
        console.print(f"[yellow]warning: {w}[/yellow]")
    _print_usability(console, s.get("usability") or {})


def _print_usability(console: Console, u: dict[str, Any]) -> None:
    """One line when no model can be trained on it (nothing when it is usable)."""
    if u and not u.get("usable", True) and u.get("line"):
        console.print(f"[yellow]cannot train a model on it: {u['line']}[/yellow]")


def _print_splits(console: Console, splits: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title="splits")
    for col in ("split", "rows", "episodes", "duration s", "gt valid %", "flagged %"):
        table.add_column(col, justify="left" if col == "split" else "right")
    for name, v in splits.items():
        table.add_row(
            name,
            str(v["rows"]),
            str(v["episodes"]),
            f"{v['duration_s']:.1f}",
            f"{v['gt_valid_percent']:.2f}",
            f"{v['flagged_percent']:.3f}",
        )
    console.print(table)


def _print_split_definition(console: Console, sd: dict[str, Any], cov: dict[str, Any]) -> None:
    if sd:
        console.print(
            f"split: {sd.get('kind')}, fractions {sd.get('fractions')}, guard {sd.get('guard_s')} "
            f"s, episodes break at gaps > {sd.get('episode_gap_s')} s"
        )
    if cov.get("splits"):
        console.print(
            f"limits covered within {cov['within_deg']:g}° of a pose: "
            + ", ".join(
                f"{name} {v['limits_covered_percent']:.1f} %"
                + (
                    f" ({v['beyond_train_percent']:.1f} % of its poses > {cov['beyond_deg']:g}° "
                    "from train)"
                    if "beyond_train_percent" in v
                    else ""
                )
                for name, v in cov["splits"].items()
            )
        )


def _frame_words(frame: str) -> str:
    return (
        "joint's frame"
        if frame == "joint"
        else f"tracker's frame ({frame}: the mounting rotations are not identified, so it is "
        "not the joint's orientation)"
    )


def dataset_written(out: Path, ds: Dataset) -> str:
    """The line ``align`` ends with: rows, episodes and splits written, ground-truth share."""
    rc = ds.info.row_counts
    if rc is None:  # written by write_dataset: never
        return f"wrote {out}"
    return (
        f"wrote {out}: {rc.total} rows in {rc.episodes} episodes (train {rc.train}, val "
        f"{rc.val}, test {rc.test}, guard {rc.guard}); ground truth valid on "
        f"{100 * rc.gt_valid / max(rc.total, 1):.2f} %, in the "
        + _frame_words(dataset_frame(ds.info))
    )


def progress_printer(total: int, what: str) -> Callable[[str], None]:
    """A callback printing one line per finished step on stderr (``[k/n] message``)."""
    done = [0]

    def step(msg: str) -> None:
        done[0] += 1
        print(f"{what}: {msg}", file=sys.stderr, flush=True)

    return step


def print_calibration(cal: Calibration) -> None:
    """Per log: the clock offset, the mountings and the robot's response; the combined spread."""
    console = _console()
    for e in cal.logs:
        c, m = e.clock, e.mounting
        console.print(
            f"[bold]{e.log.path}[/bold] ({e.log.duration_s:.1f} s, ground truth from "
            f"{e.ground_truth_source})"
        )
        unc = c.uncertainty_ns
        console.print(
            f"  clock offset tracker→magnetic: {c.offset_ns / 1e6:+.3f} ms"
            + (f" ± {unc / 1e6:.3f} ms" if unc is not None else "")
            + f"  ({c.method.split(' (')[0]}"
            + (" + field regression)" if "field regression" in c.method else ")")
        )
        if e.frame is not None:
            console.print(f"  ground truth frame: {e.frame} ({e.frame_note})")
        if m is not None and m.skipped is not None:
            console.print(f"  mounting: skipped — {m.skipped}")
        elif m is not None and m.identified_by == "field":
            _print_field_mounting(console, m)
        elif m is not None and m.estimated and e.robot_response is not None:
            _print_mounting(console, m, e.robot_response)
        else:
            console.print(f"  mounting: {(m.source if m else None) or 'given'}")
        if e.truth_check:
            _print_truth_check(console, e.truth_check)
    comb = cal.combined
    if comb.mounting_logs > 1:
        console.print(
            f"combined over {comb.mounting_logs} logs: X spread "
            f"{comb.mount_base_spread_deg:.4f}°, Y spread "
            f"{comb.mount_moving_spread_deg:.4f}°, consistent: {comb.consistent}"
        )


def _print_mounting(console: Console, m: Mounting, rr: RobotResponse) -> None:
    console.print(
        f"  mount X (base tracker→socket) quat {_q(m.mount_base_quat)} ± "
        f"{max(m.mount_base_std_deg or [0.0]):.4f}°"
    )
    console.print(
        f"  mount Y (ball→moving tracker) quat {_q(m.mount_moving_quat)} ± "
        f"{max(m.mount_moving_std_deg or [0.0]):.4f}°"
    )
    console.print(
        f"  robot response: delay {rr.delay_s * 1e3:.1f} ± "
        f"{_ms(rr.delay_std_s)} ms, lag τ {rr.tau_s * 1e3:.1f} ± "
        f"{_ms(rr.tau_std_s)} ms"
    )
    console.print(
        "  residual after the tracking-error model: median "
        f"{m.residual_median_deg:.4f}°, p95 {m.residual_p95_deg:.4f}°; "
        "tracking error RMS "
        + "/".join(f"{v:.2f}" for v in m.tracking_error_rms_deg or [])
        + "° (q0/q1/q2)"
    )


def _print_field_mounting(console: Console, m: Mounting) -> None:
    fit = m.field_fit if isinstance(m.field_fit, dict) else {}
    for name, q, std in (
        ("X (base→socket)", m.mount_base_quat, m.mount_base_std_deg),
        ("Y (ball→moving tracker)", m.mount_moving_quat, m.mount_moving_std_deg),
    ):
        console.print(f"  mount {name} quat {_q(q)} ± {max(std or [0.0]):.4f}° (from the field)")
    res = fit.get("field_residual_rms_mT")
    floor, r2 = fit.get("noise_floor_mT"), fit.get("field_r2")
    console.print(
        "  field residual RMS per sensor: "
        + ", ".join(
            f"s{k} {v:.2f} mT" if isinstance(v, int | float) else f"s{k} unused"
            for k, v in enumerate(res if isinstance(res, list) else [])
        )
        + f" (floor {floor if isinstance(floor, int | float) else 0.0:.2f} mT); explains "
        f"{100 * (r2 if isinstance(r2, int | float) else 0.0):.1f} % of the variance"
        + ("; magnets' poses fitted" if fit.get("layout_fitted") else "")
    )


def _ms(s: float | None) -> str:
    return f"{s * 1e3:.1f}" if s is not None else "nan"


def _print_truth_check(console: Console, tc: TruthCheck) -> None:
    parts = (
        [f"clock {tc.clock_offset_error_ms:+.3f} ms"]
        if tc.clock_offset_error_ms is not None
        else []
    )
    if tc.mount_base_error_deg is not None:
        parts.append(f"X {tc.mount_base_error_deg:.4f}°, Y {tc.mount_moving_error_deg:.4f}°")
    console.print("  [dim]vs simulator truth: " + ", ".join(parts) + "[/dim]")


def _q(q: list[float]) -> str:
    return "(" + ", ".join(f"{v:+.5f}" for v in q) + ")"
