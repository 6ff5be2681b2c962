"""The safety guard under fuzzing, through the real rosbridge sink to the fake robot.

Each example is one hostile target sequence (see :mod:`tests.fuzz.probe_safety_guard`): NaN,
inf, huge and far targets, stamps stalling or jumping, bursts and pauses of the sender. What the
fake rosbridge server received must be finite, inside the limits, exactly what the sink reported,
and never faster than ``max_speed`` by the sink's send clock.
"""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz.campaign import guarded
from tests.fuzz.probe_safety_guard import PROBE, case


@given(st.integers(0, 2**32 - 1))
def test_the_robot_never_receives_a_bad_target(seed: int) -> None:
    c = case(seed, max_sends=15, max_pause_s=0.05)  # short sequences: CI's budget
    outcome = guarded(PROBE.check, PROBE.timeout_s)(c)
    assert outcome.kind == "ok", outcome.detail


def test_the_oracle_catches_what_the_old_guard_let_through() -> None:
    """The checks can fail: a NaN that went out, a step by the stamps, a target outside."""
    import numpy as np

    from joint_calib.rig import load_rig
    from tests.fuzz.probe_safety_guard import RIG, violations

    limits = load_rig(RIG).limits
    q = [[-0.3, -0.6, -0.8], [float("nan"), float("nan"), -0.5], [-0.3, -0.6, -0.8]]
    recv = [(k * 20_000_000, {"position": v}) for k, v in enumerate(q)]
    sent = [(k * 20_000_000, np.array(v)) for k, v in enumerate(q)]
    assert violations(recv, sent, [np.array(v) for v in q], limits, 0.45, 0.02)["non_finite"] == 1
    # 92 targets within 2 ms after a stall: 0.56 rad at once by the send clock
    q = [[-0.3 + 0.006 * k, -0.6, -0.8] for k in range(93)]
    recv = [(k * 20_000, {"position": v}) for k, v in enumerate(q)]
    sent = [(k * 20_000, np.array(v)) for k, v in enumerate(q)]
    bad = violations(recv, sent, [np.array(v) for v in q], limits, 0.45, 0.02)
    assert bad["too_fast"] > 0
    q = [[-0.3, -0.6, -0.8], [3.0, 3.0, 3.0]]
    recv = [(k * 10**9, {"position": v}) for k, v in enumerate(q)]
    sent = [(k * 10**9, np.array(v)) for k, v in enumerate(q)]
    assert violations(recv, sent, [np.array(v) for v in q], limits, 10.0, 0.02)["outside"] == 1


def test_a_real_time_session_stopped_twice_sends_nothing_bad() -> None:
    """One session of :mod:`tests.fuzz.probe_realtime_sessions` (the campaign runs many):
    `collect` in real time against the hardware fakes, hostile targets, two SIGSTOP stalls."""
    from tests.fuzz.probe_realtime_sessions import PROBE as SESSIONS
    from tests.fuzz.probe_realtime_sessions import Session

    s = Session("collect, two stalls", "collect", 3, 3.0, [(0.5, 1.5), (1.2, 0.4)])
    outcome = guarded(SESSIONS.check, SESSIONS.timeout_s)(s)
    assert outcome.kind == "ok", outcome.detail


def test_the_robot_receives_no_backlog_after_a_stall_and_sessions_keep_monotonic_time() -> None:
    """The quick form of :mod:`tests.fuzz.probe_realtime_receiver`: the fake robot's process
    frozen 0.5 s under a streaming sink, and a ``collect`` whose wall clock steps back an hour.
    What was broken: the backlog of a stall arrived as one burst (25 targets for 0.5 s, 103 for
    2 s), and a wall-clock step stopped the streams or ended the session. Generous margins: the
    in-flight bound is about 5 targets, and this machine's own hiccups bunch a few more."""
    from tests.fuzz.probe_realtime_receiver import run

    for r in run(quick=True):
        assert not r.problems, (r.probe, r.problems)
        assert r.targets > 50, r.probe
        assert r.most_in_40ms < 15, (r.probe, r.most_in_40ms)
