"""The model-family protocol: a new estimator is one module plus one registry line.

This module *is* that new module: a toy family (ridge regression from one reading's normalised
features to the 6D rotation, fitted in closed form with numpy, no torch) registered by one line
in :data:`joint_calib.train.registry.FAMILIES`, then trained, evaluated, predicted, streamed and
refused an export through the generic paths and the real command line.
"""

from __future__ import annotations

import json
from typing import Any, ClassVar

import numpy as np
import pytest

from joint_calib.rotations import matrix_to_6d, sixd_to_matrix
from joint_calib.train import registry
from joint_calib.train.data import Normalisation, Rows, rows_from_dataset, stream_ids
from joint_calib.train.family import Bound, FitContext, Fitted, ModelFamily, Prediction
from joint_calib.train.inference import predict_rows
from joint_calib.train.model_dir import load_model
from joint_calib.train.predictions import read_predictions
from joint_calib.train.streaming import JointEstimator
from joint_calib.train.synthetic import make_synthetic_dataset
from tests.helpers import RECORDINGS, cli


class ToyModel:
    kind = "toy"
    window = 1

    def __init__(self, weights: np.ndarray, norm: Normalisation):
        self.weights = weights  # (4 S + 1, 6)
        self.mean = np.asarray(norm.mag_mean, np.float32)
        self.inv_std = 1.0 / np.asarray(norm.mag_std, np.float32)

    def features(self, field_mT: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """``(…, S, 3)``, ``(…, S)`` → ``(…, 4 S + 1)``: normalised field (0 where unusable),
        the flags, a constant."""
        x = (np.where(ok[..., None], field_mT, self.mean) - self.mean) * self.inv_std
        lead = x.shape[:-2]
        one = np.ones(lead + (1,), np.float32)
        return np.concatenate([x.reshape(lead + (-1,)), ok.astype(np.float32), one], axis=-1)


class ToyEngine:
    def __init__(self, model: ToyModel):
        self.model = model

    def reset(self) -> None:
        pass

    def update(self, field_mT, usable, target):  # noqa: ANN001
        six = self.model.features(field_mT, usable) @ self.model.weights
        return sixd_to_matrix(six.astype(np.float64)), float("nan")


class ToyFamily(ModelFamily):
    name = "toy"
    summary = "ridge regression of the 6D rotation on one reading (a test's toy)"
    default_arch: ClassVar[dict[str, Any]] = {"ridge": 1e-3}
    arch_bounds: ClassVar[dict[str, Bound]] = {"ridge": Bound(float, 0.0, 1e6)}

    def build(self, sensor_count, norm, arch):  # noqa: ANN001
        return ToyModel(np.zeros((4 * sensor_count + 1, 6), np.float32), norm)

    def fit(self, ctx: FitContext) -> Fitted:
        model = self.build(ctx.sensor_count, ctx.norm, ctx.arch)
        r: Rows = ctx.rows
        use = (r.split == "train") & r.gt_valid
        x = model.features(r.field_mT[use], r.ok[use]).astype(np.float64)
        y = matrix_to_6d(r.rotation[use].astype(np.float64))
        gram = x.T @ x + ctx.arch["ridge"] * len(x) * np.eye(x.shape[1])
        model.weights = np.linalg.solve(gram, x.T @ y).astype(np.float32)
        rmse, median = ctx.score_val(model)
        row = {"epoch": 1, "val_rmse_deg": rmse, "best_val_rmse_deg": rmse, "train_loss": 0.0}
        ctx.progress.update(1, row)
        return Fitted(model, "converged", 1, rmse, [row], steps=1)

    def predict(self, model, rows, run_ids, rows_wanted=None, *, with_std=True):  # noqa: ANN001
        six = model.features(rows.field_mT, rows.ok) @ model.weights
        return Prediction(sixd_to_matrix(six.astype(np.float64)), np.full(len(rows), np.nan))

    def engine(self, model):  # noqa: ANN001
        return ToyEngine(model)

    def state(self, model):  # noqa: ANN001
        return {"weights": model.weights, "mag_mean": model.mean, "inv_std": model.inv_std}

    def from_state(self, sensor_count, norm, arch, state):  # noqa: ANN001
        model = self.build(sensor_count, norm, arch)
        if state["weights"].shape != model.weights.shape:
            raise ValueError(f"weights have shape {state['weights'].shape}")
        model.weights = state["weights"]
        return model


TOY = ToyFamily()


@pytest.fixture
def toy_registered(monkeypatch):
    # the one registry line a new family needs
    monkeypatch.setitem(registry.FAMILIES, "toy", f"{__name__}:TOY")


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "syn", seconds=40, seed=2)


def test_a_toy_family_trains_evaluates_predicts_and_streams_through_the_generic_paths(
    toy_registered, ds, tmp_path, capsys
):
    model_dir = tmp_path / "toy"
    r = cli(capsys, "train", ds.path, "--model", "toy", "-o", model_dir)
    assert r.code == 0, r.err
    assert "wrote" in r.err and "toy" in r.err
    config = json.loads((model_dir / "config.json").read_text())
    assert config["model"] == "toy" and config["architecture"] == {"ridge": 1e-3}
    metrics = json.loads((model_dir / "metrics.json").read_text())
    # the synthetic field is a smooth function of R: even a linear fit is far from chance (~60°)
    assert 0 < metrics["test"]["geodesic_deg"]["rmse"] < 20

    r = cli(capsys, "evaluate", model_dir, ds.path, "--json", "--events", "2")
    assert r.code == 0, r.err
    res = json.loads(r.out)["models"][0]
    assert res["model"] == "toy"
    assert res["accuracy"]["geodesic_deg"]["rmse"] == pytest.approx(
        metrics["test"]["geodesic_deg"]["rmse"], rel=1e-6
    )
    assert res["robustness"]["spike"]["events"] >= 1 and res["speed"]["sustained_hz"] > 0

    r = cli(capsys, "predict", model_dir, ds.path, "-o", tmp_path / "p.parquet")
    assert r.code == 0, r.err
    df, meta = read_predictions(tmp_path / "p.parquet")
    assert len(df) == len(ds.frames) and meta["model"] == "toy"

    r = cli(capsys, "predict", model_dir, RECORDINGS / "clean.mcap", "-o", tmp_path / "l.parquet")
    assert r.code == 0, r.err

    # streaming one reading at a time equals the batch path row for row
    model, config = load_model(model_dir)
    rows = rows_from_dataset(ds).take(np.arange(200))
    est = JointEstimator(model, config)
    got = np.array(
        [est.update(rows.field_mT[i], rows.ok[i], rows.target[i]).rotation for i in range(200)]
    )
    batch = predict_rows(model, rows, stream_ids(rows.episode, rows.frame))
    np.testing.assert_allclose(got, batch.rotation, atol=1e-6)

    r = cli(capsys, "predict", model_dir, "--export", "onnx", "--export-path", tmp_path / "t.onnx")
    assert r.code == 2 and "toy has no onnx export" in r.error_line
    assert not (tmp_path / "t.onnx").exists()


def test_the_choices_and_defaults_come_from_the_registry(toy_registered, ds, tmp_path, capsys):
    r = cli(capsys, "train", "--help")
    assert r.code == 0
    for name in ("mlp", "lstm", "dvbf"):
        assert name in r.out
    assert f"default: {registry.DEFAULT}" in r.out
    r = cli(capsys, "train", ds.path, "--model", "lstn", "-o", tmp_path / "m")
    assert r.code == 2 and "did you mean 'lstm'" in r.error_line
    r = cli(capsys, "train", ds.path, "--model", "toy", "--window", "3", "-o", tmp_path / "m")
    assert r.code == 2 and "--window applies to --model lstm" in r.error_line  # (and its kin)
    r = cli(capsys, "train", ds.path, "--model", "dvbf", "--dropout", "0.2", "-o", tmp_path / "m")
    assert r.code == 2 and "--dropout applies to --model mlp or lstm" in r.error_line
    assert not (tmp_path / "m").exists()


def test_an_unknown_kind_in_a_model_dir_is_refused(
    toy_registered, ds, tmp_path, capsys, monkeypatch
):
    model_dir = tmp_path / "toy"
    assert cli(capsys, "train", ds.path, "--model", "toy", "-o", model_dir).code == 0
    monkeypatch.delitem(registry.FAMILIES, "toy")  # e.g. a model from a newer joint-calib
    r = cli(capsys, "evaluate", model_dir, ds.path, "--no-speed", "--events", "0")
    assert r.code == 2 and "model 'toy' is unknown" in r.error_line
    with pytest.raises(Exception, match="model 'toy' is unknown"):
        JointEstimator.load(model_dir)
