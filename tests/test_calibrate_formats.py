"""The typed formats calibrate owns: calibration.json and a dataset's meta/info.json.

A file reads back to the same model and the same JSON, an older version is migrated on the one
path, and a key the model does not know is refused in one line naming the file and the key."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.calibrate.calibration import (
    Calibration,
    CalibrationEntry,
    CalibrationError,
    ClockEntry,
    LogRef,
    Mounting,
    RobotResponse,
    build_calibration,
    default_mounting,
    read_calibration,
    read_mounting,
    write_calibration,
)
from joint_calib.calibrate.dataset import (
    FORMAT_VERSION,
    DatasetInfo,
    load_dataset,
    read_info,
    write_dataset,
)
from joint_calib.errors import DatasetError

from .test_dataset import make_frames

unit = st.floats(-1, 1, allow_nan=False)


@st.composite
def quats(draw: st.DrawFn) -> list[float]:
    q = np.array([draw(unit) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return (q / np.linalg.norm(q)).tolist()


@st.composite
def entries(draw: st.DrawFn) -> CalibrationEntry:
    estimated = draw(st.booleans())
    mounting = Mounting(mount_base_quat=draw(quats()), mount_moving_quat=draw(quats()))
    if estimated:
        mounting.mount_base_std_deg = [draw(st.floats(1e-3, 1.0))] * 3
        mounting.mount_moving_std_deg = [draw(st.floats(1e-3, 1.0))] * 3
    else:
        mounting.source = "from the given calibration"
    entry = CalibrationEntry(
        log=LogRef(
            path="a.mcap",
            sha256=draw(st.text("0123456789abcdef", min_size=64, max_size=64)),
            duration_s=draw(st.floats(0, 1e5)),
        ),
        ground_truth_source="trackers",
        clock=ClockEntry(
            offset_ns=draw(st.floats(-1e9, 1e9)),
            uncertainty_ns=draw(st.none() | st.floats(0, 1e7)),
            method="motion-energy cross-correlation",
        ),
        mounting=mounting,
    )
    if estimated:
        entry.robot_response = RobotResponse(delay_s=0.05, tau_s=0.02, delay_std_s=None)
    return entry


@settings(max_examples=30, deadline=None)
@given(st.lists(entries(), min_size=1, max_size=3))
def test_a_calibration_reads_back_as_written(tmp_path_factory, logs) -> None:
    """Round trip: the model read from the file equals the one written, and so does the JSON
    (keys left out stay out, a ``null`` stays a ``null``)."""
    cal = build_calibration(logs, euler="xyz", joint="shoulder")
    path = write_calibration(tmp_path_factory.mktemp("cal") / "c.json", cal)
    back = read_calibration(path)
    assert back == cal
    assert json.loads(path.read_text()) == back.to_json_dict()
    assert "truth_check" not in json.loads(path.read_text())["logs"][0]
    # the mounting to reuse is the combined one where any log estimated one, else the first's
    reuse = default_mounting(back)
    assert reuse is not None
    x, y, _ = read_mounting(path)
    np.testing.assert_allclose(x, reuse.mount_base_quat, atol=1e-9)
    np.testing.assert_allclose(y, reuse.mount_moving_quat, atol=1e-9)


def _v1_calibration() -> dict:
    return {
        "format": "joint-calib-calibration",
        "format_version": "1",
        "software_version": "0.1.0",
        "joint": {"name": "shoulder", "euler": "xyz"},
        "logs": [
            {
                "log": {"path": "a.mcap", "sha256": "ab" * 32, "duration_s": 60.0},
                "ground_truth_source": "trackers",
                "clock": {"offset_ns": 1.5e6, "uncertainty_ns": 2e4, "method": "xcorr"},
                "mounting": {
                    "mount_base_quat": [0, 0, 0, 1],
                    "mount_moving_quat": [0, 0, 1, 0],
                    "mount_base_std_deg": [0.01] * 3,
                    "mount_moving_std_deg": [0.01] * 3,
                    "residual_p95_deg": 0.4,
                    "tracking_error_rms_deg": [0.1, 0.2, 0.3],
                },
                "robot_response": {"delay_s": 0.05, "tau_s": 0.02, "delay_std_s": 0.001},
            }
        ],
    }


def test_a_version_1_calibration_is_migrated(tmp_path: Path) -> None:
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(_v1_calibration()))
    cal = read_calibration(path)
    assert cal.format_version == "3" and cal.migrated_from == "1"
    e = cal.logs[0]
    assert e.clock.offset_ns == 1.5e6 and e.checks is None
    assert e.mounting is not None and e.mounting.estimated
    # written again it is a current-version file that says where it came from
    again = read_calibration(write_calibration(tmp_path / "v3.json", cal))
    assert again == cal and json.loads((tmp_path / "v3.json").read_text())["format_version"] == "3"


def test_a_version_1_calibration_embedded_in_a_dataset_is_migrated() -> None:
    info = DatasetInfo.model_validate({"calibration": _v1_calibration()})
    assert info.calibration is not None and info.calibration.migrated_from == "1"


@pytest.mark.parametrize(
    ("where", "key", "field"),
    [
        ((), "colour", "colour"),
        (("logs", 0), "colour", "logs[0].colour"),
        (("logs", 0, "clock"), "offset_s", "logs[0].clock.offset_s"),
    ],
)
def test_an_unknown_calibration_key_is_refused_in_one_line(
    tmp_path: Path, where, key, field
) -> None:
    raw = _v1_calibration()
    raw["format_version"] = "2"
    node = raw
    for k in where:
        node = node[k]
    node[key] = 1
    path = tmp_path / "c.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    line = str(err.value)
    assert "\n" not in line and str(path) in line and field in line and "unknown key" in line


def test_a_wrong_calibration_value_names_the_field(tmp_path: Path) -> None:
    raw = _v1_calibration()
    raw["logs"][0]["clock"]["offset_ns"] = "soon"
    path = tmp_path / "c.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(CalibrationError, match=r"logs\[0\]\.clock\.offset_ns") as err:
        read_calibration(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_a_dataset_info_reads_back_as_written(tmp_path: Path) -> None:
    ds = write_dataset(tmp_path / "ds", make_frames(120, seed=2), {"source": "a test"})
    info = read_info(ds.path)
    assert isinstance(info, DatasetInfo) and info == ds.info
    assert info.source == "a test" and info.format_version == FORMAT_VERSION
    assert info.row_counts is not None and info.row_counts.total == 120
    raw = json.loads((ds.path / "meta" / "info.json").read_text())
    assert raw == info.to_json_dict()
    assert "calibration" not in raw  # never set, never written
    # the record itself is what a writer passes on: the copy is the same dataset
    copy = write_dataset(tmp_path / "copy", ds.frames, ds.info)
    assert copy.info.row_counts == ds.info.row_counts and copy.info.source == "a test"


def test_a_version_1_dataset_is_migrated(tmp_path: Path) -> None:
    ds = write_dataset(tmp_path / "ds", make_frames(80, seed=3), {})
    info_path = ds.path / "meta" / "info.json"
    raw = json.loads(info_path.read_text())
    raw["format_version"] = "1"
    del raw["files"]
    info_path.write_text(json.dumps(raw))
    back = load_dataset(ds.path)
    assert back.info.migrated_from == "1" and back.info.files is None
    pd.testing.assert_frame_equal(back.frames, ds.frames)


def test_an_unknown_dataset_key_is_refused_in_one_line(tmp_path: Path) -> None:
    ds = write_dataset(tmp_path / "ds", make_frames(50, seed=4), {})
    info_path = ds.path / "meta" / "info.json"
    raw = json.loads(info_path.read_text())
    raw["row_counts"]["spare"] = 3
    info_path.write_text(json.dumps(raw))
    with pytest.raises(DatasetError) as err:
        read_info(ds.path)
    line = str(err.value)
    assert "\n" not in line and str(ds.path) in line
    assert "meta/info.json: row_counts.spare: unknown key" in line
    # and a writer's own misspelt key is refused the same way, before anything is written
    with pytest.raises(DatasetError, match="sauce: unknown key"):
        write_dataset(tmp_path / "other", make_frames(50, seed=4), {"sauce": "a test"})
    assert not (tmp_path / "other").exists()


def test_a_newer_dataset_version_is_refused_naming_both(tmp_path: Path) -> None:
    ds = write_dataset(tmp_path / "ds", make_frames(50, seed=5), {})
    info_path = ds.path / "meta" / "info.json"
    raw = json.loads(info_path.read_text())
    raw["format_version"] = "9"
    info_path.write_text(json.dumps(raw))
    with pytest.raises(DatasetError, match="version 9.*reads versions 1, 2"):
        read_info(ds.path)


def test_calibration_models_refuse_unknown_keys_themselves() -> None:
    with pytest.raises(ValueError, match="extra"):
        Calibration.model_validate({"logs": [], "extra_key": 1})
