"""Where an output came from: who ran what, where, on which inputs.

Every stage stamps its outputs (logs, calibrations, datasets, model directories) with the same
fields, so that one reader can always tell what produced a file.
"""

from __future__ import annotations

import getpass
import hashlib
import platform
import shlex
import sys
from pathlib import Path

from . import __version__

_BLOCK = 1 << 20


def user() -> str:
    """The login name, or "" where there is none (containers without a passwd entry)."""
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001 - getpass raises OSError or KeyError depending on the platform
        return ""


def host() -> str:
    return platform.node()


def command_line(argv: list[str] | None = None) -> str:
    """The command as the user typed it, shell-quoted: ``joint-calib align 'my log.mcap' -o d``."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join(["joint-calib", *(shlex.quote(a) for a in args)])


def software() -> dict[str, str]:
    return {"software_version": __version__, "python": platform.python_version()}


def sha256_file(path: str | Path) -> str:
    """sha256 of one file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_BLOCK), b""):
            h.update(block)
    return h.hexdigest()


def sha256_tree(path: str | Path) -> tuple[str, dict[str, str]]:
    """sha256 of a file, or of a directory over its files' relative names and hashes (sorted).

    Returns the digest and, for a directory, each file's own digest (``{}`` for a file).
    """
    path = Path(path)
    if path.is_file():
        return sha256_file(path), {}
    files = {
        p.relative_to(path).as_posix(): sha256_file(p)
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }
    total = hashlib.sha256("".join(f"{n}\0{d}\n" for n, d in files.items()).encode())
    return total.hexdigest(), files
