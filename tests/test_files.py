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
