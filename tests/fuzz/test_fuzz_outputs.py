"""The output probe's quick form: ``import`` (the cheapest command that writes a log) against every
kind of ``-o`` target, as a user's subprocess. The full table, every command × every kind:
``python -m tests.fuzz.probe_outputs``. The kill and full-disk cases of the shared writer layer
also run in-process in tests/test_files.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fuzz.probe_outputs import COMMANDS, build_fixtures, run_cell

QUICK = ("symlink", "dangling", "fifo", "device", "wrong_kind", "concurrent", "full_disk_new")


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return build_fixtures(tmp_path_factory.mktemp("outputs"), ["import"])


@pytest.mark.parametrize("kind", QUICK)
def test_import_never_writes_through_or_over_what_stands_at_o(fixtures, kind, tmp_path: Path):
    cell = run_cell(COMMANDS["import"], kind, fixtures, tmp_path)
    if cell.result == "skip":
        pytest.skip(cell.detail)
    assert cell.result in ("ok", "clean_error"), f"{cell.result}: {cell.detail}"
