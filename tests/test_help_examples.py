"""Every ``--help`` (and the README's command blocks) teaches with paths the reader has.

A path in an example is one of: a ``demo/…`` path that the README's main command creates (the
``-o`` outputs of its steps, parsed from the ``<!-- main-command -->`` block), a file the
repository ships (``recordings/clean.mcap``, ``joint_calib/rigs/…``), a shipped rig's name for
``--rig``, or a placeholder in capitals (``LOG.mcap``, ``DATASET``, ``MY-RIG.toml``).
"""

from __future__ import annotations

import importlib
import re
import shlex
import subprocess
from functools import cache
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from joint_calib.cli import COMMANDS
from joint_calib.cli import cli as group
from tests.helpers import REPO

README = REPO / "README.md"
SHIPPED_RIGS = REPO / "joint_calib" / "rigs"
SEPARATORS = {"&&", "||", "|", ";"}
OUTPUT_OPTIONS = {"-o", "--output", "--save", "--export-path"}
NOT_PATHS = {"--topic", "--rosbridge", "--host"}  # values with a '/' or '.' that are no paths


def _commands(line: str) -> list[list[str]]:
    """A shell line as simple commands (``&&``, ``|``, ``;`` split them; comments dropped)."""
    lex = shlex.shlex(line, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    commands: list[list[str]] = [[]]
    for token in lex:
        if token in SEPARATORS:
            commands.append([])
        else:
            commands[-1].append(token)
    return [c for c in commands if c]


def _lines(text: str) -> list[str]:
    """Lines with their ``\\`` continuations joined."""
    return text.replace("\\\n", " ").splitlines()


@cache
def _command(name: str) -> click.Command:
    module, attr = COMMANDS[name][0].split(":")
    return getattr(importlib.import_module(module), attr)


def _paths(argv: list[str]) -> list[tuple[str, str]]:
    """``(role, path)`` for every path in one ``joint-calib …`` command: its positional
    arguments (every command's are paths), the values of its path options and ``>`` targets;
    role is the option (``-o``, ``--rig``, …), ``arg`` or ``>``."""
    assert argv[0] == "joint-calib", argv
    if len(argv) < 2 or argv[1] not in COMMANDS:
        return []
    command = _command(argv[1])
    options = {o: p for p in command.params if isinstance(p, click.Option) for o in p.opts}
    found: list[tuple[str, str]] = []
    tokens = iter(argv[2:])
    for token in tokens:
        if token == ">":
            found.append((">", next(tokens)))
        elif token.startswith("-"):
            name, eq, value = token.partition("=")
            param = options.get(name)
            assert param is not None, f"{argv[1]} has no option {name}: {shlex.join(argv)}"
            if param.is_flag or param.count:
                continue
            value = value if eq else next(tokens)
            if isinstance(param.type, click.Path) and name not in NOT_PATHS:
                found.append((name, value))
        else:  # `joint-calib rig NAME` takes a shipped rig's name, as --rig does
            found.append(("--rig" if argv[1] == "rig" else "arg", token))
    return found


@cache
def _main_outputs() -> frozenset[str]:
    """What the README's main command creates: each step's outputs and ``mkdir``'s folders."""
    m = re.search(r"<!-- main-command -->\s*```(?:bash|sh)?\n(.*?)\n```", README.read_text(), re.S)
    assert m, "README.md has no <!-- main-command --> block"
    created: set[str] = set()
    for line in _lines(m.group(1)):
        for argv in _commands(line):
            if argv[0] == "mkdir":
                created.update(a for a in argv[1:] if not a.startswith("-"))
            elif argv[0] == "joint-calib":
                created.update(p for role, p in _paths(argv) if role in OUTPUT_OPTIONS | {">"})
    created = {p.rstrip("/") for p in created}
    assert created and all(p.startswith("demo/") or p == "demo" for p in created), created
    return frozenset(created)


@cache
def _tracked() -> frozenset[str] | None:
    """Files and folders git tracks (None outside a git checkout: then the file system)."""
    try:
        out = subprocess.run(
            ["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    files = set(out.splitlines())
    folders = {str(Path(f).parents[i]) for f in files for i in range(len(Path(f).parents) - 1)}
    return frozenset(files | folders)


def _is_placeholder(path: str) -> bool:
    stem = re.sub(r"\.[A-Za-z0-9]+$", "", path.rstrip("/"))
    letters = [c for c in stem if c.isalpha()]
    return bool(letters) and all(c.isupper() for c in letters)


def problem(role: str, path: str) -> str | None:
    """Why ``path`` is not a path the reader has (None when it is one)."""
    if _is_placeholder(path):
        return None
    clean = path.rstrip("/")
    if clean == "demo" or clean.startswith("demo/"):
        if clean in _main_outputs():
            return None
        made = ", ".join(sorted(_main_outputs()))
        return f"{path}: not created by the README's main command ({made})"
    if role == "--rig" and "/" not in path and not path.endswith(".toml"):
        if (SHIPPED_RIGS / f"{path}.toml").is_file():
            return None
        return f"--rig {path}: no shipped rig of that name"
    tracked = _tracked()
    if (clean in tracked) if tracked is not None else (REPO / clean).exists():
        return None
    return f"{path}: neither under demo/, nor shipped in the repository, nor a CAPITALS placeholder"


def _help_pages() -> dict[str, str]:
    runner = CliRunner()
    pages = {}
    for name in ["", *COMMANDS]:
        args = [name, "--help"] if name else ["--help"]
        res = runner.invoke(group, args, prog_name="joint-calib")
        assert res.exit_code == 0, (name, res.output)
        pages[name or "joint-calib"] = res.output
    return pages


def _help_examples(page: str) -> list[str]:
    """The example lines of a help page: ``joint-calib …`` indented as a verbatim block."""
    return [
        ln.strip()
        for ln in _lines(page)
        if re.match(r"\s{4,}joint-calib ", ln) or re.match(r"\s{4,}\S.*&& joint-calib ", ln)
    ]


def _problems(lines: list[str]) -> list[str]:
    problems = []
    for line in lines:
        for argv in _commands(line):
            if argv[0] != "joint-calib":
                continue
            for role, path in _paths(argv):
                why = problem(role, path)
                if why:
                    problems.append(f"{why}\n    in: {line}")
    return problems


def test_the_main_command_is_parsed() -> None:
    assert {"demo/session.mcap", "demo/dataset", "demo/lstm"} <= _main_outputs()


def test_the_checker_refuses_a_path_the_reader_lacks() -> None:
    assert _problems(["joint-calib info demo/lstm", "joint-calib info recordings/clean.mcap"]) == []
    assert _problems(["joint-calib train DATASET -o MODEL_DIR --model mlp"]) == []
    assert _problems(["joint-calib rig > MY-RIG.toml", "joint-calib rig sim-roboy-legacy"]) == []
    for bad in [
        "joint-calib info demo/mlp",  # under demo/, but the main command makes no demo/mlp
        "joint-calib align recordings/clean.mcap -o data/clean",
        "joint-calib rig > my-rig.toml",
        "joint-calib bound --rig no-such-rig",
        "joint-calib calibrate recordings/none.mcap",
    ]:
        assert len(_problems([bad])) == 1, bad


@pytest.fixture(scope="module")
def help_pages() -> dict[str, str]:
    return _help_pages()


def test_every_help_has_examples(help_pages: dict[str, str]) -> None:
    for name, page in help_pages.items():
        assert _help_examples(page), f"{name} --help has no example lines"


def test_help_examples_use_paths_the_reader_has(help_pages: dict[str, str]) -> None:
    problems = [
        f"{name} --help: {p}"
        for name, page in help_pages.items()
        for p in _problems(_help_examples(page))
    ]
    assert not problems, "\n".join(problems)


def test_readme_examples_use_paths_the_reader_has() -> None:
    fence = r"^[ \t]*```(?:bash|sh|console)\n(.*?)\n[ \t]*```"
    blocks = re.findall(fence, README.read_text(), re.S | re.M)
    lines = [ln.strip().removeprefix("$ ") for block in blocks for ln in _lines(block)]
    assert any(ln.startswith("joint-calib ") for ln in lines)
    problems = _problems(lines)
    assert not problems, "\n".join(problems)
