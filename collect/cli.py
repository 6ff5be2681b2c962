"""``joint-calib collect``: drive the joint and record a session."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from joint_calib.options import output_option, rig_option, seed_option

from .render import messages_line, wrote_line


@click.command()
@rig_option(
    "Rig file (TOML). Default: the built-in simulated left shoulder.",
)
@click.option(
    "--duration",
    type=float,
    default=60.0,
    show_default=True,
    help="Seconds to record; 0 = until Ctrl-C (real time only).",
)
@seed_option("Seed for the trajectory and the simulator.")
@click.option(
    "--speed",
    type=click.Choice(["realtime", "max"]),
    default="realtime",
    show_default=True,
    help="'max' runs a simulated rig as fast as the machine allows (simulated clock).",
)
@output_option(
    "The log to write (.mcap).",
    required=True,
)
@click.option("--force", is_flag=True, help="Overwrite an existing log.")
@click.option(
    "--dry-run", is_flag=True, help="Run every source but command nothing (no targets sent)."
)
@click.option("--quiet", is_flag=True, help="No live status display; only the final summary.")
def collect(
    rig_path: Path | None,
    duration: float,
    seed: int,
    speed: str,
    out: Path,
    force: bool,
    dry_run: bool,
    quiet: bool,
) -> None:
    """Drive the joint along random targets and record every stream into one MCAP log.

    Random-walk (or coverage) joint targets drive an open-loop trajectory while the magnetic
    readings, both trackers' poses, their relative orientation and the targets are logged with
    host receive times and source sample times. With no --rig the embedded physics-simulated rig
    (magpylib) is used, so this works without hardware; its log also carries the simulator's
    truth. Ctrl-C or SIGTERM stop cleanly; after a crash `joint-calib info` recovers all but the
    last second.

    \b
    Examples:
      joint-calib collect --duration 300 --seed 1 --speed max --force -o demo/session.mcap
      joint-calib collect --rig sim-roboy-legacy --duration 600 --speed max -o LEGACY.mcap
      joint-calib collect --rig MY-ROBOT.toml --dry-run --duration 10 -o CHECK.mcap
      joint-calib collect --rig MY-ROBOT.toml --duration 900 -o SESSION.mcap
    """
    from .session import collect_session
    from .status_display import live_status

    cmd = "joint-calib " + " ".join(sys.argv[1:]) if sys.argv else None
    rig, result = collect_session(
        rig_path,
        out,
        duration_s=None if duration == 0 else duration,
        seed=seed,
        speed=speed,
        force=force,
        dry_run=dry_run,
        command_line=cmd,
        display=None if quiet else live_status,
    )
    how = f"in {result.wall_s:.1f} s wall, stopped by {result.stopped_by}"
    click.echo(wrote_line(result.path, result.duration_s, rig.joint.name, how), err=True)
    click.echo(messages_line(result.message_counts), err=True)
