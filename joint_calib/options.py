"""Command-line options that several commands share, declared once so that they read the same
everywhere (``-o/--output`` for what a command writes, ``--rig`` for a rig file, ``--seed``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

Decorator = Callable[[Callable[..., Any]], Callable[..., Any]]


def output_option(
    help: str,
    *,
    required: bool = False,
    default: Path | None = None,
    dest: str = "out",
    aliases: tuple[str, ...] = (),
) -> Decorator:
    """``-o/--output PATH``: what the command writes (``dest`` names the parameter)."""
    # no ``default=None`` passed: since click 8.3 an explicit None is a value, which satisfies
    # ``required`` and let a missing -o reach the command as None (a traceback, not a usage error)
    extra: dict[str, Any] = {} if default is None else {"default": default, "show_default": True}
    return click.option(
        "-o",
        "--output",
        *aliases,
        dest,
        type=click.Path(path_type=Path),
        required=required,
        help=help,
        **extra,
    )


def rig_option(help: str, *, dest: str = "rig_path") -> Decorator:
    """``--rig FILE``: a rig file (TOML) or a shipped rig's name."""
    return click.option("--rig", dest, type=click.Path(path_type=Path), default=None, help=help)


def seed_option(help: str) -> Decorator:
    """``--seed N`` (default 0): what it seeds is the command's to say."""
    return click.option("--seed", type=int, default=0, show_default=True, help=help)
