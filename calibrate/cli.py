"""Commands of the offline stage: ``info`` (logs and datasets), ``calibrate``, ``align``."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

import joint_calib.calibrate._threads  # noqa: F401 - before numpy loads (see the module)
from joint_calib.options import output_option, rig_option

from .splits import SPLIT_KINDS


@click.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (for scripts).")
@rig_option(
    "For a log: a rig file whose [health] table overrides the cleaning (default: the log's).",
)
def info(path: Path, as_json: bool, rig_path: Path | None) -> None:
    """Summarise a log (LOG.mcap) or a dataset directory.

    For a log: channels, message counts, duration, per-channel rate (median and worst gap), gaps
    longer than three periods, tracker validity %, sensor fault counts. A truncated log (a crash
    or power cut during collection) is recovered up to its last complete chunk, and the summary
    says how much that is. The health section adds what calibrate sees: per stream rate, jitter,
    gaps, dropped samples, duplicates and non-monotonic times on the source's own clock; per
    sensor the readings flagged as spike, frozen, error value, saturated or missing; the
    trackers' invalid, non-OK, jumping and settling polls and quaternion sign flips.

    The cleaning learns from the log itself: per sensor the quantisation step, the noise floor in
    still stretches and the update rate, and the thresholds it derived from them (spike floor,
    frozen-run rule); `--rig FILE` overrides them with that rig's [health] table.

    For a dataset (a directory written by joint-calib align): rows and episodes per split,
    ground-truth coverage, how much of the joint's limits each split covers (and how much of
    val/test lies beyond train), flagged readings and learned figures per sensor, source logs
    and their clock offsets.

    \b
    Examples:
      joint-calib info recordings/clean.mcap
      joint-calib info recordings/truncated.mcap --json | jq .recovered
      joint-calib info demo/dataset
    """
    from joint_calib.files import dumps_json

    if path.is_dir():
        summary = dataset_summary(path)
        if as_json:
            click.echo(dumps_json(summary), nl=False)
            return
        _print_dataset_summary(summary)
        return
    from joint_calib.collect.log_format import read_log
    from joint_calib.collect.summary import summarize_log

    from .logs import health_section

    log = read_log(path)
    summary = summarize_log(log)
    summary["health"] = health_section(log, health=_health_override(rig_path))
    if as_json:
        click.echo(dumps_json(summary), nl=False)
        return
    _print_log_summary(summary)
    _print_health(summary["health"])


def _print_log_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(file=sys.stdout, soft_wrap=True, width=None if sys.stdout.isatty() else 160)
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
    for topic, c in s["channels"].items():
        fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
        table.add_row(
            topic,
            c["schema"],
            str(c["count"]),
            fmt(c.get("rate_hz"), ".2f"),
            fmt(c.get("median_period_ms"), ".2f"),
            fmt(c.get("worst_gap_ms"), ".1f"),
            str(c.get("gaps", 0)),
            "yes" if c.get("monotonic", True) and c.get("publish_monotonic", True) else "NO",
        )
    console.print(table)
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


# ---- health and dataset summaries ------------------------------------------------------------


def _console():
    from rich.console import Console

    return Console(file=sys.stdout, soft_wrap=True, width=None if sys.stdout.isatty() else 160)


def _print_health(h: dict) -> None:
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


def dataset_summary(path: Path) -> dict:
    """Rows per split, ground-truth coverage, faults, what cleaning learned and sources."""
    import numpy as np

    from .dataset import SPLITS, load_dataset

    ds = load_dataset(path)
    rows = ds.arrays()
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
    info = ds.info
    cal = info.get("calibration", {})
    n = len(rows)
    try:
        coverage = _split_coverage(ds)
    except Exception as exc:  # noqa: BLE001 - a dataset without a rig (limits) has no coverage
        coverage = {"note": f"not computed ({exc})", "warnings": []}
    return {
        "path": str(path),
        "format_version": info.get("format_version"),
        "fingerprint": ds.fingerprint,
        "joint": info.get("joint"),
        "sensor_count": ds.sensor_count,
        "rows": n,
        "episodes": int(len(np.unique(rows.episode))),
        "gt_valid_percent": round(100 * float(rows.gt_valid.mean()), 3) if n else 0.0,
        "splits": splits,
        "split_definition": info.get("split"),
        "coverage": coverage,
        "flagged_per_sensor_percent": {
            f"s{k}": round(100 * float(1 - rows.ok[:, k].mean()), 4) for k in range(ds.sensor_count)
        },
        "any_sensor_flagged_percent": round(100 * float((~rows.ok).any(axis=1).mean()), 4)
        if n
        else 0.0,
        "sensor_figures": ds.sensor_figures().to_dict(),
        "sources": [_source_summary(s, cal) for s in info.get("source_logs", [])],
        "software_version": info.get("software_version"),
        "warnings": [*info.get("warnings", []), *coverage.get("warnings", [])],
        "stats_features": len(ds.stats),
        "rows_check": int(np.sum([v["rows"] for v in splits.values()])),
    }


def _split_coverage(ds) -> dict:
    from .coverage import split_coverage

    return split_coverage(ds)


def _source_summary(s: dict, cal: dict) -> dict:
    entry = next(
        (e for e in cal.get("logs", []) if (e.get("log") or {}).get("sha256") == s.get("sha256")),
        {},
    )
    clock = entry.get("clock") or {}
    return {
        **{
            k: s.get(k)
            for k in ("path", "duration_s", "rows", "gt_valid_percent", "flagged_percent", "split")
        },
        "clock_offset_ms": clock["offset_ns"] / 1e6 if "offset_ns" in clock else None,
        "clock_offset_known": bool(clock.get("known", False)),
    }


def _print_figures(console, fig: dict, thresholds: dict | None = None) -> None:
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


def _print_dataset_summary(s: dict) -> None:
    from rich.table import Table

    console = _console()
    j = s.get("joint") or {}
    console.print(
        f"[bold]{s['path']}[/bold]  dataset format {s['format_version']}, fingerprint "
        f"{s['fingerprint']}, joint {j.get('name')} ({j.get('euler')}), {s['sensor_count']} sensors"
    )
    console.print(
        f"{s['rows']} rows in {s['episodes']} episodes; "
        f"ground truth valid on {s['gt_valid_percent']:.2f} %"
    )
    table = Table(title="splits")
    for col in ("split", "rows", "episodes", "duration s", "gt valid %", "flagged %"):
        table.add_column(col, justify="left" if col == "split" else "right")
    for name, v in s["splits"].items():
        table.add_row(
            name,
            str(v["rows"]),
            str(v["episodes"]),
            f"{v['duration_s']:.1f}",
            f"{v['gt_valid_percent']:.2f}",
            f"{v['flagged_percent']:.3f}",
        )
    console.print(table)
    sd = s.get("split_definition") or {}
    if sd:
        console.print(
            f"split: {sd.get('kind')}, fractions {sd.get('fractions')}, guard {sd.get('guard_s')} "
            f"s, episodes break at gaps > {sd.get('episode_gap_s')} s"
        )
    cov = s.get("coverage") or {}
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


# ---- progress ----------------------------------------------------------------------------------


def _progress_printer(total: int, what: str):
    """A callback printing one line per finished step on stderr (``[k/n] message``)."""
    done = [0]

    def step(msg: str) -> None:
        done[0] += 1
        print(f"{what}: {msg}", file=sys.stderr, flush=True)

    return step


def _calibrate_one(args: tuple) -> dict:
    from functools import partial

    from .align import _euler_and_joint, _say
    from .calibration import calibrate_log
    from .logs import load_log_data

    path, kwargs, prefix = args
    say = partial(_say, prefix) if prefix else (lambda _msg: None)
    say("reading and cleaning")
    data = load_log_data(path, settle_s=kwargs["settle_s"], health=kwargs["health"])
    say(f"{len(data.readings)} readings; clock offset and mounting")
    euler, joint, _ = _euler_and_joint(data)
    entry = calibrate_log(data, euler, error_knot_s=kwargs["knot"], threads=kwargs["threads"])
    return {"entry": entry, "joint": joint}


def calibrate_paths(
    paths: list[Path],
    *,
    settle_s: float,
    knot: float | None,
    workers: int | None,
    command: str | None,
    progress=None,
    health=None,
) -> dict:
    """Calibrate logs (in parallel across logs) and build the calibration document."""
    from joint_calib.errors import UserError

    from .align import check_common_options, run_per_log
    from .calibration import build_calibration

    if not paths:
        raise UserError("no logs given; pass one or more .mcap logs")
    check_common_options(settle_s=settle_s, error_knot_s=knot, workers=workers)
    kwargs = {"settle_s": settle_s, "knot": knot, "health": health}
    results = run_per_log(
        _calibrate_one, paths, kwargs, workers=workers, progress=progress, verb="calibrated"
    )
    joints = {r["joint"]["name"] for r in results}
    if len(joints) > 1:
        raise UserError(
            f"logs are of different joints ({', '.join(sorted(joints))}); "
            "calibrate one joint at a time"
        )
    j = results[0]["joint"]
    return build_calibration(
        [r["entry"] for r in results],
        euler=j["euler"],
        joint=j["name"],
        command=command,
        options={"settle_s": settle_s, "error_knot_s": knot},
    )


def _health_override(rig_path: Path | None):
    """The cleaning thresholds of ``--rig FILE`` (its ``[health]`` table), or None (each log's)."""
    if rig_path is None:
        return None
    from joint_calib.rig import load_rig

    from .cleaning import HealthSettings

    return HealthSettings.of_rig(load_rig(rig_path), f"--rig {rig_path} [health]")


_RIG_HELP = (
    "Rig file whose [health] table overrides the cleaning's learned figures and thresholds "
    "(default: the rig each log carries)."
)


def _fit_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """The options calibrate and align share: how the mounting and clock are fitted."""
    for option in reversed(
        [
            click.option(
                "--settle-s", type=float, default=3.0, show_default=True, help=_SETTLE_HELP
            ),
            click.option(
                "--error-knots-s", type=float, default=1.0, show_default=True, help=_KNOT_HELP
            ),
            click.option(
                "--workers",
                type=int,
                default=None,
                help="Processes (default: all cores, at most one per log).",
            ),
            rig_option(_RIG_HELP),
        ]
    ):
        command = option(command)
    return command


def _print_calibration(cal: dict) -> None:
    console = _console()
    for e in cal["logs"]:
        c, m = e["clock"], e.get("mounting", {})
        console.print(
            f"[bold]{e['log']['path']}[/bold] ({e['log']['duration_s']:.1f} s, ground truth from "
            f"{e['ground_truth_source']})"
        )
        unc = c.get("uncertainty_ns")
        console.print(
            f"  clock offset tracker→magnetic: {c['offset_ns'] / 1e6:+.3f} ms"
            + (f" ± {unc / 1e6:.3f} ms" if unc is not None else "")
            + f"  ({c['method'].split(' (')[0]}"
            + (" + field regression)" if "field regression" in c["method"] else ")")
        )
        if "skipped" in m:
            console.print(f"  mounting: skipped — {m['skipped']}")
        elif "mount_base_std_deg" in m:
            rr = e["robot_response"]
            console.print(
                f"  mount X (base tracker→socket) quat {_q(m['mount_base_quat'])} ± "
                f"{max(m['mount_base_std_deg']):.4f}°"
            )
            console.print(
                f"  mount Y (ball→moving tracker) quat {_q(m['mount_moving_quat'])} ± "
                f"{max(m['mount_moving_std_deg']):.4f}°"
            )
            console.print(
                f"  robot response: delay {rr['delay_s'] * 1e3:.1f} ± "
                f"{rr['delay_std_s'] * 1e3:.1f} ms, lag τ {rr['tau_s'] * 1e3:.1f} ± "
                f"{rr['tau_std_s'] * 1e3:.1f} ms"
            )
            console.print(
                "  residual after the tracking-error model: median "
                f"{m['residual_median_deg']:.4f}°, p95 {m['residual_p95_deg']:.4f}°; "
                "tracking error RMS "
                + "/".join(f"{v:.2f}" for v in m["tracking_error_rms_deg"])
                + "° (q0/q1/q2)"
            )
        else:
            console.print(f"  mounting: {m.get('source', 'given')}")
        tc = e.get("truth_check")
        if tc:
            parts = (
                [f"clock {tc['clock_offset_error_ms']:+.3f} ms"]
                if "clock_offset_error_ms" in tc
                else []
            )
            if "mount_base_error_deg" in tc:
                parts.append(
                    f"X {tc['mount_base_error_deg']:.4f}°, Y {tc['mount_moving_error_deg']:.4f}°"
                )
            console.print("  [dim]vs simulator truth: " + ", ".join(parts) + "[/dim]")
    comb = cal.get("combined", {})
    if comb.get("mounting_logs", 0) > 1:
        console.print(
            f"combined over {comb['mounting_logs']} logs: X spread "
            f"{comb['mount_base_spread_deg']:.4f}°, Y spread "
            f"{comb['mount_moving_spread_deg']:.4f}°, consistent: {comb['consistent']}"
        )


def _q(q: list[float]) -> str:
    return "(" + ", ".join(f"{v:+.5f}" for v in q) + ")"


_SETTLE_HELP = (
    "Seconds after a tracking loss whose polls are not ground truth (trackers come back with a "
    "decaying offset)."
)
_KNOT_HELP = (
    "Knot spacing (s) of the spline that models the robot's slowly varying tracking error during "
    "the mounting solve; 0 = no model (plain robust least squares)."
)


@click.command()
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@output_option(
    "Calibration file to write (refused if it exists, unless --force).",
    default=Path("calibration.json"),
)
@click.option(
    "--json", "as_json", is_flag=True, help="Also print the calibration as JSON on stdout."
)
@_fit_options
@click.option("--force", is_flag=True, help="Replace an existing calibration file at -o.")
def calibrate(
    logs: tuple[Path, ...],
    out: Path,
    as_json: bool,
    settle_s: float,
    error_knots_s: float,
    workers: int | None,
    rig_path: Path | None,
    force: bool,
) -> None:
    """Estimate the clock offset, the tracker mountings and the robot's response from logs.

    \b
    Per log, from the data alone:
      * the offset between the tracker clock and the magnetic clock (cross-correlation of
        motion energy, refined to sub-millisecond by a field regression), with an uncertainty;
        a log that states its offset (an import whose ground truth shares the readings' rows)
        keeps it and says so, without estimating;
      * the mounting rotations X (base tracker → joint base) and Y (moving link → moving
        tracker) in R_rel = X·R(q)·Y, and the robot's response (delay, first-order lag) to the
        commanded targets, by a robust least-squares fit that models the robot's slowly varying
        tracking error; residuals, and a warning when the motion did not excite every axis;
      * what the readings look like (per sensor: step, noise floor, update rate) and the
        figures `align --calibration` later uses to check this mounting on other logs.
    Logs whose ground truth is already in the joint frame (/joint/orientation, e.g. imported)
    skip the mounting. The file holds every log and a combined estimate.

    \b
    Examples:
      joint-calib calibrate recordings/clean.mcap -o CALIBRATION.json
      joint-calib calibrate demo/session.mcap -o CALIBRATION.json --force --json | jq .combined
    """
    from joint_calib.files import output_path
    from joint_calib.provenance import command_line

    from .calibration import to_json, write_calibration
    from .dataset import check_output_file

    check_output_file(out)  # before the work, not after it
    output_path(out, force=force)
    health = _health_override(rig_path)
    cal = calibrate_paths(
        list(logs),
        settle_s=settle_s,
        knot=error_knots_s or None,
        workers=workers,
        command=command_line(),
        progress=_progress_printer(len(logs), "calibrate"),
        health=health,
    )
    write_calibration(out, cal, force=force)
    if as_json:
        click.echo(to_json(cal), nl=False)
    else:
        _print_calibration(cal)
    for w in cal.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    click.echo(f"wrote {out}", err=True)


@click.command()
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@output_option(
    "Dataset directory to write (refused if it exists, unless --force).",
    required=True,
)
@click.option(
    "--calibration",
    "cal_path",
    type=click.Path(path_type=Path),
    default=None,
    help="Calibration file from joint-calib calibrate. Default: calibrate the given logs now. "
    "Its mounting is checked against each log it did not come from.",
)
@click.option(
    "--trust-calibration",
    is_flag=True,
    help="Use --calibration's mounting even where it clearly does not fit a log (a warning "
    "instead of a refusal).",
)
@click.option(
    "--split",
    type=click.Choice(list(SPLIT_KINDS)),
    default="auto",
    show_default=True,
    help="interleaved: blocks of --block-s in time, train/val/test in a fixed pattern across each "
    "log; contiguous: train, val, test blocks in time within each log; by-log: whole logs; "
    "auto: interleaved for logs under 3 minutes (if their blocks reach every split), else "
    "contiguous.",
)
@click.option(
    "--fractions",
    default="0.7,0.15,0.15",
    show_default=True,
    help="Train,val,test fractions (of time or of logs).",
)
@click.option(
    "--block-s",
    type=float,
    default=5.0,
    show_default=True,
    help="Length of the interleaved split's blocks (s).",
)
@click.option(
    "--guard-s",
    type=float,
    default=1.0,
    show_default=True,
    help=(
        "Guard gap (s) between blocks of different splits, rows labelled 'guard'; "
        "at least the longest model window."
    ),
)
@click.option(
    "--episode-gap-s",
    type=float,
    default=0.5,
    show_default=True,
    help="A magnetic gap longer than this starts a new episode.",
)
@_fit_options
@click.option("--force", is_flag=True, help="Replace an existing dataset at -o.")
def align(
    logs: tuple[Path, ...],
    out: Path,
    cal_path: Path | None,
    trust_calibration: bool,
    split: str,
    fractions: str,
    block_s: float,
    guard_s: float,
    episode_gap_s: float,
    settle_s: float,
    error_knots_s: float,
    workers: int | None,
    rig_path: Path | None,
    force: bool,
) -> None:
    """Turn logs into a Parquet training set: one row per magnetic reading, with ground truth.

    Each reading gets the joint orientation from the trackers, interpolated (SLERP) at the
    reading's instant on the calibrated common clock and mapped through the mounting rotations
    (never across tracker gaps); flagged readings are kept with mag_s{k}_ok = False. Splits
    leave no leakage: guard rows separate train from val/test rows by at least --guard-s. Logs
    are processed in parallel and listed in the dataset in the order given; each step is
    reported on stderr. Load the result with pandas: pd.read_parquet("DATASET/data").

    \b
    Examples:
      joint-calib align demo/session.mcap --force -o demo/dataset
      joint-calib align recordings/clean.mcap -o DATASET
      joint-calib align recordings/clean.mcap recordings/faulty.mcap --split by-log \
--fractions 0.5,0.5,0 -o TWO-LOGS
      joint-calib calibrate recordings/clean.mcap -o CALIBRATION.json && joint-calib align \
recordings/clean.mcap --calibration CALIBRATION.json -o DATASET
    """
    from joint_calib.provenance import command_line

    from .align import align_logs, check_align_options
    from .calibration import read_calibration
    from .dataset import check_output_dir
    from .splits import parse_fractions

    fr = parse_fractions(fractions)
    paths = list(logs)
    # every cheap check before the first log is read
    options = dict(
        split=split,
        fractions=fr,
        guard_s=guard_s,
        block_s=block_s,
        episode_gap_s=episode_gap_s,
        settle_s=settle_s,
        error_knot_s=error_knots_s or None,
        workers=workers,
    )
    check_align_options(paths, **options)
    check_output_dir(out, overwrite=force)
    _check_output_parent(out)
    cal = read_calibration(cal_path) if cal_path else None
    health = _health_override(rig_path)
    ds, used = align_logs(
        paths,
        out,
        calibration=cal,
        **options,
        health=health,
        trust_calibration=trust_calibration,
        command=command_line(),
        progress=_progress_printer(len(logs), "align"),
        force=force,
    )
    for w in used.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    for w in _coverage_warnings(ds):
        click.echo(f"warning: {w}", err=True)
    rc = ds.info["row_counts"]
    click.echo(
        f"wrote {out}: {rc['total']} rows in {rc['episodes']} episodes (train {rc['train']}, val "
        f"{rc['val']}, test {rc['test']}, guard {rc['guard']}); ground truth valid on "
        f"{100 * rc['gt_valid'] / max(rc['total'], 1):.2f} %",
        err=True,
    )


def _check_output_parent(out: Path) -> None:
    """A dataset's parent folder must be (or become) a writable folder, checked before work."""
    from joint_calib.files import output_path

    if out.exists():  # an existing (empty, or with --force a dataset) folder: its parent is fine
        return
    output_path(out, force=False)


def _coverage_warnings(ds) -> list[str]:
    try:
        from .coverage import split_coverage

        return split_coverage(ds).get("warnings", [])
    except Exception:  # noqa: BLE001 - coverage is advice; a dataset without a rig has none
        return []
