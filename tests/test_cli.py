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


# ---- what a new user hits first (issue: tracebacks and surprises) --------------------------------


def test_a_missing_required_output_is_a_usage_error(capsys, tmp_path) -> None:
    # click 8.3 took an explicit default=None for a value: -o reached the command as None
    for args in (
        ("train", tmp_path),
        ("align", RECORDINGS / "clean.mcap"),
        ("collect",),
        ("import", RECORDINGS / "legacy-rviz.log"),
    ):
        r = cli(capsys, *args)
        assert r.code == 2, (args, r.err)
        assert "Missing option '-o' / '--output'" in r.error_line, (args, r.err)
        assert "Traceback" not in r.err


def test_devices_json_is_json_even_when_it_fails(capsys, tmp_path) -> None:
    import json

    r = cli(capsys, "devices", "--json", "--rig", tmp_path / "nope.toml")
    assert r.code == 2
    assert "no such rig file" in json.loads(r.out)["error"]


def test_a_dataset_given_as_the_model_says_the_arguments_are_swapped(capsys, tmp_path) -> None:
    ds = tmp_path / "dataset"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "info.json").write_text("{}")
    r = cli(capsys, "evaluate", ds, tmp_path / "model")
    assert r.code == 2 and "arguments swapped" in r.error_line, r.err
    r = cli(capsys, "predict", ds, RECORDINGS / "clean.mcap", "-o", tmp_path / "p.csv")
    assert r.code == 2 and "arguments swapped" in r.error_line, r.err


def test_decimal_commas_are_named_not_blamed_on_the_header(capsys, tmp_path) -> None:
    for name, sep in (("semi.csv", ";"), ("ws.log", " ")):
        src = tmp_path / name
        header = sep.join(["time", "q.x", "q.y", "q.z", "q.w", "mx", "my", "mz"])
        row = sep.join(["1,0", "0,1", "0,2", "0,3", "0,9", "1,5", "2,5", "3,5"])
        src.write_text(f"{header}\n{row}\n{row}\n")
        r = cli(capsys, "import", src, "-o", tmp_path / "out.mcap")
        assert r.code == 2, r.err
        assert "decimal commas" in r.error_line and "'1,0'" in r.error_line, r.err
        assert "header names" not in r.error_line


def test_import_makes_a_missing_output_folder_like_every_command(capsys, tmp_path) -> None:
    out = tmp_path / "not" / "yet" / "there.mcap"
    r = cli(capsys, "import", RECORDINGS / "legacy-rviz.log", "-o", out)
    assert r.code == 0, r.err
    assert out.is_file()
