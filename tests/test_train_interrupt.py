"""Ctrl-C in ``train`` never passes for success: an existing model is kept unless --keep-partial,
a new one is written as the best epoch so far, marked interrupted (config.json, info), exit 130."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from joint_calib.train.torch_family import TorchFamily
from tests.helpers import RECORDINGS, cli


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from joint_calib.calibrate.align import align_logs

    out = tmp_path_factory.mktemp("interrupt") / "dataset"
    align_logs([RECORDINGS / "clean.mcap"], out)
    return out


def _ctrl_c_at_epoch(monkeypatch: pytest.MonkeyPatch, epoch: int) -> None:
    """The terminal's SIGINT arriving during epoch ``epoch`` (a KeyboardInterrupt in the loop)."""
    real = TorchFamily._epoch
    calls = {"n": 0}

    def epoch_then_interrupt(self, run, ctx, window):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] >= epoch:
            raise KeyboardInterrupt
        real(self, run, ctx, window)

    monkeypatch.setattr(TorchFamily, "_epoch", epoch_then_interrupt)


def _train(capsys, dataset: Path, out: Path, *extra: str):  # type: ignore[no-untyped-def]
    return cli(capsys, "train", dataset, "--model", "mlp", "--epochs", "50", "-o", out, *extra)


def test_ctrl_c_never_replaces_an_existing_model(capsys, monkeypatch, dataset, tmp_path) -> None:
    out = tmp_path / "model"
    assert cli(capsys, "train", dataset, "--model", "mlp", "--epochs", "1", "-o", out).code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _ctrl_c_at_epoch(monkeypatch, 3)
    r = _train(capsys, dataset, out, "--force")
    assert r.code == 130, r.err
    assert "is untouched" in r.err and "--keep-partial" in r.err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no temp, no lock left


def test_keep_partial_replaces_it_marked_interrupted(
    capsys, monkeypatch, dataset, tmp_path
) -> None:
    out = tmp_path / "model"
    assert cli(capsys, "train", dataset, "--model", "mlp", "--epochs", "1", "-o", out).code == 0
    _ctrl_c_at_epoch(monkeypatch, 3)
    r = _train(capsys, dataset, out, "--force", "--keep-partial")
    assert r.code == 130, r.err
    assert "best epoch so far" in r.err
    config = json.loads((out / "config.json").read_text())
    assert config["interrupted"] is True and config["stop_reason"] == "interrupted"


def test_a_new_model_is_written_marked_interrupted(capsys, monkeypatch, dataset, tmp_path) -> None:
    out = tmp_path / "new-model"
    _ctrl_c_at_epoch(monkeypatch, 3)
    r = _train(capsys, dataset, out)
    assert r.code == 130, r.err
    assert f"{out} holds the best epoch so far" in r.err
    assert json.loads((out / "config.json").read_text())["interrupted"] is True
    info = cli(capsys, "info", out, "--json")
    assert info.code == 0 and json.loads(info.out)["training"]["interrupted"] is True
    assert "INTERRUPTED" in cli(capsys, "info", out).out


def test_ctrl_c_before_any_epoch_writes_nothing(capsys, monkeypatch, dataset, tmp_path) -> None:
    out = tmp_path / "none"
    _ctrl_c_at_epoch(monkeypatch, 1)
    r = _train(capsys, dataset, out)
    assert r.code == 130, r.err
    assert "nothing was written" in r.err
    assert not out.exists()


def test_max_minutes_counts_from_the_command_start(monkeypatch, dataset, tmp_path) -> None:
    from joint_calib.train import training
    from joint_calib.train.settings import TrainSettings

    seen = {}

    class Stop(Exception):
        pass

    def fit(self, ctx):  # type: ignore[no-untyped-def]
        seen["deadline"], seen["t0"] = ctx.deadline, ctx.t0
        raise Stop

    monkeypatch.setattr(TorchFamily, "fit", fit)
    with pytest.raises(Stop):
        training.train_dataset(
            dataset, tmp_path / "m", TrainSettings(model="mlp", max_minutes=1), progress=False
        )
    # the budget began before the dataset was read: less than a minute is left when fit starts
    assert seen["deadline"] < seen["t0"] + 60


def test_train_loads_no_more_rows_than_its_memory_budget(monkeypatch, dataset, tmp_path) -> None:
    from joint_calib.train import training
    from joint_calib.train.settings import TrainSettings

    monkeypatch.setattr(training, "memory_budget_rows", lambda: 2000)
    result = training.train_dataset(
        dataset, tmp_path / "m", TrainSettings(model="mlp", epochs=1), progress=False
    )
    assert "trained on 2000 of the dataset's 3900 rows" in result.notes[0]
    assert result.config.trained_row_count("train") < 2000
