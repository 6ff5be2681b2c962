"""Ctrl-C in ``train`` never passes for success: an existing model is kept unless --keep-partial,
a new one is written as the best epoch so far, marked interrupted (config.json, info), exit 130."""

from __future__ import annotations

import json
import math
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


def test_the_memory_budget_bounds_the_rows_loaded_and_says_how_to_change_it(
    capsys, monkeypatch, dataset, tmp_path
) -> None:
    from joint_calib.train import training

    monkeypatch.setattr(training, "MIN_ROWS", 100)
    # 2 MB above the fixed share: about 2 MB / BYTES_PER_ROW rows, far fewer than the 3900
    monkeypatch.setenv(training.MEMORY_ENV, str(training.BASE_MB + 2))
    rows = training.memory_budget().rows
    assert 100 < rows < 3900
    r = cli(capsys, "train", dataset, "--model", "mlp", "--epochs", "1", "-o", tmp_path / "m")
    assert r.code == 0, r.err
    note = next(line for line in r.err.splitlines() if line.startswith("note: trained on"))
    loaded = int(note.split("trained on ")[1].split()[0])
    assert 0 < loaded <= rows
    assert f"${training.MEMORY_ENV}" in note and f"about {rows} rows" in note
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["trained_rows"]["train"]["rows"] < loaded


def test_a_bad_memory_budget_is_one_line(capsys, monkeypatch, dataset, tmp_path) -> None:
    from joint_calib.train import training

    for value in ("lots", "-5", "nan"):
        monkeypatch.setenv(training.MEMORY_ENV, value)
        r = cli(capsys, "train", dataset, "--model", "mlp", "--epochs", "1", "-o", tmp_path / "m")
        assert r.code == 2 and training.MEMORY_ENV in r.err
        assert len(r.err.strip().splitlines()) == 1 and "Traceback" not in r.err
    assert not (tmp_path / "m").exists()


def test_the_default_memory_ceiling_is_a_laptops_share(monkeypatch) -> None:
    from joint_calib.train import training

    monkeypatch.delenv(training.MEMORY_ENV, raising=False)
    mem = training.memory_budget()
    assert 0 < mem.megabytes <= training.DEFAULT_MEMORY_MB
    assert training.MEMORY_ENV in mem.source


class _Clock:
    """A clock that moves ``tick`` seconds each time it is read (from the real one's now), so
    every timed probe takes ``tick``: a slow machine, without a timed assertion."""

    def __init__(self, tick: float):
        import time

        self.now, self.tick, self.reads = time.monotonic(), tick, 0

    def __call__(self) -> float:
        self.now += self.tick
        self.reads += 1
        return self.now


def _train_on_the_clock(monkeypatch, dataset: Path, out: Path, clock: _Clock, seconds: float):  # type: ignore[no-untyped-def]
    from joint_calib.calibrate.dataset import load_dataset
    from joint_calib.train import baselines, training
    from joint_calib.train.schedule import Budget
    from joint_calib.train.settings import TrainSettings

    # probes of a few rows: this dataset's splits are a few hundred rows
    monkeypatch.setattr(training, "PROBE_ROWS", 48)
    monkeypatch.setattr(baselines, "PROBE_ROWS", 24)
    reads_in = {"baselines": 0}
    real_fit = training.fit_baselines

    def counted(rows, budget=None):  # type: ignore[no-untyped-def]
        before = clock.reads
        out = real_fit(rows, budget)
        reads_in["baselines"] = clock.reads - before
        return out

    monkeypatch.setattr(training, "fit_baselines", counted)
    start = clock()
    budget = Budget(start, start + seconds, clock)
    result = training.train_model(
        load_dataset(dataset),
        out,
        # the finish's own fit of the baselines, sized to the time left (the physics fill would
        # hand it the ones it fitted unhurried during the fit)
        TrainSettings(model="mlp", epochs=1, physics_fill="off"),
        progress=False,
        budget=budget,
    )
    return result, reads_in["baselines"]


def test_scoring_and_the_references_are_sized_to_the_time_left(
    monkeypatch, dataset, tmp_path
) -> None:
    """Little time left after the fit (each timed probe takes 5 s of a 60-s budget): val, test,
    the baselines' val and the bound are scored on evenly spread subsamples, the same test rows
    for the model and the references, and the report says how many of how many."""
    clock = _Clock(5.0)
    result, baseline_reads = _train_on_the_clock(monkeypatch, dataset, tmp_path / "m", clock, 60.0)
    m = result.metrics
    assert baseline_reads > 0  # the baselines read the budget's clock
    for split in ("val", "test"):
        assert m[split]["subsampled"] is True
        assert 0 < m[split]["frames"] < m[split]["rows_available"]
    refs = m["references"]
    assert refs["frames"] == m["test"]["frames"]
    assert refs["rows_available"] == m["test"]["rows_available"]
    for b in refs["baselines"]:
        assert b["accuracy"]["frames"] == m["test"]["frames"]
        assert 0 < b["val_rows"] < b["val_rows_available"]
    assert m["val_selection_rows"]["scored"] < m["val_selection_rows"]["available"]
    (note,) = [n for n in result.notes if "subsamples" in n]
    assert f"test (model, baselines and bound) scored on {m['test']['frames']} of" in note
    assert f"of {m['test']['rows_available']} rows" in note
    on_disk = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert on_disk["test"]["subsampled"] is True
    from joint_calib.train.render import train_line

    line = train_line(tmp_path / "m", "mlp", m)
    assert f"(on {m['test']['frames']} of {m['test']['rows_available']} rows)" in line


def test_a_budget_with_time_to_spare_scores_every_row(monkeypatch, dataset, tmp_path) -> None:
    clock = _Clock(0.0)  # every probe instant: all of it fits
    result, _ = _train_on_the_clock(monkeypatch, dataset, tmp_path / "m", clock, 60.0)
    m = result.metrics
    assert "subsampled" not in m["val"] and "subsampled" not in m["test"]
    assert "rows_available" not in m["references"] and "val_selection_rows" not in m
    assert not [n for n in result.notes if "subsamples" in n]


def test_spread_pieces_keeps_whole_pieces_evenly_spread() -> None:
    import numpy as np

    from joint_calib.train.data import Rows, segment_ids
    from joint_calib.train.training import spread_pieces, val_pieces

    n = 20_000
    episode = np.repeat(np.arange(4), n // 4)
    frame = np.arange(n) % (n // 4)
    split = np.full(n, "val", dtype=object)
    rows = Rows(
        field_mT=np.zeros((n, 1, 3), np.float32),
        ok=np.ones((n, 1), bool),
        target=np.zeros((n, 3), np.float32),
        rotation=np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3)).copy(),
        q=np.zeros((n, 3)),
        gt_valid=np.ones(n, bool),
        episode=episode,
        frame=frame,
        time_ns=frame * 15_000_000,
        timestamp=frame * 0.015,
        split=split,
        segment=segment_ids(episode, split, frame),
    )
    index, runs, wanted = val_pieces(rows, 5)
    sub_index, sub_runs, sub_wanted = spread_pieces(index, runs, wanted, 2000)
    assert 1500 <= len(sub_wanted) <= 2600
    kept = np.unique(sub_runs)
    # whole pieces: every row of a kept piece, its burn-in included
    assert len(sub_runs) == np.isin(runs, kept).sum()
    # the scored rows are scored rows of the whole, spread over all of it
    truth = sub_index[sub_wanted]
    assert np.isin(truth, index[wanted]).all()
    assert truth.min() < n // 10 and truth.max() > n - n // 10
    assert spread_pieces(index, runs, wanted, len(wanted))[2] is wanted


def test_reading_stops_at_the_deadline_with_blocks_spread_over_the_dataset(
    dataset, tmp_path
) -> None:
    import numpy as np

    from joint_calib.calibrate.dataset import load_dataset, write_dataset

    whole = load_dataset(dataset)
    frames = whole.frames
    quarter = len(frames) // 4
    parts = [frames.iloc[i * quarter : (i + 1) * quarter].copy() for i in range(4)]
    info = whole.info.model_copy(deep=True)
    info.files = info.row_counts = None
    four = tmp_path / "four"
    write_dataset(four, parts, info)
    clock = _Clock(1.0)
    until = clock.now + 1.5  # one read of the clock before the first block, one after it
    ds = load_dataset(four, until=until, clock=clock)
    assert ds.cut_by_time and ds.rows_on_disk == 4 * quarter
    # the first block, then the one half-way: the loaded rows span the dataset
    first, middle = parts[0]["frame_index"].to_numpy(), parts[2]["frame_index"].to_numpy()
    assert np.array_equal(ds.frames["frame_index"].to_numpy(), np.r_[first, middle])
    assert ds.frames["episode_index"].nunique() == 2  # a gap between them: two episodes
    assert ds.fingerprint == load_dataset(four).fingerprint  # the whole dataset's
    assert load_dataset(four, until=math.inf).rows_on_disk is None  # in time: all of it
