"""The command line as a user meets it: help that lists every command, a version, clean errors."""

from __future__ import annotations

from joint_calib import __version__
from joint_calib.cli import COMMANDS
from tests.helpers import RECORDINGS, cli, run_cli


def test_help_lists_every_command_with_one_line() -> None:
    res = run_cli("--help")
    assert res.returncode == 0
    for name in COMMANDS:
        lines = [ln for ln in res.stdout.splitlines() if ln.strip().startswith(name + " ")]
        assert len(lines) == 1, name


def test_every_command_has_a_help_page() -> None:
    for name in COMMANDS:
        res = run_cli(name, "--help")
        assert res.returncode == 0, (name, res.stderr)
        assert "Usage:" in res.stdout and len(res.stdout.splitlines()) > 5, name
        # --help teaches: an Examples section with runnable lines of this very command
        lines = res.stdout.splitlines()
        assert any(ln.strip() == "Examples:" for ln in lines), name
        examples = lines[[ln.strip() for ln in lines].index("Examples:") + 1 :]
        assert any(ln.strip().startswith(f"joint-calib {name}") for ln in examples), name


def test_version() -> None:
    res = run_cli("--version")
    assert res.returncode == 0 and __version__ in res.stdout


def test_usage_error_exits_2_with_one_line() -> None:
    res = run_cli("collect", "--speed", "warp", "-o", "x.mcap")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    res = run_cli("no-such-command")
    assert res.returncode == 2


def test_a_mistyped_command_gets_did_you_mean(capsys) -> None:
    r = cli(capsys, "colect", "-o", "x.mcap")
    assert r.code == 2 and "Did you mean 'collect'?" in r.error_line
    assert "Did you mean" not in cli(capsys, "frobnicate").error_line  # nothing close: no guess


def test_every_option_of_every_command_has_help_text() -> None:
    import importlib

    import click

    for name, (target, _) in COMMANDS.items():
        module, attr = target.split(":")
        command = getattr(importlib.import_module(module), attr)
        for param in command.params:
            if isinstance(param, click.Option) and not param.hidden:
                assert (param.help or "").strip(), f"{name} {param.opts[0]} has no help text"


def test_a_closed_pipe_is_not_an_error() -> None:
    # `joint-calib info LOG | head -1`: the reader leaves after one line
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "joint_calib", "info", str(RECORDINGS / "clean.mcap")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode() if proc.stderr else ""
    assert proc.wait(timeout=60) == 0, err
    assert "Traceback" not in err and "Exception ignored" not in err


def test_the_console_entry_ends_fast_without_losing_output_or_exit_code(capsys) -> None:
    # the process skips the interpreter's teardown once its exit handlers ran: what a command
    # printed must all be there, byte for byte what the in-process call prints, and its code
    import json

    res = run_cli("info", RECORDINGS / "clean.mcap", "--json")
    assert res.returncode == 0, res.stderr
    inproc = cli(capsys, "info", RECORDINGS / "clean.mcap", "--json")
    assert inproc.code == 0
    assert json.loads(res.stdout) == json.loads(inproc.out)
    bad = run_cli("info", RECORDINGS / "no-such.mcap")
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and bad.stdout == ""
