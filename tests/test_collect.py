"""`joint-calib collect` and `info`: rates, clean stops, crash recovery, refusal to overwrite."""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from joint_calib.collect.log_format import (
    INJECT_DROPPED,
    INJECT_ERROR_VALUE,
    INJECT_FROZEN,
    INJECT_SPIKE,
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRACKER_TRUTH,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TRACKER_INJECT_DROPOUT,
    TRACKER_INJECT_JUMP,
    TRACKING_RUNNING_OK,
    read_log,
)
from joint_calib.rig import load_rig
from tests.helpers import RECORDINGS, assert_same_session_data, cli, run_cli, start_cli


def test_every_channel_at_its_configured_rate(sim_log: Path) -> None:
    rig = load_rig()
    log = read_log(sim_log)
    assert log.recovery.complete
    duration = 60.0
    expected = {
        TOPIC_MAGNETIC: rig.magnetic.rate_hz,
        TOPIC_SIM_TRUTH: rig.magnetic.rate_hz,
        TOPIC_TARGET: rig.trajectory.target_rate_hz,
        TOPIC_TRACKER_BASE: rig.trackers.rate_hz,
        TOPIC_TRACKER_MOVING: rig.trackers.rate_hz,
        TOPIC_TRACKER_RELATIVE: rig.trackers.rate_hz,
        TOPIC_TRACKER_STATE: rig.trackers.rate_hz,
        TOPIC_SIM_TRACKER_TRUTH: rig.trackers.rate_hz,
    }
    for topic, rate in expected.items():
        stream = log.stream(topic)
        want = rate * duration
        assert abs(len(stream) - want) <= 0.03 * want, (topic, len(stream), want)
        # per-channel times are monotonic on both clocks
        assert np.all(np.diff(stream.log_time_ns) > 0), topic
        assert np.all(np.diff(stream.publish_time_ns) > 0), topic


def test_log_is_self_describing(sim_log: Path) -> None:
    log = read_log(sim_log, topics=[])
    assert log.metadata["format"] == {"name": "joint-calib-log", "version": "1"}
    session = log.metadata["session"]
    for key in ("software_version", "start_time_utc", "command_line", "seed", "host"):
        assert session[key], key
    assert session["seed"] == "3"
    from datetime import datetime

    from joint_calib import __version__

    start = datetime.fromisoformat(session["start_time_utc"])
    assert start.utcoffset() is not None and start.utcoffset().total_seconds() == 0  # UTC, said so
    assert abs(start.timestamp() - int(session["start_time_ns"]) / 1e9) < 1e-3
    first = read_log(sim_log, topics=[TOPIC_MAGNETIC]).stream(TOPIC_MAGNETIC).log_time_ns[0]
    assert 0 <= first - int(session["start_time_ns"]) < 1e9  # the start of this very session
    assert session["software_version"] == __version__ and session["host"] == platform.node()
    assert log.rig == load_rig()  # the full rig, as loaded, round-trips
    assert b"[sim.robot]" in log.attachments["rig.toml"]
    truth = log.meta_json("sim_truth")
    assert {"mount_base_quat", "mount_moving_quat", "tracker_to_magnetic_offset_ns"} <= set(truth)
    devices = log.metadata["devices"]
    assert (
        devices["base_tracker_serial"] == "LHR-SIM0BASE"
        and devices["moving_tracker_serial"] == "LHR-SIM0MOVE"
    )
    assert json.loads(devices["sensor_ids"]) == load_rig().magnetic.sensor_ids


def test_seeded_runs_are_reproducible(tmp_path: Path) -> None:
    from joint_calib.collect.recorder import record

    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    record(load_rig(), a, duration_s=5, seed=11, speed="max")
    record(load_rig(), b, duration_s=5, seed=11, speed="max")
    la, lb = read_log(a), read_log(b)
    for topic in (TOPIC_MAGNETIC, TOPIC_TARGET, TOPIC_TRACKER_RELATIVE):
        ta = la.stream(topic).log_time_ns - int(la.metadata["session"]["start_time_ns"])
        tb = lb.stream(topic).log_time_ns - int(lb.metadata["session"]["start_time_ns"])
        np.testing.assert_array_equal(ta, tb)
        for key, col in la.stream(topic).columns.items():
            np.testing.assert_array_equal(
                col, lb.stream(topic).columns[key], err_msg=f"{topic} {key}"
            )


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    out = tmp_path / "a.mcap"
    out.write_bytes(b"keep me")
    res = run_cli("collect", "--duration", "1", "--speed", "max", "-o", out)
    assert (
        res.returncode == 2
        and "--force" in res.stderr
        and len(res.stderr.strip().splitlines()) == 1
    )
    assert out.read_bytes() == b"keep me"
    res = run_cli("collect", "--duration", "1", "--speed", "max", "-o", out, "--force", "--quiet")
    assert res.returncode == 0, res.stderr
    assert read_log(out).recovery.complete


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "-5", "--speed", "max"], "--duration -5.0: expected a positive number"),
        (["--duration", "nan", "--speed", "max"], "--duration nan: expected a positive number"),
        (["--duration", "inf"], "--duration inf: expected a positive number"),
        (["--duration", "0", "--speed", "max"], "--speed max needs a --duration > 0"),
        (["--rig", "{tmp}/old.mcap"], "not a text file"),
        (["-o", "{tmp}"], "expected a .mcap file name"),
        (["-o", "{tmp}/folder.mcap"], "is a folder"),
        (["-o", "{tmp}/session.txt"], "expected a .mcap file name"),
        (
            ["-o", "{tmp}/old.mcap/a.mcap"],
            "is a file, not a folder",
        ),  # a file where a folder should be
    ],
    ids=[
        "negative",
        "nan",
        "inf",
        "zero-at-max-speed",
        "log-as-rig",
        "folder-no-name",
        "folder",
        "not-mcap",
        "unwritable",
    ],
)
def test_bad_collect_arguments_are_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture, args: list[str], message: str
) -> None:
    (tmp_path / "folder.mcap").mkdir()
    (tmp_path / "old.mcap").write_bytes(b"\x89MCAP0\r\n\x00\xff")
    args = [a.format(tmp=tmp_path) for a in args]
    if "-o" not in args:
        args += ["-o", str(tmp_path / "a.mcap")]
    before = sorted(p.name for p in tmp_path.iterdir())
    # in this process (fast; the subprocess runs above cover the real entry point)
    r = cli(capsys, "collect", "--duration", "1", "--speed", "max", "--quiet", *args)
    assert r.code == 2
    err = r.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no partial log left behind


def test_a_missing_output_folder_is_created_as_by_every_command(tmp_path, capsys) -> None:
    out = tmp_path / "new" / "deeper" / "a.mcap"
    r = cli(capsys, "collect", "--duration", "1", "--speed", "max", "--quiet", "-o", out)
    assert r.code == 0, r.err
    assert read_log(out).recovery.complete


def test_a_second_writer_of_the_same_log_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "busy.mcap"
    proc = _start_realtime(out)
    try:
        _wait_for_data(out, proc, 0.5)
        for force in ([], ["--force"]):
            res = run_cli("collect", "--duration", "1", "--speed", "max", "-o", out, *force)
            assert res.returncode == 2
            line = res.stderr.strip().splitlines()
            assert len(line) == 1, res.stderr
            assert "already exists" in line[0] or "another joint-calib process" in line[0]
        # the first writer is untouched: still running, its log still growing
        size = out.stat().st_size
        time.sleep(1.5)
        assert proc.poll() is None and out.stat().st_size > size
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert read_log(out).recovery.complete


class _Stats:
    def __init__(self, name, hz, count, gaps, last):
        self.name, self.expected_hz, self.count, self.gaps, self.last_t_ns = (
            name,
            hz,
            count,
            gaps,
            last,
        )

    def rate(self, now_ns, window_s):
        return self.expected_hz


class _Rec:
    def __init__(self, elapsed, duration, hz, gaps, state):
        self.clock = type("C", (), {"realtime": True, "now_ns": lambda self: 0})()
        self._elapsed, self._duration, self.tracker_state = elapsed, duration, state
        self.stats = {
            n: _Stats(n, h, 10**9, gaps, 0)
            for n, h in zip(("magnetic", "trackers", "target"), hz, strict=True)
        }

    def elapsed_s(self):
        return self._elapsed

    def remaining_s(self):
        return None if self._duration is None else self._duration - self._elapsed


@pytest.mark.parametrize(
    ("elapsed", "duration", "hz", "gaps", "state"),
    [
        (12.3, 60, (65, 90, 50), 0, "base:ok moving:ok"),
        (0.0, None, (65, 90, 50), 0, "-"),
        (86399.9, 86400, (10000, 2000, 1000), 123456, "base:LOST moving:LOST"),
        (1e7, None, (10000, 2000, 1000), 10**9, "base:ok moving:LOST"),
    ],
)
def test_the_status_line_fits_80_columns(elapsed, duration, hz, gaps, state) -> None:
    from joint_calib.collect.status_display import status_line

    line = status_line(_Rec(elapsed, duration, hz, gaps, state))
    assert len(line) <= 80, line
    assert f"{hz[0]}" in line  # the rates are what it is for
    if "LOST" in state:
        assert "LOST" in line


def _start_realtime(out: Path, duration: float = 60) -> subprocess.Popen:
    return start_cli("collect", "--duration", duration, "-o", out, cwd=None)


def _wait_for_data(out: Path, proc: subprocess.Popen, seconds: float) -> None:
    deadline = time.monotonic() + 60
    while not (out.exists() and out.stat().st_size > 0):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "collect never created its log"
        time.sleep(0.05)
    time.sleep(seconds)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_during_realtime_run_leaves_a_finished_log(tmp_path: Path, sig: int) -> None:
    out = tmp_path / "rt.mcap"
    proc = _start_realtime(out)
    _wait_for_data(out, proc, 3.0)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopped by signal" in err
    log = read_log(out)
    assert log.recovery.complete
    n = len(log.stream(TOPIC_MAGNETIC))
    assert 2.0 * 65 * 0.8 < n < 30 * 65, n  # about three seconds of real-time data


def test_sigkill_loses_at_most_about_one_second(tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    proc = _start_realtime(out)
    _wait_for_data(out, proc, 4.0)
    t_kill = time.time_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    log = read_log(out)
    assert not log.recovery.complete
    last = max(s.log_time_ns[-1] for s in log.streams.values() if len(s))
    lost_s = (t_kill - last) / 1e9
    assert lost_s < 1.3, f"lost {lost_s:.2f} s"
    # info recovers the same and says so
    res = run_cli("info", out, "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["complete"] is False
    assert summary["recovered"]["messages"] == sum(len(s) for s in log.streams.values())
    human = run_cli("info", out)
    assert "TRUNCATED" in human.stdout and "recovered" in human.stdout


def test_info_reports_channels_rates_and_validity(sim_log: Path) -> None:
    res = run_cli("info", sim_log, "--json")
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    assert s["complete"] and s["simulated"]
    mag = s["channels"][TOPIC_MAGNETIC]
    assert abs(mag["median_rate_hz"] - 65.0) < 1.0 and mag["gaps"] == 0 and mag["monotonic"]
    assert s["trackers"]["base"]["valid_percent"] == 100.0  # the default rig has no dropouts
    assert set(s["sensor_faults"]) == {"0", "1", "2", "3"}


def test_info_on_a_non_mcap_file(tmp_path: Path) -> None:
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    res = run_cli("info", bad)
    assert (
        res.returncode == 2 and "not an MCAP file" in res.stderr and "Traceback" not in res.stderr
    )


# ---- the sample logs in recordings/ --------------------------------------------------------------


def _onsets(mask: np.ndarray) -> np.ndarray:
    """Number of runs of True per column."""
    m = mask.astype(np.int8)
    return (np.diff(np.concatenate([np.zeros((1,) + m.shape[1:], np.int8), m]), axis=0) == 1).sum(
        axis=0
    )


def test_clean_recording_is_clean() -> None:
    log = read_log(RECORDINGS / "clean.mcap")
    assert log.recovery.complete and log.is_simulated
    assert (log.stream(TOPIC_SIM_TRUTH)["injected"] == 0).all()
    assert (log.stream(TOPIC_MAGNETIC)["status"] == 0).all()
    assert len(log.stream(TOPIC_MAGNETIC)) == len(log.stream(TOPIC_SIM_TRUTH))  # nothing dropped
    state = log.stream(TOPIC_TRACKER_STATE)
    assert state["pose_valid"].all() and (state["tracking_result"] == TRACKING_RUNNING_OK).all()
    assert (log.stream(TOPIC_SIM_TRACKER_TRUTH)["injected"] == 0).all()


def test_faulty_recording_holds_every_fault_kind() -> None:
    """recordings/README.md: spikes, frozen runs, error values, dropped readings, tracker dropouts
    with an offset jump after each loss; counted from the simulator's truth, seen in the data."""
    log = read_log(RECORDINGS / "faulty.mcap")
    assert log.recovery.complete
    truth, mag = log.stream(TOPIC_SIM_TRUTH), log.stream(TOPIC_MAGNETIC)
    inj = truth["injected"]
    for bit in (INJECT_SPIKE, INJECT_FROZEN, INJECT_ERROR_VALUE, INJECT_DROPPED):
        assert _onsets((inj & bit) > 0).sum() >= 3, bit
    dropped = ((inj & INJECT_DROPPED) > 0).all(axis=1)
    assert len(mag) == len(truth) - dropped.sum()  # a dropped reading is absent from /magnetic
    kept = inj[~dropped]
    assert np.array_equal(truth.publish_time_ns[~dropped], mag.publish_time_ns)
    error_value = (kept & INJECT_ERROR_VALUE) > 0
    assert np.array_equal((mag["status"] & SENSOR_ERROR_VALUE) > 0, error_value)
    assert np.allclose(mag["field_mT"][error_value], -266.24, atol=1e-3)
    frozen = (mag["status"] & SENSOR_FROZEN) > 0
    assert frozen.sum() > 10 and (kept[frozen] & INJECT_FROZEN).all()
    spike = (kept & INJECT_SPIKE) > 0
    size = np.linalg.norm(mag["field_mT"] - truth["field_true_mT"][~dropped], axis=-1)
    assert np.median(size[spike]) > 5.0  # there in the values, though no driver could flag them

    state, tt = log.stream(TOPIC_TRACKER_STATE), log.stream(TOPIC_SIM_TRACKER_TRUTH)
    lost = ~state["pose_valid"]
    assert (_onsets(lost) >= 2).all()  # both trackers lose tracking, more than once
    assert np.array_equal(lost, (tt["injected"] & TRACKER_INJECT_DROPOUT) > 0)
    assert (state["tracking_result"][lost] != TRACKING_RUNNING_OK).all()
    assert (state["tracking_result"][~lost] == TRACKING_RUNNING_OK).all()
    jump = (tt["injected"] & TRACKER_INJECT_JUMP) > 0
    for k in range(2):
        regained = np.flatnonzero(lost[:-1, k] & ~lost[1:, k]) + 1
        assert len(regained) and jump[regained, k].all(), k  # every loss ends in an offset jump


def test_truncated_recording_is_a_prefix_of_its_session(tmp_path: Path) -> None:
    """Cut as a crash leaves a file: what info recovers is exactly the start of the same session."""
    from joint_calib.collect.recorder import record

    cut = read_log(RECORDINGS / "truncated.mcap")
    assert not cut.recovery.complete and 0.3 < cut.recovery.fraction < 1.0
    full_path = tmp_path / "full.mcap"
    record(load_rig(), full_path, duration_s=20, seed=3, speed="max")  # recordings/README.md
    full = read_log(full_path)
    t0_cut, t0_full = (int(x.metadata["session"]["start_time_ns"]) for x in (cut, full))
    for topic in (TOPIC_MAGNETIC, TOPIC_TRACKER_RELATIVE, TOPIC_TARGET):
        a, b = cut.stream(topic), full.stream(topic)
        n = len(a)
        assert 0 < n < len(b), topic
        np.testing.assert_allclose(
            a.log_time_ns - t0_cut, b.log_time_ns[:n] - t0_full, atol=1e3, err_msg=topic
        )
    res = run_cli("info", RECORDINGS / "truncated.mcap", "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["complete"] is False
    assert summary["recovered"]["messages"] == sum(len(s) for s in cut.streams.values())


@pytest.mark.parametrize("name", ["clean.mcap", "faulty.mcap", "legacy.mcap"])
def test_recordings_are_what_the_current_code_makes(tmp_path: Path, name: str) -> None:
    """Deterministic from their seeds: regenerating gives the committed data (floats to 1e-12,
    the rest to the bit), every column of every stream (else rerun `python
    recordings/make_recordings.py` after changing the simulator). So a change made for speed
    alone cannot change the data."""
    import importlib.util

    from joint_calib.collect.recorder import record

    spec = importlib.util.spec_from_file_location(
        "make_recordings", RECORDINGS / "make_recordings.py"
    )
    maker = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(maker)
    rig_path, duration, seed = maker.RECORDINGS[name]
    fresh_path = tmp_path / name
    record(
        load_rig(rig_path),
        fresh_path,
        duration_s=duration,
        seed=seed,
        speed="max",
        rig_path=rig_path,
    )
    hint = f"recordings/{name} is stale: run python recordings/make_recordings.py"
    # the committed files were written on another machine: an AVX2 CPU regenerates 14 of 16,200
    # tracker positions one ulp apart from the AVX-512 one that wrote them, so floats agree to
    # 1e-12 (a picometre, a pico-mT), everything else to the bit
    assert_same_session_data(RECORDINGS / name, fresh_path, hint, float_tol=1e-12)


def test_max_speed_steps_of_several_windows_write_the_same_log(tmp_path: Path, monkeypatch) -> None:
    """`--speed max` reads ten device windows per step: the log is the one that a window at a
    time writes, on rigs whose faults look back from a window's start (long chains of frozen
    readings, tracker losses with decaying jumps), with the bus delivery, and at rates so low
    that a window holds a single sample, for a length that is no multiple of the step."""
    from joint_calib.collect import recorder
    from joint_calib.rig import resolve_rig_path, rig_from_dict

    legacy = resolve_rig_path("sim-roboy-legacy")
    faults = {"spike_rate_hz": 2.0, "frozen_rate_hz": 1.5, "error_value_rate_hz": 1.0}
    for base, seed, rates in ((None, 21, None), (legacy, 22, None), (None, 23, (1.5, 1.2))):
        d = load_rig(base).to_dict()
        d["sim"]["trackers"].update({"dropout_rate_hz": 0.5, "jump_deg": 3.0})
        if rates:
            d["magnetic"]["rate_hz"], d["trackers"]["rate_hz"] = rates
        else:
            d["sim"]["magnetic"]["faults"].update(faults, drop_probability=0.05)
        rig = rig_from_dict(d)
        logs = []
        for step in (1, recorder.MAX_SPEED_STEP_WINDOWS):
            monkeypatch.setattr(recorder, "MAX_SPEED_STEP_WINDOWS", step)
            logs.append(tmp_path / f"{seed}-{step}.mcap")
            recorder.record(rig, logs[-1], duration_s=23.7 if not rates else 41.3, seed=seed,
                            speed="max")  # fmt: skip
        log = read_log(logs[0])
        tracker = log.stream(TOPIC_SIM_TRACKER_TRUTH)["injected"]
        assert (tracker & TRACKER_INJECT_DROPOUT).any(), seed
        if not rates:
            injected = log.stream(TOPIC_SIM_TRUTH)["injected"]
            assert (injected & INJECT_FROZEN).any() and (injected & INJECT_DROPPED).any()
            assert (tracker & TRACKER_INJECT_JUMP).any()
        assert_same_session_data(*logs, hint=f"rig {base or 'default'}, rates {rates}")


def test_rig_attachment_agrees_with_the_rig_that_ran(tmp_path: Path) -> None:
    import tomllib

    from joint_calib.collect.recorder import record
    from joint_calib.rig import rig_from_dict

    rig = load_rig()
    changed = rig.model_copy(
        update={"magnetic": rig.magnetic.model_copy(update={"rate_hz": 100.0})}
    )
    out = tmp_path / "changed.mcap"
    record(changed, out, duration_s=2, seed=1, speed="max")  # a rig built in code, no file
    log = read_log(out, topics=[])
    attached = rig_from_dict(tomllib.loads(log.attachments["rig.toml"].decode()))
    assert attached == log.rig == changed


def test_the_real_time_clock_keeps_monotonic_time_and_reports_a_wall_step():
    """collect's real-time clock: stamps since the epoch, durations on the monotonic clock; a
    step of the wall clock moves neither, and is reported once (an event in the log)."""
    from joint_calib.collect.backends.ticker import SteadyWallClock

    wall, mono = [1_800_000_000_000_000_000], [5_000_000_000]
    clock = SteadyWallClock(lambda: wall[0], lambda: mono[0])
    t0 = clock.now_ns()
    assert t0 == wall[0]
    mono[0] += 1_000_000_000
    wall[0] += 1_000_000_000
    assert clock.now_ns() - t0 == 1_000_000_000 and clock.wall_step_s() == 0.0
    wall[0] -= 3600 * 1_000_000_000  # the user sets the clock back an hour
    mono[0] += 20_000_000
    assert clock.now_ns() - t0 == 1_020_000_000  # durations unmoved
    assert clock.wall_step_s() == pytest.approx(-3600.02)
    assert clock.wall_step_s() == 0.0  # reported once
