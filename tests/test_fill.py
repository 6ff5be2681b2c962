"""The coverage fill (joint_calib.train.fill): readings at poses the train split did not reach.

The fill's readings are a train reading plus the fitted layout's change of field, so with the true
layout a fill reading's residual from the true field is exactly its source reading's (noise and
quantisation carried over); its poses lie beyond the train poses, within the reach the val split
shows and within the joint's limits; each fill window is one turn of a train window.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from joint_calib.field import Geometry, field_mT
from joint_calib.rig import load_rig
from joint_calib.rotations import geodesic_angle_matrix, matrix_to_euler
from joint_calib.train import fill
from joint_calib.train.data import rows_from_dataset
from tests.physics_data import make_physics_dataset


@pytest.fixture(scope="module")
def fill_ds(tmp_path_factory):
    # a short session over part of the joint's range: its val and test blocks stray beyond
    # the train block's poses
    return make_physics_dataset(tmp_path_factory.mktemp("fill") / "ds", seconds=60, seed=4)


@pytest.fixture(scope="module")
def fill_rows(fill_ds):
    return rows_from_dataset(fill_ds)


def _nearest_deg(tree: cKDTree, rot: np.ndarray) -> np.ndarray:
    d = tree.query(rot.astype(np.float64).reshape(-1, 9))[0]
    return np.degrees(2 * np.arcsin(np.clip(d / (2 * np.sqrt(2)), 0, 1)))


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), length=st.sampled_from([1, 5, 16]))
def test_fill_readings_carry_their_sources_noise_to_poses_beyond_the_train_poses(
    fill_rows, seed, length
):
    rows = fill_rows
    rig = load_rig()
    geom = Geometry.from_rig(rig)
    out, learned = fill.fill_rows(
        rows, geom, rig.limits, rig.joint.euler, length, np.random.default_rng(seed), share=0.2
    )
    n = len(rows)
    assert learned["windows_kept"] > 0
    new = out.take(np.arange(n, len(out)))
    assert len(new) == learned["windows_kept"] * length
    assert (new.split == "train").all()
    # the recorded rows are untouched and come first
    np.testing.assert_array_equal(out.field_mT[:n], rows.field_mT)
    # with the true layout, a fill reading's residual is its source reading's, to float32
    tr = np.flatnonzero((rows.split == "train") & rows.gt_valid)
    tree = cKDTree(rows.rotation[tr].astype(np.float64).reshape(-1, 9))
    resid_new = new.field_mT - field_mT(geom, new.rotation.astype(np.float64))
    seg = new.segment.reshape(-1, length)
    assert (seg == seg[:, :1]).all() and len(np.unique(seg[:, 0])) == len(seg)
    assert not np.isin(new.segment, rows.segment).any()
    # each window is one turn of consecutive train rows: its rows' relative turns are the
    # source window's, so consecutive fill rows differ as consecutive train rows do
    r = new.rotation.astype(np.float64).reshape(-1, length, 3, 3)
    if length > 1:
        step = np.einsum("wtji,wtjk->wtik", r[:, :-1], r[:, 1:])
        assert np.all(np.degrees(geodesic_angle_matrix(step, np.eye(3))) < 5.0)
    # the noise carried over: a fill residual is as large as a recorded one, not larger
    resid_rec = rows.field_mT[tr] - field_mT(geom, rows.rotation[tr].astype(np.float64))
    assert np.std(resid_new) == pytest.approx(np.std(resid_rec), rel=0.15)
    # beyond the covered poses, within the reach, inside the limits
    ends = r[:, -1]
    dist = _nearest_deg(tree, ends)
    assert (dist > learned["nearest_deg"] - 1e-3).all()
    assert (dist <= learned["reach_deg"] + 1e-3).all()
    assert rig.limits.contains(matrix_to_euler(ends, rig.joint.euler), tol=1e-6).all()
    # the angles and the turned targets agree with the turned rotations
    np.testing.assert_allclose(
        new.q, matrix_to_euler(new.rotation.astype(np.float64), rig.joint.euler), atol=1e-5
    )


def test_fill_reading_equals_the_true_field_plus_its_sources_residual(fill_rows):
    """The fill's construction, row by row: ``y' − f(R') = y − f(R)`` for the source row."""
    rows = fill_rows
    rig = load_rig()
    geom = Geometry.from_rig(rig)
    out, learned = fill.fill_rows(
        rows, geom, rig.limits, rig.joint.euler, 1, np.random.default_rng(1), share=0.1
    )
    new = out.take(np.arange(len(rows), len(out)))
    # the source of each fill row: the train row whose turn it is (same reading residual)
    resid_new = new.field_mT.astype(np.float64) - field_mT(geom, new.rotation.astype(np.float64))
    tr = np.flatnonzero((rows.split == "train") & rows.gt_valid)
    resid_tr = rows.field_mT[tr].astype(np.float64) - field_mT(
        geom, rows.rotation[tr].astype(np.float64)
    )
    tree = cKDTree(resid_tr.reshape(len(tr), -1))
    gap, _ = tree.query(resid_new.reshape(len(new), -1))
    # float32 storage of readings of tens of mT: 1e-5 relative
    assert np.max(gap) < 2e-4 * max(1.0, float(np.abs(rows.field_mT).max()))


def _plan_context(ds, rows, settings, deadline=float("inf"), t0=0.0):  # type: ignore[no-untyped-def]
    """What ``train`` hands a family's fit, as far as the fill's plan reads it."""
    from joint_calib.train.family import FitContext

    return FitContext(
        rows=rows,
        norm=None,  # type: ignore[arg-type]  # the fill's plan reads no normalisation
        sensor_count=ds.sensor_count,
        euler=ds.euler,
        arch={},
        settings=settings,
        deadline=deadline,
        dataset_path=ds.path,
        score_val=lambda m: (float("nan"), float("nan")),
        dataset=ds,
        t0=t0,
    )


def test_fill_stays_off_where_the_physics_model_does_not_beat_knn(fill_ds, fill_rows, monkeypatch):
    from joint_calib.train import baselines
    from joint_calib.train.family import FitContext
    from joint_calib.train.settings import TrainSettings

    real = baselines.fit_baselines

    def knn_unbeatable(rows, budget=None):
        feats, refs = real(rows, budget)
        for b in refs:
            if b.name == "knn":
                b.val_rmse_deg = 1e-6
        return feats, refs

    monkeypatch.setattr(baselines, "fit_baselines", knn_unbeatable)
    ctx = _plan_context(fill_ds, fill_rows, TrainSettings(model="mlp"))
    model, record, _ = fill.plan(ctx)
    assert model is None and not record.used
    assert "does not beat kNN" in record.reason and record.physics_val_rmse_deg > 0
    assert record.line().startswith("physics fill off: the physics model's val error")
    # on: the user's choice, kNN or not
    model, record, _ = fill.plan(
        FitContext(**{**ctx.__dict__, "settings": TrainSettings(model="mlp", physics_fill="on")})
    )
    assert model is not None and record.used


def test_train_records_the_fill_and_off_turns_it_off(fill_ds, tmp_path, monkeypatch):
    from joint_calib.train import training
    from joint_calib.train.training import TrainSettings, train_model

    finish_fits = []
    real = training.fit_baselines
    monkeypatch.setattr(
        training, "fit_baselines", lambda *a, **k: finish_fits.append(1) or real(*a, **k)
    )
    quick = dict(model="mlp", epochs=2, steps_per_epoch=10, seed=0)
    on = train_model(fill_ds, tmp_path / "on", TrainSettings(**quick), progress=False)
    # the finish reuses the baselines the fill fitted to decide: kNN's val figure is the same
    assert not finish_fits
    (knn,) = [b for b in on.metrics["references"]["baselines"] if b["name"] == "knn"]
    assert knn["val_geodesic_rmse_deg"] == pytest.approx(on.config.coverage_fill.knn_val_rmse_deg)
    rec = on.config.coverage_fill
    assert rec is not None and rec.used and rec.mode == "auto"
    assert rec.windows > 0 and rec.window_rows == 1
    assert rec.physics_val_rmse_deg < rec.knn_val_rmse_deg
    assert 0 < rec.nearest_deg < rec.reach_deg
    saved = json.loads((tmp_path / "on" / "config.json").read_text())
    assert saved["coverage_fill"]["windows"] == rec.windows
    off = train_model(
        fill_ds, tmp_path / "off", TrainSettings(**quick, physics_fill="off"), progress=False
    )
    assert off.config.coverage_fill is not None and not off.config.coverage_fill.used
    assert off.config.coverage_fill.reason == "--physics-fill off"


def test_physics_fill_option_is_checked(fill_ds, tmp_path):
    from tests.helpers import run_cli

    r = run_cli("train", fill_ds.path, "--physics-fill", "maybe", "-o", tmp_path / "m")
    assert r.returncode == 2 and "--physics-fill" in r.stderr and "Traceback" not in r.stderr


def test_fill_counts_the_familys_training_items(fill_rows):
    """A DVBF's chunks do not overlap: its fill is a quarter of its chunks, not of its rows."""
    rig = load_rig()
    geom = Geometry.from_rig(rig)
    args = (fill_rows, geom, rig.limits, rig.joint.euler, 16)
    _, by_rows = fill.fill_rows(*args, np.random.default_rng(0))
    _, by_items = fill.fill_rows(*args, np.random.default_rng(0), items=40)
    assert by_items["windows_drawn"] == round(fill.FILL_SHARE * 40)
    assert by_rows["windows_drawn"] > 10 * by_items["windows_drawn"]


def test_fill_gives_way_when_its_physics_fit_outgrows_its_share_of_the_budget(fill_ds, fill_rows):
    import time

    from joint_calib.train.settings import TrainSettings

    now = time.monotonic()
    settings = TrainSettings(model="mlp", max_minutes=0.01)
    # a tenth of half a second is 50 ms: less than any physics fit
    ctx = _plan_context(fill_ds, fill_rows, settings, deadline=now + 0.5, t0=now)
    model, record, baselines = fill.plan(ctx)
    assert model is None and baselines is None and not record.used
    assert "a tenth of the fit's time" in record.reason and "--max-minutes" in record.reason
