"""`joint-calib collect` on a hardware rig, end to end, against the fakes of the robot.

The rig names openvr + tle493d-i2c + rosbridge exactly as on the robot; only the seams below the
backends are replaced (the OpenVR system object, the smbus2 constructor, and a local websocket
server), and a simulated joint moves behind them, so the ground truth is known.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from joint_calib.cli import main
from joint_calib.collect.backends.rosbridge import stamp_to_ns
from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_PARITY,
    SENSOR_RESET,
    TOPIC_EVENTS,
    TOPIC_MAGNETIC,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    read_log,
)
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_rotation
from tests.fakes.robot_plant import RobotPlant, hardware_rig_dict, write_rig
from tests.fakes.rosbridge_server import RosbridgeServer, free_port
from tests.helpers import cli, run_cli

I2C_RIG = "joint_calib/rigs/robot-shoulder-left.toml"
ROS_RIG = "joint_calib/rigs/robot-shoulder-left-rosbridge.toml"
SESSION_S = 20.0  # calibrate pins the clock offset to ~2 ms in 20 s of random walk
DURATION_S = 4.0


def _rate(t_ns: np.ndarray) -> float:
    return (len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) / 1e9)


def _at_rate(t_ns: np.ndarray, rate_hz: float) -> bool:
    """Polled on schedule: the median period is the nominal one (±1 % on an idle machine). The
    bounds are loose because the test machine is shared: a thread woken late catches up, a stall
    of more than 0.25 s is skipped, so periods scatter and the count can fall short."""
    period = np.median(np.diff(t_ns)) / 1e9
    return abs(period * rate_hz - 1) < 0.15 and _rate(t_ns) > 0.7 * rate_hz


def _later(delay_s: float, fn) -> threading.Timer:
    timer = threading.Timer(delay_s, fn)
    timer.daemon = True
    timer.start()
    return timer


@pytest.fixture(scope="module")
def i2c_session(tmp_path_factory):
    """One 20 s real-time session of the I2C rig, with every sensor fault injected early on."""
    mp = pytest.MonkeyPatch()
    tmp = tmp_path_factory.mktemp("hw")
    with RosbridgeServer() as server:
        d = hardware_rig_dict(I2C_RIG, server)
        rig_path = write_rig(d, tmp / "robot.toml")
        plant = RobotPlant(load_rig(rig_path), server)
        plant.install(mp)
        s = plant.sensors

        def faults() -> None:
            # about 1.5 s into the recording (65 polls/s), whatever the start-up took
            while s[0].reads < 100:
                threading.Event().wait(0.005)
            s[0].inject("nack", 3)
            s[1].inject("error_value", 2)
            s[2].inject("ff", 2)
            s[3].inject("frozen")  # until the driver resets it
            s[1].inject("corrupt", 1)

        threading.Thread(target=faults, daemon=True).start()
        out = tmp / "robot.mcap"
        try:
            # in this process, where the fakes are installed; a module-scoped fixture has no
            # capsys (function-scoped), so not tests.helpers.cli but the entry point itself
            args = ("collect", "--rig", rig_path, "--duration", SESSION_S, "--seed", 4, "-o", out)
            with pytest.raises(SystemExit) as exit_:
                main([str(a) for a in (*args, "--quiet")])
            code = int(exit_.value.code or 0)
        finally:
            mp.undo()
        received = server.received(plant.target_topic)
    yield {"code": code, "out": out, "plant": plant, "received": received, "rig_path": rig_path}


def test_the_hardware_log_has_every_channel_at_its_rate(i2c_session, capsys):
    assert i2c_session["code"] == 0
    out = i2c_session["out"]
    log = read_log(out)
    rig = load_rig(i2c_session["rig_path"])
    for topic, rate in (
        (TOPIC_MAGNETIC, rig.magnetic.rate_hz),
        (TOPIC_TARGET, rig.trajectory.target_rate_hz),
        (TOPIC_TRACKER_BASE, rig.trackers.rate_hz),
        (TOPIC_TRACKER_MOVING, rig.trackers.rate_hz),
        (TOPIC_TRACKER_RELATIVE, rig.trackers.rate_hz),
        (TOPIC_TRACKER_STATE, rig.trackers.rate_hz),
    ):
        s = log.stream(topic)
        with capsys.disabled():  # the figures, with -s
            print(f"{topic}: {_rate(s.log_time_ns):.2f} Hz (rig: {rate:g} Hz), {len(s)} messages")
        assert _at_rate(s.log_time_ns, rate), (topic, _rate(s.log_time_ns))
        assert (s.log_time_ns[-1] - s.log_time_ns[0]) / 1e9 > SESSION_S - 0.3
    # a hardware log is not a simulated one, but carries the same metadata
    assert not log.is_simulated
    assert log.rig.magnetic.source == "tle493d-i2c" and log.rig.trackers.source == "openvr"
    devices = log.metadata["devices"]
    assert json.loads(devices["magnetic"])["backend"] == "tle493d-i2c"
    assert json.loads(devices["trackers"])["indices"] == [3, 4]
    # `joint-calib info` reads it like any other log
    r = cli(capsys, "info", out, "--json")
    assert r.code == 0
    summary = json.loads(r.out)
    channel = summary["channels"][TOPIC_MAGNETIC]
    assert summary["complete"] and channel["median_period_ms"] == pytest.approx(1e3 / 65, rel=0.15)
    assert channel["publish_monotonic"] and channel["monotonic"]
    assert summary["trackers"]["both_valid_percent"] == 100.0


def test_every_target_reached_the_robot_clamped_and_stamped(i2c_session):
    log = read_log(i2c_session["out"])
    rig = load_rig(i2c_session["rig_path"])
    target = log.stream(TOPIC_TARGET)
    # the recorder logs targets before the session's end; the commander may send one or two more
    received = [
        m
        for _, m in i2c_session["received"]
        if stamp_to_ns(m["header"]["stamp"]) <= target.publish_time_ns[-1]
    ]
    assert [stamp_to_ns(m["header"]["stamp"]) for m in received] == target.publish_time_ns.tolist()
    q = np.array([m["position"] for m in received])
    assert rig.limits.contains(q).all()
    np.testing.assert_allclose(q, target["q"])  # a valid trajectory passes the guard untouched
    assert all(m["name"] == list(rig.robot.joint_names) for m in received)
    assert i2c_session["plant"].commands == len(i2c_session["received"])


def test_the_log_matches_the_physical_truth_behind_the_fakes(i2c_session):
    plant = i2c_session["plant"]
    world = plant.world
    log = read_log(i2c_session["out"])
    # trackers: the logged relative orientation is X·R(q)·Y of the joint 22 ms before each poll
    rel = log.stream(TOPIC_TRACKER_RELATIVE)
    # the poll is stamped just before the call: each logged pose is the one of the first call at
    # or after its stamp (on a busy machine the call can come milliseconds later)
    called = _call_of_each_poll(plant, rel.log_time_ns)
    gap_ms = (called - rel.log_time_ns) / 1e6
    assert (gap_ms >= 0).all() and np.median(gap_ms) < 1.0 and gap_ms.max() < 50
    q = world.joint_angles(called - plant.vr.latency_ns)
    truth = world.mount_base * euler_to_rotation(q, world.euler) * world.mount_moving
    err = (Rotation.from_quat(rel["quat"]).inv() * truth).magnitude()
    # float32 matrices: the same orientation to a thousandth of a degree
    assert np.median(np.degrees(err)) < 1e-4 and np.degrees(err).max() < 1e-3
    # magnets: each good reading is stamped with the instant the chip converted it (one stamp for
    # the four chips read in turn: off by a fraction of the poll, never by a whole poll) ...
    mag = log.stream(TOPIC_MAGNETIC)
    good = np.all(mag["status"] == 0, axis=1)
    period_ms = 1e3 / 65
    for k, lag in enumerate(_conversion_lags(plant, mag)):
        assert np.median(np.abs(lag) / 1e6) < period_ms / 3, k
    # ... and is the field at the sensor then (0.13 mT LSB, 0.8 LSB of noise)
    field = world.field_at_angles_mT(world.joint_angles(mag.publish_time_ns[good]))
    diff = np.abs(mag["field_mT"][good] - field)
    assert np.median(diff) < 0.15 and np.percentile(diff, 90) < 0.4
    assert np.ptp(field) > 5  # the joint moved


def test_each_sensor_fault_is_a_flagged_sample_and_the_session_survives(i2c_session):
    log = read_log(i2c_session["out"])
    mag = log.stream(TOPIC_MAGNETIC)
    status = mag["status"]
    # three NACKs, then the conversion of before them, dropped rather than misdated
    assert np.count_nonzero(status[:, 0] & SENSOR_MISSING) == 4
    assert np.count_nonzero(status[:, 1] & SENSOR_ERROR_VALUE) == 2
    assert np.count_nonzero(status[:, 1] & SENSOR_PARITY) == 1
    assert np.count_nonzero(status[:, 2] & SENSOR_ERROR_VALUE) == 2
    frozen = np.flatnonzero(status[:, 3] & SENSOR_FROZEN)
    assert len(frozen) == load_rig(i2c_session["rig_path"]).magnetic.i2c["reset_after"]
    reset = np.flatnonzero(status[:, 3] & SENSOR_RESET)
    assert len(reset) == 1 and reset[0] == frozen[-1] + 1
    # only the injected faults are flagged; every sensor logged until the end
    assert np.count_nonzero(status) == 4 + 2 + 1 + 2 + len(frozen) + 1
    assert np.all(np.diff(mag.publish_time_ns) > 0)
    t_fault = mag.log_time_ns[np.flatnonzero(status.any(axis=1))[0]]
    after = mag.log_time_ns > t_fault
    assert (
        _at_rate(mag.log_time_ns[after], 65)
        and mag.log_time_ns[-1] > mag.log_time_ns[0] + (SESSION_S - 0.3) * 1e9
    )
    events = log.stream(TOPIC_EVENTS)["message"].tolist()
    assert any("sensor 3" in e and "reset and re-initialised" in e for e in events)


def test_align_treats_the_hardware_log_like_a_simulated_one(i2c_session, tmp_path):
    from joint_calib.calibrate.align import align_logs

    log = read_log(i2c_session["out"])
    mag = log.stream(TOPIC_MAGNETIC)
    ds, cal = align_logs([i2c_session["out"]], tmp_path / "ds", workers=1)
    frames = ds.frames.sort_values("time_ns", kind="stable")
    assert len(frames) == len(mag) and ds.sensor_count == 4
    # align orders rows by the readings' own sample times (publish time); on a loaded machine
    # that can differ from the receive order, so compare against the readings in that order
    by_sample_time = np.argsort(mag.publish_time_ns, kind="stable")
    # flagged readings are kept, marked not ok (calibrate's own checks may reject a few more,
    # e.g. the last good reading before a freeze, which the frozen ones repeat)
    ok = frames[[f"mag_s{k}_ok" for k in range(4)]].to_numpy()
    flagged = mag["status"][by_sample_time] != 0
    assert not ok[flagged].any()
    assert ok[~flagged].mean() > 0.99
    # ground truth wherever the trackers were polled without a gap (a loaded machine stalls some)
    assert frames["gt_valid"].mean() > 0.85
    # the clock offset calibrate finds is the one behind the fakes: the tracker poses are 22 ms
    # old at each poll, and each stamp is off by the time until the fake sampled its physics
    clock = cal.logs[0].clock
    truth_ns, nominal_ns, spread_ns = _offset_behind_the_fakes(i2c_session["plant"], log)
    # within 3 ms, or 4 of calibrate's own standard errors where the motion pinned it down less;
    # plus the spread of the four chips' conversions around their one stamp, which calibrate
    # cannot see (it weighs the chips by how fast their fields change, not equally)
    tolerance = max(3e6, 4 * clock.uncertainty_ns) + spread_ns
    found, sigma = clock.offset_ns / 1e6, clock.uncertainty_ns / 1e6
    print(
        f"clock offset found {found:.2f} ms ± {sigma:.2f} ms; in the data {truth_ns / 1e6:.2f} ms"
        f" (the fake's latency {nominal_ns / 1e6:g} ms; chips ±{spread_ns / 1e6:.2f} ms)"
    )
    assert clock.offset_ns == pytest.approx(truth_ns, abs=tolerance)


def _offset_behind_the_fakes(plant: RobotPlant, log) -> tuple[float, float, float]:
    """The tracker-to-magnetic clock offset the fakes put into this log, the nominal one, and
    how far the chips' mean conversion times lie from the readings' stamp (the largest).

    Nominally it is minus the fake OpenVR latency. But each stamp is taken just before its
    call, and the fake samples its physics later inside the call: a thread that loses the
    interpreter in between (a busy machine, the 5 ms switch interval) samples milliseconds late.
    The fakes record when they sampled, so the offset actually in the data is measured here:
    the mean lag of the tracker poses behind their stamps minus that of the magnetic readings.
    """
    rel = log.stream(TOPIC_TRACKER_RELATIVE)
    called = _call_of_each_poll(plant, rel.log_time_ns)
    tracker_lag = np.mean(called - plant.vr.latency_ns - rel.log_time_ns)
    lags = _conversion_lags(plant, log.stream(TOPIC_MAGNETIC))
    magnetic_lag = np.mean(np.concatenate(lags))
    spread = max(abs(np.mean(lag) - magnetic_lag) for lag in lags)
    return float(tracker_lag - magnetic_lag), float(-plant.vr.latency_ns), float(spread)


def _call_of_each_poll(plant: RobotPlant, stamps_ns: np.ndarray) -> np.ndarray:
    """When the fake OpenVR was called for each poll: the first call at or after its stamp (the
    poll is stamped just before the call)."""
    calls = np.array(plant.vr.call_times_ns, np.int64)
    return calls[np.minimum(np.searchsorted(calls, stamps_ns), len(calls) - 1)]


def _conversion_lags(plant: RobotPlant, mag) -> list[np.ndarray]:
    """Per chip, for each of its good readings: its nearest conversion's time minus the
    reading's stamp (ns)."""
    lags = []
    for k, chip in enumerate(plant.sensors):
        conv = np.array(chip.conversion_times, np.int64)
        pub = mag.publish_time_ns[mag["status"][:, k] == 0]
        j = np.clip(np.searchsorted(conv, pub), 1, len(conv) - 1)
        nearest = np.where(np.abs(conv[j] - pub) < np.abs(conv[j - 1] - pub), conv[j], conv[j - 1])
        lags.append(nearest - pub)
    return lags


def test_the_recorder_connects_before_the_log_exists_missing_i2c_bus(tmp_path):
    # the real smbus2 on a machine without /dev/i2c-1
    out = tmp_path / "x.mcap"
    proc = run_cli(
        "collect", "--rig", I2C_RIG, "--duration", "2", "-o", out, "--quiet", timeout=120
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no I2C bus /dev/i2c-1" in lines[0]
    assert not out.exists()


def test_unreachable_rosbridge_exits_2_with_no_partial_log(tmp_path, monkeypatch, capsys):
    server = RosbridgeServer(free_port())  # never started: nothing listens on its port
    d = hardware_rig_dict(I2C_RIG, server)
    d["robot"]["rosbridge"]["connect_timeout_s"] = 1.0
    rig_path = write_rig(d, tmp_path / "r.toml")
    plant = RobotPlant(load_rig(rig_path), server)
    plant.install(monkeypatch)
    out = tmp_path / "x.mcap"
    r = cli(capsys, "collect", "--rig", rig_path, "--duration", "2", "-o", out, "--quiet")
    assert r.code == 2
    err = r.err.strip().splitlines()
    assert len(err) == 1 and "cannot reach rosbridge" in err[0]
    assert not out.exists()
    assert plant.vr.shutdowns == 1 and plant.bus.closed >= 1  # what had connected was released
    server.close()


def test_rosbridge_magnetic_rig_with_a_connection_drop_and_dry_run(tmp_path, monkeypatch, capsys):
    with RosbridgeServer() as server:
        d = hardware_rig_dict(ROS_RIG, server)
        rig_path = write_rig(d, tmp_path / "ros.toml")
        plant = RobotPlant(load_rig(rig_path), server)
        plant.install(monkeypatch)
        plant.start_firmware(rate_hz=100.0)
        _later(1.8, server.drop_clients)  # a network blip in the middle of the session
        out = tmp_path / "ros.mcap"
        try:
            r = cli(
                capsys,
                "collect",
                "--rig",
                rig_path,
                "--duration",
                DURATION_S,
                "-o",
                out,
                "--quiet",
                "--dry-run",
            )
        finally:
            plant.stop()
        assert r.code == 0
        # --dry-run: every source ran, the sink connected, nothing was commanded
        assert server.received(plant.target_topic) == []
        assert plant.target_topic not in server.advertised
    log = read_log(out)
    assert TOPIC_TARGET not in log.streams
    mag, trk = log.stream(TOPIC_MAGNETIC), log.stream(TOPIC_TRACKER_STATE)
    # the magnetic stream has the gap; the trackers kept logging through it
    gap = int(np.argmax(np.diff(mag.log_time_ns)))
    t0, t1 = mag.log_time_ns[gap], mag.log_time_ns[gap + 1]
    assert t1 - t0 > 0.3e9
    during = np.count_nonzero((trk.log_time_ns > t0) & (trk.log_time_ns < t1))
    assert during > 0.5 * 90 * (t1 - t0) / 1e9
    assert len(mag) > 0.5 * 100 * DURATION_S
    # header stamp (robot clock, 25 ms behind) -> publish time; receive time -> log time
    lag = (mag.log_time_ns - mag.publish_time_ns) / 1e6
    assert 25 <= np.median(lag) < 40
    events = log.stream(TOPIC_EVENTS)["message"].tolist()
    assert any("magnetic: rosbridge connection" in e and "lost" in e for e in events)
    assert any("magnetic: rosbridge reconnected" in e and "gap" in e for e in events)


def test_devices_command_with_a_rig_checks_every_link(tmp_path, monkeypatch, capsys):
    with RosbridgeServer() as server:
        rig_path = write_rig(hardware_rig_dict(I2C_RIG, server), tmp_path / "robot.toml")
        plant = RobotPlant(load_rig(rig_path), server)
        plant.install(monkeypatch)
        r = cli(capsys, "devices", "--rig", rig_path, "--json")
        assert r.code == 0
        report = json.loads(r.out)
        assert {t["serial"]: t["rig_role"] for t in report["trackers"] if t["rig_role"]} == {
            "LHR-1A2B3C4D": "base",
            "LHR-5E6F7A8B": "moving",
        }
        assert report["i2c"]["found"] == [{"channel": k, "address": "0x35"} for k in range(4)]
        assert all(s["found"] for s in report["i2c"]["configured"])
        assert report["rosbridge"] == {"robot": "reachable"}
        assert all(chip.configures == 0 for chip in plant.sensors)  # probing never configures
        # a sensor gone from its channel: named, exit 2
        plant.bus.devices[2].clear()
        r = cli(capsys, "devices", "--rig", rig_path)
        assert r.code == 2
        assert "sensor 2: channel 2 address 0x35: MISSING" in r.out
        assert (
            r.err.strip()
            == "error: magnetic.i2c.sensors: sensor 2 (channel 2, address 0x35) does not answer"
        )


@pytest.mark.parametrize(
    ("module", "rig", "what"),
    [
        ("smbus2", I2C_RIG, 'magnetic.source = "tle493d-i2c"'),
        ("openvr", I2C_RIG, 'trackers.source = "openvr"'),
        ("roslibpy", ROS_RIG, "the rosbridge backends"),
    ],
)
def test_a_missing_hardware_package_is_one_line_naming_the_extra(
    tmp_path, monkeypatch, capsys, module, rig, what
):
    import sys

    monkeypatch.setitem(sys.modules, module, None)  # as if never installed
    server = RosbridgeServer(free_port())  # never started: nothing should get that far
    rig_path = write_rig(hardware_rig_dict(rig, server), tmp_path / "r.toml")
    RobotPlant(load_rig(rig_path), server).install(monkeypatch)  # the rest of the robot is there
    out = tmp_path / "x.mcap"
    r = cli(capsys, "collect", "--rig", rig_path, "--duration", "1", "-o", out, "--quiet")
    assert r.code == 2
    assert what in r.error_line and f"'{module}'" in r.error_line
    assert "pip install 'joint-calib[robot]'" in r.error_line
    assert not out.exists()
    server.close()
