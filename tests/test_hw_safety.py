"""The sink's own line of defence: non-finite targets dropped, limits clamp, speed bound on the
send clock (a stall, a burst of late targets or a jump of the stamps moves the joint no faster)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.collect.backends.safety import TargetGuard, clamp_to_limits, project_to_polygon
from joint_calib.collect.log_format import TargetBatch
from joint_calib.rig import BoxLimits, load_rig

RIG = load_rig("joint_calib/rigs/robot-shoulder-left.toml")  # polygon limits, max_speed 0.45
POLY = np.asarray(RIG.limits.q0q1)
PERIOD_NS = round(1e9 / RIG.trajectory.target_rate_hz)
angles = st.floats(-3.0, 3.0, allow_nan=False)
# what a buggy upstream may hand the sink: NaN, ±inf, huge, tiny, ordinary angles
wild = st.one_of(
    angles,
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e308, -1e308, 1e-300]),
    st.floats(allow_nan=True, allow_infinity=True),
)


class FakeClock:
    """A monotonic clock (ns) the test moves by hand."""

    def __init__(self, t_ns: int = 10**12):
        self.t = t_ns

    def __call__(self) -> int:
        return self.t


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(angles, angles, angles), min_size=1, max_size=20))
def test_clamped_targets_are_inside_and_inside_targets_untouched(qs):
    q = np.asarray(qs, float)
    out = clamp_to_limits(q, RIG.limits)
    assert RIG.limits.contains(out).all()
    inside = RIG.limits.contains(q, tol=0.0)
    np.testing.assert_array_equal(out[inside], q[inside])


@settings(max_examples=100, deadline=None)
@given(st.tuples(angles, angles))
def test_projection_is_the_nearest_boundary_point(p):
    p = np.asarray([p], float)
    got = project_to_polygon(p, POLY)[0]
    # dense samples of the boundary: none is nearer than the projection
    a, b = POLY, np.roll(POLY, -1, axis=0)
    t = np.linspace(0, 1, 400)[:, None, None]
    samples = (a + t * (b - a)).reshape(-1, 2)
    assert np.linalg.norm(got - p[0]) <= np.min(np.linalg.norm(samples - p[0], axis=1)) + 1e-9


def test_box_limits_clip_per_joint():
    box = BoxLimits(q0=[-1, 1], q1=[-0.5, 0.5], q2=[0, 2])
    out = clamp_to_limits(np.array([[2.0, -3.0, 1.0]]), box)
    np.testing.assert_array_equal(out, [[1.0, -0.5, 1.0]])


def test_huge_finite_targets_clamp_to_a_finite_point_inside():
    q = np.array([[1e308, -1e308, 1e308], [-1e300, 1e300, 0.0], [1e308, 1e308, -1e308]])
    for limits in (RIG.limits, BoxLimits(q0=[-1, 1], q1=[-0.5, 0.5], q2=[0, 2])):
        out = clamp_to_limits(q, limits)
        assert np.isfinite(out).all() and limits.contains(out).all()


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.tuples(wild, wild, wild),
            # time between sends: bursts (0), jitter, periods, stalls of seconds
            st.one_of(
                st.just(0),
                st.integers(0, 3 * PERIOD_NS),
                st.integers(0, 5_000_000_000),
            ),
            # the targets' own stamps: in order, stalled, jumping back and forth
            st.integers(-(2**62), 2**62),
        ),
        min_size=1,
        max_size=60,
    ),
    st.booleans(),
)
def test_nothing_non_finite_outside_or_too_fast_is_ever_sent(steps, box):
    limits = BoxLimits(q0=[-1, 0.5], q1=[-1.2, -0.1], q2=[-1.5, 0.0]) if box else RIG.limits
    clock = FakeClock()
    guard = TargetGuard(limits, 0.45, period_s=PERIOD_NS / 1e9, clock=clock)
    sent: list[tuple[int, np.ndarray]] = []
    last_finite_input = None
    for q, dt, stamp in steps:
        clock.t += dt
        out, events = guard.step(stamp, np.asarray(q, float))
        finite = np.isfinite(q).all()
        if not finite:
            # dropped, never sent, never remembered
            assert out is None
            assert guard.last_q is None or np.array_equal(guard.last_q, sent[-1][1])
            continue
        last_finite_input = q
        assert out is not None
        assert np.isfinite(out).all()
        assert limits.contains(out[None])[0]
        if sent:
            t_prev, q_prev = sent[-1]
            # by the send clock, never by the stamps
            assert np.all(np.abs(out - q_prev) <= 0.45 * (clock.t - t_prev) / 1e9 + 1e-12)
        sent.append((clock.t, out))
    assert guard.dropped == sum(not np.isfinite(q).all() for q, _, _ in steps)
    if last_finite_input is None:
        assert guard.last_q is None


def test_a_nan_first_target_is_dropped_and_does_not_latch():
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)
    out, events = guard.step(0, np.array([math.nan, math.nan, -0.5]))
    assert out is None and guard.last_q is None
    assert events[0][1] == "WARNING" and "target dropped (not finite)" in events[0][2]
    clock.t += PERIOD_NS
    out, events = guard.step(PERIOD_NS, np.array([0.0, -0.5, -0.5]))
    np.testing.assert_array_equal(out, [0.0, -0.5, -0.5])  # nothing to bound it against yet
    assert [level for _, level, _ in events] == ["INFO"]
    assert "1 target in a row dropped as not finite" in events[0][2]
    # an inf with polygon limits is dropped the same way, and the joint stays where it was
    clock.t += PERIOD_NS
    out, _ = guard.step(2 * PERIOD_NS, np.array([math.inf, -0.5, -0.5]))
    assert out is None
    np.testing.assert_array_equal(guard.last_q, [0.0, -0.5, -0.5])


def test_a_stall_then_a_burst_of_late_targets_moves_the_joint_at_max_speed_by_wall_clock():
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)  # 0.45 rad/s, 50 Hz
    guard.step(0, np.array([0.0, -0.5, -0.5]))
    clock.t += 2_000_000_000  # the process stood still for 2 s
    # ... and then sends the 100 targets it missed within 2 ms, the trajectory having moved on
    qs = np.c_[np.linspace(0.01, 0.56, 100), np.full(100, -0.5), np.full(100, -0.5)]
    out = []
    for k, q in enumerate(qs):
        out.append(guard.step((k + 1) * PERIOD_NS, q)[0])
        clock.t += 20_000  # 20 µs apart
    moved = out[-1][0] - 0.0
    # one period's step for the stall (a ramp, not a jump), then 0.45 rad/s over the 2 ms burst
    assert moved <= 0.45 * (0.02 + 100 * 20e-6) + 1e-12
    assert moved < 0.011


def test_a_jump_of_the_stamps_lets_no_fast_step_through():
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)
    guard.step(0, np.array([0.0, -0.5, -0.5]))
    clock.t += PERIOD_NS
    out, events = guard.step(10**15, np.array([0.5, -0.5, -0.5]))  # stamp jumps 11 days ahead
    assert out[0] == pytest.approx(0.45 * 0.02)
    assert "too fast" in events[0][2]


def test_a_valid_trajectory_sent_on_schedule_passes_untouched():
    from joint_calib.collect.trajectory import make_trajectory

    traj = make_trajectory(RIG, seed=5)
    t = np.arange(0, 30, 1 / RIG.trajectory.target_rate_hz)
    q = traj.targets(t)
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)
    events, out = [], []
    for tk, qk in zip(t, q, strict=True):
        clock.t += PERIOD_NS
        o, ev = guard.step(int(tk * 1e9), qk)
        out.append(o)
        events += ev
    assert events == []
    np.testing.assert_array_equal(np.array(out), q)


def test_speed_bound_names_the_reason_and_runs_are_reported_once():
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)  # 0.45 rad/s

    def send(t_ms: int, q0: float):
        clock.t = 10**12 + t_ms * 1_000_000
        out, events = guard.apply(
            TargetBatch(np.array([t_ms * 10**6]), np.array([t_ms * 10**6]), [[q0, -0.5, -0.5]])
        )
        return out, events

    send(0, 0.0)
    out, events = send(20, 0.3)  # 15 rad/s asked
    np.testing.assert_allclose(out.q[0], [0.009, -0.5, -0.5])
    assert "too fast (15.00 rad/s > 0.45)" in events[0][2]
    out, events = send(40, 5.0)
    assert events == []  # the same run of clamped targets goes on
    out, events = send(60, out.q[0, 0] + 0.001)
    assert events[0][1] == "INFO"
    assert events[0][2].startswith("2 targets in a row clamped over 0.02 s")
    send(80, 5.0)
    _, events = send(100, 5.0)
    assert events == [] and guard.clamped == 4


def test_a_batch_sent_at_once_moves_no_further_than_its_first_target():
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)
    guard.step(0, np.array([0.0, -0.5, -0.5]))
    clock.t += PERIOD_NS
    t = np.arange(1, 6) * PERIOD_NS
    q = np.c_[np.arange(1, 6) * 0.008, np.full(5, -0.5), np.full(5, -0.5)]
    out, _ = guard.apply(TargetBatch(t, t.copy(), q))
    np.testing.assert_allclose(out.q[:, 0], 0.008)  # the first moved; the rest had no time


@pytest.mark.parametrize("speed", [math.nan, math.inf, 0.0, -1.0])
def test_the_guard_refuses_a_speed_that_bounds_nothing(speed):
    with pytest.raises(ValueError, match="max_speed"):
        TargetGuard(RIG.limits, speed)


def test_a_target_after_a_late_send_waits_a_little_instead_of_being_clamped():
    clock = FakeClock()
    guard = TargetGuard.for_rig(RIG, clock=clock)  # 0.45 rad/s, 50 Hz
    guard.step(0, np.array([0.0, -0.5, -0.5]))
    clock.t += PERIOD_NS - 4_000_000  # the previous send was 4 ms late: this one comes early
    q = np.array([0.4 * 0.02, -0.5, -0.5])  # a valid step at 0.4 rad/s over a whole period
    wait = guard.pace_s(q)
    assert 0 < wait <= 0.25 * PERIOD_NS / 1e9
    assert wait == pytest.approx(0.4 * 0.02 / 0.45 - 0.016)
    clock.t += int(np.ceil(wait * 1e9))
    out, events = guard.step(PERIOD_NS, q)
    np.testing.assert_array_equal(out, q)
    assert events == []
    # a burst (no time since the last send) or a runaway target: no waiting, clamped
    assert guard.pace_s(q + [0.008, 0, 0]) == 0.0
    assert guard.pace_s(np.array([1.0, -0.5, -0.5])) == 0.0
    assert guard.pace_s(np.array([np.nan, -0.5, -0.5])) == 0.0
