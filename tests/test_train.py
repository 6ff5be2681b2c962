"""Training, model directories, streaming, predictions and the train/evaluate/predict commands.

Datasets here are small synthetic ones in the real dataset format (train.synthetic: a smooth
nonlinear "field" of the rotation plus noise), written through calibrate.dataset.write_dataset;
models train for a few steps only.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file
from scipy.spatial.transform import Rotation

from joint_calib.calibrate.dataset import load_dataset, write_dataset
from joint_calib.errors import ModelError, UserError
from joint_calib.rotations import euler_to_quat, geodesic_angle_matrix
from joint_calib.train import evaluate as ev
from joint_calib.train import training
from joint_calib.train.data import (
    chunk_starts,
    position_in_run,
    rows_from_dataset,
    segments_of,
    stream_ids,
    window_ends,
    window_index,
)
from joint_calib.train.inference import predict_rows
from joint_calib.train.metrics import EVAL_WARMUP, eval_rows
from joint_calib.train.model_dir import load_model
from joint_calib.train.predictions import read_predictions, write_predictions
from joint_calib.train.schedule import Budget
from joint_calib.train.streaming import JointEstimator
from joint_calib.train.synthetic import make_synthetic_dataset, synthetic_frames
from joint_calib.train.training import TrainSettings, train_model
from tests.helpers import RECORDINGS, cli

QUICK = {
    "mlp": dict(epochs=3, steps_per_epoch=25),
    "lstm": dict(epochs=3, steps_per_epoch=25),
    # the weights as trained: the average of a 36-step run is another barely trained filter,
    # whose float32 rounding already tells the two engines apart by 1e-4 at readings 90-92 of the
    # streaming comparison below (see there)
    "dvbf": dict(epochs=3, steps_per_epoch=12, kl_anneal_steps=1, average_epochs=0),
}


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "syn", seconds=60, seed=0)


@pytest.fixture(scope="module")
def trained(ds, tmp_path_factory):
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("models")
    out = {}
    for kind, kw in QUICK.items():
        r = train_model(ds, root / kind, TrainSettings(model=kind, seed=0, **kw), progress=False)
        out[kind] = (root / kind, r)
    return out


# ---- windows, chunks, segments ------------------------------------------------------------------


def test_windows_and_chunks_never_cross_episode_split_or_gap(ds):
    frames = ds.frames.copy()
    # drop a few rows inside the train split of episode 0: a gap in frame_index
    frames = frames.drop(index=np.arange(500, 505)).reset_index(drop=True)
    rows = rows_from_dataset(write_dataset(ds.path.parent / "gappy", frames, dict(ds.info)))
    for split in ("train", "val", "test"):
        ends = window_ends(rows, split, 5)
        w = window_index(ends, 5)
        assert len(ends) > 0
        assert (rows.split[w] == split).all()
        assert (rows.episode[w] == rows.episode[w[:, :1]]).all()
        assert (np.diff(rows.frame[w], axis=1) == 1).all()  # consecutive: no gap inside a window
        assert rows.gt_valid[ends].all()  # a window's target always has valid ground truth
    # every valid train row far enough into its segment ends a window (nothing silently lost)
    pos_ok = np.zeros(len(rows), bool)
    for a, b in segments_of(rows, "train"):
        pos_ok[a + 4 : b] = True
    assert set(window_ends(rows, "train", 5)) == set(np.flatnonzero(pos_ok & rows.gt_valid))
    starts = chunk_starts(rows, "train", 64, np.random.default_rng(0))
    c = starts[:, None] + np.arange(64)
    assert (rows.segment[c] == rows.segment[c[:, :1]]).all() and (rows.split[c] == "train").all()
    assert len(np.unique(c)) == c.size  # non-overlapping


def test_scored_rows_exclude_invalid_gt_and_warmup(ds):
    rows = rows_from_dataset(ds)
    idx = eval_rows(rows, "test", 5)
    assert rows.gt_valid[idx].all() and (rows.split[idx] == "test").all()
    n_invalid_test = np.count_nonzero((rows.split == "test") & ~rows.gt_valid)
    assert n_invalid_test > 0  # the fixture has invalid stretches in the test split to exclude
    first = [a for a, _ in segments_of(rows, "test")]
    for a in first:
        assert not np.isin(np.arange(a, a + EVAL_WARMUP), idx).any()


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 300), min_size=1, max_size=6),
    window=st.integers(1, 9),
    invalid=st.sets(st.integers(0, 1799), max_size=40),
)
def test_val_pieces_score_every_row_once_with_its_history(lengths, window, invalid):
    # model selection filters val in pieces side by side; each scored row must still be scored
    # exactly once, with min(burn-in, its position in the segment) readings of its own segment
    # before it in its run
    seg = np.repeat(np.arange(len(lengths)), lengths)
    n = len(seg)
    gt = np.ones(n, dtype=bool)
    gt[[i for i in invalid if i < n]] = False
    sub = SimpleNamespace(segment=seg, split=np.full(n, "val"), gt_valid=gt)
    piece_rows, burn_rows = 50, 8
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(training, "VAL_PIECE_ROWS", piece_rows)
        mp.setattr(training, "VAL_BURN_IN_ROWS", burn_rows)
        index, runs, wanted = training.val_pieces(sub, window)
    np.testing.assert_array_equal(np.sort(index[wanted]), eval_rows(sub, "val", window))
    assert len(np.unique(index[wanted])) == len(wanted)
    pos = position_in_run(seg)
    run_pos = position_in_run(runs)
    for k in wanted:
        a = k - run_pos[k]  # the run's first position
        history = index[a : k + 1]
        assert (np.diff(history) == 1).all() and (seg[history] == seg[index[k]]).all()
        assert run_pos[k] >= min(max(burn_rows, window - 1), pos[index[k]])
    assert np.bincount(runs).max() <= piece_rows + max(burn_rows, window - 1)


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
def test_val_in_pieces_scores_window_models_as_whole_segments_do(trained, ds, kind, monkeypatch):
    monkeypatch.setattr(training, "VAL_PIECE_ROWS", 50)
    monkeypatch.setattr(training, "VAL_BURN_IN_ROWS", 8)
    model, _ = load_model(trained[kind][0])
    rows = rows_from_dataset(ds)
    whole = training.score_split(model, rows, "val", ds.euler)["geodesic_deg"]
    pieces = training._ValScorer(rows, ds.euler, Budget(0.0))(model)
    assert pieces == pytest.approx((whole["rmse"], whole["median"]), rel=1e-9)


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
def test_a_subsampled_score_is_the_whole_segments_score_on_its_rows(trained, ds, kind, monkeypatch):
    """Under a budget val/test are scored on spread pieces: for a window model each scored row
    gets the estimate it gets in its whole segment, and the figure says how many of how many."""
    from joint_calib.train.metrics import accuracy

    monkeypatch.setattr(training, "VAL_PIECE_ROWS", 50)
    model, _ = load_model(trained[kind][0])
    rows = rows_from_dataset(ds)
    acc, truth = training._score(model, rows, "test", ds.euler, 120)
    sub = rows.take(np.flatnonzero(rows.split == "test"))
    every = eval_rows(sub, "test", model.window)
    assert acc["subsampled"] and acc["rows_available"] == len(every)
    assert 60 <= acc["frames"] == len(truth) <= 180 and np.isin(truth, every).all()
    whole = predict_rows(model, sub, sub.segment, rows_wanted=truth)
    same = accuracy(whole.rotation[truth], sub.rotation[truth].astype(np.float64), sub.q[truth],
                    ds.euler)  # fmt: skip
    assert acc["geodesic_deg"]["rmse"] == pytest.approx(same["geodesic_deg"]["rmse"], rel=1e-6)


# ---- training -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["mlp", "lstm", "dvbf"])
def test_each_model_learns_in_a_few_steps(trained, kind):
    model_dir, r = trained[kind]
    curve = pd.read_csv(model_dir / "training_curve.csv")
    assert len(curve) == 3
    assert curve["train_loss"].iloc[-1] < curve["train_loss"].iloc[0]
    assert curve["val_rmse_deg"].min() < curve["val_rmse_deg"].iloc[0]
    metrics = json.loads((model_dir / "metrics.json").read_text())
    assert metrics["test"]["frames"] > 0 and metrics["val"]["geodesic_deg"][
        "rmse"
    ] == pytest.approx(
        curve["val_rmse_deg"].min()
    )  # the kept checkpoint is the best validation epoch
    config = json.loads((model_dir / "config.json").read_text())
    assert (
        config["model"] == kind
        and config["dataset"]["fingerprint"] == r.metrics["dataset_fingerprint"]
    )
    assert config["euler"] == "xyz" and config["window"] == (5 if kind == "lstm" else 1)
    assert len(config["normalisation"]["mag_mean"]) == 4


def test_saved_model_reloads_and_predicts_identically(trained, ds):
    rows = rows_from_dataset(ds)
    sub = rows.take(np.arange(800))
    for _kind, (model_dir, r) in trained.items():
        before = predict_rows(r.model, sub, stream_ids(sub.episode, sub.frame))
        model, _ = load_model(model_dir)
        after = predict_rows(model, sub, stream_ids(sub.episode, sub.frame))
        np.testing.assert_array_equal(before.rotation, after.rotation)
        np.testing.assert_array_equal(before.std, after.std)


def test_training_is_seeded_and_reproducible(ds, tmp_path):
    kw = dict(model="mlp", epochs=1, steps_per_epoch=8, threads=1)
    a = train_model(ds, tmp_path / "a", TrainSettings(seed=3, **kw), progress=False)
    b = train_model(ds, tmp_path / "b", TrainSettings(seed=3, **kw), progress=False)
    c = train_model(ds, tmp_path / "c", TrainSettings(seed=4, **kw), progress=False)
    assert a.config.weights_sha256 == b.config.weights_sha256
    assert a.config.weights_sha256 != c.config.weights_sha256


def test_invalid_ground_truth_never_enters_the_loss(ds, tmp_path):
    # Same dataset twice, except that rows with gt_valid = False carry different (wrong) poses:
    # if any of them reached a loss, the trained weights would differ.
    frames = ds.frames.copy()
    bad = ~frames["gt_valid"].to_numpy()
    assert bad.sum() > 50
    rng = np.random.default_rng(1)
    q = rng.uniform(-2, 2, size=(int(bad.sum()), 3))
    frames.loc[bad, ["q0", "q1", "q2"]] = q
    frames.loc[bad, ["quat_x", "quat_y", "quat_z", "quat_w"]] = euler_to_quat(q)
    other = write_dataset(tmp_path / "other", frames, dict(ds.info))
    for kind in ("lstm", "dvbf"):
        kw = dict(model=kind, epochs=1, steps_per_epoch=4, seed=0, threads=1)
        a = train_model(ds, tmp_path / f"a_{kind}", TrainSettings(**kw), progress=False)
        b = train_model(other, tmp_path / f"b_{kind}", TrainSettings(**kw), progress=False)
        wa, wb = (
            load_file(str(tmp_path / f"a_{kind}" / "model.safetensors")),
            load_file(str(tmp_path / f"b_{kind}" / "model.safetensors")),
        )
        for k in wa:
            torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)
        assert a.metrics["test"] == b.metrics["test"]  # nor a metric


def test_ctrl_c_keeps_the_best_checkpoint(ds, tmp_path, monkeypatch):
    import joint_calib.train.training as tr

    calls = {"n": 0}

    class Interrupting(tr._ValScorer):
        def __call__(self, model):  # noqa: ANN001, ANN204
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt
            return super().__call__(model)

    monkeypatch.setattr(tr, "_ValScorer", Interrupting)
    r = train_model(
        ds, tmp_path / "m", TrainSettings(model="mlp", epochs=10, steps_per_epoch=5), progress=False
    )
    # three epochs trained, the third's validation interrupted: the best of the first two is kept
    assert r.stop_reason == "interrupted" and r.metrics["epochs_run"] == 3
    model, config = load_model(tmp_path / "m")
    assert config.stop_reason == "interrupted" and config.best_epoch in (1, 2)


# ---- model directory errors ---------------------------------------------------------------------


def _break(kind: str, src: Path, dst: Path) -> Path:
    if kind == "missing":
        return dst / "nope"
    shutil.copytree(src, dst)
    cfg = dst / "config.json"
    if kind == "empty":
        shutil.rmtree(dst)
        dst.mkdir()
    elif kind == "garbage_config":
        cfg.write_text("{not json")
    elif kind == "foreign_config":
        cfg.write_text(json.dumps({"format": "some-other-tool", "layers": 3}))
    elif kind == "truncated_weights":
        w = dst / "model.safetensors"
        w.write_bytes(w.read_bytes()[:1000])
    elif kind == "weights_of_another_model":
        data = json.loads(cfg.read_text())
        data.pop("weights_sha256")
        cfg.write_text(json.dumps(data))
        shutil.copy(
            src.parent / ("lstm" if src.name != "lstm" else "mlp") / "model.safetensors",
            dst / "model.safetensors",
        )
    return dst


@pytest.mark.parametrize(
    "kind",
    [
        "missing",
        "empty",
        "garbage_config",
        "foreign_config",
        "truncated_weights",
        "weights_of_another_model",
    ],
)
def test_corrupted_or_foreign_model_dir_is_exit_2_one_line(kind, trained, ds, tmp_path, capsys):
    model_dir = _break(kind, trained["mlp"][0], tmp_path / "m")
    with pytest.raises(ModelError):
        JointEstimator.load(model_dir)
    r = cli(capsys, "evaluate", model_dir, ds.path, "--events", "0", "--no-speed")
    assert r.code == 2
    lines = r.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(model_dir) in lines[0]
    assert "Traceback" not in r.err
    r = cli(capsys, "predict", model_dir, ds.path, "-o", tmp_path / "p.parquet")
    assert r.code == 2 and len(r.err.strip().splitlines()) == 1


# ---- streaming ----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["mlp", "lstm", "dvbf"])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_streaming_matches_batch_and_survives_bad_readings(trained, ds, kind, backend):
    rows = rows_from_dataset(ds)
    sub = rows.take(np.arange(300))
    sub.field_mT[40, 1] = np.nan  # a missing sensor
    sub.ok[60:70, 2] = False  # a flagged run
    sub.field_mT[80] = np.nan  # a reading with no usable sensor at all
    sub.field_mT[81, 0] = np.inf
    sub.ok = sub.ok & np.isfinite(sub.field_mT).all(-1)
    model_dir, _ = trained[kind]
    est = JointEstimator.load(model_dir, backend=backend)
    got = [est.update(sub.field_mT[i], sub.ok[i], sub.target[i]) for i in range(len(sub))]
    batch = predict_rows(est.model, sub, stream_ids(sub.episode, sub.frame))
    rot = np.array([g.rotation for g in got])
    # a DVBF trained for 36 steps has a transition that amplifies (|eigenvalue| ~1.1): float32
    # rounding, which differs between two correct orders of the same sums, grows ~10 % a reading
    # and tells the filters apart after ~180 readings (its own float32 and float64 runs differ by
    # 0.09 at 300). So the two are compared over the first 120 readings, which hold every injected
    # fault (readings 40–81) and its aftermath; the rest must be valid rotations
    same = 120 if kind == "dvbf" else len(sub)
    np.testing.assert_allclose(rot[:same], batch.rotation[:same], atol=2e-5)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", rot, rot), np.tile(np.eye(3), (len(rot), 1, 1)), atol=1e-6
    )
    assert all(np.isfinite(g.q).all() and np.isfinite(g.quat).all() for g in got)
    assert got[80].sensors_used == 0 and got[40].sensors_used == 3 and got[81].sensors_used == 3
    if kind == "dvbf":
        stds = np.array([g.std for g in got])
        np.testing.assert_allclose(stds[:same], batch.std[:same], atol=1e-4, rtol=1e-3)
        # no usable sensor → a pure prediction step: the posterior is the transition's, wider in
        # every latent direction than where sensors were fused (the decoded spread also depends
        # on the decoder's slope at each estimate, so it is the latent variance that is checked)
        from joint_calib.train.dvbf import dvbf_filter

        _, var = dvbf_filter(est.model, sub, stream_ids(sub.episode, sub.frame))
        var_w = torch.exp(est.model.trans_logvar).detach().numpy()
        np.testing.assert_allclose(var[80], var_w, rtol=1e-6)
        assert (var[80] > var[79]).all() and (var[80] > var[82]).all()
    else:
        assert np.isnan(got[0].std)
    # quaternion and angles describe the same rotation as the matrix
    g = got[150]
    np.testing.assert_allclose(
        geodesic_angle_matrix(
            g.rotation,
            np.asarray(
                __import__("joint_calib.rotations", fromlist=["x"]).euler_to_matrix(g.q, "xyz")
            ),
        ),
        0,
        atol=1e-6,
    )
    assert g.quat[3] >= 0
    # reset starts a new stream: the same readings give the same estimates again
    est.reset()
    again = [est.update(sub.field_mT[i], sub.ok[i], sub.target[i]) for i in range(5)]
    np.testing.assert_allclose(np.array([a.rotation for a in again]), rot[:5], atol=1e-9)


def test_streaming_rejects_wrong_shapes(trained):
    est = JointEstimator.load(trained["lstm"][0])
    with pytest.raises(UserError, match="expected \\(4, 3\\)"):
        est.update(np.zeros((3, 3)))
    with pytest.raises(UserError, match="expected \\(4,\\)"):
        est.update(np.zeros((4, 3)), ok=[True, False])
    est.update(np.zeros((4, 3)))  # ok=None and target=None are fine


# ---- predictions, predict, evaluate -------------------------------------------------------------


def test_predictions_round_trip_and_reject_foreign_parquet(tmp_path):
    n = 10
    df = pd.DataFrame(
        {
            "episode_index": np.zeros(n, np.int32),
            "frame_index": np.arange(n),
            "time_ns": np.arange(n) * 15_000_000,
            "timestamp": np.arange(n) * 0.015,
            **{f"pred_q{i}": np.linspace(0, 1, n) for i in range(3)},
            **{f"pred_quat_{c}": np.full(n, 0.5) for c in "xyzw"},
            "pred_std": np.full(n, np.nan),
        }
    )
    write_predictions(
        tmp_path / "p.parquet", df, {"model": "lstm", "model_dir": "m", "source": "s"}
    )
    back, meta = read_predictions(tmp_path / "p.parquet")
    pd.testing.assert_frame_equal(back, df, check_dtype=False)
    assert (
        meta["model"] == "lstm"
        and meta["format"] == "joint-calib-predictions"
        and "software_version" in meta
    )
    df.to_parquet(tmp_path / "foreign.parquet")
    with pytest.raises(UserError, match="not a predictions file"):
        read_predictions(tmp_path / "foreign.parquet")


def test_predict_cli_on_a_dataset_with_export(trained, ds, tmp_path, capsys):
    model_dir = trained["lstm"][0]
    r = cli(
        capsys,
        "predict",
        model_dir,
        ds.path,
        "-o",
        tmp_path / "p.parquet",
        "--export",
        "onnx",
        "--export-path",
        tmp_path / "m.onnx",
    )
    assert r.code == 0, r.err
    df, meta = read_predictions(tmp_path / "p.parquet")
    assert (
        len(df) == len(ds.frames) and meta["source_kind"] == "dataset" and meta["model"] == "lstm"
    )
    assert df.loc[~df["gt_valid"], "error_deg"].isna().all()
    assert df.loc[df["gt_valid"], "error_deg"].notna().all()
    assert set(df["split"]) == {"train", "val", "test", "guard"}
    # the angles and the quaternion agree
    q = df[["pred_q0", "pred_q1", "pred_q2"]].to_numpy()
    quat = df[["pred_quat_x", "pred_quat_y", "pred_quat_z", "pred_quat_w"]].to_numpy()
    d = np.abs(np.sum(euler_to_quat(q) * quat, axis=1))
    np.testing.assert_allclose(d, 1.0, atol=1e-6)
    assert (tmp_path / "m.onnx").stat().st_size > 10_000


def test_predict_cli_on_an_mcap_log(trained, tmp_path, capsys):
    from joint_calib.collect.log_format import read_log
    from joint_calib.collect.recorder import record
    from joint_calib.rig import load_rig

    log = tmp_path / "a.mcap"
    record(load_rig(), log, duration_s=6, seed=2, speed="max")
    n = len(read_log(log, topics=["/magnetic"]).stream("/magnetic"))
    r = cli(capsys, "predict", trained["dvbf"][0], log, "-o", tmp_path / "p.parquet")
    assert r.code == 0, r.err
    df, meta = read_predictions(tmp_path / "p.parquet")
    assert len(df) == n and meta["source_kind"] == "log"
    assert "error_deg" not in df.columns and df["pred_std"].notna().all()
    assert (np.diff(df["time_ns"].to_numpy()) > 0).all()
    assert "truncated" not in r.err  # a complete log
    # the model is the synthetic joint's, the log the simulated shoulder's: said, not hidden
    assert "trained on another rig: joint 'synthetic' id 0, this log is joint 'shoulder_left'" in (
        r.err
    )


def test_predict_cli_on_a_truncated_log_says_how_much_was_recovered(trained, tmp_path, capsys):
    from joint_calib.collect.log_format import read_log

    trunc = RECORDINGS / "truncated.mcap"
    r = cli(capsys, "predict", trained["mlp"][0], trunc, "-o", tmp_path / "p.parquet")
    assert r.code == 0, r.err
    warning = next(line for line in r.err.splitlines() if line.startswith("warning: "))
    assert "truncated" in warning and "last complete chunk" in warning and str(trunc) in warning
    n = len(read_log(trunc, topics=["/magnetic"]).stream("/magnetic"))
    assert (
        len(read_predictions(tmp_path / "p.parquet")[0]) == n
        and f"{n} magnetic readings" in warning
    )


def test_evaluate_matches_an_independent_streaming_count(trained, ds, capsys):
    model_dir = trained["lstm"][0]
    r = cli(
        capsys,
        "evaluate",
        model_dir,
        trained["dvbf"][0],
        ds.path,
        "--json",
        "--events",
        "2",
        "--speed-readings",
        "300",
    )
    assert r.code == 0, r.err
    res = json.loads(r.out)
    lstm = next(m for m in res["models"] if m["model"] == "lstm")
    # recompute the test figures one reading at a time, resetting at each test segment
    rows = rows_from_dataset(ds)
    est = JointEstimator.load(model_dir)
    errs = []
    for a, b in segments_of(rows, "test"):
        est.reset()
        for i in range(a, b):
            e = est.update(rows.field_mT[i], rows.ok[i], rows.target[i])
            if i - a >= EVAL_WARMUP and rows.gt_valid[i]:
                errs.append(
                    np.degrees(geodesic_angle_matrix(e.rotation, rows.rotation[i].astype(float)))
                )
    acc = lstm["accuracy"]
    assert acc["frames"] == len(errs)
    assert acc["geodesic_deg"]["mean"] == pytest.approx(np.mean(errs), abs=1e-4)
    assert acc["geodesic_deg"]["max"] == pytest.approx(np.max(errs), abs=1e-4)
    assert set(acc["mse_rad2"]) == {"q0", "q1", "q2", "combined"}
    for kind in ev.KINDS:
        assert lstm["robustness"][kind]["events"] == 2
    assert lstm["speed"]["latency_ms"]["p99"] > 0 and lstm["speed"]["sustained_hz"] > 0
    ratio = res["dvbf_over_lstm_peak_deviation"]["spike"]
    assert ratio["events"] == 2 and ratio["mean_peak_ratio"] > 0


def test_injected_events_are_the_same_for_every_model_and_do_what_they_say(ds):
    rows = rows_from_dataset(ds)
    sub = rows.take(np.flatnonzero(rows.split == "test"))
    for kind in ev.KINDS:
        events = ev.plan_events(sub, "test", kind, 5, seed=1)
        assert events == ev.plan_events(sub, "test", kind, 5, seed=1)
        starts = np.array([e.row for e in events])
        assert (np.diff(starts) >= ev.EVENT_SPACING_S * 65 - 1).all()
        bad = ev.inject(sub, events, 20.0, seed=1)
        changed = np.argwhere(np.any(bad.field_mT != sub.field_mT, axis=-1))
        e = events[0]
        if kind == "spike":
            assert len(changed) == len(events)  # one sample of one sensor per event
            jump = np.linalg.norm(bad.field_mT[e.row, e.sensor] - sub.field_mT[e.row, e.sensor])
            assert jump == pytest.approx(20.0, rel=1e-4)
            assert bad.ok.all() == sub.ok.all()  # not flagged
        elif kind == "frozen":
            held = bad.field_mT[e.row : e.row + e.length, e.sensor]
            assert (held == sub.field_mT[e.row - 1, e.sensor]).all()
        else:
            assert (bad.field_mT[e.row : e.row + e.length, e.sensor] == np.float32(-266.24)).all()
            assert not bad.ok[
                e.row : e.row + e.length, e.sensor
            ].any()  # flagged as the driver does


def test_train_cli_refuses_a_non_empty_model_dir(trained, ds, capsys):
    r = cli(capsys, "train", ds.path, "--model", "mlp", "-o", trained["mlp"][0], "--epochs", "1")
    assert r.code == 2 and "--force" in r.err


@pytest.mark.parametrize(
    "opts",
    [
        ["--window", "0"],
        ["--batch-size", "0"],
        ["--lr", "-1"],
        ["--lr", "0"],
        ["--max-minutes", "-1"],
        ["--max-minutes", "0"],
        ["--threads", "0"],
        ["--steps-per-epoch", "0"],
        ["--epochs", "0"],
        ["--patience", "0"],
        ["--seed", "-1"],
        ["--augment-spikes", "1.5"],
        ["--dropout", "1.5"],
        ["--clip-ratio", "-1"],
    ],
)
def test_train_cli_bad_settings_are_exit_2_one_line(opts, ds, tmp_path, capsys):
    # these used to crash torch (--window 0, --lr -1, --seed -1) or silently train with
    # something else (a 0 falling back to the default, a negative time budget ending before
    # the first step: loss nan)
    r = cli(capsys, "train", ds.path, "--model", "lstm", "-o", tmp_path / "m", *opts)
    lines = r.err.strip().splitlines()
    assert r.code == 2 and len(lines) == 1 and lines[0].startswith(f"error: {opts[0]} "), r.err
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize(
    "opts",
    [
        ["--events", "-1", "--no-speed"],
        ["--speed-readings", "0", "--events", "0"],
        ["--speed-readings", "-5", "--events", "0"],
        ["--spike-mT", "-5", "--no-speed"],
        ["--seed", "-1", "--no-speed"],
        ["--split", "guard"],
    ],
)
def test_evaluate_cli_bad_options_are_exit_2_one_line(opts, trained, ds, capsys):
    # these used to be a traceback (--speed-readings 0, --seed -1)
    # or quietly skip robustness (--events -1)
    r = cli(capsys, "evaluate", trained["mlp"][0], ds.path, *opts)
    lines = r.err.strip().splitlines()
    assert (
        r.code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and opts[0] in lines[0]
    ), r.err
    assert r.out == ""


def test_evaluate_on_a_split_without_valid_rows_and_predict_into_a_directory_are_errors(
    trained, ds, tmp_path, capsys
):
    frames = ds.frames.copy()
    frames.loc[frames["split"] == "test", "split"] = "val"  # no test rows left
    no_test = write_dataset(tmp_path / "no-test", frames, dict(ds.info))
    r = cli(capsys, "evaluate", trained["mlp"][0], no_test.path, "--no-speed", "--events", "0")
    assert (
        r.code == 2
        and "the test split holds no rows with valid ground truth" in r.err
        and r.out == ""
    ), r.err
    r = cli(capsys, "predict", trained["mlp"][0], ds.path, "-o", tmp_path)
    assert r.code == 2 and "is a directory" in r.err and len(r.err.strip().splitlines()) == 1, r.err
    assert "Traceback" not in r.err
    r = cli(capsys, "predict", trained["mlp"][0], "--export", "onnx", "--export-path", tmp_path)
    assert (
        r.code == 2
        and r.err.strip()
        == f"error: {tmp_path}: is a directory; --export-path names the file to write"
    ), r.err
    r = cli(
        capsys,
        "predict",
        trained["mlp"][0],
        ds.path,
        "-o",
        no_test.path / "meta" / "info.json" / "p.parquet",
    )
    assert (
        r.code == 2 and "is a file, not a folder" in r.err and len(r.err.strip().splitlines()) == 1
    ), r.err


def test_train_cli_never_writes_a_model_into_a_dataset_dir(ds, tmp_path, capsys):
    copy = tmp_path / "ds"
    shutil.copytree(ds.path, copy)
    before = sorted(p.name for p in copy.iterdir())
    r = cli(capsys, "train", copy, "--model", "mlp", "-o", copy, "--epochs", "1", "--force")
    assert r.code == 2 and "is a dataset directory" in r.err and str(copy) in r.err
    assert sorted(p.name for p in copy.iterdir()) == before


def test_train_cli_writes_a_model_dir(ds, tmp_path, capsys):
    r = cli(
        capsys,
        "train",
        ds.path,
        "--model",
        "mlp",
        "-o",
        tmp_path / "m",
        "--epochs",
        "2",
        "--steps-per-epoch",
        "5",
        "--seed",
        "1",
    )
    assert r.code == 0, r.err
    assert (
        "test geodesic RMSE" in r.err and "epoch 2/2" in r.err
    )  # plain progress lines when not a TTY
    assert {p.name for p in (tmp_path / "m").iterdir()} == {
        "model.safetensors",
        "config.json",
        "training_curve.csv",
        "metrics.json",
        "trained_rows.safetensors",
    }


def test_a_dataset_without_valid_train_rows_is_a_dataset_error(tmp_path):
    frames = synthetic_frames(20, seed=1)
    frames["gt_valid"] = frames["split"] != "train"
    bad = write_dataset(tmp_path / "bad", frames, {"joint": {"name": "x", "euler": "xyz"}})
    with pytest.raises(UserError, match="train split holds no windows"):
        train_model(
            load_dataset(bad.path),
            tmp_path / "m",
            TrainSettings(model="lstm", epochs=1),
            progress=False,
        )


def test_spike_augmentation_injects_what_it_says():
    from joint_calib.train.torch_family import augment_spikes

    torch.manual_seed(0)
    field = torch.zeros(4000, 5, 4, 3)
    out, hit = augment_spikes(field, 0.01, 20.0)
    size = out.norm(dim=-1)
    assert hit.float().mean().item() == pytest.approx(0.01, abs=0.002)
    assert ((size > 0) == hit).all()
    assert size[hit].min() >= 10.0 - 1e-4 and size[hit].max() <= 30.0 + 1e-4
    same, none = augment_spikes(field, 0.0, 20.0)
    assert same is field and none is None


def test_evaluate_table_is_unwrapped_when_piped_and_rates_carry_no_decimals(trained, ds, capsys):
    from joint_calib.train.render import figure as _fmt

    assert (_fmt(8135.787), _fmt(12.74373), _fmt(0.00103), _fmt(float("nan")), _fmt(1132)) == (
        "8136",
        "12.744",
        "0.00103",
        "–",
        "1132",
    )
    r = cli(
        capsys,
        "evaluate",
        trained["mlp"][0],
        trained["lstm"][0],
        ds.path,
        "--events",
        "2",
        "--speed-readings",
        "50",
    )
    assert r.code == 0, r.err
    # the longest label stays on one line (the table used to wrap at 80 columns in a pipe or CI log)
    assert any("error_value: error increase near event (°)" in line for line in r.out.splitlines())
    hz = next(line for line in r.out.splitlines() if "stream sustained (Hz)" in line)
    assert "." not in hz


def test_no_train_module_loads_collect():
    # train reads logs only through calibrate (joint_calib.calibrate.readings), never collect
    import subprocess
    import sys

    from tests.helpers import REPO

    mods = sorted(
        f"joint_calib.train.{p.stem}" for p in (REPO / "train").glob("*.py") if p.stem != "__init__"
    )
    code = (
        "import importlib, sys\n"
        + "".join(f"importlib.import_module({m!r})\n" for m in mods)
        + "print(sorted(m for m in sys.modules if m.startswith('joint_calib.collect')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert len(mods) > 15 and out.stdout.strip() == "[]", out.stdout


def test_readings_flagged_on_purpose_weigh_less_in_the_window_loss():
    """Flag dropout teaches what to do without a sensor; a reading it flagged counts
    ``DROPPED_WEIGHT`` in the loss (its error is several times a whole reading's, and at full
    weight it took the capacity whole readings need); a reading the data flagged counts 1."""
    from types import SimpleNamespace

    from joint_calib.train import window_models as wm

    torch.manual_seed(0)
    n, s = 64, 4
    model = wm.MLP.build(s, None, wm.MLP.arch({}))
    rotation = torch.from_numpy(Rotation.random(n, random_state=1).as_matrix().astype(np.float32))
    ok = torch.ones(n, s, dtype=torch.bool)
    ok[: n // 2] = False  # flagged in the data: nothing left for dropout to flag
    tensors = {
        "field_mT": torch.randn(n, s, 3),
        "ok": ok,
        "rotation": rotation,
        "gt_valid": torch.ones(n, dtype=torch.bool),
    }
    run = SimpleNamespace(model=model, tensors=tensors, device=torch.device("cpu"))
    settings = SimpleNamespace(flag_dropout=0.0, augment_spikes=0.0, spike_mT=20.0, input_noise=0.0)
    batch = np.arange(n)
    with torch.no_grad():
        # every sensor flagged in the data: the plain mean of the per-reading losses
        none_ok = SimpleNamespace(
            **{**vars(run), "tensors": {**tensors, "ok": torch.zeros_like(ok)}}
        )
        per_reading = [
            wm.MLP.batch_loss(none_ok, batch[i : i + 1], settings).item() for i in range(n)
        ]
        every_sensor_dropped = wm.MLP.batch_loss(
            run, batch, SimpleNamespace(**{**vars(settings), "flag_dropout": 1.0})
        ).item()
    weights = np.where(np.arange(n) < n // 2, 1.0, wm.DROPPED_WEIGHT)
    assert every_sensor_dropped == pytest.approx(np.mean(weights * per_reading), rel=1e-5)
    assert 0 < wm.DROPPED_WEIGHT < 1


def test_an_lstm_is_trained_on_every_step_of_its_window():
    """Each step's output is scored against its own reading's orientation (the LSTM is causal:
    step t is the window cut after t), the last weighing ``LAST_STEP_WEIGHT``, a row without
    ground truth nothing."""
    from joint_calib.train import window_models as wm
    from joint_calib.train.rotations_torch import chordal_loss
    from joint_calib.train.rotations_torch import sixd_to_matrix as sixd_to_matrix_t

    torch.manual_seed(0)
    n, s, window = 40, 3, 5
    model = wm.LSTM.build(s, None, wm.LSTM.arch({"window": window}))
    with torch.no_grad():  # a head far from its identity start, so that the steps differ
        model.head.weight.normal_(std=0.5)
    rotation = torch.from_numpy(Rotation.random(n, random_state=2).as_matrix().astype(np.float32))
    gt_valid = torch.ones(n, dtype=torch.bool)
    gt_valid[[10, 21, 22]] = False
    tensors = {
        "field_mT": torch.randn(n, s, 3) * 20,
        "ok": torch.ones(n, s, dtype=torch.bool),
        "rotation": rotation,
        "gt_valid": gt_valid,
    }
    run = SimpleNamespace(model=model, tensors=tensors, device=torch.device("cpu"))
    settings = SimpleNamespace(flag_dropout=0.0, augment_spikes=0.0, spike_mT=20.0, input_noise=0.0)
    ends = np.array([12, 20, 25, 30, 39])  # windows over the invalid rows, none ending on one
    with torch.no_grad():
        got = wm.LSTM.batch_loss(run, ends, settings).item()
        total = weights = 0.0
        for end in ends:
            rows = np.arange(end - window + 1, end + 1)
            for t, row in enumerate(rows):
                if not gt_valid[row]:
                    continue
                cut = rows[: t + 1]
                six = model(tensors["field_mT"][cut][None], tensors["ok"][cut][None])
                w = wm.LAST_STEP_WEIGHT if t == window - 1 else 1.0
                total += w * chordal_loss(sixd_to_matrix_t(six), rotation[row][None]).item()
                weights += w
    assert got == pytest.approx(total / weights, rel=1e-5)
    assert wm.LAST_STEP_WEIGHT >= 1


def test_a_gradient_spike_is_clipped_to_a_multiple_of_the_recent_norms():
    from joint_calib.train.torch_family import CLIP_WARMUP_STEPS, TorchFamily, TrainingRun

    torch.manual_seed(0)
    model = torch.nn.Linear(8, 4)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def run_with(ratio):
        run = TrainingRun(model, opt, None, {}, torch.device("cpu"), np.random.default_rng(0))
        return run, SimpleNamespace(grad_clip=5.0, grad_clip_ratio=ratio)

    def set_grad(norm, direction=None):
        g = torch.randn(4 * 8 + 4) if direction is None else direction.clone()
        g *= norm / g.norm()
        model.weight.grad = g[:32].reshape(4, 8).clone()
        model.bias.grad = g[32:].clone()
        return g

    def grad_now():
        return torch.cat([model.weight.grad.flatten(), model.bias.grad])

    run, st = run_with(4.0)
    rng = np.random.default_rng(1)
    norms = rng.uniform(0.8, 1.2, 60)
    for n in norms:  # ordinary steps: left as they are
        set_grad(float(n))
        assert TorchFamily._clip(run, st)
        assert grad_now().norm().item() == pytest.approx(n, rel=1e-5)
    average = run.grad_norm_average()
    assert run.clipped_steps == 0 and 0.8 < average < 1.2
    g = set_grad(300.0)  # one batch 300 x the others: cut to 4 x their average, same direction
    assert TorchFamily._clip(run, st)
    assert grad_now().norm().item() == pytest.approx(4 * average, rel=1e-5)
    assert torch.allclose(grad_now() / grad_now().norm(), g / g.norm(), atol=1e-6)
    assert run.clipped_steps == 1
    # the average moves by what was applied (4 x, ~+7 % after 61 steps), not by the spike (300 x
    # would raise it ~7-fold, and the next limit with it)
    assert average < run.grad_norm_average() < average * 1.2

    run, st = run_with(0.0)  # off: only the fixed clip
    for n in norms[: CLIP_WARMUP_STEPS + 5]:
        set_grad(float(n))
        TorchFamily._clip(run, st)
    set_grad(300.0)
    assert TorchFamily._clip(run, st)
    assert grad_now().norm().item() == pytest.approx(5.0, rel=1e-5)

    before = model.weight.detach().clone()
    set_grad(1.0)
    model.weight.grad[0, 0] = float("nan")  # a non-finite gradient: the step is skipped
    assert not TorchFamily._clip(run, st)
    assert model.weight.grad is None and model.bias.grad is None
    assert torch.equal(model.weight, before)
