"""Commands of the offline stage: ``info`` (logs and datasets), ``calibrate``, ``align``."""

from __future__ import annotations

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

    from .render import print_dataset_summary, print_log_summary
    from .settings import HealthSettings
    from .summary import dataset_summary, log_summary

    if path.is_dir():
        summary = dataset_summary(path)
        show = print_dataset_summary
    else:
        summary = log_summary(path, health=HealthSettings.of_rig_file(rig_path))
        show = print_log_summary
    if as_json:
        click.echo(dumps_json(summary), nl=False)
    else:
        show(summary)


_RIG_HELP = (
    "Rig file whose [health] table overrides the cleaning's learned figures and thresholds "
    "(default: the rig each log carries)."
)

_SETTLE_HELP = (
    "Seconds after a tracking loss whose polls are not ground truth (trackers come back with a "
    "decaying offset)."
)
_KNOT_HELP = (
    "Knot spacing (s) of the spline that models the robot's slowly varying tracking error during "
    "the mounting solve; 0 = no model (plain robust least squares)."
)


def _fit_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """The options calibrate and align share: how the mounting and clock are fitted."""
    for option in reversed(
        [
            click.option(
                "--settle-s", type=float, default=3.0, show_default=True, help=_SETTLE_HELP
            ),
            click.option(
                "--error-knots-s",
                "error_knot_s",
                type=float,
                default=1.0,
                show_default=True,
                help=_KNOT_HELP,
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
    rig_path: Path | None,
    force: bool,
    **fit: Any,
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
    from joint_calib.provenance import command_line

    from .align import calibrate_files
    from .calibration import to_json
    from .render import print_calibration, progress_printer

    cal = calibrate_files(
        list(logs),
        out,
        settle_s=fit["settle_s"],
        knot=fit["error_knot_s"] or None,
        workers=fit["workers"],
        rig_path=rig_path,
        force=force,
        command=command_line(),
        progress=progress_printer(len(logs), "calibrate"),
    )
    if as_json:
        click.echo(to_json(cal), nl=False)
    else:
        print_calibration(cal)
    for w in cal.warnings:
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
    rig_path: Path | None,
    force: bool,
    **options: Any,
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

    from .align import align_files
    from .render import dataset_written, progress_printer
    from .splits import parse_fractions
    from .summary import dataset_warnings

    # split, fractions, guard_s, block_s, episode_gap_s and the fit options (settle_s, ...)
    options.update(
        fractions=parse_fractions(options["fractions"]),
        error_knot_s=options["error_knot_s"] or None,
    )
    ds, used = align_files(
        list(logs),
        out,
        cal_path=cal_path,
        rig_path=rig_path,
        options=options,
        trust_calibration=trust_calibration,
        force=force,
        command=command_line(),
        progress=progress_printer(len(logs), "align"),
    )
    for w in [*used.warnings, *dataset_warnings(ds, out)]:
        click.echo(f"warning: {w}", err=True)
    click.echo(dataset_written(out, ds), err=True)
