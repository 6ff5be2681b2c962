"""Reading inputs safely and writing outputs whole.

Inputs: only regular files are read (a FIFO would hang, ``/dev/zero`` would never end), with a
size bound checked before anything is read, and TOML/JSON errors become one :class:`UserError`
line naming the file.

Outputs: :func:`output_path` checks an output path before any expensive work (exists without
``--force``, a parent that is a file, a read-only folder). :func:`atomic_output` then writes into a
hidden temporary sibling under an exclusive lock and renames it into place only when complete, so a
reader sees the old output, or the new one, never a mix; a kill, a full disk or an exception leaves
the old output untouched.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import stat
import tomllib
import uuid
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from datetime import date, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UserError

# Text inputs (rigs, mappings, model configs, metadata) are small; anything larger is not one.
MAX_TEXT_BYTES = 16 << 20
# Deeper than any file of ours: pydantic and json recurse per level, so bound it before they do.
MAX_NESTING = 32


# ---- inputs --------------------------------------------------------------------------------------


def check_regular_file(
    path: str | Path, *, what: str = "file", max_bytes: int | None = None, error: type = UserError
) -> Path:
    """``path`` as a Path if it is an existing regular file (symlinks followed) within
    ``max_bytes``."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"no such {what}", path=path) from None
    except OSError as exc:
        raise error(f"cannot read {what} ({exc.strerror})", path=path) from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"is a directory; expected a {what}", path=path)
    if not stat.S_ISREG(st.st_mode):
        raise error(
            f"is not a regular file (a device, FIFO or socket); expected a {what}", path=path
        )
    if max_bytes is not None and st.st_size > max_bytes:
        raise error(
            f"{st.st_size} bytes, more than a {what} can be ({max_bytes}); is it the right file?",
            path=path,
        )
    return path


def read_text(
    path: str | Path,
    *,
    what: str = "file",
    max_bytes: int = MAX_TEXT_BYTES,
    error: type = UserError,
) -> str:
    """A regular UTF-8 text file's content, or one line saying why not."""
    path = check_regular_file(path, what=what, max_bytes=max_bytes, error=error)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise error(f"not a text file; expected a {what}", path=path) from None
    except OSError as exc:
        raise error(f"cannot read {what} ({exc.strerror})", path=path) from None


def parse_toml(text: str, *, path: str | Path | None, what: str, error: type = UserError) -> dict:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"not valid TOML: {exc}", path=path) from None
    except RecursionError:
        raise error(f"nested too deeply to be a {what}", path=path) from None
    _check_nesting(data, path=path, what=what, error=error)
    return data


def load_toml(path: str | Path, *, what: str = "TOML file", error: type = UserError) -> dict:
    """A TOML file as a dict; every problem (missing, not text, bad TOML, too deep) one line."""
    return parse_toml(read_text(path, what=what, error=error), path=path, what=what, error=error)


def parse_json(
    text: str | bytes, *, path: str | Path | None, what: str, error: type = UserError
) -> Any:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{what} is not valid JSON ({exc}); the file is damaged", path=path) from None
    except RecursionError:
        raise error(f"{what} is nested too deeply", path=path) from None
    _check_nesting(data, path=path, what=what, error=error)
    return data


def load_json(path: str | Path, *, what: str = "JSON file", error: type = UserError) -> Any:
    return parse_json(read_text(path, what=what, error=error), path=path, what=what, error=error)


def _check_nesting(data: Any, *, path: str | Path | None, what: str, error: type) -> None:
    stack = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_NESTING:
            raise error(f"nested more than {MAX_NESTING} levels deep; not a {what}", path=path)
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for what our outputs hold: numpy values, paths, datetimes."""
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, datetime | date):
        return obj.isoformat()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps_json(obj: Any, *, indent: int | None = 2) -> str:
    """JSON text with a final newline; NaN/inf become null (JSON has no such numbers)."""
    return json.dumps(_finite(obj), indent=indent, default=json_default, allow_nan=False) + "\n"


def _finite(obj: Any) -> Any:
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray) and obj.dtype.kind == "f":
        return [_finite(v) for v in obj.tolist()]
    return obj


# ---- outputs -------------------------------------------------------------------------------------


def output_path(path: str | Path, *, force: bool, option: str = "-o", what: str = "output") -> Path:
    """Check an output path before any work: refuse to overwrite without ``--force``.

    A missing parent folder is created (every command treats it the same way); a parent that is a
    file, or a folder we cannot write to, is one line naming the option.
    """
    path = Path(path)
    if path.exists() and not force:
        raise UserError(f"{option}: already exists; pass --force to overwrite it", path=path)
    parent = path.parent if str(path.parent) else Path(".")
    for p in [parent, *parent.parents]:
        if p.exists():
            if not p.is_dir():
                raise UserError(
                    f"{option}: {p} is a file, not a folder; choose another path", path=path
                )
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(
            f"{option}: cannot create the folder {parent} ({exc.strerror})", path=path
        ) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(
            f"{option}: the folder {parent} is not writable; choose another path", path=path
        )
    return path


@contextmanager
def atomic_output(
    path: str | Path, *, force: bool, directory: bool = False, option: str = "-o"
) -> Iterator[Path]:
    """Write an output whole or not at all.

    Yields a temporary sibling path (a file, or an empty folder when ``directory``) to write into.
    On a clean exit it is synced and renamed into place (an existing output is replaced only then,
    and only with ``force``); on any error it is removed and the old output stays. An exclusive lock
    refuses a second writer of the same output with one line instead of letting one silently win.
    """
    path = output_path(path, force=force, option=option)
    with _exclusive_lock(path, option=option):
        # checked again under the lock: another writer may have finished in between
        if path.exists() and not force:
            raise UserError(f"{option}: already exists; pass --force to overwrite it", path=path)
        if path.exists() and path.is_dir() != directory:
            kind = "a folder" if path.is_dir() else "a file"
            raise UserError(f"{option}: is {kind}; choose another path", path=path)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            if directory:
                tmp.mkdir()
            yield tmp
            _sync(tmp)
            _replace(tmp, path)
        except OSError as exc:
            _remove(tmp)
            raise _output_error(exc, path, option) from None
        except BaseException:
            _remove(tmp)
            raise


def write_text_atomic(path: str | Path, text: str, *, force: bool, option: str = "-o") -> Path:
    with atomic_output(path, force=force, option=option) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def _output_error(exc: OSError, path: Path, option: str) -> UserError:
    if exc.errno == errno.ENOSPC:
        return UserError(
            f"{option}: no space left on the device; nothing was written, free space and retry",
            path=path,
        )
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return UserError(
            f"{option}: not allowed to write here ({exc.strerror}); choose another path", path=path
        )
    return UserError(f"{option}: cannot write ({exc.strerror})", path=path)


def exclusive_lock(path: str | Path, *, option: str = "-o") -> AbstractContextManager[None]:
    """The lock :func:`atomic_output` takes, for an output that must be written in place (a log
    written chunk by chunk stays readable after a crash): a second writer of the same output gets
    one line instead of a share of the file."""
    return _exclusive_lock(Path(path), option=option)


@contextmanager
def _exclusive_lock(path: Path, *, option: str) -> Iterator[None]:
    lock_path = path.with_name(f".{path.name}.lock")
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise _output_error(exc, path, option) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UserError(
                f"{option}: another joint-calib process is writing this output; "
                "wait for it or choose another path",
                path=path,
            ) from None
        # the previous holder may have unlinked the lock file after we opened it: lock the live one
        try:
            same = os.fstat(fd).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        try:
            os.unlink(lock_path)
        except OSError:
            pass
        os.close(fd)


def _sync(p: Path) -> None:
    files = [p] if p.is_file() else [f for f in p.rglob("*") if f.is_file()]
    for f in files:
        with open(f, "rb+") as fh:
            os.fsync(fh.fileno())


def _replace(tmp: Path, path: Path) -> None:
    if tmp.is_dir() and path.exists():
        # two renames: a reader sees the old folder, briefly none, then the new one; never a mix
        old = path.with_name(f".{path.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        os.rename(path, old)
        try:
            os.rename(tmp, path)
        except OSError:
            os.rename(old, path)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except OSError:
            pass
