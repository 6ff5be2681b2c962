"""The sink's own line of defence: limits clamp and speed bound."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from joint_calib.collect.backends.safety import TargetGuard, clamp_to_limits, project_to_polygon
from joint_calib.collect.log_format import TargetBatch
from joint_calib.rig import BoxLimits, load_rig

RIG = load_rig("joint_calib/rigs/robot-shoulder-left.toml")  # polygon limits, max_speed 0.45
POLY = np.asarray(RIG.limits.q0q1)
angles = st.floats(-3.0, 3.0, allow_nan=False)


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


def _batch(t_s, q):
    t = (np.asarray(t_s) * 1e9).astype(np.int64)
    return TargetBatch(t, t.copy(), np.asarray(q, float))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(angles, angles, angles), min_size=2, max_size=40), st.floats(0.005, 0.05))
def test_sent_targets_never_exceed_the_speed_bound_nor_leave_the_limits(qs, dt):
    guard = TargetGuard.for_rig(RIG)
    t = np.arange(len(qs)) * dt
    out, events = guard.apply(_batch(t, qs))
    assert RIG.limits.contains(out.q).all()
    step = np.abs(np.diff(out.q, axis=0))
    assert np.all(step <= guard.max_speed * dt + 1e-9)
    # every changed target is accounted for: a WARNING opens each run of them, an INFO counts it
    changed = ~np.all(np.isclose(out.q, np.asarray(qs), rtol=0, atol=1e-12), axis=1)
    starts = np.flatnonzero(changed & ~np.concatenate([[False], changed[:-1]]))
    warnings = [(t, text) for t, level, text in events if level == "WARNING"]
    infos = [text for _, level, text in events if level == "INFO"]
    assert [t for t, _ in warnings] == out.publish_time_ns[starts].tolist()
    assert all(text.startswith("target clamped") for _, text in warnings)
    counted = sum(int(text.split()[0]) for text in infos)
    trailing = len(changed) - (np.flatnonzero(~changed).max() + 1 if (~changed).any() else 0)
    assert counted + trailing == int(changed.sum())
    assert guard.clamped == int(changed.sum())


def test_a_valid_trajectory_passes_untouched():
    from joint_calib.collect.trajectory import make_trajectory

    traj = make_trajectory(RIG, seed=5)
    t = np.arange(0, 30, 1 / RIG.trajectory.target_rate_hz)
    q = traj.targets(t)
    guard = TargetGuard.for_rig(RIG)
    out, events = guard.apply(_batch(t, q))
    assert events == []
    np.testing.assert_array_equal(out.q, q)


def test_speed_bound_holds_across_batches_and_names_the_reason():
    guard = TargetGuard.for_rig(RIG)  # 0.45 rad/s
    guard.apply(_batch([0.0], [[0.0, -0.5, -0.5]]))
    out, events = guard.apply(_batch([0.02], [[0.3, -0.5, -0.5]]))  # 15 rad/s asked
    np.testing.assert_allclose(out.q[0], [0.009, -0.5, -0.5])
    assert "too fast (15.00 rad/s > 0.45)" in events[0][2]
    out, events = guard.apply(_batch([0.04], [[5.0, -0.5, -0.5]]))
    assert events == []  # the same run of clamped targets goes on
    out, events = guard.apply(_batch([0.06], [[out.q[0, 0] + 0.001, -0.5, -0.5]]))
    assert events[0][1] == "INFO" and events[0][2].startswith(
        "2 targets in a row clamped over 0.02 s"
    )
    guard.apply(_batch([0.08], [[5.0, -0.5, -0.5]]))
    _, events = guard.apply(_batch([0.10], [[5.0, -0.5, -0.5]]))
    assert events == [] and guard.clamped == 4
