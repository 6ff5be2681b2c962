"""Inputs checked on load, each problem one line naming the file, the key and the count: a
calibration's clock offset, a model's normalisation and weights, a log that decodes to far more
than its size (a decompression bomb)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from joint_calib.calibrate.calibration import CalibrationError
from joint_calib.errors import LogError, ModelError


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e300, "0", True])
def test_a_calibration_offset_that_is_no_time_is_one_line(tmp_path: Path, value) -> None:
    from joint_calib.calibrate.calibration import FORMAT_NAME, FORMAT_VERSION, calibration_from_json

    raw = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "logs": [{"clock": {"offset_ns": value}}],
    }
    with pytest.raises(CalibrationError, match=r"logs\[0\]\.clock\.offset_ns: .* not a finite"):
        calibration_from_json(raw, path=tmp_path / "cal.json")


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from joint_calib.train.synthetic import make_synthetic_dataset
    from joint_calib.train.training import TrainSettings, train_model

    root = tmp_path_factory.mktemp("model")
    ds = make_synthetic_dataset(root / "ds", seconds=20, seed=5)
    out = root / "mlp"
    train_model(ds, out, TrainSettings(model="mlp", epochs=1, steps_per_epoch=3), progress=False)
    return out


def _resign(d: Path) -> None:
    from tests.fuzz.probe_model_dir import _resign as resign

    resign(d)


def test_implausible_normalisation_is_refused(model: Path, tmp_path: Path) -> None:
    from joint_calib.train.model_dir import load_model

    d = tmp_path / "m"
    shutil.copytree(model, d)
    c = json.loads((d / "config.json").read_text())
    c["normalisation"]["mag_std"][0][0] = 1e-300
    (d / "config.json").write_text(json.dumps(c))
    _resign(d)
    with pytest.raises(ModelError, match=r"normalisation\.mag_std: 1 of \d+ values outside"):
        load_model(d)


def test_weights_no_training_makes_are_refused(model: Path, tmp_path: Path) -> None:
    from safetensors.numpy import load_file, save_file

    from joint_calib.train.model_dir import load_model

    d = tmp_path / "m"
    shutil.copytree(model, d)
    state = load_file(str(d / "model.safetensors"))
    key = next(k for k, v in state.items() if v.dtype.kind == "f" and v.size > 4)
    state[key] = state[key].copy()
    state[key].flat[:4] = np.float32(3e38)
    save_file(state, str(d / "model.safetensors"))
    _resign(d)
    with pytest.raises(ModelError, match=rf"tensor {key}: 4 of \d+ values beyond"):
        load_model(d)


def test_a_log_that_decodes_to_far_more_than_its_size_is_refused(tmp_path: Path, monkeypatch):
    from joint_calib.collect.log_format import LogWriter, read_log
    from joint_calib.collect.log_format import reader as reader_mod

    out = tmp_path / "repeats.mcap"
    with LogWriter(out) as w:
        for i in range(200):
            w.write_event(i, "the same words again " * 400)  # zstd: hundreds of times smaller
    # a small floor, so that this small file shows what a large bomb does
    monkeypatch.setattr(reader_mod, "MIN_DECODED_BUDGET", 4096)
    with pytest.raises(LogError, match="decodes to more than .* repeated records") as err:
        read_log(out)
    assert "\n" not in str(err.value)
    monkeypatch.setenv(reader_mod.MAX_DECODED_ENV, "10000")  # the ceiling is not the limit here
    with pytest.raises(LogError, match="decodes to more than"):
        read_log(out)
    monkeypatch.setattr(reader_mod, "MAX_EXPANSION", 10_000)  # a real log of such records
    assert len(read_log(out).stream("/events")) == 200
    monkeypatch.setenv(reader_mod.MAX_DECODED_ENV, "0.001")  # the ceiling, overridable, wins
    with pytest.raises(LogError, match="decodes to more than"):
        read_log(out)
