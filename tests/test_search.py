"""Training that does not give up on small data: patience in steps, budgets used whole, input
noise at the learned quantisation step, and ``--search`` within the budget."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from joint_calib.train import schedule
from joint_calib.train.model_dir import load_model
from joint_calib.train.synthetic import make_synthetic_dataset
from joint_calib.train.training import TrainSettings
from tests.helpers import cli


def test_patience_counts_steps_not_epochs():
    st = TrainSettings(patience=15, lr_patience=4)
    # 90 s of readings: ~10 steps per epoch -> 200 epochs of patience; 30 min: the given 15
    assert schedule.patience_epochs(st, 10) == (200, 67)
    assert schedule.patience_epochs(st, 400) == (15, 4)
    assert (
        schedule.steps_per_epoch(2000, SimpleNamespace(batch_size=256, steps_per_epoch=None)) == 8
    )


def test_a_budget_is_used_before_early_stopping():
    st = TrainSettings(max_minutes=1.0)
    t0 = time.monotonic()
    late = 60 * schedule.BUDGET_BEFORE_STOP
    assert 0.5 < schedule.BUDGET_BEFORE_STOP < 1  # the cosine's low-rate end is trained
    assert not schedule.may_stop(100, 1, 15, st, t0)  # patience gone, but the budget is young
    assert not schedule.may_stop(100, 1, 15, st, t0 - (late - 3))  # not yet
    assert schedule.may_stop(100, 1, 15, st, t0 - (late + 1))  # past BUDGET_BEFORE_STOP of it
    assert not schedule.may_stop(10, 1, 15, st, t0 - (late + 1))
    assert schedule.may_stop(100, 1, 15, TrainSettings(), t0)  # no budget: patience alone


def test_input_noise_is_uniform_within_half_a_step():
    torch.manual_seed(0)
    field = torch.zeros(20000, 2, 3)
    step = torch.tensor([[0.13, 0.13, 0.13], [1.56, 1.56, 0.0]])
    noisy = schedule.input_noise(field, step, 1.0)
    assert (noisy.abs() <= step / 2 + 1e-7).all()
    assert noisy[:, 1, 2].abs().max() == 0  # an axis without a step gets none
    std = noisy.std(dim=0)
    torch.testing.assert_close(std[0], step[0] / np.sqrt(12), rtol=0.03, atol=0)
    assert schedule.input_noise(field, step, 0.0) is field


def test_the_kl_weight_rises_within_a_fifth_of_the_budget_to_its_setting():
    st = TrainSettings(max_minutes=1.0, kl_anneal_steps=10**6, kl_weight=1.0)
    t0 = time.monotonic()
    assert schedule.kl_weight(0, st, t0) == pytest.approx(0.01, abs=1e-3)
    assert schedule.kl_weight(0, st, t0 - 12.5) == 1.0  # 12.5 s > 20 % of 60 s
    by_steps = TrainSettings(kl_anneal_steps=10**6, kl_weight=1.0)
    assert schedule.kl_weight(5 * 10**5, by_steps, t0) == 0.51
    # the default stops below the ELBO's 1, and holds there
    default = TrainSettings(max_minutes=1.0)
    assert default.kl_weight == schedule.DEFAULT_KL_WEIGHT < 1.0
    assert schedule.kl_weight(0, default, t0 - 12.5) == schedule.DEFAULT_KL_WEIGHT
    assert schedule.kl_weight(10**9, default, t0) == schedule.DEFAULT_KL_WEIGHT


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "syn", seconds=30, seed=3)


def test_search_tries_settings_within_the_budget_and_keeps_a_loadable_model(ds, tmp_path, capsys):
    out = tmp_path / "m"
    t = time.monotonic()
    r = cli(capsys, "train", ds.path, "--model", "mlp", "--search", "2", "--max-minutes", "0.9",
            "-o", out)  # fmt: skip
    assert r.code == 0, r.err
    assert time.monotonic() - t < 0.9 * 60 + 30  # the budget, plus scoring and writing
    assert "trial 1/2" in r.err and "trial 2/2" in r.err
    config = json.loads((out / "config.json").read_text())
    trials = config["search"]["trials"]
    assert len(trials) == 2 and all(np.isfinite(t["val_geodesic_rmse_deg"]) for t in trials)
    from joint_calib.train.window_models import MLP

    assert trials[0]["lr"] == MLP.default_lr  # trial 0 is the given settings (the defaults)
    assert trials[0]["batch_size"] == MLP.default_batch
    assert config["architecture"] == config["search"]["best"]["arch"]
    model, _ = load_model(out)  # the saved architecture is the searched one
    assert model.arch["hidden"] == config["search"]["best"]["arch"]["hidden"]


def test_a_budget_is_not_cut_short_by_the_epoch_cap(ds, tmp_path, capsys):
    out = tmp_path / "m"
    r = cli(capsys, "train", ds.path, "--model", "mlp", "--max-minutes", "0.4", "-o", out)
    assert r.code == 0, r.err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["epochs_run"] > 300  # past the default cap without a budget
    # the budget ends it, or patience (2000 steps without a better val error) once 60 % of it
    # has passed: on 30 s of readings a fast machine can get there
    assert metrics["stop_reason"] in ("time-limit", "early-stop")
    # the fit's share: the budget less the finish's (scoring, baselines, bound) and the reading
    fit_s = (1 - schedule.FINISH_SHARE) * 0.4 * 60 - 2
    assert metrics["train_seconds"] >= schedule.BUDGET_BEFORE_STOP * fit_s


@pytest.mark.parametrize(
    "args, words",
    [
        (["--search", "2"], "--search 2: give --max-minutes"),
        (["--search", "-1"], "--search -1: expected 0"),
        (["--weight-decay", "-1"], "--weight-decay -1.0: expected a number >= 0"),
        (["--input-noise", "nan"], "--input-noise nan: expected a number >= 0"),
        (["--average-epochs", "-1"], "--average-epochs -1.0: expected a number >= 0"),
        (["--kl-weight", "0"], "--kl-weight 0.0: expected a weight above 0 and at most 1"),
        (["--kl-weight", "1.5"], "--kl-weight 1.5: expected a weight above 0 and at most 1"),
    ],
)
def test_bad_training_settings_are_one_line(args, words, ds, tmp_path, capsys):
    r = cli(capsys, "train", ds.path, "--model", "mlp", *args, "-o", tmp_path / "m")
    assert r.code == 2 and words in r.error_line
    assert not (tmp_path / "m").exists()


def test_validation_is_throttled_under_a_budget_only():
    run = SimpleNamespace(val_done=time.monotonic(), val_seconds=5.0)  # a slow validation just now
    assert schedule.validate_now(run, TrainSettings())  # no budget: every epoch (deterministic)
    assert not schedule.validate_now(run, TrainSettings(max_minutes=1.0))
    run.val_done -= 5.0 * (1 / schedule.VAL_SHARE - 1)  # the training time it may take a share of
    assert schedule.validate_now(run, TrainSettings(max_minutes=1.0))
    # a fast validation still waits for its share of the budget between checkpoints
    quick = SimpleNamespace(val_done=time.monotonic() - 1.0, val_seconds=0.01)
    assert schedule.validate_now(quick, TrainSettings())
    assert not schedule.validate_now(quick, TrainSettings(max_minutes=1.0))  # 1 s < 1.5 s
    quick.val_done -= schedule.VAL_GAP_SHARE * 60
    assert schedule.validate_now(quick, TrainSettings(max_minutes=1.0))


def test_the_weights_average_defaults_per_model_and_0_turns_it_off():
    from joint_calib.train import registry

    mlp = registry.get("mlp")
    assert mlp.default_average_epochs > 0
    assert TrainSettings(model="mlp").resolved().average_epochs == mlp.default_average_epochs
    # a +physics model trains its base family's network: the base's default
    assert TrainSettings(model="mlp+physics").resolved().average_epochs == (
        mlp.default_average_epochs
    )
    assert TrainSettings(model="mlp", average_epochs=0).resolved().average_epochs == 0
    assert TrainSettings(model="mlp", average_epochs=1.5).resolved().average_epochs == 1.5
    for name in registry.names():
        assert TrainSettings(model=name).resolved().average_epochs >= 0


def test_the_weights_average_is_what_is_validated_and_kept(ds, tmp_path, monkeypatch):
    from joint_calib.train.torch_family import TorchFamily
    from joint_calib.train.training import train_model

    seen = {}  # epoch -> (averaged weights, raw weights) when validated
    real = TorchFamily._validate

    def spy(self, run, ctx, epoch):
        assert run.average is not None
        seen[epoch] = tuple(
            {k: v.detach().clone() for k, v in m.state_dict().items()}
            for m in (run.average, run.model)
        )
        return real(self, run, ctx, epoch)

    monkeypatch.setattr(TorchFamily, "_validate", spy)
    st = TrainSettings(model="mlp", epochs=4, steps_per_epoch=6, threads=1, average_epochs=2)
    r = train_model(ds, tmp_path / "m", st, progress=False)
    assert sorted(seen) == [1, 2, 3, 4]  # no budget: every epoch validated
    average, raw = seen[r.config.best_epoch]
    model, config = load_model(tmp_path / "m")
    assert config.training.average_epochs == 2
    kept = model.state_dict()
    for k, v in average.items():
        torch.testing.assert_close(kept[k], v, rtol=0, atol=0)
    assert any(not torch.equal(kept[k], raw[k]) for k in raw)
