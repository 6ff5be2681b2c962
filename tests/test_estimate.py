"""`joint-calib estimate`: the simulated joint, the robot over a local rosbridge server, the
watchdog, clean stops and refusals, the session's log and its review.

The rosbridge server and the robot's firmware are the fakes in ``tests/fakes/`` (a real websocket
server speaking rosbridge's JSON protocol); the estimate process is the real command, in this
process (``cli``) or as a subprocess where signals or exit codes are the point.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from joint_calib.collect.log_format import (
    TOPIC_EVENTS,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_RELATIVE,
    estimate_topic,
    read_log,
)
from joint_calib.collect.sim import simulate
from joint_calib.rig import load_rig, rig_from_dict
from tests.fakes.magnetic_firmware import TOPIC as MAGNETIC_TOPIC
from tests.fakes.magnetic_firmware import FakeJoint, FakeMagneticFirmware
from tests.fakes.rosbridge_server import RosbridgeServer, free_port
from tests.helpers import REPO, CliResult, cli, overflowing_model, run_cli, start_cli

# the robot's body parts and their MagneticSensor ids (Roboy's estimator node)
PARTS = {"shoulder_left": 0, "shoulder_right": 1, "head": 2, "hand_right": 3, "hand_left": 4}
LSTM_TOPIC = "/roboy/pinky/sensing/lstm_joint_states"


def robot_rig(tmp: Path, name: str, port: int, **magnetic) -> Path:
    """The default rig as one of the robot's joints whose readings come over rosbridge."""
    d = load_rig().to_dict()
    d["joint"].update(name=name, id=PARTS[name])
    d["robot"]["joint_names"] = [f"{name}_axis{i}" for i in range(3)]
    d["magnetic"]["source"] = "rosbridge"
    d["magnetic"]["rosbridge"] = {"host": "127.0.0.1", "port": port, "connect_timeout_s": 2.0}
    d["magnetic"].update(magnetic)
    rig_from_dict(d)  # valid
    path = tmp / f"{name}.toml"
    path.write_text(tomli_w.dumps(d))
    return path


def stamp_ns(msg: dict) -> int:
    st = msg["header"]["stamp"]
    return st["secs"] * 1_000_000_000 + st["nsecs"]


def part_of(msg: dict) -> str:
    return msg["name"][0].rsplit("_axis", 1)[0]


class Robot:
    """The fake rosbridge server with the robot's firmware on it, and what reached it."""

    def __init__(self, tmp: Path, parts: list[str], field: np.ndarray, **rig_kw):
        self.server = RosbridgeServer().start()
        self.rigs = [robot_rig(tmp, p, self.server.port, **rig_kw) for p in parts]
        self.parts = parts
        self.firmware = FakeMagneticFirmware(
            self.server, [FakeJoint(PARTS[p], [0, 1, 2, 3], field) for p in parts]
        )
        self.states: list[tuple[int, dict]] = []
        self.status: list[tuple[int, dict]] = []
        self.server.on_publish(LSTM_TOPIC, lambda t, m: self.states.append((t, m)))
        self.server.on_publish(LSTM_TOPIC + "/status", lambda t, m: self.status.append((t, m)))

    def args(self, model: Path) -> list[str]:
        out: list[str] = []
        for r in self.rigs:
            out += ["--rig", str(r), "--model", str(model)]
        return out

    def start_when_subscribed(self) -> None:
        assert self.server.wait_for_subscriber(MAGNETIC_TOPIC, 30)
        self.firmware.start()

    def close(self) -> None:
        self.firmware.stop()
        self.server.close()


@pytest.fixture(scope="module")
def field() -> np.ndarray:
    return simulate(load_rig(), 5, 20.0).magnetic.field_mT


def run_in_thread(capsys, args: list[str]) -> tuple[threading.Thread, dict]:
    box: dict = {}

    def go() -> None:
        box["result"] = cli(capsys, *args)

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th, box


# ---- the simulated default -------------------------------------------------------------------


def test_simulated_joint_works_out_of_the_box_and_records_everything(
    trained_lstm, tmp_path, capsys
):
    log_path = tmp_path / "live.mcap"
    r = cli(
        capsys, "estimate", "--model", trained_lstm, "--duration", "3", "-o", log_path, "--json"
    )
    assert r.code == 0, r.err
    s = json.loads(r.out)
    j = s["joints"]["shoulder_left"]
    assert j["readings_estimated"] >= 150 and j["readings_skipped"] == 0
    assert "not published" in r.err  # no rosbridge in the simulated rig: said, not an error
    log = read_log(log_path)
    mag, est = log.stream(TOPIC_MAGNETIC), log.stream(estimate_topic("shoulder_left"))
    # the inputs exactly as collect writes them, and one estimate per reading
    for topic in (TOPIC_SIM_TRUTH, TOPIC_TARGET, TOPIC_TRACKER_RELATIVE, TOPIC_EVENTS):
        assert len(log.stream(topic)), topic
    with_reading = est["reading_time_ns"] > 0
    assert with_reading.sum() == len(mag) == j["readings_estimated"]
    np.testing.assert_array_equal(np.sort(est.publish_time_ns[with_reading]), mag.publish_time_ns)
    assert set(est["status"][with_reading]) <= {"ok", "degraded"}
    assert np.isfinite(est["q"][with_reading]).all()
    assert (est.log_time_ns[with_reading] >= est["reading_time_ns"][with_reading]).all()
    assert log.rig.joint.name == "shoulder_left" and log.meta_json("estimate")["model"] == "lstm"
    # the live error against the simulator's truth is the report's, from the log
    errs = est["error_deg"][with_reading]
    assert np.isfinite(errs).all()
    assert j["error_vs_reference_deg"]["median"] == pytest.approx(np.median(errs), rel=1e-6)
    # every later stage reads the session's log as any other log
    info = run_cli("info", log_path, timeout=120, cwd=REPO)
    assert info.returncode == 0, info.stderr


def test_report_scores_the_estimates_as_evaluate_does(trained_lstm, tmp_path, capsys):
    log_path = tmp_path / "live.mcap"
    r = cli(
        capsys,
        "estimate",
        "--model",
        trained_lstm,
        "--duration",
        "4",
        "-o",
        log_path,
        "--report",
        "--json",
    )
    assert r.code == 0, r.err
    acc = json.loads(r.out)["joints"]["shoulder_left"]["accuracy"]
    truth = acc["vs_simulator_truth"]
    assert truth["frames"] > 200 and set(truth) >= {"mse_rad2", "rmse_deg", "geodesic_deg"}
    trackers = acc["vs_trackers"]  # the trackers through the session's own calibration
    assert trackers["frames"] > 100, trackers
    # the trackers' ground truth is the simulator's truth up to tracker noise and calibration
    assert abs(trackers["geodesic_deg"]["median"] - truth["geodesic_deg"]["median"]) < 1.0


def test_viz_draws_a_sessions_estimates_against_the_truth(trained_lstm, tmp_path, capsys):
    import rerun.chunk as rrc

    log_path = tmp_path / "live.mcap"
    assert (
        cli(capsys, "estimate", "--model", trained_lstm, "--duration", "2", "-o", log_path).code
        == 0
    )
    out = tmp_path / "live.rrd"
    r = cli(capsys, "viz", log_path, "-o", out)
    assert r.code == 0, r.err
    rows: dict[str, int] = {}
    for chunk in rrc.RrdReader(out).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    est = read_log(log_path).stream(estimate_topic("shoulder_left"))
    assert rows["/angles/q0/estimated"] == len(est)
    assert rows["/error/estimate_deg"] == len(est)
    assert rows["/joint/ball_estimated"] == int(np.isfinite(est["quat"]).all(axis=1).sum())


def test_sigterm_stops_cleanly_with_a_whole_log(trained_lstm, tmp_path):
    log_path = tmp_path / "live.mcap"
    proc = start_cli("estimate", "--model", trained_lstm, "-o", log_path)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            log_path.exists() and log_path.stat().st_size > 50_000
        ):
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "stopped by signal" in out
    log = read_log(log_path)
    assert log.recovery.complete  # finished, footer and all
    assert "session stopped (signal)" in list(log.stream(TOPIC_EVENTS)["message"])


# ---- the robot over rosbridge ----------------------------------------------------------------


def test_five_joints_share_one_subscription_and_publish_joint_states(
    trained_lstm, tmp_path, capsys, field
):
    robot = Robot(tmp_path, list(PARTS), field)
    try:
        th, box = run_in_thread(
            capsys, ["estimate", *robot.args(trained_lstm), "--duration", "4", "--json"]
        )
        robot.start_when_subscribed()
        th.join(60)
    finally:
        robot.close()
    r: CliResult = box["result"]
    assert r.code == 0, r.err
    subs = [op for op in robot.server.ops if op.get("op") == "subscribe"]
    assert [op["topic"] for op in subs] == [MAGNETIC_TOPIC]  # one subscription for all joints
    summary = json.loads(r.out)
    sent = {(jid, st) for jid, st, _ in robot.firmware.sent}
    by_part: dict[str, list[dict]] = {}
    for _, msg in robot.states:
        by_part.setdefault(part_of(msg), []).append(msg)
    assert set(by_part) == set(PARTS)
    # nothing dropped but while the link did not drain (a loaded machine's round trip beyond
    # max_round_trip_s): dropped then, never queued
    pub = summary["published"]
    assert pub["dropped"] == pub["dropped_link_not_draining"], pub
    missing = 0
    for part, msgs in by_part.items():
        j = summary["joints"][part]
        valid = [m for m in msgs if m["position"]]
        assert j["readings_skipped"] == 0
        short = j["estimates_published"] - j["estimates_invalid"] - len(valid)
        missing += short
        assert short >= 0
        for m in valid:
            # a valid sensor_msgs/JointState: the rig's names, three angles, the reading's stamp
            assert m["name"] == [f"{part}_axis{i}" for i in range(3)]
            assert len(m["position"]) == 3 and all(np.isfinite(m["position"]))
            assert m["velocity"] == [] and m["effort"] == []
            assert (PARTS[part], stamp_ns(m)) in sent  # a reading of this joint's id
        stamps = [stamp_ns(m) for m in valid]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        # no reading skipped: every one the firmware sent for this id while the session ran
        # came back as an estimate with its stamp
        ours = sorted(st for jid, st, _ in robot.firmware.sent if jid == PARTS[part])
        ran = [st for st in ours if stamps[0] <= st <= stamps[-1]]
        missing += len(set(ran) - {stamp_ns(m) for m in msgs})
    # each counted once per check; an estimate too old to leave on a loaded machine is dropped
    stale = sum(j["estimates_dropped_stale"] for j in summary["joints"].values())
    assert missing <= 2 * (pub["dropped_link_not_draining"] + stale)
    diag = [m for _, m in robot.status]
    assert diag and all(m["status"][0]["hardware_id"].startswith("joint id ") for m in diag)


def test_a_quiet_joint_and_an_all_flagged_joint_go_invalid_and_recover(
    trained_lstm, tmp_path, capsys, field
):
    parts = ["shoulder_left", "shoulder_right", "head"]
    robot = Robot(tmp_path, parts, field)
    try:
        th, box = run_in_thread(
            capsys,
            [
                "estimate",
                *robot.args(trained_lstm),
                "--duration",
                "9",
                "--json",
                "-o",
                str(tmp_path / "live.mcap"),
                # 0.5 s: the fake firmware shares this machine's cores and may itself stall for
                # a tenth of a second; the loop's exact bound is checked in test_live_loop
                "--watchdog-s",
                "0.5",
            ],
        )
        robot.start_when_subscribed()
        time.sleep(2.0)
        cut_at = time.time_ns()
        robot.firmware.cut(PARTS["shoulder_left"], 2.0)
        cut_after = time.time_ns()
        time.sleep(3.0)
        flag_at = time.time_ns()
        robot.firmware.flag_all(PARTS["shoulder_right"], 2.0)
        flag_after = time.time_ns()
        th.join(60)
    finally:
        robot.close()
    r = box["result"]
    assert r.code == 0, r.err
    summary = json.loads(r.out)
    off = robot.firmware.clock_offset_ns
    # judged by the stamps the firmware put on its readings, not by when anything arrived: the
    # timing of this shared machine decides nothing here (the watchdog's own bound is checked
    # on an injected clock in test_live_loop)

    def timeline(part):
        return [(stamp_ns(m), bool(m["position"])) for _, m in robot.states if part_of(m) == part]

    def events_of(part):
        return read_log(tmp_path / f"live-{part}.mcap").stream(TOPIC_EVENTS)["message"]

    def recovered(tl, part, after_ns):
        """Valid again after ``after_ns``: the last estimate valid, and every run of invalid ones
        there one the joint's own watchdog announced (this shared machine stalling the whole
        process past the watchdog time is a real gap in the readings, not a failure to
        recover; a flagged or faulty estimate would announce nothing of the kind)."""
        tail = [ok for t, ok in tl if t > after_ns]
        runs = sum(1 for a, b in zip([True, *tail], tail, strict=False) if a and not b)
        ev = read_log(tmp_path / f"live-{part}.mcap").stream(TOPIC_EVENTS)
        # an event's log time is the host's, a stamp the firmware's (``off`` ahead); 1 s early
        # for the watchdog's own delay
        late = ev.log_time_ns + off > after_ns - 1e9
        stalls = sum("no readings for" in e for e in ev["message"][late])
        return len(tail) > 20 and tail[-1] and stalls >= runs

    # the quiet joint: nothing valid stamped inside the cut, invalid estimates during it
    tl = timeline("shoulder_left")
    inside = [ok for t, ok in tl if cut_after + off < t < cut_at + 2e9 + off]
    assert inside and not any(inside)
    assert recovered(tl, "shoulder_left", cut_after + 2e9 + off + 5e8)
    # the flagged joint: every reading sent flagged is invalid, at once
    tl = timeline("shoulder_right")
    inside = [ok for t, ok in tl if flag_after + off <= t < flag_at + 2e9 + off]
    assert inside and not any(inside)
    assert recovered(tl, "shoulder_right", flag_after + 2e9 + off + 5e8)
    # each estimate of a flagged reading (its stamp one the firmware sent) counted as such; the
    # watchdog's own invalid estimates in a stall of this machine are stamped between readings
    sent = {stamp for jid, stamp, _ in robot.firmware.sent if jid == PARTS["shoulder_right"]}
    flagged_readings = [
        t for t, ok in tl if flag_after + off <= t < flag_at + 2e9 + off and t in sent
    ]
    assert flagged_readings
    assert summary["joints"]["shoulder_right"]["malformed"]["no usable sensor"] >= len(
        flagged_readings
    )
    # the third joint never had a reason to be flagged (a stall of this machine may make it
    # stale for a moment, which is the watchdog's business)
    head = [m for _, m in robot.status if m["status"][0]["name"] == "head estimate"]
    assert head and not any(m["status"][0]["level"] == 2 for m in head)
    events = events_of("shoulder_left")
    assert any("no readings" in e for e in events) and any("valid again" in e for e in events)
    assert any("no usable sensor" in e for e in events_of("shoulder_right"))
    flagged = [m for _, m in robot.status if m["status"][0]["name"] == "shoulder_right estimate"]
    assert any(m["status"][0]["level"] == 2 for m in flagged)  # ERROR while every sensor flagged


def publishing_to_a_fake_bridge(
    capsys, model: Path, seconds: float, robot=None, meanwhile=None
) -> tuple[dict, str, list[tuple[int, dict]]]:
    """The simulated joint publishing to a local rosbridge server for ``seconds``: ``robot(t, m)``
    runs on the server's loop at each JointState (after it is kept), ``meanwhile(server, got)``
    beside the session. Returns the summary, stderr and every JointState with its arrival."""
    server = RosbridgeServer().start()
    got: list[tuple[int, dict]] = []

    def on_joint_state(t: int, m: dict) -> None:
        got.append((t, m))
        if robot is not None:
            robot(t, m)

    server.on_publish(LSTM_TOPIC, on_joint_state)
    try:
        th, box = run_in_thread(
            capsys,
            [
                "estimate", "--model", str(model), "--duration", str(seconds), "--json",
                "--rosbridge", f"127.0.0.1:{server.port}",
            ],
        )  # fmt: skip
        if meanwhile is not None:
            meanwhile(server, got)
        th.join(60)
    finally:
        server.close()
    r = box["result"]
    assert r.code == 0, r.err
    return json.loads(r.out), r.err, got


def test_a_lost_link_drops_estimates_and_comes_back_without_stalling_the_joints(
    trained_lstm, tmp_path, capsys
):
    """The simulated joint publishing to rosbridge: the link drops for a moment; the joint keeps
    estimating every reading, nothing is queued for later, publishing resumes."""
    dropped: list[int] = []

    def drop_the_link(server, got) -> None:
        deadline = time.monotonic() + 30
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        dropped.append(time.time_ns())
        server.drop_clients()

    s, err, got = publishing_to_a_fake_bridge(capsys, trained_lstm, 6, meanwhile=drop_the_link)
    j = s["joints"]["shoulder_left"]
    assert j["readings_skipped"] == 0 and j["rate_hz"] > 55  # the joint never stalled
    assert s["published"]["dropped"] > 0  # while the link was down
    later = [(t, m) for t, m in got if t > dropped[0] + 0.3e9]
    assert later, "publishing resumed after the reconnect"
    # nothing stale came through after the reconnect: each stamp is about its arrival time
    ages = [t - stamp_ns(m) for t, m in later]
    assert max(ages) < 0.5e9
    assert "rosbridge" in err and "lost" in err


def test_a_slow_first_round_trip_does_not_stop_publishing_for_good(trained_lstm, tmp_path, capsys):
    """The robot's bridge answers the first ping half a second late (its loop busy as the first
    estimate arrives): those estimates are too old to send, and then publishing resumes. Pings
    follow what is published, so the round trip is probed on its own meanwhile; else the slow
    first round trip would be the last one measured and every estimate dropped for good."""
    slowed: list[int] = []

    def robot(t: int, m: dict) -> None:
        if not slowed:  # the first JointState
            slowed.append(t)
            time.sleep(0.5)  # on the server's loop: every pong waits

    s, _, got = publishing_to_a_fake_bridge(capsys, trained_lstm, 4, robot=robot)
    j = s["joints"]["shoulder_left"]
    assert j["readings_skipped"] == 0 and j["readings_estimated"] > 200
    after = [t for t, _ in got if t > slowed[0] + 1.5e9]
    assert len(after) > 50, f"{len(got)} published, {len(after)} after the slow round trip"


def test_a_held_batch_leaves_at_its_flush_in_order_and_another_threads_at_once():
    """The publisher's outbox: what the estimating thread publishes while it holds goes out at
    its flush, in order; what another thread publishes meanwhile goes out at once."""
    from joint_calib.collect.backends.configuration_rosbridge import RosbridgeConfig
    from joint_calib.live.rosbridge import JointStatePublisher
    from joint_calib.live.sources import live_clock

    server = RosbridgeServer().start()
    topic = "/test/joint_states"
    try:
        cfg = RosbridgeConfig.model_validate({"host": "127.0.0.1", "port": server.port})
        pub = JointStatePublisher(cfg, live_clock())
        with pub:
            pub.advertise(topic, "sensor_msgs/JointState")
            names = ["a_axis0", "a_axis1", "a_axis2"]
            pub.hold()
            for k in range(3):
                assert pub.publish(topic, pub.joint_state(1_000 + k, k, names, [0.1 * k] * 3))
            other = threading.Thread(
                target=pub.publish, args=(topic, pub.joint_state(9_000, 9, names, None))
            )
            other.start()
            other.join(10)

            def stamps() -> list[int]:
                return [stamp_ns(m) for _, m in server.received(topic)]

            deadline = time.monotonic() + 20
            while not stamps() and time.monotonic() < deadline:
                time.sleep(0.01)
            assert stamps() == [9_000]  # the other thread's, at once; the held ones wait
            pub.flush()
            while len(stamps()) < 4 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert stamps() == [9_000, 1_000, 1_001, 1_002]
            assert [m["position"] for _, m in server.received(topic)][1] == [0.0] * 3
    finally:
        server.close()


# ---- refusals: one line, exit 2, nothing published -----------------------------------------


def test_wrong_rig_model_is_refused_before_anything_is_published(
    trained_lstm, tmp_path, capsys, field
):
    robot = Robot(tmp_path, ["shoulder_left"], field, sensor_ids=[0, 1, 2, 7])
    try:
        r = cli(capsys, "estimate", *robot.args(trained_lstm), "--duration", "2")
    finally:
        robot.close()
    line = r.error_line
    assert r.code == 2 and "sensor ids" in line and "model" in line
    assert not [op for op in robot.server.ops if op.get("op") in ("advertise", "publish")]

    d = load_rig().to_dict()
    d["joint"]["euler"] = "zyx"
    other = tmp_path / "zyx.toml"
    other.write_text(tomli_w.dumps(d))
    r = cli(capsys, "estimate", "--rig", other, "--model", trained_lstm, "--duration", "1")
    assert r.code == 2 and "Euler" in r.error_line


def test_missing_model_dir_and_unreachable_rosbridge_are_one_line(tmp_path, capsys, trained_lstm):
    r = cli(capsys, "estimate", "--model", tmp_path / "nope", "--duration", "1")
    assert r.code == 2 and "no such model directory" in r.error_line
    port = free_port()  # nothing listens here
    rig = robot_rig(tmp_path, "head", port)
    t0 = time.monotonic()
    r = cli(capsys, "estimate", "--rig", rig, "--model", trained_lstm, "--duration", "1")
    assert r.code == 2 and "cannot reach rosbridge" in r.error_line
    assert time.monotonic() - t0 < 20
    r = cli(
        capsys,
        "estimate",
        "--model",
        trained_lstm,
        "--duration",
        "1",
        "--rosbridge",
        f"127.0.0.1:{port}",
    )
    assert r.code == 2 and "cannot reach rosbridge" in r.error_line


def test_bad_options_are_one_line(tmp_path, capsys, trained_lstm):
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"old")
    cases = [
        (["--model", trained_lstm, "-o", existing], "already exists"),
        (["--model", trained_lstm, "-o", tmp_path / "x.txt"], ".mcap"),
        (["--model", trained_lstm, "--watchdog-s", "0"], "--watchdog-s"),
        (["--model", trained_lstm, "--topic", "no-slash"], "--topic"),
        (["--model", trained_lstm, "--rosbridge", "host:notaport"], "--rosbridge"),
        (["--model", trained_lstm, "--model", trained_lstm], "--rig"),
        (["--rig", "a.toml"], "--model"),
    ]
    for args, want in cases:
        r = cli(capsys, "estimate", *args, "--duration", "1")
        assert r.code == 2 and want in r.error_line, (args, r.err)
    assert existing.read_bytes() == b"old"


def test_a_deployment_file_names_every_joint(tmp_path, capsys, trained_lstm, field):
    robot = Robot(tmp_path, ["head", "hand_left"], field)
    dep = tmp_path / "robot.toml"
    dep.write_text(
        "watchdog_s = 0.3\n"
        f'[publish]\nrosbridge = "127.0.0.1:{robot.server.port}"\n'
        'topics = { lstm = "/estimates" }\n'
        + "".join(f'[[joint]]\nrig = "{r.name}"\nmodel = "{trained_lstm}"\n' for r in robot.rigs)
    )
    got: list[dict] = []
    robot.server.on_publish("/estimates", lambda t, m: got.append(m))
    try:
        th, box = run_in_thread(capsys, ["estimate", "--deploy", dep, "--duration", "3", "--json"])
        robot.start_when_subscribed()
        th.join(60)
    finally:
        robot.close()
    r = box["result"]
    assert r.code == 0, r.err
    s = json.loads(r.out)
    assert {j["watchdog_s"] for j in s["joints"].values()} == {0.3}
    assert {part_of(m) for m in got} == {"head", "hand_left"}
    bad = tmp_path / "bad.toml"
    bad.write_text('[[joint]]\nmodel = "m"\nrigg = "x"\n')
    r = cli(capsys, "estimate", "--deploy", bad)
    assert r.code == 2 and "rigg" in r.error_line


def test_status_lines_fit_80_columns(trained_lstm):
    from joint_calib.calibrate.readings import LiveReadingCheck
    from joint_calib.live.display import StatusDisplay
    from joint_calib.live.loop import JointLoop
    from joint_calib.train.streaming import JointEstimator

    loop = JointLoop(
        "a_very_long_joint_name_indeed",
        JointEstimator.load(trained_lstm),
        LiveReadingCheck(4),
        rate_hz=65,
    )
    loop.stats.current_flagged[:] = True
    display = StatusDisplay([loop], ["physics"], [[10, 11, 12, 13]], quiet=True)
    assert all(len(line) <= 80 for line in display.lines())


def test_hardware_trackers_are_read_and_recorded_with_trackers(
    trained_lstm, tmp_path, capsys, field, monkeypatch
):
    """A robot joint over rosbridge with its OpenVR trackers (the fake IVRSystem at the driver's
    seam): --trackers records their polls in the session log beside the readings."""
    from scipy.spatial.transform import Rotation

    from tests.fakes.fake_openvr import constant_pose_fn, install, make_system

    base, moving = Rotation.from_euler("xyz", [0, 0, 0]), Rotation.from_euler("xyz", [10, 20, 30])
    install(
        monkeypatch,
        make_system("LHR-BASE0001", "LHR-MOVE0001", pose_fn=constant_pose_fn(base, moving)),
    )
    robot = Robot(tmp_path, ["shoulder_left"], field)
    d = tomllib.loads(robot.rigs[0].read_text())
    d["trackers"] = {
        "source": "openvr",
        "base_serial": "LHR-BASE0001",
        "moving_serial": "LHR-MOVE0001",
    }
    robot.rigs[0].write_text(tomli_w.dumps(d))
    log_path = tmp_path / "live.mcap"
    try:
        th, box = run_in_thread(
            capsys,
            [
                "estimate",
                *robot.args(trained_lstm),
                "--duration",
                "3",
                "--trackers",
                "-o",
                str(log_path),
                "--no-publish",
            ],
        )
        robot.start_when_subscribed()
        th.join(60)
    finally:
        robot.close()
    assert box["result"].code == 0, box["result"].err
    log = read_log(log_path)
    rel = log.stream(TOPIC_TRACKER_RELATIVE)
    assert len(rel) > 100  # ~90 Hz for the session
    want = (base.inv() * moving).as_quat()
    assert np.allclose(np.abs(rel["quat"] @ want), 1.0, atol=1e-5)
    assert len(log.stream(estimate_topic("shoulder_left"))) > 100


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the viewer's --save, stopped
def test_serve_streams_the_session_to_a_viewer_as_it_runs(trained_lstm, tmp_path):
    """--serve: a Rerun viewer connected while the joint runs receives its estimates live."""

    import rerun.chunk as rrc

    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    grpc_port, web_port, viewer_port = free_port(), free_port(), free_port()
    proc = start_cli(
        "estimate", "--model", trained_lstm, "--duration", "15", "--quiet", "--serve",
        "--host", "localhost", "--grpc-port", grpc_port, "--web-port", web_port,
    )  # fmt: skip
    got = tmp_path / "live.rrd"
    try:
        line = ""
        while "native viewer: rerun " not in line:
            line = proc.stderr.readline()
            assert line, proc.stderr.read()
        url = line.split("native viewer: rerun ", 1)[1].strip()
        viewer = subprocess.Popen(
            [rerun, url, "--save", str(got), "--port", str(viewer_port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            rows = 0
            for _ in range(40):
                time.sleep(0.5)
                if got.exists() and got.stat().st_size:
                    try:
                        rows = sum(
                            c.num_rows
                            for c in rrc.RrdReader(got).stream()
                            if c.entity_path == "/live/shoulder_left/q0/estimated"
                            and not c.is_static
                        )
                    except Exception:  # noqa: BLE001 - a partly written file
                        continue
                    if rows > 65:  # more than a second of estimates arrived while it ran
                        break
        finally:
            viewer.send_signal(signal.SIGTERM)
            viewer.wait(10)
        assert rows > 65
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert proc.returncode == 0


# ---- what cannot pass for an estimate (issue: safe at the robot's end of the wire) -----------


def test_ctrl_c_in_a_terminal_stops_every_joint_and_prints_the_report(trained_lstm, tmp_path):
    """The terminal's Ctrl-C reaches the whole process group, the simulators' child processes
    included: they ignore it, the parent stops them and reports."""
    log_path = tmp_path / "live.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "joint_calib", "estimate", "--model", str(trained_lstm), "-o"]
        + [str(log_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        start_new_session=True,  # its own process group, as a shell's foreground job
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            log_path.exists() and log_path.stat().st_size > 50_000
        ):
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal does on Ctrl-C
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "failed" not in err, err
    assert "stopped by signal" in out
    assert read_log(log_path).recovery.complete


def _garbage_firmware(server, stop, joint_id, start_ns):
    """The robot's link at its worst: every malformed kind, interleaved with good readings."""
    from tests.fakes.rosbridge_server import magnetic_message

    good = np.full((4, 3), 10.0)
    k = 0
    while not stop.is_set():
        t = time.time_ns()
        msg = magnetic_message(joint_id, [0, 1, 2, 3], good + 0.01 * (k % 7), t, seq=k)
        kind = k % 12
        if kind == 1:
            msg.pop("x")  # no x: no sensor usable
        elif kind == 2:
            msg["sensor_id"] = base64.b64encode(bytes([9, 10, 11, 12])).decode()  # unknown ids
        elif kind == 3:
            msg["x"] = [1e38] * 4  # saturated: no sensor usable
        elif kind == 4:
            msg["header"]["stamp"] = {"secs": 0, "nsecs": 10**18}  # nsecs beyond a second
        elif kind == 5:
            msg["header"]["stamp"] = {"secs": 2**62, "nsecs": 0}  # near int64 ns
        elif kind == 6:
            msg["header"]["stamp"]["secs"] += 1000  # 1000 s in the future
        elif kind == 7:
            msg["header"]["stamp"]["secs"] -= 5  # before the previous
        elif kind == 8:
            server.send_raw("this is not json")
        elif kind == 9:
            server.send_raw('{"op": "no-such-op"}')
        elif kind == 10:
            huge = "1" + "0" * 400  # a JSON integer beyond every float
            server.send_raw(
                f'{{"op": "publish", "topic": "{MAGNETIC_TOPIC}", "msg": {{"id": {joint_id}, '
                f'"x": [{huge}], "y": [1], "z": [1], "sensor_id": [0]}}}}'
            )
        if kind not in (8, 9, 10):
            server.publish(MAGNETIC_TOPIC, msg)
        k += 1
        stop.wait(1 / 65)


def test_every_malformed_kind_over_rosbridge_is_counted_and_never_a_valid_estimate(
    trained_lstm, tmp_path, capsys
):
    server = RosbridgeServer().start()
    states: list[tuple[int, dict]] = []
    server.on_publish(LSTM_TOPIC, lambda t, m: states.append((t, m)))
    rig = robot_rig(tmp_path, "shoulder_left", server.port)
    stop = threading.Event()
    try:
        th, box = run_in_thread(
            capsys,
            ["estimate", "--rig", str(rig), "--model", str(trained_lstm), "--duration", "4"]
            + ["--json", "-o", str(tmp_path / "live.mcap")],
        )
        assert server.wait_for_subscriber(MAGNETIC_TOPIC, 30)
        feeder = threading.Thread(
            target=_garbage_firmware, args=(server, stop, 0, time.time_ns()), daemon=True
        )
        feeder.start()
        th.join(60)
    finally:
        stop.set()
        server.close()
    r = box["result"]
    assert r.code == 0, r.err
    assert "Traceback" not in r.err, r.err
    summary = json.loads(r.out)
    j = summary["joints"]["shoulder_left"]
    kinds = j["malformed"]
    for kind in (
        "no usable sensor",
        "bad stamp",
        "stamp in the future",
        "stamp before the previous",
        "bad x",
    ):
        assert kinds.get(kind, 0) > 0, (kind, kinds)
    frames = summary["link_frames_dropped"]
    assert frames.get("not JSON", 0) > 0 and frames.get("unknown op", 0) > 0, frames
    valid = [m for _, m in states if m["position"]]
    assert valid
    stamps = [stamp_ns(m) for m in valid]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert all(np.isfinite(m["position"]).all() for m in valid)
    assert all(m["header"]["stamp"]["secs"] < 2**32 for _, m in states)
    # the log holds the same, and reads back
    log = read_log(tmp_path / "live.mcap")
    assert log.recovery.complete


def test_a_model_whose_weights_overflow_publishes_nothing_valid(trained_lstm, tmp_path, capsys):
    model = overflowing_model(trained_lstm, tmp_path / "overflow")
    r = cli(
        capsys, "estimate", "--model", model, "--duration", "2", "--json", "-o", tmp_path / "o.mcap"
    )
    assert "Traceback" not in r.err
    if r.code == 2:  # refused on load: one line
        assert len([ln for ln in r.err.splitlines() if ln.startswith("error: ")]) == 1
        return
    assert r.code == 0, r.err
    j = json.loads(r.out)["joints"]["shoulder_left"]
    assert j["estimates_published"] > 0 and j["estimates_invalid"] == j["estimates_published"]
    assert j["malformed"]["model output not finite"] > 0
