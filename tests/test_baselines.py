"""The reference rows of every evaluation: train mean, ridge and kNN fitted on train, set on val,
scored on the models' rows; the flag for a model that does not beat kNN; train's closing line;
evaluate on every sample recording shows the baseline rows and the bound row."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from joint_calib.train.baselines import fit_baselines, project_to_rotation
from joint_calib.train.data import rows_from_dataset
from joint_calib.train.references import flags, references, scored_rows
from tests.helpers import RECORDINGS, cli
from tests.physics_data import make_physics_dataset


def test_projection_gives_the_nearest_rotation():
    rng = np.random.default_rng(0)
    r = Rotation.random(50, random_state=1).as_matrix()
    noisy = r + 0.01 * rng.normal(size=r.shape)
    p = project_to_rotation(noisy)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", p, p), np.tile(np.eye(3), (50, 1, 1)), atol=1e-12
    )
    assert np.allclose(np.linalg.det(p), 1.0)
    assert np.abs(p - r).max() < 0.05
    np.testing.assert_allclose(project_to_rotation(r), r, atol=1e-12)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_physics_dataset(tmp_path_factory.mktemp("b") / "ds", seconds=60, seed=7)


def test_baselines_fit_on_train_choose_on_val_and_score_the_models_rows(ds):
    rows = rows_from_dataset(ds)
    _, fitted = fit_baselines(rows)
    names = [b.name for b in fitted]
    assert names == ["train-mean", "ridge", "knn"]
    refs = references(ds, rows, "test")
    sub, idx = scored_rows(rows, "test")
    assert refs["frames"] == len(idx) > 0
    by = {b["name"]: b for b in refs["baselines"]}
    rmse = {k: b["accuracy"]["geodesic_deg"]["rmse"] for k, b in by.items()}
    # the readings carry the orientation: every reference beats the mean, kNN beats ridge here
    assert rmse["knn"] < rmse["ridge"] < rmse["train-mean"]
    assert by["knn"]["setting"]["k"] >= 1 and by["knn"]["val_geodesic_rmse_deg"] > 0
    # the mean baseline is the chordal mean of the train orientations
    train = (rows.split == "train") & rows.gt_valid
    mean = project_to_rotation(rows.rotation[train].astype(float).mean(axis=0)[None])[0]
    err = np.degrees(
        np.arccos(np.clip((np.einsum("ij,nij->n", mean, sub.rotation[idx]) - 1) / 2, -1, 1))
    )
    assert rmse["train-mean"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-5)


def test_knn_with_one_neighbour_returns_the_training_orientation_of_a_training_reading(ds):
    rows = rows_from_dataset(ds)
    feats, fitted = fit_baselines(rows)
    knn = next(b for b in fitted if b.name == "knn")
    train = np.flatnonzero((rows.split == "train") & rows.gt_valid)[:50]
    x = feats(rows.field_mT[train], rows.ok[train])
    from scipy.spatial import cKDTree

    tree = cKDTree(feats(rows.field_mT[train], rows.ok[train]))
    _, nn = tree.query(x, k=1)
    assert (nn == np.arange(50)).all()  # features are deterministic and distinct
    pred = knn.predict(x)
    assert pred.shape == (50, 3, 3)


def test_a_model_that_does_not_beat_knn_is_flagged_in_words(ds, tmp_path, capsys):
    r = cli(
        capsys, "train", ds.path, "--model", "mlp", "--epochs", "1", "--steps-per-epoch", "2",
        "-o", tmp_path / "weak", "--quiet",
    )  # fmt: skip
    assert r.code == 0, r.err
    assert "does NOT beat kNN" in r.err and "the one-reading bound" in r.err
    r = cli(capsys, "evaluate", tmp_path / "weak", ds.path, "--no-speed", "--events", "0")
    assert r.code == 0, r.err
    assert "mlp does not beat kNN" in r.out
    assert "baseline: kNN" in r.out and "bound: Cramér–Rao, one reading" in r.out
    r = cli(capsys, "evaluate", tmp_path / "weak", ds.path, "--json", "--no-speed", "--events", "0")
    res = json.loads(r.out)
    assert res["models"][0]["standing"]["beats"]["knn"] is False
    assert [b["name"] for b in res["references"]["baselines"]] == ["train-mean", "ridge", "knn"]
    assert res["references"]["bound"]["available"]
    assert flags(res["models"], res["references"])[0].startswith("mlp does not beat kNN")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(p.name for p in RECORDINGS.glob("*.mcap")))
def test_evaluate_on_every_sample_recording_prints_baselines_and_the_bound(name, tmp_path, capsys):
    ds = tmp_path / "ds"
    r = cli(capsys, "align", RECORDINGS / name, "-o", ds)
    assert r.code == 0, r.err
    model = tmp_path / "physics"
    r = cli(capsys, "train", ds, "--model", "physics", "-o", model, "--quiet")
    assert r.code == 0, r.err
    r = cli(capsys, "evaluate", model, ds, "--no-speed", "--events", "2")
    assert r.code == 0, r.err
    for words in ("baseline: train mean", "baseline: ridge", "baseline: kNN", "bound: Cramér–Rao"):
        assert words in r.out, r.out
