"""The field model's functional path and Jacobians, the geometry fit, the per-reading inversion
and the physics model family (train, evaluate, predict, stream) on data whose truth is known."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib import field as fm
from joint_calib.field import Geometry, field_jacobian, field_mT, magnet_terms
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_matrix, geodesic_angle_matrix
from joint_calib.train.bound import ReadingNoise, bound_at
from joint_calib.train.data import rows_from_dataset, stream_ids
from joint_calib.train.inference import predict_rows
from joint_calib.train.model_dir import load_model
from joint_calib.train.physics import Layout, PhysicsEstimator, fit_geometry, parameter_jacobian
from joint_calib.train.streaming import JointEstimator
from tests.helpers import cli, magpylib_objects_field_mT
from tests.physics_data import make_physics_dataset, perturbed, smooth_path

RIG = load_rig()
NOMINAL = Geometry.from_rig(RIG)
SIGMA = math.hypot(0.1, RIG.magnetic.lsb_mT / math.sqrt(12))


def _poses(n: int, seed: int, margin: float = 0.0) -> np.ndarray:
    box = RIG.limits.bounds() + np.array([-margin, margin])
    return np.random.default_rng(seed).uniform(box[:, 0], box[:, 1], (n, 3))


def _rms_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(geodesic_angle_matrix(a, b) ** 2))))


# ---- the field model ----------------------------------------------------------------------------


def test_functional_field_equals_magpylib_objects_and_applies_gains_and_offsets():
    q = _poses(300, 0)
    rot = euler_to_matrix(q, RIG.joint.euler)
    objects = magpylib_objects_field_mT(RIG, Rotation.from_matrix(rot))
    assert np.ptp(objects) > 20  # many different readings
    np.testing.assert_allclose(field_mT(NOMINAL, rot), objects, atol=1e-9)
    gain = np.random.default_rng(1).uniform(0.9, 1.1, (4, 3))
    offset = np.random.default_rng(2).uniform(-2, 2, (4, 3))
    tuned = NOMINAL.replace(sensor_gain=gain, sensor_offset_mT=offset)
    np.testing.assert_allclose(field_mT(tuned, rot), gain * objects + offset, atol=1e-9)
    assert field_mT(NOMINAL, np.zeros((0, 3, 3))).shape == (0, 4, 3)


def test_gradient_is_curl_and_divergence_free_and_does_not_depend_on_the_step(monkeypatch):
    rot = euler_to_matrix(_poses(100, 3), RIG.joint.euler)
    g = magnet_terms(NOMINAL, rot, gradient=True).grad
    scale = np.abs(g).max()
    # outside the magnets B is a potential field: its gradient is symmetric (curl 0), traceless
    assert np.abs(np.trace(g, axis1=-2, axis2=-1)).max() < 1e-6 * scale
    assert np.abs(g - np.swapaxes(g, -1, -2)).max() < 1e-6 * scale
    monkeypatch.setattr(fm, "GRADIENT_STEP_M", fm.GRADIENT_STEP_M / 10)
    g_fine = magnet_terms(NOMINAL, rot, gradient=True).grad
    assert np.abs(g_fine - g).max() < 1e-5 * scale


def test_rotation_jacobian_matches_finite_turns_of_the_ball():
    rot = euler_to_matrix(_poses(50, 4, margin=0.3), RIG.joint.euler)
    _, jac = field_jacobian(NOMINAL, rot)
    h = 1e-6
    for k in range(3):
        turn = Rotation.from_rotvec(h * np.eye(3)[k]).as_matrix()
        num = (field_mT(NOMINAL, rot @ turn) - field_mT(NOMINAL, rot @ turn.T)) / (2 * h)
        np.testing.assert_allclose(jac[..., k], num, atol=1e-6 * np.abs(num).max())


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_parameter_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    layout = Layout(NOMINAL.magnet_count, NOMINAL.sensor_count)
    theta = rng.normal(size=layout.size)
    rot = euler_to_matrix(_poses(8, seed), RIG.joint.euler)
    geom = layout.apply(NOMINAL, theta)
    terms = magnet_terms(geom, rot, gradient=True)
    strength = 1 + layout.split(theta)["magnet_strength"]
    jac = parameter_jacobian(geom, rot, terms, layout, theta, strength)
    h = 1e-5
    for k in rng.choice(layout.size, 12, replace=False):
        e = np.zeros(layout.size)
        e[k] = h
        num = (
            field_mT(layout.apply(NOMINAL, theta + e), rot)
            - field_mT(layout.apply(NOMINAL, theta - e), rot)
        ) / (2 * h)
        np.testing.assert_allclose(jac[..., k], num, atol=1e-5 * max(np.abs(num).max(), 1e-3))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_closed_form_reading_field_equals_the_batch_field_and_its_jacobian(seed):
    """The streaming path's field (its gradient in closed form) is the batch path's (magpylib's
    core, a central-difference gradient), on a fitted-looking geometry: gains, couplings,
    offsets, magnets and sensors off their drawing, poses beyond the limits."""
    from joint_calib.train.physics import ReadingField

    rng = np.random.default_rng(seed)
    layout = Layout(NOMINAL.magnet_count, NOMINAL.sensor_count)
    geom = layout.apply(NOMINAL, rng.normal(size=layout.size))
    rot = euler_to_matrix(_poses(60, seed + 30, margin=0.4), RIG.joint.euler)
    f_ref, j_ref = field_jacobian(geom, rot)
    model = ReadingField(geom)
    got = [model(r) for r in rot]
    f, j = np.array([g[0] for g in got]), np.array([g[1] for g in got])
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-10 * np.abs(f_ref).max())
    # the reference's gradient is a central difference: ~1e-8 relative (GRADIENT_STEP_M)
    np.testing.assert_allclose(j, j_ref, rtol=0, atol=1e-6 * np.abs(j_ref).max())
    # and the closed form matches finite turns of the ball itself
    h = 1e-6
    for k in range(3):
        turn = Rotation.from_rotvec(h * np.eye(3)[k]).as_matrix()
        num = np.array([(model(r @ turn)[0] - model(r @ turn.T)[0]) / (2 * h) for r in rot[:10]])
        np.testing.assert_allclose(j[:10, ..., k], num, atol=1e-6 * np.abs(num).max())


def _stream(est: JointEstimator, y: np.ndarray, ok: np.ndarray) -> np.ndarray:
    return np.array([est.update(y[i], ok[i]).rotation for i in range(len(y))])


def test_streaming_tracks_with_a_few_steps_agrees_with_the_full_fit_and_refits_after_a_reset():
    """On a smooth trajectory every reading after the first is answered by the tracked
    Gauss–Newton steps, each the batch path's full fit (what evaluate runs) far inside the
    noise; a reset and a jump go to the full fit, which gives the batch path's answer there too;
    an unflagged faulty sensor is left out as the batch path leaves it out."""
    from joint_calib.train.model_config import ModelConfig
    from joint_calib.train.physics_family import PhysicsModel

    rng = np.random.default_rng(40)
    true = perturbed(NOMINAL, rng, scale=0.5)
    q = smooth_path(600, RIG.limits.bounds(), rng)
    rot, y = _readings(true, q, 41)
    ok = np.ones(y.shape[:2], dtype=bool)
    model = PhysicsModel(true, np.full((4, 3), SIGMA), RIG.joint.euler, RIG.limits.bounds())
    config = ModelConfig.model_construct(sensor_count=4, euler=RIG.joint.euler, model="physics")
    est = JointEstimator(model, config)
    engine = est._engine
    got = _stream(est, y, ok)
    batch = model.solve_rows(y, ok, np.zeros(len(y), int)).rotation
    noise = np.median(geodesic_angle_matrix(batch, rot))
    agree = geodesic_angle_matrix(got, batch)
    assert agree.max() < 1e-3 * noise  # the same estimates, not merely as good ones
    assert engine.full_fits == 1 and engine.fast_fits == len(y) - 1  # the first reading only
    # after a reset the next reading is a full fit (from the start table), and agrees
    est.reset()
    again = est.update(y[300], ok[300]).rotation
    assert engine.full_fits == 2
    assert geodesic_angle_matrix(again[None], batch[300:301])[0] < 1e-3 * noise
    # a jump (a reading from elsewhere on the path): the same answer as the batch path's
    jump = est.update(y[10], ok[10]).rotation
    assert geodesic_angle_matrix(jump[None], batch[10:11])[0] < 1e-3 * noise
    # two sensors off: no fit without one sensor is good either, so the full fit runs
    fits_before = engine.full_fits
    two_off = y[11].copy()
    two_off[1:3] += 20.0
    assert est.update(two_off, ok[11]).finite and engine.full_fits == fits_before + 1
    est.update(y[10], ok[10])
    # an unflagged sensor off by 20 mT for a stretch: each reading leaves it out, as the batch
    # path does, by the tracked steps without each sensor (no full fit per reading)
    bad = y[11:40].copy()
    bad[5:15, 2] += 20.0 / math.sqrt(3)
    fits_before = engine.full_fits
    spiked = _stream(est, bad, ok[11:40])
    assert engine.full_fits == fits_before
    robust = model.estimator.solve_robust(bad[5:15], ok[11:21]).rotation
    assert geodesic_angle_matrix(spiked[5:15], robust).max() < 1e-3 * noise
    assert np.median(geodesic_angle_matrix(spiked[5:15], rot[16:26])) < 3 * noise
    # and the readings after it are tracked again
    assert geodesic_angle_matrix(spiked[15:], batch[26:40]).max() < 1e-3 * noise


def test_a_physics_fit_that_is_not_finite_is_reported_never_a_rotation():
    """A geometry whose field overflows: the estimator says the output is not a number."""
    from joint_calib.train.model_config import ModelConfig
    from joint_calib.train.physics_family import PhysicsModel

    huge = NOMINAL.replace(magnet_polarization_T=NOMINAL.magnet_polarization_T * 1e308)
    model = PhysicsModel(huge, np.full((4, 3), SIGMA), RIG.joint.euler, RIG.limits.bounds())
    config = ModelConfig.model_construct(sensor_count=4, euler=RIG.joint.euler, model="physics")
    est = JointEstimator(model, config)
    _, y = _readings(NOMINAL, _poses(3, 50), 51)
    for i in range(3):
        e = est.update(y[i], np.ones(4, dtype=bool))
        assert not e.finite and np.isnan(e.q).all() and np.isnan(e.rotation).all()
    # the same estimator on a sane geometry answers finite estimates
    sane = PhysicsModel(NOMINAL, np.full((4, 3), SIGMA), RIG.joint.euler, RIG.limits.bounds())
    e = JointEstimator(sane, config).update(y[0], np.ones(4, dtype=bool))
    assert e.finite and np.isfinite(e.q).all()


# ---- the geometry fit and the inversion ---------------------------------------------------------


def _readings(geom: Geometry, q: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rot = euler_to_matrix(q, RIG.joint.euler)
    rng = np.random.default_rng(seed)
    return rot, field_mT(geom, rot) + SIGMA * rng.normal(size=(len(q), geom.sensor_count, 3))


def test_a_few_seconds_of_data_recover_a_joint_built_off_its_drawing():
    rng = np.random.default_rng(5)
    true = perturbed(NOMINAL, rng)  # every magnet and sensor off by about its tolerance
    # 10 s of motion at 65 Hz
    q_fit = smooth_path(650, RIG.limits.bounds(), rng)
    rot_fit, y_fit = _readings(true, q_fit, 6)
    ok = np.ones(y_fit.shape[:2], dtype=bool)
    sigma = np.full((4, 3), SIGMA)
    fit = fit_geometry(NOMINAL, rot_fit, y_fit, ok, sigma)
    assert fit.residual_std_mT.mean() < 1.15 * SIGMA  # the noise, no misfit left
    assert fit.nominal_residual_std_mT.mean() > 10 * SIGMA  # the drawing is far off

    q_test = _poses(800, 7)
    rot_test, y_test = _readings(true, q_test, 8)
    ok_test = np.ones((len(q_test), 4), dtype=bool)
    bound = bound_at(true, rot_test, ReadingNoise.constant(4, SIGMA, 0.0, "test"))
    bound_rms = math.degrees(math.sqrt(np.mean(bound.rms_rad**2)))
    fitted = PhysicsEstimator.for_rig(RIG, fit.geometry, sigma).estimate(y_test, ok_test)
    nominal = PhysicsEstimator.for_rig(RIG, NOMINAL, sigma).estimate(y_test, ok_test)
    assert _rms_deg(fitted.rotation, rot_test) < 1.2 * bound_rms
    assert _rms_deg(nominal.rotation, rot_test) > 5 * bound_rms
    # the reported covariance is the bound at the estimate
    std = math.degrees(math.sqrt(np.mean(fitted.std_rad**2)))
    assert std == pytest.approx(bound_rms, rel=0.1)


def test_the_physics_model_extrapolates_to_poses_it_was_not_fitted_on():
    rng = np.random.default_rng(9)
    true = perturbed(NOMINAL, rng, scale=0.5)
    q = _poses(3000, 10, margin=0.25)
    inside = q[:, 2] > np.median(q[:, 2])  # fit on one half of q2, test on the other
    rot, y = _readings(true, q, 11)
    ok = np.ones(y.shape[:2], dtype=bool)
    sigma = np.full((4, 3), SIGMA)
    fit = fit_geometry(NOMINAL, rot[inside][:1000], y[inside][:1000], ok[:1000], sigma)
    est = PhysicsEstimator.for_rig(RIG, fit.geometry, sigma)
    held_in = np.flatnonzero(inside)[1000:1800]
    out = np.flatnonzero(~inside)[:800]
    err_in = _rms_deg(est.estimate(y[held_in], ok[held_in]).rotation, rot[held_in])
    err_out = _rms_deg(est.estimate(y[out], ok[out]).rotation, rot[out])
    assert err_out < 2 * err_in


def test_one_unflagged_faulty_sensor_is_left_out_of_the_estimate():
    q = _poses(300, 12)
    rot, y = _readings(NOMINAL, q, 13)
    ok = np.ones(y.shape[:2], dtype=bool)
    bad = y.copy()
    bad[:, 2] += 20.0 / math.sqrt(3)  # a 20 mT jump on sensor 2, not flagged
    est = PhysicsEstimator.for_rig(RIG, NOMINAL, np.full((4, 3), SIGMA))
    clean_err = _rms_deg(est.estimate(y, ok).rotation, rot)
    robust = est.estimate(bad, ok)
    assert _rms_deg(robust.rotation, rot) < 2 * clean_err
    assert _rms_deg(est.solve(bad, ok).rotation, rot) > 10 * clean_err  # without leaving it out
    # flagging a sensor is the same as leaving it out
    flagged = ok.copy()
    flagged[:, 2] = False
    assert _rms_deg(est.estimate(bad, flagged).rotation, rot) < 2 * clean_err


# ---- the family through the commands ------------------------------------------------------------


@pytest.fixture(scope="module")
def phys_ds(tmp_path_factory):
    true = perturbed(NOMINAL, np.random.default_rng(14), scale=0.7)
    return make_physics_dataset(
        tmp_path_factory.mktemp("phys") / "ds", seconds=90, geometry=true, seed=15
    )


@pytest.fixture(scope="module")
def phys_model(phys_ds, tmp_path_factory):
    from joint_calib.train.training import TrainSettings, train_model

    out = tmp_path_factory.mktemp("pm") / "physics"
    settings = TrainSettings(model="physics", arch={"fit_seconds": 10.0})
    return out, train_model(phys_ds, out, settings, progress=False)


def test_physics_trains_on_seconds_and_beats_every_baseline(phys_model, phys_ds):
    out, result = phys_model
    m = result.metrics
    fit = result.config.geometry_fit
    assert fit is not None and fit.readings <= 10 * 65 + 1 and fit.span_s <= 10.0
    refs = m["references"]
    bound = refs["bound"]["rms_deg"]
    assert m["test"]["geodesic_deg"]["rmse"] < 1.5 * bound
    assert all(m["standing"]["beats"].values()) and set(m["standing"]["beats"]) == {
        "train-mean",
        "ridge",
        "knn",
    }
    assert m["standing"]["over_bound"] == pytest.approx(m["test"]["geodesic_deg"]["rmse"] / bound)


def test_physics_streams_what_the_batch_path_predicts_and_reloads(phys_model, phys_ds):
    out, _ = phys_model
    model, config = load_model(out)
    rows = rows_from_dataset(phys_ds).take(np.arange(300))
    ok = rows.ok.copy()
    ok[100:104] = False  # a reading without any usable sensor holds the last estimate
    rows = rows.with_field(rows.field_mT, ok)
    est = JointEstimator(model, config)
    got = [est.update(rows.field_mT[i], rows.ok[i], rows.target[i]) for i in range(len(rows))]
    batch = predict_rows(model, rows, stream_ids(rows.episode, rows.frame))
    np.testing.assert_allclose(np.array([g.rotation for g in got]), batch.rotation, atol=1e-6)
    std = np.array([g.std for g in got])
    assert np.isinf(std[100:104]).all() and np.isinf(batch.std[100:104]).all()
    # the streamed std is taken at the last (linearised, < 1e-4 rad) step: 1e-4 relative apart
    np.testing.assert_allclose(std[:100], batch.std[:100], rtol=1e-3)
    assert 0 < np.median(std[:100]) < math.radians(1)


def test_physics_through_the_command_line(phys_model, phys_ds, tmp_path, capsys):
    out, _ = phys_model
    r = cli(capsys, "evaluate", out, phys_ds.path, "--json", "--events", "3", "--no-speed")
    assert r.code == 0, r.err
    res = json.loads(r.out)
    names = [b["name"] for b in res["references"]["baselines"]]
    assert names == ["train-mean", "ridge", "knn"]
    assert res["references"]["bound"]["available"]
    assert res["models"][0]["standing"]["beats"]["knn"]
    r = cli(capsys, "predict", out, phys_ds.path, "-o", tmp_path / "p.parquet")
    assert r.code == 0, r.err
    r = cli(capsys, "predict", out, "--export", "onnx", "--export-path", tmp_path / "m.onnx")
    assert r.code == 2 and "physics has no onnx export" in r.error_line


def test_without_a_layout_the_fit_starts_from_the_data_and_finds_the_joint():
    """No rig, no --rig: random starts (their sensor frames solved linearly) and the shipped
    designs' layouts, each fitted; the best explains the readings to their noise."""
    from joint_calib.train.physics_init import fit_from_data, shipped_starts

    legacy = load_rig("sim-roboy-legacy")
    true = perturbed(Geometry.from_rig(legacy), np.random.default_rng(20), scale=0.7)
    rng = np.random.default_rng(21)
    rot = euler_to_matrix(smooth_path(250, legacy.limits.bounds(), rng), legacy.joint.euler)
    y = field_mT(true, rot) + SIGMA * rng.normal(size=(250, 3, 3))
    ok = np.ones((250, 3), dtype=bool)
    starts = shipped_starts(3)
    labels = [label for _, label in starts]
    assert "sim-roboy-legacy's layout, sensors [0, 1, 2]" in labels
    assert "sim-shoulder-left's layout, sensors [0, 1, 3]" in labels  # a subset of a design
    assert all(g.sensor_count == 3 for g, _ in starts)
    sigma = np.full((3, 3), SIGMA)
    fits = fit_from_data(rot, y, ok, sigma, None, draws=3, keep=1, evaluations=20, seed=0,
                         extra=starts[:1])  # fmt: skip
    assert len(fits) == 3 + 1  # one random start per magnet count, and the design
    (best, start), *others = fits
    assert start.label == labels[0]  # chosen by its cost, not by its name
    assert best.residual_std_mT.mean() < 3 * SIGMA
    assert all(best.residual_std_mT.mean() < 0.5 * f.residual_std_mT.mean() for f, _ in others)


@pytest.mark.parametrize("base", ["mlp", "lstm", "dvbf"])
def test_a_network_on_the_physics_prior_is_never_worse_on_val_and_streams(base, phys_ds, tmp_path):
    from joint_calib.train.training import TrainSettings, train_model

    out = tmp_path / base
    settings = TrainSettings(model=f"{base}+physics", max_minutes=0.2, seed=1)
    result = train_model(phys_ds, out, settings, progress=False)
    prior = result.config.prior
    assert prior is not None
    assert result.metrics["val"]["geodesic_deg"]["rmse"] <= prior.physics_val_geodesic_rmse_deg * (
        1 + 1e-9
    )
    model, config = load_model(out)
    assert model.use_net == prior.network_kept
    rows = rows_from_dataset(phys_ds).take(np.arange(120))
    est = JointEstimator(model, config)
    got = np.array([est.update(rows.field_mT[i], rows.ok[i], rows.target[i]).rotation
                    for i in range(len(rows))])  # fmt: skip
    batch = predict_rows(model, rows, stream_ids(rows.episode, rows.frame))
    np.testing.assert_allclose(got, batch.rotation, atol=1e-5)
    # a switched-off network answers with the physics estimate itself
    model.use_net = False
    alone = predict_rows(model, rows, stream_ids(rows.episode, rows.frame))
    phys = predict_rows(model.physics, rows, stream_ids(rows.episode, rows.frame))
    np.testing.assert_allclose(alone.rotation, phys.rotation, atol=1e-12)
