"""User-facing errors.

Every error a user can cause (a bad rig file, a log that is not MCAP, a missing channel) is raised
as a :class:`UserError`. The CLI turns it into one line on stderr and exit code 2; anything else is
a bug and keeps its traceback.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class UserError(Exception):
    """A problem with the user's input or environment: one line, exit code 2.

    The message should name the file, the field and the fix, e.g.
    ``rig.toml: limits.q0: min 1.2 > max 0.4; expected min <= max``.
    """

    exit_code = 2

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = str(path) if path is not None else None
        text = f"{self.path}: {message}" if self.path else message
        super().__init__(short(text))


MAX_MESSAGE = 600  # characters of one error line; an input quoted in it is cut to fit


def short(text: str, limit: int = MAX_MESSAGE) -> str:
    """``text`` as one line of at most about ``limit`` characters: an error quotes a short excerpt
    of the input, never megabytes of it (a huge rig value, Arrow's schema dump)."""
    text = " ".join(text.split()) if "\n" in text or "\r" in text else text
    if len(text) <= limit:
        return text
    tail = limit // 4
    return f"{text[: limit - tail]} … ({len(text) - limit} characters cut) … {text[-tail:]}"


class RigError(UserError):
    """The rig file is invalid."""


class LogError(UserError):
    """A log is unreadable, truncated beyond recovery, or lacks a needed channel."""


class DatasetError(UserError):
    """A dataset directory is missing, malformed or of an unknown version."""


class ModelError(UserError):
    """A model directory is corrupted or foreign."""


class Interrupted(UserError):
    """Ctrl-C ended a command: one line saying what it kept, exit code 130 (128 + SIGINT)."""

    exit_code = 130


class DeviceError(UserError):
    """Hardware (trackers, sensors, robot) is missing or unreachable."""


def validation_line(
    err: Any,
    *,
    unknown_key: Callable[[tuple[Any, ...]], str],
    skip: Iterable[str] = (),
) -> str:
    """One line for the first problem of a pydantic ``ValidationError``: ``key.path: message``.

    ``unknown_key(loc)`` says what to write for a misspelt key (e.g. the valid ones); ``skip``
    names union tags that pydantic puts into the path but the user never wrote.
    """
    first = err.errors()[0]
    loc = first["loc"]
    kind = first["type"]
    msg = first["msg"].removeprefix("Value error, ")
    if kind == "extra_forbidden":
        msg = unknown_key(loc)
    elif kind == "missing":
        msg = "required key is missing"
    elif "input" in first and kind != "value_error":
        msg = f"{msg} (got {short(repr(first['input']), 80)})"
    more = f" (+{err.error_count() - 1} more)" if err.error_count() > 1 else ""
    key = _location(loc, set(skip))
    if not key:  # a check across tables; its message names the keys itself
        return f"{msg}{more}"
    return f"{key}: {msg}{more}"


_TYPE_TAGS = {"int", "float", "str", "bool"}
_TAG_PREFIXES = ("function-", "literal[", "list[", "tuple[", "dict[")


def _location(loc: tuple[Any, ...], skip: set[str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            continue
        text = str(part)
        if text in skip or text in _TYPE_TAGS or text.startswith(_TAG_PREFIXES):
            continue
        out += f".{text}" if out else text
    return out


def require_extra(module: str, *, extra: str, purpose: str) -> Any:
    """Import an optional dependency, or one line naming the extra that brings it.

    ``require_extra("onnx", extra="export", purpose="--export onnx")``.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise UserError(
            f"{purpose} needs the optional package {top!r}, which is not installed; "
            f"install it with: pip install 'joint-calib[{extra}]'"
        ) from None
