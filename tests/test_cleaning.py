"""Cleaning that learns from the data: figures, fault recall and false flags on fine and coarse
steps, with and without frame counters, a dead sensor, and the rig's [health] overrides."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from joint_calib.calibrate.cleaning import (
    clean_readings,
    joint_speed,
    learn_step,
)
from joint_calib.calibrate.evaluate import fault_figures
from joint_calib.calibrate.health import FLAG_MISSING
from joint_calib.calibrate.readings import read_readings
from joint_calib.calibrate.settings import HealthSettings, SensorFacts
from joint_calib.collect.log_format import read_log
from joint_calib.errors import RigError
from joint_calib.rig import load_rig, rig_from_dict
from tests.helpers import RECORDINGS, cli


@pytest.fixture(scope="module")
def coarse_log(tmp_path_factory) -> Path:
    """90 s of the faulty rig read with 1.56 mT steps (the TLV493D-A1B6's 8-bit step)."""
    from joint_calib.collect.recorder import record

    data = load_rig(RECORDINGS / "rigs" / "faulty.toml").to_dict()
    data["magnetic"]["lsb_mT"] = 1.56
    for key in ("sensor", "readout_mode"):  # where the rig names a part, the step follows it
        data["magnetic"].pop(key, None)
    path = tmp_path_factory.mktemp("coarse") / "coarse.mcap"
    record(rig_from_dict(data), path, duration_s=90, seed=4, speed="max")
    return path


def _check_bars(fig: dict, kinds=("spike", "frozen", "error_value")) -> None:
    for kind in kinds:
        f = fig[kind]
        assert f["recall"] is not None and f["recall"] >= 0.95, (kind, f)
        assert abs(f["flagged_percent"] - f["injected_percent"]) <= 1.0, (kind, f)
    assert fig["false_flag_percent"] < 1.0, fig


def test_default_rig_faults_all_found_and_none_invented() -> None:
    faulty = fault_figures(RECORDINGS / "faulty.mcap")
    for kind in ("spike", "frozen", "error_value"):
        assert faulty[kind]["recall"] == 1.0, (kind, faulty[kind])
    assert faulty["false_flag_percent"] <= 0.03
    assert fault_figures(RECORDINGS / "clean.mcap")["flagged_percent"] == 0.0
    fig = read_readings(RECORDINGS / "clean.mcap").figures
    np.testing.assert_allclose(fig.step_mT, 0.13, rtol=1e-3)  # the TLE493D's 12-bit step
    # the simulator's 0.1 mT noise with the step's quantisation: sqrt(0.1² + 0.13²/12) ≈ 0.107
    assert np.all((fig.noise_mT > 0.08) & (fig.noise_mT < 0.13))
    np.testing.assert_allclose(fig.rate_hz, 65.0, rtol=0.01)


def test_coarse_steps_with_counters(coarse_log: Path) -> None:
    r = read_readings(coarse_log)
    np.testing.assert_allclose(r.figures.step_mT, 1.56, rtol=1e-3)
    # noise far below the step: the floor is the quantisation error
    np.testing.assert_allclose(r.figures.noise_mT, 1.56 / np.sqrt(12), rtol=0.05)
    fig = fault_figures(coarse_log, r)
    print(f"\ncoarse steps, counters: {json.dumps(fig)}")
    _check_bars(fig)


def test_coarse_steps_without_counters_and_a_dead_sensor(coarse_log: Path) -> None:
    """A driver without frame counters (runs of repeats judged by the data) and one sensor that
    reads all zeros: it is missing, not frozen."""
    r = read_readings(coarse_log)
    log = read_log(coarse_log)
    field = r.field_mT.copy()
    field[:, 3] = 0.0
    cleaning = clean_readings(
        r.t_ns,
        field,
        r.status,
        None,
        speed=joint_speed(log, r.t_ns),
        facts=SensorFacts.of_log(log),
        settings=HealthSettings(),
    )
    r.field_mT, r.flags, r.cleaning = field, cleaning.flags, cleaning
    fig = fault_figures(coarse_log, r, dead_sensors=(3,))
    print(f"\ncoarse steps, no counters, dead sensor 3: {json.dumps(fig)}")
    _check_bars(fig, ("spike", "frozen", "error_value", "dead"))
    assert np.all(cleaning.flags.flags[:, 3] & FLAG_MISSING)
    assert cleaning.figures.missing.tolist() == [False, False, False, True]
    assert cleaning.thresholds["sensors"][3]["missing"] == "reads all zeros"
    # frozen runs were judged from the data: how long genuine runs get at 1.56 mT steps
    rule = cleaning.thresholds["sensors"][0]["frozen"]
    assert "moving" in rule and rule["moving"]["runs"] > 100


def test_learned_step_of_unquantised_and_constant_axes() -> None:
    rng = np.random.default_rng(0)
    field = np.zeros((500, 2, 3), np.float32)
    field[:, 0] = rng.normal(0, 1, (500, 3))  # continuous values: not quantised
    field[:, 1, :2] = np.round(rng.normal(0, 5, (500, 2)) / 0.098) * 0.098
    field[:, 1, 2] = 7.0  # one constant axis: too few changes to say
    step = learn_step(field, np.ones((500, 2), bool))
    assert np.all(step[0] == 0)
    np.testing.assert_allclose(step[1, :2], 0.098, rtol=1e-3)
    assert np.isnan(step[1, 2])


def test_health_overrides_are_validated_and_used(tmp_path: Path, capsys) -> None:
    rig = load_rig().to_dict()
    rig["health"] = {"spike_min_steps": 150.0, "step_mT": 0.13}
    path = tmp_path / "rig.toml"
    import tomli_w

    path.write_text(tomli_w.dumps(rig))
    r = cli(capsys, "info", RECORDINGS / "faulty.mcap", "--json", "--rig", path)
    assert r.code == 0, r.err
    h = json.loads(r.out)["health"]["magnetic"]
    sensor = h["cleaning"]["thresholds"]["sensors"][0]
    assert sensor["spike_floor_mT"] == [pytest.approx(150 * 0.13)] * 3
    assert "--rig" in h["cleaning"]["thresholds"]["settings"]["source"]
    default = json.loads(cli(capsys, "info", RECORDINGS / "faulty.mcap", "--json").out)
    spikes = sum(v["spike"] for v in default["health"]["magnetic"]["flags"].values())
    assert sum(v["spike"] for v in h["flags"].values()) < spikes  # a floor of 19.5 mT misses some
    # info's JSON keeps numbers and booleans as such
    assert isinstance(h["flagged_percent"], float) and isinstance(h["count"], int)
    assert isinstance(default["complete"], bool)
    for bad, needle in (
        ({"spike_sigmas": 1}, "health.spike_sigmas: Input should be greater than or equal to 3"),
        ({"step_mT": [0.1, 0.2]}, "health.step_mT lists 2 values but magnetic.sensor_ids has 4"),
        ({"frozen_after": 3}, "health.frozen_after: unknown key"),
    ):
        rig["health"] = bad
        with pytest.raises(RigError, match=needle.replace("(", r"\(")):
            rig_from_dict(rig)


def test_info_states_learned_figures_per_sensor(capsys) -> None:
    r = cli(capsys, "info", RECORDINGS / "faulty.mcap")
    assert r.code == 0
    assert "sensor figures (learned from the log)" in r.out
    assert "s0: step 0.13 mT, noise floor" in r.out and "frame counter did not advance" in r.out


def test_a_dead_axis_is_missing_on_that_axis_and_for_the_models_and_the_live_check() -> None:
    """One axis at a constant (0, or a stuck value) while its sensor's other axes move: missing
    on that axis every reading, the other axes keep their own flags, and the sensor's reading is
    missing as a whole for what takes a sensor's three axes together (models, the live check)."""
    from joint_calib.calibrate.cleaning import SensorFigures
    from joint_calib.calibrate.readings import LiveReadingCheck

    n = 3000
    t = np.arange(n) * 10_000_000
    ph = np.arange(n) / 100.0
    base = np.stack([np.sin(ph + k) * 20 + 5 * np.cos(3 * ph) for k in range(9)], axis=1)
    field = np.round(base / 0.13) * 0.13
    field = field.reshape(n, 3, 3).astype(np.float32)
    for stuck in (0.0, 7.8):
        f = field.copy()
        f[:, 1, 2] = stuck  # sensor 1's z
        c = clean_readings(
            t,
            f,
            np.zeros((n, 3), np.uint32),
            None,
            speed=None,
            facts=SensorFacts(),
            settings=HealthSettings(),
        )
        axes = c.flags.per_axis()
        assert c.figures.missing_axes is not None
        np.testing.assert_array_equal(c.figures.missing_axes[1], [False, False, True])
        assert not c.figures.missing_axes[[0, 2]].any() and not c.figures.missing.any()
        assert np.all(axes[:, 1, 2] & FLAG_MISSING)
        assert not np.any(axes[:, 1, :2] & FLAG_MISSING)
        assert np.mean(axes[:, 1, :2] != 0) < 0.01
        assert np.all(c.flags.flags[:, 1] & FLAG_MISSING)  # the reading as a whole
        assert np.mean(c.flags.flags[:, [0, 2]] != 0) < 0.01
        counts = c.flags.counts()["s1"]["axes"]
        assert counts["z"]["missing"] == n and counts["x"]["missing"] == 0
        assert "dead axis" in c.thresholds["sensors"][1]["missing"]
        # the figures travel through info.json, and the live check flags the sensor missing
        fig = SensorFigures.from_dict(json.loads(json.dumps(c.figures.to_dict())))
        np.testing.assert_array_equal(fig.missing_axes, c.figures.missing_axes)
        live = LiveReadingCheck.from_figures(fig)
        ok = live.update(f[10])
        assert ok.tolist() == [True, False, True] and live.flags[1] & FLAG_MISSING
