"""rosbridge magnetic source and robot sink against a local rosbridge-protocol websocket server."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.collect.backends.configs import device_configs
from joint_calib.collect.backends.rosbridge import (
    RosbridgeMagneticSource,
    RosbridgeRobotSink,
    stamp_to_ns,
    uint8_array,
)
from joint_calib.collect.devices import WallClock
from joint_calib.collect.log_format import (
    SENSOR_ERROR_VALUE,
    SENSOR_MISSING,
    SENSOR_SATURATED,
    TargetBatch,
)
from joint_calib.errors import DeviceError
from joint_calib.rig import load_rig, rig_from_dict
from tests.fakes.rosbridge_server import (
    RosbridgeServer,
    free_port,
    joint_state_message,
    magnetic_message,
)

RIG = "joint_calib/rigs/robot-shoulder-left-rosbridge.toml"
MAG_TOPIC = "/roboy/middleware/MagneticSensor"
TARGET_TOPIC = "/roboy/middleware/JointTarget"
STATE_TOPIC = "/roboy/pinky/control/cardsflow_joint_states"
NAMES = ["shoulder_left_axis0", "shoulder_left_axis1", "shoulder_left_axis2"]
START = [0.0, -0.5, -0.5]


def _rig(port, **mag):
    d = load_rig(RIG).to_dict()
    for key in ("magnetic", "robot"):
        d[key]["rosbridge"].update(
            host="127.0.0.1", port=port, connect_timeout_s=1.0, reconnect_max_delay_s=0.5
        )
    d["magnetic"]["rosbridge"].update(mag)
    return rig_from_dict(d)


def _source(rig, clock):
    return RosbridgeMagneticSource(device_configs(rig).magnetic, clock)


def _sink(rig, clock, **kw):
    return RosbridgeRobotSink(device_configs(rig).robot, clock, **kw)


@pytest.fixture
def server():
    with RosbridgeServer() as srv:
        srv.latch(STATE_TOPIC, joint_state_message(NAMES, START))  # where the robot's joint is
        yield srv


def _wait(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _drain(src, n, timeout=5.0):
    got = []
    end = time.monotonic() + timeout
    while sum(len(b) for b in got) < n and time.monotonic() < end:
        b = src.read()
        if len(b):
            got.append(b)
    return got


def test_stamps_and_uint8_arrays_of_both_ros_versions():
    assert stamp_to_ns({"secs": 12, "nsecs": 5}) == 12_000_000_005
    assert stamp_to_ns({"sec": 12, "nanosec": 5}) == 12_000_000_005
    assert stamp_to_ns({"secs": 0, "nsecs": 0}) is None
    assert uint8_array("AAECAw==") == [0, 1, 2, 3]  # rosbridge (ROS 1) sends uint8[] as base64
    assert uint8_array([3, 2]) == [3, 2]


@pytest.mark.parametrize("ros_version", [1, 2])
def test_magnetic_messages_of_the_joint_become_readings(server, ros_version):
    src = _source(_rig(server.port), WallClock())
    src.connect()
    try:
        assert server.wait_for_subscriber(MAG_TOPIC)
        assert server.subscribed[MAG_TOPIC] == "roboy_middleware_msgs/MagneticSensor"
        stamps = []
        for k in range(6):
            stamp = time.time_ns() - 40_000_000  # the robot's clock runs 40 ms behind
            stamps.append(stamp)
            field = np.full((4, 3), float(k))
            server.publish(
                MAG_TOPIC,
                magnetic_message(0, [0, 1, 2, 3], field, stamp, ros_version=ros_version, seq=k),
            )
            server.publish(
                MAG_TOPIC,
                magnetic_message(1, [0, 1, 2, 3], field + 100, stamp, ros_version=ros_version),
            )
        batches = _drain(src, 6)
    finally:
        src.disconnect()
    pub = np.concatenate([b.publish_time_ns for b in batches])
    log = np.concatenate([b.log_time_ns for b in batches])
    field = np.concatenate([b.field_mT for b in batches])
    assert len(pub) == 6  # joint 1's messages were filtered out
    np.testing.assert_array_equal(pub, stamps)  # header stamp -> publish time
    assert np.all(log - pub > 40_000_000 - 1) and np.all(log > pub)  # receive time -> log time
    np.testing.assert_array_equal(field[:, 0, 0], np.arange(6))
    assert np.all(np.concatenate([b.status for b in batches]) == 0)


def test_missing_error_and_saturated_sensors_are_flagged(server):
    src = _source(_rig(server.port), WallClock())
    src.connect()
    try:
        assert server.wait_for_subscriber(MAG_TOPIC)
        # sensor 2 absent, sensor 1 at the -2048 LSB error value, sensor 3 saturated
        field = np.array([[1.0, 2, 3], [-266.24, -266.24, -266.24], [5.0, 1, 1], [170.0, 0, 0]])
        msg = magnetic_message(0, [0, 1, 3], field[[0, 1, 3]], time.time_ns())
        server.publish(MAG_TOPIC, msg)
        (batch,) = _drain(src, 1)
    finally:
        src.disconnect()
    assert batch.status[0].tolist() == [0, SENSOR_ERROR_VALUE, SENSOR_MISSING, SENSOR_SATURATED]
    assert np.isnan(batch.field_mT[0, 2]).all()


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_quick_path_of_quiet_messages_flags_as_the_full_tests(seed):
    """Messages near and beyond the range and the error value, with sensors left out, unknown
    ids, non-finite and float32-overflowing values and repeats: the source's quick path for
    quiet messages gives the fields and flags of the full tests, message by message."""
    rig = _rig(free_port())
    quick, full = _source(rig, WallClock()), _source(rig, WallClock())
    full.quiet_below_mT = 0.0  # every message through the full tests
    assert 0 < quick.quiet_below_mT <= rig.magnetic.range_mT
    rng = np.random.default_rng(seed)
    edges = [quick.quiet_below_mT, rig.magnetic.range_mT, 266.24]
    prev = None
    for k in range(60):
        field = np.round(rng.normal(0, 30, (4, 3)) / 0.13) * 0.13
        kind = rng.integers(7)
        if kind == 1 and prev is not None:
            field = prev.copy()  # a repeat: frozen, if it lasts
        elif kind == 2:
            field[rng.integers(4), rng.integers(3)] = rng.choice(edges) * rng.choice([-1, 1]) + (
                rng.uniform(-0.2, 0.2)
            )
        elif kind == 3:
            field[rng.integers(4)] = -266.24
        elif kind == 4:
            field[rng.integers(4), rng.integers(3)] = rng.choice([np.nan, 1e39, np.inf])
        ids = [0, 1, 2, 3] if kind != 5 else [int(i) for i in rng.choice([0, 1, 2, 3, 9], 3)]
        msg = magnetic_message(0, ids, field[: len(ids)], 1_000_000 + k, seq=k)
        for src in (quick, full):
            src._on_message(msg)
        prev = field
    a, b = quick.read_pending(), full.read_pending()
    assert len(a) == len(b) == 60
    np.testing.assert_array_equal(a.field_mT, b.field_mT)
    np.testing.assert_array_equal(a.status, b.status)
    assert (a.status == 0).all(axis=1).any()  # the quick path was taken


def test_tracking_loss_topic_becomes_events(server):
    src = _source(_rig(server.port, tracking_loss_topic="/roboy/tracking_loss"), WallClock())
    src.connect()
    try:
        assert server.wait_for_subscriber("/roboy/tracking_loss")
        for value in (False, True, True, False):
            server.publish("/roboy/tracking_loss", {"data": value})
        assert _wait(lambda: len(src._events) >= 2)
        texts = [text for _, _, text in src.drain_events()]
    finally:
        src.disconnect()
    assert texts == [
        "/roboy/tracking_loss: robot reports tracking lost",
        "/roboy/tracking_loss: robot reports tracking regained",
    ]


def test_targets_go_out_as_joint_state_with_the_rig_joint_names(server):
    rig = _rig(server.port)
    sink = _sink(rig, WallClock())
    sink.connect()
    try:
        assert _wait(lambda: TARGET_TOPIC in server.advertised)
        assert server.advertised[TARGET_TOPIC] == "sensor_msgs/JointState"
        t0 = time.time_ns()
        t = t0 + np.arange(3) * 20_000_000
        q = np.array(
            [[0.0, -0.5, -0.5], [0.005, -0.5, -0.5], [0.5, -0.5, -0.5]]
        )  # the last is too fast
        sent = []
        for k in range(3):  # as the recorder does: each target when it falls due
            time.sleep(0.02)
            sent.append(sink.send(TargetBatch(t[k : k + 1], t[k : k + 1], q[k : k + 1])).q[0])
        assert _wait(lambda: len(server.received(TARGET_TOPIC)) == 3)
        msgs = [m for _, m in server.received(TARGET_TOPIC)]
    finally:
        sink.disconnect()
    assert [m["name"] for m in msgs] == [list(rig.robot.joint_names)] * 3
    assert [stamp_to_ns(m["header"]["stamp"]) for m in msgs] == t.tolist()
    np.testing.assert_allclose([m["position"] for m in msgs], sent)
    # clamped by the speed bound: 0.45 rad/s for at most one target period (20 ms) since the last
    assert msgs[2]["position"][0] == pytest.approx(0.005 + 0.45 * 0.02)
    events = sink.drain_events()
    assert "starting from the joint state" in events[0][2]
    assert len(events) == 2 and events[1][1] == "WARNING" and "too fast" in events[1][2]


def test_non_finite_targets_are_never_published(server):
    sink = _sink(_rig(server.port), WallClock())
    sink.connect()
    try:
        assert _wait(lambda: TARGET_TOPIC in server.advertised)
        for q in ([np.nan, np.nan, -0.5], [0.0, -0.5, -0.5], [np.inf, -0.5, -0.5]):
            t = np.array([time.time_ns()])
            sink.send(TargetBatch(t, t.copy(), np.array([q])))
            time.sleep(0.02)
        assert _wait(lambda: len(server.received(TARGET_TOPIC)) >= 1)
        time.sleep(0.1)
        msgs = [m for _, m in server.received(TARGET_TOPIC)]
    finally:
        sink.disconnect()
    assert [m["position"] for m in msgs] == [[0.0, -0.5, -0.5]]
    texts = [text for _, _, text in sink.drain_events()]
    assert sum("target dropped (not finite)" in x for x in texts) == 2


def test_a_stamp_beyond_int64_drops_the_message_not_the_recording(server):
    src = _source(_rig(server.port), WallClock())
    src.connect()
    try:
        assert server.wait_for_subscriber(MAG_TOPIC)
        bad = magnetic_message(0, [0, 1, 2, 3], np.ones((4, 3)), time.time_ns())
        bad["header"]["stamp"]["secs"] = 2**64  # a foreign bridge's idea of a time
        server.publish(MAG_TOPIC, bad)
        server.publish(MAG_TOPIC, {"id": 0, "sensor_id": "!!", "x": "a"})  # not ours at all
        good = magnetic_message(0, [0, 1, 2, 3], np.ones((4, 3)), time.time_ns())
        server.publish(MAG_TOPIC, good)
        batches = _drain(src, 1)
        events = src.drain_events()
    finally:
        src.disconnect()
    assert sum(len(b) for b in batches) == 1  # only the good one
    assert src.dropped == 2
    texts = [text for _, _, text in events]
    assert any("outside a ROS time" in x for x in texts)
    assert all("message dropped" in x for x in texts)


def test_connection_loss_is_marked_the_sink_holds_and_both_recover(server):
    rig = _rig(server.port)
    clock = WallClock()
    src, sink = _source(rig, clock), _sink(rig, clock)
    src.connect()
    sink.connect()
    try:
        assert server.wait_for_subscriber(MAG_TOPIC)
        server.stop()  # the robot's rosbridge goes away
        assert _wait(lambda: not sink.link.is_connected and not src.link.is_connected)
        t = time.time_ns()
        t0 = time.monotonic()
        assert (
            sink.send(TargetBatch(np.array([t]), np.array([t]), np.array([[0.0, -0.5, -0.5]])))
            is None
        )
        assert len(src.read()) == 0
        assert time.monotonic() - t0 < 0.5  # neither blocks while the link is down
        n_before = len(server.received(TARGET_TOPIC))
        server.start()
        assert _wait(lambda: sink.link.is_connected and src.link.is_connected, timeout=10)
        assert server.wait_for_subscriber(MAG_TOPIC, timeout=10)  # roslibpy re-subscribed
        server.publish(
            MAG_TOPIC, magnetic_message(0, [0, 1, 2, 3], np.ones((4, 3)), time.time_ns())
        )
        assert len(_drain(src, 1)) == 1
        t = time.time_ns()
        sink.send(TargetBatch(np.array([t]), np.array([t]), np.array([[0.0, -0.5, -0.5]])))
        assert _wait(
            lambda: len(server.received(TARGET_TOPIC)) == n_before + 1
        )  # the held target never went out
        src_events, sink_events = src.drain_events(), sink.drain_events()
    finally:
        src.disconnect()
        sink.disconnect()
    assert [lvl for _, lvl, _ in src_events] == ["WARNING", "INFO"]
    assert "connection to ws://127.0.0.1" in src_events[0][2] and "lost" in src_events[0][2]
    assert "reconnected" in src_events[1][2] and "gap" in src_events[1][2]
    texts = [text for _, _, text in sink_events]
    assert any("not commanding, the robot holds its last target" in x for x in texts)
    assert any("rosbridge back; ramping from the last target the robot got" in x for x in texts)


def test_unreachable_rosbridge_at_start_is_one_line():
    rig = _rig(free_port())
    t0 = time.monotonic()
    with pytest.raises(DeviceError) as err:
        _source(rig, WallClock()).connect()
    assert time.monotonic() - t0 < 6
    text = str(err.value)
    assert (
        "\n" not in text
        and "cannot reach rosbridge at ws://127.0.0.1:" in text
        and "rosbridge_websocket" in text
    )


def test_dry_run_sink_connects_but_publishes_nothing(server):
    sink = _sink(_rig(server.port), WallClock(), dry_run=True)
    sink.connect()
    try:
        t = time.time_ns()
        out = sink.send(TargetBatch(np.array([t]), np.array([t]), np.array([[0.0, -0.5, -0.5]])))
        time.sleep(0.2)
    finally:
        sink.disconnect()
    assert out is not None and server.connections == 1
    assert TARGET_TOPIC not in server.advertised and server.received(TARGET_TOPIC) == []


def test_without_the_robot_s_joint_state_the_sink_refuses_to_move():
    with RosbridgeServer() as srv:  # no joint state on the topic
        rig = _rig(srv.port)
        t0 = time.monotonic()
        with pytest.raises(DeviceError) as err:
            _sink(rig, WallClock()).connect()
        assert time.monotonic() - t0 < 10
    text = str(err.value)
    assert "\n" not in text and "will not move it" in text and "start_speed" in text


def test_with_start_speed_and_no_state_the_first_target_goes_out_then_a_slow_ramp():
    with RosbridgeServer() as srv:
        d = _rig(srv.port).to_dict()
        d["robot"]["rosbridge"]["start_speed"] = 0.05
        sink = _sink(rig_from_dict(d), WallClock())
        sink.connect()
        try:
            assert _wait(lambda: TARGET_TOPIC in srv.advertised)
            for k in range(4):
                t = np.array([time.time_ns()])
                q = [0.0 + 0.5 * k, -0.5, -0.5]  # far steps: only 0.05 rad/s may pass
                sink.send(TargetBatch(t, t.copy(), np.array([q])))
                time.sleep(0.025)
            assert _wait(lambda: len(srv.received(TARGET_TOPIC)) == 4)
            got = np.array([m["position"] for _, m in srv.received(TARGET_TOPIC)])
        finally:
            sink.disconnect()
    assert got[0].tolist() == START  # the first as it is
    assert np.abs(np.diff(got[:, 0])).max() <= 0.05 * 0.02 + 1e-12  # then the start speed


def test_a_link_that_does_not_drain_drops_targets_then_holds_and_ramps(server, monkeypatch):
    sink = _sink(_rig(server.port), WallClock())
    sink.connect()
    try:
        assert _wait(lambda: TARGET_TOPIC in server.advertised)
        q = np.array([START])

        def send() -> None:
            t = np.array([time.time_ns()])
            sink.send(TargetBatch(t, t.copy(), q))
            time.sleep(0.021)

        send()
        assert _wait(lambda: len(server.received(TARGET_TOPIC)) == 1)
        monkeypatch.setattr(sink.link, "drains", lambda now_ns=None: False)  # a stalled bridge
        for _ in range(5):
            send()
        time.sleep(0.1)
        assert len(server.received(TARGET_TOPIC)) == 1 and sink.stall_drops == 5
        monkeypatch.undo()
        q = np.array([[0.5, -0.5, -0.5]])  # the trajectory moved on meanwhile
        for _ in range(3):
            send()
        assert _wait(lambda: len(server.received(TARGET_TOPIC)) == 4)
        got = [m["position"][0] for _, m in server.received(TARGET_TOPIC)]
        texts = [text for _, _, text in sink.drain_events()]
    finally:
        sink.disconnect()
    assert any("does not drain" in x and "dropped, not queued" in x for x in texts)
    assert any("drains again" in x for x in texts)
    # ramped from the last target the robot got, at the ramp speed (0.8 x 0.45 rad/s)
    assert np.abs(np.diff(got)).max() <= 0.8 * 0.45 * 0.02 + 1e-9


def _no_delay(link) -> bool:
    import socket

    proto = getattr(link.ros.factory, "_proto", None)
    if proto is None or proto.transport is None:
        return False
    sock = proto.transport.getHandle()
    return bool(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))


def test_the_link_sends_each_frame_at_once_before_and_after_a_reconnect(server):
    """Nagle's algorithm off (TCP_NODELAY) on every connection a link makes: with it on (what
    roslibpy leaves), the ping after a target waits for the target's delayed ACK and the next
    target waits behind the ping, so targets reach the robot in bunches tens of ms late."""
    rig = _rig(server.port)
    sink = _sink(rig, WallClock())
    sink.connect()
    try:
        assert _wait(lambda: _no_delay(sink.link))
        server.stop()
        assert _wait(lambda: not sink.link.is_connected)
        server.start()
        assert _wait(lambda: sink.link.is_connected, timeout=10)
        assert _wait(lambda: _no_delay(sink.link))  # the new connection's socket too
    finally:
        sink.disconnect()


def test_a_burst_of_joints_wakes_the_estimating_thread_once_per_read(server):
    """The robot's joints arrive as a burst of frames: the shared subscription queues every one
    for its joint and wakes the estimating thread once the frames of a read are all handled,
    not once per frame (woken at the first, it would contend with the parsing of the others)."""
    from joint_calib.live.rosbridge import SharedMagneticSubscription

    rig = _rig(server.port)
    cfg = device_configs(rig).magnetic
    shared = SharedMagneticSubscription(cfg, WallClock())
    sources = [shared.source(cfg.model_copy(update={"joint_id": j}), f"j{j}") for j in range(5)]
    wakes: list[int] = []

    def wake() -> None:  # the session's one wake-up for every joint of the subscription
        wakes.append(sum(len(s._queue) for s in sources))

    for src in sources:
        src.on_pending = wake
    shared.connect()
    try:
        assert server.wait_for_subscriber(MAG_TOPIC)
        field = np.ones((4, 3))
        for k in range(20):
            server.publish_many(
                MAG_TOPIC,
                [magnetic_message(j, [0, 1, 2, 3], field, time.time_ns(), seq=k) for j in range(5)],
            )
            time.sleep(0.01)
        assert _wait(lambda: sum(len(s._queue) for s in sources) == 100)
    finally:
        shared.disconnect()
    assert all(len(s._queue) == 20 for s in sources)  # every frame, each to its joint
    assert 20 <= len(wakes) <= 40, f"{len(wakes)} wakes for 20 bursts of 5 frames"
    assert max(wakes) >= 5  # woken with whole bursts queued
