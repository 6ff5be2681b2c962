"""The simulator as a real robot looks: the sensor part and readout mode, delivery through a bus
and ROS (late, in bursts, repeated), a dead sensor, runs of error values; the legacy preset."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from joint_calib import sensors
from joint_calib.collect.log_format import (
    INJECT_DEAD,
    INJECT_ERROR_VALUE,
    INJECT_FROZEN,
    INJECT_SPIKE,
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
)
from joint_calib.collect.sim import simulate
from joint_calib.errors import RigError
from joint_calib.rig import load_rig, preset_names, rig_from_dict

START = 1_700_000_000_000_000_000
LEGACY = "sim-roboy-legacy"


def _legacy(**changes: dict) -> object:
    d = load_rig(LEGACY).to_dict()
    for path, value in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return rig_from_dict(d)


@pytest.fixture(scope="module")
def legacy():
    """Two simulated minutes of the legacy preset as shipped."""
    return simulate(load_rig(LEGACY), 5, 120.0, start_ns=START)


def delivery_figures(t_ns: np.ndarray, true_ns: np.ndarray) -> dict[str, float]:
    """Host-side figures of new readings (a repeat carries an earlier conversion again)."""
    new = np.concatenate([[True], np.diff(true_ns) > 0])
    d = np.diff(t_ns[new]) / 1e9
    return {
        "rate_hz": 1 / d.mean(),
        "jitter_ms": 1e3 * d.std(),
        "max_gap_ms": 1e3 * d.max(),
        "repeats": 1 - new.mean(),
    }


def test_legacy_preset_is_shipped_and_says_what_it_is() -> None:
    assert LEGACY in preset_names()
    rig = load_rig(LEGACY)
    m = rig.magnetic
    assert (m.sensor, m.readout_mode, m.sensor_count) == ("TLV493D-A1B6", "8bit", 3)
    assert m.lsb_mT == sensors.TLV493D_A1B6.step_mT("8bit")  # follows the part and mode
    assert m.range_mT == sensors.TLV493D_A1B6.range_mT
    assert rig.sim is not None and rig.sim.delivery.kind == "bus-ros"
    assert rig.sim.magnetic.faults.dead_sensors == [2]


def test_bus_ros_delivery_looks_like_the_robots_host_side(legacy) -> None:
    """Roboy's 2018 text logs: about 33 new readings/s, period std about 17 ms, gaps to ~110 ms."""
    mag, truth = legacy.magnetic, legacy.magnetic.truth
    assert np.all(np.diff(mag.log_time_ns) > 0)  # in order, each handed over on its own
    fig = delivery_figures(mag.log_time_ns, truth.true_time_ns)
    assert 29 < fig["rate_hz"] < 37, fig
    assert 13 < fig["jitter_ms"] < 21, fig
    assert 60 < fig["max_gap_ms"] < 125, fig
    assert 0.005 < fig["repeats"] < 0.08, fig  # two publishes within one conversion
    late = (mag.log_time_ns - truth.true_time_ns) / 1e6
    lat = load_rig(LEGACY).sim.delivery.latency_s
    assert late.min() >= lat.min * 1e3 - 1e-6  # nothing arrives before its latency
    assert np.median(late) > lat.max * 1e3 / 2  # the newest conversion, plus the latency
    # in bursts: a late message holds back those behind it, which then come in quick succession
    gaps = np.diff(mag.log_time_ns) / 1e6
    burst = np.flatnonzero(gaps[1:] < 1.0) + 1
    assert len(burst) >= 5
    assert np.median(gaps[burst - 1]) > np.median(gaps)  # after a message that came late
    # no frame counter and no temperature through ROS; no frozen flag without a counter
    assert mag.frame_counter is None and mag.temperature_c is None
    assert not np.any(mag.status & SENSOR_FROZEN)


def test_bus_ros_delivery_does_not_depend_on_block_length() -> None:
    rig = load_rig(LEGACY)
    a = simulate(rig, 9, 20.0, start_ns=START, block_s=0.05)
    b = simulate(rig, 9, 20.0, start_ns=START, block_s=1.7)
    np.testing.assert_array_equal(a.magnetic.log_time_ns, b.magnetic.log_time_ns)
    np.testing.assert_array_equal(a.magnetic.field_mT, b.magnetic.field_mT)
    np.testing.assert_array_equal(a.magnetic.truth.injected, b.magnetic.truth.injected)


def test_8bit_readings_are_the_top_bits_of_the_12bit_conversion(legacy) -> None:
    mag, truth = legacy.magnetic, legacy.magnetic.truth
    lsb = load_rig(LEGACY).magnetic.lsb_mT
    live = (truth.injected[:, :2] == 0).all(axis=1)  # sensor 2 is dead
    field = mag.field_mT[live, :2].astype(float)
    steps = field / lsb
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-4)  # whole 1.56 mT steps
    # the top bits of a rounded 12-bit code: the reading sits up to one step below the field
    err = field - truth.field_true_mT[live, :2]
    noise = load_rig(LEGACY).sim.magnetic.noise_mT
    assert err.max() < lsb / 32 + 5 * noise and err.min() > -lsb - lsb / 32 - 5 * noise
    assert abs(err.mean() + lsb / 2) < 0.1  # truncation: half a step low on average
    # many consecutive readings are bit-identical at 1.56 mT steps, as in the real logs
    same = np.all(np.diff(mag.field_mT[:, 0], axis=0) == 0, axis=1).mean()
    assert same > 0.3


@given(field=st.floats(-300, 300), mode=st.sampled_from(["12bit", "8bit"]))
def test_quantise_rounds_12bit_and_truncates_8bit(field: float, mode: str) -> None:
    lsb = sensors.TLV493D_A1B6.step_mT(mode)
    code = int(sensors.quantise(np.array([field]), lsb, mode)[0])
    if mode == "12bit":
        assert abs(code * lsb - field) <= lsb / 2 + 1e-9
    else:
        # the 12-bit conversion (step lsb/16) shifted right by 4: floor of it
        code12 = int(np.round(field / (lsb / 16)))
        assert code == code12 >> 4
        assert code * lsb <= field + lsb / 32 + 1e-9 and code * lsb > field - lsb - lsb / 32
    assert sensors.code_limit(mode) == (2047 if mode == "12bit" else 127)


def test_dead_sensor_reads_all_zeros_and_its_truth_says_dead(legacy) -> None:
    mag, truth = legacy.magnetic, legacy.magnetic.truth
    assert np.all(mag.field_mT[:, 2] == 0)
    assert np.all(truth.injected[:, 2] == INJECT_DEAD)  # dead, nothing else on top
    assert not np.any(truth.injected[:, :2] & INJECT_DEAD)
    assert np.any(mag.field_mT[:, :2] != 0)
    assert not np.any(mag.status[:, 2])  # a driver sees zeros, nothing it could flag


def test_error_values_come_in_runs_of_the_configured_length() -> None:
    """Direct delivery (every conversion), so runs can be measured in conversions."""
    rig = _legacy(
        sim__delivery__kind="direct",
        sim__magnetic__faults__error_value_rate_hz=0.05,
        sim__magnetic__faults__error_value_duration_s=[0.2, 0.6],
        sim__magnetic__faults__frozen_rate_hz=0.0,
        sim__magnetic__faults__spike_rate_hz=0.0,
    )
    run = simulate(rig, 4, 300.0, start_ns=START)
    mag, truth = run.magnetic, run.magnetic.truth
    err = (truth.injected[:, :2] & INJECT_ERROR_VALUE) > 0
    lengths = []
    for k in range(2):
        e = np.concatenate([[False], err[:, k], [False]]).astype(int)
        starts, ends = np.flatnonzero(np.diff(e) == 1), np.flatnonzero(np.diff(e) == -1)
        lengths += list(ends - starts)
    lengths = np.asarray(lengths)
    rate = rig.magnetic.rate_hz
    assert len(lengths) > 15  # ~0.05/s × 300 s × 2 sensors = 30
    # each run is 20..60 conversions; two runs that touch would make a longer one (rare)
    assert np.mean((lengths >= 0.2 * rate - 1) & (lengths <= 0.6 * rate + 1)) > 0.9
    assert lengths.min() >= 0.2 * rate - 1
    # the reading is the part's error code in the readout mode on every axis, and flagged
    code = sensors.error_code("8bit") * rig.magnetic.lsb_mT
    got = mag.field_mT[:, :2][err]
    np.testing.assert_allclose(got, code, atol=1e-4)
    assert np.all(mag.status[:, :2][err] & SENSOR_ERROR_VALUE)
    assert sensors.error_value_mask(got, rig.magnetic.lsb_mT, "8bit").all()
    # with a frame counter (direct delivery), frozen runs are what a driver sees as frozen
    assert mag.frame_counter is not None


def test_faults_of_the_legacy_preset_are_all_injected(legacy) -> None:
    inj = legacy.magnetic.truth.injected[:, :2]
    for bit in (INJECT_SPIKE, INJECT_FROZEN, INJECT_ERROR_VALUE):
        assert np.any(inj & bit), bit


@pytest.mark.parametrize(
    ("changes", "needles"),
    [
        ({"magnetic__lsb_mT": 0.13}, ["magnetic", "lsb_mT 0.13", "TLV493D-A1B6", "8bit", "1.56"]),
        ({"magnetic__readout_mode": "6bit"}, ["magnetic.readout_mode", "12bit", "8bit"]),
        ({"magnetic__sensor": "TLV493D"}, ["magnetic.sensor", "TLV493D-A1B6"]),
        ({"sim__magnetic__faults__dead_sensors": [3]}, ["dead_sensors", "0..2"]),
        ({"sim__magnetic__faults__dead_sensors": [1, 1]}, ["dead_sensors", "repeats"]),
        ({"sim__delivery__max_interval_s": 0.01}, ["sim.delivery", "max_interval_s"]),
        ({"sim__delivery__kind": "udp"}, ["sim.delivery.kind", "bus-ros"]),
        ({"sim__delivery__latency_s": [0.0, 100.0]}, ["latency_s", "10 s"]),
        ({"sim__magnetic__faults__error_value_duration_s": [-1, 1]}, ["error_value_duration_s"]),
    ],
)
def test_bad_realism_settings_are_one_line(changes: dict, needles: list[str]) -> None:
    with pytest.raises(RigError) as err:
        _legacy(**changes)
    line = str(err.value)
    assert "\n" not in line
    for needle in needles:
        assert needle in line, (needle, line)


def test_default_rig_keeps_its_sensor_and_direct_delivery() -> None:
    rig = load_rig()
    assert (rig.magnetic.sensor, rig.magnetic.readout_mode, rig.magnetic.lsb_mT) == (
        "TLE493D-W2B6",
        "12bit",
        0.13,
    )
    assert rig.sim is not None and rig.sim.delivery.kind == "direct"
    # a rig that names only lsb_mT (older files) is taken as written
    d = rig.to_dict()
    del d["magnetic"]["sensor"], d["magnetic"]["readout_mode"]
    d["magnetic"]["lsb_mT"] = 0.1
    assert rig_from_dict(d).magnetic.lsb_mT == 0.1
