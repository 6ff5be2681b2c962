"""Trajectories: inside the limits, speed-bounded, reproducible, and coverage beats random walk."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from joint_calib.collect.trajectory import (
    Coverage,
    RandomWalk,
    make_trajectory,
    polygon_is_convex,
    segments_inside,
)
from joint_calib.rig import BoxLimits, PolygonLimits, Range, load_rig, rig_from_dict

TARGET_RATE_HZ = 50.0  # the default rig's target rate (the paper records every 20 ms)
EPS = 1e-9


@st.composite
def limits_strategy(draw: st.DrawFn) -> BoxLimits | PolygonLimits:
    def rng_pair() -> tuple[float, float]:
        lo = draw(st.floats(-2.5, 2.0))
        width = draw(st.floats(0.05, 2.0))
        return lo, lo + width

    c0, c1 = rng_pair()
    q2 = Range(min=c0, max=c1)
    if draw(st.booleans()):
        (a0, a1), (b0, b1) = rng_pair(), rng_pair()
        return BoxLimits(q0=Range(min=a0, max=a1), q1=Range(min=b0, max=b1), q2=q2)
    # a random convex polygon: the hull of random points
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    n = draw(st.integers(3, 12))
    centre = rng.uniform(-1.5, 1.5, 2)
    pts = centre + rng.uniform(-1.0, 1.0, (n, 2)) * rng.uniform(0.1, 1.0, 2)
    try:
        hull = pts[ConvexHull(pts).vertices]
    except Exception:  # noqa: BLE001 - degenerate draw (collinear points)
        hull = centre + np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]])
    x, y = hull[:, 0], hull[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    if area < 0.05 * np.ptp(x) * np.ptp(y):  # a sliver, which the rig refuses as a joint range
        hull = centre + np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]])
    return PolygonLimits(q0q1=[tuple(p) for p in hull.tolist()], q2=q2)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    limits=limits_strategy(),
    seed=st.integers(-(2**40), 2**40),
    kind=st.sampled_from(["random-walk", "coverage"]),
    max_speed=st.floats(0.05, 3.0),
    dwell_max=st.floats(0.0, 1.0),
)
def test_targets_inside_limits_and_speed_bounded(limits, seed, kind, max_speed, dwell_max):
    cls = Coverage if kind == "coverage" else RandomWalk
    kwargs = {"candidates": 16} if kind == "coverage" else {}
    traj = cls(
        limits, max_speed=max_speed, dwell=Range(min=0.0, max=dwell_max), seed=seed, **kwargs
    )
    t = np.arange(0.0, 40.0, 1.0 / TARGET_RATE_HZ)
    q = traj.targets(t)
    assert q.shape == (len(t), 3)
    assert limits.contains(q, tol=1e-9).all()
    step = np.abs(np.diff(q, axis=0))
    assert (step <= max_speed * np.diff(t)[:, None] + EPS).all()
    # the knots themselves (the steepest points of the path) also respect the bound
    kt, kq = traj.waypoints(40.0)
    dt = np.diff(kt)
    moving = dt > 0
    assert (
        np.abs(np.diff(kq, axis=0))[moving] <= max_speed * dt[moving, None] * (1 + 1e-12) + EPS
    ).all()
    # it actually moves (not stuck at the start)
    assert np.ptp(q, axis=0).max() > 0


@pytest.mark.parametrize("kind", ["random-walk", "coverage"])
def test_reproducible_and_independent_of_query_order(kind):
    rig = load_rig()
    d = rig.to_dict()
    d["trajectory"]["kind"] = kind
    rig = rig_from_dict(d)
    t = np.arange(0.0, 120.0, 0.02)
    full = make_trajectory(rig, 7).targets(t)
    assert np.array_equal(full, make_trajectory(rig, 7).targets(t))
    assert not np.allclose(full, make_trajectory(rig, 8).targets(t))
    # any order and any chunking give the same targets (lazy extension is deterministic)
    lazy = make_trajectory(rig, 7)
    perm = np.random.default_rng(0).permutation(len(t))
    out = np.empty_like(full)
    for chunk in np.array_split(perm, 37):
        out[chunk] = lazy.targets(t[chunk])
    assert np.array_equal(out, full)
    # an hour ahead first, then the start: still the same path
    late = make_trajectory(rig, 7)
    hour = late.targets(np.array([3600.0]))
    assert np.array_equal(late.targets(t), full)
    assert rig.limits.contains(hour).all()


def test_make_trajectory_uses_rig_kind_and_limits():
    rig = load_rig()
    assert isinstance(make_trajectory(rig, 0), RandomWalk)
    d = rig.to_dict()
    d["trajectory"]["kind"] = "coverage"
    assert isinstance(make_trajectory(rig_from_dict(d), 0), Coverage)
    q = make_trajectory(rig, 0).targets(np.arange(0, 60, 0.02))
    assert rig.limits.contains(q).all()


def test_dwell_pauses_at_targets():
    limits = BoxLimits(q0=Range(min=-1, max=1), q1=Range(min=-1, max=1), q2=Range(min=-1, max=1))
    traj = RandomWalk(limits, max_speed=0.5, dwell=Range(min=0.4, max=0.4), seed=1)
    kt, kq = traj.waypoints(30.0)
    dwell = np.diff(kt)[np.all(np.diff(kq, axis=0) == 0, axis=1)]
    assert len(dwell) >= 5 and np.allclose(dwell, 0.4)
    # without dwell no two consecutive knots share a position
    traj = RandomWalk(limits, max_speed=0.5, dwell=Range(min=0.0, max=0.0), seed=1)
    kt, kq = traj.waypoints(30.0)
    assert np.all(np.any(np.diff(kq, axis=0) != 0, axis=1))
    # the slowest joint sets each segment's duration: one joint moves at exactly max_speed
    speed = np.abs(np.diff(kq, axis=0)) / np.diff(kt)[:, None]
    assert np.allclose(speed.max(axis=1), 0.5)


def test_concave_polygon_paths_stay_inside():
    # an L-shaped (concave) shoulder limit: straight moves must not cut the notch
    poly = [(0.0, 0.0), (2.0, 0.0), (2.0, 0.5), (0.5, 0.5), (0.5, 2.0), (0.0, 2.0)]
    limits = PolygonLimits(q0q1=poly, q2=Range(min=-0.5, max=0.5))
    assert not polygon_is_convex(np.asarray(poly))
    # a segment from one arm of the L to the other crosses the notch
    ok = segments_inside(
        np.array([1.8, 0.2, 0.0]), np.array([[0.2, 1.8, 0.0], [0.2, 0.2, 0.0]]), limits
    )
    assert ok.tolist() == [False, True]
    for cls in (RandomWalk, Coverage):
        traj = cls(limits, max_speed=1.0, dwell=Range(min=0.0, max=0.2), seed=3)
        q = traj.targets(np.arange(0, 200, 0.005))
        assert limits.contains(q, tol=1e-9).all()
        # and both arms of the L get visited
        assert (q[:, 0] > 1.0).any() and (q[:, 1] > 1.0).any()


def _coverage_metrics(q: np.ndarray, limits, cells: int = 10) -> tuple[float, float]:
    """Fraction of reachable grid cells visited, and the normalised entropy of visits."""
    b = limits.bounds()
    u = np.clip(((q - b[:, 0]) / (b[:, 1] - b[:, 0]) * cells).astype(int), 0, cells - 1)
    counts = np.bincount((u[:, 0] * cells + u[:, 1]) * cells + u[:, 2], minlength=cells**3)
    grid = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    reachable = limits.contains(b[:, 0] + (grid + 0.5) / cells * (b[:, 1] - b[:, 0]))
    p = counts[counts > 0] / counts.sum()
    return float((counts[reachable] > 0).mean()), float(
        -(p * np.log(p)).sum() / np.log(reachable.sum())
    )


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_coverage_covers_workspace_more_evenly_than_random_walk(seed):
    rig = load_rig()
    cfg = rig.trajectory
    t = np.arange(0.0, 240.0, 1.0 / cfg.target_rate_hz)
    walk = RandomWalk(rig.limits, max_speed=cfg.max_speed, dwell=cfg.dwell, seed=seed).targets(t)
    cover = Coverage(rig.limits, max_speed=cfg.max_speed, dwell=cfg.dwell, seed=seed).targets(t)
    # a grid finer than the generator's own (10 vs 8 cells per angle),
    # so the test is not its objective
    occ_w, ent_w = _coverage_metrics(walk, rig.limits)
    occ_c, ent_c = _coverage_metrics(cover, rig.limits)
    assert occ_c > occ_w + 0.05, (occ_c, occ_w)
    assert ent_c > ent_w, (ent_c, ent_w)
