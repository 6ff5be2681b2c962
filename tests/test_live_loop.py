"""The live loop on its own (``joint_calib.live.loop``), on a clock the tests move by hand.

A real trained model streams the readings; what is checked is what a control loop relies on:
every reading is estimated once, flagged sensors never reach the model as values, a joint without
usable readings is published invalid (no angles) within the watchdog time and again at its rate,
never with its last value, and it recovers when readings return.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from joint_calib.calibrate.cleaning import SensorFigures
from joint_calib.calibrate.readings import LiveReadingCheck
from joint_calib.calibrate.settings import SensorFacts
from joint_calib.collect.log_format import SENSOR_MISSING, MagneticBatch, SimTruthBatch
from joint_calib.collect.sim import simulate
from joint_calib.live.loop import (
    DEFAULT_WATCHDOG_PERIODS,
    JointLoop,
    LiveEstimate,
    Reading,
    watchdog_time_s,
)
from joint_calib.live.session import reading_check
from joint_calib.rig import load_rig
from joint_calib.train.streaming import JointEstimator

RATE_HZ = 65.0
PERIOD_NS = int(1e9 / RATE_HZ)
T0 = 1_800_000_000_000_000_000


class Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> int:
        return self.t


@pytest.fixture(scope="module")
def readings() -> tuple[np.ndarray, np.ndarray]:
    run = simulate(load_rig(), 11, 4.0)
    return run.magnetic.field_mT, run.magnetic.truth.quat


def make_loop(model_dir, clock, **kw):
    rig = load_rig()
    est = JointEstimator.load(model_dir)
    check = LiveReadingCheck(rig.magnetic.sensor_count, facts=SensorFacts.of_rig(rig))
    published: list[LiveEstimate] = []
    events: list[tuple[int, str, str]] = []
    loop = JointLoop(
        "shoulder_left",
        est,
        check,
        rate_hz=RATE_HZ,
        publisher=published.append,
        events=lambda t, lvl, txt: events.append((t, lvl, txt)),
        clock=clock,
        **kw,
    )
    return loop, published, events


def feed(loop, clock, field, k, *, status=None, quat=None):
    clock.t += PERIOD_NS
    r = Reading(
        clock.t,
        clock.t + 37_000_000,
        field[k],
        status if status is not None else np.zeros(field.shape[1], np.uint32),
        None,
        None,
        quat[k] if quat is not None else None,
    )
    return loop.on_reading(r)


def test_watchdog_time_defaults_to_ten_reading_periods():
    assert watchdog_time_s(65.0) == pytest.approx(DEFAULT_WATCHDOG_PERIODS / 65.0)
    assert watchdog_time_s(65.0, 0.3) == 0.3
    with pytest.raises(ValueError):
        watchdog_time_s(65.0, 0.0)


def test_every_reading_is_estimated_once_and_matches_the_batch_model(trained_lstm, readings):
    """The loop's estimates are the streaming estimator's, reading for reading (no skip)."""
    field, quat = readings
    clock = Clock()
    loop, published, _ = make_loop(trained_lstm, clock)
    ref = JointEstimator.load(trained_lstm)
    for k in range(200):
        est = feed(loop, clock, field, k, quat=quat)
        want = ref.update(field[k], ok=np.ones(4, bool))
        assert est.valid and est.status == "ok" and est.sensors_used == 4
        np.testing.assert_allclose(est.q, want.q, atol=1e-9)
        assert est.sample_ns == clock.t + 37_000_000  # the stamp is the sample time
        assert math.isfinite(est.error_deg)
    assert [e.seq for e in published] == list(range(200))
    assert loop.stats.readings == 200 and len(loop.stats.latency_ns) == 200


def test_silence_is_invalid_within_the_watchdog_time_and_again_at_the_rate(trained_lstm, readings):
    field, _ = readings
    clock = Clock()
    loop, published, events = make_loop(trained_lstm, clock)
    for k in range(20):
        feed(loop, clock, field, k)
    last = clock.t
    step = 1_000_000  # the watchdog thread's tick, 1 ms here
    while clock.t < last + loop._watchdog_ns - step:
        clock.t += step
        assert loop.check_watchdog(clock.t) is None  # still within the watchdog time
    while not published[-1].status == "stale":
        clock.t += step
        loop.check_watchdog(clock.t)
    assert clock.t - last <= loop._watchdog_ns + step
    first = published[-1]
    assert first.q is None and first.quat is None and not first.valid and not first.has_reading
    # the stamp moves on with the sensor clock, not the last reading's
    assert first.sample_ns == last + 37_000_000 + (clock.t - last)
    assert events[-1][1] == "WARNING" and "no readings" in events[-1][2]
    n = len(published)
    for _ in range(1000):  # one more second of silence: invalid again at the nominal rate
        clock.t += step
        loop.check_watchdog(clock.t)
    again = published[n:]
    assert 60 <= len(again) <= 66 and all(e.status == "stale" for e in again)
    est = feed(loop, clock, field, 21)  # readings return: valid at once, one event says so
    assert est.valid and "valid again" in events[-1][2]


def test_no_usable_sensor_is_invalid_at_once_then_valid_again(trained_lstm, readings):
    """Flagged sensors are zeroed with their flags by the model's fault handling (degraded); a
    reading with every sensor flagged is invalid at once (no angles), then valid again."""
    field, _ = readings
    clock = Clock()
    loop, published, events = make_loop(trained_lstm, clock)
    for k in range(20):
        feed(loop, clock, field, k)
    one = np.array([SENSOR_MISSING, 0, 0, 0], np.uint32)
    est = feed(loop, clock, field, 20, status=one)
    assert est.status == "degraded" and est.sensors_used == 3 and est.sensor_flags[0]
    every = np.full(4, SENSOR_MISSING, np.uint32)
    statuses = [feed(loop, clock, field, k, status=every).status for k in range(21, 30)]
    assert statuses == ["flagged"] * 9
    assert all(e.q is None for e in published if e.status == "flagged")
    assert not any(e.valid and e.sensors_used == 0 for e in published)
    assert any("no usable sensor" in e[2] for e in events)
    assert loop.stats.no_usable_sensor == 9
    est = feed(loop, clock, field, 30)
    assert est.status == "ok" and "valid again" in events[-1][2]


def test_a_non_finite_model_output_is_invalid_never_a_default_rotation(trained_lstm, readings):
    field, _ = readings
    clock = Clock()
    loop, published, _ = make_loop(trained_lstm, clock)
    feed(loop, clock, field, 0)
    inner = loop.estimator._engine.update

    def overflowing(f, usable, u):  # what weights that overflow give: the 6D map's fallback
        rot, std = inner(f, usable, u)
        np.float32(3e38) * np.float32(10.0)  # the model's sums overflow on the way there
        return np.eye(3), float("nan")

    loop.estimator._engine.update = overflowing
    est = feed(loop, clock, field, 1)
    assert est.status == "fault" and est.q is None and not est.valid
    assert loop.stats.model_faults == 1
    # the estimator said so itself: NaN out, never the axis-aligned stand-in
    e = loop.estimator.update(field[2])
    assert not e.finite and np.isnan(e.q).all() and np.isnan(e.quat).all()
    # an engine that answers a rotation that is not finite is the same fault
    loop.estimator._engine.update = lambda f, usable, u: (np.full((3, 3), np.nan), 0.0)
    assert feed(loop, clock, field, 3).status == "fault" and loop.stats.model_faults == 2
    # and a real rotation that happens to be axis-aligned is an estimate, not a fault
    loop.estimator._engine.update = lambda f, usable, u: (np.eye(3), float("nan"))
    est = feed(loop, clock, field, 4)
    assert est.valid and np.allclose(est.quat, [0, 0, 0, 1]) and loop.stats.model_faults == 2


def _stamp_reading(field, receive_ns, sample_ns):
    return Reading(receive_ns, sample_ns, field, np.zeros(field.shape[0], np.uint32))


def test_stamps_that_cannot_be_next_are_refused_counted_and_logged(trained_lstm, readings):
    field, _ = readings
    clock = Clock()
    loop, published, events = make_loop(trained_lstm, clock)
    t = clock.t
    cases = [
        (t + 1, t, True),
        (t + 2, t, False),  # repeated
        (t + 3, t - 5, False),  # before the previous
        (t + 4, t + 4 + 1_000 * 10**9, False),  # 1000 s ahead
        (t + 5, -1, False),
        (t + 6, t + 6, True),
    ]
    for receive, sample, ok in cases:
        clock.t = receive
        got = loop.on_reading(_stamp_reading(field[0], receive, sample))
        assert (got is not None) == ok
    assert dict(loop.stats.refused) == {
        "stamp repeated": 1,
        "stamp before the previous": 1,
        "stamp in the future": 1,
        "stamp not a time": 1,
    }
    assert sum("reading refused" in e[2] for e in events) == 4
    assert len(published) == 2


def test_an_estimate_older_than_the_watchdog_when_ready_is_dropped(trained_lstm, readings):
    field, _ = readings
    clock = Clock()
    loop, published, _ = make_loop(trained_lstm, clock)
    for k in range(5):
        feed(loop, clock, field, k)
    # a backlog on the link: the readings of the last second arrive now, all at once
    n = len(published)
    last_sample = published[-1].sample_ns
    clock.t += 10**9
    for k in range(5):
        clock.t += 1_000
        r = _stamp_reading(field[5 + k], clock.t, last_sample + (k + 1) * PERIOD_NS)
        assert loop.on_reading(r) is None
    assert len(published) == n and loop.stats.stale_dropped == 5
    # and one processed long after it arrived
    r = _stamp_reading(field[20], clock.t + PERIOD_NS, clock.t + PERIOD_NS + 37_000_000)
    clock.t += PERIOD_NS + loop._watchdog_ns + 1
    assert loop.on_reading(r) is None and loop.stats.stale_dropped == 6


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    steps=st.lists(
        st.tuples(
            st.integers(1, 60_000_000),  # receive step, ns
            st.one_of(
                st.integers(-(10**10), 10**9),  # stamp step: back, repeated, jumps ahead
                st.sampled_from([0, -1, 10**12, 2**62]),
            ),
        ),
        min_size=2,
        max_size=50,
    )
)
def test_published_stamps_only_move_forward_and_stay_near_the_clock(trained_lstm, readings, steps):
    """Whatever the stamps do: what goes out has stamps strictly increasing per joint, never
    further ahead of the host clock than the bound, and every refusal is counted."""
    field, _ = readings
    clock = Clock()
    loop, published, _ = make_loop(trained_lstm, clock)
    sample = clock.t + 37_000_000
    for k, (dr, ds) in enumerate(steps):
        clock.t += dr
        sample += ds
        loop.on_reading(_stamp_reading(field[k], clock.t, sample))
    stamps = [e.sample_ns for e in published if e.has_reading]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert all(
        e.sample_ns <= e.receive_ns + loop._max_future_ns for e in published if e.has_reading
    )
    assert all(e.sample_ns > 0 for e in published)
    estimated = len(stamps) + loop.stats.stale_dropped
    assert estimated + sum(loop.stats.refused.values()) == len(steps)


def test_a_gap_longer_than_an_episode_gap_starts_a_fresh_stream(trained_lstm, readings):
    field, _ = readings
    clock = Clock()
    loop, _, _ = make_loop(trained_lstm, clock)
    for k in range(30):
        feed(loop, clock, field, k)
    clock.t += 600_000_000  # 0.6 s: a new episode in a dataset, a new stream in predict
    est = feed(loop, clock, field, 100)
    fresh = JointEstimator.load(trained_lstm).update(field[100], ok=np.ones(4, bool))
    np.testing.assert_allclose(est.q, fresh.q, atol=1e-9)


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    gaps_ms=st.lists(st.integers(1, 400), min_size=5, max_size=60),
    flagged=st.lists(st.booleans(), min_size=60, max_size=60),
)
def test_never_stale(trained_lstm, readings, gaps_ms, flagged):
    """For any arrival pattern (gaps, all-flagged readings) and a watchdog ticking every ms:
    a published estimate carries angles only from a reading with a usable sensor; after the
    watchdog time without one, everything published is invalid."""
    field, _ = readings
    clock = Clock()
    loop, published, _ = make_loop(trained_lstm, clock)
    every = np.full(4, SENSOR_MISSING, np.uint32)
    last_usable = None
    checked = 0
    for k, gap in enumerate(gaps_ms):
        target = clock.t + gap * 1_000_000
        while clock.t + 1_000_000 < target:
            clock.t += 1_000_000
            loop.check_watchdog(clock.t)
        clock.t = target - PERIOD_NS  # feed() adds one period
        est = feed(loop, clock, field, k, status=every if flagged[k] else None)
        if not flagged[k]:
            last_usable = clock.t
        for e in published[checked:]:
            if e.valid:
                assert e.has_reading and last_usable is not None and e.sensors_used > 0
            else:
                assert e.q is None and e.quat is None
        checked = len(published)
        if last_usable is not None and clock.t - last_usable >= loop._watchdog_ns + PERIOD_NS:
            assert not est.valid


def test_a_sensor_axis_dead_in_training_is_missing_live(trained_lstm, readings):
    """The model directory keeps what cleaning learned from its training data, and the live
    check flags by it: an axis dead there makes its sensor missing here, as the model saw it."""
    from types import SimpleNamespace

    config = JointEstimator.load(trained_lstm).config
    assert config.dataset.sensor_figures  # training recorded the figures
    figures = SensorFigures.from_dict(config.dataset.sensor_figures)
    axes = np.zeros((figures.sensor_count, 3), bool)
    axes[1, 1] = True  # sensor 1's y read one constant while x and z moved
    figures.missing_axes = axes
    dead_y = SimpleNamespace(dataset=SimpleNamespace(sensor_figures=figures.to_dict()))
    rig, field = load_rig(), readings[0]
    assert reading_check(rig, config).update(field[0]).all()  # this training data: all alive
    ok = reading_check(rig, dead_y).update(field[0])
    assert not ok[1] and np.delete(ok, 1).all()
    assert reading_check(rig).update(field[0]).all()  # an older model: the rig's rules alone


def test_the_report_gives_latency_per_model_kind(trained_lstm, readings):
    """Joints of two kinds: each kind's figures are over its own joints' readings only."""
    from types import SimpleNamespace

    from joint_calib.live.report import latency_by_model, summary_text

    field, _ = readings
    joints = []
    for kind, n in (("lstm", 5), ("physics", 3), ("lstm", 4)):
        clock = Clock()
        loop, _, _ = make_loop(trained_lstm, clock)
        for k in range(n):
            feed(loop, clock, field, k)
        loop.stats.latency_ns[:] = [1_000_000 * (1 + (kind == "physics"))] * n  # 1 or 2 ms
        joints.append(SimpleNamespace(kind=kind, loop=loop))
    got = latency_by_model(joints)
    assert set(got) == {"lstm", "physics"}
    assert got["lstm"]["readings"] == 9 and got["physics"]["readings"] == 3
    assert got["lstm"]["p99_ms"] == pytest.approx(1.0) and got["physics"]["p50_ms"] == 2.0
    text = summary_text(
        {
            "wall_s": 1.0,
            "stopped_by": "duration",
            "latency_ms": {"p50_ms": 1.0, "p99_ms": 2.0, "max_ms": 2.0},
            "latency_by_model_ms": got,
            "published": {"url": None},
            "joints": {},
        }
    )
    assert "physics: 3 readings, p50 2.000" in text and "lstm: 9 readings" in text


# -- joints estimated together (one thread, one batched update for the joints with a reading)


def _joint_reading(field, k, t_ns, status=None):
    s = field.shape[1]
    return Reading(
        t_ns, t_ns + 37_000_000, field[k], status if status is not None else np.zeros(s, np.uint32)
    )


def test_joints_estimated_together_equal_each_joint_alone(trained_lstm, readings):
    """Five joints (four stacked LSTMs and one on the torch engine, which runs alone), fed
    together in rounds where some have no reading: every estimate equals the one the same joint's
    own loop gives one reading at a time, to float32 rounding; flags, status and seq alike."""
    from joint_calib.live.loop import estimate_together
    from joint_calib.train.streaming import EstimatorGroup

    field, _ = readings
    clock = Clock()
    together = [make_loop(trained_lstm, clock)[0] for _ in range(4)]
    alone = [make_loop(trained_lstm, clock)[0] for _ in range(4)]
    torch_est = JointEstimator.load(trained_lstm, backend="torch")
    for pair in (together, alone):
        lp = make_loop(trained_lstm, clock)[0]
        lp.estimator = (
            JointEstimator.load(trained_lstm, backend="torch") if pair is together else torch_est
        )
        pair.append(lp)
    group = EstimatorGroup([lp.estimator for lp in together])
    assert len(group.stacks) == 1 and group.stacks[0][0] == [0, 1, 2, 3]
    flagged = np.zeros(4, np.uint32)
    flagged[2] = SENSOR_MISSING
    compared = 0
    for k in range(120):
        clock.t += PERIOD_NS
        due = [j for j in range(5) if (k + j) % 4 != 0 or k < 5]  # a joint without a reading
        rs = [
            _joint_reading(
                field, (k + 40 * j) % len(field), clock.t, flagged if (k + j) % 9 == 0 else None
            )
            for j in due
        ]
        got = estimate_together([together[j] for j in due], rs, group, due)
        for j, r, g in zip(due, rs, got, strict=True):
            want = alone[j].on_reading(r)
            assert g is not None and want is not None
            assert (g.status, g.seq, g.sensors_used) == (want.status, want.seq, want.sensors_used)
            np.testing.assert_array_equal(g.sensor_flags, want.sensor_flags)
            np.testing.assert_allclose(g.q, want.q, atol=2e-5)
            compared += 1
    assert compared > 400
    assert any(lp.stats.readings < 120 for lp in together)  # some rounds went without a joint
    assert [lp.stats.readings for lp in together] == [lp.stats.readings for lp in alone]


def test_a_fault_in_one_stacked_joint_is_that_joints_alone(trained_lstm, readings):
    """Weights whose sums overflow in one joint of a stack: that joint's estimate is a fault;
    the other joints of the same batched update are valid and equal their own loops'."""
    from joint_calib.live.loop import estimate_together
    from joint_calib.train.streaming import EstimatorGroup

    field, _ = readings
    clock = Clock()
    loops = [make_loop(trained_lstm, clock)[0] for _ in range(3)]
    alone = make_loop(trained_lstm, clock)[0]
    core = loops[1].estimator._engine.core
    w_ih, w_hh, b = core.layers[0]
    # the largest weight 3e38: its sums overflow float32 on every reading
    core.layers[0] = (w_ih * (np.float32(3e38) / np.abs(w_ih).max()), w_hh, b)
    group = EstimatorGroup([lp.estimator for lp in loops])
    for k in range(5):
        clock.t += PERIOD_NS
        rs = [_joint_reading(field, k, clock.t) for _ in loops]
        got = estimate_together(loops, rs, group, [0, 1, 2])
        want = alone.on_reading(rs[0])
        assert got[1].status == "fault" and got[1].q is None
        for g in (got[0], got[2]):
            assert g.valid
            np.testing.assert_allclose(g.q, want.q, atol=2e-5)
    assert loops[1].stats.model_faults == 5 and loops[0].stats.model_faults == 0


class _Arriving:
    """A source whose readings arrive from another thread, as one rosbridge joint's do."""

    pending = True

    def __init__(self) -> None:
        import threading

        self._lock = threading.Lock()
        self._items: list[Reading] = []
        self._wake = None

    def wake_on(self, wake) -> None:
        self._wake = wake

    def arrive(self, r: Reading) -> None:
        with self._lock:
            self._items.append(r)
        if self._wake is not None:
            self._wake()

    def read_pending(self) -> list[Reading]:
        with self._lock:
            out, self._items = self._items, []
        return out

    def read(self) -> list[Reading]:  # pragma: no cover - the session reads them together
        return self.read_pending()


def _shared_joint(model, name: str, **kw) -> JointLoop:
    """One joint of the default rig for a session whose joints share one estimating thread."""
    rig = load_rig()
    return JointLoop(
        name,
        JointEstimator.load(model),
        LiveReadingCheck(rig.magnetic.sensor_count, facts=SensorFacts.of_rig(rig)),
        rate_hz=RATE_HZ,
        **kw,
    )


class _Outbox:
    def __init__(self) -> None:
        self.held = False
        self.flushes = 0
        self.sent_in_hold: list[int] = []

    def hold(self) -> None:
        self.held = True

    def flush(self) -> None:
        self.held = False
        self.flushes += 1


def test_a_joint_without_readings_does_not_hold_up_the_others(trained_lstm, readings):
    """Two joints on one estimating thread: one joint's readings stop (its board went quiet).
    The other's are all estimated and published, valid, each handed on through the outbox
    before it is stamped sent; the quiet one is published invalid (stale) by the same thread's
    watchdog, never with its last value."""
    import threading
    import time

    from joint_calib.live.loop import LiveSession, steady_ns

    field, _ = readings
    outbox = _Outbox()
    published: dict[str, list[LiveEstimate]] = {"a": [], "b": []}

    def publisher(name):
        def publish(est: LiveEstimate) -> None:
            if est.has_reading:  # (the watchdog's own invalid estimates go out at once)
                assert outbox.held  # held with the batch, handed on at its flush
                assert est.sent_ns == 0  # stamped sent only once handed on
            published[name].append(est)

        return publish

    loops = [
        _shared_joint(trained_lstm, name, watchdog_s=0.1, publisher=publisher(name))
        for name in ("a", "b")
    ]
    sources = [_Arriving(), _Arriving()]
    session = LiveSession(loops, sources, outbox=outbox)
    assert session.together == [0, 1]  # one estimating thread for both
    stop = threading.Event()
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(r=session.run(stop, duration_s=30)))
    runner.start()
    n = 60
    for k in range(n):
        t = steady_ns()
        sources[0].arrive(_joint_reading(field, k, t))
        if k < 10:
            sources[1].arrive(_joint_reading(field, k, t))
        time.sleep(1 / RATE_HZ)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (
        loops[0].stats.readings < n or not any(e.status == "stale" for e in published["b"])
    ):
        time.sleep(0.01)
    stop.set()
    runner.join(10)
    a, b = published["a"], published["b"]
    a_read = [e for e in a if e.has_reading]
    assert len(a_read) + loops[0].stats.stale_dropped == n  # every reading of the busy joint
    assert (
        all(e.valid for e in a_read) and loops[0].stats.readings + loops[0].stats.stale_dropped == n
    )
    assert [e.sample_ns for e in a_read] == sorted(e.sample_ns for e in a_read)
    assert sum(e.has_reading for e in b) + loops[1].stats.stale_dropped == 10
    stale = [e for e in b if e.status == "stale"]
    assert stale and all(e.q is None and not e.valid for e in stale)
    assert all(e.sent_ns >= e.receive_ns for e in a_read)
    assert outbox.flushes >= len(a_read) // 2
    assert result["r"].stopped_by == "signal"


def _magnetic_block(t0: int, n: int, dropped: set[int]) -> MagneticBatch:
    """``n`` readings 15 ms apart from ``t0`` with truth rows for all, readings for the kept."""
    t = t0 + 15_000_000 * np.arange(n, dtype=np.int64)
    kept = np.array([i for i in range(n) if i not in dropped], dtype=np.int64)
    truth = SimTruthBatch(
        log_time_ns=t, publish_time_ns=t - 1000, true_time_ns=t - 2000,
        q=np.zeros((n, 3)), quat=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        injected=np.zeros((n, 3), np.uint32), field_true_mT=np.zeros((n, 3, 3)),
        temperature_c=np.zeros((n, 3), np.float32),
    )  # fmt: skip
    field = np.arange(n * 9, dtype=np.float32).reshape(n, 3, 3)
    return MagneticBatch(
        t[kept], t[kept] - 1000, field[kept], np.zeros((len(kept), 3), np.uint32), truth=truth
    )


@settings(max_examples=60, deadline=None)
@given(
    blocks=st.lists(
        st.tuples(st.integers(1, 8), st.sets(st.integers(0, 7), max_size=3)),
        min_size=1, max_size=4,
    ),
    steps=st.lists(st.integers(0, 40_000_000), min_size=1, max_size=40),
)  # fmt: skip
def test_the_simulated_rig_releases_every_reading_and_truth_row_once_in_order_by_receive_time(
    blocks, steps
):
    """Released at any increasing times, a stream's batches come out whole: every reading and
    every truth row (a dropped reading's included) exactly once, oldest first, none before its
    receive time, each reading with its own field."""
    from joint_calib.live.sim import _Pending

    pending, t0, made = _Pending(), 1_000_000_000, []
    for n, dropped in blocks:
        made.append(_magnetic_block(t0, n, dropped))
        pending.add(made[-1])
        t0 += 15_000_000 * n
    out, truth_out, now = [], [], 1_000_000_000 - 1
    for step in [*steps, 10**12]:
        now += step
        part = pending.release(now)
        if part is None:
            continue
        assert (part.log_time_ns <= now).all() and (part.truth.log_time_ns <= now).all()
        out.append(part)
        truth_out.append(part.truth.log_time_ns)
    got = np.concatenate([b.log_time_ns for b in out]) if out else np.zeros(0, np.int64)
    np.testing.assert_array_equal(got, np.concatenate([b.log_time_ns for b in made]))
    np.testing.assert_array_equal(
        np.concatenate(truth_out), np.concatenate([b.truth.log_time_ns for b in made])
    )
    np.testing.assert_array_equal(
        np.concatenate([b.field_mT for b in out]), np.concatenate([b.field_mT for b in made])
    )
    assert pending.next_ns() is None


def test_a_reading_holds_the_newest_target_before_it_and_its_own_reference():
    """``readings_of``: each reading carries the command last received before it (none before
    the first) and the truth quaternion of its own sample time (none where there is none)."""
    from joint_calib.live.sources import readings_of

    batch = _magnetic_block(1_000_000_000, 4, {2})
    sample = batch.publish_time_ns
    targets = (
        [1_000_000_000 + 5, 1_015_000_000, 1_040_000_000],
        np.array([[1.0] * 3, [2.0] * 3, [3.0] * 3]),
    )
    reference = (sample[[0, 2]], np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]))
    got = readings_of(batch, targets, reference)
    assert [r.receive_ns for r in got] == batch.log_time_ns.tolist()
    assert got[0].target is None  # the first target came 5 ns after the first reading
    assert [r.target[0] for r in got[1:]] == [2.0, 3.0]  # at 15 ms (its own instant) and 45 ms
    assert got[0].reference_quat[3] == 1.0 and got[2].reference_quat[2] == 1.0
    assert got[1].reference_quat is None
    np.testing.assert_array_equal(got[2].field_mT, batch.field_mT[2])


def test_the_collection_between_readings_is_of_the_oldest_generation_past_its_count():
    """``collect_if_due``: nothing below the young count, else the oldest generation whose
    count is past its threshold (as the interpreter's own trigger chooses); while a session's
    ``collections_between_readings`` is entered the interpreter's own trigger is further off,
    and restored after."""
    import gc

    from joint_calib.live.loop import (
        IDLE_COLLECTION_FACTOR,
        collect_if_due,
        collections_between_readings,
    )

    seen: list[int] = []

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            seen.append(info["generation"])

    gc.callbacks.append(on_gc)
    try:
        collect_if_due((10**9, 10, 10))
        assert seen == []
        collect_if_due((0, 10**9, 10**9))
        assert seen == [0]
        collect_if_due((0, 0, 10**9))
        assert seen == [0, 1]
        collect_if_due((0, 0, 0))
        assert seen == [0, 1, 2]
    finally:
        gc.callbacks.remove(on_gc)
    before = gc.get_threshold()
    with collections_between_readings():
        assert gc.get_threshold() == (before[0] * IDLE_COLLECTION_FACTOR, *before[1:])
    assert gc.get_threshold() == before


def test_the_shared_thread_is_idle_once_a_burst_of_readings_is_estimated(trained_lstm, readings):
    """Three joints on one estimating thread, their readings arriving in bursts (one each, a
    few hundred µs apart) 15 ms apart: ``between_readings`` runs once per burst, after every
    reading of the burst has been estimated, never while one of them waits."""
    import threading
    import time

    from joint_calib.live.loop import LiveSession, steady_ns

    field, _ = readings
    loops = [_shared_joint(trained_lstm, name) for name in ("a", "b", "c")]
    sources = [_Arriving() for _ in loops]
    idle_at: list[tuple[int, ...]] = []  # each joint's readings estimated when idle was called

    def between() -> None:
        idle_at.append(tuple(lp.stats.readings for lp in loops))

    session = LiveSession(loops, sources, between_readings=between)
    stop = threading.Event()
    runner = threading.Thread(target=lambda: session.run(stop, duration_s=30))
    runner.start()
    bursts = 20
    for k in range(bursts):
        for src in sources:
            src.arrive(_joint_reading(field, k, steady_ns()))
            time.sleep(0.0003)
        time.sleep(0.015)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(idle_at) < bursts:
        time.sleep(0.01)
    stop.set()
    runner.join(10)
    assert [lp.stats.readings for lp in loops] == [bursts] * 3
    # once per burst (a burst split by the machine may make it twice), each after a whole burst
    assert bursts <= len(idle_at) <= 2 * bursts
    whole = [n for n in idle_at if len(set(n)) == 1]
    assert len(whole) >= bursts and {n[0] for n in whole} == set(range(1, bursts + 1))
