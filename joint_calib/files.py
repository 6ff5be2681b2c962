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

import atexit
import errno
import fcntl
import json
import os
import shutil
import stat
import sys
import threading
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
    except ValueError as exc:  # an integer of thousands of digits (Python's int-string limit)
        raise error(f"not a {what}: {str(exc)[:120]}", path=path) from None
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
    except ValueError as exc:  # an integer of thousands of digits (Python's int-string limit)
        raise error(f"{what} is not valid JSON ({str(exc)[:120]})", path=path) from None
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


def check_output_target(
    path: str | Path, *, directory: bool | None = None, option: str = "-o"
) -> None:
    """Refuse what an output must never replace or write through, seen with ``lstat`` (nothing is
    opened, so a FIFO cannot hang us): a symbolic link (writing through it would overwrite the file
    it points to, a dangling one would create a file elsewhere), a device, FIFO or socket, and a
    folder where a file is written (``directory`` False) or a file where a folder is."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # a parent that is a file: said by the caller
        return
    except OSError as exc:
        raise UserError(f"{option}: cannot check the path ({exc.strerror})", path=path) from None
    if stat.S_ISLNK(st.st_mode):
        raise UserError(
            f"{option}: is a symbolic link; outputs are never written through a link (it would "
            "replace the file it points to): give the real path or remove the link",
            path=path,
        )
    if stat.S_ISDIR(st.st_mode):
        if directory is False:
            raise UserError(f"{option}: is a folder; give a file name", path=path)
    elif not stat.S_ISREG(st.st_mode):
        raise UserError(
            f"{option}: is a device, FIFO or socket, not a file; choose another path", path=path
        )
    elif directory:
        raise UserError(f"{option}: is a file, not a folder; choose another path", path=path)


def output_path(
    path: str | Path,
    *,
    force: bool,
    option: str = "-o",
    what: str = "output",
    directory: bool | None = None,
    lock: bool = True,
) -> Path:
    """Check an output path before any work, and take its lock.

    Refuses to overwrite without ``--force`` and what :func:`check_output_target` refuses. A missing
    parent folder is created (every command treats it the same way); a parent that is a file, or a
    folder we cannot write to, is one line naming the option. With ``lock`` the output's lock is
    taken now and held until the output is written (:func:`atomic_output`, a log writer's close) or
    the process ends, so a second writer is refused at once, before either has done any work.
    """
    path = Path(path)
    check_output_target(path, directory=directory, option=option)
    if os.path.lexists(path) and not force:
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
    if lock:
        acquire_output_lock(path, option=option)
    return path


@contextmanager
def atomic_output(
    path: str | Path, *, force: bool, directory: bool = False, option: str = "-o"
) -> Iterator[Path]:
    """Write an output whole or not at all.

    Yields a temporary sibling path (a file, or an empty folder when ``directory``) to write into.
    On a clean exit it is synced and renamed into place (an existing output is replaced only then,
    and only with ``force``); on any error it is removed and the old output stays. An exclusive lock
    (taken here, or already by :func:`output_path`) refuses a second writer of the same output.
    A folder replaces the old one in one atomic exchange, so a kill at any instant leaves the old
    or the new folder at ``path``.
    """
    path = output_path(path, force=force, option=option, directory=directory)
    with exclusive_lock(path, option=option):
        recover_output(path)
        # checked again under the lock: another writer may have finished in between
        check_output_target(path, directory=directory, option=option)
        if os.path.lexists(path) and not force:
            raise UserError(f"{option}: already exists; pass --force to overwrite it", path=path)
        tmp = temp_sibling(path)
        try:
            if directory:
                tmp.mkdir()
            yield tmp
            _sync(tmp)
            check_output_target(path, directory=directory, option=option)
            _replace(tmp, path)
            recover_output(path)  # a killed writer's temporaries: superseded now, not the only copy
        except UserError:
            _remove(tmp)
            raise
        except OSError as exc:
            _remove(tmp)
            raise output_error(exc, path, option) from None
        except BaseException as exc:
            _remove(tmp)
            if _is_disk_full(exc):  # a library's own error type around ENOSPC (safetensors)
                raise output_error(OSError(errno.ENOSPC, "no space"), path, option) from None
            raise


def write_text_atomic(path: str | Path, text: str, *, force: bool, option: str = "-o") -> Path:
    with atomic_output(path, force=force, option=option) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def temp_sibling(path: Path) -> Path:
    """The hidden name an output is written under before its rename (``.NAME.tmp-PID-…``)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _is_disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    text = str(exc)
    return "No space left on device" in text or "StorageFull" in text


def output_error(
    exc: BaseException,
    path: Path,
    option: str = "-o",
    *,
    kept: str | None = None,
    error: type[UserError] = UserError,
) -> UserError:
    """One line for a failed write; ``kept`` says what is left (default: the old output)."""
    left = kept or "nothing was written, any old output is untouched"
    if _is_disk_full(exc):
        return error(
            f"{option}: no space left on the device; {left}; free space and retry", path=path
        )
    errno_ = getattr(exc, "errno", None)
    strerror = getattr(exc, "strerror", None) or str(exc)[:200]
    if errno_ in (errno.EACCES, errno.EPERM, errno.EROFS):
        return error(
            f"{option}: not allowed to write here ({strerror}); choose another path", path=path
        )
    if errno_ == errno.EFBIG:
        return error(
            f"{option}: file too large for this file system ({strerror}); {left}", path=path
        )
    return error(f"{option}: cannot write ({strerror}); {left}", path=path)


# Locks this process holds, by the output's absolute path: (lock file descriptor, thread). A
# command takes the lock when it first checks its output and keeps it until the output is written,
# so the same thread may take it again (re-entrant); another thread or process is refused.
_HELD: dict[str, tuple[int, int]] = {}
_HELD_GUARD = threading.Lock()


def _lock_key(path: Path) -> str:
    return os.path.abspath(path)


def acquire_output_lock(path: str | Path, *, option: str = "-o") -> None:
    """Take ``path``'s exclusive lock (a ``.NAME.lock`` sibling, ``flock``), or one line saying
    another process (or thread) is writing it. A no-op where this thread already holds it."""
    path = Path(path)
    key = _lock_key(path)
    with _HELD_GUARD:
        held = _HELD.get(key)
        if held is not None:
            if held[1] == threading.get_ident():
                return
            raise _busy(path, option)
        fd = _flock(path, option)
        _HELD[key] = (fd, threading.get_ident())
        if len(_HELD) == 1:
            atexit.register(release_all_output_locks)


def release_output_lock(path: str | Path) -> None:
    """Give ``path``'s lock back (from any thread); a no-op where it is not held."""
    with _HELD_GUARD:
        held = _HELD.pop(_lock_key(Path(path)), None)
    if held is None:
        return
    try:
        os.unlink(Path(path).with_name(f".{Path(path).name}.lock"))
    except OSError:
        pass
    os.close(held[0])


def release_all_output_locks() -> None:
    """Every lock this process holds given back (a command's end; also at exit)."""
    for key in list(_HELD):
        release_output_lock(key)


def _busy(path: Path, option: str) -> UserError:
    return UserError(
        f"{option}: another joint-calib process is writing this output; "
        "wait for it or choose another path",
        path=path,
    )


def _flock(path: Path, option: str) -> int:
    lock_path = path.with_name(f".{path.name}.lock")
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise output_error(exc, path, option) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _busy(path, option) from None
        # the previous holder may have unlinked the lock file after we opened it: lock the live one
        try:
            same = os.fstat(fd).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


def exclusive_lock(path: str | Path, *, option: str = "-o") -> AbstractContextManager[None]:
    """The lock :func:`atomic_output` takes, for an output that must be written in place (a log
    written chunk by chunk stays readable after a crash): a second writer of the same output gets
    one line instead of a share of the file. Re-entrant for this thread; released on exit."""
    return _exclusive_lock(Path(path), option=option)


@contextmanager
def _exclusive_lock(path: Path, *, option: str) -> Iterator[None]:
    acquire_output_lock(path, option=option)
    try:
        yield
    finally:
        release_output_lock(path)


def _dead(pid_of: Path, prefix: str) -> bool:
    """Whether the writer whose PID is in ``pid_of``'s name after ``prefix`` is gone (a live
    PID, even a reused one, is left alone)."""
    try:
        pid = int(pid_of.name.removeprefix(prefix).split("-")[0])
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (ValueError, OSError):
        return False
    return False


def recover_output(path: str | Path) -> None:
    """Tidy what a killed writer of ``path`` left, never deleting the only copy (call under the
    lock). Where ``path`` is gone, a killed replacement's old copy (``.NAME.old-…``) is put back;
    a temporary (``.NAME.tmp-…``) is removed only while ``path`` exists, as it may otherwise be
    the only (new) copy."""
    path = Path(path)
    old_prefix, tmp_prefix = f".{path.name}.old-", f".{path.name}.tmp-"
    for old in sorted(path.parent.glob(f"{glob_escape(old_prefix)}*")):
        if not _dead(old, old_prefix):
            continue
        if not os.path.lexists(path):
            try:
                os.rename(old, path)
            except OSError:
                continue
        else:
            _remove(old)
    if not os.path.lexists(path):
        return
    for tmp in path.parent.glob(f"{glob_escape(tmp_prefix)}*"):
        if _dead(tmp, tmp_prefix):
            _remove(tmp)


def glob_escape(text: str) -> str:
    import glob

    return glob.escape(text)


def _sync(p: Path) -> None:
    files = [p] if p.is_file() else [f for f in p.rglob("*") if f.is_file()]
    for f in files:
        with open(f, "rb+") as fh:
            os.fsync(fh.fileno())


_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where the system or
    file system has no such call."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _replace(tmp: Path, path: Path) -> None:
    if tmp.is_dir() and os.path.lexists(path):
        # one atomic swap: at every instant either the old or the new folder is at path; the old
        # one, now at tmp, is deleted after (a kill then leaves a stale temp, path stays whole)
        if _exchange(tmp, path):
            fsync_dir(path.parent)
            shutil.rmtree(tmp, ignore_errors=True)
            return
        # no exchange here: two renames; a kill in between leaves .NAME.old-…, which the next
        # writer (recover_output) puts back
        old = path.with_name(f".{path.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        os.rename(path, old)
        try:
            os.rename(tmp, path)
        except OSError:
            os.rename(old, path)
            raise
        fsync_dir(path.parent)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)
    fsync_dir(path.parent)


def fsync_dir(d: Path) -> None:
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
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except OSError:
            pass
