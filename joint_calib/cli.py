"""The ``joint-calib`` command line.

Each stage owns its commands (``collect/cli.py``, ``calibrate/cli.py``, …); this group only lists
them and loads a stage when its command runs, so ``joint-calib --help`` stays fast and a stage's
heavy imports (torch, rerun) are paid only by the commands that need them.
"""

from __future__ import annotations

import difflib
import importlib
import os
import sys
import threading
from typing import NoReturn

import click

from . import __version__
from .errors import UserError

# name -> ("module:attribute", one-line help). Order is the order of the pipeline.
COMMANDS: dict[str, tuple[str, str]] = {
    "rig": ("joint_calib.cli:rig", "Check a rig file and print it with every default filled in."),
    "devices": (
        "joint_calib.collect.backends.cli:devices",
        "List the trackers, I2C sensors and rosbridge links this computer sees.",
    ),
    "collect": (
        "joint_calib.collect.cli:collect",
        "Drive the joint and record a session into one MCAP log.",
    ),
    "import": (
        "joint_calib.collect.import_cli:import_command",
        "Bring a ROS bag or a text/CSV log in as a joint-calib log.",
    ),
    "calibrate": (
        "joint_calib.calibrate.cli:calibrate",
        "Estimate clock offset, tracker mountings and robot response from logs.",
    ),
    "align": (
        "joint_calib.calibrate.cli:align",
        "Turn logs into a Parquet training set with calibrated ground truth.",
    ),
    "info": (
        "joint_calib.cli:info",
        "Summarise a log, a dataset or a model directory.",
    ),
    "train": (
        "joint_calib.train.cli:train",
        "Train an orientation estimator (mlp, lstm, dvbf, physics, …) on a dataset.",
    ),
    "evaluate": (
        "joint_calib.train.cli:evaluate",
        "Accuracy, robustness to sensor faults and speed of trained models.",
    ),
    "predict": (
        "joint_calib.train.cli:predict",
        "Predict orientations for a log or dataset; export ONNX/TorchScript.",
    ),
    "bound": (
        "joint_calib.train.bound_cli:bound",
        "Cramér–Rao bound of the orientation for a rig's layout and noise (a design tool).",
    ),
    "design": (
        "joint_calib.train.design_cli:design",
        "Search a magnet layout for the smallest bound that survives manufacturing tolerance.",
    ),
    "estimate": (
        "joint_calib.live.cli:estimate",
        "Run trained models on the joints' live readings and publish their orientations.",
    ),
    "viz": (
        "joint_calib.viz.cli:viz",
        "Review a log, a dataset or predictions in Rerun (-o FILE.rrd, --spawn, --serve).",
    ),
}


class _LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        target, _ = COMMANDS[name]
        module, attr = target.split(":")
        command = getattr(importlib.import_module(module), attr)
        _rich_pipe_safe()
        return command

    def resolve_command(
        self, ctx: click.Context, args: list[str]
    ) -> tuple[str | None, click.Command | None, list[str]]:
        name = args[0] if args else ""
        if name and name not in COMMANDS and not name.startswith("-"):
            close = difflib.get_close_matches(name, list(COMMANDS), n=2, cutoff=0.6)
            hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            ctx.fail(f"No such command {name!r}.{hint}")
        return super().resolve_command(ctx, args)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # One line per command without importing every stage.
        rows = [(name, help_) for name, (_, help_) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(
    cls=_LazyGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.version_option(__version__, "-V", "--version", prog_name="joint-calib")
def cli() -> None:
    """An absolute orientation sensor for a 3-DoF ball-and-socket joint.

    \b
    The pipeline, on the simulated rig (no hardware needed):
      joint-calib collect --duration 300 --seed 1 --speed max -o demo/session.mcap
      joint-calib info demo/session.mcap
      joint-calib align demo/session.mcap -o demo/dataset
      joint-calib train demo/dataset --model lstm --max-minutes 2 -o demo/lstm
    Run any command with --help for its options; its examples use the paths the README's
    main command writes under demo/, the sample logs in recordings/, and CAPITALS for yours.
    """


@click.command()
@click.argument("path", required=False, type=click.Path(path_type=str))
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of TOML.")
def rig(path: str | None, as_json: bool) -> None:
    """Validate a rig file and print it as loaded: every key, with its value or default.

    Without PATH, prints the built-in simulated left shoulder: a good starting point for your
    own rig. The TOML printed is itself a valid rig file, with what each key means as comments.
    Hardware tables ([magnetic.i2c], [magnetic.rosbridge], [robot.rosbridge], any registered
    backend's) are checked by their backends, as `collect` checks them. A bad file exits with
    code 2 and one line naming the key and what is expected.

    \b
    Examples:
      joint-calib rig > MY-RIG.toml          # start your own rig from the default
      joint-calib rig MY-RIG.toml            # check it; prints it with every default filled in
      joint-calib rig MY-RIG.toml --json     # the same as JSON (as stored in a log's metadata)
      joint-calib rig sim-roboy-legacy       # a shipped rig, by name (joint_calib/rigs/)
    """
    import json

    from .collect.backends import BACKENDS
    from .collect.backends.configs import check_rig
    from .rig import load_rig
    from .rig_toml import Table, rig_toml

    loaded, configs = check_rig(load_rig(path), source=path)
    if as_json:
        click.echo(json.dumps(loaded.to_dict(), indent=2))
        return
    tables: dict[str, Table] = {}
    for b in BACKENDS:  # every backend's table, documented by its own config class
        cls = b.config_class()
        if cls.table is not None:
            choice = f'{b.kind}.{getattr(loaded, b.kind).selector} = "{b.name}"'
            tables[cls.where()] = (cls, cls.shared, f"with {choice}: {cls.summary}")
    title = (
        f"{path}: valid; {loaded.joint.name}"
        if path is not None
        else f"The built-in rig: a simulated {loaded.joint.name} (joint-calib rig > MY-RIG.toml)"
    )
    if path is not None:
        click.echo(f"# {path}: valid", err=True)
    click.echo(rig_toml(loaded, title=title, tables=tables), nl=False)


def _info_command() -> click.Command:
    """calibrate's ``info`` (logs, datasets) with model directories sent to train's description;
    calibrate's options and help are kept as they are, and calibrate never imports train."""
    from pathlib import Path

    from joint_calib.calibrate.cli import info as summary

    summarise = summary.callback
    assert summarise is not None  # a click command always has its function

    def callback(**kwargs: object) -> object:
        path = Path(str(kwargs.get("path")))
        if path.is_dir():
            from joint_calib.train.model_dir import is_model_dir

            if is_model_dir(path):
                from joint_calib.train.cli import model_info

                model_info(path, bool(kwargs.get("as_json")))
                return None
        return summarise(**kwargs)

    import inspect

    text = inspect.cleandoc(summary.help or "").replace(
        "Summarise a log (LOG.mcap) or a dataset directory.",
        "Summarise a log (LOG.mcap), a dataset directory or a model directory.",
    )
    model_text = (
        "For a model directory (written by joint-calib train): the model kind and architecture, "
        "the rig it was trained for, the dataset fingerprint and rows it trained on, how "
        "training stopped, and its val/test figures, after checking every file against its "
        "sha256."
    )
    body, sep, examples = text.partition("\b\nExamples:")
    help_text = f"{body.rstrip()}\n\n{model_text}\n\n{sep}{examples}".rstrip()
    if sep:
        help_text += "\n  joint-calib info demo/lstm"
    return click.Command(
        "info", params=summary.params, callback=callback, help=help_text, short_help=None
    )


def __getattr__(name: str) -> object:
    # built when first asked for, so `joint-calib --help` imports no stage
    if name == "info":
        return _info_command()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def main(argv: list[str] | None = None) -> None:
    """Console entry point: user errors become one line on stderr and exit code 2.

    With ``argv`` (a call from Python: tests, scripts) it ends in :class:`SystemExit`; as the
    process's own entry point (``argv`` None) it ends the process (see :func:`_end`)."""
    fast = argv is None

    def _exit(code: int) -> NoReturn:
        from .files import release_all_output_locks

        release_all_output_locks()  # a command's outputs are its own until it ends (files.py)
        _end(code, fast=fast)

    try:
        cli.main(args=argv, prog_name="joint-calib", standalone_mode=False)
    except UserError as err:
        click.echo(f"{'interrupted' if err.exit_code == 130 else 'error'}: {err}", err=True)
        _exit(err.exit_code)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        _exit(130)
    except click.UsageError as err:
        # one line like every other user error, naming where the options are explained
        cmd = err.ctx.command_path if err.ctx is not None else "joint-calib"
        click.echo(f"error: {err.format_message()} (see {cmd} --help)", err=True)
        _exit(2)
    except click.ClickException as err:
        err.show()
        _exit(err.exit_code)
    except click.exceptions.Exit as err:
        _exit(err.exit_code)
    except BrokenPipeError:
        _quiet_broken_pipe()
    _exit(0)


def _end(code: int, *, fast: bool) -> NoReturn:
    """Exit with ``code``; ``fast``: end the process once the exit handlers have run and the
    output is out, without the interpreter's teardown of every loaded module. With rerun,
    pandas and scipy loaded that teardown takes about 0.15 s, a tenth of a short command (viz
    of a 10-minute log) and pure waste, as the process's memory goes back to the system at
    once. Where another Python thread is still alive, the normal exit, which waits for it."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_broken_pipe()
    if not fast or threading.active_count() > 1 or sys.flags.inspect:
        sys.exit(code)
    import atexit

    atexit._run_exitfuncs()  # rerun's flush, logging's, temporary folders' clean-up
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_broken_pipe()
    sys.stderr.flush()
    os._exit(code)


def _rich_pipe_safe() -> None:
    # rich ends the process with exit code 1 when the reader of stdout goes away; for us a closed
    # pipe is no error. Patched here, when a command runs, so `--help` never pays rich's import.
    from rich.console import Console

    Console.on_broken_pipe = lambda self: _quiet_broken_pipe()  # type: ignore[method-assign]


def _quiet_broken_pipe() -> None:
    """The reader went away (``joint-calib info LOG | head -1``): not an error.

    Python would flush stdout again at exit and fail on the closed pipe, so stdout is pointed at
    /dev/null first (the recipe of Python's own signal documentation).
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    sys.exit(0)


if __name__ == "__main__":
    main()
