"""The model directory: written whole, refused whole when anything in it is wrong, described by
``info``, and what it records about the rows and the rig it was trained on."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from joint_calib.calibrate.dataset import write_dataset
from joint_calib.errors import ModelError
from joint_calib.train import model_dir as md
from joint_calib.train.data import rows_from_dataset
from joint_calib.train.model_dir import load_model
from joint_calib.train.streaming import JointEstimator
from joint_calib.train.synthetic import make_synthetic_dataset
from joint_calib.train.training import TrainSettings, train_model
from tests.helpers import REPO, cli


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "syn", seconds=60, seed=4)


@pytest.fixture(scope="module")
def mlp_dir(ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("m") / "mlp"
    train_model(ds, out, TrainSettings(model="mlp", epochs=2, steps_per_epoch=10), progress=False)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _one_line_refusal(capsys, model_dir: Path, ds) -> str:
    """evaluate, predict and the streaming API all refuse ``model_dir`` with the same line."""
    with pytest.raises(ModelError) as err:
        JointEstimator.load(model_dir)
    r = cli(capsys, "evaluate", model_dir, ds.path, "--events", "0", "--no-speed")
    assert r.code == 2 and r.out == "", r.err
    line = r.error_line
    assert str(model_dir) in line and "Traceback" not in r.err
    p = cli(capsys, "predict", model_dir, ds.path, "-o", model_dir.parent / "p.parquet")
    assert p.code == 2 and p.error_line == line
    assert not (model_dir.parent / "p.parquet").exists()
    i = cli(capsys, "info", model_dir)
    assert i.code == 2 and i.error_line == line
    assert str(err.value) == line.removeprefix("error: ")
    return line


# ---- complete or absent -------------------------------------------------------------------------


def test_a_model_dir_without_metrics_is_refused_as_incomplete(mlp_dir, ds, tmp_path, capsys):
    # what the DVBF crash left behind: weights and config, no metrics.json
    d = _copy(mlp_dir, tmp_path / "m")
    (d / "metrics.json").unlink()
    line = _one_line_refusal(capsys, d, ds)
    assert "incomplete model directory: metrics.json is missing" in line


@pytest.mark.parametrize("key", ["weights_sha256", "files", "config_sha256"])
def test_removing_the_checksums_does_not_switch_checking_off(key, mlp_dir, ds, tmp_path, capsys):
    d = _copy(mlp_dir, tmp_path / "m")
    config = json.loads((d / "config.json").read_text())
    del config[key]
    (d / "config.json").write_text(json.dumps(config))
    assert f"missing key {key!r}" in _one_line_refusal(capsys, d, ds)


def test_replaced_weights_with_a_matching_weights_sha256_are_still_caught(
    mlp_dir, ds, tmp_path, capsys
):
    d = _copy(mlp_dir, tmp_path / "m")
    w = d / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-8:] = bytes(8)  # the last weights, zeroed: still a valid safetensors file
    w.write_bytes(bytes(data))
    config = json.loads((d / "config.json").read_text())
    config["weights_sha256"] = md.sha256_file(w)  # someone "fixed" the one checksum
    (d / "config.json").write_text(json.dumps(config))
    assert "weights_sha256 and files disagree" in _one_line_refusal(capsys, d, ds)


def test_a_metrics_file_edited_after_training_is_caught(mlp_dir, ds, tmp_path, capsys):
    d = _copy(mlp_dir, tmp_path / "m")
    m = json.loads((d / "metrics.json").read_text())
    m["test"]["geodesic_deg"]["rmse"] = 0.001
    (d / "metrics.json").write_text(json.dumps(m))
    assert "metrics.json does not match the sha256" in _one_line_refusal(capsys, d, ds)


def _train_cmd(ds, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "joint_calib", "train", str(ds.path), "--model", "mlp",
        "--epochs", "100000", "--patience", "100000", "-o", str(out), *extra,
    ]  # fmt: skip


def _kill_after_first_epoch(cmd: list[str]) -> None:
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=REPO)
    deadline = time.monotonic() + 120
    try:
        for line in proc.stderr:
            if "epoch 2/" in line or time.monotonic() > deadline:
                break
        assert proc.poll() is None, "training ended before it could be killed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)


def test_a_killed_train_leaves_no_model_and_a_killed_force_leaves_the_old_one(
    mlp_dir, ds, tmp_path, capsys
):
    out = tmp_path / "killed"
    _kill_after_first_epoch(_train_cmd(ds, out))
    assert not out.exists()
    with pytest.raises(ModelError, match="no such model directory"):
        load_model(out)
    old = _copy(mlp_dir, tmp_path / "old")
    before = {p.name: p.read_bytes() for p in old.iterdir()}
    _kill_after_first_epoch(_train_cmd(ds, old, "--force"))
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before
    load_model(old)
    # the next writer clears what the killed ones left behind
    for path in (out, old):
        r = cli(capsys, "train", ds.path, "--model", "mlp", "--epochs", "1", "--steps-per-epoch",
                "2", "--force", "-o", path)  # fmt: skip
        assert r.code == 0, r.err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], list(tmp_path.iterdir())


def test_force_replaces_only_a_model_directory(ds, tmp_path, capsys):
    precious = tmp_path / "notes"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    r = cli(capsys, "train", ds.path, "--model", "mlp", "--force", "-o", precious)
    assert r.code == 2 and "not a model directory" in r.error_line
    assert (precious / "thesis.tex").read_text() == "years of work"


def test_every_file_of_a_model_dir_has_the_same_permissions(mlp_dir):
    modes = {p.name: p.stat().st_mode & 0o777 for p in mlp_dir.iterdir()}
    assert set(modes.values()) == {modes["config.json"]}, modes
    assert modes["model.safetensors"] & 0o044 == 0o044  # readable by group and others


# ---- what was trained on ------------------------------------------------------------------------


def test_row_fingerprints_flag_test_rows_the_model_trained_on(mlp_dir, ds, tmp_path, capsys):
    frames = ds.frames.copy()
    train_rows = frames["split"] == "train"
    moved = train_rows & (frames["frame_index"] % 3 == 0)  # a third of train becomes test
    frames.loc[moved, "split"] = "test"
    resplit = write_dataset(tmp_path / "resplit", frames, dict(ds.info))
    r = cli(capsys, "evaluate", mlp_dir, resplit.path, "--json", "--events", "0", "--no-speed")
    assert r.code == 0, r.err
    res = json.loads(r.out)["models"][0]
    test = resplit.frames["split"] == "test"
    expected = (moved & test).sum() / test.sum()
    assert res["overlap_with_trained_rows"]["train"] == pytest.approx(expected, abs=1e-9)
    assert res["overlap_with_trained_rows"]["val"] == 0.0
    assert any("were the model's train rows" in n for n in res["notes"])
    table = cli(capsys, "evaluate", mlp_dir, resplit.path, "--events", "0", "--no-speed")
    assert f"{100 * expected:.1f} % of these test rows were the model's train rows" in table.out
    # the model's own dataset: no overlap, no note
    r = cli(capsys, "evaluate", mlp_dir, ds.path, "--json", "--events", "0", "--no-speed")
    res = json.loads(r.out)["models"][0]
    assert res["overlap_with_trained_rows"] == {"train": 0.0, "val": 0.0} and res["notes"] == []


def test_the_row_sketch_estimates_overlap_of_large_sets():
    rng = np.random.default_rng(0)
    trained = np.unique(rng.integers(0, 2**63, 200_000, dtype=np.uint64))
    sketch = trained[: md.SKETCH_ROWS]
    others = np.unique(rng.integers(0, 2**63, 50_000, dtype=np.uint64))
    pick = lambda a, n: a[rng.permutation(len(a))[:n]]  # noqa: E731 - unique() sorted them
    test = np.concatenate([pick(trained, 15_000), pick(others, 35_000)])
    assert md.overlap(test, sketch, len(trained)) == pytest.approx(0.3, abs=0.03)
    assert md.overlap(others, sketch, len(trained)) == 0.0


def test_row_ids_survive_a_rewrite_and_change_with_the_readings(ds, tmp_path):
    rows = rows_from_dataset(ds)
    again = rows_from_dataset(write_dataset(tmp_path / "copy", ds.frames.copy(), dict(ds.info)))
    np.testing.assert_array_equal(md.row_ids(rows), md.row_ids(again))
    ids = md.row_ids(rows)
    assert len(np.unique(ids)) == len(ids)
    rows.field_mT = rows.field_mT.copy()
    rows.field_mT[10, 0, 0] += 0.13  # one LSB on one axis
    assert md.row_ids(rows)[10] != ids[10] and (md.row_ids(rows)[11:] == ids[11:]).all()


# ---- info MODEL_DIR -----------------------------------------------------------------------------


def test_info_describes_a_model_dir(mlp_dir, ds, capsys):
    r = cli(capsys, "info", mlp_dir)
    assert r.code == 0, r.err
    assert "model mlp" in r.out and ds.fingerprint in r.out and "joint 'synthetic'" in r.out
    assert "test: geodesic RMSE" in r.out and "every file matches its sha256" in r.out
    j = cli(capsys, "info", mlp_dir, "--json")
    d = json.loads(j.out)
    metrics = json.loads((mlp_dir / "metrics.json").read_text())
    assert d["metrics"]["test"]["geodesic_rmse_deg"] == metrics["test"]["geodesic_deg"]["rmse"]
    assert isinstance(d["trained_rows"]["train"], int) and d["exports"] == ["onnx", "torchscript"]
    # a log and a dataset still go to calibrate's summary
    assert "rows" in cli(capsys, "info", ds.path).out


# ---- tampering: types, sizes, special files -----------------------------------------------------


def _edit(d: Path, **changes) -> None:
    c = json.loads((d / "config.json").read_text())
    for key, value in changes.items():
        node = c
        *path, last = key.split("__")
        for p in path:
            node = node[p]
        node[last] = value
    (d / "config.json").write_text(json.dumps(c))


@pytest.mark.parametrize(
    "change, words",
    [
        ({"architecture__window": 10**9}, "window 1000000000 is outside 1..1"),
        ({"architecture__hidden": 10**9}, "hidden 1000000000 is outside 1..4096"),
        ({"architecture__hidden": "256"}, "hidden is '256'; expected a int"),
        ({"sensor_count": 10**6}, "sensor_count 1000000 is outside 1..64"),
        ({"sensor_count": "4"}, "sensor_count is str"),
        ({"euler": 7}, "euler is int"),
        ({"euler": "xxz"}, "invalid Euler sequence"),
        ({"model": ["mlp"]}, "model is list"),
        ({"architecture": [1, 2]}, "architecture is list"),
        ({"normalisation__mag_std": [[0.0] * 3] * 4}, "normalisation.mag_std is not (4, 3)"),
        ({"format_version": "1"}, "written in model format '1', this joint-calib reads 2"),
        ({"architecture__layers": 2}, "config.json was edited after training"),
        ({"architecture__layers": 2, "resign": True}, "does not fit config.json"),
        ({"euler": "zyx"}, "config.json was edited after training"),
        ({"extra": 1}, "config.json was edited after training"),
    ],
)
def test_tampered_configs_are_one_line(change, words, mlp_dir, ds, tmp_path, capsys):
    d = _copy(mlp_dir, tmp_path / "m")
    change = dict(change)
    resign = change.pop("resign", False)
    _edit(d, **change)
    if resign:
        _resign(d)
    assert words in _one_line_refusal(capsys, d, ds)


def _nan_weights(d: Path) -> None:
    from safetensors.numpy import load_file, save_file

    state = load_file(str(d / "model.safetensors"))
    first = next(k for k, v in state.items() if v.dtype == np.float32 and v.ndim == 2)
    state[first][0, 0] = np.nan
    save_file(state, str(d / "model.safetensors"))
    _resign(d)


def _resign(d: Path, **changes) -> None:
    """Make every checksum match again (what a deliberate edit would do): the checks behind the
    checksums must still hold."""
    c = json.loads((d / "config.json").read_text())
    c.update(changes)
    for name in c["files"]:
        c["files"][name] = md.sha256_file(d / name)
    c["weights_sha256"] = c["files"]["model.safetensors"]
    c["config_sha256"] = md.config_digest(c)
    (d / "config.json").write_text(json.dumps(c))


@pytest.mark.parametrize(
    "tamper, words",
    [
        (lambda d: _nan_weights(d), "holds NaN or infinite values"),
        (lambda d: _symlink(d / "model.safetensors", "/dev/zero"), "link out of the model dir"),
        (lambda d: _fifo(d / "config.json"), "is not a regular file"),
        (lambda d: _dir_in_place(d / "metrics.json"), "is a directory"),
        (lambda d: (d / "config.json").write_text("[" * 1000 + "]" * 1000), "nested"),
    ],
)
def test_special_files_and_nan_weights_are_one_line(tamper, words, mlp_dir, ds, tmp_path, capsys):
    d = _copy(mlp_dir, tmp_path / "m")
    tamper(d)
    assert words in _one_line_refusal(capsys, d, ds)


def _symlink(path: Path, target: str) -> None:
    path.unlink()
    os.symlink(target, path)


def _fifo(path: Path) -> None:
    path.unlink()
    os.mkfifo(path)


def _dir_in_place(path: Path) -> None:
    path.unlink()
    path.mkdir()


def test_info_on_a_half_written_model_dir_says_so(mlp_dir, tmp_path, capsys):
    d = tmp_path / "half"
    d.mkdir()
    shutil.copy(mlp_dir / "model.safetensors", d)
    r = cli(capsys, "info", d)
    assert r.code == 2 and "incomplete model directory: config.json is missing" in r.error_line


# ---- config.json's typed model: round trip, migration, unknown keys --------------------------


def test_config_round_trips_through_its_typed_model(mlp_dir):
    raw = json.loads((mlp_dir / "config.json").read_text())
    config = md.read_config(mlp_dir)
    assert config.format_version == md.FORMAT_VERSION and config.migrated_from is None
    assert isinstance(config.training, TrainSettings) and config.training.model == "mlp"
    assert config.trained_row_count("train") == raw["trained_rows"]["train"]["rows"] > 0
    assert config.norm().mag_mean.shape == (config.sensor_count, 3)
    # what the model dumps is what the file holds, and reads back equal
    absent = set(md.ModelConfig.model_fields) - raw.keys()  # another family's records
    assert absent <= {"migrated_from", "clipped_steps", "geometry_fit", "prior", "search"}
    assert json.loads(config.model_dump_json(exclude=absent)) == raw
    assert md.parse_config(json.loads(config.model_dump_json())) == config
    assert md.config_digest(raw) == config.config_sha256


def test_a_format_2_config_is_migrated_and_loads(mlp_dir, ds, tmp_path, capsys):
    # what an older joint-calib wrote: format 2, no rig identity (only the dataset's joint)
    d = _copy(mlp_dir, tmp_path / "v2")
    c = json.loads((d / "config.json").read_text())
    c["format_version"] = "2"
    del c["rig"]
    _write_signed(d, c)
    model, config = load_model(d)
    assert config.format_version == "3" and config.migrated_from == "2"
    assert (config.rig.joint.name, config.rig.joint.id) == (config.joint.name, config.joint.id)
    assert config.rig.sensor_ids is None and config.rig.magnet_layout is None
    assert json.loads((d / "config.json").read_text())["format_version"] == "2"  # not rewritten
    r = cli(capsys, "evaluate", d, ds.path, "--events", "0", "--no-speed", "--json")
    assert r.code == 0, r.err


@pytest.mark.parametrize("where", ["top", "nested"])
def test_an_unknown_key_is_refused_in_one_line_naming_the_file_and_the_key(
    where, mlp_dir, ds, tmp_path, capsys
):
    d = _copy(mlp_dir, tmp_path / "m")
    c = json.loads((d / "config.json").read_text())
    if where == "top":
        c["learning_rate_schedule"] = "cosine"
        key = "learning_rate_schedule"
    else:
        c["training"]["momentum"] = 0.9
        key = "training.momentum"
    _write_signed(d, c)  # signed: a config from another writer, not an edit
    line = _one_line_refusal(capsys, d, ds)
    assert f"config.json: {key}: unknown key" in line


def _write_signed(d: Path, c: dict) -> None:
    c["config_sha256"] = md.config_digest(c)
    (d / "config.json").write_text(json.dumps(c))
