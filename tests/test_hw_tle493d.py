"""TLE493D-W2B6 driver over an emulated register file behind an emulated TCA954x switch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.collect.backends import tle493d
from joint_calib.collect.backends.configs import device_configs
from joint_calib.collect.backends.tle493d import (
    CONFIG_TRIG_AFTER_05,
    TLE493DMagneticSource,
    config_parity,
    decode_w2b6,
    fuse_parity,
    temperature_c,
)
from joint_calib.collect.devices import SimClock
from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_PARITY,
    SENSOR_RESET,
    SENSOR_SATURATED,
)
from joint_calib.errors import DeviceError
from joint_calib.rig import load_rig, rig_from_dict
from tests.fakes.emulated_tle493d import RESET_VALUES, EmulatedTLE493D, make_joint_bus

RIG = "joint_calib/rigs/robot-shoulder-left.toml"
FIELDS = np.array(
    [[1.3, 2.6, -3.9], [10.4, -5.2, 26.0], [-7.8, 7.8, -13.0], [20.8, -31.2, 39.0]]
)  # multiples of 0.13


def _rig(**i2c):
    d = load_rig(RIG).to_dict()
    d["magnetic"]["i2c"].update(i2c)
    return rig_from_dict(d)


def _source(fields=FIELDS, rig=None, clock=None, **bus_kw):
    bus, devs = make_joint_bus(lambda t: fields, **bus_kw)
    src = TLE493DMagneticSource(
        device_configs(rig or _rig()).magnetic,
        clock or SimClock(1_000_000_000_000),
        bus_opener=bus.opener(1),
    )
    return src, bus, devs


def _reads(src, n):
    return [src.read() for _ in range(n)]


# ---- registers and conversion ----------------------------------------------------------------


def test_configuration_written_is_the_documented_mode_with_valid_parities():
    src, bus, devs = _source()
    src.connect()
    for d in devs:
        mod1, config = d.regs[0x11], d.regs[0x10]
        # MOD1: IICadr A0, PR = 1-byte read, INT disabled, MODE = master controlled; FP odd.
        assert mod1 & 0x7F == 0x15
        assert fuse_parity(mod1, d.regs[0x13]) == mod1 >> 7
        # Config: ADC trigger after 05h, full range, Bz and temperature on; CP odd.
        assert config & 0xFE == CONFIG_TRIG_AFTER_05
        assert config_parity(d.regs, config) == config & 1
        assert d.regs[0x06] & 0x60 == 0x60  # the chip confirms FF and CF
    # one switch channel per sensor, all deselected between polls
    assert bus.switch.control == 0


def test_config_parity_matches_infineons_worked_example():
    # Infineon's W2BW sketch writes Config 0b00010001 (TRIG = 01, CP = 1) over reset thresholds.
    regs = bytearray(0x17)
    for reg, value in RESET_VALUES.items():
        regs[reg] = value
    assert config_parity(regs, 0b00010000) == 1
    # and MOD1 0b10010001 (FP = 1, 1-byte read, master controlled): odd over MOD1 + PRD
    assert fuse_parity(0b00010001, 0x00) == 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-2047, 2047), min_size=3, max_size=3), st.floats(-40, 125))
def test_decoding_inverts_the_chip_encoding(raw, temp_c):
    dev = EmulatedTLE493D(
        field_fn=lambda t: np.array(raw, float) * 0.13 * np.array([1, 1, -1]), temperature_c=temp_c
    )
    dev.write(0x10, [0x20])  # TRIG after 05h
    dev.write(0x11, [0x15])  # master controlled, 1-byte read
    dev.read(7)  # triggers the conversion
    data = dev.read(7)
    dec = decode_w2b6(data)
    assert dec["raw"].tolist() == raw
    # 10-bit temperature: one step is 4 LSB12 = 0.96 K
    assert abs(float(temperature_c(dec["temp12"])) - temp_c) <= 0.96 + 1e-9


def test_field_is_converted_with_the_sensitivity_and_z_negated():
    src, _, _ = _source()
    src.connect()
    b = src.read()
    assert b.status.tolist() == [[0, 0, 0, 0]]
    np.testing.assert_allclose(b.field_mT[0], FIELDS, atol=1e-4)
    np.testing.assert_allclose(b.temperature_c[0], 25.0, atol=0.5)
    # negate_z = false gives the chip's own (left-handed) z
    d = load_rig(RIG).to_dict()
    d["magnetic"]["negate_z"] = False
    src2, _, _ = _source(rig=rig_from_dict(d))
    src2.connect()
    np.testing.assert_allclose(src2.read().field_mT[0], FIELDS * [1, 1, -1], atol=1e-4)


def test_each_reading_is_stamped_with_the_instant_its_conversion_started():
    clock = SimClock(5_000_000_000)
    src, _, _ = _source(clock=clock)
    src.connect()
    times = []
    for _ in range(5):
        b = src.read()
        times.append((int(b.publish_time_ns[0]), int(b.log_time_ns[0])))
    period = int(round(1e9 / 65.0))
    pubs, logs = np.array(times).T
    # the conversion read at poll k was triggered at poll k-1, once 05h was out (7 bytes at 400 kHz)
    assert tle493d.TRIGGER_AFTER_NS == 157_500
    np.testing.assert_array_equal(pubs[1:], logs[:-1] + tle493d.TRIGGER_AFTER_NS)
    assert np.all(np.diff(logs) == period)
    assert np.all(pubs[1:] < logs[1:])


def test_saturation_is_flagged():
    fields = FIELDS.copy()
    fields[2] = [200.0, 0.0, 0.0]
    src, _, _ = _source(fields)
    src.connect()
    assert src.read().status[0].tolist() == [0, 0, SENSOR_SATURATED, 0]


# ---- faults are data -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fault", "bits", "field_nan"),
    [
        ("nack", SENSOR_MISSING, True),
        ("error_value", SENSOR_ERROR_VALUE, False),
        ("ff", SENSOR_ERROR_VALUE, True),
        ("corrupt", SENSOR_PARITY, False),
    ],
)
def test_a_single_fault_flags_that_sensor_in_that_sample_only(fault, bits, field_nan):
    src, _, devs = _source()
    src.connect()
    src.read()
    devs[1].inject(fault)
    batches = _reads(src, 4)
    status = np.concatenate([b.status for b in batches])
    # error_value corrupts the conversion started by the read before: it shows one read later
    k = 1 if fault == "error_value" else 0
    assert status[k].tolist() == [0, bits, 0, 0]
    rest = [k]
    if fault == "nack":
        # the reading after a NACK is the conversion of two polls ago: dropped, not misdated
        assert (
            status[1].tolist() == [0, SENSOR_MISSING, 0, 0]
            and np.isnan(batches[1].field_mT[0, 1]).all()
        )
        rest.append(1)
    assert np.all(np.delete(status, rest, axis=0) == 0)
    assert np.isnan(batches[k].field_mT[0, 1]).all() == field_nan
    if fault == "error_value":
        np.testing.assert_allclose(batches[k].field_mT[0, 1], [-266.24, -266.24, 266.24], atol=1e-3)
    # the other sensors kept their values
    np.testing.assert_allclose(batches[k].field_mT[0, [0, 2, 3]], FIELDS[[0, 2, 3]], atol=1e-4)


def test_a_frozen_adc_is_caught_by_its_frame_counter_and_reset():
    src, bus, devs = _source(rig=_rig(reset_after=4))
    src.connect()
    src.read()
    devs[2].inject("frozen")  # the ADC hangs; the registers keep their last values
    batches = _reads(src, 8)
    status = np.concatenate([b.status for b in batches])[:, 2]
    frames = np.concatenate([b.frame_counter for b in batches])[:, 2]
    # first read still carries the conversion started before the hang; then the counter stands
    assert status[0] == 0
    assert np.all(status[1:5] == SENSOR_FROZEN)
    assert len(set(frames[:5].tolist())) == 1
    # after 4 bad readings: reset (recovery frame + configuration), then good and marked
    assert bus.recovery_frames >= 1 and devs[2].configures >= 2
    assert status[5] == SENSOR_RESET
    assert np.all(status[6:] == 0)
    events = src.drain_events()
    assert any(
        "sensor 2" in text and "reset and re-initialised" in text and level == "WARNING"
        for _, level, text in events
    )
    # the field values of the frozen sensor were those of before the hang (frozen, flagged)
    np.testing.assert_allclose(batches[2].field_mT[0, 2], FIELDS[2], atol=1e-4)


def test_bit_identical_readings_for_long_count_as_frozen_even_with_a_moving_counter():
    src, _, _ = _source(rig=_rig(reset_after=1000))
    src.connect()
    status = np.concatenate([b.status for b in _reads(src, tle493d.FROZEN_IDENTICAL_RUN + 3)])
    assert np.all(status[: tle493d.FROZEN_IDENTICAL_RUN - 1] == 0)
    assert np.all(status[tle493d.FROZEN_IDENTICAL_RUN + 1 :] & SENSOR_FROZEN)


def test_noisy_live_sensors_are_never_flagged():
    src, _, _ = _source(noise_lsb=1.0, seed=4)
    src.connect()
    status = np.concatenate([b.status for b in _reads(src, 200)])
    assert np.all(status == 0)


def test_a_vanished_sensor_is_retried_with_back_off_while_the_others_keep_logging():
    src, bus, devs = _source(rig=_rig(reset_after=3), noise_lsb=1.0)
    src.connect()
    devs[0].vanish()
    batches = _reads(src, 40)
    status = np.concatenate([b.status for b in batches])
    assert np.all(status[:, 0] == SENSOR_MISSING)
    assert np.all(status[:, 1:] == 0)
    assert not np.isnan(np.concatenate([b.field_mT for b in batches])[:, 1:]).any()
    errors = [text for _, level, text in src.drain_events() if level == "ERROR"]
    # reset attempts after 3, then 3+6, 9+12, 21+24 bad readings: back-off, not every sample
    assert 2 <= len(errors) <= 4
    assert all("sensor 0" in e and "reset failed" in e for e in errors)
    devs[0].reappear()
    status = np.concatenate([b.status for b in _reads(src, 30)])[:, 0]
    good = np.flatnonzero(status == SENSOR_RESET)
    assert len(good) == 1 and np.all(status[good[0] + 1 :] == 0)


def test_a_reset_that_is_nacked_is_reported_and_retried_later():
    src, _, devs = _source(rig=_rig(reset_after=2), noise_lsb=1.0)
    src.connect()
    devs[3].inject("nack", 3)  # two readings NACKed -> reset -> its configuration NACKed too
    status = np.concatenate([b.status for b in _reads(src, 12)])[:, 3]
    assert status[:3].tolist() == [SENSOR_MISSING] * 3  # two NACKs, then the stale conversion
    assert np.all(status[3:] == 0)  # the chip kept its configuration: good again, no reset mark
    events = src.drain_events()
    assert [lvl for _, lvl, _ in events] == ["ERROR", "INFO"]
    assert (
        "reset failed (no answer)" in events[0][2]
        and "good again after 2 bad readings" in events[1][2]
    )


# ---- missing hardware at start: one line, exit 2 -----------------------------------------------


def test_missing_bus_switch_or_sensor_is_a_one_line_device_error():
    rig = device_configs(_rig()).magnetic
    with pytest.raises(DeviceError, match=r"no I2C bus /dev/i2c-1") as err:
        TLE493DMagneticSource(
            rig, SimClock(), bus_opener=make_joint_bus()[0].opener(expected_bus=7)
        ).connect()
    assert "\n" not in str(err.value)

    bus, _ = make_joint_bus()
    bus.switch.present = False
    with pytest.raises(DeviceError, match=r"no TCA9546A answers at 0x70"):
        TLE493DMagneticSource(rig, SimClock(), bus_opener=bus.opener()).connect()

    bus, devs = make_joint_bus(sensors=3)  # nothing on channel 3
    with pytest.raises(DeviceError) as err:
        TLE493DMagneticSource(rig, SimClock(), bus_opener=bus.opener()).connect()
    text = str(err.value)
    assert "sensor 3 (channel 3, address 0x35) does not answer" in text
    assert "ch0:0x35, ch1:0x35, ch2:0x35" in text and "\n" not in text
    assert bus.closed >= 1


def test_scan_lists_what_answers_without_writing_to_sensors():
    bus, devs = make_joint_bus(sensors=2)
    bus.attach(3, EmulatedTLE493D(0x22))
    found = tle493d.scan_bus(bus.opener(), 1, 0x70, 4)
    assert found == [(0, 0x35), (1, 0x35), (3, 0x22)]
    assert all(d.configures == 0 for d in devs)


# ---- the 8-bit fast read -----------------------------------------------------------------------


def _rig_8bit(**magnetic):
    d = load_rig(RIG).to_dict()
    d["magnetic"]["readout_mode"] = "8bit"
    d["magnetic"].pop("lsb_mT", None)  # follows the mode: the W2B6's 8-bit step
    d["magnetic"].update(magnetic)
    return rig_from_dict(d)


def test_the_8bit_mode_reads_the_msb_registers_with_the_8bit_step():
    """The same true field read in both modes: each within one step of its mode, none
    saturated; the 8-bit read is the fast read of 0x00..0x02 only, and the 12-bit read is
    unchanged (the issue's failure: 12-bit codes times the 8-bit step, [20.8, 41.6, -62.4])."""
    step8 = tle493d.TLE493D_W2B6.step_mT("8bit")
    assert step8 == pytest.approx(16 * 0.13)  # MSBs of the 12-bit code (user manual)
    rig8 = _rig_8bit()
    assert device_configs(rig8).magnetic.readout_mode == "8bit"
    src8, _, devs8 = _source(rig=rig8)
    src8.connect()
    for d in devs8:
        assert d.regs[0x10] & 0x30 == tle493d.CONFIG_TRIG_BEFORE_MSB  # the read starts the ADC
    b8 = _reads(src8, 3)[-1]
    src12, _, devs12 = _source()
    src12.connect()
    b12 = _reads(src12, 3)[-1]
    assert not np.any(b8.status & SENSOR_SATURATED) and not np.any(b12.status)
    assert np.all(b8.status == 0)
    err8 = np.abs(b8.field_mT[0] - FIELDS)
    # the centre of the step each truncated code stands for: at most half a step off on every
    # axis (1.04 mT), so also within the 1.56 mT step of the TLV493D's fast read
    assert err8.max() <= step8 / 2 + 1e-4, err8  # (float32 readings)
    np.testing.assert_allclose(b12.field_mT[0], FIELDS, atol=1e-4)  # 12 bit: exact, as before
    # the fast read truncates the 12-bit code (the MSBs): z = -3.9 mT is +30 codes of the chip's
    # left-handed z, MSB 1, i.e. [2.08, 4.16) mT, read at its centre 3.12 mT and negated
    np.testing.assert_allclose(b8.field_mT[0, 0], [1.04, 3.12, -3.12], atol=1e-4)
    # every axis a code and a half of 8-bit steps: the codes, not 12-bit values scaled
    half = b8.field_mT[0] / step8 - 0.5 * np.array([1, 1, -1])
    np.testing.assert_allclose(half, np.round(half), atol=1e-4)
    # the fast read: 3 bytes per poll (after the configuration's full-register reads)
    assert set(devs8[0].read_lengths[2:]) == {tle493d.FAST_BYTES}
    assert set(devs12[0].read_lengths[2:]) == {tle493d.DATA_BYTES}
    assert np.all(np.isnan(b8.temperature_c))


def test_the_8bit_error_code_is_flagged():
    src, _, devs = _source(rig=_rig_8bit())
    src.connect()
    devs[1].inject("error_value", 1)
    b = _reads(src, 3)
    bits = np.array([x.status[0, 1] for x in b])
    assert np.any(bits & SENSOR_ERROR_VALUE)


def test_the_rate_each_mode_allows_and_devices_report_the_mode():
    from joint_calib.collect.backends.configuration_tle493d import max_rate_hz
    from joint_calib.errors import RigError

    fast, full = max_rate_hz("8bit", 4), max_rate_hz("12bit", 4)
    assert fast > 1.5 * full  # 3 bytes a read instead of 7
    with pytest.raises((RigError, ValueError), match="magnetic.rate_hz"):
        device_configs(_rig_8bit(rate_hz=round(fast) + 50))
    cfg = device_configs(_rig_8bit(rate_hz=round(full) + 50)).magnetic  # only the fast read can
    assert cfg.rate_hz > full
    bus, _ = make_joint_bus()
    report = tle493d._probe_bus(cfg, bus.opener())
    assert report.report["i2c"]["readout_mode"] == "8bit"
    assert any("8-bit fast read" in line and "2.08 mT/step" in line for line in report.lines)
    src, _, _ = _source(rig=_rig_8bit())
    assert src.describe()["readout_mode"] == "8bit"
    # without the bus (joint-calib devices on a laptop) the configured mode is still shown
    away = tle493d._probe_bus(cfg, make_joint_bus()[0].opener(expected_bus=7))
    assert away.problems and any("8-bit fast read" in line for line in away.lines)
