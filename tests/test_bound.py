"""The Cramér–Rao bound: checked by a Monte Carlo of the physics estimator, its scaling with the
noise, flagged sensors, and the ``joint-calib bound`` command (map, dataset poses, design use)."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib.calibrate.mounting import magnets_turned, predicted_field
from joint_calib.field import Geometry, field_mT
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_matrix, geodesic_angle_matrix
from joint_calib.train.bound import ReadingNoise, bound_at, limits_grid
from joint_calib.train.physics import PhysicsEstimator
from tests.helpers import cli
from tests.physics_data import make_physics_dataset

RIG = load_rig()
GEOM = Geometry.from_rig(RIG)
NOISE = ReadingNoise.from_rig(RIG)


def _poses(n: int, seed: int) -> np.ndarray:
    q = limits_grid(RIG, math.radians(8))
    return q[np.random.default_rng(seed).choice(len(q), n, replace=False)]


def _monte_carlo_rms_deg(rot: np.ndarray, sigma: float, draws: int, seed: int) -> np.ndarray:
    """Per pose: the physics estimator's RMS error over noise-only perturbations of its reading
    (true geometry, started at the truth: the estimator's own spread, not its start)."""
    rng = np.random.default_rng(seed)
    clean = field_mT(GEOM, rot)
    n = len(rot)
    y = clean[:, None] + sigma * rng.normal(size=(n, draws) + clean.shape[1:])
    est = PhysicsEstimator.for_rig(RIG, GEOM, np.full((4, 3), sigma))
    truth = np.repeat(rot, draws, axis=0)
    sol = est.solve(y.reshape(n * draws, 4, 3), np.ones((n * draws, 4), bool), truth.copy())
    err = geodesic_angle_matrix(sol.rotation, truth).reshape(n, draws)
    return np.degrees(np.sqrt(np.mean(err**2, axis=1)))


def test_a_monte_carlo_of_the_physics_estimator_agrees_with_the_bound_and_doubles_with_the_noise():
    rot = euler_to_matrix(_poses(30, 0), RIG.joint.euler)
    sigma = float(NOISE.sigma_mT.flat[0])
    bound = np.degrees(bound_at(GEOM, rot, NOISE).rms_rad)
    mc = _monte_carlo_rms_deg(rot, sigma, 400, 1)
    overall = math.sqrt(np.mean(mc**2)) / math.sqrt(np.mean(bound**2))
    assert overall == pytest.approx(1.0, abs=0.2)
    # pose by pose too (400 draws: the RMS itself is known to ~4 %)
    assert np.all(np.abs(mc / bound - 1) < 0.2)

    bound2 = np.degrees(bound_at(GEOM, rot, NOISE.scaled(2.0)).rms_rad)
    np.testing.assert_allclose(bound2, 2 * bound, rtol=1e-9)
    mc2 = _monte_carlo_rms_deg(rot, 2 * sigma, 400, 2)
    assert math.sqrt(np.mean(mc2**2)) / math.sqrt(np.mean(mc**2)) == pytest.approx(2.0, rel=0.1)


def test_flagged_sensors_raise_the_bound_and_one_sensor_is_not_enough():
    rot = euler_to_matrix(_poses(50, 3), RIG.joint.euler)
    full = bound_at(GEOM, rot, NOISE).rms_rad
    ok = np.ones((50, 4), bool)
    ok[:, 1] = False
    three = bound_at(GEOM, rot, NOISE, ok).rms_rad
    assert np.all(three > full)
    ok[:, [0, 2]] = False
    assert np.isinf(bound_at(GEOM, rot, NOISE, ok).rms_rad).all()


def test_quantisation_adds_its_step_over_root_12():
    noise = ReadingNoise.constant(4, 0.1, 0.13, "test")
    assert noise.sigma_mT.flat[0] == pytest.approx(math.hypot(0.1, 0.13 / math.sqrt(12)))
    legacy = ReadingNoise.constant(3, 0.0, 1.56, "test")
    assert legacy.sigma_mT.flat[0] == pytest.approx(1.56 / math.sqrt(12))


# ---- the command --------------------------------------------------------------------------------


def test_bound_map_over_the_limits(tmp_path, capsys):
    r = cli(capsys, "bound", "--json", "--grid-deg", "8", "-o", tmp_path / "map.csv")
    assert r.code == 0, r.err
    res = json.loads(r.out)
    lim = res["limits"]
    assert lim["median_deg"] <= lim["p95_deg"] <= lim["max_deg"]
    assert 0 <= lim["bad_fraction"] < 1 and sum(lim["weakest_axis_share"].values()) == 1.0
    p95 = [reg["p95_deg"] for reg in lim["regions"]]
    assert (
        p95 == sorted(p95, reverse=True) and sum(g["poses"] for g in lim["regions"]) == lim["poses"]
    )
    frame = pd.read_csv(tmp_path / "map.csv")
    assert len(frame) == lim["poses"]
    assert RIG.limits.contains(frame[["q0", "q1", "q2"]].to_numpy()).all()
    assert frame["bound_deg"].median() == pytest.approx(lim["median_deg"])
    assert frame["bound_deg"].max() == pytest.approx(lim["max_deg"])
    bad = (frame["bound_deg"] > lim["bad_threshold_deg"]).mean()
    assert bad == pytest.approx(lim["bad_fraction"])
    # twice the noise, twice the bound, everywhere
    r2 = cli(capsys, "bound", "--json", "--grid-deg", "8", "--noise-mT", "0.2", "--step-mT", "0")
    r1 = cli(capsys, "bound", "--json", "--grid-deg", "8", "--noise-mT", "0.1", "--step-mT", "0")
    ratio = json.loads(r2.out)["limits"]["rms_deg"] / json.loads(r1.out)["limits"]["rms_deg"]
    assert ratio == pytest.approx(2.0, rel=1e-9)
    # the table for people
    r = cli(capsys, "bound", "--grid-deg", "8")
    assert r.code == 0 and "median" in r.out and "badly observable" in r.out


def test_bound_is_a_design_tool_for_a_changed_magnet_layout(tmp_path, capsys):
    data = RIG.to_dict()
    for m in data["sim"]["magnets"]:  # half-size cubes: an eighth of the moment
        m["dimension_m"] = [0.005, 0.005, 0.005]
    (tmp_path / "small.toml").write_text(tomli_w.dumps(data))
    base = json.loads(cli(capsys, "bound", "--json", "--grid-deg", "8").out)["limits"]
    r = cli(capsys, "bound", "--rig", tmp_path / "small.toml", "--json", "--grid-deg", "8")
    assert r.code == 0, r.err
    small = json.loads(r.out)["limits"]
    assert small["rms_deg"] > 3 * base["rms_deg"]


def test_bound_at_a_datasets_poses(tmp_path, capsys):
    ds = make_physics_dataset(tmp_path / "ds", seconds=30, seed=4)
    r = cli(capsys, "bound", ds.path, "--json", "--grid-deg", "8")
    assert r.code == 0, r.err
    d = json.loads(r.out)["dataset"]
    assert d["available"] and d["split"] == "test" and d["poses"] > 100
    rows = ds.split("test")
    rot = euler_to_matrix(rows[["q0", "q1", "q2"]].to_numpy(), RIG.joint.euler)
    direct = np.degrees(bound_at(GEOM, rot, NOISE).rms_rad)
    assert d["median_deg"] == pytest.approx(np.median(direct), rel=0.05)
    r = cli(capsys, "bound", ds.path, "--split", "val", "--grid-deg", "8")
    assert r.code == 0 and "val poses" in r.out


@pytest.mark.parametrize(
    "args, words",
    [
        (["--grid-deg", "0"], "--grid-deg 0.0: expected a positive number"),
        (["--noise-mT", "-1"], "--noise-mT -1.0: expected a number >= 0"),
        (["--noise-mT", "0", "--step-mT", "0"], "the noise is 0 mT"),
        (["-o", "map.txt"], "expected a .parquet or .csv file"),
        (["--rig", "missing.toml"], "missing.toml"),
    ],
)
def test_bound_bad_input_is_one_line(args, words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = cli(capsys, "bound", *args)
    assert r.code == 2 and words in r.error_line


def test_bound_refuses_to_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "map.parquet"
    out.write_text("keep")
    r = cli(capsys, "bound", "--grid-deg", "10", "-o", out)
    assert r.code == 2 and "--force" in r.error_line and out.read_text() == "keep"
    assert cli(capsys, "bound", "--grid-deg", "10", "-o", out, "--force").code == 0
    assert len(pd.read_parquet(out)) > 10


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_bound_is_invariant_to_the_mounting_gauge(seed):
    """Magnets turned by G_b with Y → G_b·Y, sensors by G_s with X → X·G_s⁻¹: the tracker poses
    predict the same readings, and the bound at the joint rotation the mountings then give
    (R → G_s·R·G_b⁻¹) is the same at every pose: no layout's frame is better informed."""
    rng = np.random.default_rng(seed)
    g_b, g_s, x, y = Rotation.random(4, random_state=rng)
    geom = GEOM.replace(sensor_gain=1 + rng.uniform(-0.05, 0.05, (GEOM.sensor_count, 3)))
    turned = magnets_turned(geom, g_b)
    turned = turned.replace(
        sensor_position_m=g_s.apply(turned.sensor_position_m),
        sensor_rotation=g_s.as_matrix() @ turned.sensor_rotation,
    )
    rot = Rotation.from_matrix(euler_to_matrix(_poses(12, seed % 1000), RIG.joint.euler))
    rel = x * rot * y
    x_g, y_g = x * g_s.inv(), g_b * y
    np.testing.assert_allclose(
        predicted_field(turned, x_g, y_g, rel), predicted_field(geom, x, y, rel), atol=1e-9
    )
    rot_g = x_g.inv() * rel * y_g.inv()
    np.testing.assert_allclose(rot_g.as_matrix(), (g_s * rot * g_b.inv()).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(
        bound_at(turned, rot_g.as_matrix(), NOISE).rms_rad,
        bound_at(geom, rot.as_matrix(), NOISE).rms_rad,
        rtol=1e-6,
    )
