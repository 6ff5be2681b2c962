"""The digital twin: field vs an independent magpylib evaluation, sensor realism, faults and their
flags, the imperfect robot, tracker frames, clocks, determinism."""

from __future__ import annotations

import json
import threading
import time

import magpylib as magpy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib.collect.devices import SimClock, WallClock
from joint_calib.collect.log_format import (
    INJECT_DROPPED,
    INJECT_ERROR_VALUE,
    INJECT_FROZEN,
    INJECT_SPIKE,
    SENSOR_ERROR_VALUE,
    SENSOR_FROZEN,
    SENSOR_SATURATED,
    TRACKER_INJECT_DROPOUT,
    TRACKER_INJECT_JUMP,
    TRACKING_CALIBRATING_OUT_OF_RANGE,
    TRACKING_RUNNING_OK,
    TRACKING_RUNNING_OUT_OF_RANGE,
    TargetBatch,
)
from joint_calib.collect.sim import RobotResponse, SimWorld, make_sim_devices, simulate
from joint_calib.collect.trajectory import make_trajectory, sample_inside
from joint_calib.rig import load_rig, rig_from_dict
from joint_calib.rotations import geodesic_angle
from tests.helpers import magpylib_objects_field_mT

START = 1_700_000_000_000_000_000
FAULTS = {
    "spike_rate_hz": 0.2,
    "frozen_rate_hz": 0.05,
    "error_value_rate_hz": 0.1,
    "drop_probability": 0.01,
}
DURATION_FAULTY_S = 200.0


def _rig(faults: dict | None = None, trackers: dict | None = None, magnetic: dict | None = None):
    d = load_rig().to_dict()
    if faults:
        d["sim"]["magnetic"]["faults"].update(faults)
    if trackers:
        d["sim"]["trackers"].update(trackers)
    if magnetic:
        d["sim"]["magnetic"].update(magnetic)
    return rig_from_dict(d)


@pytest.fixture(scope="module")
def clean():
    return simulate(load_rig(), 3, 30.0, start_ns=START)


@pytest.fixture(scope="module")
def faulty():
    rig = _rig(FAULTS, {"dropout_rate_hz": 0.05, "jump_deg": 3.0})
    return simulate(rig, 5, DURATION_FAULTY_S, start_ns=START)


def _reference_field_mT(rig_dict: dict, quat: np.ndarray) -> np.ndarray:
    """Independent evaluation: fresh magpylib magnets from the rig geometry, turned about the ball
    centre by the truth orientation, one orientation at a time."""
    out = []
    sensors = [
        magpy.Sensor(
            position=s["position_m"],
            orientation=Rotation.from_euler("xyz", s["orientation_deg"], degrees=True),
        )
        for s in rig_dict["sim"]["sensors"]
    ]
    for qt in quat:
        magnets = []
        for m in rig_dict["sim"]["magnets"]:
            cube = magpy.magnet.Cuboid(
                polarization=m["polarization_T"],
                dimension=m["dimension_m"],
                position=m["position_m"],
                orientation=Rotation.from_euler("xyz", m["orientation_deg"], degrees=True),
            )
            cube.rotate(Rotation.from_quat(qt), anchor=(0, 0, 0))
            magnets.append(cube)
        out.append(magpy.getB(magnets, sensors, sumup=True) * 1e3)
    return np.array(out)


def test_field_agrees_with_independent_magpylib(clean):
    rig = load_rig()
    m = clean.magnetic
    truth = m.truth
    assert (truth.injected == 0).all() and len(truth) == len(m)  # the default rig is clean
    idx = np.linspace(0, len(m) - 1, 150).astype(int)
    ref = _reference_field_mT(rig.to_dict(), truth.quat[idx])
    # the truth field is the noise-free field of the truth orientation
    np.testing.assert_allclose(truth.field_true_mT[idx], ref, atol=1e-3)
    # readings = that field + noise + quantisation (TLE493D-W2B6 data sheet: 0.13 mT/LSB)
    sigma, lsb = rig.sim.magnetic.noise_mT, rig.magnetic.lsb_mT
    err = np.abs(m.field_mT[idx] - ref)
    assert err.max() <= 5 * sigma + lsb
    # and the truth quaternion is the rig-convention rotation of the truth angles
    assert np.allclose(
        np.abs(np.sum(Rotation.from_euler("xyz", truth.q).as_quat() * truth.quat, axis=1)), 1.0
    )


def test_logged_field_agrees_with_magpylib_of_the_logged_truth_and_geometry(sim_log):
    """The Must-show check on a log as `joint-calib collect` writes it: only what the log holds
    (the rig metadata's geometry, /sim/truth orientations) goes into a fresh magpylib evaluation."""
    from joint_calib.collect.log_format import TOPIC_MAGNETIC, TOPIC_SIM_TRUTH, read_log

    log = read_log(sim_log, topics=[TOPIC_MAGNETIC, TOPIC_SIM_TRUTH])
    rig_dict = log.meta_json("rig")
    mag, truth = log.stream(TOPIC_MAGNETIC), log.stream(TOPIC_SIM_TRUTH)
    # each reading's truth row has the same publish time (dropped readings keep theirs)
    at = np.searchsorted(truth.publish_time_ns, mag.publish_time_ns)
    assert np.array_equal(truth.publish_time_ns[at], mag.publish_time_ns)
    idx = np.linspace(0, len(mag) - 1, 120).astype(int)
    ref = _reference_field_mT(rig_dict, truth["quat"][at[idx]])
    assert np.ptp(ref, axis=0).max() > 5  # the joint moved: the check covers many orientations
    sigma, lsb = rig_dict["sim"]["magnetic"]["noise_mT"], rig_dict["magnetic"]["lsb_mT"]
    err = mag["field_mT"][idx] - ref
    assert np.abs(err).max() <= 5 * sigma + lsb
    assert np.std(err) < 1.3 * np.hypot(sigma, lsb / np.sqrt(12))  # noise and quantisation, no more
    np.testing.assert_allclose(truth["field_true_mT"][at[idx]], ref, atol=1e-3)


def test_field_magnitudes_and_distinct_orientations():
    rig = load_rig()
    field = SimWorld(rig, seed=0)
    # the paper's layout simulated: about 5-35 mT at the sensors
    zero = np.linalg.norm(field.field_at_angles_mT(np.zeros((1, 3))), axis=-1)
    assert ((zero > 5) & (zero < 40)).all()
    q = sample_inside(rig.limits, np.random.default_rng(0), 400)
    b = field.field_at_angles_mT(q)
    mag = np.linalg.norm(b, axis=-1)
    assert 5 < np.median(mag) < 40
    assert mag.max() < rig.magnetic.range_mT  # no saturation inside the limits
    # distinct orientations give distinct readings: pairs > 0.1 rad apart differ by >> noise
    i, j = np.triu_indices(len(q), 1)
    apart = geodesic_angle(Rotation.from_euler("xyz", q[i]), Rotation.from_euler("xyz", q[j])) > 0.1
    diff = np.linalg.norm((b[i] - b[j]).reshape(len(i), -1), axis=1)[apart]
    assert np.quantile(diff, 0.001) > 10 * rig.sim.magnetic.noise_mT


def test_readings_quantised_noisy_and_in_sensor_frame(clean):
    rig = load_rig()
    m = clean.magnetic
    lsb = rig.magnetic.lsb_mT
    raw = m.field_mT / lsb
    assert np.allclose(raw, np.round(raw), atol=1e-3)  # 12-bit codes
    resid = m.field_mT - m.truth.field_true_mT
    assert (
        0.8 * rig.sim.magnetic.noise_mT
        < resid.std()
        < 1.3 * np.hypot(rig.sim.magnetic.noise_mT, lsb / np.sqrt(12))
    )
    assert (m.status == 0).all()
    # temperature reported in 0.24 K steps near the configured 25 °C, frame counters advance by one
    assert np.allclose(
        (m.temperature_c - 25) / 0.24, np.round((m.temperature_c - 25) / 0.24), atol=1e-3
    )
    assert (np.abs(m.temperature_c - 25) < 3).all()
    assert (np.diff(m.frame_counter.astype(np.int64), axis=0) == 1).all()


def test_saturation_is_flagged():
    rig = _rig({"spike_rate_hz": 5.0, "spike_size_mT": 400.0})
    run = simulate(rig, 1, 5.0, start_ns=START)
    m = run.magnetic
    sat = (m.status & SENSOR_SATURATED) > 0
    assert sat.any()
    limit = np.floor(rig.magnetic.range_mT / rig.magnetic.lsb_mT) * rig.magnetic.lsb_mT
    assert np.abs(m.field_mT).max() <= limit + 1e-4
    assert np.isclose(np.abs(m.field_mT[sat]).max(axis=-1), limit, atol=1e-4).all()
    # saturation only where a spike was injected (the field itself stays < 160 mT)
    assert (m.truth.injected[sat] & INJECT_SPIKE).all()


def _onsets(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(int)
    return (np.diff(np.concatenate([np.zeros((1,) + m.shape[1:], int), m]), axis=0) == 1).sum(
        axis=0
    )


def test_faults_at_configured_rates_and_flagged_only_where_visible(faulty):
    m = faulty.magnetic
    truth = m.truth
    inj = truth.injected
    n_sensors = inj.shape[1]
    expect = {
        INJECT_SPIKE: FAULTS["spike_rate_hz"],
        INJECT_FROZEN: FAULTS["frozen_rate_hz"],
        INJECT_ERROR_VALUE: FAULTS["error_value_rate_hz"],
    }
    for bit, rate in expect.items():
        runs = _onsets((inj & bit) > 0).sum()
        expected = rate * DURATION_FAULTY_S * n_sensors
        assert 0.6 * expected < runs < 1.4 * expected, (bit, runs, expected)
    dropped = (inj[:, 0] & INJECT_DROPPED) > 0
    assert ((inj & INJECT_DROPPED) > 0).all(axis=1).tolist() == dropped.tolist()  # whole readings
    assert 0.6 * FAULTS["drop_probability"] < dropped.mean() < 1.4 * FAULTS["drop_probability"]
    # dropped readings are absent; the rest line up one to one with their truth rows
    assert len(m) == (~dropped).sum()
    assert np.array_equal(m.log_time_ns, truth.log_time_ns[~dropped])
    kept = inj[~dropped]
    # error values: all axes -2048 LSB and flagged exactly there
    err = (kept & INJECT_ERROR_VALUE) > 0
    assert np.array_equal((m.status & SENSOR_ERROR_VALUE) > 0, err)
    assert np.allclose(m.field_mT[err], -266.24, atol=1e-3)
    # spikes are invisible to a driver: never flagged, but they are there in the values
    spike = (kept & INJECT_SPIKE) > 0
    assert (m.status[spike] & (SENSOR_FROZEN | SENSOR_ERROR_VALUE)).sum() == 0
    jump = np.linalg.norm(m.field_mT - m.truth.field_true_mT[~dropped], axis=-1)
    assert np.median(jump[spike]) > 5.0 and np.median(jump[kept == 0]) < 0.5
    # frozen: flagged only where the frame counter did not advance since the previous delivered
    # reading; every such reading was injected frozen and repeats the previous values
    fl = (m.status & SENSOR_FROZEN) > 0
    assert fl.sum() > 0.8 * ((kept & INJECT_FROZEN) > 0).sum()
    assert (kept[fl] & INJECT_FROZEN).all()
    fc = m.frame_counter.astype(np.int64)
    assert np.array_equal(fl[1:], fc[1:] == fc[:-1])
    rows, cols = np.nonzero(fl[1:])
    assert np.array_equal(m.field_mT[rows + 1, cols], m.field_mT[rows, cols])
    # nothing unflagged looks like a fault to a driver
    assert (m.status[kept == 0] == 0).all()


def test_true_angles_lag_targets_but_stay_close(clean):
    rig = load_rig()
    tg, truth = clean.targets, clean.magnetic.truth
    target = np.stack(
        [np.interp(truth.true_time_ns, tg.publish_time_ns, tg.q[:, j]) for j in range(3)], axis=1
    )
    gap = np.abs(truth.q - target)
    rc = rig.sim.robot
    bound = (
        rig.trajectory.max_speed * (rc.lag_s + rc.delay_s + 0.02) + rc.error_amplitude_rad + 0.02
    )
    assert gap.max() < bound
    assert np.sqrt((gap**2).mean()) > 0.01  # they do differ (lag, dead time, tracking error)
    # the true motion is smooth: bounded by the robot's rate limit plus the error's speed
    q, t = truth.q, truth.true_time_ns * 1e-9
    speed = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
    assert (
        speed.max()
        < rc.rate_limit + 2 * np.pi * 1.5 / rc.error_period_s * rc.error_amplitude_rad + 1e-6
    )


def test_robot_response_dead_time_rate_limit_and_lag():
    resp = RobotResponse(lag_s=0.08, rate_limit=1.2)
    t0 = 1_000_000_000
    resp.add(np.array([t0 - 10**9]), np.zeros((1, 3)))  # at rest at 0
    resp.add(np.array([t0]), np.array([[1.0, -0.05, 0.0]]))  # a step
    t = t0 + np.arange(-100, 3000) * 1_000_000
    x = resp.state(t)
    assert np.allclose(x[t < t0], 0.0)
    v = np.abs(np.diff(x, axis=0)) / 1e-3
    assert v.max() <= 1.2 + 1e-6
    # the large step ramps at the rate limit, the small one is a plain first-order lag
    assert np.isclose(x[t == t0 + 500_000_000][0, 0], 0.6, atol=1e-9)
    assert np.isclose(x[t == t0 + 80_000_000][0, 1], -0.05 * (1 - np.exp(-1)), atol=1e-9)
    assert np.allclose(x[-1], [1.0, -0.05, 0.0], atol=1e-6)


def test_tracker_relative_orientation_is_mount_joint_mount(clean):
    meta = clean.world.sim_truth_metadata()
    x = Rotation.from_quat(meta["mount_base_quat"])
    y = Rotation.from_quat(meta["mount_moving_quat"])
    assert np.degrees(x.magnitude()) > 20 and np.degrees(y.magnitude()) > 20  # never identity
    tr = clean.trackers
    truth = tr.truth
    expected = x * Rotation.from_euler("xyz", truth.q) * y
    assert (
        np.degrees(geodesic_angle(expected, Rotation.from_quat(truth.relative_quat))).max() < 1e-6
    )
    assert (
        tr.pose_valid.all()
        and tr.connected.all()
        and (tr.tracking_result == TRACKING_RUNNING_OK).all()
    )
    measured = Rotation.from_quat(tr.quat[:, 0]).inv() * Rotation.from_quat(tr.quat[:, 1])
    err = np.degrees(geodesic_angle(expected, measured))
    sigma = load_rig().sim.trackers.orientation_noise_deg
    assert err.max() < 8 * sigma and err.mean() > 0.2 * sigma  # noisy, within noise
    # the base tracker sways slightly; the lever arm is 0.15-0.3 m scale
    base = Rotation.from_quat(tr.quat[:, 0])
    assert 0.05 < np.degrees(geodesic_angle(base[:1], base)).max() < 3.0
    arm = np.linalg.norm(tr.position_m[:, 1] - tr.position_m[:, 0], axis=1)
    assert (arm > 0.02).all() and (arm < 0.6).all()
    # another seed mounts the trackers differently
    other = simulate(load_rig(), 4, 1.0, start_ns=START).world.sim_truth_metadata()
    assert not np.allclose(other["mount_base_quat"], meta["mount_base_quat"])


def test_clock_semantics(clean):
    world = clean.world
    meta = world.sim_truth_metadata()
    rig = load_rig()
    m, tr = clean.magnetic, clean.trackers
    off, lat = meta["magnetic_clock_offset_ns"], meta["tracker_latency_ns"]
    # magnetic: publish = physical instant + device clock offset, evenly spaced on that clock
    assert (m.publish_time_ns - m.truth.true_time_ns == off).all()
    period = 1e9 / rig.magnetic.rate_hz
    assert np.abs(np.diff(m.publish_time_ns) - period).max() <= 1
    # received transport delay + jitter later, never before
    lag = m.log_time_ns - m.truth.true_time_ns
    delay = meta["magnetic_transport_delay_ns"]
    assert (lag >= delay).all() and (lag < delay + 0.9 * period).all() and lag.std() > 0
    # trackers: log = publish = poll; poses describe poll - latency
    assert np.array_equal(tr.log_time_ns, tr.publish_time_ns)
    assert (tr.publish_time_ns - tr.truth.true_time_ns == lat).all()
    assert lat == round(rig.sim.trackers.latency_s * 1e9)
    assert meta["tracker_to_magnetic_offset_ns"] == off - lat
    # the documented offset maps a magnetic reading onto the tracker poll of the same instant
    p = m.publish_time_ns[100]
    tau = p - meta["tracker_to_magnetic_offset_ns"]
    assert tau - lat == m.truth.true_time_ns[100]
    # the offset is drawn per seed around the configured value
    spread = max(0.5 * abs(rig.sim.clock.magnetic_offset_s), 0.01)
    offsets = {
        simulate(rig, s, 0.1, start_ns=START).world.magnetic_clock_offset_ns for s in range(4)
    }
    assert len(offsets) == 4
    assert all(abs(o / 1e9 - rig.sim.clock.magnetic_offset_s) <= spread for o in offsets)


def test_rates_and_monotonic_times(clean):
    rig = load_rig()
    for batch, rate in (
        (clean.magnetic, rig.magnetic.rate_hz),
        (clean.trackers, rig.trackers.rate_hz),
        (clean.targets, rig.trajectory.target_rate_hz),
    ):
        assert abs(len(batch) - rate * 30.0) <= 0.01 * rate * 30.0
        assert (np.diff(batch.log_time_ns) > 0).all()
        assert (np.diff(batch.publish_time_ns) > 0).all()
        assert batch.log_time_ns[0] >= START and batch.log_time_ns[-1] < START + 30 * 10**9


def _same(a, b) -> None:
    from dataclasses import fields

    for f in fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            assert np.array_equal(va, vb), f.name
        elif f.name == "truth" and va is not None:
            _same(va, vb)


def test_seeded_runs_identical_whatever_the_block_length():
    rig = _rig(FAULTS, {"dropout_rate_hz": 0.3, "jump_deg": 2.0})
    a = simulate(rig, 11, 12.0, block_s=1.0, start_ns=START)
    b = simulate(rig, 11, 12.0, block_s=1.0, start_ns=START)
    c = simulate(rig, 11, 12.0, block_s=0.3, start_ns=START)
    for x, y in ((a, b), (a, c)):
        _same(x.magnetic, y.magnetic)
        _same(x.trackers, y.trackers)
    assert json.dumps(a.world.sim_truth_metadata()) == json.dumps(c.world.sim_truth_metadata())
    d = simulate(rig, 12, 12.0, block_s=1.0, start_ns=START)
    assert not np.array_equal(a.magnetic.field_mT[:10], d.magnetic.field_mT[:10])


def test_tracker_dropouts_and_jumps_as_openvr_reports(faulty):
    tr = faulty.trackers
    inj = tr.truth.injected
    lost = ~tr.pose_valid
    assert lost.any(axis=0).all()
    assert np.array_equal(lost, (inj & TRACKER_INJECT_DROPOUT) > 0)
    assert set(np.unique(tr.tracking_result[lost])) <= {
        TRACKING_RUNNING_OUT_OF_RANGE,
        TRACKING_CALIBRATING_OUT_OF_RANGE,
    }
    assert (tr.tracking_result[~lost] == TRACKING_RUNNING_OK).all() and tr.connected.all()
    losses = _onsets(lost)
    expected = 0.05 * DURATION_FAULTY_S
    assert (losses > 0.4 * expected).all() and (losses < 2.0 * expected).all()
    # during a loss the pose is frozen at the last reported one
    for j in range(2):
        rows = np.nonzero(lost[1:, j])[0] + 1
        assert np.array_equal(tr.quat[rows, j], tr.quat[rows - 1, j])
        assert np.array_equal(tr.position_m[rows, j], tr.position_m[rows - 1, j])
    # after a loss the orientation jumps (and decays); elsewhere only noise
    meta = faulty.world.sim_truth_metadata()
    expected_rel = Rotation.from_quat(tr.truth.relative_quat)
    measured = Rotation.from_quat(tr.quat[:, 0]).inv() * Rotation.from_quat(tr.quat[:, 1])
    err = np.degrees(geodesic_angle(expected_rel, measured))
    jumping = ((inj & TRACKER_INJECT_JUMP) > 0).any(axis=1) & ~lost.any(axis=1)
    quiet = (inj == 0).all(axis=1)
    assert err[quiet].max() < 0.2
    assert err[jumping].max() > 0.8 * meta["trackers"]["jump_deg"]


def test_world_waits_for_commands_from_another_thread():
    rig = load_rig()
    clock = SimClock(START)
    # a generous wait so a busy machine cannot turn this into the "hold" path
    mag, trk, sink = make_sim_devices(rig, 2, clock, 1.0, start_ns=START, command_wait_s=10.0)
    traj = make_trajectory(rig, 2)
    with mag, trk, sink:
        out = {}
        reader = threading.Thread(target=lambda: out.setdefault("m", mag.read()))
        reader.start()
        time.sleep(0.05)  # the source is now waiting for targets
        tk = START + np.arange(0, 50) * 20_000_000
        sink.send(TargetBatch(tk, tk.copy(), traj.targets((tk - START) / 1e9)))
        reader.join(5)
    assert not reader.is_alive()
    ref = simulate(rig, 2, 1.0, start_ns=START)
    assert np.array_equal(out["m"].field_mT, ref.magnetic.field_mT)


def test_robot_holds_when_no_target_arrives():
    rig = load_rig()
    mag, trk, sink = make_sim_devices(
        rig, 2, SimClock(START), 0.5, start_ns=START, command_wait_s=0.05
    )
    with mag, trk, sink:
        first = mag.read()
        events = sink.drain_events()
    assert len(first) > 0 and any("holding" in text for _, _, text in events)
    assert (
        np.ptp(
            first.truth.q - mag.world.tracking_error((first.truth.true_time_ns - START) * 1e-9),
            axis=0,
        ).max()
        < 1e-9
    )


def test_without_a_sink_the_world_follows_the_rig_trajectory():
    rig = load_rig()
    run = simulate(rig, 6, 20.0, start_ns=START, drive=False)
    assert "trajectory" in run.world.sim_truth_metadata()["robot"]["driven_by"]
    target = make_trajectory(rig, 6).targets((run.magnetic.truth.true_time_ns - START) / 1e9)
    gap = np.abs(run.magnetic.truth.q - target)
    assert np.ptp(run.magnetic.truth.q, axis=0).min() > 0.1 and gap.max() < 0.15


def test_wall_clock_paces_reads():
    rig = load_rig()
    clock = WallClock()
    mag, trk, sink = make_sim_devices(rig, 0, clock, 0.05)
    t0 = time.monotonic()
    with mag, sink:
        start = mag.world.ensure_started()
        tk = start + np.arange(0, 10) * 20_000_000
        sink.send(TargetBatch(tk, tk.copy(), make_trajectory(rig, 0).targets((tk - start) / 1e9)))
        batches = [mag.read() for _ in range(3)]
    assert time.monotonic() - t0 >= 0.14
    assert sum(len(b) for b in batches) in range(8, 12)  # 65 Hz × 0.15 s
    assert all(b.log_time_ns.max() <= clock.now_ns() for b in batches)


def test_sim_truth_metadata_is_json_and_complete(faulty):
    meta = json.loads(json.dumps(faulty.world.sim_truth_metadata()))
    for key in (
        "seed",
        "mount_base_quat",
        "mount_moving_quat",
        "magnetic_clock_offset_ns",
        "magnetic_transport_delay_ns",
        "tracker_latency_ns",
        "tracker_to_magnetic_offset_ns",
        "robot",
    ):
        assert key in meta
    assert meta["seed"] == 5
    assert meta["magnetic"]["faults"]["spike_rate_hz"] == FAULTS["spike_rate_hz"]
    assert meta["robot"]["lag_s"] == load_rig().sim.robot.lag_s


def _variant_rigs():
    """The default rig, one with a single magnet and an unrotated sensor, and the legacy rig."""
    from joint_calib.rig import resolve_rig_path

    d = load_rig().to_dict()
    d["sim"]["magnets"] = d["sim"]["magnets"][:1]
    d["sim"]["sensors"][0]["orientation_deg"] = [0.0, 0.0, 0.0]
    return [load_rig(), rig_from_dict(d), load_rig(resolve_rig_path("sim-roboy-legacy"))]


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 200), st.integers(0, 2**32 - 1))
def test_field_is_magpylibs_object_interface(n, seed):
    """The simulator's field (the functional path on the rig's geometry) is what magpylib's
    object interface computes, to 1e-9 relative, for any block length, one orientation included."""
    joint = Rotation.from_euler("xyz", np.random.default_rng(seed).uniform(-3, 3, (n, 3)))
    for rig in _variant_rigs():
        world = SimWorld(rig, seed=0)
        for rot in (joint, joint[:1]):
            want = magpylib_objects_field_mT(rig, rot)
            got = world.field_mT(rot)
            assert got.shape == want.shape
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
