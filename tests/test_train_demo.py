"""What a new user hits first with train, evaluate and predict, on the README's demo-sized dataset
(five simulated minutes of the default rig, aligned): each test is a regression for a reported
crash, a silent wrong result or an inconsistent output."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from joint_calib.calibrate.dataset import load_dataset, write_dataset
from joint_calib.rotations import sixd_to_matrix
from joint_calib.train.data import rows_from_dataset
from joint_calib.train.export import read_contract
from joint_calib.train.inference import predict_rows
from joint_calib.train.predictions import read_predictions
from joint_calib.train.progress import TrainProgress
from joint_calib.train.training import TrainSettings, score_split, train_model
from tests.helpers import cli


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> dict[str, Path]:
    """The README's demo: ``collect --duration 300 --seed 1 --speed max`` then ``align``."""
    from joint_calib.calibrate.align import align_logs
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    root = tmp_path_factory.mktemp("demo")
    log = root / "session.mcap"
    record(load_rig(), log, duration_s=300, seed=1, speed="max")
    align_logs([log], root / "dataset", workers=1)
    return {"log": log, "dataset": root / "dataset", "root": root}


@pytest.fixture(scope="module")
def demo_mlp(demo) -> Path:
    out = demo["root"] / "mlp"
    ds = load_dataset(demo["dataset"])
    train_model(ds, out, TrainSettings(model="mlp", epochs=2, steps_per_epoch=20), progress=False)
    return out


@pytest.mark.slow
def test_dvbf_trains_on_the_readme_demo_dataset(demo, capsys):
    # `joint-calib train demo/dataset --model dvbf` crashed after epoch 1: a 6D output with a
    # zero column reached matrix_to_euler ("Non-positive determinant") and left a MODEL_DIR
    # without metrics.json
    out = demo["root"] / "dvbf"
    r = cli(capsys, "train", demo["dataset"], "--model", "dvbf", "--epochs", "2", "-o", out)
    assert r.code == 0, r.err
    assert "Traceback" not in r.err and "test geodesic RMSE" in r.err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs_run"] == 2 and np.isfinite(metrics["test"]["geodesic_deg"]["rmse"])
    r = cli(capsys, "evaluate", out, demo["dataset"], "--events", "0", "--no-speed", "--json")
    assert r.code == 0, r.err


def test_degenerate_6d_outputs_never_stop_scoring_or_training(demo_mlp, demo, tmp_path):
    from joint_calib.train.model_dir import load_model

    model, _ = load_model(demo_mlp)
    with torch.no_grad():  # every output is the zero 6D vector: no direction at all
        model.head.weight.zero_()
        model.head.bias.zero_()
    rows = rows_from_dataset(load_dataset(demo["dataset"]))
    acc = score_split(model, rows, "val", "xyz")
    assert acc["frames"] > 0 and np.isfinite(acc["geodesic_deg"]["rmse"])
    rot = predict_rows(model, rows.take(np.arange(100))).rotation
    gram = np.einsum("nji,njk->nik", rot, rot)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_allclose(rot, np.broadcast_to(sixd_to_matrix(np.zeros(6)), rot.shape))


# ---- another rig, another convention, other sensors ---------------------------------------------


def _variant(demo, tmp_path: Path, name: str, edit) -> Path:
    ds = load_dataset(demo["dataset"])
    info = ds.info.to_json_dict()
    edit(info)
    return write_dataset(tmp_path / name, ds.frames.copy(), info).path


def test_another_joint_is_said_on_the_table(demo_mlp, demo, tmp_path, capsys):
    def other_joint(info):
        info["joint"].update(name="neck", id=2)
        info["rig"]["joint"].update(name="neck", id=2)

    other = _variant(demo, tmp_path, "neck", other_joint)
    r = cli(capsys, "evaluate", demo_mlp, other, "--events", "0", "--no-speed")
    assert r.code == 0, r.err
    assert (
        "trained on another rig: joint 'shoulder_left' id 0, this dataset is joint 'neck' id 2"
        in r.out
    )
    assert "not trained on this dataset" in r.out
    r = cli(capsys, "predict", demo_mlp, other, "-o", tmp_path / "p.parquet")
    assert r.code == 0 and "warning: " in r.err and "trained on another rig" in r.err
    assert read_predictions(tmp_path / "p.parquet")[1]["notes"]
    # its own dataset: nothing to say
    r = cli(capsys, "evaluate", demo_mlp, demo["dataset"], "--events", "0", "--no-speed")
    assert "note:" not in r.out


def test_another_magnet_layout_is_said_on_the_table(demo_mlp, demo, tmp_path, capsys):
    def moved(info):
        info["rig"]["sim"]["magnets"][0]["position_m"][0] += 0.002

    r = cli(capsys, "evaluate", demo_mlp, _variant(demo, tmp_path, "m", moved), "--no-speed",
            "--events", "0")  # fmt: skip
    assert r.code == 0 and "trained on another magnet layout" in r.out


def _euler_zyx(info: dict) -> None:
    info["joint"].update(euler="zyx")
    info["rig"]["joint"].update(euler="zyx")


@pytest.mark.parametrize(
    "edit, words",
    [
        (_euler_zyx, "uses Euler convention 'zyx' but the model was trained with 'xyz'"),
        (
            lambda info: info["rig"]["magnetic"].update(sensor_ids=[4, 5, 6, 7]),
            "has sensor ids [4, 5, 6, 7] but the model was trained on [0, 1, 2, 3]",
        ),
    ],
)  # fmt: skip
def test_another_convention_or_other_sensors_are_refused(
    edit, words, demo_mlp, demo, tmp_path, capsys
):
    other = _variant(demo, tmp_path, "x", edit)
    for cmd in (
        ["evaluate", demo_mlp, other, "--events", "0", "--no-speed"],
        ["predict", demo_mlp, other, "-o", tmp_path / "p.parquet"],
    ):
        r = cli(capsys, *cmd)
        assert r.code == 2 and words in r.error_line and r.out == ""
    assert not (tmp_path / "p.parquet").exists()


# ---- exports ------------------------------------------------------------------------------------


def test_onnx_export_without_the_extra_is_one_line(demo_mlp, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # as after `pip install joint-calib`
    r = cli(capsys, "predict", demo_mlp, "--export", "onnx", "--export-path", tmp_path / "m.onnx")
    assert r.code == 2
    assert "pip install 'joint-calib[export]'" in r.error_line and "onnx" in r.error_line
    assert not (tmp_path / "m.onnx").exists()


def test_the_onnx_file_carries_its_contract(demo_mlp, tmp_path, capsys):
    path = tmp_path / "m.onnx"
    r = cli(capsys, "predict", demo_mlp, "--export", "onnx", "--export-path", path)
    assert r.code == 0, r.err
    c = read_contract(path)
    assert c["model"] == "mlp" and c["window"] == 1 and c["sensor_count"] == 4
    assert set(c["inputs"]) == {"field_mT", "ok"} and "oldest first" in c["inputs"]["field_mT"]
    assert set(c["outputs"]) == {"sixd", "rotation"}
    # an existing export is not overwritten without --force, and is with it
    before = path.read_bytes()
    r = cli(capsys, "predict", demo_mlp, "--export", "onnx", "--export-path", path)
    assert r.code == 2 and "already exists; pass --force" in r.error_line
    assert path.read_bytes() == before
    r = cli(capsys, "predict", demo_mlp, "--export", "onnx", "--export-path", path, "--force")
    assert r.code == 0, r.err


# ---- predict's output -------------------------------------------------------------------------


def test_predict_refuses_to_overwrite_before_loading_anything(demo, tmp_path, capsys):
    out = tmp_path / "p.parquet"
    out.write_bytes(b"earlier results")
    # the model dir does not even exist: the output check comes first
    r = cli(capsys, "predict", tmp_path / "no-model", demo["log"], "-o", out)
    assert r.code == 2 and "-o: already exists; pass --force" in r.error_line
    assert out.read_bytes() == b"earlier results"


def test_predict_writes_csv_under_csv_and_refuses_other_suffixes(demo_mlp, demo, tmp_path, capsys):
    r = cli(capsys, "predict", demo_mlp, demo["dataset"], "-o", tmp_path / "p.csv")
    assert r.code == 0, r.err
    assert (tmp_path / "p.csv").read_text().startswith("# joint_calib.predictions: {")
    r = cli(capsys, "predict", demo_mlp, demo["dataset"], "-o", tmp_path / "p.parquet")
    assert r.code == 0, r.err
    csv_df, csv_meta = read_predictions(tmp_path / "p.csv")
    pq_df, pq_meta = read_predictions(tmp_path / "p.parquet")
    assert csv_meta == pq_meta
    for c in pq_df.columns:
        if c == "split":
            assert (csv_df[c] == pq_df[c]).all()
        else:
            np.testing.assert_allclose(csv_df[c].to_numpy(float), pq_df[c].to_numpy(float))
    r = cli(capsys, "predict", demo_mlp, demo["dataset"], "-o", tmp_path / "p.txt")
    assert r.code == 2 and "no .parquet or .csv suffix" in r.error_line
    assert not (tmp_path / "p.txt").exists()


def test_a_failing_predictions_write_keeps_the_old_file(
    demo_mlp, demo, tmp_path, capsys, monkeypatch
):
    import pyarrow.parquet as pq

    out = tmp_path / "p.parquet"
    assert cli(capsys, "predict", demo_mlp, demo["dataset"], "-o", out).code == 0
    before = out.read_bytes()

    def half_then_full_disk(table, where, **kw):
        Path(where).write_bytes(b"PAR1 half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pq, "write_table", half_then_full_disk)
    r = cli(capsys, "predict", demo_mlp, demo["dataset"], "-o", out, "--force")
    assert r.code == 2 and "no space left" in r.error_line
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.parquet"]


# ---- progress -----------------------------------------------------------------------------------


def test_progress_lines_fit_80_columns_and_evaluate_and_predict_show_progress(
    demo_mlp, demo, tmp_path, capsys
):
    r = cli(capsys, "train", demo["dataset"], "--model", "lstm", "--epochs", "2",
            "--steps-per-epoch", "3", "--max-minutes", "5", "-o", tmp_path / "l")  # fmt: skip
    assert r.code == 0, r.err
    epochs = [ln for ln in r.err.splitlines() if ln.startswith("train lstm epoch ")]
    assert len(epochs) == 2 and all(len(ln) <= 80 for ln in epochs), epochs
    assert "of 300 s" in epochs[0]  # the budget, which is what ends a --max-minutes run
    r = cli(
        capsys, "evaluate", demo_mlp, demo["dataset"], "--events", "2", "--speed-readings", "50"
    )
    steps = [ln for ln in r.err.splitlines() if ln.startswith("evaluate ")]
    assert [s.split(": ", 1)[1] for s in steps] == [
        "accuracy (1/5)",
        "robustness: spike (2/5)",
        "robustness: frozen (3/5)",
        "robustness: error value (4/5)",
        "streaming speed (5/5)",
    ]
    r = cli(capsys, "predict", demo_mlp, demo["log"], "-o", tmp_path / "p.parquet")
    assert sum(ln.startswith("predict ") for ln in r.err.splitlines()) == 3


def test_the_training_bar_counts_wall_clock_under_a_time_budget(monkeypatch):
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    with TrainProgress("train lstm", epochs=300, max_seconds=120.0) as bar:
        task = bar._progress.tasks[0]
        assert task.total == 120.0  # seconds, not the 300 epochs it never reaches
        bar._last_tick = -1e9
        bar.tick()
        assert 0 <= task.completed < 5
    with TrainProgress("train lstm", epochs=300) as bar:
        assert bar._progress.tasks[0].total == 300
