"""The ``joint-calib`` command line.

Each stage owns its commands (``collect/cli.py``, ``calibrate/cli.py``, …); this group only lists
them and loads a stage when its command runs, so ``joint-calib --help`` stays fast and a stage's
heavy imports (torch, rerun) are paid only by the commands that need them.
"""

from __future__ import annotations

import importlib
import sys

import click

from . import __version__
from .errors import UserError

# name -> ("module:attribute", one-line help). Order is the order of the pipeline.
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("collect.cli:collect", "Drive the joint and record a session into one MCAP log."),
    "info": ("collect.cli:info", "Summarise a log or a dataset: channels, rates, gaps, faults."),
}


class _LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        target, _ = COMMANDS[name]
        module, attr = target.split(":")
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # One line per command without importing every stage.
        rows = [(name, help_) for name, (_, help_) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, "-V", "--version", prog_name="joint-calib")
def cli() -> None:
    """An absolute orientation sensor for a 3-DoF ball-and-socket joint.

    \b
    The pipeline, on the simulated rig (no hardware needed):
      joint-calib collect --duration 60 --speed max -o session.mcap
      joint-calib info session.mcap
    Run any command with --help for its options.
    """


def main(argv: list[str] | None = None) -> None:
    """Console entry point: user errors become one line on stderr and exit code 2."""
    try:
        cli.main(args=argv, prog_name="joint-calib", standalone_mode=False)
    except UserError as err:
        click.echo(f"error: {err}", err=True)
        sys.exit(err.exit_code)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as err:
        err.show()
        sys.exit(2 if isinstance(err, click.UsageError) else err.exit_code)
    except click.exceptions.Exit as err:
        sys.exit(err.exit_code)
    except BrokenPipeError:
        sys.exit(0)
    sys.exit(0)


if __name__ == "__main__":
    main()
