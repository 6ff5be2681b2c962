"""The physics model on a joint nobody measured: readings as quantisation intervals, cross-axis
coupling, a nominal layout from ``train --rig``, the fit report, the refusal, and the gauge (the
whole layout turned together with the frames changes no prediction and no bound)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib.calibrate.mounting import (
    ball_frame_turn,
    calibrate_mounting_from_field,
    magnets_turned,
    predicted_field,
)
from joint_calib.errors import DatasetError, RigError
from joint_calib.field import Geometry, field_mT
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_matrix, geodesic_angle_matrix
from joint_calib.train.bound import ReadingNoise, bound_at
from joint_calib.train.data import rows_from_dataset
from joint_calib.train.physics import PhysicsEstimator, data_step, fit_geometry, interval_residual
from tests.helpers import cli
from tests.physics_data import built_off_drawing, make_physics_dataset, smooth_path

LEGACY = load_rig("sim-roboy-legacy")
NOMINAL = Geometry.from_rig(LEGACY)
LSB = LEGACY.magnetic.lsb_mT  # 1.56 mT: the TLV493D's 8-bit read
NOISE = 0.1


def _quantised(geom: Geometry, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rot = euler_to_matrix(smooth_path(n, LEGACY.limits.bounds(), rng), LEGACY.joint.euler)
    y = field_mT(geom, rot) + NOISE * rng.normal(size=(n, geom.sensor_count, 3))
    return rot, np.round(y / LSB) * LSB


def _rms_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(geodesic_angle_matrix(a, b) ** 2))))


# ---- readings that are intervals ------------------------------------------------------------


def test_a_reading_inside_its_step_has_almost_no_residual_and_the_slope_is_exact():
    e = np.linspace(-4, 4, 81)
    r, dr = interval_residual(e, LSB, 0.1 * LSB)
    inside = np.abs(e) <= 0.2 * LSB
    assert np.abs(r[inside]).max() < 0.1  # the interval says nothing more (a point: up to 0.7)
    far = np.abs(e) > 2 * LSB
    np.testing.assert_allclose(np.abs(r[far]), (np.abs(e[far]) - LSB / 2) / (0.1 * LSB), rtol=0.1)
    h = 1e-6
    num = interval_residual(e + h, LSB, 0.1 * LSB)[0] - interval_residual(e - h, LSB, 0.1 * LSB)[0]
    np.testing.assert_allclose(dr, num / (2 * h), atol=1e-5 * np.abs(dr).max())
    # a step of 0 is a point reading
    r0, dr0 = interval_residual(e, 0.0, 0.5)
    np.testing.assert_allclose(r0, e / 0.5)
    np.testing.assert_allclose(dr0, 2.0)


def test_the_step_is_learned_from_the_readings():
    _, y = _quantised(NOMINAL, 2000, 1)
    ok = np.ones(y.shape[:2], dtype=bool)
    np.testing.assert_allclose(data_step(y, ok), LSB, rtol=1e-6)
    raw = y + np.random.default_rng(2).normal(0, 0.3, y.shape)  # not quantised
    assert np.all(data_step(raw, ok) == 0)


def test_a_legacy_joint_built_off_its_drawing_fits_to_its_bound_from_quantised_readings():
    true = built_off_drawing(NOMINAL, np.random.default_rng(3))  # ≤3 mm, ≤5°, ≤2 mT, ±5 %
    rot, y = _quantised(true, 700, 4)
    ok = np.ones(y.shape[:2], dtype=bool)
    sigma = np.full((3, 3), math.hypot(NOISE, LSB / math.sqrt(12)))
    fit = fit_geometry(NOMINAL, rot, y, ok, sigma, step_mT=data_step(y, ok))
    assert fit.theta_std is not None and np.isfinite(fit.theta_std).all()
    names = [p["name"] for p in fit.parameters()]
    assert "sensor2.coupling.yz" in names and "magnet0.position_m.x" in names
    rot_t, y_t = _quantised(true, 600, 5)
    ok_t = np.ones(y_t.shape[:2], dtype=bool)
    b = bound_at(true, rot_t, ReadingNoise.constant(3, NOISE, LSB, "test"))
    bound = math.degrees(math.sqrt(np.mean(b.rms_rad**2)))
    got = PhysicsEstimator.for_rig(LEGACY, fit.geometry, sigma).estimate(y_t, ok_t).rotation
    nominal = PhysicsEstimator.for_rig(LEGACY, NOMINAL, sigma).estimate(y_t, ok_t).rotation
    assert _rms_deg(got, rot_t) < 1.5 * bound
    assert _rms_deg(nominal, rot_t) > 5 * bound


# ---- the gauge ------------------------------------------------------------------------------


def _turned(geom: Geometry, g: np.ndarray) -> Geometry:
    """The whole layout turned by ``g`` about the ball's centre: magnets and sensors together."""
    return geom.replace(
        magnet_position_m=geom.magnet_position_m @ g.T,
        magnet_rotation=g @ geom.magnet_rotation,
        sensor_position_m=geom.sensor_position_m @ g.T,
        sensor_rotation=g @ geom.sensor_rotation,
    )


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_turning_the_layout_with_the_frames_changes_no_prediction_and_no_bound(seed):
    rng = np.random.default_rng(seed)
    geom = built_off_drawing(NOMINAL, rng)
    g = Rotation.random(random_state=rng).as_matrix()
    turned = _turned(geom, g)
    q = rng.uniform(*LEGACY.limits.bounds().T, (40, 3))
    rot = euler_to_matrix(q, LEGACY.joint.euler)
    rot_g = g @ rot @ g.T  # the same poses in the turned frames
    np.testing.assert_allclose(field_mT(turned, rot_g), field_mT(geom, rot), atol=1e-9)
    y = field_mT(geom, rot) + NOISE * rng.normal(size=(40, 3, 3))
    ok = np.ones((40, 3), dtype=bool)
    sigma = np.full((3, 3), 0.3)
    start = rot @ Rotation.from_rotvec(rng.normal(0, 0.05, (40, 3))).as_matrix()
    est = PhysicsEstimator.for_rig(LEGACY, geom, sigma)
    est_g = PhysicsEstimator.for_rig(LEGACY, turned, sigma)
    sol = est.solve(y, ok, start)
    sol_g = est_g.solve(y, ok, g @ start @ g.T)
    np.testing.assert_allclose(sol_g.rotation, g @ sol.rotation @ g.T, atol=1e-6)
    np.testing.assert_allclose(sol_g.std_rad, sol.std_rad, rtol=1e-6)
    noise = ReadingNoise.constant(3, NOISE, LSB, "test")
    np.testing.assert_allclose(
        bound_at(turned, rot_g, noise).rms_rad, bound_at(geom, rot, noise).rms_rad, rtol=1e-6
    )


# ---- the ball's frame when the magnets are not where the drawing puts them --------------------


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_ball_frame_turns_with_the_magnets(seed):
    """R* (the drawing best fitted to the magnets) follows any turn of the magnets: so R*⁻¹·Y,
    what the readings identify, is the same whichever gauge the fit lands in."""
    rng = np.random.default_rng(seed)
    true = built_off_drawing(NOMINAL, rng)
    g = Rotation.random(random_state=rng)
    r_star = ball_frame_turn(NOMINAL, true)
    turned = ball_frame_turn(NOMINAL, magnets_turned(true, g))
    assert np.degrees(((g * r_star).inv() * turned).magnitude()) < 1e-6
    assert np.degrees(ball_frame_turn(NOMINAL, NOMINAL).magnitude()) < 1e-9
    # turned back by R*, the magnets have no common turn left
    back = magnets_turned(true, r_star.inv())
    assert np.degrees(ball_frame_turn(NOMINAL, back).magnitude()) < 1e-6


def test_the_moving_mounting_is_recovered_in_the_ball_frame_best_fitted_to_the_magnets():
    """Magnets moved ≤ 3 mm and turned ≤ 5°, gains and offsets off, unknown X and Y: the field
    fit finds Y in the ball frame the drawing best fits (R*⁻¹·Y_true) within 1°, which the
    readings identify; the raw Y (the gauge wherever the prior left it) is not judged."""
    rng = np.random.default_rng(11)
    true = built_off_drawing(NOMINAL, rng, coupling=0.0)
    x, y = Rotation.random(2, random_state=rng)
    n = 1500
    rot = Rotation.from_matrix(
        euler_to_matrix(smooth_path(n, LEGACY.limits.bounds(), rng), LEGACY.joint.euler)
    )
    rel = x * rot * y
    b = predicted_field(true, x, y, rel) + NOISE * rng.normal(size=(n, 3, 3))
    b = np.floor(b / LSB + 0.5) * LSB
    ok = np.ones((n, 3), dtype=bool)
    ok[:, 2] = False  # the legacy preset's dead sensor
    est = calibrate_mounting_from_field(
        rel.as_quat(), b, ok, NOMINAL, bounds=LEGACY.limits.bounds(),
        noise_floor_mT=LSB / math.sqrt(12), max_samples=1000,
    )  # fmt: skip
    r_true = ball_frame_turn(NOMINAL, true)
    assert est.identified and est.layout_fitted
    assert np.degrees((x.inv() * est.X).magnitude()) < 0.5
    assert np.degrees(((r_true.inv() * y).inv() * est.Y).magnitude()) < 1.0
    assert max(est.mount_moving_std_deg) < 1.0  # the gauge's share is gone from Y's std


# ---- through train ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rigless(tmp_path_factory):
    """A legacy joint built off its drawing, in a dataset that says nothing of its rig."""
    true = built_off_drawing(NOMINAL, np.random.default_rng(6))
    path = tmp_path_factory.mktemp("rigless") / "ds"
    return make_physics_dataset(path, 25, rig=LEGACY, with_rig=False, geometry=true, seed=7)


def test_train_rig_gives_the_nominal_layout_and_the_report_says_what_was_fitted(
    rigless, tmp_path, capsys
):
    out = tmp_path / "m"
    r = cli(capsys, "train", rigless.path, "--model", "physics", "--rig", "sim-roboy-legacy",
            "-o", out)  # fmt: skip
    assert r.code == 0, r.err
    assert "from the nominal layout of --rig sim-roboy-legacy" in r.err
    m = json.loads((out / "metrics.json").read_text())
    rep = m["fit_report"]
    assert rep["layout"].startswith("from the nominal layout of --rig sim-roboy-legacy")
    assert len(rep["sensors"]) == 3 and all(
        s["step_mT"] == pytest.approx(LSB) for s in rep["sensors"]
    )
    assert all(s["over_floor"] < 1.5 for s in rep["sensors"])  # the noise, no misfit left
    assert all(math.isfinite(p["std"]) and p["std"] > 0 for p in rep["parameters"])
    assert len(rep["worst_poses"]) == 5
    bound = m["references"]["bound"]
    assert bound["available"] and "physics fit found" in bound["geometry"]
    assert m["test"]["geodesic_deg"]["rmse"] < 1.5 * bound["rms_deg"]
    assert m["standing"]["beats"]["knn"]
    # evaluate's bound row names the layout it used: the model's fitted geometry
    r = cli(capsys, "evaluate", out, rigless.path, "--json", "--events", "0", "--no-speed")
    assert r.code == 0, r.err
    assert (
        f"the geometry {out}'s physics fit found"
        in json.loads(r.out)["references"]["bound"]["geometry"]
    )
    # and bound maps it, the dataset's poses included; a model that fits no geometry is one line
    r = cli(capsys, "bound", rigless.path, "--model", out, "--json", "--grid-deg", "12")
    assert r.code == 0, r.err
    res = json.loads(r.out)
    assert res["layout"] == f"the geometry {out}'s physics fit found"
    assert res["dataset"]["rms_deg"] == pytest.approx(bound["rms_deg"], rel=1e-6)
    r = cli(capsys, "bound", "--model", rigless.path)
    assert r.code == 2


def test_rig_errors_name_options_that_exist(rigless, tmp_path, capsys):
    r = cli(capsys, "train", rigless.path, "--model", "mlp", "--rig", "sim-roboy-legacy",
            "-o", tmp_path / "m")  # fmt: skip
    assert r.code == 2 and "--rig applies to --model physics or" in r.error_line
    r = cli(capsys, "train", rigless.path, "--model", "physics", "--rig", "no-such-rig",
            "-o", tmp_path / "m")  # fmt: skip
    assert r.code == 2 and "no such rig file" in r.error_line
    r = cli(capsys, "train", rigless.path, "--model", "physics", "--rig", "sim-shoulder-left",
            "-o", tmp_path / "m")  # fmt: skip
    assert r.code == 2 and "has 4 sensors but the data has 3" in r.error_line
    assert "give --rig a rig" in r.error_line  # the option it names exists
    assert not (tmp_path / "m").exists()


def test_a_model_no_better_than_the_train_mean_is_refused_in_one_line(rigless):
    from joint_calib.train.physics_family import refuse_if_useless

    rows = rows_from_dataset(rigless)
    refuse_if_useless(rows, 1.0, rigless.path, "a note")  # better than the mean: kept
    with pytest.raises(DatasetError) as exc:
        refuse_if_useless(rows, 90.0, rigless.path, "a note")
    msg = str(exc.value)
    assert "cannot be fitted here" in msg and "train mean" in msg and "\n" not in msg


def test_a_rig_without_a_layout_is_one_line(rigless, tmp_path):
    from joint_calib.train.physics_family import nominal_layout

    path = "robot-shoulder-left"  # the real robot's rig: hardware, no simulator twin
    with pytest.raises(RigError) as exc:
        nominal_layout(rigless, path, 3)
    assert "has no [sim] table" in str(exc.value) and "leave --rig out" in str(exc.value)


# ---- no layout at all, a tracker's frame --------------------------------------------------------


def _in_tracker_frame(geom: Geometry, x: np.ndarray, y: np.ndarray) -> Geometry:
    """The layout as the trackers see it: sensors in the base tracker's frame (turned by ``x``),
    magnets in the moving tracker's (by ``y⁻¹``): it reads at ``x R y`` what ``geom`` reads at
    the joint's ``R``."""
    return magnets_turned(
        geom.replace(
            sensor_position_m=geom.sensor_position_m @ x.T,
            sensor_rotation=x @ geom.sensor_rotation,
        ),
        Rotation.from_matrix(y.T),
    )


def test_in_a_tracker_frame_the_train_poses_are_the_start_table():
    """Ground truth a tracker's pose (``X R Y``): the angles' box covers nearly all of SO(3),
    where a layout's field repeats itself (two live 8-bit sensors). The model whose start table
    is the train poses finds the unseen rows, the box's table many wrong poses; the table is
    part of the model's state and comes back from it."""
    from joint_calib.train.physics_family import PHYSICS, PhysicsModel

    rng = np.random.default_rng(12)
    true = built_off_drawing(NOMINAL, rng)
    x, y = Rotation.random(2, random_state=rng).as_matrix()
    seen = _in_tracker_frame(true, x, y)
    euler = LEGACY.joint.euler

    def session(n: int) -> tuple[np.ndarray, np.ndarray]:
        r = euler_to_matrix(smooth_path(n, LEGACY.limits.bounds(), rng), euler)
        np.testing.assert_allclose(field_mT(seen, x @ r @ y), field_mT(true, r), atol=1e-9)
        b = field_mT(true, r) + NOISE * rng.normal(size=(n, 3, 3))
        return x @ r @ y, np.round(b / LSB) * LSB

    rot_tr, _ = session(3000)
    rot, b = session(400)
    from joint_calib.rotations import matrix_to_euler

    q_tr = matrix_to_euler(rot_tr, euler)
    box = np.stack([q_tr.min(axis=0), q_tr.max(axis=0)], axis=1)
    sigma = np.full((3, 3), math.hypot(NOISE, LSB / math.sqrt(12)))
    model = PhysicsModel(seen, sigma, euler, box, q_tr)
    ok = np.ones((400, 3), dtype=bool)
    ok[:, 2] = False  # the legacy preset's dead sensor
    got = model.solve_rows(b, ok, np.zeros(400, dtype=int)).rotation
    err = np.degrees(geodesic_angle_matrix(got, rot))
    assert np.sqrt(np.mean(err**2)) < 4.0 and np.median(err) < 2.0  # two 8-bit sensors
    # the same layout from the box's table: wrong poses that fit as well
    in_box = PhysicsModel(seen, sigma, euler, box).solve_rows(b, ok, np.zeros(400, dtype=int))
    assert _rms_deg(in_box.rotation, rot) > 3 * np.sqrt(np.mean(err**2))
    state = PHYSICS.state(model)
    np.testing.assert_array_equal(state["start_table_q"], q_tr)
    back = PHYSICS.from_state(3, None, PHYSICS.arch({}), state)
    np.testing.assert_allclose(back.solve_rows(b, ok, np.zeros(400, dtype=int)).rotation, got)
    del state["start_table_q"]  # a model directory from before: the limits' box, as it was
    assert PHYSICS.from_state(3, None, PHYSICS.arch({}), state).estimator.poses is None


def test_a_row_with_one_usable_sensor_takes_the_train_pose_nearest_the_last_well_posed_one():
    """Three 8-bit readings for three angles, through a layout that is not quite the joint's
    (the nominal one, the joint built off its drawing): the exact fits of a row with one sensor
    scatter. With the train poses as the table, such a row takes the one of its reading's
    nearest train poses that is nearest the run's last estimate from two sensors (std ∞: the
    reading alone does not identify it), which over four joints errs less than the row's own
    fit from the table."""
    from joint_calib.rotations import matrix_to_euler
    from joint_calib.train.physics_family import PhysicsModel

    euler = LEGACY.joint.euler
    sigma = np.full((3, 3), math.hypot(NOISE, LSB / math.sqrt(12)))
    alone = slice(200, 260)
    kept, own = [], []
    for seed in range(4):
        true = built_off_drawing(NOMINAL, np.random.default_rng(100 + seed))
        train, _ = _quantised(true, 4000, 10 + seed)
        model = PhysicsModel(NOMINAL, sigma, euler, LEGACY.limits.bounds(),
                             matrix_to_euler(train, euler))  # fmt: skip
        rot, y = _quantised(true, 600, 20 + seed)
        ok = np.ones((600, 3), dtype=bool)
        ok[:, 2] = False  # the legacy preset's dead sensor
        ok[alone, 1] = False  # and one flagged for a second: sensor 0 alone
        sol = model.solve_rows(y, ok, np.zeros(600, dtype=int))
        fit = model.estimator.solve_robust(y, ok)
        kept.append(geodesic_angle_matrix(sol.rotation[alone], rot[alone]))
        own.append(geodesic_angle_matrix(fit.rotation[alone], rot[alone]))
        assert np.isinf(sol.std_rad[alone]).all() and np.isfinite(sol.std_rad[:200]).all()
    rms = [float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for e in (kept, own)]
    assert rms[0] < 0.6 * rms[1]
    # a new run has no well-posed row before it: its rows with one sensor keep their own fit
    runs = np.r_[np.zeros(230, dtype=int), np.ones(370, dtype=int)]
    split = model.solve_rows(y, ok, runs)
    np.testing.assert_allclose(split.rotation[230:260], fit.rotation[230:260])
    np.testing.assert_allclose(split.rotation[200:230], sol.rotation[200:230])
    # the limits' box as the table (a layout in the joint's frame): every row its own fit
    boxed = PhysicsModel(NOMINAL, sigma, euler, LEGACY.limits.bounds())
    np.testing.assert_allclose(
        boxed.solve_rows(y, ok, np.zeros(600, dtype=int)).rotation[alone],
        boxed.estimator.solve_robust(y, ok).rotation[alone],
    )


def test_a_physics_model_kNN_beats_on_val_is_refused_in_one_line(rigless, monkeypatch):
    from joint_calib.train import physics_family
    from joint_calib.train.physics_family import refuse_if_knn_does_better

    rows = rows_from_dataset(rigless)
    refuse_if_knn_does_better(rows, 0.01, rigless.path, "a note")  # better than kNN: kept
    with pytest.raises(DatasetError) as exc:
        refuse_if_knn_does_better(rows, 80.0, rigless.path, "a note")
    msg = str(exc.value)
    assert "cannot be fitted here" in msg and "kNN" in msg and "\n" not in msg
    assert "found only roughly" in msg  # this joint moves
    monkeypatch.setattr(physics_family, "BARELY_MOVES_DEG", 1e3)
    with pytest.raises(DatasetError) as exc:
        refuse_if_knn_does_better(rows, 80.0, rigless.path, "a note")
    assert "the joint barely moves" in str(exc.value)
