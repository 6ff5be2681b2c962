"""`joint-calib collect` and `info`: rates, clean stops, crash recovery, refusal to overwrite."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from collect.log_format import (
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRACKER_TRUTH,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    read_log,
)
from joint_calib.rig import load_rig

from .conftest import run_cli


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
        assert key in session
    assert session["seed"] == "3"
    assert log.rig == load_rig()  # the full rig, as loaded, round-trips
    assert b"[sim.robot]" in log.attachments["rig.toml"]
    truth = log.meta_json("sim_truth")
    assert {"mount_base_quat", "mount_moving_quat", "tracker_to_magnetic_offset_ns"} <= set(truth)
    devices = log.metadata["devices"]
    assert devices["base_tracker_serial"] == "LHR-SIM0BASE"


def test_seeded_runs_are_reproducible(tmp_path: Path) -> None:
    from collect.recorder import record

    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    record(load_rig(), a, duration_s=5, seed=11, speed="max")
    record(load_rig(), b, duration_s=5, seed=11, speed="max")
    la, lb = read_log(a), read_log(b)
    for topic in (TOPIC_MAGNETIC, TOPIC_TARGET, TOPIC_TRACKER_RELATIVE):
        ta = la.stream(topic).log_time_ns - int(la.metadata["session"]["start_time_ns"])
        tb = lb.stream(topic).log_time_ns - int(lb.metadata["session"]["start_time_ns"])
        np.testing.assert_array_equal(ta, tb)
        for key, col in la.stream(topic).columns.items():
            np.testing.assert_array_equal(col, lb.stream(topic).columns[key], err_msg=f"{topic} {key}")


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    out = tmp_path / "a.mcap"
    out.write_bytes(b"keep me")
    res = run_cli("collect", "--duration", "1", "--speed", "max", "-o", out)
    assert res.returncode == 2 and "--force" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert out.read_bytes() == b"keep me"
    res = run_cli("collect", "--duration", "1", "--speed", "max", "-o", out, "--force", "--quiet")
    assert res.returncode == 0, res.stderr
    assert read_log(out).recovery.complete


def _start_realtime(out: Path, duration: float = 60) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "joint_calib", "collect", "--duration", str(duration), "-o", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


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
    assert res.returncode == 2 and "not an MCAP file" in res.stderr and "Traceback" not in res.stderr
