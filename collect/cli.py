"""``joint-calib collect``: drive the joint and record a session."""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import click

from joint_calib.errors import LogError
from joint_calib.files import exclusive_lock, output_path
from joint_calib.options import output_option, rig_option, seed_option
from joint_calib.rig import load_rig

STATUS_WIDTH = 80
"""The live status line fits a standard terminal."""


def check_log_name(out: Path) -> None:
    """A log is written as ``*.mcap``: Foxglove, Rerun and ``joint-calib info``
    go by the extension."""
    if out.suffix.lower() != ".mcap":
        example = out.with_suffix(".mcap").name if out.name else "session.mcap"
        raise LogError(f"expected a .mcap file name for the log (e.g. -o {example})", path=out)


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
    check_log_name(out)
    from .backends.configs import check_rig

    # Before the heavy imports: a bad rig (its hardware tables too) fails fast.
    rig, _ = check_rig(load_rig(rig_path), source=rig_path or None)
    if out.is_dir():
        raise LogError(
            "is a folder; give the log's file name, e.g. -o FOLDER/session.mcap", path=out
        )
    output_path(out, force=force)

    from .recorder import record

    cmd = "joint-calib " + " ".join(sys.argv[1:]) if sys.argv else None
    # The log is written in place, chunk by chunk, so that a crash loses at most the last second;
    # the lock keeps a second writer of the same file out for the whole session.
    with exclusive_lock(out):
        result = record(
            rig,
            out,
            duration_s=None if duration == 0 else duration,
            seed=seed,
            speed=speed,  # type: ignore[arg-type]
            rig_path=rig_path,
            force=force,
            dry_run=dry_run,
            command_line=cmd,
            display=None if quiet else _display,
        )
    counts = ", ".join(f"{k} {v}" for k, v in sorted(result.message_counts.items()))
    click.echo(
        f"wrote {result.path} ({result.path.stat().st_size / 1e6:.2f} MB): {result.duration_s:.1f} "
        f"s of {rig.joint.name} in {result.wall_s:.1f} s wall, stopped by {result.stopped_by}",
        err=True,
    )
    click.echo(f"messages: {counts}", err=True)


@contextlib.contextmanager
def _display(rec) -> Iterator[None]:
    """Live status on a terminal; plain lines every few seconds otherwise."""
    stop = threading.Event()
    tty = sys.stderr.isatty()

    def line() -> str:
        return status_line(rec)

    @contextlib.contextmanager
    def every(interval: float, show: Callable[[str], None]) -> Iterator[None]:
        """Show the status line every ``interval`` s while recording, and once at the end."""

        def loop() -> None:
            while not stop.wait(interval):
                show(line())

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        try:
            yield
        finally:
            stop.set()
            th.join()
            show(line())

    if tty:
        from rich.console import Console
        from rich.live import Live

        with (
            Live(console=Console(stderr=True), refresh_per_second=4, transient=False) as live,
            every(0.25, live.update),
        ):
            yield
    else:
        with every(
            5.0 if rec.speed == "realtime" else 2.0,
            lambda text: print(text, file=sys.stderr, flush=True),
        ):
            yield


SHORT_NAMES = {"magnetic": "mag", "trackers": "trk", "target": "tgt"}


def status_line(rec, width: int = STATUS_WIDTH) -> str:
    """``12.3/60 s  magnetic 65/65  trackers 90/90  target 50/50 Hz  gaps 0  tracking ok``.

    Rates are over the last 2 s (measured/expected); a lost tracker shows as ``moving LOST`` in
    place of ``tracking ok``. The line is shortened to fit ``width``: short stream names first,
    then without the gap count, then the measured rates only, and cut as a last resort.
    """
    now = rec.clock.now_ns()
    # rate over the last 2 s, or over what has been recorded so far (a 1 s log runs at full rate)
    window = min(2.0, max(rec.elapsed_s(), 0.1))
    rates = []
    for s in rec.stats.values():
        # On the simulated clock a device may already stand a block ahead of what is written.
        end = now if rec.clock.realtime or s.last_t_ns is None else s.last_t_ns
        rates.append((s.name, f"{s.rate(end, window):.0f}", f"{s.expected_hz:.0f}"))
    gaps = sum(s.gaps for s in rec.stats.values())
    rem = rec.remaining_s()
    when = f"{rec.elapsed_s():.1f}" + (f"/{rec.elapsed_s() + rem:.0f}" if rem is not None else "")
    state = rec.tracker_state
    lost = [part.split(":")[0] for part in state.split() if part.endswith(":LOST")]
    if lost:
        tracking = f"{'+'.join(lost)} LOST"
    else:
        tracking = "tracking -" if state == "-" else "tracking ok"

    def build(short: bool, with_gaps: bool, expected: bool) -> str:
        streams = "  ".join(
            f"{SHORT_NAMES.get(n, n) if short else n} {r}" + (f"/{e}" if expected else "")
            for n, r, e in rates
        )
        return f"{when} s  {streams} Hz" + (f"  gaps {gaps}" if with_gaps else "") + f"  {tracking}"

    for args in (
        (False, True, True),
        (True, True, True),
        (True, False, True),
        (True, False, False),
    ):
        text = build(*args)
        if len(text) <= width:
            return text
    return text[: width - 3] + "..."
