"""``joint-calib viz``: review a log, a dataset or predictions in Rerun."""

from __future__ import annotations

import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import click

from joint_calib.errors import UserError
from joint_calib.options import output_option, rig_option

if TYPE_CHECKING:
    from .review import Review

DEFAULT_WEB_PORT = 9877
"""--serve's web viewer port: next to the gRPC port 9876, and not Rerun's own default 9090, which
is rosbridge's port too, so a viewer and a robot's rosbridge server can run on one computer."""


class _Progress:
    """Step lines on stderr with the elapsed time; a live spinner instead when stderr is a TTY."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.status = None
        if sys.stderr.isatty():
            from rich.console import Console

            self.status = Console(stderr=True).status("starting")
            self.status.start()

    def __call__(self, message: str) -> None:
        if self.status is not None:
            self.status.update(f"{message} …")
        else:
            click.echo(f"[{time.perf_counter() - self.t0:6.1f} s] {message}", err=True)

    def done(self) -> None:
        if self.status is not None:
            self.status.stop()
            self.status = None


def _progress(message: str) -> None:
    click.echo(message, err=True)


@click.command("viz")
@click.argument("source", type=click.Path(path_type=Path))
@click.option(
    "--predictions",
    "-p",
    type=click.Path(path_type=Path),
    default=None,
    help="Predictions (.parquet from joint-calib predict) to draw beside the ground truth.",
)
@click.option(
    "--calibration",
    type=click.Path(path_type=Path),
    default=None,
    help="Mounting calibration (JSON with mount_base_quat, mount_moving_quat) that turns a real "
    "log's relative tracker orientation into joint angles. Default: the simulator's true "
    "mounting for simulated logs, else the raw relative orientation.",
)
@rig_option(
    (
        "Rig file for the geometry and Euler convention. Default: "
        "the rig the log or dataset carries."
    ),
)
@output_option(
    (
        "Write the recording to this .rrd file (headless; --save is the same option). Default "
        "when no mode is given: SOURCE with .rrd. A missing folder is created."
    ),
    dest="save_path",
    aliases=("--save",),
)
@click.option("--force", is_flag=True, help="Overwrite an existing .rrd file.")
@click.option("--spawn", is_flag=True, help="Open the native Rerun viewer (needs a display).")
@click.option(
    "--serve",
    is_flag=True,
    help="Serve a web viewer to browsers until Ctrl-C (robots without a screen).",
)
@click.option(
    "--host",
    default=None,
    help="Host name the printed --serve URL uses. Default: this machine's name.",
)
@click.option(
    "--grpc-port", default=9876, show_default=True, help="--serve/--spawn: port of the data server."
)
@click.option(
    "--web-port",
    default=DEFAULT_WEB_PORT,
    show_default=True,
    help="--serve: port of the web viewer (not 9090, which rosbridge servers use).",
)
def viz(
    source: Path,
    predictions: Path | None,
    calibration: Path | None,
    rig_path: Path | None,
    save_path: Path | None,
    force: bool,
    spawn: bool,
    serve: bool,
    host: str | None,
    grpc_port: int,
    web_port: int,
) -> None:
    """Review SOURCE (an .mcap log, a dataset directory or a rig .toml) in Rerun.

    One recording with timelines on the log's clock (log_time) and the magnetic sample number
    (frame), and a default layout: the ball (oriented by the ground truth) and the sensors in 3D,
    each sensor's field with its faults marked, targets against measured angles, and tracker,
    sensor and split states side by side.

    \b
    Examples:
      joint-calib viz demo/session.mcap -o SESSION.rrd         # then: rerun SESSION.rrd
      joint-calib viz demo/session.mcap --spawn                # native viewer (needs a display)
      joint-calib viz demo/session.mcap --serve                # browser, e.g. on a robot
      joint-calib viz demo/session.mcap -p demo/predictions.parquet --force -o demo/review.rrd
      joint-calib viz demo/dataset --predictions demo/predictions.parquet -o DATASET.rrd
      joint-calib viz LAYOUT-RIG.toml -o LAYOUT.rrd           # a layout and its bound map
    """
    save_path = _output_path(source, save_path, spawn=spawn, serve=serve, force=force)
    t0 = time.perf_counter()
    if save_path is not None and source.suffix != ".toml":  # a rig's layout review is small
        _save(source, predictions, calibration, rig_path, save_path, force=force, t0=t0)
        return
    review = _build(source, predictions, calibration, rig_path)
    for note in review.notes:
        _progress(note)
    if save_path is not None:
        _save_built(review, save_path, force=force, t0=t0)
    elif spawn:
        _spawn(review, port=grpc_port)
    else:
        _serve(review, source, host=host or socket.gethostname(), grpc=grpc_port, web=web_port)


def _output_path(
    source: Path, save_path: Path | None, *, spawn: bool, serve: bool, force: bool
) -> Path | None:
    """The .rrd to write (None for --spawn and --serve), every check done before the (slow)
    conversion: one mode at most, the file's suffix, overwrite and folder, a display to spawn on."""
    from .review import check_save_path, has_display

    modes = [
        m for m, on in (("-o", save_path is not None), ("--spawn", spawn), ("--serve", serve)) if on
    ]
    if len(modes) > 1:
        raise click.UsageError(f"choose one of -o, --spawn, --serve (got {' and '.join(modes)})")
    if not modes:
        save_path = (
            source.with_suffix(".rrd")
            if not source.is_dir()
            else source.parent / f"{source.name}.rrd"
        )
    if save_path is not None:
        check_save_path(save_path, force=force)
    if spawn and not has_display():
        raise UserError(
            "no display ($DISPLAY and $WAYLAND_DISPLAY are unset); "
            "use --serve to view in a browser or -o OUT.rrd"
        )
    return save_path


def _build(
    source: Path, predictions: Path | None, calibration: Path | None, rig_path: Path | None
) -> Review:
    """The review of SOURCE, a step line per stage on stderr (a spinner on a TTY)."""
    from .review import build_review

    if source.suffix == ".toml":  # a rig file: its layout and bound map (joint-calib design)
        from .design_view import build_design_review

        return build_design_review(source)

    progress = _Progress()
    try:
        return build_review(
            source,
            predictions=predictions,
            calibration=calibration,
            rig_path=rig_path,
            progress=progress,
        )
    finally:
        progress.done()


def _save(
    source: Path,
    predictions: Path | None,
    calibration: Path | None,
    rig_path: Path | None,
    save_path: Path,
    *,
    force: bool,
    t0: float,
) -> None:
    """The review of SOURCE encoded straight into SAVE_PATH while it is built."""
    from .review import write_review

    progress = _Progress()
    try:
        review, out = write_review(
            source,
            save_path,
            force=force,
            predictions=predictions,
            calibration=calibration,
            rig_path=rig_path,
            progress=progress,
        )
    finally:
        progress.done()
    for note in review.notes:
        _progress(note)
    _wrote(review, out, t0)


def _save_built(review: Review, save_path: Path, *, force: bool, t0: float) -> None:
    from .review import save_review

    _wrote(review, save_review(review, save_path, force=force), t0)


def _wrote(review: Review, out: Path, t0: float) -> None:
    """What was written: its rows (a layout review sends none), size and time, how to open it."""
    size = f"{out.stat().st_size / 1e6:.1f} MB"
    rows = sum(review.rows.values())
    what = size if review.kind == "design" else f"{rows} rows, {size}"
    click.echo(f"wrote {out} ({what}) in {time.perf_counter() - t0:.1f} s")
    click.echo(f"open it with: rerun {out}   (or drag it into https://rerun.io/viewer)")


def _spawn(review: Review, *, port: int) -> None:
    from .review import spawn_review

    spawn_review(review, port=port)
    click.echo(f"sent {sum(review.rows.values())} rows to the Rerun viewer")


def _serve(review: Review, source: Path, *, host: str, grpc: int, web: int) -> None:
    from .review import serve_review

    served = serve_review(review, host=host, grpc_port=grpc, web_port=web)
    click.echo(f"serving {source.name}: open {served.web_url}")
    click.echo(f"native viewer: rerun {served.grpc_url}")
    click.echo("press Ctrl-C to stop")
    sys.stdout.flush()
    _serve_until_stopped()


def _serve_until_stopped() -> None:
    """Keep the servers (threads of this process) alive until Ctrl-C or SIGTERM."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # background jobs ignore SIGINT
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    click.echo("stopped", err=True)
