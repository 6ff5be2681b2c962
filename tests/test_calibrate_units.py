"""Calibrate's algorithms on synthetic arrays with known answers (no logs, fast)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib.calibrate.align import (
    parse_fractions,
    split_by_log,
    split_contiguous,
)
from joint_calib.calibrate.calibration import (
    CalibrationEntry,
    CalibrationError,
    ClockEntry,
    LogRef,
    Mounting,
    combine,
    read_calibration,
)
from joint_calib.calibrate.cleaning import magnetic_flags
from joint_calib.calibrate.clock import _jackknifed_root, correlate_offset, estimate_clock_offset
from joint_calib.calibrate.health import (
    ERROR_VALUE_MT,
    FLAG_DRIVER,
    FLAG_ERROR_VALUE,
    FLAG_FROZEN,
    FLAG_SATURATED,
    FLAG_SPIKE,
    TRACKER_JUMP,
    TRACKER_SETTLING,
    stream_health,
    tracker_health,
)
from joint_calib.calibrate.interp import autocorr_time, slerp
from joint_calib.calibrate.mounting import (
    ZeroMeanSpline,
    calibrate_mounting,
    hann_weights,
    robot_response,
)
from joint_calib.calibrate.readings import episodes
from joint_calib.calibrate.readings import held_targets as targets_at
from joint_calib.calibrate.splits import (
    interleave_pattern,
    log_split_kind,
    split_interleaved,
    split_log_rows,
)
from joint_calib.collect.log_format import TRACKING_RUNNING_OK, TRACKING_RUNNING_OUT_OF_RANGE
from joint_calib.errors import DatasetError
from joint_calib.rig import load_rig

T0 = 1_700_000_000_000_000_000


# ---- synthetic joint, trackers and field ------------------------------------------------------


def smooth_angles(t: np.ndarray, seed: int, speed: float = 1.0) -> np.ndarray:
    """Smooth joint angles inside roughly the shoulder's range (sum of sinusoids)."""
    rng = np.random.default_rng(seed)
    centre, amp = np.array([-0.4, -0.7, -0.9]), np.array([0.6, 0.5, 0.8])
    q = np.tile(centre, (len(t), 1))
    for k in range(3):
        for _ in range(4):
            f, ph = rng.uniform(0.05, 0.4) * speed, rng.uniform(0, 2 * np.pi)
            q[:, k] += amp[k] / 4 * np.sin(2 * np.pi * f * t + ph)
    return q


def dipole_field(q: np.ndarray) -> np.ndarray:
    """(N, S, 3) mT at the default rig's sensors: point dipoles of its magnets (a fast stand-in)."""
    rig = load_rig()
    r = Rotation.from_euler("xyz", q)
    out = np.zeros((len(q), len(rig.sim.sensors), 3))
    for m in rig.sim.magnets:
        moment = (
            Rotation.from_euler("xyz", m.orientation_deg, degrees=True).apply(m.polarization_T)
            * 1e-6
            / (4e-7 * np.pi)
        )
        p, mm = r.apply(np.array(m.position_m)), r.apply(moment)
        for j, s in enumerate(rig.sim.sensors):
            d = np.array(s.position_m) - p
            dist = np.linalg.norm(d, axis=1, keepdims=True)
            u = d / dist
            b = 1e-7 * (3 * u * np.sum(mm * u, axis=1, keepdims=True) - mm) / dist**3
            out[:, j] += (
                Rotation.from_euler("xyz", s.orientation_deg, degrees=True).inv().apply(b) * 1e3
            )
    return out


@pytest.fixture(scope="module")
def synthetic_session():
    """120 s: trackers at 90 Hz with noise and a 22 ms latency, a 65 Hz quantised field whose clock
    runs 43.1 ms ahead: the tracker→magnetic offset is 21.1 ms."""
    rng = np.random.default_rng(1)
    duration, off_mag, latency = 120.0, 0.0431, 0.022
    t_trk_phys = np.arange(0, duration, 1 / 90) + rng.normal(0, 3e-4, int(np.ceil(duration * 90)))
    x, y = Rotation.random(random_state=2), Rotation.random(random_state=3)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.028), (len(t_trk_phys), 3)))
    rel = x * Rotation.from_euler("xyz", smooth_angles(t_trk_phys, 0)) * y * noise
    t_mag_phys = np.arange(0, duration, 1 / 65)
    field = dipole_field(smooth_angles(t_mag_phys, 0))
    field = np.round((field + rng.normal(0, 0.1, field.shape)) / 0.13) * 0.13
    return {
        "t_trk": (T0 + (t_trk_phys + latency) * 1e9).astype(np.int64),
        "quat": rel.as_quat(),
        "t_mag": (T0 + (t_mag_phys + off_mag) * 1e9).astype(np.int64),
        "field": field.astype(np.float32),
        "offset_ns": (off_mag - latency) * 1e9,
    }


# ---- clock ----------------------------------------------------------------------------------


def test_clock_offset_recovered_to_sub_millisecond(synthetic_session):
    s = synthetic_session
    ok = np.ones(s["field"].shape[:2], bool)
    est = estimate_clock_offset(s["t_trk"], s["quat"], s["t_mag"], s["field"], ok)
    err_ms = (est.offset_ns - s["offset_ns"]) / 1e6
    coarse_ms = (est.coarse_offset_ns - s["offset_ns"]) / 1e6
    print(
        f"synthetic clock: coarse {coarse_ms:+.3f} ms, refined {err_ms:+.4f} ms ± "
        f"{est.uncertainty_ns / 1e6:.4f} ms"
    )
    assert abs(coarse_ms) < 10  # the model-free correlation lands within a few grid steps
    assert abs(err_ms) < 0.3  # the field regression: a fraction of the 15 ms magnetic period
    assert 0 < est.uncertainty_ns < 1e6
    assert "field regression" in est.method


@given(
    slope=st.floats(0.02, 2.0),
    root_ms=st.floats(-50, 50),
    trials_ms=st.lists(st.floats(-10, 10), min_size=2, max_size=4, unique=True),
    weights=st.lists(st.floats(0.1, 10), min_size=3, max_size=16),
)
@settings(max_examples=60, deadline=None)
def test_the_root_of_a_line_every_block_agrees_on_is_exact(slope, root_ms, trials_ms, weights):
    """Blocks whose dB/dt coefficients all lie on one line c = slope * (x - root): the line fit
    finds the root, and leaving any block out changes nothing, so the jackknife std is zero."""
    xs = [(root_ms + t) * 1e6 for t in trials_ms]
    assume(np.ptp(xs) >= 1e5)  # trial offsets at least 0.1 ms apart
    w = np.array(weights)
    evals = [(x, w * slope * (x - root_ms * 1e6) / 1e9, w) for x in xs]
    # the guess is where the secant left the root: every trial within the line's half-width
    root, std = _jackknifed_root(evals, root_ms * 1e6)
    assert root == pytest.approx(root_ms * 1e6, abs=1.0)  # ns
    assert std == pytest.approx(0.0, abs=1.0)


@given(
    roots_ms=st.lists(st.floats(-5, 5), min_size=4, max_size=16),
    slope=st.floats(0.02, 2.0),
)
@settings(max_examples=60, deadline=None)
def test_the_roots_jackknife_is_the_standard_error_of_the_blocks(roots_ms, slope):
    """Equal blocks that each cross zero at their own offset: the fitted root is their mean and
    the jackknife std its standard error, whatever the slope (it cancels in the root)."""
    r = np.array(roots_ms) * 1e6
    evals = [(x, slope * (x - r) / 1e9, np.ones(len(r))) for x in (-3e6, 4e6)]
    root, std = _jackknifed_root(evals, 0.0)
    assert root == pytest.approx(r.mean(), abs=1.0)
    assert std == pytest.approx(np.std(r, ddof=1) / np.sqrt(len(r)), rel=1e-6, abs=1.0)


def test_correlation_finds_a_pure_shift():
    t = T0 + np.arange(0, 60, 0.01) * 1e9
    rng = np.random.default_rng(0)
    sig = np.convolve(rng.random(len(t) + 50) ** 8, np.ones(30) / 30, "valid")[: len(t)]
    shift = 0.0734e9
    off, peak = correlate_offset(t.astype(np.int64), sig, (t + shift).astype(np.int64), sig)
    assert abs(off - shift) < 0.2e6
    assert peak > 0.95


# ---- mounting -------------------------------------------------------------------------------


def _commands_and_truth(duration: float, seed: int, axes: tuple[int, ...] = (0, 1, 2)):
    """Piecewise-linear targets at 50 Hz; the joint follows with 42 ms dead time, a 80 ms lag and a
    smooth tracking error of 0.03 rad (as in the default rig)."""
    rng = np.random.default_rng(seed)
    t_cmd = T0 + np.arange(0, duration, 0.02) * 1e9
    way_t = np.cumsum(rng.uniform(0.8, 2.5, 200))
    way_q = rng.uniform([-1.2, -1.3, -1.8], [0.4, -0.1, 0.0], (200, 3))
    q_cmd = np.stack([np.interp((t_cmd - T0) / 1e9, way_t, way_q[:, k]) for k in range(3)], axis=1)
    for k in set(range(3)) - set(axes):
        q_cmd[:, k] = -0.5
    t_trk = (T0 + np.arange(0.5, duration, 1 / 90) * 1e9).astype(np.int64)
    q = robot_response(t_cmd.astype(np.int64), q_cmd, t_trk, 0.042, 0.08)
    ts = (t_trk - T0) / 1e9
    err = np.zeros_like(q)
    for k in axes:
        for _ in range(3):
            f, ph = rng.uniform(0.5, 1.5) / 7.0, rng.uniform(0, 2 * np.pi)
            err[:, k] += 0.01 * np.sin(2 * np.pi * f * ts + ph)
    return t_cmd.astype(np.int64), q_cmd, t_trk, q + err


def test_mounting_and_robot_response_recovered():
    t_cmd, q_cmd, t_trk, q_true = _commands_and_truth(90, seed=4)
    x, y = Rotation.from_rotvec([0.4, -1.9, 0.7]), Rotation.from_rotvec([2.2, 0.3, -0.5])
    rng = np.random.default_rng(5)
    rel = (
        x
        * Rotation.from_euler("xyz", q_true)
        * y
        * Rotation.from_rotvec(rng.normal(0, 5e-4, (len(t_trk), 3)))
    )
    est = calibrate_mounting(t_trk, rel.as_quat(), t_cmd, q_cmd, "xyz")
    ex = np.degrees((est.X.inv() * x).magnitude())
    ey = np.degrees((est.Y.inv() * y).magnitude())
    plain = calibrate_mounting(t_trk, rel.as_quat(), t_cmd, q_cmd, "xyz", error_knot_s=None)
    px = np.degrees((plain.X.inv() * x).magnitude())
    py = np.degrees((plain.Y.inv() * y).magnitude())
    print(
        f"synthetic mounting: X {ex:.4f}°, Y {ey:.4f}° (without the tracking-error model: X "
        f"{px:.4f}°, Y {py:.4f}°); delay {est.delay_s * 1e3:.2f} ms, tau {est.tau_s * 1e3:.2f} ms"
    )
    assert ex < 0.05 and ey < 0.05
    assert abs(est.delay_s - 0.042) < 0.003 and abs(est.tau_s - 0.08) < 0.003
    assert est.warnings == []
    # the closed form alone is degrees off; the robust solve is what gets to hundredths
    assert est.closed_form["median_residual_deg"] > 0.1
    assert max(est.mount_base_std_deg + est.mount_moving_std_deg) < 0.1


def test_excitation_warning_when_one_axis_only():
    t_cmd, q_cmd, t_trk, q_true = _commands_and_truth(40, seed=6, axes=(2,))
    x, y = Rotation.from_rotvec([0.4, -1.9, 0.7]), Rotation.from_rotvec([2.2, 0.3, -0.5])
    rel = x * Rotation.from_euler("xyz", q_true) * y
    est = calibrate_mounting(t_trk, rel.as_quat(), t_cmd, q_cmd, "xyz")
    text = " ".join(est.warnings)
    assert "did not excite every axis" in text
    assert "q0 spans only" in text and "q1 spans only" in text


def test_robot_response_matches_sequential_recurrence():
    rng = np.random.default_rng(0)
    t = T0 + np.cumsum(rng.integers(15_000_000, 25_000_000, 2000)).astype(np.int64)
    u = rng.normal(size=(2000, 3))
    tau = 0.08
    x = np.empty_like(u)
    x[0] = u[0]
    for k in range(len(t) - 1):
        x[k + 1] = u[k] + (x[k] - u[k]) * np.exp(-(t[k + 1] - t[k]) / 1e9 / tau)
    tq = t[:-1] + 5_000_000
    expected = u[:-1] + (x[:-1] - u[:-1]) * np.exp(-0.005 / tau)
    got = robot_response(t, u, tq + 30_000_000, 0.03, tau)
    np.testing.assert_allclose(got, expected, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(20, 400), knot=st.floats(0.3, 5.0), seed=st.integers(0, 100), taper=st.booleans()
)
def test_zero_mean_spline_keeps_the_weighted_mean(n, knot, seed, taper):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 30, n))
    r = rng.normal(size=(n, 3)) + 0.3
    sp = ZeroMeanSpline(t, knot, taper=taper)
    w = sp.weights / sp.weights.sum()
    fit = sp.fit(r)
    np.testing.assert_allclose(w @ fit, 0, atol=1e-8)
    np.testing.assert_allclose(w @ (r - fit), w @ r, atol=1e-8)


def test_tapered_mean_of_a_slow_error_is_near_zero():
    """Why the taper: a finite log's plain mean of a 7 s sinusoid leaks; the
    Hann mean hardly does."""
    t = np.arange(0, 60, 1 / 90)
    rng = np.random.default_rng(3)
    worst_plain = worst_hann = 0.0
    for _ in range(50):
        e = np.sin(2 * np.pi * rng.uniform(0.5, 1.5) / 7.0 * t + rng.uniform(0, 2 * np.pi))
        w = hann_weights(t)
        worst_plain = max(worst_plain, abs(e.mean()))
        worst_hann = max(worst_hann, abs(w @ e / w.sum()))
    assert worst_hann < worst_plain / 10 and worst_hann < 0.005


# ---- health ---------------------------------------------------------------------------------


def _clean_field(n: int, seed: int) -> np.ndarray:
    """Quantised readings with dwell segments (a stationary joint repeats LSBs often)."""
    t = np.arange(n) / 65
    q = smooth_angles(t, seed)
    q[(t % 10) < 2] = q[((t % 10) < 2).argmax()]  # a 2 s dwell every 10 s
    rng = np.random.default_rng(seed)
    b = dipole_field(q) + rng.normal(0, 0.1, (n, 4, 3))
    return (np.round(b / 0.13) * 0.13).astype(np.float32)


def test_magnetic_flags_find_injected_faults_and_few_false_ones():
    n = 6000
    clean = _clean_field(n, 7)
    base = magnetic_flags(clean)
    assert base.fraction_flagged() < 0.002
    field = clean.copy()
    rng = np.random.default_rng(8)
    spikes = [
        (i, int(rng.integers(4))) for i in rng.choice(np.arange(20, n - 20), 60, replace=False)
    ]
    for i, k in spikes:
        field[i, k] += rng.normal(0, 20.0 / np.sqrt(3), 3).astype(np.float32)
    # a spike on a sensor reading near zero field: a relative-change rule fails there
    field[2980:3020, 1] = (np.round(rng.normal(0, 0.1, (40, 3)) / 0.13) * 0.13).astype(np.float32)
    field[3001, 1] = [6.0, 5.0, -4.0]
    field[2000:2060, 2] = field[2000, 2]  # frozen for ~1 s
    field[4000, 3] = ERROR_VALUE_MT
    field[4500, 0, 0] = 160.03  # saturated axis
    mf = magnetic_flags(field)
    hit = np.mean([bool(mf.flags[i, k] & FLAG_SPIKE) for i, k in spikes])
    assert hit >= 0.95
    assert mf.flags[3001, 1] & FLAG_SPIKE
    assert not (mf.flags[2982:3018, 1] & FLAG_SPIKE)[np.arange(36) != 19].any()
    assert np.all(mf.flags[2001:2060, 2] & FLAG_FROZEN)
    assert mf.flags[4000, 3] & FLAG_ERROR_VALUE and mf.flags[4500, 0] & FLAG_SATURATED
    injected = np.zeros(mf.flags.shape, bool)
    for i, k in spikes:
        injected[i, k] = True
    injected[2000:2060, 2] = injected[4000, 3] = injected[4500, 0] = injected[3001, 1] = True
    injected[2980, 1] = injected[3019, 1] = True  # the steps into and out of the zero-field stretch
    assert np.mean(mf.flags[~injected] != 0) < 0.003
    # the end of a frozen run is a step, not a spike
    assert not mf.flags[2060, 2] & FLAG_SPIKE


def test_frozen_status_bit_and_counter():
    field = _clean_field(300, 9)
    counter = np.tile(np.arange(300, dtype=np.uint32)[:, None], (1, 4))
    counter[100:103, 0] = 99  # counter stuck for three readings
    status = np.zeros((300, 4), np.uint32)
    status[200, 1] = 1 << 3
    status[250, 2] = 1 << 4  # parity error
    mf = magnetic_flags(field, status, counter)
    assert np.all(mf.flags[100:103, 0] & FLAG_FROZEN) and mf.flags[200, 1] & FLAG_FROZEN
    assert mf.flags[250, 2] & FLAG_DRIVER and mf.counts()["s2"]["driver_status"] == 1


def test_tracker_health_flags_jumps_losses_and_settling():
    n = 900
    t = T0 + (np.arange(n) * 1e9 / 90).astype(np.int64)
    ang = np.linspace(0, 1.0, n)  # 0.1 rad/s about z
    quat = Rotation.from_rotvec(np.stack([0 * ang, 0 * ang, ang], 1)).as_quat()
    quat[300] = Rotation.from_rotvec([0.3, 0, 0]).as_quat()  # a single jumped poll
    quat[::7] *= -1  # sign flips are the same rotation
    valid = np.ones((n, 2), bool)
    valid[500:530, 1] = False
    result = np.full((n, 2), TRACKING_RUNNING_OK)
    result[600:610, 0] = TRACKING_RUNNING_OUT_OF_RANGE
    th = tracker_health(t, quat, valid, result, settle_s=1.0)
    assert th.flags[300] & TRACKER_JUMP
    assert not th.valid[500:530].any() and not th.valid[600:610].any()
    assert np.all(th.flags[530:620] & TRACKER_SETTLING) and th.valid[700:].all()
    assert th.sign_flips > 100
    assert np.all(np.einsum("ij,ij->i", th.quat[1:], th.quat[:-1]) > 0)  # continuous sign


def test_stream_health_counts_gaps_duplicates_and_disorder():
    t = T0 + (np.arange(1000) * 1e9 / 65).astype(np.int64)
    t = np.delete(t, np.arange(100, 110))  # 10 dropped
    t = np.insert(t, 200, t[200])  # a duplicate
    t[500], t[501] = t[501], t[500]  # out of order
    h = stream_health(t, t + 2_000_000, 65.0)
    assert (
        h["dropped"] == 10 and h["gaps"] == 1 and h["duplicates"] == 1 and h["non_monotonic"] == 1
    )
    assert abs(h["receive_minus_publish_ms"] - 2.0) < 1e-9


# ---- interpolation, targets, splits ----------------------------------------------------------


def test_slerp_interpolates_and_refuses_gaps():
    t = T0 + np.array([0, 10, 20, 100, 110]) * 1_000_000
    rot = Rotation.from_rotvec([[0, 0, 0], [0, 0, 0.1], [0, 0, 0.2], [0, 0, 1.0], [0, 0, 1.1]])
    q, ok = slerp(t, rot.as_quat(), T0 + np.array([5, 10, 15, 50, 105, 120, -1]) * 1_000_000, 35e6)
    ang = Rotation.from_quat(q).as_rotvec()[:, 2]
    np.testing.assert_allclose(ang[:3], [0.05, 0.1, 0.15], atol=1e-12)
    np.testing.assert_allclose(ang[4], 1.05, atol=1e-12)
    assert ok.tolist() == [True, True, True, False, True, False, False]


def test_targets_are_the_newest_sent_before_receipt():
    t_cmd = np.array([10, 20, 30], dtype=np.int64)
    q = np.array([[1.0, 1, 1], [2, 2, 2], [3, 3, 3]])
    out = targets_at(t_cmd, q, np.array([5, 10, 25, 99]))
    assert np.isnan(out[0]).all() and out[1:, 0].tolist() == [1, 2, 3]


@settings(max_examples=40, deadline=None)
@given(
    train=st.floats(0.05, 0.9),
    val=st.floats(0.0, 0.5),
    guard=st.floats(0.0, 3.0),
    duration=st.floats(20, 300),
)
def test_contiguous_splits_leave_a_guard_between_splits(train, val, guard, duration):
    test = max(0.0, 1 - train - val)
    if train + val > 1:
        val = 1 - train
    t = (T0 + np.arange(0, duration, 1 / 65) * 1e9).astype(np.int64)
    labels = split_contiguous(t, (train, val, test), guard)
    ts = t / 1e9
    names = [n for n in ("train", "val", "test") if (labels == n).any()]
    for a in names:
        for b in names:
            if a < b:
                ta, tb = ts[labels == a], ts[labels == b]
                gap = (
                    np.min(np.abs(ta[:, None] - tb[None, :]))
                    if len(ta) * len(tb) < 4e6
                    else min(abs(ta.max() - tb.min()), abs(tb.max() - ta.min()))
                )
                assert gap >= guard - 2 / 65
    # blocks are contiguous and in time order train < val < test
    order = {"train": 0, "val": 1, "test": 2}
    seq = [order[x] for x in labels if x != "guard"]
    assert seq == sorted(seq)
    assert np.array_equal(labels, split_contiguous(t, (train, val, test), guard))  # deterministic


def _min_gap_between_splits(t_s: np.ndarray, labels: np.ndarray) -> float:
    """Smallest time between two rows of different (non-guard) splits: for time-ordered rows it is
    attained by two neighbours once the guard rows are taken out."""
    keep = labels != "guard"
    t, lab = t_s[keep], labels[keep]
    change = lab[1:] != lab[:-1]
    return float(np.min(np.diff(t)[change])) if change.any() else np.inf


@settings(max_examples=60, deadline=None)
@given(
    fractions=st.sampled_from([(0.7, 0.15, 0.15), (0.6, 0.2, 0.2), (0.8, 0.2, 0.0), (0.5, 0, 0.5)]),
    guard=st.floats(0.0, 2.0),
    block=st.floats(0.5, 10.0),
    duration=st.floats(5, 200),
    rate=st.floats(5, 120),
    jitter=st.floats(0, 0.9),
    gap_at=st.floats(0, 1),
    gap_s=st.sampled_from([0.0, 3.0, 1e6]),
    seed=st.integers(0, 1000),
)
def test_interleaved_splits_cannot_leak(
    fractions, guard, block, duration, rate, jitter, gap_at, gap_s, seed
):
    """Any train row and any val/test row of a log are at least the guard apart, whatever the
    rate, jitter, block length or gaps (a day-long one included), and the labels are the same
    every time."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(1 - jitter, 1 + jitter, int(duration * rate)) / rate)
    t[t > gap_at * duration] += gap_s
    t_ns = (T0 + t * 1e9).astype(np.int64)
    labels = split_interleaved(t_ns, fractions, guard, block)
    assert _min_gap_between_splits(t_ns / 1e9, labels) >= guard - 1e-6
    assert np.array_equal(labels, split_interleaved(t_ns, fractions, guard, block))
    assert set(labels) <= {"train", "val", "test", "guard"}
    for k, name in enumerate(("train", "val", "test")):
        if fractions[k] == 0:
            assert not (labels == name).any()


def test_interleaved_blocks_spread_every_split_over_the_log():
    pattern = interleave_pattern(40, (0.7, 0.15, 0.15))
    counts = np.bincount(pattern, minlength=3)
    assert counts.tolist() == [28, 6, 6]  # the shares, block for block
    # val and test blocks are spread out: each quarter of the log has some of both
    for quarter in np.array_split(pattern, 4):
        assert {1, 2} <= set(quarter.tolist())
    # on a 60 s log with 5 s blocks: every split is in the first and in the second half
    t = (T0 + np.arange(0, 60, 1 / 65) * 1e9).astype(np.int64)
    labels = split_interleaved(t, (0.7, 0.15, 0.15), 1.0, 5.0)
    for half in np.array_split(labels, 2):
        assert {"train", "val", "test"} <= set(half.tolist())
    # --split auto: interleaved for a short log, contiguous for a long one
    assert log_split_kind("auto", 60) == "interleaved"
    assert log_split_kind("auto", 600) == "contiguous"
    assert log_split_kind("contiguous", 60) == "contiguous"
    # a log whose 5 s blocks would all go to train (10 s) is contiguous, so val and test get rows
    assert log_split_kind("auto", 10) == "contiguous"
    assert log_split_kind("auto", 10, block_s=1.0) == "interleaved"
    t = (T0 + np.arange(0, 10, 1 / 65) * 1e9).astype(np.int64)
    kind = log_split_kind("auto", 10)
    assert {"train", "val", "test"} <= set(split_log_rows(kind, t, (0.7, 0.15, 0.15), 1.0, 5.0))


def test_split_by_log_is_deterministic_and_fills_every_split():
    shas = ["c", "a", "e", "b", "d"]
    dur = [60.0, 60.0, 120.0, 30.0, 60.0]
    out = split_by_log(shas, dur, (0.7, 0.15, 0.15))
    assert set(out) == {"train", "val", "test"}
    perm = [2, 0, 4, 1, 3]
    again = split_by_log([shas[i] for i in perm], [dur[i] for i in perm], (0.7, 0.15, 0.15))
    assert [again[perm.index(i)] for i in range(5)] == out
    with pytest.raises(DatasetError, match="at least 3 logs"):
        split_by_log(["a", "b"], [1.0, 1.0], (0.7, 0.15, 0.15))


def test_episodes_break_at_long_gaps_and_fraction_parsing():
    t = np.array([0, 1, 2, 10, 11, 30], dtype=np.int64) * 100_000_000
    assert episodes(t, 0.5).tolist() == [0, 0, 0, 1, 1, 2]
    assert parse_fractions("0.8,0.1,0.1") == (0.8, 0.1, 0.1)
    for bad in ("0.5,0.5", "0.7,0.2,0.2", "a,b,c", "-0.1,0.6,0.5"):
        with pytest.raises(DatasetError, match="--fractions"):
            parse_fractions(bad)


def test_autocorrelation_time_of_white_and_smooth_noise():
    rng = np.random.default_rng(0)
    white = rng.normal(size=20000)
    smooth = np.convolve(white, np.ones(20) / 20, "same")
    assert autocorr_time(white) < 1.5
    assert 15 < autocorr_time(smooth) < 30


# ---- calibration file ---------------------------------------------------------------------------


def _entry(x_rotvec, y_rotvec, std_deg):
    return CalibrationEntry(
        log=LogRef(path="a.mcap", sha256="0" * 64, duration_s=60.0),
        ground_truth_source="trackers",
        clock=ClockEntry(offset_ns=0.0),
        mounting=Mounting(
            mount_base_quat=Rotation.from_rotvec(x_rotvec).as_quat().tolist(),
            mount_moving_quat=Rotation.from_rotvec(y_rotvec).as_quat().tolist(),
            mount_base_std_deg=[std_deg] * 3,
            mount_moving_std_deg=[std_deg] * 3,
        ),
    )


def test_combined_mounting_is_weighted_and_checked():
    small = np.radians(0.02)
    same = [_entry([0.5, 0, 0], [0, 1.0, 0], 0.01), _entry([0.5 + small, 0, 0], [0, 1.0, 0], 0.03)]
    comb = combine(same)
    assert comb.consistent and comb.warning is None
    got = Rotation.from_quat(comb.mount_base_quat).as_rotvec()[0]
    assert 0.5 < got < 0.5 + small / 2  # pulled towards the more precise log
    assert comb.mount_base_std_deg < 0.01
    apart = combine(
        [_entry([0.5, 0, 0], [0, 1.0, 0], 0.01), _entry([0.9, 0, 0], [0, 1.0, 0], 0.01)]
    )
    assert not apart.consistent and "disagree" in apart.warning


def test_calibration_file_errors_are_one_line(tmp_path):
    cases = {
        tmp_path / "missing.json": "no such calibration file",
        tmp_path / "bad.json": "not valid JSON",
        tmp_path / "other.json": "format is not",
        tmp_path / "v9.json": "written by calibration format version 9 (joint-calib 9.0); "
        "this joint-calib reads versions 1, 2",
        tmp_path / "badquat.json": "logs[0].mounting: mount_base_quat/mount_moving_quat are not",
        tmp_path / "dir.json": "is a directory",
    }
    (tmp_path / "dir.json").mkdir()
    (tmp_path / "badquat.json").write_text(
        '{"format": "joint-calib-calibration", "format_version": "2", "logs": '
        '[{"mounting": {"mount_base_quat": [0, 0, 0], "mount_moving_quat": [0, 0, 0, 1]}}]}'
    )
    (tmp_path / "bad.json").write_text("{")
    (tmp_path / "other.json").write_text('{"format": "something"}')
    (tmp_path / "v9.json").write_text(
        '{"format": "joint-calib-calibration", "format_version": "9", "logs": [], '
        '"software_version": "9.0"}'
    )
    for path, needle in cases.items():
        with pytest.raises(CalibrationError) as err:
            read_calibration(path)
        assert (
            needle in str(err.value) and "\n" not in str(err.value) and str(path) in str(err.value)
        ), str(err.value)
    # a version-1 file is read (migrated): it has no field model, the rest is the same
    v1 = tmp_path / "v1.json"
    v1.write_text('{"format": "joint-calib-calibration", "format_version": "1", "logs": []}')
    cal = read_calibration(v1)
    assert cal.format_version == "3" and cal.migrated_from == "1"
