"""Inputs read safely and outputs written whole (joint_calib.files), and provenance helpers."""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from joint_calib import files, provenance
from joint_calib.errors import UserError


def test_atomic_file_replaces_only_on_success(tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    out.write_text("old")
    with pytest.raises(RuntimeError), files.atomic_output(out, force=True) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed half way")
    assert out.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]  # no temp or lock left behind
    files.write_text_atomic(out, "new", force=True)
    assert out.read_text() == "new"


def test_atomic_directory_is_whole_or_absent(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    with files.atomic_output(out, force=False, directory=True) as tmp:
        (tmp / "a").write_text("1")
        assert not out.exists()  # nothing at the final path until complete
    assert (out / "a").read_text() == "1"
    with (
        pytest.raises(KeyboardInterrupt),
        files.atomic_output(out, force=True, directory=True) as tmp,
    ):
        (tmp / "b").write_text("2")
        raise KeyboardInterrupt
    assert sorted(p.name for p in out.iterdir()) == ["a"]  # the old one, untouched


def test_existing_output_needs_force_and_parent_file_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "x.json"
    out.write_text("{}")
    with pytest.raises(UserError, match="already exists; pass --force"):
        files.output_path(out, force=False)
    with pytest.raises(UserError, match="is a file, not a folder"):
        files.output_path(out / "y.json", force=False)
    deep = tmp_path / "new" / "deeper" / "z.json"
    assert files.output_path(deep, force=False) == deep and deep.parent.is_dir()


def test_a_second_writer_is_refused_while_the_first_writes(tmp_path: Path) -> None:
    out = tmp_path / "model"
    inside, release = threading.Event(), threading.Event()

    def first() -> None:
        with files.atomic_output(out, force=False, directory=True):
            inside.set()
            release.wait(10)

    t = threading.Thread(target=first)
    t.start()
    inside.wait(10)
    try:
        with pytest.raises(UserError, match="another joint-calib process is writing"):
            with files.atomic_output(out, force=True, directory=True):
                pass
    finally:
        release.set()
        t.join()
    assert out.is_dir()


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_fifo_and_directory_are_not_read(tmp_path: Path) -> None:
    fifo = tmp_path / "config.json"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="not a regular file"):
        files.read_text(fifo, what="model config")
    with pytest.raises(UserError, match="is a directory"):
        files.read_text(tmp_path, what="model config")
    big = tmp_path / "big.toml"
    big.write_bytes(b"a = 1\n" * 10)
    with pytest.raises(UserError, match="more than a rig file can be"):
        files.read_text(big, what="rig file", max_bytes=20)


def test_deep_toml_and_json_are_one_line_errors(tmp_path: Path) -> None:
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 500 + "]" * 500 + "\n")
    with pytest.raises(UserError, match="nested"):
        files.load_toml(deep, what="rig file")
    with pytest.raises(UserError, match="nested"):
        files.parse_json("[" * 100_000 + "]" * 100_000, path="m.json", what="metadata")
    with pytest.raises(UserError, match="not valid JSON"):
        files.parse_json('{"a": ', path="m.json", what="metadata")


@given(
    st.recursive(
        st.floats() | st.integers() | st.text(max_size=3), lambda c: st.lists(c, max_size=3)
    )
)
def test_dumps_json_is_strict_json_with_nan_as_null(value) -> None:
    import json

    text = files.dumps_json({"v": value})
    back = json.loads(text)  # strict: no NaN/Infinity tokens

    def same(a, b) -> bool:
        if isinstance(a, float) and not math.isfinite(a):
            return b is None
        if isinstance(a, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return a == b

    assert same(value, back["v"])


def test_sha256_tree_names_content(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a").write_text("1")
    first, parts = provenance.sha256_tree(tmp_path / "d")
    assert set(parts) == {"a"}
    (tmp_path / "d" / "a").write_text("2")
    assert provenance.sha256_tree(tmp_path / "d")[0] != first
    assert provenance.command_line(["align", "my log.mcap"]) == "joint-calib align 'my log.mcap'"


# ---- outputs that cannot be turned against the user ----------------------------------------------


def _victim(tmp_path: Path) -> Path:
    v = tmp_path / "elsewhere" / "victim.json"
    v.parent.mkdir()
    v.write_text("the user's own file")
    return v


@pytest.mark.parametrize("directory", [False, True], ids=["file", "folder"])
def test_links_at_the_output_are_refused_never_followed(tmp_path: Path, directory: bool) -> None:
    victim = _victim(tmp_path)
    for target in (victim, tmp_path / "elsewhere" / "missing.json"):
        out = tmp_path / "out.json"
        out.symlink_to(target)
        with pytest.raises(UserError, match="is a symbolic link") as err:
            with files.atomic_output(out, force=True, directory=directory) as tmp:
                (tmp / "x").write_text("new") if directory else tmp.write_text("new")
        assert "\n" not in str(err.value)
        assert out.is_symlink()
        out.unlink()
    assert victim.read_text() == "the user's own file"
    assert not (tmp_path / "elsewhere" / "missing.json").exists()


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_fifos_devices_and_wrong_kinds_are_refused_before_work(tmp_path: Path) -> None:
    import stat

    fifo = tmp_path / "out.json"
    os.mkfifo(fifo)  # opening it would hang: refused from lstat alone
    with pytest.raises(UserError, match="device, FIFO or socket"):
        files.output_path(fifo, force=True)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    with pytest.raises(UserError, match="device, FIFO or socket"):
        files.output_path("/dev/null", force=True)
    folder = tmp_path / "folder.json"
    folder.mkdir()
    with pytest.raises(UserError, match="is a folder"):
        files.output_path(folder, force=True, directory=False)
    plain = tmp_path / "x.txt"
    plain.write_text("")
    with pytest.raises(UserError, match="is a file, not a folder"):
        files.output_path(plain, force=True, directory=True)


def test_the_lock_is_taken_at_the_first_check_and_held_to_the_rename(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "cal.json"
    files.output_path(out, force=True)  # a command checks its output first, then works
    other = subprocess.run(
        [
            sys.executable,
            "-c",
            f"from joint_calib import files; files.output_path({str(out)!r}, force=True)",
        ],
        capture_output=True,
        text=True,
    )
    assert other.returncode != 0 and "another joint-calib process" in other.stderr
    files.write_text_atomic(out, "new", force=True)  # the same command writes it: allowed
    assert out.read_text() == "new"
    assert not (tmp_path / ".cal.json.lock").exists()  # given back with the rename


def test_a_full_disk_leaves_the_old_output_and_no_partial_file(tmp_path: Path) -> None:
    import errno

    out = tmp_path / "model"
    out.mkdir()
    (out / "config.json").write_text("old")
    with pytest.raises(UserError, match="no space left on the device") as err:
        with files.atomic_output(out, force=True, directory=True) as tmp:
            (tmp / "config.json").write_text("new, half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert "\n" not in str(err.value)
    assert (out / "config.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]

    class SafetensorError(Exception):  # a library's own error type around ENOSPC
        pass

    with pytest.raises(UserError, match="no space left"):
        with files.atomic_output(out, force=True, directory=True):
            raise SafetensorError("IoError(Os { code: 28, kind: StorageFull })")


def test_a_log_writer_on_a_full_disk_says_so_and_keeps_the_old_log(tmp_path: Path) -> None:
    import errno

    from joint_calib.collect.log_format import LogWriter, read_log
    from joint_calib.errors import LogError

    out = tmp_path / "s.mcap"
    with LogWriter(out):
        pass
    old = out.read_bytes()

    class Full:
        def __init__(self, f):  # type: ignore[no-untyped-def]
            self.f = f

        def write(self, data):  # type: ignore[no-untyped-def]
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, name):  # type: ignore[no-untyped-def]
            return getattr(self.f, name)

    w = LogWriter(out, overwrite=True)
    w._writer._stream._f = Full(w._file)  # the disk fills from here on
    with pytest.raises(LogError, match="no space left on the device") as err:
        w.write_event(1, "x" * 300_000)
        w.close()
    assert "\n" not in str(err.value)
    w.close()  # a second close after the failure is a no-op
    assert out.read_bytes() == old and read_log(out).recovery.complete
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap"]


_KILL_SCRIPT = """
import os, shutil, signal, sys
from pathlib import Path
from joint_calib import files
out, mode = Path(sys.argv[1]), sys.argv[2]
if mode == "renames":  # a system without RENAME_EXCHANGE: killed between the two renames
    files._exchange = lambda a, b: False
    real, calls = os.rename, []
    def rename(a, b):
        calls.append(a)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        real(a, b)
    os.rename = rename
else:  # killed after the exchange, before the old copy is deleted
    shutil.rmtree = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
with files.atomic_output(out, force=True, directory=True) as tmp:
    (tmp / "v").write_text("new")
"""


@pytest.mark.parametrize("mode", ["renames", "exchange"])
def test_a_kill_while_a_folder_is_replaced_never_loses_it(tmp_path: Path, mode: str) -> None:
    import subprocess
    import sys

    out = tmp_path / "ds"
    out.mkdir()
    (out / "v").write_text("old")
    proc = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, str(out), mode])
    assert proc.returncode == -9
    if mode == "exchange":
        assert (out / "v").read_text() == "new"  # one atomic swap: never nothing at the path
    else:
        assert not out.exists()  # the window the exchange closes
    # the next writer puts back (or tidies) what the killed one left, never the only copy
    with files.atomic_output(out, force=True, directory=True) as tmp:
        assert (out / "v").read_text() in ("old", "new")
        (tmp / "v").write_text("newer")
    assert (out / "v").read_text() == "newer"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_recovery_never_deletes_a_temp_that_is_the_only_copy(tmp_path: Path) -> None:
    out = tmp_path / "model"
    dead = tmp_path / ".model.tmp-999999999-abcdef12"  # a killed writer's, nothing at out
    dead.mkdir()
    (dead / "config.json").write_text("the only copy")
    files.recover_output(out)
    assert (dead / "config.json").read_text() == "the only copy"
    out.mkdir()
    files.recover_output(out)  # now that out exists, the stale temp goes
    assert not dead.exists()
