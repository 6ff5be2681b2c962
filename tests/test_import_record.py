"""The ``import`` metadata record: written from a typed model, read back as one, older records
migrated, unknown keys refused with one line."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from joint_calib.collect.importers import import_source
from joint_calib.collect.importers.record import (
    IMPORT_RECORD_VERSION,
    ImportRecord,
    TextDetails,
    read_import_record,
)
from joint_calib.collect.log_format import read_log
from joint_calib.errors import LogError
from tests.helpers import RECORDINGS


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("record") / "legacy.mcap"
    import_source(RECORDINGS / "legacy-rviz.log", out)
    return out


def test_the_reader_returns_the_record_the_importer_wrote(imported):
    log = read_log(imported)
    record = read_import_record(log)
    assert isinstance(record, ImportRecord) and record.version == IMPORT_RECORD_VERSION
    meta = log.metadata["import"]
    assert (record.source_name, record.sha256, record.header_style) == (
        meta["source_name"],
        meta["sha256"],
        meta["header_style"],
    )
    assert isinstance(record.details, TextDetails) and record.details.rows > 0
    assert record.mapping_toml == meta["mapping_toml"]
    assert json.loads(meta["mapping_json"]) == record.mapping
    # a log that was not imported has none
    assert read_import_record(read_log(RECORDINGS / "clean.mcap")) is None


def _with_json(log, raw: dict) -> SimpleNamespace:
    meta = dict(log.metadata["import"], json=json.dumps(raw))
    return SimpleNamespace(path=log.path, metadata={"import": meta})


def test_a_version_1_record_reads_through_the_migration(imported):
    log = read_log(imported)
    raw = json.loads(log.metadata["import"]["json"])
    raw.pop("version")  # as written before the record stated its version
    record = read_import_record(_with_json(log, raw))
    assert record is not None and record.version == IMPORT_RECORD_VERSION
    assert record == read_import_record(log)


def test_an_unknown_key_is_one_line_naming_the_log(imported):
    log = read_log(imported)
    raw = json.loads(log.metadata["import"]["json"]) | {"colour": "blue"}
    with pytest.raises(LogError) as err:
        read_import_record(_with_json(log, raw))
    assert "import metadata json" in str(err.value) and "\n" not in str(err.value)
    assert str(imported) in str(err.value)


def test_a_newer_record_is_refused_naming_both_versions(imported):
    log = read_log(imported)
    raw = json.loads(log.metadata["import"]["json"]) | {"version": IMPORT_RECORD_VERSION + 1}
    with pytest.raises(LogError) as err:
        read_import_record(_with_json(log, raw))
    message = str(err.value)
    assert (
        f"version {IMPORT_RECORD_VERSION + 1}" in message
        and f"reads ({IMPORT_RECORD_VERSION})" in message
    )
    assert "\n" not in message and str(imported) in message
