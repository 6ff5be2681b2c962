"""Commands of the offline stage: ``info`` (logs and datasets), ``calibrate``, ``align``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from collect.summary import summarize_log


@click.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (for scripts).")
def info(path: Path, as_json: bool) -> None:
    """Summarise a log (LOG.mcap) or a dataset directory.

    For a log: channels, message counts, duration, per-channel rate (median and worst gap), gaps
    longer than three periods, tracker validity %, sensor fault counts. A truncated log (a crash
    or power cut during collection) is recovered up to its last complete chunk, and the summary
    says how much that is.

    \b
    Examples:
      joint-calib info recordings/clean.mcap
      joint-calib info recordings/truncated.mcap --json | jq .recovered
    """
    from collect.log_format import read_log

    log = read_log(path)
    summary = summarize_log(log)
    if as_json:
        click.echo(json.dumps(summary, indent=2, default=str))
        return
    _print_log_summary(summary)


def _print_log_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(file=sys.stdout, soft_wrap=True, width=None if sys.stdout.isatty() else 160)
    state = "complete" if s["complete"] else "TRUNCATED"
    console.print(f"[bold]{s['path']}[/bold]  {s['bytes'] / 1e6:.2f} MB, {s['duration_s']:.1f} s, {state}"
                  + ("  (simulated rig)" if s["simulated"] else ""))
    if not s["complete"]:
        r = s["recovered"]
        console.print(
            f"[yellow]recovered {r['messages']} messages from {100 * r['fraction']:.1f} % of the file "
            f"(up to its last complete chunk); stopped by: {r['stopped_by']}[/yellow]"
        )
    sess = s.get("session") or {}
    if sess:
        console.print("session: " + ", ".join(f"{k}={v}" for k, v in sess.items() if k in ("start_time_utc", "seed", "software_version", "host", "speed")))
    table = Table(title="channels")
    for col in ("topic", "schema", "messages", "rate Hz", "median period ms", "worst gap ms", "gaps > 3 periods", "monotonic"):
        table.add_column(col, justify="right" if col not in ("topic", "schema") else "left")
    for topic, c in s["channels"].items():
        fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
        table.add_row(topic, c["schema"], str(c["count"]), fmt(c.get("rate_hz"), ".2f"), fmt(c.get("median_period_ms"), ".2f"),
                      fmt(c.get("worst_gap_ms"), ".1f"), str(c.get("gaps", 0)), "yes" if c.get("monotonic", True) and c.get("publish_monotonic", True) else "NO")
    console.print(table)
    if "trackers" in s:
        t = s["trackers"]
        console.print("trackers: " + ", ".join(f"{role} {t[role]['serial']} valid {t[role]['valid_percent']:.2f} %" for role in ("base", "moving"))
                      + f"; both valid {t['both_valid_percent']:.2f} %")
    if "sensor_faults" in s:
        parts = []
        for sid, f in s["sensor_faults"].items():
            detail = ", ".join(f"{k} {v}" for k, v in f.items() if k != "any" and v)
            parts.append(f"s{sid}: {f['any']}" + (f" ({detail})" if detail else ""))
        console.print("flagged readings per sensor: " + "; ".join(parts))
